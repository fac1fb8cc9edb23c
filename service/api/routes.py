"""The mission server's routes.  Each validates, calls one planner or store function, and answers.

Errors are raised, not answered here: the store's and the planner's exceptions reach the
handlers in :mod:`service.api.app`, which map them to status codes (404, 409, 422, 503) with the
body ``{"detail": ..., "reasons": [...]}`` (:class:`service.schemas.api.ErrorOut`).
"""

from __future__ import annotations

import io
import math
import threading
import time
from collections.abc import Callable
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, HTTPException, Path, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from firmware_sim.zlink import MAX_START_AHEAD_S
from service.api.deps import (
    ClockDep,
    PublisherDep,
    ReadAuth,
    SettingsDep,
    StoreDep,
    WriteAuth,
    parse_json_model,
    read_body_limited,
)
from service.errors import FleetError, Reason
from service.pipeline import (
    MAX_SCENARIO_BYTES,
    deadline,
    parse_scenario_bytes,
    safe_plan_document,
    sample_plan,
)
from service.schemas.api import (
    DeleteRefusedOut,
    ErrorOut,
    HealthOut,
    MissionCreatedOut,
    MissionOut,
    MissionPageOut,
    MissionStateName,
    MissionStoppedOut,
    ObstacleAddedOut,
    ResumeIn,
    SamplesOut,
    StartIn,
    StartRefusedOut,
    TimelineOut,
    VersionOut,
)
from service.schemas.plan import CertificateDoc, PlanDocument
from service.schemas.scenario import Obstacle
from service.settings import Settings
from service.storage import MapStillValidError, MissionStateError

API_VERSION = 1
"""Version of this HTTP API (``GET /version``)."""

MAX_START_BODY_BYTES = 4096
"""Largest body of ``POST /missions/{id}/start``, bytes."""

MAX_OBSTACLE_BODY_BYTES = 65536
"""Largest body of ``POST /missions/{id}/obstacles`` (one obstacle), bytes."""

MAX_NOT_READY_LISTED = 100
"""Most agents a readiness refusal (409) lists one by one; the rest are counted."""

MAX_PAGE_SIZE = 200
"""Largest ``limit`` of ``GET /missions``, missions."""

NPZ_MEDIA_TYPE = "application/octet-stream"
"""Media type of ``samples?format=npz`` (a numpy ``.npz`` archive)."""

_DESCRIPTIONS = {
    401: "Missing or wrong bearer token.",
    404: "No such mission (or no report yet).",
    408: (
        "The request's headers did not all arrive within `header_timeout_s` (default 10 s) of "
        "the connection's opening or its previous response, or its body within "
        "`body_timeout_s` (default 60 s) of its headers; the connection is then closed."
    ),
    409: "The mission's state does not allow this action.",
    413: (
        f"Body too large (scenario: {MAX_SCENARIO_BYTES} bytes; start and resume: "
        f"{MAX_START_BODY_BYTES} bytes; obstacle: {MAX_OBSTACLE_BODY_BYTES} bytes)."
    ),
    422: (
        "Invalid request: a parameter or body out of its schema or beyond a parse limit (size, "
        "nesting depth, duplicate keys, numbers that are not finite), an invalid scenario or an "
        "unsafe plan; `reasons` lists every failure."
    ),
    503: (
        "Unavailable, retry after `Retry-After` s: the server holds its limit of connections "
        "(`max_connections`; the connection is closed) or handles its limit of requests at once "
        "(`max_requests`), or the store failed (busy, read-only, I/O error; nothing was "
        "written)."
    ),
    507: (
        "The store's disk (or quota) is full: nothing was written; free space in the server's "
        "data directory, then retry."
    ),
}

_MORE_503 = {
    "publisher": " Or the publisher failed (no `Retry-After`); the mission's state is as it was.",
    "samples": (
        " Or the server answers its limit of sample requests at once (`max_sample_requests`)."
    ),
    "healthz": "",
}

SERVER_ERRORS = (408, 503)
"""What any request may be answered by the HTTP layer and the store (:mod:`service.api.app`,
:mod:`service.api.http_server`): a read deadline, a connection or request limit, a store
failure."""

WRITE_ERRORS = (*SERVER_ERRORS, 507)
"""And a write's: the store's disk full."""

_RETRY_AFTER = {
    "Retry-After": {
        "description": "Seconds to wait before retrying (limits and store failures).",
        "schema": {"type": "integer", "minimum": 1},
    }
}


def _errors(*codes: int, also_503: str | None = None) -> dict[Any, Any]:
    """The documented error responses of a route by status code, to merge into ``responses``
    (typed loosely so that ``{200: ...} | _errors(...)`` type-checks whatever the left keys).

    also_503: what else answers 503 on this route (a key of ``_MORE_503``: ``publisher``,
    ``samples``; ``healthz`` is exempt from ``max_requests``)."""
    out: dict[Any, Any] = {}
    for c in codes:
        description = _DESCRIPTIONS[c]
        if c == 503 and also_503 == "healthz":
            description = description.replace(
                " or handles its limit of requests at once (`max_requests`)", ""
            )
        elif c == 503 and also_503 is not None:
            description += _MORE_503[also_503]
        out[c] = {"model": ErrorOut, "description": description}
        if c == 503:
            out[c]["headers"] = _RETRY_AFTER
    return out


def _links_from_id(*operation_ids: str) -> dict[str, Any]:
    """OpenAPI links: the response's ``id`` is the ``mission_id`` of these operations."""
    return {
        op: {"operationId": op, "parameters": {"mission_id": "$response.body#/id"}}
        for op in operation_ids
    }


class PublisherError(FleetError):
    """The publisher raised; mapped to 503."""


