"""End to end against real ``fleet serve`` processes on loopback: durability, auth, concurrency."""

from __future__ import annotations

import io
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.service.api.api_helpers import CASE_STUDY, small_scenario
from tests.service.api.live_server import live_server

pytestmark = pytest.mark.slow


def test_case_study_survives_sigkill(tmp_path: Path) -> None:
    data = tmp_path / "data"
    case = CASE_STUDY.read_bytes()
    with live_server(data) as srv:
        token = (data / "token").read_text().strip()
        assert f"Bearer {token}" in srv.output()  # generated and printed once
        auth = {"Authorization": f"Bearer {token}"}
        assert httpx.post(srv.url + "/missions", content=case).status_code == 401
        r = httpx.post(srv.url + "/missions", content=case, headers=auth, timeout=60)
        assert r.status_code == 201, r.text
        created = r.json()
        mid = created["id"]
        assert created["certificate"]["ok"] is True
        assert created["plan"]["name"] == "paper_case_study"
        plan = httpx.get(f"{srv.url}/missions/{mid}/plan").json()
        assert plan == created["plan"]
        r = httpx.get(f"{srv.url}/missions/{mid}/samples", params={"dt": 0.1, "format": "npz"})
        assert r.status_code == 200
        with np.load(io.BytesIO(r.content)) as npz:
            n = created["plan"]["agents"]["count"]
            assert npz["x"].shape == (len(npz["t"]), n, 2)
            np.testing.assert_allclose(npz["x"][-1].mean(axis=0), [9.0, -4.0], atol=1e-6)
        started = httpx.post(
            f"{srv.url}/missions/{mid}/start", json={"force": True}, headers=auth
        ).json()
        assert started["state"] == "started"
        srv.sigkill()
    with live_server(data) as srv:
        assert "Bearer" not in srv.output()  # the token is printed only when generated
        again = httpx.get(f"{srv.url}/missions/{mid}").json()
        assert again["id"] == mid
        assert again["start_time_unix_s"] == started["start_time_unix_s"]
        assert httpx.get(f"{srv.url}/missions/{mid}/plan").json() == plan
        assert httpx.get(f"{srv.url}/missions/{mid}/certificate").json() == plan["certificate"]


def test_concurrent_submissions_all_kept_through_sigkill(tmp_path: Path) -> None:
    data = tmp_path / "data"
    token = "live-token-0123456789abcdef"
    auth = {"Authorization": f"Bearer {token}"}
    n = 24
    with live_server(data, env={"FLEET_TOKEN": token}) as srv:

        def post(i: int) -> str:
            with httpx.Client(timeout=60) as c:
                r = c.post(srv.url + "/missions", json=small_scenario(f"c{i}"), headers=auth)
                assert r.status_code == 201, r.text
                return r.json()["id"]

        with ThreadPoolExecutor(8) as pool:
            ids = list(pool.map(post, range(n)))
        srv.sigkill()  # at once after the last 201
    assert len(set(ids)) == n
    with live_server(data, "--no-open-reads", env={"FLEET_TOKEN": token}) as srv:
        assert httpx.get(srv.url + "/missions").status_code == 401
        page = httpx.get(srv.url + "/missions", params={"limit": 200}, headers=auth).json()
        assert page["total"] == n
        assert {m["id"] for m in page["items"]} == set(ids)
        assert {m["name"] for m in page["items"]} == {f"c{i}" for i in range(n)}


def test_live_errors_and_wrong_token(tmp_path: Path) -> None:
    token = "live-token-0123456789abcdef"
    with live_server(tmp_path / "data", "--token", token) as srv:
        wrong = {"Authorization": "Bearer not-the-token-0123456789"}
        r = httpx.post(srv.url + "/missions", json=small_scenario(), headers=wrong)
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        auth = {"Authorization": f"Bearer {token}"}
        s = small_scenario()
        s["limits"]["max_forse_N"] = 2.0
        r = httpx.post(srv.url + "/missions", content=json.dumps(s), headers=auth)
        assert r.status_code == 422
        assert any("max_forse_N" in x["field"] for x in r.json()["reasons"])
        r = httpx.post(srv.url + "/missions", content=b"", headers=auth)
        assert r.status_code == 422
        assert httpx.get(srv.url + "/version").json()["api_version"] == 1
        assert httpx.get(srv.url + "/missions/unknown").status_code == 404
