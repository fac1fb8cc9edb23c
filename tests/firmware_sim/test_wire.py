"""The wire formats: byte-for-byte golden files, round trips, signature checks, key expressions.

Regenerate the golden files (after a deliberate format change only) with
``UPDATE_GOLDEN=1 pytest tests/firmware_sim/test_wire.py``.
"""

from __future__ import annotations

import base64
import json
import math
import os
from pathlib import Path
from typing import get_args

import numpy as np
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim import wire
from firmware_sim.motion_map import BoxPose, MotionMap, Phase

GOLDEN = Path(__file__).parent / "golden"
KEY = Ed25519PrivateKey.from_private_bytes(bytes(range(32)))
OTHER_KEY = Ed25519PrivateKey.from_private_bytes(bytes(range(1, 33)))


def two_phase_map() -> MotionMap:
    a = BoxPose(center=(0.0, 0.0), yaw_rad=0.0, scale=(1.0, 1.0))
    b = BoxPose(center=(10.0, 2.0), yaw_rad=0.5, scale=(0.5, 1.5))
    c = BoxPose(center=(20.0, 0.0), yaw_rad=0.0, scale=(1.0, 1.0))
    return MotionMap(
        dim=2,
        reference_center=(0.0, 0.0),
        reference_yaw_rad=0.0,
        phases=(
            Phase(t0_s=0.0, duration_s=3.0, profile="min_jerk", start=a, end=b),
            Phase(t0_s=3.0, duration_s=3.5, profile="cycloid", start=b, end=c),
        ),
    )


def envelope_bytes(**over) -> bytes:
    args = dict(
        fleet="demo",
        mission_id="m-0001",
        plan_version=7,
        start_time_unix_s=1_797_000_000.25,
        valid_until_unix_s=1_797_000_600.25,
        private_key=KEY,
    )
    args.update(over)
    return wire.build_map_envelope(two_phase_map(), **args)


def sample() -> wire.TelemetrySample:
    return wire.TelemetrySample(
        agent_id="a03",
        t_unix_s=1_797_000_001.5,
        mission_id="m-0001",
        plan_version=7,
        state=wire.STATE_FLYING,
        position=(1.25, -0.5),
        velocity=(0.75, 0.0),
        command=(3.0, -0.125),
        command_N=3.002602,
        command_kind=wire.COMMAND_FORCE,
        setpoint_position=(1.3, -0.5),
        setpoint_velocity=(0.8, 0.0),
        setpoint_acceleration=(0.1, 0.0),
        tracking_error_m=0.05,
        clock_offset_s=-0.0015,
        clock_uncertainty_s=0.0004,
    )


def edited(data: bytes, mutate) -> bytes:
    """The envelope with mutate(frame, body) applied to its outer object and its decoded body,
    the body re-encoded (base64 of canonical JSON) and the signature kept as it was."""
    frame = json.loads(data)
    sent = frame["body"]
    body = json.loads(base64.b64decode(sent))
    mutate(frame, body)
    if frame.get("body") == sent:  # mutate edited the body, not the frame's body field
        frame["body"] = base64.b64encode(wire.canonical_json(body)).decode("ascii")
    return wire.canonical_json(frame)


def signed_frame(body_bytes: bytes, key: Ed25519PrivateKey = KEY) -> bytes:
    """A version-2 envelope around body_bytes exactly as given, signed by key."""
    signature = key.sign(wire.SIGNING_DOMAIN + body_bytes)
    return wire.canonical_json(
        {
            "format": wire.ENVELOPE_FORMAT,
            "version": wire.ENVELOPE_VERSION,
            "body": base64.b64encode(body_bytes).decode("ascii"),
            "key_id": wire.key_id(key),
            "signature": base64.b64encode(signature).decode("ascii"),
        }
    )


def golden(name: str, data: bytes) -> bytes:
    path = GOLDEN / name
    if os.environ.get("UPDATE_GOLDEN"):
        path.write_bytes(data)
    return path.read_bytes()


def test_map_envelope_matches_golden_bytes() -> None:
    data = envelope_bytes()
    assert data == golden("map_envelope.json", data)
    # the body, readable: canonical JSON, what the signature covers after the domain prefix
    body = wire.parse_map_envelope(data).body_bytes
    assert body == golden("map_envelope_body.json", body)
    assert wire.parse_map_envelope(data).signed_bytes == wire.SIGNING_DOMAIN + body


