"""Reading, writing and generating elevation maps (METHOD sections 3, 7 and 8).

Three sources of an :class:`~shared.elevation.ElevationMap`:

- the project's interchange file, an ``.npz`` holding exactly ``heights`` (2-D float, rows = y,
  cols = x), ``resolution`` (scalar, m/cell), ``origin`` ((2,): world x, y of the centre of
  cell (0, 0)) and optionally ``layout`` (the string ``"rows=y,cols=x"``; always written):
  :func:`save_npz`, :func:`load_npz`;
- the authors' PNG maps (``../shared/data/star-center-maps``, see that folder's README):
  :func:`load_authors_png`;
- built-in scenarios generated in code (``step``, ``step:angle=20``, ``stairs:rise=0.05`` ...):
  :func:`parse_scenario`, :func:`make_scenario`.

:func:`load_map` turns the CLI's MAP argument into a map. Every problem is a
:class:`~shared.elevation.MapError` whose message says what is wrong (and with which file).

Scenario geometry decisions (METHOD section 7 leaves these open):

- The obstacle frame is fixed: the robot starts at (0, 0) facing +x; the given start and goal
  only set the grid's extent. The block's local frame has ``u`` ahead (0 at the front face,
  ``depth`` at the back) and ``v`` to the left (-size/2 right edge .. +size/2 left edge); it is
  rotated counter-clockwise (seen from above) by ``angle`` about the front face's centre
  (``distance``, 0), which brings the block's left side nearer.
- A cell belongs to the obstacle when its centre lies in the rotated rectangle, taken half-open
  (``0 <= u < depth``, ``-size/2 <= v < size/2``, to 1e-9 m), so an unrotated block aligned with
  the grid has exactly ``size / resolution`` cells a side, like the authors' maps.
- ``stairs``: ``steps`` risers of ``rise`` up, a landing ``run`` deep at ``steps * rise``,
  ``steps`` risers down, every tread ``run`` deep: ``2 * steps - 1`` treads, e.g. heights
  1, 2, 3, 2, 1 times ``rise`` for 3 steps.
- The grid's cell centres reach at least 0.5 m beyond the start, the goal and the obstacle's
  corners on every side; cell centres are integer multiples of the resolution, so (0, 0) is a
  cell centre. Heights outside the obstacle are 0.
"""

from __future__ import annotations

import math
import numbers
import os
import re
import secrets
import zipfile
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType

import numpy as np
from numpy.typing import ArrayLike, NDArray

from shared.elevation import LAYOUT, ElevationMap, FloatArray, MapError

__all__ = [
    "AUTHORS_RESOLUTION",
    "DEFAULT_GOAL",
    "DEFAULT_RESOLUTION",
    "DEFAULT_START",
    "SCENARIO_DEFAULTS",
    "authors_pixel_to_world",
    "authors_run_end",
    "format_scenario",
    "load_authors_png",
    "load_map",
    "load_npz",
    "make_scenario",
    "parse_scenario",
    "save_npz",
    "shared_data_dir",
]

PathLike = str | os.PathLike[str]

# ---------------------------------------------------------------------------------------------
# shared data folder


def shared_data_dir() -> Path:
    """The shared data folder (``../shared/data`` beside the checkout).

    ``FLIPPER_SHARED_DATA`` overrides it. The folder may be absent; callers check.
    """
    override = os.environ.get("FLIPPER_SHARED_DATA")
    if override:
        return Path(override).expanduser()
    return Path(__file__).resolve().parents[2] / "shared" / "data"


# ---------------------------------------------------------------------------------------------
# the .npz interchange format

_NPZ_REQUIRED = ("heights", "resolution", "origin")
_NPZ_OPTIONAL = ("layout",)
_NUMERIC_KINDS = "fiu"  # float, signed and unsigned integer (not bool, complex, strings)


