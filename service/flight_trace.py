"""Flown telemetry read onto a plan's clock: :func:`load_telemetry` and its :class:`FlightTrace`.

:func:`load_telemetry` reads any of:

- a list of samples ``{"agent": id, "t_s": seconds since the map's start, "position": [...]}``
  (or an object with such a list under ``"samples"``);
- wire telemetry messages (``{"kind": "telemetry", "agent", "t" (Unix s), "pos", ...}``, see
  :mod:`firmware_sim.wire`), as a list, an object with ``"samples"``, or JSON lines, with the
  mission's start time given (``start_time_unix_s``, or in the object);
- the telemetry checker's report (:meth:`service.checker.TelemetryChecker.report`): its final
  positions (at the map's end) and the violations.

Agents are matched to the plan's agents by an ``index`` field, else by the trailing number of
their id (``a07`` is agent 7), else in order of first appearance.  The parser needs numpy only;
:func:`service.plots.write_telemetry_overlay` draws what it reads.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from service.pipeline import LoadedPlan

__all__ = ["FlightTrace", "TelemetryFormatError", "agent_index_from_id", "load_telemetry"]


class TelemetryFormatError(ValueError):
    """A telemetry file is not in one of the accepted forms; the message says what is wrong."""


@dataclass(frozen=True)
class FlightTrace:
    """Flown telemetry, per agent, on the plan's clock."""

    tracks: dict[int, tuple[np.ndarray, np.ndarray]]
    """Agent index -> (t_s shape (K,) s since the map's start, positions shape (K, dim) m)."""
    violations: list[dict[str, Any]] = field(default_factory=list)
    """Violations (the checker's dicts), when the source had them."""
    lost_agents: list[str] = field(default_factory=list)
    """Agent ids reported lost."""
    final_only: bool = False
    """The source gave final positions only (a checker report)."""


_TRAILING = re.compile(r"(\d+)$")


def agent_index_from_id(agent_id: str, n: int) -> int | None:
    """The plan index an agent id names by its trailing number (``a07`` is agent 7), or None
    when it has none or it is not below n (the plan's agent count)."""
    m = _TRAILING.search(str(agent_id))
    return int(m.group(1)) if m and int(m.group(1)) < n else None


def _index_of(agent: Any, sample: dict[str, Any], order: dict[str, int], n: int) -> int:
    idx = sample.get("index")
    if isinstance(idx, int) and not isinstance(idx, bool) and 0 <= idx < n:
        return idx
    key = str(agent)
    if key in order:
        return order[key]
    named = agent_index_from_id(key, n)
    if named is not None and named not in order.values():
        order[key] = named
    else:
        free = [i for i in range(n) if i not in order.values()]
        if not free:
            raise TelemetryFormatError(f"more agents in the telemetry than the plan's {n}")
        order[key] = free[0]
    return order[key]


def _vec(v: Any, dim: int, what: str) -> list[float]:
    if (
        not isinstance(v, list)
        or len(v) != dim
        or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
    ):
        raise TelemetryFormatError(f"{what}: expected a list of {dim} numbers, got {v!r}")
    return [float(x) for x in v]


def load_telemetry(
    source: Any, lp: LoadedPlan, *, start_time_unix_s: float | None = None
) -> FlightTrace:
    """Read telemetry in any accepted form (module doc) onto the plan's clock.

    source: a path to a JSON (or JSON lines) file, or the decoded JSON value;
    lp: the plan; start_time_unix_s: the map's t = 0 as Unix time, s (for wire messages).
    Raises :class:`TelemetryFormatError` saying what is wrong.
    """
    if isinstance(source, str | Path):
        text = Path(source).read_text(encoding="utf-8")
        try:
            data: Any = json.loads(text)
        except json.JSONDecodeError:
            try:
                data = [json.loads(line) for line in text.splitlines() if line.strip()]
            except json.JSONDecodeError as exc:
                raise TelemetryFormatError(f"{source}: not JSON or JSON lines ({exc})") from None
    else:
        data = source
    dim = lp.scenario.dim
    n = len(lp.reference_positions)
    T = lp.motion_map.duration_s
    if isinstance(data, dict) and "final_positions" in data and "violations" in data:
        order: dict[str, int] = {}
        tracks = {}
        for aid, pos in sorted(data["final_positions"].items()):
            i = _index_of(aid, {}, order, n)
            tracks[i] = (np.array([T]), np.array([_vec(pos, dim, f"final_positions.{aid}")]))
        return FlightTrace(
            tracks,
            list(data.get("violations") or []),
            list(data.get("lost_agents") or []),
            final_only=True,
        )
    if isinstance(data, dict):
        if start_time_unix_s is None and isinstance(data.get("start_time_unix_s"), int | float):
            start_time_unix_s = float(data["start_time_unix_s"])
        samples = data.get("samples")
    else:
        samples = data
    if not isinstance(samples, list):
        raise TelemetryFormatError(
            "expected a list of {agent, t_s, position} samples, an object with 'samples', "
            "wire telemetry messages, or a checker report"
        )
    order = {}
    per: dict[int, list[tuple[float, list[float]]]] = {}
    for k, s in enumerate(samples):
        if not isinstance(s, dict):
            raise TelemetryFormatError(f"samples[{k}]: expected an object")
        if s.get("kind") == "map_rejected":
            continue
        if "t_s" in s:
            agent, t, pos = s.get("agent"), s.get("t_s"), s.get("position")
        elif s.get("kind") == "telemetry":
            if start_time_unix_s is None:
                raise TelemetryFormatError(
                    "wire telemetry has Unix times: give the mission's start time "
                    "(--start-time, or start_time_unix_s in the file)"
                )
            agent, t, pos = s.get("agent"), s.get("t"), s.get("pos")
            if isinstance(t, int | float):
                t = float(t) - start_time_unix_s
        else:
            raise TelemetryFormatError(
                f"samples[{k}]: expected keys agent, t_s and position (or a wire telemetry "
                f"message), got {sorted(s)}"
            )
        if agent is None or not isinstance(t, int | float) or isinstance(t, bool):
            raise TelemetryFormatError(f"samples[{k}]: needs an agent and a numeric time")
        i = _index_of(agent, s, order, n)
        per.setdefault(i, []).append((float(t), _vec(pos, dim, f"samples[{k}].position")))
    if not per:
        raise TelemetryFormatError("the telemetry holds no samples")
    tracks = {}
    for i, rows in per.items():
        rows.sort(key=lambda r: r[0])
        tracks[i] = (np.array([r[0] for r in rows]), np.array([r[1] for r in rows]))
    return FlightTrace(tracks)
