"""Scenario dictionaries the service tests start from."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def example(name: str) -> dict[str, Any]:
    """A deep copy of ``examples/<name>.json``."""
    return json.loads((EXAMPLES / f"{name}.json").read_text())


def paper() -> dict[str, Any]:
    """The paper's case study with its hand-picked durations."""
    return example("paper_case_study")


def small_2d(**overrides: Any) -> dict[str, Any]:
    """Four agents, one translation, no obstacles."""
    d: dict[str, Any] = {
        "name": "small",
        "dim": 2,
        "agents": {
            "positions": [[-1, -1], [1, -1], [-1, 1], [1, 1]],
            "radius_m": 0.05,
            "mass_kg": 0.5,
        },
        "limits": {"max_force_N": 3.0},
        "start": {"center": [0, 0], "size": [2, 2]},
        "goal": {"center": [5, 0]},
        "route": [{"move_to": [5, 0]}],
    }
    d.update(copy.deepcopy(overrides))
    return d