class StartTooSoonError(FleetError):
    """A start time earlier than now plus the lead (``start_lead_s``); mapped to 422 with
    ``earliest_start_unix_s`` in the body."""

    def __init__(self, reason: Reason, earliest_start_unix_s: float) -> None:
        super().__init__(reason)
        self.earliest_start_unix_s = float(earliest_start_unix_s)
        """The earliest start the server accepted when it refused, Unix time, s."""

    def extra_body(self) -> dict[str, Any]:
        """What the error body carries besides ``detail`` and ``reasons``."""
        return {"earliest_start_unix_s": self.earliest_start_unix_s}


class StartTooFarError(FleetError):
    """A start time further ahead than agents adopt a map (:data:`MAX_START_AHEAD_S` after
    now, their ``too_early`` refusal); mapped to 422 with ``latest_start_unix_s`` in the body."""

    def __init__(self, reason: Reason, latest_start_unix_s: float) -> None:
        super().__init__(reason)
        self.latest_start_unix_s = float(latest_start_unix_s)
        """The latest start the server accepted when it refused, Unix time, s."""

    def extra_body(self) -> dict[str, Any]:
        """What the error body carries besides ``detail`` and ``reasons``."""
        return {"latest_start_unix_s": self.latest_start_unix_s}


def check_not_too_far(start_unix_s: float, now_unix_s: float, what: str) -> None:
    """Raise :class:`StartTooFarError` when start_unix_s (the map's t = 0, Unix s) lies more
    than :data:`MAX_START_AHEAD_S` after now_unix_s (Unix s): every agent would refuse the map
    as ``too_early`` (:class:`firmware_sim.zlink.MapReceiver`), and the mission would start
    with nobody flying it.  what: ``start`` or ``resume``, for the message."""
    latest = now_unix_s + MAX_START_AHEAD_S
    if start_unix_s > latest:
        raise StartTooFarError(
            Reason(
                "start_time_unix_s",
                f"{start_unix_s:.3f} is {start_unix_s - now_unix_s:.0f} s ahead: agents adopt a "
                f"map at most {MAX_START_AHEAD_S:g} s before its start (they refuse it as "
                f"too_early), so the latest allowed {what} is now ({now_unix_s:.3f}) + "
                f"{MAX_START_AHEAD_S:g} s = {latest:.3f}",
                f"{what} at or before {latest:.3f}, or {what} later (the time is taken as "
                "given, not as an offset)",
            ),
            latest,
        )


class DeleteTooSoonError(MissionStateError):
    """A delete of a mission whose map is still valid (:class:`MapStillValidError`); mapped to
    409 with ``deletable_after_unix_s`` in the body and ``Retry-After``."""

    def __init__(self, exc: MapStillValidError, now_unix_s: float) -> None:
        super().__init__(exc.reasons)
        self.deletable_after_unix_s = exc.deletable_after_unix_s
        """When it may be deleted: once the clock has passed this, Unix time, s."""
        self.retry_after_s = max(1, math.ceil(self.deletable_after_unix_s - now_unix_s))
        """Whole seconds the client is told to wait (``Retry-After``), >= 1."""

    def extra_body(self) -> dict[str, Any]:
        """What the error body carries besides ``detail`` and ``reasons``."""
        return {"deletable_after_unix_s": self.deletable_after_unix_s}


class NotReadyError(MissionStateError):
    """Some agent of the mission is not ready for its start; mapped to 409 with ``not_ready``
    (one entry per agent) in the body."""

    def __init__(
        self, reasons: list[Reason], not_ready: list[dict[str, Any]], count: int = 0
    ) -> None:
        super().__init__(reasons)
        self.not_ready = not_ready
        """Each agent that is not ready (``AgentNotReadyOut``), at most
        :data:`MAX_NOT_READY_LISTED`."""
        self.count = count
        """How many agents are not ready in all."""

    def extra_body(self) -> dict[str, Any]:
        """What the error body carries besides ``detail`` and ``reasons``."""
        return {"not_ready": self.not_ready, "not_ready_count": self.count}


_FORCE_FIX = 'bring the agent up and in place, or send "force": true to start without it'


def check_readiness(publisher: Any, mission_id: str, plan: PlanDocument, fresh_s: float) -> None:
    """Raise :class:`NotReadyError` unless every agent of the mission is ready (alive, with
    fresh telemetry, holding, not on another mission, within its budget of its setpoint at
    t = 0).  Without a publisher that can tell (no Zenoh), readiness is unknown: refused too.

    fresh_s: telemetry older than this (s) does not count.
    """
    readiness = getattr(publisher, "readiness", None)
    if readiness is None:
        raise NotReadyError(
            [
                Reason(
                    "readiness",
                    "this server has no Zenoh session watching the fleet, so the readiness of "
                    "the mission's agents is unknown",
                    'send "force": true to start without the readiness check',
                )
            ],
            [],
        )
    problems = readiness(mission_id, plan, fresh_s=fresh_s)
    if problems:
        listed = problems[:MAX_NOT_READY_LISTED]
        reasons = [Reason(f"agents.{p.agent_id}", p.message, _FORCE_FIX) for p in listed]
        if len(problems) > len(listed):
            reasons.append(
                Reason(
                    "agents",
                    f"{len(problems) - len(listed)} more agents are not ready (of "
                    f"{len(problems)}; the first {len(listed)} are listed)",
                    _FORCE_FIX,
                )
            )
        raise NotReadyError(reasons, [p.to_dict() for p in listed], len(problems))


MissionId = Annotated[str, Path(description="The mission's id.")]

router = APIRouter()


def _plan_bytes(data: bytes, settings: Settings, store: Any = None) -> PlanDocument:
    """Parse (depth, duplicate keys, ...), validate within the server's caps, plan, certify; a
    chained start (``{"from_mission": id}``) resolved from the store."""
    raw = parse_scenario_bytes(data)
    return safe_plan_document(
        raw,
        expired=deadline(settings.route_budget_s),
        caps=settings.scenario_caps(),
        resolve_mission=None if store is None else (lambda mid: mission_end_of(store, mid)),
    )