def test_withdraw_envelope_matches_golden_bytes() -> None:
    data = wire.build_withdraw_envelope(
        fleet="demo",
        mission_id="m-0001",
        plan_version=8,
        issued_unix_s=1_797_000_002.0,
        private_key=KEY,
    )
    assert data == golden("withdraw_envelope.json", data)
    env = wire.parse_map_envelope(data)
    wire.verify_map_envelope(env, KEY.public_key())
    assert env.kind == wire.KIND_WITHDRAW and env.map_dict is None


def test_telemetry_matches_golden_bytes_and_round_trips() -> None:
    data = wire.build_telemetry(sample())
    assert data == golden("telemetry.json", data)
    assert wire.parse_agent_message(data) == sample()


def test_map_rejected_matches_golden_bytes_and_round_trips() -> None:
    notice = wire.MapRejected(
        agent_id="a03",
        t_unix_s=1_797_000_000.5,
        mission_id="m-0001",
        plan_version=6,
        reason="stale_version",
        detail="plan version 6 is not newer than 7",
    )
    data = wire.build_map_rejected(notice)
    assert data == golden("map_rejected.json", data)
    assert wire.parse_agent_message(data) == notice


def test_violation_matches_golden_bytes_and_round_trips() -> None:
    v = wire.Violation(
        check="separation",
        agents=("a01", "a02"),
        t_unix_s=1_797_000_003.0,
        t_mission_s=2.75,
        value=0.31,
        limit=0.5,
        unit="m",
        mission_id="m-0001",
        message="a01 and a02 are 0.310 m apart (min 0.5 m)",
    )
    data = wire.build_violation(v)
    assert data == golden("violation.json", data)
    assert wire.parse_violation(data) == v


def test_envelope_round_trip_verifies_and_restores_the_map() -> None:
    env = wire.parse_map_envelope(envelope_bytes())
    wire.verify_map_envelope(env, KEY.public_key())
    assert env.motion_map() == two_phase_map()
    assert (env.fleet, env.mission_id, env.plan_version) == ("demo", "m-0001", 7)
    assert env.start_time_unix_s == 1_797_000_000.25
    assert env.valid_until_unix_s == 1_797_000_600.25
    assert env.key_id == wire.key_id(KEY)


def test_unsigned_envelope_is_rejected_as_unsigned() -> None:
    msg = json.loads(envelope_bytes())
    del msg["signature"], msg["key_id"]
    env = wire.parse_map_envelope(wire.canonical_json(msg))
    with pytest.raises(wire.SignatureError) as err:
        wire.verify_map_envelope(env, KEY.public_key())
    assert err.value.reason == "unsigned"


def test_tampered_envelope_is_rejected_as_bad_signature() -> None:
    data = edited(
        envelope_bytes(), lambda f, b: b.update(start_time_unix_s=b["start_time_unix_s"] + 1)
    )
    env = wire.parse_map_envelope(data)
    with pytest.raises(wire.SignatureError) as err:
        wire.verify_map_envelope(env, KEY.public_key())
    assert err.value.reason == "bad_signature"


def test_tampered_map_phase_is_rejected() -> None:
    def move_phase_end(frame: dict, body: dict) -> None:
        body["map"]["phases"][0]["to"]["center"][0] = 11.0
        body["map"]["phases"][1]["from"]["center"][0] = 11.0

    env = wire.parse_map_envelope(edited(envelope_bytes(), move_phase_end))
    with pytest.raises(wire.SignatureError) as err:
        wire.verify_map_envelope(env, KEY.public_key())
    assert err.value.reason == "bad_signature"


def test_wrongly_keyed_envelope_is_rejected_as_wrong_key() -> None:
    env = wire.parse_map_envelope(envelope_bytes(private_key=OTHER_KEY))
    with pytest.raises(wire.SignatureError) as err:
        wire.verify_map_envelope(env, KEY.public_key())
    assert err.value.reason == "wrong_key"
    assert wire.key_id(KEY) in str(err.value)


