"""Run recordings (shared.recording) and the recorder's run splitting (services.recorder)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from services.recorder.main import Intake, RunSplitter, _Sample
from shared.codec import encode
from shared.messages import FollowerStatus, Pose, RunPlan
from shared.recording import RecordingError, RunFileWriter, read_recording, run_log_from_samples

S = 1_000_000_000  # ns


def _pose(x: float) -> bytes:
    return encode(Pose(position=(x, 0.0, 0.035), orientation=(0.0, 0.0, 0.0, 1.0), source_stamp=x))


def _status(run_id: str, state: str) -> bytes:
    return encode(FollowerStatus(state=state, run_id=run_id, target_index=0, progress=0.0))


def test_a_closed_file_reads_back_every_sample_in_order(tmp_path: Path) -> None:
    w = RunFileWriter(tmp_path / "r.mcap", {"run_id": "abc"}, '{"x": 1}')
    sent = [_pose(i * 0.01) for i in range(50)]
    for i, data in enumerate(sent):
        w.add("tracker/pose", (100 + i) * S, (7 + i) * S // 100, data)
    w.add("follower/status", 200 * S, 8 * S, _status("abc", "done"))
    w.close({"written": 51, "dropped": 0})
    rec = read_recording(tmp_path / "r.mcap")
    assert not rec.truncated
    assert rec.metadata["run"] == {"run_id": "abc"}
    assert rec.metadata["configuration"] == {"deployment": '{"x": 1}'}
    assert rec.metadata["recorder"] == {"written": "51", "dropped": "0"}
    poses = rec.samples["tracker/pose"]
    assert [t for t, _ in poses] == pytest.approx([(7 + i) / 100 for i in range(50)])
    assert [d for _, d in poses] == sent


def test_a_killed_recorder_leaves_a_file_readable_up_to_its_last_flush(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    w = RunFileWriter(path, {"run_id": "abc"}, "{}")
    for i in range(20):
        w.add("tracker/pose", i * S, i * S, _pose(i))
    w.flush()
    shutil.copy(path, tmp_path / "killed.mcap")  # what a SIGKILL now would leave
    for i in range(20, 30):
        w.add("tracker/pose", i * S, i * S, _pose(i))
    w.close({})
    rec = read_recording(tmp_path / "killed.mcap")
    assert rec.truncated
    assert len(rec.samples["tracker/pose"]) == 20
    # cut anywhere inside a record: everything before it is still there
    data = (tmp_path / "killed.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) - 7])
    cut = read_recording(tmp_path / "cut.mcap")
    assert cut.truncated and len(cut.samples["tracker/pose"]) == 19


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all", b"\x89MCAP0\r\n"])
def test_not_a_recording_is_a_clear_error(tmp_path: Path, content: bytes) -> None:
    (tmp_path / "x.mcap").write_bytes(content)
    with pytest.raises(RecordingError, match="x.mcap"):
        read_recording(tmp_path / "x.mcap")
    with pytest.raises(RecordingError, match="cannot read"):
        read_recording(tmp_path / "missing.mcap")


def test_the_splitter_files_one_run_from_its_plan_to_its_end_plus_the_tail(tmp_path: Path) -> None:
    intake = Intake(10)
    sp = RunSplitter(tmp_path, "{}", "flipper", tail=1.0)
    plan = encode(RunPlan(run_id="r1", plan={"schema": "flipper.plan/1"}))
    feed = [
        ("tracker/pose", 1 * S, _pose(0.0)),  # before the run: not filed
        ("follower/plan", 2 * S, plan),
        ("follower/status", 2 * S + 1, _status("r1", "following")),
        ("tracker/pose", 3 * S, _pose(0.1)),
        ("follower/status", 4 * S, _status("r1", "done")),
        ("tracker/pose", 4 * S + S // 2, _pose(0.2)),  # within the tail
        ("tracker/pose", 5 * S + 1, _pose(0.3)),  # after it: the file is closed first
    ]
    for topic, t, data in feed:
        sp.take(_Sample(topic, t, t, data), intake)
    assert sp.writer is None and sp.files == [tmp_path / "r1.mcap"]
    rec = read_recording(tmp_path / "r1.mcap")
    assert not rec.truncated
    assert len(rec.samples["tracker/pose"]) == 2
    assert rec.plan().run_id == "r1"
    assert sp.outside == 2
    assert rec.t0 == pytest.approx(2.0)


def test_a_new_plan_closes_the_open_run_and_bad_plans_open_nothing(tmp_path: Path) -> None:
    intake = Intake(10)
    sp = RunSplitter(tmp_path, "{}", "flipper", tail=1.0)
    for rid in ("a", "../escape", "b"):
        sp.take(_Sample("follower/plan", S, S, encode(RunPlan(run_id=rid, plan={}))), intake)
    sp.take(_Sample("follower/plan", S, S, b"\xc1"), intake)
    sp.close(intake)
    assert sp.files == [tmp_path / "a.mcap", tmp_path / "b.mcap"]
    assert not (tmp_path.parent / "escape.mcap").exists()
    for f in sp.files:
        assert not read_recording(f).truncated


class _Payload:
    def __init__(self, data: bytes) -> None:
        self._d = data

    def to_bytes(self) -> bytes:
        return self._d


class _FakeSample:
    def __init__(self, data: bytes) -> None:
        self.payload = _Payload(data)


def test_a_full_queue_drops_and_counts_instead_of_blocking() -> None:
    intake = Intake(3)
    cb = intake.callback("tracker/pose")
    for i in range(5):
        cb(_FakeSample(_pose(i)))
    assert intake.received == 5 and intake.dropped == 2 and intake.queue.qsize() == 3


def test_run_log_skips_what_is_not_a_valid_message() -> None:
    samples = {
        "tracker/pose": [(10.0, _pose(0.0)), (10.01, b"junk"), (10.02, _pose(0.01))],
        "follower/status": [(10.0, _status("r", "following"))],
    }
    log = run_log_from_samples(samples, 10.0)
    assert log.pose_t.tolist() == pytest.approx([0.0, 0.02])
    assert log.status_state == ("following",)
    assert log.command_t.size == 0


def test_run_log_of_a_run_keeps_only_its_own_statuses() -> None:
    """A run's file opens on its plan, which can come just before the previous run's last
    (stopped) status: the report of the new run must not count that stop."""
    samples = {
        "follower/status": [
            (10.0, _status("old", "stopped")),
            (10.01, _status("new", "preparing")),
            (10.02, _status("new", "done")),
        ],
    }
    assert run_log_from_samples(samples, 10.0).status_state == ("stopped", "preparing", "done")
    log = run_log_from_samples(samples, 10.0, "new")
    assert log.status_state == ("preparing", "done")
    assert log.status_t.tolist() == pytest.approx([0.01, 0.02])


def test_flipper_report_on_a_bad_file_exits_2_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from shared.cli import main

    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"junk")
    out = tmp_path / "report"
    assert main(["report", str(bad), "--out", str(out)]) == 2
    assert "bad.mcap" in capsys.readouterr().err
    assert not out.exists()
    # a recording without a plan (the recorder was killed before the run began)
    w = RunFileWriter(tmp_path / "noplan.mcap", {"run_id": "x"}, "{}")
    w.close({})
    assert main(["report", str(tmp_path / "noplan.mcap"), "--out", str(out)]) == 2
    assert "no follower/plan" in capsys.readouterr().err
    assert not out.exists()
