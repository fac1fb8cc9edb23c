"""Pure builders and parsers of every MAVLink 2 message the fleet sends or receives.

Nothing here touches a socket or reads a clock: builders take plain values (times as arguments)
and return pymavlink message objects; :func:`encode` turns one into wire bytes under a
:class:`LinkHeader` (system, component, sequence number); :func:`decode` turns bytes back into
messages; the ``parse_*`` functions turn received messages into frozen value objects and refuse
malformed ones with a :class:`PacketError` that names the field.  The link loops
(:mod:`firmware_sim.mavlink.vehicle`, :mod:`firmware_sim.mavlink.offboard`) only move bytes.

Dialect: ``common``, MAVLink 2 (``pymavlink.dialects.v20.common``).  Units follow each message's
definition; every builder's docstring states them.  Local positions are NED here: the frame
conversions live in :mod:`firmware_sim.mavlink.frames`.

``tests/firmware_sim/mavlink/test_mavlink_packets.py`` compares each builder's bytes with the
golden files in ``tests/firmware_sim/mavlink/golden/``.
"""

from __future__ import annotations

import math
import os
import struct
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import common as mav


class Message(Protocol):
    """A pymavlink message object (the builders' result, :func:`decode`'s items).

    The one typed boundary to pymavlink, which ships no type information (no ``py.typed``): the
    methods every ``MAVLink_message`` has are typed as pymavlink 2.4 defines them; a message's
    own fields (``msg.param1``, ``msg.type_mask`` ...) differ per message type and are generated
    at runtime, so they read as ``Any`` through ``__getattr__``.  The ``parse_*`` functions are
    where those fields get checked and turned into typed value objects.
    """

    def get_type(self) -> str:
        """The message name, e.g. ``"HEARTBEAT"`` (``"BAD_DATA"`` for unparsable bytes)."""
        ...

    def get_srcSystem(self) -> int:
        """Sender system id from the received header, 0..255."""
        ...

    def get_srcComponent(self) -> int:
        """Sender component id from the received header, 0..255."""
        ...

    def get_seq(self) -> int:
        """Sequence number from the received header, 0..255."""
        ...

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        """Wire bytes under the header state of the ``mav.MAVLink`` packer ``mav``."""
        ...

    def __getattr__(self, name: str) -> Any:
        """A message field by name (its type is the message definition's, unknown here)."""
        ...


Vector3 = tuple[float, float, float]

# -- PX4 conventions ----------------------------------------------------------------------------

PX4_MAIN_MODE_POSCTL = 3
PX4_MAIN_MODE_AUTO = 4
PX4_MAIN_MODE_OFFBOARD = 6
PX4_SUB_MODE_AUTO_LOITER = 3

FORCE_DISARM_MAGIC = 21196.0
"""param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces a disarm in the air (PX4, ArduPilot)."""


@dataclass(frozen=True)
class Px4Mode:
    """A PX4 flight mode as carried in HEARTBEAT.custom_mode."""

    main: int
    """PX4 main mode (``PX4_CUSTOM_MAIN_MODE``), 0..255."""
    sub: int = 0
    """PX4 sub mode (``PX4_CUSTOM_SUB_MODE_AUTO``), 0..255."""

    @property
    def custom_mode(self) -> int:
        """The HEARTBEAT custom_mode word: ``main << 16 | sub << 24``."""
        return (self.main & 0xFF) << 16 | (self.sub & 0xFF) << 24

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> Px4Mode:
        """Inverse of :attr:`custom_mode`."""
        return cls(main=(custom_mode >> 16) & 0xFF, sub=(custom_mode >> 24) & 0xFF)

    @property
    def name(self) -> str:
        """A readable name: ``OFFBOARD``, ``HOLD``, ``POSCTL`` or ``main=M sub=S``."""
        return _MODE_NAMES.get((self.main, self.sub), f"main={self.main} sub={self.sub}")


OFFBOARD = Px4Mode(PX4_MAIN_MODE_OFFBOARD, 0)
"""PX4's OFFBOARD mode."""
HOLD = Px4Mode(PX4_MAIN_MODE_AUTO, PX4_SUB_MODE_AUTO_LOITER)
"""PX4's HOLD mode (AUTO.LOITER)."""
POSCTL = Px4Mode(PX4_MAIN_MODE_POSCTL, 0)
"""PX4's POSITION mode."""

_MODE_NAMES = {(6, 0): "OFFBOARD", (4, 3): "HOLD", (3, 0): "POSCTL"}

# SET_POSITION_TARGET_LOCAL_NED.type_mask bits (POSITION_TARGET_TYPEMASK)
IGNORE_POSITION = 0b000000111
IGNORE_VELOCITY = 0b000111000
IGNORE_ACCELERATION = 0b111000000
FORCE_SETPOINT = 1 << 9
IGNORE_YAW = 1 << 10
IGNORE_YAW_RATE = 1 << 11
TYPE_MASK_PVA = IGNORE_YAW | IGNORE_YAW_RATE
"""Position, velocity and acceleration feed-forward used, yaw and yaw rate ignored: 3072."""

SYS_STATUS_SENSORS = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mav.MAV_SYS_STATUS_SENSOR_GPS
    | mav.MAV_SYS_STATUS_PREARM_CHECK
)
"""Sensors present, enabled and healthy in SYS_STATUS, pre-arm check bit included (MAVSDK reads
``is_armable`` from it)."""

