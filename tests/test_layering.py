"""The layering rule, enforced: what flies (``firmware_sim``) never imports what plans
(``service``), and the onboard math (evaluator, motion map, profiles, leaders, vehicles) imports
nothing but the standard library, numpy and each other.

The check reads every module's syntax tree, so it also sees imports inside functions, methods,
``if TYPE_CHECKING:`` blocks and ``try:`` blocks, and ``importlib.import_module("...")`` /
``__import__("...")`` calls with a literal name.  A second check imports the numpy-only modules
in a fresh interpreter and looks at what actually got loaded, which also catches an indirect
import through another module.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "firmware_sim"

# The modules that must run on a flight computer with numpy alone (the package's own
# ``__init__`` re-exports them, so it is held to the same rule).
NUMPY_ONLY = frozenset(
    {
        "firmware_sim",
        "firmware_sim.evaluator",
        "firmware_sim.motion_map",
        "firmware_sim.profiles",
        "firmware_sim.leaders",
        "firmware_sim.vehicles",
    }
)
NUMPY_ONLY_THIRD_PARTY = frozenset({"numpy"})


@dataclass(frozen=True)
class ImportSite:
    """One import found in a module's source."""

    module: str
    """The absolute dotted name imported (``service.planner``, ``numpy``)."""
    line: int
    """Line of the import statement or call, 1-based."""