def mission_end_of(store: Any, mission_id: str) -> Any:
    """Where mission mission_id left the fleet (what ``start.from_mission`` resolves to): a
    completed mission's final pose, a paused one's stop's rest pose, an aborted one's stop (or
    its landing's end).  Raises MissionNotFoundError (a LookupError) or ScenarioError for a
    mission still flying or never flown."""
    from service.errors import ScenarioError
    from service.resume import mission_end

    rec = store.get(mission_id)
    if rec.state in ("planned", "started"):
        raise ScenarioError(
            Reason(
                "start.from_mission",
                f"mission {mission_id} is {rec.state}: the fleet is not at rest where it ends",
                "chain onto a completed or paused mission (wait for it, or pause it first)",
            )
        )
    history = store.history(mission_id)
    last_plan = max((e["seq"] for e in history if e["kind"] == "plan"), default=-1)
    stops = [e for e in history if e["kind"] == "stop" and e["seq"] > last_plan]
    stop = (rec.publication or {}).get("stop")
    t_stop = None
    if rec.state != "completed" and stops:  # held where the stop of its current plan left it
        t_stop = float(stops[-1]["t_h_s"])
    elif rec.state != "completed" and last_plan < 0 and stop is not None:  # an older store
        t_stop = float(stop["t_h_s"])
    return mission_end(store.plan(mission_id).to_json_dict(), t_stop)


@router.post(
    "/missions",
    status_code=201,
    response_model=MissionCreatedOut,
    dependencies=[WriteAuth],
    responses={
        201: {
            "links": _links_from_id(
                "get_mission",
                "get_plan",
                "get_certificate",
                "get_samples",
                "get_report",
                "start_mission",
                "delete_mission",
            )
        }
    }
    | _errors(401, 413, 422, *WRITE_ERRORS),
    summary="Submit a scenario; plan and certify it",
    openapi_extra={
        "requestBody": {
            "required": True,
            "description": (
                f"A scenario JSON object (see `docs/scenario.md`), at most {MAX_SCENARIO_BYTES} "
                "bytes."
            ),
            # The scenario's schema replaces this in service.api.app._openapi_with_scenario.
            "content": {"application/json": {"schema": {"type": "object"}}},
        }
    },
)
async def submit_mission(request: Request, store: StoreDep, settings: SettingsDep) -> Response:
    """Plan and certify the scenario in the body; the mission is committed before the 201."""
    data = await read_body_limited(request, MAX_SCENARIO_BYTES)
    plan = await run_in_threadpool(_plan_bytes, data, settings, store)
    rec = await run_in_threadpool(store.create, plan)
    plan_json = plan.to_json_dict()  # the JSON form, as stored (MissionCreatedOut documents it)
    body = {"id": rec.id, "state": rec.state, "plan": plan_json}
    body["certificate"] = plan_json["certificate"]
    return JSONResponse(body, status_code=201, headers={"Location": f"/missions/{rec.id}"})


@router.get(
    "/missions",
    response_model=MissionPageOut,
    dependencies=[ReadAuth],
    responses=_errors(401, 422, *SERVER_ERRORS),
    summary="List missions, oldest first, one page at a time",
)
def list_missions(
    store: StoreDep,
    offset: Annotated[int, Query(ge=0, le=2**62, description="Skip this many.")] = 0,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE_SIZE, description="Page size.")] = 50,
    state: Annotated[MissionStateName | None, Query(description="Only this state.")] = None,
) -> dict[str, Any]:
    """A page of mission summaries; ``next_offset`` is null on the last page."""
    page = store.list(offset=offset, limit=limit, state=state)
    return {
        "items": [r.to_dict() for r in page.items],
        "total": page.total,
        "offset": page.offset,
        "limit": page.limit,
        "next_offset": page.next_offset,
    }


@router.get(
    "/missions/{mission_id}",
    response_model=MissionOut,
    dependencies=[ReadAuth],
    responses=_errors(401, 404, 422, *SERVER_ERRORS),
    summary="One mission's summary and state",
)
def get_mission(mission_id: MissionId, store: StoreDep) -> dict[str, Any]:
    """The mission's summary (state already accounts for the clock)."""
    return store.get(mission_id).to_dict()


_OBJECT = {"application/json": {"schema": {"type": "object"}}}


@router.get(
    "/missions/{mission_id}/plan",
    response_model=PlanDocument,
    dependencies=[ReadAuth],
    responses={
        200: {"description": "The plan document."},
        **_errors(401, 404, 422, *SERVER_ERRORS),
    },
    summary="The plan document: motion map, agents, certificate",
)
def get_plan(mission_id: MissionId, store: StoreDep) -> Response:
    """The stored plan JSON, byte for byte as stored: a :class:`PlanDocument`'s JSON form,
    written once when the mission was created (its null certificate figures stay null, its
    absent keys absent), so it is not validated and serialized again on each read."""
    return Response(store.plan_json(mission_id), media_type="application/json")


@router.get(
    "/missions/{mission_id}/certificate",
    response_model=CertificateDoc,
    dependencies=[ReadAuth],
    responses={200: {"description": "The certificate."}, **_errors(401, 404, 422, *SERVER_ERRORS)},
    summary="The plan's safety certificate",
)
def get_certificate(mission_id: MissionId, store: StoreDep) -> Response:
    """The stored certificate JSON (a :class:`CertificateDoc`), as stored."""
    return Response(store.certificate_json(mission_id), media_type="application/json")


@router.get(
    "/missions/{mission_id}/report",
    dependencies=[ReadAuth],
    responses={200: {"content": _OBJECT, "description": "The monitoring report."}}
    | _errors(401, 404, 422, *SERVER_ERRORS),
    summary="The telemetry checker's report (404 until one exists)",
)
def get_report(mission_id: MissionId, store: StoreDep) -> dict[str, Any]:
    """The monitoring report stored for this mission."""
    report = store.report(mission_id)
    if report is None:
        raise HTTPException(404, f"mission {mission_id} has no report yet")
    return report