AUTOPILOT_CAPABILITIES = (
    mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
)
"""AUTOPILOT_VERSION.capabilities of the simulated vehicle."""

SIM_FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255
"""flight_sw_version reported by the simulator: 1.15.0, release type 255 (official release)."""


class PacketError(ValueError):
    """A packet is malformed, of the wrong type, or carries a value we refuse; names the field."""


# -- encoding and decoding ----------------------------------------------------------------------


@dataclass(frozen=True)
class LinkHeader:
    """The sender's part of a MAVLink 2 header."""

    system_id: int
    """Sender system id, 1..255."""
    component_id: int
    """Sender component id, 0..255 (1 = autopilot)."""
    seq: int = 0
    """Packet sequence number, 0..255."""


_PACKERS = threading.local()


def _packer() -> mav.MAVLink:
    p = getattr(_PACKERS, "p", None)
    if p is None:
        p = mav.MAVLink(None)
        _PACKERS.p = p
    return p


def encode(msg: Message, header: LinkHeader) -> bytes:
    """Wire bytes of one message (MAVLink 2, unsigned, trailing zero bytes truncated)."""
    for name, value in (
        ("system_id", header.system_id),
        ("component_id", header.component_id),
        ("seq", header.seq),
    ):
        if not 0 <= value <= 255:
            raise PacketError(f"header.{name}: must be in 0..255, got {value}")
    p = _packer()
    p.srcSystem = header.system_id
    p.srcComponent = header.component_id
    p.seq = header.seq
    try:
        return msg.pack(p)
    except struct.error as exc:
        raise PacketError(
            f"{msg.get_type()}: a field is out of range for its type ({exc})"
        ) from None


def decode(data: bytes) -> list[Message]:
    """Messages in a byte string (whole packets); raises :class:`PacketError` on bad bytes."""
    parser = mav.MAVLink(None)
    try:
        msgs = parser.parse_buffer(data) or []
    except mav.MAVError as exc:
        raise PacketError(f"bytes: not valid MAVLink 2 ({exc})") from None
    if parser.buf_len():
        raise PacketError(f"bytes: {parser.buf_len()} trailing bytes do not form a whole packet")
    return list(msgs)


def header_of(msg: Message) -> LinkHeader:
    """The sender header of a received message."""
    return LinkHeader(msg.get_srcSystem(), msg.get_srcComponent(), msg.get_seq())


def _expect(msg: Message, type_name: str) -> None:
    if msg.get_type() != type_name:
        raise PacketError(f"message: expected {type_name}, got {msg.get_type()}")


def _finite(value: float, field: str) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise PacketError(f"{field}: must be finite, got {v}")
    return v


def _vector3(msg: Message, fields: tuple[str, str, str]) -> Vector3:
    """Three finite fields of a message, in order, as a vector (unit per message)."""
    x, y, z = (_finite(getattr(msg, f), f) for f in fields)
    return x, y, z


def _text(value: str, field: str, size: int) -> bytes:
    raw = value.encode("ascii", errors="strict") if isinstance(value, str) else bytes(value)
    if len(raw) > size:
        raise PacketError(f"{field}: at most {size} ASCII characters, got {len(raw)}")
    return raw


