"""Start ``fleet serve`` as a real process on a free loopback port, and always stop it."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx

from tests.helpers import free_port

START_TIMEOUT_S = 30.0
"""Longest wait for the server to answer /healthz, s."""


def fleet_command() -> list[str]:
    """The ``fleet`` console script of this interpreter's environment (or ``-m service.cli``)."""
    script = Path(sys.executable).parent / "fleet"
    return [str(script)] if script.exists() else [sys.executable, "-m", "service.cli"]


def isolation_flags() -> list[str]:
    """Flags that keep the server to itself: ``--no-zenoh`` when ``fleet serve`` has it (the
    hosted Zenoh router would otherwise take the fixed port 7447 shared by every test run)."""
    from service.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    serve = sub.choices["serve"]
    return ["--no-zenoh"] if "--no-zenoh" in serve._option_string_actions else []


@dataclass
class LiveServer:
    """A running server process."""

    proc: subprocess.Popen[bytes]
    """The process."""
    url: str
    """Its base URL, ``http://127.0.0.1:PORT``."""
    log: Path
    """Its combined stdout and stderr."""

    def output(self) -> str:
        """Everything it printed so far."""
        return self.log.read_text(encoding="utf-8", errors="replace")

    def sigkill(self) -> None:
        """Kill it with SIGKILL (no shutdown of any kind) and reap it."""
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)


@contextlib.contextmanager
def live_server(
    data_dir: Path, *extra: str, port: int | None = None, env: dict[str, str] | None = None
) -> Iterator[LiveServer]:
    """Run ``fleet serve --data-dir DATA --port PORT EXTRA...`` until the block exits."""
    port = port or free_port()
    environ = {k: v for k, v in os.environ.items() if not k.startswith("FLEET_")}
    environ |= env or {}
    log = data_dir.parent / f"server-{port}-{time.monotonic_ns()}.log"
    cmd = [*fleet_command(), "serve", "--data-dir", str(data_dir), "--port", str(port)]
    cmd += ["--log-level", "warning", *isolation_flags(), *extra]
    with log.open("wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=environ)
    server = LiveServer(proc, f"http://127.0.0.1:{port}", log)
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"server exited with {proc.returncode}:\n{server.output()}")
            try:
                if httpx.get(server.url + "/healthz", timeout=1.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"server did not start in {START_TIMEOUT_S} s:\n{server.output()}"
                )
            time.sleep(0.05)
        yield server
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
