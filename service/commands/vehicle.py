"""``fleet vehicle``: a simulated PX4 multirotor on a MAVLink 2 link.

Exit status: 0 after ``--duration-s`` or on SIGTERM / Ctrl-C (or once ``--write-signing-key``
wrote its key), 2 on bad input.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
from typing import TYPE_CHECKING, cast

if TYPE_CHECKING:  # imported inside the command at run time: pymavlink loads only when used
    from firmware_sim.mavlink.vehicle import Geofence, VehicleConfig

EXIT_OK = 0
EXIT_BAD_INPUT = 2

DEFAULTS: dict[str, object] = {
    "mass_kg": 1.5,
    "min_thrust_N": None,
    "max_thrust_N": None,
    "drag_N_per_mps": 0.0,
    "controller": "simple",
    "position_noise_m": 0.0,
    "ground_z_m": 0.0,
    "health_settle_s": 0.0,
    "disarm_land_s": -1.0,
    "disarm_preflight_s": -1.0,
    "clock_rate": 1.0,
    "max_speed_xy": None,
    "max_climb": None,
    "max_descent": None,
}
"""The options' values when neither they nor --like-px4 are given (speed limits None: the
controller's, 12 / 12 / 12 m/s for simple, PX4's 12 / 3 / 1.5 for px4)."""

LIKE_PX4: dict[str, object] = {
    "mass_kg": 1.0,
    "min_thrust_N": 2.4,
    "max_thrust_N": 20.0,
    "drag_N_per_mps": 1.0,
    "controller": "px4",
    "position_noise_m": 0.3,
    "ground_z_m": 0.0,
    "health_settle_s": 5.0,
    "disarm_land_s": 2.0,
    "disarm_preflight_s": 10.0,
    "clock_rate": 0.985,
    "max_speed_xy": 12.0,
    "max_climb": 3.0,
    "max_descent": 1.5,
}
"""--like-px4: PX4 SITL's values: its SIH quadrotor (SIH_MASS 1 kg, 4 x SIH_T_MAX 5 N, MPC_THR_MIN
0.12 of it, SIH_KDV 1 N/(m/s)), COM_DISARM_LAND and COM_DISARM_PRFLT as PX4 sets them; the
noise, the settling time and the clock rate as measured (docs/mavlink.md); PX4's MPC_XY_VEL_MAX,
MPC_Z_VEL_MAX_UP and MPC_Z_VEL_MAX_DN defaults."""


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``vehicle`` to the ``fleet`` parser."""
    p = sub.add_parser(
        "vehicle",
        help="run a simulated PX4 multirotor on a MAVLink link",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Run a simulated PX4-like quadrotor that speaks MAVLink 2 (common dialect) on one\n"
            "link, as far as a ground station or an offboard client can tell: HEARTBEAT at 1 Hz,\n"
            "COMMAND_ACK for every command, arm/disarm, OFFBOARD and HOLD, the usual telemetry\n"
            "and the parameter protocol.  It flies SET_POSITION_TARGET_LOCAL_NED setpoints with\n"
            "the fleet's thrust-limited multirotor model.  PX4's offboard rules apply: OFFBOARD\n"
            "is refused until setpoints have streamed at > 2 Hz for SIM_OF_WARMUP_T (0.5 s),\n"
            "and when they stop for COM_OF_LOSS_T (1.0 s) the vehicle switches to HOLD.\n"
            "As PX4 does, it answers TIMESYNC and sends TIMESYNC (10 Hz) and PING (1 Hz)\n"
            "requests of its own; --clock-rate makes its clock drift from wall time.\n"
            "MAV_CMD_NAV_TAKEOFF climbs to MIS_TAKEOFF_ALT (2.5 m) and holds; MAV_CMD_NAV_LAND\n"
            "descends at MPC_LAND_SPEED; EXTENDED_SYS_STATE reports the landed state.\n"
            "\n"
            "To imitate PX4 SITL more closely (docs/mavlink.md, 'fleet vehicle against PX4'):\n"
            "--controller px4 (PX4's cascaded position controller: velocity and tilt limits,\n"
            "lag), --position-noise-m, --ground-z-m, --health-settle-s (arming\n"
            "TEMPORARILY_REJECTED until then), --disarm-land-s and --disarm-preflight-s\n"
            "(COM_DISARM_LAND, COM_DISARM_PRFLT), or --like-px4 for all of PX4's values.\n"
            "\n"
            "Unsafe setpoints are refused (docs/vehicle_safety.md): outside the geofence\n"
            "(--geofence-box / --geofence-polygon, --geofence-floor-m / --geofence-ceiling-m,\n"
            "--gf-max-hor-dist / --gf-max-ver-dist; no fence unless given), non-finite, or\n"
            "absurd (position beyond 1e5 m, velocity over twice the speed limit, acceleration\n"
            "over twice what the thrust gives); the vehicle then switches to HOLD where it is\n"
            "(GF_ACTION 2, PX4's default) and says so in one STATUSTEXT.  The velocity the\n"
            "position controller commands is limited to --max-speed-xy / --max-climb /\n"
            "--max-descent (MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP/DN).\n"
            "\n"
            "MAVLink 2 signing (docs/mavlink.md, 'Signing'): with --signing-key KEYFILE the\n"
            "vehicle signs what it sends and ignores every frame without a good signature\n"
            "(commands, setpoints, anything: counted in SIM_SIGN_UNSIG / SIM_SIGN_BAD and\n"
            "reported in STATUSTEXT, at most once a second).  Without one any peer that\n"
            "reaches the link can arm it, switch its mode and fly it (a warning says so).\n"
            "--write-signing-key PATH makes a new key file (64 hex characters, mode 0600).\n"
            "\n"
            "The local frame's origin is --home (on the ground, z = 0); --start places the\n"
            "vehicle in it.  See docs/mavlink.md."
        ),
        epilog=(
            "examples:\n"
            "  fleet vehicle --mavlink udpout:127.0.0.1:14540 --sysid 1\n"
            "      send to a client listening on UDP 14540 (MAVSDK udpin://0.0.0.0:14540,\n"
            "      QGroundControl, or a fleet bridge)\n"
            "  fleet vehicle --mavlink udpout:127.0.0.1:14541 --sysid 2 --start 4,0,0 \\\n"
            "      --mass-kg 1.2 --max-thrust-N 30\n"
            "  fleet vehicle --write-signing-key uav1.key\n"
            "      a new signing key (then --signing-key uav1.key here and on fleet bridge)\n"
        ),
    )
    p.add_argument(
        "--mavlink",
        default=None,
        metavar="URL",
        help="pymavlink connection string, e.g. udpout:127.0.0.1:14540 (send to a "
        "listening client), udpin:0.0.0.0:14550 (listen), tcp:HOST:PORT (required, but for "
        "--write-signing-key)",
    )
    p.add_argument(
        "--signing-key",
        default=None,
        metavar="KEYFILE",
        help="MAVLink 2 signing key file (64 hex characters or 32 raw bytes, mode 0600; the "
        "same as the bridge's): sign what the vehicle sends, ignore every unsigned or badly "
        "signed frame (default: unsigned, any peer may command the vehicle)",
    )
    p.add_argument(
        "--write-signing-key",
        default=None,
        metavar="PATH",
        help="write a new random signing key to PATH (a new file, mode 0600, 64 hex "
        "characters) and exit; PATH is never overwritten",
    )
    p.add_argument(
        "--sysid",
        type=int,
        default=1,
        metavar="N",
        help="MAVLink system id, 1..255 (default 1); the autopilot is component 1",
    )
    p.add_argument(
        "--dim",
        type=int,
        default=3,
        choices=(3,),
        help="space dimension; MAVLink vehicles are 3-D multirotors (default 3)",
    )
    p.add_argument(
        "--mass-kg",
        type=float,
        default=None,
        metavar="KG",
        help="vehicle mass, kg (default 1.5; 1 with --like-px4)",
    )
    p.add_argument(
        "--min-thrust-N",
        type=float,
        default=None,
        metavar="N",
        help="minimum thrust, N (default 0.1 m g; 2.4 with --like-px4)",
    )
    p.add_argument(
        "--max-thrust-N",
        type=float,
        default=None,
        metavar="N",
        help="maximum thrust, N (default 2 m g; 20 with --like-px4); must exceed the hover "
        "thrust m g",
    )
    p.add_argument(
        "--home",
        default=None,
        metavar="LAT,LON,ALT",
        help="home: latitude deg, longitude deg, altitude m AMSL "
        "(default PX4 SITL's 47.397742,8.545594,488)",
    )
    p.add_argument(
        "--start",
        default=None,
        metavar="E,N,U",
        help="start position in the local frame, m, ENU, U >= the ground (default 0,0 on the "
        "ground: 0,0,0 unless --ground-z-m)",
    )
    p.add_argument(
        "--loss-timeout-s",
        type=float,
        default=1.0,
        metavar="S",
        help="COM_OF_LOSS_T: offboard loss timeout, s (default 1.0)",
    )
    p.add_argument(
        "--refuse-arming",
        type=int,
        default=0,
        metavar="N",
        help="SIM_ARM_REFUSE: refuse the first N arming requests, -1 all (testing)",
    )
    p.add_argument(
        "--clock-rate",
        type=float,
        default=None,
        metavar="R",
        help="the vehicle's clock (time_boot_ms, TIMESYNC) runs R seconds per wall second, "
        "0.5..2 (default 1; PX4 SITL's lockstep clock ran at about 0.985)",
    )
    p.add_argument(
        "--controller",
        choices=("simple", "px4"),
        default=None,
        help="position controller: simple (the fleet's PD law, tight tracking; default) or px4 "
        "(PX4's cascaded mc_pos_control with its default gains, velocity and tilt limits)",
    )
    p.add_argument(
        "--drag",
        dest="drag_N_per_mps",
        type=float,
        default=None,
        metavar="N_PER_MPS",
        help="linear air drag, N per m/s, with --controller px4 (default 0; PX4 SITL's SIH: 1)",
    )
    p.add_argument(
        "--position-noise-m",
        type=float,
        default=None,
        metavar="M",
        help="standard deviation of the reported position's error, m per axis, a slow "
        "random walk (time constant 5 s) as an EKF on GPS wanders (default 0)",
    )
    p.add_argument(
        "--ground-z-m",
        type=float,
        default=None,
        metavar="M",
        help="local z (ENU, up) of the ground, m: a vehicle on the ground reports it, and "
        "HOME_POSITION says so (default 0; PX4's EKF put it between -0.66 and +0.55)",
    )
    p.add_argument(
        "--health-settle-s",
        type=float,
        default=None,
        metavar="S",
        help="arming answered TEMPORARILY_REJECTED for this long after start, s, as PX4's "
        "health checks do until EKF2 settles (default 0)",
    )
    p.add_argument(
        "--disarm-land-s",
        type=float,
        default=None,
        metavar="S",
        help="COM_DISARM_LAND: disarm this long after landing is detected, s; < 0 never "
        "(default -1; PX4's 2)",
    )
    p.add_argument(
        "--disarm-preflight-s",
        type=float,
        default=None,
        metavar="S",
        help="COM_DISARM_PRFLT: disarm this long after arming without taking off, s; < 0 "
        "never (default -1; PX4's 10)",
    )
    p.add_argument(
        "--max-speed-xy",
        type=float,
        default=None,
        metavar="MPS",
        help="MPC_XY_VEL_MAX: horizontal velocity the position controller may command, m/s "
        "(default 12; PX4's 12)",
    )
    p.add_argument(
        "--max-climb",
        type=float,
        default=None,
        metavar="MPS",
        help="MPC_Z_VEL_MAX_UP: climb rate it may command, m/s (default 12 with --controller "
        "simple, 3 with px4; PX4's 3)",
    )
    p.add_argument(
        "--max-descent",
        type=float,
        default=None,
        metavar="MPS",
        help="MPC_Z_VEL_MAX_DN: descent rate it may command, m/s (default 12 with --controller "
        "simple, 1.5 with px4; PX4's 1.5)",
    )
    p.add_argument(
        "--geofence-box",
        default=None,
        metavar="E0,N0,E1,N1",
        help="geofence: the box between these corners, m in the local frame (ENU)",
    )
    p.add_argument(
        "--geofence-polygon",
        default=None,
        metavar="E,N;E,N;...",
        help="geofence: this polygon (at least 3 vertices in order), m in the local frame",
    )
    p.add_argument(
        "--geofence-floor-m",
        type=float,
        default=None,
        metavar="Z",
        help="geofence floor, local z (ENU, up), m: setpoints below it are refused",
    )
    p.add_argument(
        "--geofence-ceiling-m",
        type=float,
        default=None,
        metavar="Z",
        help="geofence ceiling, local z (ENU, up), m",
    )
    p.add_argument(
        "--gf-max-hor-dist",
        type=float,
        default=0.0,
        metavar="M",
        help="GF_MAX_HOR_DIST: largest horizontal distance from home, m (default 0: off)",
    )
    p.add_argument(
        "--gf-max-ver-dist",
        type=float,
        default=0.0,
        metavar="M",
        help="GF_MAX_VER_DIST: largest height above home, m (default 0: off)",
    )
    p.add_argument(
        "--gf-action",
        type=int,
        choices=(1, 2),
        default=2,
        help="GF_ACTION on a refused setpoint or a breach: 1 warn only, 2 switch to HOLD "
        "(default 2, PX4's)",
    )
    p.add_argument(
        "--like-px4",
        action="store_true",
        help="PX4 SITL's measured behaviour for every option not given: --mass-kg 1 "
        "--min-thrust-N 2.4 --max-thrust-N 20 --drag 1 --controller px4 "
        f"--position-noise-m {LIKE_PX4['position_noise_m']} --health-settle-s "
        f"{LIKE_PX4['health_settle_s']} --disarm-land-s {LIKE_PX4['disarm_land_s']} "
        f"--disarm-preflight-s {LIKE_PX4['disarm_preflight_s']} --clock-rate "
        f"{LIKE_PX4['clock_rate']} --max-speed-xy 12 --max-climb 3 --max-descent 1.5",
    )
    p.add_argument(
        "--duration-s",
        type=float,
        default=None,
        metavar="S",
        help="stop after this many seconds (default: run until SIGTERM / Ctrl-C)",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=cmd_vehicle)