# -- HEARTBEAT ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Heartbeat:
    """A received HEARTBEAT."""

    mav_type: int
    """MAV_TYPE (2 = quadrotor, 6 = GCS, 18 = onboard controller)."""
    autopilot: int
    """MAV_AUTOPILOT (12 = PX4, 8 = none)."""
    base_mode: int
    """MAV_MODE_FLAG bits."""
    custom_mode: int
    """Autopilot-specific mode word (PX4: ``main << 16 | sub << 24``)."""
    system_status: int
    """MAV_STATE."""

    @property
    def armed(self) -> bool:
        """True when MAV_MODE_FLAG_SAFETY_ARMED is set."""
        return bool(self.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode(self) -> Px4Mode:
        """The PX4 mode in custom_mode."""
        return Px4Mode.from_custom_mode(self.custom_mode)

    @property
    def is_autopilot(self) -> bool:
        """True for a flight controller's heartbeat (not a GCS or companion computer)."""
        return self.autopilot != mav.MAV_AUTOPILOT_INVALID and self.mav_type not in (
            mav.MAV_TYPE_GCS,
            mav.MAV_TYPE_ONBOARD_CONTROLLER,
        )


def build_heartbeat_px4(*, armed: bool, mode: Px4Mode, system_status: int) -> Message:
    """HEARTBEAT of a PX4 quadrotor.

    armed: sets MAV_MODE_FLAG_SAFETY_ARMED.  mode: the PX4 mode.  system_status: MAV_STATE.
    """
    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return mav.MAVLink_heartbeat_message(
        mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base, mode.custom_mode, system_status, 3
    )


def build_heartbeat_companion() -> Message:
    """HEARTBEAT of an onboard (companion) computer: the offboard client's."""
    return mav.MAVLink_heartbeat_message(
        mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE, 3
    )


def parse_heartbeat(msg: Message) -> Heartbeat:
    """A HEARTBEAT as a :class:`Heartbeat`."""
    _expect(msg, "HEARTBEAT")
    return Heartbeat(msg.type, msg.autopilot, msg.base_mode, msg.custom_mode, msg.system_status)


# -- commands -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Command:
    """A received COMMAND_LONG or COMMAND_INT."""

    command: int
    """MAV_CMD id."""
    params: tuple[float, float, float, float, float, float, float]
    """param1..param7 (COMMAND_INT's x and y as plain numbers)."""
    target_system: int
    """Addressed system, 0 = broadcast."""
    target_component: int
    """Addressed component, 0 = broadcast."""
    confirmation: int = 0
    """Retransmission counter (COMMAND_LONG), 0 for the first send."""


def build_command_long(
    target_system: int,
    target_component: int,
    command: int,
    params: Sequence[float] = (),
    confirmation: int = 0,
) -> Message:
    """COMMAND_LONG; params: up to 7 numbers (param1.., units per MAV_CMD), padded with 0."""
    p = [float(x) for x in params]
    if len(p) > 7:
        raise PacketError(f"params: at most 7, got {len(p)}")
    p += [0.0] * (7 - len(p))
    return mav.MAVLink_command_long_message(
        target_system, target_component, command, confirmation, *p
    )


def build_arm(
    target_system: int,
    target_component: int,
    arm: bool,
    *,
    force: bool = False,
    confirmation: int = 0,
) -> Message:
    """MAV_CMD_COMPONENT_ARM_DISARM (400): param1 1 = arm, 0 = disarm; force sets param2 21196."""
    return build_command_long(
        target_system,
        target_component,
        mav.MAV_CMD_COMPONENT_ARM_DISARM,
        (1.0 if arm else 0.0, FORCE_DISARM_MAGIC if force else 0.0),
        confirmation,
    )


def build_set_mode(
    target_system: int, target_component: int, mode: Px4Mode, confirmation: int = 0
) -> Message:
    """MAV_CMD_DO_SET_MODE (176): param1 CUSTOM_MODE_ENABLED, param2 main mode, param3 sub mode."""
    return build_command_long(
        target_system,
        target_component,
        mav.MAV_CMD_DO_SET_MODE,
        (float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(mode.main), float(mode.sub)),
        confirmation,
    )


def build_nav_land(target_system: int, target_component: int, confirmation: int = 0) -> Message:
    """MAV_CMD_NAV_LAND (21) where the vehicle is: param4 yaw NaN (keep), param5..7 latitude,
    longitude and altitude NaN (here, as MAVSDK's ``action.land()``); PX4 descends at its
    landing speed, detects the ground and disarms (COM_DISARM_LAND)."""
    nan = math.nan
    return build_command_long(
        target_system,
        target_component,
        mav.MAV_CMD_NAV_LAND,
        (0.0, 0.0, 0.0, nan, nan, nan, nan),
        confirmation,
    )


def build_request_message(target_system: int, target_component: int, message_id: int) -> Message:
    """MAV_CMD_REQUEST_MESSAGE (512): param1 the wanted message id."""
    return build_command_long(
        target_system, target_component, mav.MAV_CMD_REQUEST_MESSAGE, (float(message_id),)
    )


def build_set_message_interval(
    target_system: int, target_component: int, message_id: int, interval_us: float
) -> Message:
    """MAV_CMD_SET_MESSAGE_INTERVAL (511): param1 the message id, param2 its interval, us
    (-1 stops the stream, 0 restores the default rate)."""
    return build_command_long(
        target_system,
        target_component,
        mav.MAV_CMD_SET_MESSAGE_INTERVAL,
        (float(message_id), float(interval_us)),
    )


def parse_command(msg: Message) -> Command:
    """A COMMAND_LONG or COMMAND_INT as a :class:`Command`."""
    kind = msg.get_type()
    if kind == "COMMAND_LONG":
        params = (
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            msg.param5,
            msg.param6,
            msg.param7,
        )
        return Command(
            msg.command, params, msg.target_system, msg.target_component, msg.confirmation
        )
    if kind == "COMMAND_INT":
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        return Command(msg.command, params, msg.target_system, msg.target_component, 0)
    raise PacketError(f"message: expected COMMAND_LONG or COMMAND_INT, got {kind}")


@dataclass(frozen=True)
class CommandAck:
    """A received COMMAND_ACK."""

    command: int
    """The acknowledged MAV_CMD."""
    result: int
    """MAV_RESULT (0 accepted, 1 temporarily rejected, 2 denied, 3 unsupported, 4 failed)."""
    target_system: int
    """The system the ack answers."""
    target_component: int
    """The component the ack answers."""

    @property
    def accepted(self) -> bool:
        """True for MAV_RESULT_ACCEPTED."""
        return self.result == mav.MAV_RESULT_ACCEPTED


def build_command_ack(
    command: int, result: int, target_system: int, target_component: int
) -> Message:
    """COMMAND_ACK for a command from (target_system, target_component); result: MAV_RESULT."""
    return mav.MAVLink_command_ack_message(command, result, 0, 0, target_system, target_component)


def parse_command_ack(msg: Message) -> CommandAck:
    """A COMMAND_ACK as a :class:`CommandAck`."""
    _expect(msg, "COMMAND_ACK")
    return CommandAck(msg.command, msg.result, msg.target_system, msg.target_component)


def result_name(result: int) -> str:
    """MAV_RESULT name without its prefix (``DENIED``)."""
    entry = mav.enums["MAV_RESULT"].get(result)
    return entry.name.removeprefix("MAV_RESULT_") if entry else str(result)


# -- setpoints ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class PositionTarget:
    """A SET_POSITION_TARGET_LOCAL_NED, parsed and checked: unused parts are None."""

    time_boot_ms: int
    """Sender's time since boot, ms."""
    target_system: int
    """Addressed system."""
    target_component: int
    """Addressed component."""
    type_mask: int
    """POSITION_TARGET_TYPEMASK bits as received."""
    position: Vector3 | None
    """Position, m, LOCAL_NED; None when ignored."""
    velocity: Vector3 | None
    """Velocity, m/s, LOCAL_NED; None when ignored."""
    acceleration: Vector3 | None
    """Acceleration feed-forward, m/s^2, LOCAL_NED; None when ignored."""
    yaw: float | None = None
    """Yaw, rad, NED (clockwise from north); None when ignored."""
    yaw_rate: float | None = None
    """Yaw rate, rad/s; None when ignored."""


def build_set_position_target_local_ned(
    time_boot_ms: int,
    target_system: int,
    target_component: int,
    position: Sequence[float] | None,
    velocity: Sequence[float] | None = None,
    acceleration: Sequence[float] | None = None,
    *,
    yaw: float | None = None,
    yaw_rate: float | None = None,
) -> Message:
    """SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED; a None part is ignored (mask set).

    time_boot_ms: sender time since boot, ms.  position: m, NED, length 3.  velocity: m/s, NED.
    acceleration: feed-forward, m/s^2, NED.  yaw: rad, NED.  yaw_rate: rad/s.
    With position, velocity and acceleration given and no yaw, the type_mask is 3072.
    Raises :class:`PacketError` naming a non-finite value.
    """
    mask = 0
    values: list[float] = []
    for part, bits, name in (
        (position, IGNORE_POSITION, "position"),
        (velocity, IGNORE_VELOCITY, "velocity"),
        (acceleration, IGNORE_ACCELERATION, "acceleration"),
    ):
        if part is None:
            mask |= bits
            values += [0.0, 0.0, 0.0]
        else:
            if len(part) != 3:
                raise PacketError(f"{name}: expected 3 components (NED), got {len(part)}")
            values += [_finite(v, f"{name}[{k}]") for k, v in enumerate(part)]
    if yaw is None:
        mask |= IGNORE_YAW
    if yaw_rate is None:
        mask |= IGNORE_YAW_RATE
    return mav.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF,
        target_system,
        target_component,
        mav.MAV_FRAME_LOCAL_NED,
        mask,
        *values,
        0.0 if yaw is None else _finite(yaw, "yaw"),
        0.0 if yaw_rate is None else _finite(yaw_rate, "yaw_rate"),
    )


