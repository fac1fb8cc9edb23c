"""MapReceiver against a real pure-Python Zenoh router on loopback.

The router is hosted by this test process (router mode, multicast scouting off); the receiver
uses a client session, as an agent does.
"""

from __future__ import annotations

import base64
import json
import time
from pathlib import Path

import pytest
import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from firmware_sim import wire, zlink
from firmware_sim.motion_map import BoxPose, MotionMap, Phase
from tests.helpers import free_port, wait_for

KEY = Ed25519PrivateKey.from_private_bytes(bytes(range(32)))
FORGER = Ed25519PrivateKey.from_private_bytes(bytes(range(1, 33)))


def line_map(dx: float = 10.0) -> MotionMap:
    a = BoxPose(center=(0.0, 0.0), yaw_rad=0.0, scale=(1.0, 1.0))
    b = BoxPose(center=(dx, 0.0), yaw_rad=0.0, scale=(1.0, 1.0))
    return MotionMap(
        dim=2,
        reference_center=(0.0, 0.0),
        reference_yaw_rad=0.0,
        phases=(Phase(t0_s=0.0, duration_s=2.0, profile="min_jerk", start=a, end=b),),
    )


def envelope(
    version: int,
    *,
    key: Ed25519PrivateKey = KEY,
    mission: str = "m1",
    fleet: str = "t",
    dx: float = 10.0,
) -> bytes:
    return wire.build_map_envelope(
        line_map(dx),
        fleet=fleet,
        mission_id=mission,
        plan_version=version,
        start_time_unix_s=1000.0,
        valid_until_unix_s=2000.0,
        private_key=key,
    )


@pytest.fixture()
def router():
    port = free_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/delay", "0")
    session = zenoh.open(conf)
    try:
        yield session, f"tcp/127.0.0.1:{port}"
    finally:
        session.close()


# -- offer(): the checks, without a network ------------------------------------------------------


def MAP_CLOCK() -> float:
    """The receivers' clock, s: within the test maps' validity window [1000, 2000]."""
    return 1500.0


def receiver(**kw) -> zlink.MapReceiver:
    return zlink.MapReceiver(None, "t", KEY.public_key(), clock=MAP_CLOCK, **kw)


def test_a_signed_map_is_accepted_and_parsed() -> None:
    r = receiver()
    vm = r.offer(envelope(5))
    assert isinstance(vm, zlink.VerifiedMap)
    assert r.current() is vm and vm.plan_version == 5 and vm.motion_map == line_map()


@pytest.mark.parametrize(
    "payload, reason",
    [
        (lambda: envelope(5, key=FORGER), "wrong_key"),
        (lambda: _strip_signature(envelope(5)), "unsigned"),
        (lambda: _tamper(envelope(5)), "bad_signature"),
        (lambda: envelope(5, fleet="other"), "wrong_fleet"),
        (lambda: b"garbage", "malformed"),
    ],
)
def test_bad_envelopes_are_rejected_with_a_reason(payload, reason: str) -> None:
    seen: list[zlink.Rejection] = []
    r = receiver(on_reject=seen.append)
    out = r.offer(payload())
    assert isinstance(out, zlink.Rejection) and out.reason == reason
    assert seen == [out] and r.current() is None


def _strip_signature(data: bytes) -> bytes:
    msg = json.loads(data)
    del msg["signature"], msg["key_id"]
    return wire.canonical_json(msg)


def _tamper(data: bytes) -> bytes:
    msg = json.loads(data)
    body = json.loads(base64.b64decode(msg["body"]))
    body["valid_until_unix_s"] = 9e9
    msg["body"] = base64.b64encode(wire.canonical_json(body)).decode("ascii")
    return wire.canonical_json(msg)


def _signed_frame(body_bytes: bytes, key: Ed25519PrivateKey) -> bytes:
    sig = key.sign(wire.SIGNING_DOMAIN + body_bytes)
    return wire.canonical_json(
        {
            "format": wire.ENVELOPE_FORMAT,
            "version": wire.ENVELOPE_VERSION,
            "body": base64.b64encode(body_bytes).decode("ascii"),
            "key_id": wire.key_id(key),
            "signature": base64.b64encode(sig).decode("ascii"),
        }
    )


