"""The mission server's settings: one validated object, read from ``FLEET_*`` variables or flags.

Nothing here runs at import time: :class:`Settings` is built by ``fleet serve`` (environment plus
command-line flags, flags win) or by a test, and handed to :func:`service.api.app.create_app`.

The bearer token for writes comes, in this order, from ``FLEET_TOKEN`` (``--token``), from the
file named by ``FLEET_TOKEN_FILE`` (``--token-file``), or from ``<data dir>/token``; when none of
these exists, :func:`ensure_token` generates a random token, stores it in ``<data dir>/token``
(mode 0600) and says so, so that ``fleet serve`` can print it exactly once.
"""

from __future__ import annotations

import ipaddress
import os
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

if TYPE_CHECKING:
    from service.scenario import ScenarioCaps

TOKEN_FILE_NAME = "token"
"""Name of the generated token's file inside the data directory."""

DB_FILE_NAME = "missions.sqlite3"
"""Name of the SQLite store inside the data directory."""

MIN_TOKEN_CHARS = 16
"""Shortest bearer token accepted, characters (a generated one has 43)."""

_LOOPBACK_HOSTS = frozenset({"127.0.0.1", "::1", "localhost"})


def is_loopback(host: str) -> bool:
    """Whether host (an address or ``localhost``) is a loopback address (127.0.0.0/8, ::1)."""
    host = host.strip().strip("[]")
    if host.lower() in _LOOPBACK_HOSTS:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a name: not known to be loopback
        return False


class Settings(BaseSettings):
    """Everything ``fleet serve`` can be told; each field is ``FLEET_<NAME>`` and ``--<name>``."""

    model_config = SettingsConfigDict(
        env_prefix="FLEET_",
        extra="forbid",
        validate_default=True,
        case_sensitive=False,
    )

    host: str = Field(
        "127.0.0.1",
        description="Address to bind; loopback by default, so nothing is exposed without intent.",
    )
    port: int = Field(8080, ge=1, le=65535, description="TCP port to listen on.")
    data_dir: Path = Field(
        Path("fleet-data"),
        description="Directory for the SQLite store and the generated token (created if missing).",
    )
    token: SecretStr | None = Field(
        None,
        description=(
            "Bearer token that writes (and closed reads) require; at least 16 characters. "
            "If neither this nor a token file is set, one is generated in the data directory."
        ),
    )
    token_file: Path | None = Field(
        None, description="File holding the bearer token (first line; used when no token is set)."
    )
    open_reads: bool = Field(
        True,
        description=(
            "Serve GET requests without a token (writes always need one). When not given: "
            "open if the host is a loopback address, closed otherwise."
        ),
    )
    max_agents: int = Field(
        1_000_000,
        ge=1,
        description="Largest swarm POST /missions plans, agents (listed or generated; 422 beyond).",
    )
    max_route_phases: int = Field(
        200,
        ge=1,
        le=100_000,
        description="Most phases of a hand-made route POST /missions plans (422 beyond).",
    )
    max_obstacles: int = Field(
        100,
        ge=0,
        le=100_000,
        description="Most obstacles of a scenario POST /missions plans (422 beyond).",
    )
    max_polygon_vertices: int = Field(
        256,
        ge=3,
        le=1_000_000,
        description=(
            "Most vertices of one polygon (an obstacle's or the domain's) POST /missions plans "
            "(422 beyond)."
        ),
    )
    route_budget_s: float = Field(
        60.0,
        gt=0.0,
        le=3600.0,
        allow_inf_nan=False,
        description=(
            "Wall-clock budget of the route search of a scenario without a route, s "
            "(as `fleet plan --budget-s`)."
        ),
    )
    max_sample_points_json: int = Field(
        200_000,
        ge=1,
        description=(
            "Largest samples x agents answered by GET .../samples?format=json (422 beyond)."
        ),
    )
    max_sample_points_npz: int = Field(
        5_000_000,
        ge=1,
        description=(
            "Largest samples x agents answered by GET .../samples?format=npz (422 beyond)."
        ),
    )
    max_sample_bytes: int = Field(
        64 * 1024 * 1024,
        ge=1024,
        description=(
            "Largest answer of GET .../samples, bytes, estimated before any work (npz: 8 bytes "
            "a number; json: 26; 422 beyond). The server holds about 2 (npz) to 3 (json) times "
            "this per sample request."
        ),
    )
    max_sample_requests: int = Field(
        2,
        ge=1,
        le=1000,
        description=(
            "Most GET .../samples handled at once; one more is answered 503 with Retry-After, "
            "requests."
        ),
    )
    start_lead_s: float = Field(
        3.0,
        ge=0.0,
        le=3600.0,
        allow_inf_nan=False,
        description=(
            "Shortest lead of a start: POST /missions/{id}/start refuses (422) a start time "
            "earlier than now + this, s; a start without a time starts at now + this."
        ),
    )
    stop_lead_s: float = Field(
        0.3,
        gt=0.0,
        le=60.0,
        allow_inf_nan=False,
        description=(
            "How far ahead of now a pause or abort puts the stop's switching time t_h, s: at "
            "least the fan-out latency of a stop to every agent (its p99) plus a margin."
        ),
    )
    reaction_lead_s: float = Field(
        0.1,
        gt=0.0,
        le=60.0,
        allow_inf_nan=False,
        description=(
            "The same lead for a stop the reaction policy publishes on a violation, s "
            "(shorter: every 10 ms counts there; still above the fan-out p99)."
        ),
    )
    readiness_fresh_s: float = Field(
        1.0,
        gt=0.0,
        le=60.0,
        allow_inf_nan=False,
        description=(
            "An agent counts as present for the start's readiness check only with telemetry "
            "newer than this, s."
        ),
    )
    keep_alive_timeout_s: int = Field(
        5,
        ge=1,
        le=600,
        description=(
            "An idle keep-alive connection is closed after this long without a new request, s "
            "(uvicorn's timeout_keep_alive)."
        ),
    )
    header_timeout_s: float = Field(
        10.0,
        gt=0.0,
        le=600.0,
        allow_inf_nan=False,
        description=(
            "A connection whose request headers are not all in this long after it opened (or "
            "after its previous response) is answered 408 and closed, s."
        ),
    )
    body_timeout_s: float = Field(
        60.0,
        gt=0.0,
        le=3600.0,
        allow_inf_nan=False,
        description=(
            "A request whose body is not all in this long after its headers is answered 408 "
            "and closed, s."
        ),
    )
    max_connections: int = Field(
        256,
        ge=1,
        le=100_000,
        description=(
            "Most client connections open at once; one more is answered 503 and closed "
            "(uvicorn's limit_concurrency), connections. Keep it below the open-files limit."
        ),
    )
    max_requests: int = Field(
        64,
        ge=1,
        le=100_000,
        description=(
            "Most requests handled at once (GET /healthz aside); one more is answered 503 "
            "with Retry-After, requests."
        ),
    )
    log_level: Literal["critical", "error", "warning", "info", "debug"] = Field(
        "info", description="uvicorn's log level."
    )

    @model_validator(mode="before")
    @classmethod
    def _reads_closed_off_loopback(cls, data: object) -> object:
        """open_reads, when not given, follows the bind address: open on loopback only."""
        if isinstance(data, dict):
            given = {str(k).lower(): v for k, v in data.items()}
            if given.get("open_reads") is None:
                host = str(given.get("host") or "127.0.0.1")
                data = {k: v for k, v in data.items() if str(k).lower() != "open_reads"}
                data["open_reads"] = is_loopback(host)
        return data

    @field_validator("host")
    @classmethod
    def _host_not_empty(cls, value: str) -> str:
        if not value.strip():
            raise ValueError("host must not be empty (use 127.0.0.1 for loopback only)")
        return value.strip()

    @field_validator("token")
    @classmethod
    def _token_long_enough(cls, value: SecretStr | None) -> SecretStr | None:
        if value is not None and len(value.get_secret_value().strip()) < MIN_TOKEN_CHARS:
            raise ValueError(
                f"token must have at least {MIN_TOKEN_CHARS} characters "
                "(unset it to have a random one generated)"
            )
        return value

    @model_validator(mode="after")
    def _token_file_exists(self) -> Settings:
        if self.token is None and self.token_file is not None and not self.token_file.is_file():
            raise ValueError(f"token_file {self.token_file} does not exist or is not a file")
        return self

    def scenario_caps(self) -> ScenarioCaps:
        """The largest scenario ``POST /missions`` plans (agents, route, obstacles, vertices)."""
        from service.scenario import ScenarioCaps

        return ScenarioCaps(
            max_agents=self.max_agents,
            max_route_phases=self.max_route_phases,
            max_obstacles=self.max_obstacles,
            max_polygon_vertices=self.max_polygon_vertices,
        )

    @property
    def loopback_only(self) -> bool:
        """Whether the server binds only a loopback address."""
        return is_loopback(self.host)

    @property
    def db_path(self) -> Path:
        """The SQLite store's file."""
        return self.data_dir / DB_FILE_NAME


