"""The certified stop: on the path, continuous at t_h, at rest at the end, within the limits.

Random maps and swarms with brake rates from :mod:`service.stop_certificate`
(``tests.strategies.braked_swarms``); every stop is checked against the map's own evaluation
and, by brute force at fine steps, against the actuator limits at every agent.
"""

import math

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from firmware_sim.evaluator import evaluate
from firmware_sim.motion_map import BoxPose, MotionMap, Phase
from firmware_sim.stop import (
    BRAKE,
    FINISH,
    REST,
    plan_stop,
    stop_pose,
    stop_setpoint,
    stop_swarm,
    stop_time,
)
from service.stop_certificate import Actuators, phase_stop
from tests.strategies import braked_swarms, motion_maps, reference_points


def _instants(data: st.DataObject, m: MotionMap) -> list[float]:
    """A random instant of each phase, its boundaries, and outside the map."""
    out = [-1.0, 0.0, m.duration_s, m.duration_s + 1.0]
    for ph in m.phases:
        out.append(ph.t0_s)
        out.append(ph.t0_s + data.draw(st.floats(0.001, 0.999)) * ph.duration_s)
    return out


def _path_time(m: MotionMap, k: int, s_target: float) -> float:
    """The map's own time t in phase k at which its path parameter is s_target (bisection on the
    monotone profile), s."""
    ph = m.phases[k]
    lo, hi = 0.0, 1.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if ph.timing.derivatives(mid)[0] < s_target:
            lo = mid
        else:
            hi = mid
    return ph.t0_s + 0.5 * (lo + hi) * ph.duration_s


def _brake_s(stop, t: float) -> float:
    """The brake's path parameter at t, re-derived here from the documented formula."""
    u = min((t - stop.t_h_s) / stop.duration_s, 1.0)
    return stop.s_h + stop.delta_s * (1.0 - (1.0 - u) ** 3)


@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_scalar_and_vectorised_stops_agree_to_1e_12(data: st.DataObject) -> None:
    m, X, _ = data.draw(braked_swarms())
    scale = 1.0 + float(np.max(np.abs(X)))
    for t_h in _instants(data, m):
        stop = plan_stop(m, t_h)
        ts = [t_h - 0.3, t_h, t_h + 1e-4, stop.t_rest_s + 0.5]
        ts += [t_h + f * stop.duration_s for f in (0.1, 0.5, 0.9, 1.0)]
        for t in ts:
            xs, vs, as_ = stop_swarm(m, t_h, t, X)
            for i in range(len(X)):
                x, v, a = stop_setpoint(m, t_h, t, X[i])
                np.testing.assert_allclose(x, xs[i], rtol=0, atol=1e-12 * scale)
                np.testing.assert_allclose(v, vs[i], rtol=0, atol=1e-12 * scale)
                np.testing.assert_allclose(a, as_[i], rtol=0, atol=1e-10 * scale)


@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_a_stop_stays_on_the_certified_path_and_ends_at_rest(data: st.DataObject) -> None:
    m, X, _ = data.draw(braked_swarms())
    scale = 1.0 + float(np.max(np.abs(X)))
    for t_h in _instants(data, m):
        stop = plan_stop(m, t_h)
        assert 0.0 <= stop.s_h <= stop.s_f <= 1.0
        k = stop.phase
        for f in np.linspace(0.0, 1.0, 11)[1:]:
            t = t_h + f * stop.duration_s if stop.duration_s > 0 else t_h + f
            if stop.kind == BRAKE:
                s = _brake_s(stop, t)
            elif stop.kind == FINISH:
                ph = m.phases[k]
                s = ph.timing.derivatives(min((t - ph.t0_s) / ph.duration_s, 1.0))[0]
            else:
                s = stop.s_h
            assert stop.s_h - 1e-15 <= s <= 1.0 + 1e-15  # the profiles round to 1 + 2e-16
            # the stopped position is where the map itself puts the agent at some instant of
            # phase k: the swarm never leaves its certified path
            t_on_path = _path_time(m, k, s)
            assert m.phases[k].t0_s <= t_on_path <= m.phases[k].t1_s
            for Xi in X:
                x, _, _ = stop_setpoint(m, t_h, t, Xi)
                x_map, _, _ = evaluate(m, t_on_path, Xi)
                np.testing.assert_allclose(x, x_map, rtol=0, atol=1e-9 * scale)
        # at rest from t_rest on, at the pose stop_pose names
        pose = stop_pose(m, t_h)
        rest = MotionMap(
            m.dim,
            m.reference_center,
            m.reference_yaw_rad,
            (Phase(0.0, 1.0, "cycloid", m.phases[0].start, pose),),
        )
        for t in (stop.t_rest_s, stop.t_rest_s + 0.7, stop.t_rest_s + 100.0):
            for Xi in X:
                x, v, a = stop_setpoint(m, t_h, t, Xi)
                # t_rest itself is t_h + T_b in floating point: u may be 1 - 1e-16 there
                assert max(map(abs, v)) <= 1e-12 * scale and max(map(abs, a)) <= 1e-9 * scale
                if t > stop.t_rest_s:
                    assert max(map(abs, v)) == 0.0 and max(map(abs, a)) == 0.0
                x_rest, _, _ = evaluate(rest, 5.0, Xi)
                np.testing.assert_allclose(x, x_rest, rtol=0, atol=1e-9 * scale)
        assert stop_time(m, t_h) == stop.duration_s


