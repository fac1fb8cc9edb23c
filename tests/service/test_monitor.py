"""The telemetry checker: a clean case-study flight, planted faults caught at their first sample,
silence and vanishing, and the Zenoh loop with its violations topic."""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from firmware_sim import wire, zlink
from firmware_sim.agent import AgentCore, AgentSpec
from firmware_sim.vehicles import vehicle_model
from service.checker import CheckLimits, TelemetryChecker
from service.monitor import CheckingStats, Monitor
from service.pipeline import load_plan_document, safe_plan_document
from service.schemas.plan import PlanDocument
from tests.helpers import free_port, wait_for

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
T0 = 1_800_000_000.0


@pytest.fixture(scope="module")
def plan() -> PlanDocument:
    return safe_plan_document(json.loads((EXAMPLES / "paper_case_study.json").read_text()))


class _VM:
    """A verified map as the agent loop sees it, built from the plan (no signature needed)."""

    def __init__(self, m, start: float) -> None:
        self.motion_map = m
        self.mission_id = "m1"
        self.plan_version = 1
        self.start_time_unix_s = start
        self.valid_until_unix_s = start + 1e6
        self.withdrawn = False


def simulate(plan: PlanDocument, t_from: float, t_to: float, rate_hz: float = 50.0):
    """Fly the case study with AgentCore on a controlled clock; yields one batch per tick."""
    lp = load_plan_document(plan)
    lim = plan.scenario.limits
    vm = _VM(lp.motion_map, T0)
    cores = [
        AgentCore(
            AgentSpec(f"a{i:02d}", tuple(x)),
            vehicle_model(2, plan.agents.mass_kg, max_force_N=lim.max_force_N),
            T0 + t_from,
        )
        for i, x in enumerate(lp.reference_positions.tolist())
    ]
    for k in range(round((t_to - t_from) * rate_hz) + 1):
        t = T0 + t_from + k / rate_hz
        yield t, [c.tick(vm, t) for c in cores]


def checker(plan: PlanDocument, **kw) -> TelemetryChecker:
    return TelemetryChecker(
        CheckLimits.from_plan(plan), mission_id="m1", start_time_unix_s=T0, **kw
    )


def test_the_case_study_flies_clean_and_ends_in_the_goal_box(plan) -> None:
    c = checker(plan)
    for t, batch in simulate(plan, -0.5, plan.duration_s + 1.0):
        assert c.check(batch) == []
        assert c.check_silence(t) == []
    rep = c.report()
    assert rep["violations"] == [] and rep["lost_agents"] == []
    assert rep["agents_seen"] == 16
    assert rep["samples_checked"] == 16 * (round((plan.duration_s + 1.5) * 50) + 1)
    assert len(rep["agents_in_goal"]) == 16
    assert rep["min_separation_m"] >= plan.scenario.limits.min_separation_m
    # the contracted swarm's closest pair: spacing 2/3 m scaled by 0.45
    assert rep["min_separation_m"] == pytest.approx(2 / 3 * 0.45, rel=0.02)
    assert 0.0 < rep["max_force_N"] <= plan.scenario.limits.max_force_N * (1 + 1e-9)
    assert rep["max_tracking_error_m"] < 0.005


def rogue_sample(
    t: float, pos, *, cmd_N: float = 0.1, err: float = 0.0, state="flying", dim: int = 2, vel=None
) -> wire.TelemetrySample:
    z = (0.0,) * dim
    return wire.TelemetrySample(
        agent_id="rogue",
        t_unix_s=t,
        mission_id="m1",
        plan_version=1,
        state=state,
        position=tuple(pos),
        velocity=tuple(vel) if vel is not None else z,
        command=(cmd_N,) + (0.0,) * (dim - 1),
        command_N=cmd_N,
        command_kind=wire.COMMAND_FORCE if dim == 2 else wire.COMMAND_THRUST,
        setpoint_position=tuple(np.asarray(pos) + np.r_[err, np.zeros(dim - 1)]),
        setpoint_velocity=z,
        setpoint_acceleration=z,
        tracking_error_m=err,
    )