def save_npz(emap: ElevationMap, path: PathLike) -> None:
    """Write ``emap`` to ``path`` in the interchange format, atomically.

    The arrays go to a temporary file in the same folder, which then replaces ``path``
    (``os.replace``), so a reader never sees a half-written map.
    """
    target = Path(path)
    tmp = target.parent / f".{target.name}.{secrets.token_hex(6)}.tmp"
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        with os.fdopen(fd, "wb") as f:
            np.savez(
                f,
                heights=np.asarray(emap.heights, dtype=np.float64),
                resolution=np.float64(emap.resolution),
                origin=np.asarray(emap.origin, dtype=np.float64),
                layout=np.str_(LAYOUT),
            )
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise MapError(f"{target}: cannot write the map: {exc}") from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def load_npz(path: PathLike) -> ElevationMap:
    """Read a map in the interchange format (``allow_pickle=False``); ``source`` is the path."""
    p = Path(path)
    _require_file(p)
    arrays = _read_npz_arrays(p)
    names = set(arrays)
    missing = [k for k in _NPZ_REQUIRED if k not in names]
    if missing:
        raise MapError(f"{p}: missing array(s) {', '.join(missing)} (has: {_names(names)})")
    extra = sorted(names - set(_NPZ_REQUIRED) - set(_NPZ_OPTIONAL))
    if extra:
        raise MapError(
            f"{p}: unexpected array(s) {', '.join(extra)}; the format holds exactly "
            f"heights, resolution, origin and optionally layout"
        )
    heights = _npz_heights(p, arrays["heights"])
    resolution = _npz_resolution(p, arrays["resolution"])
    origin = _npz_origin(p, arrays["origin"])
    if "layout" in arrays:
        _npz_layout(p, arrays["layout"])
    try:
        return ElevationMap(heights, resolution, origin, source=str(p))
    except MapError as exc:
        raise MapError(f"{p}: {exc}") from exc


def _require_file(p: Path) -> None:
    """MapError unless ``p`` is an existing regular file."""
    if not p.exists():
        raise MapError(f"{p}: no such file")
    if not p.is_file():
        raise MapError(f"{p}: not a regular file")


def _names(names: set[str]) -> str:
    return ", ".join(sorted(names)) or "nothing"


