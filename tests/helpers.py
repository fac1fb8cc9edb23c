"""Helpers shared by the tests that use real sockets and threads: free ports and polling.

One definition each, imported by every test module that needs them
(``from tests.helpers import free_port, wait_for``).
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port on 127.0.0.1 that was free a moment ago.

    kind: ``socket.SOCK_STREAM`` (TCP, the default) or ``socket.SOCK_DGRAM`` (UDP).
    Returns the port number, 1..65535.  Another process may take it before the caller binds it;
    that is rare enough on a test machine.
    """
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago (see :func:`free_port`)."""
    return free_port(socket.SOCK_DGRAM)


def wait_for(cond: Callable[[], object], timeout_s: float = 3.0, step_s: float = 0.01) -> bool:
    """Poll cond until it is truthy or timeout_s (s) passes, every step_s (s).

    For a result that another thread or process produces; the timeout only bounds a hang, it is
    never the thing tested.  Returns whether cond held, checked once more at the deadline.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step_s)
    return bool(cond())
