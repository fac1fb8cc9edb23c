"""Wire formats shared by the server and the agents: pure builders and parsers, no I/O.

Everything that crosses Zenoh is defined here, once, and both sides import it:

- key expressions under one fleet prefix (:func:`map_key`, :func:`telemetry_key`, ...);
- the signed map envelope: the motion map's wire dictionary plus the fleet, the mission id, the
  absolute start time, the plan version and the validity end, signed with Ed25519
  (:func:`build_map_envelope`, :func:`open_map_envelope`, or :func:`parse_map_envelope` then
  :func:`verify_map_envelope`);
- the signed stop envelope (pause, abort): the tiny (mission, version, t_h) from which every
  agent computes the same certified stop, :func:`firmware_sim.stop.plan_stop`
  (:func:`build_stop_envelope`, :func:`open_stop_envelope`); it travels on the map key, as the
  withdraw does;
- telemetry samples and rejected-map notices, published by agents
  (:func:`build_telemetry`, :func:`build_map_rejected`, :func:`parse_agent_message`);
- violations, published by the checker (:func:`build_violation`, :func:`parse_violation`);
- the server's time answers (:func:`build_time_reply`, :func:`parse_time_reply`), from which
  agents estimate their clock offset (:mod:`firmware_sim.clock`).

Each message's layout is one strict ``msgspec.Struct`` (unknown keys refused, no coercion: a
bool is not a number, a float is not an integer; JSON cannot carry NaN and numbers beyond the
float range are refused), used to decode it and to encode it; decoding errors name the field
(``telemetry.pos[1]: Expected `float`, got `str```).  The public value objects
(:class:`TelemetrySample`, :class:`MapRejected`, :class:`Violation`, :class:`MapEnvelope`) stay
frozen dataclasses.  Messages are written as compact canonical JSON (keys sorted, no spaces,
UTF-8, shortest round-trip floats, no NaN), so one value has one byte string;
``tests/firmware_sim/golden/`` pins those bytes.

Signature scheme (envelope version 2): the envelope carries the body's bytes as sent, base64
encoded, and a detached Ed25519 signature (RFC 8032, deterministic) over exactly
``SIGNING_DOMAIN + body bytes``.  A verifier checks the signature over the bytes it received,
then parses them; nobody re-serialises anything, so the signer's JSON writer need not be
reproduced byte for byte.  ``key_id`` (the first 16 hex digits of the SHA-256 of the raw 32-byte
public key) lets a receiver tell a wrongly keyed map from a tampered one.  Version 1 envelopes
(a signature over a re-serialised body) are refused.  The map envelope's size depends on the
number of phases, never on the number of agents: agents derive their own setpoints from the map
and their reference positions.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import hashlib
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import chain
from typing import Annotated, Any, Final, Literal, get_args

import msgspec
import numpy as np
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

from firmware_sim.motion_map import MapFormatError, MotionMap

ENVELOPE_FORMAT = "continuum-fleet/map-envelope"
"""The ``format`` tag of a map envelope."""

ENVELOPE_VERSION: Final = 2
"""The version of the envelope's layout: 2 signs the body's bytes as sent (1, retired, signed a
re-serialisation of the body)."""

SIGNING_DOMAIN = b"continuum-fleet/map-envelope/v2\n"
"""Prefix of the signed bytes, so a signature over a map can never be replayed as anything else
(nor as another envelope version)."""

TELEMETRY_VERSION: Final = 2
"""The version of the telemetry, rejected-map and violation layouts: 2 added the telemetry's
``clock_offset_s`` and ``clock_unc_s``, the states ``unsynced`` and ``missed_start`` and the
violation check ``clock`` (1, retired, had none of them)."""

KIND_MAP = "map"
"""Envelope kind: fly this map."""
KIND_WITHDRAW = "withdraw"
"""Envelope kind: the mission is aborted; hold where you are."""
ENVELOPE_KINDS = (KIND_MAP, KIND_WITHDRAW)

STOP_ENVELOPE_FORMAT = "continuum-fleet/stop-envelope"
"""The ``format`` tag of a stop envelope (same frame as a map envelope, version 2)."""

STOP_SIGNING_DOMAIN = b"continuum-fleet/stop-envelope/v2\n"
"""Prefix of a stop's signed bytes: a signature over a map (or anything else) can never be
replayed as a stop, nor a stop's as a map."""

STOP_PAUSE = "pause"
"""Stop kind: stop and hold at rest (``paused``); a later map version (resume) flies on."""
STOP_ABORT = "abort"
"""Stop kind: stop and hold at rest (``stopped``); the mission is over."""
STOP_KINDS = (STOP_PAUSE, STOP_ABORT)

STATE_IDLE = "idle"
"""No verified map yet: the agent holds where it is."""
STATE_WAITING = "waiting"
"""Map held, before its start time: the agent holds where it is (it never flies to its
reference on its own)."""
STATE_FLYING = "flying"
"""Between the map's start and end: the agent tracks its setpoint."""
STATE_AT_GOAL = "at_goal"
"""After the map's end: the agent holds the final pose (its goal)."""
STATE_EXPIRED = "expired"
"""The map's validity ended with no renewal: the agent performs the certified stop
``plan_stop(map, t_expiry)`` by itself (t_expiry: the validity end in mission time), flying its
stop setpoints to rest on its own path, then holds there."""
STATE_WITHDRAWN = "withdrawn"
"""The mission was withdrawn (aborted): the agent holds where it was."""
STATE_UNSYNCED = "unsynced"
"""The agent's offset to the server's clock is unknown, or beyond its bound: it does not join
a mission and holds where it is."""
STATE_MISSED_START = "missed_start"
"""At the mission's t = 0 (or at its first map after t = 0) the agent was farther than its
tracking budget from its setpoint: it does not join this mission and holds where it is."""
STATE_STOPPING = "stopping"
"""A signed stop (pause or abort) of the map held: from its common mission time t_h on, the agent
flies the stop's setpoints (:func:`firmware_sim.stop.stop_setpoint`), slowing to rest on its own
certified path."""
STATE_PAUSED = "paused"
"""A pause's stop has come to rest: the agent holds the stop's rest pose (its setpoint) and takes
a newer map version (a resume, a chained mission)."""
STATE_STOPPED = "stopped"
"""An abort's stop has come to rest: the agent holds the stop's rest pose (its setpoint)."""
STATE_LANDING = "landing"
"""After the end of a map whose ``end`` is ``"land"``: the autopilot lands the vehicle straight
down from the map's final pose (PX4: MAV_CMD_NAV_LAND).  The setpoint is the final pose's xy
on the ground; the tracking error is horizontal (the descent is the autopilot's, not the
map's)."""
STATE_LANDED = "landed"
"""Such a landing has ended: the vehicle is on the ground (disarmed, or disarming); setpoint
and tracking error as in ``landing``."""
STATE_LEADERS_LOST = "leaders_lost"
"""A follower (leaders mode) whose leaders fell silent with no complete set left: it brakes on
the line of its last setpoint velocity and holds (uncertified; docs/leaders.md)."""
AGENT_STATES = (
    STATE_IDLE,
    STATE_WAITING,
    STATE_FLYING,
    STATE_AT_GOAL,
    STATE_EXPIRED,
    STATE_WITHDRAWN,
    STATE_UNSYNCED,
    STATE_MISSED_START,
    STATE_STOPPING,
    STATE_PAUSED,
    STATE_STOPPED,
    STATE_LANDING,
    STATE_LANDED,
    STATE_LEADERS_LOST,
)

MAP_STATES = (
    STATE_FLYING,
    STATE_AT_GOAL,
    STATE_STOPPING,
    STATE_PAUSED,
    STATE_STOPPED,
    STATE_EXPIRED,
)
"""States of an agent that flies the map or its certified stop (a leader streams in them, a
follower mirrors them)."""

AgentState = Literal[
    "idle",
    "waiting",
    "flying",
    "at_goal",
    "expired",
    "withdrawn",
    "unsynced",
    "missed_start",
    "stopping",
    "paused",
    "stopped",
    "landing",
    "landed",
    "leaders_lost",
]
"""The type of a telemetry ``state``: one of :data:`AGENT_STATES`."""

COMMAND_FORCE = "force"
"""Telemetry ``cmd_kind`` of a 2-D point mass: the command is a force, N."""
COMMAND_THRUST = "thrust"
"""Telemetry ``cmd_kind`` of a 3-D multirotor: the command is a thrust vector, N."""

CommandKind = Literal["force", "thrust"]
"""The type of a telemetry ``cmd_kind``."""

ViolationCheck = Literal[
    "separation",
    "force",
    "thrust_max",
    "thrust_min",
    "tracking",
    "domain",
    "obstacle",
    "silent",
    "vanished",
    "clock",
    "leader_stream",
]
"""The type of a violation's ``check`` (``leader_stream``: leaders mode, a leader streamed a
state off the plan)."""

VIOLATION_CHECKS: tuple[str, ...] = get_args(ViolationCheck)
"""The checker's violation kinds (a refused map is an agent's notice, not a violation)."""


class WireFormatError(ValueError):
    """A message is malformed; the text names the field and what would fix it."""


class KeyExprError(ValueError):
    """A fleet, mission or agent name cannot be used in a key expression."""


class SignatureError(ValueError):
    """A map envelope is unsigned, tampered or signed with another key.

    ``reason`` is one of ``"unsigned"``, ``"wrong_key"``, ``"bad_signature"``.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


# -- field types and the codec ------------------------------------------------------------------

_FLOAT_MAX = sys.float_info.max

FiniteFloat = Annotated[float, msgspec.Meta(ge=-_FLOAT_MAX, le=_FLOAT_MAX)]
"""A finite number (an integer is accepted and read as a float; a bool is not a number)."""
Vector = Annotated[tuple[FiniteFloat, ...], msgspec.Meta(min_length=2, max_length=3)]
"""2 or 3 finite numbers."""
Name = Annotated[str, msgspec.Meta(min_length=1)]
"""A non-empty string."""

_ENCODER = msgspec.json.Encoder(order="sorted")
"""Writes canonical JSON: every object's keys sorted (struct fields and tags included)."""