def parse_set_position_target_local_ned(msg: Message) -> PositionTarget:
    """A SET_POSITION_TARGET_LOCAL_NED, checked as the simulated PX4 flies it.

    Refused with :class:`PacketError` naming the field: a frame other than MAV_FRAME_LOCAL_NED;
    a type_mask that uses part of a vector group, sets the force bit, or ignores position,
    velocity and acceleration alike; a non-finite value in a used field.
    """
    _expect(msg, "SET_POSITION_TARGET_LOCAL_NED")
    if msg.coordinate_frame != mav.MAV_FRAME_LOCAL_NED:
        entry = mav.enums["MAV_FRAME"].get(msg.coordinate_frame)
        name = entry.name if entry else "unknown"
        raise PacketError(
            f"coordinate_frame: {msg.coordinate_frame} ({name}) is not supported; send "
            f"MAV_FRAME_LOCAL_NED ({mav.MAV_FRAME_LOCAL_NED})"
        )
    mask = msg.type_mask
    if mask & FORCE_SETPOINT:
        raise PacketError("type_mask: bit 9 (force setpoint) is not supported; clear it")
    parts: list[Vector3 | None] = []
    for bits, name, fields in (
        (IGNORE_POSITION, "position", ("x", "y", "z")),
        (IGNORE_VELOCITY, "velocity", ("vx", "vy", "vz")),
        (IGNORE_ACCELERATION, "acceleration", ("afx", "afy", "afz")),
    ):
        group = mask & bits
        if group == bits:
            parts.append(None)
        elif group == 0:
            parts.append(_vector3(msg, fields))
        else:
            raise PacketError(
                f"type_mask: the {name} bits must be all set or all clear, got "
                f"{group:#011b}; send 3072 for position + velocity + acceleration"
            )
    if all(p is None for p in parts):
        raise PacketError("type_mask: ignores position, velocity and acceleration; nothing to fly")
    yaw = None if mask & IGNORE_YAW else _finite(msg.yaw, "yaw")
    yaw_rate = None if mask & IGNORE_YAW_RATE else _finite(msg.yaw_rate, "yaw_rate")
    return PositionTarget(
        msg.time_boot_ms,
        msg.target_system,
        msg.target_component,
        mask,
        parts[0],
        parts[1],
        parts[2],
        yaw,
        yaw_rate,
    )


