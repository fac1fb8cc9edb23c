"""The scenario file's schema: strict pydantic models, the one place the wire format is defined.

Strict mode refuses ``false`` for a number and ``"1"`` for a float; ``extra="forbid"`` refuses
unknown keys, so a typo such as ``max_forse_N`` is an error, never silently ignored; NaN and
infinities are refused.  Every number has a physical range (:data:`RANGES`, derived in
``docs/scenario.md``) so that no quantity the planner derives from it can overflow or lose its
meaning to rounding; names refuse control characters.  Cross-field rules (vector lengths against
``dim``, agents inside the start box, caps on list lengths, ...) are checked where the model is
converted to the planner's value objects, in :mod:`service.scenario`.
"""

from __future__ import annotations

import math
import unicodedata
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    model_validator,
)


@dataclass(frozen=True)
class Range:
    """The accepted closed interval of one family of numbers, and what to do outside it."""

    low: float
    """Smallest accepted value, in ``unit``."""
    high: float
    """Largest accepted value, in ``unit``."""
    unit: str
    """The unit, for messages (``m``, ``s``, ...)."""
    fix: str
    """What a user outside the range should do."""


COORDINATE_MAX_M = 1e6
"""Largest |coordinate| accepted, m: a swarm's local frame (1000 km), where float64 rounding is
about 1e-10 m."""

RANGES: dict[str, Range] = {
    "coordinate": Range(
        -COORDINATE_MAX_M,
        COORDINATE_MAX_M,
        "m",
        "give coordinates in the swarm's local frame, within +-1e6 m of its origin (not "
        "geocentric or projected coordinates)",
    ),
    "length": Range(1e-6, 2e6, "m", "give a length between 1 micrometre and 2000 km"),
    "tracking": Range(0.0, 1e6, "m", "give a tracking budget between 0 and 1e6 m"),
    "mass": Range(1e-3, 1e4, "kg", "give a vehicle mass between 1 g and 10 t"),
    "force": Range(1e-3, 1e7, "N", "give a force or thrust between 1 mN and 10 MN"),
    "min_thrust": Range(0.0, 1e7, "N", "give a thrust between 0 and 10 MN"),
    "speed": Range(1e-3, 1e6, "m/s", "give a speed limit between 1 mm/s and 1000 km/s"),
    "acceleration": Range(
        1e-3, 1e10, "m/s^2", "give an acceleration limit between 1e-3 and 1e10 m/s^2"
    ),
    "duration": Range(
        1e-3,
        1e6,
        "s",
        "give a duration between 1 ms and 1e6 s (11.6 days), or omit it for the minimum time",
    ),
    "yaw": Range(-3600.0, 3600.0, "deg", "give a yaw within +-3600 deg (ten turns)"),
    "scale": Range(
        1e-6,
        1e6,
        "1",
        "give every axis a scale between 1e-6 and 1e6 of the start box (a zero or negative "
        "scale would fold the swarm: det Q must stay > 0)",
    ),
    "seed": Range(0, 2**63 - 1, "", "give a seed between 0 and 2^63 - 1"),
    "yaw_rad": Range(
        -math.radians(7200.0),
        math.radians(7200.0),
        "rad",
        "give a yaw within +-7200 deg, in rad (a plan's poses turn at most that far)",
    ),
}
"""Every number's accepted range by family; :data:`FIELD_RANGE` says which family a key is."""

FIELD_RANGE: dict[str, str] = {
    "positions": "coordinate",
    "center": "coordinate",
    "move_to": "coordinate",
    "polygon": "coordinate",
    "z_range": "coordinate",
    "size": "length",
    "radius_m": "length",
    "min_spacing_m": "length",
    "min_separation_m": "length",
    "max_separation_m": "length",
    "tracking_error_m": "tracking",
    "mass_kg": "mass",
    "max_force_N": "force",
    "max_thrust_N": "force",
    "min_thrust_N": "min_thrust",
    "max_speed_xy_mps": "speed",
    "max_speed_up_mps": "speed",
    "max_speed_down_mps": "speed",
    "max_acc_xy_mps2": "acceleration",
    "ground_z_m": "coordinate",
    "duration_s": "duration",
    "yaw_deg": "yaw",
    "scale": "scale",
    "seed": "seed",
    "yaw_rad": "yaw_rad",
}
"""Which :data:`RANGES` family each scenario key's numbers belong to."""

MAX_NAME_CHARS = 200
"""Longest name (scenario, obstacle, route phase), characters."""

MAX_DESCRIPTION_CHARS = 10_000
"""Longest description, characters."""


def _bounded(family: str) -> Any:
    r = RANGES[family]
    return Field(ge=r.low, le=r.high, allow_inf_nan=False)


