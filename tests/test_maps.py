"""Tests of shared.maps: the npz format, the authors' PNG maps, built-in scenarios, load_map."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from shared import maps
from shared.elevation import LAYOUT, ElevationMap, MapError
from shared.maps import (
    authors_pixel_to_world,
    authors_run_end,
    format_scenario,
    load_authors_png,
    load_map,
    load_npz,
    make_scenario,
    parse_scenario,
    save_npz,
    shared_data_dir,
)

ANGLES = list(range(0, 50, 5))
AUTHOR_STEMS = [f"{k}_{a}" for k in ("step", "ramp", "iramp") for a in ANGLES] + ["con_ramp"]
RAMP_CODE = {v: 0.02 + (v - 30) * (0.179 - 0.02) / 70 for v in range(30, 101)}


def _code(kind: str, value: int) -> float:
    """The data README's pixel coding, written out independently of shared.maps."""
    if value == 0:
        return 0.0
    return 0.095 if kind == "step" else RAMP_CODE[value]


def _world(stem: str, row: float, col: float) -> tuple[float, float]:
    """The data README's world mapping, written out independently of shared.maps."""
    start_row = 1179 if stem == "con_ramp" else 579
    return (start_row - row) * 0.003, (399 - col) * 0.003


def _at(emap: ElevationMap, x: float, y: float) -> float:
    """Height of the cell whose centre is nearest to world (x, y)."""
    assert bool(emap.contains(x, y)), f"({x}, {y}) is outside the map"
    row, col = emap.cell_of(x, y)
    return float(emap.heights[int(row), int(col)])


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


@pytest.fixture(scope="module")
def maps_dir() -> Path:
    folder = shared_data_dir() / "star-center-maps"
    if not folder.is_dir():
        pytest.skip(
            f"the authors' maps are not at {folder} (shared data folder absent; "
            f"set FLIPPER_SHARED_DATA to the folder holding star-center-maps/)"
        )
    return folder


# ---------------------------------------------------------------------------------------------
# shared_data_dir


