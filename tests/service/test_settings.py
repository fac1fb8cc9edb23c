"""Settings from FLEET_* variables, and the bearer token's resolution."""

from __future__ import annotations

import stat
from pathlib import Path

import pytest
from pydantic import ValidationError

from service.settings import Settings, ensure_token


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    for key in list(os.environ):
        if key.upper().startswith("FLEET_"):
            monkeypatch.delenv(key)


def test_safe_defaults() -> None:
    s = Settings()
    assert s.host == "127.0.0.1"
    assert s.loopback_only
    assert s.token is None
    assert s.open_reads is True


def test_env_prefix(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("FLEET_TOKEN", "t" * 20)
    monkeypatch.setenv("FLEET_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("FLEET_HOST", "0.0.0.0")
    monkeypatch.setenv("FLEET_PORT", "9123")
    monkeypatch.setenv("FLEET_OPEN_READS", "false")
    s = Settings()
    assert s.token is not None and s.token.get_secret_value() == "t" * 20
    assert (s.data_dir, s.host, s.port, s.open_reads) == (tmp_path, "0.0.0.0", 9123, False)
    assert not s.loopback_only
    assert "t" * 20 not in repr(s)  # the token is a secret


def test_init_arguments_override_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FLEET_PORT", "9123")
    assert Settings(port=9200).port == 9200


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("port", 0, "greater than or equal to 1"),
        ("port", 70000, "less than or equal to 65535"),
        ("token", "short", "at least 16 characters"),
        ("host", " ", "must not be empty"),
        ("log_level", "loud", "log_level"),
        ("tokn", "x" * 20, "Extra inputs are not permitted"),
    ],
)
def test_refused_values(field: str, value: object, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        Settings(**{field: value})


def test_missing_token_file_refused(tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match="does not exist"):
        Settings(token_file=tmp_path / "absent")


def test_token_generated_once_then_reused(tmp_path: Path) -> None:
    s = Settings(data_dir=tmp_path / "data")
    first = ensure_token(s)
    assert first.origin == "generated"
    assert len(first.token) >= 40
    assert first.path == tmp_path / "data" / "token"
    assert stat.S_IMODE(first.path.stat().st_mode) == 0o600
    second = ensure_token(s)
    assert (second.origin, second.token) == ("data_dir", first.token)


def test_token_precedence(tmp_path: Path) -> None:
    f = tmp_path / "tok"
    f.write_text("file-token-0123456789\n")
    assert ensure_token(Settings(data_dir=tmp_path, token_file=f)).token == "file-token-0123456789"
    s = Settings(data_dir=tmp_path, token_file=f, token="setting-token-0123456789")
    assert ensure_token(s).origin == "setting"
    assert not (tmp_path / "token").exists()


def test_unusable_token_file(tmp_path: Path) -> None:
    f = tmp_path / "tok"
    f.write_text("\n")
    with pytest.raises(ValueError, match="holds no token"):
        ensure_token(Settings(data_dir=tmp_path, token_file=f))


def test_scenario_caps_come_from_the_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    from service.scenario import DEFAULT_CAPS, ScenarioCaps

    s = Settings()
    assert s.scenario_caps() == ScenarioCaps(
        max_agents=1_000_000, max_route_phases=200, max_obstacles=100, max_polygon_vertices=256
    )
    assert DEFAULT_CAPS.max_route_phases == s.max_route_phases  # the server and the CLI agree
    assert s.route_budget_s == 60.0
    monkeypatch.setenv("FLEET_MAX_ROUTE_PHASES", "12")
    monkeypatch.setenv("FLEET_MAX_POLYGON_VERTICES", "8")
    monkeypatch.setenv("FLEET_MAX_OBSTACLES", "0")
    monkeypatch.setenv("FLEET_ROUTE_BUDGET_S", "5")
    s = Settings()
    caps = s.scenario_caps()
    assert (caps.max_route_phases, caps.max_polygon_vertices, caps.max_obstacles) == (12, 8, 0)
    assert s.route_budget_s == 5.0


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("max_route_phases", 0),
        ("max_polygon_vertices", 2),
        ("max_obstacles", -1),
        ("route_budget_s", 0.0),
        ("route_budget_s", float("inf")),
    ],
)
def test_refused_caps(field: str, value: object) -> None:
    with pytest.raises(ValidationError, match=field):
        Settings(**{field: value})


@pytest.mark.parametrize(
    ("host", "open_reads"),
    [
        ("127.0.0.1", True),
        ("localhost", True),
        ("::1", True),
        ("127.0.0.2", True),
        ("0.0.0.0", False),
        ("::", False),
        ("192.168.1.20", False),
        ("fleet.example", False),
    ],
)
def test_reads_are_closed_off_loopback_unless_opened(host: str, open_reads: bool) -> None:
    assert Settings(host=host).open_reads is open_reads
    assert Settings(host=host, open_reads=True).open_reads is True  # said explicitly: kept
    assert Settings(host=host, open_reads=False).open_reads is False


def test_reads_follow_the_host_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FLEET_HOST", "0.0.0.0")
    assert Settings().open_reads is False
    monkeypatch.setenv("FLEET_OPEN_READS", "true")
    assert Settings().open_reads is True


def test_limit_settings_have_units_and_bounds() -> None:
    s = Settings()
    assert (s.keep_alive_timeout_s, s.header_timeout_s, s.body_timeout_s) == (5, 10.0, 60.0)
    assert (s.max_connections, s.max_requests) == (256, 64)
    assert (s.max_sample_bytes, s.max_sample_requests) == (64 * 1024 * 1024, 2)
    for name in ("header_timeout_s", "body_timeout_s", "max_connections", "max_sample_bytes"):
        with pytest.raises(ValidationError, match=name):
            Settings(**{name: 0})
    for name in ("keep_alive_timeout_s", "header_timeout_s", "body_timeout_s"):
        assert ", s" in (Settings.model_fields[name].description or "")
