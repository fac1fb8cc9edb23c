"""`fleet vehicle --like-px4` against the real PX4, side by side on the same setpoints (issue 14).

One real PX4 SITL instance (``tests/px4.py``'s ``start_px4``: skipped where it is not installed,
a failure under ``FLEET_REQUIRE_PX4=1``) and two real ``fleet vehicle --like-px4`` processes (one
as it is, one without its position noise, so that the lags compare without the noise's random
offset) fly the same client script at the same time (``tests/e2e/imitation_probe.py``: arming
until accepted, the pre-flight auto-disarm, MAV_CMD_NAV_TAKEOFF, an OFFBOARD hover, a position
step, a position-only ramp and one with feed-forward, a large step, MAV_CMD_NAV_LAND and the
auto-disarm after landing).  What is compared, each within a tolerance stated here
(docs/mavlink.md, "fleet vehicle against PX4", has the numbers measured):

- arming: both answer TEMPORARILY_REJECTED first and accept within 30 s;
- pre-flight disarm: both disarm a vehicle armed on the ground after COM_DISARM_PRFLT (10 s);
- take-off: both accept MAV_CMD_NAV_TAKEOFF, climb to MIS_TAKEOFF_ALT (2.5 m) and hold (HOLD);
- tracking: the step's rise times, the ramp's lag with and without feed-forward, the large
  step's peak speed; the hover's wander (PX4's GPS and EKF, the imitation's noise);
- tilt: the large step stays within MPC_TILTMAX_AIR (45 degrees) and comes near it;
- landing: both accept MAV_CMD_NAV_LAND, report LANDING then ON_GROUND, and disarm about
  COM_DISARM_LAND (2 s) after.

The probe connects to PX4 while it boots (before ``Ready for takeoff!``), so that it sees the
refusals.  The measurements of all three are written to ``px4_vs_imitation.json`` in the
test's directory and printed, so that a failure shows every number.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests.e2e.imitation_probe import ProbeResult, run_probe
from tests.helpers import free_udp_port
from tests.px4 import API_PORT_BASE, require_px4, start_px4

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]

PROBE_TIMEOUT_S = 240.0
"""Longest the probes may take together, s."""

ARMABLE_TOLERANCE_S = 6.0
"""How far the imitation's time to armable may be from PX4's, s (PX4's EKF2 settles in 5 to
10 s after start, with the machine's load)."""

PREFLIGHT_TOLERANCE_S = 2.5
"""How far the pre-flight disarm may be from PX4's, s (PX4 measured 12.1 s for its 10 s)."""

TAKEOFF_T90_TOLERANCE_S = 4.0
"""How far the take-off's time to 90 % may be from PX4's, s (PX4: 8.2 to 9.7 s over seven
runs, 10.6 s in a full CI run on the loaded machine; the imitation 7.7 s)."""

STEP_T50_TOLERANCE_S = 0.4
"""How far the noise-free imitation's step rise time (to 50 %) may be from PX4's, s."""

STEP_T90_TOLERANCE_S = 0.8
"""How far the noise-free imitation's step rise time (to 90 %) may be from PX4's, s (PX4:
2.00 to 2.59 s over seven runs; the imitation 2.41 to 2.44 s)."""

RAMP_LAG_TOLERANCE_M = 0.6
"""How far the noise-free imitation's position-only ramp lag may be from PX4's, m (PX4's own
spread over runs, its position wandering, was 0.36 m)."""

FF_LAG_MAX_M = 0.8
"""Largest ramp lag with feed-forward, for each, m (PX4: 0.08 and 0.59 in two runs)."""

SPEED_TOLERANCE_MPS = 1.0
"""How far the large step's peak speed may be from PX4's, m/s."""

WANDER_RANGE_M = (0.1, 2.0)
"""The hover's largest horizontal wander, PX4 and the noisy imitation, m."""

LANDED_AFTER_RANGE_S = (5.0, 12.0)
"""The imitation's time from NAV_LAND at 2.5 m to ON_GROUND, s: the descent at MPC_LAND_SPEED
and the land detector.  PX4's varied from 9.0 to 27.0 s over six runs (its height estimate
drifts after touch-down, 0.2 to 0.6 m); the imitation must not be slower than PX4 by more than
LANDED_SLOWER_S."""

LANDED_SLOWER_S = 3.0
"""How much slower than PX4 the imitation may report ON_GROUND, s."""

TILT_LIMIT_DEG = 45.0
"""MPC_TILTMAX_AIR, deg."""

TILT_MARGIN_DEG = 5.0
"""The tilt reported in ATTITUDE may pass the setpoint's limit by this much (attitude
overshoot, estimation), deg."""

TAKEOFF_HEIGHT_TOLERANCE_M = 0.5
"""How far each take-off's height may be from MIS_TAKEOFF_ALT, m."""

DISARM_LAND_TOLERANCE_S = 1.0
"""How far the disarm after landing may be from COM_DISARM_LAND (2 s), for each, s."""


def _stop(proc: subprocess.Popen[str], timeout_s: float = 5.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout_s)


class _Px4Thread(threading.Thread):
    """``start_px4(1, base)`` held in a thread, so that the test can connect while PX4 boots."""

    def __init__(self, base: Path) -> None:
        super().__init__(daemon=True)
        self.base = base
        self.build = require_px4()  # skips (or fails) in the test's thread
        self.done = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            with start_px4(1, self.base, build=self.build):
                self.done.wait(PROBE_TIMEOUT_S + 60.0)
        except BaseException as exc:  # reported by the test
            self.error = exc

    def instance(self, timeout_s: float = 10.0) -> int:
        """The instance number start_px4 claimed (its working directory px4_<i>), s."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self.error is None:
            found = sorted(self.base.glob("px4_*"))
            if found:
                return int(found[0].name.split("_")[1])
            time.sleep(0.02)
        raise AssertionError(f"PX4 did not start: {self.error!r}")


def test_px4_and_fleet_vehicle_side_by_side(tmp_path) -> None:
    px4 = _Px4Thread(tmp_path / "px4")
    px4.base.mkdir()
    vehicles: list[subprocess.Popen[str]] = []
    logs = []
    results: dict[str, ProbeResult] = {}
    failures: dict[str, BaseException] = {}

    def probe(name: str, url: str, sysid: int) -> None:
        try:
            results[name] = run_probe(name, url, sysid)
        except BaseException as exc:  # reported below, in the test's thread
            failures[name] = exc

    threads: list[threading.Thread] = []
    try:
        px4.start()
        i = px4.instance()
        threads.append(
            threading.Thread(
                target=probe, args=("px4", f"udpin:127.0.0.1:{API_PORT_BASE + i}", i + 1),
                daemon=True,
            )
        )  # fmt: skip
        for name, extra in (("imitation", []), ("clean", ["--position-noise-m", "0"])):
            port = free_udp_port()
            log = (tmp_path / f"vehicle-{name}.log").open("w")
            logs.append(log)
            vehicles.append(
                subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "service.cli",
                        "vehicle",
                        "--mavlink",
                        f"udpout:127.0.0.1:{port}",
                        "--sysid",
                        "1",
                        "--like-px4",
                        *extra,
                        "--duration-s",
                        str(PROBE_TIMEOUT_S + 20.0),
                    ],
                    cwd=ROOT,
                    stdout=subprocess.DEVNULL,
                    stderr=log,
                    text=True,
                )
            )
            threads.append(
                threading.Thread(
                    target=probe, args=(name, f"udpin:127.0.0.1:{port}", 1), daemon=True
                )
            )
        for t in threads:
            t.start()
        deadline = time.monotonic() + PROBE_TIMEOUT_S
        for t in threads:
            t.join(max(deadline - time.monotonic(), 0.1))
    finally:
        for v in vehicles:
            _stop(v)
        for log in logs:
            log.close()
        px4.done.set()
        px4.join(30.0)
    assert px4.error is None, px4.error
    assert not any(t.is_alive() for t in threads), "a probe did not finish in time"
    assert not failures, failures
    table = {k: dataclasses.asdict(v) for k, v in results.items()}
    text = json.dumps(table, indent=1, default=str)
    (tmp_path / "px4_vs_imitation.json").write_text(text)
    print(text)
    for r in results.values():
        assert not r.errors, (r.name, r.errors)
    _compare(results["px4"], results["imitation"], results["clean"])


def _compare(real: ProbeResult, imit: ProbeResult, clean: ProbeResult) -> None:
    for r in (real, imit, clean):
        # arming refused until health settles, then accepted
        assert r.arm_answers[0] == "TEMPORARILY_REJECTED", (r.name, r.arm_answers)
        assert r.arm_answers[-1] == "ACCEPTED", (r.name, r.arm_answers)
        assert set(r.arm_answers[:-1]) == {"TEMPORARILY_REJECTED"}, (r.name, r.arm_answers)
        # COM_DISARM_PRFLT 10 s
        assert 9.5 < r.preflight_disarm_s < 13.5, (r.name, r.preflight_disarm_s)
        # take-off to MIS_TAKEOFF_ALT, then HOLD
        assert r.takeoff_ack == "ACCEPTED", r.name
        assert r.takeoff_landed_states[-2:] == ["TAKEOFF", "IN_AIR"], (
            r.name,
            r.takeoff_landed_states,
        )
        assert r.takeoff_height == pytest.approx(2.5, abs=TAKEOFF_HEIGHT_TOLERANCE_M), r.name
        assert r.mode_after_takeoff == "HOLD", (r.name, r.mode_after_takeoff)
        assert r.offboard_ack == "ACCEPTED", r.name
        # the tilt limit holds and the large step reaches it
        assert r.big_step_max_tilt_deg <= TILT_LIMIT_DEG + TILT_MARGIN_DEG, r.name
        assert r.big_step_max_tilt_deg >= TILT_LIMIT_DEG - 5.0, r.name
        # the feed-forward cuts the lag; a wandering position (PX4's, the noisy imitation's)
        # adds to what is measured
        bound = FF_LAG_MAX_M if r.name == "clean" else FF_LAG_MAX_M + WANDER_RANGE_M[1] / 2
        assert abs(r.ramp_ff_lag_m) < bound, (r.name, r.ramp_ff_lag_m)
        # landing: LANDING, then ON_GROUND, then the disarm COM_DISARM_LAND (2 s) after
        assert r.land_ack == "ACCEPTED", r.name
        assert r.land_landed_states[-2:] == ["LANDING", "ON_GROUND"], (
            r.name,
            r.land_landed_states,
        )
        assert r.disarm_after_landed_s == pytest.approx(2.0, abs=DISARM_LAND_TOLERANCE_S), (
            r.name,
            r.disarm_after_landed_s,
        )
        assert abs(r.landed_height) < 1.0, (r.name, r.landed_height)
    for r in (imit, clean):  # side by side with PX4
        assert abs(r.armable_after_s - real.armable_after_s) < ARMABLE_TOLERANCE_S, r.name
        assert abs(r.preflight_disarm_s - real.preflight_disarm_s) < PREFLIGHT_TOLERANCE_S
        assert abs(r.takeoff_t90_s - real.takeoff_t90_s) < TAKEOFF_T90_TOLERANCE_S, r.name
        assert LANDED_AFTER_RANGE_S[0] < r.landed_after_s < LANDED_AFTER_RANGE_S[1], r.name
        assert r.landed_after_s < real.landed_after_s + LANDED_SLOWER_S, r.name
        assert abs(r.big_step_max_speed_mps - real.big_step_max_speed_mps) < (
            SPEED_TOLERANCE_MPS
        ), r.name
    # tracking: the imitation lags as PX4 does (compared without its noise)
    assert abs(clean.step_t50_s - real.step_t50_s) < STEP_T50_TOLERANCE_S
    assert abs(clean.step_t90_s - real.step_t90_s) < STEP_T90_TOLERANCE_S
    assert abs(clean.ramp_lag_m - real.ramp_lag_m) < RAMP_LAG_TOLERANCE_M
    # and the simple controller would not: a position-only ramp at 1 m/s lags 1 / MPC_XY_P
    assert clean.ramp_lag_m > 0.8
    # the hover wanders, PX4's and the noisy imitation's, the clean one's does not
    for r in (real, imit):
        assert WANDER_RANGE_M[0] < r.hover_wander_m < WANDER_RANGE_M[1], (r.name, r.hover_wander_m)
    assert clean.hover_wander_m < WANDER_RANGE_M[0]
