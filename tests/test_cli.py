"""Tests of the ``flipper`` command line (shared.cli) and the plan file (shared.plan_io).

The CLI runs in-process through ``main([...])`` (fast); one test runs the installed console
script. Planning uses a reduced search (``FAST_CONFIG``, passed with ``--config``) on small
1 cm maps so that each run takes a few seconds at most: these are tests of the command line,
not of the planner.
"""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from shared.cli import main
from shared.elevation import ElevationMap
from shared.maps import load_map, save_npz
from shared.plan_io import (
    CONFIGURATION_FIELDS,
    SCHEMA,
    PlanFileError,
    dicts_to_configurations,
    load_plan,
    write_json_atomic,
)

FAST_CONFIG = """\
# a reduced search: the CLI is under test here, not the planner
beam_width = 4
height_samples = 2
height_offsets = [-0.01, 0.0, 0.01]
pitch_offsets = [0.0, 0.0873, 0.1745]
"""
FLAT = "flat:resolution=0.01"
RADIUS = 0.035
HAS_FIGURES = importlib.util.find_spec("shared.figures") is not None


@pytest.fixture()
def fast_config(tmp_path: Path) -> Path:
    p = tmp_path / "fast.toml"
    p.write_text(FAST_CONFIG)
    return p


def _grid(x0: float = -0.3, x1: float = 1.3, y0: float = -0.3, y1: float = 0.3, res: float = 0.01):
    xs = np.arange(round((x1 - x0) / res) + 1) * res + x0
    ys = np.arange(round((y1 - y0) / res) + 1) * res + y0
    return xs, ys


def _flat_npz(path: Path) -> Path:
    xs, ys = _grid()
    save_npz(ElevationMap(np.zeros((ys.size, xs.size)), 0.01, (xs[0], ys[0]), "flat"), path)
    return path


def _wall_npz(path: Path) -> Path:
    """Flat at 1 cm with a 0.5 m high, 5 cm thick wall across the path at x = 0.4 m."""
    xs, ys = _grid()
    h = np.zeros((ys.size, xs.size))
    h[:, (xs >= 0.4 - 1e-9) & (xs < 0.45 - 1e-9)] = 0.5
    save_npz(ElevationMap(h, 0.01, (xs[0], ys[0]), "wall"), path)
    return path


def _raw_npz(path: Path, **arrays: Any) -> Path:
    with path.open("wb") as f:
        np.savez(f, **arrays)
    return path


def _robot_file(path: Path, section: str, body: str) -> Path:
    path.write_text(f"[{section}]\n{body}\n")
    return path


