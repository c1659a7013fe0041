"""``flipper experiment``: the paper's experiment table, run in the MuJoCo world.

Per case (a map: by default the paper's step, ramp and iramp rotated 0 to 45 deg by 5 deg):

1. plan from the origin to the run's end (0.687 m ahead, METHOD section 7) with the given
   planner settings (a refusal is the case's answer: every run of it fails);
2. follow the plan in closed loop in the MuJoCo world (``services.sim.lockstep``: the
   follower's control law and the servo driver's limits and watchdog, stepped with the world
   on its clock) from an ensemble of perturbed starts (lateral +-``lateral`` m, yaw
   +-``yaw`` deg, seeded) at each friction;
3. the same with the **baseline**: the straight path to the run's end with the flippers held
   at one fixed posture (no planning), so the table shows what planning buys.

A run succeeds when the follower reaches ``done``, the robot never rolled over, S_middle,2
stayed in the corridor and ends within 3 cm and 5 deg (yaw, pitch and roll) of the path's
last configuration. Each run also records its peak pitch and roll, peak flipper torques and
its position and orientation errors along the run (the run report's figures).

Output in OUT: ``results.md`` (the success table in the paper's form, beside the paper's
real-robot table and the baseline's), ``results.png`` (heat maps of the three), ``results.json``
(every run), ``runs/<case>/<variant>-mu<friction>-<k>.json`` (one file per run: what makes the
experiment resumable, a run already there is not run again), ``plans/<case>.json`` and
``cases/<case>/`` (the main job's report of each case's first planned run).
"""

from __future__ import annotations

import argparse
import concurrent.futures as futures
import hashlib
import json
import math
import multiprocessing
import os
import re
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shared.deployment import MAX_SIM_SPEED

RUN_END = 0.687  # m ahead of the start (METHOD section 7)
KINDS = ("step", "ramp", "iramp")
ANGLES = tuple(range(0, 50, 5))
FINAL_ANGLE_TOLERANCE = math.radians(5.0)
# METHOD section 7: 1 success, 0 failure, None not tried
PAPER_TABLE: dict[str, dict[int, int | None]] = {
    "step": {0: 1, 5: 1, 10: 1, 15: 1, 20: 1, 25: 1, 30: 1, 35: 0, 40: None, 45: None},
    "ramp": {0: 1, 5: 1, 10: 1, 15: 1, 20: 1, 25: 1, 30: 0, 35: None, 40: None, 45: None},
    "iramp": {0: 1, 5: 1, 10: 1, 15: 1, 20: 1, 25: 0, 30: 0, 35: 0, 40: None, 45: None},
}
VARIANTS = ("planned", "baseline")
# lockstep: the follower's control law, the servo driver's core and the world in one process
# on the world's clock; stack: every service as its own process on sim/clock (METHOD 8)
ENGINES = ("lockstep", "stack")
CPUS = os.cpu_count() or 1


class ExperimentError(ValueError):
    """Bad experiment input (a case, a setting, an output folder of other settings)."""


@dataclass(frozen=True)
class Case:
    """One map of the table: its MAP spec and, for the paper's cases, kind and angle."""

    spec: str
    kind: str | None = None
    angle: int | None = None

    @property
    def slug(self) -> str:
        return re.sub(r"[^A-Za-z0-9_.-]+", "_", self.spec).strip("_")


def paper_cases() -> list[Case]:
    return [Case(f"{k}:angle={a}", k, a) for k in KINDS for a in ANGLES]


def parse_cases(text: str) -> list[Case]:
    """``paper`` (the 30 cases) or a ``;``-separated list of MAP specs (``step:angle=20``,
    ``ramp:angle=5,high=0.15``, a ``.npz`` or authors' PNG path)."""
    if text.strip() == "paper":
        return paper_cases()
    out = []
    for spec in (s.strip() for s in text.split(";")):
        if not spec:
            continue
        m = re.fullmatch(r"(step|ramp|iramp):angle=(\d+)", spec)
        out.append(Case(spec, m.group(1), int(m.group(2))) if m else Case(spec))
    if not out:
        raise ExperimentError("no case given")
    if len({c.slug for c in out}) != len(out):
        raise ExperimentError("two cases have the same name")
    return out


