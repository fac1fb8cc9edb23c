"""requirements.lock pins what pyproject.toml asks for, every pin hash-checked.

An offline check (``scripts/lock --check`` is the full one, and asks the package index): every
dependency of the project, of its test extra and of requirements-tools.in is pinned to one exact
version that satisfies its declared range, with at least one sha256, so scripts/bootstrap.sh can
install it with ``--require-hashes``.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)")


def parse_lock(text: str) -> dict[str, tuple[Version, int]]:
    """The pins of a hashed requirements file: canonical name -> (version, number of hashes)."""
    pins: dict[str, tuple[Version, int]] = {}
    name = ""
    for line in text.splitlines():
        if m := PIN.match(line):
            name = canonicalize_name(m.group(1))
            pins[name] = (Version(m.group(2)), 0)
        elif name and line.strip().startswith("--hash=sha256:"):
            version, hashes = pins[name]
            pins[name] = (version, hashes + 1)
    return pins


def declared() -> list[Requirement]:
    """The requirements of pyproject.toml (with its test extra) and of requirements-tools.in."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    lines = [*project["dependencies"], *project["optional-dependencies"]["test"]]
    for line in (ROOT / "requirements-tools.in").read_text(encoding="utf-8").splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            lines.append(line)
    return [Requirement(s) for s in lines]


LOCK = parse_lock((ROOT / "requirements.lock").read_text(encoding="utf-8"))


def test_parse_lock_reads_pins_and_counts_hashes() -> None:
    text = (
        "foo-bar==1.2.0 \\\n    --hash=sha256:aa \\\n    --hash=sha256:bb\n    # via x\n"
        "baz==3.0 ; sys_platform == 'win32' \\\n    --hash=sha256:cc\n"
    )
    assert parse_lock(text) == {"foo-bar": (Version("1.2.0"), 2), "baz": (Version("3.0"), 1)}


@pytest.mark.parametrize("req", declared(), ids=str)
def test_every_declared_requirement_is_pinned_in_range_with_hashes(req: Requirement) -> None:
    name = canonicalize_name(req.name)
    assert name in LOCK, f"{req.name} is not in requirements.lock; run scripts/lock and commit it"
    version, hashes = LOCK[name]
    assert req.specifier.contains(version, prereleases=True), (
        f"requirements.lock pins {req.name}=={version}, outside {req.specifier}; run scripts/lock"
    )
    assert hashes >= 1, f"{req.name} has no sha256 in requirements.lock; run scripts/lock"


def test_every_pin_in_the_lock_has_a_hash() -> None:
    assert LOCK, "requirements.lock holds no pins"
    assert [n for n, (_, hashes) in LOCK.items() if hashes == 0] == []


def test_bootstrap_installs_from_the_lock_with_hash_checking() -> None:
    script = (ROOT / "scripts" / "bootstrap.sh").read_text(encoding="utf-8")
    assert "--require-hashes" in script and "-r requirements.lock" in script
    assert "sha256sum" in script and "requirements.lock" in script.split("sha256sum")[0][-200:]
