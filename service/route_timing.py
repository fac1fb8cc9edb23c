"""Route poses, the motion map through them, and their minimum-time phase durations.

Shared by the planner (:mod:`service.planner`, which times and certifies a route) and the route
planner (:mod:`service.route_planner`, which times candidate routes to pick the fastest); kept
here so that neither imports the other.  Pure: no I/O, no clocks.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from firmware_sim.evaluator import affine_state
from firmware_sim.motion_map import BoxPose, MotionMap, Phase
from service.errors import Reason, ScenarioError
from service.scenario import GRAVITY_MPS2, Scenario
from service.timing import (
    TAU_SAMPLES,
    PhaseTiming,
    minimum_duration_2d,
    minimum_duration_3d,
    minimum_duration_kinematic,
    slowest,
    unit_phase_accelerations,
    unit_phase_velocities,
)


def route_poses(scenario: Scenario) -> list[BoxPose]:
    """Box poses: the start pose, then the end pose of every route phase.

    The start pose is :attr:`Scenario.initial_pose`: the reference box (scale 1) for a first
    mission, where the fleet is for a chained one.  Every pose's scale is relative to the
    reference box (the start box of the first mission), as the route's ``scale`` is.
    """
    if scenario.route is None:
        raise ScenarioError(
            Reason(
                "route",
                "the scenario has no route to take poses from",
                "add a route (phases with move_to, scale, yaw_deg) or plan it with plan()",
            )
        )
    poses = [scenario.initial_pose]
    for step in scenario.route:
        poses.append(BoxPose(tuple(step.center.tolist()), step.yaw_rad, tuple(step.scale.tolist())))
    return poses


def build_map(
    dim: int,
    poses: list[BoxPose],
    durations: list[float],
    profiles: list[str],
    brakes: Sequence[float] | None = None,
    *,
    reference: BoxPose | None = None,
    end: str = "hold",
) -> MotionMap:
    """The motion map through ``poses`` with phase durations (s) and profile names, one each.

    brakes: each phase's certified brake rate, 1/s^2 (:func:`service.stop_certificate.brake_rates`),
    or None for none (every stop then finishes its phase).  reference: the reference box's pose
    (:attr:`Scenario.reference_pose`; None: ``poses[0]``, a first mission's).  A map whose first
    pose is not the reference pose gives it as its explicit start (map version 3).  end: what
    happens after the last phase (:attr:`firmware_sim.motion_map.MotionMap.end`).
    """
    phases = []
    t = 0.0
    rates = brakes if brakes is not None else [0.0] * len(durations)
    for k, (T, prof, beta) in enumerate(zip(durations, profiles, rates, strict=True)):
        phases.append(Phase(t, T, prof, poses[k], poses[k + 1], brake_s2=float(beta)))
        t += T
    ref = poses[0] if reference is None else reference
    first = poses[0]
    at_reference = (
        first.center == ref.center and first.yaw_rad == ref.yaw_rad and set(first.scale) == {1.0}
    )
    return MotionMap(
        dim=dim,
        reference_center=ref.center,
        reference_yaw_rad=ref.yaw_rad,
        phases=tuple(phases),
        start=None if at_reference else first,
        end=end,
    )


def phase_timings(
    scenario: Scenario,
    poses: list[BoxPose],
    profiles: list[str],
    hull_X: np.ndarray,
    *,
    stride: int = 1,
) -> list[PhaseTiming]:
    """Minimum durations of every phase (see :mod:`service.timing`).

    poses: start pose then each phase's end pose; profiles: one name per phase;
    hull_X: the hull vertices' reference positions, m, shape (H, dim); stride: use every
    stride-th sample of the timing's tau grid (1: all; a larger stride looks at a subset of the
    same samples, so every duration is at most the full grid's).
    """
    unit = build_map(
        scenario.dim,
        poses,
        [1.0] * (len(poses) - 1),
        profiles,
        reference=scenario.reference_pose,
    )
    # the full grid phase by phase (about 0.5 MB per phase at once, not per route)
    subset = _unit_states_subset(unit, hull_X, stride) if stride != 1 else None
    lim = scenario.limits
    out = []
    for k in range(len(poses) - 1):
        A_k = subset[1][k] if subset is not None else unit_phase_accelerations(unit, k, hull_X)
        if scenario.dim == 2:
            assert lim.max_force_N is not None
            timing = minimum_duration_2d(A_k, scenario.mass_kg, lim.max_force_N)
        else:
            assert lim.min_thrust_N is not None and lim.max_thrust_N is not None
            timing = minimum_duration_3d(
                A_k,
                scenario.mass_kg,
                lim.min_thrust_N,
                lim.max_thrust_N,
                GRAVITY_MPS2,
                lim.max_tilt_rad,
            )
        if lim.kinematic:
            V_k = subset[0][k] if subset is not None else unit_phase_velocities(unit, k, hull_X)
            kin = minimum_duration_kinematic(
                V_k,
                A_k,
                max_speed_xy_mps=lim.max_speed_xy_mps,
                max_speed_up_mps=lim.max_speed_up_mps,
                max_speed_down_mps=lim.max_speed_down_mps,
                max_acc_xy_mps2=lim.max_acc_xy_mps2,
            )
            timing = slowest(timing, kin)
        out.append(timing)
    return out


def minimum_time_lower_bound_s(
    scenario: Scenario, poses: list[BoxPose], profiles: list[str], hull_X: np.ndarray
) -> float:
    """A cheap lower bound of the sum of :func:`phase_timings`' durations, s (one sample in 16
    of the same tau grid: the peaks it sees are among the full grid's)."""
    return sum(
        t.min_duration_s
        for t in phase_timings(scenario, poses, profiles, hull_X, stride=_BOUND_STRIDE)
    )


_BOUND_STRIDE = 16


def _unit_states_subset(
    unit_map: MotionMap, hull_X: np.ndarray, stride: int
) -> tuple[np.ndarray, np.ndarray]:
    """Unit-duration velocities (m/s) and accelerations (m/s^2) of the hull vertices on every
    stride-th sample of the timing's tau grid (:func:`service.timing.unit_accelerations`), each
    of shape (P, TAU_SAMPLES // stride + 1, H, dim)."""
    if TAU_SAMPLES % stride:
        raise ValueError(f"stride {stride} must divide TAU_SAMPLES ({TAU_SAMPLES})")
    tau = np.linspace(0.0, 1.0, TAU_SAMPLES + 1)[::stride]
    P = len(unit_map.phases)
    inner = np.clip(tau, 1e-12, 1.0 - 1e-12)  # as unit_accelerations: strictly inside a phase
    t = (np.arange(P)[:, None] + inner[None, :]).ravel()
    st = affine_state(unit_map, t)
    a = np.einsum("kij,hj->khi", st.ddQ, hull_X) + st.ddD[:, None, :]
    v = np.einsum("kij,hj->khi", st.dQ, hull_X) + st.dD[:, None, :]
    shape = (P, len(tau), len(hull_X), unit_map.dim)
    return v.reshape(shape), a.reshape(shape)
