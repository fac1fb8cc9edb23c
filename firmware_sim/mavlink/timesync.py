"""One clock across the MAVLink link: TIMESYNC and PING answered, the vehicle's clock fitted.

An autopilot stamps its messages with its own clock (``time_boot_ms``, time since boot).  That
clock is not the fleet's: it starts at boot, and it does not run at wall rate (PX4 SITL's
lockstep clock ran about 1.5 % slower than wall time on a loaded machine; a real vehicle's
oscillator drifts too).  :class:`LinkClock` keeps the two together, without I/O (every time is
passed in, s on the bridge's own clock):

- it answers the vehicle's TIMESYNC requests (tc1 == 0: reply with tc1 = our time in ns and the
  request's ts1) and PING requests (targets 0: reply with the same seq and time_usec, targeted at
  the sender), so the vehicle can estimate its own offset to us (PX4 asks at about 10 Hz and
  pings at 1 Hz);
- it sends TIMESYNC requests of its own (ts1 = our time in ns): every reply gives one exchange
  (t_send, t_vehicle, t_recv), and the vehicle read its clock somewhere in [t_send, t_recv];
- :class:`VehicleClock` fits ``t_vehicle = v0 + rate x (t_local - t0)`` by least squares over
  the last ``window`` exchanges (at the middle of each round trip), after rejecting the
  exchanges whose round trip is far above the median (``rtt > reject_factor x median +
  reject_floor_s``: a delayed reply says little about when the vehicle read its clock).  Its
  The line is then moved to pass through the latest :data:`ANCHOR_EXCHANGES` exchanges (its
  rate kept): a clock whose rate changes is extrapolated from its latest reading.  Its
  :class:`VehicleClockFit` maps a vehicle time to the bridge's clock and back, and says how well
  (``uncertainty_s``: half the median round trip plus twice the fit's residual spread).

Until the exchanges span ``min_rate_span_s`` the rate is taken as 1 (offset only, from the
latest exchanges).  A vehicle time that goes backwards (the vehicle rebooted) starts afresh.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass

from firmware_sim.mavlink import packets as pk

Message = pk.Message

ANCHOR_EXCHANGES = 4
"""The fitted line passes through the mean of this many latest exchanges (at the window's
rate), so its offset follows a rate change within about 2 s at the slow interval."""

DEFAULT_WINDOW = 32
"""Exchanges the fit keeps (at the slow interval, 16 s of them: PX4 SITL's lockstep clock
changes its rate with the machine's load, so a longer line fits the recent past worse)."""

DEFAULT_FAST_INTERVAL_S = 0.1
"""Our TIMESYNC request interval while the fit is young, s."""

DEFAULT_SLOW_INTERVAL_S = 0.5
"""Our TIMESYNC request interval once the fit has ``fast_count`` exchanges, s."""

DEFAULT_FAST_COUNT = 20
"""Exchanges at the fast interval before slowing down."""

DEFAULT_REPLY_TIMEOUT_S = 2.0
"""A reply later than this after its request is not an exchange, s."""


class TimesyncError(ValueError):
    """An option of the clock fit is invalid; the message names it."""


@dataclass(frozen=True)
class TimesyncExchange:
    """One TIMESYNC request of ours and the vehicle's reply."""

    t_send_s: float
    """Our clock when we asked, s."""
    t_vehicle_s: float
    """The vehicle's clock when it answered, s (its tc1)."""
    t_recv_s: float
    """Our clock when the reply arrived, s (>= t_send_s)."""

    @property
    def rtt_s(self) -> float:
        """Round trip, s."""
        return self.t_recv_s - self.t_send_s

    @property
    def t_mid_s(self) -> float:
        """Middle of the round trip on our clock, s: the best guess of when the vehicle read
        its clock (the error is at most rtt / 2)."""
        return 0.5 * (self.t_send_s + self.t_recv_s)


@dataclass(frozen=True)
class VehicleClockFit:
    """The vehicle's clock as a line of ours: ``vehicle = v0 + rate x (local - t0)``."""

    t0_s: float
    """Reference instant, our clock, s."""
    v0_s: float
    """The vehicle's clock at t0_s, s."""
    rate: float
    """Vehicle seconds per second of ours, 1 (1.0 until the exchanges span enough)."""
    rate_known: bool
    """Whether the rate was fitted (else taken as 1)."""
    uncertainty_s: float
    """Bound on the error of a mapped instant near the exchanges, s (>= 0): half the median
    round trip plus twice the residual spread."""
    rate_stderr: float
    """Standard error of the fitted rate, 1 (0 when not fitted)."""
    exchanges: int
    """Exchanges used."""
    rejected: int
    """Exchanges rejected for a slow round trip."""
    span_s: float
    """Time the exchanges used span, s (our clock)."""
    median_rtt_s: float
    """Median round trip of those used, s."""

    def to_local(self, vehicle_s: float) -> float:
        """Our clock (s) at the instant the vehicle's clock read vehicle_s (s)."""
        return self.t0_s + (vehicle_s - self.v0_s) / self.rate

    def to_vehicle(self, local_s: float) -> float:
        """The vehicle's clock (s) at our clock's local_s (s)."""
        return self.v0_s + self.rate * (local_s - self.t0_s)


class VehicleClock:
    """The least-squares fit of the vehicle's clock against ours over a bounded window.

    window: exchanges kept (>= 2).  reject_factor, reject_floor_s: an exchange whose round trip
    exceeds reject_factor x the median round trip + reject_floor_s (s) is not used.
    min_rate_span_s: the rate is fitted only when the exchanges used span this long, s (> 0).
    max_age_s: exchanges older than this (our clock, s) are dropped.
    """

    def __init__(
        self,
        *,
        window: int = DEFAULT_WINDOW,
        reject_factor: float = 3.0,
        reject_floor_s: float = 0.002,
        min_rate_span_s: float = 0.5,
        max_age_s: float = 60.0,
    ) -> None:
        if int(window) < 2:
            raise TimesyncError(f"window: keep at least 2 exchanges, got {window!r}")
        if not (math.isfinite(reject_factor) and reject_factor >= 1.0):
            raise TimesyncError(
                f"reject_factor: must be a finite number >= 1, got {reject_factor!r}"
            )
        if not (math.isfinite(reject_floor_s) and reject_floor_s >= 0.0):
            raise TimesyncError(
                f"reject_floor_s: must be a finite number >= 0 (s), got {reject_floor_s!r}"
            )
        for name, v in (("min_rate_span_s", min_rate_span_s), ("max_age_s", max_age_s)):
            if not (math.isfinite(v) and v > 0):
                raise TimesyncError(f"{name}: must be a finite number > 0 (s), got {v!r}")
        self.reject_factor = float(reject_factor)
        self.reject_floor_s = float(reject_floor_s)
        self.min_rate_span_s = float(min_rate_span_s)
        self.max_age_s = float(max_age_s)
        self._ex: deque[TimesyncExchange] = deque(maxlen=int(window))
        self.resets = 0
        """Times the vehicle's clock went backwards (a reboot) and the fit started afresh."""
        self.total = 0
        """Exchanges added, all time."""

    def add(self, ex: TimesyncExchange) -> None:
        """Keep one exchange (the oldest beyond the window goes).  A vehicle time before the
        last one's (a reboot) drops the others first.  Unusable readings (non-finite, a round
        trip < 0) are ignored."""
        if not all(math.isfinite(v) for v in (ex.t_send_s, ex.t_vehicle_s, ex.t_recv_s)):
            return
        if ex.rtt_s < 0:
            return
        if self._ex and ex.t_vehicle_s < self._ex[-1].t_vehicle_s:
            self._ex.clear()
            self.resets += 1
        self._ex.append(ex)
        self.total += 1

    def __len__(self) -> int:
        return len(self._ex)

    def fit(self, now_s: float | None = None) -> VehicleClockFit | None:
        """The fit over the exchanges kept (those older than max_age_s before now_s, s, are
        left out); None without one usable exchange."""
        ex = list(self._ex)
        if now_s is not None:
            ex = [e for e in ex if now_s - e.t_recv_s <= self.max_age_s]
        if not ex:
            return None
        med = statistics.median(e.rtt_s for e in ex)
        limit = self.reject_factor * med + self.reject_floor_s
        used = [e for e in ex if e.rtt_s <= limit]
        rejected = len(ex) - len(used)
        med_used = statistics.median(e.rtt_s for e in used)
        xs = [e.t_mid_s for e in used]
        ys = [e.t_vehicle_s for e in used]
        span = max(xs) - min(xs)
        n = len(used)
        t0 = math.fsum(xs) / n
        v0 = math.fsum(ys) / n
        if n >= 3 and span >= self.min_rate_span_s:
            sxx = math.fsum((x - t0) ** 2 for x in xs)
            sxy = math.fsum((x - t0) * (y - v0) for x, y in zip(xs, ys, strict=True))
            rate = sxy / sxx
            resid = [y - (v0 + rate * (x - t0)) for x, y in zip(xs, ys, strict=True)]
            s2 = math.fsum(r * r for r in resid) / (n - 2)
            spread = math.sqrt(s2)
            rate_se = math.sqrt(s2 / sxx)
            known = rate > 0
            if known:
                # the line through the latest exchanges, at the window's rate: a clock whose rate
                # changes (PX4 SITL's lockstep rate follows the machine's load) is extrapolated
                # from its latest reading, not from the window's centre (at 1 % off the rate, 8 s
                # of extrapolation put the samples 0.1 s behind: false 'clock' reports)
                recent = used[-ANCHOR_EXCHANGES:]
                t0 = math.fsum(e.t_mid_s for e in recent) / len(recent)
                v0 = math.fsum(e.t_vehicle_s - rate * (e.t_mid_s - t0) for e in recent) / len(
                    recent
                )
        else:
            known = False
        if not known:
            # offset only, from the latest exchanges (the rate error does not build up)
            recent = used[-3:]
            t0 = math.fsum(e.t_mid_s for e in recent) / len(recent)
            v0 = math.fsum(e.t_vehicle_s for e in recent) / len(recent)
            rate = 1.0
            resid = [e.t_vehicle_s - (v0 + (e.t_mid_s - t0)) for e in recent]
            spread = max(abs(r) for r in resid)
            rate_se = 0.0
        return VehicleClockFit(
            t0_s=t0,
            v0_s=v0,
            rate=rate,
            rate_known=known,
            uncertainty_s=0.5 * med_used + 2.0 * spread / rate,
            rate_stderr=rate_se,
            exchanges=n,
            rejected=rejected,
            span_s=span,
            median_rtt_s=med_used,
        )


@dataclass
class LinkClockCounters:
    """What the link clock did (mutable)."""

    timesync_answered: int = 0
    """The vehicle's TIMESYNC requests answered."""
    pings_answered: int = 0
    """The vehicle's PING requests answered."""
    requests_sent: int = 0
    """Our TIMESYNC requests."""
    replies: int = 0
    """Replies to them used as exchanges."""
    stray_replies: int = 0
    """TIMESYNC replies that matched no request of ours (late, duplicated or someone else's)."""
    malformed: int = 0
    """TIMESYNC or PING messages refused by the parsers."""


class LinkClock:
    """TIMESYNC and PING on one link to one vehicle, and the fit of its clock; no I/O.

    target_system, target_component: the vehicle's ids (only its messages are used).
    own_system, own_component: ours (a PING reply is addressed to the pinger, not to us).
    clock: the fit (default :class:`VehicleClock` with its defaults).
    fast_interval_s, slow_interval_s, fast_count: our requests go out every fast_interval_s (s)
        until fast_count exchanges are in, then every slow_interval_s (s).
    reply_timeout_s: a reply this late (s) after its request is dropped.
    """

    def __init__(
        self,
        target_system: int,
        target_component: int = 1,
        *,
        clock: VehicleClock | None = None,
        fast_interval_s: float = DEFAULT_FAST_INTERVAL_S,
        slow_interval_s: float = DEFAULT_SLOW_INTERVAL_S,
        fast_count: int = DEFAULT_FAST_COUNT,
        reply_timeout_s: float = DEFAULT_REPLY_TIMEOUT_S,
    ) -> None:
        for name, v in (
            ("fast_interval_s", fast_interval_s),
            ("slow_interval_s", slow_interval_s),
            ("reply_timeout_s", reply_timeout_s),
        ):
            if not (math.isfinite(v) and v > 0):
                raise TimesyncError(f"{name}: must be a finite number > 0 (s), got {v!r}")
        self.target_system = int(target_system)
        self.target_component = int(target_component)
        self.clock = clock or VehicleClock()
        self.fast_interval_s = float(fast_interval_s)
        self.slow_interval_s = float(slow_interval_s)
        self.fast_count = int(fast_count)
        self.reply_timeout_s = float(reply_timeout_s)
        self.counters = LinkClockCounters()
        self._pending: dict[int, float] = {}  # our ts1 (ns) -> our send time (s)
        self._next_request_s: float | None = None
        self._heard = False

    @staticmethod
    def _ns(t_s: float) -> int:
        return max(1, round(t_s * 1e9))

    def handle(self, msg: Message, now_s: float) -> list[Message]:
        """Take one received message at now_s (s, our clock); returns the answers to send."""
        if msg.get_srcSystem() != self.target_system:
            return []
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self._heard = True
            return []
        if kind == "TIMESYNC":
            self._heard = True
            try:
                ts = pk.parse_timesync(msg)
            except pk.PacketError:
                self.counters.malformed += 1
                return []
            if ts.is_request:
                self.counters.timesync_answered += 1
                return [pk.build_timesync_reply(ts, self._ns(now_s))]
            sent = self._pending.pop(ts.ts1_ns, None)
            if sent is None or now_s - sent > self.reply_timeout_s or now_s < sent:
                self.counters.stray_replies += 1
                return []
            self.counters.replies += 1
            self.clock.add(TimesyncExchange(sent, ts.tc1_ns / 1e9, now_s))
            return []
        if kind == "PING":
            try:
                ping = pk.parse_ping(msg)
            except pk.PacketError:
                self.counters.malformed += 1
                return []
            if not ping.is_request:
                return []
            self.counters.pings_answered += 1
            return [pk.build_ping_reply(ping, msg.get_srcSystem(), msg.get_srcComponent())]
        return []

    def tick(self, now_s: float) -> list[Message]:
        """Our TIMESYNC request when one is due at now_s (s), once the vehicle was heard."""
        if not self._heard:
            return []
        if self._next_request_s is not None and now_s < self._next_request_s:
            return []
        fast = self.counters.replies < self.fast_count
        self._next_request_s = now_s + (self.fast_interval_s if fast else self.slow_interval_s)
        # forget requests that can no longer be answered in time
        for k in [k for k, t in self._pending.items() if now_s - t > self.reply_timeout_s]:
            del self._pending[k]
        ns = self._ns(now_s)
        self._pending[ns] = now_s
        self.counters.requests_sent += 1
        return [pk.build_timesync(0, ns)]

    def next_wakeup_s(self, now_s: float) -> float:
        """Seconds until a request is due (at most the slow interval), s."""
        if self._next_request_s is None:
            return self.fast_interval_s
        return max(0.0, min(self._next_request_s - now_s, self.slow_interval_s))

    def fit(self, now_s: float) -> VehicleClockFit | None:
        """The fit of the vehicle's clock at now_s (s); None before an exchange."""
        return self.clock.fit(now_s)
