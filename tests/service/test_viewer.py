"""The viewer's routes in the app (ASGI) and its telemetry sources (in-process and real Zenoh)."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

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
    # the 3-D view's module and three.js, vendored and served here (no CDN)
    js3 = client.get("/static/viewer3d.js")
    assert js3.status_code == 200 and "http://" not in js3.text and "https://" not in js3.text
    assert '"three": "/static/vendor/three/three.module.min.js"' in page.text
    for name in ("three.module.min.js", "OrbitControls.js"):
        r = client.get(f"/static/vendor/three/{name}")
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/javascript")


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
        agents = [
            i for a, c in zip(f["runs"][::2], f["runs"][1::2], strict=True) for i in range(a, a + c)
        ]
        dim = len(f["pos_mm"]) // max(1, len(agents))
        for k, i in enumerate(agents):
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
    assert f["new_ids"] == [] and f["runs"] == [0, 1, 2, 1] and f["pos_mm"][::2] == [10_000, 30_000]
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
    assert frame["runs"] == [0, 1000] and frame["refused"] == 1  # zz: beyond the 1000 of the roster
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


def _columns(
    ids: tuple[str, ...], mission: str, t: float, pos: np.ndarray, sp: np.ndarray | None = None
) -> wire.TelemetryColumns:
    """A 2-D batch of len(ids) agents at one tick, at pos (m), their setpoints sp (m; pos when
    None)."""
    n = len(ids)
    sp = pos if sp is None else sp
    z1, z2 = np.zeros(n), np.zeros((n, 2))
    return wire.TelemetryColumns(
        agent_ids=ids,
        maps=((mission, 1),),
        map_index=np.zeros(n, np.int16),
        state_codes=np.full(n, wire.STATE_CODES[wire.STATE_FLYING], np.int8),
        kind_codes=np.zeros(n, np.int8),
        t_unix_s=np.full(n, t),
        clock_offset_s=z1,
        clock_uncertainty_s=z1,
        command_N=z1,
        tracking_error_m=np.linalg.norm(pos - sp, axis=1),
        position=pos,
        velocity=z2,
        command=z2,
        setpoint_position=sp,
        setpoint_velocity=z2,
        setpoint_acceleration=z2,
    )


class SseReader:
    """A real HTTP client of the live stream: events parsed as they come, bytes counted."""

    def __init__(self, url: str, seconds: float) -> None:
        self.url, self.seconds = url, seconds
        self.events: list[tuple[float, str, dict]] = []  # (monotonic s, event, data)
        self.bytes = 0
        self.status = 0
        self.closed = False
        self.response: Any = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        import httpx

        deadline = time.monotonic() + self.seconds
        try:
            with httpx.stream("GET", self.url, timeout=10.0) as r:
                self.response = r
                self.status = r.status_code
                buf = ""
                for chunk in r.iter_text():
                    self.bytes += len(chunk.encode())
                    buf += chunk
                    while "\n\n" in buf:
                        block, buf = buf.split("\n\n", 1)
                        lines = dict(ln.split(": ", 1) for ln in block.split("\n") if ": " in ln)
                        if "event" in lines:
                            self.events.append(
                                (time.monotonic(), lines["event"], json.loads(lines["data"]))
                            )
                    if time.monotonic() > deadline or self.closed:
                        return
        except httpx.HTTPError:
            if not self.closed:
                raise

    def close(self) -> None:
        """Stop reading (the stream's connection is closed) and wait for the reader."""
        self.closed = True
        if self.response is not None:
            self.response.close()
        self.thread.join(10.0)
        assert not self.thread.is_alive()

    def of(self, kind: str) -> list[tuple[float, dict]]:
        return [(t, d) for t, e, d in self.events if e == kind]


TEN_THOUSAND = {
    "name": "tenk",
    "dim": 2,
    "agents": {
        "generate": {"count": 10_000, "layout": "grid", "min_spacing_m": 0.1},
        "radius_m": 0.01,
        "mass_kg": 0.2,
    },
    "limits": {"max_force_N": 2.0, "min_separation_m": 0.02},
    "start": {"center": [0.0, 0.0], "size": [20.0, 20.0]},
    "goal": {"center": [30.0, 0.0]},
    "route": [{"name": "east", "move_to": [30.0, 0.0], "duration_s": 20.0}],
}
"""A 2-D mission of 10,000 agents (a 100 x 100 grid) of our own; plans in about 0.1 s."""


class LiveServer:
    """A real uvicorn server (free port, 127.0.0.1) of the app, whose telemetry source is a
    :class:`ZenohTelemetrySource` on a real Zenoh router (free port), and a Zenoh client
    session on that router (:attr:`agent`) to publish as the fleet.  No checker runs: only the
    viewer's path is measured.  A context manager: everything started is stopped."""

    fleet = "viewtest"

    def __init__(self, data_dir: Path) -> None:
        self.data_dir = data_dir

    def __enter__(self) -> LiveServer:
        import uvicorn

        endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.router = open_router([endpoint])
        self.agent = _client(endpoint)
        self.source = ZenohTelemetrySource(self.router, self.fleet)
        app = create_app(Settings(data_dir=self.data_dir, token=TOKEN))
        app.state.telemetry_source = self.source
        port = free_port()
        self.server = uvicorn.Server(
            uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning")
        )
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        self.url = f"http://127.0.0.1:{port}"
        if not wait_for(lambda: self.server.started, 20.0):
            self.__exit__()
            raise AssertionError("uvicorn did not start in 20 s")
        return self

    def post(self, path: str, body: dict) -> dict:
        import httpx

        r = httpx.post(
            self.url + path, json=body, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=60
        )
        assert r.status_code < 300, r.text
        return r.json()

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(10.0)
        self.source.close()
        self.agent.close()
        self.router.close()


class BatchFleet:
    """Publishes n agents' telemetry as real wire batches of per agents (one publisher each, as
    agent processes do) at rate_hz from a thread: agent i at ``base[i] + (0.01 k, 0)`` m at tick
    k, time ``t0 + k / rate_hz``, flying on its setpoint but for ``offset`` (m, by index)."""

    def __init__(
        self,
        live: LiveServer,
        mission_id: str,
        base: np.ndarray,
        per: int = 1_000,
        rate_hz: float = 20.0,
        offset: dict[int, tuple[float, float]] | None = None,
    ) -> None:
        self.live, self.mission_id, self.base = live, mission_id, np.asarray(base, dtype=float)
        self.n, self.per, self.rate_hz = len(self.base), per, rate_hz
        self.ids = [f"a{i:05d}" for i in range(self.n)]
        self.offset = offset or {}
        self.t0 = 1_800_000_000.0
        self.ticks: list[int] = []
        self.stop = threading.Event()
        self.thread: threading.Thread | None = None

    def position(self, i: int, k: int) -> np.ndarray:
        """Agent i's reported position at tick k, m."""
        return self.base[i] + [0.01 * k, 0.0] + np.array(self.offset.get(i, (0.0, 0.0)))

    def fly(self, seconds: float) -> None:
        """Start flying for seconds (a thread); :meth:`join` waits for the end."""
        self.thread = threading.Thread(target=self._fly, args=(seconds,), daemon=True)
        self.thread.start()

    def _fly(self, seconds: float) -> None:
        fleet = self.live.fleet
        names = [f"agents-{p}" for p in range(0, self.n, self.per)]
        pubs = [self.live.agent.declare_publisher(wire.batch_key(fleet, nm)) for nm in names]
        start = time.monotonic()
        k = 0
        while not self.stop.is_set() and time.monotonic() - start < seconds:
            for p, (name, pub) in enumerate(zip(names, pubs, strict=True)):
                rows = slice(p * self.per, (p + 1) * self.per)
                sp = self.base[rows] + [0.01 * k, 0.0]
                pos = sp.copy()
                for i, d in self.offset.items():
                    if rows.start <= i < rows.start + self.per:
                        pos[i - rows.start] += d
                cols = _columns(
                    tuple(self.ids[rows]), self.mission_id, self.t0 + k / self.rate_hz, pos, sp
                )
                pub.put(wire.build_telemetry_batch(cols, name))
            self.ticks.append(k)
            k += 1
            time.sleep(max(0.0, start + k / self.rate_hz - time.monotonic()))
        for pub in pubs:
            pub.undeclare()

    def join(self) -> None:
        """Stop (if still flying) and wait for the thread."""
        self.stop.set()
        if self.thread is not None:
            self.thread.join(10.0)
            assert not self.thread.is_alive()


@pytest.mark.slow
def test_the_live_stream_over_real_http_decimates_a_10000_agent_zenoh_fleet(tmp_path):
    """A real uvicorn server, a real Zenoh router with the viewer's source on it, and a Zenoh
    client publishing 10,000 agents as 10 batches of 1,000 at 20 Hz: the browser's stream gets
    at most 5 frames a second holding every agent's newest sample, and each violation."""
    n = 10_000
    grid = np.column_stack([np.arange(n) % 100 * 0.2, np.arange(n) // 100 * 0.2])
    reader = fleet = None
    with LiveServer(tmp_path / "data") as live:
        try:
            mid = live.post("/missions", TEN_THOUSAND)["id"]
            fleet = BatchFleet(live, mid, grid)
            agent, url, t0, ids = live.agent, live.url, fleet.t0, fleet.ids
            reader = SseReader(f"{url}/missions/{mid}/live?rate_hz=5", seconds=7.0)
            assert wait_for(lambda: reader.of("hello"), 10.0), reader.status
            hello = reader.of("hello")[0][1]
            assert hello["rate_hz"] == 5.0 and hello["max_agents"] == n and hello["dim"] == 2
            assert tuple(hello["states"]) == wire.AGENT_STATES
            fleet.fly(4.0)
            time.sleep(1.0)
            v = wire.Violation("tracking", ("a00042",), t0, 0.5, 0.1, 0.005, "m", mid, "a00042 off")
            for _ in range(3):
                agent.put(wire.violations_key(live.fleet), wire.build_violation(v))
            token = agent.liveliness().declare_token(wire.alive_key(live.fleet, "a00007"))
            time.sleep(0.5)
            token.undeclare()
            fleet.thread.join(10.0)
            time.sleep(0.6)  # the last frame: at most a period (0.2 s) after the last batch
            reader.close()
        finally:
            if fleet is not None:
                fleet.join()
            if reader is not None:
                reader.close()
    ticks = fleet.ticks
    frames = reader.of("frame")
    assert frames, reader.events[:3]
    times = np.array([t for t, _ in frames])
    # at most 5 a second (the server spaces them by 0.2 s; the client's arrival times jitter)
    assert len(frames) <= 5 * (times[-1] - times[0]) + 2, len(frames)
    assert len(frames) >= 10, len(frames)  # 4 s of telemetry: about 20
    view = Viewer()
    for _, f in frames:
        view.apply(f)
    assert len(view.agents) == n and frames[-1][1]["agents"] == n
    # each agent's newest sample: the last tick published, to the millimetre
    last = ticks[-1]
    for i in range(0, n, 97):
        a = view.agents[ids[i]]
        assert a["t"] == pytest.approx(t0 + last * 0.05, abs=1e-3), (ids[i], a, last)
        want = grid[i] + [0.01 * last, 0.0]
        assert np.abs(np.array(a["pos"]) - want).max() <= 0.0005 + 1e-9, (a, want)
        assert a["sp"] == a["pos"] and a["state"] == "flying" and a["err"] == 0.0
    # each violation is sent, none decimated; the token's appearance too
    assert len(reader.of("violation")) == 3
    alive = [(d["agent"], d["alive"]) for _, d in reader.of("alive")]
    assert alive == [("a00007", True), ("a00007", False)], alive
    span = times[-1] - times[0]
    full = [sum(f["runs"][1::2]) for _, f in frames]
    frame_bytes = [len(json.dumps(f, separators=(",", ":"))) for _, f in frames]
    print(
        f"10,000 agents at 20 Hz, 5 Hz frames: {len(frames)} frames in {span:.2f} s, "
        f"{reader.bytes} bytes in all, {np.median(frame_bytes):.0f} bytes a frame (median, "
        f"{np.median(full):.0f} agents), about {5 * np.median(frame_bytes) / 1e3:.0f} kB/s"
    )
