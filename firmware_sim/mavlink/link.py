"""The MAVLink link plumbing shared by every loop that owns a connection.

The simulated autopilot (:func:`firmware_sim.mavlink.vehicle.run_vehicle`), the offboard client
(:func:`firmware_sim.mavlink.offboard.run_offboard`) and the fleet bridge
(:class:`firmware_sim.bridge.BridgeRunner`) each open a pymavlink connection, drain what has
arrived, encode what they send under their own header, and sleep until the link is readable.
The state machines never touch a link; only these helpers do.

Security (issue 15): with a :class:`~firmware_sim.mavlink.signing.LinkSigning` an
:class:`Outbox` signs every frame it sends, and :func:`open_link` wraps the connection so that
only frames with a good signature are given (:class:`ScreenedLink`); the others are counted in
:class:`LinkSecurity` by reason.  ``open_link(..., pin_system=N)`` on a ``udpin:`` URL opens a
:class:`PinnedUdpLink` instead: it adopts the first peer address that sends a HEARTBEAT (signed,
with signing) from system N, and from then on reads only that address's datagrams and sends
only there (pymavlink's ``udpin`` sends to every address it ever heard from: one stray datagram
made the attacker a destination of the whole setpoint stream).
"""

from __future__ import annotations

import select
import socket
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Protocol

from firmware_sim.mavlink import packets as pk
from firmware_sim.mavlink.signing import STALE, UNSIGNED, LinkSigning

Message = pk.Message


class Connection(Protocol):
    """The part of a pymavlink connection (``mavutil.mavfile``) the link loops use.

    pymavlink ships no type information; this is the typed boundary for its connection objects,
    as :class:`~firmware_sim.mavlink.packets.Message` is for its messages.  A connection may
    also have an ``fd`` (a selectable file descriptor): :func:`wait_readable` looks it up.
    """

    def recv_msg(self) -> Message | None:
        """The next whole message that has arrived (``BAD_DATA`` for garbage), or None."""
        ...

    def write(self, buf: bytes) -> object:
        """Write encoded bytes to the link (the result is pymavlink's, unused)."""
        ...

    def close(self) -> None:
        """Close the link."""
        ...


@dataclass
class LinkStats:
    """What a link loop did (mutable; returned when it stops)."""

    packets_sent: int = 0
    """Packets written."""
    packets_received: int = 0
    """Packets parsed."""
    bad_packets: int = 0
    """Bytes that did not parse (bad CRC, garbage)."""
    cpu_s: float = 0.0
    """CPU time of the loop's thread, s."""
    wall_s: float = 0.0
    """Wall time the loop ran, s."""


class Outbox:
    """Encodes messages for one link under one sender header, keeping the sequence number.

    signing: sign every frame with this link's signing state (None: unsigned).
    """

    def __init__(
        self,
        system_id: int,
        component_id: int,
        write: Callable[[bytes], object],
        signing: LinkSigning | None = None,
    ):
        self.system_id = system_id
        self.component_id = component_id
        self.seq = 0
        self._write = write
        self.signing = signing
        self.sent = 0

    def send(self, msgs: Iterable[Message]) -> None:
        """Encode (and sign) and write each message in order."""
        for m in msgs:
            frame = pk.encode(m, pk.LinkHeader(self.system_id, self.component_id, self.seq))
            if self.signing is not None:
                frame = self.signing.sign(frame)
            self._write(frame)
            self.seq = (self.seq + 1) & 0xFF
            self.sent += 1


