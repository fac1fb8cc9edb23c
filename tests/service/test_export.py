"""fleet export, read back by readers written here from each format's definition (never the
exporter's own code): Skybrush .skyc (zip, show.json, cubic Bezier keypoints), Crazyswarm2
uav_trajectories CSV (33 columns, ascending powers), QGroundControl .plan (keys, versions,
waypoints).  Every exported motion is compared with the onboard evaluator at 1 ms steps."""

from __future__ import annotations

import csv
import itertools
import json
import math
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from firmware_sim.evaluator import evaluate_swarm
from firmware_sim.motion_map import MotionMap
from service.export import CUBIC_PEANO, QUINTIC_PEANO, ExportError, fit_swarm
from service.pipeline import plan_scenario, plan_to_document

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def plan3d(tmp_path_factory) -> tuple[Path, dict]:
    doc = plan_to_document(
        plan_scenario(json.loads((ROOT / "examples" / "paper_case_study_3d.json").read_text()))
    )
    path = tmp_path_factory.mktemp("plan") / "plan.json"
    path.write_text(json.dumps(doc))
    return path, doc


def _export(plan: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "service.cli", "export", str(plan), *args],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def _truth(doc: dict, t: np.ndarray) -> np.ndarray:
    """The certified positions at times t (s): (len(t), N, 3), m."""
    m = MotionMap.from_dict(doc["motion_map"])
    X = np.array(doc["scenario"]["agents"]["positions"], dtype=float)
    return np.array([evaluate_swarm(m, float(tk), X)[0] for tk in t])


def _bound(stdout: str) -> float:
    """The fit error bound the export printed, m."""
    text = stdout.split("fit error proven <= ")[1]
    return float(text.split(" mm")[0]) * 1e-3


# -- the constants ------------------------------------------------------------------------------


def _kernel_pieces(u: float, order: int) -> list[tuple[float, float, np.poly1d]]:
    """The Peano kernel K_u(s) on [0, 1] as polynomial pieces in s: the interpolation error of
    g_s(x) = (x - s)_+^2 / 2 at x = u, Hermite data at x = 0 (all zero) and x = 1."""
    u = float(u)  # a numpy scalar times a poly1d gives an array
    s = np.poly1d([1.0, 0.0])
    g1, d1, dd1 = (1 - s) ** 2 / 2, 1 - s, np.poly1d([1.0])
    if order == 3:
        h_p, h_v = 3 * u**2 - 2 * u**3, u**3 - u**2
        interp = g1 * h_p + d1 * h_v
    else:
        h_p = 10 * u**3 - 15 * u**4 + 6 * u**5
        h_v = -4 * u**3 + 7 * u**4 - 3 * u**5
        h_a = 0.5 * u**3 - u**4 + 0.5 * u**5
        interp = g1 * h_p + d1 * h_v + dd1 * h_a
    left = (u - s) ** 2 / 2 - interp  # s < u
    return [(0.0, u, left), (u, 1.0, -interp)]


def _abs_integral(a: float, b: float, p: np.poly1d) -> float:
    """int_a^b |p(s)| ds, exactly up to rounding: split at p's real roots."""
    cuts = [a, b] + [float(r.real) for r in p.roots if abs(r.imag) < 1e-12 and a < r.real < b]
    cuts.sort()
    P = p.integ()
    return sum(abs(P(y) - P(x)) for x, y in itertools.pairwise(cuts))


@pytest.mark.parametrize(("order", "constant"), [(3, CUBIC_PEANO), (5, QUINTIC_PEANO)])
def test_the_peano_constants_bound_the_kernel_everywhere(order, constant) -> None:
    values = [
        sum(_abs_integral(a, b, p) for a, b, p in _kernel_pieces(u, order))
        for u in np.linspace(0.0, 1.0, 2001)
    ]
    assert max(values) <= constant * (1 + 1e-12)
    assert values[1000] == pytest.approx(constant, rel=1e-12)  # attained at u = 1/2


# -- Skybrush -----------------------------------------------------------------------------------


def _bezier(points: list, tau: np.ndarray) -> np.ndarray:
    """A Bezier curve of its control points at tau in [0, 1] (Bernstein form)."""
    P = np.array(points, dtype=float)
    n = len(P) - 1
    basis = [math.comb(n, k) * tau**k * (1 - tau) ** (n - k) for k in range(n + 1)]
    return sum(b[:, None] * P[k] for k, b in enumerate(basis))


def _skyc_positions(traj: dict, t: np.ndarray) -> np.ndarray:
    """A Skybrush trajectory's positions at times t (s): keypoint [t, point, controls], each
    segment from the previous keypoint's point to this one's through its controls."""
    pts = traj["points"]
    out = np.empty((len(t), 3))
    for k in range(1, len(pts)):
        t0, p0, _ = pts[k - 1]
        t1, p1, ctrl = pts[k]
        sel = (t >= t0) & (t <= t1)
        out[sel] = _bezier([p0, *ctrl, p1], (t[sel] - t0) / (t1 - t0))
    return out


