"""One clock for the fleet: an NTP-style estimate of the offset to the server's clock, no I/O.

An agent asks the server's time queryable (``fleet/<fleet>/time``, see
:mod:`service.time_service`) what time it is.  One exchange gives three readings:
``t_send_local_s`` (agent clock, just before asking), ``t_server_s`` (server clock, when it
answered) and ``t_recv_local_s`` (agent clock, when the answer arrived).  Whatever the split of
the round trip between the two directions, the server read its clock somewhere inside
[t_send, t_recv], so the true offset (server minus agent) lies in
[t_server - t_recv, t_server - t_send]: the estimate is the middle of that interval,
``t_server - (t_send + t_recv) / 2``, and its uncertainty is half the round trip (the
asymmetric-delay bound: exact even when one direction takes the whole trip).

:class:`ClockEstimator` keeps the last few exchanges and uses the one with the shortest round
trip (the tightest interval); as an estimate ages its uncertainty grows by a drift bound
(``max_drift``, default 100 ppm, well above a quartz oscillator's), so an agent that stops
hearing the server loses its licence to fly by itself.  :func:`clock_refusal` is the rule:
an agent flies only with an estimate whose offset and uncertainty are both within a bound
(default 20 ms).  Times are s (the agent's clock, or the server's where named); no clock is
read here: every time is passed in.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

DEFAULT_MAX_OFFSET_S = 0.020
"""The largest clock offset (and uncertainty) an agent may fly with, s."""

DEFAULT_REFRESH_S = 2.0
"""How often an agent repeats the exchange, s."""

DEFAULT_WINDOW = 8
"""How many recent exchanges the estimator keeps."""

DEFAULT_MAX_DRIFT = 1e-4
"""Assumed worst drift between the two clocks, s per s (100 ppm)."""


class ClockSampleError(ValueError):
    """An exchange's readings are not usable; the message names the field and why."""


@dataclass(frozen=True)
class ClockSample:
    """One request/answer exchange with the server's time service."""

    t_send_local_s: float
    """Agent clock just before the request, s."""
    t_server_s: float
    """Server clock when it answered, s since the Unix epoch."""
    t_recv_local_s: float
    """Agent clock when the answer arrived, s (>= t_send_local_s)."""

    def __post_init__(self) -> None:
        for name in ("t_send_local_s", "t_server_s", "t_recv_local_s"):
            if not math.isfinite(getattr(self, name)):
                raise ClockSampleError(f"{name}: must be a finite number of seconds")
        if self.t_recv_local_s < self.t_send_local_s:
            raise ClockSampleError(
                f"t_recv_local_s: {self.t_recv_local_s} is before t_send_local_s "
                f"{self.t_send_local_s}; the agent's clock went backwards (use a clock that "
                "does not step, or discard this exchange)"
            )

    @property
    def rtt_s(self) -> float:
        """Round trip, s (>= 0)."""
        return self.t_recv_local_s - self.t_send_local_s

    @property
    def offset_s(self) -> float:
        """Server clock minus agent clock, s: the middle of the interval the truth lies in."""
        return self.t_server_s - 0.5 * (self.t_send_local_s + self.t_recv_local_s)


@dataclass(frozen=True)
class ClockEstimate:
    """The agent's best knowledge of the server's clock."""

    offset_s: float
    """Server clock minus agent clock, s: server time = agent time + offset_s."""
    uncertainty_s: float
    """Bound on |true offset - offset_s|, s (>= 0): half the round trip plus drift since."""
    rtt_s: float = 0.0
    """Round trip of the exchange used, s."""
    measured_local_s: float = 0.0
    """Agent clock when that exchange ended, s."""

    def server_time(self, local_s: float) -> float:
        """The server's time (s since the Unix epoch) at agent time local_s (s)."""
        return local_s + self.offset_s


EXACT = ClockEstimate(offset_s=0.0, uncertainty_s=0.0)
"""The estimate of a clock that is the server's own (tests, and the server's in-process use)."""

SLEW_RATE = 0.001
"""How fast a flying agent's clock offset may follow a new estimate, s per s (1 ms a second,
0.1 %; ntpd slews at most 0.5 ms a second): the flown mission time runs at most 0.1 % fast or
slow while it catches up, instead of stepping (a step of the mission time is a step of the
setpoint).  The agent drives its vehicles along the warped map with the warp's derivatives
(:meth:`firmware_sim.agent.AgentBlock.advance`), so what remains is the rate's own step at the
slew's ends: a velocity step of 0.1 % of the speed, under 1 mm of tracking error at 8 m/s
(measured), where 1 % made 7 mm.  The warp scales the map's accelerations by at most
(1 + SLEW_RATE)^2, 0.2 %.  Offsets of a few ms, the usual correction on one network, take a
few seconds; an agent joins only with its offset's uncertainty within its bound, so it flies
within that bound meanwhile."""


