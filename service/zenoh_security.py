"""The fleet's closed Zenoh bus: its certificate authority, enrolled identities and ACL.

On first start the server makes a fleet CA and a router certificate in ``<data dir>/zenoh/``
(like its Ed25519 signing key); ``fleet enroll`` issues a client certificate per identity under
that CA.  The router listens on ``tls/`` endpoints only and asks every client for a certificate
(mutual TLS); its access-control list (default deny) then allows, by the certificate's common
name:

- the **server** (``fleet-server``, only needed when it connects to an external ``fleet
  router``; a hosted router's own session is not filtered) everything under ``fleet/<fleet>/``;
  likewise a **router** identity (another ``fleet router`` meshed with this one, which applies
  its own ACL to its own clients);
- an **agent** identity (``agent-<id>``, one per agent id by default, or one for a group of ids
  a multi-agent process hosts): to subscribe to and query the map key, query the time, put on
  its own telemetry key(s) and declare its own liveliness token(s), nothing else; it receives
  only maps, stops, withdraws and the time;
- a **checker** identity (``fleet monitor``, a demo's recorder): to subscribe to telemetry and
  violations, watch liveliness tokens, put violations, and get the maps and the time as an
  agent does.

So only the server can put maps, stops and withdraws or answer the map and time queries, and an
agent cannot speak for another.  :func:`build_acl` is the pure part (identities in, the
``access_control`` config out); :class:`FleetPki` keeps the files.  The ACL is read when the
router starts: an identity enrolled later is admitted after the next start of ``fleet serve``
(or ``fleet router``); missions survive that restart.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from firmware_sim import wire
from firmware_sim.zenoh_tls import (
    CA_FILE,
    CERT_FILE,
    IDENTITY_FILE,
    KEY_FILE,
    endpoint_host,
)
from service.errors import FleetError, Reason

ZENOH_DIR = "zenoh"
"""The PKI's directory inside the server's data dir."""
CA_KEY_FILE = "ca.key"
"""The CA's private key (mode 0600); whoever holds it can enroll anything."""
ROUTER_CERT_FILE = "router.pem"
"""A router's listening certificate (server auth; SANs: localhost, 127.0.0.1, ::1 and the
listen hosts): the hub's in ``<data dir>/zenoh/``, a site router's in its credentials directory
(what ``fleet enroll router NAME --listen ...`` writes and ``fleet router --zenoh-credentials``
reads)."""
ROUTER_KEY_FILE = "router.key"
"""Its private key (mode 0600), next to it."""
ROSTER_FILE = "enrolled.json"
"""The enrolled identities, ``{"identities": [{"name", "role", "agents", "issued_unix_s"}]}``
(:func:`read_roster`); the ACL is built from it.  The hub keeps it in ``<data dir>/zenoh/``; a
site router's credentials directory holds a copy as of its enrollment."""
CREDENTIALS_DIR = "credentials"
"""Where ``fleet enroll`` writes an identity's credentials directory unless told otherwise."""
ROUTER_NAME = "fleet-router"
"""The common name of every fleet router's listening certificate (the server's hosted router, a
hub ``fleet router``, a site router): what a router connecting to another is told, and what a
site router's ACL gives the router role."""
WILDCARD_HOSTS = ("0.0.0.0", "::")
"""Listen hosts that mean every address: no client connects to them, so no certificate names
them."""

ROLES = ("server", "router", "agent", "checker")
"""The roles an identity can have."""
SERVER_NAME = "fleet-server"
"""The common name of the server's identity (used only with an external router)."""
CA_VALID_DAYS = 3650
"""How long the fleet CA is valid, days."""
CERT_VALID_DAYS = 825
"""How long an issued certificate is valid, days (the CA/Browser Forum's old maximum)."""

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class SecurityError(FleetError, ValueError):
    """The fleet PKI or an enrollment does not fit; the reasons name the field and the fix."""