def test_skyc_round_trip_within_its_proven_bound_and_keeping_the_separation(
    plan3d, tmp_path
) -> None:
    path, doc = plan3d
    out = tmp_path / "show.skyc"
    r = _export(path, "--format", "skyc", "-o", str(out), "--origin", "47.4", "8.5", "400")
    assert r.returncode == 0, r.stderr
    bound = _bound(r.stdout)
    assert bound <= 0.1 * doc["scenario"]["limits"]["tracking_error_m"]
    with zipfile.ZipFile(out) as z:
        names = set(z.namelist())
        show = json.loads(z.read("show.json"))
        assert show["version"] == 1
        assert show["environment"] == {
            "type": "outdoor",
            "location": {"origin": [47.4, 8.5, 400.0], "orientation": 90.0},
        }
        assert set(show) == {"version", "environment", "meta", "settings", "swarm"}
        assert show["meta"]["segments"]["show"] == [0.0, doc["duration_s"]]
        val = show["settings"]["validation"]
        assert val["minDistance"] == doc["scenario"]["limits"]["min_separation_m"]
        fence = show["settings"]["geofence"]
        assert fence["version"] == 1 and fence["polygons"][0]["isInclusion"]
        assert sum(not p["isInclusion"] for p in fence["polygons"]) == len(
            doc["scenario"]["obstacles"]
        )
        drones = show["swarm"]["drones"]
        assert len(drones) == 16
        t = np.arange(0.0, doc["duration_s"] + 1e-9, 0.001)
        truth = _truth(doc, t)
        exported = []
        for i, d in enumerate(drones):
            assert d["type"] == "generic"
            ref = d["settings"]["trajectory"]["$ref"]
            assert ref.startswith("zip:") and ref[4:] in names
            traj = json.loads(z.read(ref[4:]))
            assert traj["version"] == 1 and traj["points"][0][0] == 0.0
            x = _skyc_positions(traj, t)
            exported.append(x)
            err = float(np.max(np.linalg.norm(x - truth[:, i], axis=1)))
            assert err <= bound, (i, err, bound)
            # its peak speed within the validation limit it states
            v = np.diff(x, axis=0) / 0.001
            assert float(np.max(np.linalg.norm(v[:, :2], axis=1))) <= val["maxVelocityXY"]
    E = np.stack(exported, axis=1)  # (T, N, 3)
    d = np.linalg.norm(E[:, :, None, :] - E[:, None, :, :], axis=-1)
    d[:, np.arange(16), np.arange(16)] = np.inf
    assert float(d.min()) >= doc["certificate"]["min_separation_m"] - 2 * bound


def test_a_2d_plan_needs_its_altitude_and_an_indoor_show_has_no_location(tmp_path) -> None:
    doc = plan_to_document(
        plan_scenario(json.loads((ROOT / "examples" / "paper_case_study.json").read_text()))
    )
    path = tmp_path / "p2.json"
    path.write_text(json.dumps(doc))
    r = _export(path, "--format", "skyc", "-o", str(tmp_path / "s.skyc"))
    assert r.returncode == 2 and "--altitude-m" in r.stderr
    r = _export(path, "--format", "skyc", "-o", str(tmp_path / "s.skyc"), "--altitude-m", "3")
    assert r.returncode == 0, r.stderr
    with zipfile.ZipFile(tmp_path / "s.skyc") as z:
        show = json.loads(z.read("show.json"))
        assert show["environment"] == {"type": "indoor"}
        traj = json.loads(z.read("drones/a05/trajectory.json"))
    assert {p[1][2] for p in traj["points"]} == {3.0}


# -- Crazyswarm2 --------------------------------------------------------------------------------


def test_crazyswarm2_csv_round_trip_within_its_bound(plan3d, tmp_path) -> None:
    path, doc = plan3d
    out = tmp_path / "cs2"
    r = _export(path, "--format", "crazyswarm2", "-o", str(out))
    assert r.returncode == 0, r.stderr
    bound = _bound(r.stdout)
    t = np.arange(0.0, doc["duration_s"] - 1e-9, 0.001)
    truth = _truth(doc, t)
    for i in range(16):
        with (out / f"a{i:02d}.csv").open() as f:
            rows = list(csv.reader(f))
        header, body = rows[0], [[float(v) for v in row] for row in rows[1:]]
        assert len(header) == 33 and header[0] == "duration"
        assert header[1:9] == [f"x^{k}" for k in range(8)] and header[-1] == "yaw^7"
        assert 1 <= len(body) <= 31 and all(len(row) == 33 for row in body)
        assert sum(row[0] for row in body) == pytest.approx(doc["duration_s"], abs=1e-9)
        starts = np.cumsum([0.0] + [row[0] for row in body])
        k = np.minimum(np.searchsorted(starts, t, side="right") - 1, len(body) - 1)
        x = np.empty((len(t), 3))
        for j, row in enumerate(body):
            sel = k == j
            tau = t[sel] - starts[j]
            for axis in range(3):
                c = row[1 + 8 * axis : 9 + 8 * axis]
                x[sel, axis] = sum(c[p] * tau**p for p in range(8))  # ascending powers
            assert row[25:33] == [0.0] * 8  # yaw held at 0 rad
        err = float(np.max(np.linalg.norm(x - truth[:, i], axis=1)))
        assert err <= bound, (i, err, bound)


