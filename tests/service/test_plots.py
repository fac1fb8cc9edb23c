"""``fleet plot`` and :mod:`service.plots`: real figures of real plans, checked by their pixels."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from firmware_sim.evaluator import affine_state
from service.cli import main
from service.flight_trace import TelemetryFormatError, load_telemetry
from service.pipeline import load_plan_document, plan_document
from service.plots import (
    compute_series,
    plot_actuator,
    write_plan_figures,
    write_telemetry_overlay,
)

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _plan(name: str) -> dict:
    return plan_document(json.loads((EXAMPLES / name).read_text()))


@pytest.fixture(scope="module")
def case_study() -> dict:
    return _plan("paper_case_study.json")


@pytest.fixture(scope="module")
def fastest() -> dict:
    return _plan("paper_case_study_fastest.json")


@pytest.fixture(scope="module")
def gap3d() -> dict:
    return _plan("quadcopter_gap_3d.json")


def _pixels(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"), dtype=np.int16)


def _check_png(path: Path) -> np.ndarray:
    assert path.read_bytes()[:8] == PNG_MAGIC, path
    assert 10_000 < path.stat().st_size < 300_000, (path, path.stat().st_size)
    px = _pixels(path)
    h, w, _ = px.shape
    assert 400 <= h <= 1200 and 600 <= w <= 1200, (path, px.shape)
    # not blank: a real figure has a white background and a fair amount of ink
    ink = (px.sum(axis=-1) < 600).mean()
    assert 0.01 < ink < 0.6, (path, ink)
    return px


def test_2d_figures_are_written_as_sensible_pngs(case_study, tmp_path):
    paths = write_plan_figures(case_study, tmp_path)
    assert [p.name for p in paths] == [
        "route.png",
        "swarm.png",
        "eigenvalues.png",
        "force.png",
        "margins.png",
    ]
    for p in paths:
        _check_png(p)


def test_3d_figures_have_thrust_and_an_altitude_panel(case_study, gap3d, tmp_path):
    paths = write_plan_figures(gap3d, tmp_path / "3d")
    names = [p.name for p in paths]
    assert "thrust.png" in names and "force.png" not in names
    for p in paths:
        _check_png(p)
    route3 = _pixels(tmp_path / "3d" / "route.png")
    route2 = _pixels(write_plan_figures(case_study, tmp_path / "2d")[0])
    # top view plus altitude: taller than the 2-D route figure
    assert route3.shape[0] > route2.shape[0] + 100


def test_different_plans_give_different_pixels(case_study, fastest, tmp_path):
    a = write_plan_figures(case_study, tmp_path / "a")
    b = write_plan_figures(fastest, tmp_path / "b")
    again = write_plan_figures(case_study, tmp_path / "c")
    for pa, pb, pc in zip(a, b, again, strict=True):
        xa, xb, xc = _pixels(pa), _pixels(pb), _pixels(pc)
        assert np.array_equal(xa, xc), f"{pa.name} is not deterministic"
        if pa.name in ("force.png", "margins.png", "eigenvalues.png"):
            # the fastest plan's phases are shorter: its curves differ
            assert xa.shape != xb.shape or np.abs(xa - xb).sum() > 1000, pa.name


def test_snapshot_times_change_the_swarm_figure(case_study, tmp_path):
    one = write_plan_figures(case_study, tmp_path / "one", times=[0.0])[1]
    two = write_plan_figures(case_study, tmp_path / "two", times=[0.0, 3.5])[1]
    p1, p2 = _pixels(one), _pixels(two)
    assert p1.shape == p2.shape
    # the swarm at t = 3.5 s is above O1, around x = 5.2 m: pixels there changed
    assert np.abs(p1 - p2).sum(axis=-1).astype(bool).mean() > 0.002


def test_series_agree_with_the_certificate(case_study, gap3d):
    for doc in (case_study, gap3d):
        s = compute_series(doc, 400)
        cert = doc["certificate"]
        # the certificate's proven minima are at most what the samples show, and close to them
        assert s.separation_bound.min() >= cert["min_separation_m"] - 1e-9
        assert s.separation_bound.min() == pytest.approx(cert["min_separation_m"], abs=1e-6)
        assert s.separation.min() >= s.separation_bound.min() - 1e-9
        assert s.obstacle_clearance.min() >= cert["min_obstacle_clearance_m"] - 1e-9
        assert s.obstacle_clearance.min() == pytest.approx(
            cert["min_obstacle_clearance_m"], abs=0.02
        )
        assert s.domain_clearance.min() == pytest.approx(cert["min_domain_clearance_m"], abs=0.02)
        assert s.sigma[:, -1].min() == pytest.approx(cert["min_sigma_Q"], abs=1e-9)
        assert np.all(np.diff(s.t) > 0)


def test_fleet_plot_command(case_study, tmp_path, capsys):
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps(case_study))
    out = tmp_path / "figs"
    assert main(["plot", str(plan), "-o", str(out), "--times", "0,2.5", "--agents", "5,6"]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "eigenvalues.png",
        "force.png",
        "margins.png",
        "route.png",
        "swarm.png",
    ]
    assert "wrote" in capsys.readouterr().out
    assert main(["plot", str(plan), "-o", str(out), "--agents", "99"]) == 2
    assert "out of range" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "something else"}')
    assert main(["plot", str(bad), "-o", str(out)]) == 2
    assert "format" in capsys.readouterr().err


def _flown(doc: dict, offset_m: float, agents: list[int]) -> list[dict]:
    lp = load_plan_document(doc)
    t = np.linspace(0.0, lp.motion_map.duration_s, 40)
    x, _, _ = affine_state(lp.motion_map, t).apply(lp.reference_positions)
    return [
        {"agent": f"a{i:02d}", "t_s": float(tk), "position": (x[k, i] + offset_m).tolist()}
        for k, tk in enumerate(t)
        for i in agents
    ]


def test_telemetry_overlay_from_simple_samples(case_study, tmp_path, capsys):
    samples = _flown(case_study, 0.05, [0, 5, 15])
    lp = load_plan_document(case_study)
    trace = load_telemetry(samples, lp)
    assert sorted(trace.tracks) == [0, 5, 15]
    t, p = trace.tracks[5]
    planned, _, _ = affine_state(lp.motion_map, t).apply(lp.reference_positions[5:6])
    assert np.allclose(np.linalg.norm(p - planned[:, 0], axis=-1), 0.05 * np.sqrt(2))
    tel = tmp_path / "tel.json"
    tel.write_text(json.dumps(samples))
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps(case_study))
    out = tmp_path / "figs"
    assert main(["plot", str(plan), "-o", str(out), "--telemetry", str(tel), "-q"]) == 0
    near = _check_png(out / "flight.png")
    far = _pixels(
        write_telemetry_overlay(
            case_study, _flown(case_study, 0.6, [0, 5, 15]), tmp_path / "far.png"
        )
    )
    assert near.shape == far.shape and np.abs(near - far).sum() > 1000


def test_telemetry_overlay_from_wire_messages_and_a_report(case_study, tmp_path):
    lp = load_plan_document(case_study)
    start = 1_800_000_000.0
    wire_msgs = [
        {
            "kind": "telemetry",
            "v": 1,
            "agent": s["agent"],
            "t": start + s["t_s"],
            "pos": s["position"],
        }
        for s in _flown(case_study, 0.0, [3])
    ]
    with pytest.raises(TelemetryFormatError, match="start time"):
        load_telemetry(wire_msgs, lp)
    trace = load_telemetry({"start_time_unix_s": start, "samples": wire_msgs}, lp)
    assert trace.tracks[3][0][0] == pytest.approx(0.0)
    lines = tmp_path / "tel.jsonl"
    lines.write_text("\n".join(json.dumps(m) for m in wire_msgs))
    assert load_telemetry(lines, lp, start_time_unix_s=start).tracks[3][1].shape == (40, 2)
    report = {
        "mission_id": "m1",
        "start_time_unix_s": start,
        "final_positions": {"a01": [9.0, -4.0], "a02": [9.2, -4.1]},
        "violations": [
            {"check": "tracking", "agents": ["a01"], "t_mission_s": 3.0, "message": "too far"}
        ],
        "lost_agents": ["a02"],
    }
    trace = load_telemetry(report, lp)
    assert trace.final_only and sorted(trace.tracks) == [1, 2] and trace.lost_agents == ["a02"]
    _check_png(write_telemetry_overlay(case_study, report, tmp_path / "report.png"))


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"what": 1}, "expected a list"),
        ([{"agent": "a1", "t_s": 0.0, "position": [1.0]}], "2 numbers"),
        ([{"agent": "a1", "position": [1.0, 2.0]}], "expected keys"),
        ([], "no samples"),
    ],
)
def test_bad_telemetry_is_refused_in_plain_words(case_study, data, match):
    with pytest.raises(TelemetryFormatError, match=match):
        load_telemetry(data, load_plan_document(case_study))


@pytest.mark.parametrize(
    ("doc_name", "field"),
    [("case_study", "max_force_N"), ("gap3d", "max_thrust_N"), ("gap3d", "min_thrust_N")],
)
def test_actuator_figure_refuses_a_missing_limit_by_name(doc_name, field, request, tmp_path):
    # load_scenario never lets these be None; a scenario built past it is refused by name
    # rather than handed to matplotlib as None
    series = compute_series(request.getfixturevalue(doc_name), 50)
    lp = series.plan
    limits = replace(lp.scenario.limits, **{field: None})
    broken = replace(series, plan=replace(lp, scenario=replace(lp.scenario, limits=limits)))
    with pytest.raises(ValueError, match=f"limits.{field}: missing"):
        plot_actuator(broken, tmp_path / "actuator.png")
    assert not (tmp_path / "actuator.png").exists()


# -- a flight's history: a stop and a replan, from the server's own timeline ------------------


def _flown_mission(tmp_path: Path, obstacle: dict | None) -> tuple[dict, list[dict]]:
    """The case study started on a real app (TestClient, the in-memory stopping publisher of
    tests/service/api/test_api_obstacles.py) and, with obstacle, a pop-up obstacle across leg 3
    at t = 4.7 s (the server stops and replans); its timeline and plan versions."""
    from fastapi.testclient import TestClient

    from service.api.app import create_app
    from service.settings import Settings
    from tests.service.api.api_helpers import AUTH, CASE_STUDY, TOKEN, Clock
    from tests.service.api.test_api_obstacles import StoppingPublisher

    clock = Clock()
    app = create_app(
        Settings(data_dir=tmp_path / "data", token=TOKEN),
        publisher=StoppingPublisher(clock),
        clock=clock,
    )
    with TestClient(app) as c:
        mid = c.post("/missions", json=json.loads(CASE_STUDY.read_text()), headers=AUTH).json()
        mid = mid["id"]
        r = c.post(f"/missions/{mid}/start", json={"force": True}, headers=AUTH)
        start = r.json()["start_time_unix_s"]
        if obstacle is not None:
            clock.t = start + 4.7
            r = c.post(f"/missions/{mid}/obstacles", json=obstacle, headers=AUTH)
            assert r.json()["action"] == "replanned", r.text
        tl = c.get(f"/missions/{mid}/timeline").json()
        n = sum(e["kind"] == "plan" for e in tl["entries"])
        plans = [c.get(f"/missions/{mid}/plans/{i}").json() for i in range(n)]
    return tl, plans


ACROSS_LEG_3 = {"name": "P1", "polygon": [[7.9, -2.3], [8.5, -2.3], [8.5, -1.7], [7.9, -1.7]]}


@pytest.fixture(scope="module")
def replanned(tmp_path_factory) -> tuple[dict, list[dict]]:
    return _flown_mission(tmp_path_factory.mktemp("replanned"), ACROSS_LEG_3)


def _write(path: Path, data) -> Path:
    path.write_text(json.dumps(data))
    return path


def test_the_flight_of_a_stop_and_a_replan_is_evaluated_across_versions(replanned):
    from firmware_sim.stop import plan_stop
    from service.plots import flight_versions

    tl, plans = replanned
    v0, v1 = flight_versions(tl, plans)
    stop = next(e for e in tl["entries"] if e["kind"] == "stop")
    assert v0.stop == stop and v1.stop is None
    assert [v0.entry["cause"], v1.entry["cause"]] == ["start", "replan"]
    assert v1.offset_s == pytest.approx(stop["t_rest_unix_s"] - v0.entry["start_unix_s"])
    # version 0 is flown to its stop's rest (before the hand-over), then version 1 to its end
    assert v0.t[-1] == pytest.approx(stop["t_rest_s"])
    assert v0.speed[-1] == pytest.approx(0.0, abs=1e-9)
    assert v0.center[-1] == pytest.approx(np.array(stop["rest_pose"]["center"]), abs=1e-9)
    assert v1.center[0] == pytest.approx(v0.center[-1], abs=1e-9)  # it starts where v0 rests
    assert v1.t[-1] == pytest.approx(v1.offset_s + plans[1]["duration_s"])
    # the stop's own rule, not the plan: at t_h + 0.2 s the box is short of the planned centre
    m0 = load_plan_document(plans[0]).motion_map
    th = stop["t_h_s"]
    rule = plan_stop(m0, th)
    k = int(np.argmin(np.abs(v0.t - (th + 0.2))))
    assert v0.center[k] == pytest.approx(rule.state(m0, [v0.t[k]]).c[0], abs=1e-12)
    assert np.linalg.norm(v0.center[k] - affine_state(m0, [v0.t[k]]).c[0]) > 1e-3


def test_fleet_plot_timeline_writes_the_flight_history(replanned, tmp_path, capsys):
    tl, plans = replanned
    timeline = _write(tmp_path / "timeline.json", tl)
    files = [str(_write(tmp_path / f"p{i}.json", p)) for i, p in enumerate(plans)]
    out = tmp_path / "figs"
    assert main(["plot", "--timeline", str(timeline), "--plans", *files, "-o", str(out)]) == 0
    path = out / "flight-history.png"
    assert f"wrote {path}" in capsys.readouterr().out
    px = _check_png(path)
    # the pop-up obstacle's hatching is drawn in its own colour (#9467bd)
    purple = (np.abs(px - np.array([148, 103, 189])).max(axis=-1) < 30).sum()
    assert purple > 200, purple
    # a flight without the stop and the replan (the same mission, one version) looks different
    plain_tl, plain_plans = _flown_mission(tmp_path / "plain", None)
    t2 = _write(tmp_path / "plain.json", plain_tl)
    f2 = [str(_write(tmp_path / "plain-p0.json", plain_plans[0]))]
    out2 = tmp_path / "plain-figs"
    assert main(["plot", "--timeline", str(t2), "--plans", *f2, "-o", str(out2), "-q"]) == 0
    px2 = _pixels(out2 / "flight-history.png")
    assert (np.abs(px2 - np.array([148, 103, 189])).max(axis=-1) < 30).sum() < 20
    assert px.shape != px2.shape or np.abs(px - px2).sum(axis=-1).astype(bool).mean() > 0.01


def test_fleet_plot_mission_fetches_the_history_over_http(replanned, tmp_path, capsys):
    """--mission against a real HTTP server (uvicorn on a free port) serving the same flight."""
    import threading

    import uvicorn

    from service.api.app import create_app
    from service.settings import Settings
    from tests.helpers import free_port
    from tests.service.api.api_helpers import AUTH, CASE_STUDY, TOKEN, Clock
    from tests.service.api.test_api_obstacles import StoppingPublisher

    clock = Clock()
    app = create_app(
        Settings(data_dir=tmp_path / "data", token=TOKEN),
        publisher=StoppingPublisher(clock),
        clock=clock,
    )
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    try:
        import httpx

        for _ in range(200):
            if server.started:
                break
            thread.join(0.05)
        assert server.started
        with httpx.Client(base_url=url, headers=AUTH, timeout=30) as c:
            mid = c.post("/missions", json=json.loads(CASE_STUDY.read_text())).json()["id"]
            start = c.post(f"/missions/{mid}/start", json={"force": True}).json()
            clock.t = start["start_time_unix_s"] + 4.7
            assert c.post(f"/missions/{mid}/obstacles", json=ACROSS_LEG_3).json()["action"] == (
                "replanned"
            )
        out = tmp_path / "figs"
        args = ["plot", "--mission", mid, "--server", url, "--token", TOKEN, "-o", str(out)]
        assert main(args) == 0
        _check_png(out / "flight-history.png")
        capsys.readouterr()
        # refused in plain words: an unknown mission, a wrong token (reads are open by default,
        # so the unknown mission it is), nothing listening
        assert main(["plot", "--mission", "nope", "--server", url, "-o", str(out)]) == 2
        assert "404" in capsys.readouterr().err
        dead = f"http://127.0.0.1:{free_port()}"
        assert main(["plot", "--mission", mid, "--server", dead, "-o", str(out)]) == 2
        assert "cannot reach" in capsys.readouterr().err
    finally:
        server.should_exit = True
        thread.join(10)
    assert not thread.is_alive()


def test_bad_history_input_is_refused_in_plain_words(replanned, tmp_path, capsys):
    tl, plans = replanned
    timeline = _write(tmp_path / "timeline.json", tl)
    p0 = str(_write(tmp_path / "p0.json", plans[0]))
    p1 = str(_write(tmp_path / "p1.json", plans[1]))
    planned = _write(tmp_path / "planned.json", tl | {"entries": tl["entries"][:1]})
    out = str(tmp_path / "figs")
    cases = [
        (["--timeline", str(timeline), "--plans", p0], "2 plan versions but 1 plan files"),
        (["--timeline", str(timeline), "--plans", p1, p0], "give the plan files in the"),
        (["--timeline", str(timeline)], "needs the mission's plan versions"),
        (["--timeline", str(planned), "--plans", p0], "no plan version"),
        (["--timeline", p0, "--plans", p0], "not a mission timeline"),
        (["--timeline", str(_write(tmp_path / "x.json", [1])), "--plans", p0], "a JSON object"),
        (["--plans", p0], "--plans goes with --timeline"),
        ([], "give a plan file"),
        ([p0, "--timeline", str(timeline), "--plans", p0], "either a plan"),
    ]
    for extra, words in cases:
        assert main(["plot", *extra, "-o", out]) == 2, extra
        err = capsys.readouterr().err
        assert words in err and "Traceback" not in err, (extra, err)
    assert not (tmp_path / "figs" / "flight-history.png").exists()