def _numbers(text: str, count: int, option: str, meaning: str) -> tuple[float, ...]:
    try:
        values = tuple(float(x) for x in text.split(","))
    except ValueError:
        values = ()
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{option}: expected {meaning}, got {text!r}")
    return values


def _maybe(value: object) -> float | None:
    return None if value is None else float(value)  # type: ignore[arg-type]


def _geofence(args: argparse.Namespace) -> Geofence:
    """The fence the flags give (no fence when none is given)."""
    from firmware_sim.mavlink.vehicle import Geofence

    if args.geofence_box is not None and args.geofence_polygon is not None:
        raise ValueError("--geofence-box, --geofence-polygon: give one of them, not both")
    polygon: tuple[tuple[float, float], ...] = ()
    if args.geofence_box is not None:
        e0, n0, e1, n1 = _numbers(args.geofence_box, 4, "--geofence-box", "E0,N0,E1,N1 (m)")
        if e0 == e1 or n0 == n1:
            raise ValueError(f"--geofence-box: the corners must differ in E and N, got "
                             f"{args.geofence_box!r}")  # fmt: skip
        lo_e, hi_e, lo_n, hi_n = min(e0, e1), max(e0, e1), min(n0, n1), max(n0, n1)
        polygon = ((lo_e, lo_n), (hi_e, lo_n), (hi_e, hi_n), (lo_e, hi_n))
    if args.geofence_polygon is not None:
        polygon = tuple(
            cast(tuple[float, float], _numbers(v, 2, "--geofence-polygon", "E,N;E,N;... (m)"))
            for v in args.geofence_polygon.split(";")
        )
    try:
        return Geofence(
            polygon=polygon,
            min_z_m=args.geofence_floor_m,
            max_z_m=args.geofence_ceiling_m,
            max_hor_dist_m=args.gf_max_hor_dist,
            max_ver_dist_m=args.gf_max_ver_dist,
        )
    except ValueError as exc:
        raise ValueError(f"--geofence-*/--gf-*: {exc}") from None


