"""The signed stop envelope: golden bytes, signature over the bytes as sent, strict body.

Regenerate the golden file (after a deliberate format change only) with
``UPDATE_GOLDEN=1 pytest tests/firmware_sim/test_stop_wire.py``.
"""

from __future__ import annotations

import base64
import json
import os
from pathlib import Path

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from firmware_sim import wire

GOLDEN = Path(__file__).parent / "golden"
KEY = Ed25519PrivateKey.from_private_bytes(bytes(range(32)))
OTHER_KEY = Ed25519PrivateKey.from_private_bytes(bytes(range(1, 33)))


def stop_bytes(**over) -> bytes:
    args = dict(
        kind="pause",
        fleet="demo",
        mission_id="m-0001",
        plan_version=8,
        stops_plan_version=7,
        t_h_s=12.5,
        issued_unix_s=1_797_000_010.0,
        private_key=KEY,
    )
    args.update(over)
    return wire.build_stop_envelope(**args)


def golden(name: str, data: bytes) -> bytes:
    path = GOLDEN / name
    if os.environ.get("UPDATE_GOLDEN"):
        path.write_bytes(data)
    return path.read_bytes()


def frame(data: bytes) -> dict:
    return json.loads(data)


def body_of(data: bytes) -> dict:
    return json.loads(base64.b64decode(frame(data)["body"]))


def resign(body: bytes, key: Ed25519PrivateKey = KEY, domain: bytes = wire.STOP_SIGNING_DOMAIN):
    """A stop frame around these body bytes, signed by key over domain + body."""
    return wire.canonical_json(
        {
            "format": wire.STOP_ENVELOPE_FORMAT,
            "version": 2,
            "body": base64.b64encode(body).decode(),
            "key_id": wire.key_id(key),
            "signature": base64.b64encode(key.sign(domain + body)).decode(),
        }
    )


def test_stop_envelope_matches_golden_bytes() -> None:
    data = stop_bytes()
    assert data == golden("stop_envelope.json", data)
    assert body_of(data) == {
        "fleet": "demo",
        "issued_unix_s": 1_797_000_010.0,
        "kind": "pause",
        "mission_id": "m-0001",
        "plan_version": 8,
        "stops_plan_version": 7,
        "t_h_s": 12.5,
    }
    assert len(data) < 400  # tiny: (mission, versions, t_h), whatever the map


def test_stop_envelope_opens_to_its_fields() -> None:
    env = wire.open_stop_envelope(stop_bytes(kind="abort"), KEY.public_key())
    assert (env.kind, env.fleet, env.mission_id) == ("abort", "demo", "m-0001")
    assert (env.plan_version, env.stops_plan_version) == (8, 7)
    assert (env.t_h_s, env.issued_unix_s) == (12.5, 1_797_000_010.0)
    assert env.key_id == wire.key_id(KEY)
    assert env.signed_bytes == wire.STOP_SIGNING_DOMAIN + env.body_bytes
    assert wire.envelope_ids(stop_bytes()) == ("m-0001", 8)
    assert wire.envelope_format(stop_bytes()) == wire.STOP_ENVELOPE_FORMAT
    assert wire.envelope_format(b"not json") is None


def test_tampered_stop_is_refused() -> None:
    data = stop_bytes()
    body = base64.b64decode(frame(data)["body"]).replace(b'"t_h_s":12.5', b'"t_h_s":99.5')
    f = frame(data)
    f["body"] = base64.b64encode(body).decode()
    with pytest.raises(wire.SignatureError) as err:
        wire.open_stop_envelope(wire.canonical_json(f), KEY.public_key())
    assert err.value.reason == "bad_signature"


def test_stop_signed_by_another_key_or_unsigned_is_refused() -> None:
    with pytest.raises(wire.SignatureError) as err:
        wire.open_stop_envelope(stop_bytes(private_key=OTHER_KEY), KEY.public_key())
    assert err.value.reason == "wrong_key"
    f = frame(stop_bytes())
    del f["signature"], f["key_id"]
    with pytest.raises(wire.SignatureError) as err:
        wire.open_stop_envelope(wire.canonical_json(f), KEY.public_key())
    assert err.value.reason == "unsigned"


def test_a_map_signature_cannot_be_replayed_as_a_stop() -> None:
    body = base64.b64decode(frame(stop_bytes())["body"])
    forged = resign(body, domain=wire.SIGNING_DOMAIN)  # signed as a map would be
    with pytest.raises(wire.SignatureError) as err:
        wire.open_stop_envelope(forged, KEY.public_key())
    assert err.value.reason == "bad_signature"
    # and a stop is not a map envelope
    with pytest.raises(wire.WireFormatError, match="format"):
        wire.open_map_envelope(stop_bytes(), KEY.public_key())
    with pytest.raises(wire.WireFormatError, match="format"):
        wire.open_stop_envelope(
            wire.build_withdraw_envelope(
                fleet="demo",
                mission_id="m-0001",
                plan_version=8,
                issued_unix_s=1.0,
                private_key=KEY,
            ),
            KEY.public_key(),
        )


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"kind": "halt"}, "kind"),
        ({"plan_version": 7}, "plan_version"),
        ({"plan_version": True}, "plan_version"),
        ({"stops_plan_version": 0}, "stops_plan_version"),
        ({"t_h_s": "12.5"}, "t_h_s"),
        ({"mission_id": "a/b"}, "mission_id"),
        ({"extra": 1}, "extra"),
    ],
)
def test_a_signed_but_malformed_stop_body_is_refused_naming_the_field(change, field) -> None:
    body = body_of(stop_bytes()) | change
    with pytest.raises(wire.WireFormatError, match=field):
        wire.open_stop_envelope(resign(wire.canonical_json(body)), KEY.public_key())


@pytest.mark.parametrize(
    ("over", "field"),
    [
        ({"kind": "resume"}, "kind"),
        ({"plan_version": 7}, "plan_version"),
        ({"stops_plan_version": 0}, "stops_plan_version"),
        ({"t_h_s": float("nan")}, "t_h_s"),
        ({"issued_unix_s": float("inf")}, "issued_unix_s"),
        ({"fleet": ""}, "fleet"),
    ],
)
def test_build_refuses_what_a_receiver_would_refuse(over, field) -> None:
    with pytest.raises((wire.WireFormatError, wire.KeyExprError), match=field):
        stop_bytes(**over)


def test_the_stop_states_are_telemetry_states() -> None:
    for state in (wire.STATE_STOPPING, wire.STATE_PAUSED, wire.STATE_STOPPED):
        assert state in wire.AGENT_STATES
