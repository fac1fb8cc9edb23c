"""The PX4 SITL helper (tests/px4.py): where it looks for PX4, and skip versus fail."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from tests import px4


def test_a_missing_binary_is_named_with_the_setting(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv(px4.ENV_BINARY, str(tmp_path / "nowhere" / "px4"))
    build, why = px4.find_px4()
    assert build is None
    assert f"{px4.ENV_BINARY}={tmp_path / 'nowhere' / 'px4'}" in why and "README.md" in why


def test_a_binary_without_its_romfs_is_refused(monkeypatch, tmp_path) -> None:
    exe = tmp_path / "bin" / "px4"
    exe.parent.mkdir()
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    monkeypatch.setenv(px4.ENV_BINARY, str(exe))
    build, why = px4.find_px4()
    assert build is None and "no ROMFS" in why


def test_the_instance_ports_follow_px4s_startup_script() -> None:
    # px4-rc.mavlink: 14580+i offboard (sends to 14540+i), 18570+i GCS, 14280+i payload,
    # 13030+i gimbal, 19450+i SIH display
    assert px4.instance_ports(3) == [13033, 14283, 14543, 14583, 18573, 19453]
    assert px4.MAX_INSTANCES == 10  # above 9 PX4 sends every instance to 14549


@pytest.mark.parametrize(("require", "outcome"), [("", "skipped"), ("1", "failed")])
def test_without_px4_a_test_skips_or_under_require_fails(tmp_path, require, outcome) -> None:
    """A real pytest run of a test that asks for PX4 where there is none."""
    test = tmp_path / "test_needs_px4.py"
    test.write_text(
        textwrap.dedent(
            """
            from tests.px4 import require_px4

            def test_needs_px4():
                require_px4()
            """
        )
    )
    env = {
        **os.environ,
        px4.ENV_BINARY: str(tmp_path / "missing" / "px4"),
        px4.ENV_REQUIRE: require,
    }
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-rsf", "-p", "no:cacheprovider", str(test),
         "--rootdir", str(px4.ROOT), "-o", "addopts="],
        cwd=px4.ROOT, env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert f"1 {outcome}" in proc.stdout, proc.stdout + proc.stderr
    assert "no PX4 SITL binary" in proc.stdout
    if outcome == "failed":
        assert f"{px4.ENV_REQUIRE}=1" in proc.stdout