@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_position_and_velocity_are_continuous_at_the_switch(data: st.DataObject) -> None:
    m, X, _ = data.draw(braked_swarms())
    h = 1e-7
    for t_h in _instants(data, m):
        for Xi in X:
            x0, v0, a0 = evaluate(m, t_h, Xi)
            xs, vs, _ = stop_setpoint(m, t_h, t_h, Xi)
            assert xs == x0 and vs == v0  # before and at t_h the map itself
            x1, v1, a1 = stop_setpoint(m, t_h, t_h + h, Xi)
            # a brake decelerates hardest right after t_h (and may end within h)
            _, _, a_switch = stop_setpoint(m, t_h, math.nextafter(t_h, math.inf), Xi)
            amax = 1.0 + max(map(abs, a0)) + max(map(abs, a1)) + max(map(abs, a_switch))
            np.testing.assert_allclose(x1, np.add(x0, np.multiply(v0, h)), atol=2 * amax * h * h)
            np.testing.assert_allclose(v1, v0, atol=2 * amax * h)


@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_the_stop_velocity_and_acceleration_are_derivatives_of_its_position(
    data: st.DataObject,
) -> None:
    m, X, _ = data.draw(braked_swarms())
    t_h = data.draw(st.floats(0.01, 0.99)) * m.duration_s
    stop = plan_stop(m, t_h)
    if stop.kind == REST:
        return
    h = 1e-6 * stop.duration_s
    for f in (0.2, 0.5, 0.8):
        t = t_h + f * stop.duration_s
        x0, v0, a0 = stop_setpoint(m, t_h, t, X[0])
        xp, vp, _ = stop_setpoint(m, t_h, t + h, X[0])
        xm, vm, _ = stop_setpoint(m, t_h, t - h, X[0])
        tol = 1e-5 * (1 + max(map(abs, v0)) + max(map(abs, a0)) * stop.duration_s)
        # a short brake needs a tiny h: the differences' rounding, eps |x| / h, then dominates
        rounding_v = 1e-14 * (1 + max(map(abs, x0))) / h
        rounding_a = 1e-14 * (1 + max(map(abs, v0))) / h
        np.testing.assert_allclose(np.subtract(xp, xm) / (2 * h), v0, atol=tol * 10 + rounding_v)
        np.testing.assert_allclose(
            np.subtract(vp, vm) / (2 * h), a0, atol=tol * 1e3 / stop.duration_s + rounding_a
        )


def _limit_excess(act: Actuators, a: np.ndarray) -> float:
    """Largest relative excess of any actuator limit at accelerations a (..., dim), 1."""
    lim, mass, g = act.limits, act.mass_kg, act.gravity_mps2
    if act.dim == 2:
        return float((mass * np.linalg.norm(a, axis=-1)).max() / lim.max_force_N - 1.0)
    w = a + np.array([0.0, 0.0, g])
    up = (mass * np.linalg.norm(w, axis=-1)).max() / lim.max_thrust_N - 1.0
    lo = (lim.min_thrust_N - (mass * w[..., 2]).min()) / lim.max_thrust_N
    tilt = (np.linalg.norm(w[..., :2], axis=-1) - math.tan(lim.max_tilt_rad) * w[..., 2]).max()
    return float(max(up, lo, tilt / (g + 1.0)))


@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_a_certified_brake_never_exceeds_the_actuator_limits(data: st.DataObject) -> None:
    m, X, act = data.draw(braked_swarms())
    for t_h in _instants(data, m):
        stop = plan_stop(m, t_h)
        event(f"stop: {stop.kind}")
        if stop.kind != BRAKE:  # a finished phase is the plan certificate's, rest is a = 0
            continue
        assert m.phases[stop.phase].brake_s2 > 0.0
        t = t_h + np.linspace(0.0, 1.0, 801)[1:] * stop.duration_s
        _, _, a = stop.state(m, t).apply(X)
        assert _limit_excess(act, a) <= 1e-9


