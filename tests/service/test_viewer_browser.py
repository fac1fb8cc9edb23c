"""The web viewer in a real headless Chromium against a real ``fleet serve`` process.

The server hosts its Zenoh router on a free port; the live test publishes real wire telemetry
(and liveliness tokens) to it from a Zenoh client, the server's own telemetry checker judges it,
and the page must show it.  Screenshots are kept under pytest's temp dir (paths printed) and
copied to ``tests/artifacts/`` (git-ignored).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from firmware_sim import wire
from firmware_sim.evaluator import affine_state
from service.pipeline import load_plan_document
from tests.helpers import free_port
from tests.service.browser import Page, chromium

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
CASE_STUDY = ROOT / "examples" / "paper_case_study.json"
ARTIFACTS = ROOT / "tests" / "artifacts"
TOKEN = "browser-test-token-0123456789abcdef"
FLEET = "viewertest"
BLUE = (31, 119, 180)  # planned agents
ORANGE = (255, 127, 14)  # reported positions


@dataclass
class Server:
    url: str
    zenoh_endpoint: str
    proc: subprocess.Popen
    log: Path

    def http(self, method: str, path: str, body: Any = None) -> Any:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.url + path, data=data, method=method)
        req.add_header("Authorization", f"Bearer {TOKEN}")
        req.add_header("Content-Type", "application/json")
        with urllib.request.urlopen(req, timeout=30) as r:
            return json.loads(r.read() or b"null")


@pytest.fixture(scope="module")
def server(tmp_path_factory) -> Iterator[Server]:
    tmp = tmp_path_factory.mktemp("viewer-server")
    port, zport = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("FLEET_")}
    log = tmp / "server.log"
    cmd = [
        sys.executable,
        "-m",
        "service.cli",
        "serve",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--data-dir",
        str(tmp / "data"),
        "--token",
        TOKEN,
        "--log-level",
        "warning",
        "--zenoh-listen",
        endpoint,
        "--fleet",
        FLEET,
        "--insecure-zenoh",  # the test's synthetic fleet below publishes as every agent at once
    ]
    with log.open("wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
    srv = Server(f"http://127.0.0.1:{port}", endpoint, proc, log)
    try:
        deadline = time.monotonic() + 40
        while True:
            if proc.poll() is not None:
                pytest.fail(f"fleet serve exited ({proc.returncode}):\n{log.read_text()}")
            try:
                srv.http("GET", "/healthz")
                break
            except (OSError, urllib.error.URLError):
                if time.monotonic() > deadline:
                    pytest.fail(f"fleet serve did not answer:\n{log.read_text()}")
                time.sleep(0.1)
        yield srv
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


@pytest.fixture(scope="module")
def page(tmp_path_factory) -> Iterator[Page]:
    with chromium(tmp_path_factory.mktemp("chromium") / "profile") as p:
        yield p


def _keep(page: Page, tmp_path: Path, name: str) -> Path:
    shot = page.screenshot(tmp_path / name)
    ARTIFACTS.mkdir(exist_ok=True)
    shutil.copy(shot, ARTIFACTS / name)
    print(f"screenshot: {shot} (copied to {ARTIFACTS / name})")
    return shot


def _pixel(page: Page, x: float, y: float) -> list[int]:
    """RGB of the map canvas at world point (x, y), m."""
    return page.js(
        f"(() => {{ const [u, w] = viewer.toPixel({x}, {y});"
        " const d = document.getElementById('map').getContext('2d')"
        ".getImageData(Math.round(u), Math.round(w), 1, 1).data; return [d[0], d[1], d[2]]; })()"
    )


def _near(rgb: list[int], ref: tuple[int, int, int], tol: int = 12) -> bool:
    return all(abs(a - b) <= tol for a, b in zip(rgb, ref, strict=True))


def _open(page: Page, server: Server, mission_id: str | None = None) -> None:
    page.navigate(server.url + "/" + (f"#{mission_id}" if mission_id else ""))
    page.wait_for("window.viewer !== undefined", what="the viewer script")


def _fill_form(page: Page, text: str, token: str) -> None:
    page.js(
        f"document.getElementById('scenario-text').value = {json.dumps(text)};"
        f"document.getElementById('token').value = {json.dumps(token)};"
        "document.getElementById('submit').click(); true"
    )


def test_submit_the_case_study_then_the_animation_draws_and_the_slider_moves_agents(
    server, page, tmp_path
):
    _open(page, server)
    _fill_form(page, CASE_STUDY.read_text(), TOKEN)
    page.wait_for(
        "document.getElementById('submit-result').className === 'ok'",
        timeout_s=60,
        what="the submission to be planned",
    )
    page.wait_for(
        "viewer.state.samples !== null && viewer.state.box !== null", what="the mission's samples"
    )
    assert "paper_case_study" in page.js("document.getElementById('missions').textContent")
    assert page.js("document.getElementById('cert-verdict').textContent") == "safe for all t"
    rows = page.js("[...document.querySelectorAll('#cert-table tr')].map(r => r.textContent)")
    assert any("min obstacle clearance" in r and "O1" in r for r in rows), rows
    assert page.js("document.querySelectorAll('#worst-marks span').length") >= 4

    # the planned positions the page draws are the server's evaluator's
    mission_id = page.js("viewer.state.id")
    plan = server.http("GET", f"/missions/{mission_id}/plan")
    lp = load_plan_document(plan)
    X = lp.reference_positions
    for t in (0.0, 3.25):
        page.js(f"viewer.setTime({t}); true")
        js_pos = np.array(page.js(f"viewer.positionsAt({t})"))
        x, _, _ = affine_state(lp.motion_map, [t]).apply(X)
        assert np.abs(js_pos - x[0]).max() < 2e-3, t  # linear interpolation between samples

    # agents are drawn where they are: canvas pixels at t = 0 ...
    page.js("viewer.setTime(0); true")
    p0 = X[5]
    assert _near(_pixel(page, *p0), BLUE)
    # ... and the slider (a real input event) moves them
    page.js(
        "const s = document.getElementById('time'); s.value = '500';"
        "s.dispatchEvent(new Event('input')); true"
    )
    t_mid = page.js("viewer.state.t")
    assert t_mid == pytest.approx(lp.motion_map.duration_s / 2, abs=0.01)
    x_mid, _, _ = affine_state(lp.motion_map, [t_mid]).apply(X)
    assert _near(_pixel(page, *x_mid[0, 5]), BLUE)
    assert not _near(_pixel(page, *p0), BLUE)
    assert "3.25" in page.js("document.getElementById('time-label').textContent")

    # play runs the clock, pause stops it
    page.js("viewer.setTime(0); document.getElementById('play').click(); true")
    page.wait_for("viewer.state.t > 0.3", what="the animation to advance")
    page.js("document.getElementById('play').click(); true")
    t1 = page.js("viewer.state.t")
    time.sleep(0.3)
    assert page.js("viewer.state.t") == t1
    page.js("viewer.setTime(2.875); true")  # where the obstacle clearance is smallest
    shot = _keep(page, tmp_path, "viewer-plan.png")
    assert shot.stat().st_size > 20_000
    assert not [c for c in page.console if c.startswith("EXCEPTION")], page.console


def test_a_bad_scenario_and_a_wrong_token_are_explained_in_plain_words(server, page):
    _open(page, server)
    bad = json.loads(CASE_STUDY.read_text())
    bad["limits"]["min_separation_m"] = 5.0
    bad["route"][0]["scale"] = [0.001, 0.45]  # valid, but agents closer than the limit
    _fill_form(page, json.dumps(bad), TOKEN)
    page.wait_for(
        "document.getElementById('submit-result').className === 'error'",
        timeout_s=60,
        what="the refusal",
    )
    text = page.js("document.getElementById('submit-result').textContent")
    items = page.js("[...document.querySelectorAll('#submit-result li')].map(l => l.textContent)")
    assert text.startswith("The scenario was refused."), text
    assert items and any("separation" in i for i in items), items
    assert all(": " in i for i in items), items  # "field: message"
    _fill_form(page, CASE_STUDY.read_text(), "not-the-token-at-all")
    page.wait_for(
        "document.getElementById('submit-result').textContent.includes('token')",
        timeout_s=30,
        what="the token error",
    )
    _fill_form(page, "{not json", TOKEN)
    page.wait_for(
        "document.getElementById('submit-result').textContent.includes('not valid JSON')",
        what="the JSON error",
    )


class Fleet:
    """Publishes real wire telemetry and liveliness tokens for a plan's agents (a Zenoh client),
    flying them exactly on the plan except for planted faults."""

    def __init__(self, endpoint: str, plan: dict[str, Any], mission_id: str, start: float):
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.lp = load_plan_document(plan)
        self.mission_id = mission_id
        self.start = start
        self.ids = [f"a{i:02d}" for i in range(len(self.lp.reference_positions))]
        self.tokens = {
            a: self.session.liveliness().declare_token(wire.alive_key(FLEET, a)) for a in self.ids
        }
        self.pubs = {
            a: self.session.declare_publisher(wire.telemetry_key(FLEET, a)) for a in self.ids
        }
        self.off_track = {"a03": 0.4}  # m east of its setpoint (outward): a tracking violation
        self.silent_after = {"a05": 1.0}  # s of mission time: then it goes quiet and vanishes
        self.stop = threading.Event()
        self.sent = 0

    def fly(self, until_s: float, rate_hz: float = 20.0) -> None:
        X = self.lp.reference_positions
        m = self.lp.motion_map
        while not self.stop.is_set():
            now = time.time()
            tm = now - self.start
            if tm > until_s:
                break
            x, v, a = affine_state(m, [tm]).apply(X)
            for i, aid in enumerate(self.ids):
                if aid in self.silent_after and tm > self.silent_after[aid]:
                    tok = self.tokens.pop(aid, None)
                    if tok is not None:
                        tok.undeclare()
                    continue
                sp = x[0, i]
                pos = sp + np.array([self.off_track.get(aid, 0.0), 0.0])
                f = self.lp.scenario.mass_kg * a[0, i]
                sample = wire.TelemetrySample(
                    agent_id=aid,
                    t_unix_s=now,
                    mission_id=self.mission_id,
                    plan_version=1,
                    state=wire.STATE_FLYING if tm >= 0 else wire.STATE_WAITING,
                    position=tuple(pos),
                    velocity=tuple(v[0, i]),
                    command=tuple(f),
                    command_N=float(np.linalg.norm(f)),
                    command_kind=wire.COMMAND_FORCE,
                    setpoint_position=tuple(sp),
                    setpoint_velocity=tuple(v[0, i]),
                    setpoint_acceleration=tuple(a[0, i]),
                    tracking_error_m=float(np.linalg.norm(pos - sp)),
                )
                self.pubs[aid].put(wire.build_telemetry(sample))
                self.sent += 1
            time.sleep(max(0.0, 1.0 / rate_hz - (time.time() - now)))

    def close(self) -> None:
        self.stop.set()
        self.session.close()


def test_the_live_view_shows_reported_positions_violations_and_lost_agents(server, page, tmp_path):
    created = server.http("POST", "/missions", json.loads(CASE_STUDY.read_text()))
    mission_id = created["id"]
    start = time.time() + 3.5  # the server's lead (3 s); the agents are this test's own
    server.http(
        "POST", f"/missions/{mission_id}/start", {"start_time_unix_s": start, "force": True}
    )
    _open(page, server, mission_id)
    page.wait_for(
        f"viewer.state.id === {json.dumps(mission_id)} && viewer.state.samples",
        what="the started mission",
    )
    page.wait_for(
        "document.getElementById('live-toggle').checked && viewer.state.live "
        "&& viewer.state.live.connected",
        what="the live stream to connect",
    )
    fleet = Fleet(server.zenoh_endpoint, created["plan"], mission_id, start)
    flyer = threading.Thread(target=fleet.fly, args=(5.0,), daemon=True)
    flyer.start()
    try:
        page.wait_for(
            "document.querySelectorAll('#live-table tbody tr').length === 16",
            timeout_s=20,
            what="16 agents in the live table",
        )
        # the server's checker saw a03 off track and the page shows its violation
        page.wait_for(
            "[...document.querySelectorAll('#violations li.v')]"
            ".some(l => l.textContent.startsWith('tracking') "
            "&& l.textContent.includes('a03'))",
            timeout_s=20,
            what="a03's tracking violation",
        )
        # a05 went quiet and its token vanished: the page marks it lost
        page.wait_for(
            "document.querySelector('#live-table tr[data-agent=\"a05\"]')"
            ".classList.contains('lost')",
            timeout_s=20,
            what="a05 lost",
        )
        row = page.js(
            "[...document.querySelectorAll('#live-table tr[data-agent=\"a07\"] td')]"
            ".map(td => td.textContent)"
        )
        violations = page.js("viewer.state.live.violations.map(v => v.message)")
        assert row[1] == "flying" and row[5] == "ok", (row, violations)
        assert all("a07" not in v for v in violations), violations
        reported = np.array(json.loads("[" + row[2].strip("()") + "]"))
        planned = np.array(json.loads("[" + row[3].strip("()") + "]"))
        assert np.abs(reported - planned).max() < 0.011  # on its plan (shown to 0.01 m)
        # the reported position is drawn: an orange ring around the agent, and the planned
        # swarm follows the mission's clock
        t_live = page.js("viewer.state.t")
        assert 0.0 < t_live <= 6.5
        a07 = page.js("viewer.state.live.agents.a07.pos")
        r = page.js("Math.max(2, Math.min(6, 120 / Math.sqrt(16)))") + 3
        ring = [
            _pixel(
                page,
                a07[0] + dx * r / page.js("viewer.state.view.scale"),
                a07[1] + dy * r / page.js("viewer.state.view.scale"),
            )
            for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))
        ]
        assert sum(_near(c, ORANGE, 40) for c in ring) >= 2, ring
        status = page.js("document.getElementById('live-status').textContent")
        assert "16 agents reporting" in status and "1 lost" in status, status
        _keep(page, tmp_path, "viewer-live.png")
        # at fleet scale the table lists 100 agents (the lost first) and says how many more:
        # 10,000 table rows rebuilt ten times a second would freeze the page
        # (injected, rendered and read in one call: the page re-renders on live telemetry, and
        # a slow machine could age the injected agents past the lost limit in between)
        took_ms, rows, more = page.js(
            "(() => { const L = viewer.state.live, now = performance.now();"
            " for (let i = 0; i < 10000; i++) L.agents['z' + String(i).padStart(5, '0')] ="
            " {seen: now, alive: true, pos: [0, 0], sp_pos: [0, 0], err: 0.001, state: 'flying'};"
            " L.agents['z09999'].alive = false;"
            " const t0 = performance.now(); viewer.renderLiveTable();"
            " const took = performance.now() - t0;"
            " const rows = [...document.querySelectorAll('#live-table tbody tr')]"
            ".map(r => r.dataset.agent || r.className);"
            " return [took, rows, document.querySelector('#live-table tr.more').textContent]; })()"
        )
        assert len(rows) == 101 and rows[-1] == "more", rows[-3:]
        # z09999, the last id of 10,016, is listed: the lost come first
        assert "z09999" in rows and "a05" in rows, rows[:3]
        assert "and 9916 more agents" in more, more
        print(f"live table with 10,016 agents: {took_ms:.1f} ms to render")
    finally:
        fleet.close()
        flyer.join(10)
    assert fleet.sent > 100
    assert not [c for c in page.console if c.startswith("EXCEPTION")], page.console


def test_a_3d_mission_is_drawn_as_a_top_view_with_altitude(server, page, tmp_path):
    scenario = json.loads((ROOT / "examples" / "quadcopter_gap_3d.json").read_text())
    created = server.http("POST", "/missions", scenario)
    _open(page, server, created["id"])
    page.wait_for(
        f"viewer.state.id === {json.dumps(created['id'])} && viewer.state.box",
        what="the 3-D mission",
    )
    lp = load_plan_document(created["plan"])
    t = 3.0
    page.js(f"viewer.setTime({t}); true")
    x, _, _ = affine_state(lp.motion_map, [t]).apply(lp.reference_positions)
    js_pos = np.array(page.js(f"viewer.positionsAt({t})"))
    assert js_pos.shape == (32, 3) and np.abs(js_pos - x[0]).max() < 5e-3
    hits = sum(_near(_pixel(page, *p[:2]), BLUE) for p in x[0])
    assert hits >= 28, hits  # every agent drawn (a few may sit under a label or the box line)
    # the chart grows a third panel: the swarm's altitude
    assert page.js("document.getElementById('chart').height") == 450
    _keep(page, tmp_path, "viewer-3d.png")
    assert not [c for c in page.console if c.startswith("EXCEPTION")], page.console


_BLUE_3D = (
    "(() => { const c = document.getElementById('map3d');"
    " const o = document.createElement('canvas'); o.width = c.width; o.height = c.height;"
    " const g = o.getContext('2d'); g.drawImage(c, 0, 0);"
    " const d = g.getImageData(0, 0, o.width, o.height).data; let n = 0;"
    " for (let i = 0; i < d.length; i += 4)"
    " if (d[i + 2] > d[i] + 60 && d[i + 2] > d[i + 1] + 20) n++;"
    " return n; })()"
)
"""How many pixels of the 3-D view are the planned agents' blue (shaded: any strong blue)."""

