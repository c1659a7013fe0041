"""The deployment configuration: every service's settings, typed and validated in one place.

One TOML file per deployment (``compose/*.toml``), one section per service, plus ``[zenoh]``
and ``[security]`` (authentication and access control, ``shared.security``).
Every field has a default, so an empty file (or none) is the all-in-one simulation on this
host. Values come, lowest priority first, from: the defaults here, the file
(``--config FILE`` or ``FLIPPER_CONFIG``), environment variables ``FLIPPER_<SECTION>__<FIELD>``
(e.g. ``FLIPPER_ZENOH__PREFIX=robots/alpha``), and command-line options. Unknown keys are
errors, never ignored. All units SI (m, s, rad, m/s, rad/s).
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from shared.scheduling import CPU_LATENCY_NO_LIMIT_US
from shared.toml_file import read_toml

__all__ = [
    "DeploymentConfig",
    "DeploymentError",
    "FollowerConfig",
    "IDENTITIES",
    "MapperConfig",
    "OPERATOR",
    "PlannerServiceConfig",
    "SecuritySettings",
    "ServoDriverConfig",
    "SimConfig",
    "TrackerBridgeConfig",
    "ZenohSettings",
    "is_simulated",
    "load_deployment",
]

SERVICE_NAMES = (
    "router",
    "mapper",
    "planner",
    "tracker_bridge",
    "follower",
    "servo_driver",
    "sim",
    "recorder",
)
OPERATOR = "operator"
# who authenticates to the router: every service by its name, and the operator's tools
IDENTITIES = (*SERVICE_NAMES, OPERATOR)
_PREFIX = re.compile(r"[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*\Z")


class DeploymentError(ValueError):
    """A deployment file, variable or option that is not valid; the message names it."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ZenohSettings(_Section):
    """How a service reaches the others."""

    mode: Literal["client", "peer", "router"] = Field(
        "client", description="zenoh session mode of the services (the router is always router)"
    )
    connect: tuple[str, ...] = Field(
        ("tcp/127.0.0.1:7447",), description="endpoints to connect to (the router's)"
    )
    listen: tuple[str, ...] = Field(
        (), description="endpoints to listen on (the router: default tcp/127.0.0.1:7447)"
    )
    router_listen: tuple[str, ...] = Field(
        ("tcp/127.0.0.1:7447",), description="what flipper-router listens on"
    )
    router_connect: tuple[str, ...] = Field(
        (), description="other routers the router links to (multi-host deployments)"
    )
    prefix: str = Field("flipper", description="key prefix, e.g. robots/alpha")
    multicast_scouting: bool = Field(False, description="zenoh multicast scouting")
    lease_ms: int = Field(
        2000, ge=500, description="transport lease (how fast a frozen peer is seen gone)"
    )
    max_message_bytes: int = Field(
        256 * 1024 * 1024,
        ge=1024 * 1024,
        le=1024 * 1024 * 1024,
        description="largest message a session takes in (zenoh's transport/link/rx/"
        "max_message_size: larger ones are dropped before they are assembled) and the codec "
        "decodes; bounds what one message can cost a service's memory",
    )
    extra: dict[str, Any] = Field(
        default_factory=dict,
        description="further zenoh configuration, as dotted keys -> JSON values (e.g. TLS)",
    )

    @field_validator("prefix")
    @classmethod
    def _prefix_ok(cls, v: str) -> str:
        if not _PREFIX.match(v):
            raise ValueError(
                f"prefix {v!r} must be key chunks of letters, digits, _ and - separated by /"
            )
        return v


class MapperConfig(_Section):
    map: str = Field("step:angle=20", description="any MAP form `flipper plan` accepts")
    robot: str | None = Field(None, description="robot file (None: the built-in robot)")
    start: tuple[float, float] = (0.0, 0.0)
    goal: tuple[float, float] = (1.5, 0.0)


class PlannerServiceConfig(_Section):
    robot: str | None = None
    planner_config: str | None = Field(None, description="planner TOML (None: defaults)")
    workers: int = Field(2, ge=1, le=32, description="plan queries served in parallel")
    map_wait: float = Field(10.0, gt=0, description="s to wait for a first map at start")


