"""``flipper-planner``: answers ``plan`` queries with the core planner on the latest map.

- Keeps the latest ``map/inflated`` (queried at start, then followed by subscription; decoded
  on the service's own thread, never in a Zenoh callback).
- ``plan`` queries are served in parallel by a pool of ``[planner] workers`` threads
  (``shared.service.QueryServer``); each query gets its own Planner, so they share nothing
  mutable. Every query gets exactly one answer: the plan (the CLI's plan document plus
  ``map_epoch``, ``map_seq``, ``planning_time``) or ``reply_err`` with an
  :class:`~shared.messages.ErrorReply` whose ``error`` is one of ``ERROR_CODES``.
- ``robot_mismatch`` when the map was inflated by another radius than this robot's wheel.
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from shared.cli import BadInputError, load_planner_config
from shared.codec import MessageError, decode, encode
from shared.contact import warm_up
from shared.deployment import DeploymentConfig
from shared.elevation import ElevationMap, MapError
from shared.map_wire import map_from_message
from shared.messages import ErrorReply, InflatedMapMessage, PlanReply, PlanRequest
from shared.plan_io import plan_to_dict
from shared.planner import PlanInputError, Planner
from shared.planner_config import PlannerConfig
from shared.robot import RobotModel, load_robot
from shared.service import LatestValue, QueryServer, ServiceContext, log_limited, main_of

log = logging.getLogger("flipper.planner")

RADIUS_TOLERANCE = 1e-9


@dataclass(frozen=True)
class LiveMap:
    inflated: ElevationMap
    radius: float
    epoch: str
    seq: int
    sha256: str


def _err(code: str, message: str, **extra: Any) -> bytes:
    return encode(ErrorReply(error=code, message=message, **extra))


class PlanService:
    """The query handler; ``live`` is swapped by the map thread (a reference assignment)."""

    def __init__(self, robot: RobotModel, cfg: PlannerConfig, plan_key: str) -> None:
        self.robot = robot
        self.cfg = cfg
        self.plan_key = plan_key
        self.live: LiveMap | None = None

    def handle(self, query: zenoh.Query) -> None:
        payload = query.payload
        if payload is None:
            query.reply_err(_err("bad_request", "the plan query has no payload"))
            return
        try:
            req = decode(payload.to_bytes(), PlanRequest)
        except MessageError as exc:
            log_limited(log, "bad_request", logging.WARNING, "bad plan request: %s", exc)
            query.reply_err(_err("bad_request", str(exc)))
            return
        live = self.live
        if live is None:
            query.reply_err(_err("no_map", "the planner has no map yet (is the mapper up?)"))
            return
        r = self.robot.geometry.wheel_radius
        if abs(live.radius - r) > RADIUS_TOLERANCE:
            query.reply_err(
                _err(
                    "robot_mismatch",
                    f"the map is inflated by {live.radius:g} m, this robot's wheel radius is "
                    f"{r:g} m",
                )
            )
            return
        query.reply(self.plan_key, self.plan(req, live))

    def plan(self, req: PlanRequest, live: LiveMap) -> bytes:
        """The encoded ok reply, or raises _RefusedError with the encoded error."""
        cfg = self.cfg
        if req.step is not None:
            try:
                cfg = PlannerConfig.model_validate({**cfg.model_dump(), "step": req.step})
            except ValueError as exc:
                raise _RefusedError(_err("bad_request", f"step {req.step:g}: {exc}")) from None
        start = (float(req.start[0]), float(req.start[1]))
        goal = (float(req.goal[0]), float(req.goal[1]))
        for name, (x, y) in (("start", start), ("goal", goal)):
            if not live.inflated.contains(np.array(x), np.array(y)):
                x0, x1, y0, y1 = live.inflated.extent
                raise _RefusedError(
                    _err(
                        "outside_map",
                        f"{name} ({x:.3f}, {y:.3f}) is outside the map "
                        f"(x {x0:.3f}..{x1:.3f}, y {y0:.3f}..{y1:.3f})",
                    )
                )
        q0 = None if req.start_configuration is None else np.array(req.start_configuration)
        t0 = time.perf_counter()
        try:
            result = Planner(live.inflated, self.robot, cfg).plan(start, goal, q0)
        except PlanInputError as exc:
            raise _RefusedError(_err("bad_request", str(exc))) from None
        planning_time = time.perf_counter() - t0
        if result.refusal is not None:
            ref = result.refusal
            log.info("no path: %s", ref.message)
            raise _RefusedError(
                _err(
                    "no_path",
                    ref.message,
                    x=float(ref.s),
                    position=(float(ref.position[0]), float(ref.position[1])),
                    check=str(ref.check),
                )
            )
        doc = plan_to_dict(
            result,
            emap=live.inflated,
            inflated=live.inflated,
            robot=self.robot,
            start=start,
            goal=goal,
            step=cfg.step,
            cfg=cfg,
            map_sha256=live.sha256,
        )
        doc["planning_time"] = planning_time
        log.info(
            "plan %s -> %s: %d configurations in %.2f s (map %s/%d)",
            start,
            goal,
            len(doc["configurations"]),
            planning_time,
            live.epoch,
            live.seq,
        )
        return encode(PlanReply(**doc, map_epoch=live.epoch, map_seq=live.seq))


class _RefusedError(Exception):
    def __init__(self, payload: bytes) -> None:
        super().__init__("refused")
        self.payload = payload


def _handle(service: PlanService) -> Any:
    def handle(query: zenoh.Query) -> None:
        try:
            service.handle(query)
        except _RefusedError as r:
            query.reply_err(r.payload)

    return handle


def _live_from(payload: bytes) -> LiveMap:
    """The map of a ``map/inflated`` payload; MessageError when it is not a valid message
    or its map is not usable (all unknown, too small, infinite heights: ``MapError``)."""
    msg = decode(payload, InflatedMapMessage)
    try:
        emap = map_from_message(msg)
    except MapError as exc:
        raise MessageError(f"unusable map: {exc}") from None
    return LiveMap(emap, msg.radius, msg.epoch, msg.seq, msg.sha256)


def _fetch_map(ctx: ServiceContext, timeout: float) -> LiveMap | None:
    """The mapper's current inflated map by query, or None when nobody answers in time."""
    deadline = time.monotonic() + timeout
    while not ctx.stop.is_set() and time.monotonic() < deadline:
        replies = ctx.session.get(ctx.keys.map_inflated, timeout=2.0)
        for reply in replies:
            if reply.ok is not None:
                try:
                    return _live_from(reply.ok.payload.to_bytes())
                except MessageError as exc:
                    log_limited(log, "map", logging.WARNING, "bad map reply: %s", exc)
        ctx.stop.wait(0.2)
    return None


