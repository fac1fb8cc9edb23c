"""The server's Zenoh side: signing key, hosted or external router, publish, queryable, withdraw."""

from __future__ import annotations

import base64
import copy
import json
import stat
import time
from pathlib import Path

import pytest

from firmware_sim import wire, zlink
from service.distribution import (
    KEY_FILE,
    PUBLIC_KEY_FILE,
    DistributionSettings,
    Distributor,
    PlanDocumentError,
    ZenohPublisher,
    load_or_create_signing_key,
    open_router,
)
from service.pipeline import safe_plan_document
from service.schemas.plan import PlanDocument
from tests.helpers import free_port, wait_for

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


@pytest.fixture(scope="module")
def plan() -> PlanDocument:
    return safe_plan_document(json.loads((EXAMPLES / "paper_case_study.json").read_text()))


def test_signing_key_is_made_once_kept_private_and_its_public_half_published(tmp_path) -> None:
    k1 = load_or_create_signing_key(tmp_path)
    mode = stat.S_IMODE((tmp_path / KEY_FILE).stat().st_mode)
    assert mode == 0o600
    k2 = load_or_create_signing_key(tmp_path)
    assert wire.key_id(k1) == wire.key_id(k2)
    pub = (tmp_path / PUBLIC_KEY_FILE).read_text().strip()
    assert wire.key_id(wire.decode_public_key(pub)) == wire.key_id(k1)


def test_a_corrupt_key_file_names_the_fix(tmp_path) -> None:
    (tmp_path / KEY_FILE).write_text("nonsense")
    with pytest.raises(Exception, match="move it away"):
        load_or_create_signing_key(tmp_path)


def test_hosted_router_publishes_and_serves_the_current_map_to_late_agents(tmp_path, plan):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = DistributionSettings(data_dir=tmp_path, fleet="t", listen=(endpoint,))
    with Distributor(settings) as dist:
        assert dist.hosts_router and dist.endpoints == (endpoint,)
        start = time.time() + 10.0
        early = zlink.open_client([endpoint])
        try:
            r_early = zlink.MapReceiver(early, "t", wire.decode_public_key(dist.public_key_text))
            assert r_early.start(query_timeout_s=0.5) is None  # nothing published yet
            res = dist.publish("m1", plan, start)
            assert res["plan_version"] >= 1 and res["valid_until_unix_s"] > start + 6.5
            assert res["key_expr"] == "fleet/t/missions/m1/map"
            assert wait_for(lambda: r_early.current() is not None)  # by subscription
            late = zlink.open_client([endpoint])
            try:
                r_late = zlink.MapReceiver(late, "t", wire.decode_public_key(res["public_key"]))
                vm = r_late.start(query_timeout_s=2.0)  # by the queryable
                assert vm is not None and vm.plan_version == res["plan_version"]
                assert vm.start_time_unix_s == start
                assert vm.motion_map.to_dict() == plan.motion_map.to_wire()
                w = dist.withdraw("m1")
                assert w["plan_version"] > res["plan_version"]
                assert wait_for(lambda: r_late.current().withdrawn)
                assert wait_for(lambda: r_early.current().withdrawn)
                r_late.close()
            finally:
                late.close()
            r_early.close()
        finally:
            early.close()


def test_plan_versions_increase_even_when_the_clock_steps_back(tmp_path, plan) -> None:
    times = iter([2000.0, 1000.0, 1000.0, 3000.0])
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = DistributionSettings(data_dir=tmp_path, fleet="t", listen=(endpoint,))
    with Distributor(settings, clock=lambda: next(times)) as dist:
        versions = [dist.publish("m1", plan, 5000.0)["plan_version"] for _ in range(3)]
        versions.append(dist.renew("m1", 9000.0)["plan_version"])
    assert versions == sorted(set(versions)) and versions[0] == 2_000_000


def test_external_router_setting_makes_the_server_a_client(tmp_path, plan) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router([endpoint])
    try:
        settings = DistributionSettings(data_dir=tmp_path, fleet="t", connect=(endpoint,))
        with Distributor(settings) as dist:
            assert not dist.hosts_router
            dist.publish("m7", plan, time.time() + 5)
            agent = zlink.open_client([endpoint])
            try:
                r = zlink.MapReceiver(agent, "t", wire.decode_public_key(dist.public_key_text))
                vm = r.start(query_timeout_s=2.0)
                assert vm is not None and vm.mission_id == "m7"
                r.close()
            finally:
                agent.close()
    finally:
        router.close()


