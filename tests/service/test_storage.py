"""The SQLite mission store and its state machine, on real files in a temporary directory."""

from __future__ import annotations

import sqlite3
import threading
from pathlib import Path

import pytest

from service.errors import FleetError
from service.storage import (
    MissionNotFoundError,
    MissionStateError,
    MissionStore,
    effective_state,
)


class Clock:
    """A clock the test moves by hand; Unix time, s."""

    def __init__(self, t: float = 1_800_000_000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def plan_doc(name: str = "demo", n: int = 3, duration_s: float = 10.0) -> dict:
    """A plan document with the keys the store reads (the planner's real output has more)."""
    return {
        "format": "continuum-fleet/plan",
        "version": 1,
        "name": name,
        "dim": 2,
        "duration_s": duration_s,
        "phases": [],
        "motion_map": {},
        "scenario": {},
        "agents": [[float(i), 0.0] for i in range(n)],
        "certificate": {"ok": True, "min_separation_m": 1.0},
    }


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def store(tmp_path: Path, clock: Clock):
    s = MissionStore(tmp_path / "m.sqlite3", clock=clock)
    yield s
    s.close()


def test_wal_mode_and_roundtrip(store: MissionStore, clock: Clock) -> None:
    assert store.journal_mode == "wal"
    rec = store.create(plan_doc("alpha", n=4, duration_s=12.5))
    assert rec.state == "planned"
    assert (rec.name, rec.n_agents, rec.dim, rec.duration_s) == ("alpha", 4, 2, 12.5)
    assert rec.created_unix_s == clock.t
    assert store.plan(rec.id) == plan_doc("alpha", n=4, duration_s=12.5)
    assert store.get(rec.id) == rec
    assert store.events(rec.id) == [{"at_unix_s": clock.t, "from": None, "to": "planned"}]


def test_create_refuses_a_non_plan(store: MissionStore) -> None:
    with pytest.raises(ValueError, match="not a plan document"):
        store.create({"name": "x"})
    bad = plan_doc()
    bad["certificate"]["min_separation_m"] = float("nan")
    with pytest.raises(ValueError):
        store.create(bad)
    assert store.count() == 0


def test_state_machine_planned_started_completed(store: MissionStore, clock: Clock) -> None:
    rec = store.create(plan_doc(duration_s=10.0))
    started = store.start(rec.id, clock.t + 5.0)
    assert started.state == "started"
    assert started.start_unix_s == clock.t + 5.0
    assert started.end_unix_s == clock.t + 15.0
    clock.t += 14.9
    assert store.get(rec.id).state == "started"
    with pytest.raises(MissionStateError, match="abort it first"):
        store.delete(rec.id)
    clock.t += 0.1
    done = store.get(rec.id)
    assert done.state == "completed"
    assert done.updated_unix_s == started.end_unix_s
    with pytest.raises(MissionStateError, match="only a started mission can abort"):
        store.abort(rec.id)
    assert [e["to"] for e in store.events(rec.id)] == ["planned", "started", "completed"]
    with pytest.raises(MissionStateError, match="only a planned mission can start"):
        store.start(rec.id)
    store.delete(rec.id)
    with pytest.raises(MissionNotFoundError):
        store.get(rec.id)


def test_abort_is_idempotent_and_deletable(store: MissionStore, clock: Clock) -> None:
    rec = store.create(plan_doc())
    with pytest.raises(MissionStateError, match="delete a planned mission instead"):
        store.abort(rec.id)
    store.start(rec.id)
    aborted = store.abort(rec.id)
    assert aborted.state == "aborted"
    assert store.abort(rec.id) == aborted
    clock.t += 1000.0
    assert store.get(rec.id).state == "aborted"
    store.delete(rec.id)
    assert store.count() == 0


def test_start_refuses_a_start_time_already_over(store: MissionStore, clock: Clock) -> None:
    rec = store.create(plan_doc(duration_s=10.0))
    with pytest.raises(FleetError, match="already past"):
        store.start(rec.id, clock.t - 10.0)
    with pytest.raises(FleetError, match="finite"):
        store.start(rec.id, float("inf"))
    assert store.start(rec.id, clock.t - 9.0).state == "started"


def test_publish_hook_result_is_stored_and_failure_keeps_planned(
    store: MissionStore, clock: Clock
) -> None:
    rec = store.create(plan_doc("pub"))
    seen: list[tuple[str, float]] = []

    def failing(plan: dict, start: float) -> dict:
        raise RuntimeError("router down")

    with pytest.raises(RuntimeError):
        store.start(rec.id, publish=failing)
    assert store.get(rec.id).state == "planned"

    def publish(plan: dict, start: float) -> dict:
        seen.append((plan["name"], start))
        return {"version": 7, "valid_until_unix_s": start + 60.0}

    out = store.start(rec.id, clock.t + 1.0, publish=publish)
    assert seen == [("pub", clock.t + 1.0)]
    assert out.publication == {"version": 7, "valid_until_unix_s": clock.t + 61.0}


def test_report_hook(store: MissionStore) -> None:
    rec = store.create(plan_doc())
    assert store.report(rec.id) is None
    assert not store.get(rec.id).has_report
    store.save_report(rec.id, {"violations": [], "agents_seen": 3})
    assert store.report(rec.id) == {"violations": [], "agents_seen": 3}
    assert store.get(rec.id).has_report
    with pytest.raises(MissionNotFoundError):
        store.save_report("nope", {})


def test_paging_and_state_filter(store: MissionStore, clock: Clock) -> None:
    ids = [store.create(plan_doc(f"m{i}", duration_s=5.0)).id for i in range(7)]
    page = store.list(offset=0, limit=3)
    assert [r.id for r in page.items] == ids[:3]
    assert (page.total, page.next_offset) == (7, 3)
    last = store.list(offset=6, limit=3)
    assert [r.id for r in last.items] == ids[6:]
    assert last.next_offset is None
    assert store.list(offset=50, limit=3).items == []
    store.start(ids[1])
    store.start(ids[2])
    clock.t += 6.0
    store.start(ids[3])
    assert [r.id for r in store.list(state="completed").items] == ids[1:3]
    assert [r.id for r in store.list(state="started").items] == [ids[3]]
    assert store.list(state="planned").total == 4
    with pytest.raises(ValueError):
        store.list(limit=0)


def test_survives_reopen_and_concurrent_writers(tmp_path: Path, clock: Clock) -> None:
    path = tmp_path / "m.sqlite3"
    stores = [MissionStore(path, clock=clock) for _ in range(2)]  # two handles, one file
    errors: list[BaseException] = []

    def work(s: MissionStore, k: int) -> None:
        try:
            for j in range(15):
                s.create(plan_doc(f"w{k}-{j}"))
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(stores[k % 2], k)) for k in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not errors
    for s in stores:
        s.close()
    # A plain sqlite3 reader sees everything: each create committed before returning.
    with sqlite3.connect(path) as conn:
        names = {r[0] for r in conn.execute("SELECT name FROM missions")}
    assert names == {f"w{k}-{j}" for k in range(6) for j in range(15)}
    again = MissionStore(path, clock=clock)
    try:
        assert again.list(limit=200).total == 90
    finally:
        again.close()


def test_effective_state() -> None:
    assert effective_state("started", 100.0, 10.0, 109.99) == "started"
    assert effective_state("started", 100.0, 10.0, 110.0) == "completed"
    assert effective_state("planned", None, 10.0, 1e12) == "planned"
    assert effective_state("aborted", 100.0, 10.0, 1e12) == "aborted"