@dataclass(frozen=True)
class Settings:
    """What a run's result depends on (besides its case, variant, friction and start)."""

    starts: int = 3
    lateral: float = 0.01  # m, +- of the perturbed starts
    yaw: float = 2.0  # deg, +-
    seed: int = 0
    goal: float = RUN_END
    baseline_posture: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    max_time: float = 90.0  # s of world time per run
    planner: dict[str, Any] = field(default_factory=dict)
    follower: dict[str, Any] = field(default_factory=dict)
    sim: dict[str, Any] = field(default_factory=dict)
    engine: str = "lockstep"  # ENGINES: in-process on the world's clock, or the services
    speed: float = 10.0  # engine stack: the world's pace at most (simulated s per wall s)

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise ExperimentError(f"engine {self.engine!r}: one of {', '.join(ENGINES)}")
        if not 0 < self.speed <= MAX_SIM_SPEED:
            raise ExperimentError(f"speed {self.speed:g}: must be in (0, {MAX_SIM_SPEED:g}]")

    def key(self) -> str:
        text = json.dumps(asdict(self), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def perturbations(n: int, seed: int, lateral: float, yaw_deg: float) -> np.ndarray:
    """(n, 2) start offsets: lateral (m) and yaw (rad), uniform in the +- ranges, seeded."""
    rng = np.random.default_rng(seed)
    out = np.column_stack(
        [rng.uniform(-lateral, lateral, n), np.radians(rng.uniform(-yaw_deg, yaw_deg, n))]
    )
    return np.asarray(out, dtype=np.float64)


# ---------------------------------------------------------------------------------------------
# one case's paths


def _planned_doc(case: Case, settings: Settings) -> dict[str, Any]:
    """The plan document, or ``{"refusal": {...}}`` when the planner refuses."""
    from shared.contact import warm_up
    from shared.inflation import inflate_map
    from shared.maps import load_map
    from shared.plan_io import refusal_to_dict
    from shared.planner import Planner
    from shared.planner_config import PlannerConfig
    from shared.robot import load_robot

    warm_up()
    robot = load_robot(None)
    cfg = PlannerConfig(**settings.planner)
    start, goal = (0.0, 0.0), (settings.goal, 0.0)
    emap = load_map(case.spec, start, goal)
    inflated = inflate_map(emap, robot.geometry.wheel_radius)
    t0 = time.perf_counter()
    result = Planner(inflated, robot, cfg).plan(start, goal)
    took = time.perf_counter() - t0
    if result.refusal is not None:
        return {"refusal": refusal_to_dict(result.refusal), "planning_time": took}
    return _document(result, emap, inflated, settings)


def _document(result: Any, emap: Any, inflated: Any, settings: Settings) -> dict[str, Any]:
    """The plan document of a path from the origin to the run's end on ``emap``."""
    from shared.plan_io import plan_to_dict
    from shared.planner_config import PlannerConfig
    from shared.robot import load_robot

    cfg = PlannerConfig(**settings.planner)
    return plan_to_dict(
        result,
        emap=emap,
        inflated=inflated,
        robot=load_robot(None),
        start=(0.0, 0.0),
        goal=(settings.goal, 0.0),
        step=cfg.step,
        cfg=cfg,
    )


def baseline_doc(spec: str, settings: Settings) -> dict[str, Any]:
    """The straight path from the origin to the run's end, every ``step`` m, O on the inflated
    ground (the terrain's top under it), level, with the flippers at the baseline posture:
    a plan document made without planning (``planner.name`` says so)."""
    from shared.checks import Checker
    from shared.contact import Grid
    from shared.inflation import inflate_map
    from shared.kinematics import ALPHA_L, NQ, OX, OY, OZ
    from shared.maps import load_map
    from shared.planner import PlanResult
    from shared.planner_config import PlannerConfig
    from shared.robot import load_robot

    robot = load_robot(None)
    cfg = PlannerConfig(**settings.planner)
    start, goal = (0.0, 0.0), (settings.goal, 0.0)
    emap = load_map(spec, start, goal)
    inflated = inflate_map(emap, robot.geometry.wheel_radius)
    s = np.append(np.arange(0.0, settings.goal, cfg.step), settings.goal)
    q = np.zeros((s.size, NQ))
    q[:, OX] = s
    grid = Grid(np.asarray(inflated.heights), inflated.resolution, inflated.origin)
    q[:, OZ] = np.nan_to_num(grid.at(q[:, OX], q[:, OY]), nan=robot.geometry.wheel_radius)
    q[:, ALPHA_L:] = np.asarray(settings.baseline_posture)
    assessment = Checker(grid, robot, cfg).assess(q)
    doc = _document(PlanResult(q, s, assessment, 0.0), emap, inflated, settings)
    doc["planner"] = {"name": "baseline: straight path, flippers held", "step": cfg.step}
    doc["planning_time"] = 0.0
    return doc


# ---------------------------------------------------------------------------------------------
# one run


def _run(
    doc: dict[str, Any],
    case: Case,
    friction: float,
    offset: tuple[float, float],
    settings: Settings,
    seed: int,
    logs: Path,
) -> tuple[dict[str, Any], Any]:
    """One closed-loop run; (its JSON-ready result, its RunLog). ``logs``: where the stack
    engine's services write their logs."""
    from services.sim.lockstep import OUTCOME_DONE, OUTCOME_ROLLOVER, run_lockstep
    from services.sim.main import Mocap
    from services.sim.mjcf import physics_settings
    from services.sim.mujoco_world import MujocoWorld
    from shared.deployment import FollowerConfig, SimConfig
    from shared.kinematics import FLIPPER_NAMES, FLIPPERS, PITCH, ROLL, YAW
    from shared.maps import load_map
    from shared.plan_io import dicts_to_configurations
    from shared.pose import wrap_angle
    from shared.robot import load_robot
    from shared.run_report import analyse_run, run_summary

    robot = load_robot(None)
    sim = {**settings.sim, "physics": "mujoco", "friction": friction, "seed": seed}
    q0 = dicts_to_configurations(doc["configurations"][:1])[0]
    flippers0 = q0[list(FLIPPERS)]
    lateral, yaw = offset
    if settings.engine == "stack":
        from shared.stack_run import as_run_result, run_plan_on_stack

        stack_run = run_plan_on_stack(
            doc,
            map_spec=case.spec,
            map_goal=settings.goal,
            sim={**sim, "start": [0.0, lateral, yaw], "start_flippers": list(flippers0)},
            follower=settings.follower,
            speed=settings.speed,
            logs=logs,
            max_time=settings.max_time,
        )
        r = as_run_result(stack_run, robot)
    else:
        sc = SimConfig(**sim)
        emap = load_map(case.spec, (0.0, 0.0), (settings.goal, 0.0))
        world = MujocoWorld(emap, robot, sc, physics_settings(sc), 0.0, lateral, yaw, flippers0)
        mocap = Mocap(sc.mocap_noise_position, sc.mocap_noise_angle, sc.mocap_latency, seed)
        fc = FollowerConfig(**settings.follower)
        r = run_lockstep(
            doc, world, robot, fc, rate=sc.rate, mocap=mocap, max_time=settings.max_time
        )
    summary = run_summary(doc, r.log, robot)
    a = analyse_run(doc, r.log, robot)
    last = dicts_to_configurations(doc["configurations"][-1:])[0]
    q = r.final_q
    angle_err = max(
        abs(float(wrap_angle(q[YAW] - last[YAW]))),
        abs(float(q[PITCH] - last[PITCH])),
        abs(float(q[ROLL] - last[ROLL])),
    )
    checks = {
        "done": r.outcome == OUTCOME_DONE,
        "no_rollover": r.outcome != OUTCOME_ROLLOVER,
        "corridor": bool(summary["checks"]["corridor"]),
        "final_position": bool(summary["checks"]["final_position"]),
        "final_angles": angle_err <= FINAL_ANGLE_TOLERANCE,
    }
    result = {
        "case": case.spec,
        "engine": settings.engine,
        "friction": friction,
        "start_offset": {"lateral": lateral, "yaw": yaw},
        "seed": seed,
        "success": all(checks.values()),
        "checks": checks,
        "outcome": r.outcome,
        "reason": r.reason,
        "final_s": summary["final_s"],
        "final_position_error": summary["final_position_error"],
        "final_angle_error": angle_err,
        "max_lateral_error": summary["max_lateral_error"],
        "rms_lateral_error": summary["rms_lateral_error"],
        "max_pitch_error": summary["max_pitch_error"],
        "max_roll_error": summary["max_roll_error"],
        "max_yaw_error": summary["max_yaw_error"],
        "peak_pitch": r.peak_pitch,
        "peak_roll": r.peak_roll,
        "peak_flipper_torque": dict(zip(FLIPPER_NAMES, map(float, r.peak_torques), strict=True)),
        "sim_time": r.sim_time,
        "wall_time": r.wall_time,
        "real_time_factor": r.real_time_factor,
        "target_index": int(a.target[-1]) if a.target.size else 0,
        "configurations": len(doc["configurations"]),
    }
    return _clean(result), r.log


def _clean(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if isinstance(v, float | np.floating):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    return v


@dataclass(frozen=True)
class Job:
    case: Case
    variant: str
    friction: float
    k: int

    def path(self, out: Path) -> Path:
        return out / "runs" / self.case.slug / f"{self.variant}-mu{self.friction:g}-{self.k}.json"


def _run_job(
    job: Job, doc: dict[str, Any], settings: Settings, out: Path, report: bool
) -> dict[str, Any]:
    """Run one job (in a worker process) and write its file; returns its result."""
    from shared.plan_io import write_json_atomic

    offsets = perturbations(
        settings.starts, settings.seed + _case_seed(job.case), settings.lateral, settings.yaw
    )
    lateral, yaw = (float(v) for v in offsets[job.k])
    seed = settings.seed * 1000 + job.k
    logs = job.path(out).with_name(job.path(out).stem + "-logs")
    result, log = _run(doc, job.case, job.friction, (lateral, yaw), settings, seed, logs)
    result.update({"variant": job.variant, "start": job.k, "settings": settings.key()})
    if report:
        from services.sim.mjcf import physics_settings
        from services.sim.render import render_run
        from shared.deployment import SimConfig
        from shared.maps import load_map
        from shared.robot import load_robot
        from shared.run_report import write_run_report

        case_dir = out / "cases" / job.case.slug
        robot = load_robot(None)
        write_run_report(doc, log, robot, case_dir, extra={"experiment_run": job.path(out).name})
        sc = SimConfig(**{**settings.sim, "physics": "mujoco", "friction": job.friction})
        emap = load_map(job.case.spec, (0.0, 0.0), (settings.goal, 0.0))
        try:
            render_run(log, emap, robot, physics_settings(sc), case_dir)
        except Exception as exc:  # noqa: BLE001 - a renderer failure costs the picture only
            result["render"] = f"not made: {type(exc).__name__}: {exc}"
    path = job.path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, result)
    return result


def _case_seed(case: Case) -> int:
    return int(hashlib.sha256(case.spec.encode()).hexdigest()[:6], 16)


def _plan_job(case: Case, settings: Settings, out: Path) -> dict[str, Any]:
    from shared.plan_io import write_json_atomic

    path = out / "plans" / f"{case.slug}.json"
    if path.is_file():
        doc = json.loads(path.read_text(encoding="utf-8"))
        if doc.get("experiment_settings") == settings.key():
            return dict(doc)
    doc = _planned_doc(case, settings)
    doc["experiment_settings"] = settings.key()
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, doc)
    return doc


