"""Scenarios the route planner must solve (and one it must refuse)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def grid(
    nx: int, ny: int, sx: float, sy: float, cx: float = 0.0, cy: float = 0.0, z: float | None = None
) -> list[list[float]]:
    xs = np.linspace(-sx / 2, sx / 2, nx) + cx
    ys = np.linspace(-sy / 2, sy / 2, ny) + cy
    pts = [[float(x), float(y)] for y in ys for x in xs]
    if z is not None:
        pts = [[*p, z] for p in pts]
    return pts


def narrow_passage(gap_m: float = 1.0, spacing_ok: bool = True) -> dict[str, Any]:
    """A 2 m swarm must cross a wall through a gap narrower than itself."""
    half = gap_m / 2
    return {
        "name": "narrow passage",
        "dim": 2,
        "agents": {"positions": grid(4, 4, 2.0, 2.0), "radius_m": 0.02, "mass_kg": 0.3},
        "limits": {"max_force_N": 3.0, "min_separation_m": 0.1 if spacing_ok else 0.6},
        "start": {"center": [0.0, 0.0], "size": [2.0, 2.0]},
        "goal": {"center": [10.0, 0.0]},
        "obstacles": [
            {"name": "wall north", "polygon": [[4, half], [5, half], [5, 6], [4, 6]]},
            {"name": "wall south", "polygon": [[4, -6], [5, -6], [5, -half], [4, -half]]},
        ],
        "domain": {"polygon": [[-3, -6], [14, -6], [14, 6], [-3, 6]]},
    }


def blocked() -> dict[str, Any]:
    """A wall from the domain's floor to its ceiling: no route at all."""
    d = narrow_passage()
    d["name"] = "blocked"
    d["obstacles"] = [{"name": "wall", "polygon": [[4, -6], [5, -6], [5, 6], [4, 6]]}]
    return d


def diagonal_slot() -> dict[str, Any]:
    """A long thin swarm (4 m x 0.5 m) through a 1 m slot at 45 degrees: it must turn."""
    w = 0.5 * math.sqrt(2.0) * 1.2  # half-width of the slot measured along y
    return {
        "name": "diagonal slot",
        "dim": 2,
        "agents": {"positions": grid(9, 2, 4.0, 0.5, cx=-7.0), "radius_m": 0.02, "mass_kg": 0.3},
        # 0.5 m apart and 0.4 m required: the swarm may contract only to 0.8
        "limits": {"max_force_N": 3.0, "min_separation_m": 0.4},
        "start": {"center": [-7.0, 0.0], "size": [4.0, 0.5]},
        "goal": {"center": [7.0, 0.0]},
        "obstacles": [
            {"name": "band above slot", "polygon": [[-3, -3 + w], [3, 3 + w], [3, 10], [-3, 10]]},
            {"name": "band below slot", "polygon": [[-3, -10], [3, -10], [3, 3 - w], [-3, -3 - w]]},
        ],
        "domain": {"polygon": [[-10, -10], [10, -10], [10, 10], [-10, 10]]},
    }


def gaps_at_two_heights() -> dict[str, Any]:
    """3-D: a wall with a high window, then a wall with a low window."""

    def wall(name: str, x0: float, z_lo: float, z_hi: float) -> list[dict[str, Any]]:
        x1 = x0 + 1.0
        sides = [[[x0, -8], [x1, -8], [x1, -2], [x0, -2]], [[x0, 2], [x1, 2], [x1, 8], [x0, 8]]]
        mid = [[x0, -2], [x1, -2], [x1, 2], [x0, 2]]
        return [
            {"name": f"{name} west", "polygon": sides[0], "z_range": [0.0, 12.0]},
            {"name": f"{name} east", "polygon": sides[1], "z_range": [0.0, 12.0]},
            {"name": f"{name} below", "polygon": mid, "z_range": [0.0, z_lo]},
            {"name": f"{name} above", "polygon": mid, "z_range": [z_hi, 12.0]},
        ]

    return {
        "name": "gaps at two heights",
        "dim": 3,
        "agents": {
            "generate": {"count": 18, "layout": "grid", "min_spacing_m": 0.5, "seed": 0},
            "radius_m": 0.1,
            "mass_kg": 0.5,
        },
        "limits": {"min_thrust_N": 2.0, "max_thrust_N": 15.0, "min_separation_m": 0.3},
        "start": {"center": [0.0, 0.0, 5.0], "size": [2.0, 2.0, 1.0]},
        "goal": {"center": [18.0, 0.0, 3.0]},
        "obstacles": wall("first", 5.0, 6.0, 9.0) + wall("second", 12.0, 1.0, 4.5),
        "domain": {"polygon": [[-3, -8], [22, -8], [22, 8], [-3, 8]], "z_range": [0.0, 12.0]},
    }


