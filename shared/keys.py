"""Key expressions of the contract, under a deployment's prefix (default ``flipper``)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Keys"]


@dataclass(frozen=True)
class Keys:
    """Every key of the wire contract for one prefix (e.g. ``robots/alpha``)."""

    prefix: str = "flipper"

    def _k(self, suffix: str) -> str:
        return f"{self.prefix}/{suffix}"

    @property
    def map_elevation(self) -> str:
        return self._k("map/elevation")

    @property
    def map_inflated(self) -> str:
        return self._k("map/inflated")

    @property
    def map_patch(self) -> str:
        return self._k("map/patch")

    @property
    def plan(self) -> str:
        return self._k("plan")

    @property
    def tracker_pose(self) -> str:
        return self._k("tracker/pose")

    @property
    def servo_command(self) -> str:
        return self._k("servo/command")

    @property
    def servo_state(self) -> str:
        return self._k("servo/state")

    @property
    def follower_execute(self) -> str:
        return self._k("follower/execute")

    @property
    def follower_stop(self) -> str:
        return self._k("follower/stop")

    @property
    def follower_status(self) -> str:
        return self._k("follower/status")

    @property
    def follower_plan(self) -> str:
        return self._k("follower/plan")

    @property
    def sim_mocap(self) -> str:
        return self._k("sim/mocap")

    @property
    def sim_joints_command(self) -> str:
        return self._k("sim/joints/command")

    @property
    def sim_joints_state(self) -> str:
        return self._k("sim/joints/state")

    @property
    def sim_clock(self) -> str:
        return self._k("sim/clock")

    def alive(self, name: str) -> str:
        """Liveliness token of service ``name`` (``router``, ``mapper``, ...)."""
        return self._k(f"alive/{name}")

    @property
    def alive_all(self) -> str:
        return self._k("alive/*")
