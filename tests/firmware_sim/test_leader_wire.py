"""The leader brief and the leaders' state stream: golden bytes, signatures, refusals."""

from __future__ import annotations

from pathlib import Path

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from firmware_sim.leader_wire import (
    LeaderBrief,
    LeaderStateMessage,
    brief_key,
    build_brief,
    build_leader_state,
    leader_index,
    leader_key,
    open_brief,
    parse_leader_state,
)
from firmware_sim.wire import SignatureError, WireFormatError

GOLDEN = Path(__file__).parent / "golden"
KEY = Ed25519PrivateKey.from_private_bytes(bytes(range(32)))  # fixed: deterministic signatures

BRIEF = LeaderBrief(
    fleet="f",
    mission_id="m1",
    plan_version=7,
    start_time_unix_s=1000.0,
    valid_until_unix_s=1606.5,
    leader_references=((-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)),
    horizon_s=0.05,
    stream_period_s=0.02,
    follower_budget_m=0.0634,
)
STATE = LeaderStateMessage("m1", 7, 2, 1.25, (0.5, -0.25), (1.0, 0.0), (0.0, -2.0), "flying")


def test_golden_bytes() -> None:
    assert build_brief(BRIEF, KEY) == (GOLDEN / "leader_brief_v1.json").read_bytes()
    assert build_leader_state(STATE) == (GOLDEN / "leader_state_v1.json").read_bytes()
    assert brief_key("f", "m1") == "fleet/f/briefs/m1"
    assert leader_key("f", "m1", 2) == "fleet/f/leaders/m1/2"


def test_round_trips_and_the_signature_is_checked() -> None:
    assert open_brief(build_brief(BRIEF, KEY), KEY.public_key()) == BRIEF
    assert parse_leader_state(build_leader_state(STATE)) == STATE
    other = Ed25519PrivateKey.generate()
    with pytest.raises(SignatureError):
        open_brief(build_brief(BRIEF, other), KEY.public_key())
    tampered = build_brief(BRIEF, KEY).replace(b'"body":"', b'"body":"A', 1)
    with pytest.raises((SignatureError, WireFormatError)):
        open_brief(tampered, KEY.public_key())


def test_bad_states_are_refused_naming_the_field() -> None:
    raw = build_leader_state(STATE)
    with pytest.raises(WireFormatError, match="state"):
        parse_leader_state(raw.replace(b'"flying"', b'"dancing"'))
    with pytest.raises(WireFormatError, match="t_s"):
        parse_leader_state(raw.replace(b'"t_s":1.25', b'"t_s":NaN'))
    with pytest.raises(WireFormatError, match="not JSON"):
        parse_leader_state(b"\xff")


def test_an_agent_finds_its_leader_index_by_its_reference() -> None:
    assert leader_index(BRIEF, (1.0, -1.0)) == 1
    assert leader_index(BRIEF, (0.0, 0.0)) is None
