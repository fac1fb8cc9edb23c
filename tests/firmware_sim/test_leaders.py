"""Leader form <-> (Q, D) form: both directions, 2-D and 3-D."""

import numpy as np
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
