"""Why a session's first plan queries are slow: Zenoh's shared memory (prints figures).

A router, a queryable answering every query with ``--size`` bytes (a plan reply is tens of
kB) and a querier, each its own process on loopback, as the services are (fresh processes for
each run). The querier times ``--queries`` round trips, 50 ms apart, in four runs that
alternate between ``transport/shared_memory/enabled`` false in the router's configuration (in
a deployment: ``[zenoh.extra] "transport.shared_memory.enabled" = false``, which every session
takes; the sessions are configured as the services' are) and the defaults (shared memory on:
payloads of 3 KiB and more go through it, ``../shared/docs/ZENOH.md``).

Usage: python benchmarks/bench_first_reply.py [--size 40000] [--queries 8]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench_hop import session  # noqa: E402  (this folder: the services' session config)

from shared.demo import free_port  # noqa: E402

KEY = "bench/first_reply"


def _session(role: str, port: int, shm: bool) -> zenoh.Session:
    extra = {} if shm else {"zenoh": {"extra": {"transport.shared_memory.enabled": False}}}
    return session(role == "router", port, **extra)


def _serve(role: str, port: int, shm: bool, size: int, seconds: float) -> None:
    with _session(role, port, shm) as zs:
        if role == "queryable":
            reply = b"x" * size

            def answer(query: zenoh.Query) -> None:
                query.reply(KEY, reply)

            zs.declare_queryable(KEY, answer)
        time.sleep(seconds)


def _query(port: int, queries: int) -> None:
    """The querier (its own process, fresh in each mode): prints the round trips (ms)."""
    with _session("querier", port, True) as zs:
        time.sleep(1.0)  # the queryable's declaration reaches the router
        out = []
        for _ in range(queries):
            t0 = time.perf_counter()
            replies = list(zs.get(KEY, timeout=5.0))
            out.append(1e3 * (time.perf_counter() - t0))
            if not replies or replies[0].ok is None:
                raise RuntimeError("no reply from the queryable")
            time.sleep(0.05)
        print(json.dumps(out))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=40000, help="reply bytes")
    ap.add_argument("--queries", type=int, default=8)
    ap.add_argument("--role", choices=("router", "queryable", "querier"), help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--no-shm", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    seconds = 5.0 + 0.1 * args.queries  # the router's and queryable's lifetime
    if args.role == "querier":
        _query(args.port, args.queries)
        return 0
    if args.role:
        _serve(args.role, args.port, not args.no_shm, args.size, seconds)
        return 0
    print(f"round trips of {args.queries} queries answered with {args.size} bytes (ms)")
    for shm in (False, True, False, True):
        port = free_port()
        procs = []
        for role in ("router", "queryable", "querier"):
            cmd = [sys.executable, __file__, "--role", role, "--port", str(port)]
            cmd += ["--size", str(args.size), "--queries", str(args.queries)]
            cmd += [] if shm else ["--no-shm"]
            procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True))
            time.sleep(0.7)
        try:
            out, _ = procs[-1].communicate(timeout=seconds + 30)
            if procs[-1].returncode != 0:
                raise RuntimeError(f"the querier failed (exit {procs[-1].returncode})")
            times = json.loads(out)
        finally:
            for p in procs:
                p.wait(timeout=seconds + 30)
        label = "shared memory on (default)" if shm else "shared memory off at the router"
        print(f"  {label:34s} " + " ".join(f"{t:6.2f}" for t in times))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
