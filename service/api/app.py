"""The mission server's app factory and its error mapping.

:func:`create_app` does no I/O: the store is opened and the token resolved by the app's lifespan
(so ``fleet openapi`` can build the app anywhere).  Every error answer has the body
``{"detail": str, "reasons": [{"field", "message", "fix"}, ...]}``:

===============================  =====
planner / store / request error  code
===============================  =====
ScenarioError, UnsafePlanError   422
PlanFileError, bad parameters    422
MissionNotFoundError             404
MissionStateError                409
the publisher failed             503
the store's disk is full         507
the store failed (busy, I/O...)  503
nested too deep (RecursionError) 422
anything else                    500
===============================  =====
"""

from __future__ import annotations

import errno
import logging
import sqlite3
import threading
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from service.api.deps import Publisher
from service.api.routes import API_VERSION, PublisherError, SamplesBusyError, router
from service.api.viewer import viewer_router
from service.errors import FleetError, PlanFileError, ScenarioError, UnsafePlanError
from service.schemas.scenario import ScenarioModel
from service.settings import Settings, ensure_token
from service.storage import MissionNotFoundError, MissionStateError, MissionStore

log = logging.getLogger("continuum_fleet.api")

_SUMMARIES: list[tuple[type[FleetError], int, str]] = [
    (UnsafePlanError, 422, "the plan is unsafe"),
    (ScenarioError, 422, "the scenario is invalid"),
    (PlanFileError, 422, "the plan cannot be sampled"),
    (MissionNotFoundError, 404, "no such mission"),
    (MissionStateError, 409, "not allowed in the mission's state"),
    (PublisherError, 503, "the publisher failed"),
    (SamplesBusyError, 503, "too many sample requests at once"),
]


def _error(status: int, detail: str, reasons: list[dict[str, Any]], headers=None) -> JSONResponse:
    return JSONResponse({"detail": detail, "reasons": reasons}, status_code=status, headers=headers)


async def _fleet_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, FleetError)
    status, summary = 422, "invalid request"
    for cls, code, text in _SUMMARIES:
        if isinstance(exc, cls):
            status, summary = code, text
            break
    reasons = [r.to_dict() for r in exc.reasons]
    detail = (
        f"{summary}: {exc.reasons[0]}"
        if len(exc.reasons) == 1
        else (f"{summary}: {len(exc.reasons)} reasons")
    )
    retry = getattr(exc, "retry_after_s", None)
    headers = None if retry is None else {"Retry-After": str(retry)}
    body: dict[str, Any] = {"detail": detail, "reasons": reasons}
    extra = getattr(exc, "extra_body", None)
    if extra is not None:  # a refused start's allowed times or agents; a delete's wait
        body |= extra()
    return JSONResponse(body, status_code=status, headers=headers)


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    reasons = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err.get("loc", ()))
        reasons.append({"field": loc or "request", "message": str(err.get("msg")), "fix": None})
    detail = (
        f"invalid request: {reasons[0]['field']}: {reasons[0]['message']}"
        if reasons
        else ("invalid request")
    )
    return _error(422, detail, reasons)


async def _too_deep(request: Request, exc: Exception) -> JSONResponse:
    """A RecursionError anywhere in a request (a parser or validator that recursed into a
    deeply nested body) is the client's input, not the server's fault: 422, never a 500."""
    return _error(
        422,
        "invalid request: nested too deep to process",
        [
            {
                "field": "body",
                "message": "arrays or objects nest too deep to process",
                "fix": "send a flatter document (a scenario nests 5 deep)",
            }
        ],
    )


_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})
_SQLITE_FULL = {"SQLITE_FULL"}
_SQLITE_BUSY = {"SQLITE_BUSY", "SQLITE_LOCKED"}


def storage_error_status(exc: BaseException) -> tuple[int, str, str]:
    """The status, reason and fix of a storage failure (an ``sqlite3.Error`` or an OSError
    from the data directory): 507 when the disk (or a quota) is full, 503 otherwise (busy,
    read-only, I/O error, damaged file: the server cannot store now; retry or repair)."""
    name = str(getattr(exc, "sqlite_errorname", "") or "")
    base = "_".join(name.split("_")[:2])  # SQLITE_IOERR_WRITE -> SQLITE_IOERR
    if base in _SQLITE_FULL or (isinstance(exc, OSError) and exc.errno in _FULL_ERRNOS):
        return (
            507,
            "the store's disk is full",
            "free space in the server's data directory (or raise its quota), then retry",
        )
    if base in _SQLITE_BUSY:
        return 503, "the store is busy", "retry in a moment"
    return (
        503,
        f"the store failed ({name or type(exc).__name__})",
        "check the server's data directory (permissions, disk) and its log, then retry",
    )


async def _storage_error(request: Request, exc: Exception) -> JSONResponse:
    """A storage failure: 507 (disk full) or 503, with the error body; the request's write, if
    any, was rolled back by the store.  The cause is logged, not sent (it may name paths)."""
    status, message, fix = storage_error_status(exc)
    log.error("storage failure on %s %s: %r", request.method, request.url.path, exc)
    headers = {"Retry-After": "5"} if status == 503 else None
    return _error(
        status,
        f"storage failure: {message}",
        [{"field": "store", "message": message, "fix": fix}],
        headers=headers,
    )


async def _internal_error(request: Request, exc: Exception) -> JSONResponse:
    """Anything else unexpected: a 500, still with the error body (the cause is logged)."""
    log.exception("unexpected error on %s %s", request.method, request.url.path)
    return _error(500, "internal server error (logged by the server)", [])