_ORANGE_3D = _BLUE_3D.replace(
    "d[i + 2] > d[i] + 60 && d[i + 2] > d[i + 1] + 20",
    "d[i] > 150 && d[i + 1] > 50 && d[i + 1] < 0.75 * d[i] && d[i + 2] < 60",
)
"""The same count for the live agents' orange."""


def test_a_3d_mission_is_drawn_in_3d_with_a_top_a_side_and_a_free_camera(server, page, tmp_path):
    """three.js (vendored, no CDN) draws the plan in 3-D beside its top view: obstacles as
    prisms, the domain, the swarm's box, every agent; the cameras switch; a 2-D plan keeps the
    top view only."""
    scenario = json.loads((ROOT / "examples" / "quadcopter_gap_3d.json").read_text())
    created = server.http("POST", "/missions", scenario)
    _open(page, server, created["id"])
    page.wait_for(
        "window.viewer3d && viewer3d.state && viewer3d.state.frames > 0",
        what="the 3-D view",
    )
    page.js("viewer.setTime(3.0); true")
    st = page.js("viewer3d.state")
    assert st["agents"] == 32 and st["t"] == pytest.approx(3.0)
    assert st["closest_m"] > 0
    assert not page.js("document.getElementById('view3d').hidden")
    assert "worst margins (certificate): min separation" in page.js(
        "document.getElementById('worst3d').textContent"
    )
    seen = {}
    for cam in ("top", "side", "free"):
        page.js(f"viewer3d.camera('{cam}'); true")
        assert page.js("viewer3d.state.camera") == cam
        seen[cam] = page.js(_BLUE_3D)
        assert seen[cam] > 30, seen  # the agents are drawn
        _keep(page, tmp_path, f"viewer-3d-{cam}.png")
    # the views differ: the same scene from three cameras
    assert len(set(seen.values())) == 3, seen
    # live agents over the plan: each reported position drawn (orange), a lost one grey
    page.js("viewer3d.camera('top'); true")
    orange = _ORANGE_3D
    assert page.js(orange) == 0
    page.js(
        "(() => { const now = performance.now(), P = viewer.positionsAt(3.0);"
        " viewer.state.live = {agents: {}, ids: [], states: [], violations: [], connected: true,"
        " lastT: null, messages: 0, frames: 0, dirty: false, drawTimes: []};"
        " P.forEach((p, i) => { viewer.state.live.agents['a' + String(i).padStart(2, '0')] ="
        " {seen: now, alive: i !== 5, pos: [p[0] + 0.5, p[1], p[2] + 1.0], sp_pos: p,"
        " err: 1.1}; });"
        " viewer.setTime(3.0); return true; })()"
    )
    assert page.js(orange) > 30
    _keep(page, tmp_path, "viewer-3d-live.png")
    # a 2-D plan: the top view only
    plan2 = server.http("POST", "/missions", json.loads(CASE_STUDY.read_text()))
    _open(page, server, plan2["id"])
    page.wait_for(f"viewer.state.id === {json.dumps(plan2['id'])} && viewer.state.box", what="2-D")
    assert page.js("document.getElementById('view3d').hidden")
    assert not [c for c in page.console if c.startswith("EXCEPTION")], page.console


