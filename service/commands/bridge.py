"""``fleet bridge``: fly one MAVLink autopilot from the fleet's signed map.

Exit status: 0 when stopped (SIGTERM, Ctrl-C, ``--duration-s``), 2 on bad options, 3 when no
router could be reached, 4 when the vehicle could not be flown within the retry bounds.

Imports stay inside the functions: the bridge runs on an onboard computer next to the autopilot,
and needs only the firmware side (pymavlink, zenoh, numpy, cryptography) and, with ``--plan``,
the plan document's schema (pydantic).
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from typing import TYPE_CHECKING

from service.commands import common

if TYPE_CHECKING:  # imported at run time inside the command: pymavlink loads only when used
    from firmware_sim.bridge import BridgeConfig, BridgeStats, PlanDomain
    from service.schemas.plan import PlanDocument

EXIT_BAD_INPUT = 2
AUTOPILOT_CHOICES = ("auto", "px4", "ardupilot")
"""--autopilot's choices: firmware_sim.mavlink.autopilots.AUTOPILOT_CHOICES, spelled here so
that --help does not load pymavlink (a test checks the two agree)."""
EXIT_NO_ROUTER = 3

_DESCRIPTION = """\
Fly one autopilot (PX4, or ArduCopter in GUIDED) from the fleet's motion map, as an agent
process would.

The bridge gets the fleet's signed map over Zenoh (queryable, then subscription), checks its
signature against --public-key, and derives its vehicle's setpoints locally from its reference
position X_i with the onboard evaluator.  It streams SET_POSITION_TARGET_LOCAL_NED (LOCAL_NED,
position + velocity + acceleration, type_mask 3072) at --rate Hz over MAVLink 2, in PX4's order:
stream first, then OFFBOARD, then arm; to an ArduCopter (recognised from its HEARTBEAT, or
--autopilot ardupilot): GUIDED, arm, its own NAV_TAKEOFF from the ground, then the stream, and
LAND at the end (docs/mavlink.md, "Two autopilots").  The vehicle's telemetry is relayed to
fleet/<fleet>/agents/<agent-id>/telemetry with a liveliness token, so the fleet's telemetry
checker watches it exactly like an agent.

Take-off and landing: when the agent's first setpoint is at ground height (a plan that takes
off: see --ground-z-m) the vehicle stands disarmed where its EKF puts it, the bridge learns that
ground position as the first setpoint's (unless --origin is given), arms --arm-lead-s before
t = 0 and streams the map from t = 0.  After a map whose end is "land" it sends
MAV_CMD_NAV_LAND, waits for the vehicle to be on the ground and disarms it; its last line names
where it landed.

States: idle (no map) and waiting (before t = 0) hold where the vehicle is, except the take-off
of a map that starts in the air: at the first engagement the vehicle approaches its reference
along a minimum-jerk line, only if that ends before the mission's start.  At t = 0 it joins only
within --tracking-budget-m of its setpoint, else it reports missed_start and holds; with its
clock offset to the server's unknown or beyond --max-clock-offset-ms it reports unsynced and
neither takes off nor joins.  flying follows the map; a signed stop (pause or abort) is flown
from its t_h (stopping, then paused or stopped) along the certified stop to rest; on expiry the
bridge flies the certified stop plan_stop(map, t_expiry) to rest, then the stream stops.  After
the map's end (at_goal), after a stop's rest, on withdrawal (and on missed_start) the stream
stops and the vehicle is put in HOLD: stale setpoints are never sent.


Sanity: a setpoint outside the plan's domain (from --plan, or --domain) is never sent: the
vehicle is held at the last setpoint sent inside it for the rest of that map, and it is counted.
Telemetry is relayed only when finite, within the domain plus --telemetry-margin-m and with a
thrust within 2x the plan's limit; other samples are dropped and counted (the last line says).