@dataclass
class LinkSecurity:
    """What a link refused (mutable counters; a link keeps one, its loop reports it)."""

    signed: bool = False
    """Whether the link checks signatures."""
    unsigned: int = 0
    """Frames refused for carrying no signature."""
    bad_signature: int = 0
    """Frames refused for a wrong signature (a wrong key, or altered)."""
    stale: int = 0
    """Frames refused for an old or replayed signing timestamp."""
    foreign_datagrams: int = 0
    """Datagrams from an address other than the pinned peer, dropped unread."""
    before_pin: int = 0
    """Frames dropped before a peer was pinned (not the configured system's HEARTBEAT)."""
    unsent_before_pin: int = 0
    """Writes dropped because no peer was pinned yet."""
    peer: str = ""
    """The pinned peer, ``host:port`` ("" before one, or on a link that does not pin)."""
    last_refused: str = ""
    """The last refusal, in words (message, sender, reason)."""
    last_refused_system: int | None = None
    """The system id the last refused frame claimed (None before one)."""
    by_type: dict[str, int] = field(default_factory=dict)
    """Refused by signing, per message type (COMMAND_LONG, SET_POSITION_TARGET_LOCAL_NED...)."""

    @property
    def refused(self) -> int:
        """Frames refused by signing: unsigned, badly signed or stale."""
        return self.unsigned + self.bad_signature + self.stale

    def note(self, why: str, msg: Message, where: str = "") -> None:
        """Count one frame refused by signing (why: a :mod:`~firmware_sim.mavlink.signing`
        reason)."""
        if why == UNSIGNED:
            self.unsigned += 1
        elif why == STALE:
            self.stale += 1
        else:
            self.bad_signature += 1
        kind = msg.get_type()
        self.last_refused_system = msg.get_srcSystem()
        if kind in self.by_type or len(self.by_type) < 64:
            self.by_type[kind] = self.by_type.get(kind, 0) + 1
        self.last_refused = (
            f"{kind} from system {msg.get_srcSystem()}/{msg.get_srcComponent()}"
            f"{' at ' + where if where else ''}: {why}"
        )

    def summary(self) -> str:
        """One line for logs and last lines."""
        parts = []
        if self.peer:
            parts.append(f"pinned to {self.peer}")
        if self.foreign_datagrams:
            parts.append(f"{self.foreign_datagrams} datagram(s) from other peers dropped")
        if self.before_pin:
            parts.append(f"{self.before_pin} frame(s) before pinning dropped")
        if self.signed:
            parts.append(
                f"signed; refused {self.unsigned} unsigned, {self.bad_signature} badly signed, "
                f"{self.stale} replayed or stale"
            )
        else:
            parts.append("UNSIGNED")
        if self.last_refused:
            parts.append(f"last refused: {self.last_refused}")
        return ", ".join(parts)


def _frame(msg: Message) -> bytes:
    get = getattr(msg, "get_msgbuf", None)
    return bytes(get()) if get is not None else b""


class ScreenedLink:
    """A connection whose received frames must carry a good signature (others counted, not
    given).

    conn: the pymavlink connection.  signing: the link's signing state.  security: counters.
    """

    def __init__(self, conn: Connection, signing: LinkSigning, security: LinkSecurity) -> None:
        self.conn = conn
        self.signing = signing
        self.security = security
        security.signed = True
        self.fd = getattr(conn, "fd", None)

    def recv_msg(self) -> Message | None:
        """The next received message with a good signature (``BAD_DATA`` passes through)."""
        while True:
            m = self.conn.recv_msg()
            if m is None or m.get_type() == "BAD_DATA":
                return m
            why = self.signing.check(_frame(m), m.get_srcSystem(), m.get_srcComponent())
            if why is None:
                return m
            self.security.note(why, m)

    def write(self, buf: bytes) -> object:
        """Write to the link."""
        return self.conn.write(buf)

    def close(self) -> None:
        """Close the link."""
        self.conn.close()


UDP_MAX_DATAGRAM = 65535
"""The largest datagram read, bytes."""


