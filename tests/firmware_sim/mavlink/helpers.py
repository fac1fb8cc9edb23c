"""Shared helpers for the MAVLink tests: a vehicle on a thread (ports: ``tests.helpers``)."""

from __future__ import annotations

import threading
from collections.abc import Callable

from firmware_sim.mavlink import packets as pk
from firmware_sim.mavlink.link import LinkSecurity
from firmware_sim.mavlink.signing import LinkSigning
from firmware_sim.mavlink.vehicle import SimulatedPX4, VehicleConfig, run_vehicle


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
        signing: LinkSigning | None = None,
        security: LinkSecurity | None = None,
    ) -> None:
        self.url = f"udpout:127.0.0.1:{port}"
        self.config = config or VehicleConfig()
        self.max_s = max_s
        self.calls = calls
        self.signing = signing
        self.security = security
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
                signing=self.signing,
                security=self.security,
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
