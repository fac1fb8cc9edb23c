"""An abort in 3-D lands: the certified vertical descent is published once the swarm rests."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from firmware_sim.stop import stop_pose
from service.distribution import motion_map_of
from service.schemas.plan import PlanDocument
from tests.service.api.api_helpers import AUTH, CASE_STUDY, Clock, StoppingPublisher, submit

FORCE = {"force": True}
CASE_STUDY_3D = Path(__file__).resolve().parents[3] / "examples" / "paper_case_study_3d.json"


def _load(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text(encoding="utf-8"))


def test_an_abort_in_3d_stops_then_lands_on_a_certified_map(make_client, clock: Clock) -> None:
    pub = StoppingPublisher(clock)
    client = make_client(publisher=pub)
    mid = submit(client, _load(CASE_STUDY_3D))["id"]
    start = client.post(f"/missions/{mid}/start", json=FORCE, headers=AUTH).json()[
        "start_time_unix_s"
    ]
    old = PlanDocument.model_validate(client.get(f"/missions/{mid}/plan").json())
    clock.t = start + 3.5  # leg 2, at speed
    r = client.post(f"/missions/{mid}/abort", headers=AUTH)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["state"] == "aborted" and body["landing_reasons"] == []
    stop, landing = body["stop"], body["landing"]
    assert stop["kind"] == "abort" and landing is not None
    assert landing["start_unix_s"] >= stop["t_rest_unix_s"]
    # the landing is the mission's plan now: certified, from the rest pose, straight down
    land = PlanDocument.model_validate(client.get(f"/missions/{mid}/plan").json())
    assert land.certificate.ok and land.duration_s == landing["duration_s"]
    m = motion_map_of(land)
    rest = stop_pose(motion_map_of(old), stop["t_h_s"])
    assert m.phases[0].start == rest
    end = m.final_pose
    assert end.center[:2] == rest.center[:2] and end.center[2] < rest.center[2]
    assert np.allclose(landing["landed_pose"]["center"], end.center)
    assert pub.published[-1][2] == landing["start_unix_s"]
    tl = client.get(f"/missions/{mid}/timeline").json()["entries"]
    assert [e.get("cause") for e in tl if e["kind"] == "plan"] == ["start", "land"]
    # aborting again changes nothing
    again = client.post(f"/missions/{mid}/abort", headers=AUTH).json()
    assert again["landing"]["start_unix_s"] == landing["start_unix_s"]
    assert len(pub.published) == 2


def test_an_abort_in_2d_holds(make_client, clock: Clock) -> None:
    pub = StoppingPublisher(clock)
    client = make_client(publisher=pub)
    mid = submit(client, _load(CASE_STUDY))["id"]
    start = client.post(f"/missions/{mid}/start", json=FORCE, headers=AUTH).json()[
        "start_time_unix_s"
    ]
    clock.t = start + 3.5
    body = client.post(f"/missions/{mid}/abort", headers=AUTH).json()
    assert body["landing"] is None and body["landing_reasons"] == []
    assert len(pub.published) == 1


def test_a_landing_that_cannot_be_certified_holds_with_the_reasons(
    make_client, clock: Clock
) -> None:
    raw = _load(CASE_STUDY_3D)
    # a low shelf under the whole route: the box can fly above it, but not land through it
    raw["obstacles"].append(
        {"name": "shelf", "polygon": [[-3, -7], [12, -7], [12, 3], [-3, 3]], "z_range": [0.0, 0.5]}
    )
    if "domain" in raw and raw["domain"].get("z_range"):
        raw["domain"]["z_range"][0] = min(raw["domain"]["z_range"][0], -1.0)
    pub = StoppingPublisher(clock)
    client = make_client(publisher=pub)
    r = client.post("/missions", json=raw, headers=AUTH)
    assert r.status_code == 201, r.text
    mid = r.json()["id"]
    start = client.post(f"/missions/{mid}/start", json=FORCE, headers=AUTH).json()[
        "start_time_unix_s"
    ]
    clock.t = start + 3.5
    body = client.post(f"/missions/{mid}/abort", headers=AUTH).json()
    assert body["state"] == "aborted" and body["landing"] is None
    assert body["landing_reasons"], body
    assert len(pub.published) == 1