def _refuse_controls(value: str, allowed: str) -> str:
    for k, ch in enumerate(value):
        if ch not in allowed and unicodedata.category(ch) in ("Cc", "Cs"):
            raise ValueError(
                f"character {k} is the control or surrogate character U+{ord(ch):04X}; "
                "names must be printable text"
            )
    return value


def _name_text(value: str) -> str:
    return _refuse_controls(value, "")


def _description_text(value: str) -> str:
    return _refuse_controls(value, "\n\t")


Name = Annotated[str, Field(min_length=1, max_length=MAX_NAME_CHARS), AfterValidator(_name_text)]
Description = Annotated[
    str, Field(max_length=MAX_DESCRIPTION_CHARS), AfterValidator(_description_text)
]
Coordinate = Annotated[float, _bounded("coordinate")]
Length = Annotated[float, _bounded("length")]
Duration = Annotated[float, _bounded("duration")]
Force = Annotated[float, _bounded("force")]
Yaw = Annotated[float, _bounded("yaw")]
ScaleFactor = Annotated[float, _bounded("scale")]
Vector = Annotated[list[Coordinate], Field(min_length=2, max_length=3)]
SizeVector = Annotated[list[Length], Field(min_length=2, max_length=3)]
ScaleVector = Annotated[list[ScaleFactor], Field(min_length=2, max_length=3)]
Point2 = Annotated[list[Coordinate], Field(min_length=2, max_length=2)]
Interval = Annotated[list[Coordinate], Field(min_length=2, max_length=2)]
ProfileName = Literal["cycloid", "min_jerk"]
VehicleName = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[a-z0-9][a-z0-9_]*$")]
"""A vehicle profile's name (``firmware_sim/vehicle_profiles/<name>.json``)."""

MAX_GENERATED_AGENTS = 10_000_000
"""Largest ``agents.generate.count`` (a server may cap lower: its ``max_agents`` setting)."""


class _Strict(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False)


class AgentGeneration(_Strict):
    """Fill the start box with ``count`` agents instead of listing them."""

    count: Annotated[int, Field(ge=0, le=MAX_GENERATED_AGENTS)]
    layout: Literal["grid", "random"] = "grid"
    min_spacing_m: Length
    seed: Annotated[int, _bounded("seed")] = 0


class Agents(_Strict):
    """The swarm: reference positions X_i (m) or a generator, and the agents' body."""

    positions: list[Vector] | None = None
    generate: AgentGeneration | None = None
    radius_m: Length
    mass_kg: Annotated[float, _bounded("mass")] | None = None

    @model_validator(mode="after")
    def _one_source(self) -> Agents:
        if (self.positions is None) == (self.generate is None):
            raise ValueError("give exactly one of agents.positions or agents.generate")
        return self


class Limits(_Strict):
    """Actuator, kinematic and spacing limits.  2-D: max_force_N; 3-D: min_thrust_N and
    max_thrust_N (or a ``vehicle`` profile's).  The speed and acceleration limits are optional
    (none: unlimited); ``max_speed_up_mps`` and ``max_speed_down_mps`` are 3-D only."""

    max_force_N: Force | None = None
    max_thrust_N: Force | None = None
    min_thrust_N: Annotated[float, _bounded("min_thrust")] | None = None
    max_tilt_deg: Annotated[float, Field(gt=0.0, lt=90.0, allow_inf_nan=False)] | None = None
    min_separation_m: Length | None = None
    max_separation_m: Length | None = None
    tracking_error_m: Annotated[float, _bounded("tracking")] = 0.0
    max_speed_xy_mps: Annotated[float, _bounded("speed")] | None = None
    max_speed_up_mps: Annotated[float, _bounded("speed")] | None = None
    max_speed_down_mps: Annotated[float, _bounded("speed")] | None = None
    max_acc_xy_mps2: Annotated[float, _bounded("acceleration")] | None = None


class Takeoff(_Strict):
    """A take-off from the ground (docs/scenario.md, "Take-off and landing"): the map starts at
    the ground configuration (the reference configuration translated straight down until its
    lowest agent is at ``ground_z_m``, m; default the domain's floor, or 0) and climbs to the
    start box, at minimum time unless ``duration_s`` (s) is given."""

    ground_z_m: Coordinate | None = None
    duration_s: Duration | None = None
    profile: ProfileName | None = None


class LeaderMode(_Strict):
    """How a ``"mode": "leaders"`` mission streams its leaders (docs/leaders.md): ``count``
    leaders (the swarm's dimension r plus 1, the minimum, or plus 2 so one may fall silent;
    default r + 2 when its followers' budget certifies, else r + 1), their state every
    ``stream_period_s`` (s), heard within ``latency_s`` (s)."""

    count: Annotated[int, Field(ge=2, le=5)] | None = None
    stream_period_s: Annotated[float, Field(gt=0.0, le=1.0)] = 0.02
    latency_s: Annotated[float, Field(ge=0.0, le=1.0)] = 0.03


