"""Schemathesis 4 against a live ``fleet serve`` on loopback: no 5xx, responses conform to the spec.

Seeded and bounded: ``--max-examples`` per operation (not ``--max-time``, which keeps fuzzing
until the budget is spent), ``--request-timeout`` per request, and a timeout on the run.  The
server is seeded with missions (some started) whose ids schemathesis draws for ``mission_id``
most of the time, so the id-taking operations reach their real logic, not only the 404 path.

One check is excluded, with reason: ``positive_data_acceptance`` expects every schema-valid
scenario to be planned, but a scenario also has rules JSON Schema cannot state (agents inside the
start box, spacing, obstacles, thrust able to hover, exactly one of positions / generate); those
are 422s by design, each with its reasons.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from tests.service.api.api_helpers import small_scenario
from tests.service.api.live_server import live_server

pytestmark = pytest.mark.slow

SEED = 20261213
FORCE = {"force": True}
"""No Zenoh here, so no readiness check can pass: the fuzzed missions start forced."""
MAX_EXAMPLES = 60
"""Per operation; 14 operations and several phases give well over 500 cases."""
MIN_CASES = 500
RUN_TIMEOUT_S = 240.0


def test_schemathesis_fuzz(tmp_path: Path) -> None:
    token = "fuzz-token-0123456789abcdef"
    auth = {"Authorization": f"Bearer {token}"}
    env = {"FLEET_TOKEN": token, "FLEET_MAX_AGENTS": "2000"}
    with live_server(tmp_path / "data", env=env) as srv:
        ids = []
        for i in range(6):
            r = httpx.post(srv.url + "/missions", json=small_scenario(f"f{i}"), headers=auth)
            assert r.status_code == 201, r.text
            ids.append(r.json()["id"])
        for mid in ids[:2]:
            assert (
                httpx.post(f"{srv.url}/missions/{mid}/start", json=FORCE, headers=auth).status_code
                == 200
            )
        config = tmp_path / "schemathesis.toml"
        config.write_text(
            f"[dictionaries.missions]\nvalues = {json.dumps(ids)}\n\n"
            '[parameters]\n"path.mission_id" = { dictionary = "missions", probability = 0.8 }\n'
        )
        report = tmp_path / "report.json"
        cmd = [
            str(Path(sys.executable).parent / "schemathesis"),
            "--config-file",
            str(config),
            "run",
            srv.url + "/openapi.json",
            "--checks",
            "all",
            "--exclude-checks",
            "positive_data_acceptance",
            "--max-examples",
            str(MAX_EXAMPLES),
            "--seed",
            str(SEED),
            "--request-timeout",
            "30",
            "--workers",
            "1",
            "--header",
            f"Authorization: Bearer {token}",
            "--report",
            "json",
            "--report-json-path",
            str(report),
            "--no-color",
        ]
        proc = subprocess.run(
            cmd, capture_output=True, text=True, timeout=RUN_TIMEOUT_S, cwd=tmp_path
        )
        out = proc.stdout + proc.stderr
        assert proc.returncode == 0, out[-8000:]
        assert "Traceback" not in srv.output(), srv.output()[-4000:]
    summary = json.loads(report.read_text())
    assert summary["seed"] == SEED
    assert summary["operations"]["tested"] == summary["operations"]["total"] == 17
    assert summary["operations"]["errored"] == 0
    assert summary["test_cases"]["errored"] == 0
    assert summary["test_cases"]["with_failures"] == 0
    assert summary["test_cases"]["generated"] >= MIN_CASES, out[-3000:]
