"""Durable mission store: one SQLite file in WAL mode, and the mission state machine.

States and transitions (times are Unix seconds from the injected clock)::

    planned --start--> started --(clock passes start + duration)--> completed
                          |\\--abort--> aborted
                          \\--pause--> paused --abort--> aborted
                                        \\--resume--> started (the rest of the mission)

``completed`` is not an action: a started mission is completed as soon as the clock reaches its
start time plus its plan's duration.  Reads report that state at once (:func:`effective_state`);
the next write settles it into the file.  A paused mission flies its certified stop and then
holds; it is never completed by the clock.  ``delete`` refuses a started or paused mission (it
may be flying, holding in the air or counting down to take-off): abort it first; and a completed
or aborted one until every signed map it published has expired (the server serves its withdraw
or stop until then; deleted, it would serve nothing and a recorded map could be replayed).

Durability: every write is one ``BEGIN IMMEDIATE`` ... ``COMMIT`` with ``synchronous=FULL``, so a
call that returned has reached the file and survives SIGKILL of the process (and power loss, as
far as the disk keeps its promises).  One connection serialised by a lock is shared by the
server's worker threads; SQLite's own locking keeps several processes on one file consistent.

Errors carry :class:`service.errors.Reason` items and no HTTP codes: :class:`MissionNotFoundError`
for an unknown id, :class:`MissionStateError` for a transition the state machine refuses
(:class:`MapStillValidError` a delete before the mission's maps expired), and a
plain :class:`service.errors.FleetError` for a bad argument (a start time already over).
"""

from __future__ import annotations

import contextlib
import json
import math
import sqlite3
import threading
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from service.errors import FleetError, Reason
from service.schemas.plan import PlanDocument, parse_plan_document

MissionState = Literal["planned", "started", "paused", "completed", "aborted"]
"""A mission's state."""

STATES: tuple[MissionState, ...] = ("planned", "started", "paused", "completed", "aborted")
"""Every state, in the order a mission passes through them."""

SCHEMA_VERSION = 3
"""Layout version of the SQLite file (``PRAGMA user_version``); a version 1 file (no
``paused`` state, no stop in ``served``) and a version 2 file (no ``history``) are migrated on
open."""

HistoryKind = Literal["state", "plan", "stop", "obstacle", "report"]
"""What a history entry records: a state change (``state``: ``from``, ``to``; also kept in
``events``), a plan version published (``plan``: the start, a resume, a replan, a landing), a
stop published (``stop``), a pop-up obstacle and what was done about it (``obstacle``), the
final report of a plan version's checker once a later version took over (``report``)."""

MAX_HISTORY_VIOLATIONS = 20
"""Violations a superseded report keeps in the history (its count is kept whole)."""

_SCHEMA = """
CREATE TABLE IF NOT EXISTS missions (
    seq              INTEGER PRIMARY KEY AUTOINCREMENT,
    id               TEXT NOT NULL UNIQUE,
    name             TEXT NOT NULL,
    state            TEXT NOT NULL
                     CHECK (state IN ('planned','started','paused','completed','aborted')),
    created_unix_s   REAL NOT NULL,
    updated_unix_s   REAL NOT NULL,
    start_unix_s     REAL,
    duration_s       REAL NOT NULL,
    n_agents         INTEGER NOT NULL,
    dim              INTEGER NOT NULL,
    certificate_ok   INTEGER NOT NULL,
    plan_json        TEXT NOT NULL,
    certificate_json TEXT NOT NULL,
    publication_json TEXT,
    report_json      TEXT
);
CREATE TABLE IF NOT EXISTS events (
    seq         INTEGER PRIMARY KEY AUTOINCREMENT,
    mission_id  TEXT NOT NULL,
    at_unix_s   REAL NOT NULL,
    from_state  TEXT,
    to_state    TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS events_by_mission ON events (mission_id, seq);
CREATE TABLE IF NOT EXISTS history (
    seq         INTEGER PRIMARY KEY AUTOINCREMENT,
    mission_id  TEXT NOT NULL,
    at_unix_s   REAL NOT NULL,
    kind        TEXT NOT NULL CHECK (kind IN ('state','plan','stop','obstacle','report')),
    detail_json TEXT NOT NULL,
    plan_json   TEXT
);
CREATE INDEX IF NOT EXISTS history_by_mission ON history (mission_id, seq);
CREATE TABLE IF NOT EXISTS served (
    mission_id         TEXT PRIMARY KEY,
    envelope           BLOB NOT NULL,
    plan_version       INTEGER NOT NULL,
    start_unix_s       REAL NOT NULL,
    valid_until_unix_s REAL NOT NULL,
    withdrawn          INTEGER NOT NULL,
    stop_envelope      BLOB,
    stop_t_h_s         REAL
);
"""

_MIGRATE_1_TO_2 = (
    # SQLite cannot alter a CHECK constraint: the missions table is copied into the new layout
    "ALTER TABLE missions RENAME TO missions_v1",
    _SCHEMA.split("CREATE TABLE IF NOT EXISTS events")[0]
    .replace(" IF NOT EXISTS", "")
    .strip()
    .rstrip(";"),
    "INSERT INTO missions SELECT * FROM missions_v1",
    "DROP TABLE missions_v1",
    "ALTER TABLE served ADD COLUMN stop_envelope BLOB",
    "ALTER TABLE served ADD COLUMN stop_t_h_s REAL",
)