def test_crazyswarm2_refuses_a_bound_31_pieces_cannot_meet(plan3d, tmp_path) -> None:
    path, _ = plan3d
    r = _export(path, "--format", "crazyswarm2", "-o", str(tmp_path), "--max-fit-error-m", "1e-6")
    assert r.returncode == 2 and "31 pieces bound the fit error" in r.stderr


def test_the_fit_api_refuses_nonsense(plan3d) -> None:
    _, doc = plan3d
    m = MotionMap.from_dict(doc["motion_map"])
    X = np.array(doc["scenario"]["agents"]["positions"], dtype=float)
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ExportError, match="max-fit-error-m"):
            fit_swarm(m, X, tolerance_m=bad)
    fit = fit_swarm(m, X, tolerance_m=0.01)
    assert fit.error_bound_m <= 0.01 and fit.knots_s[-1] == doc["duration_s"]


# -- QGroundControl -----------------------------------------------------------------------------


def test_qgc_plans_have_qgcs_keys_and_the_plans_corners(plan3d, tmp_path) -> None:
    path, doc = plan3d
    out = tmp_path / "qgc"
    r = _export(path, "--format", "qgc", "-o", str(out))
    assert r.returncode == 2 and "--origin" in r.stderr
    r = _export(path, "--format", "qgc", "-o", str(out), "--origin", "47.4", "8.5", "400")
    assert r.returncode == 0, r.stderr
    assert "does not keep the certified timing" in r.stdout
    plan = json.loads((out / "a03.plan").read_text())
    assert (plan["fileType"], plan["version"], plan["groundStation"]) == (
        "Plan", 1, "QGroundControl"
    )  # fmt: skip
    mission = plan["mission"]
    assert mission["version"] == 2 and mission["plannedHomePosition"][:2] == [47.4, 8.5]
    assert plan["geoFence"]["version"] == 2 and plan["rallyPoints"]["version"] == 2
    items = mission["items"]
    assert [it["command"] for it in items[:1]] == [22]  # take-off first
    waypoints = [it for it in items if it["command"] == 16]
    assert len(waypoints) == len(doc["phases"])
    # each waypoint at the drone's plan position at its phase's end (tangent plane back)
    lat0, lon0 = math.radians(47.4), math.radians(8.5)
    R = 6_371_008.8
    corners = np.array([ph["t0_s"] + ph["duration_s"] for ph in doc["phases"]])
    truth = _truth(doc, corners)[:, 3]
    for wp, x in zip(waypoints, truth, strict=True):
        lat, lon, alt = wp["params"][4:7]
        east = (math.radians(lon) - lon0) * R * math.cos(lat0)
        north = (math.radians(lat) - lat0) * R
        assert math.dist((east, north, alt), x) < 1e-6
        assert wp["frame"] == 3 and wp["type"] == "SimpleItem"


def test_an_export_above_the_scenarios_kinematic_limits_is_refused(plan3d) -> None:
    import copy

    from service.export import skyc_documents
    from service.schemas.plan import parse_plan_document

    _, doc = plan3d
    slow = copy.deepcopy(doc)
    slow["scenario"]["limits"]["max_speed_xy_mps"] = 0.5  # the plan flies faster
    plan = parse_plan_document(slow)
    m = MotionMap.from_dict(doc["motion_map"])
    X = np.array(doc["scenario"]["agents"]["positions"], dtype=float)
    fit = fit_swarm(m, X, tolerance_m=0.005)
    with pytest.raises(ExportError, match="horizontal speed peaks at"):
        skyc_documents(plan, fit, [f"a{i:02d}" for i in range(16)])


def test_the_exported_motion_keeps_the_actuator_limits_or_is_refused(plan3d) -> None:
    import copy

    from service.export import actuator_excess
    from service.schemas.plan import parse_plan_document

    _, doc = plan3d
    m = MotionMap.from_dict(doc["motion_map"])
    X = np.array(doc["scenario"]["agents"]["positions"], dtype=float)
    fit = fit_swarm(m, X, tolerance_m=0.005)
    assert actuator_excess(fit, parse_plan_document(doc)) is None
    weak = copy.deepcopy(doc)
    # below what the plan needs (the plan's proven peak is an upper bound of its real peak)
    weak["scenario"]["limits"]["max_thrust_N"] = 0.9 * doc["phases"][1]["peak_thrust_N"]
    assert "thrust" in actuator_excess(fit, parse_plan_document(weak))
