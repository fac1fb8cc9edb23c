"""The closed Zenoh bus, on a real secured router: mutual TLS under the fleet CA and its ACL.

Every attack of the issue that the bus itself must stop is tried here by a real client: an
unauthenticated one, an agent speaking for another, an agent posing as the server (putting a map,
declaring the map queryable), a liveliness hijack, and the checker's read-only rights.
"""

from __future__ import annotations

import json
import stat
import time
from pathlib import Path

import pytest
import zenoh

from firmware_sim import wire, zlink
from firmware_sim.zenoh_tls import CredentialsError, ZenohCredentials
from service.distribution import DistributionError, DistributionSettings, Distributor
from service.pipeline import safe_plan_document
from service.zenoh_security import (
    ROSTER_FILE,
    ROUTER_CERT_FILE,
    ROUTER_KEY_FILE,
    ROUTER_NAME,
    FleetPki,
    Identity,
    SecurityError,
    agent_identity_name,
    build_acl,
    certificate_names,
    read_roster,
)
from tests.helpers import free_port, wait_for

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
FLEET = "sec"


@pytest.fixture(scope="module")
def plan():
    return safe_plan_document(json.loads((EXAMPLES / "paper_case_study.json").read_text()))


@pytest.fixture
def bus(tmp_path):
    """A secured server (hosted router) with agents a00, a01 and a checker enrolled."""
    pki = FleetPki(tmp_path)
    creds = {
        a: ZenohCredentials.from_dir(pki.enroll(Identity(agent_identity_name(a), "agent", (a,))))
        for a in ("a00", "a01")
    }
    creds["checker"] = ZenohCredentials.from_dir(pki.enroll(Identity("checker", "checker")))
    endpoint = f"tls/127.0.0.1:{free_port()}"
    settings = DistributionSettings(data_dir=tmp_path, fleet=FLEET, listen=(endpoint,), secure=True)
    with Distributor(settings) as dist:
        yield dist, endpoint, creds, pki


def _client(endpoint: str, creds: ZenohCredentials | None) -> zenoh.Session:
    return zlink.open_client([endpoint], credentials=creds, retry_for_s=2.0)


def _collect(session: zenoh.Session, key: str) -> tuple[list[tuple[str, bytes]], object]:
    got: list[tuple[str, bytes]] = []
    sub = session.declare_subscriber(
        key, lambda s: got.append((str(s.key_expr), s.payload.to_bytes()))
    )
    return got, sub


def test_an_enrolled_agent_gets_maps_and_time_and_puts_only_its_own_telemetry(bus, plan) -> None:
    dist, endpoint, creds, _ = bus
    server_got, _sub = _collect(dist.session, wire.all_telemetry_key(FLEET))
    checker = _client(endpoint, creds["checker"])
    a00 = _client(endpoint, creds["a00"])
    try:
        checker_got, _csub = _collect(checker, wire.all_telemetry_key(FLEET))
        rx = zlink.MapReceiver(a00, FLEET, wire.decode_public_key(dist.public_key_text))
        assert rx.start(query_timeout_s=0.5) is None
        res = dist.publish("m1", plan, time.time() + 30.0)
        assert wait_for(lambda: rx.current() is not None, 5.0)  # the subscription
        late = zlink.MapReceiver(a00, FLEET, wire.decode_public_key(dist.public_key_text))
        vm = late.start(query_timeout_s=2.0)  # the queryable
        assert vm is not None and vm.plan_version == res["plan_version"]
        clock = zlink.ClockSync(a00, FLEET)
        assert clock.exchange() is not None  # the time queryable answers an agent
        time.sleep(0.3)
        a00.put(wire.telemetry_key(FLEET, "a00"), b"own")
        a00.put(wire.telemetry_key(FLEET, "a01"), b"spoofed")  # the spoofed key
        # as the agent loop sends: a declared publisher (it sends only to known subscribers)
        own = a00.declare_publisher(wire.telemetry_key(FLEET, "a00"))
        other = a00.declare_publisher(wire.telemetry_key(FLEET, "a01"))
        time.sleep(0.3)
        own.put(b"own, published")
        other.put(b"spoofed, published")
        assert wait_for(lambda: len(server_got) >= 2 and len(checker_got) >= 2, 5.0)
        time.sleep(0.5)
        assert [p for _, p in server_got] == [b"own", b"own, published"]
        assert [p for _, p in checker_got] == [b"own", b"own, published"]
        rx.close()
        late.close()
    finally:
        a00.close()
        checker.close()


