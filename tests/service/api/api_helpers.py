"""Helpers shared by the mission server's tests (imported by name; fixtures are in conftest)."""

from __future__ import annotations

import copy
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from service.schemas.plan import PlanDocument

TOKEN = "test-token-0123456789abcdef"
"""The bearer token the unit tests configure."""

AUTH = {"Authorization": f"Bearer {TOKEN}"}
"""Headers of an authorised request."""

CASE_STUDY = Path(__file__).resolve().parents[3] / "examples" / "paper_case_study.json"
"""The paper's case study scenario."""


class Clock:
    """A clock the test moves by hand; returns Unix time, s."""

    def __init__(self, t: float = 1_800_000_000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def small_scenario(name: str = "square4") -> dict[str, Any]:
    """A 2-D scenario of our own: 4 agents on a 2 m square, moved 3 m along x; plans in ms."""
    return {
        "name": name,
        "dim": 2,
        "agents": {
            "positions": [[-1.0, -1.0], [1.0, -1.0], [-1.0, 1.0], [1.0, 1.0]],
            "radius_m": 0.05,
            "mass_kg": 0.2,
        },
        "limits": {"max_force_N": 2.0, "min_separation_m": 0.2},
        "start": {"center": [0.0, 0.0], "size": [2.0, 2.0]},
        "goal": {"center": [3.0, 0.0]},
        "route": [{"name": "east", "move_to": [3.0, 0.0], "duration_s": 3.0}],
    }


def submit(client: TestClient, scenario: dict[str, Any]) -> dict[str, Any]:
    """POST a scenario and return the 201 body (fails the test otherwise)."""
    r = client.post("/missions", json=scenario, headers=AUTH)
    assert r.status_code == 201, r.text
    return r.json()


def variant(scenario: dict[str, Any], edit: Callable[[dict[str, Any]], None]) -> bytes:
    """The scenario after edit(copy), as JSON bytes."""
    s = copy.deepcopy(scenario)
    edit(s)
    return json.dumps(s).encode()


def stop_facts(
    mission_id: str, kind: str, plan_doc: Any, start_unix_s: float, t_h_s: float, version: int
) -> dict[str, Any]:
    """What a publisher's ``stop`` reports (``StopOut``), computed with the real certified stop
    of the plan's map at mission time t_h_s (s); start_unix_s: the map's t = 0, Unix s."""
    from firmware_sim.stop import plan_stop, stop_pose
    from service.distribution import motion_map_of

    m = motion_map_of(plan_doc)
    stop = plan_stop(m, t_h_s)
    return {
        "fleet": "default",
        "mission_id": mission_id,
        "key_expr": f"fleet/default/missions/{mission_id}/map",
        "kind": kind,
        "plan_version": version,
        "stops_plan_version": 1,
        "t_h_s": t_h_s,
        "t_h_unix_s": start_unix_s + t_h_s,
        "issued_unix_s": start_unix_s + t_h_s - 0.3,
        "t_rest_s": stop.t_rest_s,
        "t_rest_unix_s": start_unix_s + stop.t_rest_s,
        "stop_kind": stop.kind,
        "rest_pose": stop_pose(m, t_h_s).to_dict(),
        "stop_bytes": 380,
    }


class StoppingPublisher:
    """A real, in-memory publisher: remembers what it published; a stop is the map's certified
    stop at t_h = now + lead (mission time of the map it stops), as the Zenoh publisher's."""

    def __init__(self, clock: Clock, lead_s: float = 0.3) -> None:
        self.clock, self.lead_s = clock, lead_s
        self.published: list[tuple[str, PlanDocument, float]] = []
        self.stopped: list[tuple[str, str, float]] = []

    def publish(
        self, mission_id: str, plan_doc: PlanDocument, start: float, *, reaction: Any = None
    ) -> dict[str, Any]:
        self.published.append((mission_id, plan_doc, start))
        return {"plan_version": len(self.published) + len(self.stopped)}

    def stop(self, mission_id: str, kind: str) -> dict[str, Any]:
        _, plan, start = [p for p in self.published if p[0] == mission_id][-1]
        t_h = self.clock() - start + self.lead_s
        self.stopped.append((mission_id, kind, t_h))
        version = len(self.published) + len(self.stopped)
        return stop_facts(mission_id, kind, plan, start, t_h, version)
