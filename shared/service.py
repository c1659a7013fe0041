"""What every service process shares: its command line, its Zenoh session, its lifetime.

- :func:`service_parser` gives the common options (``--config``, ``--prefix``, ``--connect``,
  ``--listen``, ``--mode``, ``--log-level``); :func:`deployment_from_args` merges them over the
  deployment file and the environment (``shared.deployment``).
- :func:`zenoh_config` builds the session configuration: client mode behind the router by
  default, multicast scouting off, the lease from the deployment, and with ``[security]
  mode`` ``"mtls"`` or ``"usrpwd"`` the session's certificate or password (the router: also
  its user dictionary or listening certificate, and the access-control policy;
  ``shared.security``).
- :func:`run_service` opens the session (failing fast when the router is unreachable),
  runs the service's body, which declares the liveliness token ``<prefix>/alive/<name>``
  (``ctx.ready()``) once it can serve, until
  SIGINT/SIGTERM (or the body returns), and closes the session on every way out.
- :class:`RateLimiter` / :func:`log_limited`: at most one log line per key per second, so a
  flood of bad messages cannot flood the log.
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from typing import Any

import zenoh

from shared.clock import MONOTONIC, Clock, ManualClock, SimClock
from shared.codec import set_max_message_bytes
from shared.deployment import (
    OPERATOR,
    SERVICE_NAMES,
    DeploymentConfig,
    DeploymentError,
    is_simulated,
    load_deployment,
)
from shared.keys import Keys
from shared.scheduling import (
    SchedulingError,
    background_cpus,
    hold_cpu_latency,
    pin,
    take_realtime,
    to_background,
)
from shared.security import security_settings

__all__ = [
    "GcPauseLog",
    "RateLimiter",
    "ServiceContext",
    "deployment_from_args",
    "log_limited",
    "open_session",
    "run_service",
    "service_parser",
    "setup_logging",
    "subscribe_in_order",
    "zenoh_config",
]

LOG_FORMAT = "%(asctime)s.%(msecs)03d %(name)s %(levelname)s %(message)s"
EXIT_OK, EXIT_CONFIG, EXIT_RUNTIME = 0, 2, 1


class StartupError(RuntimeError):
    """A service cannot start (hardware missing, ...): logged as one line, exit code 1."""


class RateLimiter:
    """``allow(key)`` is true at most once per ``period`` seconds per key (monotonic clock)."""

    def __init__(self, period: float = 1.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.period = period
        self._clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def allow(self, key: str) -> tuple[bool, int]:
        """(allowed, how many were suppressed for ``key`` since the last allowed one)."""
        now = self._clock()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self.period:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return False, 0
            self._last[key] = now
            return True, self._suppressed.pop(key, 0)


_LIMITER = RateLimiter()


def log_limited(logger: logging.Logger, key: str, level: int, msg: str, *args: object) -> None:
    """Log ``msg`` unless a line for ``key`` was logged less than a second ago."""
    ok, suppressed = _LIMITER.allow(f"{logger.name}:{key}")
    if ok:
        if suppressed:
            msg = msg + f" (and {suppressed} more like it in the last second)"
        logger.log(level, msg, *args)


def setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=level.upper(), format=LOG_FORMAT, datefmt="%H:%M:%S", force=True)


def service_parser(name: str, description: str) -> argparse.ArgumentParser:
    """An argument parser with the options every service has."""
    p = argparse.ArgumentParser(prog=f"flipper-{name.replace('_', '-')}", description=description)
    p.add_argument(
        "--config",
        metavar="FILE",
        help="deployment TOML file (default: $FLIPPER_CONFIG, else built-in defaults)",
    )
    p.add_argument("--prefix", help="key prefix (default flipper), e.g. robots/alpha")
    p.add_argument(
        "--connect", action="append", metavar="ENDPOINT", help="zenoh endpoint to connect to"
    )
    p.add_argument("--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on")
    p.add_argument("--mode", choices=("client", "peer", "router"), help="zenoh session mode")
    p.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR")
    return p


def deployment_from_args(
    args: argparse.Namespace, overrides: dict[str, Any] | None = None
) -> DeploymentConfig:
    """The deployment of a service's command line: file < environment < options."""
    over: dict[str, Any] = {
        "zenoh.prefix": args.prefix,
        "zenoh.connect": args.connect,
        "zenoh.listen": args.listen,
        "zenoh.mode": args.mode,
    }
    over.update(overrides or {})
    return load_deployment(args.config, overrides=over)


