"""Wire formats shared by the server and the agents: pure builders and parsers, no I/O.

Everything that crosses Zenoh is defined here, once, and both sides import it:

- key expressions under one fleet prefix (:func:`map_key`, :func:`telemetry_key`, ...);
- the signed map envelope: the motion map's wire dictionary plus the fleet, the mission id, the
  absolute start time, the plan version and the validity end, signed with Ed25519
  (:func:`build_map_envelope`, :func:`parse_map_envelope`, :func:`verify_map_envelope`);
- telemetry samples and rejected-map notices, published by agents
  (:func:`build_telemetry`, :func:`build_map_rejected`, :func:`parse_agent_message`);
- violations, published by the checker (:func:`build_violation`, :func:`parse_violation`).

Every message is compact canonical JSON (keys sorted, no spaces, ASCII, no NaN), so one value
has exactly one byte string; ``tests/firmware_sim/golden/`` pins those bytes.

Signature scheme: the signed bytes are ``SIGNING_DOMAIN + canonical_json(body)``, where ``body``
is the envelope's ``body`` object; the signature is Ed25519 (RFC 8032, deterministic) by the
server's key, sent base64-encoded, together with ``key_id`` (the first 16 hex digits of the
SHA-256 of the raw 32-byte public key) so that a receiver can tell a wrongly keyed map from a
tampered one.  The map envelope's size depends on the number of phases, never on the number of
agents: agents derive their own setpoints from the map and their reference positions.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

from firmware_sim.motion_map import MapFormatError, MotionMap

ENVELOPE_FORMAT = "continuum-fleet/map-envelope"
"""The ``format`` tag of a map envelope."""

ENVELOPE_VERSION = 1
"""The version of the envelope's layout."""

SIGNING_DOMAIN = b"continuum-fleet/map-envelope/v1\n"
"""Prefix of the signed bytes, so a signature over a map can never be replayed as anything else."""

TELEMETRY_VERSION = 1
"""The version of the telemetry, rejected-map and violation layouts."""

KIND_MAP = "map"
"""Envelope kind: fly this map."""
KIND_WITHDRAW = "withdraw"
"""Envelope kind: the mission is aborted; hold where you are."""
ENVELOPE_KINDS = (KIND_MAP, KIND_WITHDRAW)

STATE_IDLE = "idle"
"""No verified map yet: the agent holds its initial position."""
STATE_WAITING = "waiting"
"""Map held, before its start time: the agent holds its reference position."""
STATE_FLYING = "flying"
"""Between the map's start and end: the agent tracks its setpoint."""
STATE_AT_GOAL = "at_goal"
"""After the map's end: the agent holds the final pose (its goal)."""
STATE_EXPIRED = "expired"
"""The map's validity ended with no renewal: the agent holds where it was."""
STATE_WITHDRAWN = "withdrawn"
"""The mission was withdrawn (aborted): the agent holds where it was."""
AGENT_STATES = (
    STATE_IDLE,
    STATE_WAITING,
    STATE_FLYING,
    STATE_AT_GOAL,
    STATE_EXPIRED,
    STATE_WITHDRAWN,
)

COMMAND_FORCE = "force"
"""Telemetry ``cmd_kind`` of a 2-D point mass: the command is a force, N."""
COMMAND_THRUST = "thrust"
"""Telemetry ``cmd_kind`` of a 3-D multirotor: the command is a thrust vector, N."""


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


# -- canonical JSON -----------------------------------------------------------------------------


def canonical_json(value: Any) -> bytes:
    """The one byte string of a JSON value: sorted keys, no spaces, ASCII, no NaN/inf.

    Raises :class:`WireFormatError` for values JSON cannot hold (NaN, inf, non-string keys).
    """
    try:
        return json.dumps(
            value, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False
        ).encode("ascii")
    except (TypeError, ValueError) as exc:
        raise WireFormatError(f"value is not canonical JSON ({exc}); use finite numbers") from None


