"""Leaders mode on the wire: the signed leader brief and the leaders' state stream (pure).

Keys (under ``fleet/<fleet>/``):

- ``briefs/<mission>``: the **leader brief**, a signed envelope (Ed25519 over
  :data:`BRIEF_SIGNING_DOMAIN` and the body bytes, the map envelope's scheme) naming the mission,
  its plan version, start and validity, the leaders' reference positions (leader k is the agent
  whose reference position is the k-th), and the stream's horizon.  It carries no map: a
  follower derives its weights from its own reference position and these
  (:func:`firmware_sim.leaders.weight_sets`), exactly as the server did when it certified them.
- ``leaders/<mission>/<k>``: leader k's **state**, every ``stream_period_s``: its setpoint
  position, velocity and acceleration at mission time ``t_s``, and its agent state.  Unsigned:
  the bus's ACL lets only enrolled agents put there, and a lying leader is the checker's to
  catch (docs/leaders.md, "Faults").

Both are canonical JSON (sorted keys, no spaces); ``tests/firmware_sim/golden/`` holds one of
each, byte for byte.
"""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from firmware_sim.wire import (
    AGENT_STATES,
    SignatureError,
    WireFormatError,
    canonical_json,
    check_name,
    fleet_prefix,
    key_id,
)

BRIEF_FORMAT = "continuum-fleet/leader-brief"
BRIEF_VERSION = 1
BRIEF_SIGNING_DOMAIN = b"continuum-fleet/leader-brief/v1\n"
STATE_FORMAT = "continuum-fleet/leader-state"
STATE_VERSION = 1
MAX_LEADERS = 5


def brief_key(fleet: str, mission_id: str) -> str:
    """``fleet/<fleet>/briefs/<mission>``."""
    return f"{fleet_prefix(fleet)}/briefs/{check_name(mission_id, 'mission_id')}"


def all_briefs_key(fleet: str) -> str:
    """Every mission's brief: ``fleet/<fleet>/briefs/*``."""
    return f"{fleet_prefix(fleet)}/briefs/*"


def leader_key(fleet: str, mission_id: str, index: int) -> str:
    """``fleet/<fleet>/leaders/<mission>/<k>``: leader k's state stream."""
    return f"{fleet_prefix(fleet)}/leaders/{check_name(mission_id, 'mission_id')}/{int(index)}"


def mission_leaders_key(fleet: str, mission_id: str) -> str:
    """Every leader's stream of one mission: ``fleet/<fleet>/leaders/<mission>/*``."""
    return f"{fleet_prefix(fleet)}/leaders/{check_name(mission_id, 'mission_id')}/*"


