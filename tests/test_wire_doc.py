"""The wire contract page is generated from the models, and each message round-trips."""

from __future__ import annotations

import msgpack
import pytest

from shared.codec import MessageError, decode, encode, encode_map
from shared.messages import FollowerStatus, Pose, ServoCommand
from shared.wire_doc import DOC, generate


def test_committed_page_is_generated() -> None:
    assert DOC.read_text(encoding="utf-8") == generate(), (
        "docs/wire-contract.md is stale: run python -m shared.wire_doc"
    )


def test_pose_round_trip_and_wire_names() -> None:
    p = Pose(position=(1.0, 2.0, 3.0), orientation=(0.0, 0.0, 0.0, 1.0), source_stamp=7.0)
    raw = msgpack.unpackb(encode(p))
    assert raw["schema"] == "flipper.pose/1" and "schema_" not in raw
    assert set(raw) >= {"stamp", "position", "orientation", "frame", "source_stamp", "valid"}
    assert decode(encode(p), Pose) == p


@pytest.mark.parametrize(
    "payload, words",
    [
        (b"\xc1", "not msgpack"),
        (encode_map([1, 2]), "not a msgpack map"),  # type: ignore[arg-type]
        (encode_map({"schema": "flipper.pose/2"}), "schema"),
        (encode_map({"schema": "flipper.servo_command/1", "track_left": 0.1}), "track_right"),
        (
            encode_map(
                {
                    "schema": "flipper.servo_command/1",
                    "track_left": float("nan"),
                    "track_right": 0,
                    "alpha_l": 0,
                    "alpha_r": 0,
                    "beta_l": 0,
                    "beta_r": 0,
                }
            ),
            "finite",
        ),
    ],
)
def test_bad_payloads_say_why(payload: bytes, words: str) -> None:
    with pytest.raises(MessageError, match=words):
        decode(payload, ServoCommand)


def test_extra_fields_are_kept() -> None:
    st = FollowerStatus(state="idle", target_index=0, progress=0.0)
    raw = msgpack.unpackb(encode(st))
    raw["future_field"] = 1
    assert decode(msgpack.packb(raw), FollowerStatus).model_extra == {"future_field": 1}
