"""The guarded start through the ASGI app: the lead (422 with the earliest time), readiness
(409 naming each agent), ``force`` (readiness only, never the lead), the served envelope kept."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
from fastapi.testclient import TestClient

from service.checker import AgentNotReady
from service.schemas.plan import PlanDocument
from service.storage import MissionStore, ServedMap
from tests.service.api.api_helpers import AUTH, Clock, stop_facts, submit


class ReadinessPublisher:
    """A real in-memory publisher with a readiness view the test sets."""

    def __init__(self) -> None:
        self.not_ready: list[AgentNotReady] = []
        self.asked: list[tuple[str, int, float]] = []
        self.reactions: list[dict | None] = []
        self.published: list[tuple[str, float]] = []
        self.envelopes: dict[str, ServedMap] = {}
        self.plans: dict[str, PlanDocument] = {}

    def readiness(
        self, mission_id: str, plan_doc: PlanDocument, *, fresh_s: float
    ) -> list[AgentNotReady]:
        self.asked.append((mission_id, plan_doc.agents.count, fresh_s))
        return list(self.not_ready)

    def publish(
        self,
        mission_id: str,
        plan_doc: PlanDocument,
        start_time_unix_s: float,
        *,
        reaction: dict | None = None,
    ) -> dict:
        self.reactions.append(reaction)
        self.published.append((mission_id, start_time_unix_s))
        self.plans[mission_id] = plan_doc
        self.envelopes[mission_id] = ServedMap(
            mission_id, b"signed-map", 7, start_time_unix_s, start_time_unix_s + 60, False
        )
        return {"plan_version": 7}

    def stop(self, mission_id: str, kind: str) -> dict:
        cur = self.envelopes[mission_id]
        self.envelopes[mission_id] = replace(cur, stop_envelope=b"signed-stop", stop_t_h_s=1.0)
        return stop_facts(mission_id, kind, self.plans[mission_id], cur.start_unix_s, 1.0, 8)

    def served_map(self, mission_id: str) -> ServedMap | None:
        return self.envelopes.get(mission_id)


def test_a_start_in_the_past_or_too_soon_is_422_with_the_earliest_time(
    make_client, scenario: dict[str, Any], clock: Clock
) -> None:
    pub = ReadinessPublisher()
    client = make_client(publisher=pub)
    mid = submit(client, scenario)["id"]
    for start, word in ((clock.t - 1.0, "in the past"), (clock.t + 2.9, "too soon")):
        # force overrides readiness, never the lead
        r = client.post(
            f"/missions/{mid}/start", json={"start_time_unix_s": start, "force": True}, headers=AUTH
        )
        assert r.status_code == 422, r.text
        body = r.json()
        assert body["earliest_start_unix_s"] == clock.t + 3.0
        assert body["reasons"][0]["field"] == "start_time_unix_s"
        assert word in body["reasons"][0]["message"]
        assert f"{clock.t + 3.0:.3f}" in body["reasons"][0]["fix"]
    assert pub.published == [] and pub.asked == []
    assert client.get(f"/missions/{mid}").json()["state"] == "planned"
    r = client.post(
        f"/missions/{mid}/start", json={"start_time_unix_s": clock.t + 3.0}, headers=AUTH
    )
    assert r.status_code == 200, r.text
    assert pub.published == [(mid, clock.t + 3.0)]


def test_the_lead_is_a_setting_and_no_body_starts_at_now_plus_the_lead(
    make_client, scenario: dict[str, Any], clock: Clock
) -> None:
    pub = ReadinessPublisher()
    client = make_client(publisher=pub, start_lead_s=5.0, readiness_fresh_s=0.5)
    mid = submit(client, scenario)["id"]
    r = client.post(
        f"/missions/{mid}/start", json={"start_time_unix_s": clock.t + 4.0}, headers=AUTH
    )
    assert (r.status_code, r.json()["earliest_start_unix_s"]) == (422, clock.t + 5.0)
    r = client.post(f"/missions/{mid}/start", headers=AUTH)
    assert r.status_code == 200, r.text
    assert r.json()["start_time_unix_s"] == clock.t + 5.0
    assert pub.asked == [(mid, 4, 0.5)]


def test_agents_not_ready_are_409_naming_each_and_force_overrides(
    make_client, scenario: dict[str, Any], clock: Clock
) -> None:
    pub = ReadinessPublisher()
    pub.not_ready = [
        AgentNotReady("a01", "missing", "a01 is missing"),
        AgentNotReady("a03", "out_of_place", "a03 is out of place", 0.4, 0.02),
    ]
    client = make_client(publisher=pub)
    mid = submit(client, scenario)["id"]
    r = client.post(f"/missions/{mid}/start", headers=AUTH)
    assert r.status_code == 409, r.text
    body = r.json()
    assert [a["agent_id"] for a in body["not_ready"]] == ["a01", "a03"]
    assert body["not_ready"][1] | {} == {
        "agent_id": "a03",
        "problem": "out_of_place",
        "message": "a03 is out of place",
        "distance_m": 0.4,
        "budget_m": 0.02,
    }
    assert [x["field"] for x in body["reasons"]] == ["agents.a01", "agents.a03"]
    assert body["not_ready_count"] == 2
    assert "force" in body["reasons"][0]["fix"]
    assert pub.published == []
    assert client.get(f"/missions/{mid}").json()["state"] == "planned"
    pub.not_ready = []
    r = client.post(f"/missions/{mid}/start", json={"force": False}, headers=AUTH)
    assert r.status_code == 200, r.text
    # and with agents missing, force starts anyway
    mid2 = submit(client, scenario)["id"]
    pub.not_ready = [AgentNotReady("a00", "missing", "a00 is missing")]
    r = client.post(f"/missions/{mid2}/start", json={"force": True}, headers=AUTH)
    assert r.status_code == 200, r.text
    assert [m for m, _ in pub.published] == [mid, mid2]


def test_without_zenoh_readiness_is_unknown_so_409_unless_forced(
    client: TestClient, scenario: dict[str, Any], clock: Clock
) -> None:
    mid = submit(client, scenario)["id"]
    r = client.post(f"/missions/{mid}/start", headers=AUTH)
    assert r.status_code == 409
    assert r.json()["reasons"][0]["field"] == "readiness"
    assert r.json()["not_ready"] == []
    assert client.get(f"/missions/{mid}").json()["state"] == "planned"
    r = client.post(f"/missions/{mid}/start", json={"force": True}, headers=AUTH)
    assert (r.status_code, r.json()["state"]) == (200, "started")


def test_the_served_envelope_is_stored_then_joined_by_its_stop(
    make_client, scenario: dict[str, Any], clock: Clock, tmp_path
) -> None:
    pub = ReadinessPublisher()
    client = make_client(publisher=pub)
    mid = submit(client, scenario)["id"]
    assert client.post(f"/missions/{mid}/start", headers=AUTH).status_code == 200
    store = MissionStore(tmp_path / "data" / "missions.sqlite3", clock=clock)
    try:
        (served,) = store.served_missions()
        assert (served.record.id, served.served.envelope, served.served.withdrawn) == (
            mid,
            b"signed-map",
            False,
        )
        assert client.post(f"/missions/{mid}/abort", headers=AUTH).status_code == 200
        (served,) = store.served_missions()
        assert (served.served.envelope, served.served.withdrawn) == (b"signed-map", False)
        assert (served.served.stop_envelope, served.served.stop_t_h_s) == (b"signed-stop", 1.0)
        assert served.record.state == "aborted" and served.plan is not None
    finally:
        store.close()
    assert np.isfinite(clock.t)


def test_a_huge_fleet_not_ready_is_listed_up_to_a_cap_and_counted(
    make_client, scenario: dict[str, Any]
) -> None:
    from service.api.routes import MAX_NOT_READY_LISTED

    pub = ReadinessPublisher()
    n = MAX_NOT_READY_LISTED + 23
    pub.not_ready = [
        AgentNotReady(f"a{i:02d}", "missing", f"a{i:02d} is missing") for i in range(n)
    ]
    client = make_client(publisher=pub)
    mid = submit(client, scenario)["id"]
    body = client.post(f"/missions/{mid}/start", headers=AUTH).json()
    assert len(body["not_ready"]) == MAX_NOT_READY_LISTED and body["not_ready_count"] == n
    assert len(body["reasons"]) == MAX_NOT_READY_LISTED + 1
    assert body["reasons"][-1]["message"].startswith("23 more agents are not ready")