def test_the_live_view_follows_a_running_demo_and_marks_its_agents_lost_when_killed(page, tmp_path):
    """The demo's own processes: fleet serve with its router, and real simulated agents (one
    process hosting all 16) flying the signed map; the agent process is killed mid-flight."""
    from service.commands.demo_harness import DemoRun
    from service.commands.fleet_listeners import AliveWatch

    run = DemoRun(
        json.loads(CASE_STUDY.read_text()),
        tmp_path / "demo",
        fleet="viewerdemo",
        per_process=16,
        rate_hz=20.0,
    )
    watch = None
    try:
        run.start_server()
        run.submit()
        watch = AliveWatch(run.endpoint, run.fleet, credentials=run.checker_credentials)
        run.spawn_agents()
        assert watch.wait_alive(16, 30.0), f"only {watch.count()} agents came up"
        run.start()
        srv = Server(run.url, run.endpoint, run.server, tmp_path / "unused.log")
        _open(page, srv, run.mission_id)
        page.wait_for(
            "viewer.state.live && viewer.state.live.connected", timeout_s=20, what="the live stream"
        )
        page.wait_for(
            "[...document.querySelectorAll('#live-table tbody tr')].filter("
            "r => r.children[1].textContent === 'flying').length === 16",
            timeout_s=20,
            what="16 flying agents",
        )
        page.wait_for(
            f"viewer.state.t > 1.0 && viewer.state.t < {6.5}",
            timeout_s=10,
            what="the mission clock",
        )
        errs = page.js("Object.values(viewer.state.live.agents).map(a => a.err)")
        assert len(errs) == 16 and max(errs) < 0.05, errs  # real agents track their setpoints
        assert page.js("viewer.state.live.violations.length") == 0, page.js(
            "viewer.state.live.violations.map(v => v.message)"
        )
        _keep(page, tmp_path, "viewer-demo.png")
        for p in run.agents:
            p.kill()
        page.wait_for(
            "document.querySelectorAll('#live-table tr.lost').length === 16",
            timeout_s=20,
            what="all 16 agents lost after the kill",
        )
        assert "16 lost" in page.js("document.getElementById('live-status').textContent")
        assert not [c for c in page.console if c.startswith("EXCEPTION")], page.console
    finally:
        if watch is not None:
            watch.close()
        run.stop()