class Box(_Strict):
    """A containment box: centre (m), size per axis (m), yaw about the up axis (deg)."""

    center: Vector
    size: SizeVector
    yaw_deg: Yaw = 0.0


class StartPose(_Strict):
    """Where the fleet is: the containment box's pose, as a motion map's pose (exact in JSON).

    center m; yaw_rad absolute, rad; scale per axis relative to the reference box, 1.
    """

    center: Vector
    yaw_rad: Annotated[float, _bounded("yaw_rad")]
    scale: ScaleVector


START_FORM_KEYS = frozenset({"from_mission", "pose", "reference"})
"""Keys that make ``start`` a chained start (any one of them); otherwise it is a box."""


class ChainedStart(_Strict):
    """A start where an earlier mission left the fleet (docs/scenario.md, "Chained missions").

    ``reference`` is the first mission's start box, in which the agents' X_i are given (it
    stays the reference of every chained mission); ``pose`` is where the fleet rests, relative
    to it.  ``from_mission`` names the mission; the mission server fills ``pose`` and
    ``reference`` from it (and checks them when given), so a plan stores the resolved form.
    """

    from_mission: Name | None = None
    pose: StartPose | None = None
    reference: Box | None = None

    @model_validator(mode="after")
    def _resolvable(self) -> ChainedStart:
        if (self.pose is None) != (self.reference is None):
            raise ValueError(
                "give both start.pose and start.reference, or neither (the mission server "
                "fills them from start.from_mission)"
            )
        if self.from_mission is None and self.pose is None:
            raise ValueError("give start.from_mission, or start.pose and start.reference")
        return self


START_TAGS = ("box-form", "chained-form")
"""The tags of :data:`StartSpec`'s two forms (dropped from error locations)."""


def _start_form(value: Any) -> str:
    if isinstance(value, ChainedStart) or (
        isinstance(value, dict) and START_FORM_KEYS.intersection(value)
    ):
        return START_TAGS[1]
    return START_TAGS[0]


StartSpec = Annotated[
    Annotated[Box, Tag(START_TAGS[0])] | Annotated[ChainedStart, Tag(START_TAGS[1])],
    Discriminator(_start_form),
]
"""``start``: a box (the reference configuration's, where a first mission starts), or a
:class:`ChainedStart`."""


class GoalBox(_Strict):
    """The goal box; size and yaw are optional (then any size and yaw are accepted)."""

    center: Vector
    size: SizeVector | None = None
    yaw_deg: Yaw | None = None


class Obstacle(_Strict):
    """A solid obstacle: a simple polygon (m); in 3-D a vertical prism over z_range (m)."""

    name: Name
    polygon: Annotated[list[Point2], Field(min_length=3)]
    z_range: Interval | None = None


class Domain(_Strict):
    """The region the whole swarm must stay inside: a polygon (m) and, in 3-D, z_range (m)."""

    polygon: Annotated[list[Point2], Field(min_length=3)]
    z_range: Interval | None = None


class RoutePhase(_Strict):
    """One phase: the box pose reached at its end.  Unset features keep their previous value."""

    name: Name | None = None
    move_to: Vector | None = None
    scale: ScaleVector | None = None
    yaw_deg: Yaw | None = None
    duration_s: Duration | None = None
    profile: ProfileName | None = None


class ScenarioModel(_Strict):
    """A whole scenario file."""

    name: Name
    description: Description | None = None
    dim: Literal[2, 3]
    agents: Agents
    limits: Limits
    start: StartSpec
    goal: GoalBox
    obstacles: list[Obstacle] = []
    domain: Domain | None = None
    profile: ProfileName = "cycloid"
    route: list[RoutePhase] | None = None
    vehicle: VehicleName | None = None
    takeoff: Takeoff | None = None
    end: Literal["hold", "land"] | None = None
    """What happens after the route: ``hold`` (the default, also when absent) or ``land``."""
    blend: bool | None = None
    """Fly the route through its corners (map version 5): one smooth path at minimum time,
    the route's durations ignored, kept when certified and faster than stopping at every corner
    (``fleet plan --blend`` does the same for any scenario).  Absent or false: stop and go."""
    mode: Literal["map", "leaders"] | None = None
    """``map`` (the default): every agent flies the map.  ``leaders``: only the leaders do and
    stream their states; every other agent follows them (docs/leaders.md)."""
    leaders: LeaderMode | None = None
    """The leaders' stream, for ``"mode": "leaders"`` (defaults when absent)."""
