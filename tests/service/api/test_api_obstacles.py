"""Pop-up obstacles, the timeline and chained submissions through the ASGI app.

The publisher here is a real in-memory one whose stops are the plan's certified stops at
t_h = now + the stop lead (as the Zenoh publisher computes them); the decisions are the
server's own (service.popup with the certificate's proofs), nothing is stubbed.
"""

from __future__ import annotations

import json
from typing import Any

import pytest
from fastapi.testclient import TestClient

from firmware_sim.stop import stop_pose
from service.distribution import motion_map_of
from service.schemas.plan import PlanDocument
from tests.service.api.api_helpers import AUTH, CASE_STUDY, Clock, StoppingPublisher, submit

FORCE = {"force": True}
"""These apps have no Zenoh session, so readiness is unknown: their starts are forced."""

ACROSS_LEG_3 = {"name": "P1", "polygon": [[7.9, -2.3], [8.5, -2.3], [8.5, -1.7], [7.9, -1.7]]}
"""A 0.6 m square on leg 3 of the case study ((7, 1) to (9, -4), t = 4.5 to 6.5 s)."""

FAR_AWAY = {"name": "P2", "polygon": [[0.0, -5.0], [0.5, -5.0], [0.5, -4.5], [0.0, -4.5]]}
"""A square in the domain's lower left corner, metres from every pose the plan flies."""

WALL_AROUND_GOAL = {
    "name": "wall",
    "polygon": [[8.0, -5.2], [10.2, -5.2], [10.2, -2.8], [8.0, -2.8]],
}
"""A block over the whole goal box: no route can reach it."""


def _case_study() -> dict[str, Any]:
    return json.loads(CASE_STUDY.read_text(encoding="utf-8"))


@pytest.fixture
def flying(make_client, clock: Clock) -> tuple[TestClient, StoppingPublisher, str, float]:
    """The case study submitted and started (t = 0 at clock + 3 s)."""
    pub = StoppingPublisher(clock)
    client = make_client(publisher=pub)
    mid = submit(client, _case_study())["id"]
    r = client.post(f"/missions/{mid}/start", json=FORCE, headers=AUTH)
    assert r.status_code == 200, r.text
    return client, pub, mid, r.json()["start_time_unix_s"]


def _add(client: TestClient, mid: str, obstacle: dict[str, Any]):
    return client.post(f"/missions/{mid}/obstacles", json=obstacle, headers=AUTH)


def test_an_obstacle_clear_of_the_rest_of_the_path_changes_nothing(flying, clock: Clock) -> None:
    client, pub, mid, start = flying
    plan_before = client.get(f"/missions/{mid}/plan").json()
    clock.t = start + 3.5  # leg 2
    r = _add(client, mid, FAR_AWAY)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["action"] == "accepted" and body["reasons"] == []
    assert body["assessed_from_s"] == pytest.approx(3.5)
    assert body["clearance_m"] > 4.0  # metres from every pose still flown
    assert body["mission"]["state"] == "started" and pub.stopped == []
    assert client.get(f"/missions/{mid}/plan").json() == plan_before
    kinds = [
        (e["kind"], e.get("action"))
        for e in client.get(f"/missions/{mid}/timeline").json()["entries"]
    ]
    assert ("obstacle", "accepted") in kinds


def test_an_obstacle_behind_the_fleet_is_accepted_one_ahead_is_not(flying, clock: Clock) -> None:
    client, _, mid, start = flying
    behind = {"name": "B", "polygon": [[0.9, 0.6], [1.3, 0.6], [1.3, 1.4], [0.9, 1.4]]}  # leg 1
    clock.t = start + 4.6  # leg 3 has begun: leg 1 is behind
    assert _add(client, mid, behind).json()["action"] == "accepted"


def test_an_obstacle_across_leg_3_stops_the_fleet_and_hands_over_a_certified_replan(
    flying, clock: Clock
) -> None:
    client, pub, mid, start = flying
    old = PlanDocument.model_validate(client.get(f"/missions/{mid}/plan").json())
    clock.t = start + 4.7
    r = _add(client, mid, ACROSS_LEG_3)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["action"] == "replanned", body["reasons"]
    assert body["clearance_m"] < 0.0  # why: the rest of leg 3 crosses the margin
    assert any("P1" in x["message"] for x in body["reasons"])
    stop = body["stop"]
    assert stop["kind"] == "pause" and stop["t_h_s"] == pytest.approx(5.0)
    assert body["stop_path_clear"] is True
    assert body["handover_unix_s"] >= stop["t_rest_unix_s"]
    mission = body["mission"]
    assert mission["state"] == "started" and mission["start_time_unix_s"] == body["handover_unix_s"]
    new = PlanDocument.model_validate(client.get(f"/missions/{mid}/plan").json())
    assert new.certificate.ok and new.duration_s == body["plan_duration_s"]
    assert "P1" in [ob.name for ob in new.scenario.obstacles]  # certified clear of it
    # it starts exactly where the stop rests, on the old plan's path
    assert motion_map_of(new).phases[0].start == stop_pose(motion_map_of(old), stop["t_h_s"])
    assert pub.published[-1][2] == body["handover_unix_s"]
    tl = client.get(f"/missions/{mid}/timeline").json()
    kinds = [(e["kind"], e.get("cause") or e.get("action") or e.get("to")) for e in tl["entries"]]
    assert kinds[-5:] == [
        ("stop", "pause"),
        ("state", "paused"),
        ("state", "started"),
        ("plan", "replan"),
        ("obstacle", "replanned"),
    ]
    # both plan versions can be read back
    first = [e for e in tl["entries"] if e["kind"] == "plan"]
    assert [e["plan_index"] for e in first] == [0, 1]
    assert PlanDocument.model_validate(client.get(f"/missions/{mid}/plans/0").json()) == old
    assert client.get(f"/missions/{mid}/plans/1").json()["duration_s"] == new.duration_s
    assert client.get(f"/missions/{mid}/plans/2").status_code == 404


