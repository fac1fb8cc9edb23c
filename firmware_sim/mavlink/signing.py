"""MAVLink 2 message signing: keys, timestamps, signing and checking frames (pure but for files).

A signed MAVLink 2 frame has bit 0 of ``incompat_flags`` set and a 13-byte block after its CRC:
``link_id`` (1 byte), ``timestamp`` (6 bytes, little-endian, units of 10 us since 2015-01-01
00:00:00 UTC) and ``signature`` (6 bytes): the first 6 bytes of SHA-256(secret key (32 bytes) +
header + payload + CRC + link_id + timestamp).  The receiver accepts a frame only with a good
signature and a timestamp above the last one of its *stream* (link_id, system, component); a new
stream's first timestamp may be at most one minute behind the receiver's own.  Each side sends
with timestamps that never decrease and are at least the largest it has accepted.

- Keys: :func:`parse_signing_key` (32 raw bytes, or 64 hex characters), :func:`load_signing_key`
  (a file, refused when group or others may read it), :func:`write_signing_key` (a new random
  key, mode 0600), :func:`key_fingerprint` (what logs name instead of the key: never the key).
- Frames: :func:`sign_frame` and :func:`signature_block` / :func:`signature_matches` are pure.
- :class:`LinkSigning`: one link's signing state (its outgoing timestamp and link id, the
  timestamps of the streams it accepted); :meth:`LinkSigning.check` says why a frame is refused.

pymavlink's own signing (``mavfile.setup_signing``) is not used for checking: it records a
stream's timestamp before it checks the signature (a forged frame with a far-future timestamp
would then lock the real sender's stream out), and it raises before the message is parsed, so
a refusal could not be named.  Frames are encoded by :func:`firmware_sim.mavlink.packets.encode`
and signed here.
"""

from __future__ import annotations

import hashlib
import os
import secrets
import stat
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from firmware_sim.mavlink import packets as pk

KEY_BYTES = 32
"""A MAVLink 2 signing key's length, bytes."""

SIGNING_EPOCH_UNIX_S = 1_420_070_400
"""2015-01-01 00:00:00 UTC, s since the Unix epoch: the signing timestamps' zero."""

TICKS_PER_S = 100_000
"""Signing timestamp units per second (10 us each)."""

NEW_STREAM_WINDOW_TICKS = 60 * TICKS_PER_S
"""A new stream's first timestamp may be this far behind ours (one minute), 10 us units."""

SIGNATURE_BLOCK_BYTES = 13
"""link_id (1) + timestamp (6) + signature (6), bytes."""

IFLAG_SIGNED = 0x01
"""MAVLINK_IFLAG_SIGNED: bit 0 of ``incompat_flags``."""

MAX_STREAMS = 256
"""Streams (link_id, system, component) whose last timestamp a link remembers; the oldest is
forgotten beyond this (only frames with a good signature create streams)."""

DEFAULT_LINK_ID = 1
"""The link id our links sign with (stable for the process's life: the receiver's replay
protection is per link id)."""

UNSIGNED = "unsigned"
BAD_SIGNATURE = "bad signature"
STALE = "old timestamp"
"""The reasons :meth:`LinkSigning.check` gives: no signature, a wrong one, a replayed or
too old timestamp."""


class SigningKeyError(ValueError):
    """A signing key (or its file) is unusable; the message names the option and the fix."""


def parse_signing_key(data: bytes, what: str = "--signing-key") -> bytes:
    """The 32-byte key held in data: exactly 32 raw bytes, or 64 hex characters (surrounding
    whitespace and a trailing newline allowed).  Raises :class:`SigningKeyError` naming what."""
    if len(data) == KEY_BYTES:
        return bytes(data)
    text = data.strip()
    if len(text) == 2 * KEY_BYTES:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise SigningKeyError(
        f"{what}: a MAVLink signing key is 32 bytes, written as 64 hex characters (or the 32 raw "
        f"bytes); got {len(data)} bytes that are neither (make one with fleet vehicle "
        "--write-signing-key PATH)"
    )