def test_forged_key_id_is_caught_by_the_signature() -> None:
    msg = json.loads(envelope_bytes(private_key=OTHER_KEY))
    msg["key_id"] = wire.key_id(KEY)
    env = wire.parse_map_envelope(wire.canonical_json(msg))
    with pytest.raises(wire.SignatureError) as err:
        wire.verify_map_envelope(env, KEY.public_key())
    assert err.value.reason == "bad_signature"


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda f, b: f.update(format="other"), "format"),
        (lambda f, b: f.update(version=3), "version"),
        (lambda f, b: b.update(plan_version=0), "plan_version"),
        (lambda f, b: b.update(plan_version=True), "plan_version"),
        (lambda f, b: b.update(start_time_unix_s="now"), "start_time_unix_s"),
        (lambda f, b: b.update(valid_until_unix_s=1.0), "valid_until_unix_s"),
        (lambda f, b: b.update(fleet="a/b"), "fleet"),
        (lambda f, b: b["map"].update(dim=4), "map"),
        (lambda f, b: f.update(signature="!!"), "signature"),
        (lambda f, b: f.update(extra=1), "unknown keys"),
        (lambda f, b: b.update(extra=1), r"body: unknown keys \[`extra`\]"),
        (lambda f, b: b.pop("map"), r"body: .*missing required field `map`"),
        (lambda f, b: f.update(body="not base64!"), "body: expected the base64"),
        (lambda f, b: f.pop("key_id"), "signature, key_id"),
    ],
)
def test_malformed_envelopes_name_the_field(mutate, field: str) -> None:
    with pytest.raises(wire.WireFormatError, match=field):
        wire.parse_map_envelope(edited(envelope_bytes(), mutate))


def test_a_version_1_envelope_is_refused_naming_the_upgrade() -> None:
    """Version 1 signed a re-serialisation of the body; agents refuse it (a replayed or
    downgraded v1 map is never flown), even when its v1 signature is valid."""
    v1 = (GOLDEN / "map_envelope_v1.json").read_bytes()
    old = json.loads(v1)
    assert old["version"] == 1  # and its signature is valid under the version-1 rule:
    v1_signed = b"continuum-fleet/map-envelope/v1\n" + json.dumps(
        old["body"], sort_keys=True, separators=(",", ":")
    ).encode("ascii")
    KEY.public_key().verify(base64.b64decode(old["signature"]), v1_signed)
    with pytest.raises(wire.WireFormatError, match=r"version: 1 .*upgrade the fleet server"):
        wire.parse_map_envelope(v1)
    with pytest.raises(wire.WireFormatError, match="version"):
        wire.open_map_envelope(v1, KEY.public_key())


def test_the_signature_covers_the_body_bytes_as_sent_not_a_reserialisation() -> None:
    body = wire.parse_map_envelope(envelope_bytes()).body()
    # a body no canonical writer would produce: indented, keys in reverse order
    loose = json.dumps(dict(reversed(list(body.items()))), indent=2).encode()
    assert loose != wire.canonical_json(body)
    env = wire.open_map_envelope(signed_frame(loose), KEY.public_key())
    assert env.body_bytes == loose and env.body() == body
    assert env.motion_map() == two_phase_map()
    # the same values in other bytes (the canonical form) under that signature: refused
    frame = json.loads(signed_frame(loose))
    frame["body"] = base64.b64encode(wire.canonical_json(body)).decode("ascii")
    with pytest.raises(wire.SignatureError) as err:
        wire.open_map_envelope(wire.canonical_json(frame), KEY.public_key())
    assert err.value.reason == "bad_signature"


def test_open_verifies_the_bytes_before_it_parses_them() -> None:
    garbage = b'{"kind": "map", "fleet": "demo", "map": {"dim": 4}'  # truncated, unsigned JSON
    with pytest.raises(wire.SignatureError) as err:
        wire.open_map_envelope(signed_frame(garbage, OTHER_KEY), KEY.public_key())
    assert err.value.reason == "wrong_key"
    forged = json.loads(signed_frame(garbage, OTHER_KEY))
    forged["key_id"] = wire.key_id(KEY)
    with pytest.raises(wire.SignatureError) as err:
        wire.open_map_envelope(wire.canonical_json(forged), KEY.public_key())
    assert err.value.reason == "bad_signature"
    # correctly signed but malformed: only now is it parsed, and refused naming the problem
    with pytest.raises(wire.WireFormatError, match="body: payload is not JSON"):
        wire.open_map_envelope(signed_frame(garbage), KEY.public_key())