def _config(args: argparse.Namespace) -> VehicleConfig:
    from firmware_sim.mavlink.frames import GeoPoint
    from firmware_sim.mavlink.vehicle import (
        DEFAULT_HOME,
        PX4_SPEED_LIMITS_MPS,
        SIMPLE_SPEED_LIMITS_MPS,
        SpeedLimits,
        VehicleConfig,
    )

    home = DEFAULT_HOME
    if args.home is not None:
        lat, lon, alt = _numbers(args.home, 3, "--home", "LAT,LON,ALT (deg, deg, m)")
        try:
            home = GeoPoint(lat, lon, alt)
        except ValueError as exc:
            raise ValueError(f"--home: {exc}") from None
    chosen = LIKE_PX4 if args.like_px4 else DEFAULTS
    opt = {k: (getattr(args, k) if getattr(args, k) is not None else v) for k, v in chosen.items()}
    ground = float(opt["ground_z_m"])  # type: ignore[arg-type]
    if not (math.isfinite(ground) and abs(ground) <= 100):
        raise ValueError(f"--ground-z-m: must be in [-100, 100] m, got {ground}")
    if args.start is None:
        e, n, u = 0.0, 0.0, ground
    else:
        e, n, u = _numbers(args.start, 3, "--start", "E,N,U in metres")
    if u < ground:
        raise ValueError(f"--start: U must be >= the ground ({ground} m, --ground-z-m), got {u}")
    if not 1 <= args.sysid <= 255:
        raise ValueError(f"--sysid: must be 1..255, got {args.sysid}")
    if not (math.isfinite(args.loss_timeout_s) and 0.1 <= args.loss_timeout_s <= 60):
        raise ValueError(f"--loss-timeout-s: must be in [0.1, 60] s, got {args.loss_timeout_s}")
    if args.duration_s is not None and not args.duration_s > 0:
        raise ValueError(f"--duration-s: must be > 0, got {args.duration_s}")
    clock_rate = float(opt["clock_rate"])  # type: ignore[arg-type]
    if not (math.isfinite(clock_rate) and 0.5 <= clock_rate <= 2.0):
        raise ValueError(f"--clock-rate: must be in [0.5, 2] (1 = exact), got {clock_rate}")
    checks = (
        ("position_noise_m", "--position-noise-m", 0.0, 10.0),
        ("health_settle_s", "--health-settle-s", 0.0, 600.0),
        ("disarm_land_s", "--disarm-land-s", -1.0, 60.0),
        ("disarm_preflight_s", "--disarm-preflight-s", -1.0, 600.0),
    )
    for key, option, lo, hi in checks:
        v = float(opt[key])  # type: ignore[arg-type]
        if not (math.isfinite(v) and lo <= v <= hi):
            raise ValueError(f"{option}: must be in [{lo:g}, {hi:g}], got {v}")
    speeds = ("max_speed_xy", "max_climb", "max_descent")
    limits = None
    if any(opt[k] is not None for k in speeds):
        base = PX4_SPEED_LIMITS_MPS if opt["controller"] == "px4" else SIMPLE_SPEED_LIMITS_MPS
        values: list[float] = []
        for k, default in zip(speeds, base, strict=True):
            given = opt[k]
            v = default if given is None else float(given)  # type: ignore[arg-type]
            if not (math.isfinite(v) and 0.1 <= v <= 100.0):
                raise ValueError(f"--{k.replace('_', '-')}: must be in [0.1, 100] m/s, got {v}")
            values.append(v)
        limits = SpeedLimits(*values)
    fence = _geofence(args)
    if fence.violation((e, n, u), ground, floor=False) is not None:
        raise ValueError(
            f"--start: {e:g},{n:g},{u:g} is outside the geofence "
            f"({fence.violation((e, n, u), ground, floor=False)})"
        )
    return VehicleConfig(
        system_id=args.sysid,
        mass_kg=float(opt["mass_kg"]),  # type: ignore[arg-type]
        min_thrust_N=_maybe(opt["min_thrust_N"]),
        max_thrust_N=_maybe(opt["max_thrust_N"]),
        drag_N_per_mps=float(opt["drag_N_per_mps"]),  # type: ignore[arg-type]
        home=home,
        start_enu=(e, n, u),
        loss_timeout_s=args.loss_timeout_s,
        refuse_arming=args.refuse_arming,
        clock_rate=clock_rate,
        controller=str(opt["controller"]),
        position_noise_m=float(opt["position_noise_m"]),  # type: ignore[arg-type]
        ground_z_m=ground,
        health_settle_s=float(opt["health_settle_s"]),  # type: ignore[arg-type]
        disarm_land_s=float(opt["disarm_land_s"]),  # type: ignore[arg-type]
        disarm_preflight_s=float(opt["disarm_preflight_s"]),  # type: ignore[arg-type]
        speed_limits=limits,
        geofence=fence,
        gf_action=args.gf_action,
    )