def _without_marker(doc: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in doc.items() if k != "experiment_settings"}


# ---------------------------------------------------------------------------------------------
# the experiment


def run_experiment(
    cases: Sequence[Case],
    frictions: Sequence[float],
    settings: Settings,
    out: Path,
    *,
    jobs: int = 1,
    progress: Any = None,
) -> list[dict[str, Any]]:
    """Every run of the experiment (those already in ``out`` are read, not run again), and the
    tables written. ``progress(text)`` is told about each run as it ends."""
    say = progress or (lambda text: None)
    if settings.engine == "stack" and jobs != 1:
        raise ExperimentError(
            f"--jobs {jobs}: the stack engine runs one stack at a time (each is seven 100 Hz"
            " processes; two do not fit on this machine's cores)"
        )
    out.mkdir(parents=True, exist_ok=True)
    marker = out / "settings.json"
    if marker.is_file():
        old = json.loads(marker.read_text(encoding="utf-8"))
        if old.get("key") != settings.key():
            raise ExperimentError(
                f"{out} holds an experiment with other settings ({marker}); use another --out"
            )
    else:
        marker.write_text(json.dumps({"key": settings.key(), **asdict(settings)}, indent=2))
    results: list[dict[str, Any]] = []
    todo: list[tuple[Job, dict[str, Any]]] = []
    t0 = time.monotonic()
    # spawn, not fork: a process forked while its parent holds a Zenoh session hangs in its
    # own session (ZENOH.md), and the stack engine's workers open one
    spawn = multiprocessing.get_context("spawn")
    with futures.ProcessPoolExecutor(max_workers=jobs, mp_context=spawn) as pool:
        plans = dict(
            zip(
                cases,
                pool.map(_plan_job, cases, [settings] * len(cases), [out] * len(cases)),
                strict=True,
            )
        )
        for case in cases:
            doc = plans[case]
            refused = "refusal" in doc
            say(
                f"{case.spec}: "
                + (
                    f"refused ({doc['refusal']['check']} at s = {doc['refusal']['s']:.3f} m)"
                    if refused
                    else f"planned, {len(doc['configurations'])} configurations"
                )
            )
            base: dict[str, Any] | None = None  # made when a baseline run is still to do
            for friction in frictions:
                for k in range(settings.starts):
                    for variant in VARIANTS:
                        job = Job(case, variant, float(friction), k)
                        path = job.path(out)
                        if path.is_file():
                            done = json.loads(path.read_text(encoding="utf-8"))
                            if done.get("settings") == settings.key():
                                results.append(done)
                                continue
                        if variant == "planned" and refused:
                            results.append(_refused_result(job, doc, settings))
                            continue
                        if variant == "planned":
                            todo.append((job, _without_marker(doc)))
                            continue
                        base = base or baseline_doc(case.spec, settings)
                        todo.append((job, base))
        total = len(todo)
        say(f"{len(results)} runs already done, {total} to run ({jobs} at a time)")
        pending = {
            pool.submit(
                _run_job,
                job,
                d,
                settings,
                out,
                job.variant == "planned" and job.k == 0 and job.friction == frictions[0],
            ): job
            for job, d in todo
        }
        for n, fut in enumerate(futures.as_completed(pending), start=1):
            job = pending[fut]
            r = fut.result()
            results.append(r)
            verdict = (
                "success"
                if r["success"]
                else f"FAILED ({r['outcome']}{': ' + r['reason'] if r['reason'] else ''})"
            )
            say(
                f"[{n}/{total}] {job.case.spec} {job.variant} mu {job.friction:g} start {job.k}: "
                f"{verdict}, s = {r['final_s'] or 0:.3f} m, {r['wall_time']:.1f} s "
                f"(RTF {r['real_time_factor']:.1f}; {time.monotonic() - t0:.0f} s in all)"
            )
    write_tables(results, cases, frictions, out)
    return results


