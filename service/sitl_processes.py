"""What starting an autopilot's SITL takes whichever autopilot it is (:mod:`service.px4_sitl`,
:mod:`service.ardupilot_sitl`): claiming an instance number no other run holds, and stopping a
process by its own id."""

from __future__ import annotations

import contextlib
import fcntl
import socket
import subprocess
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import IO


def port_free(port: int, kind: int = socket.SOCK_DGRAM) -> bool:
    """Whether port (UDP by default, kind SOCK_STREAM for TCP) can be bound on every address
    now (where the SITLs bind theirs)."""
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True


def claim_instance(
    name: str, i: int, udp: Iterable[int], tcp: Iterable[int] = ()
) -> IO[str] | None:
    """The lock of instance i of the SITL name (``continuum-fleet-<name>-<i>.lock`` in the
    temporary directory, an advisory ``flock``, held while the file stays open) when no other
    run holds it and every one of its ports (udp, tcp) is free; None otherwise."""
    path = Path(tempfile.gettempdir()) / f"continuum-fleet-{name}-{i}.lock"
    f = path.open("a")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        return None
    free = all(port_free(p) for p in udp) and all(port_free(p, socket.SOCK_STREAM) for p in tcp)
    if not free:
        f.close()  # closing releases the lock
        return None
    return f


def stop_process(p: subprocess.Popen[bytes], timeout_s: float) -> int | None:
    """Stop one process by its own id: SIGTERM, then SIGKILL after timeout_s (s).

    Returns its exit status (None when it could not be reaped)."""
    if p.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            p.terminate()
        try:
            p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                p.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=timeout_s)
    return p.poll()
