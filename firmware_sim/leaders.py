"""The leader ("commander") form of a motion map (paper section 2, Observations 1 and 2).

n + 1 leaders (3 in 2-D, 4 in 3-D) at corners of the start box define the affine map uniquely:
their reference positions P_k and current positions p_k(t) give Q and D.  Each follower's
barycentric weights alpha_i with respect to the leaders' reference positions are fixed, and
x_i(t) = sum_k alpha_ik p_k(t).  The conversions both ways are exact (up to rounding).
"""

from __future__ import annotations

import math

import numpy as np

from firmware_sim.evaluator import affine_state
from firmware_sim.motion_map import MotionMap


def leader_references(center: np.ndarray, size: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Leaders' reference positions: corners A, B, C (and D in 3-D) of a box.

    center: box centre, m, shape (dim,); size: edges, m, shape (dim,); yaw_rad: box yaw, rad.
    Returns shape (dim + 1, dim), m: A = (-,-[,-]), B = A + edge x, C = A + edge y, D = A + edge z.
    """
    center = np.asarray(center, dtype=float)
    size = np.asarray(size, dtype=float)
    dim = len(center)
    local = np.tile(-size / 2, (dim + 1, 1))
    for k in range(dim):
        local[k + 1, k] = size[k] / 2
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    R = np.eye(dim)
    R[0, 0], R[0, 1], R[1, 0], R[1, 1] = c, -s, s, c
    return local @ R.T + center


def barycentric_weights(leader_refs: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Each follower's fixed weights alpha_i (summing to 1) with respect to the leaders.

    leader_refs: leaders' reference positions, m, shape (dim + 1, dim).
    X: followers' reference positions, m, shape (N, dim).
    Returns weights, 1, shape (N, dim + 1).
    """
    P = np.asarray(leader_refs, dtype=float)
    A = np.vstack([P.T, np.ones(len(P))])  # (dim + 1, dim + 1)
    B = np.vstack([np.asarray(X, dtype=float).T, np.ones(len(X))])
    return np.linalg.solve(A, B).T


def leader_positions(m: MotionMap, t: float, leader_refs: np.ndarray) -> np.ndarray:
    """Leaders' positions at time t, s: shape (dim + 1, dim), m."""
    st = affine_state(m, t)
    return np.asarray(leader_refs) @ st.Q[0].T + st.D[0]


def map_from_leaders(
    leader_refs: np.ndarray, leader_pos: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Q and D from the leaders' reference and current positions.

    leader_refs, leader_pos: m, shape (dim + 1, dim).
    Returns Q, 1, shape (dim, dim) and D, m, shape (dim,), with leader_pos = leader_refs Q^T + D.
    """
    P = np.asarray(leader_refs, dtype=float)
    p = np.asarray(leader_pos, dtype=float)
    dP = (P[1:] - P[0]).T  # columns: reference edge vectors
    dp = (p[1:] - p[0]).T
    Q = dp @ np.linalg.inv(dP)
    return Q, p[0] - Q @ P[0]


def followers_from_leaders(weights: np.ndarray, leader_pos: np.ndarray) -> np.ndarray:
    """Followers' positions x_i = sum_k alpha_ik p_k: weights (N, dim+1), leader_pos (dim+1, dim)
    in m -> (N, dim), m."""
    return np.asarray(weights) @ np.asarray(leader_pos)