def _run(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, str, str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


# ---------------------------------------------------------------------------------------------
# bad input: exit 2, a message naming the problem, nothing written

GOOD_NPZ = "GOOD_NPZ"  # placeholder replaced by a flat npz in tmp_path


def _case_missing(tmp: Path) -> list[str]:
    return [str(tmp / "nothing_here.npz")]


def _case_corrupt(tmp: Path) -> list[str]:
    p = tmp / "corrupt.npz"
    p.write_bytes(b"this is not a zip archive at all")
    return [str(p)]


def _case_wrong_names(tmp: Path) -> list[str]:
    p = _raw_npz(tmp / "names.npz", h=np.zeros((10, 10)), res=np.float64(0.01), org=np.zeros(2))
    return [str(p)]


def _case_3d(tmp: Path) -> list[str]:
    p = _raw_npz(
        tmp / "cube.npz",
        heights=np.zeros((10, 10, 2)),
        resolution=np.float64(0.01),
        origin=np.zeros(2),
    )
    return [str(p)]


def _case_resolution(value: float) -> Callable[[Path], list[str]]:
    def build(tmp: Path) -> list[str]:
        p = _raw_npz(
            tmp / "res.npz",
            heights=np.zeros((100, 100)),
            resolution=np.float64(value),
            origin=np.zeros(2),
        )
        return [str(p)]

    return build


def _case_all_nan(tmp: Path) -> list[str]:
    p = _raw_npz(
        tmp / "nan.npz",
        heights=np.full((50, 50), np.nan),
        resolution=np.float64(0.01),
        origin=np.zeros(2),
    )
    return [str(p)]


def _case_inf_heights(tmp: Path) -> list[str]:
    h = np.zeros((50, 50))
    h[3, 4] = np.inf
    p = _raw_npz(tmp / "inf.npz", heights=h, resolution=np.float64(0.01), origin=np.zeros(2))
    return [str(p)]


def _case_args(*args: str) -> Callable[[Path], list[str]]:
    def build(tmp: Path) -> list[str]:
        return [a.replace(GOOD_NPZ, str(_flat_npz(tmp / "flat.npz"))) for a in args]

    return build


def _case_robot(section: str, body: str) -> Callable[[Path], list[str]]:
    def build(tmp: Path) -> list[str]:
        robot = _robot_file(tmp / "robot.toml", section, body)
        return [FLAT, "--goal", "0.3", "0", "--robot", str(robot)]

    return build


def _case_config(text: str) -> Callable[[Path], list[str]]:
    def build(tmp: Path) -> list[str]:
        cfg = tmp / "planner.toml"
        cfg.write_text(text)
        return [FLAT, "--goal", "0.3", "0", "--config", str(cfg)]

    return build


BAD_INPUT: dict[str, tuple[Callable[[Path], list[str]], tuple[str, ...]]] = {
    "missing file": (_case_missing, ("nothing_here.npz", "no such file")),
    "corrupt npz": (_case_corrupt, ("corrupt.npz", "not an npz")),
    "wrong array names": (_case_wrong_names, ("missing array", "heights")),
    "3-D heights": (_case_3d, ("heights", "2-D")),
    "zero resolution": (_case_resolution(0.0), ("resolution",)),
    "negative resolution": (_case_resolution(-0.01), ("resolution",)),
    "all-NaN map": (_case_all_nan, ("all NaN",)),
    "infinite height": (_case_inf_heights, ("infinite",)),
    "start outside the map": (
        _case_args(GOOD_NPZ, "--start", "5", "0", "--goal", "0.3", "0"),
        ("start", "outside the map"),
    ),
    "goal outside the map": (
        _case_args(GOOD_NPZ, "--goal", "0", "7"),
        ("goal", "outside the map"),
    ),
    "goal equal to start": (
        _case_args(GOOD_NPZ, "--start", "0.2", "0", "--goal", "0.2", "0"),
        ("goal equals start",),
    ),
    "non-finite start": (_case_args(FLAT, "--start", "nan", "0"), ("--start", "finite")),
    "unknown scenario": (_case_args("volcano:height=3"), ("unknown scenario", "volcano")),
    "unknown scenario parameter": (
        _case_args("step:angle=20,colour=3"),
        ("unknown parameter", "colour"),
    ),
    "robot negative base_length": (
        _case_robot("geometry", "base_length = -0.145"),
        ("base_length", "greater than 0"),
    ),
    "robot flipper_min > flipper_max": (
        _case_robot("limits", "flipper_min = 1.0\nflipper_max = 0.5"),
        ("flipper_min", "flipper_max"),
    ),
    "robot flipper range of half a turn": (
        _case_robot("limits", "flipper_min = -1.6\nflipper_max = 1.6"),
        ("flipper range", "under 180 deg"),
    ),
    "robot file missing": (
        _case_args(FLAT, "--robot", "/nonexistent/robot.toml"),
        ("robot", "no such file"),
    ),
    "step zero": (_case_args(FLAT, "--goal", "0.3", "0", "--step", "0"), ("--step",)),
    "step negative": (_case_args(FLAT, "--goal", "0.3", "0", "--step", "-0.01"), ("--step",)),
    # a step this small would mean 1e9 steps: refused at once, not an exhausted memory
    "step absurdly small": (
        _case_args(FLAT, "--goal", "0.3", "0", "--step", "1e-9"),
        ("--step", "0.001"),
    ),
    "scenario resolution absurdly fine": (
        _case_args("flat:resolution=1e-9"),
        ("resolution", "finer than 0.0001 m"),
    ),
    "scenario grid too large": (  # checked before the grid is made
        _case_args("flat:resolution=0.0001"),
        ("too large", "coarser resolution"),
    ),
    "config unknown field": (_case_config("beam_widht = 3\n"), ("config", "beam_widht")),
    "config bad value": (_case_config("beam_width = 0\n"), ("config", "beam_width")),
    "config not TOML": (_case_config("beam_width = = 3\n"), ("config", "TOML")),
}


@pytest.mark.parametrize("case", list(BAD_INPUT), ids=list(BAD_INPUT))
def test_bad_input_exits_2_and_writes_nothing(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    build, words = BAD_INPUT[case]
    args = build(tmp_path)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    plan, figure = out_dir / "plan.json", out_dir / "plan.png"
    code, out, err = _run(capsys, ["plan", *args, "--out", str(plan), "--figure", str(figure)])
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("flipper plan: error: "), err
    for word in words:
        assert word.lower() in lines[0].lower(), (word, err)
    assert "Traceback" not in err
    assert not plan.exists() and not figure.exists()
    assert list(out_dir.iterdir()) == []  # no temporary files either
    assert out == ""


def test_out_in_a_missing_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plan = tmp_path / "no" / "such" / "dir" / "plan.json"
    figure = tmp_path / "plan.png"
    code, _, err = _run(
        capsys, ["plan", FLAT, "--goal", "0.3", "0", "--out", str(plan), "--figure", str(figure)]
    )
    assert code == 2
    assert err.startswith("flipper plan: error: --out ")
    assert "does not exist" in err
    assert not plan.exists() and not figure.exists()
    assert not (tmp_path / "no").exists()


def test_figure_in_a_missing_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plan = tmp_path / "plan.json"
    figure = tmp_path / "missing" / "plan.png"
    code, _, err = _run(
        capsys, ["plan", FLAT, "--goal", "0.3", "0", "--out", str(plan), "--figure", str(figure)]
    )
    assert code == 2
    assert err.startswith("flipper plan: error: --figure ")
    assert not plan.exists()


def test_out_is_a_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _run(capsys, ["plan", FLAT, "--goal", "0.3", "0", "--out", str(tmp_path)])
    assert code == 2
    assert err.startswith("flipper plan: error: --out ") and "is a directory" in err


def test_internal_error_exits_1_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import shared.cli

    def broken(job: Any) -> Any:
        raise RuntimeError("simulated bug")

    monkeypatch.setattr(shared.cli, "_run_planner", broken)
    plan, figure = tmp_path / "plan.json", tmp_path / "plan.png"
    argv = ["plan", FLAT, "--goal", "0.3", "0", "--out", str(plan), "--figure", str(figure)]
    code, _, err = _run(capsys, argv)
    assert code == 1
    assert err.strip() == (
        "flipper plan: error: internal error: RuntimeError: simulated bug "
        "(run with -v for the traceback)"
    )
    assert list(tmp_path.iterdir()) == []


def test_config_in_a_planner_table(tmp_path: Path) -> None:
    from shared.cli import load_planner_config

    cfg = tmp_path / "planner.toml"
    cfg.write_text("[planner]\nbeam_width = 7\nstep = 0.02\n")
    loaded = load_planner_config(cfg)
    assert loaded.beam_width == 7 and loaded.step == pytest.approx(0.02)


@pytest.mark.parametrize(
    "argv",
    [
        ["plan", FLAT, "--goal", "0.3"],  # --goal needs two numbers (and --out is missing)
        ["plan", FLAT, "--goal", "0.3", "zero", "--out", "x.json"],
        ["plan", FLAT],  # no --out
        ["survey", FLAT],  # unknown sub-command
        [],  # no sub-command
    ],
)
def test_usage_errors_exit_2(
    argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: Any
) -> None:
    monkeypatch.chdir(tmp_path)
    code, _, err = _run(capsys, argv)
    assert code == 2
    assert "error:" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_help_exits_0(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(capsys, ["plan", "--help"])
    assert code == 0
    assert "--start" in out and "--figure" in out and "exit codes" in out.lower()


# ---------------------------------------------------------------------------------------------
# success


def test_plan_on_flat_ground(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], fast_config: Path
) -> None:
    plan, figure = tmp_path / "plan.json", tmp_path / "plan.png"
    argv = ["plan", FLAT, "--start", "0", "0", "--goal", "0.3", "0", "--config", str(fast_config)]
    argv += ["--out", str(plan)]
    if HAS_FIGURES:
        argv += ["--figure", str(figure)]
    code, out, err = _run(capsys, argv)
    assert code == 0, err
    assert str(plan) in out and "configurations" in out and "planning time" in out
    assert len(out.strip().splitlines()) == 1

    doc = json.loads(plan.read_text())
    assert doc == load_plan(plan)
    assert doc["schema"] == SCHEMA and doc["frame"] == "world"
    for key in ("map", "radius", "start", "goal", "step", "heading", "robot", "planner"):
        assert key in doc
    assert doc["map"]["layout"] == "rows=y,cols=x"
    assert doc["map"]["source"] == FLAT
    assert doc["map"]["resolution"] == pytest.approx(0.01)
    emap = load_map(FLAT, (0.0, 0.0), (0.3, 0.0))
    assert doc["map"]["sha256"] == emap.sha256()
    assert doc["map"]["shape"] == list(emap.shape)
    assert doc["map"]["origin"] == pytest.approx(list(emap.origin))
    assert doc["radius"] == pytest.approx(RADIUS)
    assert doc["start"] == [0.0, 0.0] and doc["goal"] == [0.3, 0.0]
    assert doc["step"] == pytest.approx(0.015) and doc["planner"]["step"] == doc["step"]
    assert doc["planner"]["beam_width"] == 4  # from --config
    assert doc["heading"] == pytest.approx(0.0)
    assert doc["robot"]["geometry"]["wheel_radius"] == pytest.approx(RADIUS)
    assert doc["planning_time"] >= 0.0

    confs = doc["configurations"]
    assert len(confs) >= 2
    assert confs[0]["s"] == pytest.approx(0.0) and confs[-1]["s"] == pytest.approx(0.3)
    for c in confs:
        assert set(CONFIGURATION_FIELDS) <= set(c)
        for key in ("pitch", "roll", "alpha_l", "alpha_r", "beta_l", "beta_r", "yaw"):
            assert abs(c[key]) < math.radians(0.5), (key, c)
        for point in (c["s_l2"], c["s_r2"]):
            assert point[2] == pytest.approx(RADIUS, abs=1e-3)
        assert c["s_l2"][1] == pytest.approx(0.06) and c["s_r2"][1] == pytest.approx(-0.06)
        assert c["support"] == {"left": True, "right": True}
        assert c["stability_margin"] > 0.0
        assert c["clearance"] >= -0.002
    q = dicts_to_configurations(confs)
    assert q.shape == (len(confs), 10)
    assert q[:, 2] == pytest.approx(RADIUS, abs=1e-3)
    assert q[:, 1] == pytest.approx(0.0, abs=1e-9)
    assert list(tmp_path.glob(".*tmp*")) == []
    if HAS_FIGURES:
        assert figure.stat().st_size > 0
        assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------------------------------------
# refusal


def test_no_path_exits_3(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], fast_config: Path
) -> None:
    wall = _wall_npz(tmp_path / "wall.npz")
    plan, figure = tmp_path / "plan.json", tmp_path / "plan.png"
    argv = ["plan", str(wall), "--goal", "1.0", "0", "--config", str(fast_config)]
    argv += ["--out", str(plan), "--figure", str(figure)]
    code, _, err = _run(capsys, argv)
    assert code == 3, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    line = lines[0]
    assert line.startswith("flipper plan: no path: s=")
    assert " m position=(" in line and "check=" in line
    s = float(line.split("s=")[1].split()[0])
    assert 0.0 <= s < 0.4  # refused before the wall (at x = 0.4 m)
    assert not plan.exists()
    if HAS_FIGURES:
        assert figure.exists() and figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert list(tmp_path.glob(".*tmp*")) == []


def test_no_path_leaves_an_existing_plan_untouched(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], fast_config: Path
) -> None:
    wall = _wall_npz(tmp_path / "wall.npz")
    plan = tmp_path / "plan.json"
    plan.write_text('{"old": true}\n')
    argv = ["plan", str(wall), "--goal", "1.0", "0", "--config", str(fast_config)]
    code, _, _ = _run(capsys, [*argv, "--out", str(plan)])
    assert code == 3
    assert plan.read_text() == '{"old": true}\n'