def test_a_planted_collision_is_caught_in_its_first_sample(plan) -> None:
    c = checker(plan)
    min_sep = plan.scenario.limits.min_separation_m
    target = None
    caught = []
    first_close = None
    for k, (t, batch) in enumerate(simulate(plan, -1.0, -0.2)):
        if target is None:
            target = np.array(batch[5].position)  # a05, holding its reference position
        # the rogue closes in on a05 at 0.4 m/s from 0.2 m away along x
        p = target + np.array([0.2 - 0.4 * k / 50.0, 0.0])
        if first_close is None and np.linalg.norm(p - target) < min_sep:
            first_close = t
        new = c.check([*batch, rogue_sample(t, p, vel=(-0.4, 0.0))])
        caught += [v for v in new if v.check == "separation"]
    assert first_close is not None
    assert caught and caught[0].t_unix_s == pytest.approx(first_close)
    assert caught[0].agents == ("a05", "rogue")
    assert caught[0].value < min_sep and caught[0].limit == min_sep
    assert len({v.agents for v in caught}) == len(caught)  # once per episode


def test_a_force_excess_is_caught_in_its_first_sample(plan) -> None:
    c = checker(plan)
    limit = plan.scenario.limits.max_force_N
    forces = [1.0, 1.9, 2.0, 2.05, 2.5, 1.0, 2.2]
    caught = []
    for k, f in enumerate(forces):
        caught += c.check([rogue_sample(T0 + k * 0.02, (0.0, 0.5), cmd_N=f)])
    assert [v.check for v in caught] == ["force", "force"]  # two episodes
    assert caught[0].t_unix_s == pytest.approx(T0 + 3 * 0.02) and caught[0].value == 2.05
    assert caught[1].t_unix_s == pytest.approx(T0 + 6 * 0.02)
    assert caught[0].limit == limit
    assert c.report()["max_force_N"] == 2.5


def test_thrust_outside_its_bounds_is_caught_in_3d() -> None:
    real = safe_plan_document(json.loads((EXAMPLES / "quadcopter_gap_3d.json").read_text()))
    limits = real.scenario.limits.model_copy(
        update={
            "min_separation_m": 0.5,
            "min_thrust_N": 2.0,
            "max_thrust_N": 20.0,
            "tracking_error_m": 0.1,
        }
    )
    plan3 = real.model_copy(
        update={"scenario": real.scenario.model_copy(update={"limits": limits})}
    )
    c = TelemetryChecker(CheckLimits.from_plan(plan3), mission_id="m1")
    seq = [10.0, 19.0, 20.5, 21.0, 10.0, 1.5]
    caught = []
    for k, f in enumerate(seq):
        caught += c.check([rogue_sample(T0 + k * 0.02, (0.0, 0.0, 1.0), cmd_N=f, dim=3)])
    assert [(v.check, v.value) for v in caught] == [("thrust_max", 20.5), ("thrust_min", 1.5)]
    rep = c.report()
    assert rep["max_thrust_N"] == 21.0 and rep["min_thrust_N"] == 1.5


def test_tracking_obstacle_and_domain_breaches_are_caught(plan) -> None:
    c = checker(plan)
    lim = CheckLimits.from_plan(plan)
    assert c.check([rogue_sample(T0, (0.0, 0.5), err=lim.tracking_limit_m * 0.9)]) == []
    v = c.check([rogue_sample(T0 + 0.02, (0.0, 0.5), err=lim.tracking_limit_m * 1.1)])
    assert [x.check for x in v] == ["tracking"]
    v = c.check([rogue_sample(T0 + 0.04, (4.0, -1.0))])  # inside obstacle O1
    assert [(x.check, x.agents) for x in v] == [("obstacle", ("rogue", "O1"))]
    v = c.check([rogue_sample(T0 + 0.06, (2.5 - 0.005, -1.0))])  # disc touches O1's edge
    assert v == []  # same episode continues
    v = c.check([rogue_sample(T0 + 0.08, (20.0, 0.0))])  # outside the domain
    assert [x.check for x in v] == ["domain"]