def test_the_signature_is_checked_before_the_body_is_parsed() -> None:
    """A forged envelope is refused for its signature, whatever its body holds."""
    r = receiver()
    junk = b'{"kind": "map", "mission_id": "m1", "plan_version": 5, "map": {"dim": 4}}'
    forged = r.offer(_signed_frame(junk, FORGER))
    assert forged.reason == "wrong_key"
    assert (forged.mission_id, forged.plan_version) == ("m1", 5)  # as claimed, for the notice
    assert r.offer(_signed_frame(junk, KEY)).reason == "malformed"  # signed, then parsed
    assert r.current() is None


def test_a_rejection_names_the_mission_and_version_the_envelope_claims() -> None:
    out = receiver().offer(_tamper(envelope(5, mission="m9")))
    assert out.reason == "bad_signature" and (out.mission_id, out.plan_version) == ("m9", 5)


def test_a_version_1_envelope_is_refused_even_when_its_signature_is_valid() -> None:
    v1 = (Path(__file__).parent / "golden" / "map_envelope_v1.json").read_bytes()
    r = zlink.MapReceiver(None, "demo", KEY.public_key(), clock=lambda: 1500.0)
    out = r.offer(v1)
    assert isinstance(out, zlink.Rejection) and out.reason == "malformed"
    assert "version: 1" in out.detail and r.current() is None


def test_an_older_or_equal_version_is_rejected_and_the_newer_map_kept() -> None:
    r = receiver()
    r.offer(envelope(7))
    old = r.offer(envelope(6, dx=3.0))
    assert isinstance(old, zlink.Rejection) and old.reason == "stale_version"
    same_version_other_map = r.offer(envelope(7, dx=3.0))
    assert isinstance(same_version_other_map, zlink.Rejection)
    assert r.offer(envelope(7)) is None  # the same envelope again is a duplicate, not an error
    assert r.current().plan_version == 7 and r.current().motion_map == line_map()
    assert r.offer(envelope(8, dx=3.0)).plan_version == 8


def test_a_withdraw_of_the_current_mission_is_adopted() -> None:
    r = receiver()
    r.offer(envelope(3))
    w = wire.build_withdraw_envelope(
        fleet="t", mission_id="m1", plan_version=4, issued_unix_s=1200.0, private_key=KEY
    )
    vm = r.offer(w)
    assert vm.withdrawn and vm.motion_map is None
    other = wire.build_withdraw_envelope(
        fleet="t", mission_id="zz", plan_version=9, issued_unix_s=1200.0, private_key=KEY
    )
    assert r.offer(other) is None and r.current() is vm


# -- over Zenoh --------------------------------------------------------------------------------


def test_late_receiver_gets_the_current_map_from_the_queryable_then_follows(router) -> None:
    rsession, endpoint = router
    current = {"data": envelope(10)}
    q = rsession.declare_queryable(
        wire.all_maps_key("t"),
        lambda query: query.reply(wire.map_key("t", "m1"), current["data"]),
    )
    client = zlink.open_client([endpoint])
    changes: list[zlink.VerifiedMap] = []
    rejects: list[zlink.Rejection] = []
    try:
        r = zlink.MapReceiver(
            client, "t", KEY.public_key(), clock=MAP_CLOCK,
            on_change=changes.append, on_reject=rejects.append,
        )  # fmt: skip
        vm = r.start(query_timeout_s=2.0)
        assert vm is not None and vm.plan_version == 10
        rsession.put(wire.map_key("t", "m1"), envelope(11, dx=4.0))
        assert wait_for(lambda: r.current().plan_version == 11)
        rsession.put(wire.map_key("t", "m1"), envelope(9))  # a replay of an old version
        rsession.put(wire.map_key("t", "m1"), envelope(12, key=FORGER))  # a forgery
        assert wait_for(lambda: len(rejects) == 2)
        assert sorted(x.reason for x in rejects) == ["stale_version", "wrong_key"]
        assert r.current().plan_version == 11
        assert [c.plan_version for c in changes] == [10, 11]
        r.close()
    finally:
        q.undeclare()
        client.close()


def test_open_client_without_a_router_names_the_endpoint() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(zlink.LinkError, match=endpoint.replace(".", r"\.")):
        zlink.open_client([endpoint], retry_for_s=0.0)


