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

Vector = tuple[float, ...]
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

    def _command(self, u: list[float]) -> list[float]:
        """Applied command, N, from the desired acceleration u (m/s^2, gravity excluded)."""
        raise NotImplementedError

    def _integrate(self, state: VehicleState, setpoint: Setpoint, dt_s: float) -> VehicleState:
        p_sp, v_sp, a_ff, dt = self._parse(state, setpoint, dt_s)
        n = self.dim
        steps = max(1, math.ceil(dt / self.max_substep_s - 1e-9))
        h = dt / steps
        p = list(state.position)
        v = list(state.velocity)
        m = self.mass_kg
        kp, kd = self.kp, self.kd
        g = self.gravity_mps2
        cmd = list(state.command)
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
        return VehicleState(position=tuple(p), velocity=tuple(v), command=tuple(cmd))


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

    def _command(self, u: list[float]) -> list[float]:
        f = [self.mass_kg * x for x in u]
        mag = math.hypot(*f)
        if mag > self.max_force_N:
            s = self.max_force_N / mag
            f = [x * s for x in f]
        return f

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

    def _command(self, u: list[float]) -> list[float]:
        m = self.mass_kg
        tx, ty, tz = m * u[0], m * u[1], m * (u[2] + self.gravity_mps2)
        if tz <= 0.0:
            return [0.0, 0.0, self.min_thrust_N] if self.min_thrust_N > 0.0 else [0.0, 0.0, 0.0]
        h = math.hypot(tx, ty)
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