def random_field(seed: int, count: int, corridor: bool = True) -> dict[str, Any]:
    """Random boxes between start and goal; with ``corridor`` a 1.6 m band y in [-0.8, 0.8]
    is kept clear, so a route exists (for the contracted swarm)."""
    rng = np.random.default_rng(seed)
    obstacles = []
    k = 0
    while len(obstacles) < count and k < 50 * count:
        k += 1
        cx, cy = rng.uniform(3, 17), rng.uniform(-7, 7)
        w, h = rng.uniform(0.2, 1.2), rng.uniform(0.2, 1.2)
        if corridor and abs(cy) - h < 0.8:
            continue
        obstacles.append(
            {
                "name": f"B{len(obstacles)}",
                "polygon": [[cx - w, cy - h], [cx + w, cy - h], [cx + w, cy + h], [cx - w, cy + h]],
            }
        )
    return {
        "name": f"random field {seed}",
        "dim": 2,
        "agents": {"positions": grid(4, 4, 2.0, 2.0), "radius_m": 0.02, "mass_kg": 0.3},
        "limits": {"max_force_N": 3.0, "min_separation_m": 0.1},
        "start": {"center": [0.0, 0.0], "size": [2.0, 2.0]},
        "goal": {"center": [20.0, 0.0]},
        "obstacles": obstacles,
        "domain": {"polygon": [[-2, -8], [22, -8], [22, 8], [-2, 8]]},
    }


def turn_slot_turn_back() -> dict[str, Any]:
    """A long thin swarm (4 m x 0.5 m) must file through a straight corridor, turn to pass a slot
    at 45 degrees, and turn back for a second straight corridor: no single travelling shape fits
    all three."""
    w = 0.5 * math.sqrt(2.0) * 1.2  # half-width of the slot measured along y (1.2 m across)
    return {
        "name": "turn, slot, turn back",
        "dim": 2,
        "agents": {"positions": grid(9, 2, 4.0, 0.5, cx=-17.0), "radius_m": 0.02, "mass_kg": 0.3},
        # 0.5 m apart and 0.4 m required: the swarm may contract only to 0.8
        "limits": {"max_force_N": 3.0, "min_separation_m": 0.4},
        "start": {"center": [-17.0, 0.0], "size": [4.0, 0.5]},
        "goal": {"center": [17.0, 0.0]},
        "obstacles": [
            {"name": "corridor 1 north", "polygon": [[-14, 0.6], [-8, 0.6], [-8, 10], [-14, 10]]},
            {
                "name": "corridor 1 south",
                "polygon": [[-14, -10], [-8, -10], [-8, -0.6], [-14, -0.6]],
            },
            {"name": "band above slot", "polygon": [[-3, -3 + w], [3, 3 + w], [3, 10], [-3, 10]]},
            {"name": "band below slot", "polygon": [[-3, -10], [3, -10], [3, 3 - w], [-3, -3 - w]]},
            {"name": "corridor 2 north", "polygon": [[8, 0.6], [14, 0.6], [14, 10], [8, 10]]},
            {"name": "corridor 2 south", "polygon": [[8, -10], [14, -10], [14, -0.6], [8, -0.6]]},
        ],
        "domain": {"polygon": [[-20, -10], [20, -10], [20, 10], [-20, 10]]},
    }


def turn_slot_turn_back_route() -> list[dict[str, Any]]:
    """A hand route for :func:`turn_slot_turn_back`: file through, turn in the first room, slot,
    turn back in the second room, file through."""
    return [
        {"move_to": [-5.5, 0.0]},
        {"move_to": [-5.5, -5.5]},
        {"yaw_deg": 45.0, "scale": [0.82, 0.82]},
        {"move_to": [5.5, 5.5]},
        {"yaw_deg": 0.0, "scale": [1.0, 1.0]},
        {"move_to": [5.5, 0.0]},
        {"move_to": [17.0, 0.0]},
    ]


