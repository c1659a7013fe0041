"""The elevation-map grid type shared by every part of the system.

Layout (METHOD section 3): ``heights[row, col]`` with x growing with ``col`` and y growing
with ``row`` (row-major, "rows=y,cols=x"); ``origin`` is the world (x, y) of the *centre* of
cell (0, 0); ``resolution`` is metres per cell; NaN marks an unknown cell.
Between cell centres a height is sampled from the nearest cell.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

LAYOUT = "rows=y,cols=x"

FloatArray = NDArray[np.float64]


class MapError(ValueError):
    """A map (file, array or message) that cannot be used, with a message naming why."""


def heights_sha256(heights: NDArray[np.floating]) -> str:
    """Identity of a map: sha256 of its heights as float32 little-endian, row-major,
    NaN written as the canonical quiet NaN 0x7FC00000 (METHOD section 3)."""
    h32 = np.ascontiguousarray(heights, dtype="<f4").copy()
    bits = h32.view("<u4")
    bits[np.isnan(h32)] = 0x7FC00000
    return hashlib.sha256(bits.tobytes()).hexdigest()


@dataclass(frozen=True, eq=False)
class ElevationMap:
    """A validated 2.5D elevation grid (see module docstring for the layout).

    ``heights``: (rows, cols) float64, finite or NaN. ``source`` says where it came from.
    """

    heights: FloatArray
    resolution: float
    origin: tuple[float, float]
    source: str = ""
    _sha: list[str] = field(default_factory=list, repr=False, compare=False)

    def __post_init__(self) -> None:
        h = np.asarray(self.heights)
        if h.ndim != 2:
            raise MapError(f"heights must be a 2-D array (rows=y, cols=x), got shape {h.shape}")
        if h.shape[0] < 2 or h.shape[1] < 2:
            raise MapError(f"heights must have at least 2 x 2 cells, got shape {h.shape}")
        if not np.issubdtype(h.dtype, np.floating) and not np.issubdtype(h.dtype, np.integer):
            raise MapError(f"heights must be numeric, got dtype {h.dtype}")
        h = np.array(h, dtype=np.float64, order="C")
        if np.isinf(h).any():
            raise MapError("heights contain infinite values (use NaN for unknown cells)")
        if np.isnan(h).all():
            raise MapError("heights are all NaN: the map holds no known cell")
        res = float(self.resolution)
        if not np.isfinite(res) or res <= 0.0:
            raise MapError(f"resolution must be a positive number of metres, got {self.resolution}")
        org = np.asarray(self.origin, dtype=np.float64).reshape(-1)
        if org.shape != (2,) or not np.isfinite(org).all():
            raise MapError(f"origin must be two finite numbers (x, y), got {self.origin}")
        h.setflags(write=False)
        object.__setattr__(self, "heights", h)
        object.__setattr__(self, "resolution", res)
        object.__setattr__(self, "origin", (float(org[0]), float(org[1])))

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.heights.shape[0]), int(self.heights.shape[1]))

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the cells' outer edges."""
        h2 = 0.5 * self.resolution
        x0, y0 = self.origin
        return (
            x0 - h2,
            x0 + (self.shape[1] - 1) * self.resolution + h2,
            y0 - h2,
            y0 + (self.shape[0] - 1) * self.resolution + h2,
        )

    def sha256(self) -> str:
        if not self._sha:
            self._sha.append(heights_sha256(self.heights))
        return self._sha[0]

    def cell_of(
        self, x: NDArray[np.floating] | float, y: NDArray[np.floating] | float
    ) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """Nearest cell (row, col) of world points; may lie outside the grid."""
        col = np.rint((np.asarray(x, dtype=np.float64) - self.origin[0]) / self.resolution)
        row = np.rint((np.asarray(y, dtype=np.float64) - self.origin[1]) / self.resolution)
        return row.astype(np.intp), col.astype(np.intp)

    def contains(
        self, x: NDArray[np.floating] | float, y: NDArray[np.floating] | float
    ) -> NDArray[np.bool_]:
        """True where the nearest cell of (x, y) is inside the grid."""
        row, col = self.cell_of(x, y)
        return (row >= 0) & (row < self.shape[0]) & (col >= 0) & (col < self.shape[1])

    def with_heights(self, heights: FloatArray, source: str | None = None) -> ElevationMap:
        """Same grid, other heights (e.g. the inflated map)."""
        return ElevationMap(
            heights, self.resolution, self.origin, self.source if source is None else source
        )


def sample_nearest(
    grid: FloatArray,
    resolution: float,
    origin: tuple[float, float],
    x: NDArray[np.floating],
    y: NDArray[np.floating],
) -> FloatArray:
    """Heights of ``grid`` at world points by nearest cell; NaN outside the grid.

    ``x``, ``y``: arrays of one shape S; returns shape S.
    """
    col = np.rint((np.asarray(x) - origin[0]) / resolution)
    row = np.rint((np.asarray(y) - origin[1]) / resolution)
    rows, cols = grid.shape
    inside = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
    ri = np.where(inside, row, 0).astype(np.intp)
    ci = np.where(inside, col, 0).astype(np.intp)
    out = grid[ri, ci]
    return np.where(inside, out, np.nan)
