"""From a scenario file to the planner's value objects, with every cross-field rule checked.

:func:`load_scenario` is the one place the wire model (:mod:`service.schemas.scenario`) becomes
the frozen :class:`Scenario`.  It collects every problem it finds, each as a
:class:`~service.errors.Reason` naming the field and the fix, and raises them together.

Nothing absurd reaches the planner: :func:`parse_scenario_bytes` bounds the JSON (size, nesting,
duplicate keys), the schema bounds every number to a physical range, and :class:`ScenarioCaps`
bounds the sizes (agents, route phases, obstacles, polygon vertices) that the planner's time and
memory grow with.  ``docs/scenario.md`` derives the ranges and states what the caps give.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import ValidationError

from firmware_sim.motion_map import BoxPose
from firmware_sim.vehicle_profile import (
    BUDGET_LIMIT_KEYS,
    VehicleProfile,
    VehicleProfileError,
    load_profile,
)
from service.errors import Reason, ScenarioError
from service.geometry import Prism, World, make_polygon
from service.leader_mode import LeaderSettings
from service.schemas.scenario import (
    FIELD_RANGE,
    MAX_GENERATED_AGENTS,
    RANGES,
    START_TAGS,
    Agents,
    Box,
    ChainedStart,
    Obstacle,
    ScenarioModel,
)
from service.schemas.scenario import Limits as LimitsModel
from service.swarm import ReferenceStats, box_frame, generate_agents, reference_stats

GRAVITY_MPS2 = 9.80665
"""Standard gravity, m/s^2 (3-D thrust includes it)."""

DEFAULT_MAX_TILT_DEG = 45.0
"""Default 3-D thrust tilt limit, deg: PX4's MPC_TILTMAX_AIR default, what the agents fly with."""

MAX_SCENARIO_BYTES = 64 * 1024 * 1024
"""Largest scenario file accepted, bytes (64 MiB: about 10^6 listed 3-D positions)."""

_BOX_TOL_M = 1e-9


@dataclass(frozen=True)
class Limits:
    """Actuator and spacing limits (SI units)."""

    max_force_N: float | None
    """2-D: largest force magnitude, N."""
    min_thrust_N: float | None
    """3-D: smallest thrust magnitude, N."""
    max_thrust_N: float | None
    """3-D: largest thrust magnitude, N."""
    max_tilt_rad: float | None
    """3-D: largest tilt of the thrust from the vertical, rad (default 45 deg); None in 2-D."""
    min_separation_m: float
    """Smallest allowed distance between agent centres, m."""
    max_separation_m: float | None
    """Largest allowed distance between any two agents (communication range), m."""
    tracking_error_m: float
    """How far a real vehicle may stray from its setpoint, m."""
    max_speed_xy_mps: float | None = None
    """Largest horizontal speed of every agent (and so of the box centre), m/s; None: any."""
    max_speed_up_mps: float | None = None
    """3-D: largest climb rate of every agent, m/s; None: any."""
    max_speed_down_mps: float | None = None
    """3-D: largest descent rate of every agent, m/s; None: any."""
    max_acc_xy_mps2: float | None = None
    """Largest horizontal acceleration of every agent, m/s^2; None: any."""

    @property
    def kinematic(self) -> bool:
        """Whether any speed or acceleration limit is set."""
        return any(
            v is not None
            for v in (
                self.max_speed_xy_mps,
                self.max_speed_up_mps,
                self.max_speed_down_mps,
                self.max_acc_xy_mps2,
            )
        )


@dataclass(frozen=True)
class TakeoffSpec:
    """A take-off from the ground: the map's first phase climbs straight up from the ground
    configuration to the reference configuration (docs/scenario.md, "Take-off and landing")."""

    ground_z_m: float
    """The ground's height, m: the lowest agent's z in the ground configuration."""
    duration_s: float | None
    """The climb's given duration, s, or None for the minimum time."""
    profile: str
    """Its timing profile."""


TAKEOFF_PHASE = "takeoff"
"""The name of a take-off's phase."""

LAND_PHASE = "land"
"""The name of the final descent of a scenario with ``"end": "land"``."""


@dataclass(frozen=True, eq=False)
class BoxSpec:
    """A containment box."""

    center: np.ndarray
    """Centre, m, shape (dim,)."""
    size: np.ndarray
    """Edge lengths in the box's own axes, m, shape (dim,)."""
    yaw_rad: float
    """Yaw about the up axis, rad."""


@dataclass(frozen=True, eq=False)
class GoalSpec:
    """The goal box; size and yaw optional."""

    center: np.ndarray
    """Centre, m, shape (dim,)."""
    size: np.ndarray | None
    """Edge lengths, m, shape (dim,), or None for any."""
    yaw_rad: float | None
    """Yaw, rad, or None for any."""


@dataclass(frozen=True, eq=False)
class RouteStep:
    """One phase of a hand-made route: the pose reached at its end."""

    name: str
    """Label for messages (``phases[k]`` or the user's name)."""
    center: np.ndarray
    """Box centre at the end, m, shape (dim,)."""
    scale: np.ndarray
    """Per-axis stretch at the end, relative to the start box, 1, shape (dim,)."""
    yaw_rad: float
    """Box yaw at the end, rad."""
    duration_s: float | None
    """Given duration, s, or None for the minimum time."""
    profile: str
    """Timing profile name."""


