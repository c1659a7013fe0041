"""The wire contract: every message on the Zenoh network, as pydantic models.

Every message is a msgpack map (``shared.codec``) carrying ``schema`` (its type and version,
e.g. ``"flipper.pose/1"``) and ``stamp`` (the sender's wall-clock Unix time, s). Receivers judge
staleness on their own monotonic clock (time since receipt), never by comparing stamps across
hosts. Units: metres, seconds, radians, m/s, amperes, volts, degrees Celsius. Floats must be
finite, except map heights (NaN marks an unknown cell). More fields than these are allowed
(and kept) so that newer senders do not break older receivers.

The key of each message is in ``shared.keys``; ``docs/wire-contract.md`` is generated from this
module (``python -m shared.wire_doc``).
"""

from __future__ import annotations

import math
import time
from typing import Any, ClassVar, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

__all__ = [
    "ErrorReply",
    "ExecuteReply",
    "ExecuteRequest",
    "FollowerStatus",
    "InflatedMapMessage",
    "JointReport",
    "MapMessage",
    "MapPatch",
    "Message",
    "PlanReply",
    "PlanRequest",
    "Pose",
    "ServoCommand",
    "ServoState",
    "SimJointsCommand",
    "SimJointsState",
    "StopRequest",
    "ERROR_CODES",
    "EXECUTE_ERRORS",
    "FOLLOWER_STATES",
    "MESSAGE_TYPES",
    "RunPlan",
]

ERROR_CODES = (
    "bad_request",
    "outside_map",
    "no_path",
    "no_map",
    "robot_mismatch",
    "busy",
    "internal",
)
"""``error`` of a failed ``plan`` query."""

EXECUTE_ERRORS = ("bad_request", "busy", "precondition", "no_path", "planner", "internal")
"""``error`` of a failed ``follower/execute`` query."""

FOLLOWER_STATES = ("idle", "preparing", "following", "done", "stopped")

FLIPPERS = ("alpha_l", "alpha_r", "beta_l", "beta_r")
JOINTS = ("track_left", "track_right", *FLIPPERS)

BUS_SILENT = "no servo answers"
"""``servo/state`` ``error`` ending of a bus on which no servo answered in time: ``bus: PORT:
no servo answers`` (the Dynamixel backend)."""


def now() -> float:
    """The sender's wall-clock Unix time (s), for ``stamp``."""
    return time.time()


class Message(BaseModel):
    """Base of every message: ``schema`` and ``stamp``; finite floats; extra fields kept."""

    model_config = ConfigDict(extra="allow", allow_inf_nan=False, frozen=True)
    SCHEMA: ClassVar[str] = ""
    schema_: str = Field("", alias="schema", description="message type and version")
    stamp: float = Field(default_factory=now, description="sender's wall-clock Unix time (s)")

    @model_validator(mode="before")
    @classmethod
    def _default_schema(cls, data: Any) -> Any:
        # made in code: the class's schema; from the wire, shared.codec checks it first
        if isinstance(data, dict) and "schema" not in data:
            return {**data, "schema": cls.SCHEMA}
        return data

    @model_validator(mode="after")
    def _schema_matches(self) -> Message:
        if self.schema_ != type(self).SCHEMA:
            raise ValueError(f"schema is {self.schema_!r}, expected {type(self).SCHEMA!r}")
        return self


def _finite_list(v: list[float], n: int, what: str) -> list[float]:
    if len(v) != n:
        raise ValueError(f"{what} has {n} entries, got {len(v)}")
    if not all(math.isfinite(x) for x in v):
        raise ValueError(f"{what} must be finite")
    return v


# ---------------------------------------------------------------------------------------------
# maps


class _HeightsMessage(Message):
    """A grid of heights (float32 little-endian, row-major) and its shape; NaN = unknown."""

    heights: bytes = Field(description="float32 little-endian, row-major; NaN = unknown")
    shape: tuple[int, int] = Field(description="[rows, cols]")

    @model_validator(mode="after")
    def _sizes(self) -> _HeightsMessage:
        rows, cols = self.shape
        if rows < 1 or cols < 1:
            raise ValueError(f"shape {self.shape} must be positive")
        if len(self.heights) != 4 * rows * cols:
            raise ValueError(
                f"heights has {len(self.heights)} bytes, shape {self.shape} needs {4 * rows * cols}"
            )
        return self

    def array(self) -> NDArray[np.float64]:
        """The heights as a (rows, cols) float64 array."""
        return np.frombuffer(self.heights, dtype="<f4").reshape(self.shape).astype(np.float64)


class MapMessage(_HeightsMessage):
    """``map/elevation``: the whole elevation map (rows = y, cols = x)."""

    SCHEMA: ClassVar[str] = "flipper.map/1"
    layout: Literal["rows=y,cols=x"] = "rows=y,cols=x"
    resolution: float = Field(gt=0, description="m per cell")
    origin: tuple[float, float] = Field(description="[x, y] of the centre of cell (0, 0), m")
    epoch: str = Field(min_length=1, description="random id chosen at mapper start")
    seq: int = Field(ge=0, description="one counter for both maps, +1 on every change")
    source: str = Field("", description="where the map came from")
    sha256: str = Field("", description="the elevation map's identity (docs/plan-format.md)")