def test_a_withdraw_is_signed_over_its_bytes_too() -> None:
    data = wire.build_withdraw_envelope(
        fleet="demo", mission_id="m-0001", plan_version=8, issued_unix_s=5.0, private_key=KEY
    )
    assert wire.open_map_envelope(data, KEY.public_key()).kind == wire.KIND_WITHDRAW
    with pytest.raises(wire.SignatureError) as err:
        wire.open_map_envelope(
            edited(data, lambda f, b: b.update(mission_id="m-0002")), KEY.public_key()
        )
    assert err.value.reason == "bad_signature"


def test_envelope_ids_read_what_a_refused_envelope_claims() -> None:
    tampered = edited(envelope_bytes(), lambda f, b: b.update(plan_version=99))
    assert wire.envelope_ids(tampered) == ("m-0001", 99)
    assert wire.envelope_ids(b"garbage") == (None, None)
    assert wire.envelope_ids(signed_frame(b"[1]")) == (None, None)


def test_garbage_payload_is_a_wire_format_error() -> None:
    with pytest.raises(wire.WireFormatError):
        wire.parse_map_envelope(b"\xff\x00not json")
    with pytest.raises(wire.WireFormatError):
        wire.parse_agent_message(b"[1, 2]")


def test_map_envelope_size_does_not_depend_on_the_agent_count() -> None:
    """The envelope carries the map only: the same bytes serve 4 agents or 4096."""
    sizes = set()
    for n in (4, 16, 256, 4096):
        X = np.random.default_rng(n).uniform(-5, 5, size=(n, 2))
        data = envelope_bytes()  # nothing about X enters the envelope
        env = wire.parse_map_envelope(data)
        # every agent flies from this one message with only its own reference position
        from firmware_sim.evaluator import evaluate

        m = env.motion_map()
        assert all(len(evaluate(m, 1.0, x)[0]) == 2 for x in X[:4])
        sizes.add(len(data))
    assert len(sizes) == 1
    assert sizes.pop() < 2000


def test_key_expressions_share_the_fleet_prefix() -> None:
    assert wire.map_key("demo", "m1") == "fleet/demo/missions/m1/map"
    assert wire.all_maps_key("demo") == "fleet/demo/missions/*/map"
    assert wire.telemetry_key("demo", "a01") == "fleet/demo/agents/a01/telemetry"
    assert wire.all_telemetry_key("demo") == "fleet/demo/agents/*/telemetry"
    assert wire.alive_key("demo", "a01") == "fleet/demo/agents/a01/alive"
    assert wire.all_alive_key("demo") == "fleet/demo/agents/*/alive"
    assert wire.violations_key("demo") == "fleet/demo/violations"
    assert wire.agent_from_key("fleet/demo/agents/a01/alive") == "a01"


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "x y", "$x", "q?"])
def test_bad_names_are_refused_with_the_fix(bad: str) -> None:
    with pytest.raises(wire.KeyExprError, match="agent_id"):
        wire.telemetry_key("demo", bad)


def test_public_key_text_round_trips_and_bad_text_names_the_fix() -> None:
    text = wire.encode_public_key(KEY)
    assert wire.key_id(wire.decode_public_key(text)) == wire.key_id(KEY)
    hex_text = wire.public_key_bytes(KEY).hex()
    assert wire.key_id(wire.decode_public_key(hex_text)) == wire.key_id(KEY)
    with pytest.raises(wire.WireFormatError, match=r"fleet_ed25519\.pub"):
        wire.decode_public_key("not a key")


def test_telemetry_refuses_non_finite_values() -> None:
    s = sample()
    bad = wire.TelemetrySample(**{**s.__dict__, "position": (float("nan"), 0.0)})
    with pytest.raises(wire.WireFormatError, match="position"):
        wire.build_telemetry(bad)


