"""Followers on a fake clock: the case study's leaders streamed by hand (on time, delayed, one
silent, all silent, one lying), the follower block flown against the plan."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from firmware_sim import wire
from firmware_sim.agent import AgentSpec
from firmware_sim.clock import EXACT
from firmware_sim.evaluator import evaluate_swarm
from firmware_sim.follower import FollowerBlock, LeaderView
from firmware_sim.leader_wire import LeaderBrief, LeaderStateMessage
from firmware_sim.vehicles import vehicle_model
from service.pipeline import plan_scenario

ROOT = Path(__file__).resolve().parents[2]
START = 100.0  # the map's t = 0 on the fake clock, s


@pytest.fixture(scope="module")
def leader_plan():
    sc = json.loads((ROOT / "examples" / "paper_case_study.json").read_text())
    sc["mode"] = "leaders"
    p = plan_scenario(sc)
    assert p.certificate.ok and p.leaders is not None
    return p


def fly(p, *, latency_s=0.0, silent=(), silent_from_s=0.0, lie=None, until_s=7.0):
    """Fly the 16 followers from the leaders' stream: each leader sends its state for
    t + H every 20 ms, delivered latency_s later; leaders in silent stop sending from
    silent_from_s; lie = (k, offset m) shifts leader k's streamed position.  Returns the block,
    the largest distance of a follower from its plan position (m) while the mission ran, and
    the states seen."""
    m, X, lp = p.motion_map, p.scenario.positions, p.leaders
    refs = np.array(lp.references)
    brief = LeaderBrief(
        "f",
        "m1",
        1,
        START,
        START + 100.0,
        tuple(map(tuple, refs)),
        lp.horizon_s,
        lp.stream_period_s,
        lp.follower_budget_m,
    )
    specs = [AgentSpec(f"a{i:02d}", tuple(X[i])) for i in range(len(X))]
    block = FollowerBlock(specs, vehicle_model(2, 0.2, max_force_N=2.0), START - 2.0)
    view = LeaderView(brief)
    queue: list[tuple[float, LeaderStateMessage]] = []
    worst, states = 0.0, set()
    for k in range(int((until_s + 2.0) / 0.02)):
        now = START - 2.0 + 0.02 * k
        t = now - START
        ts = t + lp.horizon_s
        x, v, a = evaluate_swarm(m, max(ts, 0.0), refs)
        if ts < 0:
            v = a = np.zeros_like(x)
        for j in range(len(refs)):
            if j in silent and t >= silent_from_s:
                continue
            pos = x[j] + (lie[1] if lie is not None and lie[0] == j and t >= 1.0 else 0.0)
            msg = LeaderStateMessage(
                "m1", 1, j, ts, tuple(pos), tuple(v[j]), tuple(a[j]), wire.STATE_FLYING
            )
            queue.append((now + latency_s, msg))
        for _when, msg in [q for q in queue if q[0] <= now + 1e-9]:
            view.states.setdefault(msg.index, []).append(msg)
        queue = [q for q in queue if q[0] > now + 1e-9]
        block.advance(view, now, EXACT)
        states.add(block.mode)
        if 0.0 <= t <= m.duration_s:
            plan_x = evaluate_swarm(m, t, X)[0]
            worst = max(
                worst, float(np.linalg.norm(np.column_stack(block.position) - plan_x, axis=1).max())
            )
    return block, worst, states


def test_followers_on_time_fly_the_plan_as_map_agents_do(leader_plan) -> None:
    block, worst, states = fly(leader_plan, latency_s=leader_plan.leaders.latency_s)
    assert block.joined == "m1" and block.weight_set == 0
    assert worst < 0.002  # the vehicle's own tracking (map mode: about 1 mm)
    assert wire.STATE_LEADERS_LOST not in states


def test_a_delayed_stream_within_the_horizon_stays_within_the_bound(leader_plan) -> None:
    lp = leader_plan.leaders
    _block, worst, states = fly(leader_plan, latency_s=lp.horizon_s + lp.latency_s)
    assert wire.STATE_LEADERS_LOST not in states
    assert worst < lp.follower_budget_m + 0.05  # the setpoint within the bound; the vehicle lags


def test_one_silent_leader_of_four_is_dropped_exactly(leader_plan) -> None:
    block, worst, states = fly(leader_plan, silent={2}, silent_from_s=2.0)
    assert block.weight_set == 3  # all leaders but leader 2
    assert wire.STATE_LEADERS_LOST not in states
    assert worst < 0.002


def test_two_silent_leaders_leave_the_followers_braking_and_never_back(leader_plan) -> None:
    block, _, _states = fly(leader_plan, silent={0, 1}, silent_from_s=2.0)
    assert block.mode == wire.STATE_LEADERS_LOST  # and it stays so though nothing else changed
    speed = np.linalg.norm(np.column_stack(block.velocity), axis=1)
    assert float(speed.max()) < 1e-3  # braked to rest


def test_a_stream_too_late_for_the_horizon_never_extrapolates_beyond_it(leader_plan) -> None:
    lp = leader_plan.leaders
    block, _, _states = fly(leader_plan, latency_s=2 * lp.horizon_s + 0.02)
    assert block.joined is None and block.mode == wire.STATE_WAITING  # never joined


def test_a_lying_leader_pulls_its_followers_off_the_plan(leader_plan) -> None:
    """What the checker then sees (it compares every follower with the plan): the followers
    with weight on the liar are off by their weight times the lie."""
    _block, worst, _ = fly(leader_plan, lie=(3, np.array([0.3, 0.0])))
    assert worst > 0.1