@dataclass(frozen=True, eq=False)
class Scenario:
    """A validated scenario, ready to plan."""

    name: str
    """The scenario's name."""
    dim: int
    """2 or 3."""
    positions: np.ndarray
    """Reference positions X_i, m, shape (N, dim)."""
    radius_m: float
    """Agent radius, m."""
    mass_kg: float
    """Agent mass (the heaviest), kg."""
    limits: Limits
    """Limits."""
    start: BoxSpec
    """The reference box: the reference configuration's containment box, in which the X_i are
    given (a first mission's start box; a chained mission keeps the first mission's)."""
    goal: GoalSpec
    """Goal box."""
    world: World
    """Obstacles and domain."""
    profile: str
    """Default timing profile."""
    route: tuple[RouteStep, ...] | None
    """The hand-made route, or None."""
    document: dict[str, Any]
    """The scenario as validated (JSON-ready), stored in plans."""
    stats: ReferenceStats
    """Nearest pair, hull and diameter of the reference positions (computed once)."""
    initial: BoxPose | None = None
    """Where the fleet starts when not at the reference box (a chained start: centre m, yaw rad,
    scale relative to the reference box); None: it starts at the reference box."""
    vehicle: VehicleProfile | None = None
    """The vehicle profile the limits come from (``"vehicle"``), or None."""
    takeoff: TakeoffSpec | None = None
    """The take-off from the ground before the route, or None (the map starts in the air)."""
    end: str = "hold"
    """``hold`` the goal pose after the route, or ``land``: descend to just above the ground."""
    blend: bool = False
    """Fly the route through its corners (``"blend": true``, :func:`service.planner.plan`)."""
    leaders: LeaderSettings | None = None
    """``"mode": "leaders"``: how the leaders stream (:mod:`service.leader_mode`); None: every
    agent flies the map."""

    @property
    def reference_pose(self) -> BoxPose:
        """The reference box's pose: its centre and yaw, scale 1."""
        return BoxPose(tuple(self.start.center.tolist()), self.start.yaw_rad, (1.0,) * self.dim)

    @property
    def initial_pose(self) -> BoxPose:
        """The pose the plan starts at: :attr:`initial`, or the reference pose."""
        return self.initial if self.initial is not None else self.reference_pose

    @property
    def ground_pose(self) -> BoxPose | None:
        """The ground configuration's pose with a take-off (the reference pose translated
        straight down until the lowest agent is at the ground), else None."""
        if self.takeoff is None:
            return None
        lowest = float(np.min(self.positions[:, 2]))
        c = self.start.center
        z = float(c[2]) - (lowest - self.takeoff.ground_z_m)
        return BoxPose((float(c[0]), float(c[1]), z), self.start.yaw_rad, (1.0,) * self.dim)

    @property
    def map_start_pose(self) -> BoxPose:
        """The pose the map starts at: the ground pose with a take-off, else
        :attr:`initial_pose` (where the route starts)."""
        ground = self.ground_pose
        return ground if ground is not None else self.initial_pose

    @property
    def chained(self) -> bool:
        """Whether the plan starts away from the reference box (a chained start)."""
        return self.initial is not None

    @property
    def inflation_m(self) -> float:
        """How far the box must stay from obstacles and the domain boundary, m."""
        return self.radius_m + self.limits.tracking_error_m


@dataclass(frozen=True)
class MissionEnd:
    """Where a finished or paused mission left the fleet: what ``{"from_mission": id}`` resolves
    to (the server's resolver reads it off the stored plan: :func:`service.resume.mission_end`)."""

    reference: dict[str, Any]
    """The reference box in scenario form (``center`` m, ``size`` m, ``yaw_deg``): the first
    mission's start box, in which the agents' X_i are given."""
    agents: dict[str, Any]
    """The mission's ``agents`` object in scenario form (the same X_i fly on)."""
    pose: BoxPose
    """The box pose the fleet rests at (centre m, yaw rad, scale relative to the reference)."""


MissionResolver = Callable[[str], MissionEnd]
"""Looks a mission id up (raises ScenarioError, or LookupError for an unknown id)."""


MAX_JSON_DEPTH = 64
"""Deepest nesting of arrays and objects accepted in a JSON file (a scenario needs 5)."""

_ESCAPE = re.compile(rb"\\.", re.DOTALL)
_SURROGATE_ESCAPE = re.compile(rb"\\u[dD][89a-fA-F]")
_DEPTH_CHUNK = 1 << 22
_STRUCTURE_BYTES = b'"[]{}'
_OTHER_BYTES = bytes(b for b in range(256) if b not in _STRUCTURE_BYTES)


@dataclass(frozen=True)
class ScenarioCaps:
    """How large a scenario may be: each cap bounds the planner's time and memory.

    The defaults are what ``fleet plan`` accepts; the mission server takes its own from its
    settings (:meth:`service.settings.Settings.scenario_caps`).
    """

    max_agents: int = MAX_GENERATED_AGENTS
    """Most agents, listed or generated."""
    max_route_phases: int = 200
    """Most phases in a hand-made route."""
    max_obstacles: int = 100
    """Most obstacles."""
    max_polygon_vertices: int = 256
    """Most vertices of one polygon (an obstacle's or the domain's)."""


DEFAULT_CAPS = ScenarioCaps()
"""The caps ``fleet plan``, ``fleet check`` and ``fleet sample`` apply."""

MIN_PHASE_MOTION_M = 1e-6
"""Smallest motion of a phase timed by the planner, m: any slighter (but nonzero) motion would get
a minimum duration too short to mean anything (the rounding of a coordinate, timed)."""


def json_nesting_depth(data: bytes) -> int:
    """How deeply arrays and objects nest in JSON text, brackets inside strings ignored.

    data: UTF-8 JSON bytes.  Linear time, memory bounded by a fixed chunk (never recursive), so
    it can run before :func:`json.loads` recurses.  For invalid JSON it may overestimate, never
    underestimate, the depth the decoder would reach.
    """
    # Escapes first (each backslash takes the next byte), so quotes left alternate open/close.
    kept = _ESCAPE.sub(b"", data).translate(None, _OTHER_BYTES)
    inside = np.uint8(0)
    depth = 0
    deepest = 0
    for lo in range(0, len(kept), _DEPTH_CHUNK):
        chunk = np.frombuffer(
            kept, dtype=np.uint8, count=min(_DEPTH_CHUNK, len(kept) - lo), offset=lo
        )
        quote = (chunk == ord('"')).astype(np.uint8)
        in_string = np.bitwise_xor.accumulate(quote) ^ inside
        opening = (chunk == ord("[")) | (chunk == ord("{"))
        closing = (chunk == ord("]")) | (chunk == ord("}"))
        step = np.where(in_string == 1, 0, opening.astype(np.int32) - closing.astype(np.int32))
        levels = depth + np.cumsum(step, dtype=np.int64)
        if levels.size:
            deepest = max(deepest, int(levels.max()))
            depth = int(levels[-1])
        inside = np.uint8(in_string[-1]) if in_string.size else inside
    return deepest


class _DuplicatedKeys(dict[str, Any]):
    """A decoded object in which a key occurred twice (only the last value is kept)."""

    duplicate: str = ""


def _duplicate_key(pairs: list[tuple[str, Any]]) -> str:
    seen: set[str] = set()
    for key, _ in pairs:
        if key in seen:
            return key
        seen.add(key)
    raise AssertionError("no duplicate")  # pragma: no cover - only called when there is one