def _schema_error(exc: msgspec.MsgspecError, what: str) -> WireFormatError:
    """A msgspec decoding error as a :class:`WireFormatError` whose text starts with the field:
    ``telemetry.pos[1]: Expected `float`, got `str```."""
    detail, sep, path = str(exc).partition(" - at `")
    where = what + path.rstrip("`")[1:] if sep else what
    if not isinstance(exc, msgspec.ValidationError):
        return WireFormatError(f"{what}: payload is not JSON ({detail}); expected a {what} object")
    if detail.startswith("Object contains unknown field "):
        name = detail.removeprefix("Object contains unknown field ")
        return WireFormatError(
            f"{where}: unknown keys [{name}]; this build reads no such field (remove it, or "
            "upgrade the receiver)"
        )
    return WireFormatError(f"{where}: {detail}")


def _refuse_non_finite(value: Any, path: str) -> None:
    """Raise :class:`WireFormatError` naming the first NaN or infinity in a JSON-like value."""
    if isinstance(value, float):
        if not math.isfinite(value):
            raise WireFormatError(f"{path}: {value} is not a finite number; JSON cannot carry it")
    elif isinstance(value, dict):
        for k, v in value.items():
            _refuse_non_finite(v, f"{path}.{k}")
    elif isinstance(value, list | tuple):
        for i, v in enumerate(value):
            _refuse_non_finite(v, f"{path}[{i}]")


def _encode(message: msgspec.Struct, what: str) -> bytes:
    """A message struct's canonical JSON; a string that is not valid Unicode (a lone surrogate,
    which UTF-8 cannot hold) is a :class:`WireFormatError` naming the fields it may be in."""
    try:
        return _ENCODER.encode(message)
    except UnicodeEncodeError:
        raise WireFormatError(f"{what}: a string is not valid Unicode (lone surrogate)") from None


# -- canonical JSON -----------------------------------------------------------------------------


def canonical_json(value: Any) -> bytes:
    """The one byte string of a JSON value: sorted keys, no spaces, UTF-8, no NaN/inf.

    Raises :class:`WireFormatError` naming the field for values JSON cannot hold (NaN, inf,
    non-string keys, objects that are not JSON).
    """
    _refuse_non_finite(value, "$")
    try:
        return _ENCODER.encode(value)
    except (TypeError, ValueError) as exc:
        raise WireFormatError(f"value is not JSON ({exc}); use numbers, strings, lists") from None


# -- key expressions ----------------------------------------------------------------------------

_FORBIDDEN_CHARS = set("/*$?#@ \t\r\n")


def check_name(name: str, what: str) -> str:
    """Return name if it can be one key-expression chunk; else raise :class:`KeyExprError`.

    name: a fleet, mission or agent name: non-empty, no ``/ * $ ? # @`` or whitespace.
    what: the field's name for the message (``"agent_id"``).
    """
    if not isinstance(name, str) or not name:
        raise KeyExprError(f"{what}: must be a non-empty string, got {name!r}")
    bad = sorted(set(name) & _FORBIDDEN_CHARS)
    if bad:
        raise KeyExprError(
            f"{what}: {name!r} contains {bad}; use letters, digits, '-', '_' or '.' only"
        )
    return name


def fleet_prefix(fleet: str) -> str:
    """``fleet/<fleet>``: the prefix of every key of one fleet."""
    return f"fleet/{check_name(fleet, 'fleet')}"


def map_key(fleet: str, mission_id: str) -> str:
    """``fleet/<fleet>/missions/<mission_id>/map``: where a mission's map envelope is put."""
    return f"{fleet_prefix(fleet)}/missions/{check_name(mission_id, 'mission_id')}/map"


def all_maps_key(fleet: str) -> str:
    """``fleet/<fleet>/missions/*/map``: agents subscribe to and query this."""
    return f"{fleet_prefix(fleet)}/missions/*/map"


def telemetry_key(fleet: str, agent_id: str) -> str:
    """``fleet/<fleet>/agents/<agent_id>/telemetry``: one agent's telemetry and notices."""
    return f"{fleet_prefix(fleet)}/agents/{check_name(agent_id, 'agent_id')}/telemetry"


def all_telemetry_key(fleet: str) -> str:
    """``fleet/<fleet>/agents/*/telemetry``: the checker subscribes to this."""
    return f"{fleet_prefix(fleet)}/agents/*/telemetry"


def alive_key(fleet: str, agent_id: str) -> str:
    """``fleet/<fleet>/agents/<agent_id>/alive``: one agent's liveliness token."""
    return f"{fleet_prefix(fleet)}/agents/{check_name(agent_id, 'agent_id')}/alive"


def all_alive_key(fleet: str) -> str:
    """``fleet/<fleet>/agents/*/alive``: the checker's liveliness subscription."""
    return f"{fleet_prefix(fleet)}/agents/*/alive"


def violations_key(fleet: str) -> str:
    """``fleet/<fleet>/violations``: the checker publishes every violation here."""
    return f"{fleet_prefix(fleet)}/violations"


def time_key(fleet: str) -> str:
    """``fleet/<fleet>/time``: the server's time queryable (agents estimate their clock offset
    from its answers)."""
    return f"{fleet_prefix(fleet)}/time"


def agent_from_key(key: str) -> str:
    """The agent id in ``fleet/<fleet>/agents/<agent>/...``; raises :class:`KeyExprError`."""
    parts = str(key).split("/")
    if len(parts) < 5 or parts[0] != "fleet" or parts[2] != "agents":
        raise KeyExprError(f"key {key!r}: expected fleet/<fleet>/agents/<agent>/...")
    return parts[3]


# -- keys ---------------------------------------------------------------------------------------


def public_key_bytes(key: Ed25519PublicKey | Ed25519PrivateKey) -> bytes:
    """The raw 32-byte Ed25519 public key of a public or private key."""
    if isinstance(key, Ed25519PrivateKey):
        key = key.public_key()
    return key.public_bytes(Encoding.Raw, PublicFormat.Raw)


def key_id(key: Ed25519PublicKey | Ed25519PrivateKey | bytes) -> str:
    """The first 16 hex digits of SHA-256 over the raw 32-byte public key."""
    raw = key if isinstance(key, bytes) else public_key_bytes(key)
    return hashlib.sha256(raw).hexdigest()[:16]


def encode_public_key(key: Ed25519PublicKey | Ed25519PrivateKey) -> str:
    """The public key as agents are given it: base64 of the raw 32 bytes (44 characters)."""
    return base64.b64encode(public_key_bytes(key)).decode("ascii")


def decode_public_key(text: str) -> Ed25519PublicKey:
    """Parse :func:`encode_public_key`'s output (base64 or 64 hex digits of the raw key).

    Raises :class:`WireFormatError` naming the fix when the text is not a 32-byte key.
    """
    text = text.strip()
    raw: bytes | None = None
    if len(text) == 64:
        try:
            raw = bytes.fromhex(text)
        except ValueError:
            raw = None
    if raw is None:
        try:
            raw = base64.b64decode(text, validate=True)
        except (binascii.Error, ValueError):
            raw = b""
    if len(raw) != 32:
        raise WireFormatError(
            "public_key: expected the base64 (or hex) of a raw 32-byte Ed25519 public key, as in "
            "the server's data dir file fleet_ed25519.pub"
        )
    return Ed25519PublicKey.from_public_bytes(raw)


# -- the map envelope ---------------------------------------------------------------------------


class _EnvelopeHead(msgspec.Struct):
    """The two keys read before anything else, so a foreign or retired layout is named as such
    rather than as its first unexpected field."""

    format: Any = None
    version: Any = None


