"""The planner service over Zenoh, from a plain client: real processes on a free port."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from shared.codec import decode, encode, encode_map
from shared.map_wire import map_from_message
from shared.messages import ErrorReply, InflatedMapMessage, MapMessage, PlanReply, PlanRequest
from shared.robot import RobotModel
from tests.independent_check import validate_plan
from tests.system_harness import stack

pytestmark = [pytest.mark.slow, pytest.mark.realtime, pytest.mark.xdist_group("realtime")]

SCENARIO = "step:angle=20"


def _get(session, key, payload, timeout=120.0):  # type: ignore[no-untyped-def]
    replies = list(session.get(key, payload=payload, timeout=timeout))
    assert len(replies) == 1, f"{len(replies)} replies on {key}"
    return replies[0]


def _error(reply) -> ErrorReply:  # type: ignore[no-untyped-def]
    assert reply.err is not None, "expected an error reply"
    return decode(reply.err.payload.to_bytes(), ErrorReply)


def test_plan_query_and_bad_payloads() -> None:
    with stack(("router", "mapper", "planner"), sections={"mapper": {"map": SCENARIO}}) as st:
        k = st.keys
        # the served maps, as any client sees them
        emsg = decode(_get(st.session, k.map_elevation, None, 10).ok.payload.to_bytes(), MapMessage)
        imsg = decode(
            _get(st.session, k.map_inflated, None, 10).ok.payload.to_bytes(), InflatedMapMessage
        )
        assert (emsg.epoch, emsg.seq) == (imsg.epoch, imsg.seq)
        assert imsg.radius == RobotModel().geometry.wheel_radius
        emap = map_from_message(emsg)
        assert emap.sha256() == emsg.sha256

        req = PlanRequest(start=(0.0, 0.0), goal=(1.0, 0.0))
        reply = _get(st.session, k.plan, encode(req))
        assert reply.ok is not None, _error(reply)
        plan = decode(reply.ok.payload.to_bytes(), PlanReply)
        assert (plan.map_epoch, plan.map_seq) == (emsg.epoch, emsg.seq)
        assert plan.planning_time > 0
        doc = plan.plan_document()
        assert doc["map"]["sha256"] == emsg.sha256
        # clearance (and the other per-configuration checks) by the independent validator,
        # on the map the mapper serves
        assert validate_plan(doc, emap, RobotModel()) == []
        last = doc["configurations"][-1]
        assert last["s"] == pytest.approx(1.0, abs=1e-6)

        bad = {
            "not msgpack": (b"\xc1\xc1", "bad_request"),
            "missing fields": (encode_map({"schema": "flipper.plan_request/1"}), "bad_request"),
            "wrong schema": (encode_map({"schema": "flipper.pose/1"}), "bad_request"),
            "NaN start": (
                msgpack.packb(
                    {
                        "schema": "flipper.plan_request/1",
                        "start": [math.nan, 0.0],
                        "goal": [1.0, 0.0],
                    }
                ),
                "bad_request",
            ),
            "start outside": (
                encode(PlanRequest(start=(50.0, 0.0), goal=(1.0, 0.0))),
                "outside_map",
            ),
            "goal outside": (
                encode(PlanRequest(start=(0.0, 0.0), goal=(0.0, 40.0))),
                "outside_map",
            ),
            "empty": (None, "bad_request"),
        }
        for what, (payload, code) in bad.items():
            err = _error(_get(st.session, k.plan, payload, 10))
            assert err.error == code, f"{what}: {err}"
            assert err.message, what
        # a wall in the way: no_path with where and which check
        # (the planner keeps serving after all of the above)
        reply = _get(st.session, k.plan, encode(PlanRequest(start=(0.0, 0.0), goal=(0.3, 0.0))))
        assert reply.ok is not None
        assert st.alive("planner") and st.launcher.dead() == []
        assert "Traceback" not in st.output.text()


def test_no_path_and_robot_mismatch(tmp_path) -> None:  # type: ignore[no-untyped-def]
    # a 0.4 m wall: no path; the error says where and which check
    wall = tmp_path / "wall.npz"
    from shared.elevation import ElevationMap
    from shared.maps import save_npz

    h = np.zeros((80, 200))
    h[:, 100:110] = 0.4
    save_npz(ElevationMap(h, 0.01, (-0.5, -0.4)), wall)
    robot_file = tmp_path / "bigwheel.toml"
    robot_file.write_text('name = "big"\n[geometry]\nwheel_radius = 0.05\n', encoding="utf-8")
    with stack(
        ("router", "mapper", "planner"),
        sections={"mapper": {"map": str(wall)}},
        env={"FLIPPER_PLANNER__ROBOT": str(robot_file)},
    ) as st:
        err = _error(
            _get(st.session, st.keys.plan, encode(PlanRequest(start=(0, 0), goal=(1.2, 0))))
        )
        assert err.error == "robot_mismatch", err
    with stack(("router", "mapper", "planner"), sections={"mapper": {"map": str(wall)}}) as st:
        err = _error(
            _get(st.session, st.keys.plan, encode(PlanRequest(start=(0, 0), goal=(1.2, 0))))
        )
        assert err.error == "no_path", err
        assert err.check and err.x is not None and err.position is not None
        assert 0.2 < err.x < 0.6, err