class TrackerBridgeConfig(_Section):
    source: Literal["sim", "replay", "natnet"] = "sim"
    replay_bag: str | None = Field(None, description="bag file for source=replay")
    replay_loop: bool = False
    replay_align: Literal["start", "none"] = Field(
        "start", description="start: the run's first pose at the origin facing +x"
    )
    mocap_to_world: tuple[float, ...] | None = Field(
        None,
        description="explicit transform [x, y, z, qx, qy, qz, qw] (instead of replay_align)",
    )
    dropout_timeout: float = Field(0.05, gt=0, description="s without a frame: a dropout")
    natnet_server: str = Field("127.0.0.1", description="Motive's address (NatNet)")
    natnet_command_port: int = Field(1510, ge=1, le=65535)
    natnet_data_port: int = Field(1511, ge=0, le=65535, description="0: any free port")
    natnet_multicast: str | None = Field(
        None, description="multicast group (e.g. 239.255.42.99); None: unicast"
    )
    natnet_local: str = Field("127.0.0.1", description="local address to receive on")
    rigid_body_id: int = Field(1, ge=0, description="Motive's streaming id of the robot's body")
    up_axis: Literal["y", "z"] = Field("y", description="Motive's up axis (Y-up is its default)")

    @field_validator("mocap_to_world")
    @classmethod
    def _seven(cls, v: tuple[float, ...] | None) -> tuple[float, ...] | None:
        if v is not None and (len(v) != 7 or not all(math.isfinite(x) for x in v)):
            raise ValueError("mocap_to_world is 7 finite numbers [x, y, z, qx, qy, qz, qw]")
        return v


