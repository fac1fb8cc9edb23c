"""The onboard evaluator: scalar and vectorised paths agree, derivatives are consistent."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.evaluator import affine_state, evaluate, evaluate_swarm
from firmware_sim.motion_map import BoxPose, MotionMap, Phase
from tests.strategies import motion_maps, reference_points


@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_scalar_and_vectorised_paths_agree_to_1e_12(data: st.DataObject) -> None:
    m = data.draw(motion_maps())
    X = reference_points(data.draw, m.dim, 5)
    for t in [-1.0, 0.0, *np.linspace(0, m.duration_s, 9)[1:-1], m.duration_s, m.duration_s + 3]:
        xs, vs, as_ = evaluate_swarm(m, t, X)
        for i in range(len(X)):
            x, v, a = evaluate(m, t, X[i])
            scale = 1.0 + float(np.max(np.abs(X)))
            np.testing.assert_allclose(x, xs[i], rtol=0, atol=1e-12 * scale)
            np.testing.assert_allclose(v, vs[i], rtol=0, atol=1e-12 * scale)
            np.testing.assert_allclose(a, as_[i], rtol=0, atol=1e-12 * scale * 100)


@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_velocity_and_acceleration_are_derivatives_of_position(data: st.DataObject) -> None:
    m = data.draw(motion_maps())
    X = reference_points(data.draw, m.dim, 1)[0]
    h = 1e-6
    for ph in m.phases:
        t = ph.t0_s + data.draw(st.floats(0.05, 0.95)) * ph.duration_s
        _, v0, a0 = evaluate(m, t, X)
        xp, vp, _ = evaluate(m, t + h, X)
        xm, vm, _ = evaluate(m, t - h, X)
        tol = 1e-5 * (1 + max(map(abs, v0)) + max(map(abs, a0)))
        np.testing.assert_allclose((np.subtract(xp, xm)) / (2 * h), v0, atol=tol * 10)
        np.testing.assert_allclose((np.subtract(vp, vm)) / (2 * h), a0, atol=tol * 1e3)


@settings(max_examples=60, deadline=None)
@given(m=motion_maps())
def test_at_rest_at_every_phase_boundary_and_holds_outside(m: MotionMap) -> None:
    X = np.array(m.reference_center) + 0.7
    for t in [-5.0, 0.0] + [ph.t1_s for ph in m.phases] + [m.duration_s + 10]:
        _, v, a = evaluate(m, t, X)
        assert max(map(abs, v)) < 1e-9 and max(map(abs, a)) < 1e-9
    x_before, _, _ = evaluate(m, -1.0, X)
    np.testing.assert_allclose(x_before, X, atol=1e-12)


def test_reference_pose_is_identity_and_final_pose_is_reached() -> None:
    ref = BoxPose((1.0, 2.0), 0.3, (1.0, 1.0))
    end = BoxPose((5.0, -1.0), 1.1, (0.5, 2.0))
    m = MotionMap(2, (1.0, 2.0), 0.3, (Phase(0.0, 2.0, "cycloid", ref, end),))
    X = np.array([[1.0, 2.0], [2.0, 2.5]])
    st0 = affine_state(m, 0.0)
    np.testing.assert_allclose(st0.Q[0], np.eye(2), atol=1e-15)
    np.testing.assert_allclose(st0.D[0], 0.0, atol=1e-15)
    x, _, _ = evaluate_swarm(m, 2.0, X)
    np.testing.assert_allclose(x[0], [5.0, -1.0], atol=1e-12)  # the centre goes to the centre
    # the second agent sits 1 m along the box's yaw-0.3 axis... scaled by 0.5, rotated to 1.1
    d = X[1] - X[0]
    c0, s0 = math.cos(0.3), math.sin(0.3)
    body = np.array([c0 * d[0] + s0 * d[1], -s0 * d[0] + c0 * d[1]]) * [0.5, 2.0]
    c1, s1 = math.cos(1.1), math.sin(1.1)
    np.testing.assert_allclose(
        x[1], [5.0 + c1 * body[0] - s1 * body[1], -1.0 + s1 * body[0] + c1 * body[1]], atol=1e-12
    )


def test_paper_contraction_matches_equations_10_and_11() -> None:
    ref = BoxPose((0.0, 0.0), 0.0, (1.0, 1.0))
    end = BoxPose((0.0, 0.0), 0.0, (0.5, 0.45))
    m = MotionMap(2, (0.0, 0.0), 0.0, (Phase(0.0, 1.0, "cycloid", ref, end),))
    for t in np.linspace(0, 1, 11):
        Q = affine_state(m, t).Q[0]
        w = 2 * math.pi * t
        assert Q[0, 0] == pytest.approx(1 - 0.5 / (2 * math.pi) * (w - math.sin(w)), abs=1e-14)
        assert Q[1, 1] == pytest.approx(1 - 0.55 / (2 * math.pi) * (w - math.sin(w)), abs=1e-14)
        assert Q[0, 1] == pytest.approx(0.0, abs=1e-15)


def test_affine_state_apply_matches_evaluate_swarm() -> None:
    ref = BoxPose((0.0, 0.0, 1.0), 0.0, (1.0, 1.0, 1.0))
    end = BoxPose((3.0, 1.0, 4.0), 0.8, (0.5, 0.7, 1.3))
    m = MotionMap(3, (0.0, 0.0, 1.0), 0.0, (Phase(0.0, 2.0, "min_jerk", ref, end),))
    X = np.random.default_rng(1).uniform(-1, 1, (7, 3))
    t = np.array([0.1, 0.9, 1.7])
    x, v, a = affine_state(m, t).apply(X)
    for k, tk in enumerate(t):
        xs, vs, as_ = evaluate_swarm(m, float(tk), X)
        np.testing.assert_allclose(x[k], xs, atol=1e-13)
        np.testing.assert_allclose(v[k], vs, atol=1e-13)
        np.testing.assert_allclose(a[k], as_, atol=1e-13)


def test_vectorised_path_is_exact_in_the_local_frame_at_large_coordinates() -> None:
    """At 1e12 m, Q X + D loses ~1e-4 m to cancellation; c + Q (X - Xbar) agrees with evaluate."""
    c0 = (1e12, -3e11)
    ref = BoxPose(c0, 0.3, (1.0, 1.0))
    end = BoxPose((c0[0] + 5.0, c0[1] - 2.0), 1.1, (0.5, 1.5))
    m = MotionMap(2, c0, 0.3, (Phase(0.0, 2.0, "cycloid", ref, end),))
    X = np.array(c0) + np.random.default_rng(2).uniform(-1, 1, (5, 2))
    for tk in np.linspace(0.0, 2.0, 9):
        x, v, a = affine_state(m, tk).apply(X)
        xs, _, _ = evaluate_swarm(m, float(tk), X)
        for i, Xi in enumerate(X):
            px, pv, pa = evaluate(m, float(tk), tuple(Xi))
            # a few ulps of 1e12 (1.2e-4 m per ulp); the global form is off by far more
            np.testing.assert_allclose(x[0, i], px, rtol=0, atol=2.5e-4)
            np.testing.assert_allclose(xs[i], px, rtol=0, atol=2.5e-4)
            np.testing.assert_allclose(v[0, i], pv, rtol=0, atol=1e-9)
            np.testing.assert_allclose(a[0, i], pa, rtol=0, atol=1e-9)
        # distances between agents are kept as the map says (rigid rotation, stretch)
        d = np.linalg.norm(x[0, 0] - x[0, 1])
        assert abs(d - np.linalg.norm(xs[0] - xs[1])) < 2.5e-4


def test_many_phases_are_evaluated_per_phase() -> None:
    """affine_state over a map of many phases equals phase-by-phase evaluation, in any order."""
    poses = [BoxPose((float(k), 0.5 * k), 0.1 * k, (1.0 + 0.01 * k, 1.0)) for k in range(41)]
    poses[0] = BoxPose((0.0, 0.0), 0.0, (1.0, 1.0))
    phases = tuple(Phase(float(k), 1.0, "min_jerk", poses[k], poses[k + 1]) for k in range(40))
    m = MotionMap(2, (0.0, 0.0), 0.0, phases)
    t = np.random.default_rng(3).uniform(-1.0, 41.0, 500)
    st_ = affine_state(m, t)
    X = np.array([[0.3, -0.2], [1.0, 1.0]])
    x, _, a = st_.apply(X)
    for k in range(0, 500, 37):
        px, _, pa = evaluate(m, float(t[k]), tuple(X[1]))
        np.testing.assert_allclose(x[k, 1], px, atol=1e-12)
        np.testing.assert_allclose(a[k, 1], pa, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_path_state_is_p1_sdd_plus_p2_sd_squared(data: st.DataObject) -> None:
    """On a phase's path, x'' = P1(s) s'' + P2(s) s'^2 with P1 = dx/ds, P2 = d2x/ds2 (the stop
    and its certificate rely on it), and the scalar path agrees with the vectorised one."""
    from firmware_sim.evaluator import evaluate_on_path, path_state

    m = data.draw(motion_maps())
    X = reference_points(data.draw, m.dim, 3)
    k = data.draw(st.integers(0, len(m.phases) - 1))
    s = np.array([data.draw(st.floats(0.01, 0.99)) for _ in range(3)])
    sd = np.array([data.draw(st.floats(0.0, 3.0)) for _ in range(3)])
    sdd = np.array([data.draw(st.floats(-3.0, 3.0)) for _ in range(3)])
    h = 1e-5
    x0, _, _ = path_state(m, k, s, s, 0 * s, 0 * s).apply(X)
    xp, _, _ = path_state(m, k, s + h, s + h, 0 * s, 0 * s).apply(X)
    xm, _, _ = path_state(m, k, s - h, s - h, 0 * s, 0 * s).apply(X)
    P1 = (xp - xm) / (2 * h)
    P2 = (xp - 2 * x0 + xm) / (h * h)
    x, v, a = path_state(m, k, s, s, sd, sdd).apply(X)
    scale = 1.0 + float(np.max(np.abs(P1))) + float(np.max(np.abs(P2)))
    np.testing.assert_allclose(x, x0, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(v, P1 * sd[:, None, None], rtol=0, atol=1e-6 * scale)
    expected = P1 * sdd[:, None, None] + P2 * (sd * sd)[:, None, None]
    np.testing.assert_allclose(a, expected, rtol=0, atol=1e-3 * scale)
    for j in range(3):
        for i in range(len(X)):
            px, pv, pa = evaluate_on_path(
                m, m._packed[k], float(s[j]), float(sd[j]), float(sdd[j]), X[i]
            )
            big = 1.0 + float(np.max(np.abs(X)))
            np.testing.assert_allclose(px, x[j, i], rtol=0, atol=1e-12 * big)
            np.testing.assert_allclose(pv, v[j, i], rtol=0, atol=1e-12 * big * 10)
            np.testing.assert_allclose(pa, a[j, i], rtol=0, atol=1e-11 * big * 10)