@router.get(
    "/missions/{mission_id}/samples",
    dependencies=[ReadAuth],
    responses={
        200: {
            "description": "Samples: JSON (format=json) or a numpy .npz archive (format=npz).",
            "content": {
                "application/json": {"schema": SamplesOut.model_json_schema()},
                NPZ_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}},
            },
        }
    }
    | _errors(401, 404, 422, *SERVER_ERRORS, also_503="samples"),
    summary="Every agent's position, velocity and acceleration at a fixed step",
)
def get_samples(
    mission_id: MissionId,
    request: Request,
    store: StoreDep,
    settings: SettingsDep,
    dt: Annotated[
        float,
        Query(gt=0.0, le=3600.0, allow_inf_nan=False, description="Sampling step, s."),
    ],
    format: Annotated[str, Query(pattern="^(json|npz)$", description="`json` or `npz`.")] = "json",
) -> Response:
    """Samples t (T,), x, v, a (T, N, dim) from t = 0 to the plan's end.  T x N is bounded by
    the settings ``max_sample_points_json`` / ``max_sample_points_npz``, the answer's size in
    bytes by ``max_sample_bytes`` (422 beyond, checked before the plan is loaded), and the
    requests answered at once by ``max_sample_requests`` (503 with Retry-After beyond)."""
    rec = store.get(mission_id)
    limit = settings.max_sample_points_npz if format == "npz" else settings.max_sample_points_json
    n_times = rec.duration_s / dt + 2.0  # an upper bound on the sample count; may be huge
    n = max(rec.n_agents, 1)
    if n_times * n > limit:
        shortest = rec.duration_s * n / max(limit - 2 * n, 1)
        raise FleetError(
            Reason(
                "dt",
                f"{n_times:.4g} samples x {rec.n_agents} agents exceeds the {format} limit of "
                f"{limit} agent-samples",
                f"use dt >= {shortest:.6g} s" + ("" if format == "npz" else " or format=npz"),
            )
        )
    per_number = SAMPLE_BYTES_PER_NUMBER[format]
    per_time = per_number * (1 + 3 * n * max(rec.dim, 1))  # t, and x, v, a of every agent
    estimate = n_times * per_time + SAMPLE_OVERHEAD_BYTES
    cap = settings.max_sample_bytes
    if estimate > cap:
        fits = math.floor((cap - SAMPLE_OVERHEAD_BYTES) / per_time) - 2  # times that fit
        fix = (
            f"use dt >= {rec.duration_s / fits:.6g} s"
            if fits >= 1
            else "even two times exceed it: fetch the plan (GET .../plan) and sample it locally"
        )
        raise FleetError(
            Reason(
                "dt",
                f"the answer would be about {estimate:.4g} bytes ({n_times:.4g} times x "
                f"{rec.n_agents} agents as {format}), above the limit of {cap} bytes "
                "(setting max_sample_bytes)",
                fix + ("" if format == "npz" else " (format=npz is 3 times smaller)"),
            )
        )
    slots: threading.BoundedSemaphore = request.app.state.sample_slots
    if not slots.acquire(blocking=False):
        raise SamplesBusyError(
            Reason(
                "request",
                f"the server is answering its limit of {settings.max_sample_requests} sample "
                "requests at once (setting max_sample_requests)",
                "retry in a moment",
            )
        )
    try:
        return _samples_response(store, rec, mission_id, dt, format)
    finally:
        slots.release()


SAMPLE_BYTES_PER_NUMBER = {"npz": 8, "json": 26}
"""Bytes one sampled number takes in an answer, at most: float64 in npz; in JSON the longest
repr of a float64 (24 characters) and its separator."""

SAMPLE_OVERHEAD_BYTES = 4096
"""Bytes of an answer besides its numbers (npz headers and zip directory, JSON keys), at most."""


class SamplesBusyError(FleetError):
    """Too many sample requests at once (``max_sample_requests``); mapped to 503 with
    ``Retry-After``."""

    retry_after_s = 1
    """Seconds the client is told to wait (``Retry-After``)."""


def _samples_response(store: Any, rec: Any, mission_id: str, dt: float, format: str) -> Response:
    try:
        arrays = sample_plan(store.plan(mission_id), dt)
    except ValueError as exc:  # PlanFileError is a ValueError too
        if isinstance(exc, FleetError):
            raise
        raise FleetError(Reason("dt", str(exc))) from exc
    if format == "npz":
        buf = io.BytesIO()
        np.savez(buf, allow_pickle=False, **{k: np.asarray(v) for k, v in arrays.items()})
        del arrays
        return Response(
            buf.getbuffer(),  # no copy of the archive
            media_type=NPZ_MEDIA_TYPE,
            headers={"Content-Disposition": f'attachment; filename="{mission_id}.npz"'},
        )
    body = {"dt_s": dt, "n_agents": rec.n_agents, "dim": rec.dim}
    body |= {k: np.asarray(arrays[k]).tolist() for k in ("t", "x", "v", "a")}
    return JSONResponse(body)


def _guarded_publish(
    publisher: Any,
    mission_id: str,
    force: bool,
    settings: Settings,
    reaction: dict[str, str] | None,
    what: str,
) -> Callable[[PlanDocument, float], dict[str, Any] | None]:
    """The store's publish callback of a start or a resume (what): readiness checked while the
    store holds the mission (a refused call leaves it as it was; force skips it), then the map
    published with the reaction policy; None without a publisher."""

    def publish(plan: PlanDocument, start_unix_s: float) -> dict[str, Any] | None:
        if not force:
            check_readiness(publisher, mission_id, plan, settings.readiness_fresh_s)
        if publisher is None:
            return None
        try:
            result = publisher.publish(mission_id, plan, start_unix_s, reaction=reaction)
        except Exception as exc:
            raise PublisherError(
                Reason("publisher", f"publishing failed: {exc}", f"retry the {what}")
            ) from exc
        return dict(result) | {"reaction": reaction}

    return publish