@dataclass(frozen=True)
class Identity:
    """One enrolled client of the fleet bus."""

    name: str
    """Its certificate's common name (``agent-a03``, ``checker``, ``fleet-server``)."""
    role: str
    """One of :data:`ROLES`."""
    agents: tuple[str, ...] = ()
    """The agent ids it may speak for (role agent only), at least one."""
    issued_unix_s: float = 0.0
    """When it was enrolled, s since the Unix epoch."""

    def __post_init__(self) -> None:
        problems = []
        if not _NAME.match(self.name):
            problems.append(
                Reason(
                    "name",
                    f"{self.name!r} is not a usable identity name",
                    "use 1 to 64 letters, digits, '-', '_' or '.', starting with a letter or digit",
                )
            )
        if self.role not in ROLES:
            problems.append(Reason("role", f"{self.role!r} is not a role", f"one of {ROLES}"))
        if self.role == "agent" and not self.agents:
            problems.append(
                Reason("agents", "an agent identity needs its agent ids", "e.g. --agents a03")
            )
        if self.role != "agent" and self.agents:
            problems.append(Reason("agents", f"a {self.role} identity speaks for no agent"))
        for a in self.agents:
            try:
                wire.check_name(a, "agent_id")
            except ValueError as exc:
                problems.append(Reason("agents", str(exc)))
        if problems:
            raise SecurityError(problems)

    def to_json(self) -> dict[str, Any]:
        """The roster entry."""
        return {
            "name": self.name,
            "role": self.role,
            "agents": list(self.agents),
            "issued_unix_s": self.issued_unix_s,
        }


def agent_identity_name(agent_id: str) -> str:
    """The default identity of one agent: ``agent-<agent_id>``."""
    return f"agent-{wire.check_name(agent_id, 'agent_id')}"


def read_roster(path: Path, *, field: str | None = None) -> list[Identity]:
    """The identities of a roster file (:data:`ROSTER_FILE`'s format), in the file's order.

    path: the file (the hub's ``<data dir>/zenoh/enrolled.json``, or a site router's copy).
    field: how an error names the file (default: path as given).
    Raises :class:`SecurityError` naming the file when it is missing, not JSON, or holds an
    entry that is not a valid :class:`Identity`.
    """
    try:
        data = json.loads(Path(path).read_text())
        return [
            Identity(
                name=str(e["name"]),
                role=str(e["role"]),
                agents=tuple(str(a) for a in e.get("agents", ())),
                issued_unix_s=float(e.get("issued_unix_s", 0.0)),
            )
            for e in data["identities"]
        ]
    except (OSError, ValueError, KeyError, TypeError):
        raise SecurityError(
            Reason(
                field or str(path),
                "the roster of enrolled identities cannot be read",
                "restore it from a backup, or delete it and enroll every identity again",
            )
        ) from None


def certificate_names(path: Path) -> set[str]:
    """The subject alternative names of a PEM certificate file: DNS names and IP addresses, as
    text (empty when it has none)."""
    cert = x509.load_pem_x509_certificate(Path(path).read_bytes())
    try:
        sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return set()
    return {str(getattr(n, "value", n)) for n in sans}


# -- the ACL ------------------------------------------------------------------------------------


