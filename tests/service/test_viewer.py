"""The viewer's routes in the app (ASGI) and its telemetry sources (in-process and real Zenoh)."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from fastapi.testclient import TestClient

from firmware_sim import wire
from service.api.app import create_app
from service.api.viewer import (
    AGENT_STATES,
    FrameDecimator,
    LatestSamples,
    LiveSamples,
    LiveStream,
    TelemetryHub,
    ZenohTelemetrySource,
    samples_message,
    telemetry_source,
)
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
        # a telemetry batch (one agent process, three agents, two missions): one samples
        # message per mission, the batch's columns
        agent.put(
            wire.batch_key("viewtest", "agents-a08-a10"),
            wire.build_telemetry_batch(
                [
                    _sample("a08", "m1", 4.0),
                    _sample("a09", "other", 9.0),
                    _sample("a10", "m1", 5.0),
                ],
                "agents-a08-a10",
            ),
        )
        (msg,) = _wait(sub, 1)
        assert msg["kind"] == "samples" and msg["mission"] == "m1", msg
        s = msg["samples"]
        assert s.agent_ids == ("a08", "a10") and s.position[:, 0].tolist() == [4.0, 5.0]
        assert s.setpoint_position[:, 0].tolist() == [3.9, 4.9]
        assert s.state_codes.tolist() == [wire.STATE_CODES[wire.STATE_FLYING]] * 2
        assert sub.get(0.3) is None  # the other mission's sample is not m1's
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


# --- the decimated live stream ------------------------------------------------------------


class FakeClock:
    """Monotonic time, s, moved by hand."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _live(ids: list[str], t: float, x: np.ndarray, state: str = wire.STATE_FLYING) -> LiveSamples:
    n = len(ids)
    pos = np.column_stack([x, np.arange(n, dtype=float)])
    return LiveSamples(
        agent_ids=tuple(ids),
        t_unix_s=np.full(n, t),
        state_codes=np.full(n, wire.STATE_CODES[state], np.int8),
        position=pos,
        setpoint_position=pos - [0.0015, 0.0],
        tracking_error_m=np.full(n, 0.0015),
    )


class Viewer:
    """What a browser rebuilds from frames: each agent's newest (t, state, pos, sp, err)."""

    def __init__(self) -> None:
        self.ids: list[str] = []
        self.agents: dict[str, dict] = {}

    def apply(self, f: dict) -> None:
        self.ids.extend(f["new_ids"])
        dim = len(f["pos_mm"]) // max(1, len(f["i"]))
        for k, i in enumerate(f["i"]):
            p = f["pos_mm"][dim * k : dim * (k + 1)]
            d = f["dsp_mm"][dim * k : dim * (k + 1)]
            self.agents[self.ids[i]] = {
                "t": f["t_unix_s"] + f["t_ms"][k] / 1000.0,
                "state": AGENT_STATES[f["state"][k]],
                "pos": [v / 1000.0 for v in p],
                "sp": [(a + b) / 1000.0 for a, b in zip(p, d, strict=True)],
                "err": f["err_mm"][k] / 1000.0,
            }


def test_frames_are_decimated_on_a_fake_clock_and_hold_each_agents_newest_sample():
    clock = FakeClock()
    dec = FrameDecimator("m1", max_agents=50, dim=2, rate_hz=4.0, clock=clock)
    ids = [f"a{i:02d}" for i in range(50)]
    view, frames, sent = Viewer(), [], {}
    # 10 s of telemetry at 16 Hz (steps exact in binary): two processes of 25 agents, each a
    # batch per tick; the stream asks for a frame after every batch
    for tick in range(160):
        t = 1_800_000_000.0 + tick / 16
        clock.t = 100.0 + tick / 16
        for half in (ids[:25], ids[25:]):
            x = np.full(25, 0.001 * tick) + (0.5 if half[0] == "a25" else 0.0)
            dec.put(samples_message("m1", _live(half, t, x)))
            for k, aid in enumerate(half):
                sent[aid] = (t, round(float(x[k]), 3))
            f = dec.frame()
            if f is not None:
                frames.append((clock.t, f))
                view.apply(f)
    # at most 4 frames a second, and a 16 Hz fleet fills each slot: one every 0.25 s
    times = np.array([c for c, _ in frames])
    assert len(frames) == 40 and np.all(np.diff(times) == 0.25), times
    assert [f["seq"] for _, f in frames] == list(range(len(frames)))
    # a frame late (nothing came for a while) is followed a whole period later: no catching up
    other = FakeClock()
    late = FrameDecimator("m1", 5, 2, rate_hz=4.0, clock=other)
    got = []
    for k in range(12):
        other.t = 200.0 + k * 0.1
        if k not in (3, 4, 5, 6):  # nothing came from 0.3 s to 0.6 s
            late.put(samples_message("m1", _live(["a"], 1.8e9 + k, np.zeros(1))))
        if late.frame() is not None:
            got.append(round(other.t - 200.0, 3))
    assert got == [0.0, 0.3, 0.7, 1.0], got
    # ids once, in the first frame; then indices only
    assert frames[0][1]["new_ids"] == ids[:25] and frames[1][1]["new_ids"] == ids[25:]
    assert all(not f["new_ids"] for _, f in frames[2:])
    # every agent's newest sample, to the millimetre
    last = frames[-1][1]
    assert last["agents"] == 50 and last["refused"] == 0
    dec.put(samples_message("m1", _live(["a00"], 1_900_000_000.0, np.array([7.0]))))
    assert dec.frame() is None  # not due yet: decimated
    clock.t += 0.25
    view.apply(dec.frame())
    sent["a00"] = (1_900_000_000.0, 7.0)
    for aid in ids:
        a = view.agents[aid]
        assert a["t"] == pytest.approx(sent[aid][0], abs=1e-3) and a["pos"][0] == sent[aid][1]
        assert a["sp"][0] == pytest.approx(a["pos"][0] - 0.0015, abs=1.01e-3)
        assert a["state"] == "flying" and a["err"] == 0.002  # 1.5 mm rounds to 2
    # nothing new: no frame, however late
    clock.t += 10.0
    assert dec.frame() is None and dec.frames == len(frames) + 1