class InflatedMapMessage(MapMessage):
    """``map/inflated``: the elevation map dilated by the wheel radius (METHOD section 3)."""

    SCHEMA: ClassVar[str] = "flipper.inflated_map/1"
    radius: float = Field(gt=0, description="the radius the map was inflated by (m)")


class MapPatch(_HeightsMessage):
    """``map/patch``: new heights for a sub-rectangle on the map's grid (NaN: unknown)."""

    SCHEMA: ClassVar[str] = "flipper.map_patch/1"
    origin: tuple[float, float] = Field(description="[x, y] of the centre of its cell (0, 0)")


# ---------------------------------------------------------------------------------------------
# planning


class PlanRequest(Message):
    """``plan`` query payload."""

    SCHEMA: ClassVar[str] = "flipper.plan_request/1"
    start: tuple[float, float] = Field(description="[x, y] of S_middle,2 (m)")
    goal: tuple[float, float] = Field(description="[x, y] (m)")
    step: float | None = Field(None, gt=0, description="m between configurations")
    start_configuration: list[float] | None = Field(
        None,
        description="[ox, oy, oz, yaw, pitch, roll, alpha_l, alpha_r, beta_l, beta_r] to plan "
        "from (re-planning mid-obstacle)",
    )

    @field_validator("start_configuration")
    @classmethod
    def _ten(cls, v: list[float] | None) -> list[float] | None:
        return None if v is None else _finite_list(v, 10, "start_configuration")


class PlanReply(Message):
    """``plan`` ok reply: the plan document of ``docs/plan-format.md`` plus map identity.

    Its schema is the plan's own (``flipper.plan/1``); every plan field is at top level.
    """

    SCHEMA: ClassVar[str] = "flipper.plan/1"
    map_epoch: str
    map_seq: int = Field(ge=0)
    planning_time: float = Field(ge=0, description="s spent planning in the planner")

    def plan_document(self) -> dict[str, Any]:
        """The plan as the CLI writes it (``stamp``, ``map_epoch``, ``map_seq`` dropped)."""
        doc = self.model_dump(by_alias=True)
        for k in ("stamp", "map_epoch", "map_seq"):
            doc.pop(k, None)
        return doc


class ErrorReply(Message):
    """Payload of every ``reply_err``: a code from a fixed list and what went wrong."""

    SCHEMA: ClassVar[str] = "flipper.error/1"
    error: str = Field(description="code: ERROR_CODES for plan, EXECUTE_ERRORS for execute")
    message: str = Field(description="what and where")
    x: float | None = Field(None, description="no_path: s reached along the heading (m)")
    position: tuple[float, float] | None = Field(None, description="no_path: where (m)")
    check: str | None = Field(None, description="no_path: the failed check (METHOD 8)")


# ---------------------------------------------------------------------------------------------
# motion capture


class Pose(Message):
    """``tracker/pose`` (and ``sim/mocap``): the tracked rigid body in the world frame."""

    SCHEMA: ClassVar[str] = "flipper.pose/1"
    position: tuple[float, float, float] = Field(description="[x, y, z] (m)")
    orientation: tuple[float, float, float, float] = Field(description="[qx, qy, qz, qw], Hamilton")
    frame: Literal["world"] = "world"
    source_stamp: float = Field(description="the source's own time (s), e.g. a bag's")
    valid: bool = Field(True, description="false: the source lost tracking; ignore the values")


# ---------------------------------------------------------------------------------------------
# servos


class ServoCommand(Message):
    """``servo/command``: what the follower wants; the servo driver clamps it to the limits."""

    SCHEMA: ClassVar[str] = "flipper.servo_command/1"
    track_left: float = Field(description="m/s at the track surface, positive forward")
    track_right: float
    alpha_l: float = Field(description="rad, METHOD section 1")
    alpha_r: float
    beta_l: float
    beta_r: float
    pose_source_stamp: float | None = Field(
        None, description="source_stamp of the pose this command answers (tracing, latency)"
    )

    def flippers(self) -> tuple[float, float, float, float]:
        return (self.alpha_l, self.alpha_r, self.beta_l, self.beta_r)


class JointReport(BaseModel):
    """Per joint part of ``servo/state``."""

    model_config = ConfigDict(extra="allow", allow_inf_nan=False, frozen=True)
    current: float = Field(description="A")
    voltage: float = Field(description="V")
    temperature: float = Field(description="deg C")
    torque_enabled: bool
    error: str | None = None


