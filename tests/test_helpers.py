"""The shared test helpers do what their callers rely on."""

from __future__ import annotations

import socket
import threading

from tests.helpers import free_port, free_udp_port, wait_for


def test_free_port_can_be_bound_for_tcp_and_udp() -> None:
    for kind, port in ((socket.SOCK_STREAM, free_port()), (socket.SOCK_DGRAM, free_udp_port())):
        assert 1 <= port <= 65535
        with socket.socket(socket.AF_INET, kind) as s:
            s.bind(("127.0.0.1", port))


def test_wait_for_sees_a_result_set_by_another_thread() -> None:
    done = threading.Event()
    threading.Timer(0.05, done.set).start()
    assert wait_for(done.is_set, timeout_s=10.0)


def test_wait_for_gives_up_false_when_the_condition_never_holds() -> None:
    calls: list[int] = []

    def never() -> bool:
        calls.append(1)
        return False

    assert wait_for(never, timeout_s=0.05, step_s=0.01) is False
    assert len(calls) >= 2  # polled, then checked once more at the deadline
