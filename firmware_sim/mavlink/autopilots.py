"""The autopilots a bridge flies, as one small table: how each names its modes, enters the mode
that follows external setpoints, takes off, holds and lands.

The offboard client (:mod:`firmware_sim.mavlink.offboard`) is one state machine; what differs
between PX4 and ArduPilot is data here, picked from the vehicle's HEARTBEAT (its ``autopilot``
field: ``MAV_AUTOPILOT_PX4`` 12, ``MAV_AUTOPILOT_ARDUPILOTMEGA`` 3) or named by the user
(``fleet bridge --autopilot``).

============================  =================================  ==================================
                              PX4                                ArduCopter
============================  =================================  ==================================
HEARTBEAT.custom_mode         ``main << 16 | sub << 24``         the mode number
mode for external setpoints   OFFBOARD (main 6)                  GUIDED (4)
DO_SET_MODE                   param1 1, param2 main, param3 sub  param1 1, param2 the mode number
before the mode               a setpoint stream (> 2 Hz)         nothing
take-off from the ground      the setpoints themselves           MAV_CMD_NAV_TAKEOFF, then setpoints
hold at the end               HOLD (AUTO.LOITER)                 BRAKE (17): stops and holds,
                                                                 whatever the RC sticks say
land at the end               MAV_CMD_NAV_LAND                   LAND (9)
setpoint loss                 COM_OF_LOSS_T, then failsafe       GUID_TIMEOUT: velocity and
                                                                 acceleration targets dropped,
                                                                 it holds the last position
streams                       sent by default                    asked for (SET_MESSAGE_INTERVAL)
arming before the EKF is      TEMPORARILY_REJECTED               FAILED ("Need Position Estimate")
ready
============================  =================================  ==================================

Everything here is data and pure functions (no clock, no socket); numpy-free.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from firmware_sim.mavlink import packets as pk
from firmware_sim.vehicle_profile import ARDUPILOT_LIMIT_PARAMS

mav = pk.mav

AUTOPILOT_PX4 = mav.MAV_AUTOPILOT_PX4
"""HEARTBEAT.autopilot of PX4 (12)."""
AUTOPILOT_ARDUPILOT = mav.MAV_AUTOPILOT_ARDUPILOTMEGA
"""HEARTBEAT.autopilot of ArduPilot (3)."""

ARDUCOPTER_MODES = {
    0: "STABILIZE",
    2: "ALT_HOLD",
    3: "AUTO",
    4: "GUIDED",
    5: "LOITER",
    6: "RTL",
    9: "LAND",
    16: "POSHOLD",
    17: "BRAKE",
    20: "GUIDED_NOGPS",
    21: "SMART_RTL",
}
"""ArduCopter's mode numbers (HEARTBEAT.custom_mode) and names, those a bridge may meet."""

COPTER_GUIDED = 4
COPTER_RTL = 6
COPTER_LAND = 9
COPTER_BRAKE = 17


class AutopilotError(ValueError):
    """An autopilot name or HEARTBEAT the bridge cannot fly; the message says what would."""


@dataclass(frozen=True)
class Autopilot:
    """One autopilot's dialect: the table's column (module doc)."""

    name: str
    """``px4`` or ``ardupilot``: what ``--autopilot`` takes."""
    heartbeat_autopilot: int
    """Its HEARTBEAT.autopilot value (MAV_AUTOPILOT)."""
    offboard_mode: int
    """custom_mode of the mode that follows external setpoints."""
    hold_mode: int
    """custom_mode of the mode asked for when the setpoints end without a landing."""
    land_mode: int | None
    """custom_mode of the landing mode, asked for with DO_SET_MODE; None: MAV_CMD_NAV_LAND."""
    mode_names: Callable[[int], str]
    """custom_mode -> a readable name."""
    set_mode_params: Callable[[int], tuple[float, float, float]]
    """custom_mode -> DO_SET_MODE's param1..param3."""
    stream_before_mode: bool
    """Whether setpoints must stream before the mode is asked for (PX4 refuses OFFBOARD
    without them)."""
    takeoff_command: bool
    """Whether a vehicle on the ground needs MAV_CMD_NAV_TAKEOFF before it follows setpoints
    (ArduCopter keeps a landed vehicle's motors at idle whatever the setpoint)."""
    arm_retry_results: frozenset[int]
    """COMMAND_ACK results of an arm request that mean "not yet" (retried for
    ``arm_settle_s``), not "never"."""
    streams: tuple[tuple[int, float], ...] = ()
    """(message id, rate Hz) the bridge asks the vehicle to send (SET_MESSAGE_INTERVAL);
    empty: it sends them unasked."""
    loss_timeout_param: str | None = None
    """The parameter that sets how long the vehicle follows the last setpoint when no new one
    arrives, s, before its own reaction (set by the bridge when the client's
    ``setpoint_loss_timeout_s`` is given)."""
    default_loss_timeout_s: float | None = None
    """The setpoint-loss timeout the bridge sets when none is given, s (None: the vehicle's
    own)."""
    arm_lead_s: float = 3.0
    """How long before a ground start's t = 0 it is armed, s: PX4 takes off from the
    setpoints at once; ArduPilot first spools up and climbs on its own take-off (about 4 s to
    0.8 m), hovering at ``takeoff_height_m`` until the map's climb reaches it."""
    thrust_params: tuple[tuple[str, str | None], ...] = ()
    """Parameters that give the airframe's maximum thrust (see
    :attr:`firmware_sim.mavlink.offboard.OffboardConfig.thrust_params`)."""

    param_c_cast: bool = False
    """Whether its integer parameters travel as the float's value (ArduPilot's C-cast
    encoding), not PX4's bytewise one."""
    limit_param_names: tuple[tuple[str, str], ...] = ()
    """(PX4 parameter, this autopilot's) for the controller limits a bridge reads
    (``limit_params`` are named as PX4's)."""

    def limit_param(self, px4_name: str) -> str:
        """This autopilot's name of the controller limit PX4 calls px4_name (itself when none)."""
        return dict(self.limit_param_names).get(px4_name, px4_name)

    def mode_name(self, custom_mode: int) -> str:
        """The mode's readable name (``OFFBOARD``, ``GUIDED``, ...)."""
        return self.mode_names(custom_mode)

    def is_offboard(self, custom_mode: int) -> bool:
        """Whether custom_mode is the mode that follows external setpoints."""
        return custom_mode == self.offboard_mode

    def build_set_mode(
        self, target_system: int, target_component: int, custom_mode: int, confirmation: int = 0
    ) -> pk.Message:
        """MAV_CMD_DO_SET_MODE to custom_mode, in this autopilot's parameters."""
        return pk.build_command_long(
            target_system,
            target_component,
            mav.MAV_CMD_DO_SET_MODE,
            self.set_mode_params(custom_mode),
            confirmation,
        )

    @property
    def offboard_name(self) -> str:
        """The name of the mode that follows external setpoints."""
        return self.mode_name(self.offboard_mode)