class ServoState(Message):
    """``servo/state`` (>= 50 Hz): what the servos measure."""

    SCHEMA: ClassVar[str] = "flipper.servo_state/1"
    track_left: float = Field(description="m/s measured")
    track_right: float
    alpha_l: float = Field(description="rad measured")
    alpha_r: float
    beta_l: float
    beta_r: float
    joints: dict[str, JointReport] = Field(description="per joint: " + ", ".join(JOINTS))
    error: str | None = Field(None, description="a driver-level error (watchdog, bus, ...)")
    watchdog: bool = Field(False, description="true: the tracks are stopped by the watchdog")

    @field_validator("joints")
    @classmethod
    def _all_joints(cls, v: dict[str, JointReport]) -> dict[str, JointReport]:
        missing = [j for j in JOINTS if j not in v]
        if missing:
            raise ValueError(f"joints lacks {', '.join(missing)}")
        return v

    def flippers(self) -> tuple[float, float, float, float]:
        return (self.alpha_l, self.alpha_r, self.beta_l, self.beta_r)

    def first_error(self) -> str | None:
        if self.error:
            return self.error
        for name in JOINTS:
            e = self.joints[name].error
            if e:
                return f"{name}: {e}"
        return None


# ---------------------------------------------------------------------------------------------
# follower


class ExecuteRequest(Message):
    """``follower/execute`` query: a plan to follow, or a plan request to make first."""

    SCHEMA: ClassVar[str] = "flipper.execute/1"
    plan: dict[str, Any] | None = Field(None, description="a plan document (docs/plan-format.md)")
    request: PlanRequest | None = Field(None, description="the follower asks the planner itself")

    @model_validator(mode="after")
    def _one(self) -> ExecuteRequest:
        if (self.plan is None) == (self.request is None):
            raise ValueError("give exactly one of plan and request")
        return self


class ExecuteReply(Message):
    """``follower/execute`` ok reply."""

    SCHEMA: ClassVar[str] = "flipper.execute_reply/1"
    accepted: Literal[True] = True
    configurations: int = Field(ge=1, description="configurations in the plan to follow")
    run_id: str = Field(description="identifies this run in follower/status")


class RunPlan(Message):
    """``follower/plan``: the plan a run follows, put once when the run is accepted (before
    its first status), so a recorder keeps it beside the run's streams."""

    SCHEMA: ClassVar[str] = "flipper.run_plan/1"
    run_id: str = Field(min_length=1, description="the run, as in follower/status")
    plan: dict[str, Any] = Field(description="the plan document (docs/plan-format.md)")


class StopRequest(Message):
    """``follower/stop``: stop now; the follower stays stopped until the next execute."""

    SCHEMA: ClassVar[str] = "flipper.stop/1"
    reason: str = "operator"


class FollowerStatus(Message):
    """``follower/status``: on every change of state and at a few Hz while running."""

    SCHEMA: ClassVar[str] = "flipper.follower_status/1"
    state: Literal["idle", "preparing", "following", "done", "stopped"]
    target_index: int = Field(ge=0)
    progress: float = Field(ge=0, le=1)
    reason: str | None = Field(None, description="why, when stopped: '<code>: <text>'")
    run_id: str | None = None
    configurations: int = Field(0, ge=0)
    position: tuple[float, float, float] | None = Field(None, description="O, latest pose (m)")
    yaw: float | None = None
    pitch: float | None = None
    roll: float | None = None
    track_left: float = 0.0
    track_right: float = 0.0
    flippers: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    loop_rate: float = Field(0.0, ge=0, description="control steps per second, recent")
    pose_rate: float = Field(0.0, ge=0, description="tracked poses received per second, recent")


# ---------------------------------------------------------------------------------------------
# the simulated world's own keys


class SimJointsCommand(Message):
    """``sim/joints/command``: joint-level command, servo driver (sim backend) -> world."""

    SCHEMA: ClassVar[str] = "flipper.sim_joints_command/1"
    track_left: float
    track_right: float
    alpha_l: float
    alpha_r: float
    beta_l: float
    beta_r: float
    torque_enabled: bool = True
    pose_source_stamp: float | None = Field(
        None,
        description="the source_stamp of the pose the last servo command answered (the "
        "world's lockstep waits for it, [time] lockstep)",
    )


class SimJointsState(Message):
    """``sim/joints/state``: the world's motors as measured, world -> servo driver."""

    SCHEMA: ClassVar[str] = "flipper.sim_joints_state/1"
    track_left: float
    track_right: float
    alpha_l: float
    alpha_r: float
    beta_l: float
    beta_r: float
    currents: tuple[float, float, float, float, float, float] = (0.0,) * 6


class SimClockTick(Message):
    """``sim/clock``: the simulated world's time, published once per world step when
    ``[time] source = "sim"`` (METHOD section 8); every service's timers run on it."""

    SCHEMA: ClassVar[str] = "flipper.sim_clock/1"
    time: float = Field(ge=0, description="s of simulated time since the world started")
    speed: float = Field(gt=0, description="the world's pace: simulated s per wall s")


MESSAGE_TYPES: tuple[type[Message], ...] = (
    MapMessage,
    InflatedMapMessage,
    MapPatch,
    PlanRequest,
    PlanReply,
    ErrorReply,
    Pose,
    ServoCommand,
    ServoState,
    ExecuteRequest,
    ExecuteReply,
    RunPlan,
    StopRequest,
    FollowerStatus,
    SimJointsCommand,
    SimJointsState,
    SimClockTick,
)