def _objects_flagging_duplicates(found: list[str]) -> Callable[[list[tuple[str, Any]]], dict]:
    """An ``object_pairs_hook`` that flags (and counts in ``found``) objects with a key twice;
    the paths are found afterwards, only when there is one (the hook cannot see its parents)."""

    def build(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        out = dict(pairs)
        if len(out) == len(pairs):
            return out
        flagged = _DuplicatedKeys(out)
        flagged.duplicate = _duplicate_key(pairs)
        found.append(flagged.duplicate)
        return flagged

    return build


def _walk(node: Any) -> Any:
    """Every (path, value) of a decoded JSON tree, parents first; iterative (depth is bounded
    by :data:`MAX_JSON_DEPTH` already, but a stack costs nothing)."""
    stack: list[tuple[tuple[Any, ...], Any]] = [((), node)]
    while stack:
        path, value = stack.pop()
        yield path, value
        if isinstance(value, dict):
            stack.extend(((*path, k), v) for k, v in value.items())
        elif isinstance(value, list):
            stack.extend(
                ((*path, i), v) for i, v in enumerate(value) if isinstance(v, dict | list | str)
            )


def _tree_reasons(raw: Any, data: bytes, duplicates: bool) -> list[Reason]:
    """Duplicate keys and unencodable strings (lone surrogates) anywhere in a decoded tree.

    The tree is walked only when there is something to find: a duplicate was flagged while
    decoding, or the bytes hold a surrogate escape (``\\ud800``-``\\udfff``)."""
    reasons: list[Reason] = []
    check_text = _SURROGATE_ESCAPE.search(data) is not None
    if not (duplicates or check_text):
        return reasons
    for path, value in _walk(raw):
        if isinstance(value, _DuplicatedKeys):
            reasons.append(
                Reason(
                    _loc((*path, value.duplicate)),
                    "the key occurs twice in one object (JSON would keep only the last value)",
                    "give each key once",
                )
            )
        if check_text and isinstance(value, dict):
            for key in value:
                if not _encodable(key):
                    reasons.append(
                        Reason(
                            _loc(path),
                            "a key holds a lone UTF-16 surrogate",
                            "write the key as valid Unicode",
                        )
                    )
        if check_text and isinstance(value, str) and not _encodable(value):
            reasons.append(
                Reason(_loc(path), "the text holds a lone UTF-16 surrogate", "write valid Unicode")
            )
    return reasons


def _encodable(text: str) -> bool:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def parse_scenario_bytes(data: bytes) -> dict[str, Any]:
    """Decode a scenario (or plan) file's bytes to a JSON object, refusing what JSON lets by.

    data: the file's bytes (UTF-8 JSON), at most :data:`MAX_SCENARIO_BYTES`.
    Raises ScenarioError for an empty, oversized, non-UTF-8 or non-JSON file, a non-object,
    nesting deeper than :data:`MAX_JSON_DEPTH` (checked before decoding, so the decoder never
    recurses that deep), a key given twice in one object (the path is named), NaN or infinity,
    or a lone surrogate.  Time and memory are linear in the size.
    """
    if len(data) > MAX_SCENARIO_BYTES:
        raise ScenarioError(
            Reason(
                "file",
                f"the scenario is {len(data)} bytes, above the {MAX_SCENARIO_BYTES} byte limit",
                "use agents.generate instead of listing millions of positions",
            )
        )
    if not data.strip():
        raise ScenarioError(Reason("file", "the scenario file is empty", "write a JSON object"))
    depth = json_nesting_depth(data)
    if depth > MAX_JSON_DEPTH:
        raise ScenarioError(
            Reason(
                "file",
                f"arrays and objects nest {depth} deep, deeper than the {MAX_JSON_DEPTH} accepted",
                "write a scenario object (it nests 5 deep)",
            )
        )
    duplicates: list[str] = []
    try:
        raw = json.loads(
            data.decode("utf-8"),
            parse_constant=_refuse_constant,
            object_pairs_hook=_objects_flagging_duplicates(duplicates),
        )
    except UnicodeDecodeError as e:
        raise ScenarioError(Reason("file", f"not UTF-8 text ({e.reason})")) from None
    except json.JSONDecodeError as e:
        raise ScenarioError(
            Reason("file", f"not valid JSON: {e.msg} at line {e.lineno} column {e.colno}")
        ) from None
    except ValueError as e:
        raise ScenarioError(Reason("file", str(e), "use finite numbers")) from None
    if not isinstance(raw, dict):
        raise ScenarioError(Reason("file", "the scenario must be a JSON object"))
    reasons = _tree_reasons(raw, data, bool(duplicates))
    if reasons:
        raise ScenarioError(reasons)
    return raw


def _refuse_constant(name: str) -> float:
    raise ValueError(f"{name} is not a finite number")


def _loc(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "scenario"


_RANGE_ERRORS = ("less_than_equal", "greater_than_equal", "less_than", "greater_than")


def _range_reason(field: str, loc: tuple[Any, ...], value: Any, fallback: str) -> Reason:
    """A reason for a number outside its family's range (see schemas.scenario.RANGES)."""
    keys = [p for p in loc if isinstance(p, str)]
    family = FIELD_RANGE.get(keys[-1]) if keys else None
    if family is None:
        return Reason(field, fallback)
    r = RANGES[family]
    unit = f" {r.unit}" if r.unit not in ("", "1") else ""
    return Reason(
        field,
        f"{value!r}{unit} is outside the accepted range [{r.low:g}, {r.high:g}]{unit}",
        r.fix,
    )


MAX_LISTED_REASONS = 50
"""Most schema reasons listed one by one; the rest are counted (a million agents each out of
range would otherwise make a million reasons)."""


def _pydantic_reasons(err: ValidationError) -> list[Reason]:
    reasons = []
    errors = err.errors(include_url=False)
    if len(errors) > MAX_LISTED_REASONS:
        rest = len(errors) - MAX_LISTED_REASONS
        errors = errors[:MAX_LISTED_REASONS]
        reasons.append(
            Reason(
                "scenario",
                f"{rest} more problems like those below are not listed",
                "correct these and submit again",
            )
        )
    for e in errors:
        loc = tuple(
            p
            for p in e["loc"]
            if not (isinstance(p, str) and (p.startswith("function-") or p in START_TAGS))
        )
        field = _loc(loc)
        msg = e["msg"]
        fix = None
        if e["type"] in _RANGE_ERRORS:
            reasons.append(_range_reason(field, loc, e.get("input"), msg))
            continue
        if e["type"] == "extra_forbidden":
            msg = "unknown key (a typo?)"
            fix = "remove it or correct its spelling"
        elif e["type"] in ("float_type", "int_type", "finite_number", "float_parsing"):
            fix = "give a finite number"
        elif e["type"] == "value_error" and "printable" in msg:
            msg = msg.removeprefix("Value error, ")
            fix = "remove control characters (NUL, newlines, escapes) from the name"
        reasons.append(Reason(field, msg, fix))
    return reasons


def _count(node: Any, *keys: str | int) -> int | None:
    """len() of the list at node[keys...], or None when the path is not there or not a list."""
    for key in keys:
        if isinstance(key, int):
            if not isinstance(node, list) or key >= len(node):
                return None
        elif not isinstance(node, dict):
            return None
        node = node[key] if isinstance(key, int) else node.get(key)
    return len(node) if isinstance(node, list) else None


def _cap_reasons(raw: Any, caps: ScenarioCaps) -> list[Reason]:
    """Sizes over the caps, read off the raw object before any validation work is spent."""
    if not isinstance(raw, dict):
        return []
    reasons = []
    agents = raw.get("agents")
    n_agents = _count(raw, "agents", "positions")
    if n_agents is None and isinstance(agents, dict) and isinstance(agents.get("generate"), dict):
        count = agents["generate"].get("count")
        n_agents = count if isinstance(count, int) and not isinstance(count, bool) else None
    if n_agents is not None and n_agents > caps.max_agents:
        reasons.append(
            Reason(
                "agents",
                f"{n_agents} agents, more than the {caps.max_agents} accepted",
                "plan fewer agents, or raise the cap: setting max_agents (fleet serve "
                "--max-agents, FLEET_MAX_AGENTS)",
            )
        )
    n_route = _count(raw, "route")
    if n_route is not None and n_route > caps.max_route_phases:
        reasons.append(
            Reason(
                "route",
                f"{n_route} phases, more than the {caps.max_route_phases} accepted",
                "split the route into several missions, or raise the cap: setting "
                "max_route_phases (fleet serve --max-route-phases, FLEET_MAX_ROUTE_PHASES)",
            )
        )
    n_obstacles = _count(raw, "obstacles")
    if n_obstacles is not None and n_obstacles > caps.max_obstacles:
        reasons.append(
            Reason(
                "obstacles",
                f"{n_obstacles} obstacles, more than the {caps.max_obstacles} accepted",
                "merge neighbouring obstacles, or raise the cap: setting max_obstacles (fleet "
                "serve --max-obstacles, FLEET_MAX_OBSTACLES)",
            )
        )
    polygons = [("domain.polygon", _count(raw, "domain", "polygon"))]
    polygons += [
        (f"obstacles[{k}].polygon", _count(raw, "obstacles", k, "polygon"))
        for k in range(min(n_obstacles or 0, caps.max_obstacles))
    ]
    for field, n in polygons:
        if n is not None and n > caps.max_polygon_vertices:
            reasons.append(
                Reason(
                    field,
                    f"{n} vertices, more than the {caps.max_polygon_vertices} accepted",
                    "simplify the polygon (fewer vertices, e.g. shapely's simplify), or raise the "
                    "cap: setting max_polygon_vertices (fleet serve --max-polygon-vertices, "
                    "FLEET_MAX_POLYGON_VERTICES)",
                )
            )
    return reasons


def _validated_model(raw: Any, caps: ScenarioCaps) -> ScenarioModel:
    reasons = _cap_reasons(raw, caps)
    if reasons:
        raise ScenarioError(reasons)
    try:
        return ScenarioModel.model_validate(raw)
    except ValidationError as e:
        raise ScenarioError(_pydantic_reasons(e)) from None


def _vector(
    values: list[float] | None, dim: int, field: str, reasons: list[Reason]
) -> np.ndarray | None:
    """values as an array of shape (dim,), or None (with a reason when the length is wrong)."""
    if values is None:
        return None
    if len(values) != dim:
        reasons.append(
            Reason(field, f"has {len(values)} components, expected {dim} (dim is {dim})")
        )
        return None
    return np.asarray(values, dtype=float)


@dataclass(frozen=True, eq=False)
class _Boxes:
    """The start and goal boxes as far as they validated (None where they did not)."""

    start_center: np.ndarray | None
    start_size: np.ndarray | None
    start_yaw: float
    goal_center: np.ndarray | None
    goal_size: np.ndarray | None
    goal_yaw: float | None
    initial: BoxPose | None = None
    """A chained start's first pose (None: the reference box)."""

    @property
    def start_ok(self) -> bool:
        return self.start_center is not None and self.start_size is not None

    def first_pose(self) -> tuple[np.ndarray | None, np.ndarray, float]:
        """(centre m, scale, yaw rad) the route starts from."""
        if self.initial is not None:
            return (
                np.asarray(self.initial.center, dtype=float),
                np.asarray(self.initial.scale, dtype=float),
                self.initial.yaw_rad,
            )
        n = len(self.start_size) if self.start_size is not None else 0
        return self.start_center, np.ones(n), self.start_yaw


def _boxes(model: ScenarioModel, reasons: list[Reason]) -> _Boxes:
    """The start and goal boxes; the goal's size must be a valid scale of the start's, since
    the route ends with the box stretched to it."""
    dim = model.dim
    start = model.start
    ref: Box | None = None
    key, initial = "start", None
    if isinstance(start, ChainedStart):
        if start.pose is None or start.reference is None:
            reasons.append(_unresolved_reason(start.from_mission))
        else:
            c = _vector(start.pose.center, dim, "start.pose.center", reasons)
            sc = _vector(start.pose.scale, dim, "start.pose.scale", reasons)
            if c is not None and sc is not None:
                initial = BoxPose(tuple(c.tolist()), float(start.pose.yaw_rad), tuple(sc.tolist()))
            ref, key = start.reference, "start.reference"
    else:
        ref = start
    boxes = _Boxes(
        start_center=None if ref is None else _vector(ref.center, dim, f"{key}.center", reasons),
        start_size=None if ref is None else _vector(ref.size, dim, f"{key}.size", reasons),
        start_yaw=0.0 if ref is None else math.radians(ref.yaw_deg),
        goal_center=_vector(model.goal.center, dim, "goal.center", reasons),
        goal_size=_vector(model.goal.size, dim, "goal.size", reasons),
        goal_yaw=None if model.goal.yaw_deg is None else math.radians(model.goal.yaw_deg),
        initial=initial,
    )
    if initial is not None and boxes.start_size is not None:
        edges = np.asarray(initial.scale) * boxes.start_size
        if np.any(edges > RANGES["length"].high):
            reasons.append(
                Reason(
                    "start.pose.scale",
                    f"makes the box {edges.tolist()} m, larger than {RANGES['length'].high:g} m "
                    "on an axis",
                    "give the pose the fleet is at (the box must stay within the frame's 2000 km)",
                )
            )
    if boxes.start_size is not None and boxes.goal_size is not None:
        ratio = boxes.goal_size / boxes.start_size
        scale = RANGES["scale"]
        if np.any(ratio < scale.low) or np.any(ratio > scale.high):
            reasons.append(
                Reason(
                    "goal.size",
                    f"is {ratio.tolist()} times start.size, outside the scale range "
                    f"[{scale.low:g}, {scale.high:g}] a route can stretch the box by",
                    "give a goal size nearer the start box's",
                )
            )
    return boxes


_PROFILE_CAPS = (
    # (limits key, profile attribute, the given value may not be above (True) / below (False))
    ("max_thrust_N", "max_thrust_N", True),
    ("min_thrust_N", "min_thrust_N", False),
    ("max_tilt_deg", "max_tilt_deg", True),
    ("max_speed_xy_mps", "max_speed_xy_mps", True),
    ("max_speed_up_mps", "max_speed_up_mps", True),
    ("max_speed_down_mps", "max_speed_down_mps", True),
    ("max_acc_xy_mps2", "max_acc_xy_mps2", True),
)
"""The limits a vehicle profile gives, and which way a scenario may tighten each (the tracking
budget is :func:`_profile_budget`'s)."""

_MASS_REL_TOL = 1e-9


def _apply_vehicle(
    model: ScenarioModel, reasons: list[Reason]
) -> tuple[ScenarioModel, VehicleProfile | None]:
    """The model with the named vehicle profile's mass and limits filled in where not given.

    A given limit may be tighter than the profile's, never beyond it (a larger thrust, tilt,
    speed or acceleration, a smaller minimum thrust or tracking budget): each is a reason naming
    the field and the profile's value.  A given mass must be the profile's.  The returned model
    is what the plan stores, so that a stored scenario carries its effective limits.
    """
    if model.vehicle is None:
        return model, None
    try:
        profile = load_profile(model.vehicle)
    except VehicleProfileError as e:
        field = "vehicle" if e.field in ("file", "name") else f"vehicle ({e.field})"
        reasons.append(Reason(field, e.problem, "name a profile in firmware_sim/vehicle_profiles/"))
        return model, None
    if model.dim != 3:
        reasons.append(
            Reason("vehicle", "vehicle profiles are 3-D multirotors", "use dim 3, or omit vehicle")
        )
        return model, profile
    lim = model.limits
    given = lim.model_fields_set
    update: dict[str, Any] = {}
    for key, attr, cap_above in _PROFILE_CAPS:
        mine = float(getattr(profile, attr))
        if key not in given:
            update[key] = mine
            continue
        value = float(getattr(lim, key))
        beyond = value > mine if cap_above else value < mine
        if beyond:
            word = "above" if cap_above else "below"
            reasons.append(
                Reason(
                    f"limits.{key}",
                    f"{value:g} is {word} the {profile.name} profile's {mine:g}: the vehicle "
                    "cannot follow a plan beyond its profile",
                    f"give at most {mine:g}" if cap_above else f"give at least {mine:g}",
                )
            )
    if lim.max_force_N is not None:
        reasons.append(Reason("limits.max_force_N", "is for dim 2", "omit it (3-D uses thrust)"))
    agents_update: dict[str, Any] = {}
    if model.agents.mass_kg is None:
        agents_update["mass_kg"] = profile.mass_kg
    elif abs(model.agents.mass_kg - profile.mass_kg) > _MASS_REL_TOL * profile.mass_kg:
        reasons.append(
            Reason(
                "agents.mass_kg",
                f"{model.agents.mass_kg:g} kg is not the {profile.name} profile's mass "
                f"{profile.mass_kg:g} kg",
                "omit agents.mass_kg (the profile gives it)",
            )
        )
    merged = {**lim.model_dump(exclude_none=True), **update}
    budget, why = _profile_budget(profile, merged)
    if "tracking_error_m" not in given:
        merged["tracking_error_m"] = budget
    elif float(lim.tracking_error_m) < budget:
        reasons.append(
            Reason(
                "limits.tracking_error_m",
                f"{lim.tracking_error_m:g} m is below the {profile.name} profile's budget "
                f"{budget:g} m for these limits ({why})",
                f"give at least {budget:g}",
            )
        )
    new_limits = LimitsModel.model_validate(merged)
    new_agents = model.agents.model_copy(update=agents_update)
    return model.model_copy(update={"limits": new_limits, "agents": new_agents}), profile


def _profile_budget(profile: VehicleProfile, limits: dict[str, Any]) -> tuple[float, str]:
    """The profile's tracking budget for a plan within limits (the scenario's effective limits,
    as the limits model's fields), m, and where it comes from in words: the smallest calibrated
    level (``fleet calibrate``) whose limits contain these, else the profile's own budget (which
    holds for every plan within the profile's limits)."""
    wanted = {k: float(limits[k]) for k in BUDGET_LIMIT_KEYS if limits.get(k) is not None}
    entry = profile.budget_for(wanted)
    if entry is None:
        return profile.tracking_error_m, "its budget for plans up to its own limits"
    return entry.tracking_error_m, f"measured at its calibration level {entry.level!r}"


def _limits(model: ScenarioModel, reasons: list[Reason]) -> Limits:
    """The actuator and spacing limits; force in 2-D, thrust (able to hover) in 3-D."""
    lim = model.limits
    min_sep = (
        lim.min_separation_m if lim.min_separation_m is not None else (2 * model.agents.radius_m)
    )
    if model.dim == 2:
        if lim.max_force_N is None:
            reasons.append(Reason("limits.max_force_N", "required in 2-D", "give the force limit"))
        for key in ("max_thrust_N", "min_thrust_N", "max_tilt_deg"):
            if getattr(lim, key) is not None:
                reasons.append(
                    Reason(f"limits.{key}", "thrust limits are for dim 3", "use max_force_N")
                )
    else:
        if lim.max_thrust_N is None or lim.min_thrust_N is None:
            reasons.append(Reason("limits", "3-D needs max_thrust_N and min_thrust_N", "give both"))
        elif model.agents.mass_kg is not None:
            mass = model.agents.mass_kg
            hover = mass * GRAVITY_MPS2
            if not lim.min_thrust_N < hover < lim.max_thrust_N:
                reasons.append(
                    Reason(
                        "limits",
                        f"the thrust range [{lim.min_thrust_N}, {lim.max_thrust_N}] N cannot "
                        f"hover a {mass} kg vehicle (needs {hover:.4g} N strictly inside)",
                        "raise max_thrust_N, lower min_thrust_N, or correct mass_kg",
                    )
                )
        if lim.max_force_N is not None:
            reasons.append(
                Reason("limits.max_force_N", "is for dim 2", "use max_thrust_N and min_thrust_N")
            )
    if model.dim == 2:
        for key in ("max_speed_up_mps", "max_speed_down_mps"):
            if getattr(lim, key) is not None:
                reasons.append(
                    Reason(f"limits.{key}", "vertical speed limits are for dim 3", "remove it")
                )
    if lim.max_separation_m is not None and lim.max_separation_m <= min_sep:
        reasons.append(
            Reason("limits.max_separation_m", "must exceed min_separation_m", "raise it")
        )
    tilt_deg = lim.max_tilt_deg if lim.max_tilt_deg is not None else DEFAULT_MAX_TILT_DEG
    return Limits(
        max_force_N=lim.max_force_N,
        min_thrust_N=lim.min_thrust_N,
        max_thrust_N=lim.max_thrust_N,
        max_tilt_rad=math.radians(tilt_deg) if model.dim == 3 else None,
        min_separation_m=min_sep,
        max_separation_m=lim.max_separation_m,
        tracking_error_m=lim.tracking_error_m,
        max_speed_xy_mps=lim.max_speed_xy_mps,
        max_speed_up_mps=lim.max_speed_up_mps if model.dim == 3 else None,
        max_speed_down_mps=lim.max_speed_down_mps if model.dim == 3 else None,
        max_acc_xy_mps2=lim.max_acc_xy_mps2,
    )


def _world(model: ScenarioModel, reasons: list[Reason]) -> World:
    """Obstacles (simple polygons, unique names) and the domain."""
    dim = model.dim
    obstacles = []
    for k, ob in enumerate(model.obstacles):
        prism = _prism(ob, dim, f"obstacles[{k}]", reasons)
        if prism is not None:
            obstacles.append(prism)
    names = [ob.name for ob in model.obstacles]
    if len(set(names)) != len(names):
        reasons.append(Reason("obstacles", "obstacle names must be unique", "rename duplicates"))
    domain = None
    if model.domain is not None:
        poly, why = make_polygon(model.domain.polygon, "domain.polygon")
        if why:
            reasons.append(Reason("domain.polygon", why.split(": ", 1)[1]))
        z = _z_range(model.domain.z_range, dim, "domain.z_range", reasons)
        if poly is not None:
            domain = Prism("domain", poly, z)
    return World(dim=dim, obstacles=tuple(obstacles), domain=domain)


def parse_obstacle(raw: Any, dim: int, field: str = "obstacle") -> Prism:
    """One obstacle in the scenario's form (``name``, ``polygon`` m, in 3-D ``z_range`` m),
    checked as a scenario's obstacles are; dim: 2 or 3.  Raises ScenarioError naming the field
    (prefixed by ``field``) that fails."""
    try:
        ob = Obstacle.model_validate(raw)
    except ValidationError as e:
        raise ScenarioError(
            [
                Reason(f"{field}.{r.field}" if r.field else field, r.message, r.fix)
                for r in _pydantic_reasons(e)
            ]
        ) from None
    reasons: list[Reason] = []
    prism = _prism(ob, dim, field, reasons)
    if reasons or prism is None:
        raise ScenarioError(reasons)
    return prism


def _prism(ob: Obstacle, dim: int, field: str, reasons: list[Reason]) -> Prism | None:
    """The obstacle's prism (a simple polygon, m; a z range, m, in 3-D), or None with the
    reasons naming ``field``'s parts."""
    poly, why = make_polygon(ob.polygon, f"{field}.polygon")
    if why:
        reasons.append(
            Reason(
                f"{field}.polygon",
                why.split(": ", 1)[1],
                "list the vertices of a simple polygon in order",
            )
        )
    z = _z_range(ob.z_range, dim, f"{field}.z_range", reasons)
    return None if poly is None else Prism(ob.name, poly, z)


def _agents(
    model: ScenarioModel, boxes: _Boxes, limits: Limits, reasons: list[Reason]
) -> tuple[np.ndarray | None, ReferenceStats | None]:
    """Reference positions (listed or generated) inside the start box and spaced apart."""
    dim = model.dim
    ag = model.agents
    positions = None
    if ag.positions is not None:
        bad = [k for k, p in enumerate(ag.positions) if len(p) != dim]
        if bad:
            reasons.append(
                Reason(
                    f"agents.positions[{bad[0]}]",
                    f"expected {dim} components ({len(bad)} positions have the wrong length)",
                )
            )
        else:
            positions = np.asarray(ag.positions, dtype=float).reshape(-1, dim)
    elif boxes.start_ok:
        gen = ag.generate
        assert gen is not None and boxes.start_center is not None and boxes.start_size is not None
        try:
            positions = generate_agents(
                gen.count,
                gen.layout,
                gen.min_spacing_m,
                gen.seed,
                boxes.start_center,
                boxes.start_size,
                boxes.start_yaw,
            )
        except ValueError as e:
            reasons.append(
                Reason(
                    "agents.generate",
                    str(e),
                    "enlarge the start box or lower count or min_spacing_m",
                )
            )
    if positions is not None and len(positions) == 0:
        reasons.append(Reason("agents", "the swarm is empty", "give at least one agent"))
        positions = None
    if positions is None or not boxes.start_ok:
        return None, None
    assert boxes.start_center is not None and boxes.start_size is not None
    local = box_frame(positions, boxes.start_center, boxes.start_yaw)
    outside = np.flatnonzero(np.any(np.abs(local) > boxes.start_size / 2 + _BOX_TOL_M, axis=1))
    if outside.size:
        i = int(outside[0])
        reasons.append(
            Reason(
                f"agents.positions[{i}]",
                f"{positions[i].tolist()} lies outside the start box ({outside.size} agents do)",
                "enlarge start.size or move the agents inside",
            )
        )
    stats = reference_stats(positions)
    need = limits.min_separation_m + 2 * limits.tracking_error_m
    if stats.closest_pair is not None and stats.min_spacing_m < need:
        i, j = stats.closest_pair
        reasons.append(
            Reason(
                "agents.positions",
                f"agents {i} and {j} are {stats.min_spacing_m:.6g} m apart, closer than "
                f"min_separation_m + 2 x tracking_error_m = {need:.6g} m",
                "space the agents further apart",
            )
        )
    return positions, stats


def _route(model: ScenarioModel, boxes: _Boxes, reasons: list[Reason]) -> tuple[RouteStep, ...]:
    """The hand-made route's poses: each phase keeps the features it does not set."""
    assert model.route is not None
    dim = model.dim
    if not model.route:
        reasons.append(Reason("route", "is empty", "list at least one phase"))
    steps = []
    center, scale, yaw = boxes.first_pose()
    if len(scale) != dim:
        scale = np.ones(dim)
    for k, ph in enumerate(model.route):
        field = f"route[{k}]"
        label = ph.name or field
        if ph.move_to is not None:
            c = _vector(ph.move_to, dim, f"{field}.move_to", reasons)
            center = c if c is not None else center
        if ph.scale is not None:
            s = _vector(ph.scale, dim, f"{field}.scale", reasons)
            scale = s if s is not None else scale
        if ph.yaw_deg is not None:
            yaw = math.radians(ph.yaw_deg)
        if center is None:
            continue
        steps.append(
            RouteStep(label, center, scale, yaw, ph.duration_s, ph.profile or model.profile)
        )
    return tuple(steps)


def _route_reasons(route: tuple[RouteStep, ...], boxes: _Boxes, reasons: list[Reason]) -> None:
    """Boxes the route's scales make larger than the frame, and phases moving too slightly to
    be timed (a minimum duration for a motion of 1e-300 m would be about 1e-150 s)."""
    if not boxes.start_ok:
        return
    assert boxes.start_center is not None and boxes.start_size is not None
    edge_max = RANGES["length"].high
    reach = float(np.linalg.norm(boxes.start_size)) / 2  # farthest agent from the box centre
    prev_center, prev_scale, prev_yaw = boxes.first_pose()
    assert prev_center is not None
    for k, step in enumerate(route):
        edges = step.scale * boxes.start_size
        if np.any(edges > edge_max):
            reasons.append(
                Reason(
                    f"route[{k}].scale",
                    f"makes the box {edges.tolist()} m, larger than {edge_max:g} m on an axis",
                    "give a smaller scale (the box must stay within the frame's 2000 km)",
                )
            )
        motion = float(np.linalg.norm(step.center - prev_center)) + reach * (
            abs(step.yaw_rad - prev_yaw) + float(np.max(np.abs(step.scale - prev_scale)))
        )
        if step.duration_s is None and 0.0 < motion < MIN_PHASE_MOTION_M:
            reasons.append(
                Reason(
                    f"route[{k}]",
                    f"phase {step.name!r} moves the agents by at most {motion:.3g} m, less than "
                    f"{MIN_PHASE_MOTION_M:g} m: too slight to time",
                    "give it a duration_s, or remove it (or make it a real motion)",
                )
            )
        prev_center, prev_scale, prev_yaw = step.center, step.scale, step.yaw_rad


def _goal_check_box(
    boxes: _Boxes, route: tuple[RouteStep, ...] | None, dim: int
) -> tuple[np.ndarray, float]:
    """The goal box to check against the world: half sizes (m, shape (dim,)) and yaw (rad).

    With goal.yaw_deg absent the route decides the yaw: a hand-made route's final yaw; for the
    route planner (any yaw) a box inside the goal box at every yaw (a square inscribed in the
    disc of the smallest horizontal half edge), so that only an impossible goal is refused.
    """
    if boxes.goal_size is None:
        return np.zeros(dim), boxes.goal_yaw or 0.0
    if boxes.goal_yaw is not None:
        return boxes.goal_size / 2, boxes.goal_yaw
    if route:
        return boxes.goal_size / 2, route[-1].yaw_rad
    if route is not None:  # an empty route (already refused): the start's yaw
        return boxes.goal_size / 2, boxes.start_yaw
    half = boxes.goal_size / 2
    inscribed = float(np.min(half[:2])) / math.sqrt(2.0)
    return np.concatenate([[inscribed, inscribed], half[2:]]), 0.0


def _boxes_in_world(
    world: World,
    boxes: _Boxes,
    route: tuple[RouteStep, ...] | None,
    inflation_m: float,
    reasons: list[Reason],
) -> None:
    """The start and goal boxes, inflated, clear of the obstacles and inside the domain.

    A chained start is checked where the fleet is (its pose's box), not at the reference box,
    which it does not fly through."""
    if boxes.start_ok:
        assert boxes.start_center is not None and boxes.start_size is not None
        center, scale, yaw = boxes.first_pose()
        assert center is not None
        _box_in_world(
            world,
            center,
            scale * boxes.start_size / 2,
            yaw,
            inflation_m,
            "start" if boxes.initial is None else "start.pose",
            reasons,
        )
    if boxes.goal_center is not None:
        half, yaw = _goal_check_box(boxes, route, world.dim)
        _box_in_world(world, boxes.goal_center, half, yaw, inflation_m, "goal", reasons)


def load_scenario(
    raw: dict[str, Any],
    *,
    caps: ScenarioCaps = DEFAULT_CAPS,
    ignore_route: bool = False,
    resolve_mission: MissionResolver | None = None,
) -> Scenario:
    """Validate a scenario object and convert it to a :class:`Scenario`.

    raw: the decoded scenario JSON; caps: the largest sizes accepted; ignore_route: drop a
    hand-made route (the route planner will search one), so the goal is checked as the route
    planner will approach it; resolve_mission: looks up ``start.from_mission`` (the server's,
    reading its stored plans): the start's pose and reference and the agents are then filled
    from it, and refused where given otherwise.  Without it a ``from_mission`` start must carry
    its resolved ``pose`` and ``reference`` (as a stored plan's scenario does).  Pure: the
    resolver is the only way out.  Raises ScenarioError with every reason found.
    """
    if resolve_mission is not None:
        raw = resolve_chained_start(raw, resolve_mission)
    else:
        _refuse_unresolved(raw)
    model = _validated_model(raw, caps)
    reasons: list[Reason] = []
    model, vehicle = _apply_vehicle(model, reasons)
    if model.agents.mass_kg is None and model.vehicle is None:
        reasons.append(
            Reason("agents.mass_kg", "required", "give the agents' mass, or name a vehicle profile")
        )
    boxes = _boxes(model, reasons)
    limits = _limits(model, reasons)
    world = _world(model, reasons)
    positions, stats = _agents(model, boxes, limits, reasons)
    route = None
    if model.route is not None and not ignore_route:
        route = _route(model, boxes, reasons)
        _route_reasons(route, boxes, reasons)
    _boxes_in_world(world, boxes, route, model.agents.radius_m + limits.tracking_error_m, reasons)
    takeoff = _takeoff(model, boxes, positions, world, reasons)
    end = model.end or "hold"
    if end != "hold" and model.dim != 3:
        reasons.append(
            Reason("end", f"{model.end!r} is for dim 3 (a 2-D fleet holds)", 'give "hold"')
        )
    if reasons:
        raise ScenarioError(reasons)
    assert positions is not None and stats is not None and boxes.start_ok
    assert boxes.start_center is not None and boxes.start_size is not None
    assert boxes.goal_center is not None and model.agents.mass_kg is not None
    return Scenario(
        name=model.name,
        dim=model.dim,
        positions=positions,
        radius_m=model.agents.radius_m,
        mass_kg=model.agents.mass_kg,
        limits=limits,
        start=BoxSpec(boxes.start_center, boxes.start_size, boxes.start_yaw),
        goal=GoalSpec(boxes.goal_center, boxes.goal_size, boxes.goal_yaw),
        world=world,
        profile=model.profile,
        route=route,
        document=model.model_dump(mode="json", exclude_none=True),
        stats=stats,
        initial=boxes.initial,
        vehicle=vehicle,
        takeoff=takeoff,
        end=end,
        blend=bool(model.blend),
        leaders=_leader_settings(model),
    )


def _leader_settings(model: ScenarioModel) -> LeaderSettings | None:
    """The leaders' stream of a ``"mode": "leaders"`` scenario, or None in map mode."""
    if model.mode != "leaders":
        if model.leaders is not None:
            raise ScenarioError(
                [
                    Reason(
                        "leaders",
                        'is given but the scenario is not in "mode": "leaders"',
                        'add "mode": "leaders", or remove "leaders"',
                    )
                ]
            )
        return None
    lm = model.leaders
    if lm is None:
        return LeaderSettings()
    return LeaderSettings(
        count=lm.count, stream_period_s=lm.stream_period_s, latency_s=lm.latency_s
    )


def floor_z_m(world: World) -> float | None:
    """The domain's floor (its lower z bound), m, or None without one (2-D, no domain, or no
    z range)."""
    dom = world.domain
    if world.dim != 3 or dom is None or dom.z_range is None:
        return None
    return float(dom.z_range[0])


def _takeoff(
    model: ScenarioModel,
    boxes: _Boxes,
    positions: np.ndarray | None,
    world: World,
    reasons: list[Reason],
) -> TakeoffSpec | None:
    """The take-off's ground and timing: a first mission in 3-D, its ground not below the
    domain's floor, every agent of the reference configuration above it.  A chained start has
    none (it flies from where the fleet is: the first mission took off)."""
    tk = model.takeoff
    if tk is None:
        return None
    if model.dim != 3:
        reasons.append(Reason("takeoff", "is for dim 3", "remove it"))
        return None
    if isinstance(model.start, ChainedStart):
        # a chained mission starts where the fleet is, in the air: a resume's or a landing's
        # scenario keeps the first mission's takeoff, which was flown then, not again
        return None
    floor = floor_z_m(world)
    ground = tk.ground_z_m if tk.ground_z_m is not None else (floor or 0.0)
    if floor is not None and ground < floor:
        reasons.append(
            Reason(
                "takeoff.ground_z_m",
                f"{ground:g} m is below the domain's floor {floor:g} m",
                "give the ground's height, at or above domain.z_range[0]",
            )
        )
    if positions is not None and len(positions):
        lowest = float(np.min(positions[:, 2]))
        if lowest - ground < MIN_PHASE_MOTION_M:
            reasons.append(
                Reason(
                    "takeoff.ground_z_m",
                    f"the lowest agent's reference height {lowest:g} m is not above the ground "
                    f"{ground:g} m: there is nothing to climb",
                    "give the start box (the configuration after take-off) above the ground",
                )
            )
    return TakeoffSpec(ground, tk.duration_s, tk.profile or model.profile)


def _unresolved_reason(mission: Any) -> Reason:
    return Reason(
        "start.from_mission",
        f"names mission {mission!r}, which only the mission server can resolve to where it left "
        "the fleet",
        "submit the scenario to the mission server, or give start.pose and start.reference",
    )


def _refuse_unresolved(raw: Any) -> None:
    """A ``from_mission`` start without its pose, with no resolver: refused before the schema
    (which would only miss the agents the server fills in)."""
    start = raw.get("start") if isinstance(raw, dict) else None
    if isinstance(start, dict) and "from_mission" in start and "pose" not in start:
        raise ScenarioError(_unresolved_reason(start["from_mission"]))


def _same_model(model: type[Agents] | type[Box], given: Any, stored: Any) -> bool:
    """Whether two wire objects validate to the same model (defaults filled in)."""
    try:
        return model.model_validate(given) == model.model_validate(stored)
    except ValidationError:
        return False


def resolve_chained_start(raw: dict[str, Any], resolve_mission: MissionResolver) -> dict[str, Any]:
    """raw with a ``{"from_mission": id}`` start resolved: ``start.pose`` and
    ``start.reference`` and ``agents`` filled from where mission id left the fleet.

    Given ones must match it (a scenario whose start is not where the fleet is cannot start):
    each mismatch is a reason naming its field.  Other scenarios are returned unchanged.
    """
    start = raw.get("start") if isinstance(raw, dict) else None
    if not isinstance(start, dict) or not isinstance(start.get("from_mission"), str):
        return raw
    mission = start["from_mission"]
    try:
        end = resolve_mission(mission)
    except LookupError:
        raise ScenarioError(
            Reason(
                "start.from_mission",
                f"no mission {mission!r} to start from",
                "name a finished or paused mission",
            )
        ) from None
    pose = end.pose.to_dict()
    reasons = []
    if "pose" in start and not _same_pose(start["pose"], end.pose):
        reasons.append(
            Reason(
                "start.pose",
                f"is not where mission {mission!r} left the fleet ({pose})",
                "omit start.pose (it is filled from the mission) or give that pose",
            )
        )
    if "reference" in start and not _same_model(Box, start["reference"], end.reference):
        reasons.append(
            Reason(
                "start.reference",
                f"is not mission {mission!r}'s reference box ({end.reference})",
                "omit start.reference (it is filled from the mission)",
            )
        )
    if "agents" in raw and not _same_model(Agents, raw["agents"], end.agents):
        reasons.append(
            Reason(
                "agents",
                f"are not mission {mission!r}'s agents: a chained mission flies the same agents "
                "from where they are",
                "omit agents (they are filled from the mission)",
            )
        )
    if reasons:
        raise ScenarioError(reasons)
    out = dict(raw)
    out["start"] = {"from_mission": mission, "pose": pose, "reference": dict(end.reference)}
    out["agents"] = end.agents
    return out


def _same_pose(given: Any, pose: BoxPose) -> bool:
    """Whether a wire pose is exactly ``pose`` (numbers compared as floats)."""
    if not isinstance(given, dict) or set(given) != {"center", "yaw_rad", "scale"}:
        return False
    try:
        return (
            tuple(float(v) for v in given["center"]) == pose.center
            and float(given["yaw_rad"]) == pose.yaw_rad
            and tuple(float(v) for v in given["scale"]) == pose.scale
        )
    except (TypeError, ValueError):
        return False


def _z_range(
    z: list[float] | None, dim: int, field: str, reasons: list[Reason]
) -> tuple[float, float] | None:
    if dim == 2:
        if z is not None:
            reasons.append(Reason(field, "is for dim 3 only", "remove it"))
        return None
    if z is None:
        reasons.append(Reason(field, "required in 3-D (vertical prism)", "give [z_min, z_max]"))
        return None
    if not z[0] < z[1]:
        reasons.append(Reason(field, f"must be [low, high] with low < high, got {z}"))
        return None
    return (z[0], z[1])


def _box_in_world(
    world: World,
    center: np.ndarray,
    half: np.ndarray,
    yaw: float,
    inflation_m: float,
    field: str,
    reasons: list[Reason],
) -> None:
    """center: m, shape (dim,); half: half edges, m, shape (dim,); yaw: rad."""
    c = center[None, :]
    y = np.array([yaw])
    h = half[None, :]
    d, idx = world.obstacle_clearance(c, y, h)
    if d[0] - inflation_m < 0:
        name = world.obstacles[int(idx[0])].name
        reasons.append(
            Reason(
                field,
                f"the {field} box (inflated by radius + tracking budget {inflation_m:.4g} m) "
                f"meets obstacle {name!r}",
                f"move the {field} box clear of {name!r}",
            )
        )
    dd = world.domain_clearance(c, y, h)
    if dd[0] - inflation_m < 0:
        reasons.append(
            Reason(
                field,
                f"the {field} box (inflated by {inflation_m:.4g} m) is not inside the domain",
                f"move the {field} box inside domain.polygon",
            )
        )
