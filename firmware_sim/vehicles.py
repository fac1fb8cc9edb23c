"""Vehicle models: what a setpoint does to a simulated vehicle.

A family of swappable parts.  Every member derives from :class:`VehicleModel` and implements one
method, :meth:`VehicleModel.step`, which advances a :class:`VehicleState` by one control tick
under a setpoint (position, velocity, acceleration feed-forward).  The contract test in
``tests/firmware_sim/test_vehicles.py`` runs every member through the same checks.

Both members use the same tracking law, a PD controller on the position and velocity errors plus
the acceleration feed-forward,

    u = a_ff + kp (p_sp - p) + kd (v_sp - v),          m/s^2

and differ in what the vehicle can do with it:

- :class:`PointMass2D` applies the force ``m u``, its magnitude saturated at ``max_force_N``;
- :class:`Multirotor3D` applies the thrust vector ``m (u + g e_z)`` (ENU, z up), its tilt from the
  vertical limited to ``max_tilt_rad`` and its magnitude clamped to
  ``[min_thrust_N, max_thrust_N]`` keeping its direction; gravity ``-g e_z`` acts on the body.

A third member, :class:`Px4Multirotor3D`, flies the same airframe with PX4's cascaded
multicopter position controller instead of the PD law (``mc_pos_control``'s ``PositionControl``:
position P to a velocity setpoint, limited; velocity PID to an acceleration; acceleration to a
tilt-limited thrust) and a first-order lag of the thrust's direction for the attitude loop, so
that it lags a setpoint as PX4 does (see its docstring and docs/mavlink.md, "fleet vehicle
against PX4").

Integration.  A call to :meth:`VehicleModel.step` covers ``dt_s`` (typically 0.02 s, the agent's
50 Hz tick) in internal substeps of at most ``max_substep_s``.  The controller runs at every
substep, and the setpoint is held as a constant-acceleration trajectory over the call
(``p_sp + v_sp tau + a_ff tau^2 / 2``), which is what a sampled smooth trajectory is to second
order.  So a feasible setpoint trajectory that starts at the vehicle's state is tracked to within
the jerk term, far below a millimetre at 50 Hz.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

Vector = tuple[float, ...]
Columns = tuple[np.ndarray, ...]
"""K vehicles' vectors by coordinate: dim arrays of shape (K,)."""
Setpoint = tuple[Sequence[float], Sequence[float], Sequence[float]]
"""(position m, velocity m/s, acceleration feed-forward m/s^2), each of length dim, ENU."""

STANDARD_GRAVITY_MPS2 = 9.80665
"""Standard gravity, m/s^2."""

DEFAULT_KP = 16.0
"""Default position gain, 1/s^2 (natural frequency 4 rad/s)."""

DEFAULT_KD = 8.0
"""Default velocity gain, 1/s (critically damped with :data:`DEFAULT_KP`)."""

DEFAULT_MAX_SUBSTEP_S = 0.002
"""Default longest internal integration substep, s."""

DEFAULT_MAX_TILT_RAD = math.radians(45.0)
"""Default largest thrust tilt from the vertical, rad (PX4's MPC_TILTMAX_AIR default)."""

_SETPOINT_FIELDS = ("position", "velocity", "acceleration")


class VehicleConfigError(ValueError):
    """A vehicle model's parameters are invalid; the message names the parameter."""


class SetpointError(ValueError):
    """A setpoint is malformed or not finite; the message names the field.

    For example ``setpoint.velocity[2]: must be finite``.
    """


@dataclass(frozen=True)
class VehicleState:
    """One vehicle's state at one instant."""

    position: tuple[float, ...]
    """Position, m, ENU, length dim."""
    velocity: tuple[float, ...]
    """Velocity, m/s, ENU, length dim."""
    command: tuple[float, ...]
    """Last commanded force (2-D) or thrust vector including gravity compensation (3-D), N,
    length dim."""


class _InstanceOrClassMethod:
    """Descriptor: calls ``func(cls, self_or_None, ...)``, so a method works on both."""

    def __init__(self, func: Callable[..., Any]) -> None:
        self.func = func
        self.__doc__ = func.__doc__

    def __get__(self, obj: Any, owner: type) -> Callable[..., Any]:
        def bound(*args: Any, **kwargs: Any) -> Any:
            return self.func(owner, obj, *args, **kwargs)

        bound.__doc__ = self.func.__doc__
        bound.__name__ = self.func.__name__
        return bound