def _body(ctx: ServiceContext) -> None:
    pc = ctx.cfg.planner
    robot = load_robot(pc.robot)
    cfg = load_planner_config(Path(pc.planner_config) if pc.planner_config else None)
    service = PlanService(robot, cfg, ctx.keys.plan)
    maps = LatestValue()
    sub = ctx.session.declare_subscriber(ctx.keys.map_inflated, maps.callback)
    server = QueryServer(
        ctx.session,
        ctx.keys.plan,
        _handle(service),
        workers=pc.workers,
        log=ctx.log,
        internal_reply=lambda m: _err("internal", m),
        busy_reply=lambda: _err("busy", "every planner worker is busy; try again"),
        max_pending=4 * pc.workers,
    )
    try:
        live = _fetch_map(ctx, pc.map_wait)
        if live is not None:
            service.live = live
            ctx.log.info("map %s/%d (%s)", live.epoch, live.seq, live.inflated.source)
        else:
            ctx.log.warning("no map within %g s; answering no_map until one arrives", pc.map_wait)
        ctx.log.info("planner kernels ready in %.2f s", warm_up())
        ctx.ready()
        seen = 0
        while not ctx.stop.is_set():
            item = maps.wait_newer(seen, timeout=0.2)
            if item is None:
                continue
            seen = item.count
            try:
                live = _live_from(item.payload)
            except MessageError as exc:
                log_limited(ctx.log, "map", logging.WARNING, "map/inflated ignored: %s", exc)
                continue
            old = service.live
            if old is None or (old.epoch, old.seq) != (live.epoch, live.seq):
                service.live = live
                ctx.log.info("map %s/%d (%s)", live.epoch, live.seq, live.inflated.source)
    finally:
        sub.undeclare()
        server.close()


def _args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", help="robot TOML file (default: the built-in robot)")
    p.add_argument("--planner-config", help="planner TOML file (default: built-in settings)")
    p.add_argument("--workers", type=int, help="plan queries served in parallel")


def _over(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "planner.robot": args.robot,
        "planner.planner_config": args.planner_config,
        "planner.workers": args.workers,
    }


def _check(cfg: DeploymentConfig) -> None:
    load_robot(cfg.planner.robot)
    try:
        pc = cfg.planner.planner_config
        load_planner_config(Path(pc) if pc else None)
    except BadInputError as exc:
        raise ValueError(str(exc)) from None


main = main_of(
    "planner",
    "Answers plan queries with the configuration-space planner.",
    _body,
    _args,
    _over,
    _check,
)


if __name__ == "__main__":
    raise SystemExit(main(None))
