"""Agent generation and reference figures."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull
from scipy.spatial.distance import pdist

from service.swarm import (
    box_frame,
    extreme_points,
    generate_agents,
    hull_vertices,
    reference_stats,
)


@settings(max_examples=60, deadline=None)
@given(
    count=st.integers(1, 400),
    layout=st.sampled_from(["grid", "random"]),
    dim=st.sampled_from([2, 3]),
    yaw=st.floats(-3.0, 3.0),
    seed=st.integers(0, 1000),
)
def test_generated_agents_fill_the_box_and_keep_their_spacing(count, layout, dim, yaw, seed):
    size = np.array([4.0, 3.0, 2.0][:dim])
    center = np.array([1.0, -2.0, 5.0][:dim])
    X = generate_agents(count, layout, 0.05, seed, center, size, yaw)
    assert X.shape == (count, dim)
    local = box_frame(X, center, yaw)
    assert np.all(np.abs(local) <= size / 2 + 1e-9)
    if count > 1:
        assert pdist(X).min() >= 0.05 - 1e-9


def test_generation_is_deterministic_for_a_seed() -> None:
    a = generate_agents(50, "random", 0.1, 4, np.zeros(2), np.array([3.0, 3.0]), 0.2)
    b = generate_agents(50, "random", 0.1, 4, np.zeros(2), np.array([3.0, 3.0]), 0.2)
    c = generate_agents(50, "random", 0.1, 5, np.zeros(2), np.array([3.0, 3.0]), 0.2)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_a_box_too_small_is_refused() -> None:
    with pytest.raises(ValueError, match="min_spacing_m"):
        generate_agents(100, "grid", 0.5, 0, np.zeros(2), np.array([1.0, 1.0]), 0.0)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(4, 60), dim=st.sampled_from([2, 3]), seed=st.integers(0, 10**6))
def test_hull_vertices_match_qhull_and_nearest_pair_matches_brute_force(n, dim, seed):
    X = np.random.default_rng(seed).normal(size=(n, dim))
    assert set(hull_vertices(X)) == set(ConvexHull(X).vertices)
    st_ = reference_stats(X)
    assert st_.min_spacing_m == pytest.approx(pdist(X).min())
    assert st_.diameter_m == pytest.approx(pdist(X).max())


@pytest.mark.parametrize(
    "X",
    [
        np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [0.5, 0.5]]),  # collinear in 2-D
        np.array([[0.0, 0.0, 0.0], [1.0, 0, 0], [0, 1.0, 0], [0.2, 0.2, 0.0]]),  # coplanar
        np.array([[1.0, 2.0, 3.0]]),
        np.array([[1.0, 2.0], [1.0, 2.0]]),
    ],
)
def test_degenerate_swarms_keep_their_extreme_points(X) -> None:
    h = set(hull_vertices(X).tolist())
    # every point is a convex combination of the hull's points: the max of a convex function
    # (here a few random linear ones) over the swarm is reached on the hull
    rng = np.random.default_rng(0)
    for _ in range(20):
        w = rng.normal(size=X.shape[1])
        assert max(X[list(h)] @ w) == pytest.approx(max(X @ w))


@st.composite
def near_degenerate_sets(draw) -> np.ndarray:
    """Flat, collinear or coincident-within-1e-9 point sets, rotated and moved anywhere."""
    dim = draw(st.sampled_from([2, 3]))
    n = draw(st.integers(3, 40))
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    kind = draw(st.sampled_from(["flat", "collinear", "coincident"]))
    X = rng.uniform(-2, 2, (n, dim))
    thin = draw(st.sampled_from([0.0, 1e-12, 1e-9, 4e-7, 1e-6]))
    if kind == "flat":
        X[:, -1] = rng.uniform(-thin, thin, n)
    elif kind == "collinear":
        X[:, 1:] = rng.uniform(-thin, thin, (n, dim - 1))
    else:
        X = X[rng.integers(0, max(1, n // 4), n)] + rng.uniform(-1e-9, 1e-9, (n, dim))
    Qr, _ = np.linalg.qr(rng.normal(size=(dim, dim)))
    if draw(st.booleans()):
        X = X @ Qr.T
    return X + rng.uniform(-100, 100, dim) * draw(st.sampled_from([0.0, 1.0]))


@settings(max_examples=200, deadline=None)
@given(X=near_degenerate_sets(), seed=st.integers(0, 2**31))
def test_peak_over_the_hull_is_the_peak_over_every_point(X, seed) -> None:
    """For convex functions |A X + b| (what force and thrust are), hull max == all-points max,
    or, for a swarm thin to rounding, within the stated slack times the Lipschitz constant."""
    h, slack = extreme_points(X)
    spread = float(np.ptp(X, axis=0).max())
    assert slack <= 1e-8 * spread + 1e-300  # only sets thin to THIN_RATIO get a slack
    rng = np.random.default_rng(seed)
    for _ in range(10):
        A = rng.normal(size=(X.shape[1], X.shape[1])) * rng.choice([1.0, 1e6, 1e9], X.shape[1])
        b = rng.normal(size=X.shape[1])
        f = np.linalg.norm((X - X.mean(axis=0)) @ A.T + b, axis=1)
        if slack == 0.0:
            assert f[h].max() == f.max()
        else:
            assert f.max() <= f[h].max() + np.linalg.norm(A, 2) * slack * (1 + 1e-9)
    w = rng.normal(size=X.shape[1])
    if slack == 0.0:
        assert (X[h] @ w).max() == (X @ w).max()


def test_a_tilted_row_of_agents_keeps_few_points_and_a_rounding_slack() -> None:
    """A row at 28.6 deg is collinear up to rounding: qhull refuses it, and keeping every agent
    would make timing and the certificate O(N) per sample; the slack keeps the bound sound."""
    t = np.linspace(0.0, 100.0, 10**5)
    X = np.stack([t * np.cos(0.5), t * np.sin(0.5)], axis=1) + 5.0
    h, slack = extreme_points(X)
    assert len(h) <= 8 and {0, len(X) - 1} <= set(h.tolist())
    assert 0.0 < slack < 1e-11
    st_ = reference_stats(X)
    assert st_.hull_slack_m == slack and st_.diameter_m >= 100.0


def test_the_near_flat_swarm_of_issue_11_keeps_its_middle_agent() -> None:
    X = np.array([(-2, 0), (-1, 0), (0, 4e-7), (1, 0), (2, 0)], dtype=float)
    assert 2 in hull_vertices(X).tolist()


def test_a_grid_keeps_its_corners_not_its_edges() -> None:
    """Edge points are convex combinations of the corners: kept, they would multiply the proofs'
    cost (396 points for a 100 x 100 grid); dropped, they leave a rounding-sized slack."""
    g = np.linspace(-1.0, 1.0, 100)
    X = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    c, s = np.cos(0.3), np.sin(0.3)
    for Y in (X, X @ np.array([[c, -s], [s, c]]).T + [1e5, 3.0]):
        h, slack = extreme_points(Y)
        assert len(h) == 4
        assert slack <= 1e-13 * max(1.0, float(np.abs(Y).max()))
