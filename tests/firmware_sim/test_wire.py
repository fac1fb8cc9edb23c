"""The wire formats: byte-for-byte golden files, round trips, signature checks, key expressions.

Regenerate the golden files (after a deliberate format change only) with
``UPDATE_GOLDEN=1 pytest tests/firmware_sim/test_wire.py``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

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
    )


def golden(name: str, data: bytes) -> bytes:
    path = GOLDEN / name
    if os.environ.get("UPDATE_GOLDEN"):
        path.write_bytes(data)
    return path.read_bytes()


def test_map_envelope_matches_golden_bytes() -> None:
    data = envelope_bytes()
    assert data == golden("map_envelope.json", data)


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
    msg = json.loads(envelope_bytes())
    msg["body"]["start_time_unix_s"] += 1.0
    env = wire.parse_map_envelope(wire.canonical_json(msg))
    with pytest.raises(wire.SignatureError) as err:
        wire.verify_map_envelope(env, KEY.public_key())
    assert err.value.reason == "bad_signature"


def test_tampered_map_phase_is_rejected() -> None:
    msg = json.loads(envelope_bytes())
    msg["body"]["map"]["phases"][0]["to"]["center"][0] = 11.0
    msg["body"]["map"]["phases"][1]["from"]["center"][0] = 11.0
    env = wire.parse_map_envelope(wire.canonical_json(msg))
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
        (lambda m: m.update(format="other"), "format"),
        (lambda m: m.update(version=2), "version"),
        (lambda m: m["body"].update(plan_version=0), "plan_version"),
        (lambda m: m["body"].update(plan_version=True), "plan_version"),
        (lambda m: m["body"].update(start_time_unix_s="now"), "start_time_unix_s"),
        (lambda m: m["body"].update(valid_until_unix_s=1.0), "valid_until_unix_s"),
        (lambda m: m["body"].update(fleet="a/b"), "fleet"),
        (lambda m: m["body"]["map"].update(dim=4), "map"),
        (lambda m: m.update(signature="!!"), "signature"),
        (lambda m: m.update(extra=1), "unknown keys"),
    ],
)
def test_malformed_envelopes_name_the_field(mutate, field: str) -> None:
    msg = json.loads(envelope_bytes())
    mutate(msg)
    with pytest.raises(wire.WireFormatError, match=field):
        wire.parse_map_envelope(wire.canonical_json(msg))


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
        alphabet=st.characters(blacklist_characters="/*$?#@ \t\r\n", min_codepoint=33),
        min_size=1,
        max_size=12,
    ),
    mission=st.none() | st.text(max_size=10),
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
    )
    fast = wire.build_telemetry(s)
    assert fast == wire.canonical_json(wire.telemetry_dict(s))
    assert wire.parse_agent_message(fast) == s