def named(aid: str, t: float, x: float) -> wire.TelemetrySample:
    return wire.TelemetrySample(**{**rogue_sample(t, (x, 0.5)).__dict__, "agent_id": aid})


def test_silent_and_vanished_agents_are_named_but_an_outage_is_not_a_fault(plan) -> None:
    c = checker(plan, silent_after_s=0.5, lost_after_s=1.0)
    for aid in ("a", "b", "c"):
        c.agent_alive(aid, T0)
    xs = {"a": 0.0, "b": 1.0, "c": -1.0}
    for k in range(10):  # all three talk until T0 + 0.18
        c.check([named(aid, T0 + k * 0.02, x) for aid, x in xs.items()])
    c.agent_gone("a", T0 + 0.19)  # a is killed: its token vanishes
    for k in range(10, 55):  # b and c go on talking until T0 + 1.08
        t = T0 + k * 0.02
        c.check([named("b", t, 1.0), named("c", t, -1.0)])
        assert c.check_silence(t) == []  # a vanished, but only 0.9 s ago at most
    new = c.check_silence(T0 + 1.2)
    assert [(v.check, v.agents) for v in new] == [("vanished", ("a",))]
    assert new[0].t_unix_s == T0 + 0.19
    # b and c go quiet because the checker's router is down: no verdict while disconnected
    c.set_connected(False, T0 + 1.1)
    c.agent_gone("b", T0 + 1.1)
    c.agent_gone("c", T0 + 1.1)
    assert c.check_silence(T0 + 5.0) == []
    c.set_connected(True, T0 + 5.0)
    c.agent_alive("b", T0 + 5.1)
    c.agent_alive("c", T0 + 5.1)
    c.check([named("b", T0 + 5.2, 1.0)])
    assert c.check_silence(T0 + 5.3) == []
    new = c.check_silence(T0 + 5.55)  # c never speaks again after the outage
    assert [(v.check, v.agents) for v in new] == [("silent", ("c",))]
    c.check([named("b", T0 + 6.0, 1.0)])
    c.check_silence(T0 + 6.05)
    rep = c.report()
    assert rep["lost_agents"] == ["a", "c"]
    assert rep["outages"] == [{"start_unix_s": T0 + 1.1, "end_unix_s": T0 + 5.0}]


# -- over Zenoh: a rogue agent against the Monitor loop ----------------------------------------


class MonitoredBus:
    """A router on a free loopback port, a Monitor running on a client session of it for
    run_s (s) with a checker of the plan, and a second client for a test's own publishers.

    checker_kw: extra TelemetryChecker arguments; monitor_kw: extra Monitor arguments.  The
    router and sessions are open once constructed; the monitor runs from ``with`` on.
    """

    def __init__(
        self,
        plan: PlanDocument,
        fleet: str = "t",
        run_s: float = 5.0,
        checker_kw: dict | None = None,
        poll_s: float = 0.02,
        **monitor_kw,
    ) -> None:
        from service.distribution import open_router

        endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.router = open_router([endpoint])
        self.mon_session = zlink.open_client([endpoint])
        self.rogue = zlink.open_client([endpoint])
        self.start = time.time()
        self.checker = TelemetryChecker(
            CheckLimits.from_plan(plan),
            mission_id="m1",
            start_time_unix_s=self.start,
            **(checker_kw or {}),
        )
        self.monitor = mon = Monitor(self.mon_session, fleet, self.checker, **monitor_kw)
        self.result: dict = {}
        self.stop = threading.Event()
        self.thread = threading.Thread(
            target=lambda: self.result.update(
                mon.run(self.start + run_s, stop=self.stop, poll_s=poll_s)
            )
        )

    def __enter__(self) -> MonitoredBus:
        self.thread.start()
        time.sleep(0.3)  # the monitor's subscriptions are declared
        return self

    def finish(self, timeout_s: float = 5.0) -> dict:
        """Stop the monitor and wait (timeout_s, s, at most) for its report."""
        self.stop.set()
        self.thread.join(timeout=timeout_s)
        assert not self.thread.is_alive()
        return self.result

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(timeout=5.0)
        self.rogue.close()
        self.mon_session.close()
        self.router.close()


