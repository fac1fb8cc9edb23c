"""Every example scenario ships planned, certified and safe."""

from pathlib import Path

import pytest

from service.commands.planning import read_json_file
from service.errors import ScenarioError
from service.pipeline import plan_scenario

EXAMPLES = sorted((Path(__file__).resolve().parents[2] / "examples").glob("*.json"))


def test_there_are_examples() -> None:
    names = {p.stem for p in EXAMPLES}
    assert {"paper_case_study", "paper_case_study_fastest", "quadcopter_gap_3d"} <= names


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.stem)
def test_example_plans_and_certifies(path: Path) -> None:
    p = plan_scenario(read_json_file(path, "scenario", ScenarioError))
    assert p.certificate.ok, [v.message() for v in p.certificate.violations]