def build_acl(fleet: str, identities: Iterable[Identity]) -> dict[str, Any]:
    """The router's ``access_control`` config (default deny) for these identities.

    fleet: the fleet name (every key starts ``fleet/<fleet>/``).
    Each identity is a subject matched by its certificate's common name; the agents' rules name
    their own keys, so the ACL grows with the number of enrolled agents (the map does not).
    """
    p = wire.fleet_prefix(fleet)
    maps = wire.all_maps_key(fleet)
    # leaders mode (docs/leaders.md): the server's briefs, and the leaders' stream, which any
    # enrolled agent may lead (the brief names leaders by reference position, not identity)
    briefs, leaders = f"{p}/briefs/*", f"{p}/leaders/**"
    rules: list[dict[str, Any]] = [
        {
            "id": "server-all",
            "messages": _ALL_MESSAGES,
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": [f"{p}/**"],
        },
        {
            # what an agent asks for: the map key (subscribe, query) and the time
            "id": "agent-asks",
            "messages": ["declare_subscriber", "query"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [maps, wire.time_key(fleet), briefs, leaders],
        },
        {
            # what it gets: maps, stops and withdraws (put or reply), the time (reply), and
            # word of the server's queryables
            "id": "agent-gets",
            "messages": ["put", "reply", "declare_queryable"],
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [maps, wire.time_key(fleet), briefs, leaders],
        },
        {
            # a leader's state stream (and word that followers subscribe to it)
            "id": "agent-leads",
            "messages": ["put", "declare_subscriber"],
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": [leaders],
        },
        {
            # word that someone subscribes to telemetry: a declared publisher sends only to
            # known subscribers (the ACL matches a declaration's whole key, the wildcard's)
            "id": "agent-hears",
            "messages": ["declare_subscriber"],
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [wire.all_telemetry_key(fleet), wire.all_batches_key(fleet)],
        },
        {
            "id": "checker-asks",
            "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [
                f"{p}/leaders/*/*",  # leaders mode: a mission's stream, judged against the plan
                wire.all_telemetry_key(fleet),
                wire.all_batches_key(fleet),
                wire.all_alive_key(fleet),
                wire.violations_key(fleet),
            ],
        },
        {
            "id": "checker-puts",
            "messages": ["put"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [wire.violations_key(fleet)],
        },
        {
            # (a subscriber's declaration: a publisher sends only where someone subscribes)
            "id": "checker-hears",
            "messages": ["declare_subscriber"],
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [wire.violations_key(fleet)],
        },
        {
            "id": "checker-gets",
            "messages": ["put", "liveliness_token", "reply"],
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [
                f"{p}/leaders/*/*",
                wire.all_telemetry_key(fleet),
                wire.all_batches_key(fleet),
                wire.all_alive_key(fleet),
                wire.violations_key(fleet),
            ],
        },
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for k, ident in enumerate(sorted(identities, key=lambda i: i.name)):
        subject = f"s{k}-{ident.name}"
        subjects.append({"id": subject, "cert_common_names": [ident.name]})
        if ident.role in ("server", "router"):
            # a router meshed with this one relays for everyone: the same rights as the
            # server, and its own ACL filters its own clients
            names = ["server-all"]
        elif ident.role == "checker":
            # (and the maps and the time, as an agent: fleet monitor learns the start from the
            # map and checks on the server's clock)
            names = [
                "agent-asks",
                "agent-gets",
                "checker-asks",
                "checker-puts",
                "checker-hears",
                "checker-gets",
            ]
        else:
            own = f"own-{ident.name}"
            rules.append(
                {
                    "id": f"{own}-telemetry",
                    "messages": ["put"],
                    "flows": ["ingress"],
                    "permission": "allow",
                    # its agents' own keys (rejected-map notices; a bridge's telemetry) and
                    # its own batch key (one batch of all its agents per telemetry tick; the
                    # checker binds each sample in it to this identity's agents)
                    "key_exprs": [
                        *(wire.telemetry_key(fleet, a) for a in ident.agents),
                        wire.batch_key(fleet, ident.name),
                    ],
                }
            )
            rules.append(
                {
                    "id": f"{own}-alive",
                    "messages": ["liveliness_token"],
                    "flows": ["ingress"],
                    "permission": "allow",
                    "key_exprs": [wire.alive_key(fleet, a) for a in ident.agents],
                }
            )
            names = [
                "agent-asks",
                "agent-gets",
                "agent-hears",
                "agent-leads",
                f"{own}-telemetry",
                f"{own}-alive",
            ]
        policies.append({"id": f"p-{subject}", "rules": names, "subjects": [subject]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


_ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]


# -- certificates -------------------------------------------------------------------------------


def _now() -> datetime.datetime:
    return datetime.datetime.now(datetime.UTC)


def _new_key() -> ec.EllipticCurvePrivateKey:
    # P-256: what every TLS stack (rustls in Zenoh) accepts, and fast to make by the thousand
    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _write_private(path: Path, data: bytes) -> None:
    # created 0600 from the start (never readable by others, not even for an instant)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _write_public(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _san_entries(hosts: Iterable[str]) -> list[x509.GeneralName]:
    names: list[x509.GeneralName] = []
    seen: set[str] = set()
    for h in ["localhost", "127.0.0.1", "::1", *hosts]:
        if not h or h in seen or h in WILDCARD_HOSTS:
            continue
        seen.add(h)
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return names


@dataclass
class FleetPki:
    """The fleet's CA, router certificate and roster in ``<data dir>/zenoh/``.

    clock: wall clock, s since the Unix epoch (certificate validity, enrollment times).
    """

    data_dir: Path
    """The server's data dir."""
    clock: Any = field(default=None, repr=False)
    _ca: Any = field(default=None, init=False, repr=False)

    @property
    def directory(self) -> Path:
        """``<data dir>/zenoh``."""
        return Path(self.data_dir) / ZENOH_DIR

    def _time(self) -> datetime.datetime:
        if self.clock is None:
            return _now()
        return datetime.datetime.fromtimestamp(float(self.clock()), datetime.UTC)

    # -- the CA and the router ---------------------------------------------------------------

    def ensure_ca(self) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
        """The fleet CA (certificate, key), made on first use."""
        d = self.directory
        d.mkdir(parents=True, exist_ok=True)
        cert_path, key_path = d / CA_FILE, d / CA_KEY_FILE
        if cert_path.exists() and key_path.exists():
            try:
                cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
                key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
            except ValueError:
                raise SecurityError(
                    Reason(
                        str(Path(ZENOH_DIR) / CA_FILE),
                        "the fleet CA's files are not PEM",
                        f"move {ZENOH_DIR}/ away to make a new CA (every identity must then "
                        "be enrolled again)",
                    )
                ) from None
            if not isinstance(key, ec.EllipticCurvePrivateKey):
                raise SecurityError(Reason(CA_KEY_FILE, "expected an EC private key"))
            return cert, key
        key = _new_key()
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "Continuum Fleet CA")])
        now = self._time()
        cert = (
            x509.CertificateBuilder()
            .subject_name(name)
            .issuer_name(name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=CA_VALID_DAYS))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(
                x509.KeyUsage(
                    digital_signature=True,
                    content_commitment=False,
                    key_encipherment=False,
                    data_encipherment=False,
                    key_agreement=False,
                    key_cert_sign=True,
                    crl_sign=True,
                    encipher_only=False,
                    decipher_only=False,
                ),
                critical=True,
            )
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), False)
            .sign(key, hashes.SHA256())
        )
        _write_private(key_path, _key_pem(key))
        _write_public(cert_path, cert.public_bytes(serialization.Encoding.PEM))
        return cert, key

    def _issue(
        self, common_name: str, sans: list[x509.GeneralName], *, server: bool
    ) -> tuple[bytes, bytes]:
        if self._ca is None:
            self._ca = self.ensure_ca()
        ca_cert, ca_key = self._ca
        key = _new_key()
        now = self._time()
        usage = [ExtendedKeyUsageOID.SERVER_AUTH] if server else [ExtendedKeyUsageOID.CLIENT_AUTH]
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
            .issuer_name(ca_cert.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=CERT_VALID_DAYS))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(
                x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), False
            )
            .sign(ca_key, hashes.SHA256())
        )
        return cert.public_bytes(serialization.Encoding.PEM), _key_pem(key)

    def ensure_router_certificate(self, listen: Sequence[str] = ()) -> tuple[Path, Path]:
        """The router's (certificate, key) paths, (re)issued when missing or when a listen
        host is not among its names.

        listen: the router's endpoints (their hosts become subject alternative names).
        """
        d = self.directory
        cert_path, key_path = d / ROUTER_CERT_FILE, d / ROUTER_KEY_FILE
        hosts = [endpoint_host(e) for e in listen]
        if cert_path.exists() and key_path.exists():
            cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
            names = certificate_names(cert_path)
            fresh = cert.not_valid_after_utc > self._time() + datetime.timedelta(days=30)
            if fresh and all(h in names or h in WILDCARD_HOSTS for h in hosts):
                return cert_path, key_path
        cert_pem, key_pem = self.issue_router_certificate(listen)
        _write_private(key_path, key_pem)
        _write_public(cert_path, cert_pem)
        return cert_path, key_path

    def issue_router_certificate(self, listen: Sequence[str] = ()) -> tuple[bytes, bytes]:
        """A new router listening certificate under the fleet CA (made on first use), as (PEM
        certificate, PEM PKCS#8 private key); nothing is written.

        Common name :data:`ROUTER_NAME`, server auth, EC P-256, valid :data:`CERT_VALID_DAYS`
        days; subject alternative names localhost, 127.0.0.1, ::1 and the hosts of listen
        (``tls/HOST:PORT`` endpoints; a wildcard host, :data:`WILDCARD_HOSTS`, is skipped).
        """
        hosts = [endpoint_host(e) for e in listen]
        return self._issue(ROUTER_NAME, _san_entries(hosts), server=True)

    def write_site_router_credentials(
        self, out_dir: Path, listen: Sequence[str]
    ) -> tuple[Path, Path, Path]:
        """Complete an enrolled router identity's credentials directory for a site router
        (``fleet router --zenoh-credentials``): its listening certificate
        (:meth:`issue_router_certificate`, :data:`ROUTER_CERT_FILE`), its key
        (:data:`ROUTER_KEY_FILE`, mode 0600) and a copy of the roster as it is now
        (:data:`ROSTER_FILE`, the site router's ACL). Returns those three paths.

        out_dir: the router identity's credentials directory (:meth:`enroll`'s result).
        listen: the ``tls/HOST:PORT`` endpoints the site router will listen on; at least one
            must name a host clients connect to (not a wildcard).
        Raises :class:`SecurityError` naming ``listen`` when it names no such host, or the
        roster when nothing is enrolled yet (enroll the router identity first).
        """
        hosts = [endpoint_host(e) for e in listen]
        if all(h in WILDCARD_HOSTS for h in hosts):
            raise SecurityError(
                Reason(
                    "listen",
                    f"{list(listen)} names no host a client can check the router against",
                    "add the address the clients connect to, e.g. tls/10.0.2.1:7447",
                )
            )
        roster = self.directory / ROSTER_FILE
        if not roster.is_file():
            raise SecurityError(
                Reason(
                    str(Path(ZENOH_DIR) / ROSTER_FILE),
                    "nothing is enrolled yet, so there is no roster to copy",
                    "enroll the router identity first (fleet enroll router NAME --listen "
                    "tls/HOST:PORT does both)",
                )
            )
        out = Path(out_dir)
        cert_pem, key_pem = self.issue_router_certificate(listen)
        cert_path, key_path, roster_copy = (
            out / ROUTER_CERT_FILE,
            out / ROUTER_KEY_FILE,
            out / ROSTER_FILE,
        )
        _write_private(key_path, key_pem)
        _write_public(cert_path, cert_pem)
        _write_public(roster_copy, roster.read_bytes())
        return cert_path, key_path, roster_copy

    # -- identities ---------------------------------------------------------------------------

    def roster(self) -> list[Identity]:
        """The enrolled identities (none before the first enrollment); raises
        :class:`SecurityError` naming the roster file when it cannot be read."""
        path = self.directory / ROSTER_FILE
        if not path.exists():
            return []
        return read_roster(path, field=str(Path(ZENOH_DIR) / ROSTER_FILE))

    def enroll(
        self, identity: Identity, out_dir: Path | None = None, *, fleet: str | None = None
    ) -> Path:
        """Issue identity's certificate into a credentials directory and add it to the roster
        (an identity of the same name is replaced: its old certificate stays valid until it
        expires, but the ACL follows the new entry). Returns the directory.

        out_dir: where to write (default ``<data dir>/zenoh/credentials/<name>``).
        fleet: the fleet name, written into the identity file for the user's benefit.
        """
        return self.enroll_many([(identity, out_dir)], fleet=fleet)[0]

    def enroll_many(
        self, identities: Sequence[tuple[Identity, Path | None]], *, fleet: str | None = None
    ) -> list[Path]:
        """:meth:`enroll` for many identities at once: the CA read and the roster written once
        (10,000 agents in one call, not 10,000 rewrites of a growing roster). Returns the
        credentials directories, in order."""
        ca_cert, _ = self.ensure_ca()
        ca_pem = ca_cert.public_bytes(serialization.Encoding.PEM)
        now = self._time().timestamp()
        issued: dict[str, Identity] = {}
        outs: list[Path] = []
        for identity, out_dir in identities:
            out = Path(out_dir) if out_dir is not None else self.credentials_dir(identity.name)
            out.mkdir(parents=True, exist_ok=True)
            os.chmod(out, 0o700)
            cert_pem, key_pem = self._issue(
                identity.name, [x509.DNSName(identity.name)], server=False
            )
            entry = Identity(identity.name, identity.role, identity.agents, now)
            _write_private(out / KEY_FILE, key_pem)
            _write_public(out / CERT_FILE, cert_pem)
            _write_public(out / CA_FILE, ca_pem)
            about = entry.to_json() | ({"fleet": fleet} if fleet else {})
            _write_public(out / IDENTITY_FILE, (json.dumps(about, indent=1) + "\n").encode())
            issued[identity.name] = entry
            outs.append(out)
        entries = [i for i in self.roster() if i.name not in issued] + list(issued.values())
        body = {"identities": [i.to_json() for i in sorted(entries, key=lambda i: i.name)]}
        _write_public(self.directory / ROSTER_FILE, (json.dumps(body, indent=1) + "\n").encode())
        return outs

    def credentials_dir(self, name: str) -> Path:
        """Where :meth:`enroll` writes identity ``name``'s credentials by default."""
        return self.directory / CREDENTIALS_DIR / name

    def router_entries(self, fleet: str, listen: Sequence[str]) -> dict[str, str]:
        """The Zenoh config entries (key -> JSON5 value) of the fleet's secured router:
        TLS listener with mutual TLS under the fleet CA, and the ACL of the enrolled roster.

        listen: the router's ``tls/`` endpoints.
        """
        self.ensure_ca()
        cert, key = self.ensure_router_certificate(listen)
        tls = {
            "root_ca_certificate": str(self.directory / CA_FILE),
            "listen_certificate": str(cert),
            "listen_private_key": str(key),
            "enable_mtls": True,
        }
        return {
            "transport/link/tls": json.dumps(tls),
            "access_control": json.dumps(build_acl(fleet, self.roster())),
        }