def test_monitor_publishes_a_rogue_agents_violations_and_reports_them(plan) -> None:
    got: list[wire.Violation] = []
    with MonitoredBus(plan) as bus:
        sub = bus.router.declare_subscriber(
            wire.violations_key("t"),
            lambda s: got.append(wire.parse_violation(s.payload.to_bytes())),
        )
        rogue = bus.rogue
        pubs = {a: rogue.declare_publisher(wire.telemetry_key("t", a)) for a in ("good", "rogue")}
        tokens = [rogue.liveliness().declare_token(wire.alive_key("t", a)) for a in pubs]
        sent = []
        for k in range(30):
            t = time.time()
            sent.append(t)
            good = rogue_sample(t, (0.0, 0.5)).__dict__ | {"agent_id": "good"}
            pubs["good"].put(wire.build_telemetry(wire.TelemetrySample(**good)))
            x = 0.3 - 0.02 * k
            f = 1.0 if k < 20 else 3.0
            pubs["rogue"].put(wire.build_telemetry(rogue_sample(t, (x, 0.5), cmd_N=f)))
            time.sleep(0.02)
        time.sleep(0.1)
        result = bus.finish()
        for tok in tokens:
            tok.undeclare()
        time.sleep(0.1)
        sub.undeclare()
    checks = sorted({v["check"] for v in result["violations"]})
    assert checks == ["force", "separation"]
    assert {v.check for v in got} == {"force", "separation"}
    sep = next(v for v in result["violations"] if v["check"] == "separation")
    assert sep["agents"] == ["good", "rogue"]
    # caught in the first sample where they happen
    min_sep = plan.scenario.limits.min_separation_m
    first_close = next(k for k in range(30) if abs(0.3 - 0.02 * k) < min_sep)
    assert sep["t_unix_s"] == sent[first_close]
    force = next(v for v in result["violations"] if v["check"] == "force")
    assert force["t_unix_s"] == sent[20] and force["value"] == 3.0
    assert result["agents_seen"] == 2 and result["samples_checked"] == 60
    # how far behind it judged: 60 samples, on one machine within a few polls of 20 ms
    checking = result["checking"]
    assert checking["samples"] == 60 and checking["agents"] == 2
    assert 0.0 <= checking["lag_p50_s"] <= checking["lag_p99_s"] <= checking["lag_max_s"] < 1.0


def test_a_frozen_agent_is_silent_then_vanished_whichever_comes_first(plan) -> None:
    """Silence makes it lost after lost_after_s; its token may vanish later: still reported."""
    c = checker(plan, silent_after_s=0.5, lost_after_s=1.0)
    c.agent_alive("f", T0)
    for k in range(10):
        c.check([named("f", T0 + k * 0.02, 0.0)])
    got = []
    for k in range(1, 400):  # 4 s of checks at 100 Hz; the token vanishes 1.3 s after freezing
        t = T0 + 0.18 + k * 0.01
        if abs(t - (T0 + 1.48)) < 0.005:
            c.agent_gone("f", t)
        got += [(v.check, round(v.t_unix_s - T0, 2)) for v in c.check_silence(t)]
    assert got == [("silent", 0.18), ("vanished", 1.48)]
    assert c.report()["lost_agents"] == ["f"]