_SUMMARY_COLUMNS = (
    "id, name, state, created_unix_s, updated_unix_s, start_unix_s, duration_s, n_agents, dim, "
    "certificate_ok, publication_json, report_json IS NOT NULL"
)


class MissionNotFoundError(FleetError, LookupError):
    """No mission has this id (never existed, or deleted)."""


class MissionStateError(FleetError):
    """The state machine refuses this action in the mission's current state."""


class MapStillValidError(MissionStateError):
    """A completed or aborted mission whose signed map is still valid cannot be deleted yet:
    the server serves its withdraw (or its stop) to every agent that asks until then, and a
    deleted mission is served nothing, so a recording of its map could be replayed to a fresh
    agent and flown."""

    def __init__(self, reason: Reason, deletable_after_unix_s: float) -> None:
        super().__init__(reason)
        self.deletable_after_unix_s = float(deletable_after_unix_s)
        """The newest validity end of the mission's maps, Unix time, s: it may be deleted once
        the clock has passed it."""


@dataclass(frozen=True)
class MissionRecord:
    """One stored mission without its (possibly large) plan document."""

    id: str
    """The mission's id (a UUID4 string)."""
    name: str
    """The scenario's name."""
    state: MissionState
    """State at the time of the read (``completed`` already applied, see module docs)."""
    created_unix_s: float
    """When it was accepted, Unix time, s."""
    updated_unix_s: float
    """When its state last changed, Unix time, s."""
    start_unix_s: float | None
    """Start time of the map (t = 0), Unix time, s; None until started."""
    duration_s: float
    """The plan's duration T, s."""
    n_agents: int
    """Number of agents N."""
    dim: int
    """Spatial dimension, 2 or 3."""
    certificate_ok: bool
    """The stored certificate's verdict."""
    publication: dict[str, Any] | None
    """What the publisher returned when the mission started (version, validity), or None."""
    has_report: bool
    """Whether a monitoring report has been stored."""

    @property
    def end_unix_s(self) -> float | None:
        """Start time plus duration, Unix time, s; None until started."""
        return None if self.start_unix_s is None else self.start_unix_s + self.duration_s

    def to_dict(self) -> dict[str, Any]:
        """JSON form (the API's mission summary)."""
        return {
            "id": self.id,
            "name": self.name,
            "state": self.state,
            "created_unix_s": self.created_unix_s,
            "updated_unix_s": self.updated_unix_s,
            "start_time_unix_s": self.start_unix_s,
            "end_time_unix_s": self.end_unix_s,
            "duration_s": self.duration_s,
            "n_agents": self.n_agents,
            "dim": self.dim,
            "certificate_ok": self.certificate_ok,
            "publication": self.publication,
            "has_report": self.has_report,
        }


@dataclass(frozen=True)
class ServedMap:
    """The signed envelope a mission's agents are served (its map, or its withdraw), and the
    signed stop of that map once it is paused or aborted, kept so that a restarted server
    serves them again."""

    mission_id: str
    """The mission's id."""
    envelope: bytes
    """The signed envelope, as published."""
    plan_version: int
    """Its plan version."""
    start_unix_s: float
    """The map's t = 0 (a withdraw: when it was issued), Unix time, s."""
    valid_until_unix_s: float
    """The map's validity end (a withdraw: when it was issued), Unix time, s."""
    withdrawn: bool
    """True for a withdraw: never its map again."""
    stop_envelope: bytes | None = None
    """The signed stop of the map (a paused or aborted mission), as published; None: none."""
    stop_t_h_s: float | None = None
    """The stop's switching time t_h, s of mission time (since the map's t = 0); None: none."""


@dataclass(frozen=True)
class ServedMission:
    """A mission to serve again on start-up: its record, its envelope and its stored report."""

    record: MissionRecord
    """The mission (state as of now)."""
    served: ServedMap
    """What its agents are served."""
    report: dict[str, Any] | None
    """Its stored report so far (None: none yet)."""
    plan: PlanDocument | None
    """Its plan document (None when it is served a withdraw)."""


@dataclass(frozen=True)
class MissionPage:
    """One page of missions, oldest first."""

    items: list[MissionRecord]
    """The missions on this page."""
    total: int
    """Missions matching the filter, count."""
    offset: int
    """Index of the first item within all matches."""
    limit: int
    """Largest page size asked for, count."""

    @property
    def next_offset(self) -> int | None:
        """Offset of the next page, or None on the last page."""
        nxt = self.offset + len(self.items)
        return nxt if nxt < self.total and self.items else None


def effective_state(
    state: MissionState, start_unix_s: float | None, duration_s: float, now_unix_s: float
) -> MissionState:
    """The state at time now: a started mission whose end has passed is completed.

    start_unix_s: map start time, Unix s (None if never started); duration_s: plan duration, s;
    now_unix_s: the current time, Unix s.
    """
    if state == "started" and start_unix_s is not None and now_unix_s >= start_unix_s + duration_s:
        return "completed"
    return state


def _dumps(obj: Any) -> str:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)


def _plan_duration_s(plan: PlanDocument) -> float:
    """The plan's duration T, s; ValueError when it is not finite and >= 0 (a model copied with
    an update is not validated again)."""
    if not (math.isfinite(plan.duration_s) and plan.duration_s >= 0.0):
        raise ValueError(f"not a plan document: duration_s = {plan.duration_s}")
    return plan.duration_s


