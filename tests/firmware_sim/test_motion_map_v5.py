"""Map version 5 (issue 17): curved phases (Bezier control poses) and hermite5 timing.

The wire form is golden; every malformed input is refused naming its field; the scalar and the
vectorised evaluators agree and their derivatives are the positions' (finite differences)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from firmware_sim.evaluator import affine_state, evaluate
from firmware_sim.motion_map import (
    MAP_FORMAT_VERSION_BLEND,
    BoxPose,
    MapFormatError,
    MotionMap,
    Phase,
)

GOLDEN_V5 = Path(__file__).parent / "golden" / "blended_map_v5.json"


def _lerp(a: BoxPose, b: BoxPose, u: float) -> BoxPose:
    return BoxPose(
        tuple(x + u * (y - x) for x, y in zip(a.center, b.center, strict=True)),
        a.yaw_rad + u * (b.yaw_rad - a.yaw_rad),
        tuple(x + u * (y - x) for x, y in zip(a.scale, b.scale, strict=True)),
    )


def blended(dim: int = 2, w: float = 0.3) -> MotionMap:
    """straight A -> A1, the corner curve A1 -> B1 about V, straight B1 -> B, all joined moving."""
    z = (0.0,) if dim == 3 else ()
    one = (1.0,) * dim
    A = BoxPose((0.0, 0.0, *z), 0.0, one)
    V = BoxPose((3.0, 0.0, *(1.0,) * (dim - 2)), 0.4, tuple(0.5 + 0.1 * i for i in range(dim)))
    B = BoxPose((3.0, 3.0, *z), 0.8, tuple(0.8 - 0.2 * i for i in range(dim)))
    A1, B1 = _lerp(A, V, 1.0 - w), _lerp(V, B, w)
    control = (_lerp(A1, V, 0.5), V, _lerp(V, B1, 0.5))
    T0, Tc, T2 = 1.25, 0.75, 1.5
    v1 = 1.5
    v0c = (1.0 - w) * v1 * Tc / (2.0 * w * T0)
    v1c = 1.2 * v0c
    v0s = 2.0 * w * v1c * T2 / ((1.0 - w) * Tc)
    phases = (
        Phase(0.0, T0, "hermite5", A, A1, rates=(0.0, 0.0, v1, 0.0)),
        Phase(T0, Tc, "hermite5", A1, B1, control=control, rates=(v0c, 0.0, v1c, 0.0)),
        Phase(T0 + Tc, T2, "hermite5", B1, B, rates=(v0s, 0.0, 0.0, 0.0)),
    )
    return MotionMap(dim, A.center, 0.0, phases)


def test_golden_wire_form_of_a_blended_map() -> None:
    m = blended()
    d = m.to_dict()
    assert d["version"] == MAP_FORMAT_VERSION_BLEND
    text = json.dumps(d, indent=1, sort_keys=True) + "\n"
    assert text == GOLDEN_V5.read_text()
    assert MotionMap.from_dict(json.loads(text)) == m


@pytest.mark.parametrize("dim", [2, 3])
def test_scalar_and_vector_evaluators_agree_on_a_blended_map(dim: int) -> None:
    m = blended(dim)
    X = (0.7, -0.4, 0.3)[:dim]
    t = np.linspace(-0.2, m.duration_s + 0.2, 401)
    P, V, A = affine_state(m, t).apply(np.array([X]))
    for i, ti in enumerate(t):
        p, v, a = evaluate(m, float(ti), X)
        assert np.allclose(p, P[i, 0], atol=1e-12)
        assert np.allclose(v, V[i, 0], atol=1e-12)
        assert np.allclose(a, A[i, 0], atol=1e-11)


@pytest.mark.parametrize("dim", [2, 3])
def test_velocity_and_acceleration_are_the_positions_derivatives(dim: int) -> None:
    m = blended(dim)
    X = (0.7, -0.4, 0.3)[:dim]
    h = 1e-6
    for t in np.linspace(0.01, m.duration_s - 0.01, 200):
        p1, v1, _ = evaluate(m, t + h, X)
        p0, v0, _ = evaluate(m, t - h, X)
        _, v, a = evaluate(m, t, X)
        assert np.allclose((np.array(p1) - p0) / (2 * h), v, atol=1e-6)
        assert np.allclose((np.array(v1) - v0) / (2 * h), a, atol=1e-5)


def test_the_velocity_is_continuous_across_the_moving_boundaries() -> None:
    m = blended()
    X = (1.0, 1.0)
    for ph in m.phases[1:]:
        _, va, _ = evaluate(m, ph.t0_s - 1e-9, X)
        _, vb, _ = evaluate(m, ph.t0_s + 1e-9, X)
        assert np.allclose(va, vb, atol=1e-6)
        assert math.hypot(*va) > 0.5  # moving through it


def _mutated(edit) -> dict:
    d = json.loads(json.dumps(blended().to_dict()))
    edit(d)
    return d


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d["phases"][1]["rates"].__setitem__(0, 1.3), r"phases\[1\]: the pose.s rate"),
        (lambda d: d["phases"][0]["rates"].__setitem__(2, 0.0), "rests on one side"),
        (lambda d: d["phases"][0]["rates"].__setitem__(0, 0.5), "starts at rest"),
        (lambda d: d["phases"][2]["rates"].__setitem__(2, 0.5), "ends at rest"),
        (lambda d: d["phases"][1]["rates"].__setitem__(1, float("nan")), "rates"),
        (lambda d: d["phases"][1]["rates"].pop(), "rates"),
        (lambda d: d["phases"][1]["control"].pop(), "control"),
        (lambda d: d["phases"][1]["control"][1]["scale"].__setitem__(0, 0.0), "scale must be > 0"),
        (lambda d: d["phases"][1].update(profile="cycloid"), "only a 'hermite5' phase has rates"),
        (lambda d: d["phases"][1].update(wobble=1), "optionally control and rates"),
        (lambda d: d.pop("end"), "end"),
        (lambda d: d.update(version=4), "optionally|expected an object with keys"),
    ],
)
def test_malformed_version_5_maps_are_refused_with_the_field_named(edit, message: str) -> None:
    with pytest.raises(MapFormatError, match=message):
        MotionMap.from_dict(_mutated(edit))


def test_a_progress_that_would_run_backwards_is_refused() -> None:
    d = _mutated(lambda d: None)
    # rates far above the mean rate (1) at both ends: s' must dip below 0 in between
    d["phases"][1]["rates"] = [6.0, 0.0, 6.0, 0.0]
    with pytest.raises(MapFormatError, match=r"run backwards|rate jumps"):
        MotionMap.from_dict(d)


def test_maps_without_curves_or_rates_keep_their_versions() -> None:
    a = BoxPose((0.0, 0.0), 0.0, (1.0, 1.0))
    b = BoxPose((1.0, 0.0), 0.0, (1.0, 1.0))
    m = MotionMap(2, (0.0, 0.0), 0.0, (Phase(0.0, 1.0, "cycloid", a, b),))
    assert m.to_dict()["version"] == 1
    assert not m.blended