def nonfinite_setpoint_groups(msg: Message) -> tuple[str, ...]:
    """The vector groups of a SET_POSITION_TARGET_LOCAL_NED that its type_mask uses (all three
    bits of the group clear) and that hold a non-finite value (NaN or infinity): a subset of
    ``("position", "velocity", "acceleration")``, in that order; () when every used group is
    finite.  Pure: it reads the message only (the fields in m, m/s, m/s^2, NED)."""
    _expect(msg, "SET_POSITION_TARGET_LOCAL_NED")
    bad: list[str] = []
    for bits, name, fields in (
        (IGNORE_POSITION, "position", ("x", "y", "z")),
        (IGNORE_VELOCITY, "velocity", ("vx", "vy", "vz")),
        (IGNORE_ACCELERATION, "acceleration", ("afx", "afy", "afz")),
    ):
        if msg.type_mask & bits == 0 and not all(
            math.isfinite(float(getattr(msg, f))) for f in fields
        ):
            bad.append(name)
    return tuple(bad)


# -- telemetry ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class LocalPosition:
    """A received LOCAL_POSITION_NED."""

    time_boot_ms: int
    """Vehicle time since boot, ms."""
    position: Vector3
    """Position, m, LOCAL_NED."""
    velocity: Vector3
    """Velocity, m/s, LOCAL_NED."""


def build_local_position_ned(
    time_boot_ms: int, position: Sequence[float], velocity: Sequence[float]
) -> Message:
    """LOCAL_POSITION_NED: time ms, position m NED (length 3), velocity m/s NED (length 3)."""
    return mav.MAVLink_local_position_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF, *map(float, position), *map(float, velocity)
    )


def parse_local_position_ned(msg: Message) -> LocalPosition:
    """A LOCAL_POSITION_NED as a :class:`LocalPosition`; non-finite values are refused."""
    _expect(msg, "LOCAL_POSITION_NED")
    pos = _vector3(msg, ("x", "y", "z"))
    vel = _vector3(msg, ("vx", "vy", "vz"))
    return LocalPosition(msg.time_boot_ms, pos, vel)


def build_attitude(
    time_boot_ms: int,
    roll: float,
    pitch: float,
    yaw: float,
    rates: Sequence[float] = (0.0, 0.0, 0.0),
) -> Message:
    """ATTITUDE: time ms; roll, pitch, yaw rad (NED/FRD); body rates rad/s (length 3)."""
    return mav.MAVLink_attitude_message(
        int(time_boot_ms) & 0xFFFFFFFF, roll, pitch, yaw, *map(float, rates)
    )


@dataclass(frozen=True)
class AttitudeTarget:
    """A received ATTITUDE_TARGET: the attitude and collective thrust the controller commands."""

    time_boot_ms: int
    """Vehicle time since boot, ms."""
    q: tuple[float, float, float, float]
    """Attitude quaternion (w, x, y, z), 1, body FRD to NED."""
    thrust: float
    """Collective thrust, normalised, 1, in [0, 1] (1 = the vehicle's maximum thrust)."""


def build_attitude_target(
    time_boot_ms: int, q: Sequence[float], thrust_normalized: float
) -> Message:
    """ATTITUDE_TARGET with body rates ignored: q (w, x, y, z), 1; thrust in [0, 1], 1."""
    return mav.MAVLink_attitude_target_message(
        int(time_boot_ms) & 0xFFFFFFFF,
        mav.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
        | mav.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
        | mav.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE,
        [float(c) for c in q],
        0.0,
        0.0,
        0.0,
        float(thrust_normalized),
    )


def parse_attitude_target(msg: Message) -> AttitudeTarget:
    """An ATTITUDE_TARGET as an :class:`AttitudeTarget`; non-finite thrust is refused."""
    _expect(msg, "ATTITUDE_TARGET")
    w, x, y, z = (float(c) for c in msg.q)
    return AttitudeTarget(msg.time_boot_ms, (w, x, y, z), _finite(msg.thrust, "thrust"))


def build_global_position_int(
    time_boot_ms: int,
    lat_deg: float,
    lon_deg: float,
    alt_m: float,
    relative_alt_m: float,
    velocity_ned: Sequence[float],
    heading_deg: float | None,
) -> Message:
    """GLOBAL_POSITION_INT: lat/lon deg, altitudes m (AMSL, above home), velocity m/s NED,
    heading deg (None = unknown); encoded as degE7, mm, cm/s and cdeg."""
    vn, ve, vd = (round(v * 100.0) for v in velocity_ned)
    hdg = 65535 if heading_deg is None else round((heading_deg % 360.0) * 100.0) % 36000
    return mav.MAVLink_global_position_int_message(
        int(time_boot_ms) & 0xFFFFFFFF,
        round(lat_deg * 1e7),
        round(lon_deg * 1e7),
        round(alt_m * 1000.0),
        round(relative_alt_m * 1000.0),
        vn,
        ve,
        vd,
        hdg,
    )


def build_home_position(
    lat_deg: float,
    lon_deg: float,
    alt_m: float,
    local_ned: Sequence[float] = (0.0, 0.0, 0.0),
    time_usec: int = 0,
) -> Message:
    """HOME_POSITION: lat/lon deg, alt m AMSL, local position of home m NED; time us."""
    return mav.MAVLink_home_position_message(
        round(lat_deg * 1e7),
        round(lon_deg * 1e7),
        round(alt_m * 1000.0),
        *map(float, local_ned),
        [1.0, 0.0, 0.0, 0.0],
        0.0,
        0.0,
        0.0,
        int(time_usec),
    )


