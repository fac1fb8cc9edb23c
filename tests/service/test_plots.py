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