def two_windows_3d() -> dict[str, Any]:
    """3-D: a wall with a window 5 to 7 m up, then a wall with a window 2 to 4 m up, each window
    as wide as the domain; the swarm must change height in the plain gap between the walls (no
    obstacle corner there to turn at)."""

    def wall(name: str, x0: float, z_lo: float, z_hi: float) -> list[dict[str, Any]]:
        x1 = x0 + 1.0
        poly = [[x0, -8], [x1, -8], [x1, 8], [x0, 8]]
        return [
            {"name": f"{name} below", "polygon": poly, "z_range": [0.0, z_lo]},
            {"name": f"{name} above", "polygon": poly, "z_range": [z_hi, 10.0]},
        ]

    return {
        "name": "two windows at different heights",
        "dim": 3,
        "agents": {
            "generate": {"count": 18, "layout": "grid", "min_spacing_m": 0.5, "seed": 0},
            "radius_m": 0.1,
            "mass_kg": 0.5,
        },
        "limits": {"min_thrust_N": 2.0, "max_thrust_N": 15.0, "min_separation_m": 0.3},
        "start": {"center": [0.0, 0.0, 6.0], "size": [2.0, 2.0, 1.0]},
        "goal": {"center": [16.0, 0.0, 3.0]},
        "obstacles": wall("first", 4.0, 5.0, 7.0) + wall("second", 10.0, 2.0, 4.0),
        "domain": {"polygon": [[-3, -8], [20, -8], [20, 8], [-3, 8]], "z_range": [0.0, 10.0]},
    }


def two_windows_3d_route() -> list[dict[str, Any]]:
    """A hand route for :func:`two_windows_3d`: contract, through the high window, down in the gap,
    through the low window, to the goal."""
    return [
        {"move_to": [2.5, 0.0, 6.0], "scale": [0.6, 0.6, 0.6]},
        {"move_to": [7.5, 0.0, 6.0]},
        {"move_to": [7.5, 0.0, 3.0]},
        {"move_to": [16.0, 0.0, 3.0], "scale": [1.0, 1.0, 1.0]},
    ]


def random_field_3d(seed: int, count: int, corridor: bool = True) -> dict[str, Any]:
    """3-D: random boxes (vertical prisms over random height ranges) between start and goal in a
    12 m tall domain; with ``corridor`` the band y in [-0.8, 0.8] is kept clear at every
    height, so a route exists (for the contracted swarm)."""
    rng = np.random.default_rng(seed)
    obstacles = []
    k = 0
    while len(obstacles) < count and k < 50 * count:
        k += 1
        cx, cy = rng.uniform(3, 17), rng.uniform(-7, 7)
        w, h = rng.uniform(0.2, 1.2), rng.uniform(0.2, 1.2)
        z0 = float(rng.choice([0.0, rng.uniform(0.0, 8.0)]))
        z1 = float(min(12.0, z0 + rng.uniform(2.0, 12.0)))
        if corridor and abs(cy) - h < 0.8:
            continue
        obstacles.append(
            {
                "name": f"B{len(obstacles)}",
                "polygon": [[cx - w, cy - h], [cx + w, cy - h], [cx + w, cy + h], [cx - w, cy + h]],
                "z_range": [z0, z1],
            }
        )
    return {
        "name": f"random field 3-D {seed}",
        "dim": 3,
        "agents": {
            "generate": {"count": 18, "layout": "grid", "min_spacing_m": 0.5, "seed": 0},
            "radius_m": 0.05,
            "mass_kg": 0.5,
        },
        "limits": {"min_thrust_N": 2.0, "max_thrust_N": 15.0, "min_separation_m": 0.2},
        "start": {"center": [0.0, 0.0, 3.0], "size": [2.0, 2.0, 1.0]},
        "goal": {"center": [20.0, 0.0, 4.0]},
        "obstacles": obstacles,
        "domain": {"polygon": [[-2, -8], [22, -8], [22, 8], [-2, 8]], "z_range": [0.0, 12.0]},
    }
