"""The bridge's MAVLink side: an offboard client that flies a PX4 or an ArduCopter from any
setpoint source.

A setpoint source is any callable ``setpoints(t_s) -> (position, velocity, acceleration) | None``
in ENU (m, m/s, m/s^2; length 3, or length 2 with ``planar_altitude_m`` set), where ``t_s`` is
the client's clock.  ``None`` means the source has ended (the map is over): from then on the
client never streams again.  The Zenoh map receiver, a test trajectory or a fixed hover point all
fit; for example ``lambda t: ((0, 0, 5), (0, 0, 0), (0, 0, 0))``.

Two layers, as for the vehicle:

- :class:`OffboardClient`: the state machine.  ``handle(msg, now_s)`` takes a received message;
  ``tick(now_s)`` returns what to send now.  No clock reads, no sockets.
- :func:`run_offboard`: the thin link loop around it, with an injected ``clock``.

What differs between the two autopilots (modes, take-off, hold, landing, streams, parameter
encoding) is one table, :mod:`firmware_sim.mavlink.autopilots`, picked from the vehicle's first
HEARTBEAT (``OffboardConfig.autopilot``); ArduCopter's sequence is the same state machine with
GUIDED for OFFBOARD, no stream before it, a TAKEOFF state after arming on the ground
(MAV_CMD_NAV_TAKEOFF, no setpoint until it is off the ground and the source's setpoint has
reached it), GUID_TIMEOUT set and read back before arming, BRAKE for HOLD and LAND (mode 9)
for NAV_LAND.  The sequence below is the one PX4 requires: wait for the vehicle's HEARTBEAT; stream
SET_POSITION_TARGET_LOCAL_NED (type_mask 3072, MAV_FRAME_LOCAL_NED) at ``rate_hz`` for
``prestream_s``; request OFFBOARD (DO_SET_MODE); then arm; then keep streaming.  Every command
is retried within bounds (``max_attempts`` sends, ``ack_timeout_s`` apart when unanswered,
``retry_interval_s`` apart when refused; arming answered TEMPORARILY_REJECTED, PX4's answer
while its health checks settle, is retried for ``arm_settle_s`` from the first arm request).
If the vehicle leaves OFFBOARD (pilot, failsafe) the client asks for it again up to
``max_reengagements`` times; if it is disarmed by someone else it stops.  When the source ends
it stops streaming and asks for HOLD, or, when ``end_action`` says ``"land"``, sends
MAV_CMD_NAV_LAND, waits (``land_timeout_s``) for EXTENDED_SYS_STATE's landed state ON_GROUND and
disarms if PX4 has not already (COM_DISARM_LAND).  With ``engage_when`` the client streams
(PRESTREAM) until it answers True before it asks for OFFBOARD and arms: a vehicle on the ground
is armed only shortly before its take-off (PX4 disarms one that does not take off within
COM_DISARM_PRFLT).  The airframe's maximum thrust, which turns ATTITUDE_TARGET's normalised
thrust into newtons, is ``max_thrust_N`` when given (a vehicle profile), else read from the
vehicle's parameters (``thrust_params``, PARAM_REQUEST_READ: PX4 SIH's per-rotor SIH_T_MAX
times CA_ROTOR_COUNT; the imitation's SIM_THR_MAX_N), else ``fallback_max_thrust_N``.  Every change
of state is reported as a
:class:`ClientStatus` (``on_status``); each LOCAL_POSITION_NED becomes a
:class:`VehicleTelemetry` in ENU (``on_telemetry``), ready to relay.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from enum import StrEnum

from firmware_sim.mavlink import packets as pk
from firmware_sim.mavlink.autopilots import (
    PX4,
    Autopilot,
    AutopilotError,
    autopilot_named,
    autopilot_of,
    build_nav_takeoff,
)
from firmware_sim.mavlink.frames import enu_to_ned, ned_to_enu
from firmware_sim.mavlink.link import LinkStats, Outbox, open_link, receive_all, wait_readable

mav = pk.mav
Message = pk.Message
Vector3 = tuple[float, float, float]
SetpointSource = Callable[[float], tuple[Sequence[float], Sequence[float], Sequence[float]] | None]
"""``setpoints(t_s) -> (position m, velocity m/s, acceleration m/s^2) in ENU, or None (ended)``."""


class ClientState(StrEnum):
    """Where the offboard sequence stands."""

    CONNECTING = "connecting"
    """Waiting for the vehicle's first HEARTBEAT."""
    PRESTREAM = "prestream"
    """Streaming setpoints before asking for OFFBOARD."""
    SET_OFFBOARD = "set_offboard"
    """DO_SET_MODE OFFBOARD sent (or about to be resent)."""
    ARMING = "arming"
    """In OFFBOARD; arm command sent (or about to be resent)."""
    TAKEOFF = "takeoff"
    """Armed on the ground (ArduPilot): MAV_CMD_NAV_TAKEOFF sent; the setpoints take over once
    the vehicle is off the ground and the source's setpoint has reached its height."""
    ACTIVE = "active"
    """Armed, in OFFBOARD, streaming."""
    RECOVERING = "recovering"
    """The vehicle left OFFBOARD; asking for it again."""
    ENDING = "ending"
    """The source ended; streaming stopped; asking for HOLD (or LAND)."""
    LANDING = "landing"
    """LAND accepted: waiting for the vehicle to report it is on the ground, then disarming."""
    DONE = "done"
    """Finished normally (the source ended)."""
    FAILED = "failed"
    """Gave up; :attr:`ClientStatus.reason` says why.  Nothing more is sent."""


_STREAMING = {
    ClientState.PRESTREAM,
    ClientState.SET_OFFBOARD,
    ClientState.ARMING,
    ClientState.TAKEOFF,
    ClientState.ACTIVE,
    ClientState.RECOVERING,
}
_TERMINAL = {ClientState.DONE, ClientState.FAILED}


class OffboardConfigError(ValueError):
    """An offboard client option is invalid; the message names it."""


USED_MESSAGES = frozenset(
    {
        "HEARTBEAT",
        "COMMAND_ACK",
        "LOCAL_POSITION_NED",
        "ATTITUDE_TARGET",
        "EXTENDED_SYS_STATE",
        "HOME_POSITION",
        "PARAM_VALUE",
        "STATUSTEXT",
        "TIMESYNC",
        "PING",
    }
)
"""The message kinds a bridge reads from its vehicle (this client, and the link clock of
:mod:`firmware_sim.mavlink.timesync`); with ``quiet_unused`` every other stream is stopped."""