def test_an_agent_cannot_put_a_map_nor_serve_one_nor_hold_another_agents_token(bus, plan) -> None:
    dist, endpoint, creds, _ = bus
    a00 = _client(endpoint, creds["a00"])
    a01 = _client(endpoint, creds["a01"])
    try:
        maps_got, _sub = _collect(a01, wire.all_maps_key(FLEET))
        server_maps, _ssub = _collect(dist.session, wire.all_maps_key(FLEET))
        alive: list[str] = []
        live = dist.session.liveliness().declare_subscriber(
            wire.all_alive_key(FLEET), lambda s: alive.append(f"{s.kind}:{s.key_expr}")
        )
        # a rogue map put and a rogue queryable, by an authenticated agent
        rogue_q = a00.declare_queryable(
            wire.all_maps_key(FLEET), lambda q: q.reply(q.key_expr, b"rogue map")
        )
        tok_own = a00.liveliness().declare_token(wire.alive_key(FLEET, "a00"))
        tok_hijack = a00.liveliness().declare_token(wire.alive_key(FLEET, "a01"))  # a07's case
        time.sleep(0.3)
        a00.put(wire.map_key(FLEET, "m1"), b"rogue map")
        replies = [
            r.ok.payload.to_bytes() for r in a01.get(wire.all_maps_key(FLEET), timeout=1.0) if r.ok
        ]
        dist.publish("m1", plan, time.time() + 30.0)
        assert wait_for(lambda: len(maps_got) >= 1, 5.0)
        assert wait_for(lambda: any("a00" in a for a in alive), 5.0)
        time.sleep(0.5)
        assert b"rogue map" not in [p for _, p in maps_got]
        assert b"rogue map" not in [p for _, p in server_maps]
        assert b"rogue map" not in replies
        assert not any("a01" in a for a in alive), alive
        for entity in (rogue_q, tok_own, tok_hijack, live):
            entity.undeclare()
    finally:
        a00.close()
        a01.close()


def test_the_checker_may_listen_but_not_speak_for_an_agent(bus) -> None:
    dist, endpoint, creds, _ = bus
    server_got, _sub = _collect(dist.session, wire.all_telemetry_key(FLEET))
    checker = _client(endpoint, creds["checker"])
    a00 = _client(endpoint, creds["a00"])
    try:
        alive: list[str] = []
        live = checker.liveliness().declare_subscriber(
            wire.all_alive_key(FLEET), lambda s: alive.append(str(s.key_expr)), history=True
        )
        tok = a00.liveliness().declare_token(wire.alive_key(FLEET, "a00"))
        assert wait_for(lambda: alive == [wire.alive_key(FLEET, "a00")], 5.0)
        checker.put(wire.telemetry_key(FLEET, "a00"), b"from the checker")
        violations, _vsub = _collect(dist.session, wire.violations_key(FLEET))
        time.sleep(0.3)
        checker.put(wire.violations_key(FLEET), b"{}")
        assert wait_for(lambda: violations, 5.0)
        time.sleep(0.3)
        assert server_got == []
        tok.undeclare()
        live.undeclare()
    finally:
        a00.close()
        checker.close()


def test_no_certificate_a_foreign_ca_or_plain_tcp_cannot_connect(bus, tmp_path) -> None:
    dist, endpoint, _, _ = bus
    port = endpoint.rsplit(":", 1)[1]
    with pytest.raises(zlink.LinkError):
        zlink.open_client([f"tcp/127.0.0.1:{port}"], retry_for_s=0.0)
    foreign = FleetPki(tmp_path / "elsewhere")
    other = ZenohCredentials.from_dir(foreign.enroll(Identity("agent-a00", "agent", ("a00",))))
    with pytest.raises(zlink.LinkError, match="credentials"):
        zlink.open_client([endpoint], credentials=other, retry_for_s=0.0)
    # a certificate of this fleet's CA whose name the roster does not know: connects, but may
    # do nothing (default deny)
    stranger = ZenohCredentials.from_dir(
        FleetPki(dist.settings.data_dir).enroll(
            Identity("agent-a09", "agent", ("a09",)), tmp_path / "stranger"
        )
    )
    # (enrolled after the router started: the ACL read at start does not know it yet)
    server_got, _sub = _collect(dist.session, wire.all_telemetry_key(FLEET))
    s = _client(endpoint, stranger)
    try:
        time.sleep(0.3)
        s.put(wire.telemetry_key(FLEET, "a09"), b"stranger")
        time.sleep(0.5)
        assert server_got == []
    finally:
        s.close()


