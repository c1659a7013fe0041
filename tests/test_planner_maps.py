"""The planner service takes a well-formed ``map/inflated`` whose map is unusable as a bad
message (logged and ignored), never as a crash of the service."""

from __future__ import annotations

import numpy as np
import pytest

from services.planner.main import _live_from
from shared.codec import MessageError, encode
from shared.messages import InflatedMapMessage


def _message(heights: np.ndarray) -> bytes:
    return encode(
        InflatedMapMessage(
            heights=np.ascontiguousarray(heights, dtype="<f4").tobytes(),
            shape=heights.shape,
            resolution=0.01,
            origin=(0.0, 0.0),
            epoch="e",
            seq=1,
            source="test",
            sha256="0" * 64,
            radius=0.03,
        )
    )


def test_a_usable_map_is_taken() -> None:
    live = _live_from(_message(np.zeros((8, 9))))
    assert live.inflated.shape == (8, 9) and live.seq == 1


@pytest.mark.parametrize(
    "heights",
    [np.full((8, 8), np.nan), np.full((8, 8), np.inf)],
    ids=["all unknown", "infinite"],
)
def test_an_unusable_map_is_a_message_error(heights: np.ndarray) -> None:
    with pytest.raises(MessageError, match="unusable map"):
        _live_from(_message(heights))