def _check_positive(value: float, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise VehicleConfigError(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        raise VehicleConfigError(f"{name}: must be a finite number > 0, got {value!r}")
    return v


def _vector(values: Sequence[float], dim: int, what: str) -> Vector:
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise SetpointError(f"{what}: expected {dim} numbers, got {values!r}") from None
    if len(out) != dim:
        raise SetpointError(f"{what}: expected {dim} numbers, got {len(out)}")
    for k, v in enumerate(out):
        if not math.isfinite(v):
            raise SetpointError(
                f"{what}[{k}]: must be finite, got {v}; drop this setpoint or hold the last one"
            )
    return out


class VehicleModel:
    """Base of the vehicle-model family.

    Members set :attr:`dim` and :attr:`mass_kg` and implement :meth:`step`.
    """

    dim: int
    """Space dimension, 2 or 3."""
    mass_kg: float
    """Vehicle mass, kg."""
    gravity_mps2: float = 0.0
    """Gravity acting on the body along -z, m/s^2 (0 for planar models)."""
    kp: float = DEFAULT_KP
    """Position gain, 1/s^2."""
    kd: float = DEFAULT_KD
    """Velocity gain, 1/s."""
    max_substep_s: float = DEFAULT_MAX_SUBSTEP_S
    """Longest internal integration substep, s."""
    min_command_N: float = 0.0
    """Smallest command magnitude the model ever applies, N."""
    max_command_N: float = math.inf
    """Largest command magnitude the model ever applies, N."""

    def step(self, state: VehicleState, setpoint: Setpoint, dt_s: float) -> VehicleState:
        """Advance the state by dt_s under a setpoint.

        state: the state at the start of the tick.
        setpoint: (position m, velocity m/s, acceleration feed-forward m/s^2), each length dim,
            ENU; raises :class:`SetpointError` (a ValueError) naming the field if one is
            malformed or not finite.
        dt_s: tick length, s, > 0.
        Returns the state at the end of the tick, with the last command applied, N.
        """
        raise NotImplementedError

    def command_magnitude_N(self, state: VehicleState) -> float:
        """|state.command|: the commanded force or thrust magnitude, N."""
        return math.sqrt(sum(c * c for c in state.command))

    @_InstanceOrClassMethod
    def at_rest(cls, self: VehicleModel | None, position: Sequence[float]) -> VehicleState:  # noqa: N805
        """A vehicle at rest: zero velocity and the command that holds it there.

        position: position, m, ENU, length dim.
        Returns a state whose command is the hover thrust ``m g e_z`` (N) for a 3-D model, zero
        otherwise.  Called on a class (``Multirotor3D.at_rest(p)``) the mass is unknown, so the
        command is zero; call it on an instance to get the hover command.
        """
        pos = tuple(float(v) for v in position)
        zero = tuple(0.0 for _ in pos)
        if self is not None and self.gravity_mps2 > 0.0 and len(pos) == 3:
            command: Vector = (0.0, 0.0, self.mass_kg * self.gravity_mps2)
        else:
            command = zero
        return VehicleState(position=pos, velocity=zero, command=command)

    # -- shared machinery ------------------------------------------------------------------

    def _parse(
        self, state: VehicleState, setpoint: Setpoint, dt_s: float
    ) -> tuple[Vector, Vector, Vector, float]:
        try:
            dt = float(dt_s)
        except (TypeError, ValueError):
            raise SetpointError(f"dt_s: expected a number of seconds, got {dt_s!r}") from None
        if not math.isfinite(dt) or dt <= 0.0:
            raise SetpointError(f"dt_s: must be a finite number of seconds > 0, got {dt_s!r}")
        if len(state.position) != self.dim or len(state.velocity) != self.dim:
            raise SetpointError(
                f"state: expected position and velocity of length {self.dim}, got "
                f"{len(state.position)} and {len(state.velocity)}"
            )
        try:
            parts = tuple(setpoint)
        except TypeError:
            raise SetpointError(
                "setpoint: expected (position, velocity, acceleration), got "
                f"{type(setpoint).__name__}"
            ) from None
        if len(parts) != 3:
            raise SetpointError(
                f"setpoint: expected 3 parts (position, velocity, acceleration), got {len(parts)}"
            )
        p, v, a = (
            _vector(part, self.dim, f"setpoint.{name}")
            for part, name in zip(parts, _SETPOINT_FIELDS, strict=True)
        )
        return p, v, a, dt

    def _command(self, u: Any) -> Any:
        """Applied command, N, from the desired acceleration u (m/s^2, gravity excluded), by
        coordinate: floats (one vehicle), or rows of shape (K,) (K vehicles, when
        :attr:`array_command`)."""
        raise NotImplementedError

    def _integrate(self, state: VehicleState, setpoint: Setpoint, dt_s: float) -> VehicleState:
        p_sp, v_sp, a_ff, dt = self._parse(state, setpoint, dt_s)
        p, v, cmd = self._integrate_values(
            list(state.position), list(state.velocity), list(state.command), p_sp, v_sp, a_ff, dt
        )
        return VehicleState(position=tuple(p), velocity=tuple(v), command=tuple(cmd))

    def _integrate_values(
        self,
        p: list[float],
        v: list[float],
        cmd: list[float],
        p_sp: Sequence[float],
        v_sp: Sequence[float],
        a_ff: Sequence[float],
        dt: float,
    ) -> tuple[list[float], list[float], list[float]]:
        """The PD law integrated over dt (s) for one vehicle, coordinate by coordinate (m, m/s,
        N; m, m/s, m/s^2).  :meth:`_integrate_arrays` is the same arithmetic in the same order
        for K vehicles at once (``tests/firmware_sim/test_vehicles.py`` checks bit for bit)."""
        n = self.dim
        steps = max(1, math.ceil(dt / self.max_substep_s - 1e-9))
        h = dt / steps
        m = self.mass_kg
        kp, kd = self.kp, self.kd
        g = self.gravity_mps2
        for k in range(steps):
            tau = k * h
            u = [
                a_ff[i]
                + kp * (p_sp[i] + v_sp[i] * tau + 0.5 * a_ff[i] * tau * tau - p[i])
                + kd * (v_sp[i] + a_ff[i] * tau - v[i])
                for i in range(n)
            ]
            cmd = self._command(u)
            acc = [c / m for c in cmd]
            if n == 3:
                acc[2] -= g
            for i in range(n):
                p[i] += v[i] * h + 0.5 * acc[i] * h * h
                v[i] += acc[i] * h
        return p, v, cmd

    def _integrate_arrays(
        self,
        p: np.ndarray,
        v: np.ndarray,
        cmd: np.ndarray,
        p_sp: np.ndarray,
        v_sp: np.ndarray,
        a_ff: np.ndarray,
        dt: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`_integrate_values` for K vehicles: every argument shape (dim, K), the
        coordinates as rows; one numpy expression per substep whatever K."""
        steps = max(1, math.ceil(dt / self.max_substep_s - 1e-9))
        h = dt / steps
        m = self.mass_kg
        kp, kd = self.kp, self.kd
        g = self.gravity_mps2
        # the setpoint's trajectory at every substep at once (it does not depend on the
        # state): the same operations in the same order as the scalar loop's
        tau = (np.arange(steps) * h)[:, None, None]
        p_ref = p_sp + v_sp * tau + 0.5 * a_ff * tau * tau
        v_ref = v_sp + a_ff * tau
        p, v = p.copy(), v.copy()
        u, e, tmp = np.empty_like(p), np.empty_like(p), np.empty_like(p)
        for k in range(steps):
            # in place, each operation in the scalar loop's order (x + y == y + x exactly):
            # u = (a_ff + kp (p_ref - p)) + kd (v_ref - v)
            np.subtract(p_ref[k], p, out=e)
            np.multiply(e, kp, out=u)
            u += a_ff
            np.subtract(v_ref[k], v, out=e)
            e *= kd
            u += e
            cmd = np.array(self._command(u))
            acc = cmd / m
            if self.dim == 3:
                acc[2] -= g
            # p += v h + ((0.5 acc) h) h;  v += acc h
            np.multiply(v, h, out=e)
            np.multiply(acc, 0.5, out=tmp)
            tmp *= h
            tmp *= h
            e += tmp
            p += e
            np.multiply(acc, h, out=tmp)
            v += tmp
        return p, v, cmd

    def _integrate_unlimited(
        self,
        p: np.ndarray,
        v: np.ndarray,
        p_sp: np.ndarray,
        v_sp: np.ndarray,
        a_ff: np.ndarray,
        dt: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The substep loop of :meth:`_integrate_arrays` in closed form, for the vehicles whose
        command is never limited during dt (s): (position, velocity, command, free), each
        (dim, K) but free, (K,) bool: True where the closed form holds (the other columns are
        to be replaced by the loop's).

        While the command is applied unchanged the vehicle's acceleration is u, so the error
        to the setpoint's trajectory, e = (p_ref - p, v_ref - v), takes one linear step per
        substep, e <- M e with M = [[1 - kp h^2/2, h - kd h^2/2], [-kp h, 1 - kd h]] (p_ref
        advances exactly: the trajectory is quadratic).  So after n substeps e_n = M^n e_0, the
        command at substep n is m (a_ff + kp e_p,n + kd e_v,n) (plus m g e_z in 3-D), and the
        state after dt is the trajectory's end less e_N: a few array operations per tick
        instead of a few per substep.  The loop's numbers in real arithmetic; in floating point
        they agree to about 1e-15 relative (``tests/firmware_sim/test_vehicles.py``).
        """
        steps = max(1, math.ceil(dt / self.max_substep_s - 1e-9))
        h = dt / steps
        kp, kd = self.kp, self.kd
        a11, a12 = 1.0 - 0.5 * kp * h * h, h - 0.5 * kd * h * h
        a21, a22 = -kp * h, 1.0 - kd * h
        powers = [(1.0, 0.0, 0.0, 1.0)]  # M^n for n = 0..steps, in floats
        for _ in range(steps):
            b11, b12, b21, b22 = powers[-1]
            powers.append(
                (
                    a11 * b11 + a12 * b21,
                    a11 * b12 + a12 * b22,
                    a21 * b11 + a22 * b21,
                    a21 * b12 + a22 * b22,
                )
            )
        mp = np.array(powers[:steps])
        # u_n = a_ff + c_p,n e_p0 + c_v,n e_v0 at every substep n, shape (steps, dim, K)
        c_p = (kp * mp[:, 0] + kd * mp[:, 2])[:, None, None]
        c_v = (kp * mp[:, 1] + kd * mp[:, 3])[:, None, None]
        e_p0 = p_sp - p
        e_v0 = v_sp - v
        u = a_ff + c_p * e_p0 + c_v * e_v0
        free = self._applied_unchanged(u)
        b11, b12, b21, b22 = powers[steps]
        p_end = p_sp + v_sp * dt + 0.5 * a_ff * dt * dt - (b11 * e_p0 + b12 * e_v0)
        v_end = v_sp + a_ff * dt - (b21 * e_p0 + b22 * e_v0)
        cmd = self.mass_kg * u[-1]
        if self.dim == 3:
            cmd[2] += self.mass_kg * self.gravity_mps2
        return p_end, v_end, cmd, free

    def _applied_unchanged(self, u: np.ndarray) -> np.ndarray:
        """Per vehicle, whether the command for every substep's desired acceleration u (m/s^2,
        shape (steps, dim, K)) is applied as asked (no limit acts), shape (K,) bool.  The
        base says none: every vehicle takes the substep loop."""
        return np.zeros(u.shape[2], dtype=bool)

    def step_columns(
        self,
        position: Columns,
        velocity: Columns,
        command: Columns,
        setpoint: tuple[Columns, Columns, Columns],
        dt_s: float,
    ) -> tuple[Columns, Columns, Columns]:
        """Advance K vehicles of this model by dt_s (s) at once, each under its own setpoint.

        position, velocity, command: the vehicles' states by coordinate, dim arrays of shape
            (K,) each: m, m/s, N (ENU); or dim floats for one vehicle (then this is
            :meth:`step`).
        setpoint: (position m, velocity m/s, acceleration feed-forward m/s^2), each dim arrays
            of shape (K,); raises :class:`SetpointError` naming the field and the vehicle's row
            if a value is not finite.
        Returns (position, velocity, command) in the same form: row k is what :meth:`step` of
        vehicle k returns, bit for bit.  The base loops over :meth:`step`; the PD members
        integrate as arrays (:attr:`array_command`: a few numpy expressions per substep,
        whatever K).
        """
        if isinstance(position[0], float):  # one vehicle as plain floats: step itself
            one = self.step(
                VehicleState(tuple(position), tuple(velocity), tuple(command)), setpoint, dt_s
            )
            return one.position, one.velocity, one.command
        dt = float(dt_s)
        if not math.isfinite(dt) or dt <= 0.0:
            raise SetpointError(f"dt_s: must be a finite number of seconds > 0, got {dt_s!r}")
        for name, part in zip(_SETPOINT_FIELDS, setpoint, strict=True):
            if len(part) != self.dim:
                raise SetpointError(
                    f"setpoint.{name}: expected {self.dim} coordinates, got {len(part)}"
                )
        p, v, cmd, p_sp, v_sp, a_ff = (
            np.array(part, dtype=float) for part in (position, velocity, command, *setpoint)
        )
        for name, arr in zip(_SETPOINT_FIELDS, (p_sp, v_sp, a_ff), strict=True):
            if not np.isfinite(arr).all():
                i, row = np.argwhere(~np.isfinite(arr))[0]
                raise SetpointError(
                    f"setpoint.{name}[{i}]: must be finite, got {arr[i, row]} for vehicle "
                    f"row {int(row)}; drop this setpoint or hold the last one"
                )
        if not self.array_command:
            return self._step_rows((p, v, cmd), (p_sp, v_sp, a_ff), dt)
        p1, v1, c1, free = self._integrate_unlimited(p, v, p_sp, v_sp, a_ff, dt)
        if not free.all():  # the vehicles whose command is limited at some substep: the loop
            rows = np.flatnonzero(~free)
            sub = self._integrate_arrays(
                p[:, rows],
                v[:, rows],
                cmd[:, rows],
                p_sp[:, rows],
                v_sp[:, rows],
                a_ff[:, rows],
                dt,
            )
            for full, done in zip((p1, v1, c1), sub, strict=True):
                full[:, rows] = done
        return tuple(p1), tuple(v1), tuple(c1)

    def _step_rows(
        self,
        state: tuple[np.ndarray, np.ndarray, np.ndarray],
        sp: tuple[np.ndarray, np.ndarray, np.ndarray],
        dt: float,
    ) -> tuple[Columns, Columns, Columns]:
        """:meth:`step_columns` one vehicle at a time through :meth:`step` (any member);
        arguments shape (dim, K)."""
        k_n = state[0].shape[1]
        out = [np.empty((self.dim, k_n)) for _ in range(3)]
        for k in range(k_n):
            s = self.step(
                VehicleState(*(tuple(float(c[k]) for c in part) for part in state)),
                tuple(tuple(float(c[k]) for c in part) for part in sp),  # type: ignore[arg-type]
                dt,
            )
            for arr, vals in zip(out, (s.position, s.velocity, s.command), strict=True):
                arr[:, k] = vals
        return tuple(tuple(arr) for arr in out)  # type: ignore[return-value]

    array_command: bool = False
    """True for the members whose ``_command`` also takes coordinate arrays: their
    :meth:`step_columns` integrates K vehicles as arrays (else it loops over :meth:`step`)."""


class PointMass2D(VehicleModel):
    """A planar point mass pushed by a force F = m (a_ff + kp e_p + kd e_v), |F| <= max_force_N."""

    dim = 2

    def __init__(
        self,
        mass_kg: float,
        max_force_N: float,
        *,
        kp: float = DEFAULT_KP,
        kd: float = DEFAULT_KD,
        max_substep_s: float = DEFAULT_MAX_SUBSTEP_S,
    ) -> None:
        """mass_kg: mass, kg, > 0.  max_force_N: force limit, N, > 0.
        kp: position gain, 1/s^2.  kd: velocity gain, 1/s.  max_substep_s: substep, s."""
        self.mass_kg = _check_positive(mass_kg, "mass_kg")
        self.max_force_N = _check_positive(max_force_N, "max_force_N")
        self.max_command_N = self.max_force_N
        self.kp = _check_positive(kp, "kp")
        self.kd = _check_positive(kd, "kd")
        self.max_substep_s = _check_positive(max_substep_s, "max_substep_s")

    def _command(self, u: Any) -> Any:
        f = [self.mass_kg * x for x in u]
        if isinstance(f[0], float):
            mag = math.sqrt(f[0] * f[0] + f[1] * f[1])
            if mag > self.max_force_N:
                s = self.max_force_N / mag
                f = [x * s for x in f]
            return f
        # arrays of shape (K,) (step_columns): the same arithmetic, row by row
        mags = np.sqrt(f[0] * f[0] + f[1] * f[1])
        over = mags > self.max_force_N
        if over.any():
            scale = np.where(over, self.max_force_N / np.where(over, mags, 1.0), 1.0)
            f = [np.where(over, x * scale, x) for x in f]
        return f

    array_command = True

    def _applied_unchanged(self, u: np.ndarray) -> np.ndarray:
        f = self.mass_kg * u
        mag2 = f[:, 0] * f[:, 0] + f[:, 1] * f[:, 1]
        # 1e-9 short of the limit: a vehicle at it takes the loop, which clips as step does
        return np.asarray((mag2 <= (self.max_force_N * (1.0 - 1e-9)) ** 2).all(axis=0))

    def step(self, state: VehicleState, setpoint: Setpoint, dt_s: float) -> VehicleState:
        """Advance the state by dt_s (s) under setpoint (m, m/s, m/s^2, each length 2)."""
        return self._integrate(state, setpoint, dt_s)

    def __repr__(self) -> str:
        return f"PointMass2D(mass_kg={self.mass_kg}, max_force_N={self.max_force_N})"


class Multirotor3D(VehicleModel):
    """A multirotor as a thrust-vectored point mass under gravity (ENU, z up).

    Thrust T = m (a_ff + kp e_p + kd e_v + g e_z); its tilt from +z is limited to max_tilt_rad
    (vertical component kept, horizontal shortened), then |T| is clamped to
    [min_thrust_N, max_thrust_N] keeping the direction.  A desired thrust pointing down becomes
    the minimum thrust straight up (rotors cannot pull).
    """

    dim = 3

    def __init__(
        self,
        mass_kg: float,
        min_thrust_N: float,
        max_thrust_N: float,
        *,
        kp: float = DEFAULT_KP,
        kd: float = DEFAULT_KD,
        gravity_mps2: float = STANDARD_GRAVITY_MPS2,
        max_tilt_rad: float = DEFAULT_MAX_TILT_RAD,
        max_substep_s: float = DEFAULT_MAX_SUBSTEP_S,
    ) -> None:
        """mass_kg: kg.  min_thrust_N, max_thrust_N: thrust limits, N, 0 <= min < m g < max.
        kp: 1/s^2.  kd: 1/s.  gravity_mps2: m/s^2.  max_tilt_rad: rad, in (0, pi/2).
        max_substep_s: s."""
        self.mass_kg = _check_positive(mass_kg, "mass_kg")
        self.max_thrust_N = _check_positive(max_thrust_N, "max_thrust_N")
        try:
            self.min_thrust_N = float(min_thrust_N)
        except (TypeError, ValueError):
            raise VehicleConfigError(
                f"min_thrust_N: expected a number, got {min_thrust_N!r}"
            ) from None
        self.gravity_mps2 = _check_positive(gravity_mps2, "gravity_mps2")
        self.kp = _check_positive(kp, "kp")
        self.kd = _check_positive(kd, "kd")
        self.max_substep_s = _check_positive(max_substep_s, "max_substep_s")
        self.max_tilt_rad = _check_positive(max_tilt_rad, "max_tilt_rad")
        if not 0.0 <= self.min_thrust_N < self.max_thrust_N:
            raise VehicleConfigError(
                f"min_thrust_N: must be >= 0 and below max_thrust_N ({self.max_thrust_N} N), "
                f"got {min_thrust_N!r}"
            )
        hover = self.mass_kg * self.gravity_mps2
        if not self.min_thrust_N < hover < self.max_thrust_N:
            raise VehicleConfigError(
                f"max_thrust_N/min_thrust_N: the hover thrust m g = {hover:.3f} N must lie "
                f"strictly between min_thrust_N ({self.min_thrust_N} N) and max_thrust_N "
                f"({self.max_thrust_N} N); raise max_thrust_N or lower mass_kg"
            )
        if self.max_tilt_rad >= math.pi / 2:
            raise VehicleConfigError(f"max_tilt_rad: must be below pi/2 rad, got {max_tilt_rad!r}")
        self._tan_tilt = math.tan(self.max_tilt_rad)
        self.min_command_N = self.min_thrust_N
        self.max_command_N = self.max_thrust_N

    def _command(self, u: Any) -> Any:
        m = self.mass_kg
        tx, ty, tz = m * u[0], m * u[1], m * (u[2] + self.gravity_mps2)
        if not isinstance(tx, float):
            return self._command_arrays(tx, ty, tz)
        if tz <= 0.0:
            return [0.0, 0.0, self.min_thrust_N] if self.min_thrust_N > 0.0 else [0.0, 0.0, 0.0]
        h = math.sqrt(tx * tx + ty * ty)
        h_max = tz * self._tan_tilt
        if h > h_max:
            s = h_max / h
            tx, ty = tx * s, ty * s
        mag = math.sqrt(tx * tx + ty * ty + tz * tz)
        if mag > self.max_thrust_N:
            s = self.max_thrust_N / mag
        elif mag < self.min_thrust_N:
            s = self.min_thrust_N / mag
        else:
            return [tx, ty, tz]
        return [tx * s, ty * s, tz * s]

    def _command_arrays(self, tx: np.ndarray, ty: np.ndarray, tz: np.ndarray) -> list[Any]:
        """:meth:`_command` for K vehicles: the desired thrust's coordinates, N, shape (K,)
        each; the same arithmetic as the scalar branch, row by row (np.where picks each row's
        branch, and a factor of 1.0 leaves a row unchanged)."""
        up = tz > 0.0
        h = np.sqrt(tx * tx + ty * ty)
        h_max = tz * self._tan_tilt
        tilt = up & (h > h_max)
        if tilt.any():
            s = np.where(tilt, h_max / np.where(tilt, h, 1.0), 1.0)
            tx = np.where(tilt, tx * s, tx)
            ty = np.where(tilt, ty * s, ty)
        mag = np.sqrt(tx * tx + ty * ty + tz * tz)
        high = up & (mag > self.max_thrust_N)
        low = up & ~high & (mag < self.min_thrust_N)
        clamp = high | low
        if clamp.any():
            safe = np.where(clamp, mag, 1.0)
            s = np.where(
                high, self.max_thrust_N / safe, np.where(low, self.min_thrust_N / safe, 1.0)
            )
            tx = np.where(clamp, tx * s, tx)
            ty = np.where(clamp, ty * s, ty)
            tz = np.where(clamp, tz * s, tz)
        if not up.all():
            floor = self.min_thrust_N if self.min_thrust_N > 0.0 else 0.0
            tx = np.where(up, tx, 0.0)
            ty = np.where(up, ty, 0.0)
            tz = np.where(up, tz, floor)
        return [tx, ty, tz]

    array_command = True

    def _applied_unchanged(self, u: np.ndarray) -> np.ndarray:
        m = self.mass_kg
        tx, ty, tz = m * u[:, 0], m * u[:, 1], m * (u[:, 2] + self.gravity_mps2)
        h2 = tx * tx + ty * ty
        mag2 = h2 + tz * tz
        # as _command applies it unchanged (up, within the tilt and the thrust range), with a
        # margin of 1e-9 relative: a vehicle at a limit takes the loop, which applies it as step
        slack = 1.0 - 1e-9
        ok = (
            (tz > 0.0)
            & (h2 <= (tz * self._tan_tilt * slack) ** 2)
            & (mag2 <= (self.max_thrust_N * slack) ** 2)
            & (mag2 * slack >= self.min_thrust_N**2)
        )
        return np.asarray(ok.all(axis=0))

    def step(self, state: VehicleState, setpoint: Setpoint, dt_s: float) -> VehicleState:
        """Advance the state by dt_s (s) under setpoint (m, m/s, m/s^2, each length 3, ENU)."""
        return self._integrate(state, setpoint, dt_s)

    def tilt_rad(self, state: VehicleState) -> float:
        """Angle between the commanded thrust and +z, rad (0 when the command is zero)."""
        tx, ty, tz = state.command
        if tx == ty == tz == 0.0:
            return 0.0
        return math.atan2(math.hypot(tx, ty), tz)

    def __repr__(self) -> str:
        return (
            f"Multirotor3D(mass_kg={self.mass_kg}, min_thrust_N={self.min_thrust_N}, "
            f"max_thrust_N={self.max_thrust_N})"
        )


@dataclass(frozen=True)
class CascadeState(VehicleState):
    """A :class:`Px4Multirotor3D`'s state: a :class:`VehicleState` and its controller's memory."""

    integral: tuple[float, ...] = (0.0, 0.0, 0.0)
    """The velocity controller's integral term, m/s^2, ENU, length 3."""


@dataclass(frozen=True)
class Px4Gains:
    """PX4's multicopter position-controller parameters (``mc_pos_control``), with PX4's defaults
    (the values PX4 SITL's SIH quadrotor, airframe 10040, runs with)."""

    xy_p: float = 0.95
    """MPC_XY_P: horizontal position gain, 1/s."""
    z_p: float = 1.0
    """MPC_Z_P: vertical position gain, 1/s."""
    xy_vel_p: float = 1.8
    """MPC_XY_VEL_P_ACC: horizontal velocity P gain, 1/s."""
    xy_vel_i: float = 0.4
    """MPC_XY_VEL_I_ACC: horizontal velocity I gain, 1/s^2."""
    xy_vel_d: float = 0.2
    """MPC_XY_VEL_D_ACC: horizontal velocity D gain (on the measured acceleration), 1."""
    z_vel_p: float = 4.0
    """MPC_Z_VEL_P_ACC: vertical velocity P gain, 1/s."""
    z_vel_i: float = 2.0
    """MPC_Z_VEL_I_ACC: vertical velocity I gain, 1/s^2."""
    z_vel_d: float = 0.0
    """MPC_Z_VEL_D_ACC: vertical velocity D gain, 1."""
    xy_vel_max: float = 12.0
    """MPC_XY_VEL_MAX: horizontal velocity limit, m/s."""
    z_vel_max_up: float = 3.0
    """MPC_Z_VEL_MAX_UP: climb rate limit, m/s."""
    z_vel_max_dn: float = 1.5
    """MPC_Z_VEL_MAX_DN: descent rate limit, m/s."""
    attitude_tau_s: float = 0.25
    """Time constant of the thrust direction's first-order lag behind its setpoint, s: PX4's
    attitude loop, 1 / MC_ROLL_P (4 in PX4 SITL's SIH quadrotor); with SIH's drag this flies
    PX4 SITL's measured 3 m step (docs/mavlink.md, "fleet vehicle against PX4")."""

    def __post_init__(self) -> None:
        for name in (
            "xy_p", "z_p", "xy_vel_p", "z_vel_p", "xy_vel_max", "z_vel_max_up", "z_vel_max_dn",
        ):  # fmt: skip
            _check_positive(getattr(self, name), f"gains.{name}")
        for name in ("xy_vel_i", "xy_vel_d", "z_vel_i", "z_vel_d", "attitude_tau_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise VehicleConfigError(f"gains.{name}: must be a finite number >= 0, got {v!r}")

    def as_params(self) -> dict[str, float]:
        """The gains under their PX4 parameter names (attitude_tau_s has none)."""
        return {
            "MPC_XY_P": self.xy_p,
            "MPC_Z_P": self.z_p,
            "MPC_XY_VEL_P_ACC": self.xy_vel_p,
            "MPC_XY_VEL_I_ACC": self.xy_vel_i,
            "MPC_XY_VEL_D_ACC": self.xy_vel_d,
            "MPC_Z_VEL_P_ACC": self.z_vel_p,
            "MPC_Z_VEL_I_ACC": self.z_vel_i,
            "MPC_Z_VEL_D_ACC": self.z_vel_d,
            "MPC_XY_VEL_MAX": self.xy_vel_max,
            "MPC_Z_VEL_MAX_UP": self.z_vel_max_up,
            "MPC_Z_VEL_MAX_DN": self.z_vel_max_dn,
        }


def _constrain_xy(
    v0: tuple[float, float], v1: tuple[float, float], v_max: float
) -> tuple[float, float]:
    """PX4's ``ControlMath::constrainXY``: v0 + s v1 limited to v_max (m/s), v0 (the position
    term) kept first and the feed-forward v1 shortened (s in [0, 1]) before v0 is."""
    sx, sy = v0[0] + v1[0], v0[1] + v1[1]
    if math.hypot(sx, sy) <= v_max:
        return sx, sy
    n0 = math.hypot(*v0)
    if n0 >= v_max:
        return (v0[0] / n0 * v_max, v0[1] / n0 * v_max) if n0 > 0.0 else (0.0, 0.0)
    # largest s in [0, 1] with |v0 + s v1| = v_max: a s^2 + b s + c = 0
    a = v1[0] * v1[0] + v1[1] * v1[1]
    b = 2.0 * (v0[0] * v1[0] + v0[1] * v1[1])
    c = n0 * n0 - v_max * v_max
    s = (-b + math.sqrt(max(b * b - 4.0 * a * c, 0.0))) / (2.0 * a)
    return v0[0] + s * v1[0], v0[1] + s * v1[1]


class Px4Multirotor3D(Multirotor3D):
    """A multirotor flown by PX4's cascaded position controller (ENU, z up).

    The airframe is :class:`Multirotor3D`'s (a thrust-vectored point mass under gravity, thrust
    tilt at most max_tilt_rad, magnitude in [min_thrust_N, max_thrust_N]); the controller is
    PX4's ``PositionControl`` (``src/modules/mc_pos_control/PositionControl``), run at every
    substep:

    1. position: ``v_sp = v_ff + K_p (p_sp - p)`` (MPC_XY_P, MPC_Z_P); horizontally limited to
       MPC_XY_VEL_MAX keeping the position term first (``constrainXY``), vertically to
       MPC_Z_VEL_MAX_UP / MPC_Z_VEL_MAX_DN;
    2. velocity: ``a_sp = a_ff + K_v (v_sp - v) + I - K_d a`` (MPC_*_VEL_P/I/D_ACC; the D term on
       the measured acceleration ``a``), the integral limited vertically to +-g, with PX4's
       anti-windup (vertical: frozen while the thrust saturates; horizontal: tracking, gain
       2 / K_v);
    3. acceleration: the thrust's direction ``(a_x, a_y, g)`` normalised, its tilt limited, the
       collective thrust ``m (a_z + g) / cos(tilt)`` and at least min_thrust_N; the vertical
       thrust at most max_thrust_N, the horizontal at most what the maximum leaves (vertical
       first).

    The applied thrust has the setpoint's magnitude at once (motors) and its direction follows
    the setpoint's with a first-order lag of ``attitude_tau_s`` (attitude loop).  So a position
    step is flown at up to the velocity limit and the tilt limit, a position-only ramp lags by
    ``v / K_p`` (about 1.05 s at MPC_XY_P 0.95), and a feed-forward trajectory is followed to
    within what the attitude lag and the tilt limit allow.  The controller's integral travels in
    the state (:class:`CascadeState`).
    """

    def __init__(
        self,
        mass_kg: float,
        min_thrust_N: float,
        max_thrust_N: float,
        *,
        gains: Px4Gains | None = None,
        drag_N_per_mps: float = 0.0,
        gravity_mps2: float = STANDARD_GRAVITY_MPS2,
        max_tilt_rad: float = DEFAULT_MAX_TILT_RAD,
        max_substep_s: float = DEFAULT_MAX_SUBSTEP_S,
    ) -> None:
        """mass_kg: kg.  min_thrust_N, max_thrust_N: thrust limits, N, 0 <= min < m g < max.
        gains: PX4's controller parameters (default :class:`Px4Gains`, PX4's defaults).
        drag_N_per_mps: linear air drag on the body, -drag v, N/(m/s), >= 0 (PX4 SITL's SIH
        quadrotor has SIH_KDV 1.0 on its 1 kg); the controller does not know it (its integral
        and feedback make up for it, as PX4's do).
        gravity_mps2: m/s^2.  max_tilt_rad: MPC_TILTMAX_AIR, rad, in (0, pi/2).
        max_substep_s: s."""
        super().__init__(
            mass_kg,
            min_thrust_N,
            max_thrust_N,
            gravity_mps2=gravity_mps2,
            max_tilt_rad=max_tilt_rad,
            max_substep_s=max_substep_s,
        )
        self.gains = gains if gains is not None else Px4Gains()
        drag = float(drag_N_per_mps)
        if not (math.isfinite(drag) and drag >= 0.0):
            raise VehicleConfigError(f"drag_N_per_mps: must be a finite number >= 0, got {drag}")
        self.drag_N_per_mps = drag

    @_InstanceOrClassMethod
    def at_rest(cls, self: VehicleModel | None, position: Sequence[float]) -> VehicleState:  # noqa: N805
        """A vehicle at rest at position (m, ENU): hover thrust, an empty integral."""
        base = VehicleModel.__dict__["at_rest"].func(cls, self, position)
        return CascadeState(base.position, base.velocity, base.command)

    def reset_integral(self, state: VehicleState) -> VehicleState:
        """The state with the controller's integral emptied (PX4 does so while landed)."""
        return CascadeState(state.position, state.velocity, state.command)

    def _thrust_setpoint(
        self,
        p: list[float],
        v: list[float],
        acc: list[float],
        integral: list[float],
        p_sp: Sequence[float],
        v_ff: Sequence[float],
        a_ff: Sequence[float],
        h: float,
    ) -> list[float]:
        """One run of the controller: the thrust setpoint, N; updates integral (m/s^2) by h (s)."""
        k = self.gains
        m, g = self.mass_kg, self.gravity_mps2
        kp = (k.xy_p, k.xy_p, k.z_p)
        v_pos = [kp[i] * (p_sp[i] - p[i]) for i in range(3)]
        vx, vy = _constrain_xy((v_pos[0], v_pos[1]), (v_ff[0], v_ff[1]), k.xy_vel_max)
        vz = min(max(v_pos[2] + v_ff[2], -k.z_vel_max_dn), k.z_vel_max_up)
        e_v = [vx - v[0], vy - v[1], vz - v[2]]
        kv = (k.xy_vel_p, k.xy_vel_p, k.z_vel_p)
        kd = (k.xy_vel_d, k.xy_vel_d, k.z_vel_d)
        integral[2] = min(max(integral[2], -g), g)
        a_sp = [a_ff[i] + kv[i] * e_v[i] + integral[i] - kd[i] * acc[i] for i in range(3)]
        # acceleration -> thrust: direction from the horizontal demand and gravity, tilt-limited
        bx, by, bz = a_sp[0], a_sp[1], g
        hn = math.hypot(bx, by)
        if hn > bz * self._tan_tilt:
            s = bz * self._tan_tilt / hn
            bx, by = bx * s, by * s
        norm = math.sqrt(bx * bx + by * by + bz * bz)
        cos_tilt = bz / norm
        # at least the minimum along the tilt-limited direction (rotors cannot pull)
        collective = max(m * (a_sp[2] + g) / cos_tilt, self.min_thrust_N)
        t = [bx / norm * collective, by / norm * collective, bz / norm * collective]
        # vertical first, then what the maximum leaves for the horizontal
        tz_unsat = m * (a_sp[2] + g)
        t[2] = min(t[2], self.max_thrust_N)
        xy_max = math.sqrt(max(self.max_thrust_N**2 - t[2] ** 2, 0.0))
        txy = math.hypot(t[0], t[1])
        ux, uy = t[0], t[1]
        if txy > xy_max:
            s = xy_max / txy
            t[0], t[1] = t[0] * s, t[1] * s
        if (tz_unsat <= self.min_thrust_N and e_v[2] <= 0.0) or (
            tz_unsat >= self.max_thrust_N and e_v[2] >= 0.0
        ):
            e_v[2] = 0.0  # vertical anti-windup
        arw = 2.0 / k.xy_vel_p  # tracking anti-windup, on the acceleration the saturation took
        e_v[0] -= arw * (ux - t[0]) / m
        e_v[1] -= arw * (uy - t[1]) / m
        ki = (k.xy_vel_i, k.xy_vel_i, k.z_vel_i)
        for i in range(3):
            integral[i] += ki[i] * e_v[i] * h
        return t

    def step(self, state: VehicleState, setpoint: Setpoint, dt_s: float) -> VehicleState:
        """Advance the state by dt_s (s) under setpoint (m, m/s, m/s^2, each length 3, ENU)."""
        p_sp, v_sp, a_ff, dt = self._parse(state, setpoint, dt_s)
        steps = max(1, math.ceil(dt / self.max_substep_s - 1e-9))
        h = dt / steps
        m, g = self.mass_kg, self.gravity_mps2
        tau = self.gains.attitude_tau_s
        alpha = 1.0 - math.exp(-h / tau) if tau > 0.0 else 1.0
        p = list(state.position)
        v = list(state.velocity)
        cmd = list(state.command)
        if len(cmd) != 3 or cmd == [0.0, 0.0, 0.0]:
            cmd = [0.0, 0.0, m * g]
        integral = list(state.integral) if isinstance(state, CascadeState) else [0.0, 0.0, 0.0]
        for k in range(steps):
            t_k = k * h
            ps = [p_sp[i] + v_sp[i] * t_k + 0.5 * a_ff[i] * t_k * t_k for i in range(3)]
            vs = [v_sp[i] + a_ff[i] * t_k for i in range(3)]
            drag = self.drag_N_per_mps / m
            acc = [cmd[0] / m - drag * v[0], cmd[1] / m - drag * v[1], cmd[2] / m - g - drag * v[2]]
            t = self._thrust_setpoint(p, v, acc, integral, ps, vs, a_ff, h)
            mag = math.sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2])
            # the direction lags (attitude loop), the magnitude does not (motors)
            cn = math.sqrt(cmd[0] * cmd[0] + cmd[1] * cmd[1] + cmd[2] * cmd[2])
            d = [(1.0 - alpha) * cmd[i] / cn + alpha * t[i] / mag for i in range(3)]
            dn = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            cmd = [d[i] / dn * mag for i in range(3)]
            kd = self.drag_N_per_mps / m
            a = [cmd[0] / m - kd * v[0], cmd[1] / m - kd * v[1], cmd[2] / m - g - kd * v[2]]
            for i in range(3):
                p[i] += v[i] * h + 0.5 * a[i] * h * h
                v[i] += a[i] * h
        return CascadeState(tuple(p), tuple(v), tuple(cmd), tuple(integral))

    def step_columns(
        self,
        position: Columns,
        velocity: Columns,
        command: Columns,
        setpoint: tuple[Columns, Columns, Columns],
        dt_s: float,
    ) -> tuple[Columns, Columns, Columns]:
        """Refused: this model's state carries the velocity loop's integral, which columns of
        position, velocity and command do not hold (fly it one vehicle at a time, as
        ``fleet vehicle`` does)."""
        raise VehicleConfigError(
            "Px4Multirotor3D: step_columns cannot carry the velocity integral; step one vehicle "
            "at a time (fleet vehicle), or fly many agents with Multirotor3D"
        )

    def __repr__(self) -> str:
        return (
            f"Px4Multirotor3D(mass_kg={self.mass_kg}, min_thrust_N={self.min_thrust_N}, "
            f"max_thrust_N={self.max_thrust_N}, gains={self.gains})"
        )


def vehicle_model(
    dim: int,
    mass_kg: float,
    *,
    max_force_N: float | None = None,
    min_thrust_N: float | None = None,
    max_thrust_N: float | None = None,
) -> VehicleModel:
    """The vehicle model for a space dimension, with default gains.

    dim: 2 (:class:`PointMass2D`) or 3 (:class:`Multirotor3D`).
    mass_kg: mass, kg.
    max_force_N: 2-D force limit, N; default 2 g m (about 2 g of acceleration).
    min_thrust_N: 3-D minimum thrust, N; default 0.1 m g.
    max_thrust_N: 3-D maximum thrust, N; default 2 m g.
    Raises :class:`VehicleConfigError` naming the argument that is wrong.
    """
    m = _check_positive(mass_kg, "mass_kg")
    g = STANDARD_GRAVITY_MPS2
    if dim == 2:
        if min_thrust_N is not None or max_thrust_N is not None:
            raise VehicleConfigError(
                "min_thrust_N/max_thrust_N: only for dim 3; give max_force_N for a 2-D vehicle"
            )
        return PointMass2D(m, 2.0 * g * m if max_force_N is None else max_force_N)
    if dim == 3:
        if max_force_N is not None:
            raise VehicleConfigError(
                "max_force_N: only for dim 2; give min_thrust_N/max_thrust_N for a 3-D vehicle"
            )
        return Multirotor3D(
            m,
            0.1 * g * m if min_thrust_N is None else min_thrust_N,
            2.0 * g * m if max_thrust_N is None else max_thrust_N,
        )
    raise VehicleConfigError(f"dim: must be 2 or 3, got {dim!r}")
