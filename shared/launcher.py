"""``flipper up``: start the services of a launch spec, each its own process, and watch them.

A launch spec (``compose/*.launch.toml``) names a deployment file and the services to start,
in order; each service is a console script of this project. The launcher:

- starts each one (``subprocess.Popen``; its output prefixed ``name |`` on ours),
- waits until its liveliness token ``<prefix>/alive/<name>`` is seen before starting the next
  (the router first: nothing else can connect before it),
- stops them all, last first (SIGTERM, then SIGKILL after a grace period), on Ctrl-C or
  SIGTERM, or as soon as one of them dies, and says which one died and how.

Why not honcho (or supervisord): honcho's manager runs each child through a forked
``multiprocessing.Process``, and a fork while this process holds a Zenoh session (to watch
liveliness) hangs the child (ZENOH.md); it also has no notion of "ready", which is what the
order of start-up here depends on. ``subprocess.Popen`` execs at once in the child, so it is
safe beside an open session.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Protocol

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from shared.deployment import SERVICE_NAMES, DeploymentConfig, load_deployment
from shared.keys import Keys
from shared.toml_file import read_toml

__all__ = ["LaunchError", "LaunchSpec", "Launcher", "load_spec", "DEFAULT_SPEC"]

log = logging.getLogger("flipper.up")

COMPOSE_DIR = Path(__file__).resolve().parent.parent / "compose"
DEFAULT_SPEC = COMPOSE_DIR / "sim.launch.toml"


class TextSink(Protocol):
    """Where the services' prefixed output lines go (a text stream, a logger adapter)."""

    def write(self, text: str, /) -> int: ...

    def flush(self) -> None: ...


class LaunchError(RuntimeError):
    """A spec that is not valid, or a service that did not come up."""


class LaunchSpecError(LaunchError, ValueError):
    """A launch spec file that is missing or not valid."""


class ServiceSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str = Field(description="the service's liveliness name (router, mapper, ...)")
    command: list[str] = Field(min_length=1, description="console script and its arguments")
    env: dict[str, str] = Field(default_factory=dict)

    @field_validator("name")
    @classmethod
    def _known(cls, v: str) -> str:
        if v not in SERVICE_NAMES:
            raise ValueError(f"unknown service {v!r} (one of {', '.join(SERVICE_NAMES)})")
        return v


class LaunchSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    description: str = ""
    config: str | None = Field(None, description="deployment file, relative to the spec")
    ready_timeout: float = Field(
        180.0,
        gt=0,
        description=(
            "s for each service to come up (on a fresh checkout the planner and the follower"
            " first compile their numba kernels: about 35 s on this 2-core machine)"
        ),
    )
    stop_timeout: float = Field(5.0, gt=0, description="s after SIGTERM before SIGKILL")
    services: list[ServiceSpec] = Field(min_length=1)


def load_spec(path: str | Path | None) -> tuple[LaunchSpec, Path | None]:
    """The spec and its deployment file's absolute path (None: defaults)."""
    p = Path(path) if path is not None else DEFAULT_SPEC
    data = read_toml(p, "launch spec", LaunchSpecError)
    try:
        spec = LaunchSpec.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}" for e in exc.errors()
        )
        raise LaunchSpecError(f"{p}: {problems}") from None
    cfg_path = (p.parent / spec.config).resolve() if spec.config else None
    if cfg_path is not None and not cfg_path.is_file():
        raise LaunchSpecError(f"{p}: config {spec.config!r} is not a file ({cfg_path})")
    return spec, cfg_path


@dataclass
class _Child:
    spec: ServiceSpec
    proc: subprocess.Popen[bytes]
    reader: threading.Thread
    started: float = field(default_factory=time.monotonic)


