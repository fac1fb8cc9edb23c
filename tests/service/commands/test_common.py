"""service.commands.common, and the rule it serves: no command module imports another one."""

from __future__ import annotations

import argparse
import ast
import json
import socket
from pathlib import Path

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from firmware_sim import wire
from service.cli import COMMANDS
from service.commands import common
from service.errors import PlanFileError
from service.pipeline import safe_plan_document
from tests.service.scenarios import small_2d

COMMANDS_DIR = Path(common.__file__).parent
SHARED = {"service.commands.common", "service.commands.demo_harness",
          "service.commands.fleet_listeners"}  # fmt: skip
ALLOWED = {
    # --mavlink and --px4 are the MAVLink and the PX4 SITL flavours of fleet demo
    ("service.commands.demo", "service.commands.demo_mavlink"),
    ("service.commands.demo", "service.commands.demo_px4"),
    # the PX4 demo is the MAVLink demo's flight against PX4 SITL instances
    ("service.commands.demo_px4", "service.commands.demo_mavlink"),
    # fleet calibrate measures the PX4 demo's own flight (the same steps, the scenario subset)
    ("service.commands.calibrate", "service.commands.demo_px4"),
    ("service.commands.calibrate", "service.commands.demo_mavlink"),
}


def _imported_modules(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module == "service.commands":
            found.update(f"service.commands.{a.name}" for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
    return found


def test_no_command_module_imports_another_command_module() -> None:
    command_modules = set(COMMANDS) | {"service.commands.demo_mavlink", "service.commands.demo_px4"}
    for module in command_modules:
        path = COMMANDS_DIR / f"{module.rsplit('.', 1)[1]}.py"
        others = {m for m in _imported_modules(path) if m.startswith("service.commands.")}
        wrong = {m for m in others - SHARED - {module} if (module, m) not in ALLOWED}
        assert not wrong, f"{module} imports {sorted(wrong)}"
    for module in SHARED:
        path = COMMANDS_DIR / f"{module.rsplit('.', 1)[1]}.py"
        assert not (_imported_modules(path) & command_modules), module


def test_router_endpoints_default_to_the_local_router() -> None:
    assert common.router_endpoints(argparse.Namespace(router=None)) == ["tls/127.0.0.1:7447"]
    insecure = argparse.Namespace(router=None, insecure_zenoh=True)
    assert common.router_endpoints(insecure) == ["tcp/127.0.0.1:7447"]
    given = ["tls/10.0.0.2:7447", "tls/10.0.0.3:7447"]
    assert common.router_endpoints(argparse.Namespace(router=given)) == given


def test_a_client_without_credentials_is_told_how_to_get_them(tmp_path: Path, monkeypatch) -> None:
    from firmware_sim.zenoh_tls import CredentialsError

    monkeypatch.delenv("FLEET_ZENOH_CREDENTIALS", raising=False)
    none = argparse.Namespace(zenoh_credentials=None, insecure_zenoh=False)
    with pytest.raises(CredentialsError, match="fleet enroll agent"):
        common.zenoh_credentials(none)
    both = argparse.Namespace(zenoh_credentials=str(tmp_path), insecure_zenoh=True)
    with pytest.raises(CredentialsError, match="give one"):
        common.zenoh_credentials(both)
    assert common.zenoh_credentials(argparse.Namespace(insecure_zenoh=True)) is None


def test_a_public_key_is_read_from_its_text_or_its_file(tmp_path: Path) -> None:
    key = Ed25519PrivateKey.generate().public_key()
    text = wire.encode_public_key(key)
    (tmp_path / "fleet_ed25519.pub").write_text(text + "\n")
    for source in (text, str(tmp_path / "fleet_ed25519.pub")):
        assert wire.key_id(common.read_public_key(source)) == wire.key_id(key)
    with pytest.raises(ValueError, match="--public-key"):
        common.read_public_key(str(tmp_path / "missing.pub"))


def test_a_plan_file_is_read_validated_and_its_positions_listed_or_regenerated(
    tmp_path: Path,
) -> None:
    listed = safe_plan_document(small_2d())
    path = tmp_path / "plan.json"
    path.write_text(listed.to_json())
    doc = common.load_plan(str(path))
    assert doc == listed
    assert common.reference_positions(doc).tolist() == [[-1, -1], [1, -1], [-1, 1], [1, 1]]
    generated = safe_plan_document(
        small_2d(
            agents={
                "generate": {"count": 6, "min_spacing_m": 0.5},
                "radius_m": 0.05,
                "mass_kg": 0.5,
            }
        )
    )
    assert generated.scenario.agents.positions is None
    X = common.reference_positions(generated)
    assert X.shape == (6, 2) and (abs(X) <= 1.0).all()  # inside the 2 m start box


def test_a_plan_file_that_is_not_a_plan_is_refused_naming_the_field(tmp_path: Path) -> None:
    doc = safe_plan_document(small_2d()).to_json_dict()
    doc["agents"]["count"] = "four"
    path = tmp_path / "plan.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(PlanFileError) as e:
        common.load_plan(str(path))
    assert [r.field for r in e.value.reasons] == ["agents.count"]


def test_an_unreachable_router_is_reported_as_the_command(capsys) -> None:
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    insecure = argparse.Namespace(zenoh_credentials=None, insecure_zenoh=True)
    session = common.open_fleet_session(
        "fleet agent", [f"tcp/127.0.0.1:{port}"], 0.0, args=insecure
    )
    assert session is None
    warning, err = capsys.readouterr().err.split("\n", 1)
    assert warning.startswith("fleet agent: WARNING: Zenoh is INSECURE")
    assert err.startswith("fleet agent: router: cannot connect to") and str(port) in err
    # no credentials and no --insecure-zenoh: told what to pass, nothing opened
    neither = argparse.Namespace(zenoh_credentials=None, insecure_zenoh=False)
    assert common.open_fleet_session("fleet agent", ["tls/127.0.0.1:1"], 0.0, args=neither) is None
    assert "--zenoh-credentials" in capsys.readouterr().err


def test_fleet_monitor_checks_on_the_local_clock_when_no_server_answers() -> None:
    """Without a time queryable (a bare router, no server) `fleet monitor` warns and keeps the
    local clock; with an estimate it reads the server's clock (local + offset)."""
    import threading
    import time

    from firmware_sim import zlink
    from firmware_sim.clock import ClockEstimate
    from service.commands.monitor import _server_clock

    sync = zlink.ClockSync(None, "f")
    now = _server_clock(sync, threading.Event(), wait_s=0.0)
    assert abs(now() - time.time()) < 0.5

    class Synced:
        def estimate(self, now_local_s: float | None = None) -> ClockEstimate:
            return ClockEstimate(offset_s=-0.25, uncertainty_s=0.001)

    shifted = _server_clock(Synced(), threading.Event(), wait_s=0.0)
    assert abs(shifted() - (time.time() - 0.25)) < 0.05