def build_gps_raw_int(
    time_usec: int,
    lat_deg: float,
    lon_deg: float,
    alt_m: float,
    ground_speed_mps: float,
    satellites: int = 12,
) -> Message:
    """GPS_RAW_INT with a 3-D fix: time us, lat/lon deg, alt m AMSL, ground speed m/s."""
    return mav.MAVLink_gps_raw_int_message(
        int(time_usec),
        mav.GPS_FIX_TYPE_3D_FIX,
        round(lat_deg * 1e7),
        round(lon_deg * 1e7),
        round(alt_m * 1000.0),
        70,  # eph, cm-ish (HDOP * 100)
        100,  # epv
        round(ground_speed_mps * 100.0),
        65535,  # course over ground unknown
        satellites,
    )


def build_sys_status(load_permille: int = 100, voltage_mv: int = 16200) -> Message:
    """SYS_STATUS with :data:`SYS_STATUS_SENSORS` present, enabled and healthy.

    load_permille: main loop load, 0.1 %.  voltage_mv: battery voltage, mV.
    """
    s = SYS_STATUS_SENSORS
    return mav.MAVLink_sys_status_message(
        s, s, s, load_permille, voltage_mv, -1, 90, 0, 0, 0, 0, 0, 0
    )


def build_extended_sys_state(in_air: bool, landed_state: int | None = None) -> Message:
    """EXTENDED_SYS_STATE: landed state IN_AIR or ON_GROUND (or landed_state, a
    MAV_LANDED_STATE: TAKEOFF 3, LANDING 4), VTOL state undefined."""
    landed = mav.MAV_LANDED_STATE_IN_AIR if in_air else mav.MAV_LANDED_STATE_ON_GROUND
    if landed_state is not None:
        landed = int(landed_state)
    return mav.MAVLink_extended_sys_state_message(mav.MAV_VTOL_STATE_UNDEFINED, landed)


LANDED_STATE_NAMES = {
    mav.MAV_LANDED_STATE_UNDEFINED: "undefined",
    mav.MAV_LANDED_STATE_ON_GROUND: "on_ground",
    mav.MAV_LANDED_STATE_IN_AIR: "in_air",
    mav.MAV_LANDED_STATE_TAKEOFF: "takeoff",
    mav.MAV_LANDED_STATE_LANDING: "landing",
}
"""MAV_LANDED_STATE values by name."""


def parse_extended_sys_state(msg: Message) -> int:
    """The landed state (MAV_LANDED_STATE, 0..4) of an EXTENDED_SYS_STATE; others refused."""
    _expect(msg, "EXTENDED_SYS_STATE")
    landed = int(msg.landed_state)
    if landed not in LANDED_STATE_NAMES:
        raise PacketError(f"landed_state: expected 0..4 (MAV_LANDED_STATE), got {landed}")
    return landed


@dataclass(frozen=True)
class HomePosition:
    """A received HOME_POSITION."""

    lat_deg: float
    """Latitude, deg (WGS84)."""
    lon_deg: float
    """Longitude, deg."""
    alt_m: float
    """Altitude, m AMSL."""
    local_ned: Vector3
    """Home in the vehicle's local frame, m, LOCAL_NED (PX4: where it was when home was set)."""


def parse_home_position(msg: Message) -> HomePosition:
    """A HOME_POSITION as a :class:`HomePosition`; non-finite local positions are refused."""
    _expect(msg, "HOME_POSITION")
    return HomePosition(
        msg.latitude / 1e7,
        msg.longitude / 1e7,
        msg.altitude / 1000.0,
        _vector3(msg, ("x", "y", "z")),
    )


def build_autopilot_version(system_id: int) -> Message:
    """AUTOPILOT_VERSION of the simulator; uid derived from the system id so each differs."""
    return mav.MAVLink_autopilot_version_message(
        AUTOPILOT_CAPABILITIES,
        SIM_FLIGHT_SW_VERSION,
        0,
        0,
        0,
        b"\x00" * 8,
        b"\x00" * 8,
        b"\x00" * 8,
        0,
        0,
        0x434F4E54_00000000 | system_id,  # "CONT" + sysid
        [0] * 18,
    )


def build_statustext(severity: int, text: str) -> Message:
    """STATUSTEXT: severity MAV_SEVERITY, text up to 50 ASCII characters (longer is cut)."""
    raw = text.encode("ascii", errors="replace")[:50]
    return mav.MAVLink_statustext_message(severity, raw, 0, 0)


@dataclass(frozen=True)
class StatusText:
    """A received STATUSTEXT."""

    severity: int
    """MAV_SEVERITY (4 warning, 6 info)."""
    text: str
    """The text."""


def parse_statustext(msg: Message) -> StatusText:
    """A STATUSTEXT as a :class:`StatusText`."""
    _expect(msg, "STATUSTEXT")
    return StatusText(msg.severity, msg.text)


_INT64 = (-(1 << 63), (1 << 63) - 1)