class Launcher:
    """Starts, watches and stops the services of a spec.

    ``env`` is added to every child's environment (e.g. ``FLIPPER_ZENOH__CONNECT`` for a free
    port in tests); ``out`` receives the prefixed output lines (default: our stdout).
    """

    def __init__(
        self,
        spec: LaunchSpec,
        config_path: Path | None,
        *,
        env: Mapping[str, str] | None = None,
        out: TextSink | None = None,
        log_dir: Path | None = None,
    ) -> None:
        self.spec = spec
        self.config_path = config_path
        self.env = {**os.environ, **(env or {})}
        if config_path is not None:
            self.env["FLIPPER_CONFIG"] = str(config_path)
        self.cfg: DeploymentConfig = load_deployment(config_path, environ=self.env)
        self.keys = Keys(self.cfg.zenoh.prefix)
        self.out: TextSink = out if out is not None else sys.stdout
        self.log_dir = log_dir
        self.children: list[_Child] = []
        self._lock = threading.Lock()
        self._width = max(len(s.name) for s in spec.services)
        self._session: Any = None

    # ---------------------------------------------------------------------------------------
    def _pump(self, name: str, stream: IO[bytes]) -> None:
        logf = None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            logf = open(self.log_dir / f"{name}.log", "a", encoding="utf-8")  # noqa: SIM115
        try:
            for raw in iter(stream.readline, b""):
                line = raw.decode("utf-8", "replace").rstrip("\n")
                with self._lock:
                    self.out.write(f"{name:<{self._width}} | {line}\n")
                    self.out.flush()
                if logf is not None:
                    logf.write(line + "\n")
                    logf.flush()
        finally:
            if logf is not None:
                logf.close()

    def _start(self, s: ServiceSpec) -> _Child:
        env = {**self.env, **s.env}
        try:
            proc = subprocess.Popen(
                [resolve_command(s.command[0]), *s.command[1:]],
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                start_new_session=True,
            )
        except OSError as exc:
            raise LaunchError(f"{s.name}: cannot start {s.command[0]!r}: {exc}") from None
        assert proc.stdout is not None
        reader = threading.Thread(target=self._pump, args=(s.name, proc.stdout), daemon=True)
        reader.start()
        return _Child(s, proc, reader)

    def _session_open(self) -> Any:
        if self._session is None:
            from shared.client import client_session

            self._session = client_session(self.cfg)
        return self._session

    def _alive(self, name: str) -> bool:
        session = self._session_open()
        for reply in session.liveliness().get(self.keys.alive(name), timeout=0.5):
            if reply.ok is not None:
                return True
        return False

    def _wait_ready(self, child: _Child) -> None:
        deadline = time.monotonic() + self.spec.ready_timeout
        name = child.spec.name
        while time.monotonic() < deadline:
            code = child.proc.poll()
            if code is not None:
                raise LaunchError(f"{name} exited with code {code} before it was up")
            try:
                if self._alive(name):
                    return
            except RuntimeError:
                pass  # the router is not listening yet
            time.sleep(0.05)
        raise LaunchError(f"{name} did not come up within {self.spec.ready_timeout:g} s")

    def start(self) -> None:
        """Start every service in order, each once the previous one is up."""
        try:
            for s in self.spec.services:
                child = self._start(s)
                self.children.append(child)
                self._wait_ready(child)
                log.info("%s is up (pid %d)", s.name, child.proc.pid)
        except BaseException:
            self.stop()
            raise

    def restart(self, name: str) -> None:
        """Start ``name`` again after it exited (or was killed), in its place in the stop
        order, and wait until it is up (its liveliness token is seen)."""
        for i, c in enumerate(self.children):
            if c.spec.name != name:
                continue
            if c.proc.poll() is None:
                raise LaunchError(f"{name} is still running (pid {c.proc.pid})")
            c.reader.join(timeout=2)
            child = self._start(c.spec)
            self.children[i] = child
            self._wait_ready(child)
            log.info("%s is up again (pid %d)", name, child.proc.pid)
            return
        raise LaunchError(f"{name} is not a service of this launch")

    def dead(self) -> list[tuple[str, int]]:
        """(name, exit code) of every child that has exited."""
        return [
            (c.spec.name, c.proc.returncode) for c in self.children if c.proc.poll() is not None
        ]

    def watch(self, stop: threading.Event) -> tuple[str, int] | None:
        """Until ``stop`` is set (None) or a child dies (its name and code)."""
        while not stop.wait(0.1):
            dead = self.dead()
            if dead:
                return dead[0]
        return None

    def stop(self) -> None:
        """Stop every child, the last started first; SIGKILL after the grace period."""
        if self._session is not None:
            try:
                self._session.close()
            finally:
                self._session = None
        for child in reversed(self.children):
            if child.proc.poll() is None:
                child.proc.send_signal(signal.SIGTERM)
                try:
                    child.proc.wait(self.spec.stop_timeout)
                except subprocess.TimeoutExpired:
                    log.warning(
                        "%s did not stop within %g s: killing it",
                        child.spec.name,
                        self.spec.stop_timeout,
                    )
                    child.proc.kill()
                    child.proc.wait()
            child.reader.join(timeout=2)
        self.children = []

    def __enter__(self) -> Launcher:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def up(spec_path: str | None, env: Mapping[str, str] | None = None) -> int:
    """``flipper up``: start, watch, and stop on Ctrl-C or when a service dies."""
    spec, cfg_path = load_spec(spec_path)
    launcher = Launcher(spec, cfg_path, env=env)
    stop = threading.Event()

    def _on_signal(signum: int, _frame: object) -> None:
        stop.set()

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            launcher.start()
        except LaunchError as exc:
            log.error("%s", exc)
            return 1
        log.info("all %d services are up; Ctrl-C stops them", len(spec.services))
        died = launcher.watch(stop)
        if died is not None:
            log.error("%s exited with code %s: stopping the others", *died)
            return 1
        log.info("stopping")
        return 0
    finally:
        launcher.stop()
        for s, h in old.items():
            signal.signal(s, h)


def resolve_command(name: str) -> str:
    """A console script of this project: beside the running interpreter first, then PATH."""
    if os.sep in name:
        return name
    beside = Path(sys.executable).parent / name
    if beside.is_file() and os.access(beside, os.X_OK):
        return str(beside)
    return name
