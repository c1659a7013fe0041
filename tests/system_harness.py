"""Helpers for the integration tests: real service processes on a free port, a client session.

Nothing here sleeps for a fixed time to let things happen: waits are on liveliness tokens,
on messages arriving, or on conditions polled with a deadline.
"""

from __future__ import annotations

import functools
import io
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import pytest
import zenoh

from shared.client import client_session
from shared.codec import decode, encode
from shared.demo import HOST_STALL_LOOKBACK, free_port, local_env, timeout_stop
from shared.deployment import load_deployment
from shared.host_stalls import HostStallWatch, stalls_overlapping
from shared.keys import Keys
from shared.launcher import Launcher, LaunchSpec, ServiceSpec
from shared.messages import (
    ErrorReply,
    ExecuteReply,
    ExecuteRequest,
    FollowerStatus,
    PlanRequest,
)
from shared.service import subscribe_in_order

COMMANDS = {
    "router": "flipper-router",
    "sim": "flipper-sim",
    "mapper": "flipper-mapper",
    "planner": "flipper-planner",
    "tracker_bridge": "flipper-tracker-bridge",
    "servo_driver": "flipper-servo-driver",
    "follower": "flipper-follower",
    "recorder": "flipper-recorder",
}
# the follower's pose_timeout with the 2x CI margin (METHOD's 50 ms, on a loaded 2-core VM)
# unless a test sets its own: the tests of the 50 ms stop itself do
CI_POSE_TIMEOUT = 0.1  # s
OUTPUT_ON_FAILURE = 20_000  # characters of the services' output shown when a test fails
ALL_WITH_RECORDER = (
    "router",
    "recorder",
    "sim",
    "mapper",
    "planner",
    "tracker_bridge",
    "servo_driver",
    "follower",
)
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

    def __init__(
        self,
        launcher: Launcher,
        session: zenoh.Session,
        output: Output,
        port: int,
        host: HostStallWatch,
    ):
        self.host = host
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
    """Start ``services`` (router first) on a free port; yields a :class:`Stack`. The
    follower's ``pose_timeout`` is ``CI_POSE_TIMEOUT`` unless ``sections`` or ``env`` set it."""
    port = free_port()
    tls = (env or {}).get("FLIPPER_SECURITY__MODE") == "mtls"
    sections = dict(sections or {})
    sections["follower"] = {"pose_timeout": CI_POSE_TIMEOUT, **sections.get("follower", {})}
    full_env = local_env(port, tls=tls, **sections)
    full_env.update(env or {})
    spec = LaunchSpec(services=[ServiceSpec(name=n, command=[COMMANDS[n]]) for n in services])
    out = Output()
    with HostStallWatch() as host:
        launcher = Launcher(spec, None, env=full_env, out=out, log_dir=log_dir)
        try:
            launcher.start()
        except BaseException:
            print(out.text())
            raise
        cfg = load_deployment(None, environ=launcher.env)
        try:
            with client_session(cfg) as session:
                yield Stack(launcher, session, out, port, host)
        except BaseException:
            # the services' output, for pytest's "Captured stdout" of the failing test
            print(out.text()[-OUTPUT_ON_FAILURE:])
            raise
        finally:
            launcher.stop()


class HostFreezeError(Exception):
    """A run stopped on a timeout while the whole host froze (``shared.host_stalls``): the
    follower did what it must, and the run says nothing about the closed loop."""


def assert_run_done(st: Stack, items: list[tuple[float, bytes]], run_id: str | None = None) -> None:
    """The run (``run_id``, or any) ended ``done`` in these follower/status samples;
    HostFreezeError when it stopped on a timeout just after a host stall."""
    for t, data in items:
        s = decode(data, FollowerStatus)
        if (run_id is not None and s.run_id != run_id) or s.state not in ("done", "stopped"):
            continue
        if s.state == "done":
            return
        raise_if_host_froze(st.host, t, s)
        raise AssertionError(f"run {s.run_id} stopped: {s.reason}")
    raise AssertionError(f"run {run_id or ''} has not ended in {len(items)} status samples")


def raise_if_host_froze(host: HostStallWatch, t: float, s: FollowerStatus) -> None:
    """HostFreezeError when status ``s``, received at ``t`` (monotonic), is a stop on a
    timeout within ``HOST_STALL_LOOKBACK`` s after a stall ``host`` saw."""
    if s.state == "stopped" and timeout_stop(s.reason):
        blamed = stalls_overlapping(host.stalls(), t - HOST_STALL_LOOKBACK, t)
        if blamed:
            raise HostFreezeError(
                f"run {s.run_id} stopped ({s.reason}) while the host froze: {blamed}"
            )


