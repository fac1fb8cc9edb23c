"""The scenario file's schema: strict pydantic models, the one place the wire format is defined.

Strict mode refuses ``false`` for a number and ``"1"`` for a float; ``extra="forbid"`` refuses
unknown keys, so a typo such as ``max_forse_N`` is an error, never silently ignored; NaN and
infinities are refused.  Cross-field rules (vector lengths against ``dim``, agents inside the
start box, ...) are checked where the model is converted to the planner's value objects, in
:mod:`service.scenario`.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Vector = Annotated[list[Finite], Field(min_length=2, max_length=3)]
Point2 = Annotated[list[Finite], Field(min_length=2, max_length=2)]
Interval = Annotated[list[Finite], Field(min_length=2, max_length=2)]
ProfileName = Literal["cycloid", "min_jerk"]


class _Strict(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False)


class AgentGeneration(_Strict):
    """Fill the start box with ``count`` agents instead of listing them."""

    count: Annotated[int, Field(ge=0, le=10_000_000)]
    layout: Literal["grid", "random"] = "grid"
    min_spacing_m: Positive
    seed: int = 0


class Agents(_Strict):
    """The swarm: reference positions X_i (m) or a generator, and the agents' body."""

    positions: list[Vector] | None = None
    generate: AgentGeneration | None = None
    radius_m: Positive
    mass_kg: Positive

    @model_validator(mode="after")
    def _one_source(self) -> Agents:
        if (self.positions is None) == (self.generate is None):
            raise ValueError("give exactly one of agents.positions or agents.generate")
        return self


class Limits(_Strict):
    """Actuator and spacing limits.  2-D: max_force_N; 3-D: min_thrust_N and max_thrust_N."""

    max_force_N: Positive | None = None
    max_thrust_N: Positive | None = None
    min_thrust_N: NonNegative | None = None
    max_tilt_deg: Annotated[float, Field(gt=0.0, lt=90.0, allow_inf_nan=False)] | None = None
    min_separation_m: Positive | None = None
    max_separation_m: Positive | None = None
    tracking_error_m: NonNegative = 0.0


class Box(_Strict):
    """A containment box: centre (m), size per axis (m), yaw about the up axis (deg)."""

    center: Vector
    size: Vector
    yaw_deg: Finite = 0.0


class GoalBox(_Strict):
    """The goal box; size and yaw are optional (then any size and yaw are accepted)."""

    center: Vector
    size: Vector | None = None
    yaw_deg: Finite | None = None


class Obstacle(_Strict):
    """A solid obstacle: a simple polygon (m); in 3-D a vertical prism over z_range (m)."""

    name: Annotated[str, Field(min_length=1, max_length=200)]
    polygon: Annotated[list[Point2], Field(min_length=3)]
    z_range: Interval | None = None


class Domain(_Strict):
    """The region the whole swarm must stay inside: a polygon (m) and, in 3-D, z_range (m)."""

    polygon: Annotated[list[Point2], Field(min_length=3)]
    z_range: Interval | None = None


class RoutePhase(_Strict):
    """One phase: the box pose reached at its end.  Unset features keep their previous value."""

    name: str | None = None
    move_to: Vector | None = None
    scale: Vector | None = None
    yaw_deg: Finite | None = None
    duration_s: Positive | None = None
    profile: ProfileName | None = None


class ScenarioModel(_Strict):
    """A whole scenario file."""

    name: Annotated[str, Field(min_length=1, max_length=200)]
    description: str | None = None
    dim: Literal[2, 3]
    agents: Agents
    limits: Limits
    start: Box
    goal: GoalBox
    obstacles: list[Obstacle] = []
    domain: Domain | None = None
    profile: ProfileName = "cycloid"
    route: list[RoutePhase] | None = None