def test_credentials_are_private_and_checked(tmp_path) -> None:
    pki = FleetPki(tmp_path)
    out = pki.enroll(Identity("agent-a03", "agent", ("a03",)), fleet="f")
    for name in ("key.pem",):
        assert stat.S_IMODE((out / name).stat().st_mode) == 0o600
    assert stat.S_IMODE((tmp_path / "zenoh" / "ca.key").stat().st_mode) == 0o600
    creds = ZenohCredentials.from_dir(out)
    assert creds.identity()["agents"] == ["a03"] and creds.identity()["fleet"] == "f"
    (out / "key.pem").chmod(0o644)
    with pytest.raises(CredentialsError, match="chmod 600"):
        ZenohCredentials.from_dir(out)
    (out / "key.pem").unlink()
    with pytest.raises(CredentialsError, match=r"key\.pem missing"):
        ZenohCredentials.from_dir(out)
    with pytest.raises(CredentialsError, match="not a directory"):
        ZenohCredentials.from_dir(tmp_path / "nope")
    assert [i.name for i in pki.roster()] == ["agent-a03"]
    # re-enrolling replaces the entry, the CA stays
    ca = (tmp_path / "zenoh" / "ca.pem").read_bytes()
    pki.enroll(Identity("agent-a03", "agent", ("a03", "a04")))
    assert [i.agents for i in pki.roster()] == [("a03", "a04")]
    assert (tmp_path / "zenoh" / "ca.pem").read_bytes() == ca


@pytest.mark.parametrize(
    ("name", "role", "agents", "field"),
    [
        ("agent a03", "agent", ("a03",), "name"),
        ("x", "pilot", (), "role"),
        ("x", "agent", (), "agents"),
        ("x", "checker", ("a03",), "agents"),
        ("x", "agent", ("a/03",), "agents"),
    ],
)
def test_a_bad_identity_names_its_field(name, role, agents, field) -> None:
    with pytest.raises(SecurityError) as e:
        Identity(name, role, agents)
    assert e.value.reasons[0].field == field


def test_read_roster_reads_what_enrollment_wrote_and_names_a_file_it_cannot_read(
    tmp_path,
) -> None:
    pki = FleetPki(tmp_path)
    assert pki.roster() == []  # nothing enrolled yet: no file, no error
    missing = tmp_path / "site" / ROSTER_FILE
    with pytest.raises(SecurityError) as e:
        read_roster(missing)
    assert e.value.reasons[0].field == str(missing)
    pki.enroll_many(
        [(Identity("agent-a01", "agent", ("a01",)), None), (Identity("checker", "checker"), None)]
    )
    hub = pki.directory / ROSTER_FILE
    got = read_roster(hub)
    assert [(i.name, i.role, i.agents) for i in got] == [
        ("agent-a01", "agent", ("a01",)),
        ("checker", "checker", ()),
    ]
    assert got == pki.roster() and all(i.issued_unix_s > 0 for i in got)
    # an entry that is no valid identity, then a file that is no JSON: named, with the fix
    hub.write_text(json.dumps({"identities": [{"name": "x", "role": "pilot"}]}))
    with pytest.raises(SecurityError) as e:
        pki.roster()
    assert e.value.reasons[0].field == f"zenoh/{ROSTER_FILE}"
    assert "enroll every identity again" in str(e.value)
    hub.write_text("{not json")
    with pytest.raises(SecurityError, match="cannot be read") as e:
        read_roster(hub, field="the hub's roster")
    assert e.value.reasons[0].field == "the hub's roster"


