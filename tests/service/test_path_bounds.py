"""The certificates' path bounds hold: sampled |dx/ds|, |d2x/ds2|, |d3x/ds3| never exceed them
(property test over straight and curved phases, 2-D and 3-D)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.evaluator import path_state
from firmware_sim.motion_map import BoxPose, MotionMap, Phase
from service.path_bounds import path_bounds, split_bezier, unit_path_bounds
from service.swarm import box_frame

coord = st.floats(-5.0, 5.0, allow_nan=False)
yaw = st.floats(-2.0, 2.0, allow_nan=False)
scale = st.floats(0.1, 3.0, allow_nan=False)


@st.composite
def poses(draw, dim: int) -> BoxPose:
    return BoxPose(
        tuple(draw(coord) for _ in range(dim)),
        draw(yaw),
        tuple(draw(scale) for _ in range(dim)),
    )


@st.composite
def phases(draw) -> tuple[MotionMap, np.ndarray]:
    dim = draw(st.sampled_from([2, 3]))
    a, b = draw(poses(dim)), draw(poses(dim))
    curved = draw(st.booleans())
    control = tuple(draw(poses(dim)) for _ in range(3)) if curved else None
    first = BoxPose(a.center, 0.0, (1.0,) * dim)  # the reference pose, then the phase
    hold = Phase(0.0, 1.0, "min_jerk", first, a)
    ph = Phase(1.0, 1.0, "min_jerk", a, b, control=control)
    m = MotionMap(dim, a.center, 0.0, (hold, ph))
    X = np.array([[draw(coord) for _ in range(dim)] for _ in range(3)])
    return m, X


@settings(max_examples=60, deadline=None)
@given(phases())
def test_sampled_path_derivatives_never_exceed_the_bounds(case) -> None:
    m, X = case
    ph = m.phases[1]
    s = np.linspace(0.0, 1.0, 801)
    one, zero = np.ones_like(s), np.zeros_like(s)
    # velocity at ds/dt = 1 is dx/ds; acceleration at (1, 0) is d2x/ds2
    _, xs, xss = path_state(m, 1, s, s, one, zero).apply(X)
    Y = box_frame(X, np.asarray(m.reference_center), m.reference_yaw_rad)
    pb = path_bounds(ph, Y)
    tol = 1e-9
    assert np.all(np.linalg.norm(xs, axis=-1).max(axis=0) <= pb.p1 * (1 + tol) + tol)
    assert np.all(np.linalg.norm(xss, axis=-1).max(axis=0) <= pb.p2 * (1 + tol) + tol)
    h = s[1] - s[0]
    xsss = np.diff(xss, axis=0) / h  # a mean value: some s in each interval has it
    assert np.all(np.linalg.norm(xsss, axis=-1).max(axis=0) <= pb.p3 * (1 + 1e-6) + 1e-6)
    # a unit body offset's rates are within the unit bounds (the centre's motion removed)
    u1, u2, _ = unit_path_bounds(ph)
    st_ = path_state(m, 1, s, s, one, zero)
    assert np.linalg.norm(st_.dQ, ord=2, axis=(1, 2)).max() <= u1 * (1 + tol) + tol
    assert np.linalg.norm(st_.ddQ, ord=2, axis=(1, 2)).max() <= u2 * (1 + tol) + tol


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-3, 3, allow_nan=False), min_size=5, max_size=5), st.floats(0.05, 0.95))
def test_de_casteljau_split_is_the_same_curve(values, u) -> None:
    R = np.array(values, dtype=float)[:, None]
    left, right = split_bezier(R, u)

    def bez(P: np.ndarray, t: np.ndarray) -> np.ndarray:
        n = len(P) - 1
        from math import comb

        return sum(comb(n, j) * t**j * (1 - t) ** (n - j) * P[j, 0] for j in range(n + 1))

    t = np.linspace(0.0, 1.0, 11)
    assert np.allclose(bez(left, t), bez(R, u * t))
    assert np.allclose(bez(right, t), bez(R, u + (1 - u) * t))