def test_receiver_asks_again_when_its_router_comes_back(router) -> None:
    """A map published while the agent was cut off arrives through the queryable on reconnect."""
    rsession, endpoint = router
    q = rsession.declare_queryable(
        wire.all_maps_key("t"), lambda query: query.reply(wire.map_key("t", "m1"), envelope(10))
    )
    client = zlink.open_client([endpoint])
    try:
        r = zlink.MapReceiver(client, "t", KEY.public_key(), clock=MAP_CLOCK)
        assert r.start(query_timeout_s=1.0, link_poll_s=0.05).plan_version == 10
        q.undeclare()
        rsession.close()  # the router goes away ...
        assert wait_for(lambda: not list(client.info.routers_zid()), 5.0)
        conf = zenoh.Config()
        conf.insert_json5("mode", '"router"')
        conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/delay", "0")
        second = zenoh.open(conf)  # ... and a new one serves a newer map, never put
        try:
            q2 = second.declare_queryable(
                wire.all_maps_key("t"),
                lambda query: query.reply(wire.map_key("t", "m1"), envelope(11, dx=4.0)),
            )
            assert wait_for(lambda: r.current().plan_version == 11, 10.0)
            r.close()
            q2.undeclare()
        finally:
            second.close()
    finally:
        client.close()


def test_clock_sync_measures_an_injected_offset_through_the_time_queryable(router) -> None:
    """The server's time service on the router; an agent whose clock is 0.25 s ahead."""
    from service.time_service import declare_time_queryable

    rsession, endpoint = router
    q = declare_time_queryable(rsession, "t")
    client = zlink.open_client([endpoint])
    try:
        sync = zlink.ClockSync(client, "t", clock=lambda: time.time() + 0.25)
        assert sync.estimate() is None
        sync.start()
        assert wait_for(lambda: sync.exchanges >= 4, 5.0)
        e = sync.estimate()
        assert e is not None
        assert e.offset_s == pytest.approx(-0.25, abs=e.uncertainty_s + 1e-3)
        assert e.uncertainty_s < 0.05
        sync.close()
        # nobody answers on another fleet's key: the estimate stays unknown
        lonely = zlink.ClockSync(client, "other", query_timeout_s=0.2)
        assert lonely.exchange() is None and lonely.failures == 1
        assert lonely.estimate() is None
    finally:
        q.undeclare()
        client.close()


def test_time_replies_are_strict() -> None:
    assert wire.parse_time_reply(wire.build_time_reply(1_797_000_000.5)) == 1_797_000_000.5
    with pytest.raises(wire.WireFormatError, match="unknown keys"):
        wire.parse_time_reply(b'{"t_unix_s": 1.0, "extra": 1}')
    with pytest.raises(wire.WireFormatError, match=r"time\.t_unix_s"):
        wire.parse_time_reply(b'{"t_unix_s": "now"}')
    with pytest.raises(wire.WireFormatError, match="t_unix_s"):
        wire.build_time_reply(float("inf"))
    assert wire.time_key("f1") == "fleet/f1/time"


# -- stops -------------------------------------------------------------------------------------


def stop_envelope(
    version: int,
    stops: int,
    *,
    t_h: float = 1.0,
    kind: str = "pause",
    mission: str = "m1",
    key: Ed25519PrivateKey = KEY,
    fleet: str = "t",
) -> bytes:
    return wire.build_stop_envelope(
        kind=kind,
        fleet=fleet,
        mission_id=mission,
        plan_version=version,
        stops_plan_version=stops,
        t_h_s=t_h,
        issued_unix_s=1400.0,
        private_key=key,
    )


def test_a_stop_of_the_map_held_is_attached_to_it() -> None:
    changes: list[zlink.VerifiedMap] = []
    r = receiver(on_change=changes.append)
    r.offer(envelope(3))
    vm = r.offer(stop_envelope(4, 3, t_h=0.75))
    assert isinstance(vm, zlink.VerifiedMap)
    assert vm.stop is not None and vm.stop.kind == "pause" and vm.stop_t_h_s == 0.75
    assert vm.plan_version == 3 and vm.held_version == 4 and vm.motion_map == line_map()
    assert r.current() is vm and changes[-1] is vm
    assert r.offer(stop_envelope(4, 3, t_h=0.75)) is None  # a duplicate