def build_timesync(tc1: int, ts1: int) -> Message:
    """TIMESYNC: tc1 and ts1, ns (a reply carries the request's ts1 and our time in tc1).

    A request is ``build_timesync(0, our_time_ns)``; the answer to a request whose ts1 is
    theirs is ``build_timesync(our_time_ns, their_ts1)``.  Both are signed 64-bit integers.
    """
    for name, value in (("tc1", tc1), ("ts1", ts1)):
        if not _INT64[0] <= int(value) <= _INT64[1]:
            raise PacketError(f"TIMESYNC.{name}: must fit a signed 64-bit integer (ns)")
    return mav.MAVLink_timesync_message(int(tc1), int(ts1))


@dataclass(frozen=True)
class Timesync:
    """A received TIMESYNC (MAVLink's time synchronisation protocol)."""

    tc1_ns: int
    """0 in a request; in a reply, the answerer's time when it answered, ns."""
    ts1_ns: int
    """In a request, the asker's time when it asked, ns; a reply echoes it."""

    @property
    def is_request(self) -> bool:
        """True for a request (tc1 == 0): it wants an answer."""
        return self.tc1_ns == 0


def parse_timesync(msg: Message) -> Timesync:
    """A TIMESYNC as a :class:`Timesync`; a negative time is refused (:class:`PacketError`)."""
    _expect(msg, "TIMESYNC")
    tc1, ts1 = int(msg.tc1), int(msg.ts1)
    if tc1 < 0 or ts1 < 0:
        raise PacketError(f"TIMESYNC: times must be >= 0 ns, got tc1={tc1}, ts1={ts1}")
    return Timesync(tc1, ts1)


def build_timesync_reply(request: Timesync, now_ns: int) -> Message:
    """The answer to a TIMESYNC request: tc1 = now_ns (our time, ns, > 0), ts1 = theirs."""
    if not request.is_request:
        raise PacketError("TIMESYNC: only a request (tc1 == 0) is answered")
    if now_ns <= 0:
        raise PacketError(f"TIMESYNC.tc1: our time must be > 0 ns, got {now_ns}")
    return build_timesync(now_ns, request.ts1_ns)


@dataclass(frozen=True)
class Ping:
    """A received PING (MAVLink's ping protocol)."""

    time_usec: int
    """The pinger's timestamp, us (echoed by the answer)."""
    seq: int
    """The ping's sequence number, 0..2^32-1 (echoed)."""
    target_system: int
    """0 in a request (to everyone); in an answer, the pinger's system id."""
    target_component: int
    """0 in a request; in an answer, the pinger's component id."""

    @property
    def is_request(self) -> bool:
        """True for a request (target system and component 0): it wants an answer."""
        return self.target_system == 0 and self.target_component == 0


def build_ping(
    time_usec: int, seq: int, target_system: int = 0, target_component: int = 0
) -> Message:
    """PING: time_usec (us), seq; targets 0 for a request, the pinger's ids for an answer."""
    if not 0 <= time_usec < 1 << 64:
        raise PacketError(f"PING.time_usec: must be in 0..2^64-1 us, got {time_usec}")
    if not 0 <= seq < 1 << 32:
        raise PacketError(f"PING.seq: must be in 0..2^32-1, got {seq}")
    return mav.MAVLink_ping_message(int(time_usec), int(seq), target_system, target_component)


def parse_ping(msg: Message) -> Ping:
    """A PING as a :class:`Ping`."""
    _expect(msg, "PING")
    return Ping(int(msg.time_usec), int(msg.seq), int(msg.target_system),
                int(msg.target_component))  # fmt: skip


def build_ping_reply(request: Ping, sender_system: int, sender_component: int) -> Message:
    """The answer to a PING request from (sender_system, sender_component): the same
    time_usec and seq, targeted at the sender (MAVLink's ping protocol)."""
    if not request.is_request:
        raise PacketError("PING: only a request (targets 0) is answered")
    return build_ping(request.time_usec, request.seq, sender_system, sender_component)


# -- parameters ---------------------------------------------------------------------------------

PARAM_INT32 = mav.MAV_PARAM_TYPE_INT32
PARAM_REAL32 = mav.MAV_PARAM_TYPE_REAL32


def param_to_wire(value: float, param_type: int) -> float:
    """The float that carries a value in PARAM_VALUE/PARAM_SET, PX4's bytewise encoding.

    value: the parameter value (an integer for INT32).  param_type: PARAM_INT32 or PARAM_REAL32.
    """
    if param_type == PARAM_INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    if param_type == PARAM_REAL32:
        return float(value)
    raise PacketError(f"param_type: only INT32 ({PARAM_INT32}) and REAL32 ({PARAM_REAL32})")


_C_CAST_INT_TYPES = frozenset(
    {
        mav.MAV_PARAM_TYPE_UINT8,
        mav.MAV_PARAM_TYPE_INT8,
        mav.MAV_PARAM_TYPE_UINT16,
        mav.MAV_PARAM_TYPE_INT16,
        mav.MAV_PARAM_TYPE_UINT32,
        mav.MAV_PARAM_TYPE_INT32,
    }
)


def param_from_wire(wire: float, param_type: int, *, c_cast: bool = False) -> float | int:
    """Inverse of :func:`param_to_wire` (PX4's bytewise encoding of INT32).

    c_cast: the sender's integers are the float's value (ArduPilot's encoding,
    MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST: ANGLE_MAX is an INT16 sent as 3000.0), for
    every integer type."""
    if c_cast and param_type in _C_CAST_INT_TYPES:
        if not math.isfinite(wire):
            raise PacketError(f"param_value: an integer parameter sent as {wire}")
        return round(wire)
    if param_type == PARAM_INT32:
        return struct.unpack("<i", struct.pack("<f", wire))[0]
    if param_type == PARAM_REAL32:
        return float(wire)
    raise PacketError(f"param_type: only INT32 ({PARAM_INT32}) and REAL32 ({PARAM_REAL32})")