@settings(max_examples=300, deadline=None)
@given(
    dim=st.sampled_from([2, 3]),
    data=st.data(),
    agent=st.text(
        alphabet=st.characters(
            blacklist_characters="/*$?#@ \t\r\n", blacklist_categories=("Cs",), min_codepoint=33
        ),
        min_size=1,
        max_size=12,
    ),
    mission=st.none() | st.text(st.characters(blacklist_categories=("Cs",)), max_size=10),
    version=st.none() | st.integers(1, 2**60),
)
def test_fast_telemetry_encoder_equals_canonical_json(dim, data, agent, mission, version):
    f = st.floats(allow_nan=False, allow_infinity=False, width=64)
    vec = st.tuples(*[f] * dim)
    s = wire.TelemetrySample(
        agent_id=agent,
        t_unix_s=data.draw(f),
        mission_id=mission,
        plan_version=version,
        state=data.draw(st.sampled_from(wire.AGENT_STATES)),
        position=data.draw(vec),
        velocity=data.draw(vec),
        command=data.draw(vec),
        command_N=data.draw(f),
        command_kind=data.draw(st.sampled_from([wire.COMMAND_FORCE, wire.COMMAND_THRUST])),
        setpoint_position=data.draw(vec),
        setpoint_velocity=data.draw(vec),
        setpoint_acceleration=data.draw(vec),
        tracking_error_m=data.draw(f),
        clock_offset_s=data.draw(st.none() | f),
        clock_uncertainty_s=data.draw(st.none() | st.floats(0.0, 1e300)),
    )
    fast = wire.build_telemetry(s)
    assert fast == wire.canonical_json(wire.telemetry_dict(s))
    assert wire.parse_agent_message(fast) == s


def telemetry_with(**changes) -> bytes:
    msg = json.loads(wire.build_telemetry(sample()))
    for key, value in changes.items():
        if value is None and key != "mission":
            del msg[key]
        else:
            msg[key] = value
    return json.dumps(msg).encode()


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"extra": 1}, r"telemetry: unknown keys \[`extra`\]"),
        ({"t": True}, r"telemetry\.t: Expected `float`, got `bool`"),
        ({"pos": [1.0, "a"]}, r"telemetry\.pos\[1\]: Expected `float`, got `str`"),
        ({"pos": [1.0]}, r"telemetry\.pos: Expected `array` of length >= 2"),
        ({"vel": [1.0, 2.0, 3.0]}, r"telemetry\.vel: expected 2 numbers \(as pos\), got 3"),
        ({"plan_version": 7.0}, r"telemetry\.plan_version: Expected `int \| null`, got `float`"),
        ({"state": "dancing"}, r"telemetry\.state"),
        ({"cmd_kind": "torque"}, r"telemetry\.cmd_kind"),
        ({"err_m": None}, r"telemetry: Object missing required field `err_m`"),
        ({"v": 1}, r"telemetry\.v"),  # the retired layout, without the clock fields
        ({"clock_unc_s": -0.001}, r"telemetry\.clock_unc_s"),
        ({"clock_offset_s": "0.1"}, r"telemetry\.clock_offset_s"),
        ({"clock_offset_s": None}, r"missing required field `clock_offset_s`"),
        ({"state": "Unsynced"}, r"telemetry\.state"),
        ({"kind": "selfie"}, r"telemetry\.kind"),
        ({"agent": ""}, r"telemetry\.agent"),
    ],
)
def test_telemetry_decoding_is_strict_and_names_the_field(changes, field: str) -> None:
    with pytest.raises(wire.WireFormatError, match=field):
        wire.parse_agent_message(telemetry_with(**changes))


def test_telemetry_refuses_numbers_beyond_the_float_range_and_reads_integers_as_floats() -> None:
    data = wire.build_telemetry(sample())
    with pytest.raises(wire.WireFormatError, match=r"telemetry\.cmd_N: Number out of range"):
        wire.parse_agent_message(data.replace(b'"cmd_N":3.002602', b'"cmd_N":1e400'))
    got = wire.parse_agent_message(data.replace(b'"t":1797000001.5', b'"t":1797000001'))
    assert got.t_unix_s == 1797000001.0 and type(got.t_unix_s) is float


