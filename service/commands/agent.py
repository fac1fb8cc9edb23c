"""``fleet agent``: one (or, with ``--count K``, K) simulated agents that fly the fleet's verified
map from their own reference positions and publish telemetry (see :mod:`firmware_sim.agent`).

Exit status: 0 when stopped (SIGTERM, Ctrl-C, ``--duration-s``), 2 on bad options, 3 when no
router could be reached.  Imports stay inside the functions: the command imports only the
firmware side (numpy, zenoh, cryptography) and, with ``--plan``, the plan document's schema
(pydantic); the planner only when ``--plan`` holds generated positions.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from typing import Any

from service.commands import common


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``agent`` to the ``fleet`` parser."""
    a = sub.add_parser(
        "agent",
        help="fly the fleet's map as one (or --count K) simulated agents",
        description=(
            "Simulated agent(s): get the fleet's signed map (queryable, then subscription), "
            "check its signature against --public-key, and fly it from the reference position "
            "at --rate Hz, publishing telemetry and a liveliness token.  Runs until SIGTERM, "
            "Ctrl-C or --duration-s."
        ),
    )
    a.add_argument(
        "--id",
        default=None,
        help="agent id (with --count K: the prefix of <prefix><index>; default a)",
    )
    a.add_argument(
        "--reference",
        type=float,
        nargs="+",
        metavar="X",
        help="reference position X_i, m (2 or 3 numbers)",
    )
    a.add_argument(
        "--index",
        type=int,
        default=None,
        help="index of the (first) agent in the plan's agents (needs --plan)",
    )
    a.add_argument(
        "--plan",
        default=None,
        help="plan document (file, or URL such as http://HOST/missions/ID/plan)",
    )
    a.add_argument(
        "--indices",
        default=None,
        help="comma-separated plan indices to host (instead of --index and --count)",
    )
    a.add_argument(
        "--count",
        type=int,
        default=1,
        help="host K agents in this process: indices --index .. --index+K-1",
    )
    a.add_argument(
        "--public-key",
        required=True,
        help="the server's public key (base64) or the file fleet_ed25519.pub",
    )
    a.add_argument("--rate", type=float, default=50.0, help="control rate, Hz (default 50)")
    a.add_argument(
        "--telemetry-rate",
        type=float,
        default=20.0,
        help="telemetry rate, Hz (default 20, at most --rate): one batch of every hosted "
        "agent's sample per telemetry tick, on fleet/<fleet>/batches/<identity>/telemetry",
    )
    a.add_argument(
        "--mass-kg", type=float, default=None, help="vehicle mass, kg (default: the plan's, else 1)"
    )
    a.add_argument(
        "--max-force-N",
        dest="max_force_N",
        type=float,
        default=None,
        help="2-D force limit, N (default: the plan's, else 2 m g)",
    )
    a.add_argument(
        "--min-thrust-N",
        dest="min_thrust_N",
        type=float,
        default=None,
        help="3-D minimum thrust, N",
    )
    a.add_argument(
        "--max-thrust-N",
        dest="max_thrust_N",
        type=float,
        default=None,
        help="3-D maximum thrust, N",
    )
    a.add_argument(
        "--initial-position",
        type=float,
        nargs="+",
        default=None,
        metavar="X",
        help="where the simulated vehicle starts, m (default: its reference)",
    )
    a.add_argument(
        "--max-tilt-deg",
        type=float,
        default=None,
        help="3-D: largest thrust tilt from vertical, deg (default: the plan's "
        "limits.max_tilt_deg, else 45, PX4's MPC_TILTMAX_AIR)",
    )
    a.add_argument(
        "--join-on-map",
        action="store_true",
        help="a late start: place the simulated vehicle on its setpoint when the "
        "first map arrives (a restarted process on a vehicle that is in flight)",
    )
    a.add_argument(
        "--duration-s",
        type=float,
        default=None,
        help="exit after this many seconds (default: run until stopped)",
    )
    a.add_argument(
        "--tracking-budget-m",
        type=float,
        default=None,
        help="how far from its setpoint an agent may be at the mission's t = 0 and still join, "
        "m (default: the plan's limits.tracking_error_m, else 0; 5 mm of slack is added); "
        "farther, it reports missed_start and holds where it is",
    )
    a.add_argument(
        "--max-clock-offset-ms",
        type=float,
        default=20.0,
        help="an agent whose clock offset to the server's (or its uncertainty) is beyond this, "
        "ms, or unknown, does not join a mission: it reports unsynced and holds (default 20)",
    )
    a.add_argument(
        "--clock-offset-s",
        type=float,
        default=0.0,
        help="TEST AID: add this many seconds to the agent's own clock (a skewed machine), to "
        "see it refused (default 0)",
    )
    a.add_argument(
        "--follow",
        action="store_true",
        help="leaders mode: fly as a follower of the leaders' stream (docs/leaders.md): take "
        "the signed leader brief, never the map, and derive every setpoint from the leaders' "
        "newest states",
    )
    a.add_argument(
        "--test-lie-m",
        type=float,
        nargs="+",
        default=None,
        metavar="D",
        help="TEST AID: as a leader, stream positions off the map by this vector (m) from "
        "t = 1 s on (a lying leader), to see the checker catch its followers",
    )
    a.add_argument(
        "--brake-mps2",
        type=float,
        default=2.0,
        help="with --follow: how hard a follower that lost its leaders brakes on its own "
        "(uncertified), m/s^2 (default 2)",
    )
    common.add_link_flags(a)
    a.set_defaults(func=cmd_agent)


