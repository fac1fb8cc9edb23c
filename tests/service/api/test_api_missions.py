"""The mission API through the ASGI app: submission, reads, auth, errors, state machine, hooks."""

from __future__ import annotations

import io
import json
import math
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.pipeline import MAX_SCENARIO_BYTES
from service.schemas.plan import CertificateDoc, PlanDocument
from tests.service.api.api_helpers import (
    AUTH,
    TOKEN,
    Clock,
    small_scenario,
    stop_facts,
    submit,
    variant,
)

FORCE = {"force": True}
"""These apps have no Zenoh session, so readiness is unknown: their starts are forced."""


def test_submit_then_read_back(client: TestClient, scenario: dict[str, Any]) -> None:
    body = submit(client, scenario)
    mid = body["id"]
    assert body["state"] == "planned"
    assert body["certificate"]["ok"] is True
    assert body["plan"]["certificate"] == body["certificate"]
    assert body["plan"]["name"] == "square4"
    assert body["plan"]["agents"]["count"] == 4
    summary = client.get(f"/missions/{mid}").json()
    assert summary["state"] == "planned"
    assert (summary["n_agents"], summary["dim"], summary["certificate_ok"]) == (4, 2, True)
    assert summary["duration_s"] == body["plan"]["duration_s"] > 0
    assert client.get(f"/missions/{mid}/plan").json() == body["plan"]
    assert client.get(f"/missions/{mid}/certificate").json() == body["certificate"]


def test_the_served_plan_is_a_plan_document_with_null_figures_kept(
    client: TestClient, scenario: dict[str, Any]
) -> None:
    body = submit(client, scenario)
    served = client.get(f"/missions/{body['id']}/plan").json()
    doc = PlanDocument.model_validate(served)  # what the OpenAPI document promises
    assert doc.to_json_dict() == served == body["plan"]
    assert CertificateDoc.model_validate(body["certificate"]) == doc.certificate
    # a 2-D plan: thrust figures do not apply and are null, not dropped; no thrust per phase
    assert "max_thrust_N" in served["certificate"] and served["certificate"]["max_thrust_N"] is None
    assert all("peak_thrust_N" not in ph and "peak_force_N" in ph for ph in served["phases"])
    assert "route_planner" not in served


def test_writes_need_the_token(client: TestClient, scenario: dict[str, Any]) -> None:
    wrong = {"Authorization": "Bearer wrong-token-0123456789"}
    for headers in ({}, wrong, {"Authorization": TOKEN}):
        r = client.post("/missions", json=scenario, headers=headers)
        assert r.status_code == 401, headers
        assert r.headers["www-authenticate"] == "Bearer"
        assert r.json()["reasons"] == []
    mid = submit(client, scenario)["id"]
    for method, path in (
        ("post", f"/missions/{mid}/start"),
        ("post", f"/missions/{mid}/abort"),
        ("delete", f"/missions/{mid}"),
    ):
        assert client.request(method, path).status_code == 401, path
    assert client.get("/missions").json()["total"] == 1  # reads are open by default
    assert client.get(f"/missions/{mid}").json()["state"] == "planned"  # nothing changed


def test_closed_reads(make_client, scenario: dict[str, Any]) -> None:
    client = make_client(open_reads=False)
    mid = submit(client, scenario)["id"]
    for path in ("/missions", f"/missions/{mid}", f"/missions/{mid}/plan"):
        assert client.get(path).status_code == 401, path
        assert client.get(path, headers={"Authorization": "Bearer nope"}).status_code == 401
        assert client.get(path, headers=AUTH).status_code == 200, path
    assert client.get("/healthz").status_code == 200


def _set(path: str, value: Any):
    def edit(s: dict[str, Any]) -> None:
        *parents, last = path.split(".")
        node = s
        for p in parents:
            node = node[p]
        node[last] = value

    return edit


