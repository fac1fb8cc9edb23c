"""The ``fleet`` entry point: every subcommand is registered, and onboard commands stay light."""

import subprocess
import sys

from service.cli import COMMANDS, build_parser


def test_every_declared_subcommand_is_registered_by_its_module() -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert set(sub.choices) == {c for cmds in COMMANDS.values() for c in cmds}
    for module, cmds in COMMANDS.items():
        one = build_parser(cmds[0])
        choices = next(a for a in one._actions if a.dest == "command").choices
        assert set(choices) == set(cmds), module


def test_onboard_commands_do_not_import_the_web_stack() -> None:
    code = (
        "import sys\n"
        "from service.cli import main\n"
        "for cmd in ('agent', 'bridge', 'vehicle'):\n"
        "    try:\n"
        "        main([cmd, '--help'])\n"
        "    except SystemExit:\n"
        "        pass\n"
        "heavy = [m for m in ('fastapi', 'uvicorn', 'pydantic_settings', 'matplotlib')\n"
        "         if m in sys.modules]\n"
        "print('HEAVY', heavy)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "HEAVY []" in r.stdout, r.stdout[-500:]


def test_no_subcommand_prints_help_and_exits_2() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "service.cli"], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2 and "plan" in r.stderr and "demo" in r.stderr