@dataclass(frozen=True)
class TokenSource:
    """The bearer token in force and where it came from."""

    token: str
    """The token itself."""
    origin: Literal["setting", "token_file", "data_dir", "generated"]
    """Where it was found; ``generated`` means it was created just now."""
    path: Path | None = None
    """The file it was read from or written to, if any."""


def _read_token_file(path: Path) -> str:
    text = path.read_text(encoding="utf-8").strip()
    token = text.splitlines()[0].strip() if text else ""
    if len(token) < MIN_TOKEN_CHARS:
        raise ValueError(
            f"token file {path} holds no token of at least {MIN_TOKEN_CHARS} characters"
        )
    return token


def ensure_token(settings: Settings) -> TokenSource:
    """Resolve the bearer token, generating and storing one in the data directory if needed.

    Creates the data directory if missing.  A generated token is written with mode 0600; later
    calls (and later server runs) find it there with ``origin == "data_dir"``.
    Raises ValueError if a configured token file holds no usable token.
    """
    if settings.token is not None:
        return TokenSource(settings.token.get_secret_value().strip(), "setting")
    if settings.token_file is not None:
        path = settings.token_file
        return TokenSource(_read_token_file(path), "token_file", path)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    path = settings.data_dir / TOKEN_FILE_NAME
    if path.exists():
        return TokenSource(_read_token_file(path), "data_dir", path)
    token = secrets.token_urlsafe(32)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:  # another process generated it a moment ago
        return TokenSource(_read_token_file(path), "data_dir", path)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(token + "\n")
        f.flush()
        os.fsync(f.fileno())
    return TokenSource(token, "generated", path)