@dataclass(frozen=True)
class ParamValue:
    """A parameter as carried by PARAM_VALUE or PARAM_SET (value already decoded)."""

    name: str
    """Parameter id, up to 16 ASCII characters."""
    value: float | int
    """The value: int for INT32, float for REAL32 (unit per parameter)."""
    param_type: int
    """MAV_PARAM_TYPE."""
    count: int = 0
    """Total number of parameters (PARAM_VALUE only)."""
    index: int = 0
    """This parameter's index (PARAM_VALUE only), 65535 when unknown."""


def build_param_value(p: ParamValue) -> Message:
    """PARAM_VALUE for one parameter."""
    return mav.MAVLink_param_value_message(
        _text(p.name, "name", 16),
        param_to_wire(p.value, p.param_type),
        p.param_type,
        p.count,
        p.index,
    )


def parse_param_value(msg: Message, *, c_cast: bool = False) -> ParamValue:
    """A PARAM_VALUE as a :class:`ParamValue` (c_cast: see :func:`param_from_wire`)."""
    _expect(msg, "PARAM_VALUE")
    return ParamValue(
        msg.param_id,
        param_from_wire(msg.param_value, msg.param_type, c_cast=c_cast),
        msg.param_type,
        msg.param_count,
        msg.param_index,
    )


def build_param_set(
    target_system: int, target_component: int, name: str, value: float, param_type: int
) -> Message:
    """PARAM_SET of one parameter (bytewise encoding for INT32)."""
    return mav.MAVLink_param_set_message(
        target_system,
        target_component,
        _text(name, "name", 16),
        param_to_wire(value, param_type),
        param_type,
    )


@dataclass(frozen=True)
class ParamSet:
    """A received PARAM_SET."""

    target_system: int
    """Addressed system."""
    target_component: int
    """Addressed component."""
    name: str
    """Parameter id."""
    value: float | int
    """The requested value, decoded."""
    param_type: int
    """MAV_PARAM_TYPE the sender claims."""


def parse_param_set(msg: Message) -> ParamSet:
    """A PARAM_SET as a :class:`ParamSet`; types other than INT32/REAL32 are refused."""
    _expect(msg, "PARAM_SET")
    return ParamSet(
        msg.target_system,
        msg.target_component,
        msg.param_id,
        param_from_wire(msg.param_value, msg.param_type),
        msg.param_type,
    )


def build_param_request_read(
    target_system: int, target_component: int, name: str = "", index: int = -1
) -> Message:
    """PARAM_REQUEST_READ by name (index -1) or by index."""
    return mav.MAVLink_param_request_read_message(
        target_system, target_component, _text(name, "name", 16), index
    )


def build_param_request_list(target_system: int, target_component: int) -> Message:
    """PARAM_REQUEST_LIST."""
    return mav.MAVLink_param_request_list_message(target_system, target_component)


@dataclass(frozen=True)
class SetupSigning:
    """A received SETUP_SIGNING (256): the key and timestamp a system is to sign with."""

    target_system: int
    """The system to take the key."""
    target_component: int
    """Its component (0: all)."""
    secret_key: bytes
    """The 32-byte key."""
    initial_timestamp: int
    """Its first signing timestamp, 10 us units since 2015-01-01 00:00:00 UTC."""


def build_setup_signing(
    target_system: int, target_component: int, secret_key: bytes, initial_timestamp: int
) -> Message:
    """SETUP_SIGNING (256): give a system its signing key (32 bytes) and its first timestamp
    (10 us units since 2015-01-01 UTC, < 2^48).  PX4 stores the key on its SD card
    (docs/mavlink.md, "Signing"); send it only over a link nobody else can hear (USB)."""
    if len(secret_key) != 32:
        raise PacketError(f"SETUP_SIGNING.secret_key: must be 32 bytes, got {len(secret_key)}")
    if not 0 <= int(initial_timestamp) < 1 << 48:
        raise PacketError(
            "SETUP_SIGNING.initial_timestamp: must be in 0..2^48-1 (10 us units since 2015), "
            f"got {initial_timestamp}"
        )
    for name, value in (("target_system", target_system), ("target_component", target_component)):
        if not 0 <= value <= 255:
            raise PacketError(f"SETUP_SIGNING.{name}: must be in 0..255, got {value}")
    return mav.MAVLink_setup_signing_message(
        target_system, target_component, list(secret_key), int(initial_timestamp)
    )


def parse_setup_signing(msg: Message) -> SetupSigning:
    """A SETUP_SIGNING as a :class:`SetupSigning`."""
    _expect(msg, "SETUP_SIGNING")
    key = bytes(msg.secret_key)
    if len(key) != 32:
        raise PacketError(f"SETUP_SIGNING.secret_key: must be 32 bytes, got {len(key)}")
    return SetupSigning(
        int(msg.target_system), int(msg.target_component), key, int(msg.initial_timestamp)
    )