@router.post(
    "/missions/{mission_id}/start",
    response_model=MissionOut,
    dependencies=[WriteAuth],
    responses={200: {"links": _links_from_id("abort_mission", "get_mission")}}
    | _errors(401, 404, 413, *WRITE_ERRORS, also_503="publisher")
    | {
        409: {
            "model": StartRefusedOut,
            "description": (
                "The mission is not planned, or an agent is not ready (`not_ready` names each: "
                'missing, silent, on another mission, not holding, out of place); `"force": '
                "true` skips the readiness check."
            ),
        },
        422: {
            "model": StartRefusedOut,
            "description": (
                "Invalid body, or a start time in the past or sooner than the lead "
                "(`start_lead_s`; `earliest_start_unix_s` is the earliest allowed), or more "
                f"than {MAX_START_AHEAD_S:g} s ahead, beyond which agents refuse the map as "
                "`too_early` (`latest_start_unix_s` is the latest allowed)."
            ),
        },
    },
    summary="Start a planned mission: guarded by the lead and the agents' readiness",
    openapi_extra={
        "requestBody": {
            "required": False,
            "description": (
                "Optional; an empty body starts the map at now + the lead (`start_lead_s`), "
                "with the readiness check."
            ),
            "content": {"application/json": {"schema": StartIn.model_json_schema()}},
        }
    },
)
async def start_mission(
    mission_id: MissionId,
    request: Request,
    store: StoreDep,
    publisher: PublisherDep,
    settings: SettingsDep,
    clock: ClockDep,
) -> dict[str, Any]:
    """planned -> started, with the map's t = 0 at ``start_time_unix_s`` (default now + the
    lead), once every agent is ready (unless ``force``)."""
    data = await read_body_limited(request, MAX_START_BODY_BYTES)
    body = parse_json_model(StartIn, data) if data.strip() else StartIn()
    now = clock()
    lead = settings.start_lead_s
    earliest = now + lead
    start = earliest if body.start_time_unix_s is None else body.start_time_unix_s
    if start < earliest:
        when = "in the past" if start < now else "too soon"
        raise StartTooSoonError(
            Reason(
                "start_time_unix_s",
                f"{start:.3f} is {when}: the earliest allowed start is now ({now:.3f}) + the "
                f"lead of {lead:g} s = {earliest:.3f}",
                f"start at or after {earliest:.3f} (or omit the time to start at now + {lead:g} s)",
            ),
            earliest,
        )
    check_not_too_far(start, now, "start")

    reaction: dict[str, str] = {
        "on_violation": body.on_violation,
        "on_agent_lost": body.on_agent_lost,
        "on_leader_lost": body.on_leader_lost,
    }

    publish = _guarded_publish(publisher, mission_id, body.force, settings, reaction, "start")
    served_map = getattr(publisher, "served_map", None)
    served = None if served_map is None else (lambda: served_map(mission_id))
    rec = await run_in_threadpool(store.start, mission_id, start, publish=publish, served=served)
    return rec.to_dict()


_STOP_DESCRIPTION = (
    "A certified stop: every agent switches at the common mission time t_h (now + the setting "
    "`stop_lead_s`) to `plan_stop(map, t_h)`, slows to rest on its own certified path, and "
    "holds. The reply names t_h, the stop's kind, when the swarm is at rest and its rest pose."
)


def stop_mission(
    store: Any,
    publisher: Any,
    mission_id: str,
    kind: str,
    settings: Settings | None = None,
    clock: Callable[[], float] | None = None,
) -> dict[str, Any]:
    """Publish a signed stop (kind ``"pause"`` or ``"abort"``) of a started (or, for an
    abort, paused) mission and record the new state in one store transaction; a failing
    publish leaves the state as it was (503).  Repeating it on a mission already in that
    state publishes nothing and answers with the stop already published.

    Returns the mission's summary with ``"stop"`` (the publisher's stop facts, or None
    without a publisher).  An abort of a 3-D mission then lands
    (:func:`service.mission_flow.land_after_abort`, with settings and clock):
    ``"landing"`` and ``"landing_reasons"``.
    """

    def publish(plan: PlanDocument) -> dict[str, Any] | None:
        if publisher is None:
            return None
        try:
            return publisher.stop(mission_id, kind)
        except Exception as exc:
            raise PublisherError(
                Reason(
                    "publisher",
                    f"publishing the {kind} failed: {exc}",
                    f"repeat the {kind}; the mission's state is unchanged",
                )
            ) from exc

    served_map = getattr(publisher, "served_map", None)
    served = None if served_map is None else (lambda: served_map(mission_id))
    method = store.pause if kind == "pause" else store.abort
    out = method(mission_id, publish=publish, served=served)
    rec = out[0] if isinstance(out, tuple) else out
    landing: dict[str, Any] | None = None
    why: list[Reason] = []
    if kind == "abort" and settings is not None and clock is not None:
        from service.mission_flow import land_after_abort

        landing, why = land_after_abort(
            store,
            publisher,
            mission_id,
            clock=clock,
            lead_s=settings.stop_lead_s,
            caps=settings.scenario_caps(),
        )
        rec = store.get(mission_id)
    body = rec.to_dict()
    body["stop"] = (rec.publication or {}).get("stop")
    body["landing"] = landing
    body["landing_reasons"] = [{"field": r.field, "message": r.message, "fix": r.fix} for r in why]
    return body


@router.post(
    "/missions/{mission_id}/pause",
    response_model=MissionStoppedOut,
    dependencies=[WriteAuth],
    responses=_errors(401, 404, 409, 422, *WRITE_ERRORS, also_503="publisher"),
    summary="Pause a started mission: a certified stop, then hold",
    description=_STOP_DESCRIPTION + " started -> paused; 409 unless started (or paused).",
)
def pause_mission(
    mission_id: MissionId, store: StoreDep, publisher: PublisherDep
) -> dict[str, Any]:
    """started -> paused: the fleet flies its certified stop from t_h and holds at rest."""
    return stop_mission(store, publisher, mission_id, "pause")


