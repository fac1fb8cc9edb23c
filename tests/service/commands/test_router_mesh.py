"""``fleet router`` as a site router meshed with the fleet's first router, on loopback.

The server hosts the first router (a real secured Distributor); a real ``fleet router`` process
connects to it with the router identity ``fleet enroll router site2 --listen ...`` issued, and an
agent that knows only the site router gets the map and the time through the mesh, and puts only
its own telemetry; a certificate of another CA is refused by the site router.  Then what
``fleet router`` and ``fleet enroll`` refuse, each naming the flag and the fix.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from firmware_sim import wire, zlink
from firmware_sim.zenoh_tls import ZenohCredentials
from service.cli import main
from service.distribution import DistributionSettings, Distributor
from service.pipeline import safe_plan_document
from service.zenoh_security import FleetPki, Identity, agent_identity_name
from tests.helpers import free_port, wait_for

EXAMPLES = Path(__file__).resolve().parents[3] / "examples"
FLEET = "mesh"


@pytest.fixture(scope="module")
def plan():
    return safe_plan_document(json.loads((EXAMPLES / "paper_case_study.json").read_text()))


def _enroll_site(hub: Path, listen: str, name: str = "site2") -> Path:
    rc = main(["enroll", "router", name, "--listen", listen, "--data-dir", str(hub)])
    assert rc == 0
    return hub / "zenoh" / "credentials" / name


def _router(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "service.cli", "router", "--log-level", "warning", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def _stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.terminate()
    try:
        _, err = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate(timeout=5)
    return err or ""


def _collect(session: zenoh.Session, key: str) -> tuple[list[bytes], object]:
    got: list[bytes] = []
    sub = session.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))
    return got, sub


@pytest.mark.slow
def test_an_agent_on_a_site_router_flies_the_servers_map_through_the_mesh(tmp_path, plan) -> None:
    hub = tmp_path / "hub"
    pki = FleetPki(hub)
    a00 = ZenohCredentials.from_dir(
        pki.enroll(Identity(agent_identity_name("a00"), "agent", ("a00",)))
    )
    hub_ep = f"tls/127.0.0.1:{free_port()}"
    site_ep = f"tls/127.0.0.1:{free_port()}"
    site = _enroll_site(hub, site_ep)  # after the agents: its roster copy names them
    settings = DistributionSettings(data_dir=hub, fleet=FLEET, listen=(hub_ep,), secure=True)
    with Distributor(settings) as dist:  # the server and its router, which now admits site2
        router = _router(
            "--listen", site_ep, "--connect", hub_ep, "--zenoh-credentials", str(site),
            "--fleet", FLEET,
        )  # fmt: skip
        agent = None
        try:
            agent = zlink.open_client([site_ep], credentials=a00, retry_for_s=10.0)
            server_got, _sub = _collect(dist.session, wire.all_telemetry_key(FLEET))
            alive: list[str] = []
            _live = dist.session.liveliness().declare_subscriber(
                wire.all_alive_key(FLEET), lambda s: alive.append(f"{s.kind}:{s.key_expr}")
            )
            rx = zlink.MapReceiver(agent, FLEET, wire.decode_public_key(dist.public_key_text))
            rx.start(query_timeout_s=0.5)
            # the mesh's link may come up after the agent's session: wait for the queryable
            res = None
            deadline = time.monotonic() + 10.0
            while rx.current() is None and time.monotonic() < deadline:
                res = res or dist.publish("m1", plan, time.time() + 30.0)
                rx.close()
                rx = zlink.MapReceiver(agent, FLEET, wire.decode_public_key(dist.public_key_text))
                rx.start(query_timeout_s=0.5)
            vm = rx.current()
            assert res is not None and vm is not None, "no map through the mesh in 10 s"
            assert vm.plan_version == res["plan_version"]
            assert zlink.ClockSync(agent, FLEET).exchange() is not None  # the time, two hops
            token = agent.liveliness().declare_token(wire.alive_key(FLEET, "a00"))
            own = agent.declare_publisher(wire.telemetry_key(FLEET, "a00"))
            other = agent.declare_publisher(wire.telemetry_key(FLEET, "a01"))
            time.sleep(0.5)
            own.put(b"own")
            other.put(b"spoofed")  # the site router's ACL: a00 may not speak for a01
            assert wait_for(lambda: server_got, 5.0)
            assert wait_for(lambda: any("a00/alive" in a for a in alive), 5.0)
            time.sleep(0.5)
            assert server_got == [b"own"]
            token.undeclare()
            rx.close()
        finally:
            if agent is not None:
                agent.close()
            err = _stop(router)
    assert "site router site2" in err, err


@pytest.mark.slow
def test_the_site_router_refuses_a_certificate_of_another_ca(tmp_path) -> None:
    hub, other = tmp_path / "hub", tmp_path / "other"
    FleetPki(hub).enroll(Identity(agent_identity_name("a00"), "agent", ("a00",)))
    foreign = ZenohCredentials.from_dir(
        FleetPki(other).enroll(Identity(agent_identity_name("a00"), "agent", ("a00",)))
    )
    site_ep = f"tls/127.0.0.1:{free_port()}"
    site = _enroll_site(hub, site_ep)
    router = _router("--listen", site_ep, "--zenoh-credentials", str(site), "--fleet", FLEET)
    try:
        own = ZenohCredentials.from_dir(hub / "zenoh" / "credentials" / "agent-a00")
        zlink.open_client([site_ep], credentials=own, retry_for_s=10.0).close()  # it listens
        with pytest.raises(zlink.LinkError):
            zlink.open_client([site_ep], credentials=foreign, retry_for_s=1.0)
    finally:
        _stop(router)


def _router_rc(capsys, *args: str) -> tuple[int, str]:
    rc = main(["router", "--log-level", "warning", *args])
    return rc, capsys.readouterr().err


def test_fleet_router_refuses_what_cannot_mesh_and_names_the_fix(tmp_path, capsys) -> None:
    hub = tmp_path / "hub"
    pki = FleetPki(hub)
    agent_dir = pki.enroll(Identity(agent_identity_name("a00"), "agent", ("a00",)))
    bare = pki.enroll(Identity("bare", "router"))  # enrolled without --listen
    site = _enroll_site(hub, "tls/127.0.0.1:17001")
    capsys.readouterr()
    up = "tls/127.0.0.1:17000"

    rc, err = _router_rc(capsys, "--connect", up, "--data-dir", str(hub))
    assert rc == 2 and "--connect" in err and "fleet enroll router NAME --listen" in err

    rc, err = _router_rc(capsys, "--connect", up, "--zenoh-credentials", str(agent_dir))
    assert rc == 2 and "not a router" in err and "'agent'" in err

    rc, err = _router_rc(
        capsys, "--listen", "tls/127.0.0.1:17001", "--zenoh-credentials", str(bare)
    )
    assert (
        rc == 2 and "no listening certificate" in err and "fleet enroll router bare --listen" in err
    )

    rc, err = _router_rc(capsys, "--listen", "tls/10.9.9.9:17001", "--zenoh-credentials", str(site))
    assert rc == 2 and "not named by the router's certificate" in err
    assert "fleet enroll router site2 --listen tls/10.9.9.9:17001" in err

    rc, err = _router_rc(
        capsys, "--listen", "tls/127.0.0.1:17001", "--connect", "tcp/127.0.0.1:17000",
        "--zenoh-credentials", str(site),
    )  # fmt: skip
    assert rc == 2 and "--connect" in err and "not a TLS endpoint" in err

    rc, err = _router_rc(
        capsys, "--zenoh-credentials", str(site), "--data-dir", str(hub), "--listen",
        "tls/127.0.0.1:17001",
    )  # fmt: skip
    assert rc == 2 and "--data-dir and --zenoh-credentials" in err

    (site / "enrolled.json").unlink()
    rc, err = _router_rc(
        capsys, "--listen", "tls/127.0.0.1:17001", "--zenoh-credentials", str(site)
    )
    assert rc == 2 and "enrolled.json" in err and "copy the hub's" in err

    rc, err = _router_rc(capsys, "--insecure-zenoh", "--connect", "tcp/10.0.0.1:7447")
    assert rc == 2 and "--connect" in err and "not on loopback" in err


def test_fleet_enroll_router_listen_writes_a_listening_certificate_and_the_roster(
    tmp_path, capsys
) -> None:
    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    hub = tmp_path / "hub"
    FleetPki(hub).enroll(Identity(agent_identity_name("a07"), "agent", ("a07",)))
    site = _enroll_site(hub, "tls/10.0.2.1:7447")
    cert = x509.load_pem_x509_certificate((site / "router.pem").read_bytes())
    sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "10.0.2.1" in {str(n.value) for n in sans}
    usage = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert list(usage) == [ExtendedKeyUsageOID.SERVER_AUTH]
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "fleet-router"
    assert (site / "router.key").stat().st_mode & 0o077 == 0
    roster = json.loads((site / "enrolled.json").read_text())
    assert {i["name"] for i in roster["identities"]} == {"agent-a07", "site2"}
    assert json.loads((site / "identity.json").read_text())["role"] == "router"

    capsys.readouterr()
    assert (
        main(["enroll", "agent", "a01", "--listen", "tls/1.2.3.4:1", "--data-dir", str(hub)]) == 2
    )
    assert "--listen: only for one router identity" in capsys.readouterr().err
    assert main(["enroll", "router", "x", "--listen", "tls/0.0.0.0:1", "--data-dir", str(hub)]) == 2
    assert "names no host" in capsys.readouterr().err
    assert (
        main(["enroll", "router", "x", "--listen", "tcp/10.0.2.1:1", "--data-dir", str(hub)]) == 2
    )
    assert "not a TLS endpoint" in capsys.readouterr().err
    assert "x" not in {i.name for i in FleetPki(hub).roster()}  # refused before enrolling


@pytest.mark.slow
def test_two_insecure_routers_mesh_on_loopback(tmp_path) -> None:
    """--insecure-zenoh --connect: a development mesh of plain routers on loopback."""
    hub_ep, site_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    hub = _router("--insecure-zenoh", "--listen", hub_ep)
    site = _router("--insecure-zenoh", "--listen", site_ep, "--connect", hub_ep)
    far = near = None
    try:
        far = zlink.open_client([hub_ep], retry_for_s=10.0)
        near = zlink.open_client([site_ep], retry_for_s=10.0)
        got, _sub = _collect(far, wire.telemetry_key(FLEET, "a00"))
        pub = near.declare_publisher(wire.telemetry_key(FLEET, "a00"))
        deadline = time.monotonic() + 10.0
        while not got and time.monotonic() < deadline:
            pub.put(b"through the mesh")
            time.sleep(0.05)
        assert got and got[0] == b"through the mesh"
    finally:
        for s in (near, far):
            if s is not None:
                s.close()
        errs = _stop(site) + _stop(hub)
    assert "WARNING" in errs  # each says it is insecure
