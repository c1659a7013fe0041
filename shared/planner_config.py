"""Planner settings: every default of METHOD section 5 as a validated value, none in code."""

from __future__ import annotations

import math
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

DEG = math.pi / 180.0


class PlannerConfig(BaseModel):
    """Search and check parameters (metres, radians, seconds)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    step: float = Field(
        0.015, ge=0.001, le=0.2, description="Delta_x: advance per step (m), 1 mm to 0.2 m"
    )
    height_step: float = Field(0.025, gt=0, description="Delta_h between sampled heights (m)")
    height_samples: int = Field(4, ge=1, le=20, description="K: heights D(P) + k Delta_h")
    cost_points: int = Field(11, ge=2, description="n: points on the base's middle line")
    tol: float = Field(0.002, ge=0, description="free: z >= D - tol (m)")
    eps: float = Field(0.005, ge=0, description="touching: z <= D + eps (m)")
    pitch_sample: float = Field(math.pi / 20, gt=0, description="contact pitch interval step")
    pitch_offsets: tuple[float, ...] = Field(
        (0.0, 5 * DEG, 10 * DEG, 15 * DEG), description="previous pitch +- these"
    )
    height_offsets: tuple[float, ...] = Field(
        (-0.03, -0.02, -0.01, 0.0, 0.01, 0.02, 0.03), description="previous S2 height + these"
    )
    beam_width: int = Field(
        6, ge=1, le=1000, description="partial paths kept per step in the first search"
    )
    retry_beam_widths: tuple[Annotated[int, Field(ge=1, le=1000)], ...] = Field(
        (20,), description="wider beams searched again, in turn, after a refusal"
    )
    bucket_height: float = Field(0.01, gt=0, description="beam bucket of S_middle,2 height (m)")
    bucket_pitch: float = Field(5 * DEG, gt=0, description="beam bucket of pitch (rad)")
    bucket_flipper: float = Field(
        15 * DEG, gt=0, description="beam bucket of the front / rear flipper posture (rad)"
    )
    forward_speed: float = Field(0.05, gt=0, description="nominal speed: step duration (m/s)")
    max_step_pitch: float = Field(15 * DEG, gt=0)
    max_step_roll: float = Field(10 * DEG, gt=0)
    max_step_height: float = Field(0.03, gt=0, description="S_middle,2 height change (m)")
    sweep_angle: float = Field(1 * DEG, gt=0, description="sweep interpolation: angle step")
    sweep_distance: float = Field(0.003, gt=0, description="sweep interpolation: S2 step (m)")
    min_stability_margin: float = Field(0.0, description="CoG inside support polygon by (m)")
    stability_directions: int = Field(36, ge=8, description="support-function directions")
    time_budget: float = Field(300.0, gt=0, description="search time limit (s)")

    def max_step_flipper(self, flipper_rate: float) -> float:
        """Flipper change allowed per step: rate x step duration (rad)."""
        return flipper_rate * self.step / self.forward_speed