def test_telemetry_builder_refuses_what_a_receiver_would_refuse() -> None:
    s = sample()
    with pytest.raises(wire.WireFormatError, match="velocity: expected 2 or 3 numbers"):
        wire.build_telemetry(wire.TelemetrySample(**{**s.__dict__, "velocity": (1.0, 2.0, 3.0)}))
    with pytest.raises(wire.WireFormatError, match="tracking_error_m: every value must be finite"):
        wire.build_telemetry(
            wire.TelemetrySample(**{**s.__dict__, "tracking_error_m": float("inf")})
        )
    with pytest.raises(wire.WireFormatError, match="not valid Unicode"):
        wire.build_telemetry(wire.TelemetrySample(**{**s.__dict__, "mission_id": "m\ud800"}))
    # numbers of other float types are written as floats
    np_sample = wire.TelemetrySample(**{**s.__dict__, "position": tuple(np.array(s.position))})
    assert wire.build_telemetry(np_sample) == wire.build_telemetry(s)
    with pytest.raises(wire.WireFormatError, match="clock_uncertainty_s: an uncertainty is >= 0"):
        wire.build_telemetry(wire.TelemetrySample(**{**s.__dict__, "clock_uncertainty_s": -1.0}))
    with pytest.raises(wire.WireFormatError, match="clock_offset_s: must be finite"):
        wire.build_telemetry(wire.TelemetrySample(**{**s.__dict__, "clock_offset_s": float("nan")}))
    with pytest.raises(wire.WireFormatError, match="clock_offset_s: expected a number"):
        wire.build_telemetry(wire.TelemetrySample(**{**s.__dict__, "clock_offset_s": True}))


def test_clock_fields_and_the_new_states_round_trip() -> None:
    for state in (wire.STATE_UNSYNCED, wire.STATE_MISSED_START):
        for offset, unc in ((None, None), (0.25, 0.001), (-0.003, 0.0)):
            s = wire.TelemetrySample(
                **{
                    **sample().__dict__,
                    "state": state,
                    "clock_offset_s": offset,
                    "clock_uncertainty_s": unc,
                }
            )
            got = wire.parse_agent_message(wire.build_telemetry(s))
            assert got == s and got.state == state and got.clock_offset_s == offset
    # a sample made without the clock fields says "unknown"
    bare = {k: v for k, v in sample().__dict__.items() if not k.startswith("clock_")}
    assert wire.TelemetrySample(**bare).clock_offset_s is None
    assert json.loads(wire.build_telemetry(wire.TelemetrySample(**bare)))["clock_unc_s"] is None


def test_agent_state_and_check_types_match_their_tuples() -> None:
    assert get_args(wire.AgentState) == wire.AGENT_STATES
    assert get_args(wire.CommandKind) == (wire.COMMAND_FORCE, wire.COMMAND_THRUST)
    assert "map_rejected" not in wire.VIOLATION_CHECKS  # an agent notice, never a violation


def violation() -> wire.Violation:
    return wire.Violation(
        check="tracking",
        agents=("a01",),
        t_unix_s=1_797_000_003.0,
        t_mission_s=None,
        value=0.31,
        limit=0.05,
        unit="m",
        mission_id=None,
        message="",
    )


def test_violations_are_strict_both_ways() -> None:
    v = violation()
    assert wire.parse_violation(wire.build_violation(v)) == v
    with pytest.raises(wire.WireFormatError, match="check"):
        wire.build_violation(wire.Violation(**{**v.__dict__, "check": "map_rejected"}))
    with pytest.raises(wire.WireFormatError, match="value"):
        wire.build_violation(wire.Violation(**{**v.__dict__, "value": float("nan")}))
    msg = json.loads(wire.build_violation(v))
    for change, field in (
        ({"check": "map_rejected"}, r"violation\.check"),
        ({"value": True}, r"violation\.value: Expected `float`, got `bool`"),
        ({"agents": ["a01", 3]}, r"violation\.agents\[1\]"),
        ({"extra": 1}, r"violation: unknown keys"),
        ({"kind": "telemetry"}, r"violation\.kind"),
    ):
        with pytest.raises(wire.WireFormatError, match=field):
            wire.parse_violation(json.dumps({**msg, **change}).encode())


def test_map_rejected_notices_are_strict() -> None:
    notice = wire.MapRejected("a03", 1.5, None, None, "malformed", "bad")
    data = wire.build_map_rejected(notice)
    assert wire.parse_agent_message(data) == notice
    msg = json.loads(data)
    with pytest.raises(wire.WireFormatError, match=r"telemetry\.reason"):
        wire.parse_agent_message(json.dumps({**msg, "reason": ""}).encode())
    with pytest.raises(wire.WireFormatError, match="unknown keys"):
        wire.parse_agent_message(json.dumps({**msg, "pos": [1, 2]}).encode())


# -- telemetry batches ------------------------------------------------------------------------


