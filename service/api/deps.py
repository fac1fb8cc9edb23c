"""Dependencies of the routes, as ``Annotated`` aliases: the store, the clock, the publisher, auth.

Writes always need ``Authorization: Bearer <token>``; reads need it only when the setting
``open_reads`` is false (its default beyond a loopback bind address).  A wrong or missing
token is a 401 with ``WWW-Authenticate: Bearer``.
"""

from __future__ import annotations

import secrets
from collections.abc import Callable
from typing import Annotated, Any, Protocol, TypeVar

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, ValidationError

from service.errors import FleetError, Reason
from service.schemas.plan import PlanDocument
from service.settings import Settings
from service.storage import MissionStore


class Publisher(Protocol):
    """What ``POST /missions/{id}/start``, ``/pause`` and ``/abort`` call, when the app is
    given one."""

    def publish(
        self,
        mission_id: str,
        plan_doc: PlanDocument,
        start_time_unix_s: float,
        *,
        reaction: dict[str, str] | None = None,
    ) -> dict[str, Any]:
        """Publish the plan's map with its absolute start time (Unix s); returns JSON-able
        facts to store with the mission (plan version, validity end, ...).  reaction: the
        mission's reaction policy (``on_violation``, ``on_agent_lost``), applied by its
        checker."""
        ...

    def stop(self, mission_id: str, kind: str) -> dict[str, Any]:
        """Publish a signed stop (kind ``"pause"`` or ``"abort"``) of the mission's map at
        t_h = now + the stop lead; returns JSON-able facts of the stop (``StopOut``: t_h,
        versions, when at rest, the rest pose)."""
        ...


def get_settings(request: Request) -> Settings:
    """The app's settings."""
    return request.app.state.settings


def get_store(request: Request) -> MissionStore:
    """The app's mission store (opened by the app's lifespan)."""
    return request.app.state.store


def get_publisher(request: Request) -> Publisher | None:
    """The app's publisher, or None when the server publishes nothing."""
    return request.app.state.publisher


def get_clock(request: Request) -> Callable[[], float]:
    """The app's clock: returns Unix time, s."""
    return request.app.state.clock


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[MissionStore, Depends(get_store)]
PublisherDep = Annotated[Publisher | None, Depends(get_publisher)]
ClockDep = Annotated[Callable[[], float], Depends(get_clock)]

_bearer = HTTPBearer(auto_error=False, description="The server's token (see `fleet serve`).")


def _unauthorized(message: str) -> HTTPException:
    return HTTPException(401, message, headers={"WWW-Authenticate": "Bearer"})


def _check(request: Request, credentials: HTTPAuthorizationCredentials | None) -> None:
    if credentials is None:
        raise _unauthorized("missing bearer token (send 'Authorization: Bearer <token>')")
    expected: str = request.app.state.token
    if not secrets.compare_digest(credentials.credentials.encode(), expected.encode()):
        raise _unauthorized("wrong bearer token")


def require_write(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """Refuse (401) a write without the right bearer token."""
    _check(request, credentials)


def require_read(request: Request) -> None:
    """Refuse (401) a read without the right bearer token, unless reads are open.

    Not declared as a security scheme in the OpenAPI document, because on a loopback bind
    address (``open_reads`` by default) a read needs no token; the 401 is declared as a
    possible response.
    """
    if request.app.state.settings.open_reads:
        return
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    creds = (
        HTTPAuthorizationCredentials(scheme=scheme, credentials=token.strip())
        if scheme.lower() == "bearer" and token.strip()
        else None
    )
    _check(request, creds)


WriteAuth = Depends(require_write)
"""Add to a write route's ``dependencies``."""
ReadAuth = Depends(require_read)
"""Add to a read route's ``dependencies``."""


async def read_body_limited(request: Request, limit_bytes: int) -> bytes:
    """The request body, refusing (413) one larger than limit_bytes (bytes) without reading it
    all: by its ``Content-Length`` first, then while streaming."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit_bytes:
        raise HTTPException(413, f"body of {declared} bytes exceeds the limit of {limit_bytes}")
    chunks: list[bytes] = []
    size = 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit_bytes:
            raise HTTPException(413, f"body exceeds the limit of {limit_bytes} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


ModelT = TypeVar("ModelT", bound=BaseModel)


def parse_json_model(model: type[ModelT], data: bytes) -> ModelT:
    """Validate a JSON body against a strict model; FleetError (a 422) with one reason per
    failed field (``body.<field>``), or one for bytes that are not JSON at all."""
    try:
        return model.model_validate_json(data)
    except ValidationError as exc:
        reasons = []
        for err in exc.errors():
            loc = ".".join(str(p) for p in ("body", *err["loc"]))
            reasons.append(Reason(loc, str(err["msg"])))
        raise FleetError(reasons) from None
