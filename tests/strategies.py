"""Hypothesis strategies shared by the math tests: random maps, swarms and scenarios."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import strategies as st

from firmware_sim.motion_map import BoxPose, MotionMap, Phase
from firmware_sim.profiles import PROFILES

finite = st.floats(min_value=-20.0, max_value=20.0, allow_nan=False, allow_infinity=False)
scales = st.floats(min_value=0.2, max_value=2.0)
yaws = st.floats(min_value=-math.pi, max_value=math.pi)
durations = st.floats(min_value=0.2, max_value=5.0)


@st.composite
def motion_maps(draw, dim: int | None = None, max_phases: int = 4) -> MotionMap:
    """A random valid map of 1..max_phases phases."""
    dim = dim or draw(st.sampled_from([2, 3]))
    ref_c = tuple(draw(finite) for _ in range(dim))
    ref_yaw = draw(yaws)
    pose = BoxPose(ref_c, ref_yaw, (1.0,) * dim)
    phases = []
    t = 0.0
    for _ in range(draw(st.integers(1, max_phases))):
        nxt = BoxPose(
            tuple(draw(finite) for _ in range(dim)),
            draw(yaws),
            tuple(draw(scales) for _ in range(dim)),
        )
        T = draw(durations)
        phases.append(Phase(t, T, draw(st.sampled_from(sorted(PROFILES))), pose, nxt))
        pose = nxt
        t += T
    return MotionMap(dim, ref_c, ref_yaw, tuple(phases))


def reference_points(draw, dim: int, n: int) -> np.ndarray:
    """n random reference points, m, shape (n, dim)."""
    return np.array([[draw(finite) for _ in range(dim)] for _ in range(n)])


# ---------------------------------------------------------------------------------------------
# Scenario dictionaries for the brute-force property tests (tests/service/
# test_certificate_bruteforce.py): near-degenerate swarms, extreme but finite magnitudes, tiny
# and huge durations.  Each draws a whole scenario file's dictionary (docs/scenario.md); some are
# refused by validation, which the tests count and skip.

SWARM_KINDS = ("generic", "flat", "collinear", "near_coincident")
"""The swarm shapes :func:`brute_force_scenarios` draws."""

OFFSETS_M = (0.0, 10.0, 1e3, 1e5, 1e6)
"""Distances of the scenario from the origin, m, up to the validation cap on coordinates (1e6 m;
the scenario is pulled in by 20 start-box lengths so that every coordinate it draws is inside)."""

MIN_LENGTH_M = 1e-6
"""The smallest box edge validation accepts, m; a thinner swarm sits in a box this thick."""

LENGTH_SCALES_M = (1e-2, 1.0, 30.0, 1e3)
"""Sizes of the start box, m."""


def _log_uniform(draw, lo: float, hi: float) -> float:
    """A float between lo and hi, uniform in log (lo, hi > 0)."""
    return math.exp(draw(st.floats(math.log(lo), math.log(hi))))


def _swarm_local(draw, kind: str, dim: int, size: np.ndarray) -> np.ndarray:
    """Agents in the start box's own axes, m, shape (n, dim): the long axis' two ends, then
    random points (exactly on the thin axes' mid-plane or line for flat and collinear swarms,
    except one off-plane agent for flat)."""
    n = draw(st.integers(3 if kind == "flat" else 2, 9))
    half = size / 2.0
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    local = rng.uniform(-1.0, 1.0, (n, dim)) * half
    local[:2] = 0.0
    local[0, 0], local[1, 0] = -half[0], half[0]
    if kind in ("flat", "collinear"):
        thin = list(range(1, dim)) if kind == "collinear" else [dim - 1]
        local[:, thin] = 0.0
        if kind == "flat":
            local[draw(st.integers(2, n - 1)), thin] = half[thin] * draw(st.floats(-1.0, 1.0))
    return local


@st.composite
def brute_force_scenarios(draw, dim: int) -> dict:
    """A scenario dictionary for the brute-force property tests (docs/scenario.md).

    Draws the swarm's kind (:data:`SWARM_KINDS`; flat: thickness 1e-9..1e-6 relative; near
    coincident: one pair within 1e-9 m of min_separation_m + 2 x tracking_error_m), its size
    (:data:`LENGTH_SCALES_M`) and distance from the origin (:data:`OFFSETS_M`), a route of 1..3
    phases moving, scaling (on a flat swarm's thin axis up to 1/thickness) and turning the box,
    each with a duration from 1e-3 s to 1e5 s or the minimum time, limits, up to two box
    obstacles near the route, sometimes a wall touching the start box's inflated side (to within
    0 to 1e-6 box lengths), and an optional domain around it all.
    """
    kind = draw(st.sampled_from(SWARM_KINDS))
    L = draw(st.sampled_from(LENGTH_SCALES_M))
    size = np.array([L * draw(st.floats(0.3, 1.0)) for _ in range(dim)])
    size[0] = L
    thickness = _log_uniform(draw, 1e-9, 1e-6) if kind in ("flat", "collinear") else 1.0
    if kind in ("flat", "collinear"):
        size[1 if kind == "collinear" else dim - 1 :] = L * thickness
    local = _swarm_local(draw, kind, dim, size)
    size = np.maximum(size, MIN_LENGTH_M)  # the box may be thicker than the swarm, not thinner
    reach = max(0.0, draw(st.sampled_from(OFFSETS_M)) - 20.0 * L)
    offset = reach * np.array([draw(st.sampled_from([-1.0, 1.0])) for _ in range(dim)])
    start_yaw = draw(st.sampled_from([0.0, 30.0, -135.0]))
    c, s = math.cos(math.radians(start_yaw)), math.sin(math.radians(start_yaw))
    world = local.copy()
    world[:, 0] = c * local[:, 0] - s * local[:, 1]
    world[:, 1] = s * local[:, 0] + c * local[:, 1]
    center = offset.copy()
    if dim == 3:
        center[2] = abs(center[2]) + 2.0 * L  # above the ground, still inside the cap
    pos = world + center
    gaps = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)
    spacing = float(np.min(gaps[np.triu_indices(len(pos), 1)]))
    tracking = draw(st.sampled_from([0.0, 0.0, 0.01])) * spacing
    if kind == "near_coincident":
        min_sep = spacing - 2.0 * tracking - draw(st.sampled_from([0.0, 1e-12, 1e-10, 1e-9]))
    else:
        min_sep = spacing * draw(st.floats(0.05, 0.9)) - 2.0 * tracking
    radius = min_sep * draw(st.floats(0.1, 0.5))

    route = []
    prev = center.copy()
    for _ in range(draw(st.integers(1, 3))):
        step: dict = {}
        if draw(st.booleans()):
            move = np.array([draw(st.floats(-3.0, 3.0)) for _ in range(dim)]) * L
            if dim == 3:
                move[2] = abs(move[2]) * 0.3
            prev = prev + move
            step["move_to"] = prev.tolist()
        if draw(st.booleans()) or not step:
            # a near-coincident pair survives expansions only: contracting it is a sure failure
            low = 1.0 if kind == "near_coincident" else 0.3
            sc = [draw(st.floats(low, 2.0)) for _ in range(dim)]
            if kind in ("flat", "collinear") and draw(st.booleans()):
                # blow the thin axes up to a normal size: the off-plane agent accelerates most
                for ax in range(1, dim) if kind == "collinear" else [dim - 1]:
                    sc[ax] = min(1e6, draw(st.floats(0.1, 1.0)) / thickness)
            step["scale"] = sc
        if draw(st.booleans()):
            step["yaw_deg"] = draw(
                st.one_of(st.floats(-180.0, 180.0), st.sampled_from([-720.0, 3600.0]))
            )
        if draw(st.booleans()):
            step["duration_s"] = draw(
                st.one_of(st.sampled_from([1e-3, 1e3, 1e5]), st.floats(0.05, 20.0))
            )
        if draw(st.booleans()):
            step["profile"] = draw(st.sampled_from(sorted(PROFILES)))
        route.append(step)

    mass = draw(st.floats(0.05, 3.0))
    limits: dict = {"min_separation_m": min_sep, "tracking_error_m": tracking}
    if dim == 2:
        limits["max_force_N"] = _log_uniform(draw, 0.05, 500.0)
    else:
        hover = mass * 9.80665
        limits["min_thrust_N"] = hover * draw(st.floats(0.0, 0.9))
        limits["max_thrust_N"] = hover * draw(st.floats(1.1, 4.0))
        if draw(st.booleans()):
            limits["max_tilt_deg"] = draw(st.floats(10.0, 85.0))
    raw: dict = {
        "name": f"brute-{kind}",
        "dim": dim,
        "agents": {"positions": pos.tolist(), "radius_m": radius, "mass_kg": mass},
        "limits": limits,
        "start": {
            "center": center.tolist(),
            "size": (size * (1 + 1e-9)).tolist(),
            "yaw_deg": start_yaw,
        },
        "goal": {"center": prev.tolist()},
        "route": route,
    }
    # obstacles near the route's corners, a domain around everything (each optional)
    corners = np.array([center, *[np.asarray(r["move_to"]) for r in route if "move_to" in r]])
    obstacles = []
    for k in range(draw(st.integers(0, 2))):
        # beside a corner of the route (1.5..4 box lengths away): near the path, rarely on the
        # start or the goal, which validation would refuse
        bearing, away = draw(st.floats(-math.pi, math.pi)), draw(st.floats(1.5, 4.0)) * L
        at = corners[draw(st.integers(0, len(corners) - 1))][:2] + away * np.array(
            [math.cos(bearing), math.sin(bearing)]
        )
        w, h = draw(st.floats(0.05, 1.0)) * L, draw(st.floats(0.05, 1.0)) * L
        ob: dict = {
            "name": f"B{k}",
            "polygon": [
                [at[0] - w, at[1] - h],
                [at[0] + w, at[1] - h],
                [at[0] + w, at[1] + h],
                [at[0] - w, at[1] + h],
            ],
        }
        if dim == 3:
            ob["z_range"] = [0.0, float(np.max(corners[:, 2])) + draw(st.floats(-1.0, 1.0)) * L]
        obstacles.append(ob)
    if draw(st.integers(0, 3)) == 0:
        # a wall touching the start box's +x side inflated by radius + tracking budget, to within
        # delta: a clearance margin of exactly delta at t = 0 (validation may refuse delta 0)
        infl = radius + tracking
        delta = draw(st.sampled_from([0.0, 1e-12, 1e-9, 1e-6])) * L
        x0 = size[0] / 2.0 * (1 + 1e-9) + infl + delta
        w, h = draw(st.floats(0.05, 1.0)) * L, size[1] * draw(st.floats(0.5, 3.0))
        local_wall = np.array([[x0, -h], [x0 + w, -h], [x0 + w, h], [x0, h]])
        wall = (
            np.stack(
                [
                    c * local_wall[:, 0] - s * local_wall[:, 1],
                    s * local_wall[:, 0] + c * local_wall[:, 1],
                ],
                axis=-1,
            )
            + center[:2]
        )
        ob = {"name": "touching", "polygon": wall.tolist()}
        if dim == 3:
            ob["z_range"] = [0.0, float(center[2] + size[2])]
        obstacles.append(ob)
    raw["obstacles"] = obstacles
    if draw(st.booleans()):
        lo = corners[:, :2].min(axis=0) - draw(st.floats(1.5, 6.0)) * L
        hi = corners[:, :2].max(axis=0) + draw(st.floats(1.5, 6.0)) * L
        raw["domain"] = {
            "polygon": [[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]]
        }
        if dim == 3:
            raw["domain"]["z_range"] = [0.0, float(np.max(corners[:, 2])) + 4.0 * L]
    return raw


# ---------------------------------------------------------------------------------------------
# Maps with certified brakes for the stop's property tests (tests/firmware_sim/test_stop.py):
# a random map and swarm, actuator limits drawn relative to the map's own path derivatives (so
# that some phases get a brake and some do not), and each phase's brake rate from
# service.stop_certificate.


@st.composite
def braked_swarms(draw, dim: int | None = None):
    """(map with certified brake rates, reference points m shape (n, dim), Actuators).

    The limits: a_max = f1 x (largest R_k^2 |P2| over the phases and points) + f2 x (largest
    |P1|) with f1 in [0.5, 3] (below 1 some phases cannot brake at all) and f2 in [0.05, 20]
    1/s^2; 3-D adds gravity and a tilt limit of 30 to 85 degrees.
    """
    from firmware_sim.evaluator import path_state
    from service.scenario import GRAVITY_MPS2, Limits
    from service.stop_certificate import Actuators, brake_rate, max_path_rate

    m = draw(motion_maps(dim=dim, max_phases=3))
    X = reference_points(draw, m.dim, draw(st.integers(1, 6)))
    s = np.linspace(0.0, 1.0, 65)
    p1 = p2 = 0.0
    for k, ph in enumerate(m.phases):
        one, zero = np.ones_like(s), np.zeros_like(s)
        a1 = path_state(m, k, s, s, zero, one).accelerations(X)
        a2 = path_state(m, k, s, s, one, zero).accelerations(X)
        p1 = max(p1, float(np.linalg.norm(a1, axis=-1).max()))
        p2 = max(p2, max_path_rate(ph) ** 2 * float(np.linalg.norm(a2, axis=-1).max()))
    a_max = draw(st.floats(0.5, 3.0)) * p2 + draw(st.floats(0.05, 20.0)) * p1 + 1e-3
    mass = draw(st.floats(0.1, 3.0))
    if m.dim == 2:
        limits = Limits(mass * a_max, None, None, None, 0.02, None, 0.0)
    else:
        g = GRAVITY_MPS2
        limits = Limits(
            None,
            mass * max(0.0, g - a_max),
            mass * (g + a_max),
            math.radians(draw(st.floats(30.0, 85.0))),
            0.02,
            None,
            0.0,
        )
    act = Actuators(m.dim, mass, limits)
    betas = [brake_rate(m, k, X, act)[0] for k in range(len(m.phases))]
    return m.with_brakes(betas), X, act