def test_no_route_around_it_holds_the_fleet_with_the_reasons(flying, clock: Clock) -> None:
    client, pub, mid, start = flying
    clock.t = start + 4.7
    body = _add(client, mid, WALL_AROUND_GOAL).json()
    assert body["action"] == "stopped" and body["stop"] is not None
    assert body["mission"]["state"] == "paused"
    assert len(pub.published) == 1  # nothing handed over
    fields = [x["field"] for x in body["reasons"]]
    assert "obstacle" in fields  # the path crosses it
    assert len(fields) >= 2, body["reasons"]  # and why nothing replaces it


def test_a_paused_mission_keeps_the_obstacle_for_its_resume(flying, clock: Clock) -> None:
    client, _, mid, start = flying
    clock.t = start + 4.7
    stop = client.post(f"/missions/{mid}/pause", headers=AUTH).json()["stop"]
    body = _add(client, mid, FAR_AWAY).json()
    assert body["action"] == "recorded" and body["mission"]["state"] == "paused"
    clock.t = stop["t_rest_unix_s"] + 1.0
    r = client.post(f"/missions/{mid}/resume", json=FORCE, headers=AUTH)
    assert r.status_code == 200, r.text
    resumed = PlanDocument.model_validate(client.get(f"/missions/{mid}/plan").json())
    assert "P2" in [ob.name for ob in resumed.scenario.obstacles]


@pytest.mark.parametrize(
    ("obstacle", "field"),
    [
        ({"name": "O1", "polygon": [[0, 0], [1, 0], [1, 1]]}, "obstacle.name"),  # taken
        ({"name": "bow", "polygon": [[0, 0], [1, 1], [1, 0], [0, 1]]}, "obstacle.polygon"),
        ({"name": "z", "polygon": [[0, 0], [1, 0], [1, 1]], "z_range": [0, 1]}, "obstacle.z_range"),
        ({"name": "x", "polygon": [[0, 0], [1, 0]]}, "body.polygon"),
        ({"polygon": [[0, 0], [1, 0], [1, 1]]}, "body.name"),
    ],
)
def test_a_bad_obstacle_is_422_naming_the_field(
    flying, obstacle: dict[str, Any], field: str
) -> None:
    client, pub, mid, _ = flying
    r = _add(client, mid, obstacle)
    assert r.status_code == 422, r.text
    assert field in [x["field"] for x in r.json()["reasons"]]
    assert pub.stopped == []


def test_obstacles_need_a_started_or_paused_mission(client: TestClient) -> None:
    mid = submit(client, _case_study())["id"]
    r = _add(client, mid, FAR_AWAY)
    assert r.status_code == 409 and r.json()["reasons"][0]["field"] == "state"
    assert _add(client, "nope", FAR_AWAY).status_code == 404


def test_without_a_publisher_the_mission_pauses_and_says_why(
    client: TestClient, clock: Clock
) -> None:
    mid = submit(client, _case_study())["id"]
    start = client.post(f"/missions/{mid}/start", json=FORCE, headers=AUTH).json()[
        "start_time_unix_s"
    ]
    clock.t = start + 4.7
    body = _add(client, mid, ACROSS_LEG_3).json()
    assert body["action"] == "stopped" and body["mission"]["state"] == "paused"
    assert "publisher" in [x["field"] for x in body["reasons"]]


def test_a_chained_submission_starts_where_the_named_mission_left_the_fleet(
    flying, clock: Clock
) -> None:
    client, _, mid, start = flying
    back = _case_study() | {"name": "back", "start": {"from_mission": mid}}
    back["goal"] = {"center": [0.0, 0.0], "size": [2.0, 2.0], "yaw_deg": 0.0}
    back.pop("agents")
    back.pop("route")
    r = client.post("/missions", json=back, headers=AUTH)
    assert r.status_code == 422  # still flying
    assert r.json()["reasons"][0]["field"] == "start.from_mission"
    old = PlanDocument.model_validate(client.get(f"/missions/{mid}/plan").json())
    clock.t = start + old.duration_s + 1.0  # completed
    r = client.post("/missions", json=back, headers=AUTH)
    assert r.status_code == 201, r.text
    chained = PlanDocument.model_validate(r.json()["plan"])
    assert chained.certificate.ok
    assert motion_map_of(chained).phases[0].start == motion_map_of(old).final_pose
    r = client.post("/missions", json=back | {"start": {"from_mission": "nope"}}, headers=AUTH)
    assert r.status_code == 422 and "no mission" in r.json()["reasons"][0]["message"]


def test_a_chained_submission_from_a_paused_mission_starts_at_its_rest_pose(
    flying, clock: Clock
) -> None:
    client, _, mid, start = flying
    clock.t = start + 3.2
    stop = client.post(f"/missions/{mid}/pause", headers=AUTH).json()["stop"]
    old = PlanDocument.model_validate(client.get(f"/missions/{mid}/plan").json())
    on = _case_study() | {"name": "on", "start": {"from_mission": mid}}
    on.pop("agents")
    on.pop("route")
    r = client.post("/missions", json=on, headers=AUTH)
    assert r.status_code == 201, r.text
    first = motion_map_of(PlanDocument.model_validate(r.json()["plan"])).phases[0].start
    assert first == stop_pose(motion_map_of(old), stop["t_h_s"])