def _finite(v: Any, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise WireFormatError(f"{what}: expected a finite number, got {v!r}")
    return float(v)


def _vector(v: Any, dim: int, what: str) -> tuple[float, ...]:
    if not isinstance(v, list | tuple) or len(v) != dim:
        raise WireFormatError(f"{what}: expected {dim} numbers, got {v!r}")
    return tuple(_finite(x, f"{what}[{i}]") for i, x in enumerate(v))


def _json_object(payload: bytes | bytearray | memoryview, what: str) -> dict[str, Any]:
    try:
        obj = json.loads(bytes(payload))
    except (ValueError, UnicodeDecodeError) as exc:
        raise WireFormatError(f"{what}: not JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise WireFormatError(f"{what}: expected a JSON object")
    return obj


# -- the brief ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class LeaderBrief:
    """A leader brief (verified only when it came from :func:`open_brief`)."""

    fleet: str
    mission_id: str
    plan_version: int
    """The plan version of the map the leaders fly, >= 1."""
    start_time_unix_s: float
    """The map's t = 0, s since the Unix epoch (server clock)."""
    valid_until_unix_s: float
    """s since the Unix epoch: a follower does not join after it."""
    leader_references: tuple[tuple[float, ...], ...]
    """The leaders' reference positions, m, shape (L, dim)."""
    horizon_s: float
    """The oldest leader state a follower extrapolates, s (the certified H)."""
    stream_period_s: float
    """How often each leader sends, s."""
    follower_budget_m: float
    """The tracking budget the plan was certified with, m (a follower joins within it)."""

    @property
    def dim(self) -> int:
        """2 or 3."""
        return len(self.leader_references[0])

    def body(self) -> dict[str, Any]:
        """The body object (what the signature covers, as canonical JSON)."""
        return {
            "fleet": self.fleet,
            "mission_id": self.mission_id,
            "plan_version": self.plan_version,
            "start_time_unix_s": self.start_time_unix_s,
            "valid_until_unix_s": self.valid_until_unix_s,
            "leader_references": [list(r) for r in self.leader_references],
            "horizon_s": self.horizon_s,
            "stream_period_s": self.stream_period_s,
            "follower_budget_m": self.follower_budget_m,
        }


def checked_brief(body: dict[str, Any]) -> LeaderBrief:
    """A brief from its body object, every field checked (:class:`WireFormatError` names it)."""
    want = set(LeaderBrief.__dataclass_fields__)
    got = set(body)
    if got != want:
        raise WireFormatError(
            f"leader brief: fields {sorted(got ^ want)} are missing or unknown; expected "
            f"{sorted(want)}"
        )
    check_name(body["fleet"], "fleet")
    check_name(body["mission_id"], "mission_id")
    v = body["plan_version"]
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise WireFormatError(f"plan_version: expected an integer >= 1, got {v!r}")
    refs = body["leader_references"]
    if not isinstance(refs, list) or not 2 <= len(refs) <= MAX_LEADERS:
        raise WireFormatError(
            f"leader_references: expected 2 to {MAX_LEADERS} positions, got {refs!r}"
        )
    dim = len(refs[0]) if isinstance(refs[0], list) else 0
    if dim not in (2, 3):
        raise WireFormatError("leader_references: each position has 2 or 3 coordinates")
    start = _finite(body["start_time_unix_s"], "start_time_unix_s")
    until = _finite(body["valid_until_unix_s"], "valid_until_unix_s")
    if until < start:
        raise WireFormatError("valid_until_unix_s: before start_time_unix_s")
    horizon = _finite(body["horizon_s"], "horizon_s")
    period = _finite(body["stream_period_s"], "stream_period_s")
    budget = _finite(body["follower_budget_m"], "follower_budget_m")
    if not (0.0 < period <= horizon <= 1.0) or budget < 0.0:
        raise WireFormatError(
            "horizon_s, stream_period_s, follower_budget_m: need 0 < period <= horizon <= 1 s "
            "and a budget >= 0 m"
        )
    return LeaderBrief(
        fleet=body["fleet"],
        mission_id=body["mission_id"],
        plan_version=v,
        start_time_unix_s=start,
        valid_until_unix_s=until,
        leader_references=tuple(
            _vector(r, dim, f"leader_references[{k}]") for k, r in enumerate(refs)
        ),
        horizon_s=horizon,
        stream_period_s=period,
        follower_budget_m=budget,
    )


def build_brief(brief: LeaderBrief, private_key: Ed25519PrivateKey) -> bytes:
    """The signed brief's payload bytes (about 600 bytes, whatever the fleet's size)."""
    body = canonical_json(checked_brief(brief.body()).body())
    signature = private_key.sign(BRIEF_SIGNING_DOMAIN + body)
    return canonical_json(
        {
            "format": BRIEF_FORMAT,
            "version": BRIEF_VERSION,
            "body": base64.b64encode(body).decode("ascii"),
            "key_id": key_id(private_key),
            "signature": base64.b64encode(signature).decode("ascii"),
        }
    )


def open_brief(
    payload: bytes | bytearray | memoryview, public_key: Ed25519PublicKey
) -> LeaderBrief:
    """Verify and parse a brief: :class:`SignatureError` unless public_key signed exactly these
    body bytes, :class:`WireFormatError` for a malformed one (the body is read only once its
    signature verified)."""
    frame = _json_object(payload, "leader brief")
    if frame.get("format") != BRIEF_FORMAT or frame.get("version") != BRIEF_VERSION:
        raise WireFormatError(
            f"leader brief: expected format {BRIEF_FORMAT!r} version {BRIEF_VERSION}, got "
            f"{frame.get('format')!r} version {frame.get('version')!r}"
        )
    try:
        body = base64.b64decode(frame["body"], validate=True)
        signature = base64.b64decode(frame["signature"], validate=True)
    except (KeyError, TypeError, ValueError):
        raise SignatureError("unsigned", "leader brief: unsigned or not base64; refused") from None
    try:
        public_key.verify(signature, BRIEF_SIGNING_DOMAIN + body)
    except InvalidSignature:
        raise SignatureError(
            "bad_signature",
            "leader brief: the signature does not verify with the fleet server's key",
        ) from None
    return checked_brief(_json_object(body, "leader brief body"))


# -- the state stream --------------------------------------------------------------------------


@dataclass(frozen=True)
class LeaderStateMessage:
    """One leader's setpoint state at one instant."""

    mission_id: str
    plan_version: int
    """The version of the map it flies."""
    index: int
    """k: which leader (its place in the brief's references)."""
    t_s: float
    """Mission time of the state, s since the map's t = 0."""
    position: tuple[float, ...]
    """Setpoint position, m."""
    velocity: tuple[float, ...]
    """Setpoint velocity, m/s."""
    acceleration: tuple[float, ...]
    """Setpoint acceleration, m/s^2."""
    state: str
    """The leader's agent state (:data:`firmware_sim.wire.AGENT_STATES`)."""


def build_leader_state(msg: LeaderStateMessage) -> bytes:
    """The state's payload bytes: canonical JSON, about 230 bytes in 2-D."""
    dim = len(msg.position)
    if dim not in (2, 3):
        raise WireFormatError(f"position: 2 or 3 coordinates, got {dim}")
    return canonical_json(
        {
            "format": STATE_FORMAT,
            "version": STATE_VERSION,
            "mission_id": check_name(msg.mission_id, "mission_id"),
            "plan_version": int(msg.plan_version),
            "index": int(msg.index),
            "t_s": _finite(msg.t_s, "t_s"),
            "p": list(_vector(list(msg.position), dim, "position")),
            "v": list(_vector(list(msg.velocity), dim, "velocity")),
            "a": list(_vector(list(msg.acceleration), dim, "acceleration")),
            "state": _state(msg.state),
        }
    )


def _state(s: Any) -> str:
    if s not in AGENT_STATES:
        raise WireFormatError(f"state: expected one of {AGENT_STATES}, got {s!r}")
    return str(s)


def parse_leader_state(payload: bytes | bytearray | memoryview) -> LeaderStateMessage:
    """Parse a leader state (:class:`WireFormatError` names the bad field)."""
    obj = _json_object(payload, "leader state")
    want = {
        "format",
        "version",
        "mission_id",
        "plan_version",
        "index",
        "t_s",
        "p",
        "v",
        "a",
        "state",
    }
    if set(obj) != want:
        raise WireFormatError(f"leader state: fields {sorted(set(obj) ^ want)} missing or unknown")
    if obj["format"] != STATE_FORMAT or obj["version"] != STATE_VERSION:
        raise WireFormatError(f"leader state: expected format {STATE_FORMAT!r} version 1")
    index, version = obj["index"], obj["plan_version"]
    for name, v, low in (("index", index, 0), ("plan_version", version, 1)):
        if isinstance(v, bool) or not isinstance(v, int) or not low <= v:
            raise WireFormatError(f"{name}: expected an integer >= {low}, got {v!r}")
    if index >= MAX_LEADERS:
        raise WireFormatError(f"index: at most {MAX_LEADERS - 1}, got {index}")
    p = obj["p"]
    dim = len(p) if isinstance(p, list) else 0
    if dim not in (2, 3):
        raise WireFormatError("p: 2 or 3 coordinates")
    return LeaderStateMessage(
        mission_id=check_name(obj["mission_id"], "mission_id"),
        plan_version=version,
        index=index,
        t_s=_finite(obj["t_s"], "t_s"),
        position=_vector(p, dim, "p"),
        velocity=_vector(obj["v"], dim, "v"),
        acceleration=_vector(obj["a"], dim, "a"),
        state=_state(obj["state"]),
    )


def streamed_setpoint(
    motion_map: Any, stop: Any, reference: Sequence[float], t_s: float
) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
    """A leader's setpoint to stream for mission time t_s (s): the map's first pose at rest
    before t = 0 (the map holds it until then), the map's, or its stop's (``stop``: a
    :class:`firmware_sim.stop.Stop` in force, else None).  reference: the leader's X, m.
    Returns (p m, v m/s, a m/s^2), each length dim."""
    from firmware_sim.evaluator import evaluate

    X = tuple(float(x) for x in reference)
    if t_s < 0.0:
        p, _, _ = evaluate(motion_map, 0.0, X)
        zero = tuple(0.0 for _ in X)
        return tuple(float(x) for x in p), zero, zero
    if stop is None:
        p, v, a = evaluate(motion_map, t_s, X)
    else:
        p, v, a = stop.setpoint(motion_map, t_s, X)
    return (
        tuple(float(x) for x in p),
        tuple(float(x) for x in v),
        tuple(float(x) for x in a),
    )


def briefed(view: Any, vm: Any) -> LeaderBrief | None:
    """The brief of view (a :class:`firmware_sim.follower.LeaderView`, or None) when it briefs
    exactly the map vm flies (its mission and plan version; a later map was not briefed)."""
    if view is None or vm is None or vm.motion_map is None:
        return None
    brief = view.brief
    if brief.mission_id != vm.mission_id or brief.plan_version != vm.plan_version:
        return None
    return brief


def stream_slot(brief: LeaderBrief, now_server_s: float) -> int:
    """Which stream period of the server's clock now_server_s (s) is in: a leader streams once
    per slot."""
    return math.floor(now_server_s / brief.stream_period_s + 1e-6)


def leader_state(
    vm: Any,
    brief: LeaderBrief,
    index: int,
    now_server_s: float,
    stop: Any,
    reference: Sequence[float],
    state: str,
    lie_m: Sequence[float] | None = None,
) -> LeaderStateMessage:
    """Leader index's state to stream at now_server_s (s, server clock), for the horizon ahead:
    on time, a follower then holds a state at or before its instant and one after it, so it
    interpolates the velocity and acceleration it feeds its vehicle
    (:func:`firmware_sim.leaders.follow`).

    vm: the verified map flown; stop: its stop in force (:class:`firmware_sim.stop.Stop`) or
    None; reference: the leader's X, m; state: its agent state; lie_m: TEST AID, an offset added
    to the streamed position from t = 1 s on, m."""
    t_s = now_server_s - vm.start_time_unix_s + brief.horizon_s
    p, v, a = streamed_setpoint(vm.motion_map, stop, reference, t_s)
    if lie_m is not None and t_s >= 1.0:
        p = tuple(x + d for x, d in zip(p, lie_m, strict=True))
    return LeaderStateMessage(vm.mission_id, brief.plan_version, index, t_s, p, v, a, state)


def leader_index(brief: LeaderBrief, reference: Sequence[float], tol_m: float = 1e-9) -> int | None:
    """Which leader of the brief an agent with this reference position (m) is, or None."""
    for k, r in enumerate(brief.leader_references):
        if len(r) == len(reference) and all(
            abs(a - b) <= tol_m for a, b in zip(r, reference, strict=True)
        ):
            return k
    return None