def test_a_sample_is_taken_only_as_the_agent_whose_key_it_arrived_on(plan) -> None:
    """Issue 15: a sample published on a04's key but naming a03 was accepted as a03.  Now it
    is refused and counted, and a03 is judged only by what arrives on its own key."""
    with MonitoredBus(plan) as bus:
        own = bus.rogue.declare_publisher(wire.telemetry_key("t", "a03"))
        other = bus.rogue.declare_publisher(wire.telemetry_key("t", "a04"))
        for _ in range(10):
            t = time.time()
            honest = rogue_sample(t, (0.0, 0.5)).__dict__ | {"agent_id": "a03"}
            own.put(wire.build_telemetry(wire.TelemetrySample(**honest)))
            # on a04's key, naming a03, a collision with it and a force far beyond the limit
            forged = rogue_sample(t, (0.0, 0.5), cmd_N=50.0).__dict__ | {"agent_id": "a03"}
            other.put(wire.build_telemetry(wire.TelemetrySample(**forged)))
            time.sleep(0.02)
        deadline = time.monotonic() + 5.0
        while bus.checker.samples_checked < 10 and time.monotonic() < deadline:
            time.sleep(0.05)
        result = bus.finish()
    assert result["violations"] == []  # the forged force and collision were never checked
    assert result["agent_ids"] == ["a03"] and result["samples_checked"] == 10
    mis = result["refused"]["misaddressed"]  # one place for refused telemetry
    assert mis["count"] == 10 and mis["by_agent"] == {"a04": 10}
    assert mis["first"][0]["key_agent"] == "a04" and mis["first"][0]["body_agent"] == "a03"


def test_misaddressed_messages_are_counted_within_bounds_under_a_flood() -> None:
    from service.checker import REFUSED_NAMED

    c = TelemetryChecker(CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0))
    for k in range(5000):
        c.note_misaddressed(f"ghost{k}", "a00", T0 + k * 1e-3)
    rep = c.report()["refused"]["misaddressed"]
    assert rep["count"] == 5000
    assert len(rep["by_agent"]) == REFUSED_NAMED and len(rep["first"]) == REFUSED_NAMED


def test_a_full_inbox_drops_and_counts_and_unknown_keys_are_refused_unparsed(
    plan, monkeypatch
) -> None:
    """Under a flood the loop's memory is bounded: beyond MAX_INBOX messages between two drains
    the rest are dropped unread (refused.overload); and a message on the key of an agent
    outside the mission is refused without parsing its body (it is not even telemetry)."""
    import service.monitor as monitor_module

    monkeypatch.setattr(monitor_module, "MAX_INBOX", 50)
    bus = MonitoredBus(
        plan, run_s=20.0, checker_kw={"references": {"good": (0.0, 0.5)}}, poll_s=5.0
    )
    with bus:  # subscribed, and sleeping 5 s before its next drain
        sender = bus.rogue
        sender.put(wire.telemetry_key("t", "ghost"), b"not even json")
        pub = sender.declare_publisher(wire.telemetry_key("t", "good"))
        for _ in range(200):
            good = rogue_sample(time.time(), (0.0, 0.5)).__dict__ | {"agent_id": "good"}
            pub.put(wire.build_telemetry(wire.TelemetrySample(**good)))
        mon = bus.monitor
        assert wait_for(lambda: mon.overflow == 151, 3.0), mon.overflow  # 49 good ones kept
        result = bus.finish(timeout_s=12.0)  # (it sees the stop after its 5 s sleep)
    assert result["refused"]["overload"]["count"] == 151
    assert result["samples_checked"] == 49
    assert mon.malformed == 0  # the ghost's garbage was never parsed
    assert result["refused"]["unknown_agent"]["by_agent"] == {"ghost": 1}


def _stamped(ids: list[str], t: float) -> wire.TelemetryColumns:
    """One batch of agents ids, all stamped t (s)."""
    return wire.TelemetryColumns.from_samples(
        [
            wire.TelemetrySample(**(rogue_sample(t, (0.0, 0.5)).__dict__ | {"agent_id": a}))
            for a in ids
        ]
    )


