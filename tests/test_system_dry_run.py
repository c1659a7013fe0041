"""The bring-up dry run: the whole system on the wire protocols with the servo driver in dry
run (torque off, nothing written): the follower computes and sends commands, the driver logs
what it would write, and nothing moves."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from shared.codec import decode, encode
from shared.demo import wire_env
from shared.messages import ErrorReply, ExecuteReply, ExecuteRequest, FollowerStatus, PlanRequest
from tests.system_harness import (
    Collector,
    raise_if_host_froze,
    rerun_if_host_froze,
    stack,
    wait_for,
)

pytestmark = [pytest.mark.slow, pytest.mark.realtime, pytest.mark.xdist_group("realtime")]


@rerun_if_host_froze
def test_dry_run_moves_nothing(tmp_path: Path) -> None:
    from shared.demo import free_port

    env = wire_env(free_port())
    env["FLIPPER_SERVO_DRIVER__DRY_RUN"] = "true"
    env["FLIPPER_FOLLOWER__PREPARE_TIMEOUT"] = "3"
    sections = {"mapper": {"map": "flat"}, "sim": {"map": "flat"}}
    with stack(sections=sections, env=env, log_dir=tmp_path) as st:
        status = Collector(st.session, st.keys.follower_status)
        try:
            first = wait_for(
                lambda: status.snapshot() and decode(status.snapshot()[-1][1], FollowerStatus),
                5,
                "a status with a pose",
            )
            assert first.position is not None
            x, y = first.position[0], first.position[1]
            req = ExecuteRequest(request=PlanRequest(start=(x, y), goal=(x + 0.3, y)))
            replies = list(
                st.session.get(st.keys.follower_execute, payload=encode(req), timeout=60)
            )
            assert replies and replies[0].ok is not None, (
                decode(replies[0].err.payload.to_bytes(), ErrorReply) if replies else None
            )
            decode(replies[0].ok.payload.to_bytes(), ExecuteReply)

            def ended() -> tuple[float, FollowerStatus] | None:
                t, data = status.snapshot()[-1]
                s = decode(data, FollowerStatus)
                return (t, s) if s.state in ("stopped", "done") else None

            # the flippers never reach configuration 0's angles: nothing moves
            t_end, last = wait_for(ended, 20, "the run to end")
            time.sleep(0.2)
        finally:
            status.close()
        raise_if_host_froze(st.host, t_end, last)
        assert last.state == "stopped" and last.reason, last
        # nothing moves: the flippers never reach configuration 0 (prepare_timeout), or they
        # are there already and the tracks are commanded while the pose stays (pose_frozen)
        assert last.reason.startswith(("prepare_timeout", "servo", "pose_frozen")), last.reason
        assert last.position is not None
        assert abs(last.position[0] - x) < 1e-3 and abs(last.position[1] - y) < 1e-3
    log = (tmp_path / "servo_driver.log").read_text()
    assert "dry run: would send Goal" in log, log[-2000:]