# ---------------------------------------------------------------------------------------------
# plan_io


def _valid_doc(tmp_path: Path, capsys: pytest.CaptureFixture[str], config: Path) -> dict[str, Any]:
    plan = tmp_path / "p.json"
    argv = ["plan", FLAT, "--goal", "0.1", "0", "--config", str(config), "--out", str(plan)]
    assert main(argv) == 0
    capsys.readouterr()
    return load_plan(plan)


def test_load_plan_rejects_bad_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], fast_config: Path
) -> None:
    doc = _valid_doc(tmp_path, capsys, fast_config)
    bad = tmp_path / "bad.json"

    def rejects(text: str, word: str) -> None:
        bad.write_text(text)
        with pytest.raises(PlanFileError, match=word):
            load_plan(bad)

    rejects("{not json", "not valid JSON")
    rejects(json.dumps({**doc, "schema": "flipper.plan/0"}), "schema")
    rejects(json.dumps({**doc, "frame": "robot"}), "frame")
    rejects(json.dumps({k: v for k, v in doc.items() if k != "heading"}), "heading")
    rejects(json.dumps({**doc, "map": {**doc["map"], "layout": "rows=x"}}), "layout")
    rejects(json.dumps({**doc, "step": 0}), "step")
    rejects(json.dumps({**doc, "heading": float("nan")}), "non-finite")
    confs = [dict(c) for c in doc["configurations"]]
    confs[1]["pitch"] = "steep"
    rejects(json.dumps({**doc, "configurations": confs}), r"configurations\[1\]\.pitch")
    confs = [dict(c) for c in doc["configurations"]]
    del confs[0]["s_r2"]
    rejects(json.dumps({**doc, "configurations": confs}), "s_r2")
    with pytest.raises(PlanFileError, match="no such file"):
        load_plan(tmp_path / "absent.json")


