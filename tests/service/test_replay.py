"""No replay of an ended mission (issue 15, item 3), with the real server restarted.

The attack: after a server restart, a rogue queryable served an aborted mission's recorded,
validly signed map; a fresh agent accepted it and flew it.  Here the mission is aborted or
completed by a real :class:`Distributor` with a real data dir and mission store, the server is
restarted (:meth:`ZenohPublisher.resume`, as ``fleet serve`` does on start-up), a rogue Zenoh
session declares a queryable on the mission's map key replying the recorded envelope (before
or after the server's replies) and puts it on the topic, and a fresh agent's
:class:`MapReceiver` starts: it ends up holding the withdraw or the map with its abort, never
the map alone, and an agent holding what it holds never joins the map.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from firmware_sim import wire, zlink
from firmware_sim.agent import AgentCore, AgentSpec
from firmware_sim.evaluator import evaluate
from firmware_sim.vehicles import vehicle_model
from service.commands.common import reference_positions
from service.distribution import DistributionSettings, Distributor, ZenohPublisher
from service.pipeline import safe_plan_document
from service.schemas.plan import PlanDocument
from service.storage import MissionStore
from tests.helpers import free_port, wait_for

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"

JOINED = (wire.STATE_WAITING, wire.STATE_FLYING, wire.STATE_AT_GOAL)
"""States of an agent that flies (or waits to fly) the map itself."""


@pytest.fixture(scope="module")
def plan() -> PlanDocument:
    return safe_plan_document(json.loads((EXAMPLES / "paper_case_study.json").read_text()))


def _ended_mission(tmp_path: Path, plan: PlanDocument, ending: str) -> tuple[str, bytes, str]:
    """A mission started by a first server run and then aborted mid-flight, or completed;
    returns its id, the map envelope a sniffer recorded, and the endpoint (the run is over)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = DistributionSettings(data_dir=tmp_path, fleet="t", listen=(endpoint,))
    back = [0.0]  # how far behind the real clock the store's is, s
    store = MissionStore(tmp_path / "missions.sqlite3", clock=lambda: time.time() - back[0])
    try:
        with Distributor(settings) as first:
            mid = store.create(plan).id
            # aborted: 1 s into its 6.5 s flight; completed: it ended 1 s ago (valid 600 s more)
            start = time.time() - (1.0 if ending == "aborted" else plan.duration_s + 1.0)
            if ending == "completed":
                back[0] = plan.duration_s + 1.5  # started, as the store sees it, 0.5 s ago
            store.start(
                mid,
                start,
                publish=lambda p, s: first.publish(mid, p, s),
                served=lambda: first.served_map(mid),
            )
            back[0] = 0.0
            recorded = first.current_envelope(mid)
            assert recorded is not None
            if ending == "aborted":
                store.abort(
                    mid,
                    publish=lambda _p: first.stop(mid, "abort"),
                    served=lambda: first.served_map(mid),
                )
        assert store.get(mid).state == ending
    finally:
        store.close()
    return mid, recorded, endpoint


def _fly(vm: zlink.VerifiedMap | None, plan: PlanDocument, at: tuple[float, ...]) -> list[str]:
    """The states of a fresh agent a00 standing at `at` (m) that holds vm for 0.5 s from now."""
    lim = plan.scenario.limits
    now = time.time()
    X = tuple(reference_positions(plan)[0].tolist())
    core = AgentCore(
        AgentSpec("a00", X, initial_position=at),
        vehicle_model(2, plan.agents.mass_kg, max_force_N=lim.max_force_N),
        now,
    )
    return [core.tick(vm, now + k / 50.0).state for k in range(1, 26)]


@pytest.mark.parametrize("rogue_last", [False, True], ids=["rogue-first", "rogue-last"])
@pytest.mark.parametrize("ending", ["aborted", "completed"])
def test_a_recorded_map_replayed_by_a_rogue_after_a_restart_is_never_flown(
    tmp_path, plan, ending: str, rogue_last: bool
) -> None:
    mid, recorded, endpoint = _ended_mission(tmp_path, plan, ending)
    settings = DistributionSettings(data_dir=tmp_path, fleet="t", listen=(endpoint,))
    key = Distributor(settings).private_key.public_key()  # the server's, from its data dir
    # the recording is genuine and current: an agent that heard nothing else would fly it
    m = zlink.MapReceiver(None, "t", key).offer(recorded, source="subscriber")
    assert isinstance(m, zlink.VerifiedMap) and m.motion_map is not None
    X = tuple(reference_positions(plan)[0].tolist())
    on_it = tuple(evaluate(m.motion_map, time.time() - m.start_time_unix_s, X)[0])
    assert set(_fly(m, plan, on_it)) & set(JOINED)

    store = MissionStore(tmp_path / "missions.sqlite3", clock=time.time)
    pub = ZenohPublisher(Distributor(settings), report_sink=lambda _mid, _rep: None)
    sessions = []
    try:
        pub.resume(store.served_missions())  # the restarted server
        rogue = zlink.open_client([endpoint])
        sessions.append(rogue)

        def replay(query) -> None:
            if rogue_last:
                time.sleep(0.2)  # after the server's replies
            query.reply(wire.map_key("t", mid), recorded)

        queryable = rogue.declare_queryable(wire.map_key("t", mid), replay)
        agent = zlink.open_client([endpoint])
        sessions.append(agent)
        adopted: list[zlink.VerifiedMap] = []
        refused: list[zlink.Rejection] = []
        r = zlink.MapReceiver(agent, "t", key, on_change=adopted.append, on_reject=refused.append)
        vm = r.start(query_timeout_s=2.0, refresh_on_reconnect=False)
        rogue.put(wire.map_key("t", mid), recorded)  # and on the topic
        if ending == "completed":  # refused: not newer than its mission's withdraw
            assert wait_for(lambda: [x.reason for x in refused] == ["stale_version"], 3.0)
        else:  # the very map held with its abort: a duplicate, nothing changes
            time.sleep(0.3)
        queryable.undeclare()
        r.close()
        served = pub.served_map(mid)
        assert served is not None
    finally:
        pub.close()
        for s in sessions:
            s.close()
        store.close()
    assert r.current() is vm
    if ending == "completed":
        # the server served a signed withdraw newer than the map: the map was never held
        assert served.withdrawn and served.plan_version > m.plan_version
        assert vm is None and adopted == []
    else:
        # the server served the map and its abort: held together, never the map alone
        assert vm is not None and vm.plan_version == m.plan_version
        assert vm.stop is not None and vm.stop.kind == "abort"
        assert adopted == [vm]
    # an agent standing on the map's setpoint now never joins it
    states = _fly(vm, plan, on_it)
    assert not set(states) & set(JOINED), states
