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
