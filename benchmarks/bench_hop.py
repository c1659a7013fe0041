"""One Zenoh hop's share of the command period's tail (prints figures; not a test).

A 100 Hz publisher (a bare timer thread, as ``bench_timer.py``), a router and a subscriber,
each its own process on loopback as the services are. The subscriber's loop wakes on each
sample, either as the services do (``shared.service.LatestValue``: a callback stores the
sample, the loop thread waits on it) or on a Zenoh ``RingChannel(1)`` (the loop blocks in
``recv``), and records its wake times: their period (p50/p99) and the latency from the
publisher's send (same host, same monotonic clock). The control path has three such hops from
the world's mocap to the servo driver's command (world, bridge, follower, each through the
router), so this is the floor each of them adds on this host.

Usage: python benchmarks/bench_hop.py [--seconds 12] [--runs 2]
"""

from __future__ import annotations

import argparse
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from shared.client import client_session  # noqa: E402
from shared.demo import free_port, local_env  # noqa: E402
from shared.deployment import load_deployment  # noqa: E402
from shared.service import LatestValue, open_session, zenoh_config  # noqa: E402

KEY = "bench/hop"
PERIOD = 0.01


def session(router: bool, port: int, **sections: dict[str, Any]) -> zenoh.Session:
    """The router's or a client's session on ``port``, configured as the services' are
    (``shared.service.zenoh_config``; ``sections``: deployment settings, as ``local_env``)."""
    cfg = load_deployment(environ=local_env(port, **sections))
    if not router:
        return client_session(cfg)
    conf = zenoh_config(cfg, mode="router", connect=[], listen=cfg.zenoh.router_listen)
    return open_session(conf, "router")


def _router(port: int, seconds: float) -> None:
    with session(True, port):
        time.sleep(seconds)


def _publish(port: int, seconds: float) -> None:
    with session(False, port) as zs:
        pub = zs.declare_publisher(KEY, express=True)
        time.sleep(1.0)  # the subscriber's declaration reaches the router
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < seconds:
            k += 1
            delay = t0 + k * PERIOD - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            pub.put(struct.pack("<d", time.monotonic()))
        for _ in range(20):  # the end (an empty sample), until the subscriber surely has it
            pub.put(b"")
            time.sleep(PERIOD)


def _subscribe(
    port: int, seconds: float, ring: bool, publisher: subprocess.Popen[bytes]
) -> tuple[np.ndarray, np.ndarray]:
    wakes: list[float] = []
    sent: list[float] = []
    with session(False, port) as zs:
        done = threading.Event()

        def end_when_gone() -> None:
            # should the publisher die (or hang) before its end sample, this session sends
            # one to itself
            try:
                publisher.wait(timeout=seconds)
            except subprocess.TimeoutExpired:
                publisher.kill()
            if not done.wait(0.5):
                zs.put(KEY, b"")

        threading.Thread(target=end_when_gone, daemon=True).start()
        if ring:
            sub = zs.declare_subscriber(KEY, zenoh.handlers.RingChannel(1))
            while payload := sub.recv().payload.to_bytes():
                wakes.append(time.monotonic())
                sent.append(struct.unpack("<d", payload)[0])
        else:
            holder = LatestValue()
            zs.declare_subscriber(KEY, holder.callback)
            seen = 0
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                item = holder.wait_newer(seen, 0.1)
                if item is None:
                    continue
                if not item.payload:
                    break
                seen = item.count
                wakes.append(time.monotonic())
                sent.append(struct.unpack("<d", item.payload)[0])
        done.set()
    w = np.asarray(wakes)
    return 1e3 * np.diff(w), 1e3 * (w - np.asarray(sent))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=12.0)
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--role", choices=("router", "publisher"), help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "router":
        _router(args.port, args.seconds + 4.0)
        return 0
    if args.role == "publisher":
        _publish(args.port, args.seconds)
        return 0
    print(f"a 100 Hz publisher -> router -> subscriber, {args.seconds:g} s per run")
    for _ in range(args.runs):
        for ring in (False, True):
            port = free_port()
            base = [sys.executable, __file__, "--port", str(port), "--seconds"]
            router = subprocess.Popen([*base, str(args.seconds), "--role", "router"])
            time.sleep(0.7)
            publisher = subprocess.Popen([*base, str(args.seconds), "--role", "publisher"])
            try:
                period, latency = _subscribe(port, args.seconds + 10.0, ring, publisher)
            finally:
                publisher.wait(timeout=60)
                router.wait(timeout=60)
            how = "RingChannel recv" if ring else "LatestValue (the services')"
            print(
                f"  {how:28s} period p50 {np.percentile(period, 50):6.2f} ms"
                f" p99 {np.percentile(period, 99):6.2f} ms   latency p50"
                f" {np.percentile(latency, 50):5.2f} ms p99 {np.percentile(latency, 99):5.2f} ms"
                f"  (max period {period.max():5.1f} ms, {latency.size} samples)"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
