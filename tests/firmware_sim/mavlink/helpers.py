"""Shared helpers for the MAVLink tests: free UDP ports and a vehicle on a thread."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable

from firmware_sim.mavlink import packets as pk
from firmware_sim.mavlink.vehicle import SimulatedPX4, VehicleConfig, run_vehicle


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class VehicleThread:
    """A simulated vehicle sending to udpout:127.0.0.1:port, on a thread, bounded in time.

    Records every message it receives as (arrival time s, message).  Use as a context manager.
    """

    def __init__(
        self,
        port: int,
        config: VehicleConfig | None = None,
        *,
        max_s: float = 30.0,
        calls: Callable[[SimulatedPX4, float], None] | None = None,
    ) -> None:
        self.url = f"udpout:127.0.0.1:{port}"
        self.config = config or VehicleConfig()
        self.max_s = max_s
        self.calls = calls
        self.received: list[tuple[float, pk.Message]] = []
        self.px4: SimulatedPX4 | None = None
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.error: BaseException | None = None

    def _run(self) -> None:
        try:
            run_vehicle(
                self.url,
                self.config,
                duration_s=self.max_s,
                should_stop=self._stop.is_set,
                on_ready=self._on_ready,
                calls=self.calls,
                on_message=lambda m, t: self.received.append((t, m)),
            )
        except BaseException as exc:  # reported by the test through .error
            self.error = exc
            self._ready.set()

    def _on_ready(self, px4: SimulatedPX4) -> None:
        self.px4 = px4
        self._ready.set()

    def of_type(self, kind: str) -> list[tuple[float, pk.Message]]:
        return [(t, m) for t, m in list(self.received) if m.get_type() == kind]

    def __enter__(self) -> VehicleThread:
        self._thread.start()
        assert self._ready.wait(5.0), "vehicle thread did not start"
        if self.error is not None:
            raise self.error
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)
        assert not self._thread.is_alive(), "vehicle thread did not stop"


def wait_until(pred: Callable[[], bool], timeout_s: float, step_s: float = 0.02) -> bool:
    """Poll pred until true or timeout_s passes; returns its last value."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step_s)
    return pred()