def _refused_result(job: Job, doc: dict[str, Any], settings: Settings) -> dict[str, Any]:
    return {
        "case": job.case.spec,
        "variant": job.variant,
        "friction": job.friction,
        "start": job.k,
        "success": False,
        "outcome": "refused",
        "reason": doc["refusal"]["message"],
        "settings": settings.key(),
    }


# ---------------------------------------------------------------------------------------------
# tables


def _cell(results: list[dict[str, Any]]) -> tuple[int, int]:
    return sum(1 for r in results if r["success"]), len(results)


def _grid(
    results: list[dict[str, Any]], variant: str, friction: float
) -> dict[tuple[str, int], tuple[int, int]]:
    out = {}
    for kind in KINDS:
        for a in ANGLES:
            rs = [
                r
                for r in results
                if r["case"] == f"{kind}:angle={a}"
                and r["variant"] == variant
                and r["friction"] == friction
            ]
            if rs:
                out[(kind, a)] = _cell(rs)
    return out


def table_markdown(
    results: list[dict[str, Any]], cases: Sequence[Case], frictions: Sequence[float]
) -> str:
    """The success tables (successes / runs per case), the paper's beside them."""
    lines: list[str] = []
    head = "|       | " + " | ".join(str(a) for a in ANGLES) + " |"
    rule = "|---|" + "---|" * len(ANGLES)
    for friction in frictions:
        for variant in VARIANTS:
            grid = _grid(results, variant, float(friction))
            if not grid:
                continue
            title = "planned" if variant == "planned" else "baseline: flippers held, no planning"
            lines += [
                f"**Simulation, {title}, friction {friction:g}** (successes / runs)",
                "",
                head,
                rule,
            ]
            for kind in KINDS:
                cells = [
                    f"{grid[(kind, a)][0]}/{grid[(kind, a)][1]}" if (kind, a) in grid else " "
                    for a in ANGLES
                ]
                lines.append(f"| {kind} | " + " | ".join(cells) + " |")
            lines.append("")
    lines += ["**The paper's real robot** (1 success, 0 failure, - not tried)", "", head, rule]
    for kind in KINDS:
        cells = ["-" if PAPER_TABLE[kind][a] is None else str(PAPER_TABLE[kind][a]) for a in ANGLES]
        lines.append(f"| {kind} | " + " | ".join(cells) + " |")
    lines.append("")
    for friction in frictions:
        why = disagreements(results, float(friction))
        if why:
            lines += [
                f"**Where the simulation (planned, friction {friction:g}) and the paper disagree**",
                "",
            ]
            lines += [f"- {w}" for w in why]
            lines.append("")
    others = [c for c in cases if c.kind is None]
    if others:
        lines += [
            "**Other cases** (successes / runs)",
            "",
            "| case | variant | friction | result |",
            "|---|---|---|---|",
        ]
        for c in others:
            for friction in frictions:
                for variant in VARIANTS:
                    rs = [
                        r
                        for r in results
                        if r["case"] == c.spec
                        and r["variant"] == variant
                        and r["friction"] == friction
                    ]
                    if rs:
                        ok, n = _cell(rs)
                        lines.append(f"| {c.spec} | {variant} | {friction:g} | {ok}/{n} |")
        lines.append("")
    return "\n".join(lines)


