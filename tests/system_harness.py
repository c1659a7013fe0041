"""Helpers for the integration tests: real service processes on a free port, a client session.

Nothing here sleeps for a fixed time to let things happen: waits are on liveliness tokens,
on messages arriving, or on conditions polled with a deadline.
"""

from __future__ import annotations

import io
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import zenoh

from shared.client import client_session
from shared.demo import free_port, local_env
from shared.deployment import load_deployment
from shared.keys import Keys
from shared.launcher import Launcher, LaunchSpec, ServiceSpec

COMMANDS = {
    "router": "flipper-router",
    "sim": "flipper-sim",
    "mapper": "flipper-mapper",
    "planner": "flipper-planner",
    "tracker_bridge": "flipper-tracker-bridge",
    "servo_driver": "flipper-servo-driver",
    "follower": "flipper-follower",
}
ALL = ("router", "sim", "mapper", "planner", "tracker_bridge", "servo_driver", "follower")


class Output(io.StringIO):
    """Collects the services' prefixed output (thread-safe enough for tests)."""

    def __init__(self) -> None:
        super().__init__()
        self.lock = threading.Lock()

    def write(self, s: str) -> int:
        with self.lock:
            return super().write(s)

    def text(self) -> str:
        with self.lock:
            return self.getvalue()


class Stack:
    """A running set of services and a client session to them."""

    def __init__(self, launcher: Launcher, session: zenoh.Session, output: Output, port: int):
        self.launcher = launcher
        self.session = session
        self.output = output
        self.port = port
        self.keys = Keys(launcher.cfg.zenoh.prefix)
        self.cfg = launcher.cfg

    def child(self, name: str) -> Any:
        for c in self.launcher.children:
            if c.spec.name == name:
                return c.proc
        raise KeyError(name)

    def alive(self, name: str) -> bool:
        for reply in self.session.liveliness().get(self.keys.alive(name), timeout=1.0):
            if reply.ok is not None:
                return True
        return False


@contextmanager
def stack(
    services: Sequence[str] = ALL,
    *,
    env: dict[str, str] | None = None,
    sections: dict[str, dict[str, Any]] | None = None,
    log_dir: Path | None = None,
) -> Iterator[Stack]:
    """Start ``services`` (router first) on a free port; yields a :class:`Stack`."""
    port = free_port()
    full_env = local_env(port, **(sections or {}))
    full_env.update(env or {})
    spec = LaunchSpec(
        services=[ServiceSpec(name=n, command=[COMMANDS[n]]) for n in services],
        ready_timeout=60.0,
    )
    out = Output()
    launcher = Launcher(spec, None, env=full_env, out=out, log_dir=log_dir)
    try:
        launcher.start()
    except BaseException:
        print(out.text())
        raise
    cfg = load_deployment(None, environ=launcher.env)
    try:
        with client_session(cfg) as session:
            yield Stack(launcher, session, out, port)
    finally:
        launcher.stop()


def wait_for(cond: Callable[[], Any], timeout: float, what: str, period: float = 0.01) -> Any:
    """Poll ``cond`` until it is truthy (returns its value); AssertionError after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(period)


class Collector:
    """Every sample of a key with its receive time (monotonic); the callback only appends."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.items: list[tuple[float, bytes]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(key, self._cb)

    def _cb(self, sample: zenoh.Sample) -> None:
        t = time.monotonic()
        data = sample.payload.to_bytes()
        with self._lock:
            self.items.append((t, data))

    def snapshot(self) -> list[tuple[float, bytes]]:
        with self._lock:
            return list(self.items)

    def close(self) -> None:
        self._sub.undeclare()