def cmd_agent(args: argparse.Namespace) -> int:
    """Run ``fleet agent``; returns the exit status."""
    common.setup_logging(args.log_level)
    router = common.router_endpoints(args)
    from firmware_sim import wire, zlink
    from firmware_sim.agent import AgentRunner, AgentSpec
    from firmware_sim.vehicles import vehicle_model

    log = logging.getLogger("continuum_fleet.agent")
    mass = args.mass_kg
    max_force, min_thrust, max_thrust = args.max_force_N, args.min_thrust_N, args.max_thrust_N
    tilt_deg = args.max_tilt_deg
    budget = args.tracking_budget_m
    if args.reference is not None:
        if args.count != 1:
            print("fleet agent: --count needs --index and --plan, not --reference", file=sys.stderr)
            return 2
        refs = [(args.index if args.index is not None else 0, tuple(args.reference))]
    elif (args.index is not None or args.indices) and args.plan:
        try:
            doc = common.load_plan(args.plan)
            X = common.reference_positions(doc)
        except (OSError, ValueError) as exc:
            print(f"fleet agent: --plan {args.plan}: {exc}", file=sys.stderr)
            return 2
        if args.indices:
            try:
                wanted = [int(i) for i in args.indices.split(",") if i.strip()]
            except ValueError:
                print("fleet agent: --indices: expected integers like 0,1,5", file=sys.stderr)
                return 2
        else:
            wanted = list(range(args.index, args.index + args.count))
        if not wanted or min(wanted) < 0 or max(wanted) >= len(X):
            print(
                f"fleet agent: indices {wanted}: the plan has {len(X)} agents (indices 0.."
                f"{len(X) - 1})",
                file=sys.stderr,
            )
            return 2
        refs = [(i, tuple(X[i].tolist())) for i in wanted]
        lim = doc.scenario.limits
        mass = mass if mass is not None else doc.agents.mass_kg
        max_force = max_force if max_force is not None else lim.max_force_N
        min_thrust = min_thrust if min_thrust is not None else lim.min_thrust_N
        max_thrust = max_thrust if max_thrust is not None else lim.max_thrust_N
        if tilt_deg is None:
            tilt_deg = lim.max_tilt_deg
        if budget is None:
            budget = lim.tracking_error_m
    else:
        print("fleet agent: give --reference X Y [Z], or --index I with --plan", file=sys.stderr)
        return 2
    dim = len(refs[0][1])
    if len(refs) == 1 and args.id:
        ids = [args.id]
    else:
        prefix = args.id or "a"
        ids = [f"{prefix}{i:02d}" for i, _ in refs]
    try:
        public_key = common.read_public_key(args.public_key)
        specs = [
            AgentSpec(aid, ref, tuple(args.initial_position) if args.initial_position else None)
            for aid, (_, ref) in zip(ids, refs, strict=True)
        ]

        def model() -> Any:
            m = mass if mass is not None else 1.0
            if dim == 2:
                return vehicle_model(2, m, max_force_N=max_force)
            from firmware_sim.vehicles import (
                DEFAULT_MAX_TILT_RAD,
                STANDARD_GRAVITY_MPS2,
                Multirotor3D,
            )

            mg = m * STANDARD_GRAVITY_MPS2
            return Multirotor3D(
                m,
                0.1 * mg if min_thrust is None else min_thrust,
                2.0 * mg if max_thrust is None else max_thrust,
                max_tilt_rad=DEFAULT_MAX_TILT_RAD if tilt_deg is None else math.radians(tilt_deg),
            )

        model()
        if budget is not None and not (math.isfinite(budget) and budget >= 0):
            raise ValueError(f"--tracking-budget-m: must be a finite number >= 0 (m), got {budget}")
        if not (math.isfinite(args.max_clock_offset_ms) and args.max_clock_offset_ms > 0):
            raise ValueError(
                "--max-clock-offset-ms: must be a finite number > 0, got "
                f"{args.max_clock_offset_ms}"
            )
        if not (math.isfinite(args.telemetry_rate) and 0 < args.telemetry_rate <= args.rate):
            raise ValueError(
                f"--telemetry-rate: must be in (0, --rate {args.rate:g}] Hz, got "
                f"{args.telemetry_rate}"
            )
        if not math.isfinite(args.clock_offset_s):
            raise ValueError(f"--clock-offset-s: must be finite, got {args.clock_offset_s}")
    except (ValueError, OSError) as exc:
        print(f"fleet agent: {exc}", file=sys.stderr)
        return 2
    skew = float(args.clock_offset_s)

    def agent_clock() -> float:
        # the test aid's skewed clock; the agent's whole loop reads it
        return time.time() + skew

    stop = common.stop_on_signals()
    session = common.open_fleet_session("fleet agent", router, args.connect_timeout_s, args=args)
    if session is None:
        return 3
    try:
        identity = _identity_name(args)
        from firmware_sim.follower import FollowerRunner, LeaderFeed

        runner: AgentRunner
        if args.follow:
            runner = FollowerRunner(
                session,
                args.fleet,
                specs,
                model,
                LeaderFeed(session, args.fleet, public_key, clock=agent_clock),
                rate_hz=args.rate,
                telemetry_rate_hz=args.telemetry_rate,
                identity=identity,
                clock=agent_clock,
                brake_mps2=args.brake_mps2,
            )
        receiver = zlink.MapReceiver(session, args.fleet, public_key)
        runner = (
            runner
            if args.follow
            else AgentRunner(
                session,
                args.fleet,
                specs,
                model,
                receiver,
                rate_hz=args.rate,
                telemetry_rate_hz=args.telemetry_rate,
                identity=identity,
                join_on_map=args.join_on_map,
                clock=agent_clock,
                tracking_budget_m=budget or 0.0,
                max_clock_offset_s=args.max_clock_offset_ms / 1000.0,
                # a map-flying agent learns from the briefs whether it leads (briefs only)
                briefs=LeaderFeed(session, args.fleet, public_key, clock=agent_clock, states=False),
                leader_lie_m=args.test_lie_m,
            )
        )
        if args.test_lie_m is not None:
            log.warning("test aid: as a leader, this agent lies by %s m", args.test_lie_m)
        if skew:
            log.warning("test aid: this agent's clock is skewed by %+.3f s", skew)
        log.info(
            "%d agent(s) %s on %s, fleet %s, %g Hz control, %g Hz telemetry as %s, trusting key %s",
            len(specs),
            ",".join(ids),
            ",".join(router),
            args.fleet,
            args.rate,
            args.telemetry_rate,
            runner.identity,
            wire.key_id(public_key),
        )
        runner.run(stop=stop, duration_s=args.duration_s)
    finally:
        session.close()
    return 0


def _identity_name(args: argparse.Namespace) -> str | None:
    """The enrolled identity's name of this process (its credentials' identity.json, else the
    certificate's common name), or None on an open bus (the runner names itself by its first
    agent)."""
    creds = common.zenoh_credentials(args)
    if creds is None:
        return None
    name = creds.identity().get("name")
    if isinstance(name, str) and name:
        return name
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    cert = x509.load_pem_x509_certificate(creds.certificate.read_bytes())
    cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(cn[0].value) if cn else None