def _loads(payload: bytes | bytearray | memoryview, what: str) -> dict[str, Any]:
    try:
        data = json.loads(bytes(payload))
    except (UnicodeDecodeError, ValueError):
        raise WireFormatError(f"{what}: payload is not JSON; expected a {what} object") from None
    if not isinstance(data, dict):
        raise WireFormatError(f"{what}: expected a JSON object, got {type(data).__name__}")
    return data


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


@dataclass(frozen=True)
class MapEnvelope:
    """A parsed (not yet verified) map envelope."""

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

    def body(self) -> dict[str, Any]:
        """The signed body object."""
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
        """``SIGNING_DOMAIN + canonical_json(body)``: what the signature covers."""
        return SIGNING_DOMAIN + canonical_json(self.body())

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


def _string(data: dict[str, Any], key: str, what: str) -> str:
    v = data.get(key)
    if not isinstance(v, str) or not v:
        raise WireFormatError(f"{what}.{key}: expected a non-empty string, got {v!r}")
    return v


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
    :class:`KeyExprError` naming the field).

    plan_version: >= 1.  start_time_unix_s, valid_until_unix_s: s since the Unix epoch, with
    valid_until_unix_s >= start_time_unix_s.  map_dict: ``MotionMap.to_dict()``, or None for a
    withdraw.
    """
    if kind not in ENVELOPE_KINDS:
        raise WireFormatError(f"kind: expected one of {ENVELOPE_KINDS}, got {kind!r}")
    check_name(fleet, "fleet")
    check_name(mission_id, "mission_id")
    if isinstance(plan_version, bool) or not isinstance(plan_version, int) or plan_version < 1:
        raise WireFormatError(f"plan_version: expected an integer >= 1, got {plan_version!r}")
    body = {"start_time_unix_s": start_time_unix_s, "valid_until_unix_s": valid_until_unix_s}
    start = _number(body, "start_time_unix_s", "envelope")
    until = _number(body, "valid_until_unix_s", "envelope")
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
    return MapEnvelope(
        kind=kind,
        fleet=fleet,
        mission_id=mission_id,
        plan_version=plan_version,
        start_time_unix_s=start,
        valid_until_unix_s=until,
        map_dict=map_dict,
        key_id=None,
        signature=None,
    )


def sign_envelope(envelope: MapEnvelope, private_key: Ed25519PrivateKey) -> MapEnvelope:
    """The envelope signed with private_key (Ed25519 is deterministic: same key, same bytes)."""
    signature = private_key.sign(envelope.signed_bytes)
    return MapEnvelope(
        **{**envelope.__dict__, "key_id": key_id(private_key), "signature": signature}
    )


def encode_envelope(envelope: MapEnvelope) -> bytes:
    """The envelope's payload bytes (canonical JSON)."""
    msg: dict[str, Any] = {
        "format": ENVELOPE_FORMAT,
        "version": ENVELOPE_VERSION,
        "body": envelope.body(),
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
    Returns canonical JSON of about 300 + 250 * phases bytes, independent of the agent count.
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


def parse_map_envelope(payload: bytes | bytearray | memoryview) -> MapEnvelope:
    """Parse an envelope's bytes, checking its structure and map but NOT its signature.

    Call :func:`verify_map_envelope` before trusting it.  Raises :class:`WireFormatError` naming
    the field.
    """
    data = _loads(payload, "map envelope")
    if data.get("format") != ENVELOPE_FORMAT:
        raise WireFormatError(f"format: expected {ENVELOPE_FORMAT!r}, got {data.get('format')!r}")
    if data.get("version") != ENVELOPE_VERSION:
        raise WireFormatError(
            f"version: {data.get('version')!r} is not supported (this build reads "
            f"{ENVELOPE_VERSION}); upgrade the agent"
        )
    extra = set(data) - {"format", "version", "body", "key_id", "signature"}
    if extra:
        raise WireFormatError(f"unknown keys in map envelope: {sorted(extra)}")
    body = data.get("body")
    if not isinstance(body, dict):
        raise WireFormatError("body: expected an object")
    keys = {
        "kind",
        "fleet",
        "mission_id",
        "plan_version",
        "start_time_unix_s",
        "valid_until_unix_s",
        "map",
    }
    if set(body) != keys:
        raise WireFormatError(f"body: expected exactly the keys {sorted(keys)}, got {sorted(body)}")
    try:
        env = envelope_body(
            kind=_string(body, "kind", "body"),
            fleet=_string(body, "fleet", "body"),
            mission_id=_string(body, "mission_id", "body"),
            plan_version=body["plan_version"],
            start_time_unix_s=body["start_time_unix_s"],
            valid_until_unix_s=body["valid_until_unix_s"],
            map_dict=body["map"],
        )
    except KeyExprError as exc:
        raise WireFormatError(f"body.{exc}") from None
    sig_text = data.get("signature")
    kid = data.get("key_id")
    if sig_text is None and kid is None:
        return env
    if not isinstance(sig_text, str) or not isinstance(kid, str):
        raise WireFormatError("signature, key_id: expected both as strings, or neither")
    try:
        sig = base64.b64decode(sig_text, validate=True)
    except (binascii.Error, ValueError):
        raise WireFormatError("signature: expected base64") from None
    if len(sig) != 64:
        raise WireFormatError(f"signature: expected 64 bytes, got {len(sig)}")
    return MapEnvelope(**{**env.__dict__, "key_id": kid, "signature": sig})


def verify_map_envelope(envelope: MapEnvelope, public_key: Ed25519PublicKey) -> None:
    """Raise :class:`SignatureError` unless envelope is signed by public_key's private key.

    Reasons: ``unsigned`` (no signature), ``wrong_key`` (signed by another key id),
    ``bad_signature`` (the signature does not verify: tampered or forged).
    """
    expected = key_id(public_key)
    if envelope.signature is None:
        raise SignatureError(
            "unsigned", "map is unsigned; only maps signed by the fleet server are flown"
        )
    if envelope.key_id != expected:
        raise SignatureError(
            "wrong_key",
            f"map is signed by key {envelope.key_id}, this agent trusts key {expected}; "
            "give the agent the server's public key (fleet_ed25519.pub)",
        )
    try:
        public_key.verify(envelope.signature, envelope.signed_bytes)
    except InvalidSignature:
        raise SignatureError(
            "bad_signature",
            f"map signature does not verify under key {expected}: the map was tampered with or "
            "forged",
        ) from None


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
    """The refused envelope's mission id, when it could be read."""
    plan_version: int | None
    """The refused envelope's plan version, when it could be read."""
    reason: str
    """Short code: ``unsigned``, ``wrong_key``, ``bad_signature``, ``stale_version``,
    ``wrong_fleet``, ``malformed``."""
    detail: str
    """Human-readable explanation."""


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


_esc = json.encoder.encode_basestring_ascii  # the C encoder json.dumps uses for strings
_frepr = float.__repr__  # json.dumps writes finite floats with float.__repr__
_isfinite = math.isfinite


def _fvec(values: Sequence[float], what: str) -> str:
    out = [float(v) for v in values]
    if not all(map(_isfinite, out)):
        raise WireFormatError(f"{what}: every value must be finite, got {out}")
    return ",".join(map(_frepr, out))


def _fnum(value: float, what: str) -> str:
    v = float(value)
    if not _isfinite(v):
        raise WireFormatError(f"{what}: must be finite, got {v}")
    return _frepr(v)


def _opt_str(value: str | None) -> str:
    return "null" if value is None else _esc(value)


def build_telemetry(sample: TelemetrySample) -> bytes:
    """A telemetry sample's payload bytes: ``canonical_json(telemetry_dict(sample))``.

    Written out by hand in the canonical key order, because an agent sends one every tick:
    about 4 times cheaper than the generic encoder, and byte-identical to it
    (``tests/firmware_sim/test_wire.py`` checks both against each other and a golden file).
    """
    if sample.state not in AGENT_STATES:
        raise WireFormatError(f"state: expected one of {AGENT_STATES}, got {sample.state!r}")
    if sample.command_kind not in (COMMAND_FORCE, COMMAND_THRUST):
        raise WireFormatError(
            f"command_kind: expected 'force' or 'thrust', got {sample.command_kind!r}"
        )
    pv = sample.plan_version
    if pv is not None and (isinstance(pv, bool) or not isinstance(pv, int)):
        raise WireFormatError(f"plan_version: expected an integer or None, got {pv!r}")
    text = (
        f'{{"agent":{_esc(sample.agent_id)},'
        f'"cmd":[{_fvec(sample.command, "command")}],'
        f'"cmd_N":{_fnum(sample.command_N, "command_N")},'
        f'"cmd_kind":"{sample.command_kind}",'
        f'"err_m":{_fnum(sample.tracking_error_m, "tracking_error_m")},'
        f'"kind":"telemetry",'
        f'"mission":{_opt_str(sample.mission_id)},'
        f'"plan_version":{"null" if pv is None else int.__repr__(pv)},'
        f'"pos":[{_fvec(sample.position, "position")}],'
        f'"sp_acc":[{_fvec(sample.setpoint_acceleration, "setpoint_acceleration")}],'
        f'"sp_pos":[{_fvec(sample.setpoint_position, "setpoint_position")}],'
        f'"sp_vel":[{_fvec(sample.setpoint_velocity, "setpoint_velocity")}],'
        f'"state":"{sample.state}",'
        f'"t":{_fnum(sample.t_unix_s, "t_unix_s")},'
        f'"v":{TELEMETRY_VERSION},'
        f'"vel":[{_fvec(sample.velocity, "velocity")}]}}'
    )
    return text.encode("ascii")


def build_map_rejected(notice: MapRejected) -> bytes:
    """A rejected-map notice's payload bytes (``"kind": "map_rejected"``, telemetry topic)."""
    return canonical_json(
        {
            "kind": "map_rejected",
            "v": TELEMETRY_VERSION,
            "agent": notice.agent_id,
            "t": float(notice.t_unix_s),
            "mission": notice.mission_id,
            "plan_version": notice.plan_version,
            "reason": notice.reason,
            "detail": notice.detail,
        }
    )


def _tuple(data: dict[str, Any], key: str, dim: int | None) -> tuple[float, ...]:
    v = data.get(key)
    if type(v) is list and (dim is None or len(v) == dim) and all(type(x) is float for x in v):
        return tuple(v)  # the fast path: what build_telemetry writes
    if not isinstance(v, list) or (dim is not None and len(v) != dim):
        raise WireFormatError(f"telemetry.{key}: expected a list of {dim or 2} or 3 numbers")
    out = []
    for x in v:
        if isinstance(x, bool) or not isinstance(x, int | float):
            raise WireFormatError(f"telemetry.{key}: expected numbers, got {x!r}")
        out.append(float(x))
    return tuple(out)


def _optional_int(data: dict[str, Any], key: str, what: str) -> int | None:
    v = data.get(key)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int):
        raise WireFormatError(f"{what}.{key}: expected an integer or null, got {v!r}")
    return v