def zenoh_config(
    cfg: DeploymentConfig,
    *,
    mode: str | None = None,
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    identity: str | None = None,
) -> zenoh.Config:
    """A zenoh configuration for a service (or, with ``mode="router"``, the router).

    ``identity`` is who the session authenticates as under ``[security] mode`` mtls/usrpwd:
    a service's name, ``"router"`` for the router; None: the router when ``mode`` is
    ``"router"``, else the operator (``[security] identity``, default ``operator``).
    Raises :class:`DeploymentError` when its credentials file is missing.
    """
    z = cfg.zenoh
    eff_mode = mode or z.mode
    if identity is None:
        identity = "router" if eff_mode == "router" else (cfg.security.identity or OPERATOR)
    # only a router session holds the dictionary and the policy: on a client, the policy
    # would judge its own link to the router (no username there: everything denied)
    secure = security_settings(cfg, identity, router=eff_mode == "router")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(eff_mode))
    conf.insert_json5(
        "connect/endpoints", json.dumps(list(z.connect if connect is None else connect))
    )
    conf.insert_json5("listen/endpoints", json.dumps(list(z.listen if listen is None else listen)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(z.multicast_scouting))
    conf.insert_json5("transport/link/tx/lease", json.dumps(z.lease_ms))
    conf.insert_json5("transport/link/rx/max_message_size", json.dumps(z.max_message_bytes))
    for key, value in secure.items():
        conf.insert_json5(key, json.dumps(value))
    for key, value in z.extra.items():
        conf.insert_json5(key.replace(".", "/"), json.dumps(value))
    return conf


def open_session(conf: zenoh.Config, what: str) -> zenoh.Session:
    """Open a session; a ZError becomes a RuntimeError that says where it tried to connect."""
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        user = json.loads(conf.get_json("transport/auth/usrpwd/user"))
        cert = json.loads(conf.get_json("transport/link/tls/connect_certificate"))
        if user:
            hint = f" (the router is unreachable, or it refused the credentials of {user!r})"
        elif cert:
            hint = (
                f" (the router is unreachable, is not a tls/ endpoint, or refused the "
                f"certificate {cert}: another deployment's CA?)"
            )
        else:
            hint = ""
        raise RuntimeError(f"{what}: cannot open the zenoh session: {exc}{hint}") from None


GC_PAUSE_WARN = 0.005  # s: a garbage collection this long is logged (it delays every thread)


class GcPauseLog:
    """Times every garbage collection of this process (``gc.callbacks``) and logs, rate
    limited, those longer than ``threshold`` seconds: such a pause stops every thread of a
    service, so a late pose or command can be traced to it in the service's log.

    While ``serving`` is False (a service starting up: nothing waits on it yet) long
    collections are logged at DEBUG only and not counted. ``level``: the level of the lines
    once serving (a service off the control path, whose pauses delay no loop, uses INFO)."""

    def __init__(
        self,
        log: logging.Logger,
        threshold: float = GC_PAUSE_WARN,
        *,
        serving: bool = True,
        level: int = logging.WARNING,
    ) -> None:
        self.log = log
        self.threshold = threshold
        self.serving = serving
        self.level = level
        self.longest = 0.0
        self.count = 0
        self._t0 = 0.0
        self._quiet = False

    @contextmanager
    def quiet(self) -> Iterator[None]:
        """Collections asked for on purpose (before serving) are neither timed nor logged."""
        self._quiet = True
        try:
            yield
        finally:
            self._quiet = False

    def __call__(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
            return
        if self._quiet:
            return
        took = time.perf_counter() - self._t0
        if not self.serving:
            if took >= self.threshold:
                self.log.debug(
                    "garbage collection of generation %d took %.1f ms while starting up",
                    info.get("generation", -1),
                    took * 1e3,
                )
            return
        self.longest = max(self.longest, took)
        if took >= self.threshold:
            self.count += 1
            log_limited(
                self.log,
                "gc-pause",
                self.level,
                "garbage collection of generation %d took %.1f ms (%d objects freed)",
                info.get("generation", -1),
                took * 1e3,
                info.get("collected", 0),
            )

    def install(self) -> None:
        gc.callbacks.append(self)

    def remove(self) -> None:
        if self in gc.callbacks:
            gc.callbacks.remove(self)


@dataclass
class ServiceContext:
    """What a service body gets: its name, config, keys, session and the stop event."""

    name: str
    cfg: DeploymentConfig
    keys: Keys
    session: zenoh.Session
    stop: threading.Event
    log: logging.Logger
    token: Any = None
    gc_log: GcPauseLog | None = None
    # what every timer runs on (``[time] source``): MONOTONIC, the world's SimClock, or in
    # the simulated world itself the ManualClock it sets
    clock: Clock = MONOTONIC

    def ready(self) -> None:
        """Declare the liveliness token ``<prefix>/alive/<name>``: the service is serving.

        Called by the body once its subscribers, queryables and state are set up, so that a
        launcher (or a test) that waits on the token finds the service able to answer.
        """
        if self.token is None:
            # the set-up's objects will live as long as the service: move them out of the
            # garbage collector's reach, so its pauses in the control loops stay short
            with self.gc_log.quiet() if self.gc_log is not None else nullcontext():
                gc.collect()
            gc.freeze()
            if self.gc_log is not None:
                self.gc_log.serving = True
            self.token = self.session.liveliness().declare_token(self.keys.alive(self.name))
            self.log.info("ready")


def run_service(
    name: str,
    args: argparse.Namespace,
    body: Callable[[ServiceContext], None],
    *,
    overrides: dict[str, Any] | None = None,
    check: Callable[[DeploymentConfig], None] | None = None,
) -> int:
    """Run a service process: config, logging, session, liveliness token, signals, close.

    ``check`` validates the configuration before the session opens (raise ValueError with a
    clear message). ``body`` runs until it returns; SIGINT/SIGTERM set ``ctx.stop``, which
    the body must watch. Returns the process exit code (2: bad configuration, 1: runtime
    failure, 0: clean stop).
    """
    if name not in SERVICE_NAMES:
        raise ValueError(f"unknown service {name!r}")
    setup_logging(args.log_level)
    log = logging.getLogger(f"flipper.{name}")
    try:
        cfg = deployment_from_args(args, overrides)
        if check is not None:
            check(cfg)
        if name == "router":
            conf = zenoh_config(
                cfg,
                mode="router",
                connect=cfg.zenoh.router_connect,
                listen=cfg.zenoh.router_listen,
                identity=name,
            )
        else:
            conf = zenoh_config(cfg, identity=name)
    except (DeploymentError, ValueError, OSError) as exc:
        log.error("bad configuration: %s", exc)
        return EXIT_CONFIG
    set_max_message_bytes(cfg.zenoh.max_message_bytes)
    sched = cfg.scheduling
    if sched.realtime_priority > 0 and name in sched.realtime_services:
        # before the session opens: its threads inherit the policy
        try:
            take_realtime(sched.realtime_priority)
        except SchedulingError as exc:
            log.error("%s", exc)
            return EXIT_RUNTIME
        log.info("SCHED_FIFO priority %d", sched.realtime_priority)
    latency_request = None  # held open while the service runs: the request is the open file
    if sched.cpu_wakeup_latency_us is not None and name in sched.realtime_services:
        try:
            latency_request = hold_cpu_latency(sched.cpu_wakeup_latency_us)
        except SchedulingError as exc:
            log.error("%s", exc)
            return EXIT_RUNTIME
        log.info("CPU wake-up latency held at <= %d us", sched.cpu_wakeup_latency_us)
    try:
        return _run_session(name, cfg, conf, body, log)
    finally:
        if latency_request is not None:
            latency_request.close()


def _run_session(
    name: str,
    cfg: DeploymentConfig,
    conf: zenoh.Config,
    body: Callable[[ServiceContext], None],
    log: logging.Logger,
) -> int:
    """The rest of :func:`run_service`: CPUs, signals, the session, the body."""
    sched = cfg.scheduling
    if sched.control_cpus or sched.background_cpus:
        control = name in sched.realtime_services
        try:
            if control:
                pin(sched.control_cpus, sched.background_cpus)
            else:
                pin(sched.background_cpus, sched.background_cpus, what="background_cpus")
        except SchedulingError as exc:
            log.error("%s", exc)
            return EXIT_CONFIG
        log.info(
            "on CPUs %s, background threads on %s",
            ", ".join(map(str, sorted(os.sched_getaffinity(0)))),
            ", ".join(map(str, sorted(background_cpus()))) or "any",
        )
    stop = threading.Event()

    def _on_signal(signum: int, _frame: object) -> None:
        log.info("received %s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    keys = Keys(cfg.zenoh.prefix)
    try:
        session = open_session(conf, f"flipper-{name}")
    except RuntimeError as exc:
        log.error("%s", exc)
        return EXIT_RUNTIME
    code = EXIT_OK
    # serving from ctx.ready(); a pause is worth a warning on the control path only (the
    # services [scheduling] realtime_services names: those a pose goes through)
    control_path = name in sched.realtime_services
    gc_log = GcPauseLog(log, serving=False, level=logging.WARNING if control_path else logging.INFO)
    gc_log.install()
    try:
        log.info(
            "up (prefix %s, zid %s%s)",
            keys.prefix,
            session.info.zid(),
            f", {cfg.security.mode} as {name}" if cfg.security.mode != "none" else "",
        )
        clock, clock_sub = _service_clock(name, cfg, keys, session, stop, log)
        ctx = ServiceContext(name, cfg, keys, session, stop, log, gc_log=gc_log, clock=clock)
        try:
            body(ctx)
        finally:
            if ctx.token is not None:
                ctx.token.undeclare()
            if clock_sub is not None:
                clock_sub.undeclare()
    except StartupError as exc:
        log.error("cannot start: %s", exc)
        code = EXIT_RUNTIME
    except Exception:
        log.exception("failed")
        code = EXIT_RUNTIME
    finally:
        gc_log.remove()
        session.close()
        log.info("stopped (longest garbage collection while serving %.1f ms)", gc_log.longest * 1e3)
    return code


class _StrayClock:
    """Warns (once) that ``sim/clock`` is published while this service's timers run on the
    monotonic clock: the deployment's services disagree on ``[time] source``."""

    def __init__(self, log: logging.Logger) -> None:
        self._log = log
        self._warned = False

    def callback(self, sample: zenoh.Sample) -> None:
        if not self._warned:
            self._warned = True
            self._log.warning(
                "sim/clock is published but this service runs on the monotonic clock: set [time]"
                ' source = "sim" for every service of the deployment, or for none'
            )


def _service_clock(
    name: str,
    cfg: DeploymentConfig,
    keys: Keys,
    session: zenoh.Session,
    stop: threading.Event,
    log: logging.Logger,
) -> tuple[Clock, Any]:
    """The clock of service ``name``'s timers, and the subscriber feeding it (or None).

    ``[time] source = "sim"``: the simulated world sets its own ManualClock; every other
    service (the router has no timers) waits up to ``start_timeout`` for the world's first
    ``sim/clock`` tick (StartupError if none comes). On the monotonic clock a simulated
    deployment's services watch ``sim/clock`` only to warn of a world on another clock.
    """
    if name == "router":
        return MONOTONIC, None
    sim_time = cfg.time.source == "sim"
    if name == "sim":
        return (ManualClock() if sim_time else MONOTONIC), None
    if not sim_time:
        if not is_simulated(cfg):
            return MONOTONIC, None
        return MONOTONIC, session.declare_subscriber(keys.sim_clock, _StrayClock(log).callback)
    clock = SimClock()
    sub = session.declare_subscriber(keys.sim_clock, clock.callback)
    if not clock.wait_started(cfg.time.start_timeout, stop):
        sub.undeclare()
        if stop.is_set():
            raise StartupError("stopped while waiting for the simulated world's clock")
        raise StartupError(
            f"no sim/clock tick within {cfg.time.start_timeout:g} s: is the simulated world"
            ' running, with [time] source = "sim"?'
        )
    log.info("timers on the simulated world's clock (at %.3f s)", clock.now())
    return clock, sub


def main_of(
    name: str,
    description: str,
    body: Callable[[ServiceContext], None],
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
    overrides_of: Callable[[argparse.Namespace], dict[str, Any]] | None = None,
    check: Callable[[DeploymentConfig], None] | None = None,
) -> Callable[[Sequence[str] | None], int]:
    """A console-script ``main(argv)`` for a service body."""

    def main(argv: Sequence[str] | None = None) -> int:
        p = service_parser(name, description)
        if add_arguments is not None:
            add_arguments(p)
        args = p.parse_args(argv)
        over = overrides_of(args) if overrides_of is not None else None
        return run_service(name, args, body, overrides=over, check=check)

    return main


# ---------------------------------------------------------------------------------------------
# handing samples and queries out of Zenoh's callback threads
#
# Zenoh callbacks must neither block nor call the Zenoh API (ZENOH.md). zenoh's RingChannel
# has no timed receive, and the follower must wake 50 ms after the last pose, so the
# latest-value streams use LatestValue: its callback only stores the payload with its
# receive time and notifies a condition; the service's own thread waits with a timeout.


def subscribe_in_order(
    session: zenoh.Session, key: str, callback: Callable[[zenoh.Sample], None]
) -> zenoh.Subscriber[None]:
    """A subscriber whose ``callback`` runs on Zenoh's receiving thread (``indirect=False``):
    samples that share a link (all a publisher sends, through a router) reach the callbacks
    of every such subscriber in the order they were sent, whatever their keys, and receive
    times stamped there follow that order. zenoh-python's default runs each subscriber's
    callbacks on a thread of their own, which reorders samples of different keys by up to a
    few ms (a run's first commands came ahead of its plan: ``tests/test_recorder_order.py``).
    For recorders and observers whose callbacks only stamp and store: such a callback must
    never block nor call Zenoh, since it holds up the link's reception."""
    return session.declare_subscriber(key, zenoh.handlers.Callback(callback, indirect=False))


@dataclass(frozen=True)
class Received:
    """A payload and when it arrived (s, on the receiver's clock: ``shared.clock``)."""

    payload: bytes
    t: float
    count: int


class LatestValue:
    """A one-slot, latest-value holder fed by a Zenoh subscriber callback; arrival times and
    waits on ``clock`` (this host's monotonic clock unless told)."""

    def __init__(self, clock: Clock = MONOTONIC) -> None:
        self._cond = threading.Condition()
        self._latest: Received | None = None
        self._count = 0
        self._clock = clock

    def callback(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        t = self._clock.now()
        with self._cond:
            self._count += 1
            self._latest = Received(data, t, self._count)
            self._cond.notify_all()

    def latest(self) -> Received | None:
        with self._cond:
            return self._latest

    def wait_newer(self, count: int, timeout: float, clock: Clock | None = None) -> Received | None:
        """The latest value if newer than ``count`` arrives within ``timeout`` s of ``clock``
        (default: the holder's own clock), else None."""
        clock = self._clock if clock is None else clock
        deadline = clock.now() + timeout
        with self._cond:
            while self._latest is None or self._latest.count <= count:
                left = deadline - clock.now()
                if left <= 0:
                    return None
                self._cond.wait(clock.wall_timeout(left))
            return self._latest


class SampleQueue:
    """A bounded FIFO fed by a callback; when full the oldest is dropped (and counted)."""

    def __init__(self, size: int = 64, clock: Clock = MONOTONIC) -> None:
        import collections

        self._cond = threading.Condition()
        self._items: collections.deque[Received] = collections.deque(maxlen=size)
        self._count = 0
        self._clock = clock
        self.dropped = 0

    def callback(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        with self._cond:
            self._count += 1
            if len(self._items) == self._items.maxlen:
                self.dropped += 1
            self._items.append(Received(data, self._clock.now(), self._count))
            self._cond.notify_all()

    def get(self, timeout: float) -> Received | None:
        clock = self._clock
        deadline = clock.now() + timeout
        with self._cond:
            while not self._items:
                left = deadline - clock.now()
                if left <= 0:
                    return None
                self._cond.wait(clock.wall_timeout(left))
            return self._items.popleft()


class QueryServer:
    """A queryable whose queries are answered by a pool of worker threads.

    The callback only queues the query; ``handle(query)`` runs on a worker and must reply
    (``query.reply`` or ``query.reply_err``). If it raises, the worker answers
    ``reply_err`` with the ``internal`` error, so the querier never gets silence. When all
    workers are busy and ``max_pending`` queries wait, a new query is answered at once with
    ``busy_reply()``.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        handle: Callable[[zenoh.Query], None],
        *,
        workers: int,
        log: logging.Logger,
        internal_reply: Callable[[str], bytes],
        busy_reply: Callable[[], bytes] | None = None,
        max_pending: int = 16,
    ) -> None:
        import queue

        self._q: queue.Queue[zenoh.Query | None] = queue.Queue()
        self._handle = handle
        self._log = log
        self._internal = internal_reply
        self._busy = busy_reply
        self._max_pending = max_pending
        self._threads = [
            threading.Thread(target=self._work, name=f"{key}#{i}", daemon=True)
            for i in range(workers)
        ]
        self._rejects: queue.Queue[zenoh.Query | None] = queue.Queue()
        self._threads.append(threading.Thread(target=self._reject, name=f"{key}#busy", daemon=True))
        for t in self._threads:
            t.start()
        self._queryable = session.declare_queryable(key, self._callback)

    def _callback(self, query: zenoh.Query) -> None:
        if self._busy is not None and self._q.qsize() >= self._max_pending:
            self._rejects.put_nowait(query)
        else:
            self._q.put_nowait(query)

    def _reject(self) -> None:
        to_background()
        while True:
            query = self._rejects.get()
            if query is None:
                return
            assert self._busy is not None
            self._reply_err(query, self._busy())

    def _work(self) -> None:
        to_background()  # answering a query is background work, whatever the service's policy
        while True:
            query = self._q.get()
            if query is None:
                return
            try:
                with query:
                    try:
                        self._handle(query)
                    except Exception as exc:
                        self._log.exception("query on %s failed", query.key_expr)
                        query.reply_err(self._internal(f"{type(exc).__name__}: {exc}"))
            except Exception:
                self._log.exception("could not answer a query")

    def _reply_err(self, query: zenoh.Query, payload: bytes) -> None:
        try:
            with query:
                query.reply_err(payload)
        except Exception:
            self._log.exception("could not answer a query")

    def close(self) -> None:
        self._queryable.undeclare()
        for _ in self._threads:
            self._q.put(None)
        self._rejects.put(None)
        for t in self._threads:
            t.join(timeout=5)