def _why(runs: list[dict[str, Any]], crossed: bool) -> str:
    """What the runs of one case did, in a sentence: how they crossed (``crossed``: most
    did), or the commonest way they failed."""
    failed = [r for r in runs if not r["success"]]
    if crossed:
        good = [r for r in runs if r["success"]]
        pitch = max(abs(r.get("peak_pitch") or 0.0) for r in good)
        roll = max(abs(r.get("peak_roll") or 0.0) for r in good)
        return (
            f"{len(good)} of {len(runs)} simulated runs crossed (peak pitch "
            f"{math.degrees(pitch):.0f} deg, roll {math.degrees(roll):.0f} deg): the simulated "
            f"robot is more forgiving here"
        )
    modes: dict[str, list[dict[str, Any]]] = {}
    for r in failed:
        if r["outcome"] == "refused":
            key = "refused"
        elif r["outcome"] == "done":
            bad = [k for k, v in r.get("checks", {}).items() if not v]
            key = "done but " + ", ".join(bad)
        else:
            key = r["outcome"] + (": " + r["reason"].split(":")[0] if r.get("reason") else "")
        modes.setdefault(key, []).append(r)
    key, rs = max(modes.items(), key=lambda kv: len(kv[1]))
    n = f"{len(rs)} of {len(runs)}"
    s_values = [r["final_s"] for r in rs if r.get("final_s") is not None]
    if not s_values:
        where = ""
    elif max(s_values) - min(s_values) < 0.0005:
        where = f" at s = {min(s_values):.3f} m"
    else:
        where = f" at s = {min(s_values):.3f} to {max(s_values):.3f} m"
    if key == "refused":
        return f"the planner refused it ({rs[0]['reason']})"
    if key.startswith("done but"):
        errs = [1e3 * r["final_position_error"] for r in rs if r.get("final_position_error")]
        extra = f" (final errors {min(errs):.0f} to {max(errs):.0f} mm)" if errs else ""
        return f"{n} runs reached the end but failed {key[9:]}{extra}"
    if key.startswith("stalled"):
        return f"{n} runs stalled{where}: the tracks turned, the robot did not advance"
    if key.startswith("stopped: corridor"):
        return f"{n} runs left the 5 cm corridor{where}, sliding sideways"
    if key.startswith("rollover"):
        return f"{n} runs rolled over{where}"
    return f"{n} runs ended {key}{where}"


