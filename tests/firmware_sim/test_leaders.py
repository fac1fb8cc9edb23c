"""Leader form <-> (Q, D) form: both directions, 2-D and 3-D."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.evaluator import affine_state, evaluate_swarm
from firmware_sim.leaders import (
    barycentric_weights,
    followers_from_leaders,
    leader_positions,
    leader_references,
    map_from_leaders,
)
from tests.strategies import motion_maps, reference_points


@settings(max_examples=80, deadline=None)
@given(data=st.data())
def test_leaders_reproduce_the_map_and_every_follower(data: st.DataObject) -> None:
    m = data.draw(motion_maps())
    size = np.array([data.draw(st.floats(0.5, 10.0)) for _ in range(m.dim)])
    refs = leader_references(np.array(m.reference_center), size, m.reference_yaw_rad)
    assert refs.shape == (m.dim + 1, m.dim)
    X = reference_points(data.draw, m.dim, 6)
    w = barycentric_weights(refs, X)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    for t in np.linspace(0.0, m.duration_s, 5):
        p = leader_positions(m, t, refs)
        Q, D = map_from_leaders(refs, p)
        st0 = affine_state(m, t)
        np.testing.assert_allclose(Q, st0.Q[0], atol=1e-9)
        np.testing.assert_allclose(D, st0.D[0], atol=1e-8)
        x, _, _ = evaluate_swarm(m, t, X)
        np.testing.assert_allclose(followers_from_leaders(w, p), x, atol=1e-8)


def test_leaders_are_box_corners_and_the_fourth_corner_follows() -> None:
    refs = leader_references(np.zeros(2), np.array([2.0, 2.0]), 0.0)
    np.testing.assert_allclose(refs, [[-1, -1], [1, -1], [-1, 1]])
    # the paper: the fourth corner D maps to B1 + C1 - A1
    Q = np.array([[0.5, 0.1], [0.0, 0.45]])
    D = np.array([3.0, -1.0])
    p = refs @ Q.T + D
    d4 = np.array([1.0, 1.0]) @ Q.T + D
    np.testing.assert_allclose(d4, p[1] + p[2] - p[0], atol=1e-15)


# -- leaders among the agents, weights, following -------------------------------------------------

from firmware_sim.leaders import (  # noqa: E402
    LeaderSetError,
    LeaderState,
    affine_rank,
    amplification,
    choose_leaders,
    follow,
    weight_sets,
)


@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_every_weight_set_reproduces_every_follower(data: st.DataObject) -> None:
    dim = data.draw(st.sampled_from([2, 3]))
    X = reference_points(data.draw, dim, 8)
    if affine_rank(X) < dim:
        return
    for count in (dim + 1, dim + 2):
        try:
            idx = choose_leaders(X, count)
        except LeaderSetError:
            continue
        W = weight_sets(X[list(idx)], X)
        assert W.shape[0] == (1 if count == dim + 1 else count + 1)
        np.testing.assert_allclose(W.sum(axis=2), 1.0, atol=1e-9)
        for s in range(W.shape[0]):
            np.testing.assert_allclose(W[s] @ X[list(idx)], X, atol=1e-7)
            if s:
                assert np.all(W[s][:, s - 1] == 0.0)  # leader s - 1 left out
        assert np.all(amplification(W) >= 1.0 - 1e-9)  # sum |alpha| >= |sum alpha| = 1


def test_the_case_study_leaders_and_their_amplification() -> None:
    g = np.linspace(-1.0, 1.0, 4)
    X = np.array([(x, y) for y in g for x in g])
    assert choose_leaders(X, 4) == (0, 3, 12, 15)  # the corners: every follower convex
    W = weight_sets(X[[0, 3, 12, 15]], X)
    np.testing.assert_allclose(np.abs(W[0]).sum(axis=1), 1.0, atol=1e-12)
    assert amplification(W).max() == pytest.approx(3.0)  # a corner's fallback without it
    three = choose_leaders(X, 3)
    assert amplification(weight_sets(X[list(three)], X)).max() == pytest.approx(2.0)
    flat = np.column_stack([X, np.full(len(X), 5.0)])  # a flat 3-D swarm: 3 leaders in-plane
    assert affine_rank(flat) == 2 and len(choose_leaders(flat, 3)) == 3


def test_degenerate_leaders_are_refused_naming_the_set() -> None:
    X = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [0.0, 1.0]])
    with pytest.raises(LeaderSetError, match="do not span"):
        weight_sets(X[:3], X)
    with pytest.raises(LeaderSetError, match="finite"):
        weight_sets(np.array([[0.0, np.nan], [1, 0], [0, 1]]), X)


def _st(t: float, p=(0.0, 0.0), v=(1.0, 0.0), a=(0.0, 0.0)) -> LeaderState:
    return LeaderState(t, np.array(p), np.array(v), np.array(a))


def test_follow_uses_the_full_set_falls_back_for_one_silent_and_refuses_beyond_the_horizon() -> (
    None
):
    X = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [0.5, 0.5]])
    W = weight_sets(X[:4], X)[:, 4, :]
    now = [(_st(1.0, X[k]), None) for k in range(4)]
    use, (p, _v, _a) = follow(W, now, 1.01, 0.05)
    assert use == 0
    np.testing.assert_allclose(p, [0.51, 0.5], atol=1e-12)  # extrapolated 10 ms at 1 m/s
    one_old = [*now[:2], (_st(0.9, X[2]), None), now[3]]
    assert follow(W, one_old, 1.01, 0.05)[0] == 3  # leader 2 silent: set 3 leaves it out
    two_old = [(_st(0.9, X[0]), None), *one_old[1:]]
    assert follow(W, two_old, 1.01, 0.05) is None
    future_only = [(None, _st(1.02, X[k])) for k in range(4)]
    assert follow(W, future_only, 1.01, 0.05) is None  # nothing at or before t: not heard