@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_every_stop_takes_at_most_the_stated_worst_time_and_distance(
    data: st.DataObject,
) -> None:
    m, X, act = data.draw(braked_swarms())
    figures = [phase_stop(m, k, X, act)[0] for k in range(len(m.phases))]
    for t_h in _instants(data, m):
        stop = plan_stop(m, t_h)
        if stop.kind == REST:
            assert stop.duration_s == 0.0
            continue
        fig = figures[stop.phase]
        assert fig.proven
        assert stop.duration_s <= fig.worst_stop_time_s * (1 + 1e-12)
        t = t_h + np.linspace(0.0, 1.0, 401) * stop.duration_s
        x, _, _ = stop.state(m, t).apply(X)
        travelled = np.linalg.norm(np.diff(x, axis=0), axis=-1).sum(axis=0)  # path length (N,)
        assert travelled.max() <= fig.worst_stop_distance_m * (1 + 1e-9) + 1e-12


def _translation(length: float, T: float = 2.0) -> MotionMap:
    a = BoxPose((0.0, 0.0), 0.0, (1.0, 1.0))
    b = BoxPose((length, 0.0), 0.0, (1.0, 1.0))
    return MotionMap(2, (0.0, 0.0), 0.0, (Phase(0.0, T, "cycloid", a, b),))


def test_the_stop_rule_at_rest_brake_and_finish() -> None:
    m = _translation(4.0).with_brakes([2.0])
    X = (0.5, 0.5)
    # before the start, at the start and after the end: hold
    assert plan_stop(m, -1.0).kind == REST and plan_stop(m, 0.0).kind == REST
    end = plan_stop(m, 5.0)
    assert end.kind == REST and stop_setpoint(m, 5.0, 9.0, X)[0] == evaluate(m, 9.0, X)[0]
    # at peak speed (tau = 1/2): r0 = 2 / T = 1 / s; T_b = 2 r0 / beta = 1 s; ds = r0 T_b / 3
    mid = plan_stop(m, 1.0)
    assert mid.kind == BRAKE
    assert mid.rate_h == pytest.approx(1.0) and mid.duration_s == pytest.approx(1.0)
    assert mid.s_f == pytest.approx(0.5 + 1.0 / 3.0)
    _, _, a = stop_setpoint(m, 1.0, 1.0 + 1e-12, X)
    assert a[0] == pytest.approx(-4.0 * 2.0, rel=1e-9)  # -beta |P1| at u = 0: |P1| = 4 m
    assert stop_pose(m, 1.0).center[0] == pytest.approx(4.0 * (0.5 + 1.0 / 3.0))
    # late in the phase the brake would overrun it: finish the phase, then hold its end
    # (beta = 1: at tau = 3/4, s = 0.909 and r0 = 0.5 / s, so s_f = 0.909 + 2 r0^2 / 3 > 1)
    gentle = _translation(4.0).with_brakes([1.0])
    late = plan_stop(gentle, 1.5)
    assert late.kind == FINISH and late.duration_s == pytest.approx(0.5) and late.s_f == 1.0
    assert stop_setpoint(gentle, 1.5, 1.7, X) == evaluate(gentle, 1.7, X)
    held = stop_setpoint(gentle, 1.5, 3.0, X)[0]
    assert held == pytest.approx(evaluate(gentle, 2.0, X)[0], abs=1e-15)
    assert plan_stop(m, 1.5).kind == BRAKE  # beta = 2 brakes there: s_f = 0.909 + 1/12
    # no brake certified (a version-1 map): every stop finishes its phase
    assert plan_stop(_translation(4.0), 0.2).kind == FINISH


@settings(max_examples=40, deadline=None)
@given(m=motion_maps(), data=st.data())
def test_a_map_without_brakes_finishes_the_phase_exactly_as_planned(
    m: MotionMap, data: st.DataObject
) -> None:
    X = reference_points(data.draw, m.dim, 1)[0]
    for t_h in _instants(data, m):
        stop = plan_stop(m, t_h)
        assert stop.kind in (REST, FINISH)
        for f in (0.3, 0.99):
            t = t_h + f * stop.duration_s
            np.testing.assert_allclose(
                stop_setpoint(m, t_h, t, X)[0], evaluate(m, t, X)[0], rtol=0, atol=1e-9
            )