def disagreements(results: list[dict[str, Any]], friction: float) -> list[str]:
    """A sentence per paper case whose simulated verdict (most runs) differs from the paper's
    real robot, saying what the simulated runs did."""
    out = []
    for kind in KINDS:
        for a in ANGLES:
            paper = PAPER_TABLE[kind][a]
            runs = [
                r
                for r in results
                if r["case"] == f"{kind}:angle={a}"
                and r["variant"] == "planned"
                and r["friction"] == friction
            ]
            if paper is None or not runs:
                continue
            ok = sum(r["success"] for r in runs)
            sim = 1 if 2 * ok > len(runs) else 0
            if sim != paper:
                verdict = "succeeded" if paper else "failed"
                here = f"{ok}/{len(runs)}"
                why = _why(runs, sim == 1)
                out.append(f"{kind} {a} deg (the paper's robot {verdict}, here {here}): {why}.")
    return out


def write_tables(
    results: list[dict[str, Any]], cases: Sequence[Case], frictions: Sequence[float], out: Path
) -> None:
    from shared.plan_io import write_json_atomic

    (out / "results.md").write_text(table_markdown(results, cases, frictions), encoding="utf-8")
    write_json_atomic(
        out / "results.json",
        {
            "runs": sorted(
                results, key=lambda r: (r["case"], r["variant"], r["friction"], r["start"])
            )
        },
    )
    _heat_map(results, frictions, out / "results.png")


