"""Vehicle models: the contract every member of the family passes, then member specifics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_sim.vehicles import (
    Multirotor3D,
    PointMass2D,
    SetpointError,
    VehicleConfigError,
    VehicleModel,
    VehicleState,
    vehicle_model,
)

DT_S = 0.02  # the agent's 50 Hz tick, s

MEMBERS = [
    pytest.param(lambda: PointMass2D(1.2, 15.0), id="PointMass2D"),
    pytest.param(lambda: Multirotor3D(1.5, 2.0, 30.0), id="Multirotor3D"),
    pytest.param(lambda: vehicle_model(2, 0.8), id="factory-2d"),
    pytest.param(lambda: vehicle_model(3, 2.0, min_thrust_N=0.0), id="factory-3d-min0"),
]


def _zero(n: int) -> tuple[float, ...]:
    return (0.0,) * n


def _fly(model: VehicleModel, state: VehicleState, setpoint, seconds: float) -> VehicleState:
    for _ in range(round(seconds / DT_S)):
        state = model.step(state, setpoint, DT_S)
    return state


def _dist(a, b) -> float:
    return math.dist(a, b)


@pytest.fixture(params=MEMBERS)
def model(request) -> VehicleModel:
    return request.param()


# -- the contract ---------------------------------------------------------------------------


def test_member_is_a_vehicle_model(model: VehicleModel) -> None:
    assert isinstance(model, VehicleModel)
    assert model.dim in (2, 3)
    assert model.mass_kg > 0
    assert type(model).step is not VehicleModel.step


def test_holds_still_at_hover_setpoint(model: VehicleModel) -> None:
    p0 = (1.0, -2.0, 3.0)[: model.dim]
    state = model.at_rest(p0)
    assert state.velocity == _zero(model.dim)
    state = _fly(model, state, (p0, _zero(model.dim), _zero(model.dim)), 5.0)
    assert _dist(state.position, p0) < 1e-9
    assert max(abs(v) for v in state.velocity) < 1e-9
    hover = model.mass_kg * model.gravity_mps2 if model.dim == 3 else 0.0
    assert model.command_magnitude_N(state) == pytest.approx(hover, abs=1e-9)
    assert model.command_magnitude_N(model.at_rest(p0)) == pytest.approx(hover, abs=1e-12)


def test_converges_to_step_setpoint(model: VehicleModel) -> None:
    start = (0.0, 0.0, 0.0)[: model.dim]
    goal = (3.0, -2.0, 1.5)[: model.dim]
    state = _fly(model, model.at_rest(start), (goal, _zero(model.dim), _zero(model.dim)), 8.0)
    assert _dist(state.position, goal) < 0.01
    assert math.hypot(*state.velocity) < 0.01


def test_never_commands_beyond_limits(model: VehicleModel) -> None:
    rng = np.random.default_rng(7)
    state = model.at_rest(_zero(model.dim))
    seen_max = 0.0
    for _ in range(30):
        sp = tuple(tuple(rng.normal(0.0, s, model.dim)) for s in (50.0, 20.0, 40.0))
        for _ in range(10):
            state = model.step(state, sp, DT_S)
            mag = model.command_magnitude_N(state)
            seen_max = max(seen_max, mag)
            assert model.min_command_N - 1e-9 <= mag <= model.max_command_N * (1 + 1e-12)
            if isinstance(model, Multirotor3D):
                assert model.tilt_rad(state) <= model.max_tilt_rad + 1e-12
    # the limit was actually reached, so the check above was not vacuous
    assert seen_max == pytest.approx(model.max_command_N, rel=1e-9)


@pytest.mark.parametrize("field", ["position", "velocity", "acceleration"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_rejects_non_finite_setpoint(model: VehicleModel, field: str, bad: float) -> None:
    parts = {"position": [0.0] * model.dim, "velocity": [0.0] * model.dim}
    parts["acceleration"] = [0.0] * model.dim
    parts[field][-1] = bad
    sp = (parts["position"], parts["velocity"], parts["acceleration"])
    with pytest.raises(ValueError, match=rf"setpoint\.{field}\[{model.dim - 1}\]"):
        model.step(model.at_rest(_zero(model.dim)), sp, DT_S)


def test_rejects_wrong_length_setpoint(model: VehicleModel) -> None:
    sp = ([0.0] * (model.dim + 1), [0.0] * model.dim, [0.0] * model.dim)
    with pytest.raises(SetpointError, match=r"setpoint\.position: expected"):
        model.step(model.at_rest(_zero(model.dim)), sp, DT_S)


@pytest.mark.parametrize("dt", [0.0, -0.02, math.nan])
def test_rejects_bad_tick(model: VehicleModel, dt: float) -> None:
    z = _zero(model.dim)
    with pytest.raises(ValueError, match="dt_s"):
        model.step(model.at_rest(z), (z, z, z), dt)


def _trajectory(t: float, dim: int):
    """A smooth, feasible trajectory: ellipse in the plane, slow bob in z; m, m/s, m/s^2."""
    w = 0.8  # rad/s
    p = [2.0 * math.sin(w * t), 1.5 * (1 - math.cos(w * t)), 2.0 + 0.5 * math.sin(0.5 * w * t)]
    v = [2.0 * w * math.cos(w * t), 1.5 * w * math.sin(w * t), 0.25 * w * math.cos(0.5 * w * t)]
    a = [
        -2.0 * w * w * math.sin(w * t),
        1.5 * w * w * math.cos(w * t),
        -0.125 * w * w * math.sin(0.5 * w * t),
    ]
    return tuple(p[:dim]), tuple(v[:dim]), tuple(a[:dim])


def test_tracks_feasible_trajectory_with_feed_forward(model: VehicleModel) -> None:
    p0, v0, _ = _trajectory(0.0, model.dim)
    state = VehicleState(position=p0, velocity=v0, command=model.at_rest(p0).command)
    worst = 0.0
    for k in range(500):  # 10 s at 50 Hz
        state = model.step(state, _trajectory(k * DT_S, model.dim), DT_S)
        worst = max(worst, _dist(state.position, _trajectory((k + 1) * DT_S, model.dim)[0]))
    assert worst < 0.003  # m: a few millimetres at most
    # and without feed-forward the same gains lag by centimetres: the test can tell the difference
    state = VehicleState(position=p0, velocity=v0, command=model.at_rest(p0).command)
    lag = 0.0
    for k in range(500):
        p, v, _ = _trajectory(k * DT_S, model.dim)
        state = model.step(state, (p, v, _zero(model.dim)), DT_S)
        lag = max(lag, _dist(state.position, _trajectory((k + 1) * DT_S, model.dim)[0]))
    assert lag > 10 * worst


# -- member specifics -----------------------------------------------------------------------


def test_point_mass_force_law_below_saturation() -> None:
    m = PointMass2D(2.0, 100.0, kp=4.0, kd=3.0)
    state = VehicleState(position=(0.0, 0.0), velocity=(1.0, 0.0), command=(0.0, 0.0))
    out = m.step(state, ((1.0, 2.0), (0.0, 0.0), (0.5, -0.5)), 0.001)
    # one substep: F = m (a_ff + kp e_p + kd e_v) at the start of the tick
    assert out.command == pytest.approx((2.0 * (0.5 + 4.0 - 3.0), 2.0 * (-0.5 + 8.0)))


def test_point_mass_saturates_keeping_direction() -> None:
    m = PointMass2D(1.0, 5.0)
    state = m.step(m.at_rest((0.0, 0.0)), ((300.0, 400.0), (0.0, 0.0), (0.0, 0.0)), 0.001)
    assert m.command_magnitude_N(state) == pytest.approx(5.0)
    assert state.command[1] / state.command[0] == pytest.approx(400.0 / 300.0)


def test_multirotor_gravity_acts_on_body_and_min_thrust_up() -> None:
    m = Multirotor3D(1.0, 2.0, 20.0)
    # a setpoint far below asks for downward thrust: rotors give the minimum, straight up
    state = m.step(m.at_rest((0.0, 0.0, 10.0)), ((0.0, 0.0, -100.0), (0.0,) * 3, (0.0,) * 3), 0.02)
    assert state.command == pytest.approx((0.0, 0.0, 2.0))
    # so it falls at g - 2 N / 1 kg
    assert state.velocity[2] == pytest.approx(-(m.gravity_mps2 - 2.0) * 0.02, rel=1e-9)


def test_multirotor_tilt_limited() -> None:
    m = Multirotor3D(1.0, 0.5, 100.0, max_tilt_rad=math.radians(30.0))
    state = m.step(m.at_rest((0.0, 0.0, 0.0)), ((500.0, 0.0, 0.0), (0.0,) * 3, (0.0,) * 3), 0.002)
    assert m.tilt_rad(state) == pytest.approx(math.radians(30.0))
    assert state.command[2] == pytest.approx(m.mass_kg * m.gravity_mps2)  # vertical kept


def test_at_rest_on_class_and_instance() -> None:
    assert Multirotor3D.at_rest((1.0, 2.0, 3.0)).command == (0.0, 0.0, 0.0)
    inst = Multirotor3D(2.0, 1.0, 40.0)
    assert inst.at_rest([1, 2, 3]).command == pytest.approx((0.0, 0.0, 2.0 * 9.80665))
    assert PointMass2D.at_rest((1.0, 2.0)) == VehicleState((1.0, 2.0), (0.0, 0.0), (0.0, 0.0))


def test_large_tick_is_still_stable() -> None:
    m = vehicle_model(3, 1.0)
    state = m.at_rest((0.0, 0.0, 0.0))
    for _ in range(100):
        state = m.step(state, ((1.0, 1.0, 1.0), (0.0,) * 3, (0.0,) * 3), 0.25)
    assert _dist(state.position, (1.0, 1.0, 1.0)) < 1e-3


def test_state_is_frozen() -> None:
    state = PointMass2D.at_rest((0.0, 0.0))
    with pytest.raises(AttributeError):
        state.position = (1.0, 1.0)  # type: ignore[misc]


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"dim": 4, "mass_kg": 1.0}, "dim"),
        ({"dim": 3, "mass_kg": -1.0}, "mass_kg"),
        ({"dim": 3, "mass_kg": 1.0, "max_thrust_N": 5.0}, "max_thrust_N"),
        ({"dim": 3, "mass_kg": 1.0, "min_thrust_N": 12.0, "max_thrust_N": 30.0}, "min_thrust_N"),
        ({"dim": 2, "mass_kg": 1.0, "max_force_N": 0.0}, "max_force_N"),
        ({"dim": 2, "mass_kg": 1.0, "max_thrust_N": 30.0}, "max_thrust_N"),
        ({"dim": 3, "mass_kg": 1.0, "max_force_N": 30.0}, "max_force_N"),
    ],
)
def test_factory_names_bad_argument(kwargs: dict, field: str) -> None:
    with pytest.raises(VehicleConfigError, match=field):
        vehicle_model(**kwargs)


def test_factory_members() -> None:
    assert isinstance(vehicle_model(2, 1.0, max_force_N=3.0), PointMass2D)
    m3 = vehicle_model(3, 1.0, min_thrust_N=1.0, max_thrust_N=25.0)
    assert isinstance(m3, Multirotor3D)
    assert (m3.min_thrust_N, m3.max_thrust_N) == (1.0, 25.0)