class PinnedUdpLink:
    """A listening UDP link (``udpin:HOST:PORT``) that talks to one peer only.

    Until a peer is pinned, every datagram is parsed on its own (a datagram holds whole
    frames) and dropped, except that a HEARTBEAT from ``pin_system`` (with a good signature,
    when ``signing`` is given) pins its address; from then on datagrams from any other address
    are dropped unread (counted in ``foreign_datagrams``) and writes go only to the peer.
    Writes before the pin are dropped (a listening link cannot send before it heard anyone).

    host, port: where to listen.  pin_system: the MAVLink system to adopt.
    signing: check signatures (and only then pin an authenticated peer); None: unsigned.
    security: the counters (a new :class:`LinkSecurity` by default).
    """

    def __init__(
        self,
        host: str,
        port: int,
        pin_system: int,
        *,
        signing: LinkSigning | None = None,
        security: LinkSecurity | None = None,
    ) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.fd = self.sock.fileno()
        self.pin_system = pin_system
        self.signing = signing
        self.security = security or LinkSecurity()
        self.security.signed = signing is not None
        self.peer: tuple[str, int] | None = None
        """The pinned peer's address (None before one)."""
        self._queue: list[Message] = []

    def _parse(self, data: bytes) -> list[Message]:
        parser = pk.mav.MAVLink(None)
        parser.robust_parsing = True
        try:
            msgs = parser.parse_buffer(data) or []
        except pk.mav.MAVError:
            return []
        return [m for m in msgs if m.get_type() != "BAD_DATA"]

    def _screen(self, m: Message, where: str) -> bool:
        if self.signing is None:
            return True
        why = self.signing.check(_frame(m), m.get_srcSystem(), m.get_srcComponent())
        if why is None:
            return True
        self.security.note(why, m, where)
        return False

    def recv_msg(self) -> Message | None:
        """The next message from the pinned peer (authenticated, with signing), or None."""
        while not self._queue:
            try:
                data, addr = self.sock.recvfrom(UDP_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return None
            except OSError:
                return None  # e.g. ICMP port unreachable reported on a later read
            if self.peer is not None and addr != self.peer:
                self.security.foreign_datagrams += 1
                continue
            where = f"{addr[0]}:{addr[1]}"
            for m in self._parse(data):
                if not self._screen(m, where):
                    continue
                if self.peer is None:
                    if (
                        m.get_type() == "HEARTBEAT"
                        and m.get_srcSystem() == self.pin_system
                        and m.get_srcComponent() == pk.mav.MAV_COMP_ID_AUTOPILOT1
                    ):
                        self.peer = (addr[0], addr[1])
                        self.security.peer = where
                    else:
                        self.security.before_pin += 1
                        continue
                self._queue.append(m)
        return self._queue.pop(0)

    def write(self, buf: bytes) -> object:
        """Send to the pinned peer (dropped, counted, before one)."""
        if self.peer is None:
            self.security.unsent_before_pin += 1
            return None
        try:
            return self.sock.sendto(buf, self.peer)
        except OSError:
            return None

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()


def open_link(
    url: str,
    system_id: int,
    component_id: int,
    *,
    signing: LinkSigning | None = None,
    pin_system: int | None = None,
    security: LinkSecurity | None = None,
) -> Connection:
    """A connection for ``url`` (``udpin:``, ``udpout:``, ``tcp:``, serial ...).

    signing: give only frames with a good signature (:class:`ScreenedLink`).
    pin_system: on a ``udpin:HOST:PORT`` URL, a :class:`PinnedUdpLink` pinned to the first
        peer sending this system's (authenticated) HEARTBEAT.
    security: the counters the link fills (:class:`LinkSecurity`).
    """
    sec = security if security is not None else LinkSecurity()
    if pin_system is not None and url.startswith("udpin:"):
        host, _, port = url[len("udpin:") :].rpartition(":")
        try:
            port_n = int(port)
        except ValueError:
            raise ValueError(f"{url}: expected udpin:HOST:PORT") from None
        return PinnedUdpLink(host or "0.0.0.0", port_n, pin_system, signing=signing, security=sec)
    from pymavlink import mavutil  # imported late: it reads MAVLINK20 at import

    conn: Connection = mavutil.mavlink_connection(
        url, source_system=system_id, source_component=component_id, dialect="common"
    )
    if signing is not None:
        return ScreenedLink(conn, signing, sec)
    return conn


def receive_all(conn: Connection, stats: LinkStats) -> Iterator[Message]:
    """Every message waiting on the connection, now; malformed packets are counted, not given."""
    while True:
        m = conn.recv_msg()
        if m is None:
            return
        if m.get_type() == "BAD_DATA":
            stats.bad_packets += 1
            continue
        stats.packets_received += 1
        yield m


def wait_readable(conn: Connection, timeout_s: float) -> None:
    """Block until the connection has bytes or timeout_s (s) passes."""
    fd = getattr(conn, "fd", None)
    if fd is None:
        time.sleep(max(timeout_s, 0.0))
        return
    select.select([fd], [], [], max(timeout_s, 0.0))
