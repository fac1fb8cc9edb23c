"""The mission server's request and response models, in one place.

Requests are strict (no ``false`` for a number, no ``"1"`` for a float) and refuse unknown keys.
Plans and certificates are typed by :mod:`service.schemas.plan` (the planner's document, stored
and served as written); reports are the checker's JSON documents, passed through as objects.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from firmware_sim.zlink import MAX_START_AHEAD_S
from service.schemas.plan import CertificateDoc, PlanDocument

MissionStateName = Literal["planned", "started", "paused", "completed", "aborted"]
"""A mission's state (see :mod:`service.storage`)."""


class _Strict(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False)


class ReasonOut(_Strict):
    """One failed field or constraint: where, what is wrong, and what would fix it."""

    field: str = Field(description="Dotted path into the request, or a constraint's name.")
    message: str = Field(description="What is wrong.")
    fix: str | None = Field(description="What would fix it, where the server can say.")


class ErrorOut(_Strict):
    """Every error response: a summary and the list of reasons (possibly empty)."""

    detail: str = Field(description="One-line summary.")
    reasons: list[ReasonOut] = Field(description="Each failed field or constraint.")


class StartIn(_Strict):
    """Body of ``POST /missions/{id}/start`` (optional)."""

    start_time_unix_s: Annotated[float, Field(allow_inf_nan=False)] | None = Field(
        None,
        description=(
            "Unix time, s, at which the map's t = 0 falls; at least the server's lead "
            "(setting `start_lead_s`, default 3 s) after now, else 422 with the earliest allowed "
            f"time; at most {MAX_START_AHEAD_S:g} s after now (agents refuse a map starting "
            "further ahead as `too_early`), else 422 with the latest allowed time. Default: now "
            "+ the lead."
        ),
    )
    force: bool = Field(
        False,
        description=(
            "Start even if the readiness check fails (an agent missing, on another mission, "
            "not holding, or out of place). Never overrides the lead."
        ),
    )
    on_violation: Literal["report", "pause", "abort"] = Field(
        "pause",
        description=(
            "What the server's checker does on the mission's first safety violation: report "
            "it only, or publish a certified stop (pause: state paused; abort: aborted)."
        ),
    )
    on_agent_lost: Literal["report", "pause"] = Field(
        "report",
        description=(
            "What the checker does when an agent is lost (silent or vanished): report it only "
            "(the others are unaffected), or pause the fleet."
        ),
    )
    on_leader_lost: Literal["report", "pause", "abort"] = Field(
        "pause",
        description=(
            "Leaders mode: what the checker does when a leader is lost (its followers fly from "
            "its stream): pause the fleet (the remaining leaders fly the certified stop and "
            "the followers with them), abort, or report it only."
        ),
    )


class ResumeIn(_Strict):
    """Body of ``POST /missions/{id}/resume`` (optional)."""

    start_time_unix_s: Annotated[float, Field(allow_inf_nan=False)] | None = Field(
        None,
        description=(
            "Unix time, s, at which the resumed map's t = 0 falls; at least the server's lead "
            "(`start_lead_s`) after now and not before the swarm is at rest, else 422 with the "
            f"earliest allowed time; at most {MAX_START_AHEAD_S:g} s after now (agents refuse a "
            "map starting further ahead), else 422 with the latest allowed time. Default: the "
            "earliest allowed."
        ),
    )
    force: bool = Field(
        False, description="Resume even if the readiness check fails. Never overrides the lead."
    )


class AgentNotReadyOut(_Strict):
    """One agent of the mission that is not ready for the start."""

    agent_id: str = Field(description="The agent's id (``a00``, ``a01``, ... by plan index).")
    problem: Literal["missing", "silent", "other_mission", "not_holding", "out_of_place"] = Field(
        description="What is wrong."
    )
    message: str = Field(description="The same, for people.")
    distance_m: float | None = Field(
        None, description="Distance from its position to its setpoint at t = 0, m (out_of_place)."
    )
    budget_m: float | None = Field(
        None, description="The tracking budget it must be within, m (out_of_place)."
    )


class StartRefusedOut(_Strict):
    """A refused start: the error body, plus the earliest allowed start (422, too soon), the
    latest (422, too far ahead) or the agents that are not ready (409)."""

    detail: str = Field(description="One-line summary.")
    reasons: list[ReasonOut] = Field(description="Each failed field or constraint.")
    earliest_start_unix_s: float | None = Field(
        None, description="422: the earliest start the server accepts now, Unix time, s."
    )
    latest_start_unix_s: float | None = Field(
        None,
        description=(
            f"422: the latest start the server accepts now (now + {MAX_START_AHEAD_S:g} s, the "
            "furthest ahead an agent adopts a map), Unix time, s."
        ),
    )
    not_ready: list[AgentNotReadyOut] | None = Field(
        None,
        description="409: each agent that is missing or out of place (the first 100).",
    )
    not_ready_count: int | None = Field(
        None, description="409: how many agents are not ready in all."
    )