def _read_npz_arrays(p: Path) -> dict[str, NDArray[np.generic]]:
    """Every array of the archive ``p``; MapError when it is not a readable npz."""
    try:
        with p.open("rb") as f:
            magic = f.read(6)
    except OSError as exc:
        raise MapError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    if magic.startswith(b"\x93NUMPY"):
        raise MapError(f"{p}: not an npz archive (a single .npy array; an .npz holds named ones)")
    if not magic.startswith(b"PK"):
        raise MapError(f"{p}: not an npz archive (an .npz is numpy's zip of named arrays)")
    try:
        loaded = np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise MapError(f"{p}: not an npz archive (corrupt or another format: {exc})") from exc
    if not isinstance(loaded, np.lib.npyio.NpzFile):
        raise MapError(f"{p}: not an npz archive (a single .npy array?)")
    try:
        with loaded:
            arrays = {name: loaded[name] for name in loaded.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise MapError(f"{p}: corrupt npz archive or an unreadable array: {exc}") from exc
    for name, value in arrays.items():
        if not isinstance(value, np.ndarray):
            raise MapError(f"{p}: member {name!r} is not a numpy array")
    return arrays


def _npz_heights(p: Path, a: NDArray[np.generic]) -> FloatArray:
    if a.ndim != 2:
        raise MapError(f"{p}: heights must be 2-D (rows=y, cols=x), got shape {a.shape}")
    if a.dtype.kind not in _NUMERIC_KINDS:
        raise MapError(f"{p}: heights must be float (or integer) numbers, got dtype {a.dtype}")
    return np.asarray(a, dtype=np.float64)


def _npz_resolution(p: Path, a: NDArray[np.generic]) -> float:
    if a.ndim != 0 or a.dtype.kind not in _NUMERIC_KINDS:
        raise MapError(
            f"{p}: resolution must be a numeric scalar (m/cell), got shape {a.shape} "
            f"dtype {a.dtype}"
        )
    res = float(a)
    if not math.isfinite(res) or res <= 0.0:
        raise MapError(f"{p}: resolution must be a positive finite number of metres, got {res}")
    return res


def _npz_origin(p: Path, a: NDArray[np.generic]) -> tuple[float, float]:
    if a.shape != (2,) or a.dtype.kind not in _NUMERIC_KINDS:
        raise MapError(
            f"{p}: origin must be two numbers (x, y) of shape (2,), got shape {a.shape} "
            f"dtype {a.dtype}"
        )
    org = a.astype(np.float64)
    if not np.isfinite(org).all():
        raise MapError(f"{p}: origin must be two finite numbers, got {org.tolist()}")
    return (float(org[0]), float(org[1]))


def _npz_layout(p: Path, a: NDArray[np.generic]) -> None:
    value: str | None = None
    if a.ndim == 0 and a.dtype.kind == "U":
        value = str(a)
    elif a.ndim == 0 and a.dtype.kind == "S":
        value = a.item().decode("ascii", errors="replace")
    if value != LAYOUT:
        shown = repr(value) if value is not None else f"shape {a.shape} dtype {a.dtype}"
        raise MapError(f"{p}: layout must be the string {LAYOUT!r}, got {shown}")


# ---------------------------------------------------------------------------------------------
# the authors' PNG maps

AUTHORS_RESOLUTION = 0.003
"""Metres per pixel of the authors' maps."""

_AUTHORS_CENTRE_COL = 399  # the robot's start column (y = 0)
_STEP_HEIGHT = 0.095
_RAMP_LOW, _RAMP_HIGH = 0.02, 0.179
_RAMP_V_LOW, _RAMP_V_HIGH = 30, 100


def _authors_kind(stem: str) -> str:
    """``"step"`` or ``"ramp"`` (the pixel coding) for a map name; MapError otherwise."""
    if stem.startswith("step_"):
        return "step"
    if stem.startswith(("ramp_", "iramp_")) or stem == "con_ramp":
        return "ramp"
    raise MapError(
        f"{stem!r} is not one of the authors' map names "
        f"(step_*, ramp_*, iramp_*, con_ramp): the pixel coding is unknown"
    )


def _authors_rows(stem: str) -> tuple[int, int, int]:
    """(image rows, start row, run-end row) of the authors' map ``stem``."""
    _authors_kind(stem)
    return (2000, 1179, 160) if stem == "con_ramp" else (800, 579, 350)


def authors_run_end(stem: str) -> float:
    """Distance (m) ahead of the start at which a run on the authors' map ``stem`` ends.

    0.687 m ((579 - 350) * 0.003), ``con_ramp`` 3.057 m ((1179 - 160) * 0.003).
    """
    _, start_row, end_row = _authors_rows(stem)
    return (start_row - end_row) * AUTHORS_RESOLUTION


def authors_pixel_to_world(
    stem: str, row: ArrayLike, col: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """World (x, y) of pixel (row, col) of the authors' map ``stem`` (data README).

    x = (start_row - row) * 0.003, y = (399 - col) * 0.003.
    """
    _, start_row, _ = _authors_rows(stem)
    x = (start_row - np.asarray(row, dtype=np.float64)) * AUTHORS_RESOLUTION
    y = (_AUTHORS_CENTRE_COL - np.asarray(col, dtype=np.float64)) * AUTHORS_RESOLUTION
    return x, y


def _authors_table(kind: str) -> FloatArray:
    """Height (m) of each 8-bit pixel value; NaN for values outside the coding."""
    table = np.full(256, np.nan)
    table[0] = 0.0
    if kind == "step":
        table[100] = _STEP_HEIGHT
    else:
        values = np.arange(_RAMP_V_LOW, _RAMP_V_HIGH + 1)
        frac = (values - _RAMP_V_LOW) / (_RAMP_V_HIGH - _RAMP_V_LOW)
        table[values] = _RAMP_LOW + frac * (_RAMP_HIGH - _RAMP_LOW)
    return table


def _grey8(p: Path) -> NDArray[np.uint8]:
    """The 8-bit grey pixels of the PNG ``p`` (colour only when trivially grey)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(p) as im:
            if im.format != "PNG":
                raise MapError(f"{p}: not a PNG image (format {im.format})")
            mode = im.mode
            if mode == "L":
                return np.array(im, dtype=np.uint8)
            if mode not in ("LA", "P", "PA", "RGB", "RGBA"):
                raise MapError(f"{p}: expected an 8-bit grey PNG, got mode {mode}")
            rgba = np.array(im.convert("RGBA"), dtype=np.uint8)
    except MapError:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise MapError(f"{p}: not a readable PNG image: {exc}") from exc
    except Image.DecompressionBombError as exc:
        raise MapError(f"{p}: image too large: {exc}") from exc
    grey = rgba[..., 0]
    if not (np.array_equal(grey, rgba[..., 1]) and np.array_equal(grey, rgba[..., 2])):
        raise MapError(f"{p}: expected an 8-bit grey PNG, got colour pixels (mode {mode})")
    if (rgba[..., 3] != 255).any():
        raise MapError(f"{p}: expected an opaque grey PNG, got transparent pixels (mode {mode})")
    return grey


def load_authors_png(path: PathLike) -> ElevationMap:
    """Read one of the authors' maps with the data README's coding and world mapping.

    0.003 m/pixel; pixel (row, col) is world x = (start_row - row) * 0.003,
    y = (399 - col) * 0.003 (start_row 579, ``con_ramp`` 1179): ``heights = h[::-1, ::-1].T``
    with origin (-0.66, -1.2) (``con_ramp`` (-2.46, -1.2)). The coding follows the name:
    ``step_*`` 0 -> 0 m, 100 -> 0.095 m; ``ramp_*``, ``iramp_*``, ``con_ramp`` 0 -> 0 m and
    30..100 -> 0.02..0.179 m linearly. Other names, sizes or pixel values are a MapError.
    """
    p = Path(path)
    _require_file(p)
    if p.suffix.lower() != ".png":
        raise MapError(f"{p}: the authors' maps are .png files")
    try:
        kind = _authors_kind(p.stem)
    except MapError as exc:
        raise MapError(f"{p}: {exc}") from exc
    n_rows, start_row, _ = _authors_rows(p.stem)
    pixels = _grey8(p)
    expected = (n_rows, 2 * (_AUTHORS_CENTRE_COL + 1))
    if pixels.shape != expected:
        raise MapError(
            f"{p}: expected {expected[0]} rows x {expected[1]} columns for this map, "
            f"got {pixels.shape[0]} x {pixels.shape[1]}"
        )
    table = _authors_table(kind)
    decoded = table[pixels]
    bad = np.isnan(decoded)
    if bad.any():
        values = np.unique(pixels[bad]).tolist()
        shown = ", ".join(str(v) for v in values[:10]) + (" ..." if len(values) > 10 else "")
        allowed = "0, 100" if kind == "step" else "0, 30..100"
        raise MapError(
            f"{p}: {int(bad.sum())} pixel(s) with value(s) {shown} outside the {kind} coding "
            f"(allowed: {allowed})"
        )
    heights = decoded[::-1, ::-1].T
    origin_x, origin_y = authors_pixel_to_world(p.stem, n_rows - 1, pixels.shape[1] - 1)
    return ElevationMap(heights, AUTHORS_RESOLUTION, (float(origin_x), float(origin_y)), str(p))


# ---------------------------------------------------------------------------------------------
# built-in scenarios

DEFAULT_START = (0.0, 0.0)
DEFAULT_GOAL = (1.5, 0.0)
DEFAULT_RESOLUTION = 0.005
_MARGIN = 0.5  # m of grid beyond the start, the goal and the obstacle on every side
_TOL = 1e-9
_MAX_CELLS = 25_000_000

_BLOCK = {"angle": 0.0, "distance": 0.54, "size": 0.6}
SCENARIO_DEFAULTS: Mapping[str, Mapping[str, float]] = MappingProxyType(
    {
        "flat": MappingProxyType({}),
        "step": MappingProxyType({"angle": 0.0, "height": 0.095, "distance": 0.54, "size": 0.6}),
        "ramp": MappingProxyType({**_BLOCK, "high": 0.179, "low": 0.02}),
        "iramp": MappingProxyType({**_BLOCK, "high": 0.179, "low": 0.02}),
        "stairs": MappingProxyType({"rise": 0.05, "run": 0.2, "steps": 3.0, **_BLOCK}),
    }
)
"""Each scenario's parameters and defaults (METHOD section 8); all also take ``resolution``."""

_POSITIVE = ("height", "size", "rise", "run", "resolution")
MIN_SCENARIO_RESOLUTION = 1e-4  # m: a scenario's finest grid (0.1 mm; 5 mm is the default)
_NON_NEGATIVE = ("distance", "low")
_SPEC_NAME = re.compile(r"[a-z_][a-z0-9_]*\Z")


def _known_params(name: str) -> list[str]:
    return [*SCENARIO_DEFAULTS[name], "resolution"]


def _check_name(name: str) -> None:
    if name not in SCENARIO_DEFAULTS:
        raise MapError(
            f"unknown scenario {name!r}; known scenarios: {', '.join(SCENARIO_DEFAULTS)}"
        )


def _check_params(name: str, params: Mapping[str, float]) -> None:
    """MapError for an unknown scenario, parameter or a bad value."""
    _check_name(name)
    known = _known_params(name)
    for key, value in params.items():
        if key not in known:
            raise MapError(
                f"unknown parameter {key!r} for scenario {name!r}; known: {', '.join(known)}"
            )
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise MapError(f"{name}: {key} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise MapError(f"{name}: {key} must be a finite number, got {value!r}")
        if key in _POSITIVE and value <= 0:
            raise MapError(f"{name}: {key} must be > 0, got {value:g}")
        if key == "resolution" and value < MIN_SCENARIO_RESOLUTION:
            raise MapError(
                f"{name}: resolution {value:g} m is finer than {MIN_SCENARIO_RESOLUTION:g} m"
            )
        if key in _NON_NEGATIVE and value < 0:
            raise MapError(f"{name}: {key} must be >= 0, got {value:g}")
        if key == "steps" and (value < 1 or value != int(value)):
            raise MapError(f"{name}: steps must be a positive integer, got {value:g}")
    merged = {**SCENARIO_DEFAULTS[name], **params}
    if "high" in merged and merged["high"] < merged["low"]:
        raise MapError(
            f"{name}: high ({merged['high']:g}) must be >= low ({merged['low']:g}); "
            f"use {'iramp' if name == 'ramp' else 'ramp'} for the other slope"
        )


def _parse_value(spec: str, key: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise MapError(f"scenario {spec!r}: {key}={text!r} is not a number") from None
    if not math.isfinite(value):
        raise MapError(f"scenario {spec!r}: {key}={text!r} is not a finite number")
    return value


def parse_scenario(spec: str) -> tuple[str, dict[str, float]]:
    """Split a scenario spec ``name[:key=value,...]`` into its name and given parameters.

    Only the parameters written in ``spec`` are returned (defaults are applied by
    :func:`make_scenario`). Syntax errors, unknown names or parameters and bad values are a
    MapError.
    """
    text = spec.strip()
    name, sep, rest = text.partition(":")
    name = name.strip()
    if not name:
        raise MapError(f"scenario {spec!r}: missing the scenario name (e.g. 'step:angle=20')")
    if not _SPEC_NAME.match(name):
        raise MapError(f"scenario {spec!r}: malformed scenario name {name!r}")
    _check_name(name)
    params: dict[str, float] = {}
    if sep:
        if not rest.strip():
            raise MapError(f"scenario {spec!r}: nothing after ':' (expected key=value,...)")
        for item in rest.split(","):
            key, eq, value = (s.strip() for s in item.partition("="))
            if not eq or not key or not value or "=" in value:
                raise MapError(
                    f"scenario {spec!r}: malformed parameter {item.strip()!r} (expected key=value)"
                )
            if key in params:
                raise MapError(f"scenario {spec!r}: parameter {key!r} given twice")
            params[key] = _parse_value(spec, key, value)
    _check_params(name, params)
    return name, params


def _format_number(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else repr(float(value))


def format_scenario(name: str, params: Mapping[str, float]) -> str:
    """The normalised spec of a scenario, e.g. ``"step:angle=20"`` (parameters in the
    scenario's own order, values without a trailing ``.0``)."""
    order = _known_params(name) if name in SCENARIO_DEFAULTS else sorted(params)
    items = [f"{k}={_format_number(params[k])}" for k in order if k in params]
    return name + (":" + ",".join(items) if items else "")


def _point(label: str, value: tuple[float, float]) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in value)
    except (TypeError, ValueError):
        raise MapError(f"{label} must be two numbers (x, y), got {value!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise MapError(f"{label} must be two finite numbers (x, y), got {value!r}")
    return (x, y)


def _footprint(name: str, p: Mapping[str, float]) -> tuple[float, float]:
    """(depth along u, width along v) of the scenario's obstacle."""
    if name == "stairs":
        return ((2 * int(p["steps"]) - 1) * p["run"], p["size"])
    return (p["size"], p["size"])


def _corners(name: str, p: Mapping[str, float]) -> FloatArray:
    """World (x, y) of the obstacle's four corners, shape (4, 2); empty for ``flat``."""
    if name == "flat":
        return np.zeros((0, 2))
    depth, width = _footprint(name, p)
    u = np.array([0.0, 0.0, depth, depth])
    v = np.array([-0.5, 0.5, 0.5, -0.5]) * width
    a = math.radians(p["angle"])
    x = p["distance"] + u * math.cos(a) - v * math.sin(a)
    y = u * math.sin(a) + v * math.cos(a)
    return np.stack([x, y], axis=1)


def _axis_range(lo: float, hi: float, res: float) -> tuple[int, int]:
    """The first and last cell index (multiples of ``res``) of an axis from <= lo - margin
    to >= hi + margin."""
    return math.floor((lo - _MARGIN) / res + _TOL), math.ceil((hi + _MARGIN) / res - _TOL)


def _axis(k0: int, k1: int, res: float) -> FloatArray:
    """Cell-centre coordinates of the cells k0..k1 (:func:`_axis_range`)."""
    return np.arange(k0, k1 + 1, dtype=np.float64) * res


def _obstacle_heights(
    name: str, p: Mapping[str, float], x: FloatArray, y: FloatArray
) -> FloatArray:
    """Heights of the scenario at world points (x, y): the obstacle's top inside it, else 0."""
    a = math.radians(p["angle"])
    dx = x - p["distance"]
    u = dx * math.cos(a) + y * math.sin(a)
    v = -dx * math.sin(a) + y * math.cos(a)
    depth, width = _footprint(name, p)
    inside = (u >= -_TOL) & (u < depth - _TOL) & (v >= -width / 2 - _TOL) & (v < width / 2 - _TOL)
    if name == "step":
        top = np.full_like(u, p["height"])
    elif name in ("ramp", "iramp"):
        toward_high = (width / 2 - v) / width if name == "ramp" else (v + width / 2) / width
        top = p["low"] + (p["high"] - p["low"]) * toward_high
    else:
        n = int(p["steps"])
        tread = np.clip(np.floor(u / p["run"] + _TOL), 0, 2 * n - 2)
        top = p["rise"] * (n - np.abs(tread - (n - 1)))
    return np.where(inside, top, 0.0)


def make_scenario(
    name: str,
    params: Mapping[str, float] | None = None,
    start: tuple[float, float] = DEFAULT_START,
    goal: tuple[float, float] = DEFAULT_GOAL,
    resolution: float = DEFAULT_RESOLUTION,
) -> ElevationMap:
    """Generate a built-in scenario map (see the module docstring for the geometry).

    ``params`` override the scenario's defaults (:data:`SCENARIO_DEFAULTS`); a ``resolution``
    among them overrides the ``resolution`` argument. ``start`` and ``goal`` only set the grid's
    extent. ``source`` is the normalised spec of the given parameters (and of a non-default
    ``resolution`` argument).
    """
    given = dict(params or {})
    _check_params(name, given)
    given = {k: float(v) for k, v in given.items()}
    if "resolution" not in given and resolution != DEFAULT_RESOLUTION:
        given["resolution"] = resolution
    p = {**SCENARIO_DEFAULTS[name], "resolution": DEFAULT_RESOLUTION, **given}
    _check_params(name, p)
    res = p["resolution"]
    pts = np.vstack([_point("start", start), _point("goal", goal), _corners(name, p)])
    kx = _axis_range(float(pts[:, 0].min()), float(pts[:, 0].max()), res)
    ky = _axis_range(float(pts[:, 1].min()), float(pts[:, 1].max()), res)
    cols, rows = kx[1] - kx[0] + 1, ky[1] - ky[0] + 1
    if cols * rows > _MAX_CELLS:  # checked before anything of that size is made
        raise MapError(
            f"{name}: a {rows} x {cols} grid is too large (over {_MAX_CELLS} cells); "
            f"use a coarser resolution"
        )
    xs, ys = _axis(*kx, res), _axis(*ky, res)
    x, y = np.meshgrid(xs, ys)  # rows = y, cols = x
    heights = np.zeros_like(x) if name == "flat" else _obstacle_heights(name, p, x, y)
    return ElevationMap(heights, res, (float(xs[0]), float(ys[0])), format_scenario(name, given))


# ---------------------------------------------------------------------------------------------
# the CLI's MAP argument


def _path_like(spec: str) -> bool:
    """A path rather than a scenario: a separator, a map file's suffix, or an existing file
    whose name has a suffix (a scenario's name has none)."""
    seps = {os.sep, "/"} | ({os.altsep} if os.altsep else set())
    if any(s in spec for s in seps) or spec.lower().endswith((".npz", ".png")):
        return True
    try:
        return "." in spec and ":" not in spec and Path(spec).is_file()
    except OSError:  # a name too long for a path: not one
        return False


def load_map(
    spec: str, start: tuple[float, float] = DEFAULT_START, goal: tuple[float, float] = DEFAULT_GOAL
) -> ElevationMap:
    """The map named by the CLI's MAP argument.

    An existing ``.npz`` file -> :func:`load_npz`; an existing ``.png`` -> :func:`load_authors_png`;
    another path-like string (with a path separator, ending in .npz/.png, or an existing file
    whose name has a suffix) -> MapError;
    anything else is a scenario spec, generated over the extent of ``start`` and ``goal``.
    ``source`` is the path as given, or the normalised scenario spec.
    """
    if _path_like(spec):
        p = Path(spec)
        if not p.exists():
            raise MapError(f"{spec}: no such file")
        suffix = p.suffix.lower()
        if suffix == ".npz":
            emap = load_npz(p)
        elif suffix == ".png":
            emap = load_authors_png(p)
        else:
            raise MapError(f"{spec}: unsupported map file (expected a .npz or the authors' .png)")
        return ElevationMap(emap.heights, emap.resolution, emap.origin, source=spec)
    name, params = parse_scenario(spec)
    return make_scenario(name, params, start=start, goal=goal)