def slewed(
    flown: ClockEstimate | None,
    estimate: ClockEstimate | None,
    elapsed_s: float,
    rate: float = SLEW_RATE,
) -> ClockEstimate | None:
    """The clock to fly on now: estimate, its offset moved from the one flown so far by at most
    rate x elapsed_s.

    flown: the estimate flown on at the last tick (None: none yet: the estimate is taken as
        it is); estimate: the newest (None: unknown; the flown one is kept, as the agent keeps
        flying its last estimate); elapsed_s: agent time since the last tick, s, >= 0; rate:
        s per s, > 0.  The result's uncertainty is the estimate's plus the gap still to close
        (s), so the clock rules judge the offset actually flown.
    """
    if estimate is None:
        return flown
    if flown is None:
        return estimate
    gap = estimate.offset_s - flown.offset_s
    step = rate * max(0.0, elapsed_s)
    if abs(gap) <= step:
        return estimate
    offset = flown.offset_s + math.copysign(step, gap)
    return replace(
        estimate,
        offset_s=offset,
        uncertainty_s=estimate.uncertainty_s + abs(estimate.offset_s - offset),
    )


def clock_refusal(
    estimate: ClockEstimate | None, max_offset_s: float = DEFAULT_MAX_OFFSET_S
) -> str | None:
    """Why an agent with this estimate may not fly, or None when it may.

    estimate: the agent's estimate, or None when it has none.
    max_offset_s: the bound on |offset| and on the uncertainty, s (> 0).
    """
    if estimate is None:
        return (
            "clock offset unknown: no answer from the server's time service yet "
            "(fleet/<fleet>/time)"
        )
    if abs(estimate.offset_s) > max_offset_s:
        return (
            f"clock offset {estimate.offset_s * 1000:+.1f} ms is beyond the bound "
            f"{max_offset_s * 1000:g} ms; synchronise this machine's clock (NTP, chrony) or "
            "raise --max-clock-offset-ms"
        )
    if estimate.uncertainty_s > max_offset_s:
        return (
            f"clock offset uncertainty {estimate.uncertainty_s * 1000:.1f} ms is beyond the "
            f"bound {max_offset_s * 1000:g} ms (round trip {estimate.rtt_s * 1000:.1f} ms)"
        )
    return None


class ClockEstimator:
    """The offset estimate from the last ``window`` exchanges: the shortest round trip wins.

    window: exchanges kept (>= 1).
    max_drift: assumed worst drift between the clocks, s/s (>= 0); an estimate's uncertainty
        grows by max_drift x its age.
    refresh_s: how often a new exchange is due, s (> 0).
    max_age_s: exchanges older than this (s, agent clock) are dropped.
    """

    def __init__(
        self,
        *,
        window: int = DEFAULT_WINDOW,
        max_drift: float = DEFAULT_MAX_DRIFT,
        refresh_s: float = DEFAULT_REFRESH_S,
        max_age_s: float = 60.0,
    ) -> None:
        if int(window) < 1:
            raise ClockSampleError(f"window: keep at least one exchange, got {window!r}")
        if not (math.isfinite(max_drift) and max_drift >= 0):
            raise ClockSampleError(f"max_drift: must be a finite number >= 0, got {max_drift!r}")
        if not (math.isfinite(refresh_s) and refresh_s > 0):
            raise ClockSampleError(f"refresh_s: must be a finite number > 0 (s), got {refresh_s!r}")
        if not (math.isfinite(max_age_s) and max_age_s > 0):
            raise ClockSampleError(f"max_age_s: must be a finite number > 0 (s), got {max_age_s!r}")
        self.max_drift = float(max_drift)
        self.refresh_s = float(refresh_s)
        self.max_age_s = float(max_age_s)
        self._samples: deque[ClockSample] = deque(maxlen=int(window))
        self._last_attempt_s: float | None = None

    def add(self, sample: ClockSample) -> None:
        """Keep one exchange (the oldest beyond the window goes)."""
        self._samples.append(sample)

    def attempted(self, now_local_s: float) -> None:
        """An exchange was tried at now_local_s (s), answered or not: the next is due
        refresh_s later."""
        self._last_attempt_s = float(now_local_s)

    def due(self, now_local_s: float) -> bool:
        """Whether an exchange should be tried at now_local_s (s)."""
        return self._last_attempt_s is None or now_local_s - self._last_attempt_s >= self.refresh_s

    def estimate(self, now_local_s: float) -> ClockEstimate | None:
        """The estimate at agent time now_local_s (s); None without a usable exchange."""
        fresh = [s for s in self._samples if now_local_s - s.t_recv_local_s <= self.max_age_s]
        if not fresh:
            return None
        best = min(fresh, key=lambda s: s.rtt_s)
        age = max(0.0, now_local_s - best.t_recv_local_s)
        return ClockEstimate(
            offset_s=best.offset_s,
            uncertainty_s=0.5 * best.rtt_s + self.max_drift * age,
            rtt_s=best.rtt_s,
            measured_local_s=best.t_recv_local_s,
        )
