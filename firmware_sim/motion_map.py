"""The motion map: one piecewise description of the whole swarm's motion.

Every agent's trajectory is x_i(t) = Q(t) X_i + D(t) (paper eqs. 1, 2).  The map does not store
Q and D directly: it stores the pose of the swarm's containment box at the ends of each phase
(centre, yaw, per-axis stretch) and a timing profile.  Interpolating these features, not leader
positions, keeps the stretch's eigenvalues between their end values, so the map never folds.

With reference centre Xbar and reference yaw psi0 (the start box), a pose (c, psi, S) means

    Q = R(psi) diag(S) R(psi0)^T,      D = c - Q Xbar,

i.e. Q = R U with the rotation R = R(psi - psi0) and the symmetric positive definite stretch
U = R(psi0) diag(S) R(psi0)^T.  3-D maps use the ENU frame (z up) and rotate about z only.

This module holds the value objects and their wire dictionary (what agents receive); the
evaluator in :mod:`firmware_sim.evaluator` gives them their meaning.  The dictionary's size
depends on the number of phases only, never on the number of agents.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

from firmware_sim.profiles import HERMITE5, PROFILES, Hermite5, TimingProfile

MAP_FORMAT = "continuum-fleet/motion-map"
"""The ``format`` tag of a map dictionary."""

MAP_FORMAT_VERSION = 1
"""The version of the layout a map without brake figures is written in (every build reads it)."""

MAP_FORMAT_VERSION_BRAKES = 2
"""The version of the layout a map with brake figures is written in: version 1 plus a per-phase
``brake_s2`` (see :attr:`Phase.brake_s2`).  A map is written in the lowest version that holds
it, so a map without brakes stays byte-identical to version 1; both versions are read, and a
version-1 map reads with every brake 0 (its stops fall back to finishing the phase)."""

MAP_FORMAT_VERSION_START = 3
"""The version of the layout a map that does not start at its reference pose is written in:
version 2 (every phase's ``brake_s2``) plus a top-level ``start``, the first pose (see
:attr:`MotionMap.start`).  A map that starts at the reference pose never uses it, so such maps
stay byte-identical to versions 1 and 2."""

MAP_FORMAT_VERSION_END = 4
"""The version of the layout a map that ends with a landing is written in: version 2 (every
phase's ``brake_s2``), an optional top-level ``start`` (as version 3), plus a top-level ``end``
(see :attr:`MotionMap.end`).  A map that holds at its end never uses it, so such maps stay
byte-identical to versions 1 to 3; a map of an earlier version reads as ``"hold"``."""

MAP_FORMAT_VERSION_BLEND = 5
"""The version of the layout a map that flies through its corners is written in: version 4's
layout (every phase's ``brake_s2``, an optional ``start``, and ``end``) where a phase may also
carry ``control`` (a curved phase's Bezier control poses, :attr:`Phase.control`) and a
``"hermite5"`` phase carries
``rates`` (:attr:`Phase.rates`).  Only maps that use either are written in it, so every earlier
map stays byte-identical to its own version."""

MAP_FORMAT_VERSIONS = (
    MAP_FORMAT_VERSION,
    MAP_FORMAT_VERSION_BRAKES,
    MAP_FORMAT_VERSION_START,
    MAP_FORMAT_VERSION_END,
    MAP_FORMAT_VERSION_BLEND,
)
"""Every version :meth:`MotionMap.from_dict` reads."""

MAP_ENDS = ("hold", "land")
"""What a map says happens after its last phase: the fleet holds its final pose, or each vehicle
lands from there with its own autopilot (the bridge sends MAV_CMD_NAV_LAND)."""

_CONTIGUITY_TOL_S = 1e-9

JOIN_TOL = 1e-9
"""How far the pose's rate of change may differ across a phase boundary (m/s for the centre,
rad/s for the yaw, 1/s for the scale, relative to max(1, the rate)): a map whose velocity jumps
at a boundary is refused (a jump is an infinite force)."""


class MapFormatError(ValueError):
    """A motion map (or its dictionary) is malformed; the message names the field."""


def _finite_tuple(values: Any, dim: int, what: str) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise MapFormatError(f"{what}: expected {dim} numbers, got {values!r}") from None
    if len(out) != dim:
        raise MapFormatError(f"{what}: expected {dim} numbers, got {len(out)}")
    if not all(math.isfinite(v) for v in out):
        raise MapFormatError(f"{what}: every value must be finite, got {out}")
    return out


@dataclass(frozen=True)
class BoxPose:
    """The containment box's pose at one instant, relative to the start box."""

    center: tuple[float, ...]
    """Box centre c, m, length dim (ENU in 3-D)."""
    yaw_rad: float
    """Box yaw psi about the up axis, rad (absolute, not relative to the start box)."""
    scale: tuple[float, ...]
    """Per-axis stretch S in the box's own axes, relative to the start box, 1, length dim, > 0."""

    def validate(self, dim: int, what: str) -> None:
        """Raise :class:`MapFormatError` unless the pose is finite, of dimension dim, unfolded."""
        _finite_tuple(self.center, dim, f"{what}.center")
        _finite_tuple(self.scale, dim, f"{what}.scale")
        if not math.isfinite(self.yaw_rad):
            raise MapFormatError(f"{what}.yaw_rad must be finite, got {self.yaw_rad}")
        if min(self.scale) <= 0.0:
            raise MapFormatError(
                f"{what}.scale must be > 0 on every axis (a zero or negative scale folds the "
                f"swarm), got {self.scale}"
            )

    def to_dict(self) -> dict[str, Any]:
        """Wire form: ``{"center": [...], "yaw_rad": ..., "scale": [...]}``."""
        return {"center": list(self.center), "yaw_rad": self.yaw_rad, "scale": list(self.scale)}

    @classmethod
    def from_dict(cls, data: Any, dim: int, what: str) -> BoxPose:
        """Parse the wire form; raises :class:`MapFormatError` naming ``what`` on bad input."""
        if not isinstance(data, dict) or set(data) != {"center", "yaw_rad", "scale"}:
            raise MapFormatError(f"{what}: expected an object with center, yaw_rad and scale")
        yaw = data["yaw_rad"]
        if isinstance(yaw, bool) or not isinstance(yaw, int | float):
            raise MapFormatError(f"{what}.yaw_rad: expected a number, got {yaw!r}")
        pose = cls(
            center=_finite_tuple(data["center"], dim, f"{what}.center"),
            yaw_rad=float(yaw),
            scale=_finite_tuple(data["scale"], dim, f"{what}.scale"),
        )
        pose.validate(dim, what)
        return pose


@dataclass(frozen=True)
class Phase:
    """One piece of the map: the box moves from ``start`` to ``end`` through a profile."""

    t0_s: float
    """Phase start, s, relative to the map's start time."""
    duration_s: float
    """Phase duration T, s, > 0."""
    profile: str
    """Timing profile name, a key of :data:`firmware_sim.profiles.PROFILES`."""
    start: BoxPose
    """Box pose at t0_s."""
    end: BoxPose
    """Box pose at t0_s + duration_s."""
    brake_s2: float = 0.0
    """beta, the largest certified path deceleration of a stop in this phase, 1/s^2, >= 0.

    A stop from inside the phase slows the path parameter s to rest with |d2s/dt2| <= beta
    (:mod:`firmware_sim.stop`); the stop certificate (:mod:`service.stop_certificate`) proves
    the actuator limits for every such stop.  0: no brake certified, a stop finishes the phase
    (and, where the phase ends moving, flies on to the map's next rest).
    """
    control: tuple[BoxPose, BoxPose, BoxPose] | None = None
    """None: the pose moves on the straight line from ``start`` to ``end`` (in centre, yaw and
    scale).  Three poses (P1, P2, P3): the pose follows the quartic Bezier curve with control
    poses P0 = start, P1, P2, P3, P4 = end, feature by feature,

        pose(s) = sum_j C(4, j) s^j (1 - s)^(4 - j) P_j,

    a convex combination of the five (so every scale stays between their smallest and largest,
    and with every control scale > 0 the swarm never folds).  A blended route's corners are
    such curves (:mod:`service.blending`): tangent to the legs at both ends, with no curvature
    there (map version 5)."""
    rates: tuple[float, float, float, float] | None = None
    """For the ``"hermite5"`` profile only: (s'(0), s''(0), s'(1), s''(1)), the progress's
    derivatives in tau at both ends, dimensionless (:class:`firmware_sim.profiles.Hermite5`);
    None for a named profile (rest at both ends)."""
    _timing: TimingProfile | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.profile == HERMITE5 and self.rates is not None:
            try:
                rates = tuple(float(r) for r in self.rates)
            except (TypeError, ValueError):
                return  # the map's validation names the field
            if len(rates) == 4 and all(math.isfinite(r) for r in rates):
                object.__setattr__(self, "_timing", Hermite5(rates))

    @property
    def t1_s(self) -> float:
        """Phase end, s."""
        return self.t0_s + self.duration_s

    @property
    def timing(self) -> TimingProfile:
        """The profile object: the one named by :attr:`profile`, or this phase's own
        :class:`~firmware_sim.profiles.Hermite5`."""
        if self._timing is not None:
            return self._timing
        return PROFILES[self.profile]

    @property
    def end_rates(self) -> tuple[float, float]:
        """(s'(0), s'(1)): the progress's rate in tau at the phase's start and end, 1."""
        if self.rates is None:
            return 0.0, 0.0
        return self.rates[0], self.rates[2]

    def pose(self, s: float) -> BoxPose:
        """The box pose at progress s, 1, in [0, 1] (the straight line, or the curve)."""
        a, b, n = pose_features(self.start), pose_features(self.end), len(self.start.center)
        if self.control is None:
            f = [x + s * (y - x) for x, y in zip(a, b, strict=True)]
        else:
            f = [
                c0 + s * (c1 + s * (c2 + s * (c3 + s * c4)))
                for c0, c1, c2, c3, c4 in zip(*_power(self), strict=True)
            ]
        return BoxPose(center=tuple(f[:n]), yaw_rad=f[n], scale=tuple(f[n + 1 :]))

    def pose_rate(self, at_end: bool) -> tuple[float, ...]:
        """The pose's rate of change at the phase's start (or end): (centre m/s..., yaw rad/s,
        scale 1/s...), flattened, length 2 dim + 1."""
        if self.control is None:
            d = [
                y - x
                for x, y in zip(pose_features(self.start), pose_features(self.end), strict=True)
            ]
        elif at_end:
            d = [
                4.0 * (y - x)
                for x, y in zip(
                    pose_features(self.control[2]), pose_features(self.end), strict=True
                )
            ]
        else:
            d = [
                4.0 * (y - x)
                for x, y in zip(
                    pose_features(self.start), pose_features(self.control[0]), strict=True
                )
            ]
        rate = self.end_rates[1 if at_end else 0] / self.duration_s
        return tuple(rate * x for x in d)

    def to_dict(self, brakes: bool = False) -> dict[str, Any]:
        """Wire form of the phase; ``brakes``: include ``brake_s2`` (the version-2 layout).
        ``control`` and ``rates`` are written when set (the version-5 layout)."""
        out: dict[str, Any] = {
            "t0_s": self.t0_s,
            "duration_s": self.duration_s,
            "profile": self.profile,
            "from": self.start.to_dict(),
            "to": self.end.to_dict(),
        }
        if self.control is not None:
            out["control"] = [p.to_dict() for p in self.control]
        if self.rates is not None:
            out["rates"] = list(self.rates)
        if brakes:
            out["brake_s2"] = self.brake_s2
        return out


def pose_features(p: BoxPose) -> tuple[float, ...]:
    """A pose's features flattened: (centre m..., yaw rad, scale 1...), length 2 dim + 1."""
    return (*p.center, p.yaw_rad, *p.scale)


def _power(ph: Phase) -> tuple[tuple[float, ...], ...]:
    """A curved phase's power-basis coefficients c0..c4 per flattened feature (each a tuple of
    length 2 dim + 1): pose(s) = c0 + c1 s + c2 s^2 + c3 s^3 + c4 s^4."""
    assert ph.control is not None
    P = [pose_features(ph.start), *(pose_features(q) for q in ph.control), pose_features(ph.end)]
    cols = list(zip(*P, strict=True))
    return (
        tuple(p0 for p0, _, _, _, _ in cols),
        tuple(4.0 * (p1 - p0) for p0, p1, _, _, _ in cols),
        tuple(6.0 * (p2 - 2.0 * p1 + p0) for p0, p1, p2, _, _ in cols),
        tuple(4.0 * (p3 - 3.0 * p2 + 3.0 * p1 - p0) for p0, p1, p2, p3, _ in cols),
        tuple(p4 - 4.0 * p3 + 6.0 * p2 - 4.0 * p1 + p0 for p0, p1, p2, p3, p4 in cols),
    )


@dataclass(frozen=True)
class MotionMap:
    """A whole plan's map: reference box and contiguous phases starting at t = 0.

    Agents evaluate it with :func:`firmware_sim.evaluator.evaluate`; before t = 0 they hold the
    first pose (``phases[0].from``), after the last phase they hold the final pose.

    Two rules for the first pose: by default (``start`` None) it is the reference pose (the
    reference centre and yaw, scale 1), as for every map of a first mission.  A map that starts
    where an earlier map left the fleet (a chained mission, or a resume from a stop) gives that
    pose explicitly as ``start``: the reference box (in which the agents' X_i are given) stays the
    first mission's, the first pose is any valid pose, any scale.
    """

    dim: int
    """Space dimension n, 2 or 3."""
    reference_center: tuple[float, ...]
    """Xbar: the start box's centre, m, length dim."""
    reference_yaw_rad: float
    """psi0: the start box's yaw, rad."""
    phases: tuple[Phase, ...]
    """The phases in time order; phase k starts where phase k-1 ends."""
    start: BoxPose | None = None
    """The first pose when it is not the reference pose (then ``phases[0].from`` equals it
    exactly, and the map is written as version 3); None: the map starts at the reference pose."""
    end: str = "hold"
    """What happens after the last phase (:data:`MAP_ENDS`): ``"hold"`` the final pose, or
    ``"land"``: the plan's last phase is a certified descent to just above the ground, and each
    vehicle's autopilot lands from there (the map is then written as version 4)."""
    _starts: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _packed: tuple[tuple[Any, ...], ...] = field(init=False, repr=False, compare=False)
    _ref: tuple[Any, ...] = field(init=False, repr=False, compare=False)
    _seg: tuple[tuple[int, float, float], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.dim not in (2, 3):
            raise MapFormatError(f"dim must be 2 or 3, got {self.dim!r}")
        _finite_tuple(self.reference_center, self.dim, "reference.center")
        if not math.isfinite(self.reference_yaw_rad):
            raise MapFormatError("reference.yaw_rad must be finite")
        if not self.phases:
            raise MapFormatError("phases: a map needs at least one phase")
        if not isinstance(self.end, str) or self.end not in MAP_ENDS:
            raise MapFormatError(f"end must be one of {list(MAP_ENDS)}, got {self.end!r}")
        t_expected = 0.0
        for k, ph in enumerate(self.phases):
            what = f"phases[{k}]"
            _check_timing(ph, what)
            if not (math.isfinite(ph.duration_s) and ph.duration_s > 0.0):
                raise MapFormatError(f"{what}.duration_s must be finite and > 0")
            if not math.isfinite(ph.t0_s) or abs(ph.t0_s - t_expected) > _CONTIGUITY_TOL_S * max(
                1.0, t_expected
            ):
                raise MapFormatError(
                    f"{what}.t0_s is {ph.t0_s}, expected {t_expected} (phases must be contiguous)"
                )
            ph.start.validate(self.dim, f"{what}.from")
            ph.end.validate(self.dim, f"{what}.to")
            if ph.control is not None:
                if (
                    not isinstance(ph.control, tuple)
                    or len(ph.control) != 3
                    or not all(isinstance(q, BoxPose) for q in ph.control)
                ):
                    raise MapFormatError(f"{what}.control must be 3 box poses or None")
                for j, q in enumerate(ph.control):
                    q.validate(self.dim, f"{what}.control[{j}]")
            if k > 0 and ph.start != self.phases[k - 1].end:
                raise MapFormatError(f"{what}.from must equal phases[{k - 1}].to")
            if k > 0:
                _check_join(self.phases[k - 1], ph, k)
            if (
                isinstance(ph.brake_s2, bool)
                or not isinstance(ph.brake_s2, int | float)
                or not (math.isfinite(ph.brake_s2) and ph.brake_s2 >= 0.0)
            ):
                raise MapFormatError(
                    f"{what}.brake_s2 must be a finite number >= 0 (0: no brake certified), "
                    f"got {ph.brake_s2!r}"
                )
            t_expected = ph.t1_s
        if self.phases[0].end_rates[0] != 0.0:
            raise MapFormatError(
                "phases[0].rates: a map starts at rest (s'(0) = 0); the fleet holds its first "
                "pose before t = 0"
            )
        if self.phases[-1].end_rates[1] != 0.0:
            raise MapFormatError(
                f"phases[{len(self.phases) - 1}].rates: a map ends at rest (s'(1) = 0); the "
                "fleet holds its final pose after the end"
            )
        first = self.phases[0].start
        if self.start is not None:
            if not isinstance(self.start, BoxPose):
                raise MapFormatError(f"start must be a BoxPose or None, got {self.start!r}")
            self.start.validate(self.dim, "start")
            if first != self.start:
                raise MapFormatError(
                    "phases[0].from must equal start (the map's first pose) exactly"
                )
        elif (
            max(abs(a - b) for a, b in zip(first.center, self.reference_center, strict=True))
            > 1e-12
            or abs(first.yaw_rad - self.reference_yaw_rad) > 1e-12
            or max(abs(s - 1.0) for s in first.scale) > 1e-12
        ):
            raise MapFormatError(
                "phases[0].from must be the reference pose (scale 1), or the map must give its "
                "first pose as start (map version 3)"
            )
        object.__setattr__(self, "_starts", tuple(ph.t0_s for ph in self.phases))
        object.__setattr__(self, "_seg", _segments(self.phases))
        object.__setattr__(self, "_packed", tuple(_pack(ph) for ph in self.phases))
        object.__setattr__(
            self,
            "_ref",
            (
                self.reference_center,
                math.cos(self.reference_yaw_rad),
                math.sin(self.reference_yaw_rad),
            ),
        )

    @property
    def duration_s(self) -> float:
        """Total duration, s."""
        return self.phases[-1].t1_s

    @property
    def initial_pose(self) -> BoxPose:
        """The box pose held before t = 0 (``phases[0].from``)."""
        return self.phases[0].start

    @property
    def final_pose(self) -> BoxPose:
        """The box pose held after the last phase."""
        return self.phases[-1].end

    def with_brakes(self, brakes: tuple[float, ...] | list[float]) -> MotionMap:
        """The same map with each phase's brake rate (1/s^2, one per phase) replaced."""
        if len(brakes) != len(self.phases):
            raise MapFormatError(
                f"brakes: expected one rate per phase ({len(self.phases)}), got {len(brakes)}"
            )
        phases = tuple(
            replace(ph, brake_s2=float(b)) for ph, b in zip(self.phases, brakes, strict=True)
        )
        return MotionMap(
            self.dim,
            self.reference_center,
            self.reference_yaw_rad,
            phases,
            start=self.start,
            end=self.end,
        )

    @property
    def blended(self) -> bool:
        """Whether a phase has ``control`` or ``rates`` (the map is then written as version 5)."""
        return any(ph.control is not None or ph.rates is not None for ph in self.phases)

    def segment(self, k: int) -> tuple[int, float, float]:
        """Where phase k sits in its brake segment, a run of straight phases joined in motion
        (a blended map's legs): (the segment's first phase, sigma0, L), so that
        sigma = sigma0 + L s runs through the segment with a continuous rate and tangent
        (L_j+1 / L_j = (s'_j(1) / T_j) / (s'_j+1(0) / T_j+1)).  sigma0 = 0 and L = 1 for a
        segment's first phase, for a curved phase, and for every phase of a map that rests
        between its phases."""
        return self._seg[k]

    def segment_end(self, k: int) -> int:
        """The last phase of phase k's brake segment."""
        first = self._seg[k][0]
        j = k
        while j + 1 < len(self.phases) and self._seg[j + 1][0] == first:
            j += 1
        return j

    def segment_brake_s2(self, k: int) -> float:
        """beta of phase k's brake segment in sigma units, 1/s^2: min over its phases of
        brake_s2 L (0 when any phase has none: then every stop in the segment finishes)."""
        first = self._seg[k][0]
        return min(
            self.phases[j].brake_s2 * self._seg[j][2] for j in range(first, self.segment_end(k) + 1)
        )

    def rest_after(self, k: int) -> int:
        """The index of the first phase, k or later, that ends at rest (s'(1) = 0), 1."""
        for j in range(k, len(self.phases)):
            if self.phases[j].end_rates[1] == 0.0:
                return j
        return len(self.phases) - 1

    @property
    def has_brakes(self) -> bool:
        """Whether any phase has a certified brake (the map is then written as version 2)."""
        return any(ph.brake_s2 > 0.0 for ph in self.phases)

    def to_dict(self) -> dict[str, Any]:
        """The wire dictionary agents receive (JSON-serialisable, independent of N).

        Version 1 when no phase has a brake (byte-identical to maps before brakes existed),
        version 2 with every phase's ``brake_s2`` otherwise; version 3 (version 2 plus
        ``start``, the first pose) only for a map with an explicit :attr:`start`; version 4
        (version 2, ``start`` when there is one, and ``end``) only for a map that lands.
        """
        if self.blended:
            version, brakes = MAP_FORMAT_VERSION_BLEND, True
        elif self.end != "hold":
            version, brakes = MAP_FORMAT_VERSION_END, True
        elif self.start is not None:
            version, brakes = MAP_FORMAT_VERSION_START, True
        else:
            brakes = self.has_brakes
            version = MAP_FORMAT_VERSION_BRAKES if brakes else MAP_FORMAT_VERSION
        out: dict[str, Any] = {
            "format": MAP_FORMAT,
            "version": version,
            "dim": self.dim,
            "reference": {
                "center": list(self.reference_center),
                "yaw_rad": self.reference_yaw_rad,
            },
        }
        if self.start is not None:
            out["start"] = self.start.to_dict()
        if version in (MAP_FORMAT_VERSION_END, MAP_FORMAT_VERSION_BLEND):
            out["end"] = self.end
        out["phases"] = [ph.to_dict(brakes) for ph in self.phases]
        return out

    @classmethod
    def from_dict(cls, data: Any) -> MotionMap:
        """Parse :meth:`to_dict`'s output; raises :class:`MapFormatError` on any defect."""
        if not isinstance(data, dict):
            raise MapFormatError("a motion map must be a JSON object")
        if data.get("format") != MAP_FORMAT:
            raise MapFormatError(f"format must be {MAP_FORMAT!r}, got {data.get('format')!r}")
        version = data.get("version")
        if isinstance(version, bool) or version not in MAP_FORMAT_VERSIONS:
            raise MapFormatError(
                f"version {version!r} is not supported (this build reads "
                f"{', '.join(map(str, MAP_FORMAT_VERSIONS))})"
            )
        known = {"format", "version", "dim", "reference", "phases"}
        if version == MAP_FORMAT_VERSION_START:
            known.add("start")
            if "start" not in data:
                raise MapFormatError("start: a version-3 map gives its first pose as start")
        if version in (MAP_FORMAT_VERSION_END, MAP_FORMAT_VERSION_BLEND):
            known.update(("start", "end"))
            if "end" not in data:
                raise MapFormatError(f"end: a version-{version} map says what happens at its end")
        extra = set(data) - known
        if extra:
            raise MapFormatError(
                f"unknown keys in motion map: {sorted(extra)} (map version {version}; only "
                "version 3 has start (and versions 4 and 5, the only ones with end))"
            )
        end = data.get("end", "hold")
        if not isinstance(end, str) or end not in MAP_ENDS:
            raise MapFormatError(f"end must be one of {list(MAP_ENDS)}, got {end!r}")
        dim = data.get("dim")
        if dim not in (2, 3) or isinstance(dim, bool):
            raise MapFormatError(f"dim must be 2 or 3, got {dim!r}")
        ref = data.get("reference")
        if not isinstance(ref, dict) or set(ref) != {"center", "yaw_rad"}:
            raise MapFormatError("reference: expected an object with center and yaw_rad")
        raw_phases = data.get("phases")
        if not isinstance(raw_phases, list):
            raise MapFormatError("phases: expected a list")
        phases = []
        for k, raw in enumerate(raw_phases):
            what = f"phases[{k}]"
            keys = {"t0_s", "duration_s", "profile", "from", "to"}
            if version != MAP_FORMAT_VERSION:
                keys.add("brake_s2")
            optional: set[str] = set()
            if version == MAP_FORMAT_VERSION_BLEND and isinstance(raw, dict):
                optional = {"control", "rates"} & set(raw)
            if not isinstance(raw, dict) or set(raw) != keys | optional:
                raise MapFormatError(
                    f"{what}: expected an object with keys {sorted(keys)} (map version {version}"
                    + (", and optionally control and rates)" if version == 5 else ")")
                )
            rates = None
            if "rates" in raw:
                rr = raw["rates"]
                if not isinstance(rr, list) or any(
                    isinstance(x, bool) or not isinstance(x, int | float) for x in rr
                ):
                    raise MapFormatError(f"{what}.rates: expected a list of 4 numbers")
                rates = _finite_tuple(rr, 4, f"{what}.rates")
            numbers = (
                ("t0_s", "duration_s", "brake_s2") if "brake_s2" in keys else ("t0_s", "duration_s")
            )
            for key in numbers:
                if isinstance(raw[key], bool) or not isinstance(raw[key], int | float):
                    raise MapFormatError(f"{what}.{key}: expected a number")
            if not isinstance(raw["profile"], str):
                raise MapFormatError(f"{what}.profile: expected a string")
            phases.append(
                Phase(
                    t0_s=float(raw["t0_s"]),
                    duration_s=float(raw["duration_s"]),
                    profile=raw["profile"],
                    start=BoxPose.from_dict(raw["from"], dim, f"{what}.from"),
                    end=BoxPose.from_dict(raw["to"], dim, f"{what}.to"),
                    brake_s2=float(raw.get("brake_s2", 0.0)),
                    control=_controls(raw, dim, what),
                    rates=rates,  # type: ignore[arg-type]
                )
            )
        yaw = ref["yaw_rad"]
        if isinstance(yaw, bool) or not isinstance(yaw, int | float):
            raise MapFormatError("reference.yaw_rad: expected a number")
        start = None
        if "start" in data:
            start = BoxPose.from_dict(data["start"], dim, "start")
        return cls(
            dim=dim,
            reference_center=_finite_tuple(ref["center"], dim, "reference.center"),
            reference_yaw_rad=float(yaw),
            phases=tuple(phases),
            start=start,
            end=end,
        )


def _controls(raw: dict[str, Any], dim: int, what: str) -> tuple[BoxPose, BoxPose, BoxPose] | None:
    """A phase's ``control`` poses from its wire form, or None."""
    if "control" not in raw:
        return None
    c = raw["control"]
    if not isinstance(c, list) or len(c) != 3:
        raise MapFormatError(f"{what}.control: expected a list of 3 box poses")
    p1, p2, p3 = (BoxPose.from_dict(q, dim, f"{what}.control[{j}]") for j, q in enumerate(c))
    return (p1, p2, p3)


def _segments(phases: tuple[Phase, ...]) -> tuple[tuple[int, float, float], ...]:
    """(first phase of its segment, sigma0, L) per phase (:meth:`MotionMap.segment`)."""
    out: list[tuple[int, float, float]] = []
    for k, ph in enumerate(phases):
        before = phases[k - 1] if k else None
        # a segment is a run of straight phases joined in motion: a brake runs through it in
        # sigma; a curved phase is one of its own (a brake entering a curve faster than the
        # plan flies it could need more than the limits: it must stop within the curve)
        if (
            before is None
            or before.end_rates[1] <= 0.0
            or before.control is not None
            or ph.control is not None
        ):
            out.append((k, 0.0, 1.0))
            continue
        first, s0, L = out[-1]
        rate_before = before.end_rates[1] / before.duration_s
        rate_after = ph.end_rates[0] / ph.duration_s
        out.append((first, s0 + L, L * rate_before / rate_after))
    return tuple(out)


def _check_timing(ph: Phase, what: str) -> None:
    """Raise :class:`MapFormatError` unless the phase's profile and rates are valid."""
    if ph.profile == HERMITE5:
        if ph.rates is None or ph._timing is None:
            raise MapFormatError(
                f"{what}.rates: a {HERMITE5!r} phase needs 4 finite rates (s'(0), s''(0), "
                f"s'(1), s''(1)), got {ph.rates!r}"
            )
        if not ph._timing.monotone:  # type: ignore[attr-defined]
            raise MapFormatError(
                f"{what}.rates: the progress would run backwards within the phase (s' < 0 is "
                f"not excluded for rates {ph.rates}); lengthen or shorten the phase"
            )
        if ph.rates[0] < 0.0 or ph.rates[2] < 0.0:
            raise MapFormatError(f"{what}.rates: s'(0) and s'(1) must be >= 0, got {ph.rates}")
        return
    if ph.profile not in PROFILES:
        raise MapFormatError(
            f"{what}.profile: unknown profile {ph.profile!r}; known: "
            f"{sorted([*PROFILES, HERMITE5])}"
        )
    if ph.rates is not None:
        raise MapFormatError(
            f"{what}.rates: only a {HERMITE5!r} phase has rates ({ph.profile!r} starts and "
            "ends at rest)"
        )


def _check_join(before: Phase, after: Phase, k: int) -> None:
    """Raise :class:`MapFormatError` unless the pose's rate is continuous into phase k, and
    the progress either rests on both sides of the boundary or moves on both."""
    if (before.end_rates[1] > 0.0) != (after.end_rates[0] > 0.0):
        raise MapFormatError(
            f"phases[{k}]: the progress rests on one side of its start and moves on the other "
            f"(s'(1) = {before.end_rates[1]} before, s'(0) = {after.end_rates[0]} after): "
            "both must be 0 or both > 0"
        )
    va, vb = before.pose_rate(at_end=True), after.pose_rate(at_end=False)
    for x, y in zip(va, vb, strict=True):
        if not abs(x - y) <= JOIN_TOL * max(1.0, abs(x), abs(y)):
            raise MapFormatError(
                f"phases[{k}]: the pose's rate jumps at its start ({list(va)} at the end of "
                f"phases[{k - 1}], {list(vb)} at the start of phases[{k}]); a velocity step is "
                "an infinite force: match the phases' rates"
            )


def _pack(ph: Phase) -> tuple[Any, ...]:
    """Per-phase constants for the scalar evaluator: plain floats, no lookups per call.

    A straight phase packs 9 values; a curved one 5 (its power-basis coefficients, and per
    feature those with its derivatives')."""
    a, b = ph.start, ph.end
    if ph.control is not None:
        c = _power(ph)
        rows = tuple(
            (a0, a1, a2, a3, a4, 2.0 * a2, 3.0 * a3, 4.0 * a4, 6.0 * a3, 12.0 * a4)
            for a0, a1, a2, a3, a4 in zip(*c, strict=True)
        )
        return (ph.t0_s, ph.duration_s, ph.timing.derivatives, c, rows)
    return (
        ph.t0_s,
        ph.duration_s,
        ph.timing.derivatives,
        a.center,
        tuple(cb - ca for ca, cb in zip(a.center, b.center, strict=True)),
        a.yaw_rad,
        b.yaw_rad - a.yaw_rad,
        a.scale,
        tuple(sb - sa for sa, sb in zip(a.scale, b.scale, strict=True)),
    )