def test_checking_stats_give_the_lag_quantiles_and_the_slowest_agent() -> None:
    t0 = 1_800_000_000.0
    stats = CheckingStats(flight_start_unix_s=t0 + 1.0)
    assert stats.report()["samples"] == 0 and stats.report()["min_agent_rate_hz"] is None
    # a00 and a01 heard at 20 Hz for 2 s, a02 at 10 Hz; each batch checked 30 ms after its
    # stamp, but one in ten 400 ms after (a backlog)
    for k in range(41):
        t = t0 + 0.05 * k
        ids = ["a00", "a01"] + (["a02"] if k % 2 == 0 else [])
        stats.add(_stamped(ids, t), t + (0.4 if k % 10 == 5 else 0.03))
    r = stats.report()
    assert r["samples"] == 41 * 2 + 21 and r["agents"] == 3
    assert r["lag_p50_s"] == pytest.approx(0.031, abs=0.0011)
    assert r["lag_p99_s"] == pytest.approx(0.4, abs=0.0011)
    assert r["lag_max_s"] == pytest.approx(0.4, abs=1e-6)
    assert r["min_rate_agent"] == "a02" and r["min_agent_rate_hz"] == pytest.approx(10.0)
    # the flight (from t0 + 1 s on) apart: 21 ticks, two of them late (k = 25 and 35)
    assert r["flight_samples"] == 21 * 2 + 11
    assert r["flight_lag_max_s"] == pytest.approx(0.4, abs=1e-6)
    assert r["flight_lag_p50_s"] == pytest.approx(0.031, abs=0.0011)
    # a stamp ahead of the checker's clock counts as a lag of 0
    stats.add(_stamped(["a03"], t0 + 100.0), t0 + 3.0)
    assert stats.report()["samples"] == r["samples"] + 1
    assert stats.report()["lag_max_s"] == pytest.approx(0.4, abs=1e-6)


def _swaying(agent: str, t: float, x0: float) -> wire.TelemetrySample:
    """An agent at x0 + 0.05 sin(15 t) (m, t in s): jerk up to 169 m/s^3, so a sample 80 ms
    old extrapolated to second order is up to 14 mm off."""
    w, amp = 15.0, 0.05
    x = x0 + amp * math.sin(w * t)
    v = amp * w * math.cos(w * t)
    a = -amp * w * w * math.sin(w * t)
    return replace(
        rogue_sample(t, (x, 0.5)),
        agent_id=agent,
        velocity=(v, 0.0),
        setpoint_position=(x, 0.5),
        setpoint_velocity=(v, 0.0),
        setpoint_acceleration=(a, 0.0),
        tracking_error_m=0.0,
    )


@pytest.mark.parametrize("hold_s", [0.25, 0.0])
def test_batches_of_one_instant_are_checked_together_when_one_process_is_late(
    plan, hold_s: float
) -> None:
    """Two agent processes sample at the same instants (20 Hz); after the first, the leader's
    batches arrive 80 ms after the follower's.  Held for their instant (the default), the
    checker compares the two agents at one instant and sees their true 30 mm: no alarm.
    Unheld (hold_s 0), the leader is judged from its sample before, extrapolated, and comes
    out closer than the 20 mm limit: the false alarm the hold prevents."""
    assert CheckLimits.from_plan(plan).min_separation_m == pytest.approx(0.02)
    # silence is not what this test judges: on a busy machine the 0.4 s wait after the last
    # batch can stretch past the default 0.5 s limit, so it is set well clear of that
    with MonitoredBus(
        plan, run_s=20.0, checker_kw={"silent_after_s": 5.0}, hold_s=hold_s, watch_router=False
    ) as bus:
        follower = bus.rogue.declare_publisher(wire.batch_key("t", "p0"))
        leader = bus.rogue.declare_publisher(wire.batch_key("t", "p1"))
        t0 = math.floor(time.time() * 20) / 20 + 0.1
        sends = []  # (wall time to send, publisher, payload)
        for k in range(40):
            t = t0 + 0.05 * k
            sends.append((t, follower, wire.build_telemetry_batch([_swaying("f", t, 0.0)], "p0")))
            late = 0.08 if k else 0.0  # known from its first batch on, then always late
            sends.append(
                (t + late, leader, wire.build_telemetry_batch([_swaying("l", t, 0.03)], "p1"))
            )
        sends.sort(key=lambda s: s[0])
        for when, pub, payload in sends:
            time.sleep(max(0.0, when - time.time()))
            pub.put(payload)
        time.sleep(0.4)
        result = bus.finish()
    assert result["samples_checked"] == 80
    if hold_s > 0:
        assert result["violation_count"] == 0, result["violations"][:3]
        assert result["min_separation_m"] == pytest.approx(0.03, abs=1e-6)
        assert result["checking"]["lag_p50_s"] >= 0.08  # held for the leader's batch
    else:
        assert result["min_separation_m"] < 0.02