def test_stops_for_another_map_old_ones_and_forgeries_are_refused() -> None:
    r = receiver()
    assert r.offer(stop_envelope(4, 3)) is None  # no map held: nothing to stop
    r.offer(envelope(5))
    cases = {
        "wrong_plan": stop_envelope(7, 4),  # stops another version of the mission
        "wrong_plan ": stop_envelope(7, 5, mission="old"),  # a replay of an ended mission's
        "stale_version": stop_envelope(5, 4),  # older than the map held
        "wrong_key": stop_envelope(6, 5, key=FORGER),
        "wrong_fleet": stop_envelope(6, 5, fleet="other"),
    }
    for reason, payload in cases.items():
        got = r.offer(payload)
        assert isinstance(got, zlink.Rejection) and got.reason == reason.strip(), reason
    tampered = json.loads(stop_envelope(6, 5))
    tampered["body"] = base64.b64encode(
        base64.b64decode(tampered["body"]).replace(b'"t_h_s":1.0', b'"t_h_s":9.0')
    ).decode()
    got = r.offer(wire.canonical_json(tampered))
    assert isinstance(got, zlink.Rejection) and got.reason == "bad_signature"
    assert r.current().stop is None and r.current().plan_version == 5
    # a stop after a withdraw of the same mission stops nothing
    r.offer(
        wire.build_withdraw_envelope(
            fleet="t", mission_id="m1", plan_version=6, issued_unix_s=1.0, private_key=KEY
        )
    )
    got = r.offer(stop_envelope(7, 6))
    assert isinstance(got, zlink.Rejection) and got.reason == "wrong_plan"


def test_a_later_stop_keeps_the_earlier_t_h_and_a_newer_map_replaces_the_stop() -> None:
    r = receiver()
    r.offer(envelope(3))
    r.offer(stop_envelope(4, 3, t_h=0.5))
    vm = r.offer(stop_envelope(5, 3, t_h=1.5, kind="abort"))
    assert vm.stop.kind == "abort" and vm.stop.plan_version == 5 and vm.stop_t_h_s == 0.5
    again = r.offer(stop_envelope(4, 3, t_h=0.5))
    assert isinstance(again, zlink.Rejection) and again.reason == "stale_version"
    # the stopped map again (its version is below the stop's) is history, refused
    assert isinstance(r.offer(envelope(3, dx=2.0)), zlink.Rejection)
    resumed = r.offer(envelope(6, dx=4.0))
    assert resumed.stop is None and resumed.stop_t_h_s is None and resumed.plan_version == 6


def test_a_late_receiver_gets_the_map_and_its_stop_from_the_queryable(router) -> None:
    rsession, endpoint = router
    served = [stop_envelope(11, 10, t_h=0.8), envelope(10)]  # any order: versions sort them

    def on_query(query) -> None:
        for data in served:
            query.reply(wire.map_key("t", "m1"), data)

    q = rsession.declare_queryable(wire.all_maps_key("t"), on_query)
    client = zlink.open_client([endpoint])
    try:
        r = zlink.MapReceiver(client, "t", KEY.public_key(), clock=MAP_CLOCK)
        vm = r.start(query_timeout_s=2.0, refresh_on_reconnect=False)
        assert vm is not None and vm.plan_version == 10 and vm.stop_t_h_s == 0.8
        rsession.put(wire.map_key("t", "m1"), stop_envelope(12, 10, t_h=0.9, kind="abort"))
        assert wait_for(lambda: r.current().stop.kind == "abort")
        assert r.current().stop_t_h_s == 0.8
        r.close()
    finally:
        q.undeclare()
        client.close()


# -- no replay of an ended mission (issue 15, item 3) -------------------------------------------


def map_at(version: int, start: float, until: float, mission: str = "m1") -> bytes:
    return wire.build_map_envelope(
        line_map(), fleet="t", mission_id=mission, plan_version=version,
        start_time_unix_s=start, valid_until_unix_s=until, private_key=KEY,
    )  # fmt: skip


def withdraw(version: int, mission: str = "m1") -> bytes:
    return wire.build_withdraw_envelope(
        fleet="t", mission_id=mission, plan_version=version, issued_unix_s=1200.0,
        private_key=KEY,
    )  # fmt: skip