@router.post(
    "/missions/{mission_id}/abort",
    response_model=MissionStoppedOut,
    dependencies=[WriteAuth],
    responses=_errors(401, 404, 409, 422, *WRITE_ERRORS, also_503="publisher"),
    summary="Abort a started or paused mission: a certified stop, then hold",
    description=_STOP_DESCRIPTION
    + " started or paused -> aborted (a paused mission keeps its earlier t_h); 409 unless "
    "started, paused (or aborted). In 3-D the fleet then lands: a certified vertical descent "
    "from the rest pose until its lowest agent is its radius + tracking budget above the floor "
    "(the domain's lower z, else 0), published as the mission's next plan version once the "
    "swarm rests (`landing`); when it cannot be certified the fleet holds (`landing_reasons`).",
)
def abort_mission(
    mission_id: MissionId,
    store: StoreDep,
    publisher: PublisherDep,
    settings: SettingsDep,
    clock: ClockDep,
) -> dict[str, Any]:
    """started or paused -> aborted: the fleet flies its certified stop; in 3-D it then lands
    on a certified vertical descent, in 2-D it holds at rest."""
    return stop_mission(store, publisher, mission_id, "abort", settings, clock)


def _resume_document(
    plan: PlanDocument, t_h_s: float, settings: Settings, obstacles: list[dict[str, Any]]
) -> PlanDocument:
    """The certified rest of a paused mission's plan after its stop at t_h_s (s of mission
    time), from rest, clear of its pop-up obstacles too; a plan already at its goal by then is a
    409 (nothing to resume)."""
    from service.errors import ScenarioError, UnsafePlanError
    from service.pipeline import plan_document_of, unsafe_reasons
    from service.resume import resume_plan

    try:
        p = resume_plan(
            plan.to_json_dict(), t_h_s, caps=settings.scenario_caps(), obstacles=obstacles
        )
    except ScenarioError as exc:
        if [r.field for r in exc.reasons] == ["t_h"]:
            raise MissionStateError(exc.reasons) from None
        raise
    if not p.certificate.ok:
        raise UnsafePlanError(unsafe_reasons(p.certificate))
    return plan_document_of(p)


@router.post(
    "/missions/{mission_id}/resume",
    response_model=MissionOut,
    dependencies=[WriteAuth],
    responses={200: {"links": _links_from_id("pause_mission", "abort_mission", "get_plan")}}
    | _errors(401, 404, 413, *WRITE_ERRORS, also_503="publisher")
    | {
        409: {
            "model": StartRefusedOut,
            "description": (
                "The mission is not paused (or was paused without a publisher, or is at its "
                "goal), or an agent is not ready (`not_ready`)."
            ),
        },
        422: {
            "model": StartRefusedOut,
            "description": (
                "Invalid body, or a start time sooner than the lead or than the swarm's rest "
                f"(`earliest_start_unix_s`), or more than {MAX_START_AHEAD_S:g} s ahead "
                "(`latest_start_unix_s`: agents refuse a map starting further ahead)."
            ),
        },
    },
    summary="Resume a paused mission: the rest of its plan, from rest, certified",
    description=(
        "paused -> started: plans and certifies the rest of the mission from where its stop "
        "left the fleet (`service.resume.resume_plan`) and publishes it as the mission's next "
        "plan version, its t = 0 at least the lead (`start_lead_s`) ahead and not before the "
        "swarm is at rest. The mission's plan (GET .../plan) is the resumed one from then on."
    ),
    openapi_extra={
        "requestBody": {
            "required": False,
            "description": "Optional; an empty body resumes at the earliest allowed time.",
            "content": {"application/json": {"schema": ResumeIn.model_json_schema()}},
        }
    },
)
async def resume_mission(
    mission_id: MissionId,
    request: Request,
    store: StoreDep,
    publisher: PublisherDep,
    settings: SettingsDep,
    clock: ClockDep,
) -> dict[str, Any]:
    """paused -> started with the resumed plan, once every agent is ready (unless ``force``)."""
    data = await read_body_limited(request, MAX_START_BODY_BYTES)
    body = parse_json_model(ResumeIn, data) if data.strip() else ResumeIn()
    rec = store.get(mission_id)
    stop = (rec.publication or {}).get("stop")
    if rec.state != "paused" or stop is None:
        raise MissionStateError(
            Reason(
                "state",
                f"mission {mission_id} is {rec.state}"
                + ("" if rec.state != "paused" else ", with no published stop (no Zenoh)")
                + "; only a mission paused by a published stop can resume",
                f"pause it first (POST /missions/{mission_id}/pause)"
                if rec.state == "started"
                else None,
            )
        )
    t_h = float(stop["t_h_s"])
    reaction = (rec.publication or {}).get("reaction")  # the mission's policy carries over
    plan = await run_in_threadpool(
        _resume_document, store.plan(mission_id), t_h, settings, store.popup_obstacles(mission_id)
    )
    now = clock()
    lead = settings.start_lead_s
    earliest = max(now + lead, float(stop["t_rest_unix_s"]))
    start = earliest if body.start_time_unix_s is None else body.start_time_unix_s
    if start < earliest:
        raise StartTooSoonError(
            Reason(
                "start_time_unix_s",
                f"{start:.3f} is too soon: the earliest allowed resume is {earliest:.3f} (now "
                f"{now:.3f} + the lead of {lead:g} s, and not before the swarm rests at "
                f"{float(stop['t_rest_unix_s']):.3f})",
                f"resume at or after {earliest:.3f} (or omit the time)",
            ),
            earliest,
        )
    check_not_too_far(start, now, "resume")

    publish = _guarded_publish(publisher, mission_id, body.force, settings, reaction, "resume")

    served_map = getattr(publisher, "served_map", None)
    served = None if served_map is None else (lambda: served_map(mission_id))
    rec = await run_in_threadpool(
        store.resume, mission_id, plan, start, t_h_s=t_h, publish=publish, served=served
    )
    return rec.to_dict()


