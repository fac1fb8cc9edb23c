"""``packets.Message``, the typed boundary to pymavlink, matches the real message objects.

pymavlink ships no type information, so mypy reads its objects as Any and cannot notice if a
pymavlink release renames or retypes a method the Protocol declares.  These tests hold the
Protocol to the objects the builders make and :func:`packets.decode` returns.
"""

from __future__ import annotations

import inspect
import typing

import pytest

from firmware_sim.mavlink import packets as pk
from tests.firmware_sim.mavlink.golden_cases import CASES

# the Protocol's own methods; __getattr__ (the per-message fields) is checked separately
DECLARED = sorted(
    name for name, member in vars(pk.Message).items()
    if inspect.isfunction(member) and not name.startswith("_")
)  # fmt: skip
HEADER_METHODS = ("get_type", "get_srcSystem", "get_srcComponent", "get_seq")


def test_the_protocol_declares_the_methods_the_fleet_calls():
    assert sorted([*HEADER_METHODS, "pack"]) == DECLARED


@pytest.mark.parametrize("case", sorted(CASES))
def test_decoded_messages_have_every_declared_method_with_its_declared_result(case):
    header, build = CASES[case]
    (got,) = pk.decode(pk.encode(build(), header))
    hints = {name: typing.get_type_hints(getattr(pk.Message, name)) for name in HEADER_METHODS}
    for name in HEADER_METHODS:
        result = getattr(got, name)()
        assert isinstance(result, hints[name]["return"]), (name, result)
    assert (got.get_srcSystem(), got.get_srcComponent(), got.get_seq()) == (
        header.system_id,
        header.component_id,
        header.seq,
    )
    assert got.get_type() == build().get_type()


@pytest.mark.parametrize("case", sorted(CASES))
def test_pack_takes_the_packer_as_declared_and_gives_bytes(case):
    header, build = CASES[case]
    params = list(inspect.signature(type(build()).pack).parameters)
    declared = list(inspect.signature(pk.Message.pack).parameters)
    assert params == declared, (params, declared)
    assert isinstance(pk.encode(build(), header), bytes)


def test_fields_read_through_getattr_are_the_message_definitions():
    (got,) = pk.decode(pk.encode(pk.build_command_ack(400, 0, 245, 191), pk.LinkHeader(1, 1)))
    assert (got.command, got.result, got.target_system, got.target_component) == (400, 0, 245, 191)
    with pytest.raises(AttributeError):
        _ = got.no_such_field