def _heat_map(results: list[dict[str, Any]], frictions: Sequence[float], path: Path) -> None:
    from matplotlib.figure import Figure

    from shared.run_report import save_figure

    panels: list[tuple[str, dict[tuple[str, int], float]]] = []
    for friction in frictions:
        for variant in VARIANTS:
            grid = _grid(results, variant, float(friction))
            if grid:
                name = "planned" if variant == "planned" else "baseline (flippers held)"
                panels.append(
                    (
                        f"simulation, {name}, friction {friction:g}",
                        {k: ok / n for k, (ok, n) in grid.items()},
                    )
                )
    paper = {(k, a): float(v) for k in KINDS for a, v in PAPER_TABLE[k].items() if v is not None}
    panels.append(("the paper's real robot", paper))
    fig = Figure(figsize=(11, 2.2 * len(panels) + 0.6), layout="constrained")
    axes = fig.subplots(len(panels), 1, squeeze=False)[:, 0]
    for ax, (title, rates) in zip(axes, panels, strict=True):
        data = np.full((len(KINDS), len(ANGLES)), np.nan)
        for (kind, a), v in rates.items():
            data[KINDS.index(kind), ANGLES.index(a)] = v
        im = ax.imshow(data, vmin=0, vmax=1, cmap="RdYlGn", aspect="auto")
        for i in range(len(KINDS)):
            for j in range(len(ANGLES)):
                v = data[i, j]
                ax.text(
                    j,
                    i,
                    "-"
                    if np.isnan(v)
                    else f"{v:.2f}".rstrip("0").rstrip(".")
                    if v not in (0, 1)
                    else f"{int(v)}",
                    ha="center",
                    va="center",
                    fontsize=9,
                )
        ax.set_xticks(range(len(ANGLES)), [f"{a} deg" for a in ANGLES])
        ax.set_yticks(range(len(KINDS)), KINDS)
        ax.set_title(title, fontsize=10)
    fig.colorbar(im, ax=list(axes), shrink=0.6, label="success rate")
    save_figure(fig, path)


# ---------------------------------------------------------------------------------------------
# the command