def test_a_clients_samples_are_bounded_by_the_roster_and_never_go_back_in_time():
    latest = LatestSamples(max_agents=3, dim=2)
    latest.put(_live(["a", "b"], 10.0, np.array([1.0, 2.0])))
    latest.put(_live(["c", "d", "e"], 10.0, np.array([3.0, 4.0, 5.0])))  # d, e: beyond 3
    assert len(latest) == 3 and latest.refused == 2 and latest.capacity <= 3
    latest.put(_live(["b", "a"], 9.0, np.array([20.0, 10.0])))  # older: kept out
    f = latest.take()
    assert f["new_ids"] == ["a", "b", "c"] and f["pos_mm"][::2] == [1000, 2000, 3000]
    latest.put(_live(["c", "a"], 11.0, np.array([30.0, 10.0])))
    latest.put(_live(["a"], 10.5, np.array([99.0])))  # older than a's 11.0
    f = latest.take()
    assert f["new_ids"] == [] and f["i"] == [0, 2] and f["pos_mm"][::2] == [10_000, 30_000]
    assert latest.take() is None
    z = np.zeros(1)
    latest.put(
        LiveSamples(("a",), z + 12.0, z.astype(np.int8), np.zeros((1, 3)), np.zeros((1, 3)), z)
    )
    assert latest.refused == 3  # a 3-D sample for a 2-D mission
    # memory: O(agents held) even for a huge roster
    big = LatestSamples(max_agents=1_000_000, dim=2)
    big.put(_live(["x"], 1.0, np.zeros(1)))
    assert big.capacity == 64
    with pytest.raises(ValueError, match="max_agents"):
        LatestSamples(0, 2)
    with pytest.raises(ValueError, match="rate_hz"):
        FrameDecimator("m", 3, 2, rate_hz=0.0)


def test_violations_and_liveliness_pass_undecimated_beside_the_frames():
    clock = FakeClock()
    hub = TelemetryHub()
    dec = FrameDecimator("m1", max_agents=1000, dim=2, rate_hz=2.0, clock=clock)
    sub = hub.subscribe("m1", sink=dec)
    stream = LiveStream(sub, dec)
    ids = [f"a{i:03d}" for i in range(1000)]
    for tick in range(40):  # 2 s of a 1000-agent fleet at 20 Hz: 40 batches of 1000 samples
        hub.publish(samples_message("m1", _live(ids, 1.8e9 + tick / 20, np.full(1000, tick))))
        hub.publish({"kind": "violation", "mission_id": "m1", "check": "tracking", "n": tick})
    hub.publish({"kind": "alive", "agent": "a001", "alive": False})
    hub.publish(
        {
            "kind": "telemetry",
            "mission": "m1",
            "agent": "zz",
            "t_unix_s": 1.9e9,
            "state": "flying",
            "pos": [1.0, 2.0],
            "sp_pos": [1.0, 2.0],
            "err_m": 0.0,
        }
    )
    assert sub.queue.qsize() == 41  # the telemetry went to the frames, not the queue
    text = stream.step(0.0)
    events = [chunk.split("\n")[0] for chunk in text.strip().split("\n\n")]
    assert events == ["event: violation"] * 40 + ["event: alive", "event: frame"], events[-3:]
    frame = json.loads(text.strip().split("\n\n")[-1].split("data: ", 1)[1])
    assert len(frame["i"]) == 1000 and frame["refused"] == 1  # zz: beyond the 1000 of the roster
    assert frame["pos_mm"][:2] == [39_000, 0]
    hub.publish(samples_message("m1", _live(ids, 1.8e9 + 3, np.zeros(1000))))
    hub.publish({"kind": "violation", "mission_id": "m1", "check": "separation"})
    again = stream.step(0.0)
    assert again.startswith("event: violation") and "event: frame" not in again  # not due
    clock.t += 0.5
    assert stream.step(0.0).startswith("event: frame")
    sub.close()
    assert hub.subscribers == 0


def test_live_refuses_a_nonsense_rate(client):
    body = (EXAMPLES / "paper_case_study.json").read_bytes()
    created = client.post(
        "/missions", content=body, headers={"Authorization": f"Bearer {TOKEN}"}
    ).json()
    client.app.state.telemetry_source = TelemetryHub()
    for bad in ("0", "-1", "nan", "inf", "21", "fast", "0.01"):
        r = client.get(f"/missions/{created['id']}/live?rate_hz={bad}")
        assert r.status_code == 422, (bad, r.text)
        assert "rate_hz" in r.text, r.text