def _popup_obstacle(raw: Any, plan: PlanDocument, earlier: list[dict[str, Any]]) -> dict[str, Any]:
    """The body of ``POST .../obstacles`` checked (the scenario's obstacle schema; a name not
    taken by the scenario's obstacles nor an earlier pop-up); its JSON form."""
    from service.errors import ScenarioError
    from service.scenario import parse_obstacle

    parse_obstacle(raw, plan.dim, "obstacle")
    taken = {ob.name for ob in plan.scenario.obstacles} | {ob["name"] for ob in earlier}
    if raw["name"] in taken:
        raise ScenarioError(
            Reason(
                "obstacle.name",
                f"{raw['name']!r} is taken by an obstacle the mission already has",
                "give the new obstacle a name of its own",
            )
        )
    return {k: raw[k] for k in ("name", "polygon", "z_range") if k in raw}


def _replan_document(
    plan: PlanDocument, t_h_s: float, obstacles: list[dict[str, Any]], settings: Settings
) -> tuple[PlanDocument | None, list[Reason]]:
    """The certified plan around the obstacles from where the stop at t_h_s rests, or None
    with the reasons there is none (no route, not certifiable, the rest pose not clear)."""
    from service.errors import ScenarioError
    from service.pipeline import plan_document_of, unsafe_reasons
    from service.popup import replan_after_stop

    try:
        p = replan_after_stop(
            plan.to_json_dict(),
            t_h_s,
            obstacles,
            caps=settings.scenario_caps(),
            expired=deadline(settings.route_budget_s),
        )
    except ScenarioError as exc:  # NoRouteError included
        return None, list(exc.reasons)
    if not p.certificate.ok:
        return None, unsafe_reasons(p.certificate)
    return plan_document_of(p), []


@router.post(
    "/missions/{mission_id}/obstacles",
    response_model=ObstacleAddedOut,
    dependencies=[WriteAuth],
    responses={200: {"links": _links_from_id("get_timeline", "get_plan", "resume_mission")}}
    | _errors(401, 404, 409, 413, 422, *WRITE_ERRORS, also_503="publisher"),
    summary="Add a pop-up obstacle to a flying mission: fly on, or stop and fly around it",
    description=(
        "The body is one obstacle in the scenario's schema (`name`, `polygon`, in 3-D "
        "`z_range`). If the rest of the swept path, from now, is proven clear of it by the "
        "certificate's margin, nothing changes (`accepted`). Otherwise the fleet flies a "
        "certified stop from t_h (now + `stop_lead_s`), and the route planner plans from the "
        "stop's rest pose to the goal around every obstacle; the certified plan is published as "
        "the mission's next plan version, its t = 0 once the swarm is at rest (`replanned`). "
        "No route: the fleet holds where its stop left it (`stopped`, with the reasons; the "
        "mission is paused). A paused mission keeps the obstacle for its resume (`recorded`). "
        "409 unless started or paused."
    ),
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": Obstacle.model_json_schema()}},
        }
    },
)
async def add_obstacle(
    mission_id: MissionId,
    request: Request,
    store: StoreDep,
    publisher: PublisherDep,
    settings: SettingsDep,
    clock: ClockDep,
) -> dict[str, Any]:
    """started: accepted (clear), replanned or stopped; paused: recorded for the resume."""
    t_received = time.perf_counter()  # the reply's own latency, not mission time
    data = await read_body_limited(request, MAX_OBSTACLE_BODY_BYTES)
    raw = parse_json_model(Obstacle, data).model_dump(exclude_none=True)
    out = await run_in_threadpool(
        decide_obstacle, store, publisher, settings, clock, mission_id, raw
    )
    out["decided_in_s"] = time.perf_counter() - t_received
    return out


def decide_obstacle(
    store: Any,
    publisher: Any,
    settings: Settings,
    clock: Callable[[], float],
    mission_id: str,
    raw: dict[str, Any],
) -> dict[str, Any]:
    """What ``POST /missions/{id}/obstacles`` does (its description): check the rest of the
    path, and if it is not clear, stop, replan from rest and hand over; recorded in the
    mission's history.  Returns the reply without ``decided_in_s``."""
    from service.popup import assess, obstacle_reasons

    rec = store.get(mission_id)
    if rec.state not in ("started", "paused"):
        raise MissionStateError(
            Reason(
                "state",
                f"mission {mission_id} is {rec.state}; obstacles are added to a started or "
                "paused mission (a new scenario takes them in its own list)",
            )
        )
    plan = store.plan(mission_id)
    earlier = store.popup_obstacles(mission_id)
    obstacle = _popup_obstacle(raw, plan, earlier)
    now = clock()
    t_now = now - float(rec.start_unix_s if rec.start_unix_s is not None else now)
    doc = plan.to_json_dict()
    a = assess(doc, [obstacle], t_now)
    out: dict[str, Any] = {
        "obstacle": obstacle["name"],
        "assessed_from_s": t_now,
        "clearance_m": a.min_clearance_m,
        "reasons": obstacle_reasons(a, "the rest of the path"),
        "action": "accepted" if rec.state == "started" else "recorded",
    }
    detail: dict[str, Any] = {
        "obstacle": obstacle,
        "assessed_from_s": t_now,
        "assessed_from_unix_s": now,
    }
    if rec.state == "started" and not a.clear:
        more = _stop_and_replan(
            store, publisher, settings, clock, mission_id, plan, doc, earlier, obstacle
        )
        out["reasons"] += more.pop("reasons")
        out |= more
        detail["t_h_s"] = None if out["stop"] is None else out["stop"]["t_h_s"]
    detail |= {k: out[k] for k in ("action", "clearance_m", "reasons")}
    store.record(mission_id, "obstacle", detail)
    out["mission"] = store.get(mission_id).to_dict()
    return out


