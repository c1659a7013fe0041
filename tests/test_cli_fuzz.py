"""Bad files everywhere the CLI reads them (issue 6): property-based (hypothesis).

Maps (.npz), robot files (TOML) and plan files (JSON), each as random bytes, as a real file
cut short, and as a real file with one entry replaced by junk: every one is either accepted
or refused with the module's own error (the CLI: exit 2 and nothing written); none raises
anything else (the CLI's exit 1, "internal error")."""

from __future__ import annotations

import contextlib
import io
import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as hs

from shared.cli import EXIT_BAD_INPUT, EXIT_NO_PATH, EXIT_OK, main
from shared.plan_io import PlanFileError, load_plan
from shared.robot import DEFAULT_ROBOT_FILE, RobotFileError, load_robot

FUZZ = settings(
    max_examples=60,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
_junk = (
    hs.none()
    | hs.booleans()
    | hs.integers(min_value=-(10**12), max_value=10**12)
    | hs.floats(allow_nan=True, allow_infinity=True)
    | hs.text(max_size=12)
    | hs.lists(hs.floats(allow_nan=True, allow_infinity=True), max_size=4)
    | hs.dictionaries(hs.text(max_size=5), hs.integers(), max_size=3)
)


def _npz(arrays: dict[str, Any]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


_GOOD_MAP = {
    "heights": np.zeros((60, 80)),
    "resolution": np.float64(0.05),
    "origin": np.array([-0.5, -1.5]),
}
_arrays = hs.one_of(
    hs.just(np.zeros(0)),
    hs.just(np.full((3, 3), np.nan)),
    hs.just(np.array(["a", "b"])),
    hs.just(np.zeros((2, 2, 2))),
    hs.floats(allow_nan=True, allow_infinity=True).map(np.float64),
    hs.lists(hs.floats(allow_nan=True, allow_infinity=True), min_size=1, max_size=6).map(np.array),
)


@hs.composite
def _map_files(draw: hs.DrawFn) -> bytes:
    kind = draw(hs.sampled_from(["bytes", "cut", "field", "extra", "missing"]))
    good = _npz(_GOOD_MAP)
    if kind == "bytes":
        return draw(hs.binary(max_size=300))
    if kind == "cut":
        return good[: draw(hs.integers(min_value=0, max_value=len(good) - 1))]
    arrays = dict(_GOOD_MAP)
    name = draw(hs.sampled_from(sorted(arrays)))
    if kind == "field":
        arrays[name] = draw(_arrays)
    elif kind == "extra":
        arrays[draw(hs.text(alphabet="abcxyz_", min_size=1, max_size=6))] = np.zeros(2)
    else:
        del arrays[name]
    return _npz(arrays)


@FUZZ
@given(data=_map_files())
def test_flipper_plan_on_a_bad_map_exits_2_and_writes_nothing(tmp_path: Path, data: bytes) -> None:
    src = tmp_path / "map.npz"
    src.write_bytes(data)
    out, fig = tmp_path / "plan.json", tmp_path / "plan.png"
    out.unlink(missing_ok=True)
    fig.unlink(missing_ok=True)
    code = main(
        ["plan", str(src), "--start", "0", "0", "--goal", "1", "0", "--out", str(out),
         "--figure", str(fig)]
    )  # fmt: skip
    assert code in (EXIT_OK, EXIT_BAD_INPUT, EXIT_NO_PATH), code
    if code == EXIT_BAD_INPUT:
        assert not out.exists() and not fig.exists()


_GOOD_ROBOT = DEFAULT_ROBOT_FILE.read_text(encoding="utf-8")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    return json.dumps(v) if not isinstance(v, dict) else "{}"


@hs.composite
def _robot_files(draw: hs.DrawFn) -> str:
    kind = draw(hs.sampled_from(["text", "cut", "field"]))
    if kind == "text":
        return draw(hs.text(max_size=200))
    if kind == "cut":
        return _GOOD_ROBOT[: draw(hs.integers(min_value=0, max_value=len(_GOOD_ROBOT) - 1))]
    lines = _GOOD_ROBOT.splitlines()
    keyed = [i for i, ln in enumerate(lines) if "=" in ln and not ln.lstrip().startswith("#")]
    i = draw(hs.sampled_from(keyed))
    key = lines[i].split("=", 1)[0]
    value = draw(_junk)
    lines[i] = f"{key}= {_toml_value(value) if value is not None else ''}"
    return "\n".join(lines) + "\n"


@FUZZ
@given(text=_robot_files())
def test_a_bad_robot_file_is_a_robot_file_error(tmp_path: Path, text: str) -> None:
    p = tmp_path / "robot.toml"
    p.write_text(text, encoding="utf-8")
    try:
        load_robot(p)
    except RobotFileError as exc:
        assert str(p) in str(exc) or "robot" in str(exc)


def _good_plan(tmp_path: Path) -> dict[str, Any]:
    out = tmp_path / "good.json"
    assert main(["plan", "flat", "--goal", "0.3", "0", "--out", str(out)]) == EXIT_OK
    return json.loads(out.read_text(encoding="utf-8"))


_PLAN: dict[str, Any] = {}


@hs.composite
def _plan_docs(draw: hs.DrawFn) -> str:
    kind = draw(hs.sampled_from(["bytes", "cut", "top", "config"]))
    text = json.dumps(_PLAN)
    if kind == "bytes":
        return draw(hs.text(max_size=200))
    if kind == "cut":
        return text[: draw(hs.integers(min_value=0, max_value=len(text) - 1))]
    doc = json.loads(text)
    if kind == "top":
        doc[draw(hs.sampled_from(sorted(doc)))] = draw(_junk)
    else:
        c = doc["configurations"][draw(hs.integers(0, len(doc["configurations"]) - 1))]
        c[draw(hs.sampled_from(sorted(c)))] = draw(_junk)
    return json.dumps(doc, allow_nan=True)


def test_a_bad_plan_file_is_a_plan_file_error(tmp_path: Path) -> None:
    _PLAN.update(_good_plan(tmp_path))

    @FUZZ
    @given(text=_plan_docs())
    def check(text: str) -> None:
        p = tmp_path / "plan.json"
        p.write_text(text, encoding="utf-8")
        with contextlib.suppress(PlanFileError):  # anything else fails the test
            load_plan(p)

    check()
    assert tomllib.loads(_GOOD_ROBOT)  # the robot fuzz started from a valid file