The MAVLink link: on udpin the bridge pins its vehicle, the first peer to send a HEARTBEAT from
--sysid (signed, with --signing-key), and from then on reads and sends only to it.  With
--signing-key (the same key as the autopilot's) every frame sent is MAVLink 2 signed and every
frame without a good signature is dropped and counted; without one anybody on the network can
pose as the vehicle before it is pinned (a warning says so).

Frames: the plan is ENU; --origin is the plan position of the vehicle's local-frame origin
(its home), so plan = local + origin.  See docs/mavlink.md."""

_EPILOG = """\
examples:
  fleet vehicle --mavlink udpout:127.0.0.1:14540 --sysid 1 --start -1,-1,0 --mass-kg 0.5 \\
      --min-thrust-N 2 --max-thrust-N 15 &
  fleet bridge --mavlink udpin:127.0.0.1:14540 --agent-id a00 --index 0 --plan plan.json \\
      --router tcp/127.0.0.1:7447 --public-key data/fleet_ed25519.pub --fleet demo
  fleet bridge --mavlink udpin:0.0.0.0:14540 --agent-id uav7 --reference 3,1,5 \\
      --origin 2,0,0 --router tcp/HUB:7447 --public-key fleet_ed25519.pub --fleet field

exit status: 0 stopped, 2 bad options, 3 no router, 4 vehicle given up on"""


def _numbers(text: str, option: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(x) for x in text.replace(" ", "").split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{option}: expected three numbers E,N,U in metres, got {text!r}")
    return values


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``bridge`` to the ``fleet`` parser."""
    p = sub.add_parser(
        "bridge",
        help="fly one MAVLink autopilot (PX4 offboard) from the fleet's signed map",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--mavlink",
        required=True,
        metavar="URL",
        help="pymavlink connection string to the autopilot: udpin:127.0.0.1:14540 listens for "
        "a vehicle sending there (fleet vehicle --mavlink udpout:...:14540, PX4 SITL), "
        "udpout:HOST:PORT, tcp:HOST:PORT or a serial device",
    )
    p.add_argument(
        "--agent-id", required=True, metavar="ID", help="the agent id this vehicle flies as"
    )
    p.add_argument(
        "--reference",
        default=None,
        metavar="X,Y,Z",
        help="reference position X_i in the plan's frame, m, ENU (or --index with --plan)",
    )
    p.add_argument(
        "--index", type=int, default=None, metavar="K", help="the agent's index in --plan"
    )
    p.add_argument(
        "--plan",
        default=None,
        metavar="PLAN",
        help="plan document (file, or URL such as http://HOST/missions/ID/plan) to read "
        "X_K and the thrust limit from",
    )
    p.add_argument(
        "--origin",
        default=None,
        metavar="E,N,U",
        help="plan position of the vehicle's local-frame origin, m: a deliberate offset "
        "(default: learned on a ground start, where the agent's first setpoint is at ground "
        "height: the vehicle stands at its first setpoint; else 0,0,0)",
    )
    p.add_argument(
        "--ground-z-m",
        type=float,
        default=None,
        metavar="M",
        help="the ground's height in the plan's frame, m (default: the --plan's take-off "
        "ground_z_m, else its domain's floor; 0 without a take-off); an agent whose first "
        "setpoint is within 0.5 m of it starts on the ground: it stands there disarmed, is "
        "armed --arm-lead-s before the map's t = 0 and flies the map from there (its first "
        "phase climbs), no approach",
    )
    p.add_argument(
        "--arm-lead-s",
        type=float,
        default=None,
        metavar="S",
        help="a ground start arms this long before the map's t = 0, s (default: PX4 3, "
        "ArduPilot 6, which spools up and climbs its own NAV_TAKEOFF first; PX4 disarms a "
        "vehicle that does not take off within COM_DISARM_PRFLT, 10 s)",
    )
    p.add_argument(
        "--autopilot",
        choices=AUTOPILOT_CHOICES,
        default="auto",
        help="the vehicle's MAVLink dialect: auto (from its HEARTBEAT's autopilot field: PX4 "
        "12, ArduPilot 3; default), px4 (OFFBOARD) or ardupilot (ArduCopter GUIDED, "
        "NAV_TAKEOFF, LAND): docs/mavlink.md, 'Two autopilots'",
    )
    p.add_argument(
        "--takeoff-height-m",
        type=float,
        default=1.0,
        metavar="M",
        help="ArduPilot: the height of its own NAV_TAKEOFF climb from the ground, m, straight "
        "up in the agent's take-off column, before the map's setpoints take over (default 1)",
    )
    p.add_argument(
        "--setpoint-loss-s",
        type=float,
        default=None,
        metavar="S",
        help="set the vehicle's setpoint-loss timeout before arming, s (PX4 COM_OF_LOSS_T, "
        "ArduPilot GUID_TIMEOUT; default: ArduPilot 1, as PX4's own default; PX4 untouched)",
    )
    p.add_argument(
        "--router",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"Zenoh router endpoint (repeatable; default {common.DEFAULT_ROUTER})",
    )
    common.add_identity_flags(p)
    p.add_argument(
        "--public-key",
        required=True,
        metavar="KEY",
        help="the fleet server's public key (base64) or its file fleet_ed25519.pub",
    )
    p.add_argument("--fleet", default="default", help="fleet name (default: default)")
    p.add_argument(
        "--rate",
        type=float,
        default=20.0,
        metavar="HZ",
        help="setpoint rate, Hz, >= 20 (default 20)",
    )
    p.add_argument(
        "--sysid",
        type=int,
        default=1,
        metavar="N",
        help="the autopilot's MAVLink system id (default 1)",
    )
    p.add_argument(
        "--max-thrust-N",
        dest="max_thrust_N",
        type=float,
        default=None,
        metavar="N",
        help="the airframe's maximum thrust, N: turns ATTITUDE_TARGET.thrust into newtons "
        "(default: the vehicle profile the plan names, else the vehicle's parameters "
        "SIH_T_MAX x CA_ROTOR_COUNT (PX4 SIH) or SIM_THR_MAX_N (fleet vehicle), read over "
        "MAVLink, and the plan's max_thrust_N until they answer)",
    )
    p.add_argument(
        "--approach-acc",
        type=float,
        default=1.5,
        metavar="MPS2",
        help="peak acceleration of the approach to the reference position, m/s^2 (default 1.5)",
    )
    p.add_argument(
        "--end-settle-s",
        type=float,
        default=0.0,
        metavar="S",
        help="keep streaming the final pose this long after the map's end, s (default 0)",
    )
    p.add_argument(
        "--vehicle-timeout-s",
        type=float,
        default=5.0,
        metavar="S",
        help="give up one attempt when the vehicle sends no HEARTBEAT for this long, s (default 5)",
    )
    p.add_argument(
        "--max-restarts",
        type=int,
        default=2,
        metavar="N",
        help="restart the offboard sequence this many times after a failure before the vehicle "
        "ever flew (default 2)",
    )
    p.add_argument(
        "--connect-timeout-s",
        type=float,
        default=10.0,
        metavar="S",
        help="keep retrying the router for this long, s (default 10)",
    )
    p.add_argument(
        "--duration-s",
        type=float,
        default=None,
        metavar="S",
        help="exit after this many seconds (default: run until stopped)",
    )
    p.add_argument(
        "--tracking-budget-m",
        type=float,
        default=None,
        metavar="M",
        help="how far from its setpoint the vehicle may be at the mission's t = 0 and still "
        "join, m (default: the plan's limits.tracking_error_m, else 0; 5 mm of slack is added); "
        "farther, it reports missed_start and holds",
    )
    p.add_argument(
        "--max-clock-offset-ms",
        type=float,
        default=20.0,
        metavar="MS",
        help="with a clock offset to the server's (or its uncertainty) beyond this, ms, or "
        "unknown, the vehicle neither takes off nor joins: it reports unsynced (default 20)",
    )
    p.add_argument(
        "--clock-offset-s",
        type=float,
        default=0.0,
        metavar="S",
        help="TEST AID: add this many seconds to the bridge's own clock (a skewed machine), to "
        "see it refused (default 0)",
    )
    p.add_argument(
        "--signing-key",
        default=None,
        metavar="KEYFILE",
        help="MAVLink 2 signing key file shared with the autopilot (64 hex characters or 32 raw "
        "bytes, mode 0600; fleet vehicle --write-signing-key PATH makes one): sign every frame, "
        "take only frames with a good signature, pin only an authenticated vehicle (default: "
        "unsigned, with a warning)",
    )
    p.add_argument(
        "--domain",
        default=None,
        metavar="X0,X1,Y0,Y1[,Z0,Z1]",
        help="the plan's domain as a box, m, plan frame, when --plan does not give it "
        "(--reference): setpoints outside it are never sent (default: the --plan scenario's "
        "domain; none: unchecked, with a warning); write --domain=-5,5,... (the value starts "
        "with '-')",
    )
    p.add_argument(
        "--telemetry-margin-m",
        type=float,
        default=50.0,
        metavar="M",
        help="relay only telemetry within this distance of the plan's domain, m (default 50); "
        "farther samples are dropped and counted",
    )
    common.add_log_level_flag(p)
    p.add_argument(
        "--all-streams",
        action="store_true",
        help="keep every stream the vehicle sends (default: ask it, with "
        "MAV_CMD_SET_MESSAGE_INTERVAL, to stop the ones the bridge does not read: PX4 sends "
        "about 530 messages a second, and parsing them is most of a bridge's CPU)",
    )
    p.add_argument(
        "--follow",
        action="store_true",
        help="leaders mode: fly the vehicle as a follower of the leaders' stream "
        "(docs/leaders.md): take the signed leader brief, never the map",
    )
    p.add_argument(
        "--brake-mps2",
        type=float,
        default=2.0,
        help="with --follow: how hard the vehicle brakes on its own when its leaders are lost "
        "(uncertified), m/s^2 (default 2)",
    )
    p.set_defaults(func=cmd_bridge)


def _config(args: argparse.Namespace) -> BridgeConfig:
    from firmware_sim.bridge import BridgeConfig
    from firmware_sim.mavlink.offboard import OffboardConfig

    max_thrust = args.max_thrust_N
    fallback_thrust = None
    start_position = None
    ground_z = args.ground_z_m
    budget = args.tracking_budget_m
    needs: tuple[tuple[str, float], ...] = ()
    domain = None if args.domain is None else _domain_box(args.domain)
    thrust_limit = None
    if args.reference is not None:
        if args.index is not None:
            raise ValueError("--reference and --index: give one of them, not both")
        ref = _numbers(args.reference, "--reference")
    elif args.index is not None and args.plan:
        doc = common.load_plan(args.plan)
        X = common.reference_positions(doc)
        if X.shape[1] != 3:
            raise ValueError(f"--plan: the plan is {X.shape[1]}-D; MAVLink vehicles fly 3-D plans")
        if not 0 <= args.index < len(X):
            raise ValueError(
                f"--index: the plan has {len(X)} agents (indices 0..{len(X) - 1}), got {args.index}"
            )
        x, y, z = (float(v) for v in X[args.index])  # 3 columns, checked above
        ref = (x, y, z)
        if max_thrust is None:
            max_thrust = _profile_max_thrust(doc)
        fallback_thrust = doc.scenario.limits.max_thrust_N
        start_position = _first_setpoint(doc, ref)
        if ground_z is None:
            ground_z = _ground_z(doc)
        if budget is None:
            budget = doc.scenario.limits.tracking_error_m
        needs = controller_needs(doc)
        if domain is None:
            domain = plan_domain(doc)
        thrust_limit = doc.scenario.limits.max_thrust_N
        if thrust_limit is None:
            thrust_limit = _profile_max_thrust(doc)
    else:
        raise ValueError("give --reference X,Y,Z, or --index K with --plan PLAN")
    if args.duration_s is not None and not args.duration_s > 0:
        raise ValueError(f"--duration-s: must be > 0, got {args.duration_s}")
    if not 1 <= args.sysid <= 255:
        raise ValueError(f"--sysid: must be 1..255, got {args.sysid}")
    if not math.isfinite(args.clock_offset_s):
        raise ValueError(f"--clock-offset-s: must be finite, got {args.clock_offset_s}")
    if not (math.isfinite(args.telemetry_margin_m) and args.telemetry_margin_m >= 0):
        raise ValueError(f"--telemetry-margin-m: must be >= 0 m, got {args.telemetry_margin_m}")
    return BridgeConfig(
        agent_id=args.agent_id,
        reference_position=ref,
        origin_enu=(0.0, 0.0, 0.0) if args.origin is None else _numbers(args.origin, "--origin"),
        learn_origin=args.origin is None,
        ground_z_m=0.0 if ground_z is None else float(ground_z),
        start_position=start_position,
        arm_lead_s=args.arm_lead_s,
        rate_hz=args.rate,
        approach_acc_mps2=args.approach_acc,
        end_settle_s=args.end_settle_s,
        max_restarts=args.max_restarts,
        tracking_budget_m=0.0 if budget is None else float(budget),
        max_clock_offset_s=args.max_clock_offset_ms / 1000.0,
        controller_needs=needs,
        domain=domain,
        telemetry_margin_m=args.telemetry_margin_m,
        thrust_limit_N=None if thrust_limit is None else float(thrust_limit),
        offboard=OffboardConfig(
            limit_params=tuple(name for name, _peak in needs),
            quiet_unused=not args.all_streams,
            target_system=args.sysid,
            rate_hz=args.rate,
            connect_timeout_s=args.vehicle_timeout_s,
            autopilot=args.autopilot,
            takeoff_height_m=args.takeoff_height_m,
            setpoint_loss_timeout_s=args.setpoint_loss_s,
            max_thrust_N=None if max_thrust is None else float(max_thrust),
            fallback_max_thrust_N=None if fallback_thrust is None else float(fallback_thrust),
        ),
    )


def _domain_box(text: str) -> PlanDomain:
    """--domain X0,X1,Y0,Y1[,Z0,Z1] as a :class:`firmware_sim.bridge.PlanDomain`."""
    from firmware_sim.bridge import PlanDomain

    try:
        v = [float(x) for x in text.replace(" ", "").split(",")]
    except ValueError:
        v = []
    if len(v) not in (4, 6) or not all(math.isfinite(x) for x in v):
        raise ValueError(f"--domain: expected X0,X1,Y0,Y1 or X0,X1,Y0,Y1,Z0,Z1 (m), got {text!r}")
    x0, x1, y0, y1 = min(v[0], v[1]), max(v[0], v[1]), min(v[2], v[3]), max(v[2], v[3])
    if x0 == x1 or y0 == y1:
        raise ValueError(f"--domain: the box must have an area (X0 != X1, Y0 != Y1), got {text!r}")
    z = (min(v[4], v[5]), max(v[4], v[5])) if len(v) == 6 else None
    return PlanDomain(((x0, y0), (x1, y0), (x1, y1), (x0, y1)), z)


def plan_domain(doc: object) -> PlanDomain | None:
    """The plan scenario's domain (polygon and z range, m, plan frame), or None without one."""
    from firmware_sim.bridge import PlanDomain

    domain = getattr(getattr(doc, "scenario", None), "domain", None)
    if domain is None:
        return None
    polygon = tuple((float(p[0]), float(p[1])) for p in domain.polygon)
    z = domain.z_range
    return PlanDomain(polygon, None if z is None else (float(z[0]), float(z[1])))


def controller_needs(doc: PlanDocument) -> tuple[tuple[str, float], ...]:
    """The plan's proven peaks that PX4's position controller must allow, as (parameter, peak):
    the tilt (deg) and the horizontal, climb and descent speeds (m/s) its certificate proves
    (each only where the certificate gives it)."""
    cert = doc.certificate
    peaks = (
        ("MPC_TILTMAX_AIR", cert.max_tilt_deg),
        ("MPC_XY_VEL_MAX", cert.max_speed_xy_mps),
        ("MPC_Z_VEL_MAX_UP", cert.max_speed_up_mps),
        ("MPC_Z_VEL_MAX_DN", cert.max_speed_down_mps),
    )
    return tuple((name, float(v)) for name, v in peaks if v is not None and math.isfinite(v))


def _first_setpoint(
    doc: PlanDocument, reference: tuple[float, float, float]
) -> tuple[float, float, float]:
    """The agent's setpoint at the plan's t = 0, m, ENU (its map evaluated at its reference)."""
    from firmware_sim.evaluator import evaluate
    from firmware_sim.motion_map import MotionMap

    m = MotionMap.from_dict(doc.motion_map.to_wire())
    x, y, z = (float(v) for v in evaluate(m, 0.0, reference)[0])
    return x, y, z


def _ground_z(doc: object) -> float | None:
    """The ground's height in the plan's frame, m: with a take-off, its ``ground_z_m``, else
    the domain's floor (``z_range[0]``), else 0 (the planner's rule); without one, None (the
    bridge's default, z = 0)."""
    scenario = getattr(doc, "scenario", None)
    takeoff = getattr(scenario, "takeoff", None)
    if takeoff is None:
        return None
    z = getattr(takeoff, "ground_z_m", None)
    if z is not None:
        return float(z)
    z_range = getattr(getattr(scenario, "domain", None), "z_range", None)
    return float(z_range[0]) if z_range else 0.0


def _profile_max_thrust(doc: object) -> float | None:
    """The airframe's maximum thrust, N, from the vehicle profile the plan's scenario names
    (``"vehicle"``), or None (no profile named, or the profile module not installed)."""
    scenario = getattr(doc, "scenario", None)
    name = getattr(scenario, "vehicle", None)
    if not name:
        return None
    try:
        from firmware_sim.vehicle_profile import load_profile
    except ImportError:
        return None
    return float(load_profile(name).max_thrust_N)


def cmd_bridge(args: argparse.Namespace) -> int:
    """Run ``fleet bridge``; returns the exit status."""
    common.setup_logging(args.log_level)
    from firmware_sim import wire, zlink
    from firmware_sim.bridge import BridgeConfigError, BridgeRunner
    from firmware_sim.mavlink.offboard import OffboardConfigError
    from firmware_sim.mavlink.signing import LinkSigning, load_signing_key

    log = logging.getLogger("continuum_fleet.bridge")
    router = common.router_endpoints(args)
    signing = None
    try:
        config = _config(args)
        public_key = common.read_public_key(args.public_key)
        wire.check_name(args.fleet, "--fleet")
        if args.signing_key is not None:
            signing = LinkSigning(load_signing_key(args.signing_key))
        core = None
        if args.follow:
            from firmware_sim.bridge import FollowerBridgeCore

            core = FollowerBridgeCore(config, brake_mps2=args.brake_mps2)
    except (BridgeConfigError, OffboardConfigError, ValueError, OSError) as exc:
        print(f"fleet bridge: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if signing is None:
        log.warning(
            "no --signing-key: MAVLink to the vehicle is unsigned; any peer on its network can "
            "pose as system %d before the link pins the vehicle, and read and forge what is "
            "sent; give --signing-key KEYFILE (the autopilot's key: docs/mavlink.md, 'Signing')",
            config.offboard.target_system,
        )
    else:
        log.info("MAVLink 2 signing on (key %s, link id %d)", signing.fingerprint, signing.link_id)
    if config.domain is None:
        log.warning(
            "no domain (neither --plan's scenario nor --domain): setpoints and telemetry are not "
            "checked against the plan's airspace"
        )
    if config.offboard.max_thrust_N is None and config.offboard.fallback_max_thrust_N is None:
        log.warning(
            "no --max-thrust-N, no profile and no plan: thrust in the telemetry only once the "
            "vehicle's parameters give the airframe's maximum"
        )
    stop = common.stop_on_signals()
    cpu0 = time.process_time()
    session = common.open_fleet_session("fleet bridge", router, args.connect_timeout_s, args=args)
    if session is None:
        return EXIT_NO_ROUTER
    try:
        receiver = zlink.MapReceiver(session, args.fleet, public_key)
        skew = float(args.clock_offset_s)

        def bridge_clock() -> float:
            # the test aid's skewed clock; the whole link loop reads it
            return time.time() + skew

        if skew:
            log.warning("test aid: this bridge's clock is skewed by %+.3f s", skew)
        from firmware_sim.follower import LeaderFeed

        briefs = None
        if args.follow:
            receiver = LeaderFeed(session, args.fleet, public_key, clock=bridge_clock)  # type: ignore[assignment]
        else:  # a map-flying bridge learns from the briefs whether it leads (briefs only)
            briefs = LeaderFeed(session, args.fleet, public_key, clock=bridge_clock, states=False)
        runner = BridgeRunner(
            session,
            args.fleet,
            config,
            receiver,
            clock=bridge_clock,
            signing=signing,
            core=core,
            briefs=briefs,
        )

        log.info(
            "bridge %s: vehicle %d on %s, reference %s, origin %s, %g Hz; fleet %s on %s, "
            "trusting key %s",
            config.agent_id,
            config.offboard.target_system,
            args.mavlink,
            config.reference_position,
            config.origin_enu,
            config.rate_hz,
            args.fleet,
            ",".join(router),
            wire.key_id(public_key),
        )
        try:
            stats = runner.run(args.mavlink, should_stop=stop.is_set, duration_s=args.duration_s)
        except OSError as exc:
            print(f"fleet bridge: --mavlink {args.mavlink}: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
    finally:
        session.close()
    print(
        f"fleet bridge: {config.agent_id} stopped after {stats.wall_s:.1f} s ({stats.reason}); "
        f"{stats.setpoints_sent} setpoints sent, {stats.samples_published} samples relayed, "
        f"{stats.clients} engagement(s), {stats.restarts} restart(s); CPU {stats.cpu_s:.2f} s in "
        f"the link loop, {time.process_time() - cpu0:.2f} s in all; "
        f"{len(stats.streams_stopped)} unused stream(s) stopped{_clock_summary(stats)}"
        f"{_landing_summary(stats)}; {_sanity_summary(stats)}; link: {stats.link.summary()}",
        file=sys.stderr,
    )
    return stats.exit_status


def _landing_summary(stats: BridgeStats) -> str:
    """``; landed at (x, y, z) ...`` for the last line, or "" when no landing was asked."""
    if stats.landed_position is not None:
        x, y, z = stats.landed_position
        return f"; landed at ({x:.3f}, {y:.3f}, {z:.3f}) m (plan frame)"
    if stats.landed:
        return f"; landing: {stats.landed}"
    return ""


def _clock_summary(stats: BridgeStats) -> str:
    """``; vehicle clock ...`` for the last line, or "" without a fit."""
    fit = stats.vehicle_clock
    if fit is None:
        return "; no TIMESYNC answer from the vehicle (telemetry stamped on arrival)"
    rate = f"rate {fit.rate:.5f}" if fit.rate_known else "rate not fitted"
    return (
        f"; vehicle clock {rate}, +-{fit.uncertainty_s * 1000:.1f} ms; answered "
        f"{stats.link_clock.timesync_answered} TIMESYNC, {stats.link_clock.pings_answered} PING"
    )


def _sanity_summary(stats: BridgeStats) -> str:
    """``N setpoint(s) held outside the domain, M sample(s) dropped (...)`` for the last line."""
    s = stats.sanity
    text = (
        f"{s.setpoints_held} setpoint(s) held outside the domain, {s.samples_dropped} "
        f"sample(s) dropped ({s.samples_nonfinite} non-finite, {s.samples_outside} outside the "
        f"domain, {s.samples_thrust} thrust)"
    )
    if s.last_dropped:
        text += f", last dropped: {s.last_dropped}"
    return text
