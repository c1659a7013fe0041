"""``flipper-mapper``: publishes the elevation and inflated maps, answers map queries, applies
patches.

- Loads the map of ``[mapper] map`` (any MAP form ``flipper plan`` accepts), inflates it by the
  robot's wheel radius, and publishes ``map/elevation`` and ``map/inflated`` (congestion
  control BLOCK) at start and after every change; ``seq`` counts changes of both, ``epoch`` is
  random per start.
- Answers queries on both keys with the latest map.
- ``map/patch``: a sub-rectangle on the map's grid and inside it (NaN marks unknown); the
  mapper writes it, re-inflates only the touched window (``shared.inflation.update_inflated``)
  and publishes both maps with the next ``seq``. Anything else is logged (rate-limited) and
  dropped, and the mapper keeps serving.
"""

from __future__ import annotations

import argparse
import logging
import secrets
import threading
import time
from typing import Any

import numpy as np
import zenoh

from shared.codec import MessageError, decode, encode
from shared.deployment import DeploymentConfig
from shared.elevation import ElevationMap, MapError
from shared.inflation import inflate_map, update_inflated
from shared.map_wire import PatchError, inflated_message, map_message, patch_heights, patch_window
from shared.maps import load_map
from shared.messages import ErrorReply, MapPatch
from shared.robot import load_robot
from shared.service import QueryServer, SampleQueue, ServiceContext, log_limited, main_of

log = logging.getLogger("flipper.mapper")

PATCH_QUEUE = 64  # map patches waiting for re-inflation; beyond, the oldest is dropped (logged)


class MapState:
    """The mapper's maps; every change bumps ``seq``. Thread-safe."""

    def __init__(self, emap: ElevationMap, radius: float) -> None:
        self.radius = radius
        self.epoch = secrets.token_hex(8)
        self.seq = 0
        self._lock = threading.Lock()
        self._heights = np.array(emap.heights, dtype=np.float64)
        self._res = emap.resolution
        self._origin = emap.origin
        self._source = emap.source
        self._inflated = np.array(inflate_map(emap, radius).heights, dtype=np.float64)
        self._encode()

    def emap(self) -> ElevationMap:
        return ElevationMap(self._heights, self._res, self._origin, source=self._source)

    def _encode(self) -> None:
        emap = self.emap()
        sha = emap.sha256()
        inflated = emap.with_heights(self._inflated, source=self._source)
        self.elevation_payload = encode(
            map_message(emap, epoch=self.epoch, seq=self.seq, sha256=sha)
        )
        self.inflated_payload = encode(
            inflated_message(
                inflated, radius=self.radius, epoch=self.epoch, seq=self.seq, sha256=sha
            )
        )

    def apply(self, patch: MapPatch) -> tuple[slice, slice]:
        """Write the patch, re-inflate its window, bump seq; PatchError when it does not fit."""
        with self._lock:
            rows, cols = patch_window(self.emap(), patch)
            self._heights[rows, cols] = patch_heights(patch)
            window = update_inflated(
                self._heights, self._inflated, self._res, self.radius, rows, cols
            )
            self.seq += 1
            self._encode()
            return window

    def payloads(self) -> tuple[bytes, bytes]:
        with self._lock:
            return self.elevation_payload, self.inflated_payload


def _internal(msg: str) -> bytes:
    return encode(ErrorReply(error="internal", message=msg))


def _body(ctx: ServiceContext) -> None:
    mc = ctx.cfg.mapper
    robot = load_robot(mc.robot)
    t0 = time.perf_counter()
    emap = load_map(mc.map, tuple(mc.start), tuple(mc.goal))  # type: ignore[arg-type]
    state = MapState(emap, robot.geometry.wheel_radius)
    ctx.log.info(
        "map %s: %d x %d cells at %g m, inflated by %g m in %.2f s (epoch %s)",
        emap.source,
        *emap.shape,
        emap.resolution,
        state.radius,
        time.perf_counter() - t0,
        state.epoch,
    )
    k = ctx.keys
    pub_elev = ctx.session.declare_publisher(
        k.map_elevation, congestion_control=zenoh.CongestionControl.BLOCK
    )
    pub_infl = ctx.session.declare_publisher(
        k.map_inflated, congestion_control=zenoh.CongestionControl.BLOCK
    )

    def publish() -> None:
        elev, infl = state.payloads()
        pub_elev.put(elev)
        pub_infl.put(infl)

    def answer(which: str) -> Any:
        def handle(query: zenoh.Query) -> None:
            elev, infl = state.payloads()
            query.reply(
                k.map_elevation if which == "elevation" else k.map_inflated,
                elev if which == "elevation" else infl,
            )

        return handle

    servers = [
        QueryServer(
            ctx.session,
            k.map_elevation,
            answer("elevation"),
            workers=1,
            log=ctx.log,
            internal_reply=_internal,
        ),
        QueryServer(
            ctx.session,
            k.map_inflated,
            answer("inflated"),
            workers=1,
            log=ctx.log,
            internal_reply=_internal,
        ),
    ]
    patches = SampleQueue(PATCH_QUEUE)
    sub = ctx.session.declare_subscriber(k.map_patch, patches.callback)
    publish()
    ctx.ready()
    dropped_seen = 0
    try:
        while not ctx.stop.is_set():
            item = patches.get(timeout=0.1)
            if patches.dropped != dropped_seen:  # a burst faster than re-inflation
                log_limited(
                    ctx.log,
                    "dropped",
                    logging.WARNING,
                    "%d map patches dropped so far (the oldest, queue of %d full): the map"
                    " misses them",
                    patches.dropped,
                    PATCH_QUEUE,
                )
                dropped_seen = patches.dropped
            if item is None:
                continue
            try:
                patch = decode(item.payload, MapPatch)
                t1 = time.perf_counter()
                rows, cols = state.apply(patch)
            except (MessageError, PatchError, ValueError) as exc:
                log_limited(ctx.log, "patch", logging.WARNING, "map/patch rejected: %s", exc)
                continue
            publish()
            ctx.log.info(
                "patch %s at (%g, %g): seq %d, re-inflated rows %d..%d cols %d..%d in %.1f ms",
                patch.shape,
                *patch.origin,
                state.seq,
                rows.start,
                rows.stop - 1,
                cols.start,
                cols.stop - 1,
                1e3 * (time.perf_counter() - t1),
            )
    finally:
        sub.undeclare()
        for s in servers:
            s.close()


def _args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--map", help="MAP: scenario spec (step:angle=20), .npz or the authors' .png")
    p.add_argument("--robot", help="robot TOML file (default: the built-in robot)")


def _over(args: argparse.Namespace) -> dict[str, Any]:
    return {"mapper.map": args.map, "mapper.robot": args.robot}


def _check(cfg: DeploymentConfig) -> None:
    try:
        load_map(cfg.mapper.map, tuple(cfg.mapper.start), tuple(cfg.mapper.goal))  # type: ignore[arg-type]
    except MapError as exc:
        raise ValueError(f"mapper.map: {exc}") from None
    load_robot(cfg.mapper.robot)


main = main_of(
    "mapper",
    "Publishes the elevation and inflated maps, answers queries, applies patches.",
    _body,
    _args,
    _over,
    _check,
)

if __name__ == "__main__":
    raise SystemExit(main(None))
