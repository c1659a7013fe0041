"""``flipper-tracker-bridge``: republishes the motion-capture pose as ``tracker/pose``.

Sources (``[tracker_bridge] source``):

- ``sim``: the simulated world's ``sim/mocap``, republished as it arrives;
- ``replay``: the authors' real OptiTrack runs (ROS 1 bags, ``services.tracker_bridge.replay``),
  at the recorded rate, optionally looped, aligned so the run starts at the world origin
  facing +x (or with an explicit mocap-to-world transform); ``source_stamp`` is the bag's
  own (2019) time;
- ``natnet``: Motive's NatNet stream (``services.tracker_bridge.natnet_source``: our own
  rigid-body codec for NatNet 3.x/4.x, unicast or multicast, Y-up or Z-up).

Dropouts (no frame for ``dropout_timeout``) and invalid frames are logged (rate-limited);
an invalid frame is republished with ``valid: false`` so consumers know tracking is lost.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable
from typing import Any, Protocol

from shared.codec import MessageError, decode, encode
from shared.deployment import DeploymentConfig
from shared.messages import Pose
from shared.service import LatestValue, ServiceContext, log_limited, main_of

log = logging.getLogger("flipper.tracker_bridge")

Publish = Callable[[Pose], None]


class PoseSource(Protocol):
    """Where poses come from; ``run`` publishes each one until ``ctx.stop`` is set."""

    def run(self, ctx: ServiceContext, publish: Publish) -> None: ...


class SimSource:
    """``sim/mocap`` -> ``tracker/pose``."""

    def run(self, ctx: ServiceContext, publish: Publish) -> None:
        frames = LatestValue(ctx.clock)
        sub = ctx.session.declare_subscriber(ctx.keys.sim_mocap, frames.callback)
        timeout = ctx.cfg.tracker_bridge.dropout_timeout
        seen = 0
        last_t: float | None = None
        try:
            while not ctx.stop.is_set():
                item = frames.wait_newer(seen, timeout)
                if item is None:
                    if last_t is not None:
                        gap = ctx.clock.now() - last_t
                        log_limited(
                            ctx.log,
                            "dropout",
                            logging.WARNING,
                            "dropout: no sim/mocap frame for %.0f ms",
                            1e3 * gap,
                        )
                    continue
                seen = item.count
                last_t = item.t
                try:
                    frame = decode(item.payload, Pose)
                except MessageError as exc:
                    log_limited(ctx.log, "bad", logging.WARNING, "sim/mocap ignored: %s", exc)
                    continue
                if not frame.valid:
                    log_limited(ctx.log, "invalid", logging.WARNING, "invalid mocap frame")
                publish(
                    Pose(
                        position=frame.position,
                        orientation=frame.orientation,
                        source_stamp=frame.source_stamp,
                        valid=frame.valid,
                    )
                )
        finally:
            sub.undeclare()


def make_source(cfg: DeploymentConfig) -> PoseSource:
    tc = cfg.tracker_bridge
    if tc.source == "sim":
        return SimSource()
    if tc.source == "replay":
        from services.tracker_bridge.replay_source import ReplaySource

        return ReplaySource(cfg)
    from services.tracker_bridge.natnet_source import NatNetSource

    return NatNetSource(cfg)


def _body(ctx: ServiceContext) -> None:
    source = make_source(ctx.cfg)
    pub = ctx.session.declare_publisher(ctx.keys.tracker_pose, express=True)

    def publish(pose: Pose) -> None:
        pub.put(encode(pose))

    ctx.ready()
    try:
        source.run(ctx, publish)
    finally:
        pub.undeclare()


def _args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--source", choices=("sim", "replay", "natnet"), help="pose source")
    p.add_argument("--bag", help="bag file for --source replay")
    p.add_argument(
        "--loop", action="store_true", default=None, help="replay: start over at the end"
    )


def _over(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "tracker_bridge.source": args.source,
        "tracker_bridge.replay_bag": args.bag,
        "tracker_bridge.replay_loop": args.loop,
    }


def _check(cfg: DeploymentConfig) -> None:
    tc = cfg.tracker_bridge
    if tc.source == "natnet":
        from services.tracker_bridge.natnet_source import NatNetSource

        NatNetSource(cfg)  # validates mocap_to_world; opens no socket
    if tc.source == "replay":
        if tc.replay_bag is None:
            raise ValueError("tracker_bridge.source replay needs replay_bag (--bag FILE)")
        from services.tracker_bridge.replay_source import ReplaySource

        ReplaySource(cfg)  # loads and aligns the bag: errors now, not after the session opened


main = main_of(
    "tracker_bridge",
    "Republishes the motion-capture pose (sim, replay, natnet) as tracker/pose.",
    _body,
    _args,
    _over,
    _check,
)


if __name__ == "__main__":
    raise SystemExit(main(None))