def load_signing_key(path: str | os.PathLike[str], what: str = "--signing-key") -> bytes:
    """The key in the file at path (:func:`parse_signing_key`).

    Refused (:class:`SigningKeyError`) when the file can be read by its group or by others (the
    key is a secret: ``chmod 600 PATH``) or cannot be read.
    """
    p = Path(path)
    try:
        mode = p.stat().st_mode
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise SigningKeyError(
                f"{what}: {p} is readable by its group or others (mode {stat.S_IMODE(mode):04o}); "
                f"a signing key is a secret: chmod 600 {p}"
            )
        data = p.read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"{what}: cannot read {p}: {exc.strerror or exc}") from None
    return parse_signing_key(data, f"{what} {p}")


def write_signing_key(path: str | os.PathLike[str], key: bytes | None = None) -> bytes:
    """Write a key (a new random one when key is None) to a new file at path as 64 hex
    characters and a newline, mode 0600; returns the key.  An existing file is not overwritten
    (:class:`SigningKeyError`)."""
    k = secrets.token_bytes(KEY_BYTES) if key is None else parse_signing_key(key, "key")
    p = Path(path)
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise SigningKeyError(
            f"--write-signing-key: {p} exists; remove it first or give another path (a key in "
            "use is not replaced by accident)"
        ) from None
    except OSError as exc:
        raise SigningKeyError(f"--write-signing-key: cannot create {p}: {exc.strerror}") from None
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(k.hex() + "\n")
    os.chmod(p, 0o600)  # whatever the umask
    return k


def key_fingerprint(key: bytes) -> str:
    """A short name for a key, safe to log: the first 8 hex characters of SHA-256 of
    "mavlink-signing" + key (the key itself is never logged)."""
    return hashlib.sha256(b"mavlink-signing" + key).hexdigest()[:8]


def signing_timestamp(unix_s: float) -> int:
    """The signing timestamp (10 us units since 2015-01-01 UTC) of a time in s since the Unix
    epoch (0 before 2015)."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * TICKS_PER_S))


def _crc(buf: bytes) -> int:
    """CRC-16/MCRF4XX (X.25) of buf, as MAVLink computes it."""
    crc = 0xFFFF
    for b in buf:
        tmp = b ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


def sign_frame(frame: bytes, key: bytes, link_id: int, timestamp: int) -> bytes:
    """A MAVLink 2 frame signed: its signed flag set, its CRC recomputed, the signature block
    appended.

    frame: one whole unsigned MAVLink 2 frame (starting 0xFD), as
        :func:`firmware_sim.mavlink.packets.encode` gives.
    key: the 32-byte key.  link_id: 0..255.  timestamp: 10 us units since 2015-01-01, < 2^48.
    """
    if len(key) != KEY_BYTES:
        raise SigningKeyError(f"key: must be {KEY_BYTES} bytes, got {len(key)}")
    if not 0 <= link_id <= 255:
        raise pk.PacketError(f"link_id: must be in 0..255, got {link_id}")
    if not 0 <= timestamp < 1 << 48:
        raise pk.PacketError(f"timestamp: must be in 0..2^48-1 (10 us units), got {timestamp}")
    if len(frame) < 12 or frame[0] != 0xFD:
        raise pk.PacketError("frame: not a MAVLink 2 frame (starts with 0xFD, >= 12 bytes)")
    if frame[2] & IFLAG_SIGNED:
        raise pk.PacketError("frame: already signed")
    length = frame[1]
    if len(frame) != 10 + length + 2:
        raise pk.PacketError(f"frame: {len(frame)} bytes, its header says {10 + length + 2}")
    msg_id = frame[7] | (frame[8] << 8) | (frame[9] << 16)
    kind = pk.mav.mavlink_map.get(msg_id)
    if kind is None:
        raise pk.PacketError(f"frame: message id {msg_id} is not in the common dialect")
    body = bytearray(frame[: 10 + length])
    body[2] |= IFLAG_SIGNED
    crc = _crc(bytes(body[1:]) + bytes([kind.crc_extra]))
    signed = bytes(body) + struct.pack("<H", crc) + bytes([link_id])
    signed += timestamp.to_bytes(6, "little")
    return signed + hashlib.sha256(key + signed).digest()[:6]


@dataclass(frozen=True)
class SignatureBlock:
    """The signature block of a signed frame."""

    link_id: int
    """The sender's link id, 0..255."""
    timestamp: int
    """10 us units since 2015-01-01 UTC."""
    signature: bytes
    """6 bytes."""


