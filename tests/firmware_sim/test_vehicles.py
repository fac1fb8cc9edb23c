"""Vehicle models: the contract every member of the family passes, then member specifics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_sim.vehicles import (
    CascadeState,
    Multirotor3D,
    PointMass2D,
    Px4Gains,
    Px4Multirotor3D,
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
    pytest.param(lambda: Px4Multirotor3D(1.5, 2.0, 30.0), id="Px4Multirotor3D"),
]

SETTLE_S = {Px4Multirotor3D: 20.0}
"""Time to settle a step within 1 cm, s, where a member needs more than 8 s (PX4's gains are
soft: MPC_XY_P 0.95 and a velocity integral that overshoots)."""

FEED_FORWARD_TRACKING_M = {Px4Multirotor3D: 0.35}
"""Worst error on the feed-forward trajectory, m, where a member is not within millimetres:
PX4's D term acts on the measured acceleration and its attitude lags by 0.25 s."""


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
    settle_s = SETTLE_S.get(type(model), 8.0)
    state = _fly(model, model.at_rest(start), (goal, _zero(model.dim), _zero(model.dim)), settle_s)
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
    assert worst < FEED_FORWARD_TRACKING_M.get(type(model), 0.003)  # m: millimetres for the PD law
    # and without feed-forward the same gains lag by centimetres: the test can tell the difference
    state = VehicleState(position=p0, velocity=v0, command=model.at_rest(p0).command)
    lag = 0.0
    for k in range(500):
        p, v, _ = _trajectory(k * DT_S, model.dim)
        state = model.step(state, (p, v, _zero(model.dim)), DT_S)
        lag = max(lag, _dist(state.position, _trajectory((k + 1) * DT_S, model.dim)[0]))
    assert lag > (4 if type(model) in FEED_FORWARD_TRACKING_M else 10) * worst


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


# -- PX4's cascaded controller ---------------------------------------------------------------


def _step_response(model: VehicleModel, goal_x: float, seconds: float) -> list[VehicleState]:
    state = model.at_rest((0.0, 0.0, 5.0))
    out = []
    for _ in range(round(seconds / DT_S)):
        state = model.step(state, ((goal_x, 0.0, 5.0), (0.0,) * 3, (0.0,) * 3), DT_S)
        out.append(state)
    return out


def test_px4_step_lags_as_the_cascade_says() -> None:
    """A 2 m position-only step: the PD law is there in about a second, PX4's cascade (MPC_XY_P
    0.95, MPC_XY_VEL_P_ACC 1.8: about 1.3 rad/s, damping 0.7) takes about 1.8 s to 90 %."""
    simple = _step_response(Multirotor3D(1.5, 2.0, 30.0), 2.0, 6.0)
    px4 = _step_response(Px4Multirotor3D(1.5, 2.0, 30.0), 2.0, 6.0)

    def t90(states: list[VehicleState]) -> float:
        return next((k + 1) * DT_S for k, s in enumerate(states) if s.position[0] >= 1.8)

    assert t90(simple) < 1.2
    assert 1.5 < t90(px4) < 2.6
    # the velocity setpoint (0.95 m/s per m of error) bounds how fast it goes, and its
    # velocity integral overshoots (about 0.25 m) where the PD law does not
    assert max(s.velocity[0] for s in px4) < 0.95 * 2.0 < max(s.velocity[0] for s in simple)
    assert max(s.position[0] for s in simple) < 2.0 + 1e-6
    assert 2.1 < max(s.position[0] for s in px4) < 2.4


def test_px4_velocity_and_tilt_limits() -> None:
    gains = Px4Gains(xy_vel_max=3.0, z_vel_max_up=1.0, z_vel_max_dn=0.5)
    m = Px4Multirotor3D(1.5, 2.0, 40.0, gains=gains, max_tilt_rad=math.radians(35.0))
    far = _step_response(m, 200.0, 20.0)
    # cruise at the limit; on the way the velocity integral overshoots it (unwinding over
    # about MPC_XY_VEL_P_ACC / MPC_XY_VEL_I_ACC = 4.5 s), as PX4 does
    assert far[-1].velocity[0] == pytest.approx(3.0, abs=0.05)
    assert max(s.velocity[0] for s in far) < 3.0 * 1.15
    # the velocity limit leaves the tilt below its limit; PX4's own 12 m/s does not
    assert max(m.tilt_rad(s) for s in far) < math.radians(30.0)
    fast = Px4Multirotor3D(1.5, 2.0, 40.0, max_tilt_rad=math.radians(35.0))
    tilts = [fast.tilt_rad(s) for s in _step_response(fast, 200.0, 3.0)]
    assert math.radians(34.5) < max(tilts) <= math.radians(35.0) + 1e-9
    up = _fly(m, m.at_rest((0.0, 0.0, 0.0)), ((0.0, 0.0, 50.0), (0.0,) * 3, (0.0,) * 3), 6.0)
    assert up.velocity[2] == pytest.approx(1.0, abs=0.02)
    down = _fly(m, m.at_rest((0.0, 0.0, 50.0)), ((0.0, 0.0, 0.0), (0.0,) * 3, (0.0,) * 3), 6.0)
    assert down.velocity[2] == pytest.approx(-0.5, abs=0.02)