def cmd_vehicle(args: argparse.Namespace) -> int:
    """Run ``fleet vehicle``."""
    from firmware_sim.mavlink.signing import (
        LinkSigning,
        SigningKeyError,
        load_signing_key,
        write_signing_key,
    )
    from firmware_sim.mavlink.vehicle import SimulatedPX4, run_vehicle
    from firmware_sim.vehicles import VehicleConfigError

    if args.write_signing_key is not None:
        try:
            key = write_signing_key(args.write_signing_key)
        except SigningKeyError as exc:
            print(f"fleet vehicle: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
        print(
            f"fleet vehicle: wrote a new signing key to {args.write_signing_key} (mode 0600, "
            f"fingerprint {LinkSigning(key).fingerprint}); give it to fleet vehicle and fleet "
            "bridge with --signing-key, and to the autopilot (docs/mavlink.md, 'Signing')",
            file=sys.stderr,
        )
        return EXIT_OK
    if args.mavlink is None:
        print(
            "fleet vehicle: --mavlink: required (e.g. udpout:127.0.0.1:14540), but with "
            "--write-signing-key",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    signing = None
    try:
        if args.signing_key is not None:
            signing = LinkSigning(load_signing_key(args.signing_key))
        config = _config(args)
        SimulatedPX4(config, 0.0)  # builds the model: checks mass and thrust limits
    except VehicleConfigError as exc:
        print(
            f"fleet vehicle: {exc} (set by --mass-kg, --min-thrust-N, --max-thrust-N)",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    except ValueError as exc:  # SigningKeyError too
        print(f"fleet vehicle: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if signing is None:
        print(
            "fleet vehicle: WARNING: no --signing-key: MAVLink is unsigned, so any peer that "
            "reaches this link can arm the vehicle, change its mode and fly it; give "
            "--signing-key KEYFILE (fleet vehicle --write-signing-key PATH makes one)",
            file=sys.stderr,
            flush=True,
        )

    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    previous = signal.signal(signal.SIGTERM, on_signal)

    def ready(px4: SimulatedPX4) -> None:
        if not args.quiet:
            m = px4.model
            lim = px4.speed_limits
            print(
                f"fleet vehicle: system {config.system_id} on {args.mavlink}; mass {m.mass_kg} kg, "
                f"thrust {m.min_thrust_N:.2f}..{m.max_thrust_N:.2f} N; controller "
                f"{config.controller}; home "
                f"{config.home.lat_deg},{config.home.lon_deg},{config.home.alt_m}; speed limits "
                f"{lim.xy_mps:g} / {lim.up_mps:g} / {lim.down_mps:g} m/s; geofence "
                f"{'on' if px4.geofence.active else 'off'}; signing "
                f"{'on, key ' + signing.fingerprint if signing is not None else 'OFF'}",
                file=sys.stderr,
                flush=True,
            )

    try:
        px4, stats = run_vehicle(
            args.mavlink,
            config,
            duration_s=args.duration_s,
            should_stop=stop.is_set,
            on_ready=ready,
            signing=signing,
        )
    except KeyboardInterrupt:
        return EXIT_OK
    except OSError as exc:
        print(f"fleet vehicle: --mavlink {args.mavlink}: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    finally:
        signal.signal(signal.SIGTERM, previous)
    if not args.quiet:
        c = px4.counters
        print(
            f"fleet vehicle: stopped after {stats.wall_s:.1f} s; setpoints {c.setpoints_received} "
            f"flown, {c.setpoints_dropped} dropped, {c.setpoints_refused} refused as unsafe"
            f"{' (last: ' + c.last_refusal_reason + ')' if c.setpoints_refused else ''}; "
            f"geofence breaches {c.fence_breaches}; offboard losses {c.offboard_losses}; "
            f"{_signing_summary(px4, signing is not None)}; CPU {stats.cpu_s:.2f} s",
            file=sys.stderr,
        )
    return EXIT_OK


def _signing_summary(px4: object, signed: bool) -> str:
    """``signing on: ignored N unsigned, M badly signed frames (last: ...)`` or ``unsigned``."""
    if not signed:
        return "unsigned"
    c = px4.counters  # type: ignore[attr-defined]
    last = f" (last: {c.last_signing_refusal})" if c.last_signing_refusal else ""
    return (
        f"signing on: ignored {c.unsigned_refused} unsigned and {c.bad_signature_refused} badly "
        f"signed or replayed frames{last}"
    )