class DeleteRefusedOut(_Strict):
    """A refused delete (409): the error body, plus, for a completed or aborted mission whose
    signed map is still valid, when it may be deleted."""

    detail: str = Field(description="One-line summary.")
    reasons: list[ReasonOut] = Field(description="Each failed field or constraint.")
    deletable_after_unix_s: float | None = Field(
        None,
        description=(
            "A completed or aborted mission: the newest validity end (`valid_until_unix_s`) of "
            "the maps it published, Unix time, s; a delete after it succeeds, and "
            "`Retry-After` gives the wait in whole seconds. Absent for a started or paused "
            "mission (abort it first)."
        ),
    )


class MissionOut(_Strict):
    """A mission's summary (no plan)."""

    id: str = Field(description="The mission's id.")
    name: str = Field(description="The scenario's name.")
    state: MissionStateName = Field(description="Current state.")
    created_unix_s: float = Field(description="Accepted at, Unix time, s.")
    updated_unix_s: float = Field(description="Last state change, Unix time, s.")
    start_time_unix_s: float | None = Field(description="Map t = 0, Unix time, s; None if planned.")
    end_time_unix_s: float | None = Field(description="Start + duration, Unix time, s.")
    duration_s: float = Field(description="Plan duration T, s.")
    n_agents: int = Field(description="Number of agents N.")
    dim: int = Field(description="Spatial dimension, 2 or 3.")
    certificate_ok: bool = Field(description="The certificate's verdict (always true when stored).")
    publication: dict[str, Any] | None = Field(
        description="What the publisher reported at start (plan version, validity), if any."
    )
    has_report: bool = Field(description="Whether GET /missions/{id}/report has a report.")


class RestPoseOut(_Strict):
    """The containment box's pose where the swarm comes to rest."""

    center: list[float] = Field(description="Box center, m, length dim.")
    yaw_rad: float = Field(description="Box yaw, rad.")
    scale: list[float] = Field(description="Box scale per axis (dimensionless), length dim.")


class StopOut(_Strict):
    """A published stop: the signed stop of the held map, flown by every agent from t_h."""

    fleet: str = Field(description="The fleet name.")
    mission_id: str = Field(description="The mission's id.")
    key_expr: str = Field(description="The Zenoh key it was put on (the mission's map key).")
    kind: Literal["pause", "abort"] = Field(description="What was asked.")
    plan_version: int = Field(description="The stop's own plan version.")
    stops_plan_version: int = Field(description="The version of the map it stops.")
    t_h_s: float = Field(description="The common switching time t_h, s of mission time.")
    t_h_unix_s: float = Field(description="The same, Unix time, s.")
    issued_unix_s: float = Field(description="When it was published, Unix time, s.")
    t_rest_s: float = Field(
        description="When the swarm is at rest (plan_stop(map, t_h).t_rest), s of mission time."
    )
    t_rest_unix_s: float = Field(description="The same, Unix time, s.")
    stop_kind: Literal["rest", "brake", "finish"] = Field(
        description=(
            "How it stops: already at rest, brakes along its path, or finishes its current "
            "rest-to-rest phase."
        )
    )
    rest_pose: RestPoseOut = Field(description="The containment box's pose at rest.")
    stop_bytes: int = Field(description="The signed stop's size, bytes.")


class LandingOut(_Strict):
    """An aborted 3-D mission's certified vertical landing, published as its next plan."""

    start_unix_s: float = Field(description="The landing map's t = 0 (the swarm rests), Unix s.")
    duration_s: float | None = Field(None, description="Its duration, s.")
    plan_version: int | None = Field(None, description="Its plan version.")
    landed_pose: RestPoseOut | None = Field(None, description="The box's pose when landed.")
    model_config = ConfigDict(strict=True, extra="allow", allow_inf_nan=False)


class MissionStoppedOut(MissionOut):
    """Answer to pause and abort: the mission's summary and the stop it flies."""

    stop: StopOut | None = Field(
        description="The published stop; null when the server publishes nothing (no Zenoh)."
    )
    landing: LandingOut | None = Field(
        None,
        description=(
            "abort in 3-D: the certified vertical landing flown once the swarm rests (null: "
            "2-D, a pause, no Zenoh, or not certifiable: see `landing_reasons`)."
        ),
    )
    landing_reasons: list[ReasonOut] = Field(
        [], description="Why a 3-D abort does not land (the fleet holds where it rests)."
    )


class MissionCreatedOut(_Strict):
    """Answer to ``POST /missions``: the new mission's id, its plan and its certificate."""

    id: str = Field(description="The mission's id.")
    state: MissionStateName = Field(description="Always ``planned``.")
    plan: PlanDocument = Field(description="The plan document (motion map, agents, ...).")
    certificate: CertificateDoc = Field(description="The plan's safety certificate.")