def test_shared_data_dir_default_is_beside_the_checkout(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("FLIPPER_SHARED_DATA", raising=False)
    checkout = Path(maps.__file__).resolve().parents[1]
    assert shared_data_dir() == checkout.parent / "shared" / "data"


def test_shared_data_dir_env_override(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("FLIPPER_SHARED_DATA", str(tmp_path))
    assert shared_data_dir() == tmp_path


# ---------------------------------------------------------------------------------------------
# npz


def _sample_map() -> ElevationMap:
    rng = np.random.default_rng(7)
    h = rng.normal(0.0, 0.1, size=(13, 21))
    h[2, 3] = np.nan
    h[10, 0] = np.nan
    h[0, 0] = -0.0
    return ElevationMap(h, 0.0125, (-1.234567890123, 2.5))


def test_npz_round_trip_is_bitwise(tmp_path: Path) -> None:
    emap = _sample_map()
    path = tmp_path / "m.npz"
    save_npz(emap, path)
    back = load_npz(path)
    assert back.shape == emap.shape
    assert np.array_equal(_bits(back.heights), _bits(emap.heights))
    assert np.isnan(back.heights[2, 3]) and np.isnan(back.heights[10, 0])
    assert back.resolution == emap.resolution
    assert back.origin == emap.origin
    assert back.sha256() == emap.sha256()
    assert back.source == str(path)
    with np.load(path, allow_pickle=False) as z:
        assert sorted(z.files) == ["heights", "layout", "origin", "resolution"]
        assert str(z["layout"]) == LAYOUT
        assert z["heights"].dtype == np.float64 and z["heights"].shape == (13, 21)
        assert z["resolution"].shape == () and z["origin"].shape == (2,)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.npz"], "temp file left behind"


def test_npz_without_layout_loads(tmp_path: Path) -> None:
    path = tmp_path / "m.npz"
    np.savez(path, heights=np.ones((3, 4), np.float32), resolution=0.1, origin=[1.0, 2.0])
    emap = load_npz(path)
    assert emap.shape == (3, 4) and emap.resolution == 0.1 and emap.origin == (1.0, 2.0)
    assert emap.heights.dtype == np.float64


def test_save_npz_replaces_atomically(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "m.npz"
    first = _sample_map()
    save_npz(first, path)
    original = path.read_bytes()

    def failing_replace(src: Any, dst: Any) -> None:
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(os, "replace", failing_replace)
    second = first.with_heights(np.zeros(first.shape))
    with pytest.raises(MapError, match="cannot write"):
        save_npz(second, path)
    assert path.read_bytes() == original, "a failed save must leave the old file intact"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.npz"], "temp file left behind"
    monkeypatch.undo()
    save_npz(second, path)
    assert np.array_equal(load_npz(path).heights, np.zeros(first.shape))


def test_save_npz_into_missing_folder_is_a_map_error(tmp_path: Path) -> None:
    with pytest.raises(MapError, match="cannot write"):
        save_npz(_sample_map(), tmp_path / "no" / "such" / "m.npz")


GOOD: dict[str, Any] = {
    "heights": np.zeros((4, 5)),
    "resolution": np.float64(0.05),
    "origin": np.array([0.0, 0.0]),
}
ALL_NAN = np.full((4, 5), np.nan)
INF = np.where(np.eye(4, 5) > 0, np.inf, 0.0)

BAD_NPZ = [
    ("missing_heights", {"heights": None}, r"missing array\(s\) heights"),
    ("missing_origin", {"origin": None}, r"missing array\(s\) origin"),
    ("extra_array", {"colour": np.zeros(3)}, r"unexpected array\(s\) colour"),
    ("heights_3d", {"heights": np.zeros((2, 3, 4))}, r"heights must be 2-D.*\(2, 3, 4\)"),
    ("heights_1d", {"heights": np.zeros(5)}, r"heights must be 2-D"),
    ("heights_str", {"heights": np.array([["a", "b"], ["c", "d"]])}, r"heights must be float"),
    ("heights_bool", {"heights": np.ones((3, 3), bool)}, r"heights must be float"),
    ("heights_too_small", {"heights": np.zeros((1, 5))}, r"at least 2 x 2"),
    ("heights_inf", {"heights": INF}, r"infinite"),
    ("all_nan", {"heights": ALL_NAN}, r"all NaN"),
    ("resolution_zero", {"resolution": np.float64(0.0)}, r"resolution must be a positive"),
    ("resolution_negative", {"resolution": np.float64(-0.05)}, r"resolution must be a positive"),
    ("resolution_nan", {"resolution": np.float64(np.nan)}, r"resolution must be a positive"),
    ("resolution_vector", {"resolution": np.array([0.05, 0.05])}, r"resolution must be a .*scalar"),
    ("resolution_text", {"resolution": np.str_("0.05")}, r"resolution must be a .*scalar"),
    ("origin_three", {"origin": np.array([0.0, 0.0, 0.0])}, r"origin must be two numbers"),
    ("origin_scalar", {"origin": np.float64(1.0)}, r"origin must be two numbers"),
    ("origin_nan", {"origin": np.array([0.0, np.nan])}, r"origin must be two finite"),
    ("layout_wrong", {"layout": np.str_("rows=x,cols=y")}, r"layout must be .*rows=x,cols=y"),
    ("layout_number", {"layout": np.float64(1.0)}, r"layout must be the string"),
]


@pytest.mark.parametrize(("case", "change", "message"), BAD_NPZ, ids=[c[0] for c in BAD_NPZ])
def test_bad_npz_is_rejected(
    tmp_path: Path, case: str, change: dict[str, Any], message: str
) -> None:
    arrays = {**GOOD, **change}
    arrays = {k: v for k, v in arrays.items() if v is not None}
    path = tmp_path / f"{case}.npz"
    np.savez(path, **arrays)
    with pytest.raises(MapError, match=message) as err:
        load_npz(path)
    assert str(path) in str(err.value), "the message must name the file"


def test_good_reference_npz_loads(tmp_path: Path) -> None:
    """The base of BAD_NPZ is itself valid, so each bad case fails for its own reason."""
    path = tmp_path / "good.npz"
    np.savez(path, **GOOD, layout=np.str_(LAYOUT))
    assert load_npz(path).shape == (4, 5)


def _write_corrupt(tmp_path: Path, case: str) -> Path:
    path = tmp_path / f"{case}.npz"
    if case == "text":
        path.write_text("heights,resolution,origin\n1,2,3\n")
    elif case == "empty":
        path.write_bytes(b"")
    elif case == "truncated":
        np.savez(path, **GOOD)
        whole = path.read_bytes()
        path.write_bytes(whole[: len(whole) // 2])
    elif case == "bad_crc":
        np.savez(path, heights=np.arange(20.0).reshape(4, 5), resolution=0.05, origin=[0, 0])
        data = bytearray(path.read_bytes())
        at = data.find(np.float64(7.0).tobytes())
        data[at : at + 8] = np.float64(8.5).tobytes()
        path.write_bytes(bytes(data))
    elif case == "npy":
        with path.open("wb") as f:
            np.save(f, np.zeros((4, 5)))
    elif case == "object_array":
        np.savez(path, **{**GOOD, "origin": np.array([0.0, "x"], dtype=object)})
    return path


@pytest.mark.parametrize("case", ["text", "empty", "truncated", "bad_crc", "npy", "object_array"])
def test_corrupt_npz_is_rejected(tmp_path: Path, case: str) -> None:
    path = _write_corrupt(tmp_path, case)
    with pytest.raises(MapError, match=r"not an npz archive|corrupt") as err:
        load_npz(path)
    assert str(path) in str(err.value)


def test_missing_npz_and_directory(tmp_path: Path) -> None:
    with pytest.raises(MapError, match=r"nope\.npz: no such file"):
        load_npz(tmp_path / "nope.npz")
    folder = tmp_path / "dir.npz"
    folder.mkdir()
    with pytest.raises(MapError, match="not a regular file"):
        load_npz(folder)


# ---------------------------------------------------------------------------------------------
# the authors' PNG maps


def test_all_31_authors_maps_load(maps_dir: Path) -> None:
    assert sorted(p.stem for p in maps_dir.glob("*.png")) == sorted(AUTHOR_STEMS)
    for stem in AUTHOR_STEMS:
        emap = load_authors_png(maps_dir / f"{stem}.png")
        kind = "step" if stem.startswith("step") else "ramp"
        if stem == "con_ramp":
            assert emap.shape == (800, 2000), "con_ramp is 2000 rows x 800 cols as a PNG"
            assert emap.origin == pytest.approx((-2.46, -1.2), abs=1e-12)
        else:
            assert emap.shape == (800, 800)
            assert emap.origin == pytest.approx((-0.66, -1.2), abs=1e-12)
        assert emap.resolution == 0.003
        assert emap.source == str(maps_dir / f"{stem}.png")
        assert not np.isnan(emap.heights).any()
        assert emap.heights.max() == pytest.approx(0.095 if kind == "step" else 0.179, abs=1e-12)
        assert emap.heights.min() == 0.0
        n_levels = np.unique(emap.heights).size
        assert n_levels == (2 if kind == "step" else 72), stem
        # the start cell is flat ground and the block lies ahead in +x, not behind or beside
        assert _at(emap, 0.0, 0.0) == 0.0
        x = emap.origin[0] + emap.resolution * np.arange(emap.shape[1])
        occupied_x = x[(emap.heights > 0).any(axis=0)]
        assert occupied_x.min() > 0.3 and occupied_x.max() < (4.0 if stem == "con_ramp" else 1.5)
        assert _at(emap, 0.6, 0.0) > 0.0, f"{stem}: no block just past the 0.54 m axis"


@pytest.mark.parametrize("stem", ["step_20", "ramp_35", "iramp_10", "con_ramp"])
def test_authors_world_mapping_pixel_by_pixel(maps_dir: Path, stem: str) -> None:
    """Random pixels of the real image land where the data README's formula puts them."""
    kind = "step" if stem.startswith("step") else "ramp"
    pixels = np.asarray(Image.open(maps_dir / f"{stem}.png"))
    emap = load_authors_png(maps_dir / f"{stem}.png")
    rng = np.random.default_rng(1)
    rows = rng.integers(0, pixels.shape[0], 300)
    cols = rng.integers(0, pixels.shape[1], 300)
    # plus pixels on the block, where the heights differ from zero
    on_r, on_c = np.nonzero(pixels)
    pick = rng.integers(0, on_r.size, 300)
    rows = np.concatenate([rows, on_r[pick]])
    cols = np.concatenate([cols, on_c[pick]])
    for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
        x, y = _world(stem, r, c)
        assert _at(emap, x, y) == pytest.approx(_code(kind, int(pixels[r, c])), abs=1e-12)
    xs, ys = authors_pixel_to_world(stem, rows, cols)
    expected = np.array([_world(stem, r, c) for r, c in zip(rows, cols, strict=True)])
    assert np.allclose(np.stack([xs, ys], axis=1), expected, atol=1e-12)


def test_authors_world_mapping_synthetic(tmp_path: Path) -> None:
    """A ramp-coded image with distinct values at known pixels (no symmetry to hide errors)."""
    img = np.zeros((800, 800), np.uint8)
    marks = {(579, 399): 30, (0, 0): 40, (799, 0): 50, (0, 799): 60, (350, 399): 70, (400, 300): 99}
    for (r, c), v in marks.items():
        img[r, c] = v
    path = tmp_path / "ramp_test.png"
    Image.fromarray(img).save(path)
    emap = load_authors_png(path)
    for (r, c), v in marks.items():
        x, y = _world("ramp_test", r, c)
        assert _at(emap, x, y) == pytest.approx(RAMP_CODE[v], abs=1e-12), (r, c)
    assert _at(emap, 0.0, 0.0) == pytest.approx(RAMP_CODE[30])  # start pixel (579, 399)
    assert _at(emap, 0.687, 0.0) == pytest.approx(RAMP_CODE[70])  # run end (350, 399)
    # the array's corners: heights[i, j] is pixel (799 - j, 799 - i)
    assert emap.heights[0, 0] == 0.0  # x = -0.66, y = -1.2: pixel (799, 799), unmarked
    assert emap.heights[-1, 0] == pytest.approx(RAMP_CODE[50])  # pixel (799, 0)
    assert emap.heights[-1, -1] == pytest.approx(RAMP_CODE[40])  # pixel (0, 0)
    assert emap.heights[0, -1] == pytest.approx(RAMP_CODE[60])  # pixel (0, 799)


def test_authors_blocks_sit_where_the_readme_says(maps_dir: Path) -> None:
    step0 = load_authors_png(maps_dir / "step_0.png")
    assert _at(step0, 0.537, 0.0) == 0.0 and _at(step0, 0.540, 0.0) == 0.095
    assert _at(step0, 1.137, 0.0) == 0.095 and _at(step0, 1.140, 0.0) == 0.0
    assert _at(step0, 0.8, 0.297) == 0.095 and _at(step0, 0.8, 0.300) == 0.0
    assert _at(step0, 0.8, -0.300) == 0.095 and _at(step0, 0.8, -0.303) == 0.0
    ramp = load_authors_png(maps_dir / "ramp_0.png")
    iramp = load_authors_png(maps_dir / "iramp_0.png")
    assert _at(ramp, 0.8, -0.29) > 0.17 > 0.03 > _at(ramp, 0.8, 0.29), "ramp: high on the right"
    assert _at(iramp, 0.8, 0.29) > 0.17 > 0.03 > _at(iramp, 0.8, -0.29), "iramp: high on the left"
    step20 = load_authors_png(maps_dir / "step_20.png")
    assert _at(step20, 0.465, 0.2) > 0 and _at(step20, 0.462, 0.2) == 0
    assert _at(step20, 0.612, -0.2) > 0 and _at(step20, 0.609, -0.2) == 0


def test_authors_run_end() -> None:
    assert authors_run_end("step_20") == pytest.approx(0.687, abs=1e-12)
    assert authors_run_end("iramp_0") == pytest.approx(0.687, abs=1e-12)
    assert authors_run_end("con_ramp") == pytest.approx(3.057, abs=1e-12)
    with pytest.raises(MapError, match="not one of the authors' map names"):
        authors_run_end("stairs_3")


def _png(path: Path, img: np.ndarray) -> Path:
    """Write ``img`` as a PNG (uint8 2-D -> L, uint8 (.., 3) -> RGB, uint16 -> I;16)."""
    Image.fromarray(img).save(path)
    return path


@pytest.mark.parametrize("name", ["foo_0.png", "stepx.png", "ramp.png", "con_ramp_2.png"])
def test_png_with_unknown_name_is_rejected(tmp_path: Path, name: str) -> None:
    path = _png(tmp_path / name, np.zeros((800, 800), np.uint8))
    with pytest.raises(MapError, match="not one of the authors' map names") as err:
        load_authors_png(path)
    assert name in str(err.value)


@pytest.mark.parametrize(
    ("name", "value"),
    [("step_0.png", 50), ("step_0.png", 255), ("ramp_5.png", 29), ("iramp_0.png", 128)],
)
def test_png_with_value_outside_the_coding_is_rejected(
    tmp_path: Path, name: str, value: int
) -> None:
    img = np.zeros((800, 800), np.uint8)
    img[200:400, 300:500] = 100
    img[123, 456] = value
    path = _png(tmp_path / name, img)
    with pytest.raises(MapError, match=rf"1 pixel\(s\) with value\(s\) {value} outside") as err:
        load_authors_png(path)
    assert str(path) in str(err.value)


def test_png_formats(tmp_path: Path) -> None:
    img = np.zeros((800, 800), np.uint8)
    img[200:400, 300:500] = 100
    grey_rgb = _png(tmp_path / "step_0.png", np.stack([img] * 3, axis=-1))
    assert load_authors_png(grey_rgb).heights.max() == 0.095, "trivially grey RGB is accepted"
    colour = np.stack([img] * 3, axis=-1)
    colour[0, 0] = (0, 0, 100)
    (tmp_path / "c").mkdir()
    with pytest.raises(MapError, match="colour"):
        load_authors_png(_png(tmp_path / "c" / "step_0.png", colour))
    (tmp_path / "w").mkdir()
    with pytest.raises(MapError, match="mode I;16"):
        load_authors_png(_png(tmp_path / "w" / "step_0.png", img.astype(np.uint16)))
    (tmp_path / "s").mkdir()
    with pytest.raises(MapError, match=r"expected 800 rows x 800 columns.*799 x 800"):
        load_authors_png(_png(tmp_path / "s" / "step_0.png", img[:799]))
    (tmp_path / "k").mkdir()
    with pytest.raises(MapError, match=r"expected 2000 rows x 800 columns"):
        load_authors_png(_png(tmp_path / "k" / "con_ramp.png", img))
    text = tmp_path / "t" / "step_0.png"
    text.parent.mkdir()
    text.write_text("not an image")
    with pytest.raises(MapError, match="not a readable PNG"):
        load_authors_png(text)
    with pytest.raises(MapError, match="no such file"):
        load_authors_png(tmp_path / "step_5.png")


# ---------------------------------------------------------------------------------------------
# scenarios: parsing


def test_parse_scenario() -> None:
    assert parse_scenario("step") == ("step", {})
    assert parse_scenario("step:angle=20") == ("step", {"angle": 20.0})
    assert parse_scenario(" stairs: rise=0.05 , run=0.2 ") == (
        "stairs",
        {"rise": 0.05, "run": 0.2},
    )
    assert parse_scenario("ramp:angle=10,high=0.2") == ("ramp", {"angle": 10.0, "high": 0.2})
    assert parse_scenario("flat:resolution=0.01") == ("flat", {"resolution": 0.01})
    assert format_scenario("step", {"angle": 20.0}) == "step:angle=20"
    assert format_scenario("ramp", {"high": 0.2, "angle": 10.5}) == "ramp:angle=10.5,high=0.2"
    assert format_scenario("flat", {}) == "flat"


BAD_SPECS = [
    ("stair", r"unknown scenario 'stair'; known scenarios: flat, step, ramp, iramp, stairs"),
    ("step:heigth=0.1", r"unknown parameter 'heigth' for scenario 'step'; known: angle, height"),
    ("flat:angle=3", r"unknown parameter 'angle' for scenario 'flat'; known: resolution"),
    ("step:angle=abc", r"angle='abc' is not a number"),
    ("step:angle=nan", r"not a finite number"),
    ("step:angle=inf", r"not a finite number"),
    ("step:size=0", r"size must be > 0"),
    ("step:size=-0.6", r"size must be > 0"),
    ("step:height=0", r"height must be > 0"),
    ("step:distance=-1", r"distance must be >= 0"),
    ("step:resolution=0", r"resolution must be > 0"),
    ("step:resolution=-0.005", r"resolution must be > 0"),
    ("stairs:steps=2.5", r"steps must be a positive integer"),
    ("stairs:steps=0", r"steps must be a positive integer"),
    ("stairs:run=0", r"run must be > 0"),
    ("ramp:high=0.01", r"high \(0.01\) must be >= low \(0.02\)"),
    ("ramp:low=-0.1", r"low must be >= 0"),
    ("", r"missing the scenario name"),
    (":angle=20", r"missing the scenario name"),
    ("step:", r"nothing after ':'"),
    ("step:angle", r"malformed parameter 'angle'"),
    ("step:angle=", r"malformed parameter"),
    ("step:=20", r"malformed parameter"),
    ("step:angle=1,,size=0.5", r"malformed parameter ''"),
    ("step:angle=1=2", r"malformed parameter"),
    ("step:angle=1,angle=2", r"'angle' given twice"),
    ("step:angle=1:size=2", r"malformed parameter"),
    ("Step!", r"malformed scenario name"),
]


@pytest.mark.parametrize(("spec", "message"), BAD_SPECS, ids=[s or "<empty>" for s, _ in BAD_SPECS])
def test_bad_scenario_spec_is_rejected(spec: str, message: str) -> None:
    with pytest.raises(MapError, match=message):
        parse_scenario(spec)
    with pytest.raises(MapError, match=message):
        load_map(spec)


@pytest.mark.parametrize(
    ("name", "params", "message"),
    [
        ("cube", {}, r"unknown scenario 'cube'"),
        ("step", {"angle": float("nan")}, r"finite"),
        ("step", {"angle": "20"}, r"must be a number"),
        ("step", {"angle": True}, r"must be a number"),
        ("stairs", {"steps": -1.0}, r"positive integer"),
        ("ramp", {"colour": 1.0}, r"known: angle, distance, size, high, low, resolution"),
    ],
)
def test_make_scenario_rejects_bad_input(name: str, params: dict[str, Any], message: str) -> None:
    with pytest.raises(MapError, match=message):
        make_scenario(name, params)


def test_make_scenario_rejects_bad_resolution_and_points() -> None:
    with pytest.raises(MapError, match="resolution must be > 0"):
        make_scenario("step", {}, resolution=0.0)
    with pytest.raises(MapError, match="goal must be two finite numbers"):
        make_scenario("step", {}, goal=(math.inf, 0.0))
    with pytest.raises(MapError, match="too large"):
        make_scenario("flat", {"resolution": 1e-4})


# ---------------------------------------------------------------------------------------------
# scenarios: geometry


def _front_edge(emap: ElevationMap, y: float) -> tuple[float, float, float]:
    """(y of the row nearest to y, x of its last free and of its first occupied cell centre)."""
    row, _ = emap.cell_of(0.0, y)
    cols = np.nonzero(emap.heights[int(row)] > 0)[0]
    assert cols.size and cols[0] > 0, f"no block on the line y = {y}"
    x_first = emap.origin[0] + emap.resolution * float(cols[0])
    return emap.origin[1] + emap.resolution * float(row), x_first - emap.resolution, x_first


@pytest.mark.parametrize("res", [0.005, 0.003, 0.01])
def test_step_20_front_edge_crossings(res: float) -> None:
    emap = make_scenario("step", {"angle": 20.0, "resolution": res})
    for y, x_edge in ((0.2, 0.465), (-0.2, 0.612), (0.0, 0.54)):
        y_row, x_free, x_first = _front_edge(emap, y)
        # METHOD section 7's numbers, to within one cell (the edge lies between the centres)
        assert abs((x_free + x_first) / 2 - x_edge) <= res, (y, x_free, x_first)
        # and exactly: the rotated front edge x = 0.54 - y tan(20 deg) lies between the centres
        exact = 0.54 - y_row * math.tan(math.radians(20.0))
        assert x_free < exact - 1e-9 and exact <= x_first + 1e-9, (y_row, x_free, exact, x_first)


def test_step_defaults() -> None:
    emap = make_scenario("step")
    assert emap.resolution == 0.005 and emap.source == "step"
    assert emap.heights.max() == 0.095
    assert int((emap.heights > 0).sum()) == 120 * 120, "0.6 m x 0.6 m at 5 mm, half-open"
    assert _at(emap, 0.535, 0.0) == 0.0 and _at(emap, 0.54, 0.0) == 0.095
    assert _at(emap, 1.135, 0.0) == 0.095 and _at(emap, 1.14, 0.0) == 0.0
    assert _at(emap, 0.8, -0.3) == 0.095 and _at(emap, 0.8, 0.3) == 0.0
    assert _at(emap, 0.8, 0.295) == 0.095 and _at(emap, 0.8, -0.305) == 0.0
    assert _at(emap, 0.0, 0.0) == 0.0
    assert np.array_equal(emap.heights, make_scenario("step", {"angle": 0.0}).heights)
    assert make_scenario("step", {"height": 0.2}).heights.max() == 0.2
    assert make_scenario("step", {"angle": 0.0}).source == "step:angle=0"


def test_ramp_high_on_the_right_iramp_on_the_left() -> None:
    ramp = make_scenario("ramp")
    iramp = make_scenario("iramp")
    assert ramp.heights.max() == pytest.approx(0.179)
    assert _at(ramp, 0.8, -0.3) == pytest.approx(0.179)
    assert _at(ramp, 0.8, 0.295) == pytest.approx(0.02 + 0.159 * 0.005 / 0.6)
    assert _at(ramp, 0.8, 0.0) == pytest.approx((0.179 + 0.02) / 2)
    assert _at(iramp, 0.8, 0.295) == pytest.approx(0.179 - 0.159 * 0.005 / 0.6)
    assert _at(iramp, 0.8, -0.3) == pytest.approx(0.02)
    # the slope runs across the path (along y), not along it
    assert _at(ramp, 0.6, -0.1) == pytest.approx(_at(ramp, 1.1, -0.1))
    custom = make_scenario("ramp", {"angle": 10.0, "high": 0.2, "low": 0.0})
    assert custom.heights.max() == pytest.approx(0.2, abs=0.2 * 0.01)
    assert custom.source == "ramp:angle=10,high=0.2,low=0"


def test_rotated_ramp_meets_low_side_first_iramp_high_side_first() -> None:
    """METHOD section 7: rotation brings the left side nearer."""
    ramp = make_scenario("ramp", {"angle": 20.0})
    iramp = make_scenario("iramp", {"angle": 20.0})
    for emap, first_is_high in ((ramp, False), (iramp, True)):
        occupied = np.argwhere(emap.heights > 0)
        first = occupied[np.argmin(occupied[:, 1])]  # smallest x
        y_first = emap.origin[1] + emap.resolution * first[0]
        assert y_first > 0.2, "the nearest corner is on the left"
        assert (emap.heights[tuple(first)] > 0.1) == first_is_high


def test_stairs_profile() -> None:
    emap = make_scenario("stairs")
    xs = np.array([0.0, 0.535, 0.54, 0.7, 0.74, 0.9, 0.94, 1.1, 1.14, 1.3, 1.34, 1.5, 1.535, 1.54])
    heights = [_at(emap, x, 0.0) for x in xs]
    expected = [0, 0, 0.05, 0.05, 0.10, 0.10, 0.15, 0.15, 0.10, 0.10, 0.05, 0.05, 0.05, 0]
    assert heights == pytest.approx(expected, abs=1e-12)
    assert _at(emap, 1.0, 0.295) == pytest.approx(0.15) and _at(emap, 1.0, 0.3) == 0.0
    two = make_scenario("stairs", {"steps": 2, "rise": 0.1, "run": 0.25, "size": 0.4})
    assert two.heights.max() == pytest.approx(0.2)
    assert _at(two, 0.54 + 0.25 * 3 - 0.005, 0.0) == pytest.approx(0.1)
    assert _at(two, 0.54 + 0.25 * 3, 0.0) == 0.0
    assert _at(two, 0.8, 0.2) == 0.0 and _at(two, 0.8, 0.195) > 0


def _corners(depth: float, size: float, distance: float, angle_deg: float) -> np.ndarray:
    a = math.radians(angle_deg)
    pts = []
    for u in (0.0, depth):
        for v in (-size / 2, size / 2):
            pts.append(
                (distance + u * math.cos(a) - v * math.sin(a), u * math.sin(a) + v * math.cos(a))
            )
    return np.array(pts)


COVERAGE = [
    ("flat", {}, (0.0, 0.0), (1.5, 0.0), np.zeros((0, 2))),
    ("step", {"angle": 20.0}, (0.0, 0.0), (1.5, 0.0), _corners(0.6, 0.6, 0.54, 20)),
    ("step", {"angle": 45.0}, (-1.0, 2.0), (0.2, -0.3), _corners(0.6, 0.6, 0.54, 45)),
    ("iramp", {"size": 1.2, "distance": 3.0}, (0.0, 0.0), (1.5, 0.0), _corners(1.2, 1.2, 3, 0)),
    ("stairs", {"angle": -30.0}, (0.1, 0.0), (2.5, 1.0), _corners(1.0, 0.6, 0.54, -30)),
    ("ramp", {"resolution": 0.003}, (0.0, 0.0), (1.5, 0.0), _corners(0.6, 0.6, 0.54, 0)),
]


@pytest.mark.parametrize(("name", "params", "start", "goal", "corners"), COVERAGE)
def test_grid_covers_start_goal_and_obstacle(
    name: str,
    params: dict[str, float],
    start: tuple[float, float],
    goal: tuple[float, float],
    corners: np.ndarray,
) -> None:
    emap = make_scenario(name, params, start=start, goal=goal)
    res = emap.resolution
    assert res == params.get("resolution", 0.005)
    pts = np.vstack([start, goal, corners])
    x_lo = emap.origin[0]
    y_lo = emap.origin[1]
    x_hi = x_lo + res * (emap.shape[1] - 1)
    y_hi = y_lo + res * (emap.shape[0] - 1)
    eps = 1e-9
    assert x_lo <= pts[:, 0].min() - 0.5 + eps and x_hi >= pts[:, 0].max() + 0.5 - eps
    assert y_lo <= pts[:, 1].min() - 0.5 + eps and y_hi >= pts[:, 1].max() + 0.5 - eps
    # no more than a cell of slack beyond the 0.5 m margin
    assert x_lo > pts[:, 0].min() - 0.5 - res - eps and y_hi < pts[:, 1].max() + 0.5 + res + eps
    # cell centres are multiples of the resolution, so (0, 0) is a cell centre
    for o in emap.origin:
        assert abs(o / res - round(o / res)) < 1e-9
    row, col = emap.cell_of(0.0, 0.0)
    assert abs(x_lo + res * int(col)) < 1e-9 and abs(y_lo + res * int(row)) < 1e-9
    # the obstacle lies inside, away from the border; the border is flat ground
    border = np.concatenate(
        [emap.heights[0], emap.heights[-1], emap.heights[:, 0], emap.heights[:, -1]]
    )
    assert not border.any()
    if name == "flat":
        assert not emap.heights.any()
    else:
        assert emap.heights.max() > 0


def test_resolution_argument_and_parameter() -> None:
    assert make_scenario("step", {}, resolution=0.01).resolution == 0.01
    assert make_scenario("step", {}, resolution=0.01).source == "step:resolution=0.01"
    assert make_scenario("step", {"resolution": 0.02}, resolution=0.01).resolution == 0.02


def _overlap(a: ElevationMap, b: ElevationMap) -> tuple[np.ndarray, np.ndarray]:
    """The two maps' heights on their common cells (same resolution, aligned cells)."""
    assert a.resolution == b.resolution
    ia = np.rint(np.array(a.origin) / a.resolution).astype(int)
    ib = np.rint(np.array(b.origin) / b.resolution).astype(int)
    for o, i in ((a.origin, ia), (b.origin, ib)):
        assert np.allclose(o, i * a.resolution, atol=1e-9), "cells are not aligned"
    lo = np.maximum(ia, ib)
    hi = np.minimum(ia + np.array(a.shape[::-1]), ib + np.array(b.shape[::-1]))
    assert (hi > lo).all(), "the maps do not overlap"
    ha = a.heights[lo[1] - ia[1] : hi[1] - ia[1], lo[0] - ia[0] : hi[0] - ia[0]]
    hb = b.heights[lo[1] - ib[1] : hi[1] - ib[1], lo[0] - ib[0] : hi[0] - ib[0]]
    return ha, hb


def test_step_20_scenario_matches_the_authors_map(maps_dir: Path) -> None:
    authors = load_authors_png(maps_dir / "step_20.png")
    ours = load_map("step:angle=20,resolution=0.003")
    ha, hb = _overlap(authors, ours)
    assert (ha > 0).sum() == (authors.heights > 0).sum(), "the whole block is in the overlap"
    agree = np.abs(ha - hb) < 1e-9
    block = (ha > 0) | (hb > 0)
    fraction, on_block = float(agree.mean()), float(agree[block].mean())
    assert fraction >= 0.97, f"only {fraction:.4f} of {agree.size} cells agree"
    assert on_block >= 0.97, f"only {on_block:.4f} of the {block.sum()} block cells agree"


@pytest.mark.parametrize("kind", ["step", "ramp", "iramp"])
@pytest.mark.parametrize("angle", ANGLES)
def test_scenarios_match_the_authors_maps(maps_dir: Path, kind: str, angle: int) -> None:
    """Block cells agree in footprint and, on ramps, to within one pixel level (2.3 mm)."""
    authors = load_authors_png(maps_dir / f"{kind}_{angle}.png")
    ours = make_scenario(kind, {"angle": float(angle)}, resolution=0.003)
    ha, hb = _overlap(authors, ours)
    block = (ha > 0) | (hb > 0)
    close = np.abs(ha - hb) <= 0.159 / 70 + 1e-9
    assert float(close[block].mean()) >= 0.97
    assert not (~close & ~block).any(), "no differences away from the block"


# ---------------------------------------------------------------------------------------------
# load_map


def test_load_map_files(tmp_path: Path, maps_dir: Path) -> None:
    path = tmp_path / "m.npz"
    emap = _sample_map()
    save_npz(emap, path)
    loaded = load_map(str(path))
    assert loaded.source == str(path) and loaded.sha256() == emap.sha256()
    png = maps_dir / "step_20.png"
    assert load_map(str(png)).source == str(png)
    assert load_map(str(png)).sha256() == load_authors_png(png).sha256()


def test_load_map_relative_paths(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    save_npz(_sample_map(), tmp_path / "m.npz")
    assert load_map("m.npz").source == "m.npz"
    assert load_map("./m.npz").shape == (13, 21)
    (tmp_path / "step").write_text("a file named like a scenario")
    assert load_map("step").source == "step", "a bare name is a scenario"


@pytest.mark.parametrize("spec", ["nope/map.npz", "missing.npz", "missing.png", "a/b", "x.NPZ"])
def test_load_map_missing_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, spec: str) -> None:
    monkeypatch.chdir(tmp_path)
    with pytest.raises(MapError, match=f"{spec}: no such file"):
        load_map(spec)


def test_load_map_unsupported_file(tmp_path: Path) -> None:
    text = tmp_path / "map.txt"
    text.write_text("1 2 3")
    with pytest.raises(MapError, match="unsupported map file"):
        load_map(str(text))
    with pytest.raises(MapError, match="unsupported map file"):
        load_map(str(tmp_path) + os.sep)


def test_load_map_scenarios() -> None:
    emap = load_map("step:angle=20")
    assert emap.source == "step:angle=20"
    assert np.array_equal(emap.heights, make_scenario("step", {"angle": 20.0}).heights)
    assert load_map(" step : angle = 20.0 ").source == "step:angle=20"
    assert load_map("stairs:run=0.2,rise=0.05").source == "stairs:rise=0.05,run=0.2"
    far = load_map("flat", start=(0.0, 0.0), goal=(5.0, -2.0))
    x_lo, x_hi, y_lo, y_hi = far.extent
    assert x_lo <= -0.5 and x_hi >= 5.5 and y_lo <= -2.5 and y_hi >= 0.5