class FollowerConfig(_Section):
    """METHOD section 6: the follower's behaviour and defaults."""

    robot: str | None = None
    forward_speed: float = Field(0.05, gt=0, description="m/s at the tracks")
    yaw_gain: float = Field(1 / 0.3, ge=0, description="1/s: track speed difference per yaw error")
    flipper_rate: float = Field(2.0, gt=0, description="rad/s flipper command rate limit")
    pitch_compensation: bool = Field(
        True,
        description="true: progress from the measured S2, so the distance the rear wheel "
        "rolls when pitching (pitch * r along x_B) is driven again; false: subtract it "
        "(the planner's pivot-about-S2 assumption)",
    )
    lateral_gain: float = Field(
        0.0, ge=0, description="rad of yaw per m of lateral error (0: yaw keeping only)"
    )
    lateral_yaw_max: float = Field(
        math.radians(10), ge=0, description="rad, lateral correction cap"
    )
    pose_timeout: float = Field(0.05, gt=0, description="s without a pose: stop")
    pose_jump: float = Field(0.05, gt=0, description="m between consecutive poses: stop")
    pose_frozen: float = Field(0.2, gt=0, description="s of identical poses while moving: stop")
    servo_state_timeout: float = Field(0.1, gt=0, description="s without servo state: stop")
    stuck_angle: float = Field(math.radians(10), gt=0, description="rad of flipper lag")
    stuck_time: float = Field(0.5, gt=0, description="s of lag beyond stuck_angle: stop")
    corridor: float = Field(0.05, gt=0, description="m laterally from the path: stop")
    start_pose_max_age: float = Field(
        0.5, gt=0, description="s: an execute needs a tracked pose at most this old"
    )
    start_position_tolerance: float = Field(0.03, gt=0, description="m")
    start_yaw_tolerance: float = Field(math.radians(5), gt=0, description="rad")
    flipper_ready_tolerance: float = Field(
        math.radians(3), gt=0, description="rad: flippers at configuration 0 before moving"
    )
    prepare_timeout: float = Field(10.0, gt=0, description="s to reach configuration 0's flippers")
    status_rate: float = Field(10.0, gt=0, description="Hz of follower/status while running")
    plan_timeout: float = Field(
        600.0, gt=0, description="s to wait for the planner (execute request)"
    )
    stop_on_link_loss: tuple[str, ...] = Field(
        (),
        description="services (by name) whose loss, seen by their liveliness token, stops a "
        "run and refuses a new one: on the robot, the base station's across the radio link "
        '(e.g. ["planner"]); the robot\'s own loop never needs them',
    )
    replan_on_block: bool = Field(
        True,
        description="when a changed map blocks the path ahead (the run stops at once): ask the "
        "planner for a new plan from the configuration just passed and follow it",
    )
    replan_stop_wait: float = Field(
        1.0, gt=0, description="s the map watch waits for the blocked run to stop before a replan"
    )
    map_query_timeout: float = Field(
        5.0, gt=0, description="s to wait for the mapper's map (an execute's live-map check)"
    )

    @field_validator("stop_on_link_loss")
    @classmethod
    def _known_services(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        unknown = [n for n in v if n not in SERVICE_NAMES]
        if unknown:
            raise ValueError(f"unknown service(s) {unknown} (one of {', '.join(SERVICE_NAMES)})")
        return v


class ServoDriverConfig(_Section):
    robot: str | None = None
    backend: Literal["sim", "dynamixel"] = "sim"
    port: str | None = Field(None, description="dynamixel: serial port (None: the robot file's)")
    dry_run: bool = Field(
        False, description="dynamixel: torque stays off, nothing is written; commands are logged"
    )
    torque_off_on_exit: bool = Field(False, description="dynamixel: torque off at shutdown")
    watchdog: float = Field(0.1, gt=0, description="s without a command: tracks stop")
    state_rate: float = Field(
        100.0,
        ge=50,
        description="Hz of the driver's own tick, which runs a servo cycle (write, read,"
        " servo/state) when no command came; with commands one cycle per command, at most"
        " 2 x state_rate",
    )
    joint_state_timeout: float = Field(0.1, gt=0, description="s without sim joint state: error")
    startup_state_timeout: float = Field(
        30.0,
        gt=0,
        description="s to wait at start for a first valid joint state (where the flippers"
        " are) before refusing to start",
    )


class SimConfig(_Section):
    robot: str | None = None
    map: str = Field("step:angle=20", description="the world's terrain (any MAP form)")
    start: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="x, y of O (m) and yaw (rad)"
    )
    start_flippers: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    rate: float = Field(100.0, gt=0, description="Hz of the world step and sim/mocap")
    mocap_noise_position: float = Field(0.0, ge=0, description="m, std dev per axis")
    mocap_noise_angle: float = Field(0.0, ge=0, description="rad, std dev per axis")
    mocap_latency: float = Field(
        0.0,
        ge=0,
        description="s: a mocap frame is sent on the first tick at least this long after its"
        " own (the clock makes each frame 2 ms before its tick)",
    )
    track_slip: float = Field(0.0, ge=0, lt=1, description="fraction of track speed lost")
    flipper_speed_max: float = Field(4.8, gt=0, description="rad/s the flipper motors turn at most")
    track_time_constant: float = Field(0.02, ge=0, description="s, first-order track speed lag")
    motor_watchdog: float = Field(
        0.1,
        gt=0,
        description="s without sim/joints/command: the simulated motors stop their tracks, as "
        "the XM430s' Bus Watchdog does (the dynamixel backend's bus_watchdog, 100 ms)",
    )
    seed: int = 0
    wire: bool = Field(
        False,
        description="speak the real protocols: the servos as an emulated Dynamixel bus on a "
        "pty (wire_port), the mocap as a NatNet server (the tracker bridge's natnet_* settings)",
    )
    wire_port: str = Field(
        "/tmp/flipper-sim-dynamixel", description="path of the emulated bus (a symlink to a pty)"
    )
    natnet_version: Literal["3.1", "4.1"] = "4.1"
    physics: Literal["quasi_static", "mujoco"] = Field(
        "quasi_static",
        description="quasi_static: the robot's geometric rest pose on the terrain (checks "
        "geometry); mujoco: rigid-body physics (grip, slip, rollover, stuck flippers)",
    )
    friction: float = Field(0.7, gt=0, description="mujoco: sliding friction, robot/terrain")
    physics_timestep: float = Field(0.002, gt=0, le=0.01, description="mujoco: s per step")
    hfield_resolution: float = Field(
        0.01, gt=0, description="mujoco: m, terrain height-field cell (>= the map's)"
    )
    track_spacing: float = Field(0.015, gt=0, description="mujoco: m between track spheres")
    flipper_spacing: float = Field(0.02, gt=0, description="mujoco: m between flipper spheres")
    flipper_mass: float = Field(0.05, gt=0, description="mujoco: kg of each flipper")
    belly_clearance: float = Field(
        0.01, ge=0, description="mujoco: m the belly sits above the tracks' ground line"
    )
    flipper_kp: float = Field(60.0, gt=0, description="mujoco: flipper servo N m/rad")
    flipper_kv: float = Field(0.5, ge=0, description="mujoco: flipper servo N m s/rad")
    flipper_torque_max: float = Field(3.0, gt=0, description="mujoco: flipper servo N m")


