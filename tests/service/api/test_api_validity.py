"""The API and the agents' validity window (issue 15): a start or resume further ahead than
agents adopt a map is refused (422), and a completed or aborted mission whose signed map is
still valid is not deleted (409 with when, and Retry-After): the server serves its withdraw or
stop until then.  With the real Zenoh publisher on a loopback router, on the test's clock."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from firmware_sim.zlink import MAX_START_AHEAD_S
from service.api.app import create_app
from service.distribution import DistributionSettings, Distributor, ZenohPublisher
from service.settings import Settings
from tests.helpers import free_port
from tests.service.api.api_helpers import AUTH, TOKEN, Clock, submit

FORCE = {"force": True}


@pytest.fixture
def zenoh_client(tmp_path: Path, clock: Clock) -> Iterator[tuple[TestClient, ZenohPublisher]]:
    """The app with the real Zenoh publisher (its router on a free loopback port), both on the
    test's clock (real time when it begins, moved by hand after)."""
    clock.t = time.time()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    dist = Distributor(
        DistributionSettings(data_dir=tmp_path / "zenoh", fleet="t", listen=(endpoint,)),
        clock=clock,
    )
    pub = ZenohPublisher(dist)
    app = create_app(Settings(data_dir=tmp_path / "data", token=TOKEN), publisher=pub, clock=clock)
    try:
        with TestClient(app) as client:
            yield client, pub
    finally:
        dist.close()


def test_a_start_further_ahead_than_agents_accept_is_422_with_the_latest_time(
    client: TestClient, scenario: dict[str, Any], clock: Clock
) -> None:
    mid = submit(client, scenario)["id"]
    latest = clock.t + MAX_START_AHEAD_S
    for start in (latest + 0.001, latest + 86400.0, 1e12):
        r = client.post(
            f"/missions/{mid}/start", json={"start_time_unix_s": start} | FORCE, headers=AUTH
        )
        assert r.status_code == 422, r.text
        body = r.json()
        assert body["latest_start_unix_s"] == latest
        (reason,) = body["reasons"]
        assert reason["field"] == "start_time_unix_s"
        assert f"{MAX_START_AHEAD_S:g} s" in reason["message"]  # the limit
        assert "too_early" in reason["message"]
        assert f"{latest:.3f}" in reason["fix"]  # and what to send instead
        assert body["detail"].startswith("invalid request: start_time_unix_s:")
    assert client.get(f"/missions/{mid}").json()["state"] == "planned"
    r = client.post(
        f"/missions/{mid}/start", json={"start_time_unix_s": latest} | FORCE, headers=AUTH
    )
    assert r.status_code == 200, r.text  # the limit itself is allowed, as agents allow it
    assert r.json()["start_time_unix_s"] == latest


def test_a_far_resume_is_refused_and_a_near_one_flies(zenoh_client, scenario, clock) -> None:
    client, pub = zenoh_client
    mid = submit(client, scenario)["id"]
    assert client.post(f"/missions/{mid}/start", json=FORCE, headers=AUTH).status_code == 200
    clock.t += 4.0  # 1 s into its 3 s flight
    stop = client.post(f"/missions/{mid}/pause", headers=AUTH).json()["stop"]
    clock.t = stop["t_rest_unix_s"] + 1.0
    latest = clock.t + MAX_START_AHEAD_S
    r = client.post(
        f"/missions/{mid}/resume", json={"start_time_unix_s": latest + 1.0} | FORCE, headers=AUTH
    )
    assert r.status_code == 422, r.text
    assert r.json()["latest_start_unix_s"] == latest
    assert r.json()["reasons"][0]["field"] == "start_time_unix_s"
    assert "latest allowed resume" in r.json()["reasons"][0]["message"]
    assert client.get(f"/missions/{mid}").json()["state"] == "paused"
    r = client.post(
        f"/missions/{mid}/resume", json={"start_time_unix_s": clock.t + 10.0} | FORCE, headers=AUTH
    )
    assert r.status_code == 200, r.text
    assert pub.served_map(mid).start_unix_s == clock.t + 10.0  # signed and served


def _refused_delete(client: TestClient, mid: str, clock: Clock, until: float) -> None:
    r = client.delete(f"/missions/{mid}", headers=AUTH)
    assert r.status_code == 409, r.text
    body = r.json()
    assert body["deletable_after_unix_s"] == until
    assert r.headers["retry-after"] == str(max(1, math.ceil(until - clock.t)))
    (reason,) = body["reasons"]
    assert reason["field"] == "valid_until_unix_s"
    assert "replayed" in reason["message"] and f"{until:.3f}" in reason["fix"]


@pytest.mark.parametrize("ending", ["completed", "aborted"])
def test_a_mission_whose_map_is_valid_is_not_deleted_until_it_expires(
    zenoh_client, scenario, clock, ending: str
) -> None:
    client, pub = zenoh_client
    mid = submit(client, scenario)["id"]
    started = client.post(f"/missions/{mid}/start", json=FORCE, headers=AUTH).json()
    until = started["publication"]["valid_until_unix_s"]  # as the Distributor signed it
    assert until == started["end_time_unix_s"] + 600.0  # validity_margin_s
    if ending == "aborted":
        clock.t += 4.0
        assert client.post(f"/missions/{mid}/abort", headers=AUTH).status_code == 200
    else:
        clock.t = started["end_time_unix_s"]
    assert client.get(f"/missions/{mid}").json()["state"] == ending
    _refused_delete(client, mid, clock, until)
    clock.t = until - 0.5
    _refused_delete(client, mid, clock, until)  # Retry-After is at least 1 s
    assert pub.served_map(mid) is not None  # still served: nothing was deleted
    assert client.get(f"/missions/{mid}").status_code == 200
    clock.t = until + 0.001
    assert client.delete(f"/missions/{mid}", headers=AUTH).status_code == 204
    assert client.get(f"/missions/{mid}").status_code == 404


def test_a_started_mission_is_409_without_a_deletable_time(
    client: TestClient, scenario: dict[str, Any]
) -> None:
    mid = submit(client, scenario)["id"]
    client.post(f"/missions/{mid}/start", json=FORCE, headers=AUTH)
    r = client.delete(f"/missions/{mid}", headers=AUTH)
    assert r.status_code == 409 and "retry-after" not in r.headers
    assert "deletable_after_unix_s" not in r.json()
    assert "abort it first" in r.json()["reasons"][0]["fix"]