_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")


def _allowed_methods(request: Request) -> str:
    """Every method some route serves at this path: FastAPI makes one route per method, and
    Starlette's own 405 names only the first route's (or none, behind an included router)."""
    allowed = []
    for method in _METHODS:
        scope = {**request.scope, "method": method}
        if any(r.matches(scope)[0] == Match.FULL for r in request.app.router.routes):
            allowed.append(method)
    return ", ".join(allowed)


async def _http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    headers = dict(exc.headers or {})
    if exc.status_code == 405:
        headers["Allow"] = _allowed_methods(request)
    return _error(exc.status_code, str(exc.detail), [], headers=headers or None)


class RequestLimit:
    """ASGI middleware: at most ``limit`` HTTP requests handled at once; one more is answered
    503 with ``Retry-After: 1`` and the API's error body.  ``exempt`` paths (the liveness
    probe) are never refused.  The count lives on the event loop's thread: no lock needed."""

    def __init__(self, app: Any, limit: int, exempt: frozenset[str] = frozenset()) -> None:
        self.app, self.limit, self.exempt = app, int(limit), exempt
        self.in_flight = 0
        """Requests being handled now."""

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http" or scope.get("path") in self.exempt:
            await self.app(scope, receive, send)
            return
        if self.in_flight >= self.limit:
            response = _error(
                503,
                f"the server is handling its limit of {self.limit} requests at once; retry",
                [{"field": "request", "message": "too many requests at once", "fix": "retry"}],
                headers={"Retry-After": "1"},
            )
            await response(scope, receive, send)
            return
        self.in_flight += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self.in_flight -= 1


def _openapi_with_scenario(app: FastAPI) -> dict[str, Any]:
    """FastAPI's document, with ``POST /missions``' body given the scenario's schema.

    The route reads the raw body itself (for the 413 and the planner's own reasons), so FastAPI
    cannot see the model; its JSON schema goes into ``components`` here.
    """
    if app.openapi_schema:
        return app.openapi_schema
    doc = get_openapi(
        title=app.title, version=app.version, description=app.description, routes=app.routes
    )
    scenario = ScenarioModel.model_json_schema(ref_template="#/components/schemas/{model}")
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    schemas.update(scenario.pop("$defs", {}))
    schemas["Scenario"] = scenario
    body = doc["paths"]["/missions"]["post"]["requestBody"]["content"]["application/json"]
    body["schema"] = {"$ref": "#/components/schemas/Scenario"}
    app.openapi_schema = doc
    return doc


def create_app(
    settings: Settings,
    *,
    publisher: Publisher | None = None,
    clock: Callable[[], float] = time.time,
) -> FastAPI:
    """The mission server as an ASGI app.

    settings: validated settings (data directory, token, read access, sample bounds).
    publisher: called on start and resume (``publish``), pause and abort (``stop``); None
        publishes nothing.
    clock: returns the current Unix time, s; drives ``completed`` and default start times.
    The store (``app.state.store``, a :class:`MissionStore`) opens when the app starts.
    """

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.token = ensure_token(settings).token
        app.state.store = MissionStore(settings.db_path, clock=clock)
        resume = getattr(publisher, "resume", None)
        if resume is not None:
            # a restart: serve the started missions' maps (paused/aborted: map and stop) again and
            # resume their checkers from the stored reports
            resume(app.state.store.served_missions())
        try:
            yield
        finally:
            app.state.store.close()

    app = FastAPI(
        title="Continuum Fleet mission server",
        version=str(API_VERSION),
        description=(
            "Plan, certify, store and start swarm missions. Writes need `Authorization: Bearer "
            "<token>`; reads too when they are closed (`--no-open-reads`, the default when the "
            "server binds beyond loopback). Every error has "
            "the body `{detail, reasons: [{field, message, fix}]}`. Besides its own, every route "
            "declares what the server's HTTP layer and store may answer: 408 (a request's "
            "headers or body too slow), 503 with `Retry-After` (the server is at its limit of "
            "connections or requests at once, or the store failed) and, on writes, 507 (the "
            "store's disk is full); any may answer 500 (unexpected, logged). Swagger UI and "
            "ReDoc are off (they load from a public CDN): read this document with any OpenAPI "
            "tool."
        ),
        lifespan=lifespan,
        # FastAPI's /docs and /redoc pages load Swagger UI and ReDoc from a public CDN, which a
        # field laptop may not reach: switched off. The contract is GET /openapi.json (and
        # openapi/openapi.json), readable by any OpenAPI tool offline.
        docs_url=None,
        redoc_url=None,
        generate_unique_id_function=lambda route: route.name,  # operationId = function name
    )
    app.state.settings = settings
    app.state.publisher = publisher
    app.state.clock = clock
    app.state.sample_slots = threading.BoundedSemaphore(settings.max_sample_requests)
    app.include_router(router)
    app.include_router(viewer_router)  # the web viewer at / (not in the OpenAPI document)
    app.openapi = lambda: _openapi_with_scenario(app)  # type: ignore[method-assign]
    app.add_exception_handler(FleetError, _fleet_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(RecursionError, _too_deep)
    app.add_exception_handler(sqlite3.Error, _storage_error)
    app.add_exception_handler(OSError, _storage_error)
    app.add_exception_handler(Exception, _internal_error)
    app.add_middleware(RequestLimit, limit=settings.max_requests, exempt=frozenset({"/healthz"}))
    return app