class _EnvelopeFrame(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """The envelope as sent: the body's bytes (base64) and the detached signature over them."""

    format: str
    version: int
    body: Name
    key_id: str | None = None
    signature: str | None = None


class _EnvelopeBody(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """The signed body, parsed only after its bytes verified (or by :func:`parse_map_envelope`,
    which says it does not verify)."""

    kind: Literal["map", "withdraw"]
    fleet: str
    mission_id: str
    plan_version: Annotated[int, msgspec.Meta(ge=1)]
    start_time_unix_s: FiniteFloat
    valid_until_unix_s: FiniteFloat
    map: dict[str, Any] | None


class _EnvelopeIds(msgspec.Struct):
    """What a refused envelope claims to be, for the refusal notice (never trusted)."""

    mission_id: Any = None
    plan_version: Any = None


_FRAME_DECODER = msgspec.json.Decoder(_EnvelopeFrame)
_HEAD_DECODER = msgspec.json.Decoder(_EnvelopeHead)
_BODY_DECODER = msgspec.json.Decoder(_EnvelopeBody)
_IDS_DECODER = msgspec.json.Decoder(_EnvelopeIds)


@dataclass(frozen=True)
class MapEnvelope:
    """A parsed map envelope (verified only if it came from :func:`open_map_envelope`)."""

    kind: str
    """``"map"`` (fly it) or ``"withdraw"`` (abort; hold where you are)."""
    fleet: str
    """The fleet name."""
    mission_id: str
    """The mission id."""
    plan_version: int
    """Plan version, >= 1, strictly increasing per fleet; agents refuse older or equal ones."""
    start_time_unix_s: float
    """Absolute start of the map (t = 0), s since the Unix epoch, UTC; for a withdraw, when it
    was issued."""
    valid_until_unix_s: float
    """Validity end, s since the Unix epoch; after it, with no renewal, agents hold where they
    are."""
    map_dict: dict[str, Any] | None
    """The motion map's wire dictionary (``MotionMap.to_dict()``); None for a withdraw."""
    key_id: str | None
    """The signer's key id (see :func:`key_id`); None when unsigned."""
    signature: bytes | None
    """The 64-byte Ed25519 signature over :attr:`signed_bytes`; None when unsigned."""
    body_bytes: bytes
    """The body's JSON bytes exactly as sent (the fields above were read from them)."""

    def body(self) -> dict[str, Any]:
        """The body object (what :attr:`body_bytes` holds)."""
        return {
            "kind": self.kind,
            "fleet": self.fleet,
            "mission_id": self.mission_id,
            "plan_version": self.plan_version,
            "start_time_unix_s": self.start_time_unix_s,
            "valid_until_unix_s": self.valid_until_unix_s,
            "map": self.map_dict,
        }

    @property
    def signed_bytes(self) -> bytes:
        """``SIGNING_DOMAIN + body_bytes``: what the signature covers."""
        return SIGNING_DOMAIN + self.body_bytes

    def motion_map(self) -> MotionMap:
        """The map as a :class:`MotionMap`; raises :class:`WireFormatError` for a withdraw or a
        malformed map."""
        if self.map_dict is None:
            raise WireFormatError(f"envelope kind {self.kind!r} carries no map")
        try:
            return MotionMap.from_dict(self.map_dict)
        except MapFormatError as exc:
            raise WireFormatError(f"map: {exc}") from None


def _number(data: dict[str, Any], key: str, what: str) -> float:
    v = data.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise WireFormatError(f"{what}.{key}: expected a finite number, got {v!r}")
    return float(v)


def _checked_body(
    *,
    kind: str,
    fleet: str,
    mission_id: str,
    plan_version: int,
    start_time_unix_s: float,
    valid_until_unix_s: float,
    map_dict: dict[str, Any] | None,
    body_bytes: bytes | None,
) -> MapEnvelope:
    """The unsigned envelope of these fields, checked (raises :class:`WireFormatError` or
    :class:`KeyExprError` naming the field); body_bytes None: write them (canonical JSON)."""
    if kind not in ENVELOPE_KINDS:
        raise WireFormatError(f"kind: expected one of {ENVELOPE_KINDS}, got {kind!r}")
    check_name(fleet, "fleet")
    check_name(mission_id, "mission_id")
    if isinstance(plan_version, bool) or not isinstance(plan_version, int) or plan_version < 1:
        raise WireFormatError(f"plan_version: expected an integer >= 1, got {plan_version!r}")
    times = {"start_time_unix_s": start_time_unix_s, "valid_until_unix_s": valid_until_unix_s}
    start = _number(times, "start_time_unix_s", "envelope")
    until = _number(times, "valid_until_unix_s", "envelope")
    if until < start:
        raise WireFormatError(
            f"valid_until_unix_s ({until}) is before start_time_unix_s ({start}); "
            "give a validity end at or after the start"
        )
    if kind == KIND_MAP:
        if not isinstance(map_dict, dict):
            raise WireFormatError("map: a map envelope needs the map's wire dictionary")
        try:
            MotionMap.from_dict(map_dict)
        except MapFormatError as exc:
            raise WireFormatError(f"map: {exc}") from None
    elif map_dict is not None:
        raise WireFormatError("map: a withdraw envelope carries no map; pass None")
    env = MapEnvelope(
        kind=kind,
        fleet=fleet,
        mission_id=mission_id,
        plan_version=plan_version,
        start_time_unix_s=start,
        valid_until_unix_s=until,
        map_dict=map_dict,
        key_id=None,
        signature=None,
        body_bytes=b"" if body_bytes is None else body_bytes,
    )
    if body_bytes is None:
        env = dataclasses.replace(env, body_bytes=canonical_json(env.body()))
    return env


def envelope_body(
    *,
    kind: str,
    fleet: str,
    mission_id: str,
    plan_version: int,
    start_time_unix_s: float,
    valid_until_unix_s: float,
    map_dict: dict[str, Any] | None,
) -> MapEnvelope:
    """An unsigned envelope, its fields checked (raises :class:`WireFormatError` or
    :class:`KeyExprError` naming the field), its body bytes written as canonical JSON.

    plan_version: >= 1.  start_time_unix_s, valid_until_unix_s: s since the Unix epoch, with
    valid_until_unix_s >= start_time_unix_s.  map_dict: ``MotionMap.to_dict()``, or None for a
    withdraw.
    """
    return _checked_body(
        kind=kind,
        fleet=fleet,
        mission_id=mission_id,
        plan_version=plan_version,
        start_time_unix_s=start_time_unix_s,
        valid_until_unix_s=valid_until_unix_s,
        map_dict=map_dict,
        body_bytes=None,
    )


def sign_envelope(envelope: MapEnvelope, private_key: Ed25519PrivateKey) -> MapEnvelope:
    """The envelope signed with private_key: an Ed25519 signature over ``SIGNING_DOMAIN`` and
    the body's bytes (deterministic: same key, same bytes)."""
    signature = private_key.sign(envelope.signed_bytes)
    return dataclasses.replace(envelope, key_id=key_id(private_key), signature=signature)


def encode_envelope(envelope: MapEnvelope) -> bytes:
    """The envelope's payload bytes: canonical JSON of ``format``, ``version``, ``body`` (the
    body bytes, base64) and, when signed, ``key_id`` and ``signature`` (base64)."""
    msg: dict[str, Any] = {
        "format": ENVELOPE_FORMAT,
        "version": ENVELOPE_VERSION,
        "body": base64.b64encode(envelope.body_bytes).decode("ascii"),
    }
    if envelope.signature is not None:
        msg["key_id"] = envelope.key_id
        msg["signature"] = base64.b64encode(envelope.signature).decode("ascii")
    return canonical_json(msg)


def build_map_envelope(
    motion_map: MotionMap,
    *,
    fleet: str,
    mission_id: str,
    plan_version: int,
    start_time_unix_s: float,
    valid_until_unix_s: float,
    private_key: Ed25519PrivateKey,
) -> bytes:
    """The signed map envelope's payload bytes.

    motion_map: the map to fly.
    start_time_unix_s: the map's t = 0, s since the Unix epoch.
    valid_until_unix_s: validity end, s since the Unix epoch (>= start).
    plan_version: >= 1, strictly increasing per fleet.
    Returns JSON of about 350 + 330 * phases bytes (the body is base64), independent of the
    agent count.
    """
    env = envelope_body(
        kind=KIND_MAP,
        fleet=fleet,
        mission_id=mission_id,
        plan_version=plan_version,
        start_time_unix_s=start_time_unix_s,
        valid_until_unix_s=valid_until_unix_s,
        map_dict=motion_map.to_dict(),
    )
    return encode_envelope(sign_envelope(env, private_key))


def build_withdraw_envelope(
    *,
    fleet: str,
    mission_id: str,
    plan_version: int,
    issued_unix_s: float,
    private_key: Ed25519PrivateKey,
) -> bytes:
    """A signed withdraw (abort) envelope: agents holding this mission hold where they are.

    issued_unix_s: when the withdraw was issued, s since the Unix epoch.
    plan_version: higher than the withdrawn map's.
    """
    env = envelope_body(
        kind=KIND_WITHDRAW,
        fleet=fleet,
        mission_id=mission_id,
        plan_version=plan_version,
        start_time_unix_s=issued_unix_s,
        valid_until_unix_s=issued_unix_s,
        map_dict=None,
    )
    return encode_envelope(sign_envelope(env, private_key))


@dataclass(frozen=True)
class _Frame:
    body_bytes: bytes
    key_id: str | None
    signature: bytes | None
    format: str = ENVELOPE_FORMAT


def _read_frame(
    payload: bytes | bytearray | memoryview,
    formats: tuple[str, ...] = (ENVELOPE_FORMAT,),
    what: str = "map envelope",
) -> _Frame:
    """The envelope's outer layer: the body bytes and the signature, nothing parsed inside.

    formats: the ``format`` tags accepted (the frame is the same for maps and stops)."""
    try:
        head = _HEAD_DECODER.decode(payload)
    except msgspec.MsgspecError as exc:
        raise _schema_error(exc, what) from None
    if head.format not in formats:
        want = " or ".join(repr(f) for f in formats)
        raise WireFormatError(f"format: expected {want}, got {head.format!r}")
    if head.version != ENVELOPE_VERSION:
        if head.version == 1:
            raise WireFormatError(
                "version: 1 (a signature over a re-serialised body) is no longer accepted; "
                f"this build reads version {ENVELOPE_VERSION} only: upgrade the fleet server"
            )
        raise WireFormatError(
            f"version: {head.version!r} is not supported (this build reads "
            f"{ENVELOPE_VERSION}); upgrade the agent"
        )
    try:
        frame = _FRAME_DECODER.decode(payload)
    except msgspec.MsgspecError as exc:
        raise _schema_error(exc, what) from None
    try:
        body_bytes = base64.b64decode(frame.body, validate=True)
    except (binascii.Error, ValueError):
        raise WireFormatError("body: expected the base64 of the body's JSON bytes") from None
    if frame.signature is None and frame.key_id is None:
        return _Frame(body_bytes, None, None, head.format)
    if frame.signature is None or frame.key_id is None:
        raise WireFormatError("signature, key_id: expected both as strings, or neither")
    try:
        sig = base64.b64decode(frame.signature, validate=True)
    except (binascii.Error, ValueError):
        raise WireFormatError("signature: expected base64") from None
    if len(sig) != 64:
        raise WireFormatError(f"signature: expected 64 bytes, got {len(sig)}")
    return _Frame(body_bytes, frame.key_id, sig, head.format)


def _read_body(frame: _Frame) -> MapEnvelope:
    """Parse and check the body bytes of a frame (the signature is not looked at)."""
    try:
        body = _BODY_DECODER.decode(frame.body_bytes)
    except msgspec.MsgspecError as exc:
        raise _schema_error(exc, "body") from None
    try:
        env = _checked_body(
            kind=body.kind,
            fleet=body.fleet,
            mission_id=body.mission_id,
            plan_version=body.plan_version,
            start_time_unix_s=body.start_time_unix_s,
            valid_until_unix_s=body.valid_until_unix_s,
            map_dict=body.map,
            body_bytes=frame.body_bytes,
        )
    except KeyExprError as exc:
        raise WireFormatError(f"body.{exc}") from None
    return dataclasses.replace(env, key_id=frame.key_id, signature=frame.signature)


def _verify(
    frame: _Frame | MapEnvelope | StopEnvelope,
    public_key: Ed25519PublicKey,
    domain: bytes = SIGNING_DOMAIN,
    what: str = "map",
) -> None:
    expected = key_id(public_key)
    if frame.signature is None:
        raise SignatureError(
            "unsigned", f"{what} is unsigned; only {what}s signed by the fleet server are obeyed"
        )
    if frame.key_id != expected:
        raise SignatureError(
            "wrong_key",
            f"{what} is signed by key {frame.key_id}, this agent trusts key {expected}; "
            "give the agent the server's public key (fleet_ed25519.pub)",
        )
    try:
        public_key.verify(frame.signature, domain + frame.body_bytes)
    except InvalidSignature:
        raise SignatureError(
            "bad_signature",
            f"{what} signature does not verify under key {expected}: the {what} was tampered "
            "with or forged",
        ) from None


def open_map_envelope(
    payload: bytes | bytearray | memoryview, public_key: Ed25519PublicKey
) -> MapEnvelope:
    """Verify an envelope's body bytes under public_key, then parse them: what an agent calls.

    The outer layer is read first (format, version, base64); then the signature is checked over
    the body bytes exactly as received; only a verified body is parsed.  Raises
    :class:`SignatureError` (``unsigned``, ``wrong_key``, ``bad_signature``) or
    :class:`WireFormatError` naming the field.
    """
    frame = _read_frame(payload)
    _verify(frame, public_key)
    return _read_body(frame)


def parse_map_envelope(payload: bytes | bytearray | memoryview) -> MapEnvelope:
    """Parse an envelope's bytes, checking its structure and map but NOT its signature.

    Call :func:`verify_map_envelope` before trusting it (or use :func:`open_map_envelope`,
    which verifies before it parses).  Raises :class:`WireFormatError` naming the field.
    """
    return _read_body(_read_frame(payload))


def verify_map_envelope(envelope: MapEnvelope, public_key: Ed25519PublicKey) -> None:
    """Raise :class:`SignatureError` unless envelope's body bytes are signed by public_key's
    private key.

    Reasons: ``unsigned`` (no signature), ``wrong_key`` (signed by another key id),
    ``bad_signature`` (the signature does not verify: tampered or forged).
    """
    _verify(envelope, public_key)


def envelope_ids(payload: bytes | bytearray | memoryview) -> tuple[str | None, int | None]:
    """The mission id and plan version a map or stop envelope claims, UNVERIFIED, or None where
    unreadable.

    For ordering query replies and naming a refused envelope in its notice only; never raises.
    """
    try:
        ids = _IDS_DECODER.decode(
            _read_frame(payload, (ENVELOPE_FORMAT, STOP_ENVELOPE_FORMAT)).body_bytes
        )
    except (WireFormatError, msgspec.MsgspecError):
        return None, None
    mission = ids.mission_id if isinstance(ids.mission_id, str) else None
    version = ids.plan_version
    if isinstance(version, bool) or not isinstance(version, int):
        version = None
    return mission, version


# -- the stop envelope --------------------------------------------------------------------------


class _StopBody(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """A stop envelope's signed body, parsed only after its bytes verified."""

    kind: Literal["pause", "abort"]
    fleet: str
    mission_id: str
    plan_version: Annotated[int, msgspec.Meta(ge=2)]
    stops_plan_version: Annotated[int, msgspec.Meta(ge=1)]
    t_h_s: FiniteFloat
    issued_unix_s: FiniteFloat


_STOP_BODY_DECODER = msgspec.json.Decoder(_StopBody)


@dataclass(frozen=True)
class StopEnvelope:
    """A parsed stop envelope (verified only if it came from :func:`open_stop_envelope`).

    The stop itself is :func:`firmware_sim.stop.plan_stop` of the stopped map and
    :attr:`t_h_s`: a deterministic function of the two, so the message names them and nothing
    else.
    """

    kind: str
    """``"pause"`` (stop, hold, a resume may follow) or ``"abort"`` (stop, hold)."""
    fleet: str
    """The fleet name."""
    mission_id: str
    """The mission whose map is stopped."""
    plan_version: int
    """The stop's own plan version, > :attr:`stops_plan_version` (per fleet, strictly
    increasing: a resume or any later map comes above it)."""
    stops_plan_version: int
    """The plan version of the map it stops, >= 1."""
    t_h_s: float
    """The common switching time t_h, s of mission time (since the stopped map's t = 0)."""
    issued_unix_s: float
    """When the server issued it, s since the Unix epoch."""
    key_id: str | None
    """The signer's key id; None when unsigned."""
    signature: bytes | None
    """The 64-byte Ed25519 signature over :attr:`signed_bytes`; None when unsigned."""
    body_bytes: bytes
    """The body's JSON bytes exactly as sent."""

    def body(self) -> dict[str, Any]:
        """The body object (what :attr:`body_bytes` holds)."""
        return {
            "kind": self.kind,
            "fleet": self.fleet,
            "mission_id": self.mission_id,
            "plan_version": self.plan_version,
            "stops_plan_version": self.stops_plan_version,
            "t_h_s": self.t_h_s,
            "issued_unix_s": self.issued_unix_s,
        }

    @property
    def signed_bytes(self) -> bytes:
        """``STOP_SIGNING_DOMAIN + body_bytes``: what the signature covers."""
        return STOP_SIGNING_DOMAIN + self.body_bytes


def _checked_stop(
    *,
    kind: str,
    fleet: str,
    mission_id: str,
    plan_version: int,
    stops_plan_version: int,
    t_h_s: float,
    issued_unix_s: float,
    body_bytes: bytes | None,
) -> StopEnvelope:
    """The unsigned stop envelope of these fields, checked (:class:`WireFormatError` or
    :class:`KeyExprError` naming the field); body_bytes None: write them (canonical JSON)."""
    if kind not in STOP_KINDS:
        raise WireFormatError(f"kind: expected one of {STOP_KINDS}, got {kind!r}")
    check_name(fleet, "fleet")
    check_name(mission_id, "mission_id")
    for name, v in (("plan_version", plan_version), ("stops_plan_version", stops_plan_version)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise WireFormatError(f"{name}: expected an integer >= 1, got {v!r}")
    if plan_version <= stops_plan_version:
        raise WireFormatError(
            f"plan_version: the stop's own version ({plan_version}) must be above the version "
            f"of the map it stops (stops_plan_version {stops_plan_version}); take the fleet's "
            "next plan version"
        )
    times = {"t_h_s": t_h_s, "issued_unix_s": issued_unix_s}
    t_h = _number(times, "t_h_s", "stop")
    issued = _number(times, "issued_unix_s", "stop")
    env = StopEnvelope(
        kind=kind,
        fleet=fleet,
        mission_id=mission_id,
        plan_version=plan_version,
        stops_plan_version=stops_plan_version,
        t_h_s=t_h,
        issued_unix_s=issued,
        key_id=None,
        signature=None,
        body_bytes=b"" if body_bytes is None else body_bytes,
    )
    if body_bytes is None:
        env = dataclasses.replace(env, body_bytes=canonical_json(env.body()))
    return env


def build_stop_envelope(
    *,
    kind: str,
    fleet: str,
    mission_id: str,
    plan_version: int,
    stops_plan_version: int,
    t_h_s: float,
    issued_unix_s: float,
    private_key: Ed25519PrivateKey,
) -> bytes:
    """The signed stop envelope's payload bytes (about 380 bytes, whatever the map or fleet).

    kind: ``"pause"`` or ``"abort"``.
    plan_version: the stop's own version, above stops_plan_version (the fleet's next version).
    stops_plan_version: the version of the map it stops (the one the agents hold).
    t_h_s: the common switching time, s of mission time (since the map's t = 0); choose it at
        least the fan-out latency ahead of now, so every agent has it before t_h.
    issued_unix_s: when it is issued, s since the Unix epoch.
    Publish it on the mission's map key (:func:`map_key`), as a withdraw is, and have the map
    queryable answer with the map envelope and this stop, so a late agent gets both.
    """
    env = _checked_stop(
        kind=kind,
        fleet=fleet,
        mission_id=mission_id,
        plan_version=plan_version,
        stops_plan_version=stops_plan_version,
        t_h_s=t_h_s,
        issued_unix_s=issued_unix_s,
        body_bytes=None,
    )
    signed = dataclasses.replace(
        env, key_id=key_id(private_key), signature=private_key.sign(env.signed_bytes)
    )
    return encode_stop_envelope(signed)


def encode_stop_envelope(envelope: StopEnvelope) -> bytes:
    """A stop envelope's payload bytes: canonical JSON of ``format``, ``version``, ``body``
    (base64 of the body bytes) and, when signed, ``key_id`` and ``signature`` (base64)."""
    msg: dict[str, Any] = {
        "format": STOP_ENVELOPE_FORMAT,
        "version": ENVELOPE_VERSION,
        "body": base64.b64encode(envelope.body_bytes).decode("ascii"),
    }
    if envelope.signature is not None:
        msg["key_id"] = envelope.key_id
        msg["signature"] = base64.b64encode(envelope.signature).decode("ascii")
    return canonical_json(msg)


def open_stop_envelope(
    payload: bytes | bytearray | memoryview, public_key: Ed25519PublicKey
) -> StopEnvelope:
    """Verify a stop envelope's body bytes under public_key, then parse them.

    Raises :class:`SignatureError` (``unsigned``, ``wrong_key``, ``bad_signature``) or
    :class:`WireFormatError` naming the field.
    """
    frame = _read_frame(payload, (STOP_ENVELOPE_FORMAT,), "stop envelope")
    _verify(frame, public_key, STOP_SIGNING_DOMAIN, "stop")
    try:
        body = _STOP_BODY_DECODER.decode(frame.body_bytes)
    except msgspec.MsgspecError as exc:
        raise _schema_error(exc, "body") from None
    try:
        env = _checked_stop(
            kind=body.kind,
            fleet=body.fleet,
            mission_id=body.mission_id,
            plan_version=body.plan_version,
            stops_plan_version=body.stops_plan_version,
            t_h_s=body.t_h_s,
            issued_unix_s=body.issued_unix_s,
            body_bytes=frame.body_bytes,
        )
    except KeyExprError as exc:
        raise WireFormatError(f"body.{exc}") from None
    return dataclasses.replace(env, key_id=frame.key_id, signature=frame.signature)


def envelope_format(payload: bytes | bytearray | memoryview) -> str | None:
    """The ``format`` tag an envelope claims (:data:`ENVELOPE_FORMAT`,
    :data:`STOP_ENVELOPE_FORMAT`, anything else), or None when unreadable; never raises."""
    try:
        head = _HEAD_DECODER.decode(payload)
    except msgspec.MsgspecError:
        return None
    return head.format if isinstance(head.format, str) else None


# -- agent messages: telemetry and rejected-map notices -----------------------------------------


def _vec(values: Sequence[float], what: str) -> list[float]:
    out = [float(v) for v in values]
    if not all(math.isfinite(v) for v in out):
        raise WireFormatError(f"{what}: every value must be finite, got {out}")
    return out


@dataclass(frozen=True)
class TelemetrySample:
    """One agent's state at one control tick."""

    agent_id: str
    """The agent's id."""
    t_unix_s: float
    """Sample time, s since the Unix epoch."""
    mission_id: str | None
    """The mission whose map the agent holds, or None (idle)."""
    plan_version: int | None
    """That map's plan version, or None."""
    state: str
    """One of :data:`AGENT_STATES`."""
    position: tuple[float, ...]
    """Position, m, ENU, length dim."""
    velocity: tuple[float, ...]
    """Velocity, m/s, ENU, length dim."""
    command: tuple[float, ...]
    """Commanded force (2-D) or thrust vector (3-D), N, length dim."""
    command_N: float
    """|command|, N."""
    command_kind: str
    """``"force"`` or ``"thrust"``."""
    setpoint_position: tuple[float, ...]
    """Setpoint position, m, length dim."""
    setpoint_velocity: tuple[float, ...]
    """Setpoint velocity, m/s, length dim."""
    setpoint_acceleration: tuple[float, ...]
    """Setpoint acceleration feed-forward, m/s^2, length dim."""
    tracking_error_m: float
    """|position - setpoint_position|, m."""
    clock_offset_s: float | None = None
    """The agent's estimate of the server's clock minus its own, s; None when unknown."""
    clock_uncertainty_s: float | None = None
    """Bound on that estimate's error, s (>= 0); None when unknown."""

    @property
    def dim(self) -> int:
        """Space dimension, 2 or 3."""
        return len(self.position)


@dataclass(frozen=True)
class MapRejected:
    """An agent refused a map (unsigned, tampered, wrongly keyed, older version, malformed)."""

    agent_id: str
    """The agent's id."""
    t_unix_s: float
    """When, s since the Unix epoch."""
    mission_id: str | None
    """The refused envelope's mission id, when it could be read (unverified)."""
    plan_version: int | None
    """The refused envelope's plan version, when it could be read (unverified)."""
    reason: str
    """Short code: ``unsigned``, ``wrong_key``, ``bad_signature``, ``stale_version``,
    ``wrong_fleet``, ``malformed``."""
    detail: str
    """Human-readable explanation."""


class _TelemetryWire(
    msgspec.Struct, tag_field="kind", tag="telemetry", forbid_unknown_fields=True, kw_only=True
):
    """A telemetry sample on the wire (short keys: one is sent per agent per tick)."""

    v: Literal[2]
    agent: Name
    t: FiniteFloat
    mission: str | None
    plan_version: int | None
    state: AgentState
    clock_offset_s: FiniteFloat | None
    clock_unc_s: Annotated[float, msgspec.Meta(ge=0.0, le=_FLOAT_MAX)] | None
    pos: Vector
    vel: Vector
    cmd: Vector
    cmd_N: FiniteFloat
    cmd_kind: CommandKind
    sp_pos: Vector
    sp_vel: Vector
    sp_acc: Vector
    err_m: FiniteFloat

    def __post_init__(self) -> None:
        dim = len(self.pos)
        for key in ("vel", "cmd", "sp_pos", "sp_vel", "sp_acc"):
            n = len(getattr(self, key))
            if n != dim:
                raise ValueError(f"telemetry.{key}: expected {dim} numbers (as pos), got {n}")


class _MapRejectedWire(
    msgspec.Struct, tag_field="kind", tag="map_rejected", forbid_unknown_fields=True, kw_only=True
):
    """A rejected-map notice on the wire (the agent's telemetry key)."""

    v: Literal[2]
    agent: Name
    t: FiniteFloat
    mission: str | None
    plan_version: int | None
    reason: Name
    detail: str = ""


_AGENT_DECODER = msgspec.json.Decoder(_TelemetryWire | _MapRejectedWire)

_TELEMETRY_VECTORS = (
    "position",
    "velocity",
    "command",
    "setpoint_position",
    "setpoint_velocity",
    "setpoint_acceleration",
)
_TELEMETRY_NUMBERS = ("t_unix_s", "command_N", "tracking_error_m")


def telemetry_dict(sample: TelemetrySample) -> dict[str, Any]:
    """The JSON object of a telemetry sample (what :func:`build_telemetry` encodes)."""
    return {
        "kind": "telemetry",
        "v": TELEMETRY_VERSION,
        "agent": sample.agent_id,
        "t": float(sample.t_unix_s),
        "mission": sample.mission_id,
        "plan_version": sample.plan_version,
        "state": sample.state,
        "clock_offset_s": _opt_float(sample.clock_offset_s),
        "clock_unc_s": _opt_float(sample.clock_uncertainty_s),
        "pos": _vec(sample.position, "position"),
        "vel": _vec(sample.velocity, "velocity"),
        "cmd": _vec(sample.command, "command"),
        "cmd_N": float(sample.command_N),
        "cmd_kind": sample.command_kind,
        "sp_pos": _vec(sample.setpoint_position, "setpoint_position"),
        "sp_vel": _vec(sample.setpoint_velocity, "setpoint_velocity"),
        "sp_acc": _vec(sample.setpoint_acceleration, "setpoint_acceleration"),
        "err_m": float(sample.tracking_error_m),
    }


def _opt_float(value: float | None) -> float | None:
    return None if value is None else float(value)


def _refuse_bad_telemetry(sample: TelemetrySample) -> None:
    """Raise :class:`WireFormatError` naming the first field of sample a receiver would refuse:
    a vector of 2 or 3 numbers (all as long as the position), or a number, that is not finite."""
    dim = len(sample.position)
    for name in _TELEMETRY_VECTORS:
        values = getattr(sample, name)
        try:
            floats = [float(v) for v in values]
        except (TypeError, ValueError):
            raise WireFormatError(f"{name}: expected numbers, got {values!r}") from None
        if not all(map(math.isfinite, floats)):
            raise WireFormatError(f"{name}: every value must be finite, got {floats}")
        if len(floats) != dim or dim not in (2, 3):
            raise WireFormatError(
                f"{name}: expected 2 or 3 numbers, as many as position ({dim}), got {len(floats)}"
            )
    for name in _TELEMETRY_NUMBERS:
        value = getattr(sample, name)
        try:
            finite = math.isfinite(float(value))
        except (TypeError, ValueError):
            raise WireFormatError(f"{name}: expected a number, got {value!r}") from None
        if not finite:
            raise WireFormatError(f"{name}: every value must be finite, got {value}")


def _clock_fields(sample: TelemetrySample) -> tuple[float | None, float | None]:
    """The sample's clock offset and uncertainty (s, each a finite float or None; the
    uncertainty >= 0); :class:`WireFormatError` naming the field otherwise."""
    out: list[float | None] = []
    for name in ("clock_offset_s", "clock_uncertainty_s"):
        value = getattr(sample, name)
        if value is None:
            out.append(None)
            continue
        if isinstance(value, bool):
            raise WireFormatError(f"{name}: expected a number of seconds or None, got {value!r}")
        try:
            f = float(value)
        except (TypeError, ValueError):
            raise WireFormatError(
                f"{name}: expected a number of seconds or None, got {value!r}"
            ) from None
        if not math.isfinite(f):
            raise WireFormatError(f"{name}: must be finite, got {f}")
        if name == "clock_uncertainty_s" and f < 0:
            raise WireFormatError(f"{name}: an uncertainty is >= 0 s, got {f}")
        out.append(f)
    return out[0], out[1]


def build_telemetry(sample: TelemetrySample) -> bytes:
    """A telemetry sample's payload bytes: ``canonical_json(telemetry_dict(sample))``.

    Encoded by msgspec from the same struct that decodes it; refuses (:class:`WireFormatError`
    naming the field) what a receiver would refuse: NaN or infinite numbers, vectors of
    different lengths, an unknown state or command kind.
    """
    if sample.state not in AGENT_STATES:
        raise WireFormatError(f"state: expected one of {AGENT_STATES}, got {sample.state!r}")
    if sample.command_kind not in (COMMAND_FORCE, COMMAND_THRUST):
        raise WireFormatError(
            f"command_kind: expected 'force' or 'thrust', got {sample.command_kind!r}"
        )
    if not isinstance(sample.agent_id, str) or not sample.agent_id:
        raise WireFormatError(f"agent_id: expected a non-empty string, got {sample.agent_id!r}")
    if sample.mission_id is not None and not isinstance(sample.mission_id, str):
        raise WireFormatError(f"mission_id: expected a string or None, got {sample.mission_id!r}")
    pv = sample.plan_version
    if pv is not None and (isinstance(pv, bool) or not isinstance(pv, int)):
        raise WireFormatError(f"plan_version: expected an integer or None, got {pv!r}")
    offset, unc = _clock_fields(sample)
    try:
        pos = tuple(map(float, sample.position))
        vel = tuple(map(float, sample.velocity))
        cmd = tuple(map(float, sample.command))
        sp_pos = tuple(map(float, sample.setpoint_position))
        sp_vel = tuple(map(float, sample.setpoint_velocity))
        sp_acc = tuple(map(float, sample.setpoint_acceleration))
        t, cmd_n, err = (
            float(sample.t_unix_s),
            float(sample.command_N),
            float(sample.tracking_error_m),
        )
    except (TypeError, ValueError):
        _refuse_bad_telemetry(sample)
        raise
    dim = len(pos)
    # One sum stands for 15 finiteness tests (a NaN or an infinity makes it non-finite); only
    # when it is not finite (possibly an overflow of huge finite values) is each field looked at.
    if (
        not math.isfinite(sum(chain(pos, vel, cmd, sp_pos, sp_vel, sp_acc, (t, cmd_n, err))))
        or not 2 <= dim <= 3
        or not dim == len(vel) == len(cmd) == len(sp_pos) == len(sp_vel) == len(sp_acc)
    ):
        _refuse_bad_telemetry(sample)
    wire_form = _TelemetryWire(
        v=TELEMETRY_VERSION,
        agent=sample.agent_id,
        t=t,
        mission=sample.mission_id,
        plan_version=pv,
        state=sample.state,  # type: ignore[arg-type]  # checked above
        clock_offset_s=offset,
        clock_unc_s=unc,
        pos=pos,
        vel=vel,
        cmd=cmd,
        cmd_N=cmd_n,
        cmd_kind=sample.command_kind,  # type: ignore[arg-type]  # checked above
        sp_pos=sp_pos,
        sp_vel=sp_vel,
        sp_acc=sp_acc,
        err_m=err,
    )
    return _encode(wire_form, "telemetry (agent_id, mission_id)")


def build_map_rejected(notice: MapRejected) -> bytes:
    """A rejected-map notice's payload bytes (``"kind": "map_rejected"``, telemetry topic)."""
    if not math.isfinite(float(notice.t_unix_s)):
        raise WireFormatError(f"t_unix_s: must be finite, got {notice.t_unix_s}")
    return _encode(
        _MapRejectedWire(
            v=TELEMETRY_VERSION,
            agent=notice.agent_id,
            t=float(notice.t_unix_s),
            mission=notice.mission_id,
            plan_version=notice.plan_version,
            reason=notice.reason,
            detail=notice.detail,
        ),
        "map_rejected (agent_id, mission_id, reason, detail)",
    )


_new_object = object.__new__


def _sample_from_wire(m: _TelemetryWire) -> TelemetrySample:
    # The struct has checked every field, so the frozen dataclass's __init__ (one
    # object.__setattr__ per field, about 1 us of the 2.5 us a decode costs) is skipped.
    sample = _new_object(TelemetrySample)
    sample.__dict__.update(
        agent_id=m.agent,
        t_unix_s=m.t,
        mission_id=m.mission,
        plan_version=m.plan_version,
        state=m.state,
        position=m.pos,
        velocity=m.vel,
        command=m.cmd,
        command_N=m.cmd_N,
        command_kind=m.cmd_kind,
        setpoint_position=m.sp_pos,
        setpoint_velocity=m.sp_vel,
        setpoint_acceleration=m.sp_acc,
        tracking_error_m=m.err_m,
        clock_offset_s=m.clock_offset_s,
        clock_uncertainty_s=m.clock_unc_s,
    )
    return sample


def parse_agent_message(payload: bytes | bytearray | memoryview) -> TelemetrySample | MapRejected:
    """Parse a message from an agent's telemetry key: a sample or a rejected-map notice.

    Raises :class:`WireFormatError` naming the field (``telemetry.pos[1]: ...``).
    """
    try:
        msg = _AGENT_DECODER.decode(payload)
    except msgspec.MsgspecError as exc:
        raise _schema_error(exc, "telemetry") from None
    if isinstance(msg, _TelemetryWire):
        return _sample_from_wire(msg)
    return MapRejected(
        agent_id=msg.agent,
        t_unix_s=msg.t,
        mission_id=msg.mission,
        plan_version=msg.plan_version,
        reason=msg.reason,
        detail=msg.detail,
    )


# -- telemetry batches: one message per agent process and telemetry tick ----------------------

BATCH_VERSION: Final = 1
"""The version of the telemetry batch layout (``"kind": "telemetry_batch"``)."""

MAX_BATCH_AGENTS: Final = 100_000
"""The most samples one batch may hold (a process hosts far fewer agents)."""

_BATCH_SCALARS = ("t", "clock_offset_s", "clock_unc_s", "cmd_N", "err_m")
_BATCH_VECTORS = ("pos", "vel", "cmd", "sp_pos", "sp_vel", "sp_acc")
BATCH_COLUMNS: Final = (*_BATCH_SCALARS, *_BATCH_VECTORS)
"""The rows of a batch's float64 block, in order: five scalars (``t`` Unix s,
``clock_offset_s`` s, ``clock_unc_s`` s, ``cmd_N`` N, ``err_m`` m; the clock fields NaN when
unknown) then six vectors of dim rows each (``pos`` m, ``vel`` m/s, ``cmd`` N, ``sp_pos`` m,
``sp_vel`` m/s, ``sp_acc`` m/s^2): 5 + 6 dim rows of n numbers."""

BATCH_INDEX_ROWS: Final = ("map", "state", "cmd_kind")
"""The rows of a batch's int16 block: each sample's index into the batch's ``maps``,
``states`` and ``cmd_kinds`` lists."""

STATE_CODES: Final = {s: i for i, s in enumerate(AGENT_STATES)}
"""A state's code: its index in :data:`AGENT_STATES` (:attr:`TelemetryColumns.state_codes`)."""

COMMAND_KINDS: Final = (COMMAND_FORCE, COMMAND_THRUST)
"""Command kinds by code (:attr:`TelemetryColumns.kind_codes`)."""


def batch_rows(dim: int) -> int:
    """How many float64 rows a batch of dimension dim (2 or 3) holds: 5 + 6 dim."""
    return len(_BATCH_SCALARS) + len(_BATCH_VECTORS) * dim


def batch_key(fleet: str, identity: str) -> str:
    """``fleet/<fleet>/batches/<identity>/telemetry``: the telemetry batches of the process
    enrolled as identity (``agent-a03``, ``agents-a00-a15-<hash>``; on an open bus, named by
    its first agent)."""
    return f"{fleet_prefix(fleet)}/batches/{check_name(identity, 'identity')}/telemetry"


def all_batches_key(fleet: str) -> str:
    """``fleet/<fleet>/batches/*/telemetry``: the checker subscribes to this."""
    return f"{fleet_prefix(fleet)}/batches/*/telemetry"


def identity_from_batch_key(key: str) -> str:
    """The identity in ``fleet/<fleet>/batches/<identity>/telemetry``; raises
    :class:`KeyExprError`."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != "fleet" or parts[2] != "batches" or parts[4] != "telemetry":
        raise KeyExprError(f"key {key!r}: expected fleet/<fleet>/batches/<identity>/telemetry")
    return parts[3]


@dataclass(frozen=True, eq=False)
class TelemetryColumns:
    """n telemetry samples as columns (one batch, or samples gathered by a receiver).

    The strings are dictionary-coded: :attr:`maps` lists the distinct (mission, plan version)
    pairs and :attr:`map_index` gives each sample's; states and command kinds are codes.
    Arrays are float64 unless said (read-only views of the message's bytes when parsed);
    vectors have shape (n, dim), scalars (n,).
    """

    agent_ids: tuple[str, ...]
    """The agents' ids, length n."""
    maps: tuple[tuple[str | None, int | None], ...]
    """The distinct (mission id or None, plan version or None) pairs of the samples."""
    map_index: np.ndarray
    """Each sample's index into :attr:`maps`, an integer array (int16 when parsed), (n,)."""
    state_codes: np.ndarray
    """Each sample's state as its index in :data:`AGENT_STATES`, int8, (n,)."""
    kind_codes: np.ndarray
    """Each sample's command kind as its index in :data:`COMMAND_KINDS`, int8, (n,)."""
    t_unix_s: np.ndarray
    """Sample times, s since the epoch (the server's clock as the agent knows it), (n,)."""
    clock_offset_s: np.ndarray
    """The agents' clock offset estimates, s, (n,); NaN: unknown."""
    clock_uncertainty_s: np.ndarray
    """Their error bounds, s (>= 0), (n,); NaN: unknown."""
    command_N: np.ndarray
    """|command|, N, (n,)."""
    tracking_error_m: np.ndarray
    """|position - setpoint position|, m, (n,)."""
    position: np.ndarray
    """Positions, m, ENU, (n, dim)."""
    velocity: np.ndarray
    """Velocities, m/s, (n, dim)."""
    command: np.ndarray
    """Commanded force (2-D) or thrust vector (3-D), N, (n, dim)."""
    setpoint_position: np.ndarray
    """Setpoint positions, m, (n, dim)."""
    setpoint_velocity: np.ndarray
    """Setpoint velocities, m/s, (n, dim)."""
    setpoint_acceleration: np.ndarray
    """Setpoint accelerations, m/s^2, (n, dim)."""
    identity: str | None = None
    """The identity the batch names as its sender."""

    def __len__(self) -> int:
        return len(self.agent_ids)

    @property
    def dim(self) -> int:
        """Space dimension, 2 or 3."""
        return int(self.position.shape[1])

    @property
    def mission_ids(self) -> tuple[str | None, ...]:
        """Each sample's mission id (None: idle)."""
        return tuple(self.maps[i][0] for i in self.map_index.tolist())

    @property
    def plan_versions(self) -> tuple[int | None, ...]:
        """Each sample's plan version (None: no map)."""
        return tuple(self.maps[i][1] for i in self.map_index.tolist())

    @property
    def states(self) -> tuple[str, ...]:
        """Each sample's state."""
        return tuple(AGENT_STATES[c] for c in self.state_codes.tolist())

    @classmethod
    def from_samples(
        cls, samples: Sequence[TelemetrySample], identity: str | None = None
    ) -> TelemetryColumns:
        """Samples (all of one dimension, n >= 0) as columns; raises :class:`WireFormatError`
        naming the field for mixed dimensions, unknown states or command kinds."""
        dim = samples[0].dim if samples else 2
        if any(s.dim != dim for s in samples):
            raise WireFormatError(
                "position: every sample of one batch must have the same dimension, got "
                f"{sorted({s.dim for s in samples})}"
            )
        try:
            codes = np.array([STATE_CODES[s.state] for s in samples], dtype=np.int8)
        except KeyError as exc:
            raise WireFormatError(f"state: expected one of {AGENT_STATES}, got {exc}") from None
        try:
            kinds = np.array([COMMAND_KINDS.index(s.command_kind) for s in samples], dtype=np.int8)
        except ValueError:
            raise WireFormatError(
                f"command_kind: expected one of {COMMAND_KINDS}, got "
                f"{sorted({str(s.command_kind) for s in samples} - set(COMMAND_KINDS))}"
            ) from None
        table: dict[tuple[str | None, int | None], int] = {}
        index = np.array(
            [table.setdefault((s.mission_id, s.plan_version), len(table)) for s in samples],
            dtype=np.intp,
        )

        def vec(name: str) -> np.ndarray:
            return np.array([getattr(s, name) for s in samples], dtype=float).reshape(-1, dim)

        def num(name: str) -> np.ndarray:
            return np.array(
                [np.nan if getattr(s, name) is None else getattr(s, name) for s in samples],
                dtype=float,
            )

        return cls(
            agent_ids=tuple(s.agent_id for s in samples),
            maps=tuple(table),
            map_index=index,
            state_codes=codes,
            kind_codes=kinds,
            t_unix_s=num("t_unix_s"),
            clock_offset_s=num("clock_offset_s"),
            clock_uncertainty_s=num("clock_uncertainty_s"),
            command_N=num("command_N"),
            tracking_error_m=num("tracking_error_m"),
            position=vec("position"),
            velocity=vec("velocity"),
            command=vec("command"),
            setpoint_position=vec("setpoint_position"),
            setpoint_velocity=vec("setpoint_velocity"),
            setpoint_acceleration=vec("setpoint_acceleration"),
            identity=identity,
        )

    @classmethod
    def concat(cls, parts: Sequence[TelemetryColumns]) -> TelemetryColumns:
        """Several column sets (of one dimension) as one, in order (the map tables merged);
        identity None unless all parts name the same one."""
        if len(parts) == 1:
            return parts[0]
        if not parts:
            return cls.from_samples([])
        table: dict[tuple[str | None, int | None], int] = {}
        index = []
        for p in parts:
            lut = np.array([table.setdefault(m, len(table)) for m in p.maps], dtype=np.intp)
            index.append(lut[p.map_index] if lut.size else p.map_index)
        idents = {p.identity for p in parts}

        def cat(name: str) -> np.ndarray:
            return np.concatenate([getattr(p, name) for p in parts])

        return cls(
            agent_ids=tuple(chain.from_iterable(p.agent_ids for p in parts)),
            maps=tuple(table),
            map_index=np.concatenate(index),
            state_codes=cat("state_codes"),
            kind_codes=cat("kind_codes"),
            t_unix_s=cat("t_unix_s"),
            clock_offset_s=cat("clock_offset_s"),
            clock_uncertainty_s=cat("clock_uncertainty_s"),
            command_N=cat("command_N"),
            tracking_error_m=cat("tracking_error_m"),
            position=cat("position"),
            velocity=cat("velocity"),
            command=cat("command"),
            setpoint_position=cat("setpoint_position"),
            setpoint_velocity=cat("setpoint_velocity"),
            setpoint_acceleration=cat("setpoint_acceleration"),
            identity=idents.pop() if len(idents) == 1 else None,
        )

    def take(self, index: np.ndarray | Sequence[int]) -> TelemetryColumns:
        """The samples at index (integer positions, any order) as columns."""
        idx = np.asarray(index, dtype=np.intp)
        ids = self.agent_ids
        return TelemetryColumns(
            agent_ids=tuple(ids[i] for i in idx.tolist()),
            maps=self.maps,
            map_index=self.map_index[idx],
            state_codes=self.state_codes[idx],
            kind_codes=self.kind_codes[idx],
            t_unix_s=self.t_unix_s[idx],
            clock_offset_s=self.clock_offset_s[idx],
            clock_uncertainty_s=self.clock_uncertainty_s[idx],
            command_N=self.command_N[idx],
            tracking_error_m=self.tracking_error_m[idx],
            position=self.position[idx],
            velocity=self.velocity[idx],
            command=self.command[idx],
            setpoint_position=self.setpoint_position[idx],
            setpoint_velocity=self.setpoint_velocity[idx],
            setpoint_acceleration=self.setpoint_acceleration[idx],
            identity=self.identity,
        )

    def sample(self, i: int) -> TelemetrySample:
        """Sample i as a :class:`TelemetrySample` (for consumers that keep one per agent)."""

        def opt(a: np.ndarray) -> float | None:
            v = float(a[i])
            return None if math.isnan(v) else v

        mission, version = self.maps[int(self.map_index[i])]
        return TelemetrySample(
            agent_id=self.agent_ids[i],
            t_unix_s=float(self.t_unix_s[i]),
            mission_id=mission,
            plan_version=version,
            state=AGENT_STATES[int(self.state_codes[i])],
            position=tuple(self.position[i].tolist()),
            velocity=tuple(self.velocity[i].tolist()),
            command=tuple(self.command[i].tolist()),
            command_N=float(self.command_N[i]),
            command_kind=COMMAND_KINDS[int(self.kind_codes[i])],
            setpoint_position=tuple(self.setpoint_position[i].tolist()),
            setpoint_velocity=tuple(self.setpoint_velocity[i].tolist()),
            setpoint_acceleration=tuple(self.setpoint_acceleration[i].tolist()),
            tracking_error_m=float(self.tracking_error_m[i]),
            clock_offset_s=opt(self.clock_offset_s),
            clock_uncertainty_s=opt(self.clock_uncertainty_s),
        )

    def samples(self) -> list[TelemetrySample]:
        """Every sample as a :class:`TelemetrySample`, in order."""
        return [self.sample(i) for i in range(len(self))]


class _BatchWire(
    msgspec.Struct,
    tag_field="kind",
    tag="telemetry_batch",
    forbid_unknown_fields=True,
    kw_only=True,
):
    """A telemetry batch's JSON header: agent ids as a list, the other strings
    dictionary-coded (``maps``, ``states``, ``cmd_kinds``; each sample's index in them is in the
    int16 block after the float64 block, see :func:`build_telemetry_batch`)."""

    v: Literal[1]
    identity: Name
    dim: Annotated[int, msgspec.Meta(ge=2, le=3)]
    n: Annotated[int, msgspec.Meta(ge=1, le=MAX_BATCH_AGENTS)]
    agents: tuple[Name, ...]
    maps: tuple[tuple[str | None, int | None], ...]
    states: tuple[AgentState, ...]
    cmd_kinds: tuple[CommandKind, ...]


_BATCH_DECODER = msgspec.json.Decoder(_BatchWire)

BATCH_MAGIC: Final = b"continuum-fleet/telemetry-batch\n"
"""The first bytes of a telemetry batch (then its JSON header, padded with spaces so that the
header's closing newline ends on a multiple of 8 bytes, then the float64 block and the int16
block, raw little-endian)."""


def build_telemetry_batch(
    columns: TelemetryColumns | Sequence[TelemetrySample], identity: str
) -> bytes:
    """One telemetry batch's payload bytes: the samples of one process's agents at one tick.

    columns: the samples (n >= 1, one dimension, each agent once), as columns or samples.
    identity: the sender's enrolled identity name (the batch goes on :func:`batch_key`).
    Refuses (:class:`WireFormatError` naming the field) what a receiver would refuse: NaN or
    infinite numbers (the clock fields may be NaN: unknown), a negative clock uncertainty, an
    agent twice, an unknown state or command kind, a plan version that is not an integer.
    """
    cols = (
        columns if isinstance(columns, TelemetryColumns) else TelemetryColumns.from_samples(columns)
    )
    check_name(identity, "identity")
    n = len(cols)
    if n == 0:
        raise WireFormatError("agents: a batch holds at least one sample")
    if len(set(cols.agent_ids)) != n:
        raise WireFormatError(f"agents: each agent at most once per batch, got {cols.agent_ids}")
    for aid in cols.agent_ids:
        if not isinstance(aid, str) or not aid:
            raise WireFormatError(f"agents: expected non-empty strings, got {aid!r}")
    for mission, pv in cols.maps:
        if mission is not None and not isinstance(mission, str):
            raise WireFormatError(f"mission_id: expected a string or None, got {mission!r}")
        if pv is not None and (isinstance(pv, bool) or not isinstance(pv, int)):
            raise WireFormatError(f"plan_version: expected an integer or None, got {pv!r}")
    block = _batch_block(cols)
    used_states, state_idx = np.unique(cols.state_codes, return_inverse=True)
    used_kinds, kind_idx = np.unique(cols.kind_codes, return_inverse=True)
    if used_states.size and not 0 <= int(used_states[0]) <= int(used_states[-1]) < len(
        AGENT_STATES
    ):
        raise WireFormatError(f"state: codes must index AGENT_STATES, got {used_states}")
    if used_kinds.size and not 0 <= int(used_kinds[0]) <= int(used_kinds[-1]) < 2:
        raise WireFormatError(f"cmd_kind: codes must index COMMAND_KINDS, got {used_kinds}")
    index = np.array([cols.map_index, state_idx.ravel(), kind_idx.ravel()], dtype="<i2")
    header = _encode(
        _BatchWire(
            v=BATCH_VERSION,
            identity=identity,
            dim=cols.dim,
            n=n,
            agents=tuple(cols.agent_ids),
            maps=tuple(cols.maps),
            states=tuple(AGENT_STATES[c] for c in used_states.tolist()),  # type: ignore[misc]
            cmd_kinds=tuple(COMMAND_KINDS[c] for c in used_kinds.tolist()),  # type: ignore[misc]
        ),
        "telemetry_batch (agents, mission, identity)",
    )
    pad = -(len(BATCH_MAGIC) + len(header) + 1) % 8
    return b"".join(
        (BATCH_MAGIC, header, b" " * pad, b"\n", block.astype("<f8").tobytes(), index.tobytes())
    )


def _batch_block(cols: TelemetryColumns) -> np.ndarray:
    """The (5 + 6 dim, n) float64 block of cols, checked (:func:`_check_block`)."""
    n, dim = len(cols), cols.dim
    if dim not in (2, 3):
        raise WireFormatError(f"position: expected 2 or 3 numbers per sample, got {dim}")
    rows = [
        cols.t_unix_s,
        cols.clock_offset_s,
        cols.clock_uncertainty_s,
        cols.command_N,
        cols.tracking_error_m,
    ]
    vectors = {
        "position": cols.position,
        "velocity": cols.velocity,
        "command": cols.command,
        "setpoint_position": cols.setpoint_position,
        "setpoint_velocity": cols.setpoint_velocity,
        "setpoint_acceleration": cols.setpoint_acceleration,
    }
    for name, arr in vectors.items():
        a = np.asarray(arr, dtype=float)
        if a.shape != (n, dim):
            raise WireFormatError(f"{name}: expected shape ({n}, {dim}), got {a.shape}")
        rows.extend(a.T)
    block = np.array(rows, dtype=float).reshape(batch_rows(dim), n)
    _check_block(block, "telemetry_batch")
    return block


def _check_block(block: np.ndarray, what: str) -> None:
    """Raise :class:`WireFormatError` naming the first row of a float64 block a receiver
    refuses: a number that is not finite (the clock rows may be NaN: unknown) or a negative
    clock uncertainty."""
    total = float(block.sum())  # one reduction: NaN or inf anywhere makes it non-finite
    if math.isfinite(total) and (block.shape[1] == 0 or float(block[2].min()) >= 0):
        return
    # the clock rows may be NaN (unknown): the rest finite, the clock rows not infinite
    if (
        math.isfinite(float(block[0].sum()) + float(block[3:].sum()))
        and not np.isinf(block[1:3]).any()
        and not (block[2] < 0).any()
    ):
        return
    finite = np.isfinite(block)
    if not finite.all():
        clock = block[1:3]
        if (
            finite[0].all()
            and finite[3:].all()
            and (finite[1:3] | np.isnan(clock)).all()
            and not (clock[1] < 0).any()
        ):
            return
    dim = (block.shape[0] - 5) // 6
    names = [*_BATCH_SCALARS, *(f"{v}[{k}]" for v in _BATCH_VECTORS for k in range(dim))]
    for r, name in enumerate(names):
        row = block[r]
        ok = np.isfinite(row) | (np.isnan(row) if r in (1, 2) else False)
        if not ok.all():
            i = int(np.flatnonzero(~ok)[0])
            raise WireFormatError(
                f"{what}.{name}: sample {i} is {row[i]}, not a finite number"
                + (" (NaN: unknown, is allowed)" if r in (1, 2) else "")
            )
        if r == 2 and (row < 0).any():
            i = int(np.flatnonzero(row < 0)[0])
            raise WireFormatError(f"{what}.{name}: sample {i} is {row[i]}; an uncertainty is >= 0")


_STATE_LUTS: dict[tuple[str, ...], np.ndarray] = {}
"""A batch's ``states`` list as the codes of :data:`STATE_CODES`, by list (a few thousand
combinations at most: the lists are of distinct states, in code order)."""
_KIND_LUTS: Final = {
    (COMMAND_FORCE,): np.array([0], dtype=np.int8),
    (COMMAND_THRUST,): np.array([1], dtype=np.int8),
    (COMMAND_FORCE, COMMAND_THRUST): np.array([0, 1], dtype=np.int8),
    (COMMAND_THRUST, COMMAND_FORCE): np.array([1, 0], dtype=np.int8),
    (): np.array([], dtype=np.int8),
}


_HEADER_CACHE_ENTRIES: Final = 256
"""How many distinct batch headers :func:`parse_telemetry_batch` keeps decoded (a process sends
the same header every tick while its agents' states and maps hold; 40 processes of 250 agents
send 40, about 3.5 kB each)."""

_HEADER_CACHE_MAX_BYTES: Final = 16_384
"""Headers longer than this (about 1,000 agent ids) are decoded every time, not kept: the cache
holds at most 256 x 16 KiB = 4 MiB of header bytes (and their decoded ids, about 4 times as
much), whatever senders send."""

_HEADERS: dict[bytes, tuple[_BatchWire, np.ndarray, np.ndarray]] = {}
"""Decoded and checked batch headers by their exact bytes, with their state and command-kind
code tables (cleared when full)."""


def _batch_header(head: bytes) -> tuple[_BatchWire, np.ndarray, np.ndarray]:
    """A batch's JSON header decoded and checked (the ids: n of them, distinct), with the codes
    of its ``states`` and ``cmd_kinds`` lists; raises :class:`WireFormatError`."""
    try:
        m = _BATCH_DECODER.decode(head)
    except msgspec.MsgspecError as exc:
        raise _schema_error(exc, "telemetry_batch") from None
    n = m.n
    if len(m.agents) != n:
        raise WireFormatError(f"telemetry_batch.agents: expected n = {n} ids, got {len(m.agents)}")
    if len(set(m.agents)) != n:
        raise WireFormatError("telemetry_batch.agents: an agent appears twice; one sample each")
    state_lut = _STATE_LUTS.get(m.states)
    if state_lut is None:
        state_lut = np.array([STATE_CODES[s] for s in m.states], dtype=np.int8)
        if len(_STATE_LUTS) < 4096:  # bounded: a sender chooses the lists
            _STATE_LUTS[m.states] = state_lut
    kind_lut = _KIND_LUTS.get(m.cmd_kinds)
    if kind_lut is None:
        kind_lut = np.array([COMMAND_KINDS.index(k) for k in m.cmd_kinds], dtype=np.int8)
    return m, state_lut, kind_lut


def parse_telemetry_batch(payload: bytes | bytearray | memoryview) -> TelemetryColumns:
    """Parse a telemetry batch into columns: numpy views of its blocks, no per-sample objects
    but the agent ids.  Raises :class:`WireFormatError` naming the field
    (``telemetry_batch.states[0]``, ``telemetry_batch.pos[1]``)."""
    data = bytes(payload)
    if not data.startswith(BATCH_MAGIC):
        raise WireFormatError(
            f"telemetry_batch: does not start with {BATCH_MAGIC!r}; not a telemetry batch"
        )
    end = data.find(b"\n", len(BATCH_MAGIC))
    if end < 0:
        raise WireFormatError("telemetry_batch: no newline after the JSON header")
    head = data[len(BATCH_MAGIC) : end]
    known = _HEADERS.get(head)
    if known is None:
        known = _batch_header(head)
        if len(head) <= _HEADER_CACHE_MAX_BYTES:
            if len(_HEADERS) >= _HEADER_CACHE_ENTRIES:  # bounded: senders choose the headers
                _HEADERS.clear()
            _HEADERS[head] = known
    m, state_lut, kind_lut = known
    n, dim = m.n, m.dim
    rows = batch_rows(dim)
    start = end + 1
    size = 8 * rows * n + 6 * n
    if len(data) - start != size:
        raise WireFormatError(
            f"telemetry_batch: expected {rows} x {n} float64 and 3 x {n} int16 = {size} bytes "
            f"after the header, got {len(data) - start}"
        )
    block = np.frombuffer(data, dtype="<f8", count=rows * n, offset=start).reshape(rows, n)
    index = np.frombuffer(data, dtype="<i2", offset=start + 8 * rows * n).reshape(3, n)
    sizes = (len(m.maps), len(m.states), len(m.cmd_kinds))
    top = index.view("<u2").max(axis=1).tolist() if n else [0, 0, 0]  # negative: >= 2^15
    if top[0] >= sizes[0] or top[1] >= sizes[1] or top[2] >= sizes[2]:
        for row, name, count in zip(index, BATCH_INDEX_ROWS, sizes, strict=True):
            if int(row.min()) < 0 or int(row.max()) >= count:
                raise WireFormatError(
                    f"telemetry_batch: a {name} index is outside 0..{count - 1} (the {name}s list)"
                )
    _check_block(block, "telemetry_batch")
    bt = block.T
    cols = _new_object(TelemetryColumns)
    # the fields are checked above: the frozen dataclass's __init__ is skipped (as for samples)
    cols.__dict__.update(
        agent_ids=m.agents,
        maps=m.maps,
        map_index=index[0],
        state_codes=state_lut[index[1]],
        kind_codes=kind_lut[index[2]],
        t_unix_s=block[0],
        clock_offset_s=block[1],
        clock_uncertainty_s=block[2],
        command_N=block[3],
        tracking_error_m=block[4],
        position=bt[:, 5 : 5 + dim],
        velocity=bt[:, 5 + dim : 5 + 2 * dim],
        command=bt[:, 5 + 2 * dim : 5 + 3 * dim],
        setpoint_position=bt[:, 5 + 3 * dim : 5 + 4 * dim],
        setpoint_velocity=bt[:, 5 + 4 * dim : 5 + 5 * dim],
        setpoint_acceleration=bt[:, 5 + 5 * dim :],
        identity=m.identity,
    )
    return cols


# -- violations ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Violation:
    """One broken rule, seen by the checker in one sample (or one silence)."""

    check: str
    """One of :data:`VIOLATION_CHECKS`."""
    agents: tuple[str, ...]
    """The agent ids involved (two for a separation violation)."""
    t_unix_s: float
    """When it happened (the sample's time), s since the Unix epoch."""
    t_mission_s: float | None
    """The same time since the mission's start, s, when known."""
    value: float
    """The measured value, in :attr:`unit`."""
    limit: float
    """The limit it broke, in :attr:`unit`."""
    unit: str
    """``"m"``, ``"N"`` or ``"s"``."""
    mission_id: str | None
    """The mission, when known."""
    message: str
    """One line for people."""

    def to_dict(self) -> dict[str, Any]:
        """JSON form (as in the report and on the violations topic)."""
        return {
            "check": self.check,
            "agents": list(self.agents),
            "t_unix_s": self.t_unix_s,
            "t_mission_s": self.t_mission_s,
            "value": self.value,
            "limit": self.limit,
            "unit": self.unit,
            "mission_id": self.mission_id,
            "message": self.message,
        }


class _ViolationWire(
    msgspec.Struct, tag_field="kind", tag="violation", forbid_unknown_fields=True, kw_only=True
):
    """A violation on the violations topic."""

    v: Literal[2]
    check: ViolationCheck
    agents: tuple[str, ...]
    t_unix_s: FiniteFloat
    t_mission_s: FiniteFloat | None
    value: FiniteFloat
    limit: FiniteFloat
    unit: Name
    mission_id: str | None
    message: str = ""


_VIOLATION_DECODER = msgspec.json.Decoder(_ViolationWire)


def build_violation(violation: Violation) -> bytes:
    """A violation's payload bytes on the violations topic (``"kind": "violation"``)."""
    if violation.check not in VIOLATION_CHECKS:
        raise WireFormatError(f"check: expected one of {VIOLATION_CHECKS}, got {violation.check!r}")
    try:
        wire_form = _ViolationWire(
            v=TELEMETRY_VERSION,
            check=violation.check,  # type: ignore[arg-type]  # checked above
            agents=tuple(violation.agents),
            t_unix_s=float(violation.t_unix_s),
            t_mission_s=None if violation.t_mission_s is None else float(violation.t_mission_s),
            value=float(violation.value),
            limit=float(violation.limit),
            unit=violation.unit,
            mission_id=violation.mission_id,
            message=violation.message,
        )
    except (TypeError, ValueError) as exc:
        raise WireFormatError(
            f"violation: expected numbers in t, value and limit ({exc})"
        ) from None
    _refuse_non_finite(
        [wire_form.t_unix_s, wire_form.t_mission_s, wire_form.value, wire_form.limit],
        "violation (t_unix_s, t_mission_s, value, limit)",
    )
    return _encode(wire_form, "violation (agents, unit, mission_id, message)")


def parse_violation(payload: bytes | bytearray | memoryview) -> Violation:
    """Parse :func:`build_violation`'s output; raises :class:`WireFormatError` naming the
    field."""
    try:
        m = _VIOLATION_DECODER.decode(payload)
    except msgspec.MsgspecError as exc:
        raise _schema_error(exc, "violation") from None
    return Violation(
        check=m.check,
        agents=m.agents,
        t_unix_s=m.t_unix_s,
        t_mission_s=m.t_mission_s,
        value=m.value,
        limit=m.limit,
        unit=m.unit,
        mission_id=m.mission_id,
        message=m.message,
    )


# -- the server's time ----------------------------------------------------------------------------


class _TimeReplyWire(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """The time queryable's answer: the server's clock when it answered."""

    t_unix_s: Annotated[float, msgspec.Meta(gt=0.0, le=_FLOAT_MAX)]


_TIME_DECODER = msgspec.json.Decoder(_TimeReplyWire)


def build_time_reply(t_unix_s: float) -> bytes:
    """The time queryable's answer bytes, ``{"t_unix_s": ...}``.

    t_unix_s: the server's clock, s since the Unix epoch (finite, > 0).
    """
    t = float(t_unix_s)
    if not (math.isfinite(t) and t > 0):
        raise WireFormatError(f"t_unix_s: expected a finite time > 0 s since the epoch, got {t}")
    return _encode(_TimeReplyWire(t_unix_s=t), "time")


def parse_time_reply(payload: bytes | bytearray | memoryview) -> float:
    """The server's time (s since the Unix epoch) in a time answer; raises
    :class:`WireFormatError` naming the field."""
    try:
        return _TIME_DECODER.decode(payload).t_unix_s
    except msgspec.MsgspecError as exc:
        raise _schema_error(exc, "time") from None