class MissionPageOut(_Strict):
    """One page of ``GET /missions``, oldest first."""

    items: list[MissionOut] = Field(description="Missions on this page.")
    total: int = Field(description="Missions matching the filter, count.")
    offset: int = Field(description="Index of the first item among all matches.")
    limit: int = Field(description="Page size asked for, count.")
    next_offset: int | None = Field(description="Offset of the next page; null on the last.")


class SamplesOut(_Strict):
    """Sampled trajectories (``format=json``); arrays are nested lists."""

    dt_s: float = Field(description="Sampling step, s.")
    n_agents: int = Field(description="Number of agents N.")
    dim: int = Field(description="Spatial dimension.")
    t: list[float] = Field(description="Sample times since the map's start, s, shape (T,).")
    x: list[list[list[float]]] = Field(description="Positions, m, shape (T, N, dim).")
    v: list[list[list[float]]] = Field(description="Velocities, m/s, shape (T, N, dim).")
    a: list[list[list[float]]] = Field(description="Accelerations, m/s^2, shape (T, N, dim).")


class HealthOut(_Strict):
    """Liveness and the store's state."""

    status: Literal["ok"] = Field(description="Always ``ok`` when the server answers.")
    missions: int = Field(description="Stored missions, count.")
    journal_mode: str = Field(description="SQLite journal mode (``wal``).")


class VersionOut(_Strict):
    """What is running."""

    name: str = Field(description="Distribution name.")
    version: str = Field(description="Package version.")
    api_version: int = Field(description="Version of this HTTP API.")
    max_scenario_bytes: int = Field(description="Largest accepted scenario body, bytes.")


class ObstacleAddedOut(_Strict):
    """Answer to ``POST /missions/{id}/obstacles``: what the fleet does about the obstacle."""

    mission: MissionOut = Field(description="The mission's summary after the decision.")
    obstacle: str = Field(description="The obstacle's name.")
    action: Literal["accepted", "replanned", "stopped", "recorded"] = Field(
        description=(
            "accepted: the rest of the swept path is proven clear of it by the certificate's "
            "margin, nothing changes; replanned: the fleet stops (certified) and flies a new "
            "certified plan around it from rest (`handover_unix_s`); stopped: the fleet stops "
            "and holds (no route, or nothing to publish with; `reasons` says why); recorded: "
            "the mission is paused, the obstacle is kept for its resume."
        )
    )
    assessed_from_s: float = Field(
        description="Mission time, s, from which the rest of the path was checked (now)."
    )
    clearance_m: float | None = Field(
        description=(
            "Proven clearance of the rest of the path to the obstacle beyond the margin (agent "
            "radius + tracking budget), m; negative: it crosses the margin."
        )
    )
    stop: StopOut | None = Field(None, description="The stop published, if any.")
    stop_path_clear: bool | None = Field(
        None,
        description=(
            "Whether the part of the path the stop still flies is clear of the obstacle (false: "
            "it lies within the stopping distance, nothing certified can avoid it)."
        ),
    )
    handover_unix_s: float | None = Field(
        None, description="replanned: the new plan's t = 0 (the swarm is at rest), Unix time, s."
    )
    plan_version: int | None = Field(None, description="replanned: the new map's plan version.")
    plan_duration_s: float | None = Field(None, description="replanned: its duration, s.")
    decided_in_s: float = Field(description="Server time from receipt to the reply, s.")
    reasons: list[ReasonOut] = Field(description="Why the path is not clear, or no route.")


class TimelineEntryOut(BaseModel):
    """One entry of a mission's timeline (fields beyond these depend on ``kind``)."""

    model_config = ConfigDict(extra="allow")

    at_unix_s: float = Field(description="When the server recorded it, Unix time, s.")
    kind: Literal["state", "plan", "stop", "obstacle", "report"] = Field(
        description=(
            "state: a state change (`from`, `to`); plan: a plan version published (`cause`: "
            "start, resume, replan, land; `start_unix_s`, `duration_s`, `plan_version`, "
            "`plan_index` for GET .../plans/{index}); stop: a stop published (the stop's facts: "
            "`action` (pause or abort), `t_h_s`, `t_h_unix_s`, `t_rest_unix_s`, `rest_pose`); "
            "obstacle: a pop-up obstacle (`obstacle`, `action`); report: the final report of an "
            "earlier plan version's checker, once a later version took over (`plan_version`, "
            "`violation_count`, `violations`)."
        )
    )


class TimelineOut(_Strict):
    """``GET /missions/{id}/timeline``: everything that happened to a mission, oldest first."""

    mission_id: str = Field(description="The mission's id.")
    state: MissionStateName = Field(description="Current state.")
    entries: list[TimelineEntryOut] = Field(description="Oldest first.")
