"""service.commands.demo_harness without processes: which identities a run enrolls."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import service.commands.demo_harness as harness
from service.commands.demo_harness import DemoRun

CASE_STUDY = json.loads(
    (Path(__file__).resolve().parents[3] / "examples" / "paper_case_study.json").read_text()
)


def enrolled(run: DemoRun) -> set[str]:
    run.enroll()
    doc = json.loads((run.data_dir / "zenoh" / "enrolled.json").read_text())
    return {i["name"] for i in doc["identities"]}


@pytest.mark.parametrize(
    ("per_process", "solo", "limit", "solos"),
    [
        (8, None, 16, 16),  # a small fleet: every agent on its own too (late joins, kills)
        (8, None, 8, 0),  # a large one: its process groups only
        (8, True, 8, 16),  # asked for
        (1, None, 8, 16),  # one agent per process: those are its groups
    ],
)
def test_a_run_enrolls_its_groups_and_every_agent_alone_only_where_wanted(
    tmp_path, monkeypatch, per_process: int, solo: bool | None, limit: int, solos: int
) -> None:
    """A 10,000-agent demo in 10 processes enrolled 10,012 identities (each a certificate and
    a subject of the router's ACL) where it needs 11."""
    monkeypatch.setattr(harness, "SOLO_IDENTITIES_UP_TO", limit)
    run = DemoRun(CASE_STUDY, tmp_path / "data", per_process=per_process, solo_identities=solo)
    names = enrolled(run)
    groups = {n for n in names if n.startswith("agents-")}
    alone = {n for n in names if n.startswith("agent-")}
    assert "checker" in names
    assert len(alone) == solos
    assert len(groups) == (2 if per_process == 8 else 0)
    if per_process == 8 and not solos:  # a single agent of that run has no identity
        with pytest.raises(harness.DemoError, match="solo_identities=True"):
            run.zenoh_args(["a03"])