def _cmd_experiment(args: argparse.Namespace) -> int:
    prog = "flipper experiment"
    try:
        cases = parse_cases(args.cases)
        frictions = [float(v) for v in args.friction.split(",")]
        if any(not (f > 0 and math.isfinite(f)) for f in frictions):
            raise ExperimentError(f"--friction: positive numbers, got {args.friction!r}")
        if args.starts < 1:
            raise ExperimentError(f"--starts must be at least 1, got {args.starts}")
        planner: dict[str, Any] = {}
        if args.planner_config is not None:
            from shared.cli import load_planner_config

            planner = load_planner_config(args.planner_config).model_dump(mode="json")
        settings = Settings(
            starts=args.starts,
            seed=args.seed,
            planner=planner,
            max_time=args.max_time,
            engine=args.engine,
            speed=args.speed,
        )
        jobs = args.jobs if args.jobs is not None else (1 if args.engine == "stack" else CPUS)
        if jobs < 1:
            raise ExperimentError(f"--jobs must be at least 1, got {jobs}")
        from shared.maps import load_map

        for c in cases:
            load_map(c.spec, (0.0, 0.0), (settings.goal, 0.0))  # bad maps fail before any run
    except (ExperimentError, ValueError, OSError) as exc:
        sys.stderr.write(f"{prog}: error: {' '.join(str(exc).split())}\n")
        return 2

    def say(text: str) -> None:
        sys.stdout.write(f"{prog}: {text}\n")
        sys.stdout.flush()

    t0 = time.monotonic()
    try:
        results = run_experiment(cases, frictions, settings, args.out, jobs=jobs, progress=say)
    except ExperimentError as exc:
        sys.stderr.write(f"{prog}: error: {exc}\n")
        return 2
    ok = sum(1 for r in results if r["success"] and r["variant"] == "planned")
    n = sum(1 for r in results if r["variant"] == "planned")
    took = time.monotonic() - t0
    tables = f"{args.out}/results.md, results.png"
    say(f"{ok}/{n} planned runs succeeded; tables in {tables} ({took:.0f} s)")
    return 0


def add_experiment_command(sub: Any) -> None:
    p = sub.add_parser(
        "experiment",
        help="the paper's experiment table in the MuJoCo world (planned and baseline runs)",
        description="The paper's experiment table in the MuJoCo world: per case, plan, then"
        " follow the plan in closed loop from perturbed starts, and the same with the baseline"
        " (the straight path, flippers held); writes a table beside the paper's real runs.",
    )
    p.add_argument(
        "--cases",
        default="paper",
        help="'paper' (step, ramp, iramp at 0..45 deg: 30 cases) or MAP specs separated by ';'",
    )
    p.add_argument("--starts", type=int, default=3, help="perturbed starts per case (default 3)")
    p.add_argument(
        "--friction",
        default="0.7",
        help="friction, or a comma-separated sweep (default %(default)s)",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the starts and the mocap noise (default 0)"
    )
    p.add_argument("--planner-config", type=Path, help="TOML of planner settings")
    p.add_argument(
        "--max-time", type=float, default=90.0, help="s of world time per run (default %(default)s)"
    )
    p.add_argument(
        "--engine",
        choices=ENGINES,
        default="lockstep",
        help="lockstep: the follower's control law and the world in one process on the world's"
        " clock (default); stack: every service as its own process on sim/clock",
    )
    p.add_argument(
        "--speed",
        type=float,
        default=10.0,
        help="--engine stack: the world's pace at most, simulated s per wall s (default 10;"
        " in lockstep the services' answers set it)",
    )
    p.add_argument(
        "--jobs",
        type=int,
        help=f"runs at a time (default: {CPUS} with lockstep; the stack engine runs one)",
    )
    p.add_argument("--out", type=Path, required=True, help="output folder (resumable)")
    p.set_defaults(func=_cmd_experiment)


__all__ = [
    "PAPER_TABLE",
    "Case",
    "ExperimentError",
    "Settings",
    "add_experiment_command",
    "baseline_doc",
    "paper_cases",
    "parse_cases",
    "perturbations",
    "run_experiment",
    "table_markdown",
]