def _optional_str(data: dict[str, Any], key: str, what: str) -> str | None:
    v = data.get(key)
    if v is not None and not isinstance(v, str):
        raise WireFormatError(f"{what}.{key}: expected a string or null, got {v!r}")
    return v


def parse_agent_message(payload: bytes | bytearray | memoryview) -> TelemetrySample | MapRejected:
    """Parse a message from an agent's telemetry key: a sample or a rejected-map notice.

    Raises :class:`WireFormatError` naming the field.
    """
    data = _loads(payload, "telemetry")
    if data.get("v") != TELEMETRY_VERSION:
        raise WireFormatError(f"telemetry.v: expected {TELEMETRY_VERSION}, got {data.get('v')!r}")
    kind = data.get("kind")
    agent = _string(data, "agent", "telemetry")
    t = _number(data, "t", "telemetry")
    mission = _optional_str(data, "mission", "telemetry")
    version = _optional_int(data, "plan_version", "telemetry")
    if kind == "map_rejected":
        return MapRejected(
            agent_id=agent,
            t_unix_s=t,
            mission_id=mission,
            plan_version=version,
            reason=_string(data, "reason", "map_rejected"),
            detail=str(data.get("detail", "")),
        )
    if kind != "telemetry":
        raise WireFormatError(
            f"telemetry.kind: expected 'telemetry' or 'map_rejected', got {kind!r}"
        )
    state = data.get("state")
    if state not in AGENT_STATES:
        raise WireFormatError(f"telemetry.state: expected one of {AGENT_STATES}, got {state!r}")
    pos = _tuple(data, "pos", None)
    if len(pos) not in (2, 3):
        raise WireFormatError(f"telemetry.pos: expected 2 or 3 numbers, got {len(pos)}")
    dim = len(pos)
    cmd_kind = data.get("cmd_kind")
    if cmd_kind not in (COMMAND_FORCE, COMMAND_THRUST):
        raise WireFormatError(f"telemetry.cmd_kind: expected 'force' or 'thrust', got {cmd_kind!r}")
    return TelemetrySample(
        agent_id=agent,
        t_unix_s=t,
        mission_id=mission,
        plan_version=version,
        state=state,
        position=pos,
        velocity=_tuple(data, "vel", dim),
        command=_tuple(data, "cmd", dim),
        command_N=_number(data, "cmd_N", "telemetry"),
        command_kind=cmd_kind,
        setpoint_position=_tuple(data, "sp_pos", dim),
        setpoint_velocity=_tuple(data, "sp_vel", dim),
        setpoint_acceleration=_tuple(data, "sp_acc", dim),
        tracking_error_m=_number(data, "err_m", "telemetry"),
    )