def test_px4_ramp_without_feed_forward_lags_v_over_kp() -> None:
    """A position-only ramp at 1 m/s is followed 1 / MPC_XY_P (1.05) s behind; with its velocity
    as feed-forward the lag goes."""
    m = Px4Multirotor3D(1.5, 2.0, 30.0)
    state = m.at_rest((0.0, 0.0, 5.0))
    fed = m.at_rest((0.0, 0.0, 5.0))
    for k in range(750):  # 15 s
        t = k * DT_S
        state = m.step(state, ((t, 0.0, 5.0), (0.0,) * 3, (0.0,) * 3), DT_S)
        fed = m.step(fed, ((t, 0.0, 5.0), (1.0, 0.0, 0.0), (0.0,) * 3), DT_S)
    t_end = 750 * DT_S
    assert t_end - state.position[0] == pytest.approx(1.0 / 0.95, abs=0.02)
    assert abs(t_end - fed.position[0]) < 0.02


def test_px4_attitude_lags_behind_its_setpoint() -> None:
    """The thrust's direction follows with attitude_tau_s: one tau into a tilt it is behind."""
    m = Px4Multirotor3D(1.5, 2.0, 30.0, gains=Px4Gains(attitude_tau_s=0.2))
    instant = Px4Multirotor3D(1.5, 2.0, 30.0, gains=Px4Gains(attitude_tau_s=0.0))
    sp = ((0.0, 0.0, 5.0), (0.0,) * 3, (3.0, 0.0, 0.0))  # 3 m/s^2 east: tilt atan(3 / g)
    a = m.step(m.at_rest((0.0, 0.0, 5.0)), sp, 0.2)
    b = instant.step(instant.at_rest((0.0, 0.0, 5.0)), sp, 0.2)
    assert 0.5 < m.tilt_rad(a) / instant.tilt_rad(b) < 0.9
    assert isinstance(a, CascadeState) and a.integral[0] > 0.0


def test_px4_gains_checked() -> None:
    with pytest.raises(VehicleConfigError, match=r"gains\.xy_p"):
        Px4Gains(xy_p=0.0)
    with pytest.raises(VehicleConfigError, match=r"gains\.attitude_tau_s"):
        Px4Gains(attitude_tau_s=-1.0)
    assert Px4Gains().as_params()["MPC_XY_VEL_P_ACC"] == 1.8


# -- many vehicles at once: step_columns ------------------------------------------------------


class _RowByRow(PointMass2D):
    """A member whose command takes no arrays: its step_columns loops over step."""

    array_command = False


ARRAY_MEMBERS = [
    pytest.param(lambda: PointMass2D(1.2, 15.0), id="PointMass2D"),
    pytest.param(lambda: Multirotor3D(1.5, 2.0, 30.0), id="Multirotor3D"),
    pytest.param(lambda: vehicle_model(3, 2.0, min_thrust_N=0.0), id="factory-3d-min0"),
    pytest.param(lambda: _RowByRow(1.2, 15.0), id="row-by-row"),
]


def _random_fleet(model: VehicleModel, k: int, seed: int):
    """k states and setpoints, a third of them far off (saturated, tilted, pulled down)."""
    rng = np.random.default_rng(seed)
    n = model.dim
    scale = np.where(np.arange(k) % 3 == 0, 40.0, 0.5)[:, None]
    pos = rng.normal(size=(k, n))
    vel = rng.normal(size=(k, n)) * scale
    sp = [pos + rng.normal(size=(k, n)) * scale, rng.normal(size=(k, n)) * scale]
    acc = rng.normal(size=(k, n)) * scale
    if n == 3:
        acc[::5, 2] = -30.0  # asks for a thrust pointing down: the minimum, straight up
    cmd = np.array([model.at_rest(p).command for p in pos])
    return pos, vel, cmd, (sp[0], sp[1], acc)