@pytest.mark.parametrize("source", ["subscriber", "query"])
def test_a_map_outside_its_validity_window_is_refused_with_a_named_reason(source: str) -> None:
    seen: list[zlink.Rejection] = []
    r = receiver(on_reject=seen.append)  # its clock reads 1500 s
    ended = r.offer(map_at(5, 900.0, 1499.0), source=source)
    assert isinstance(ended, zlink.Rejection) and ended.reason == "expired"
    assert "1.000 s ago" in ended.detail
    ahead = 1500.0 + zlink.MAX_START_AHEAD_S
    early = r.offer(map_at(6, ahead + 1.0, ahead + 100.0), source=source)
    assert isinstance(early, zlink.Rejection) and early.reason == "too_early"
    assert "3600" in early.detail
    assert [x.reason for x in seen] == ["expired", "too_early"]  # published, from a query too
    assert r.current() is None
    # at the bounds of the window it is current
    assert r.offer(map_at(7, ahead, ahead + 100.0), source=source).plan_version == 7
    assert r.offer(map_at(8, 900.0, 1500.0), source=source).plan_version == 8
    # a withdraw is dated when it was issued: no window
    assert r.offer(withdraw(9), source=source).withdrawn


def test_a_withdraw_is_remembered_while_no_map_is_held_so_its_mission_is_never_adopted() -> None:
    """A fresh agent saw a completed mission's withdraw; the recorded map, replayed on the
    topic afterwards, is refused (it used to be adopted: nothing was held to compare with)."""
    r = receiver()
    assert r.offer(withdraw(9), source="subscriber") is None and r.current() is None
    replay = r.offer(map_at(5, 1000.0, 2000.0), source="subscriber")
    assert isinstance(replay, zlink.Rejection) and replay.reason == "stale_version"
    assert "withdraw" in replay.detail
    assert r.offer(map_at(5, 1000.0, 2000.0), source="query") is None  # history: quiet
    other = r.offer(map_at(6, 1000.0, 2000.0, mission="m2"), source="subscriber")
    assert other.plan_version == 6  # another mission's map, older than the withdraw: flown
    assert r.offer(map_at(10, 1000.0, 2000.0), source="subscriber").plan_version == 10


def _replies(*payloads: bytes) -> list[tuple[bytes, str | None]]:
    return [(p, wire.map_key("t", wire.envelope_ids(p)[0] or "m1")) for p in payloads]


def test_the_newest_reply_wins_whatever_order_the_replies_come_in() -> None:
    import itertools

    replay, later = map_at(5, 1000.0, 2000.0), map_at(12, 1000.0, 2000.0, mission="m2")
    cases = [  # (replies, (version, stop version) held at the end, m1 withdrawn)
        ([replay, withdraw(9)], None, True),  # a completed mission: withdrawn, nothing held
        ([replay, replay, stop_envelope(6, 5)], (5, 6), False),  # an aborted one: map and stop
        ([replay, withdraw(9), later], (12, None), True),  # and a newer mission
    ]
    for payloads, want, withdrawn in cases:
        for order in itertools.permutations(payloads):
            adopted: list[zlink.VerifiedMap] = []
            r = receiver(on_change=adopted.append)
            r.offer_replies(_replies(*order))
            vm = r.current()
            got = None if vm is None else (vm.plan_version, vm.stop and vm.stop.plan_version)
            assert got == want, order
            # one step to the outcome: nothing in between is ever held, not even for a moment
            assert adopted == ([] if vm is None else [vm]), order
            if withdrawn:
                assert all(v.mission_id != "m1" or v.withdrawn for v in adopted)


def test_an_envelope_on_another_missions_key_is_refused() -> None:
    r = receiver()
    got = r.offer(envelope(5), source="subscriber", key_expr=wire.map_key("t", "m2"))
    assert isinstance(got, zlink.Rejection) and got.reason == "misaddressed"
    r.offer(envelope(5), source="subscriber", key_expr=wire.map_key("t", "m1"))
    got = r.offer(stop_envelope(6, 5), source="subscriber", key_expr=wire.map_key("t", "m2"))
    assert isinstance(got, zlink.Rejection) and got.reason == "misaddressed"
    assert r.current().plan_version == 5 and r.current().stop is None