@pytest.mark.parametrize(
    ("case", "field"),
    [
        ("not_json", "file"),
        ("empty", "file"),
        ("unknown_key", "max_forse_N"),
        ("non_finite", "file"),
        ("too_close", "agents"),
        ("wrong_dimension", "goal.center"),
        ("not_an_object", "file"),
    ],
)
def test_bad_input_is_422_with_reasons(
    client: TestClient, scenario: dict[str, Any], case: str, field: str
) -> None:
    bodies = {
        "not_json": b"{this is not json",
        "empty": b"",
        "unknown_key": variant(scenario, _set("limits.max_forse_N", 2.0)),
        "non_finite": variant(scenario, lambda s: None).replace(b"2.0", b"NaN", 1),
        "too_close": variant(
            scenario, _set("agents.positions", [[-1.0, -1.0], [-0.95, -1.0], [1.0, 1.0]])
        ),
        "wrong_dimension": variant(scenario, _set("goal.center", [3.0, 0.0, 1.0])),
        "not_an_object": b"[1, 2]",
    }
    r = client.post(
        "/missions", content=bodies[case], headers=AUTH | {"Content-Type": "application/json"}
    )
    assert r.status_code == 422, r.text
    body = r.json()
    assert set(body) == {"detail", "reasons"}
    assert body["reasons"], body
    assert all(set(x) == {"field", "message", "fix"} for x in body["reasons"])
    assert any(field in x["field"] or field in x["message"] for x in body["reasons"]), body
    assert client.get("/missions").json()["total"] == 0


def test_every_failed_reason_is_listed(client: TestClient, scenario: dict[str, Any]) -> None:
    def edit(s: dict[str, Any]) -> None:
        s["limits"]["max_forse_N"] = 2.0
        s["start"]["colour"] = "red"

    r = client.post("/missions", content=variant(scenario, edit), headers=AUTH)
    assert r.status_code == 422
    fields = " ".join(x["field"] for x in r.json()["reasons"])
    assert "max_forse_N" in fields and "colour" in fields