@pytest.mark.parametrize("make", ARRAY_MEMBERS)
@pytest.mark.parametrize("dt", [0.02, 0.0137, 0.2])
def test_step_columns_is_step_row_by_row(make, dt: float) -> None:
    """K vehicles at once end where K calls of step do: bit for bit where a limit acts at a
    substep (they take the same loop), to 1e-12 where none does (the closed form)."""
    model = make()
    pos, vel, cmd, sp = _random_fleet(model, 60, seed=7)
    cols = model.step_columns(pos.T, vel.T, cmd.T, tuple(part.T for part in sp), dt)
    limited = 0
    for k in range(len(pos)):
        one = model.step(
            VehicleState(tuple(pos[k]), tuple(vel[k]), tuple(cmd[k])),
            tuple(tuple(part[k]) for part in sp),
            dt,
        )
        got = [tuple(float(c[k]) for c in part) for part in cols]
        want = [one.position, one.velocity, one.command]
        if got == want:
            limited += 1
        for g, w in zip(got, want, strict=True):
            assert g == pytest.approx(w, rel=1e-12, abs=1e-12)
    assert limited >= 10  # the far-off third: saturated, tilted, pulled down


@pytest.mark.parametrize("make", ARRAY_MEMBERS)
def test_the_closed_form_holds_over_a_long_unlimited_flight(make) -> None:
    """A feasible trajectory tracked for 10 s at 50 Hz (500 ticks, 5,000 substeps): the closed
    form and the loop of step stay within a nanometre of each other."""
    model = make()
    n = model.dim
    k_n = 8
    rng = np.random.default_rng(11)
    offset = rng.normal(size=(k_n, n)) * 0.01
    p = np.array([_trajectory(0.0, n)[0]] * k_n) + offset
    v = np.array([_trajectory(0.0, n)[1]] * k_n)
    cmd = np.array([model.at_rest(x).command for x in p])
    cols = (tuple(p.T), tuple(v.T), tuple(cmd.T))
    states = [VehicleState(tuple(p[i]), tuple(v[i]), tuple(cmd[i])) for i in range(k_n)]
    for k in range(500):
        x, xd, xdd = (np.asarray(c, dtype=float) for c in _trajectory(k * DT_S, n))
        sp = tuple(tuple(np.repeat(c[:, None], k_n, axis=1)) for c in (x, xd, xdd))
        cols = model.step_columns(*cols, sp, DT_S)
        states = [model.step(s, (x, xd, xdd), DT_S) for s in states]
    for i, s in enumerate(states):
        assert tuple(float(c[i]) for c in cols[0]) == pytest.approx(s.position, abs=1e-9)
        assert tuple(float(c[i]) for c in cols[1]) == pytest.approx(s.velocity, abs=1e-9)


def test_step_columns_leaves_its_inputs_alone() -> None:
    model = Multirotor3D(1.5, 2.0, 30.0)
    pos, vel, cmd, sp = _random_fleet(model, 8, seed=3)
    before = [a.copy() for a in (pos, vel, cmd)]
    model.step_columns(tuple(pos.T), tuple(vel.T), tuple(cmd.T), tuple(p.T for p in sp), 0.02)
    for a, b in zip((pos, vel, cmd), before, strict=True):
        assert np.array_equal(a, b)


@pytest.mark.parametrize("field", [0, 1, 2])
def test_step_columns_names_the_non_finite_field_and_row(field: int) -> None:
    model = PointMass2D(1.2, 15.0)
    pos, vel, cmd, sp = _random_fleet(model, 5, seed=1)
    sp[field][3, 1] = math.nan
    names = ("position", "velocity", "acceleration")
    with pytest.raises(SetpointError, match=rf"setpoint\.{names[field]}\[1\].*row 3"):
        model.step_columns(pos.T, vel.T, cmd.T, tuple(p.T for p in sp), 0.02)


def test_px4_refuses_step_columns() -> None:
    model = Px4Multirotor3D(1.5, 2.0, 30.0)
    pos, vel, cmd, sp = _random_fleet(model, 2, seed=1)
    with pytest.raises(VehicleConfigError, match="integral"):
        model.step_columns(pos.T, vel.T, cmd.T, tuple(p.T for p in sp), 0.02)