def batch_samples() -> list[wire.TelemetrySample]:
    s = sample()
    idle = wire.TelemetrySample(
        agent_id="a04",
        t_unix_s=1_797_000_001.52,
        mission_id=None,
        plan_version=None,
        state=wire.STATE_IDLE,
        position=(2.0, 0.5),
        velocity=(0.0, 0.0),
        command=(0.0, 0.0),
        command_N=0.0,
        command_kind=wire.COMMAND_FORCE,
        setpoint_position=(2.0, 0.5),
        setpoint_velocity=(0.0, 0.0),
        setpoint_acceleration=(0.0, 0.0),
        tracking_error_m=0.0,
    )
    return [s, idle]


def test_telemetry_batch_matches_golden_bytes_and_round_trips() -> None:
    data = wire.build_telemetry_batch(batch_samples(), "agents-a03-a04")
    assert data == golden("telemetry_batch.bin", data)
    cols = wire.parse_telemetry_batch(data)
    assert cols.identity == "agents-a03-a04" and len(cols) == 2 and cols.dim == 2
    assert cols.samples() == batch_samples()
    assert cols.mission_ids == ("m-0001", None) and cols.states == ("flying", "idle")
    # the header's newline ends on a multiple of 8 bytes: the float64 block is aligned
    assert (data.index(b"\n", len(wire.BATCH_MAGIC)) + 1) % 8 == 0
    assert cols.position.base is not None  # a view of the message, not a copy


def test_telemetry_batch_3d_and_columns_round_trip() -> None:
    s3 = wire.TelemetrySample(
        agent_id="a07",
        t_unix_s=1.0e9,
        mission_id="m",
        plan_version=3,
        state=wire.STATE_LANDED,
        position=(1.0, 2.0, 3.0),
        velocity=(0.1, 0.2, 0.3),
        command=(0.0, 0.0, 2.0),
        command_N=2.0,
        command_kind=wire.COMMAND_THRUST,
        setpoint_position=(1.0, 2.0, 0.0),
        setpoint_velocity=(0.0, 0.0, 0.0),
        setpoint_acceleration=(0.0, 0.0, 0.0),
        tracking_error_m=0.0,
        clock_offset_s=0.001,
        clock_uncertainty_s=None,
    )
    cols = wire.parse_telemetry_batch(wire.build_telemetry_batch([s3], "agent-a07"))
    assert cols.samples() == [s3]
    again = wire.build_telemetry_batch(cols, "agent-a07")
    assert again == wire.build_telemetry_batch([s3], "agent-a07")
    assert wire.TelemetryColumns.from_samples([s3]).take([0]).sample(0) == s3


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda d: d.replace(b'"v":1', b'"v":2'), "telemetry_batch.v"),
        (lambda d: d.replace(b'"n":2', b'"n":3'), "telemetry_batch.agents"),
        (lambda d: d.replace(b'"a04"', b'"a03"'), "an agent appears twice"),
        (lambda d: d.replace(b'"idle"', b'"dancing"'), "telemetry_batch.states"),
        (lambda d: d[:-1], "bytes after the header"),
        (lambda d: d[5:], "does not start with"),
        (lambda d: d.replace(b'"v":1', b'"v":1,"extra":0'), "unknown keys"),
    ],
)
def test_telemetry_batch_refuses_malformed(edit, field: str) -> None:
    data = wire.build_telemetry_batch(batch_samples(), "agents-a03-a04")
    with pytest.raises(wire.WireFormatError, match=field.replace("[", r"\[")):
        wire.parse_telemetry_batch(edit(data))


def test_telemetry_batch_refuses_non_finite_numbers_and_bad_indices() -> None:
    data = bytearray(wire.build_telemetry_batch(batch_samples(), "agents-a03-a04"))
    start = data.index(b"\n", len(wire.BATCH_MAGIC)) + 1
    rows = wire.batch_rows(2)
    pos_x_of_a04 = start + 8 * (5 * 2 + 1)  # row pos[0] (the 6th row), sample 1
    bad = bytearray(data)
    bad[pos_x_of_a04 : pos_x_of_a04 + 8] = np.array([np.inf]).tobytes()
    with pytest.raises(wire.WireFormatError, match=r"telemetry_batch\.pos\[0\]: sample 1"):
        wire.parse_telemetry_batch(bytes(bad))
    unknown_clock = bytearray(data)  # NaN in the clock rows is "unknown", fine
    unknown_clock[start + 16 : start + 24] = np.array([np.nan]).tobytes()
    assert wire.parse_telemetry_batch(bytes(unknown_clock)).sample(0).clock_offset_s is None
    wrong_index = bytearray(data)
    at = start + 8 * rows * 2  # the map index of sample 0
    wrong_index[at : at + 2] = np.array([5], dtype="<i2").tobytes()
    with pytest.raises(wire.WireFormatError, match=r"map index is outside 0\.\.1"):
        wire.parse_telemetry_batch(bytes(wrong_index))