def _plan_entry(
    cause: str, plan: PlanDocument, start_unix_s: float, publication: dict[str, Any] | None
) -> dict[str, Any]:
    """The history entry of a plan version: why (cause), its map's t = 0 (Unix s), duration
    (s), its signed version (None without a publisher) and whether it is certified."""
    return {
        "cause": cause,
        "start_unix_s": start_unix_s,
        "duration_s": plan.duration_s,
        "plan_version": None if publication is None else publication.get("plan_version"),
        "valid_until_unix_s": _valid_until_of(publication),
        "certificate_ok": plan.certificate.ok,
    }


def _valid_until_of(publication: Any) -> float | None:
    """The signed map's validity end a publisher's result names (``valid_until_unix_s``,
    Unix time, s), or None (no publisher, or a result without one)."""
    if not isinstance(publication, dict):
        return None
    until = publication.get("valid_until_unix_s")
    if isinstance(until, int | float) and not isinstance(until, bool) and math.isfinite(until):
        return float(until)
    return None


class MissionStore:
    """Missions in one SQLite file; thread-safe; every method commits before it returns.

    clock: returns the current Unix time, s (injected so tests control completion).
    """

    def __init__(self, path: Path, *, clock: Callable[[], float]) -> None:
        self.path = Path(path)
        """The SQLite file."""
        self._clock = clock
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self._conn = sqlite3.connect(
            self.path, check_same_thread=False, isolation_level=None, timeout=30.0
        )
        self._conn.execute("PRAGMA journal_mode=WAL")
        self._conn.execute("PRAGMA synchronous=FULL")
        self._conn.execute("PRAGMA foreign_keys=ON")
        with self._write() as c:
            (version,) = c.execute("PRAGMA user_version").fetchone()
            if version == 1:
                for stmt in _MIGRATE_1_TO_2:
                    c.execute(stmt)
                version = 2
            for stmt in _SCHEMA.strip().split(";"):
                if stmt.strip():
                    c.execute(stmt)
            if version in (0, 2):  # version 2 gains the history table (created just above)
                c.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
                version = SCHEMA_VERSION
            elif version != SCHEMA_VERSION:
                raise RuntimeError(
                    f"{self.path}: store layout version {version}, this server reads "
                    f"{SCHEMA_VERSION}"
                )

    # -- plumbing ---------------------------------------------------------------------------

    def close(self) -> None:
        """Close the connection (the file stays)."""
        with self._lock:
            self._conn.close()

    @property
    def journal_mode(self) -> str:
        """SQLite's journal mode of the open file (``wal``)."""
        with self._lock:
            return str(self._conn.execute("PRAGMA journal_mode").fetchone()[0])

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                yield self._conn
                self._conn.execute("COMMIT")  # a failed commit (disk full) is rolled back too
            except BaseException:
                # SQLite may have rolled back already (SQLITE_FULL, SQLITE_IOERR): a ROLLBACK
                # then fails and would hide the error that matters
                if self._conn.in_transaction:
                    with contextlib.suppress(sqlite3.Error):
                        self._conn.execute("ROLLBACK")
                raise

    def _settle(self, c: sqlite3.Connection, now: float) -> None:
        """Persist ``completed`` for every started mission whose end has passed."""
        rows = c.execute(
            "SELECT id FROM missions WHERE state='started' AND start_unix_s + duration_s <= ?",
            (now,),
        ).fetchall()
        for (mid,) in rows:
            c.execute(
                "UPDATE missions SET state='completed', updated_unix_s=start_unix_s+duration_s "
                "WHERE id=?",
                (mid,),
            )
            c.execute(
                "INSERT INTO events (mission_id, at_unix_s, from_state, to_state) "
                "SELECT id, start_unix_s + duration_s, 'started', 'completed' FROM missions "
                "WHERE id=?",
                (mid,),
            )

    def _record(self, row: tuple[Any, ...], now: float) -> MissionRecord:
        (mid, name, state, created, updated, start, duration, n, dim, ok, pub, has_rep) = row
        eff = effective_state(state, start, duration, now)
        if eff != state:
            updated = start + duration
        return MissionRecord(
            id=mid,
            name=name,
            state=eff,
            created_unix_s=created,
            updated_unix_s=updated,
            start_unix_s=start,
            duration_s=duration,
            n_agents=n,
            dim=dim,
            certificate_ok=bool(ok),
            publication=json.loads(pub) if pub else None,
            has_report=bool(has_rep),
        )

    def _get(self, c: sqlite3.Connection, mission_id: str, now: float) -> MissionRecord:
        row = c.execute(
            f"SELECT {_SUMMARY_COLUMNS} FROM missions WHERE id=?", (mission_id,)
        ).fetchone()
        if row is None:
            raise MissionNotFoundError(
                Reason("mission_id", f"no mission {mission_id!r}", "list them with GET /missions")
            )
        return self._record(row, now)

    def _event(self, c: sqlite3.Connection, mid: str, now: float, frm: str | None, to: str) -> None:
        c.execute(
            "INSERT INTO events (mission_id, at_unix_s, from_state, to_state) VALUES (?,?,?,?)",
            (mid, now, frm, to),
        )
        self._history(c, mid, now, "state", {"from": frm, "to": to})

    def _report_summary(self, c: sqlite3.Connection, mid: str) -> dict[str, Any] | None:
        """The stored report's verdict (violation count, samples, lost agents), or None."""
        (text,) = c.execute("SELECT report_json FROM missions WHERE id=?", (mid,)).fetchone()
        if text is None:
            return None
        rep = json.loads(text)
        return {k: rep.get(k) for k in ("violation_count", "samples_checked", "lost_agents")}

    def _history(
        self,
        c: sqlite3.Connection,
        mid: str,
        now: float,
        kind: HistoryKind,
        detail: dict[str, Any],
        plan: PlanDocument | None = None,
    ) -> None:
        c.execute(
            "INSERT INTO history (mission_id, at_unix_s, kind, detail_json, plan_json) "
            "VALUES (?,?,?,?,?)",
            (mid, now, kind, _dumps(detail), None if plan is None else plan.to_json()),
        )

    # -- writes -----------------------------------------------------------------------------

    def create(self, plan: PlanDocument) -> MissionRecord:
        """Store a certified plan document as a new ``planned`` mission; committed on return.

        plan: the plan document (:mod:`service.schemas.plan`); its JSON form is stored as it is.
        Raises ValueError if its duration is not finite.
        """
        duration_s = _plan_duration_s(plan)
        plan_json = plan.to_json()
        cert_json = plan.certificate.model_dump_json()
        mid = str(uuid.uuid4())
        with self._write() as c:
            now = self._clock()
            c.execute(
                "INSERT INTO missions (id, name, state, created_unix_s, updated_unix_s, "
                "start_unix_s, duration_s, n_agents, dim, certificate_ok, plan_json, "
                "certificate_json) VALUES (?,?,?,?,?,NULL,?,?,?,?,?,?)",
                (
                    mid,
                    plan.name,
                    "planned",
                    now,
                    now,
                    duration_s,
                    plan.agents.count,
                    plan.dim,
                    int(plan.certificate.ok),
                    plan_json,
                    cert_json,
                ),
            )
            self._event(c, mid, now, None, "planned")
            return self._get(c, mid, now)

    def start(
        self,
        mission_id: str,
        start_unix_s: float | None = None,
        *,
        publish: Callable[[PlanDocument, float], dict[str, Any] | None] | None = None,
        served: Callable[[], ServedMap | None] | None = None,
    ) -> MissionRecord:
        """planned -> started, with the map's t = 0 at start_unix_s (Unix s; default now).

        publish: called as ``publish(plan, start_unix_s)`` with the stored plan document
        (validated) while the mission is held; what it returns (JSON-able) is stored as the
        mission's publication (None: none).  If it raises, the mission
        stays planned and the error propagates.
        served: called after publish, in the same transaction; the envelope it returns is
        stored for :meth:`served_missions` (a restarted server serves it again).
        Raises MissionNotFoundError, MissionStateError (not planned), or FleetError (start time
        not finite, or so far in the past that the whole plan would already be over).
        """
        with self._write() as c:
            now = self._clock()
            self._settle(c, now)
            rec = self._get(c, mission_id, now)
            if rec.state != "planned":
                raise MissionStateError(
                    Reason(
                        "state",
                        f"mission {mission_id} is {rec.state}; only a planned mission can start",
                        "submit the scenario again for a new mission",
                    )
                )
            start = now if start_unix_s is None else float(start_unix_s)
            if not math.isfinite(start):
                raise FleetError(Reason("start_time_unix_s", "must be finite"))
            if start + rec.duration_s <= now:
                raise FleetError(
                    Reason(
                        "start_time_unix_s",
                        f"start {start} s plus the plan's {rec.duration_s} s is already past "
                        f"(now {now:.3f} s)",
                        "omit the start time to start now, or give a later one",
                    )
                )
            publication = None
            text = c.execute("SELECT plan_json FROM missions WHERE id=?", (mission_id,)).fetchone()[
                0
            ]
            plan = parse_plan_document(json.loads(text))
            result = None
            if publish is not None:
                result = publish(plan, start)
                publication = None if result is None else _dumps(result)
            served_map = None if served is None else served()
            if served_map is not None:
                self._put_served(c, served_map)
            c.execute(
                "UPDATE missions SET state='started', start_unix_s=?, updated_unix_s=?, "
                "publication_json=? WHERE id=?",
                (start, now, publication, mission_id),
            )
            self._event(c, mission_id, now, "planned", "started")
            self._history(
                c, mission_id, now, "plan", _plan_entry("start", plan, start, result), plan
            )
            return self._get(c, mission_id, now)

    def _stop(
        self,
        mission_id: str,
        to: MissionState,
        allowed: tuple[MissionState, ...],
        publish: Callable[[PlanDocument], dict[str, Any] | None] | None,
        served: Callable[[], ServedMap | None] | None,
    ) -> tuple[MissionRecord, dict[str, Any] | None]:
        with self._write() as c:
            now = self._clock()
            self._settle(c, now)
            rec = self._get(c, mission_id, now)
            if rec.state == to:
                return rec, None
            if rec.state not in allowed:
                action = "pause" if to == "paused" else "abort"
                raise MissionStateError(
                    Reason(
                        "state",
                        f"mission {mission_id} is {rec.state}; only a "
                        f"{' or '.join(allowed)} mission can {action}",
                        (
                            "delete a planned mission instead"
                            if to == "aborted"
                            else "start it first (POST /missions/{id}/start)"
                        )
                        if rec.state == "planned"
                        else None,
                    )
                )
            result = None
            if publish is not None:
                text = c.execute(
                    "SELECT plan_json FROM missions WHERE id=?", (mission_id,)
                ).fetchone()[0]
                result = publish(parse_plan_document(json.loads(text)))
            served_map = None if served is None else served()
            if served_map is not None:
                self._put_served(c, served_map)
            if result is not None:  # the stop's facts, with the publication (GET shows them)
                publication = dict(rec.publication or {})
                publication["stop"] = result
                c.execute(
                    "UPDATE missions SET publication_json=? WHERE id=?",
                    (_dumps(publication), mission_id),
                )
                facts = {k: v for k, v in result.items() if k != "kind"}
                self._history(c, mission_id, now, "stop", facts | {"action": result.get("kind")})
            c.execute(
                f"UPDATE missions SET state='{to}', updated_unix_s=? WHERE id=?",
                (now, mission_id),
            )
            self._event(c, mission_id, now, rec.state, to)
            return self._get(c, mission_id, now), result

    def pause(
        self,
        mission_id: str,
        *,
        publish: Callable[[PlanDocument], dict[str, Any] | None] | None = None,
        served: Callable[[], ServedMap | None] | None = None,
    ) -> tuple[MissionRecord, dict[str, Any] | None]:
        """started -> paused (the fleet flies its certified stop, then holds); an already
        paused mission is returned unchanged with no result (idempotent).

        publish: called as ``publish(plan)`` while the mission is held (it publishes the stop);
        what it returns (JSON-able) is stored as the publication's ``"stop"``; if it raises,
        the mission stays started and the error propagates.
        served: called after publish in the same transaction; what it returns is stored for
        :meth:`served_missions`.
        Returns (the record, what publish returned or None).  Raises MissionNotFoundError, or
        MissionStateError for a mission that is not started.
        """
        return self._stop(mission_id, "paused", ("started",), publish, served)

    def abort(
        self,
        mission_id: str,
        *,
        publish: Callable[[PlanDocument], dict[str, Any] | None] | None = None,
        served: Callable[[], ServedMap | None] | None = None,
    ) -> MissionRecord:
        """started or paused -> aborted; an already aborted mission is returned unchanged
        (idempotent).

        publish, served: as for :meth:`pause` (a failing publish leaves the state as it was).
        Raises MissionNotFoundError, or MissionStateError for a planned or completed mission.
        """
        return self._stop(mission_id, "aborted", ("started", "paused"), publish, served)[0]

    def resume(
        self,
        mission_id: str,
        plan: PlanDocument,
        start_unix_s: float,
        *,
        t_h_s: float,
        publish: Callable[[PlanDocument, float], dict[str, Any] | None] | None = None,
        served: Callable[[], ServedMap | None] | None = None,
        cause: str = "resume",
        detail: dict[str, Any] | None = None,
    ) -> MissionRecord:
        """paused -> started again with the resumed plan (the rest of the mission from where
        its stop left the fleet), its map's t = 0 at start_unix_s (Unix s).

        plan: the resumed plan document (certified), stored in place of the paused one (the
        publication keeps the stop it resumed after, ``"resumed_after"``, and the summary of the
        report up to then, ``"report_before_resume"``; the report starts anew); t_h_s: the stop's
        t_h (s of mission time) it was planned from: a mission whose stop is not that one any
        more is refused.  publish: called as ``publish(plan, start_unix_s)`` while the mission
        is held; if it raises, the mission stays paused.  served: as for :meth:`start`.
        cause: why the plan changes, for the history (``"resume"``; ``"replan"`` after a pop-up
        obstacle); detail: more facts for its history entry (JSON-able).
        Raises MissionNotFoundError, MissionStateError (not paused, or another stop), or
        ValueError for a plan whose duration is not finite.
        """
        duration_s = _plan_duration_s(plan)
        with self._write() as c:
            now = self._clock()
            self._settle(c, now)
            rec = self._get(c, mission_id, now)
            if rec.state != "paused":
                raise MissionStateError(
                    Reason(
                        "state",
                        f"mission {mission_id} is {rec.state}; only a paused mission can resume",
                        f"pause it first (POST /missions/{mission_id}/pause)"
                        if rec.state == "started"
                        else None,
                    )
                )
            stop = (rec.publication or {}).get("stop")
            if stop is None or stop.get("t_h_s") != t_h_s:
                raise MissionStateError(
                    Reason(
                        "stop",
                        f"mission {mission_id}'s stop is not the one (t_h = {t_h_s!r} s) its "
                        "resume was planned from",
                        "repeat the resume",
                    )
                )
            result = None if publish is None else publish(plan, float(start_unix_s))
            publication = dict(result or {})
            publication["resumed_after"] = stop
            before = self._report_summary(c, mission_id)
            if before is not None:  # the flight up to the stop: its verdict stays on record
                publication["report_before_resume"] = before
            served_map = None if served is None else served()
            if served_map is not None:
                self._put_served(c, served_map)
            c.execute(
                "UPDATE missions SET state='started', start_unix_s=?, updated_unix_s=?, "
                "duration_s=?, plan_json=?, certificate_json=?, publication_json=?, "
                "report_json=NULL WHERE id=?",
                (
                    float(start_unix_s),
                    now,
                    duration_s,
                    plan.to_json(),
                    plan.certificate.model_dump_json(),
                    _dumps(publication),
                    mission_id,
                ),
            )
            self._event(c, mission_id, now, "paused", "started")
            entry = _plan_entry(cause, plan, float(start_unix_s), result) | {"t_h_s": t_h_s}
            self._history(c, mission_id, now, "plan", entry | dict(detail or {}), plan)
            return self._get(c, mission_id, now)

    def land(
        self,
        mission_id: str,
        plan: PlanDocument,
        start_unix_s: float,
        *,
        publish: Callable[[PlanDocument, float], dict[str, Any] | None] | None = None,
        served: Callable[[], ServedMap | None] | None = None,
    ) -> MissionRecord:
        """An aborted 3-D mission's certified landing (:func:`service.landing.landing_plan`):
        its plan becomes the landing, its map's t = 0 at start_unix_s (Unix s, once the swarm
        rests); the state stays ``aborted``.  The publication keeps the abort's stop and gains
        ``"landing"`` (what publish returned) and ``"report_before_landing"``.

        publish, served: as for :meth:`resume`.  Raises MissionNotFoundError, MissionStateError
        (not aborted, or landed already), or ValueError for a plan whose duration is not finite.
        """
        _plan_duration_s(plan)
        with self._write() as c:
            now = self._clock()
            rec = self._get(c, mission_id, now)
            pub = dict(rec.publication or {})
            if rec.state != "aborted" or "landing" in pub:
                raise MissionStateError(
                    Reason(
                        "state",
                        f"mission {mission_id} is {rec.state}"
                        + (", landed already" if "landing" in pub else "")
                        + "; only an aborted mission lands, once",
                    )
                )
            result = None if publish is None else publish(plan, float(start_unix_s))
            pub["landing"] = dict(result or {}) | {"start_unix_s": float(start_unix_s)}
            before = self._report_summary(c, mission_id)
            if before is not None:  # the flight up to the abort's rest stays on record
                pub["report_before_landing"] = before
            served_map = None if served is None else served()
            if served_map is not None:
                self._put_served(c, served_map)
            c.execute(
                "UPDATE missions SET updated_unix_s=?, plan_json=?, certificate_json=?, "
                "publication_json=?, report_json=NULL WHERE id=?",
                (
                    now,
                    plan.to_json(),
                    plan.certificate.model_dump_json(),
                    _dumps(pub),
                    mission_id,
                ),
            )
            entry = _plan_entry("land", plan, float(start_unix_s), result)
            self._history(c, mission_id, now, "plan", entry, plan)
            return self._get(c, mission_id, now)

    def _maps_valid_until(self, c: sqlite3.Connection, rec: MissionRecord) -> float | None:
        """The newest validity end of any map the mission published, Unix time, s (every plan
        version in its history, its publication and landing, the envelope it is served); None
        when it never published one (no publisher)."""
        untils: list[float | None] = []
        for (text,) in c.execute(
            "SELECT detail_json FROM history WHERE mission_id=? AND kind='plan'", (rec.id,)
        ):
            untils.append(_valid_until_of(json.loads(text)))
        pub = rec.publication or {}
        untils += [_valid_until_of(pub), _valid_until_of(pub.get("landing"))]
        row = c.execute(
            "SELECT valid_until_unix_s, withdrawn FROM served WHERE mission_id=?", (rec.id,)
        ).fetchone()
        if row is not None and not row[1]:  # a withdraw's validity is its issue time
            untils.append(float(row[0]))
        found = [u for u in untils if u is not None]
        return max(found) if found else None

    def delete(self, mission_id: str) -> None:
        """Remove a mission that is not started or paused (planned, completed or aborted), once
        every map it published has expired.

        Raises MissionNotFoundError; MissionStateError while it is started (flying or about to
        take off) or paused (holding where its stop left it); :class:`MapStillValidError`
        while a map it published is still valid (until the clock passes its
        ``valid_until_unix_s``, by default 600 s after the plan's end): until then the server
        serves agents its withdraw or stop, which a deleted mission would lose.
        """
        with self._write() as c:
            now = self._clock()
            self._settle(c, now)
            rec = self._get(c, mission_id, now)
            if rec.state in ("started", "paused"):
                raise MissionStateError(
                    Reason(
                        "state",
                        f"mission {mission_id} is {rec.state} (flying, holding or about to); "
                        "refusing to delete it",
                        f"abort it first (POST /missions/{mission_id}/abort)",
                    )
                )
            until = self._maps_valid_until(c, rec)
            if until is not None and now <= until:
                raise MapStillValidError(
                    Reason(
                        "valid_until_unix_s",
                        f"mission {mission_id} is {rec.state} but its signed map is valid until "
                        f"{until:.3f} ({until - now:.0f} s from now); until then the server "
                        "serves its agents the mission's withdraw or stop, and a deleted "
                        "mission's recorded map could be replayed to a fresh agent",
                        f"delete it after {until:.3f}",
                    ),
                    until,
                )
            c.execute("DELETE FROM missions WHERE id=?", (mission_id,))
            c.execute("DELETE FROM events WHERE mission_id=?", (mission_id,))
            c.execute("DELETE FROM history WHERE mission_id=?", (mission_id,))
            c.execute("DELETE FROM served WHERE mission_id=?", (mission_id,))

    def _put_served(self, c: sqlite3.Connection, m: ServedMap) -> None:
        c.execute(
            "INSERT OR REPLACE INTO served (mission_id, envelope, plan_version, start_unix_s, "
            "valid_until_unix_s, withdrawn, stop_envelope, stop_t_h_s) VALUES (?,?,?,?,?,?,?,?)",
            (
                m.mission_id,
                bytes(m.envelope),
                int(m.plan_version),
                float(m.start_unix_s),
                float(m.valid_until_unix_s),
                int(m.withdrawn),
                None if m.stop_envelope is None else bytes(m.stop_envelope),
                None if m.stop_t_h_s is None else float(m.stop_t_h_s),
            ),
        )

    def save_served(self, served: ServedMap) -> None:
        """Store (or replace) the envelope a mission's agents are served; raises
        MissionNotFoundError."""
        with self._write() as c:
            now = self._clock()
            self._get(c, served.mission_id, now)
            self._put_served(c, served)

    def served_missions(self) -> list[ServedMission]:
        """The missions a restarted server takes up again, oldest first: every started one
        (its map is served again and its checker resumed), every paused or aborted one (its
        map and its stop are served again; an aborted one from an earlier server, its
        withdraw) and every completed one (nothing is served; a report left unfinished is
        finished)."""
        with self._lock:
            now = self._clock()
            rows = self._conn.execute(
                "SELECT s.mission_id, s.envelope, s.plan_version, s.start_unix_s, "
                "s.valid_until_unix_s, s.withdrawn, s.stop_envelope, s.stop_t_h_s, m.report_json "
                "FROM served s JOIN missions m ON m.id = s.mission_id ORDER BY m.seq"
            ).fetchall()
            out = []
            for mid, env, version, start, until, withdrawn, stop_env, t_h, rep in rows:
                rec = self._get(self._conn, mid, now)
                if rec.state == "planned":
                    continue
                served = ServedMap(
                    mid,
                    bytes(env),
                    int(version),
                    start,
                    until,
                    bool(withdrawn),
                    None if stop_env is None else bytes(stop_env),
                    t_h,
                )
                if rec.state != "aborted" and served.withdrawn:
                    continue  # not possible through the API: a withdraw belongs to an abort
                plan = None
                if not served.withdrawn:
                    text = self._conn.execute(
                        "SELECT plan_json FROM missions WHERE id=?", (mid,)
                    ).fetchone()[0]
                    plan = parse_plan_document(json.loads(text))
                report = None if rep is None else json.loads(rep)
                out.append(ServedMission(rec, served, report, plan))
        return out

    def record(self, mission_id: str, kind: HistoryKind, detail: dict[str, Any]) -> None:
        """Add an entry to a mission's history (a pop-up obstacle and what was done about it);
        raises MissionNotFoundError."""
        with self._write() as c:
            now = self._clock()
            self._get(c, mission_id, now)
            self._history(c, mission_id, now, kind, dict(detail))

    def history(self, mission_id: str) -> list[dict[str, Any]]:
        """A mission's history, oldest first: ``{"seq", "at_unix_s", "kind", ...detail}``, the
        plan versions with ``"plan_index"`` (0 for the first, see :meth:`plan_at`), a stop's
        ``"action"`` (pause or abort) with the stop's facts; raises MissionNotFoundError."""
        self.get(mission_id)
        with self._lock:
            rows = self._conn.execute(
                "SELECT seq, at_unix_s, kind, detail_json FROM history WHERE mission_id=? "
                "ORDER BY seq",
                (mission_id,),
            ).fetchall()
        out = []
        plans = 0
        for seq, at, kind, detail in rows:
            entry = json.loads(detail) | {"seq": seq, "at_unix_s": at, "kind": kind}
            if kind == "plan":
                entry["plan_index"] = plans
                plans += 1
            out.append(entry)
        return out

    def plan_at(self, mission_id: str, index: int) -> str:
        """The JSON text of a mission's plan version ``index`` (0: the first flown); raises
        MissionNotFoundError (also for an index it does not have)."""
        self.get(mission_id)
        with self._lock:
            row = self._conn.execute(
                "SELECT plan_json FROM history WHERE mission_id=? AND kind='plan' "
                "ORDER BY seq LIMIT 1 OFFSET ?",
                (mission_id, max(int(index), 0)),
            ).fetchone()
        if row is None or index < 0:
            raise MissionNotFoundError(
                Reason(
                    "index",
                    f"mission {mission_id} has no plan version {index}",
                    f"list them with GET /missions/{mission_id}/timeline",
                )
            )
        return str(row[0])

    def timeline(self, mission_id: str) -> list[dict[str, Any]]:
        """Everything that happened to a mission, in the order it happened: its history
        (:meth:`history`, without ``seq``), a completion the clock made (not written until the
        next write) at its end; a mission from an older store (no history) gets its state
        changes from ``events``.  Raises MissionNotFoundError."""
        entries = [{k: v for k, v in e.items() if k != "seq"} for e in self.history(mission_id)]
        states = [e for e in entries if e["kind"] == "state"]
        events = self.events(mission_id)
        if not states:  # an older store's mission
            entries = [
                {"at_unix_s": e["at_unix_s"], "kind": "state", "from": e["from"], "to": e["to"]}
                for e in events
            ] + entries
        elif events and events[-1]["to"] == "completed" and states[-1]["to"] != "completed":
            last = events[-1]
            entries.append(
                {
                    "at_unix_s": last["at_unix_s"],
                    "kind": "state",
                    "from": last["from"],
                    "to": "completed",
                }
            )
        return entries

    def popup_obstacles(self, mission_id: str) -> list[dict[str, Any]]:
        """The pop-up obstacles added to a mission (scenario form), oldest first; raises
        MissionNotFoundError."""
        return [e["obstacle"] for e in self.history(mission_id) if e["kind"] == "obstacle"]

    def save_report(self, mission_id: str, report: dict[str, Any]) -> None:
        """Store (or replace) the monitoring report of a mission; raises MissionNotFoundError.

        A report marked ``"superseded"`` (the checker of an earlier plan version, finished
        after a later version took over) goes into the history instead (kind ``report``: its
        plan version, counts and first violations), so it never replaces the current one.
        """
        if report.get("superseded"):
            violations = list(report.get("violations") or [])
            self.record(
                mission_id,
                "report",
                {
                    "plan_version": report.get("plan_version"),
                    "violation_count": len(violations),
                    "violations": violations[:MAX_HISTORY_VIOLATIONS],
                    "samples_checked": report.get("samples_checked"),
                    "lost_agents": report.get("lost_agents"),
                },
            )
            return
        text = _dumps(report)
        with self._write() as c:
            cur = c.execute("UPDATE missions SET report_json=? WHERE id=?", (text, mission_id))
            if cur.rowcount == 0:
                raise MissionNotFoundError(Reason("mission_id", f"no mission {mission_id!r}"))

    # -- reads ------------------------------------------------------------------------------

    def get(self, mission_id: str) -> MissionRecord:
        """The mission's summary; raises MissionNotFoundError."""
        with self._lock:
            return self._get(self._conn, mission_id, self._clock())

    def _text(self, mission_id: str, column: str) -> str | None:
        with self._lock:
            row = self._conn.execute(
                f"SELECT {column} FROM missions WHERE id=?", (mission_id,)
            ).fetchone()
        if row is None:
            raise MissionNotFoundError(
                Reason("mission_id", f"no mission {mission_id!r}", "list them with GET /missions")
            )
        return row[0]

    def plan_json(self, mission_id: str) -> str:
        """The stored plan document as JSON text; raises MissionNotFoundError."""
        return str(self._text(mission_id, "plan_json"))

    def plan(self, mission_id: str) -> PlanDocument:
        """The stored plan document, validated; raises MissionNotFoundError, or PlanFileError
        naming the field if the stored text is not a plan document (an edited file)."""
        return parse_plan_document(json.loads(self.plan_json(mission_id)))

    def certificate_json(self, mission_id: str) -> str:
        """The stored certificate as JSON text; raises MissionNotFoundError."""
        return str(self._text(mission_id, "certificate_json"))

    def report(self, mission_id: str) -> dict[str, Any] | None:
        """The stored monitoring report, or None if none yet; raises MissionNotFoundError."""
        text = self._text(mission_id, "report_json")
        return None if text is None else json.loads(text)

    def events(self, mission_id: str) -> list[dict[str, Any]]:
        """State changes of a mission, oldest first: ``{"at_unix_s", "from", "to"}``."""
        rec = self.get(mission_id)
        with self._lock:
            rows = self._conn.execute(
                "SELECT at_unix_s, from_state, to_state FROM events WHERE mission_id=? "
                "ORDER BY seq",
                (mission_id,),
            ).fetchall()
        out = [{"at_unix_s": at, "from": frm, "to": to} for at, frm, to in rows]
        if rec.state == "completed" and out and out[-1]["to"] == "started":
            out.append({"at_unix_s": rec.end_unix_s, "from": "started", "to": "completed"})
        return out

    def list(
        self, *, offset: int = 0, limit: int = 50, state: MissionState | None = None
    ) -> MissionPage:
        """One page of missions, oldest first; offset and limit are counts (limit >= 1).

        state: only missions in this state (as of now, ``completed`` applied).
        """
        if offset < 0 or limit < 1:
            raise ValueError(f"offset must be >= 0 and limit >= 1, got {offset}, {limit}")
        with self._lock:
            now = self._clock()
            where = ""
            params: tuple[float | str, ...] = ()
            if state is not None:
                # Effective state: a started mission past its end counts as completed.
                ends = "start_unix_s + duration_s"
                where, params = {
                    "started": (f"WHERE state='started' AND {ends} > ?", (now,)),
                    "completed": (
                        f"WHERE state='completed' OR (state='started' AND {ends} <= ?)",
                        (now,),
                    ),
                }.get(state, ("WHERE state=?", (state,)))
            (total,) = self._conn.execute(
                f"SELECT COUNT(*) FROM missions {where}", params
            ).fetchone()
            rows = self._conn.execute(
                f"SELECT {_SUMMARY_COLUMNS} FROM missions {where} ORDER BY seq LIMIT ? OFFSET ?",
                (*params, limit, offset),
            ).fetchall()
        return MissionPage([self._record(r, now) for r in rows], int(total), offset, limit)

    def count(self) -> int:
        """Number of stored missions."""
        with self._lock:
            return int(self._conn.execute("SELECT COUNT(*) FROM missions").fetchone()[0])
