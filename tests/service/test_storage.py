"""The SQLite mission store and its state machine, on real files in a temporary directory."""

from __future__ import annotations

import functools
import json
import sqlite3
import threading
from pathlib import Path

import pytest

from service.errors import FleetError, PlanFileError
from service.pipeline import safe_plan_document
from service.schemas.plan import PlanDocument
from service.storage import (
    MapStillValidError,
    MissionNotFoundError,
    MissionStateError,
    MissionStore,
    effective_state,
)
from tests.service.scenarios import small_2d


class Clock:
    """A clock the test moves by hand; Unix time, s."""

    def __init__(self, t: float = 1_800_000_000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


@functools.cache
def _planned() -> PlanDocument:
    return safe_plan_document(small_2d())


def plan_doc(name: str = "demo", n: int = 3, duration_s: float = 10.0) -> PlanDocument:
    """A real plan document (four agents) with the facts the store records set as given."""
    real = _planned()
    return real.model_copy(
        update={
            "name": name,
            "duration_s": duration_s,
            "agents": real.agents.model_copy(update={"count": n}),
        }
    )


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


def test_stored_plan_round_trips_exactly_and_null_figures_stay_null(store: MissionStore) -> None:
    doc = _planned()
    assert doc.certificate.max_thrust_N is None  # a 2-D plan: thrust does not apply
    rec = store.create(doc)
    assert json.loads(store.plan_json(rec.id)) == doc.to_json_dict()
    assert store.plan(rec.id) == doc
    stored = json.loads(store.plan_json(rec.id))
    assert (
        stored["certificate"]["max_thrust_N"] is None and "peak_thrust_N" not in stored["phases"][0]
    )
    assert json.loads(store.certificate_json(rec.id)) == doc.certificate.model_dump(mode="json")


def test_create_refuses_a_non_finite_duration(store: MissionStore) -> None:
    with pytest.raises(ValueError, match="not a plan document"):
        store.create(plan_doc(duration_s=float("nan")))
    assert store.count() == 0


def test_a_stored_plan_that_is_not_a_plan_document_is_refused_naming_the_field(
    store: MissionStore,
) -> None:
    rec = store.create(plan_doc())
    doc = json.loads(store.plan_json(rec.id))
    doc["certificate"]["min_det_Q"] = "big"
    with sqlite3.connect(store.path) as conn:  # an edit behind the server's back
        conn.execute("UPDATE missions SET plan_json=? WHERE id=?", (json.dumps(doc), rec.id))
    with pytest.raises(PlanFileError) as e:
        store.plan(rec.id)
    assert [r.field for r in e.value.reasons] == ["certificate.min_det_Q"]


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
    with pytest.raises(MissionStateError, match="only a started or paused mission can abort"):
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

    def failing(plan: PlanDocument, start: float) -> dict:
        raise RuntimeError("router down")

    with pytest.raises(RuntimeError):
        store.start(rec.id, publish=failing)
    assert store.get(rec.id).state == "planned"

    def publish(plan: PlanDocument, start: float) -> dict:
        seen.append((plan.name, start))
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


def test_served_missions_a_restart_takes_up_started_aborted_and_completed_ones(
    store: MissionStore, clock: Clock
) -> None:
    from service.storage import ServedMap

    def served(mid: str, env: bytes, withdrawn: bool = False) -> ServedMap:
        return ServedMap(mid, env, 5, clock.t + 1.0, clock.t + 100.0, withdrawn)

    flying, aborted, done, planned, gone = (store.create(plan_doc(f"p{i}")).id for i in range(5))
    store.start(flying, clock.t + 1.0, served=lambda: served(flying, b"map-f"))
    store.start(aborted, clock.t + 1.0, served=lambda: served(aborted, b"map-a"))
    store.abort(aborted)
    store.save_served(served(aborted, b"withdraw-a", withdrawn=True))
    store.start(done, clock.t - 9.5, served=lambda: served(done, b"map-d"))  # 10 s plan
    store.save_report(done, {"final": False, "checked_until_unix_s": clock.t - 5.0})
    expired = ServedMap(gone, b"map-g", 5, clock.t - 9.0, clock.t - 0.5, False)
    store.start(gone, clock.t - 9.0, served=lambda: expired)  # its map expired already
    store.abort(gone)
    store.delete(gone)  # its envelope goes with it
    with pytest.raises(MissionNotFoundError):
        store.save_served(served(gone, b"x"))
    clock.t += 1.0  # done's end passes
    out = {m.record.id: m for m in store.served_missions()}
    assert set(out) == {flying, aborted, done} and planned not in out
    assert (out[flying].record.state, out[flying].served.envelope) == ("started", b"map-f")
    assert out[flying].plan is not None and out[flying].report is None
    assert (out[aborted].served.envelope, out[aborted].served.withdrawn) == (b"withdraw-a", True)
    assert out[aborted].plan is None  # never its map again
    assert out[done].record.state == "completed" and out[done].report == {
        "final": False,
        "checked_until_unix_s": clock.t - 6.0,
    }
    # the envelope and the state survive the process
    store.close()
    again = MissionStore(store.path, clock=clock)
    try:
        assert {m.record.id for m in again.served_missions()} == {flying, aborted, done}
    finally:
        again.close()


def test_pause_holds_the_mission_and_only_abort_leaves_it(
    store: MissionStore, clock: Clock
) -> None:
    rec = store.create(plan_doc(duration_s=10.0))
    with pytest.raises(MissionStateError, match="only a started mission can pause"):
        store.pause(rec.id)
    store.start(rec.id, clock.t + 1.0)
    seen: list[str] = []
    paused, result = store.pause(rec.id, publish=lambda plan: seen.append(plan.name) or {"v": 1})
    assert (paused.state, result, seen) == ("paused", {"v": 1}, ["demo"])
    assert store.pause(rec.id) == (paused, None)  # idempotent, nothing published again
    clock.t += 1000.0  # a paused mission holds: the clock never completes it
    assert store.get(rec.id).state == "paused"
    assert [m.id for m in store.list(state="paused").items] == [rec.id]
    with pytest.raises(MissionStateError, match="abort it first"):
        store.delete(rec.id)
    assert store.abort(rec.id).state == "aborted"
    assert [e["to"] for e in store.events(rec.id)] == ["planned", "started", "paused", "aborted"]
    store.delete(rec.id)


def test_a_failing_stop_publish_leaves_the_state_as_it_was(store: MissionStore) -> None:
    rec = store.create(plan_doc())
    store.start(rec.id)

    def fail(plan: PlanDocument) -> dict:
        raise RuntimeError("zenoh down")

    with pytest.raises(RuntimeError):
        store.pause(rec.id, publish=fail)
    with pytest.raises(RuntimeError):
        store.abort(rec.id, publish=fail)
    assert store.get(rec.id).state == "started"


def test_the_stop_is_served_again_after_a_restart(store: MissionStore, clock: Clock) -> None:
    from service.storage import ServedMap

    rec = store.create(plan_doc())
    store.start(rec.id, clock.t + 1.0)
    with_stop = ServedMap(rec.id, b"map", 5, clock.t + 1.0, clock.t + 100.0, False, b"stop", 2.5)
    store.pause(rec.id, served=lambda: with_stop)
    store.close()
    again = MissionStore(store.path, clock=clock)
    try:
        (sm,) = again.served_missions()
        assert (sm.record.state, sm.served, sm.plan is not None) == ("paused", with_stop, True)
    finally:
        again.close()


def test_a_version_1_file_is_migrated_keeping_its_missions(tmp_path: Path, clock: Clock) -> None:
    import service.storage as storage

    path = tmp_path / "v1.sqlite"
    v1_schema = storage._SCHEMA.replace("'started','paused'", "'started'").replace(
        ",\n    stop_envelope      BLOB,\n    stop_t_h_s         REAL", ""
    )
    assert "paused" not in v1_schema and "stop_t_h_s" not in v1_schema
    with sqlite3.connect(path) as conn:
        conn.executescript(v1_schema)
        conn.execute("PRAGMA user_version=1")
    # a v1 store's rows, written through SQL as the old server would
    with sqlite3.connect(path) as conn:
        conn.execute(
            "INSERT INTO missions (id, name, state, created_unix_s, updated_unix_s, start_unix_s, "
            "duration_s, n_agents, dim, certificate_ok, plan_json, certificate_json) VALUES "
            "(?,?,?,?,?,?,?,?,?,?,?,?)",
            ("m1", "old", "started", 1.0, 1.0, clock.t + 1.0, 10.0, 3, 2, 1, "{}", "{}"),
        )
        conn.execute("INSERT INTO served VALUES (?,?,?,?,?,?)", ("m1", b"map", 3, 1.0, 100.0, 0))
    store = MissionStore(path, clock=clock)
    try:
        assert store.get("m1").state == "started"
        assert store.pause("m1")[0].state == "paused"  # the new CHECK accepts it
        with sqlite3.connect(path) as conn:
            assert conn.execute("PRAGMA user_version").fetchone()[0] == storage.SCHEMA_VERSION
            row = conn.execute("SELECT stop_envelope, stop_t_h_s FROM served").fetchone()
        assert row == (None, None)
    finally:
        store.close()


def test_the_history_keeps_every_plan_version_stop_and_obstacle_in_order(
    store: MissionStore, clock: Clock
) -> None:
    first, second = plan_doc("first"), plan_doc("second", duration_s=4.0)
    mid = store.create(first).id
    store.start(
        mission_id=mid, start_unix_s=clock.t + 1.0, publish=lambda p, s: {"plan_version": 7}
    )
    clock.t += 2.0
    stop = {"kind": "pause", "t_h_s": 1.3, "t_rest_unix_s": clock.t + 1.0}
    store.pause(mid, publish=lambda p: stop)
    store.record(mid, "obstacle", {"obstacle": {"name": "P", "polygon": [[0, 0], [1, 0], [1, 1]]}})
    store.resume(
        mid,
        second,
        clock.t + 5.0,
        t_h_s=1.3,
        publish=lambda p, s: {"plan_version": 9},
        cause="replan",
        detail={"obstacle": "P"},
    )
    tl = store.timeline(mid)
    assert [(e["kind"], e.get("to") or e.get("cause") or e.get("action")) for e in tl] == [
        ("state", "planned"),
        ("state", "started"),
        ("plan", "start"),
        ("stop", "pause"),
        ("state", "paused"),
        ("obstacle", None),
        ("state", "started"),
        ("plan", "replan"),
    ]
    plans = [e for e in tl if e["kind"] == "plan"]
    assert [(p["plan_version"], p["plan_index"], p["start_unix_s"]) for p in plans] == [
        (7, 0, clock.t - 1.0),
        (9, 1, clock.t + 5.0),
    ]
    assert plans[1]["t_h_s"] == 1.3 and plans[1]["obstacle"] == "P"
    assert json.loads(store.plan_at(mid, 0))["name"] == "first"
    assert json.loads(store.plan_at(mid, 1))["name"] == "second"
    with pytest.raises(MissionNotFoundError):
        store.plan_at(mid, 2)
    assert store.popup_obstacles(mid) == [{"name": "P", "polygon": [[0, 0], [1, 0], [1, 1]]}]
    clock.t += 100.0  # the replan ends: completed by the clock, shown at its end
    assert store.timeline(mid)[-1] == {
        "at_unix_s": clock.t - 100.0 + 5.0 + 4.0,
        "kind": "state",
        "from": "started",
        "to": "completed",
    }


def test_a_superseded_report_goes_to_the_history_not_over_the_report(
    store: MissionStore, clock: Clock
) -> None:
    mid = store.create(plan_doc()).id
    store.save_report(mid, {"final": False, "violations": [], "plan_version": 2})
    old = {"final": True, "superseded": True, "plan_version": 1, "violations": [{"check": "x"}]}
    store.save_report(mid, old)
    assert store.report(mid) == {"final": False, "violations": [], "plan_version": 2}
    (entry,) = [e for e in store.history(mid) if e["kind"] == "report"]
    assert (entry["plan_version"], entry["violation_count"]) == (1, 1)


def test_an_aborted_mission_lands_once_and_stays_aborted(store: MissionStore, clock: Clock) -> None:
    mid = store.create(plan_doc()).id
    with pytest.raises(MissionStateError):
        store.land(mid, plan_doc("landing"), clock.t)
    store.start(mission_id=mid, start_unix_s=clock.t + 1.0)
    store.abort(mid, publish=lambda p: {"kind": "abort", "t_h_s": 0.5, "t_rest_unix_s": clock.t})
    rec = store.land(mid, plan_doc("landing"), clock.t + 2.0, publish=lambda p, s: {"v": 3})
    assert rec.state == "aborted" and rec.publication["landing"] == {
        "v": 3,
        "start_unix_s": clock.t + 2.0,
    }
    assert store.plan(mid).name == "landing"
    with pytest.raises(MissionStateError):
        store.land(mid, plan_doc("landing"), clock.t + 2.0)
    assert [e.get("cause") for e in store.history(mid) if e["kind"] == "plan"] == [
        "start",
        "land",
    ]


def test_a_version_2_file_gains_the_history(tmp_path: Path, clock: Clock) -> None:
    path = tmp_path / "v2.sqlite"
    s = MissionStore(path, clock=clock)
    mid = s.create(plan_doc()).id
    s.close()
    with sqlite3.connect(path) as conn:  # as a version 2 server left it
        conn.execute("DROP TABLE history")
        conn.execute("PRAGMA user_version=2")
    s = MissionStore(path, clock=clock)
    try:
        assert s.get(mid).state == "planned"
        assert [e["to"] for e in s.timeline(mid)] == ["planned"]  # from the events
        s.start(mission_id=mid, start_unix_s=clock.t + 1.0)
        assert [e["kind"] for e in s.history(mid)] == ["state", "plan"]
    finally:
        s.close()
    with sqlite3.connect(path) as conn:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == 3


def _published(start: float, margin_s: float = 600.0, duration_s: float = 10.0) -> dict:
    """What a publisher returns for a map of a duration_s (s) plan starting at start (Unix s):
    valid margin_s (s) after its end, as the Distributor signs it."""
    return {"plan_version": 1, "valid_until_unix_s": start + duration_s + margin_s}


def test_a_completed_mission_is_kept_until_its_map_expires(
    store: MissionStore, clock: Clock
) -> None:
    """Deleting it would drop the withdraw a restarted server serves: a recorded map of it
    could then be replayed to a fresh agent.  Refused until valid_until has passed."""
    mid = store.create(plan_doc(duration_s=10.0)).id
    start = clock.t + 1.0
    store.start(mid, start, publish=lambda plan, s: _published(s))
    clock.t = start + 10.0  # completed
    assert store.get(mid).state == "completed"
    with pytest.raises(MapStillValidError) as e:
        store.delete(mid)
    assert e.value.deletable_after_unix_s == start + 610.0
    assert isinstance(e.value, MissionStateError)  # a refusal of the state machine
    (reason,) = e.value.reasons
    assert reason.field == "valid_until_unix_s" and f"{start + 610.0:.3f}" in reason.fix
    clock.t = start + 610.0  # its last valid instant
    with pytest.raises(MapStillValidError):
        store.delete(mid)
    clock.t += 0.001
    store.delete(mid)
    with pytest.raises(MissionNotFoundError):
        store.get(mid)


def test_an_aborted_mission_waits_for_the_newest_of_its_maps(
    store: MissionStore, clock: Clock
) -> None:
    """The validity that counts is the newest of every plan version it published (here a
    landing's, after the abort), whatever it is served now (a withdraw's validity is its issue
    time, and does not count)."""
    from service.storage import ServedMap

    mid = store.create(plan_doc(duration_s=10.0)).id
    start = clock.t + 1.0
    store.start(mid, start, publish=lambda plan, s: _published(s))
    store.abort(mid, publish=lambda p: {"kind": "abort", "t_h_s": 0.5, "t_rest_unix_s": clock.t})
    store.land(mid, plan_doc("landing", duration_s=10.0), start + 100.0,
               publish=lambda p, s: _published(s))  # fmt: skip
    store.save_served(ServedMap(mid, b"withdraw", 9, clock.t, clock.t, True))
    clock.t = start + 700.0  # the first map has expired, the landing's not
    with pytest.raises(MapStillValidError) as e:
        store.delete(mid)
    assert e.value.deletable_after_unix_s == start + 710.0
    clock.t = start + 711.0
    store.delete(mid)


def test_a_mission_that_never_published_a_map_is_deleted_at_once(
    store: MissionStore, clock: Clock
) -> None:
    planned = store.create(plan_doc()).id
    store.delete(planned)  # never started
    flown = store.create(plan_doc(duration_s=10.0)).id
    store.start(flown, clock.t + 1.0)  # no publisher: nothing signed, nothing to replay
    store.abort(flown)
    store.delete(flown)
    assert store.count() == 0
