"""The viewer's routes in the app (ASGI) and its telemetry sources (in-process and real Zenoh)."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
import zenoh
from fastapi.testclient import TestClient

from firmware_sim import wire
from service.api.app import create_app
from service.api.viewer import TelemetryHub, ZenohTelemetrySource, telemetry_source
from service.distribution import (
    DistributionSettings,
    Distributor,
    ZenohPublisher,
    open_router,
)
from service.settings import Settings
from tests.helpers import free_port, wait_for

TOKEN = "viewer-test-token-0123456789"
EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


@pytest.fixture
def client(tmp_path):
    app = create_app(Settings(data_dir=tmp_path / "data", token=TOKEN))
    with TestClient(app) as c:
        yield c


def test_the_page_and_its_files_are_served(client):
    page = client.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert '<canvas id="map"' in page.text and "/static/viewer.js" in page.text
    js = client.get("/static/viewer.js")
    assert js.status_code == 200 and "javascript" in js.headers["content-type"]
    assert "EventSource" in js.text
    assert client.get("/static/viewer.css").headers["content-type"].startswith("text/css")
    # nothing outside service/static, and no external fetches in the page or its script
    for bad in ("/static/../api/viewer.py", "/static/%2e%2e/api/viewer.py", "/static/nope.js"):
        assert client.get(bad).status_code == 404, bad
    for text in (page.text, js.text, client.get("/static/viewer.css").text):
        assert "http://" not in text and "https://" not in text


def test_viewer_routes_stay_out_of_the_openapi_document(client):
    paths = client.get("/openapi.json").json()["paths"]
    assert "/" not in paths and "/missions/{mission_id}/live" not in paths


def test_live_needs_a_mission_and_a_source(client):
    assert client.get("/missions/nope/live").status_code == 404
    body = (EXAMPLES / "paper_case_study.json").read_bytes()
    created = client.post(
        "/missions", content=body, headers={"Authorization": f"Bearer {TOKEN}"}
    ).json()
    r = client.get(f"/missions/{created['id']}/live")
    assert r.status_code == 503 and "telemetry source" in r.json()["detail"]


def test_hub_routes_messages_by_mission_and_drops_the_oldest_when_full(monkeypatch):
    hub = TelemetryHub()
    a, b = hub.subscribe("m1"), hub.subscribe("m2")
    hub.publish({"kind": "telemetry", "mission": "m1", "agent": "a00"})
    hub.publish({"kind": "violation", "mission_id": "m2", "check": "silent"})
    hub.publish({"kind": "alive", "agent": "a01", "alive": False})  # no mission: everyone
    assert [m["kind"] for m in iter(lambda: a.get(0.0), None)] == ["telemetry", "alive"]
    assert [m["kind"] for m in iter(lambda: b.get(0.0), None)] == ["violation", "alive"]
    b.close()
    assert hub.subscribers == 1
    monkeypatch.setattr("service.api.viewer.SUBSCRIBER_QUEUE", 3)
    c = hub.subscribe("m1")
    for k in range(5):
        hub.publish({"kind": "telemetry", "mission": "m1", "n": k})
    assert [m["n"] for m in iter(lambda: c.get(0.0), None)] == [2, 3, 4] and c.dropped == 2


def _client(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def _sample(agent: str, mission: str, x: float) -> wire.TelemetrySample:
    return wire.TelemetrySample(
        agent_id=agent,
        t_unix_s=1_800_000_000.0,
        mission_id=mission,
        plan_version=1,
        state=wire.STATE_FLYING,
        position=(x, 1.0),
        velocity=(0.0, 0.0),
        command=(0.1, 0.0),
        command_N=0.1,
        command_kind=wire.COMMAND_FORCE,
        setpoint_position=(x - 0.1, 1.0),
        setpoint_velocity=(0.0, 0.0),
        setpoint_acceleration=(0.0, 0.0),
        tracking_error_m=0.1,
    )


def _wait(sub, n: int, timeout_s: float = 10.0) -> list[dict]:
    out: list[dict] = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        m = sub.get(0.1)
        if m is not None:
            out.append(m)
    return out


def test_zenoh_source_relays_real_telemetry_violations_and_liveliness():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router([endpoint])
    agent = _client(endpoint)
    try:
        source = ZenohTelemetrySource(router, "viewtest")
        sub = source.subscribe("m1")
        time.sleep(0.3)
        token = agent.liveliness().declare_token(wire.alive_key("viewtest", "a07"))
        pub = agent.declare_publisher(wire.telemetry_key("viewtest", "a07"))
        pub.put(wire.build_telemetry(_sample("a07", "m1", 2.0)))
        pub.put(wire.build_telemetry(_sample("a07", "other", 3.0)))  # another mission
        pub.put(b"not json")
        v = wire.Violation(
            "tracking",
            ("a07",),
            1_800_000_000.0,
            0.5,
            0.1,
            0.005,
            "m",
            "m1",
            "a07 is 0.1 m from its setpoint",
        )
        agent.put(wire.violations_key("viewtest"), wire.build_violation(v))
        got = _wait(sub, 3)
        kinds = sorted(m["kind"] for m in got)
        assert kinds == ["alive", "telemetry", "violation"], got
        tel = next(m for m in got if m["kind"] == "telemetry")
        assert tel["agent"] == "a07" and tel["pos"] == [2.0, 1.0] and tel["sp_pos"] == [1.9, 1.0]
        assert next(m for m in got if m["kind"] == "alive")["alive"] is True
        token.undeclare()
        gone = _wait(sub, 1)
        assert gone and gone[0] == {**gone[0], "kind": "alive", "agent": "a07", "alive": False}
        # counted on Zenoh's callback thread, in no set order with the other keys' deliveries
        assert wait_for(lambda: source.malformed == 1, 10.0), source.malformed
        # a telemetry batch (one agent process, two agents): each sample relayed alone
        agent.put(
            wire.batch_key("viewtest", "agents-a08-a09"),
            wire.build_telemetry_batch(
                [_sample("a08", "m1", 4.0), _sample("a09", "m1", 5.0)], "agents-a08-a09"
            ),
        )
        both = _wait(sub, 2)
        assert sorted((m["agent"], m["pos"][0]) for m in both) == [("a08", 4.0), ("a09", 5.0)]
        source.close()
    finally:
        agent.close()
        router.close()


def test_app_builds_a_zenoh_source_from_its_publisher_session(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = DistributionSettings(data_dir=tmp_path / "z", fleet="viewtest", listen=(endpoint,))
    publisher = ZenohPublisher(Distributor(settings))
    publisher.distributor.open()
    try:
        app = create_app(Settings(data_dir=tmp_path / "d", token=TOKEN), publisher=publisher)
        src = telemetry_source(app)
        assert isinstance(src, ZenohTelemetrySource)
        assert src.session is publisher.distributor.session and src.fleet == "viewtest"
        assert telemetry_source(app) is src  # made once
        src.close()
        app2 = create_app(Settings(data_dir=tmp_path / "e", token=TOKEN))
        assert telemetry_source(app2) is None
        hub = TelemetryHub()
        app2.state.telemetry_source = hub
        assert telemetry_source(app2) is hub
    finally:
        publisher.close()


def test_hub_is_thread_safe():
    hub = TelemetryHub()
    sub = hub.subscribe("m")

    def put(k: int) -> None:
        for i in range(200):
            hub.publish({"kind": "telemetry", "mission": "m", "k": k, "i": i})

    threads = [threading.Thread(target=put, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(list(iter(lambda: sub.get(0.0), None))) == 800