def test_a_batch_header_seen_before_is_not_decoded_again_but_its_body_is_still_checked() -> None:
    """The decoded header is kept by its bytes (a process repeats it every tick): a body
    behind a known header is still refused when bad, a new body read, the cache bounded."""
    data = wire.build_telemetry_batch(batch_samples(), "agents-a03-a04")
    first = wire.parse_telemetry_batch(data)
    head = data[len(wire.BATCH_MAGIC) : data.index(b"\n", len(wire.BATCH_MAGIC))]
    assert head in wire._HEADERS
    start = len(wire.BATCH_MAGIC) + len(head) + 1
    bad = bytearray(data)
    bad[start + 8 * (5 * 2 + 1) : start + 8 * (5 * 2 + 2)] = np.array([np.nan]).tobytes()
    with pytest.raises(wire.WireFormatError, match=r"telemetry_batch\.pos\[0\]: sample 1"):
        wire.parse_telemetry_batch(bytes(bad))
    wrong_index = bytearray(data)
    at = start + 8 * wire.batch_rows(2) * 2 + 2 * 2 + 2  # the state index of sample 1
    wrong_index[at : at + 2] = np.array([-1], dtype="<i2").tobytes()
    with pytest.raises(wire.WireFormatError, match="state index is outside"):
        wire.parse_telemetry_batch(bytes(wrong_index))
    with pytest.raises(wire.WireFormatError, match="bytes after the header"):
        wire.parse_telemetry_batch(data + b"\0" * 8)
    moved = bytearray(data)
    moved[start + 8 * 10 : start + 8 * 11] = np.array([7.5]).tobytes()  # pos[0] of sample 0
    again = wire.parse_telemetry_batch(bytes(moved))
    assert again.agent_ids is first.agent_ids  # the header's decoding, shared
    assert again.position[0, 0] == 7.5 and first.position[0, 0] == batch_samples()[0].position[0]
    # a header that fails to decode is refused every time, and never kept
    broken = data.replace(b'"v":1', b'"v":2')
    for _ in range(2):
        with pytest.raises(wire.WireFormatError, match=r"telemetry_batch\.v"):
            wire.parse_telemetry_batch(broken)
    assert broken[len(wire.BATCH_MAGIC) : start - 1] not in wire._HEADERS
    s = batch_samples()[0]
    for k in range(wire._HEADER_CACHE_ENTRIES + 10):  # distinct identities: distinct headers
        wire.parse_telemetry_batch(wire.build_telemetry_batch([s], f"agent-{k}"))
        assert len(wire._HEADERS) <= wire._HEADER_CACHE_ENTRIES


def test_telemetry_batch_builder_refuses_what_a_receiver_refuses() -> None:
    s, idle = batch_samples()
    import dataclasses

    with pytest.raises(wire.WireFormatError, match="each agent at most once"):
        wire.build_telemetry_batch([s, s], "x")
    with pytest.raises(wire.WireFormatError, match="pos"):
        wire.build_telemetry_batch([dataclasses.replace(s, position=(math.nan, 0.0))], "x")
    with pytest.raises(wire.WireFormatError, match="same dimension"):
        wire.build_telemetry_batch([s, dataclasses.replace(idle, position=(0.0, 0.0, 0.0))], "x")
    with pytest.raises(wire.WireFormatError, match="at least one sample"):
        wire.build_telemetry_batch([], "x")
    with pytest.raises(wire.KeyExprError, match="identity"):
        wire.build_telemetry_batch([s], "a/b")


def test_batch_keys() -> None:
    key = wire.batch_key("demo", "agents-a00-a15-0f3a")
    assert key == "fleet/demo/batches/agents-a00-a15-0f3a/telemetry"
    assert wire.identity_from_batch_key(key) == "agents-a00-a15-0f3a"
    assert wire.all_batches_key("demo") == "fleet/demo/batches/*/telemetry"
    with pytest.raises(wire.KeyExprError):
        wire.identity_from_batch_key("fleet/demo/agents/a03/telemetry")
