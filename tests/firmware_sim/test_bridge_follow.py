"""The follower bridge core (fleet bridge --follow): the same decisions as a simulated follower
(FollowerLogic), on a vehicle whose position the bridge only reads."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim import wire
from firmware_sim.bridge import BridgeConfig, BridgeConfigError, FollowerBridgeCore
from firmware_sim.follower import LeaderView
from firmware_sim.leader_wire import LeaderBrief, LeaderStateMessage
from firmware_sim.mavlink.offboard import OffboardConfig

LEADERS = ((-1.0, -1.0, 5.0), (1.0, -1.0, 5.0), (-1.0, 1.0, 5.0), (1.0, 1.0, 5.0))
BRIEF = LeaderBrief("f", "m1", 3, 100.0, 1000.0, LEADERS, 0.05, 0.02, 0.06)


def _core(reference=(0.0, 0.0, 5.0)) -> FollowerBridgeCore:
    core = FollowerBridgeCore(
        BridgeConfig("b03", reference, offboard=OffboardConfig(max_thrust_N=15.0))
    )
    core.vehicle_position = reference
    return core


def _view(t_s: float, shift=(0.0, 0.0, 0.0), silent=()) -> LeaderView:
    """Every leader at rest at its reference shifted by shift (m), stamped t_s and t_s + 0.02."""
    view = LeaderView(BRIEF)
    for k, ref in enumerate(LEADERS):
        if k in silent:
            continue
        p = tuple(r + d for r, d in zip(ref, shift, strict=True))
        view.states[k] = [
            LeaderStateMessage("m1", 3, k, t, p, (0.0,) * 3, (0.0,) * 3, wire.STATE_FLYING)
            for t in (t_s, t_s + 0.02)
        ]
    return view


def test_it_waits_then_joins_and_flies_the_leaders_weighted_sum() -> None:
    core = _core()
    assert core.decide(_view(-1.0), 99.0)[0] == wire.STATE_WAITING
    state, sp, stream = core.decide(_view(1.0, shift=(0.001, 0.0, 0.0)), 101.0)
    assert state == wire.STATE_FLYING and stream and core.logic.joined == "m1"
    np.testing.assert_allclose(sp[0], (0.001, 0.0, 5.0), atol=1e-12)  # the centre of the four


def test_one_silent_leader_is_dropped_and_two_leave_it_braking_not_streaming_the_map() -> None:
    core = _core()
    core.decide(_view(1.0), 101.0)
    state, sp, _ = core.decide(_view(1.2, silent={3}), 101.2)
    assert state == wire.STATE_FLYING and core.logic.weight_set == 4
    np.testing.assert_allclose(sp[0], (0.0, 0.0, 5.0), atol=1e-12)
    state, sp, stream = core.decide(_view(1.4, silent={2, 3}), 101.4)
    assert state == wire.STATE_LEADERS_LOST and stream  # braking (here from rest: holding)
    np.testing.assert_allclose(sp[0], (0.0, 0.0, 5.0), atol=1e-12)
    assert core.decide(_view(1.6), 101.6)[0] == wire.STATE_LEADERS_LOST  # never back


def test_a_follower_far_from_its_setpoint_misses_the_start() -> None:
    core = _core()
    core.vehicle_position = (0.5, 0.0, 5.0)  # 0.5 m off, budget 0.06 m
    state, _, stream = core.decide(_view(1.0), 101.0)
    assert state == wire.STATE_MISSED_START and not stream


def test_a_follower_never_starts_on_the_ground() -> None:
    cfg = BridgeConfig("b03", (0.0, 0.0, 0.0), offboard=OffboardConfig(max_thrust_N=15.0))
    with pytest.raises(BridgeConfigError, match="--follow"):
        FollowerBridgeCore(cfg)