class SecuritySettings(_Section):
    """Authentication and access control of the Zenoh network (``shared.security``)."""

    mode: Literal["none", "usrpwd", "mtls"] = Field(
        "none",
        description="none: open network; mtls: mutual TLS, a certificate per identity from "
        "the deployment's CA (tls/ endpoints); usrpwd: user/password per identity; both with "
        "the routers' access-control policy (default deny)",
    )
    credentials: str | None = Field(
        None,
        description="directory of flipper security init (mtls: ca.pem, <identity>.pem and "
        ".key; usrpwd: <identity>.password, users.txt); relative paths are from the "
        "working directory",
    )
    identity: str | None = Field(
        None, description="identity of the operator tools' sessions (default operator)"
    )
    simulated: bool | None = Field(
        None,
        description="allow the sim/** keys (None: when the servo driver's backend or the "
        "tracker bridge's source is sim, or sim.wire is on)",
    )

    @field_validator("identity")
    @classmethod
    def _known_identity(cls, v: str | None) -> str | None:
        if v is not None and v not in IDENTITIES:
            raise ValueError(f"identity {v!r} is not one of {', '.join(IDENTITIES)}")
        return v

    @model_validator(mode="after")
    def _credentials_dir(self) -> SecuritySettings:
        if self.mode != "none":
            if self.credentials is None:
                raise ValueError(
                    f'mode "{self.mode}" needs credentials = DIR (made by flipper security '
                    f"init DIR --mode {self.mode})"
                )
            if not Path(self.credentials).is_dir():
                raise ValueError(
                    f"credentials directory {self.credentials!r} does not exist "
                    f"(flipper security init {self.credentials} makes it)"
                )
        return self


class RecorderConfig(_Section):
    """The run recorder (``flipper-recorder``): one MCAP file per run."""

    directory: str = Field("runs", description="where the recordings go (created if missing)")
    queue: int = Field(
        50_000,
        ge=100,
        description="samples waiting to be written at most; beyond: dropped, counted",
    )
    flush_period: float = Field(
        0.5, gt=0, le=5.0, description="s between flushes: a killed recorder loses at most this"
    )
    tail: float = Field(1.0, ge=0, description="s recorded after the run's done / stopped")


MAX_SIM_SPEED = 20.0  # simulated s per wall s: beyond this no 100 Hz stack keeps up here


class TimeSettings(_Section):
    """The clock every service's timers run on (METHOD section 8, ``shared.clock``)."""

    source: Literal["monotonic", "sim"] = Field(
        "monotonic",
        description='"sim": the world publishes sim/clock and every timer runs on it',
    )
    speed: float = Field(
        1.0,
        gt=0,
        le=MAX_SIM_SPEED,
        description="source sim: the world's pace, simulated s per wall s (> 1: faster)",
    )
    start_timeout: float = Field(
        30.0, gt=0, description="source sim: wall s a service waits for the first sim/clock"
    )
    lockstep: bool = Field(
        False,
        description="source sim: the world steps on only once the servo command answering its"
        " last mocap frame arrived (while the loop is closed): runs independent of how fast"
        " the services are, as PX4's lockstep simulation",
    )
    lockstep_timeout: float = Field(
        0.5, gt=0, description="lockstep: wall s the world waits for an answer, then steps on"
    )


