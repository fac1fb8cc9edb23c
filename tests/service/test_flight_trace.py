"""service.flight_trace on its own: agent ids to plan indices, and no plotting stack."""

from __future__ import annotations

import subprocess
import sys

import pytest

from service.flight_trace import agent_index_from_id


@pytest.mark.parametrize(
    ("agent_id", "n", "index"),
    [("a07", 16, 7), ("uav15", 16, 15), ("a16", 16, None), ("lead", 16, None), ("a00", 1, 0)],
)
def test_an_agent_id_names_its_plan_index_by_its_trailing_number(agent_id, n, index) -> None:
    assert agent_index_from_id(agent_id, n) == index


def test_reading_telemetry_imports_no_matplotlib() -> None:
    code = "import sys, service.flight_trace\nprint('matplotlib' in sys.modules)\n"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"
