"""The MAVLink link plumbing shared by every loop that owns a connection.

The simulated autopilot (:func:`firmware_sim.mavlink.vehicle.run_vehicle`), the offboard client
(:func:`firmware_sim.mavlink.offboard.run_offboard`) and the fleet bridge
(:class:`firmware_sim.bridge.BridgeRunner`) each open a pymavlink connection, drain what has
arrived, encode what they send under their own header, and sleep until the link is readable.
The state machines never touch a link; only these helpers do.
"""

from __future__ import annotations

import select
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Protocol

from firmware_sim.mavlink import packets as pk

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
    """Encodes messages for one link under one sender header, keeping the sequence number."""

    def __init__(self, system_id: int, component_id: int, write: Callable[[bytes], object]):
        self.system_id = system_id
        self.component_id = component_id
        self.seq = 0
        self._write = write
        self.sent = 0

    def send(self, msgs: Iterable[Message]) -> None:
        """Encode and write each message in order."""
        for m in msgs:
            self._write(pk.encode(m, pk.LinkHeader(self.system_id, self.component_id, self.seq)))
            self.seq = (self.seq + 1) & 0xFF
            self.sent += 1


def open_link(url: str, system_id: int, component_id: int) -> Connection:
    """A pymavlink connection for ``url`` (``udpin:``, ``udpout:``, ``tcp:``, serial ...)."""
    from pymavlink import mavutil  # imported late: it reads MAVLINK20 at import

    return mavutil.mavlink_connection(
        url, source_system=system_id, source_component=component_id, dialect="common"
    )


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