# -- violations ---------------------------------------------------------------------------------

VIOLATION_CHECKS = (
    "separation",
    "force",
    "thrust_max",
    "thrust_min",
    "tracking",
    "domain",
    "obstacle",
    "silent",
    "vanished",
    "map_rejected",
)
"""The checker's violation kinds."""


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


def build_violation(violation: Violation) -> bytes:
    """A violation's payload bytes on the violations topic (``"kind": "violation"``)."""
    if violation.check not in VIOLATION_CHECKS:
        raise WireFormatError(f"check: expected one of {VIOLATION_CHECKS}, got {violation.check!r}")
    return canonical_json({"kind": "violation", "v": TELEMETRY_VERSION, **violation.to_dict()})


def parse_violation(payload: bytes | bytearray | memoryview) -> Violation:
    """Parse :func:`build_violation`'s output; raises :class:`WireFormatError`."""
    data = _loads(payload, "violation")
    if data.get("kind") != "violation" or data.get("v") != TELEMETRY_VERSION:
        raise WireFormatError("violation: expected kind 'violation' and v 1")
    check = data.get("check")
    if check not in VIOLATION_CHECKS:
        raise WireFormatError(f"violation.check: expected one of {VIOLATION_CHECKS}")
    agents = data.get("agents")
    if not isinstance(agents, list) or not all(isinstance(a, str) for a in agents):
        raise WireFormatError("violation.agents: expected a list of agent ids")
    tm = data.get("t_mission_s")
    return Violation(
        check=check,
        agents=tuple(agents),
        t_unix_s=_number(data, "t_unix_s", "violation"),
        t_mission_s=None if tm is None else _number(data, "t_mission_s", "violation"),
        value=_number(data, "value", "violation"),
        limit=_number(data, "limit", "violation"),
        unit=_string(data, "unit", "violation"),
        mission_id=_optional_str(data, "mission_id", "violation"),
        message=str(data.get("message", "")),
    )