ACROSS_LEG_3 = {"name": "P1", "polygon": [[7.9, -2.3], [8.5, -2.3], [8.5, -1.7], [7.9, -1.7]]}
"""A 0.6 m square on leg 3 of the case study ((7, 1) to (9, -4), t = 4.5 to 6.5 s), as in
tests/service/api/test_api_obstacles.py."""
POPUP_FILL = (234, 225, 242)  # the hatching's light purple over white
POPUP_LINE = (148, 103, 189)


def _purple(rgb: list[int]) -> bool:
    return _near(rgb, POPUP_FILL, 14) or _near(rgb, POPUP_LINE, 45)


def test_the_timeline_shows_a_stop_and_a_replan_around_a_popup_obstacle(server, page, tmp_path):
    """The real server (its Zenoh publisher publishes the stop and the replan): the case study
    started, a pop-up obstacle across leg 3 posted mid flight; the open page polls the timeline
    and shows two plan bands, the stop and the obstacle, and animates the whole flight."""
    from firmware_sim.stop import stop_swarm

    created = server.http("POST", "/missions", json.loads(CASE_STUDY.read_text()))
    mission_id = created["id"]
    start = time.time() + 3.5
    server.http(
        "POST", f"/missions/{mission_id}/start", {"start_time_unix_s": start, "force": True}
    )
    _open(page, server, mission_id)
    page.wait_for(
        f"viewer.state.id === {json.dumps(mission_id)} && viewer.state.flight "
        "&& viewer.state.timeline",
        what="the started mission",
    )
    assert page.js("viewer.state.timeline.bands.map(b => b.cause)") == ["start"]
    assert page.js("document.querySelectorAll('#timeline .tl-band').length") == 1
    time.sleep(max(0.0, start + 4.6 - time.time()))  # leg 3 has begun
    body = server.http("POST", f"/missions/{mission_id}/obstacles", ACROSS_LEG_3)
    assert body["action"] == "replanned", body["reasons"]
    # the page's poll sees the new entries and reloads the flight
    page.wait_for(
        "viewer.state.timeline.bands.length === 2", timeout_s=20, what="the replan's band"
    )
    tl = page.js(
        "(() => { const T = viewer.state.timeline; return {bands: T.bands, stops: T.stops,"
        " obstacles: T.obstacles, handovers: T.handovers, polls: T.polls,"
        " T: viewer.state.flight.T, origin: viewer.state.flight.origin_unix_s}; })()"
    )
    assert [b["cause"] for b in tl["bands"]] == ["start", "replan"]
    assert len(tl["stops"]) == 1 and tl["stops"][0]["action"] == "pause"
    assert [(o["name"], o["action"]) for o in tl["obstacles"]] == [("P1", "replanned")]
    assert tl["polls"] >= 1
    stop = body["stop"]
    assert tl["origin"] == pytest.approx(start)
    assert tl["stops"][0]["t_h"] == pytest.approx(stop["t_h_s"], abs=1e-6)
    assert tl["handovers"][0]["t"] == pytest.approx(body["handover_unix_s"] - start, abs=1e-6)
    assert tl["bands"][1]["t0"] == pytest.approx(body["handover_unix_s"] - start, abs=1e-6)
    assert tl["T"] == pytest.approx(body["handover_unix_s"] - start + body["plan_duration_s"])
    # the obstacle was added when it was assessed (just before the stop's t_h)
    assert tl["obstacles"][0]["t"] == pytest.approx(body["assessed_from_s"], abs=1e-6)
    assert tl["obstacles"][0]["t"] < tl["stops"][0]["t_h"]
    dom = page.js(
        "['tl-band', 'tl-stop', 'tl-obstacle', 'tl-handover']"
        ".map(c => document.querySelectorAll('#timeline .' + c).length)"
    )
    assert dom == [2, 1, 1, 1], dom
    words = page.js("document.getElementById('tl-events').textContent")
    assert "pop-up obstacle P1" in words and "replan" in words and "pause" in words, words

    # the animation covers the whole flight, each version's map evaluated from its own plan
    # document and the stop by firmware_sim.stop's rule: the page's positions are the evaluator's
    p0 = load_plan_document(server.http("GET", f"/missions/{mission_id}/plans/0"))
    p1 = load_plan_document(server.http("GET", f"/missions/{mission_id}/plans/1"))
    X = p0.reference_positions
    t_h, off = stop["t_h_s"], body["handover_unix_s"] - start
    checks = [
        (3.0, affine_state(p0.motion_map, [3.0]).apply(X)[0][0]),
        (t_h + 0.25, stop_swarm(p0.motion_map, t_h, t_h + 0.25, X)[0]),
        (off - 0.01, stop_swarm(p0.motion_map, t_h, off - 0.01, X)[0]),
        (off + 1.0, affine_state(p1.motion_map, [1.0]).apply(X)[0][0]),
    ]
    for t, want in checks:
        got = np.array(page.js(f"viewer.positionsAt({t})"))
        assert np.abs(got - want).max() < 1e-9, t
    assert page.js(f"viewer.flightAt({off + 1.0}).v.cause") == "replan"
    assert page.js(f"viewer.flightAt({t_h + 0.25}).v.stop.kind") == stop["stop_kind"]

    # the pop-up obstacle is drawn (hatched purple) from the moment it was added, not before
    poly = np.array(ACROSS_LEG_3["polygon"])
    inside = [
        (x, y)
        for x in np.linspace(poly[:, 0].min() + 0.05, poly[:, 0].max() - 0.05, 6)
        for y in np.linspace(poly[:, 1].min() + 0.05, poly[:, 1].max() - 0.2, 5)
    ]
    page.js("viewer.setTime(1.0); true")
    before = sum(_purple(_pixel(page, x, y)) for x, y in inside)
    page.js(f"viewer.setTime({off + 1.0}); true")
    after = sum(_purple(_pixel(page, x, y)) for x, y in inside)
    assert before == 0 and after >= len(inside) // 2, (before, after)
    # the slider spans the flight: its middle is the flight's middle
    page.js(
        "(() => { const s = document.getElementById('time'); s.value = '500';"
        "s.dispatchEvent(new Event('input')); return true; })()"
    )
    assert page.js("viewer.state.t") == pytest.approx(tl["T"] / 2, abs=0.01)
    page.js(f"viewer.setTime({t_h + 0.4}); true")  # braking towards the rest pose
    _keep(page, tmp_path, "viewer-timeline.png")
    assert not [c for c in page.console if c.startswith("EXCEPTION")], page.console