def test_a_site_routers_credentials_hold_a_listening_certificate_and_the_rosters_copy(
    tmp_path,
) -> None:
    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    pki = FleetPki(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(SecurityError) as e:  # nothing enrolled: no roster to copy
        pki.write_site_router_credentials(out, ["tls/10.0.2.1:7447"])
    assert e.value.reasons[0].field == f"zenoh/{ROSTER_FILE}"
    site = pki.enroll(Identity("site2", "router"))
    with pytest.raises(SecurityError) as e:  # only a wildcard: no name a client can check
        pki.write_site_router_credentials(site, ["tls/0.0.0.0:7447"])
    assert e.value.reasons[0].field == "listen" and "e.g. tls/" in str(e.value)
    assert not (site / ROUTER_CERT_FILE).exists()
    cert_path, key_path, roster = pki.write_site_router_credentials(
        site, ["tls/0.0.0.0:7447", "tls/10.0.2.1:7447", "tls/site2.example:7447"]
    )
    assert (cert_path, key_path, roster) == (
        site / ROUTER_CERT_FILE,
        site / ROUTER_KEY_FILE,
        site / ROSTER_FILE,
    )
    assert certificate_names(cert_path) == {
        "localhost", "127.0.0.1", "::1", "10.0.2.1", "site2.example",
    }  # fmt: skip
    cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == ROUTER_NAME
    usage = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert list(usage) == [ExtendedKeyUsageOID.SERVER_AUTH]
    ca = x509.load_pem_x509_certificate((pki.directory / "ca.pem").read_bytes())
    cert.verify_directly_issued_by(ca)
    assert stat.S_IMODE(key_path.stat().st_mode) == 0o600
    assert roster.read_bytes() == (pki.directory / ROSTER_FILE).read_bytes()
    assert [i.name for i in read_roster(roster)] == ["site2"]
    # the hub's own router certificate comes from the same issuer, named for its listen hosts
    hub_cert, _ = pki.ensure_router_certificate(["tls/192.0.2.7:7447"])
    assert "192.0.2.7" in certificate_names(hub_cert)
    hub = x509.load_pem_x509_certificate(hub_cert.read_bytes())
    assert hub.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == ROUTER_NAME


def _batch(agent_ids: tuple[str, ...], identity: str) -> bytes:
    return wire.build_telemetry_batch(
        [
            wire.TelemetrySample(
                agent_id=a,
                t_unix_s=time.time(),
                mission_id=None,
                plan_version=None,
                state=wire.STATE_IDLE,
                position=(float(k), 0.0),
                velocity=(0.0, 0.0),
                command=(0.0, 0.0),
                command_N=0.0,
                command_kind=wire.COMMAND_FORCE,
                setpoint_position=(float(k), 0.0),
                setpoint_velocity=(0.0, 0.0),
                setpoint_acceleration=(0.0, 0.0),
                tracking_error_m=0.0,
            )
            for k, a in enumerate(agent_ids)
        ],
        identity,
    )


def test_an_agent_puts_batches_only_on_its_own_identitys_key_and_the_checker_binds_them(
    bus,
) -> None:
    from service.checker import CheckLimits, TelemetryChecker
    from service.monitor import Monitor, agent_roster

    dist, endpoint, creds, pki = bus
    server_got, _sub = _collect(dist.session, wire.all_batches_key(FLEET))
    checker = _client(endpoint, creds["checker"])
    a00 = _client(endpoint, creds["a00"])
    try:
        checker_got, _csub = _collect(checker, wire.all_batches_key(FLEET))
        own = a00.declare_publisher(wire.batch_key(FLEET, "agent-a00"))
        other = a00.declare_publisher(wire.batch_key(FLEET, "agent-a01"))
        time.sleep(0.3)
        own.put(_batch(("a00",), "agent-a00"))
        other.put(_batch(("a01",), "agent-a01"))  # refused by the router's ACL
        own.put(_batch(("a00", "a01"), "agent-a00"))  # passes the ACL: the checker refuses a01
        assert wait_for(lambda: len(server_got) >= 2 and len(checker_got) >= 2, 5.0)
        time.sleep(0.5)
        assert {k for k, _ in server_got} == {wire.batch_key(FLEET, "agent-a00")}
        assert len(server_got) == len(checker_got) == 2
        c = TelemetryChecker(CheckLimits(dim=2, min_separation_m=0.01, max_force_N=1.0))
        mon = Monitor(dist.session, FLEET, c, watch_router=False, roster=agent_roster(pki.roster()))
        now = time.time()
        mon._inbox.extend((k, p, now) for k, p in checker_got)
        mon.step(now)
        rep = c.report()
        assert rep["agent_ids"] == ["a00"]
        mis = rep["refused"]["misaddressed"]
        assert mis["count"] == 1 and mis["first"][0]["body_agent"] == "a01"
        assert mis["first"][0]["key_agent"] == "agent-a00"
    finally:
        a00.close()
        checker.close()


def test_the_acl_denies_by_default_and_names_each_agents_own_keys() -> None:
    acl = build_acl(
        "f",
        [
            Identity("agent-a01", "agent", ("a01",)),
            Identity("group", "agent", ("a02", "a03")),
            Identity("checker", "checker"),
        ],
    )
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["own-group-telemetry"]["key_exprs"] == [
        "fleet/f/agents/a02/telemetry",
        "fleet/f/agents/a03/telemetry",
        "fleet/f/batches/group/telemetry",  # its own batch key, no other's
    ]
    assert rules["own-agent-a01-alive"]["messages"] == ["liveliness_token"]
    # nothing an agent may do lets it put a map or declare a queryable
    for p in acl["policies"]:
        subject = next(s for s in acl["subjects"] if s["id"] in p["subjects"])
        if subject["cert_common_names"] == ["checker"]:
            continue
        for rid in p["rules"]:
            r = rules[rid]
            if "ingress" in r["flows"]:
                assert "declare_queryable" not in r["messages"]
                assert not ("put" in r["messages"] and any("missions" in k for k in r["key_exprs"]))


def test_settings_refuse_mixed_endpoints(tmp_path) -> None:
    with pytest.raises(DistributionError, match="not a TLS endpoint"):
        DistributionSettings(data_dir=tmp_path, listen=("tcp/127.0.0.1:7447",), secure=True)
    with pytest.raises(DistributionError, match="not on loopback"):
        DistributionSettings(data_dir=tmp_path, listen=("tcp/0.0.0.0:7447",))
    with pytest.raises(zlink.LinkError, match="not a TLS endpoint"):
        zlink.client_config(
            ["tcp/127.0.0.1:7447"],
            credentials=ZenohCredentials(Path("a"), Path("b"), Path("c")),
        )


def test_an_insiders_replay_of_an_aborted_missions_signed_map_never_reaches_an_agent(
    tmp_path, plan
) -> None:
    """The issue's replay: after a server restart, a rogue queryable serves an aborted mission's
    recorded, validly signed map. The rogue here even holds an enrolled agent's credentials."""
    pki = FleetPki(tmp_path)
    rogue_creds = ZenohCredentials.from_dir(pki.enroll(Identity("agent-a00", "agent", ("a00",))))
    fresh_creds = ZenohCredentials.from_dir(pki.enroll(Identity("agent-a01", "agent", ("a01",))))
    endpoint = f"tls/127.0.0.1:{free_port()}"
    settings = DistributionSettings(data_dir=tmp_path, fleet=FLEET, listen=(endpoint,), secure=True)
    with Distributor(settings) as dist:
        key = wire.decode_public_key(dist.public_key_text)
        dist.publish("m1", plan, time.time() + 30.0)
        rogue = _client(endpoint, rogue_creds)
        recorded = [
            r.ok.payload.to_bytes()
            for r in rogue.get(wire.all_maps_key(FLEET), timeout=2.0)
            if r.ok
        ]
        assert len(recorded) == 1 and wire.parse_map_envelope(recorded[0]).mission_id == "m1"
        dist.withdraw("m1")  # aborted
        rogue.close()
    # the server restarts (a new router on the same port and data dir)
    with Distributor(settings):
        rogue = _client(endpoint, rogue_creds)
        fresh = _client(endpoint, fresh_creds)
        try:
            q = rogue.declare_queryable(
                wire.all_maps_key(FLEET),
                lambda query: query.reply(wire.map_key(FLEET, "m1"), recorded[0]),
            )
            time.sleep(0.3)
            rx = zlink.MapReceiver(fresh, FLEET, key)
            vm = rx.start(query_timeout_s=1.0)
            time.sleep(0.3)
            held = rx.current()
            assert vm is None or vm.withdrawn, vm
            assert held is None or held.withdrawn
            rx.close()
            q.undeclare()
        finally:
            fresh.close()
            rogue.close()
