"""A fleet process's Zenoh credentials: mutual TLS under the fleet's own certificate authority.

The fleet's Zenoh bus is closed by default: the server's router listens on ``tls/`` endpoints
only, asks every client for a certificate signed by the fleet CA (mutual TLS), and applies an
access-control list keyed by the certificate's common name (see :mod:`service.zenoh_security`,
which issues the credentials with ``fleet enroll``).  This module is the client's half, light
enough for an onboard computer: it reads a credentials directory and turns it into the
``transport/link/tls`` entries of a Zenoh client config.  It imports the standard library only.

A credentials directory holds three PEM files, as ``fleet enroll`` writes them:

- :data:`CA_FILE`: the fleet CA's certificate (to authenticate the router);
- :data:`CERT_FILE`: this client's certificate, signed by the fleet CA; its common name is the
  identity the router's ACL knows (``agent-a03``, ``checker``, ``fleet-server``);
- :data:`KEY_FILE`: this client's private key (mode 0600).

Plain TCP stays for development behind an explicit ``--insecure-zenoh``, and only on loopback
(:func:`check_insecure_endpoints`).
"""

from __future__ import annotations

import ipaddress
import json
import os
import stat
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

CA_FILE = "ca.pem"
"""The fleet CA's certificate in a credentials directory."""
CERT_FILE = "cert.pem"
"""The client's certificate in a credentials directory."""
KEY_FILE = "key.pem"
"""The client's private key in a credentials directory."""
IDENTITY_FILE = "identity.json"
"""What the credentials are for (name, role, agents, fleet), written by ``fleet enroll``; read
for messages only: the router trusts the certificate, never this file."""

INSECURE_WARNING = (
    "Zenoh is INSECURE (--insecure-zenoh): plain TCP, no authentication, no access control; any "
    "process on this machine can publish maps, telemetry and liveliness tokens. Use it for "
    "development on loopback only."
)
"""What every command prints once on stderr when it runs with ``--insecure-zenoh``."""


class CredentialsError(ValueError):
    """A credentials directory or endpoint does not fit; the message names it and the fix."""


@dataclass(frozen=True)
class ZenohCredentials:
    """One fleet identity's TLS files, ready for a Zenoh client config."""

    ca_certificate: Path
    """The fleet CA's certificate, PEM."""
    certificate: Path
    """This client's certificate, PEM (signed by the fleet CA)."""
    private_key: Path
    """This client's private key, PEM."""

    @classmethod
    def from_dir(cls, directory: str | os.PathLike[str]) -> ZenohCredentials:
        """The credentials in directory (as ``fleet enroll`` writes them).

        Raises :class:`CredentialsError` naming the missing file, or a private key that other
        users can read.
        """
        d = Path(directory)
        if not d.is_dir():
            raise CredentialsError(
                f"--zenoh-credentials: {str(d)!r} is not a directory; make one with "
                "'fleet enroll' on the server (it prints where it wrote them)"
            )
        creds = cls(d / CA_FILE, d / CERT_FILE, d / KEY_FILE)
        for path in (creds.ca_certificate, creds.certificate, creds.private_key):
            if not path.is_file():
                raise CredentialsError(
                    f"--zenoh-credentials: {path.name} missing in {str(d)!r}; a credentials "
                    f"directory holds {CA_FILE}, {CERT_FILE} and {KEY_FILE} (fleet enroll)"
                )
        mode = creds.private_key.stat().st_mode
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise CredentialsError(
                f"--zenoh-credentials: {KEY_FILE} in {str(d)!r} is readable by other users "
                f"(mode {stat.S_IMODE(mode):o}); chmod 600 it"
            )
        return creds

    def identity(self) -> dict[str, object]:
        """What ``fleet enroll`` wrote about these credentials (name, role, agents), or {}."""
        path = self.certificate.parent / IDENTITY_FILE
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            return {}
        return data if isinstance(data, dict) else {}

    def client_entries(self) -> dict[str, str]:
        """The Zenoh config entries (key -> JSON5 value) of a mutual-TLS client."""
        tls = {
            "root_ca_certificate": str(self.ca_certificate),
            "connect_certificate": str(self.certificate),
            "connect_private_key": str(self.private_key),
            "enable_mtls": True,
        }
        return {"transport/link/tls": json.dumps(tls)}


def endpoint_protocol(endpoint: str) -> str:
    """The protocol of a Zenoh endpoint (``tls`` of ``tls/127.0.0.1:7447``)."""
    return str(endpoint).split("/", 1)[0]


def endpoint_host(endpoint: str) -> str:
    """The host of a Zenoh endpoint (``127.0.0.1`` of ``tls/127.0.0.1:7447``, ``::1`` of
    ``tcp/[::1]:7447``)."""
    rest = str(endpoint).split("/", 1)[-1].split("#", 1)[0]
    host = rest.rsplit(":", 1)[0] if ":" in rest else rest
    return host.strip("[]")


def is_loopback_host(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_tls_endpoints(endpoints: Sequence[str], what: str) -> None:
    """Refuse an endpoint that is not ``tls/`` for a secured session.

    what: the flag or setting named in the error (``--router``, ``--zenoh-listen``).
    """
    for e in endpoints:
        if endpoint_protocol(e) != "tls":
            raise CredentialsError(
                f"{what}: {e!r} is not a TLS endpoint; the fleet bus is authenticated, use "
                f"tls/{e.split('/', 1)[-1]} (or --insecure-zenoh for a development bus on "
                "loopback)"
            )


def check_insecure_endpoints(endpoints: Sequence[str], what: str) -> None:
    """Refuse a plain endpoint off loopback: ``--insecure-zenoh`` is for development only.

    what: the flag or setting named in the error.
    """
    for e in endpoints:
        if endpoint_protocol(e) == "tls":
            raise CredentialsError(
                f"{what}: {e!r} is a TLS endpoint and no credentials were given: pass "
                "--zenoh-credentials (from fleet enroll), or use a tcp/ endpoint with "
                "--insecure-zenoh"
            )
        if not is_loopback_host(endpoint_host(e)):
            raise CredentialsError(
                f"{what}: {e!r} is not on loopback; --insecure-zenoh is for development on "
                "127.0.0.1 only: secure the bus (fleet enroll, --zenoh-credentials) to span "
                "machines"
            )