F = TypeVar("F", bound=Callable[..., Any])


def rerun_if_host_froze(test: F) -> F:
    """Run the test again (once; with ``tmp_path`` a fresh sub-folder) when it raised
    :class:`HostFreezeError`; a second freeze fails it."""

    @functools.wraps(test)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return test(*args, **kwargs)
        except HostFreezeError as exc:
            warnings.warn(f"{test.__name__}: {exc}; running it again", stacklevel=1)
        if isinstance(kwargs.get("tmp_path"), Path):
            kwargs["tmp_path"] = kwargs["tmp_path"] / "rerun"
            kwargs["tmp_path"].mkdir()
        try:
            return test(*args, **kwargs)
        except HostFreezeError as exc:
            pytest.fail(f"the host froze in both attempts: {exc}")

    return wrapper  # type: ignore[return-value]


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
    """Every sample of a key with its receive time (monotonic); the callback only appends.

    Its receive times follow the order the samples came in, across collectors of several
    keys (``shared.service.subscribe_in_order``): a latency between two keys measures the
    system, not the observer's threads."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.items: list[tuple[float, bytes]] = []
        self._lock = threading.Lock()
        self._sub = subscribe_in_order(session, key, self._cb)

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


# --- runs, as an operator starts and watches them --------------------------------------------


def latest_status(col: Collector) -> FollowerStatus | None:
    """The newest follower/status in ``col``, or None."""
    items = col.snapshot()
    return decode(items[-1][1], FollowerStatus) if items else None


def start_run(
    session: zenoh.Session,
    keys: Keys,
    status: Collector,
    ahead: float,
    since: float = 0.0,
    host: HostStallWatch | None = None,
) -> str:
    """Execute a run ``ahead`` m straight on from the robot's position in a status received
    after ``since`` (monotonic; after a restart of the world, its new position); returns its
    id once the robot follows it (target 3 or later).

    A run that ends before that fails at once, naming its reason: HostFreezeError when it
    stopped on a timeout just after a stall ``host`` saw, else AssertionError."""

    def pos() -> tuple[float, float, float] | None:
        items = [d for t, d in status.snapshot() if t > since]
        return decode(items[-1], FollowerStatus).position if items else None

    p = wait_for(pos, 10, "a pose in the status")
    req = ExecuteRequest(request=PlanRequest(start=(p[0], p[1]), goal=(p[0] + ahead, p[1])))
    replies = list(session.get(keys.follower_execute, payload=encode(req), timeout=60.0))
    assert replies and replies[0].ok is not None, (
        decode(replies[0].err.payload.to_bytes(), ErrorReply) if replies else "no reply"
    )
    run_id = decode(replies[0].ok.payload.to_bytes(), ExecuteReply).run_id

    def following() -> bool:
        items = status.snapshot()
        if not items:
            return False
        t, data = items[-1]
        s = decode(data, FollowerStatus)
        if s.run_id == run_id and s.state in ("done", "stopped"):
            if host is not None:
                raise_if_host_froze(host, t, s)
            raise AssertionError(
                f"run {run_id} ended ({s.state}: {s.reason}) before the robot followed it"
            )
        return s.run_id == run_id and s.state == "following" and s.target_index >= 3

    wait_for(following, 60, "the robot following its plan")
    return run_id


def run_end(status: Collector, run_id: str, timeout: float) -> FollowerStatus:
    """The first status of run ``run_id`` that is ``done`` or ``stopped``."""

    def end() -> FollowerStatus | None:
        for _, d in status.snapshot():
            s = decode(d, FollowerStatus)
            if s.run_id == run_id and s.state in ("done", "stopped"):
                return s
        return None

    return wait_for(end, timeout, f"run {run_id} to end")


def short_run_done(st: Stack, ahead: float = 0.3, timeout: float = 60.0) -> str:
    """A run ``ahead`` m straight on from where the robot is, followed to its end, which must
    be ``done`` (HostFreezeError when it stopped on a timeout after a host stall); its id."""
    status = Collector(st.session, st.keys.follower_status)
    try:
        run_id = start_run(st.session, st.keys, status, ahead=ahead, host=st.host)
        run_end(status, run_id, timeout)
        assert_run_done(st, status.snapshot(), run_id)
        return run_id
    finally:
        status.close()