def _px4_name(custom_mode: int) -> str:
    return pk.Px4Mode.from_custom_mode(custom_mode).name


def _px4_set_mode(custom_mode: int) -> tuple[float, float, float]:
    m = pk.Px4Mode.from_custom_mode(custom_mode)
    return float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(m.main), float(m.sub)


def _copter_name(custom_mode: int) -> str:
    return ARDUCOPTER_MODES.get(custom_mode, f"mode {custom_mode}")


def _copter_set_mode(custom_mode: int) -> tuple[float, float, float]:
    return float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(custom_mode), 0.0


PX4 = Autopilot(
    name="px4",
    heartbeat_autopilot=AUTOPILOT_PX4,
    offboard_mode=pk.OFFBOARD.custom_mode,
    hold_mode=pk.HOLD.custom_mode,
    land_mode=None,
    mode_names=_px4_name,
    set_mode_params=_px4_set_mode,
    stream_before_mode=True,
    takeoff_command=False,
    arm_retry_results=frozenset({mav.MAV_RESULT_TEMPORARILY_REJECTED}),
    loss_timeout_param="COM_OF_LOSS_T",
    thrust_params=(("SIH_T_MAX", "CA_ROTOR_COUNT"), ("SIM_THR_MAX_N", None)),
)
"""PX4 (and the simulated vehicle, which speaks PX4's dialect)."""

ARDUPILOT = Autopilot(
    name="ardupilot",
    heartbeat_autopilot=AUTOPILOT_ARDUPILOT,
    offboard_mode=COPTER_GUIDED,
    hold_mode=COPTER_BRAKE,
    land_mode=COPTER_LAND,
    mode_names=_copter_name,
    set_mode_params=_copter_set_mode,
    stream_before_mode=False,
    takeoff_command=True,
    arm_retry_results=frozenset({mav.MAV_RESULT_TEMPORARILY_REJECTED, mav.MAV_RESULT_FAILED}),
    streams=(
        (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 30.0),
        (mav.MAVLINK_MSG_ID_ATTITUDE_TARGET, 30.0),
        (mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 2.0),
        (mav.MAVLINK_MSG_ID_HOME_POSITION, 0.5),
        (mav.MAVLINK_MSG_ID_SYSTEM_TIME, 1.0),
    ),
    loss_timeout_param="GUID_TIMEOUT",
    default_loss_timeout_s=1.0,
    arm_lead_s=6.0,
    limit_param_names=tuple((row[3], row[0]) for row in ARDUPILOT_LIMIT_PARAMS),
    param_c_cast=True,
)
"""ArduCopter (GUIDED)."""

AUTOPILOTS = {a.name: a for a in (PX4, ARDUPILOT)}
"""Every dialect by its ``--autopilot`` name."""

AUTOPILOT_CHOICES = ("auto", *AUTOPILOTS)
"""What ``--autopilot`` takes: ``auto`` (from the HEARTBEAT) or a dialect's name."""


def autopilot_named(name: str) -> Autopilot | None:
    """The dialect named (``px4``, ``ardupilot``); None for ``auto``."""
    if name == "auto":
        return None
    try:
        return AUTOPILOTS[name]
    except KeyError:
        raise AutopilotError(
            f"autopilot: {name!r} is not one the bridge flies; give one of "
            f"{', '.join(AUTOPILOT_CHOICES)}"
        ) from None


def autopilot_of(heartbeat: pk.Heartbeat) -> Autopilot:
    """The dialect of the vehicle that sent heartbeat (its ``autopilot`` field)."""
    for a in AUTOPILOTS.values():
        if heartbeat.autopilot == a.heartbeat_autopilot:
            return a
    raise AutopilotError(
        f"the vehicle's HEARTBEAT says autopilot {heartbeat.autopilot} (MAV_AUTOPILOT), which "
        f"the bridge does not fly: it flies PX4 ({AUTOPILOT_PX4}) and ArduPilot "
        f"({AUTOPILOT_ARDUPILOT}); give --autopilot px4 or ardupilot to fly it as one of them"
    )


def build_nav_takeoff(
    target_system: int, target_component: int, height_m: float, confirmation: int = 0
) -> pk.Message:
    """MAV_CMD_NAV_TAKEOFF (22) as ArduCopter takes it in GUIDED: param7 the height to climb
    to above home, m (its other parameters unused: 0)."""
    return pk.build_command_long(
        target_system,
        target_component,
        mav.MAV_CMD_NAV_TAKEOFF,
        (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(height_m)),
        confirmation,
    )