def test_map_message_size_does_not_depend_on_the_number_of_agents(tmp_path, plan) -> None:
    raw = json.loads((EXAMPLES / "paper_case_study.json").read_text())
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sizes, body_sizes, phases = {}, {}, {}
    with Distributor(DistributionSettings(data_dir=tmp_path, fleet="t", listen=(endpoint,))) as d:
        for n in (16, 64, 400):
            sc = copy.deepcopy(raw)
            sc["agents"] = {
                "generate": {"count": n, "layout": "grid", "min_spacing_m": 0.1},
                "radius_m": 0.01,
                "mass_kg": 0.2,
            }
            doc = safe_plan_document(sc)
            assert doc.agents.count == n
            sizes[n] = d.publish(f"n{n:05d}", doc, 1_800_000_000.0)["map_bytes"]
            phases[n] = len(doc.motion_map.phases)
            assert len(d.current_envelope(f"n{n:05d}")) == sizes[n]
            body_sizes[n] = len(wire.parse_map_envelope(d.current_envelope(f"n{n:05d}")).body_bytes)
    # The same route gives the same phases for any N; the envelope holds those and nothing per
    # agent.  Only the planner's floating-point digits may differ (a repr is 1 to 24 chars).
    assert len(set(phases.values())) == 1
    assert max(body_sizes.values()) - min(body_sizes.values()) <= 24, body_sizes
    # the envelope carries the body in base64: 4 characters per 3 bytes, in whole quads
    assert max(sizes.values()) - min(sizes.values()) <= 4 * (24 // 3 + 1), sizes


def test_published_maps_and_withdraws_are_signed_over_their_body_bytes(tmp_path, plan) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Distributor(DistributionSettings(data_dir=tmp_path, fleet="t", listen=(endpoint,))) as d:
        public = wire.decode_public_key(d.public_key_text)
        res = d.publish("m1", plan, 1_800_000_000.0)
        data = d.current_envelope("m1")
        frame = json.loads(data)
        assert frame["version"] == wire.ENVELOPE_VERSION == 2
        env = wire.open_map_envelope(data, public)
        assert env.body_bytes == base64.b64decode(frame["body"])
        assert env.plan_version == res["plan_version"]
        assert env.motion_map().to_dict() == plan.motion_map.to_wire()
        w = d.withdraw("m1")
        withdraw = wire.open_map_envelope(d.current_envelope("m1"), public)
        assert withdraw.kind == wire.KIND_WITHDRAW and withdraw.plan_version == w["plan_version"]


def test_bad_plan_documents_name_the_field(tmp_path, plan: PlanDocument) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    pub = ZenohPublisher(
        Distributor(DistributionSettings(data_dir=tmp_path, fleet="t", listen=(endpoint,)))
    )
    # maps the schema accepts but the map's rules refuse: a gap between phases, no phases
    gap = [*plan.motion_map.phases]
    gap[1] = gap[1].model_copy(update={"t0_s": gap[1].t0_s + 0.5})
    try:
        for phases, what in ((gap, "phases\\[1\\].t0_s"), ([], "at least one phase")):
            bad = plan.model_copy(
                update={"motion_map": plan.motion_map.model_copy(update={"phases": phases})}
            )
            with pytest.raises(PlanDocumentError, match=f"plan.motion_map: .*{what}"):
                pub.publish("m1", bad, time.time())
        assert pub.distributor.current_envelope("m1") is None  # nothing was published
    finally:
        pub.close()


def test_a_taken_port_names_the_fix(tmp_path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    first = open_router([endpoint])
    try:
        with pytest.raises(Exception, match="free port"):
            open_router([endpoint])
    finally:
        first.close()


def _telemetry(aid: str, state: str, mission: str | None, pos) -> bytes:
    p = tuple(float(v) for v in pos)
    return wire.build_telemetry(
        wire.TelemetrySample(
            agent_id=aid,
            t_unix_s=time.time(),
            mission_id=mission,
            plan_version=None,
            state=state,
            position=p,
            velocity=(0.0, 0.0),
            command=(0.0, 0.0),
            command_N=0.0,
            command_kind="force",
            setpoint_position=p,
            setpoint_velocity=(0.0, 0.0),
            setpoint_acceleration=(0.0, 0.0),
            tracking_error_m=0.0,
        )
    )


def test_readiness_sees_the_fleet_through_zenoh_before_any_publish(tmp_path, plan) -> None:
    """Real tokens and telemetry from a client session: the server names the agent with
    nothing (missing), with a token only (silent), flying another mission, and out of place."""
    from firmware_sim.evaluator import evaluate_swarm
    from service.commands.common import reference_positions
    from service.distribution import mission_agent_ids, motion_map_of

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = DistributionSettings(data_dir=tmp_path, fleet="t", listen=(endpoint,))
    sp = evaluate_swarm(motion_map_of(plan), 0.0, reference_positions(plan))[0]
    ids = mission_agent_ids(len(sp))
    with Distributor(settings) as dist:
        fleet = zlink.open_client([endpoint])
        try:
            tokens = [fleet.liveliness().declare_token(wire.alive_key("t", a)) for a in ids[1:]]

            def send() -> None:
                for i, aid in enumerate(ids):
                    if aid in ("a00", "a01"):
                        continue  # a00: nothing at all; a01: a token only
                    state, mission, pos = wire.STATE_IDLE, None, sp[i]
                    if aid == "a04":
                        state, mission = wire.STATE_FLYING, "other"
                    if aid == "a05":
                        pos = sp[i] + [0.3, 0.4]
                    fleet.put(wire.telemetry_key("t", aid), _telemetry(aid, state, mission, pos))

            def problems() -> dict[str, str]:
                send()
                return {p.agent_id: p.problem for p in dist.readiness("m1", plan)}

            want = {
                "a00": "missing",
                "a01": "silent",
                "a04": "other_mission",
                "a05": "out_of_place",
            }
            assert wait_for(lambda: problems() == want, timeout_s=10.0), problems()
            off = next(p for p in dist.readiness("m1", plan) if p.agent_id == "a05")
            assert off.distance_m == pytest.approx(0.5, abs=1e-6)
            for t in tokens:
                t.undeclare()
        finally:
            fleet.close()


def test_a_restarted_distributor_serves_the_stored_envelope_again(tmp_path, plan) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = DistributionSettings(data_dir=tmp_path, fleet="t", listen=(endpoint,))
    start = time.time() + 30.0
    with Distributor(settings) as first:
        res = first.publish("m1", plan, start)
        kept = first.served_map("m1")
    assert kept is not None and not kept.withdrawn and kept.plan_version == res["plan_version"]
    with Distributor(settings) as again:  # a new process: nothing published by it yet
        again.restore(
            "m1",
            kept.envelope,
            plan_version=kept.plan_version,
            start_time_unix_s=kept.start_unix_s,
            valid_until_unix_s=kept.valid_until_unix_s,
            plan_doc=plan,
        )
        late = zlink.open_client([endpoint])
        try:
            r = zlink.MapReceiver(late, "t", wire.decode_public_key(again.public_key_text))
            vm = r.start(query_timeout_s=2.0)
            assert vm is not None and vm.plan_version == res["plan_version"]
            assert vm.start_time_unix_s == start
            # later versions stay above the restored one, and renew works on it
            assert again.renew("m1", start + 100.0)["plan_version"] > res["plan_version"]
            r.close()
        finally:
            late.close()


def test_resume_serves_again_finishes_an_ended_report_and_resumes_a_flying_one(tmp_path, plan):
    from service.storage import MissionStore

    t = [time.time()]
    store = MissionStore(tmp_path / "m.sqlite3", clock=lambda: t[0])
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = DistributionSettings(data_dir=tmp_path, fleet="t", listen=(endpoint,))
    sink: dict[str, list[dict]] = {}

    def save(mid: str, report: dict) -> None:
        sink.setdefault(mid, []).append(report)

    try:
        with Distributor(settings) as first:
            ended, flying = store.create(plan).id, store.create(plan).id
            t0 = t[0]
            for mid, start in ((ended, t0 - 5.0), (flying, t0 + 30.0)):
                store.start(
                    mid,
                    start,
                    publish=lambda p, s, mid=mid: first.publish(mid, p, s),
                    served=lambda mid=mid: first.served_map(mid),
                )
            store.save_report(ended, {"final": False, "checked_until_unix_s": t0 - 4.0})
        t[0] += 3.0  # the first mission's end (t0 + 1.5) passes while the server is down
        pub = ZenohPublisher(Distributor(settings), report_sink=save)
        try:
            pub.resume(store.served_missions())
            (done,) = sink[ended]
            assert done["final"] is True and done["server_restarts"] == 1
            assert done["outages"][0]["cause"] == "server"
            assert done["outages"][0]["start_unix_s"] == t0 - 4.0
            # the flying one: its map is served again, its checker runs
            assert pub.distributor.current_envelope(flying) == first.current_envelope(flying)
            # the ended one: never its map again, a withdraw newer than it (no replay)
            served = pub.distributor.served_map(ended)
            assert served is not None and served.withdrawn
            assert served.plan_version > first.served_map(ended).plan_version
            assert wait_for(lambda: flying in sink, timeout_s=5.0)
            assert sink[flying][0]["final"] is False
        finally:
            pub.close()
        last = sink[flying][-1]  # shut down before its end: resumable, not final
        assert last["final"] is False and "checked_until_unix_s" in last
        assert last["outages"][0]["cause"] == "server"
    finally:
        store.close()


def test_a_pause_is_a_signed_stop_served_with_its_map_and_kept_over_a_restart(tmp_path, plan):
    from firmware_sim.stop import plan_stop

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = DistributionSettings(data_dir=tmp_path, fleet="t", listen=(endpoint,))
    with Distributor(settings) as dist:
        start = time.time() - 0.5 * plan.duration_s  # mid-flight
        res = dist.publish("m1", plan, start)
        before = time.time()
        p = dist.stop("m1", "pause")
        after = time.time()
        assert p["kind"] == "pause" and p["stops_plan_version"] == res["plan_version"]
        assert p["plan_version"] > res["plan_version"]
        # t_h is the stop lead ahead of now, in mission time
        lead = settings.stop_lead_s
        assert before + lead - start <= p["t_h_s"] <= after + lead - start
        assert p["t_h_unix_s"] == pytest.approx(start + p["t_h_s"])
        stop = plan_stop(dist._missions["m1"].motion_map, p["t_h_s"])
        assert p["t_rest_s"] == stop.t_rest_s >= p["t_h_s"]
        assert len(p["rest_pose"]["center"]) == plan.dim
        with pytest.raises(Exception, match="is stopped"):
            dist.renew("m1", start + 1e4)
        late = zlink.open_client([endpoint])
        try:
            r = zlink.MapReceiver(late, "t", wire.decode_public_key(dist.public_key_text))
            vm = r.start(query_timeout_s=2.0)  # the queryable: the map, then its stop
            assert vm is not None and vm.plan_version == res["plan_version"]
            assert vm.stop_t_h_s == p["t_h_s"]
            # an abort after the pause: a new kind and version, the earlier t_h
            time.sleep(0.05)
            a = dist.stop("m1", "abort")
            assert (a["kind"], a["t_h_s"]) == ("abort", p["t_h_s"])
            assert a["plan_version"] > p["plan_version"]
            assert wait_for(
                lambda: r.current().stop is not None and r.current().stop.kind == "abort"
            )
            r.close()
        finally:
            late.close()
        kept = dist.served_map("m1")
    assert kept is not None and kept.stop_envelope is not None
    assert kept.stop_t_h_s == p["t_h_s"]
    with Distributor(settings) as again:
        again.restore(
            "m1",
            kept.envelope,
            plan_version=kept.plan_version,
            start_time_unix_s=kept.start_unix_s,
            valid_until_unix_s=kept.valid_until_unix_s,
            plan_doc=plan,
            stop=kept.stop_envelope,
            stop_t_h_s=kept.stop_t_h_s,
        )
        late = zlink.open_client([endpoint])
        try:
            r = zlink.MapReceiver(late, "t", wire.decode_public_key(again.public_key_text))
            vm = r.start(query_timeout_s=2.0)
            assert vm is not None and vm.stop_t_h_s == p["t_h_s"] and vm.stop.kind == "abort"
            r.close()
        finally:
            late.close()
        # later versions stay above the restored stop's
        assert again.stop("m1", "abort")["plan_version"] > a["plan_version"]


def test_a_stop_needs_a_published_map_and_a_positive_lead(tmp_path, plan) -> None:
    with pytest.raises(Exception, match="stop_lead_s"):
        DistributionSettings(data_dir=tmp_path, stop_lead_s=0.0)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = DistributionSettings(data_dir=tmp_path, fleet="t", listen=(endpoint,))
    with Distributor(settings) as dist, pytest.raises(Exception, match="no published map"):
        dist.stop("m1", "pause")


def test_the_publisher_hands_the_stop_to_the_mission_checker(tmp_path, plan) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = DistributionSettings(data_dir=tmp_path, fleet="t", listen=(endpoint,))
    reports: dict = {}
    pub = ZenohPublisher(
        Distributor(settings), report_sink=lambda mid, rep: reports.update({mid: rep})
    )
    try:
        start = time.time() - 0.5 * plan.duration_s
        pub.publish("m1", plan, start)
        checker = pub._checker_objs["m1"]
        assert checker.motion_map is not None and set(checker.references) == {
            f"a{i:02d}" for i in range(plan.agents.count)
        }
        p = pub.stop("m1", "pause")
        assert checker.stopped is not None and checker.stopped.t_h_s == p["t_h_s"]
        # the run ends at rest plus settle_s, long before the map's end
        assert wait_for(
            lambda: reports.get("m1", {}).get("final") is True, 10.0 + p["t_rest_s"] - p["t_h_s"]
        )
    finally:
        pub.close()


@pytest.mark.parametrize(
    ("policy", "expected"),
    [({}, "pause"), ({"on_violation": "abort"}, "abort"), ({"on_violation": "report"}, None)],
)
def test_the_reaction_policy_turns_the_first_violation_into_one_stop(
    tmp_path, plan, policy, expected
) -> None:
    """Real telemetry through Zenoh: two agents of a flying mission at one point (a separation
    violation) make the checker publish the policy's stop once, and the sink record it."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = DistributionSettings(data_dir=tmp_path, fleet="t", listen=(endpoint,))
    recorded: list[tuple[str, str, float]] = []
    pub = ZenohPublisher(
        Distributor(settings),
        report_sink=lambda mid, rep: None,
        stop_sink=lambda mid, kind, res, served: recorded.append((mid, kind, res["t_h_s"])),
    )
    pub.distributor.open()
    client = zlink.open_client([endpoint])
    try:
        pub.publish("m1", plan, time.time() - 0.5 * plan.duration_s, reaction=policy)
        r = zlink.MapReceiver(client, "t", wire.decode_public_key(pub.distributor.public_key_text))
        assert r.start(query_timeout_s=2.0) is not None
        for _ in range(3):  # the same point, twice
            for aid in ("a00", "a01"):
                client.put(
                    wire.telemetry_key("t", aid),
                    _telemetry(aid, wire.STATE_FLYING, "m1", (1.0, 1.0)),
                )
            time.sleep(0.05)
        assert wait_for(lambda: pub.reactions.get("m1"), 5.0)
        (reaction,) = pub.reactions["m1"]
        assert (reaction["event"], reaction["check"], reaction["policy"]) == (
            "violation",
            "separation",
            expected or "report",
        )
        if expected is None:
            time.sleep(0.3)
            assert reaction["stop"] is None and recorded == [] and r.current().stop is None
        else:
            stop = reaction["stop"]
            assert stop["kind"] == expected
            assert reaction["detected_unix_s"] <= reaction["published_unix_s"]
            # its t_h is the reaction's shorter lead ahead of its publishing
            lead = stop["t_h_unix_s"] - stop["issued_unix_s"]
            assert lead == pytest.approx(settings.reaction_lead_s, abs=1e-6)
            assert recorded == [("m1", expected, stop["t_h_s"])]
            assert wait_for(lambda: r.current().stop is not None)  # the agents get it
            assert r.current().stop.kind == expected
        r.close()
    finally:
        client.close()
        pub.close()


def test_a_restart_serves_a_paused_mission_with_its_stop_and_judges_the_stop(tmp_path, plan):
    from service.storage import MissionStore

    store = MissionStore(tmp_path / "m.sqlite3", clock=time.time)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = DistributionSettings(data_dir=tmp_path, fleet="t", listen=(endpoint,))
    policy = {"on_violation": "abort", "on_agent_lost": "pause", "on_leader_lost": "pause"}
    try:
        with Distributor(settings) as first:
            mid = store.create(plan).id
            store.start(
                mid,
                time.time() - 0.5 * plan.duration_s,
                publish=lambda p, s: first.publish(mid, p, s) | {"reaction": policy},
                served=lambda: first.served_map(mid),
            )
            _, stop = store.pause(
                mid,
                publish=lambda p: first.stop(mid, "pause"),
                served=lambda: first.served_map(mid),
            )
            assert stop is not None
            kept = first.current_envelope(mid)
        pub = ZenohPublisher(Distributor(settings), report_sink=lambda m, r: None)
        try:
            pub.resume(store.served_missions())
            cur = pub.distributor._missions[mid]
            assert cur.envelope == kept and cur.stop is not None
            assert (cur.stop_t_h_s, cur.stop_kind) == (stop["t_h_s"], "pause")
            checker = pub._checker_objs[mid]  # resumed, judging against the stop
            assert checker.stopped is not None and checker.stopped.t_h_s == stop["t_h_s"]
            assert pub._policies[mid] == policy
            late = zlink.open_client([endpoint])
            try:
                r = zlink.MapReceiver(
                    late, "t", wire.decode_public_key(pub.distributor.public_key_text)
                )
                vm = r.start(query_timeout_s=2.0)
                assert vm is not None and vm.stop_t_h_s == stop["t_h_s"]
                r.close()
            finally:
                late.close()
        finally:
            pub.close()
    finally:
        store.close()


def test_a_restart_resumes_the_checker_of_an_aborted_missions_landing(tmp_path, plan) -> None:
    from service.storage import MissionStore

    store = MissionStore(tmp_path / "m.sqlite3", clock=time.time)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = DistributionSettings(data_dir=tmp_path, fleet="t", listen=(endpoint,))
    try:
        with Distributor(settings) as first:
            mid = store.create(plan).id
            store.start(
                mid,
                time.time() - 0.5 * plan.duration_s,
                publish=lambda p, s: first.publish(mid, p, s),
                served=lambda: first.served_map(mid),
            )
            store.abort(
                mid,
                publish=lambda p: first.stop(mid, "abort"),
                served=lambda: first.served_map(mid),
            )
            # its landing (any certified plan serves here) is published as the next version
            store.land(
                mid,
                plan,
                time.time() + 5.0,
                publish=lambda p, s: first.publish(mid, p, s),
                served=lambda: first.served_map(mid),
            )
            landing = first.current_envelope(mid)
        pub = ZenohPublisher(Distributor(settings), report_sink=lambda m, r: None)
        try:
            pub.resume(store.served_missions())
            assert pub.distributor.current_envelope(mid) == landing  # served again
            assert mid in pub._checker_objs  # and judged again
        finally:
            pub.close()
    finally:
        store.close()


def test_the_readiness_watch_keeps_only_mission_agents_within_a_bound(tmp_path, monkeypatch):
    """A flood of invented agents (issue 15) grows nothing in the server's readiness watch
    beyond its bound, and a sample naming another agent than its key is not that agent's."""
    import service.distribution as distribution

    monkeypatch.setattr(distribution, "READINESS_AGENTS_KEPT", 5)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = DistributionSettings(data_dir=tmp_path, fleet="t", listen=(endpoint,))
    with Distributor(settings) as dist:
        fleet = zlink.open_client([endpoint])
        try:
            names = ["a00", "a01", "ghost", "a1234567", "r0f3a"] + [f"a{k:03d}" for k in range(9)]
            tokens = [fleet.liveliness().declare_token(wire.alive_key("t", a)) for a in names]
            for aid in names:
                fleet.put(wire.telemetry_key("t", aid), _telemetry(aid, "idle", None, (0, 0)))
            watch = dist._watch
            assert watch is not None
            kept = {"a00", "a01", "a000", "a001", "a002"}  # the first five mission names
            assert wait_for(lambda: set(watch.snapshot()[0]) == kept and watch.ignored >= 18)
            assert watch.snapshot()[1] == kept
            # on a00's key, naming a01, elsewhere: neither a00's state nor a01's
            fleet.put(wire.telemetry_key("t", "a00"), _telemetry("a01", "idle", None, (9, 9)))
            assert wait_for(lambda: b'"a01"' in watch._latest["a00"][0])  # it arrived
            latest, _alive = watch.snapshot()
            assert latest["a00"][0].position == latest["a01"][0].position == (0.0, 0.0)
            assert latest["a00"][0].agent_id == "a00"
            for t in tokens:
                t.undeclare()
        finally:
            fleet.close()


def test_the_readiness_watch_reads_telemetry_batches_bound_to_their_identity(tmp_path) -> None:
    """A process's batch gives each of its agents' state; with a roster, a sample of an agent
    that is not the batch identity's is nobody's state."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = DistributionSettings(data_dir=tmp_path, fleet="t", listen=(endpoint,))
    with Distributor(settings) as dist:
        watch = dist._watch
        assert watch is not None
        fleet = zlink.open_client([endpoint])
        try:

            def batch(identity: str, agents: list[str], x: float) -> bytes:
                samples = [
                    wire.parse_agent_message(_telemetry(a, "idle", None, (x, float(k))))
                    for k, a in enumerate(agents)
                ]
                return wire.build_telemetry_batch(samples, identity)  # type: ignore[arg-type]

            fleet.put(
                wire.batch_key("t", "agents-a00-a01"), batch("agents-a00-a01", ["a00", "a01"], 1)
            )
            assert wait_for(lambda: set(watch.snapshot()[0]) == {"a00", "a01"})
            latest, _ = watch.snapshot()
            assert latest["a01"][0].position == (1.0, 1.0)
            # bound to its identity: with a roster, agents-a00-a01 cannot speak for a02
            watch.roster = {"agents-a00-a01": frozenset({"a00", "a01"})}
            fleet.put(
                wire.batch_key("t", "agents-a00-a01"),
                batch("agents-a00-a01", ["a00", "a02"], 2),
            )
            assert wait_for(lambda: watch.snapshot()[0]["a00"][0].position == (2.0, 0.0))
            assert "a02" not in watch.snapshot()[0]
        finally:
            fleet.close()


def test_reports_so_far_are_stored_no_more_than_their_duty_allows() -> None:
    """The report so far is stored from a thread of its own, and no more often than
    REPORT_DUTY of the time: its JSON encoding holds the interpreter's lock, and at 10,000
    agents a store costs 0.1 to 0.15 s (every second, that was a lag spike every second)."""
    from service.distribution import REPORT_DUTY, _LatestWriter

    t = [0.0]
    stored: list[dict] = []

    def slow_sink(mission_id: str, report: dict) -> None:
        t[0] += 0.2  # a store of 0.2 s on the writer's clock
        stored.append(report)

    writer = _LatestWriter(slow_sink, "m1", clock=lambda: t[0])
    try:
        assert writer.due(1.0, 1.0) and not writer.due(0.5, 1.0)  # nothing stored yet: as asked
        writer.submit({"n": 1})
        assert wait_for(lambda: writer.cost_s > 0.0, 5.0)
        assert writer.cost_s == pytest.approx(0.2)
        # 0.2 s a store: one every 0.2 / REPORT_DUTY = 4 s at most, whatever every_s asks
        assert not writer.due(1.0, 1.0) and not writer.due(3.9, 1.0)
        assert writer.due(0.2 / REPORT_DUTY, 1.0) and writer.due(10.0, 5.0)
    finally:
        writer.close()
    assert stored == [{"n": 1}]