def test_oversized_body_is_413(client: TestClient) -> None:
    big = b" " * (MAX_SCENARIO_BYTES + 1)
    r = client.post("/missions", content=big, headers=AUTH)
    assert r.status_code == 413
    assert str(MAX_SCENARIO_BYTES) in r.json()["detail"]

    def chunks():  # no Content-Length: refused while streaming
        chunk = b" " * (1 << 20)
        for _ in range(MAX_SCENARIO_BYTES // len(chunk) + 1):
            yield chunk

    r = client.post("/missions", content=chunks(), headers=AUTH)
    assert r.status_code == 413


def test_request_validation_errors_share_the_shape(client: TestClient) -> None:
    r = client.get("/missions", params={"limit": 0})
    assert r.status_code == 422
    body = r.json()
    assert body["reasons"][0]["field"] == "query.limit"
    assert set(body["reasons"][0]) == {"field", "message", "fix"}
    assert client.get("/missions", params={"state": "flying"}).status_code == 422


def test_state_machine(client: TestClient, scenario: dict[str, Any], clock: Clock) -> None:
    mid = submit(client, scenario)["id"]
    duration = client.get(f"/missions/{mid}").json()["duration_s"]
    start = {"start_time_unix_s": clock.t + 10.0, "force": True}
    r = client.post(f"/missions/{mid}/start", json=start, headers=AUTH)
    assert r.status_code == 200, r.text
    assert r.json()["state"] == "started"
    assert r.json()["start_time_unix_s"] == clock.t + 10.0
    assert r.json()["end_time_unix_s"] == clock.t + 10.0 + duration
    again = client.post(f"/missions/{mid}/start", headers=AUTH)
    assert again.status_code == 409
    assert again.json()["reasons"][0]["field"] == "state"
    assert client.delete(f"/missions/{mid}", headers=AUTH).status_code == 409
    clock.t += 10.0 + duration
    assert client.get(f"/missions/{mid}").json()["state"] == "completed"
    assert client.post(f"/missions/{mid}/abort", headers=AUTH).status_code == 409
    assert client.delete(f"/missions/{mid}", headers=AUTH).status_code == 204
    assert client.get(f"/missions/{mid}").status_code == 404
    assert client.get(f"/missions/{mid}/plan").status_code == 404
    assert client.delete(f"/missions/{mid}", headers=AUTH).status_code == 404


def test_abort_and_start_body_validation(
    client: TestClient, scenario: dict[str, Any], clock: Clock
) -> None:
    mid = submit(client, scenario)["id"]
    assert client.post(f"/missions/{mid}/abort", headers=AUTH).status_code == 409
    for bad in ({"start_time_unix_s": "1"}, {"start": 1.0}, {"start_time_unix_s": True}):
        r = client.post(f"/missions/{mid}/start", json=bad, headers=AUTH)
        assert r.status_code == 422, bad
        assert r.json()["reasons"][0]["field"].startswith("body")
    past = client.post(
        f"/missions/{mid}/start", json={"start_time_unix_s": clock.t - 1e6}, headers=AUTH
    )
    assert past.status_code == 422
    assert past.json()["reasons"][0]["field"] == "start_time_unix_s"
    now = client.post(f"/missions/{mid}/start", json=FORCE, headers=AUTH)
    assert now.json()["start_time_unix_s"] == clock.t + 3.0  # no time: now + the lead
    r = client.post(f"/missions/{mid}/abort", headers=AUTH)
    assert (r.status_code, r.json()["state"]) == (200, "aborted")
    assert client.post(f"/missions/{mid}/abort", headers=AUTH).status_code == 200
    assert client.post(f"/missions/{mid}/start", headers=AUTH).status_code == 409
    assert client.delete(f"/missions/{mid}", headers=AUTH).status_code == 204


class RecordingPublisher:
    """A real, in-memory publisher: remembers what it published and stopped; its stops are
    the plan's certified stops 1 s after the start."""

    def __init__(self, fail: bool = False) -> None:
        self.fail = fail
        self.reactions: list[dict | None] = []
        self.published: list[tuple[str, str, float]] = []
        self.stopped: list[tuple[str, str]] = []
        self.plans: dict[str, tuple[PlanDocument, float]] = {}

    def publish(
        self,
        mission_id: str,
        plan_doc: PlanDocument,
        start_time_unix_s: float,
        *,
        reaction: dict | None = None,
    ) -> dict:
        self.reactions.append(reaction)
        if self.fail:
            raise ConnectionError("no router")
        self.published.append((mission_id, plan_doc.name, start_time_unix_s))
        self.plans[mission_id] = (plan_doc, start_time_unix_s)
        return {"version": len(self.published), "valid_until_unix_s": start_time_unix_s + 3600}

    def stop(self, mission_id: str, kind: str) -> dict:
        if self.fail:
            raise ConnectionError("no router")
        self.stopped.append((mission_id, kind))
        plan, start = self.plans[mission_id]
        return stop_facts(mission_id, kind, plan, start, 1.0, 1 + len(self.stopped))


def test_publisher_hook(make_client, scenario: dict[str, Any], clock: Clock) -> None:
    pub = RecordingPublisher()
    client = make_client(publisher=pub)
    mid = submit(client, scenario)["id"]
    r = client.post(
        f"/missions/{mid}/start", json={"start_time_unix_s": clock.t + 5} | FORCE, headers=AUTH
    )
    assert r.json()["publication"] == {
        "version": 1,
        "valid_until_unix_s": clock.t + 3605,
        # the defaults
        "reaction": {"on_violation": "pause", "on_agent_lost": "report", "on_leader_lost": "pause"},
    }
    assert pub.reactions == [
        {"on_violation": "pause", "on_agent_lost": "report", "on_leader_lost": "pause"}
    ]
    assert pub.published == [(mid, "square4", clock.t + 5)]
    assert client.get(f"/missions/{mid}").json()["publication"]["version"] == 1
    client.post(f"/missions/{mid}/abort", headers=AUTH)
    assert pub.stopped == [(mid, "abort")]


def test_pause_then_abort_publish_stops_and_name_t_h_the_rest_time_and_pose(
    make_client, scenario: dict[str, Any], clock: Clock
) -> None:
    pub = RecordingPublisher()
    client = make_client(publisher=pub)
    mid = submit(client, scenario)["id"]
    assert client.post(f"/missions/{mid}/pause", headers=AUTH).status_code == 409  # planned
    client.post(f"/missions/{mid}/start", json=FORCE, headers=AUTH)
    r = client.post(f"/missions/{mid}/pause", headers=AUTH)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["state"] == "paused"
    stop = body["stop"]
    assert (stop["kind"], stop["t_h_s"]) == ("pause", 1.0)
    assert stop["t_h_unix_s"] == body["start_time_unix_s"] + 1.0
    assert stop["t_rest_s"] >= stop["t_h_s"] and len(stop["rest_pose"]["center"]) == 2
    assert client.get(f"/missions/{mid}").json()["publication"]["stop"] == stop  # stored
    # repeating it publishes nothing and answers with the same stop
    again = client.post(f"/missions/{mid}/pause", headers=AUTH).json()
    assert again["stop"] == stop and pub.stopped == [(mid, "pause")]
    clock.t += 1e5  # a paused mission holds: never completed by the clock
    assert client.get(f"/missions/{mid}").json()["state"] == "paused"
    assert client.delete(f"/missions/{mid}", headers=AUTH).status_code == 409
    r = client.post(f"/missions/{mid}/abort", headers=AUTH)
    assert (r.status_code, r.json()["state"], r.json()["stop"]["kind"]) == (200, "aborted", "abort")
    assert pub.stopped == [(mid, "pause"), (mid, "abort")]
    assert client.post(f"/missions/{mid}/pause", headers=AUTH).status_code == 409
    assert client.delete(f"/missions/{mid}", headers=AUTH).status_code == 204


def test_without_a_publisher_a_pause_is_recorded_with_no_stop(
    client: TestClient, scenario: dict[str, Any]
) -> None:
    mid = submit(client, scenario)["id"]
    client.post(f"/missions/{mid}/start", json=FORCE, headers=AUTH)
    r = client.post(f"/missions/{mid}/pause", headers=AUTH)
    assert (r.status_code, r.json()["state"], r.json()["stop"]) == (200, "paused", None)


def test_failing_publisher_is_503_and_start_is_not_recorded(
    make_client, scenario: dict[str, Any]
) -> None:
    pub = RecordingPublisher(fail=True)
    client = make_client(publisher=pub)
    mid = submit(client, scenario)["id"]
    r = client.post(f"/missions/{mid}/start", json=FORCE, headers=AUTH)
    assert r.status_code == 503
    assert "no router" in r.json()["reasons"][0]["message"]
    assert client.get(f"/missions/{mid}").json()["state"] == "planned"
    pub.fail = False
    assert client.post(f"/missions/{mid}/start", json=FORCE, headers=AUTH).status_code == 200
    pub.fail = True
    for action in ("pause", "abort"):
        r = client.post(f"/missions/{mid}/{action}", headers=AUTH)
        assert r.status_code == 503
        assert (
            r.json()["reasons"][0]["fix"]
            == f"repeat the {action}; the mission's state is unchanged"
        )
        assert client.get(f"/missions/{mid}").json()["state"] == "started"  # nothing stopped
    pub.fail = False
    assert client.post(f"/missions/{mid}/abort", headers=AUTH).status_code == 200
    assert pub.stopped == [(mid, "abort")]


def test_paging(client: TestClient) -> None:
    ids = [submit(client, small_scenario(f"s{i}"))["id"] for i in range(5)]
    first = client.get("/missions", params={"limit": 2}).json()
    assert [m["id"] for m in first["items"]] == ids[:2]
    assert (first["total"], first["next_offset"]) == (5, 2)
    seen, offset = [], 0
    while offset is not None:
        page = client.get("/missions", params={"limit": 2, "offset": offset}).json()
        seen += [m["id"] for m in page["items"]]
        offset = page["next_offset"]
    assert seen == ids
    client.post(f"/missions/{ids[3]}/start", json=FORCE, headers=AUTH)
    started = client.get("/missions", params={"state": "started"}).json()
    assert [m["id"] for m in started["items"]] == [ids[3]]


def test_samples_json_and_npz(client: TestClient, scenario: dict[str, Any]) -> None:
    body = submit(client, scenario)
    mid, duration = body["id"], body["plan"]["duration_s"]
    r = client.get(f"/missions/{mid}/samples", params={"dt": 0.5})
    assert r.status_code == 200, r.text
    js = r.json()
    t = np.asarray(js["t"])
    x = np.asarray(js["x"])
    assert t[0] == 0.0 and t[-1] == pytest.approx(duration, abs=0.5)
    assert x.shape == (len(t), 4, 2)
    assert np.asarray(js["v"]).shape == np.asarray(js["a"]).shape == x.shape
    np.testing.assert_allclose(x[0], np.asarray(scenario["agents"]["positions"]), atol=1e-9)
    np.testing.assert_allclose(x[-1].mean(axis=0), scenario["goal"]["center"], atol=1e-6)
    r = client.get(f"/missions/{mid}/samples", params={"dt": 0.5, "format": "npz"})
    assert r.headers["content-type"] == "application/octet-stream"
    with np.load(io.BytesIO(r.content)) as npz:
        np.testing.assert_array_equal(npz["t"], t)
        np.testing.assert_allclose(npz["x"], x)


@pytest.mark.parametrize(
    "params",
    [
        {"dt": 0},
        {"dt": -1},
        {"dt": "nan"},
        {"dt": "inf"},
        {"dt": 5e-324},
        {"dt": 0.1, "format": "xml"},
        {},
    ],
)
def test_bad_sample_requests(client: TestClient, scenario: dict[str, Any], params: dict) -> None:
    mid = submit(client, scenario)["id"]
    r = client.get(f"/missions/{mid}/samples", params=params)
    assert r.status_code == 422, params
    assert r.json()["reasons"]


def test_sample_size_is_bounded(make_client, scenario: dict[str, Any]) -> None:
    client = make_client(max_sample_points_json=1000)
    mid = submit(client, scenario)["id"]
    r = client.get(f"/missions/{mid}/samples", params={"dt": 1e-3})
    assert r.status_code == 422
    reason = r.json()["reasons"][0]
    assert reason["field"] == "dt" and "format=npz" in reason["fix"]
    shortest = float(reason["fix"].split(">= ")[1].split(" s")[0])
    url = f"/missions/{mid}/samples"
    assert client.get(url, params={"dt": shortest * 1.01}).status_code == 200
    assert client.get(url, params={"dt": 1e-3, "format": "npz"}).status_code == 200


def test_report_hook(client: TestClient, scenario: dict[str, Any]) -> None:
    mid = submit(client, scenario)["id"]
    r = client.get(f"/missions/{mid}/report")
    assert r.status_code == 404 and "no report" in r.json()["detail"]
    assert client.get("/missions/nope/report").status_code == 404
    client.app.state.store.save_report(mid, {"agents_seen": 4, "violations": []})
    assert client.get(f"/missions/{mid}/report").json() == {"agents_seen": 4, "violations": []}
    assert client.get(f"/missions/{mid}").json()["has_report"] is True


def test_health_and_version(client: TestClient, scenario: dict[str, Any]) -> None:
    submit(client, scenario)
    assert client.get("/healthz").json() == {"status": "ok", "missions": 1, "journal_mode": "wal"}
    v = client.get("/version").json()
    assert v["name"] == "continuum-fleet" and v["api_version"] == 1
    assert v["max_scenario_bytes"] == MAX_SCENARIO_BYTES


def test_missions_persist_across_app_restarts(make_client, scenario: dict[str, Any]) -> None:
    first = make_client()
    mid = submit(first, scenario)["id"]
    first.__exit__(None, None, None)
    second = make_client()
    assert second.get(f"/missions/{mid}").json()["id"] == mid
    assert json.loads(second.get(f"/missions/{mid}/plan").text)["name"] == "square4"


def test_start_body_limits_and_bytes(client: TestClient, scenario: dict[str, Any]) -> None:
    mid = submit(client, scenario)["id"]
    url = f"/missions/{mid}/start"
    big = json.dumps({"start_time_unix_s": 1.0, "pad": "x" * 5000}).encode()
    assert client.post(url, content=big, headers=AUTH).status_code == 413
    for raw in (b"\xff\xfe", b"{not json", b"[]", b"null"):
        r = client.post(url, content=raw, headers=AUTH | {"Content-Type": "application/json"})
        assert r.status_code == 422, raw
        assert r.json()["reasons"][0]["field"].startswith("body"), r.json()
    assert client.get(f"/missions/{mid}").json()["state"] == "planned"


def test_405_lists_every_method_of_the_path(client: TestClient) -> None:
    r = client.request("PUT", "/missions")
    assert r.status_code == 405
    assert {m.strip() for m in r.headers["allow"].split(",")} >= {"GET", "POST"}
    r = client.request("PATCH", "/missions/some-id")
    assert {m.strip() for m in r.headers["allow"].split(",")} >= {"GET", "DELETE"}
    assert r.json() == {"detail": "Method Not Allowed", "reasons": []}


def _post(client: TestClient, body: bytes):
    return client.post(
        "/missions", content=body, headers=AUTH | {"Content-Type": "application/json"}
    )


def _fields(r) -> str:
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["reasons"] and all(x["fix"] for x in body["reasons"]), body
    return " ".join(x["field"] for x in body["reasons"])


def test_deep_nesting_is_422_not_a_recursion_error(client: TestClient) -> None:
    r = _post(client, b"[" * 100_000 + b"]" * 100_000)
    assert "file" in _fields(r) and "nest 100000 deep" in r.json()["detail"]
    r = _post(client, b'{"name": ' + b"[" * 100_000)
    assert "nest" in r.json()["detail"]
    assert client.get("/missions").json()["total"] == 0


def test_duplicate_keys_nul_names_and_extreme_numbers_are_422(
    client: TestClient, scenario: dict[str, Any]
) -> None:
    text = json.dumps(scenario).replace(
        '"max_force_N": 2.0', '"max_force_N": 2.0, "max_force_N": 2000'
    )
    assert _fields(_post(client, text.encode())) == "limits.max_force_N"
    assert _fields(_post(client, variant(scenario, _set("name", "a\x00b")))) == "name"
    far = variant(scenario, _set("agents.positions", [[1e300, 0.0], [0.0, 1e300]]))
    assert "agents.positions[0][0]" in _fields(_post(client, far))
    short = variant(scenario, lambda s: s["route"][0].update(duration_s=1e-160))
    assert _fields(_post(client, short)) == "route[0].duration_s"
    spin = variant(scenario, lambda s: s["route"][0].update(yaw_deg=1e308))
    assert _fields(_post(client, spin)) == "route[0].yaw_deg"
    weak = variant(scenario, _set("limits.max_force_N", 1e-300))
    assert _fields(_post(client, weak)) == "limits.max_force_N"
    assert client.get("/missions").json()["total"] == 0


def test_the_servers_caps_are_its_settings(make_client, scenario: dict[str, Any]) -> None:
    client = make_client(max_route_phases=2, max_polygon_vertices=5, max_obstacles=1)

    def route(s: dict[str, Any]) -> None:
        s["route"] = [{"move_to": [3.0, 0.0]}, {"move_to": [0.0, 0.0]}, {"move_to": [3.0, 0.0]}]

    r = _post(client, variant(scenario, route))
    assert _fields(r) == "route" and "max_route_phases" in r.json()["reasons"][0]["fix"]
    hexagon = [[20 + math.cos(k), math.sin(k)] for k in range(6)]
    r = _post(client, variant(scenario, _set("domain", {"polygon": hexagon})))
    assert _fields(r) == "domain.polygon"
    two = [
        {"name": f"o{k}", "polygon": [[10 + k, 10], [10.5 + k, 10], [10.5 + k, 11]]}
        for k in range(2)
    ]
    assert _fields(_post(client, variant(scenario, _set("obstacles", two)))) == "obstacles"
    r = _post(make_client(max_agents=3), json.dumps(scenario).encode())
    assert _fields(r) == "agents" and "max-agents" in r.json()["reasons"][0]["fix"]
    small = make_client(max_agents=4, max_route_phases=3)
    assert (
        small.post("/missions", content=variant(scenario, route), headers=AUTH).status_code == 201
    )


def test_the_route_search_has_the_servers_budget(make_client, scenario: dict[str, Any]) -> None:
    client = make_client(route_budget_s=1e-9)  # spent before the first candidate shape
    r = _post(client, variant(scenario, lambda s: s.pop("route")))
    assert r.status_code == 422 and "budget" in r.json()["detail"], r.text
    assert (
        make_client()
        .post("/missions", content=variant(scenario, lambda s: s.pop("route")), headers=AUTH)
        .status_code
        == 201
    )


def test_a_paused_mission_resumes_with_the_certified_rest_of_its_plan(
    make_client, scenario: dict[str, Any], clock: Clock
) -> None:
    from firmware_sim.stop import stop_pose
    from service.distribution import motion_map_of

    pub = RecordingPublisher()
    client = make_client(publisher=pub)
    mid = submit(client, scenario)["id"]
    assert client.post(f"/missions/{mid}/resume", headers=AUTH).status_code == 409  # planned
    client.post(f"/missions/{mid}/start", json=FORCE, headers=AUTH)
    r = client.post(f"/missions/{mid}/resume", json=FORCE, headers=AUTH)
    assert r.status_code == 409 and "pause it first" in r.json()["reasons"][0]["fix"]
    old_plan = PlanDocument.model_validate(client.get(f"/missions/{mid}/plan").json())
    stop = client.post(f"/missions/{mid}/pause", headers=AUTH).json()["stop"]
    clock.t = stop["t_rest_unix_s"] - 5.0  # not at rest by now + the lead: the start waits
    r = client.post(
        f"/missions/{mid}/resume",
        json={"start_time_unix_s": clock.t + 3.5} | FORCE,
        headers=AUTH,
    )
    assert r.status_code == 422
    assert r.json()["earliest_start_unix_s"] == stop["t_rest_unix_s"]
    clock.t = stop["t_rest_unix_s"] + 10.0
    r = client.post(f"/missions/{mid}/resume", json=FORCE, headers=AUTH)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["state"] == "started" and body["start_time_unix_s"] == clock.t + 3.0
    assert body["publication"]["resumed_after"] == stop
    assert [p[2] for p in pub.published][1:] == [clock.t + 3.0]
    # the mission's plan is the resumed one: it starts where the stop left the fleet
    resumed = PlanDocument.model_validate(client.get(f"/missions/{mid}/plan").json())
    assert body["duration_s"] == resumed.duration_s < old_plan.duration_s
    first = motion_map_of(resumed).phases[0].start
    assert first == stop_pose(motion_map_of(old_plan), stop["t_h_s"])
    # and it can be paused again
    assert client.post(f"/missions/{mid}/pause", headers=AUTH).json()["state"] == "paused"


def test_a_pause_without_a_publisher_cannot_resume(
    client: TestClient, scenario: dict[str, Any]
) -> None:
    mid = submit(client, scenario)["id"]
    client.post(f"/missions/{mid}/start", json=FORCE, headers=AUTH)
    client.post(f"/missions/{mid}/pause", headers=AUTH)
    r = client.post(f"/missions/{mid}/resume", json=FORCE, headers=AUTH)
    assert r.status_code == 409 and "no published stop" in r.json()["reasons"][0]["message"]


def test_the_reaction_policy_is_validated_handed_to_the_publisher_and_kept_on_resume(
    make_client, scenario: dict[str, Any], clock: Clock
) -> None:
    pub = RecordingPublisher()
    client = make_client(publisher=pub)
    mid = submit(client, scenario)["id"]
    for bad in (
        {"on_violation": "land"},
        {"on_agent_lost": "abort"},
        {"on_violation": None},
        {"on_leader_lost": "land"},
    ):
        r = client.post(f"/missions/{mid}/start", json=FORCE | bad, headers=AUTH)
        assert r.status_code == 422
        assert r.json()["reasons"][0]["field"] == f"body.{next(iter(bad))}"
    policy = {"on_violation": "abort", "on_agent_lost": "pause", "on_leader_lost": "abort"}
    r = client.post(f"/missions/{mid}/start", json=FORCE | policy, headers=AUTH)
    assert r.json()["publication"]["reaction"] == policy and pub.reactions == [policy]
    stop = client.post(f"/missions/{mid}/pause", headers=AUTH).json()["stop"]
    clock.t = stop["t_rest_unix_s"]
    r = client.post(f"/missions/{mid}/resume", json=FORCE, headers=AUTH)
    assert r.json()["publication"]["reaction"] == policy and pub.reactions == [policy, policy]