def _colour_counts(page: Page) -> dict[str, int]:
    """How many map pixels are (exactly) the live markers' colours."""
    return page.js(
        "(() => { const c = document.getElementById('map'); const d = c.getContext('2d')"
        ".getImageData(0, 0, c.width, c.height).data; const n = {orange: 0, grey: 0, blue: 0};"
        " for (let k = 0; k < d.length; k += 4) { const r = d[k], g = d[k + 1], b = d[k + 2];"
        " if (r === 255 && g === 127 && b === 14) n.orange++;"
        " else if (r === 136 && g === 136 && b === 136) n.grey++;"
        " else if (r === 31 && g === 119 && b === 180) n.blue++; } return n; })()"
    )


def test_the_live_view_draws_10000_agents_from_decimated_frames(page, tmp_path):
    """A real uvicorn server with its Zenoh router and a 10,000-agent mission; a Zenoh client
    publishes the fleet as 10 real batches of 1,000 at 20 Hz.  The page gets at most 5 frames
    a second, holds every agent, and redraws the map in under 50 ms a frame (headless
    Chromium, software canvas), also when all 10,000 are lost."""
    from tests.service.test_viewer import TEN_THOUSAND, BatchFleet, LiveServer

    with LiveServer(tmp_path / "data") as live:
        created = live.post("/missions", TEN_THOUSAND)
        mid = created["id"]
        X = load_plan_document(created["plan"]).reference_positions
        fleet = BatchFleet(live, mid, X, offset={42: (0.5, 0.0)})
        try:
            _open(page, Server(live.url, "", None, tmp_path / "unused.log"), mid)  # type: ignore[arg-type]
            page.wait_for(
                f"viewer.state.id === {json.dumps(mid)} && viewer.state.samples",
                timeout_s=30,
                what="the 10,000-agent mission",
            )
            assert page.js("viewer.positionsAt(0).length") == 10_000
            page.js(
                "const c = document.getElementById('live-toggle'); c.checked = true;"
                " c.dispatchEvent(new Event('change')); true"
            )
            page.wait_for("viewer.state.live && viewer.state.live.connected", what="the stream")
            fleet.fly(8.0)
            page.wait_for(
                "viewer.state.live.frames >= 3"
                " && Object.keys(viewer.state.live.agents).length === 10000",
                timeout_s=30,
                what="frames holding all 10,000 agents",
            )
            f0, t0 = page.js("[viewer.state.live.frames, performance.now()]")
            time.sleep(3.0)
            f1, t1 = page.js("[viewer.state.live.frames, performance.now()]")
            rate = (f1 - f0) / ((t1 - t0) / 1000)
            assert 1.0 <= rate <= 5.5, rate  # at most 5 a second (about 5 when the page keeps up)
            stats = page.js(
                "(() => { const L = viewer.state.live; return {draws: L.drawTimes.slice(),"
                " decode: L.frameMs, samples: L.messages, frames: L.frames}; })()"
            )
            draws = sorted(stats["draws"][-20:])
            assert len(draws) >= 10, stats
            median = draws[len(draws) // 2]
            assert median < 50.0, draws
            counts = _colour_counts(page)
            assert counts["orange"] > 5_000 and counts["grey"] == 0, counts
            status = page.js("document.getElementById('live-status').textContent")
            assert "10000 agents reporting, 0 lost" in status, status
            assert page.js("document.querySelectorAll('#live-table tbody tr').length") == 101
            agent42 = page.js("viewer.state.live.agents.a00042")
            assert agent42["err"] == pytest.approx(0.5, abs=1e-3)
            assert agent42["pos"][0] - agent42["sp_pos"][0] == pytest.approx(0.5, abs=1e-3)
            _keep(page, tmp_path, "viewer-live-10000.png")
            print(
                f"10,000 live agents: map redrawn in {median:.1f} ms (median of "
                f"{len(draws)}; {draws[0]:.1f} to {draws[-1]:.1f}), a frame decoded in "
                f"{stats['decode']:.1f} ms, {rate:.2f} frames/s"
            )
        finally:
            fleet.join()
        # the fleet falls silent: every agent lost (10,000 grey crosses), drawn as fast
        page.wait_for(
            "document.getElementById('live-status').textContent.includes('10000 lost')",
            timeout_s=20,
            what="all 10,000 lost",
        )
        time.sleep(1.0)  # a few redraws (every 250 ms without frames)
        lost_draws = sorted(page.js("viewer.state.live.drawTimes.slice(-4)"))
        assert lost_draws and lost_draws[len(lost_draws) // 2] < 50.0, lost_draws
        counts = _colour_counts(page)
        assert counts["grey"] > 5_000 and counts["orange"] == 0, counts
        print(f"10,000 lost agents: map redrawn in {lost_draws} ms")
        page.js("document.getElementById('live-toggle').click(); true")  # closes the stream
    assert not [c for c in page.console if c.startswith("EXCEPTION")], page.console


@pytest.mark.parametrize(
    ("example", "kinds_seen"),
    [
        ("paper_case_study_blended.json", {("brake", False), ("finish", False)}),
        ("turn_slot_turn_back.json", {("brake", False), ("brake", True), ("finish", False)}),
    ],
)
def test_a_blended_plan_and_its_stops_are_drawn_as_the_evaluator_flies_them(
    server, page, example, kinds_seen
):
    """Map version 5 in the page: curved phases, hermite5 timing, and the stop rule (a brake
    through a straight run's boundaries, a stop in a curve following the plan out of it, a
    finish where that is sooner)."""
    from firmware_sim.stop import plan_stop, stop_swarm

    raw = json.loads((ROOT / "examples" / example).read_text())
    raw["blend"] = True
    created = server.http("POST", "/missions", raw)
    mission_id = created["id"]
    _open(page, server, mission_id)
    page.wait_for(
        f"viewer.state.id === {json.dumps(mission_id)} && viewer.state.flight",
        what="the blended mission",
    )
    lp = load_plan_document(server.http("GET", f"/missions/{mission_id}/plan"))
    m = lp.motion_map
    assert m.to_dict()["version"] == 5
    X = lp.reference_positions
    kinds = set()
    for frac in np.linspace(0.02, 0.98, 25):
        t_h = float(frac * m.duration_s)
        want = plan_stop(m, t_h)
        kinds.add((want.kind, want.brake_from_s is not None))
        got = page.js(
            "(() => { const v = viewer.state.flight.versions[0];"
            f" const st = viewer.planStop(v.map, {t_h}); v.stop = st;"
            " return [st.kind, st.phase, st.s_f, st.t_rest]; })()"
        )
        assert got[:2] == [want.kind, want.phase], (t_h, got, want)
        assert got[2] == pytest.approx(want.s_f, abs=1e-9)
        assert got[3] == pytest.approx(want.t_rest_s, abs=1e-9)
        for t in (t_h + 0.05, 0.5 * (t_h + want.t_rest_s), want.t_rest_s + 0.1):
            js_pos = np.array(page.js(f"viewer.positionsAt({t})"))
            assert np.abs(js_pos - stop_swarm(m, t_h, t, X)[0]).max() < 1e-9, (t_h, t)
    assert kinds_seen <= kinds, kinds
    page.js("viewer.state.flight.versions[0].stop = null; true")
    for t in np.linspace(0.0, m.duration_s, 13):
        js_pos = np.array(page.js(f"viewer.positionsAt({t})"))
        assert np.abs(js_pos - affine_state(m, [t]).apply(X)[0][0]).max() < 1e-9, t
    assert not [c for c in page.console if c.startswith("EXCEPTION")], page.console