def _stop_and_replan(
    store: Any,
    publisher: Any,
    settings: Settings,
    clock: Callable[[], float],
    mission_id: str,
    plan: PlanDocument,
    doc: dict[str, Any],
    earlier: list[dict[str, Any]],
    obstacle: dict[str, Any],
) -> dict[str, Any]:
    """The fleet stops (certified, at t_h = now + the stop lead); the route planner plans
    from the rest pose around every obstacle; a certified plan is handed over once the swarm is
    at rest.  Returns the reply's fields: ``action`` (replanned or stopped), ``stop``,
    ``stop_path_clear``, ``handover_unix_s``, ``plan_version``, ``plan_duration_s`` and the
    ``reasons`` added to the path's."""
    from service.popup import assess, obstacle_reasons, stop_path_end_s
    from service.resume import plan_parts

    reasons: list[dict[str, Any]] = []
    stop = stop_mission(store, publisher, mission_id, "pause").get("stop")
    out: dict[str, Any] = {"action": "stopped", "stop": stop}
    if stop is None:
        reasons.append(
            {
                "field": "publisher",
                "message": "the server publishes nothing (no Zenoh): no plan can be handed "
                "over; the mission is paused",
                "fix": None,
            }
        )
        return out | {"reasons": reasons}
    t_h = float(stop["t_h_s"])
    _, m = plan_parts(doc)
    on_stop = assess(doc, [obstacle], t_h, stop_path_end_s(m, t_h))
    out["stop_path_clear"] = on_stop.clear
    reasons += obstacle_reasons(
        on_stop, "the obstacle lies within the stopping distance: the stop's own path"
    )
    new, why = _replan_document(plan, t_h, [*earlier, obstacle], settings)
    reasons += [{"field": r.field, "message": r.message, "fix": r.fix} for r in why]
    if new is not None:
        handover = max(float(stop["t_rest_unix_s"]), clock() + settings.stop_lead_s)
        reaction = (store.get(mission_id).publication or {}).get("reaction")
        publish = _guarded_publish(publisher, mission_id, True, settings, reaction, "replan")
        served_map = getattr(publisher, "served_map", None)
        resumed = store.resume(
            mission_id,
            new,
            handover,
            t_h_s=t_h,
            publish=publish,
            served=None if served_map is None else (lambda: served_map(mission_id)),
            cause="replan",
            detail={"obstacle": obstacle["name"]},
        )
        out |= {
            "action": "replanned",
            "handover_unix_s": handover,
            "plan_version": (resumed.publication or {}).get("plan_version"),
            "plan_duration_s": new.duration_s,
        }
    return out | {"reasons": reasons}


@router.get(
    "/missions/{mission_id}/timeline",
    response_model=TimelineOut,
    dependencies=[ReadAuth],
    responses=_errors(401, 404, 422, *SERVER_ERRORS),
    summary="What happened to a mission: state changes, plan versions, stops, pop-up obstacles",
)
def get_timeline(mission_id: MissionId, store: StoreDep) -> dict[str, Any]:
    """Everything that happened, in the order it happened (:meth:`MissionStore.timeline`)."""
    rec = store.get(mission_id)
    entries = store.timeline(mission_id)
    return {"mission_id": mission_id, "state": rec.state, "entries": entries}


@router.get(
    "/missions/{mission_id}/plans/{index}",
    response_model=PlanDocument,
    dependencies=[ReadAuth],
    responses=_errors(401, 404, 422, *SERVER_ERRORS),
    summary="One plan version a mission flew (0: the first; see the timeline's plan_index)",
)
def get_plan_version(
    mission_id: MissionId, index: Annotated[int, Path(ge=0, le=10**6)], store: StoreDep
) -> Response:
    """The plan document of version ``index``, as stored."""
    return Response(store.plan_at(mission_id, index), media_type="application/json")


@router.delete(
    "/missions/{mission_id}",
    status_code=204,
    response_class=Response,
    dependencies=[WriteAuth],
    responses=_errors(401, 404, 422, *WRITE_ERRORS)
    | {
        409: {
            "model": DeleteRefusedOut,
            "description": (
                "The mission is started or paused (abort it first), or it is completed or "
                "aborted but a map it published is still valid: until its `valid_until_unix_s` "
                "has passed the server serves its agents the mission's withdraw or stop, which "
                "a delete would drop (a recorded map could then be replayed to a fresh agent). "
                "`deletable_after_unix_s` says when; `Retry-After` the wait in seconds."
            ),
            "headers": {
                "Retry-After": {
                    "description": "Seconds until the mission may be deleted (a valid map).",
                    "schema": {"type": "integer", "minimum": 1},
                }
            },
        }
    },
    summary="Delete a mission that is not started or paused and whose maps have expired",
)
def delete_mission(mission_id: MissionId, store: StoreDep, clock: ClockDep) -> Response:
    """Remove a planned mission, or a completed or aborted one once every map it published has
    expired (409 while started or paused, or while a map is valid: by default until 600 s after
    the plan's end, the signed map's ``validity_margin_s``)."""
    try:
        store.delete(mission_id)
    except MapStillValidError as exc:
        raise DeleteTooSoonError(exc, clock()) from None
    return Response(status_code=204)


@router.get(
    "/healthz",
    response_model=HealthOut,
    responses=_errors(*SERVER_ERRORS, also_503="healthz"),
    summary="Liveness",
)
def healthz(store: StoreDep) -> dict[str, Any]:
    """``ok`` and the store's mission count and journal mode."""
    return {"status": "ok", "missions": store.count(), "journal_mode": store.journal_mode}


@router.get(
    "/version",
    response_model=VersionOut,
    responses=_errors(*SERVER_ERRORS),
    summary="What is running",
)
def version() -> dict[str, Any]:
    """Package and API versions and the scenario size limit."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        ver = dist_version("continuum-fleet")
    except PackageNotFoundError:  # pragma: no cover - running from a bare checkout
        ver = "0+unknown"
    return {
        "name": "continuum-fleet",
        "version": ver,
        "api_version": API_VERSION,
        "max_scenario_bytes": MAX_SCENARIO_BYTES,
    }