class SchedulingSettings(_Section):
    """Real-time scheduling of the control path (``shared.scheduling``)."""

    realtime_priority: int = Field(
        0, ge=0, le=99, description="SCHED_FIFO priority of realtime_services (0: off)"
    )
    realtime_services: tuple[str, ...] = Field(
        ("router", "sim", "tracker_bridge", "follower", "servo_driver"),
        description="the services that take it: the path from the tracker to the servos (the"
        " simulated world: its mocap clock only, not its physics)",
    )

    cpu_wakeup_latency_us: int | None = Field(
        None,
        ge=0,
        le=CPU_LATENCY_NO_LIMIT_US,
        description="the longest an idle CPU may take to wake (us) while the realtime_services"
        " run: the kernel's CPU latency QoS (/dev/cpu_dma_latency) keeps idle CPUs out of"
        " deeper sleep; 0: idle CPUs poll, never sleep (power for wake-up time); needs root"
        " or write access to the device (unset: the kernel decides)",
    )
    control_cpus: tuple[int, ...] = Field(
        (),
        description="CPUs the realtime_services run on (empty: any), e.g. [1] on a 2-core"
        " computer; their background threads go to background_cpus",
    )
    background_cpus: tuple[int, ...] = Field(
        (),
        description="CPUs of the other services and of the background threads (query"
        " workers, the follower's map watch, the simulated world's physics; empty: any)",
    )

    @field_validator("control_cpus", "background_cpus")
    @classmethod
    def _cpus(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if any(c < 0 for c in v) or len(set(v)) != len(v):
            raise ValueError(f"CPUs must be distinct numbers >= 0, got {list(v)}")
        return v

    @model_validator(mode="after")
    def _cpus_apart(self) -> SchedulingSettings:
        control, background = set(self.control_cpus), set(self.background_cpus)
        if bool(control) != bool(background):
            raise ValueError(
                "control_cpus and background_cpus go together (set both, or neither): the"
                " control path is apart only when everything else runs elsewhere"
            )
        if control & background:
            raise ValueError(
                f"control_cpus and background_cpus share CPU"
                f" {', '.join(map(str, sorted(control & background)))}"
            )
        return self

    @field_validator("realtime_services")
    @classmethod
    def _known(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        unknown = [n for n in v if n not in SERVICE_NAMES]
        if unknown:
            raise ValueError(f"unknown services {unknown}: one of {', '.join(SERVICE_NAMES)}")
        return v


class DeploymentConfig(_Section):
    zenoh: ZenohSettings = ZenohSettings()
    time: TimeSettings = TimeSettings()
    scheduling: SchedulingSettings = SchedulingSettings()
    security: SecuritySettings = SecuritySettings()
    mapper: MapperConfig = MapperConfig()
    planner: PlannerServiceConfig = PlannerServiceConfig()
    tracker_bridge: TrackerBridgeConfig = TrackerBridgeConfig()
    follower: FollowerConfig = FollowerConfig()
    servo_driver: ServoDriverConfig = ServoDriverConfig()
    sim: SimConfig = SimConfig()
    recorder: RecorderConfig = RecorderConfig()

    @model_validator(mode="after")
    def _sim_time_only_in_simulation(self) -> DeploymentConfig:
        t = self.time
        if t.source == "monotonic":
            if t.speed != 1.0 or t.lockstep:
                what = f"time.speed {t.speed:g}" if t.speed != 1.0 else "time.lockstep"
                raise ValueError(
                    f'{what} needs time.source = "sim": a world sped up or held under '
                    "wall-clock services is not a simulation of anything"
                )
            return self
        wall = [
            f"{name} ({why})"
            for name, bad, why in (
                ("sim.wire", self.sim.wire, "the wire protocols' emulators run on wall time"),
                (
                    f"servo_driver.backend {self.servo_driver.backend}",
                    self.servo_driver.backend != "sim",
                    "real servos run on wall time",
                ),
                (
                    f"tracker_bridge.source {self.tracker_bridge.source}",
                    self.tracker_bridge.source != "sim",
                    "only the simulated world's mocap is on its clock",
                ),
            )
            if bad
        ]
        if wall:
            raise ValueError(f'time.source = "sim" cannot run with {"; ".join(wall)}')
        return self

    @model_validator(mode="after")
    def _secure_topology(self) -> DeploymentConfig:
        if self.security.mode == "none":
            return self
        if self.zenoh.mode != "client":
            raise ValueError(
                f'security mode "{self.security.mode}" needs zenoh.mode = "client": a peer\'s '
                "own links bypass the router's access control"
            )
        if self.security.mode == "usrpwd" and self.zenoh.router_connect:
            raise ValueError(
                'security mode "usrpwd" cannot link routers (zenoh.router_connect): a '
                "router link is authenticated one way only, and the connecting router's "
                "access control denies everything on it; connect every service to one "
                'router, or use mode "mtls"'
            )
        if self.security.mode == "mtls":
            z = self.zenoh
            for name in ("connect", "listen", "router_listen", "router_connect"):
                plain = [e for e in getattr(z, name) if not e.startswith("tls/")]
                if plain:
                    raise ValueError(
                        f'security mode "mtls" needs tls/ endpoints: zenoh.{name} has '
                        f"{', '.join(plain)} (e.g. tls/127.0.0.1:7447)"
                    )
        return self


def is_simulated(cfg: DeploymentConfig) -> bool:
    """Whether the ``sim/**`` keys exist in this deployment (``[security] simulated``, else
    the servo driver's backend or the tracker bridge's source is ``sim``, or ``sim.wire``)."""
    if cfg.security.simulated is not None:
        return cfg.security.simulated
    return cfg.servo_driver.backend == "sim" or cfg.tracker_bridge.source == "sim" or cfg.sim.wire


def _problems(exc: ValidationError, sources: Mapping[str, str] | None = None) -> str:
    """The validation errors, one ``key: message`` each; a key that ``sources`` (dotted key
    -> where it came from) names gets its source, e.g. ``(from FLIPPER_FOLLOWER__NOPE)``."""
    out = []
    for err in exc.errors():
        key = ".".join(str(x) for x in err["loc"])
        src = _source_of(key, sources or {})
        out.append(f"{key or '(deployment)'}{f' (from {src})' if src else ''}: {err['msg']}")
    return "; ".join(out)


def _source_of(key: str, sources: Mapping[str, str]) -> str | None:
    """The source of an error at dotted ``key``: the one set exactly there, or above it
    (``sim.start.2`` of ``sim.start``), or below it (``nope`` of ``nope.x``)."""
    if key in sources:
        return sources[key]
    found = [s for k, s in sources.items() if key.startswith(k + ".") or k.startswith(key + ".")]
    return ", ".join(sorted(set(found))) or None


def _set_dotted(data: dict[str, Any], path: list[str], value: Any) -> None:
    d = data
    for k in path[:-1]:
        d = d.setdefault(k, {})
        if not isinstance(d, dict):
            raise DeploymentError(f"{'.'.join(path)}: {k} is not a section")
    d[path[-1]] = value


def _env_value(raw: str) -> Any:
    """An environment value: JSON when it parses (numbers, lists, true), else the string."""
    try:
        return json.loads(raw)
    except ValueError:
        return raw


def _merge(base: dict[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in top.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def load_deployment(
    path: str | Path | None = None,
    *,
    overrides: Mapping[str, Any] | None = None,
    environ: Mapping[str, str] | None = None,
) -> DeploymentConfig:
    """Defaults < file < environment < ``overrides`` (dotted keys, e.g. ``"zenoh.prefix"``).

    ``path`` None reads ``FLIPPER_CONFIG`` when set. Raises :class:`DeploymentError`.
    """
    env = os.environ if environ is None else environ
    data: dict[str, Any] = {}
    where = ""  # the file's path, when there is one
    if path is None and env.get("FLIPPER_CONFIG"):
        path = env["FLIPPER_CONFIG"]
    if path is not None:
        data = read_toml(Path(path), "deployment file", DeploymentError)
        where = f"{path}: "
    sources: dict[str, str] = {}  # dotted key -> the variable or option that set it
    env_data: dict[str, Any] = {}
    for name, raw in env.items():
        if not name.startswith("FLIPPER_") or "__" not in name:
            continue
        section, _, field = name[len("FLIPPER_") :].lower().partition("__")
        keys = [section, *field.split("__")]
        _set_dotted(env_data, keys, _env_value(raw))
        sources[".".join(keys)] = name
    data = _merge(data, env_data)
    over: dict[str, Any] = {}
    for key, value in (overrides or {}).items():
        if value is not None:
            _set_dotted(over, key.split("."), value)
            sources[key] = "the command line"
    data = _merge(data, over)
    try:
        return DeploymentConfig.model_validate(data)
    except ValidationError as exc:
        raise DeploymentError(f"{where}{_problems(exc, sources)}") from None