def signature_block(frame: bytes) -> SignatureBlock | None:
    """The signature block of a whole MAVLink 2 frame, or None when it is not signed."""
    if len(frame) < 10 + SIGNATURE_BLOCK_BYTES or frame[0] != 0xFD or not frame[2] & IFLAG_SIGNED:
        return None
    b = frame[-SIGNATURE_BLOCK_BYTES:]
    return SignatureBlock(b[0], int.from_bytes(b[1:7], "little"), bytes(b[7:]))


def signature_matches(frame: bytes, key: bytes) -> bool:
    """True when a signed frame's signature is the one key gives (timestamp not checked)."""
    if signature_block(frame) is None:
        return False
    return hashlib.sha256(key + bytes(frame[:-6])).digest()[:6] == bytes(frame[-6:])


class LinkSigning:
    """One link's signing: it signs what the link sends and checks what it receives.

    key: the 32-byte secret.  link_id: the id this side signs with (0..255, stable).
    clock: wall clock, s since the Unix epoch (the timestamps' source).
    """

    def __init__(
        self,
        key: bytes,
        *,
        link_id: int = DEFAULT_LINK_ID,
        clock: Callable[[], float] = time.time,
    ) -> None:
        if len(key) != KEY_BYTES:
            raise SigningKeyError(f"key: must be {KEY_BYTES} bytes, got {len(key)}")
        if not 0 <= link_id <= 255:
            raise SigningKeyError(f"link_id: must be in 0..255, got {link_id}")
        self._key = bytes(key)
        self.link_id = link_id
        self.clock = clock
        self.timestamp = signing_timestamp(clock())
        """The last timestamp sent or accepted, 10 us units."""
        self._streams: dict[tuple[int, int, int], int] = {}
        self.fingerprint = key_fingerprint(key)
        """:func:`key_fingerprint` of the key (for logs)."""

    def __repr__(self) -> str:  # never the key
        return f"LinkSigning(key {self.fingerprint}, link_id {self.link_id})"

    def next_timestamp(self) -> int:
        """The timestamp for the next frame sent: the clock's, and above every one used or
        accepted before (10 us units)."""
        self.timestamp = max(self.timestamp + 1, signing_timestamp(self.clock()))
        return self.timestamp

    def sign(self, frame: bytes) -> bytes:
        """frame (unsigned MAVLink 2) signed with the next timestamp."""
        return sign_frame(frame, self._key, self.link_id, self.next_timestamp())

    def check(self, frame: bytes, src_system: int, src_component: int) -> str | None:
        """None when a received frame is accepted, else why not: :data:`UNSIGNED`,
        :data:`BAD_SIGNATURE` or :data:`STALE` (a timestamp not above its stream's last, or a
        new stream's more than a minute behind ours).  Only an accepted frame moves its
        stream's timestamp and ours."""
        block = signature_block(frame)
        if block is None:
            return UNSIGNED
        if not signature_matches(frame, self._key):
            return BAD_SIGNATURE
        stream = (block.link_id, src_system, src_component)
        last = self._streams.get(stream)
        now = max(self.timestamp, signing_timestamp(self.clock()))
        if last is not None and block.timestamp <= last:
            return STALE
        if last is None and block.timestamp + NEW_STREAM_WINDOW_TICKS < now:
            return STALE
        if last is None and len(self._streams) >= MAX_STREAMS:
            del self._streams[next(iter(self._streams))]
        self._streams[stream] = block.timestamp
        self.timestamp = max(self.timestamp, block.timestamp)
        return None
