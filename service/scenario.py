"""From a scenario file to the planner's value objects, with every cross-field rule checked.

:func:`load_scenario` is the one place the wire model (:mod:`service.schemas.scenario`) becomes
the frozen :class:`Scenario`.  It collects every problem it finds, each as a
:class:`~service.errors.Reason` naming the field and the fix, and raises them together.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import ValidationError

from service.errors import Reason, ScenarioError
from service.geometry import Prism, World, make_polygon
from service.schemas.scenario import ScenarioModel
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
    """Start box (the reference configuration's containment box)."""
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

    @property
    def inflation_m(self) -> float:
        """How far the box must stay from obstacles and the domain boundary, m."""
        return self.radius_m + self.limits.tracking_error_m


def parse_scenario_bytes(data: bytes) -> dict[str, Any]:
    """Decode a scenario file's bytes to a JSON object.

    data: the file's bytes (UTF-8 JSON), at most :data:`MAX_SCENARIO_BYTES`.
    Raises ScenarioError for an empty, oversized, non-UTF-8 or non-JSON file, or a non-object.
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
    try:
        raw = json.loads(data.decode("utf-8"), parse_constant=_refuse_constant)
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


def _pydantic_reasons(err: ValidationError) -> list[Reason]:
    reasons = []
    for e in err.errors(include_url=False):
        loc = tuple(p for p in e["loc"] if not (isinstance(p, str) and p.startswith("function-")))
        field = _loc(loc)
        msg = e["msg"]
        fix = None
        if e["type"] == "extra_forbidden":
            msg = "unknown key (a typo?)"
            fix = "remove it or correct its spelling"
        elif e["type"] in ("float_type", "int_type", "finite_number", "float_parsing"):
            fix = "give a finite number"
        reasons.append(Reason(field, msg, fix))
    return reasons


def load_scenario(raw: dict[str, Any]) -> Scenario:
    """Validate a scenario object and convert it to a :class:`Scenario`.

    raw: the decoded scenario JSON.
    Raises ScenarioError with every reason found.
    """
    try:
        model = ScenarioModel.model_validate(raw)
    except ValidationError as e:
        raise ScenarioError(_pydantic_reasons(e)) from None
    reasons: list[Reason] = []
    dim = model.dim

    def vec(values: list[float] | None, field: str) -> np.ndarray | None:
        if values is None:
            return None
        if len(values) != dim:
            reasons.append(
                Reason(field, f"has {len(values)} components, expected {dim} (dim is {dim})")
            )
            return None
        return np.asarray(values, dtype=float)

    start_center = vec(model.start.center, "start.center")
    start_size = vec(model.start.size, "start.size")
    if start_size is not None and np.any(start_size <= 0):
        reasons.append(Reason("start.size", "every edge must be > 0 m", "give a positive size"))
        start_size = None
    goal_center = vec(model.goal.center, "goal.center")
    goal_size = vec(model.goal.size, "goal.size")
    if goal_size is not None and np.any(goal_size <= 0):
        reasons.append(Reason("goal.size", "every edge must be > 0 m", "give a positive size"))
    start_yaw = math.radians(model.start.yaw_deg)

    lim = model.limits
    min_sep = lim.min_separation_m
    if min_sep is None:
        min_sep = 2 * model.agents.radius_m
    mass = model.agents.mass_kg
    if dim == 2:
        if lim.max_force_N is None:
            reasons.append(Reason("limits.max_force_N", "required in 2-D", "give the force limit"))
        for key in ("max_thrust_N", "min_thrust_N", "max_tilt_deg"):
            if getattr(lim, key) is not None:
                reasons.append(
                    Reason(f"limits.{key}", "thrust limits are for dim 3", "use max_force_N")
                )
    else:
        if lim.max_thrust_N is None or lim.min_thrust_N is None:
            reasons.append(
                Reason("limits", "3-D needs max_thrust_N and min_thrust_N", "give both")
            )
        else:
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
    if lim.max_separation_m is not None and lim.max_separation_m <= min_sep:
        reasons.append(
            Reason("limits.max_separation_m", "must exceed min_separation_m", "raise it")
        )
    limits = Limits(
        max_force_N=lim.max_force_N,
        min_thrust_N=lim.min_thrust_N,
        max_thrust_N=lim.max_thrust_N,
        max_tilt_rad=(
            math.radians(lim.max_tilt_deg if lim.max_tilt_deg is not None
                         else DEFAULT_MAX_TILT_DEG) if dim == 3 else None
        ),
        min_separation_m=min_sep,
        max_separation_m=lim.max_separation_m,
        tracking_error_m=lim.tracking_error_m,
    )

    # world
    obstacles = []
    for k, ob in enumerate(model.obstacles):
        field = f"obstacles[{k}]"
        poly, why = make_polygon(ob.polygon, f"{field}.polygon")
        if why:
            reasons.append(Reason(f"{field}.polygon", why.split(": ", 1)[1], "list the vertices "
                                  "of a simple polygon in order"))
        z = _z_range(ob.z_range, dim, f"{field}.z_range", reasons)
        if poly is not None:
            obstacles.append(Prism(ob.name, poly, z))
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
    world = World(dim=dim, obstacles=tuple(obstacles), domain=domain)

    # agents
    positions = None
    stats = None
    ag = model.agents
    if ag.positions is not None:
        bad = [k for k, p in enumerate(ag.positions) if len(p) != dim]
        if bad:
            reasons.append(
                Reason(f"agents.positions[{bad[0]}]", f"expected {dim} components "
                       f"({len(bad)} positions have the wrong length)")
            )
        else:
            positions = np.asarray(ag.positions, dtype=float).reshape(-1, dim)
    elif start_center is not None and start_size is not None:
        gen = ag.generate
        assert gen is not None
        try:
            positions = generate_agents(
                gen.count, gen.layout, gen.min_spacing_m, gen.seed, start_center, start_size,
                start_yaw,
            )
        except ValueError as e:
            reasons.append(Reason("agents.generate", str(e), "enlarge the start box or lower "
                                  "count or min_spacing_m"))
    if positions is not None and len(positions) == 0:
        reasons.append(Reason("agents", "the swarm is empty", "give at least one agent"))
        positions = None

    if positions is not None and start_center is not None and start_size is not None:
        local = box_frame(positions, start_center, start_yaw)
        outside = np.flatnonzero(np.any(np.abs(local) > start_size / 2 + _BOX_TOL_M, axis=1))
        if outside.size:
            i = int(outside[0])
            reasons.append(
                Reason(
                    f"agents.positions[{i}]",
                    f"{positions[i].tolist()} lies outside the start box "
                    f"({outside.size} agents do)",
                    "enlarge start.size or move the agents inside",
                )
            )
        stats = reference_stats(positions)
        need = min_sep + 2 * lim.tracking_error_m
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

    # start and goal against the world
    infl = ag.radius_m + lim.tracking_error_m
    if start_center is not None and start_size is not None:
        _box_in_world(world, start_center, start_size, start_yaw, infl, "start", reasons)
    if goal_center is not None:
        gsize = goal_size if goal_size is not None and np.all(goal_size > 0) else None
        gyaw = math.radians(model.goal.yaw_deg) if model.goal.yaw_deg is not None else 0.0
        if gsize is not None:
            _box_in_world(world, goal_center, gsize, gyaw, infl, "goal", reasons)
        else:
            _box_in_world(world, goal_center, np.zeros(dim), gyaw, infl, "goal", reasons)

    # route
    route = None
    if model.route is not None:
        if not model.route:
            reasons.append(Reason("route", "is empty", "list at least one phase"))
        steps = []
        center, scale, yaw = start_center, np.ones(dim), start_yaw
        for k, ph in enumerate(model.route):
            field = f"route[{k}]"
            label = ph.name or field
            if ph.move_to is not None:
                c = vec(ph.move_to, f"{field}.move_to")
                center = c if c is not None else center
            if ph.scale is not None:
                s = vec(ph.scale, f"{field}.scale")
                if s is not None and np.any(s <= 0):
                    reasons.append(
                        Reason(
                            f"{field}.scale",
                            f"phase {label!r} would fold the swarm (scale {s.tolist()} has a "
                            f"zero or negative axis; det Q must stay > 0)",
                            "give every axis a scale > 0",
                        )
                    )
                elif s is not None:
                    scale = s
            if ph.yaw_deg is not None:
                yaw = math.radians(ph.yaw_deg)
            if center is None:
                continue
            steps.append(
                RouteStep(label, center, scale, yaw, ph.duration_s, ph.profile or model.profile)
            )
        route = tuple(steps)

    if reasons:
        raise ScenarioError(reasons)
    assert positions is not None and start_center is not None and start_size is not None
    assert goal_center is not None and stats is not None
    return Scenario(
        name=model.name,
        dim=dim,
        positions=positions,
        radius_m=ag.radius_m,
        mass_kg=mass,
        limits=limits,
        start=BoxSpec(start_center, start_size, start_yaw),
        goal=GoalSpec(
            goal_center,
            goal_size,
            math.radians(model.goal.yaw_deg) if model.goal.yaw_deg is not None else None,
        ),
        world=world,
        profile=model.profile,
        route=route,
        document=model.model_dump(mode="json", exclude_none=True),
        stats=stats,
    )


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
    size: np.ndarray,
    yaw: float,
    inflation_m: float,
    field: str,
    reasons: list[Reason],
) -> None:
    c = center[None, :]
    y = np.array([yaw])
    h = (size / 2)[None, :]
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