def test_dicts_to_configurations_round_trip(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], fast_config: Path
) -> None:
    doc = _valid_doc(tmp_path, capsys, fast_config)
    q = dicts_to_configurations(doc["configurations"])
    c0 = doc["configurations"][0]
    assert q[0, :3] == pytest.approx(0.5 * (np.array(c0["s_l2"]) + np.array(c0["s_r2"])))
    with pytest.raises(PlanFileError, match="s_l2"):
        dicts_to_configurations([{"s_l2": [0, 0], "s_r2": [0, 0, 0]}])
    with pytest.raises(PlanFileError, match="missing field 'yaw'"):
        dicts_to_configurations([{"s_l2": [0, 0, 0], "s_r2": [0, 0, 0]}])


def test_write_json_atomic(tmp_path: Path) -> None:
    target = tmp_path / "x.json"
    write_json_atomic(target, {"a": [1.0, 2.0], "b": {"c": True}})
    assert json.loads(target.read_text()) == {"a": [1.0, 2.0], "b": {"c": True}}
    with pytest.raises(ValueError):
        write_json_atomic(target, {"a": float("nan")})
    assert json.loads(target.read_text()) == {"a": [1.0, 2.0], "b": {"c": True}}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.json"]


# ---------------------------------------------------------------------------------------------
# the installed console script


def test_console_script_help() -> None:
    script = Path(sys.executable).with_name("flipper")
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "shared.cli"]
    proc = subprocess.run([*cmd, "--help"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "plan" in proc.stdout and "usage: flipper" in proc.stdout