NOT_STREAMS = frozenset({"COMMAND_LONG", "COMMAND_INT", "MISSION_ITEM_INT", "MISSION_COUNT"})
"""Message kinds a vehicle sends now and then, not as a stream: never asked to stop."""

PARAM_BURST = 4
"""PARAM_REQUEST_READ sent at once, at most."""

PARAM_BURST_GAP_S = 0.1
"""Between two bursts of them, s."""

QUIET_ASKS = 2
"""How many times the stop of one unused stream is asked (UDP may lose one)."""


@dataclass(frozen=True)
class OffboardConfig:
    """Options of an offboard client (times in s, rates in Hz)."""

    target_system: int = 1
    """The vehicle's system id."""
    target_component: int = 1
    """The autopilot's component id."""
    system_id: int = 245
    """Our system id."""
    component_id: int = mav.MAV_COMP_ID_ONBOARD_COMPUTER
    """Our component id (191, onboard computer)."""
    rate_hz: float = 25.0
    """Setpoint stream rate, Hz (PX4 needs > 2; the fleet asks for >= 20)."""
    prestream_s: float = 1.0
    """How long to stream before asking for OFFBOARD, s."""
    connect_timeout_s: float = 5.0
    """Give up when no HEARTBEAT arrives within this, s."""
    ack_timeout_s: float = 0.5
    """Resend a command not acknowledged within this, s."""
    retry_interval_s: float = 0.5
    """Wait this long before resending a refused command, s."""
    max_attempts: int = 5
    """Sends of one command before giving up."""
    max_reengagements: int = 3
    """Times to ask for OFFBOARD again after the vehicle leaves it."""
    link_timeout_s: float = 3.0
    """No HEARTBEAT for this long: the link is reported lost, s."""
    give_up_s: float = 10.0
    """Link lost for this long: give up, s."""
    hold_on_end: bool = True
    """Ask for HOLD when the source ends (else PX4's loss failsafe does it)."""
    planar_altitude_m: float | None = None
    """Altitude (ENU z, m) for 2-D sources; None refuses 2-D setpoints."""
    max_thrust_N: float | None = None
    """The vehicle's maximum thrust, N, to turn ATTITUDE_TARGET.thrust into newtons."""
    fallback_max_thrust_N: float | None = None
    """The maximum thrust used while neither ``max_thrust_N`` nor a parameter gave one, N (the
    plan's limit: honest only for a vehicle built to it, such as ``fleet vehicle``)."""
    thrust_params: tuple[tuple[str, str | None], ...] = (
        ("SIH_T_MAX", "CA_ROTOR_COUNT"),
        ("SIM_THR_MAX_N", None),
    )
    """Parameters asked for (PARAM_REQUEST_READ) when ``max_thrust_N`` is None: each a thrust
    parameter, N, and the parameter counting how many of it the airframe has (None: it is the
    total already): PX4 SIH's per-rotor maximum SIH_T_MAX times its control allocator's
    CA_ROTOR_COUNT (5 N x 4 on the SIH quadx), the imitation's total SIM_THR_MAX_N.  The first
    pair answered is used."""
    quiet_unused: bool = False
    """Ask the vehicle to stop every stream the bridge does not read (any message kind not in
    :data:`USED_MESSAGES` seen from the target system: MAV_CMD_SET_MESSAGE_INTERVAL, interval
    -1; asked twice, 1 s apart, no ACK awaited): PX4 streams about 530 messages a second to an
    offboard link, most of them unused here, and each one costs the vehicle and the bridge CPU
    (``fleet bridge`` sets it; ``--all-streams`` keeps them)."""
    limit_params: tuple[str, ...] = ()
    """More parameters to read (PARAM_REQUEST_READ) whatever the thrust: the controller's
    limits the bridge compares with the plan (:attr:`VehicleState.params` keeps the answers)."""
    param_retry_s: float = 1.0
    """Ask again for unanswered parameters this often, s."""
    param_attempts: int = 5
    """Requests per parameter before it is taken as absent."""
    land_timeout_s: float = 60.0
    """After LAND is accepted, wait at most this long for the vehicle to be on the ground, s."""
    autopilot: str = "auto"
    """The vehicle's dialect (:mod:`firmware_sim.mavlink.autopilots`): ``auto`` from its first
    HEARTBEAT, or ``px4`` / ``ardupilot``."""
    takeoff_height_m: float = 1.0
    """ArduPilot: MAV_CMD_NAV_TAKEOFF's height above home, m (> 0): the climb the autopilot
    flies on its own, straight up, before the setpoints take over."""
    takeoff_timeout_s: float = 20.0
    """ArduPilot: the take-off must be off the ground and handed over within this, s."""
    setpoint_loss_timeout_s: float | None = None
    """Set the vehicle's setpoint-loss timeout parameter to this, s, before arming (PX4's
    COM_OF_LOSS_T, ArduPilot's GUID_TIMEOUT; the client waits for the vehicle to confirm it);
    None: the dialect's default (ArduPilot 1 s, as PX4's own COM_OF_LOSS_T; PX4 left as it
    is)."""
    arm_settle_s: float = 30.0
    """How long arming answered TEMPORARILY_REJECTED is retried, s, from the first arm request,
    beyond ``max_attempts`` (PX4 refuses so until EKF2 and its health checks settle, 5 to 10 s
    after boot); a DENIED or unanswered arm still fails after ``max_attempts``."""

    def __post_init__(self) -> None:
        for name in ("rate_hz", "connect_timeout_s", "ack_timeout_s", "link_timeout_s",
                     "give_up_s"):  # fmt: skip
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise OffboardConfigError(f"{name}: must be a finite number > 0, got {v}")
        if self.rate_hz <= 2.0:
            raise OffboardConfigError(
                f"rate_hz: PX4 needs more than 2 Hz, got {self.rate_hz}; use 20 or more"
            )
        for name in ("prestream_s", "retry_interval_s", "arm_settle_s", "land_timeout_s",
                     "param_retry_s"):  # fmt: skip
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise OffboardConfigError(f"{name}: must be a finite number >= 0, got {v}")
        for name in ("takeoff_height_m", "takeoff_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise OffboardConfigError(f"{name}: must be a finite number > 0, got {v}")
        loss = self.setpoint_loss_timeout_s
        if loss is not None and not (math.isfinite(loss) and loss > 0):
            raise OffboardConfigError(
                f"setpoint_loss_timeout_s: must be a finite number > 0 (s) or None, got {loss}"
            )
        try:
            autopilot_named(self.autopilot)
        except AutopilotError as exc:
            raise OffboardConfigError(str(exc)) from None
        if self.max_attempts < 1 or self.max_reengagements < 0:
            raise OffboardConfigError(
                "max_attempts must be >= 1 and max_reengagements >= 0, got "
                f"{self.max_attempts} and {self.max_reengagements}"
            )


@dataclass(frozen=True)
class ClientStatus:
    """A report of the client's state (sent on every change)."""

    state: ClientState
    """Where the sequence stands."""
    reason: str
    """Why it is there, in words."""
    since_s: float
    """Client clock when this state began, s."""
    setpoints_sent: int
    """Setpoints streamed so far."""
    vehicle_mode: str | None
    """The vehicle's mode from its last HEARTBEAT (``OFFBOARD``, ``HOLD``, ``GUIDED``), None
    before one."""
    vehicle_armed: bool | None
    """The vehicle's armed flag from its last HEARTBEAT."""
    link_ok: bool
    """False while the vehicle's HEARTBEAT has been missing for ``link_timeout_s``."""
    reengagements: int
    """Times OFFBOARD was asked for again after the vehicle left it."""


@dataclass(frozen=True)
class VehicleTelemetry:
    """One telemetry sample of the vehicle, in the plan's frame, ready to relay."""

    time_s: float
    """Client clock at reception, s."""
    time_boot_ms: int
    """Vehicle time since boot, ms."""
    position: Vector3
    """Position, m, ENU (local frame)."""
    velocity: Vector3
    """Velocity, m/s, ENU."""
    thrust_normalized: float | None
    """Commanded collective thrust / maximum thrust, 1 (ATTITUDE_TARGET), None before one."""
    thrust_N: float | None
    """Commanded thrust, N, when ``max_thrust_N`` is known, else None."""
    armed: bool | None
    """Armed flag from the last HEARTBEAT."""
    mode: str | None
    """Mode from the last HEARTBEAT."""
    landed_state: int | None = None
    """MAV_LANDED_STATE from the last EXTENDED_SYS_STATE (1 on ground, 2 in air, 3 take-off,
    4 landing), None before one."""


@dataclass
class StreamStats:
    """How the setpoint stream went (mutable)."""

    sent: int = 0
    """Setpoints sent."""
    first_s: float | None = None
    """Client clock of the first, s."""
    last_s: float | None = None
    """Client clock of the last, s."""
    late: int = 0
    """Setpoints sent more than half a period after their deadline."""
    skipped: int = 0
    """Deadlines missed by more than a whole period (the schedule was reset)."""
    max_lateness_s: float = 0.0
    """Worst lateness, s."""
    withheld: int = 0
    """Setpoints not sent during the autopilot's own take-off (ArduPilot), before the hand-over."""
    source_errors: int = 0
    """Source results refused (wrong shape, non-finite, 2-D without planar_altitude_m)."""
    last_source_error: str = ""
    """Why the last one was refused."""

    @property
    def rate_hz(self) -> float:
        """Mean rate over the stream, Hz (0 before two setpoints)."""
        if self.sent < 2 or self.first_s is None or self.last_s is None:
            return 0.0
        span = self.last_s - self.first_s
        return (self.sent - 1) / span if span > 0 else 0.0


@dataclass
class _Pending:
    name: str
    command: int
    build: Callable[[int], Message]
    on_accept: Callable[[float], None]
    attempts: int = 0
    next_send_s: float = -math.inf
    awaiting_ack: bool = False
    last_result: str = "no answer"
    first_send_s: float | None = None
    patience_s: float = 0.0
    """TEMPORARILY_REJECTED answers are retried this long from first_send_s, s."""
    temporarily_rejected: bool = False
    retry_results: frozenset[int] = frozenset({mav.MAV_RESULT_TEMPORARILY_REJECTED})
    """Answers that mean "not yet" (retried for patience_s)."""


@dataclass
class _Vehicle:
    heartbeat: pk.Heartbeat | None = None
    last_heartbeat_s: float = -math.inf
    thrust: float | None = None
    last_text: str = ""
    texts: list[str] = field(default_factory=list)
    landed_state: int | None = None
    home: pk.HomePosition | None = None
    max_thrust_N: float | None = None
    """From a parameter (``thrust_params``), N."""
    max_thrust_source: str = ""
    params: dict[str, float] = field(default_factory=dict)


class OffboardClient:
    """The offboard sequence as a state machine.

    setpoints: the source (see :data:`SetpointSource`).  config: options.
    now_s: the clock's time at creation, s.  on_status / on_telemetry: optional callbacks.
    """

    def __init__(
        self,
        setpoints: SetpointSource,
        config: OffboardConfig | None = None,
        *,
        now_s: float,
        on_status: Callable[[ClientStatus], None] | None = None,
        on_telemetry: Callable[[VehicleTelemetry], None] | None = None,
        vehicle_time_ms: Callable[[float], int | None] | None = None,
        engage_when: Callable[[float], bool] | None = None,
        end_action: Callable[[], str] | None = None,
    ) -> None:
        self.config = config or OffboardConfig()
        self.engage_when = engage_when
        """Asked with the client's clock (s) in PRESTREAM: OFFBOARD and arming wait until it
        answers True (None: at once after ``prestream_s``)."""
        self.end_action = end_action
        """Asked when the source ends: ``"land"`` lands the vehicle, anything else holds."""
        self.landed: tuple[float, Vector3 | None] | None = None
        """(client time s, local position m ENU or None) when the vehicle reported being on the
        ground after LAND."""
        self._position: Vector3 | None = None
        self._param_asks: dict[str, int] = {}
        self._param_due: dict[str, float] = {}  # name -> when it may be asked again, s
        self._quiet_asks: dict[int, int] = {}  # message id -> times its stop was asked
        self._next_quiet_s = now_s
        self._next_param_s = now_s
        self.vehicle_time_ms = vehicle_time_ms
        """Maps the client's clock (s) to the vehicle's (ms since boot) for the setpoints'
        time_boot_ms; None, or a None answer: ms since this client started."""
        self.setpoints = setpoints
        self.on_status = on_status
        self.on_telemetry = on_telemetry
        self.stream = StreamStats()
        self.vehicle = _Vehicle()
        self.history: list[ClientStatus] = []
        self._start_s = now_s
        self._state = ClientState.CONNECTING
        self._reason = "waiting for the vehicle's HEARTBEAT"
        self._since_s = now_s
        self._period = 1.0 / self.config.rate_hz
        self._next_sp_s = now_s
        self._source_ended = False
        self._pending: _Pending | None = None
        self._reengagements = 0
        self._link_ok = True
        self._next_heartbeat_s = now_s
        self._land_since_s = math.inf
        self.autopilot: Autopilot | None = autopilot_named(self.config.autopilot)
        """The vehicle's dialect (None until its first HEARTBEAT under ``auto``)."""
        self._takeoff_since_s = math.inf
        self._takeoff_ground: Vector3 | None = None
        self._stream_asks: dict[int, int] = {}
        self._streams_seen: set[int] = set()
        self._next_stream_ask_s = now_s
        self._param_set_asks = 0
        self._next_param_set_s = now_s
        self.loss_timeout_confirmed: float | None = None
        """The setpoint-loss timeout the vehicle confirmed, s (None before)."""
        self._report()

    @property
    def dialect(self) -> Autopilot:
        """The dialect in use (PX4's until the vehicle's is known)."""
        return self.autopilot or PX4

    @property
    def loss_timeout_wanted_s(self) -> float | None:
        """The setpoint-loss timeout the client sets, s (module doc), None: not set."""
        if self.config.setpoint_loss_timeout_s is not None:
            return self.config.setpoint_loss_timeout_s
        return self.dialect.default_loss_timeout_s

    def _mode_name(self, hb: pk.Heartbeat) -> str:
        return self.dialect.mode_name(hb.custom_mode)

    def _in_offboard(self, hb: pk.Heartbeat) -> bool:
        return self.dialect.is_offboard(hb.custom_mode)

    @property
    def _offboard(self) -> str:
        return self.dialect.offboard_name

    # -- reporting ----------------------------------------------------------------------------

    @property
    def state(self) -> ClientState:
        """The current state."""
        return self._state

    @property
    def finished(self) -> bool:
        """True in DONE or FAILED."""
        return self._state in _TERMINAL

    @property
    def status(self) -> ClientStatus:
        """The current report."""
        hb = self.vehicle.heartbeat
        return ClientStatus(
            self._state,
            self._reason,
            self._since_s,
            self.stream.sent,
            self._mode_name(hb) if hb else None,
            hb.armed if hb else None,
            self._link_ok,
            self._reengagements,
        )

    def _report(self) -> None:
        s = self.status
        self.history.append(s)
        if self.on_status is not None:
            self.on_status(s)

    def _goto(self, state: ClientState, reason: str, now_s: float) -> None:
        if state == self._state and reason == self._reason:
            return
        if state != self._state:
            self._since_s = now_s
        self._state = state
        self._reason = reason
        if state in _TERMINAL:
            self._pending = None
        self._report()

    def _fail(self, reason: str, now_s: float) -> None:
        self._goto(ClientState.FAILED, reason, now_s)

    # -- input --------------------------------------------------------------------------------

    def handle(self, msg: Message, now_s: float) -> None:
        """Take one received message (only the target vehicle's are used)."""
        if msg.get_srcSystem() != self.config.target_system:
            return
        kind = msg.get_type()
        self._streams_seen.add(msg.get_msgId())
        if self.config.quiet_unused and kind not in USED_MESSAGES and kind not in NOT_STREAMS:
            self._quiet_asks.setdefault(msg.get_msgId(), 0)
        if kind == "HEARTBEAT":
            if msg.get_srcComponent() != self.config.target_component:
                return
            hb = pk.parse_heartbeat(msg)
            if hb.is_autopilot:
                self._on_heartbeat(hb, now_s)
        elif kind == "COMMAND_ACK":
            ack = pk.parse_command_ack(msg)
            if ack.target_system in (0, self.config.system_id):
                self._on_ack(ack, now_s)
        elif kind == "LOCAL_POSITION_NED":
            self._on_position(msg, now_s)
        elif kind == "ATTITUDE_TARGET":
            with contextlib.suppress(pk.PacketError):
                self.vehicle.thrust = pk.parse_attitude_target(msg).thrust
        elif kind == "EXTENDED_SYS_STATE":
            with contextlib.suppress(pk.PacketError):
                self._on_landed_state(pk.parse_extended_sys_state(msg), now_s)
        elif kind == "HOME_POSITION":
            with contextlib.suppress(pk.PacketError):
                self.vehicle.home = pk.parse_home_position(msg)
        elif kind == "PARAM_VALUE":
            with contextlib.suppress(pk.PacketError):
                self._on_param(pk.parse_param_value(msg, c_cast=self.dialect.param_c_cast))
        elif kind == "STATUSTEXT":
            text = pk.parse_statustext(msg).text
            self.vehicle.last_text = text
            self.vehicle.texts.append(text)
            del self.vehicle.texts[:-50]

    def _on_landed_state(self, landed: int, now_s: float) -> None:
        self.vehicle.landed_state = landed
        if self._state == ClientState.LANDING and landed == mav.MAV_LANDED_STATE_ON_GROUND:
            self.landed = (now_s, self._position)
            hb = self.vehicle.heartbeat
            if hb is not None and hb.armed:
                self._goto(ClientState.LANDING, "on the ground; disarming", now_s)
                self._request_disarm(now_s)
            else:
                self._goto(ClientState.DONE, "landed; disarmed by the vehicle", now_s)

    def _on_param(self, pv: pk.ParamValue) -> None:
        v = self.vehicle
        v.params[pv.name] = float(pv.value)
        want = self.loss_timeout_wanted_s
        name = self.dialect.loss_timeout_param
        if want is not None and pv.name == name and abs(float(pv.value) - want) <= 1e-4:
            self.loss_timeout_confirmed = float(pv.value)
        if v.max_thrust_N is not None:
            return
        for name, count in self.config.thrust_params:
            value = v.params.get(name)
            n = 1.0 if count is None else v.params.get(count)
            if value is None or n is None:
                continue
            if math.isfinite(value * n) and value > 0 and n >= 1:
                v.max_thrust_N = value * n
                v.max_thrust_source = (
                    f"parameter {name} = {value:g} N"
                    if count is None
                    else f"parameters {name} = {value:g} N x {count} = {n:g}"
                )
                return

    @property
    def max_thrust_N(self) -> float | None:
        """The airframe's maximum thrust in use, N (module doc), None unknown."""
        c = self.config
        if c.max_thrust_N is not None:
            return c.max_thrust_N
        if self.vehicle.max_thrust_N is not None:
            return self.vehicle.max_thrust_N
        return c.fallback_max_thrust_N

    def _quiet_tick(self, now_s: float) -> list[Message]:
        c = self.config
        due = [m for m, k in self._quiet_asks.items() if k < QUIET_ASKS]
        if not due or now_s < self._next_quiet_s:
            return []
        self._next_quiet_s = now_s + 1.0
        for m in due:
            self._quiet_asks[m] += 1
        return [
            pk.build_set_message_interval(c.target_system, c.target_component, m, -1) for m in due
        ]

    @property
    def quieted(self) -> list[int]:
        """The message ids whose streams the client asked the vehicle to stop."""
        return sorted(self._quiet_asks)

    def _param_tick(self, now_s: float) -> list[Message]:
        """PARAM_REQUEST_READ of the parameters not answered yet: at most
        :data:`PARAM_BURST` at a time, :data:`PARAM_BURST_GAP_S` apart (ArduPilot's queue of
        parameter replies is short: a burst of 20 requests lost some replies, each name again
        after ``param_retry_s`` until ``param_attempts``)."""
        c = self.config
        names = [self.dialect.limit_param(n) for n in c.limit_params]
        if c.max_thrust_N is None and self.vehicle.max_thrust_N is None:
            names += [name for pair in c.thrust_params for name in pair if name is not None]
        if not names or now_s < self._next_param_s:
            return []
        out = []
        for name in dict.fromkeys(names):
            k = self._param_asks.get(name, 0)
            due = self._param_due.get(name, -math.inf) <= now_s
            if k < c.param_attempts and name not in self.vehicle.params and due:
                self._param_asks[name] = k + 1
                self._param_due[name] = now_s + c.param_retry_s
                out.append(pk.build_param_request_read(c.target_system, c.target_component, name))
                if len(out) >= PARAM_BURST:
                    break
        self._next_param_s = now_s + PARAM_BURST_GAP_S
        return out

    def _on_heartbeat(self, hb: pk.Heartbeat, now_s: float) -> None:
        v = self.vehicle
        v.heartbeat = hb
        v.last_heartbeat_s = now_s
        if not self._link_ok:
            self._link_ok = True
            self._report()
        st = self._state
        if st == ClientState.CONNECTING:
            if self.autopilot is None:
                try:
                    self.autopilot = autopilot_of(hb)
                except AutopilotError as exc:
                    self._fail(str(exc), now_s)
                    return
            self._next_sp_s = now_s
            what = (
                "streaming setpoints before "
                if self.dialect.stream_before_mode
                else "waiting to ask for "
            )
            self._goto(ClientState.PRESTREAM, f"{what}{self._offboard} ({self.dialect.name})",
                       now_s)  # fmt: skip
            return
        active = (ClientState.ACTIVE, ClientState.ARMING, ClientState.TAKEOFF)
        if st in active and self._pending is None:
            if st in (ClientState.ACTIVE, ClientState.TAKEOFF) and not hb.armed:
                self._fail(
                    "vehicle disarmed by someone else (pilot, ground station or failsafe); "
                    "not re-arming it",
                    now_s,
                )
                return
            if not self._in_offboard(hb):
                self._reengage(hb, now_s)

    def _reengage(self, hb: pk.Heartbeat, now_s: float) -> None:
        if self._reengagements >= self.config.max_reengagements:
            self._fail(
                f"vehicle left {self._offboard} {self._reengagements + 1} times (now "
                f"{self._mode_name(hb)}); "
                f"gave up after {self.config.max_reengagements} re-engagements",
                now_s,
            )
            return
        self._reengagements += 1
        self._goto(
            ClientState.RECOVERING,
            f"vehicle left {self._offboard} (now {self._mode_name(hb)}); asking again "
            f"({self._reengagements}/{self.config.max_reengagements})",
            now_s,
        )
        self._request_offboard(now_s + self.config.retry_interval_s)

    def _on_ack(self, ack: pk.CommandAck, now_s: float) -> None:
        p = self._pending
        if p is None or ack.command != p.command or not p.awaiting_ack:
            return
        if ack.result == mav.MAV_RESULT_IN_PROGRESS:
            p.next_send_s = now_s + self.config.ack_timeout_s
            return
        p.awaiting_ack = False
        if ack.accepted:
            self._pending = None
            p.on_accept(now_s)
            return
        p.temporarily_rejected = ack.result in p.retry_results
        p.last_result = pk.result_name(ack.result)
        if self.vehicle.last_text:
            p.last_result += f" ({self.vehicle.last_text})"
        p.next_send_s = now_s + self.config.retry_interval_s

    def _on_position(self, msg: Message, now_s: float) -> None:
        try:
            lp = pk.parse_local_position_ned(msg)
        except pk.PacketError:
            return
        self._position = ned_to_enu(lp.position)
        if self.on_telemetry is None:
            return
        thrust = self.vehicle.thrust
        max_n = self.max_thrust_N
        hb = self.vehicle.heartbeat
        self.on_telemetry(
            VehicleTelemetry(
                now_s,
                lp.time_boot_ms,
                ned_to_enu(lp.position),
                ned_to_enu(lp.velocity),
                thrust,
                thrust * max_n if thrust is not None and max_n is not None else None,
                hb.armed if hb else None,
                self._mode_name(hb) if hb else None,
                self.vehicle.landed_state,
            )
        )

    # -- commands -----------------------------------------------------------------------------

    def _request_offboard(self, at_s: float) -> None:
        c = self.config

        ap = self.dialect

        def accepted(now_s: float) -> None:
            hb = self.vehicle.heartbeat
            if hb is not None and hb.armed:
                self._armed(now_s)
            else:
                self._goto(ClientState.ARMING, f"in {self._offboard}; arming", now_s)
                self._request_arm(now_s)

        self._pending = _Pending(
            f"DO_SET_MODE {self._offboard}",
            mav.MAV_CMD_DO_SET_MODE,
            lambda k: ap.build_set_mode(c.target_system, c.target_component, ap.offboard_mode, k),
            accepted,
            next_send_s=at_s,
        )

    def _on_ground(self) -> bool:
        landed = self.vehicle.landed_state
        return landed is None or landed == mav.MAV_LANDED_STATE_ON_GROUND

    def _armed(self, now_s: float) -> None:
        """Armed in the offboard mode: streaming, after a take-off where the dialect needs one."""
        if self.dialect.takeoff_command and self._on_ground():
            self._goto(ClientState.TAKEOFF,
                       f"armed in {self._offboard}; taking off to "
                       f"{self.config.takeoff_height_m:g} m", now_s)  # fmt: skip
            self._request_takeoff(now_s)
            return
        self._goto(ClientState.ACTIVE, f"armed and in {self._offboard}, streaming", now_s)

    def _request_takeoff(self, at_s: float) -> None:
        c = self.config

        def accepted(now_s: float) -> None:
            self._takeoff_since_s = now_s
            self._takeoff_ground = self._position
            self._goto(ClientState.TAKEOFF,
                       f"NAV_TAKEOFF accepted: climbing to {c.takeoff_height_m:g} m; the "
                       "setpoints take over once off the ground", now_s)  # fmt: skip

        self._pending = _Pending(
            "NAV_TAKEOFF",
            mav.MAV_CMD_NAV_TAKEOFF,
            lambda k: build_nav_takeoff(c.target_system, c.target_component, c.takeoff_height_m, k),
            accepted,
            next_send_s=at_s,
        )

    def _takeoff_handed_over(self, sp_enu: Vector3) -> bool:
        """In TAKEOFF: whether the setpoints may take over (the vehicle is off the ground and
        the source's setpoint, ENU local, is at or above it: from then on the setpoints climb
        on from where the vehicle is, never pull it back down)."""
        if self._pending is not None or self._takeoff_since_s == math.inf:
            return False
        pos, ground = self._position, self._takeoff_ground
        if pos is None:
            return False
        airborne = self.vehicle.landed_state == mav.MAV_LANDED_STATE_IN_AIR or (
            ground is not None and pos[2] - ground[2] >= 0.8 * self.config.takeoff_height_m
        )
        return airborne and sp_enu[2] >= pos[2] - 0.05

    def _request_arm(self, at_s: float) -> None:
        c = self.config
        self._pending = _Pending(
            "arm",
            mav.MAV_CMD_COMPONENT_ARM_DISARM,
            lambda k: pk.build_arm(c.target_system, c.target_component, True, confirmation=k),
            self._armed,
            next_send_s=at_s,
            patience_s=c.arm_settle_s,
            retry_results=self.dialect.arm_retry_results,
        )

    def _request_hold(self, at_s: float) -> None:
        c = self.config
        ap = self.dialect
        self._pending = _Pending(
            f"DO_SET_MODE {ap.mode_name(ap.hold_mode)}",
            mav.MAV_CMD_DO_SET_MODE,
            lambda k: ap.build_set_mode(c.target_system, c.target_component, ap.hold_mode, k),
            lambda now: self._goto(ClientState.DONE, "source ended; vehicle holding", now),
            next_send_s=at_s,
        )

    def _request_land(self, at_s: float) -> None:
        c = self.config

        def accepted(now_s: float) -> None:
            self._land_since_s = now_s
            self._goto(ClientState.LANDING, "LAND accepted; descending", now_s)
            if self.vehicle.landed_state == mav.MAV_LANDED_STATE_ON_GROUND:
                # already down (a landing from a low hover): disarm now
                self._on_landed_state(mav.MAV_LANDED_STATE_ON_GROUND, now_s)

        land = self.dialect.land_mode
        if land is not None:
            ap = self.dialect
            self._pending = _Pending(
                f"DO_SET_MODE {ap.mode_name(land)}",
                mav.MAV_CMD_DO_SET_MODE,
                lambda k: ap.build_set_mode(c.target_system, c.target_component, land, k),
                accepted,
                next_send_s=at_s,
            )
            return
        self._pending = _Pending(
            "NAV_LAND",
            mav.MAV_CMD_NAV_LAND,
            lambda k: pk.build_nav_land(c.target_system, c.target_component, k),
            accepted,
            next_send_s=at_s,
        )

    def _request_disarm(self, at_s: float) -> None:
        c = self.config
        self._pending = _Pending(
            "disarm",
            mav.MAV_CMD_COMPONENT_ARM_DISARM,
            lambda k: pk.build_arm(c.target_system, c.target_component, False, confirmation=k),
            lambda now: self._goto(ClientState.DONE, "landed and disarmed", now),
            next_send_s=at_s,
        )

    def _command_tick(self, now_s: float) -> list[Message]:
        p = self._pending
        if p is None:
            return []
        if p.awaiting_ack and now_s >= p.next_send_s:
            p.awaiting_ack = False  # timed out
            p.last_result = "no COMMAND_ACK"
        if p.awaiting_ack or now_s < p.next_send_s:
            return []
        patient = (
            p.temporarily_rejected
            and p.first_send_s is not None
            and now_s - p.first_send_s < p.patience_s
        )
        if p.attempts >= self.config.max_attempts and not patient:
            self._pending = None
            why = f"{p.name} failed after {p.attempts} attempts: {p.last_result}"
            if p.temporarily_rejected and p.patience_s > 0:
                why += f" (retried for {p.patience_s:g} s)"
            if self._state in (ClientState.ENDING, ClientState.LANDING):
                self._goto(ClientState.DONE, f"source ended; {why}", now_s)
            else:
                self._fail(why, now_s)
            return []
        msg = p.build(min(p.attempts, 255))
        if p.first_send_s is None:
            p.first_send_s = now_s
        p.attempts += 1
        p.awaiting_ack = True
        p.next_send_s = now_s + self.config.ack_timeout_s
        return [msg]

    # -- time ---------------------------------------------------------------------------------

    def tick(self, now_s: float) -> list[Message]:
        """What to send at now_s (s): heartbeat, setpoint, command, in that order."""
        if self.finished:
            return []
        c = self.config
        out: list[Message] = []
        v = self.vehicle
        if self._state == ClientState.CONNECTING:
            if now_s - self._start_s > c.connect_timeout_s:
                self._fail(
                    f"no HEARTBEAT from system {c.target_system} within {c.connect_timeout_s} s; "
                    "is the vehicle running, and is the --mavlink URL right?",
                    now_s,
                )
            return []
        if now_s - v.last_heartbeat_s > c.link_timeout_s:
            if self._link_ok:
                self._link_ok = False
                self._report()
            if now_s - v.last_heartbeat_s > c.give_up_s:
                self._fail(f"no HEARTBEAT from the vehicle for {c.give_up_s} s; link lost", now_s)
                return []
        if now_s >= self._next_heartbeat_s:
            out.append(pk.build_heartbeat_companion())
            self._next_heartbeat_s = now_s + 1.0
        out += self._param_tick(now_s)
        out += self._quiet_tick(now_s)
        out += self._stream_request_tick(now_s)
        out += self._param_set_tick(now_s)
        if (
            self._state == ClientState.TAKEOFF
            and now_s - self._takeoff_since_s > c.takeoff_timeout_s
        ):
            self._fail(
                f"NAV_TAKEOFF accepted but the vehicle was not off the ground and handed over "
                f"within {c.takeoff_timeout_s:g} s (landed state "
                f"{pk.LANDED_STATE_NAMES.get(v.landed_state or 0, v.landed_state)})",
                now_s,
            )
            return out
        if (
            self._state == ClientState.LANDING
            and self._pending is None
            and now_s - self._land_since_s > c.land_timeout_s
        ):
            self._goto(
                ClientState.DONE,
                f"LAND accepted but the vehicle did not report being on the ground within "
                f"{c.land_timeout_s:g} s (landed state "
                f"{pk.LANDED_STATE_NAMES.get(v.landed_state or 0, v.landed_state)})",
                now_s,
            )
            return out
        if self._streaming():
            sp = self._stream_tick(now_s)
            if sp is not None:
                out.append(sp)
        if (
            self._state == ClientState.PRESTREAM
            and now_s - self._since_s >= c.prestream_s
            and (self.stream.sent > 0 or not self.dialect.stream_before_mode)
            and self._loss_timeout_ready(now_s)
            and (self.engage_when is None or self.engage_when(now_s))
        ):
            hb = v.heartbeat
            if hb is not None and self._in_offboard(hb):
                if hb.armed:
                    self._armed(now_s)
                else:
                    self._goto(ClientState.ARMING,
                               f"vehicle already in {self._offboard}; arming", now_s)  # fmt: skip
                    self._request_arm(now_s)
            else:
                self._goto(
                    ClientState.SET_OFFBOARD, f"requesting {self._offboard}{self._loss_note}", now_s
                )
                self._request_offboard(now_s)
        out += self._command_tick(now_s)
        return out

    def _streaming(self) -> bool:
        """Whether setpoints go out now: in a streaming state, and for a dialect that takes
        no setpoints before its mode is engaged (ArduPilot), only once engaged (a setpoint
        between NAV_TAKEOFF and lift-off would cancel the take-off)."""
        st = self._state
        if st not in _STREAMING:
            return False
        if self.dialect.stream_before_mode:
            return True
        return st in (ClientState.ACTIVE, ClientState.RECOVERING, ClientState.TAKEOFF)

    def _stream_request_tick(self, now_s: float) -> list[Message]:
        """Ask for each of the dialect's streams (SET_MESSAGE_INTERVAL) until one of its
        messages arrives: at most ``param_attempts`` times, ``param_retry_s`` apart."""
        c = self.config
        if self.autopilot is None or now_s < self._next_stream_ask_s:
            return []
        out = []
        for msg_id, hz in self.autopilot.streams:
            k = self._stream_asks.get(msg_id, 0)
            if (msg_id in self._streams_seen and k > 0) or k >= c.param_attempts:
                continue
            self._stream_asks[msg_id] = k + 1
            out.append(
                pk.build_set_message_interval(c.target_system, c.target_component, msg_id, 1e6 / hz)
            )
        self._next_stream_ask_s = now_s + c.param_retry_s
        return out

    def _param_set_tick(self, now_s: float) -> list[Message]:
        c = self.config
        want = self.loss_timeout_wanted_s
        name = self.dialect.loss_timeout_param
        if (
            want is None
            or name is None
            or self.autopilot is None
            or self.loss_timeout_confirmed is not None
            or now_s < self._next_param_set_s
            or self._param_set_asks >= c.param_attempts
        ):
            return []
        self._param_set_asks += 1
        self._next_param_set_s = now_s + c.param_retry_s
        return [
            pk.build_param_set(c.target_system, c.target_component, name, want, pk.PARAM_REAL32)
        ]

    @property
    def _loss_note(self) -> str:
        v = self.loss_timeout_confirmed
        return "" if v is None else f" ({self.dialect.loss_timeout_param} = {v:g} s confirmed)"

    def _loss_timeout_ready(self, now_s: float) -> bool:
        """Whether the setpoint-loss timeout is set (or not asked for); fails the client once
        every attempt went unconfirmed."""
        c = self.config
        name = self.dialect.loss_timeout_param
        want = self.loss_timeout_wanted_s
        if want is None or name is None:
            return True
        if self.loss_timeout_confirmed is not None:
            return True
        if self._param_set_asks >= c.param_attempts and now_s >= self._next_param_set_s:
            got = self.vehicle.params.get(name)
            self._fail(
                f"the vehicle did not confirm {name} = {want:g} s after "
                f"{self._param_set_asks} PARAM_SET (it answered {got!r}); not arming a vehicle "
                "whose setpoint-loss reaction is unknown",
                now_s,
            )
        return False

    def next_wakeup_s(self, now_s: float) -> float:
        """Seconds until the client next has something to do (at most 0.1 s), s."""
        if self._state == ClientState.CONNECTING or self.finished:
            return 0.05
        nxt = min(self._next_heartbeat_s, now_s + 0.1)
        if self._streaming():
            nxt = min(nxt, self._next_sp_s)
        if self._pending is not None:
            nxt = min(nxt, self._pending.next_send_s)
        return max(0.0, nxt - now_s)

    def _stream_tick(self, now_s: float) -> Message | None:
        if self._source_ended or now_s < self._next_sp_s:
            return None
        st = self.stream
        lateness = now_s - self._next_sp_s
        if lateness > 0.5 * self._period:
            st.late += 1
        st.max_lateness_s = max(st.max_lateness_s, lateness)
        self._next_sp_s += self._period
        if now_s - self._next_sp_s > self._period:
            st.skipped += 1
            self._next_sp_s = now_s + self._period
        sp = self.setpoints(now_s)
        if sp is None:
            self._end_source(now_s)
            return None
        try:
            p, v, a = self._to_ned(sp)
        except (TypeError, ValueError) as exc:
            st.source_errors += 1
            st.last_source_error = str(exc)
            return None
        if self._state == ClientState.TAKEOFF:
            if not self._takeoff_handed_over(ned_to_enu(p)):
                st.withheld += 1
                return None  # the autopilot's own take-off climbs on
            why = f"off the ground; armed and in {self._offboard}, streaming"
            self._goto(ClientState.ACTIVE, why, now_s)
        c = self.config
        boot_ms = None if self.vehicle_time_ms is None else self.vehicle_time_ms(now_s)
        if boot_ms is None:
            boot_ms = int((now_s - self._start_s) * 1000.0)
        msg = pk.build_set_position_target_local_ned(
            boot_ms, c.target_system, c.target_component, p, v, a
        )
        st.sent += 1
        if st.first_s is None:
            st.first_s = now_s
        st.last_s = now_s
        return msg

    def _to_ned(self, sp: Iterable[Iterable[float]]) -> tuple[Vector3, Vector3, Vector3]:
        # typed as the source promises; checked as if it promised nothing, since a source is
        # user code and a bad setpoint must be counted and skipped, not crash the stream
        try:
            parts = tuple(sp)
        except TypeError:
            raise ValueError(
                f"setpoint: expected (position, velocity, acceleration), got {sp!r}"
            ) from None
        if len(parts) != 3:
            raise ValueError(f"setpoint: expected 3 parts (position, velocity, acceleration), "
                             f"got {len(parts)}")  # fmt: skip
        out = []
        for part, name in zip(parts, ("position", "velocity", "acceleration"), strict=True):
            vec = [float(x) for x in part]
            if len(vec) == 2:
                alt = self.config.planar_altitude_m
                if alt is None:
                    raise ValueError(f"setpoint.{name}: 2-D setpoint but no planar_altitude_m")
                vec.append(alt if name == "position" else 0.0)
            if len(vec) != 3:
                raise ValueError(f"setpoint.{name}: expected 3 numbers (ENU), got {len(vec)}")
            for k, x in enumerate(vec):
                if not math.isfinite(x):
                    raise ValueError(f"setpoint.{name}[{k}]: must be finite, got {x}")
            out.append(enu_to_ned(vec))
        return out[0], out[1], out[2]

    def _end_source(self, now_s: float) -> None:
        self._source_ended = True
        self._pending = None
        hb = self.vehicle.heartbeat
        land = self.end_action is not None and self.end_action() == "land"
        if land and hb is not None and hb.armed:
            self._goto(ClientState.ENDING, "source ended; streaming stopped; requesting LAND",
                       now_s)  # fmt: skip
            self._request_land(now_s)
        elif self.config.hold_on_end and hb is not None and self._in_offboard(hb):
            hold = self.dialect.mode_name(self.dialect.hold_mode)
            self._goto(ClientState.ENDING,
                       f"source ended; streaming stopped; requesting {hold}", now_s)  # fmt: skip
            self._request_hold(now_s)
        else:
            self._goto(ClientState.DONE, "source ended; streaming stopped", now_s)


# -- the link loop ------------------------------------------------------------------------------


def run_offboard(
    url: str,
    client_or_source: OffboardClient | SetpointSource,
    config: OffboardConfig | None = None,
    *,
    clock: Callable[[], float] = time.monotonic,
    duration_s: float | None = None,
    linger_s: float = 0.0,
    should_stop: Callable[[], bool] | None = None,
    on_status: Callable[[ClientStatus], None] | None = None,
    on_telemetry: Callable[[VehicleTelemetry], None] | None = None,
) -> tuple[OffboardClient, LinkStats]:
    """Run an offboard client on a MAVLink link until it finishes, duration_s passes or
    should_stop().

    url: pymavlink connection string (``udpin:127.0.0.1:14540`` listens for the vehicle).
    client_or_source: an :class:`OffboardClient`, or a setpoint source to build one with
        ``config``, ``on_status`` and ``on_telemetry``.
    clock: monotonic time source, s.  duration_s: bound on the run, s.
    linger_s: keep receiving (telemetry) this long after the client finishes, s.
    Returns the client (its ``status``, ``stream`` and ``history``) and the link statistics.
    """
    start = clock()
    if isinstance(client_or_source, OffboardClient):
        client = client_or_source
    else:
        client = OffboardClient(
            client_or_source, config, now_s=start, on_status=on_status, on_telemetry=on_telemetry
        )
    c = client.config
    conn = open_link(url, c.system_id, c.component_id)
    stats = LinkStats()
    out = Outbox(c.system_id, c.component_id, conn.write)
    cpu0 = time.thread_time()
    finished_at: float | None = None
    try:
        while True:
            now = clock()
            if duration_s is not None and now - start >= duration_s:
                break
            if should_stop is not None and should_stop():
                break
            if client.finished:
                finished_at = now if finished_at is None else finished_at
                if now - finished_at >= linger_s:
                    break
            for m in receive_all(conn, stats):
                client.handle(m, clock())
            now = clock()
            out.send(client.tick(now))
            wait_readable(conn, client.next_wakeup_s(clock()))
    finally:
        conn.close()
        stats.packets_sent = out.sent
        stats.cpu_s = time.thread_time() - cpu0
        stats.wall_s = clock() - start
    return client, stats