def module_name(path: Path, root: Path = ROOT) -> str:
    """The dotted module name of a source file under ``root`` (``__init__`` names the package)."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve_relative(current: str, is_package: bool, level: int, target: str | None) -> str:
    """The absolute name of ``from <level dots><target> import ...`` inside module ``current``."""
    base = current.split(".")
    if not is_package:
        base = base[:-1]
    if level > 1:
        base = base[: len(base) - (level - 1)]
    return ".".join([*base, target] if target else base)


def imports_of(source: str, current: str = "", is_package: bool = False) -> list[ImportSite]:
    """Every module a source text imports, wherever in the tree the import sits.

    ``from pkg import name`` yields both ``pkg`` and ``pkg.name`` (``name`` may be a submodule;
    callers that only care about top-level packages see ``pkg`` either way).
    """
    found: list[ImportSite] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.extend(ImportSite(alias.name, node.lineno) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = _resolve_relative(current, is_package, node.level, node.module)
            else:
                base = node.module or ""
            found.append(ImportSite(base, node.lineno))
            found.extend(
                ImportSite(f"{base}.{alias.name}", node.lineno)
                for alias in node.names
                if alias.name != "*"
            )
        elif isinstance(node, ast.Call) and node.args:
            func = node.func
            called = (
                func.attr
                if isinstance(func, ast.Attribute)
                else func.id
                if isinstance(func, ast.Name)
                else ""
            )
            first = node.args[0]
            if (
                called in {"import_module", "__import__"}
                and isinstance(first, ast.Constant)
                and isinstance(first.value, str)
            ):
                found.append(ImportSite(first.value, node.lineno))
    return found


def firmware_sources() -> list[Path]:
    """Every Python source file of the ``firmware_sim`` package."""
    return sorted(PACKAGE.rglob("*.py"))


def _top(name: str) -> str:
    return name.split(".", 1)[0]


def _in_numpy_only(name: str) -> bool:
    """Whether an imported name is one of the numpy-only modules (or something inside one)."""
    return any(name == m or name.startswith(m + ".") for m in NUMPY_ONLY - {"firmware_sim"})


def forbidden_for_numpy_only(site: ImportSite, submodules: frozenset[str]) -> bool:
    """Whether a numpy-only module may not make this import.

    ``submodules`` are the real modules of ``firmware_sim`` (so ``from firmware_sim import
    wire`` counts as importing ``firmware_sim.wire`` while ``from firmware_sim import
    MotionMap`` counts as importing the package).
    """
    name = site.module
    top = _top(name)
    if top == "firmware_sim":
        if name == "firmware_sim" or _in_numpy_only(name):
            return False
        # ``firmware_sim.X`` where X is a re-exported name rather than a module is the package
        return name in submodules or any(m.startswith(name + ".") for m in submodules)
    return not (top in sys.stdlib_module_names or top in NUMPY_ONLY_THIRD_PARTY)


# --- the walker itself, on sources written to break the rules -----------------------------


def test_walker_sees_imports_inside_functions_type_checking_and_calls() -> None:
    source = (
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n"
        "    from service.planner import plan\n"
        "def f():\n"
        "    import service.storage as s\n"
        "class C:\n"
        "    def m(self):\n"
        "        try:\n"
        "            from service import cli\n"
        "        except ImportError:\n"
        "            pass\n"
        "def g():\n"
        "    import importlib\n"
        "    return importlib.import_module('service.monitor'), __import__('service.swarm')\n"
    )
    names = {(s.module, s.line) for s in imports_of(source) if _top(s.module) == "service"}
    assert names == {
        ("service.planner", 3),
        ("service.planner.plan", 3),
        ("service.storage", 5),
        ("service", 9),
        ("service.cli", 9),
        ("service.monitor", 14),
        ("service.swarm", 14),
    }


def test_walker_resolves_relative_imports() -> None:
    sites = imports_of(
        "from . import wire\nfrom ..service import x\nfrom .frames import ned_to_enu\n",
        current="firmware_sim.mavlink.offboard",
    )
    assert [s.module for s in sites] == [
        "firmware_sim.mavlink",
        "firmware_sim.mavlink.wire",
        "firmware_sim.service",
        "firmware_sim.service.x",
        "firmware_sim.mavlink.frames",
        "firmware_sim.mavlink.frames.ned_to_enu",
    ]
    package_sites = imports_of("from .evaluator import evaluate\n", "firmware_sim", True)
    assert package_sites[0].module == "firmware_sim.evaluator"


def test_numpy_only_rule_classifies_imports() -> None:
    submodules = frozenset({"firmware_sim.wire", "firmware_sim.evaluator", "firmware_sim.zlink"})
    allowed = ["math", "numpy", "numpy.linalg", "firmware_sim", "firmware_sim.evaluator"]
    refused = ["zenoh", "scipy.spatial", "cryptography", "firmware_sim.wire", "service"]
    assert not any(forbidden_for_numpy_only(ImportSite(n, 1), submodules) for n in allowed)
    assert all(forbidden_for_numpy_only(ImportSite(n, 1), submodules) for n in refused)
    # a re-exported name, not a module: the package itself, which is numpy-only
    assert not forbidden_for_numpy_only(ImportSite("firmware_sim.MotionMap", 1), submodules)


# --- the rules, on the real package -------------------------------------------------------


def test_the_numpy_only_modules_exist() -> None:
    names = {module_name(p) for p in firmware_sources()}
    assert names >= NUMPY_ONLY, f"missing: {sorted(NUMPY_ONLY - names)}; update NUMPY_ONLY"


@pytest.mark.parametrize("path", firmware_sources(), ids=lambda p: str(p.relative_to(ROOT)))
def test_firmware_sim_never_imports_service(path: Path) -> None:
    current = module_name(path)
    sites = imports_of(path.read_text(encoding="utf-8"), current, path.name == "__init__.py")
    offending = [f"line {s.line}: {s.module}" for s in sites if _top(s.module) == "service"]
    assert not offending, (
        f"{path.relative_to(ROOT)} imports the server stack ({'; '.join(offending)}); "
        "firmware_sim must never import service: move the shared code into firmware_sim"
    )


@pytest.mark.parametrize("name", sorted(NUMPY_ONLY))
def test_numpy_only_modules_import_only_stdlib_numpy_and_each_other(name: str) -> None:
    parts = name.split(".")
    path = ROOT.joinpath(*parts, "__init__.py") if name == "firmware_sim" else None
    if path is None:
        path = ROOT.joinpath(*parts).with_suffix(".py")
    submodules = frozenset(module_name(p) for p in firmware_sources())
    sites = imports_of(path.read_text(encoding="utf-8"), name, path.name == "__init__.py")
    offending = [
        f"line {s.line}: {s.module}" for s in sites if forbidden_for_numpy_only(s, submodules)
    ]
    assert not offending, (
        f"{name} must import only the standard library, numpy and the other numpy-only modules "
        f"({', '.join(sorted(NUMPY_ONLY))}), but imports: {'; '.join(offending)}"
    )


def test_numpy_only_modules_load_nothing_else_at_run_time() -> None:
    # A fresh interpreter, so that nothing the test session already imported hides a load.
    program = (
        "import json, sys\n"
        "before = set(sys.modules)\n"
        f"for name in {sorted(NUMPY_ONLY)!r}:\n"
        "    __import__(name)\n"
        "print(json.dumps(sorted({m.split('.')[0] for m in set(sys.modules) - before})))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", program],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    )
    loaded = set(json.loads(done.stdout))
    foreign = sorted(
        m
        for m in loaded
        if m not in sys.stdlib_module_names
        and m not in NUMPY_ONLY_THIRD_PARTY
        and m != "firmware_sim"
    )
    assert not foreign, f"importing the numpy-only modules also loaded {foreign}"
    assert "numpy" in loaded  # the probe really imported the modules