def test_agents_whose_batches_wait_for_their_instant_are_not_silent(plan) -> None:
    """A process whose batches wait (the hold) for a late one's is heard all the same: silence
    is judged from arrivals, as of the oldest batch still held (here held 0.2 s against a
    silence limit of 0.15 s)."""
    bus = MonitoredBus(
        plan, run_s=20.0, checker_kw={"silent_after_s": 0.15}, hold_s=0.3, watch_router=False
    )
    with bus:
        prompt = bus.rogue.declare_publisher(wire.batch_key("t", "p0"))
        late = bus.rogue.declare_publisher(wire.batch_key("t", "p1"))
        for _ in range(40):
            t = time.time()
            prompt.put(wire.build_telemetry_batch([_swaying("f", t, 0.0)], "p0"))
            # the late process's newest instant is always 0.2 s old: it holds p0's batches
            late.put(wire.build_telemetry_batch([_swaying("l", t - 0.2, 1.0)], "p1"))
            time.sleep(0.05)
        t_last = time.time()
        time.sleep(0.5)  # both fall silent now, truly
        result = bus.finish()
    silent = [v for v in result["violations"] if v["check"] == "silent"]
    # only the true silence after the last batch (dated from f's last sample)
    assert not [v for v in silent if v["agents"] == ["f"] and v["t_unix_s"] < t_last - 0.1], silent
    assert result["checking"]["flight_lag_p50_s"] >= 0.15  # f's batches did wait


@pytest.mark.parametrize("seeded", [False, True])
def test_tokens_present_at_the_start_come_from_the_history_or_from_the_servers_watch(
    plan, seeded: bool
) -> None:
    """The loop learns the tokens present when it starts either from a liveliness history
    query or, given alive_now (the server's own watch), from that: 10,000 tokens delivered at
    once by a history query stalled the router hosted in the server's process past the agents'
    1 s lease.  Either way a token present before the start counts as alive, and one that goes
    afterwards makes its agent vanish."""
    from service.distribution import ReadinessWatch

    ids = ("a01", "a02")
    asked: list[int] = []
    watch: list[ReadinessWatch] = []

    def watch_alive():
        asked.append(1)
        return watch[0].alive()

    bus = MonitoredBus(
        plan,
        run_s=8.0,
        checker_kw={"lost_after_s": 0.3},
        alive_now=watch_alive if seeded else None,
    )
    # the tokens are present before the monitor starts, and the server's watch has them
    tokens = {a: bus.rogue.liveliness().declare_token(wire.alive_key("t", a)) for a in ids}
    watch.append(ReadinessWatch(bus.router, "t", time.time))
    try:
        assert wait_for(lambda: watch[0].alive() == set(ids), 5.0)
        with bus:
            agents = bus.checker.agents
            assert wait_for(lambda: all(a in agents and agents[a].alive for a in ids), 5.0)
            tokens.pop("a02").undeclare()
            assert wait_for(lambda: agents["a02"].lost, 5.0)
            result = bus.finish()
    finally:
        watch[0].close()
    assert bus.checker.agents["a01"].alive is True
    assert [v["agents"] for v in result["violations"] if v["check"] == "vanished"] == [["a02"]]
    assert asked == ([1] if seeded else [])  # asked once, at the start
