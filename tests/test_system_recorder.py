"""The run recorder in the running system (issue 6, "Nothing lost: every run is recorded").

A run on the flat map is recorded by flipper-recorder as it happens, and ``flipper report``
rebuilds the run's report from the recording alone; a recorder killed (SIGKILL) mid-run
leaves a file readable up to its last flush."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest

from shared.codec import decode, encode
from shared.messages import FollowerStatus, StopRequest
from shared.recording import read_recording
from shared.report_cli import report_from_recording
from tests.system_harness import (
    ALL_WITH_RECORDER,
    Collector,
    assert_run_done,
    rerun_if_host_froze,
    stack,
    start_run,
    wait_for,
)

pytestmark = [pytest.mark.slow, pytest.mark.realtime, pytest.mark.xdist_group("realtime")]

FLUSH = 0.5  # s, [recorder] flush_period


@rerun_if_host_froze
def test_a_run_is_recorded_and_its_report_rebuilt_and_a_killed_recorder_loses_little(
    tmp_path: Path,
) -> None:
    runs = tmp_path / "runs"
    sections = {
        "mapper": {"map": "flat"},
        "sim": {"map": "flat"},
        "recorder": {"directory": str(runs), "flush_period": FLUSH, "tail": 0.5},
    }
    with stack(ALL_WITH_RECORDER, sections=sections) as st:
        status = Collector(st.session, st.keys.follower_status)
        try:
            # 1. a whole run: recorded, closed after its end, and its report rebuilt
            run_id = start_run(st.session, st.keys, status, ahead=0.3, host=st.host)

            def ended() -> bool:
                return any(
                    decode(d, FollowerStatus).run_id == run_id
                    and decode(d, FollowerStatus).state in ("done", "stopped")
                    for _, d in status.snapshot()
                )

            wait_for(ended, 60, "the run's end")
            assert_run_done(st, status.snapshot(), run_id)
            path = runs / f"{run_id}.mcap"
            wait_for(lambda: "recorder" in read_recording(path).metadata, 10, "the file closed")
            rec = read_recording(path)
            assert not rec.truncated
            assert rec.metadata["recorder"]["dropped_since_start"] == "0"
            n_pose = len(rec.samples["tracker/pose"])
            summary = report_from_recording(path, tmp_path / "report")
            assert summary["success"], summary
            assert (tmp_path / "report" / "position.png").is_file()
            print(f"recorded run {run_id}: {n_pose} poses, keys {summary['recorded_keys']}")
            assert n_pose >= 0.9 * 100 * (0.3 / 0.05), n_pose  # 100 Hz over >= 6 s of driving

            # 2. the recorder killed mid-run: the file holds the run up to its last flush
            run2 = start_run(st.session, st.keys, status, ahead=0.5, host=st.host)
            time.sleep(2.0)
            st.child("recorder").send_signal(signal.SIGKILL)
            t_kill = time.monotonic()
            wait_for(lambda: st.child("recorder").poll() is not None, 5, "the recorder gone")
            st.session.put(st.keys.follower_stop, encode(StopRequest(reason="test over")))
            cut = read_recording(runs / f"{run2}.mcap")
            assert cut.truncated
            last = cut.samples["tracker/pose"][-1][0]
            lost = t_kill - last
            print(f"recorder killed: the last recorded pose is {1e3 * lost:.0f} ms before the kill")
            assert lost <= 2 * FLUSH + 0.2, lost
            assert cut.plan().run_id == run2
        finally:
            status.close()
