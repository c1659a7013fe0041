"""Elevation maps on the wire: ElevationMap <-> map messages, and map patches.

- :func:`map_message` / :func:`inflated_message`: an ElevationMap (and its inflation) as the
  ``map/elevation`` / ``map/inflated`` messages (heights float32 little-endian, row-major).
- :func:`map_from_message`: a received map message as an ElevationMap.
- :func:`patch_window`: where a ``map/patch`` lies on the map's grid, or :class:`PatchError`
  saying why it does not (off-grid origin, outside the map, +-inf heights).
"""

from __future__ import annotations

import numpy as np

from shared.elevation import ElevationMap
from shared.messages import InflatedMapMessage, MapMessage, MapPatch

__all__ = [
    "PatchError",
    "inflated_message",
    "map_from_message",
    "map_message",
    "patch_heights",
    "patch_window",
]

GRID_TOLERANCE = 1e-6
"""How far (in cells) a patch origin may lie from a cell centre and still be on the grid."""


class PatchError(ValueError):
    """A map patch that does not fit the map; the message says why."""


def _f32(heights: np.ndarray) -> bytes:
    return np.ascontiguousarray(heights, dtype="<f4").tobytes()


def map_message(
    emap: ElevationMap, *, epoch: str, seq: int, sha256: str | None = None
) -> MapMessage:
    """``map/elevation`` of ``emap``."""
    return MapMessage(
        heights=_f32(emap.heights),
        shape=emap.shape,
        resolution=emap.resolution,
        origin=emap.origin,
        epoch=epoch,
        seq=seq,
        source=emap.source,
        sha256=sha256 if sha256 is not None else emap.sha256(),
    )


def inflated_message(
    inflated: ElevationMap, *, radius: float, epoch: str, seq: int, sha256: str
) -> InflatedMapMessage:
    """``map/inflated``; ``sha256`` is the *raw* elevation map's identity."""
    return InflatedMapMessage(
        heights=_f32(inflated.heights),
        shape=inflated.shape,
        resolution=inflated.resolution,
        origin=inflated.origin,
        epoch=epoch,
        seq=seq,
        source=inflated.source,
        sha256=sha256,
        radius=radius,
    )


def map_from_message(msg: MapMessage) -> ElevationMap:
    """The ElevationMap of a map message (heights as float64; NaN stays NaN)."""
    return ElevationMap(msg.array(), msg.resolution, msg.origin, source=msg.source)


def patch_window(emap: ElevationMap, patch: MapPatch) -> tuple[slice, slice]:
    """(rows, cols) of the map covered by ``patch``; PatchError when it is not on the grid."""
    res = emap.resolution
    fc = (patch.origin[0] - emap.origin[0]) / res
    fr = (patch.origin[1] - emap.origin[1]) / res
    c0, r0 = round(fc), round(fr)
    if abs(fc - c0) > GRID_TOLERANCE or abs(fr - r0) > GRID_TOLERANCE:
        raise PatchError(
            f"patch origin ({patch.origin[0]:g}, {patch.origin[1]:g}) is not a cell centre of the "
            f"map's grid (origin {emap.origin}, {res:g} m cells)"
        )
    rows, cols = patch.shape
    n, m = emap.shape
    if r0 < 0 or c0 < 0 or r0 + rows > n or c0 + cols > m:
        raise PatchError(
            f"patch rows {r0}..{r0 + rows - 1}, cols {c0}..{c0 + cols - 1} lie outside the map "
            f"(rows 0..{n - 1}, cols 0..{m - 1})"
        )
    return slice(r0, r0 + rows), slice(c0, c0 + cols)


def patch_heights(patch: MapPatch) -> np.ndarray:
    """The patch heights (rows, cols) float64; PatchError for +-inf (NaN marks unknown)."""
    h = patch.array()
    if np.any(np.isinf(h)):
        raise PatchError("patch heights must be finite or NaN (unknown), not infinite")
    return h
