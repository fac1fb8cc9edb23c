"""Issue 13 (c), the pause half, end to end: real `fleet agent` processes, a real Zenoh router,
and a signed stop published mid-leg 2 by this test with the server's signing key.

The router, the time queryable and the checker run in this process (as in
``tests/e2e/test_flight_rules.py``); the map queryable serves the map and, once published, its
stop (two replies on one key).  Every agent must switch at the common t_h, come to rest within
the certificate's worst stop time and distance, on its path, with 0 violations judged against
the stop's setpoints.
"""

from __future__ import annotations

import math
import threading
import time

import pytest

from firmware_sim import wire
from firmware_sim.stop import plan_stop
from service.checker import CheckLimits, TelemetryChecker
from service.monitor import Monitor
from tests.e2e.test_flight_rules import FLEET, KEY, Fleet, ids
from tests.helpers import wait_for

pytestmark = pytest.mark.slow

AGENTS = list(range(16))


def test_c_a_pause_at_the_peak_of_leg_2_brings_every_agent_to_rest_with_no_violation(
    tmp_path,
) -> None:
    fleet = Fleet(tmp_path)
    try:
        _fly_and_pause(fleet)
    finally:
        fleet.close()


def _fly_and_pause(fleet: Fleet) -> None:
    m = fleet.lp.motion_map
    X = fleet.lp.reference_positions
    stop_doc = fleet.doc.stop
    assert stop_doc is not None
    leg_2 = m.phases[2]
    t_h = leg_2.t0_s + 0.5 * leg_2.duration_s  # its peak path rate
    fleet.agent(AGENTS)
    assert wait_for(
        lambda: all(
            (s := fleet.last(a)) is not None and s.clock_offset_s is not None for a in ids(AGENTS)
        ),
        30.0,
    )
    start = time.time() + 1.5
    map_data = wire.build_map_envelope(
        m,
        fleet=FLEET,
        mission_id="m1",
        plan_version=1,
        start_time_unix_s=start,
        valid_until_unix_s=start + 600.0,
        private_key=KEY,
    )
    served = [map_data]
    lock = threading.Lock()

    def on_query(q) -> None:
        with lock:
            items = list(served)
        for data in items:
            q.reply(wire.map_key(FLEET, "m1"), data)

    fleet._entities.append(fleet.session.declare_queryable(wire.all_maps_key(FLEET), on_query))
    checker = TelemetryChecker(
        CheckLimits.from_plan(fleet.doc),
        mission_id="m1",
        start_time_unix_s=start,
        motion_map=m,
        references={a: tuple(X[i]) for a, i in zip(ids(AGENTS), AGENTS, strict=True)},
    )
    monitor = Monitor(fleet.session, FLEET, checker, watch_router=False)
    report: dict = {}
    until = start + t_h + stop_doc.worst_stop_time_s + 1.5
    runner = threading.Thread(target=lambda: report.update(monitor.run(until)), daemon=True)
    runner.start()
    fleet.session.put(wire.map_key(FLEET, "m1"), map_data)

    # the stop, published 0.6 s before t_h (the fan-out lead), as the server's pause would
    assert wait_for(lambda: time.time() > start + t_h - 0.6, 20.0)
    stop_data = wire.build_stop_envelope(
        kind="pause",
        fleet=FLEET,
        mission_id="m1",
        plan_version=2,
        stops_plan_version=1,
        t_h_s=t_h,
        issued_unix_s=time.time(),
        private_key=KEY,
    )
    checker.stop(t_h)
    with lock:
        served.append(stop_data)
    fleet.session.put(wire.map_key(FLEET, "m1"), stop_data)
    runner.join(until - time.time() + 20.0)
    assert report, "the checker did not finish"
    errs = fleet.close()
    assert report["violations"] == [], (report["violations"], errs)

    stop = plan_stop(m, t_h)
    rest_from = start + t_h + stop_doc.worst_stop_time_s
    for a, i in zip(ids(AGENTS), AGENTS, strict=True):
        mine = [s for s in fleet.all(a) if s.mission_id == "m1"]
        after = [s for s in mine if s.t_unix_s > start + t_h + 0.02]
        assert after and after[0].state == wire.STATE_STOPPING, a
        assert {s.state for s in mine if start + 0.1 < s.t_unix_s < start + t_h - 0.02} == {
            wire.STATE_FLYING
        }
        at_rest = [s for s in mine if s.t_unix_s >= rest_from]
        assert at_rest and {s.state for s in at_rest} == {wire.STATE_PAUSED}, a
        assert all(s.setpoint_velocity == (0.0, 0.0) for s in at_rest)
        assert math.hypot(*at_rest[-1].velocity) < 0.01
        rest_pose = stop.setpoint(m, t_h + 60.0, tuple(X[i]))[0]
        assert math.dist(at_rest[-1].position, rest_pose) < 0.01
        at_h = min(mine, key=lambda s: abs(s.t_unix_s - (start + t_h)))
        assert math.dist(at_rest[-1].position, at_h.position) <= stop_doc.worst_stop_distance_m
