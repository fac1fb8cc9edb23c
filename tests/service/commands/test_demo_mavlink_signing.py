"""``fleet demo --mavlink`` flies with MAVLink 2 signing on: a key of its own per vehicle, in the
run's data dir, given to that vehicle and its bridge (issue 15, item 4)."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest

from firmware_sim.mavlink.signing import load_signing_key
from service.commands.demo_harness import DemoRun
from service.commands.demo_mavlink import fly, subset_scenario

ROOT = Path(__file__).resolve().parents[3]
SCENARIO = json.loads((ROOT / "examples" / "paper_case_study_3d.json").read_text())


def _key_of(args: list[str]) -> str | None:
    return args[args.index("--signing-key") + 1] if "--signing-key" in args else None


@pytest.mark.slow  # the server, 2 vehicles and 2 bridges, about 25 s
def test_the_mavlink_demo_signs_each_vehicle_s_link_with_its_own_key_and_flies_clean(
    tmp_path,
) -> None:
    run = DemoRun(subset_scenario(SCENARIO, 2), tmp_path / "data", fleet="demosign")
    try:
        run.start_server()
        run.submit_plan()
        report = fly(run)
        procs = list(run.agents)
    finally:
        run.stop()
    assert report["violations"] == [] and report["lost_agents"] == []
    assert report["agents_in_goal"] == report["agent_ids"]
    keys = sorted((tmp_path / "data").glob("a*.mavlink-key"))
    assert [k.name for k in keys] == ["a00.mavlink-key", "a01.mavlink-key"]
    assert all(stat.S_IMODE(k.stat().st_mode) == 0o600 for k in keys)
    assert load_signing_key(keys[0]) != load_signing_key(keys[1])
    # each bridge and its vehicle got the same key, and no two pairs share one
    bridges = [p.args for p in procs if "bridge" in p.args]
    vehicles = [p.args for p in procs if "vehicle" in p.args]
    assert [_key_of(a) for a in bridges] == [str(k) for k in keys]
    assert [_key_of(a) for a in vehicles] == [str(k) for k in keys]
