"""The telemetry checker's logic: every broken rule of a flying fleet, from its telemetry.

:class:`TelemetryChecker` has no I/O (no Zenoh, no clock): it takes batches of telemetry samples
(as :class:`service.monitor.Monitor`, the Zenoh loop, drains them every 20 ms by default: parsed
telemetry batches, :class:`firmware_sim.wire.TelemetryColumns`, through :meth:`check_batches`;
samples through :meth:`check`).  It keeps its agents in a table of arrays and judges a batch as
arrays: every rule is an array expression over the batch, and an episode opens at a sample
whose rule fails after one of the same agent (in time order) where it held.  It checks, at
every sample,

- pairwise separation >= ``min_separation_m`` (a scipy cKDTree over the fleet's latest
  positions, each extrapolated to the batch's newest sample time with its own velocity and
  setpoint acceleration);
- the commanded force (2-D) <= ``max_force_N``, or the thrust (3-D) within
  [``min_thrust_N``, ``max_thrust_N``];
- the tracking error <= the plan's budget ``tracking_error_m`` plus a small checker slack
  (``tracking_slack_m``, default 5 mm: a budget of 0 means "perfect tracking" to the planner,
  and no real loop is perfect);
- the agent's disc (``radius_m``) inside the domain and clear of every obstacle (shapely,
  vectorised over the batch; z ranges in 3-D);

and, given each sample's receive time (the Zenoh loop passes it), that the agent's clock agrees
with the checker's: a sample stamped more than ``clock_ahead_s`` after it arrived, or an agent
whose every one of its last ``clock_window`` samples arrived more than ``clock_latency_s`` after
its stamp with a lag that holds steady (within ``clock_latency_s``; the fastest of them bounds
its clock's lag; transport jitter does not delay them all, and a backlog flushed after a
partition arrives at once, its lags falling sample by sample), is a ``clock`` violation, so a
skewed or lying clock is caught;

and, after the server published a stop (:meth:`TelemetryChecker.stop`, a pause or an abort
at mission time t_h), judges the tracking of every sample of the mission at t > t_h against the
stop's setpoint, ``plan_stop(map, t_h).setpoint(t, X_i)`` (:mod:`firmware_sim.stop`), computed
here from the plan, not against the original map nor the agent's own word: an agent that keeps
flying the map after t_h is off the stop's setpoint by a tracking violation;

and notices agents that go silent (no sample for ``silent_after_s`` while the checker is
connected) or vanish (liveliness token gone for ``lost_after_s``).  A router outage is not an
agent fault: while the checker is disconnected nothing is judged silent or lost, and after it
reconnects the agents get ``lost_after_s`` to reappear.

After a map that lands, ``landing`` and ``landed`` samples are judged by the tracking rule (their
error is horizontal: the autopilot descends straight down) and by separation, not by the thrust
rules; the report's ``landed`` gives each landed agent's first position on the ground, and
``final_states`` each agent's last state.

Between check instants two agents may come closer than any instant shows: with a speed bound
v_max (``speed_bound_mps``, else 1.25 times the plan's peak speed) and the largest interval dt
between two samples of one agent, at most 2 v_max dt closer; the report's ``separation_bound``
states it (a statement, not a violation).

Each violation is reported once per episode (from its first sample until the rule holds again),
at the time of that first sample.  :meth:`TelemetryChecker.report` is the final JSON report and
:func:`summary_text` its headline figures for people.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from itertools import chain
from typing import Any

import numpy as np
import shapely
from scipy.spatial import cKDTree
from shapely.geometry import Polygon

from firmware_sim import wire
from firmware_sim.motion_map import MotionMap
from firmware_sim.stop import Stop, plan_stop
from service.scenario import LAND_PHASE, TAKEOFF_PHASE
from service.schemas.plan import PlanDocument

# the logger keeps the monitor's name: operators filter the checker's lines by it
log = logging.getLogger("continuum_fleet.monitor")

FLYING_STATES = (wire.STATE_WAITING, *wire.MAP_STATES, wire.STATE_LEADERS_LOST)
"""States in which an agent follows the map or its certified stop (tracking and actuator limits
apply; an expired agent flies the stop from its validity end; a follower that lost its leaders
is judged against the plan like any flight)."""

REFUSED_NAMED = 20
"""Per kind of refused telemetry, how many agents the report names with their counts, and how
many misaddressed messages it lists (all are counted)."""

MISADDRESSED_KEPT = REFUSED_NAMED
"""The same bound, by the name the misaddressed accounting had before it joined ``refused``."""

REFUSED_KINDS = ("misaddressed", "unknown_agent", "stamp", "rate", "overload")
"""Why telemetry is refused before it is checked (the report's ``refused``, one entry each)."""

MAX_AGENTS_UNLISTED = 1000
"""Without a roster (no ``references``), the checker tracks at most this many agents, the first
it hears from; the rest are refused as ``unknown_agent``.  With a roster, only its agents."""

MAX_NAME_CHARS = 64
"""Names and reasons from the wire are cut to this many characters in the report; without a
roster, an agent id longer than this is refused as ``unknown_agent``."""

MAX_REJECTIONS_KEPT = 200
"""The report lists at most this many rejected-map notices (``map_rejections``); the rest are
counted (``map_rejections_dropped``)."""

MAX_OUTAGES_KEPT = 100
"""The report lists at most this many outages, the newest (``outages_dropped`` counts the
older ones it left off)."""

MAX_STAMP_SKEW_S = 5.0
"""A sample stamped more than this before or after the checker received it is refused, s: a
sample dated 10^6 s ahead would otherwise make its agent's newest time unreachable, so that it
is never judged silent or lost (the ``clock`` rule judges smaller skews, from 0.1 s)."""

MAX_RATE_HZ = 500.0
"""Per agent, samples arriving faster than this on average (a burst of :data:`RATE_BURST`
allowed) are dropped, Hz: agents send 20 Hz (batches) by default, bridges 30 to 50 Hz."""

RATE_BURST = 200
"""The burst of samples an agent may send at once before the rate limit applies."""

MAX_VIOLATIONS_KEPT = 2000
"""The report lists at most this many violations; the rest are counted (``violation_count``,
``violations_dropped``) and still published and reacted to."""

LANDING_STATES = (wire.STATE_LANDING, wire.STATE_LANDED)
"""States after the end of a map that lands: the autopilot descends straight down from the final
pose.  The tracking rule applies (the agent's error is horizontal there), the thrust rules do
not (a landing vehicle throttles down, a landed one is disarmed)."""

_REL_TOL = 1e-9

_THRUST_REL_TOL = 1e-6
"""Relative tolerance of the 3-D thrust limits: MAVLink relays the normalised thrust as a
float32 (ATTITUDE_TARGET.thrust, about 6e-8 of resolution), so PX4 commanding exactly its floor
MPC_THR_MIN 0.12 reads 2.39999995 N of a 2.4 N limit."""

_NOT_JOINED_STATES = (
    wire.STATE_IDLE,
    wire.STATE_UNSYNCED,
    wire.STATE_MISSED_START,
    wire.STATE_WITHDRAWN,
)
"""States of an agent that does not fly the mission (a stop does not govern it)."""


class MonitorConfigError(ValueError):
    """The checker's inputs (scenario, plan) are malformed; the message names the field."""


LEADER_STREAM_TOL_M = 1e-6
"""How far a streamed leader position may be from the plan's, m (rounding only: a leader
streams the evaluator's own numbers)."""

AGENT_LOST_CHECKS = frozenset({"vanished", "silent"})
"""Checks that mean an agent is lost (the reaction policy's ``on_agent_lost``); every other
check is a violation (``on_violation``)."""


@dataclass(frozen=True)
class Obstacle:
    """One obstacle as the checker sees it."""

    name: str
    """Its name."""
    polygon: Polygon
    """Footprint, m (ENU x, y)."""
    z_range: tuple[float, float] | None
    """(bottom, top), m, in 3-D; None: unbounded in z."""


@dataclass(frozen=True)
class CheckLimits:
    """What the checker enforces (built from a plan document by :meth:`from_plan`)."""

    dim: int
    """Space dimension, 2 or 3."""
    min_separation_m: float
    """Smallest allowed distance between agent centres, m."""
    max_force_N: float | None = None
    """2-D force limit, N."""
    min_thrust_N: float | None = None
    """3-D minimum thrust, N."""
    max_thrust_N: float | None = None
    """3-D maximum thrust, N."""
    tracking_error_m: float = 0.0
    """The plan's tracking budget, m."""
    tracking_slack_m: float = 0.005
    """Checker slack on top of the budget, m."""
    radius_m: float = 0.0
    """Agent radius, m (the disc must clear obstacles and stay inside the domain)."""
    domain: Polygon | None = None
    """The region to stay inside, m; None: unbounded."""
    domain_z: tuple[float, float] | None = None
    """Domain's (bottom, top), m, in 3-D."""
    obstacles: tuple[Obstacle, ...] = ()
    """Obstacles."""
    goal_center: tuple[float, ...] | None = None
    """Goal box centre, m."""
    goal_size: tuple[float, ...] | None = None
    """Goal box edge lengths, m (None: no box to end in)."""
    goal_yaw_rad: float = 0.0
    """Goal box yaw, rad."""
    floor_free_until_s: float | None = None
    """Mission time, s, until which the domain's floor is not a constraint: the end of a
    take-off climb from the ground (vehicles stand on the ground before and during it, as the
    certificate allows); None: the floor always applies."""
    floor_free_after_s: float | None = None
    """Mission time, s, after which the floor is no constraint: the end of a map that lands
    (the autopilot lands from its final pose); None: the floor applies to the end."""
    goal_at_s: float | None = None
    """Mission time, s, at which the fleet is in its goal box: the start of the final descent of
    a map that lands (``"end": "land"``: it ends on the ground below the goal); None: at the
    map's end."""
    judge_from_plan: bool = False
    """Judge every sample's tracking from the plan (the map at the sample's time and the
    agent's reference position, with the checker's ``motion_map`` and ``references``) rather
    than from the error the agent reports: a leaders-mode mission, whose followers' setpoints
    come from the leaders' stream and may be wrong (a lying leader)."""

    @property
    def tracking_limit_m(self) -> float:
        """The tracking error that counts as a violation when exceeded, m."""
        return self.tracking_error_m + self.tracking_slack_m

    @classmethod
    def from_plan(cls, plan: PlanDocument, *, tracking_slack_m: float = 0.005) -> CheckLimits:
        """Limits from a plan document's scenario.

        tracking_slack_m: slack on the tracking budget, m, >= 0.
        Raises :class:`MonitorConfigError` naming the field.
        """
        sc = plan.scenario
        lim = sc.limits
        if lim.min_separation_m is None:
            raise MonitorConfigError("scenario.limits.min_separation_m: missing")

        def poly(points: list[list[float]], what: str) -> Polygon:
            p = Polygon([(q[0], q[1]) for q in points])
            if not p.is_valid or p.area <= 0:
                raise MonitorConfigError(f"{what}: not a valid polygon")
            return p

        def zr(value: list[float] | None) -> tuple[float, float] | None:
            return None if value is None else (value[0], value[1])

        obstacles = tuple(
            Obstacle(ob.name, poly(ob.polygon, f"scenario.obstacles[{k}].polygon"), zr(ob.z_range))
            for k, ob in enumerate(sc.obstacles)
        )
        dom = sc.domain
        goal = sc.goal
        floor_free = None
        if plan.phases and plan.phases[0].name == TAKEOFF_PHASE:
            floor_free = plan.phases[0].t0_s + plan.phases[0].duration_s
        goal_at = None
        if plan.motion_map.end == "land" and plan.phases and plan.phases[-1].name == LAND_PHASE:
            goal_at = plan.phases[-1].t0_s  # the descent below the goal starts there
        floor_after = plan.duration_s if plan.motion_map.end == "land" else None
        return cls(
            dim=sc.dim,
            min_separation_m=lim.min_separation_m,
            max_force_N=lim.max_force_N,
            min_thrust_N=lim.min_thrust_N,
            max_thrust_N=lim.max_thrust_N,
            # leaders mode: the certificate was proven with the followers' budget
            tracking_error_m=(
                lim.tracking_error_m if plan.leaders is None else plan.leaders.follower_budget_m
            ),
            tracking_slack_m=float(tracking_slack_m),
            judge_from_plan=plan.leaders is not None,
            radius_m=sc.agents.radius_m,
            domain=None if dom is None else poly(dom.polygon, "scenario.domain.polygon"),
            domain_z=None if dom is None else zr(dom.z_range),
            obstacles=obstacles,
            goal_center=tuple(goal.center),
            goal_size=None if goal.size is None else tuple(goal.size),
            goal_yaw_rad=0.0 if goal.yaw_deg is None else math.radians(goal.yaw_deg),
            goal_at_s=goal_at,
            floor_free_until_s=floor_free,
            floor_free_after_s=floor_after,
        )


class _AgentView:
    """One agent of the checker's table, read-only (``checker.agents[aid]``)."""

    __slots__ = ("_k", "_tab")

    def __init__(self, table: _AgentTable, k: int) -> None:
        self._tab, self._k = table, k

    @property
    def t(self) -> float:
        """Its newest sample's time, s (-inf: none yet)."""
        return float(self._tab.t[self._k])

    @property
    def pos(self) -> np.ndarray:
        """Its newest position, m, shape (dim,) (NaN: none yet)."""
        return self._tab.pos[self._k].copy()

    @property
    def vel(self) -> np.ndarray:
        """Its newest velocity, m/s, shape (dim,)."""
        return self._tab.vel[self._k].copy()

    @property
    def state(self) -> str:
        """Its newest state."""
        return wire.AGENT_STATES[int(self._tab.state[self._k])]

    @property
    def samples(self) -> int:
        """Samples of it checked."""
        return int(self._tab.samples[self._k])

    @property
    def alive(self) -> bool | None:
        """Whether its liveliness token is present (None: never seen)."""
        v = int(self._tab.alive[self._k])
        return None if v < 0 else bool(v)

    @property
    def lost(self) -> bool:
        """Whether it is lost (vanished or silent past ``lost_after_s``)."""
        return bool(self._tab.lost[self._k])

    @property
    def heard(self) -> float:
        """When its newest admitted sample arrived, s."""
        return float(self._tab.heard[self._k])


class _AgentTable(Mapping[str, _AgentView]):
    """Every agent the checker tracks, as arrays indexed by slot (no object per agent)."""

    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    state: np.ndarray
    samples: np.ndarray
    alive: np.ndarray
    gone_since: np.ndarray
    silent: np.ndarray
    vanished: np.ndarray
    lost: np.ndarray
    at_goal: np.ndarray
    has_at_goal: np.ndarray
    landed: np.ndarray
    has_landed: np.ndarray
    heard: np.ndarray
    level: np.ndarray
    last_rx: np.ndarray
    lags: np.ndarray
    nlags: np.ndarray

    def __init__(self, dim: int, window: int) -> None:
        self.dim, self.window = dim, window
        self.ids: list[str] = []
        self.slot: dict[str, int] = {}
        self.open: dict[Any, np.ndarray] = {}
        """Per rule (``"force"``, ``("obstacle", name)``, ...), whose episode is open."""
        self._cap = 0
        self._grow(64)

    def _grow(self, cap: int) -> None:
        d, w, old = self.dim, self.window, self._cap

        def ext(name: str, shape: tuple[int, ...], fill: Any, dtype: Any = float) -> None:
            new = np.full((cap, *shape), fill, dtype=dtype)
            if old:
                new[:old] = getattr(self, name)
            setattr(self, name, new)

        ext("t", (), -math.inf)
        """Newest sample time, s."""
        ext("pos", (d,), math.nan)
        ext("vel", (d,), 0.0)
        ext("acc", (d,), 0.0)
        """Newest setpoint acceleration, m/s^2 (the map's, which the agent tracks)."""
        ext("state", (), wire.STATE_CODES[wire.STATE_IDLE], np.int8)
        ext("samples", (), 0, np.int64)
        ext("alive", (), -1, np.int8)
        """-1: no token seen, 0: gone, 1: present."""
        ext("gone_since", (), math.nan)
        ext("silent", (), False, bool)
        """A ``silent`` violation is open (reported, no sample since)."""
        ext("vanished", (), False, bool)
        """A ``vanished`` violation is open (token gone, not back)."""
        ext("lost", (), False, bool)
        ext("at_goal", (d,), math.nan)
        """Position, m, of the first sample at or after the limits' ``goal_at_s``."""
        ext("has_at_goal", (), False, bool)
        ext("landed", (d,), math.nan)
        """Position, m, of the first ``landed`` sample."""
        ext("has_landed", (), False, bool)
        ext("heard", (), -math.inf)
        """When its newest admitted sample arrived, s (silence is judged from this)."""
        ext("level", (), math.nan)
        """Rate limiter bucket level (NaN: full, not yet used)."""
        ext("last_rx", (), math.nan)
        ext("lags", (w,), math.nan)
        """Ring of the last clock_window arrival lags, s."""
        ext("nlags", (), 0, np.int64)
        for key, arr in self.open.items():
            grown = np.zeros(cap, dtype=bool)
            grown[:old] = arr
            self.open[key] = grown
        self._cap = cap

    def add(self, agent_id: str) -> int:
        """The slot of agent_id, added (empty) when new."""
        k = self.slot.get(agent_id)
        if k is None:
            k = len(self.ids)
            if k >= self._cap:
                self._grow(2 * self._cap)
            self.ids.append(agent_id)
            self.slot[agent_id] = k
        return k

    def opened(self, key: Any) -> np.ndarray:
        """The open-episode flags of rule key, one per slot (made when first asked)."""
        arr = self.open.get(key)
        if arr is None:
            arr = self.open[key] = np.zeros(self._cap, dtype=bool)
        return arr

    def __getitem__(self, agent_id: str) -> _AgentView:
        return _AgentView(self, self.slot[agent_id])

    def __iter__(self) -> Iterator[str]:
        return iter(list(self.ids))

    def __len__(self) -> int:
        return len(self.ids)

    def __contains__(self, agent_id: object) -> bool:
        return agent_id in self.slot

    @property
    def n(self) -> int:
        """Agents in the table."""
        return len(self.ids)


def _edges(
    slots: np.ndarray, bad: np.ndarray, open_now: np.ndarray, unique: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Episodes of a per-sample rule over samples ordered by (agent, time).

    slots: each sample's agent slot, non-decreasing within each agent's run, shape (n,).
    bad: whether the rule fails at each sample, (n,).
    open_now: per slot, whether the rule's episode was open before the batch (updated in
        place: afterwards, whether it is open after each agent's last sample).
    unique: each slot appears once (then any order).
    Returns (positions of the samples that open an episode, the slots written).
    """
    n = bad.size
    if n == 0:
        return np.empty(0, dtype=np.intp), np.empty(0, dtype=np.intp)
    if unique:  # each agent once (the usual drain): its sample follows the episode's state
        prev = open_now[slots]
        open_now[slots] = bad
        return np.flatnonzero(bad & ~prev), slots
    first = np.ones(n, dtype=bool)
    first[1:] = slots[1:] != slots[:-1]
    prev = np.empty(n, dtype=bool)
    prev[1:] = bad[:-1]
    prev[first] = open_now[slots[first]]
    last = np.ones(n, dtype=bool)
    last[:-1] = first[1:]
    open_now[slots[last]] = bad[last]
    return np.flatnonzero(bad & ~prev), slots[last]


def _runs(slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions of the samples whose agent (slot) has only them in the batch, and of the
    others (in order): the first are judged as arrays, the others one by one."""
    if slots.size == 0:
        return slots, slots
    counts = np.bincount(slots)
    if int(counts.max()) == 1:
        return np.arange(slots.size), np.empty(0, dtype=np.intp)
    once = counts[slots] == 1
    return np.flatnonzero(once), np.flatnonzero(~once)


class _Joined:
    """Several batches' columns joined, only those the checker reads (agent ids, maps and map
    index, state codes, times s, commands N, tracking errors m, positions m, velocities m/s,
    setpoint accelerations m/s^2)."""

    __slots__ = (
        "agent_ids",
        "command_N",
        "map_index",
        "maps",
        "position",
        "setpoint_acceleration",
        "state_codes",
        "t_unix_s",
        "tracking_error_m",
        "velocity",
    )
    agent_ids: tuple[str, ...]
    command_N: np.ndarray
    map_index: np.ndarray
    maps: tuple[tuple[str | None, int | None], ...]
    position: np.ndarray
    setpoint_acceleration: np.ndarray
    state_codes: np.ndarray
    t_unix_s: np.ndarray
    tracking_error_m: np.ndarray
    velocity: np.ndarray

    def __init__(self, **fields: Any) -> None:
        for k, v in fields.items():
            setattr(self, k, v)

    @classmethod
    def of(cls, parts: Sequence[wire.TelemetryColumns]) -> wire.TelemetryColumns | _Joined:
        """The parts joined (one part: itself)."""
        if len(parts) == 1:
            return parts[0]
        ids = tuple(chain.from_iterable(p.agent_ids for p in parts))
        one = parts[0].maps
        maps: tuple[tuple[str | None, int | None], ...]
        if len(one) == 1 and all(p.maps == one for p in parts):
            # every part names the same one map (the usual drain: one mission, one version):
            # every index is 0 (a parsed batch's indices are checked against its maps)
            maps, map_index = one, np.zeros(len(ids), dtype=np.intp)
        else:
            table: dict[tuple[str | None, int | None], int] = {}
            index = []
            for p in parts:
                lut = np.array([table.setdefault(m, len(table)) for m in p.maps], dtype=np.intp)
                index.append(lut[p.map_index])
            maps, map_index = tuple(table), np.concatenate(index)

        def cat(name: str) -> np.ndarray:
            return np.concatenate([getattr(p, name) for p in parts])

        return cls(
            agent_ids=ids,
            maps=maps,
            map_index=map_index,
            state_codes=cat("state_codes"),
            t_unix_s=cat("t_unix_s"),
            command_N=cat("command_N"),
            tracking_error_m=cat("tracking_error_m"),
            position=cat("position"),
            velocity=cat("velocity"),
            setpoint_acceleration=cat("setpoint_acceleration"),
        )


class _Batch:
    """One checked batch in time order (internal working set of :meth:`check_columns`)."""

    def __init__(
        self,
        cols: wire.TelemetryColumns | _Joined,
        idx: np.ndarray,
        sl: np.ndarray,
        tt: np.ndarray,
        pos: np.ndarray,
        codes: np.ndarray,
        perm: np.ndarray,
        tab: _AgentTable,
        unique: bool = False,
    ) -> None:
        self.cols, self.idx, self.sl, self.tt = cols, idx, sl, tt
        """The columns, the samples' positions in them, their slots and times (s)."""
        self.pos, self.codes, self.perm, self.tab = pos, codes, perm, tab
        """Positions (m), state codes, the order by agent then time, the agent table."""
        self.unique = unique
        """Each agent once (perm is then the identity)."""
        self.c = np.empty(0)
        """Commands, N (set by the sample rules)."""
        self.err = np.empty(0)
        """Tracking errors as judged, m."""
        self.on_stop = np.empty(0, dtype=bool)
        """Whether the error is against the stop's setpoint."""


_FLYING_LUT = np.array([s in FLYING_STATES for s in wire.AGENT_STATES], dtype=bool)
"""By state code: whether the state follows the map or its stop."""
_LANDING_LUT = np.array([s in LANDING_STATES for s in wire.AGENT_STATES], dtype=bool)
_NOT_JOINED_CODES = frozenset(wire.STATE_CODES[s] for s in _NOT_JOINED_STATES)
_WAITING_CODE = wire.STATE_CODES[wire.STATE_WAITING]
_LANDED_CODE = wire.STATE_CODES[wire.STATE_LANDED]


@dataclass
class _Worst:
    value: float
    t_unix_s: float | None = None
    agents: tuple[str, ...] = ()


@dataclass
class TelemetryChecker:
    """Checks telemetry batches against :class:`CheckLimits`; keeps the report's figures.

    limits: what to enforce.
    mission_id: only samples of this mission (and idle agents with no mission) are checked;
        None checks everything.
    start_time_unix_s: the mission's t = 0, s since the epoch (for mission-relative times).
    silent_after_s: no sample for this long (s) while connected is a ``silent`` violation.
    lost_after_s: a liveliness token gone (or no sample) this long (s) makes the agent lost.
    stale_after_s: positions older than this (s) leave the separation check.
    clock_latency_s: the latency bound, s: an agent whose last clock_window samples all
        arrived later than this after their stamps has a clock behind the checker's.
    clock_ahead_s: a sample stamped more than this (s) after the checker received it comes
        from a clock ahead of the checker's.
    clock_window: how many of an agent's latest samples the latency bound looks at (>= 1).
    motion_map: the mission's map (needed by :meth:`stop`).
    references: each agent's reference position X_i by agent id, m, each length dim (needed by
        :meth:`stop`; the plan's agents by index, ``a00``, ``a01``, ...).
    on_reaction: called as ``on_reaction(event, violation)`` on the first violation of each
        event, ``"agent_lost"`` (a :data:`AGENT_LOST_CHECKS` check), ``"leader_lost"`` (the same
        of a leader, see :attr:`leaders`) or ``"violation"`` (any other), once per checker:
        the server applies the mission's reaction policy there.  It runs on the checker's
        thread and must return quickly; what it raises is logged.
    """

    limits: CheckLimits
    mission_id: str | None = None
    start_time_unix_s: float | None = None
    silent_after_s: float = 0.5
    lost_after_s: float = 1.0
    stale_after_s: float = 0.25
    clock_latency_s: float = 0.1
    clock_ahead_s: float = 0.05
    clock_window: int = 10
    violations: list[wire.Violation] = field(default_factory=list)
    samples_checked: int = 0
    rejections: list[dict[str, Any]] = field(default_factory=list)
    """The first :data:`MAX_REJECTIONS_KEPT` rejected-map notices (:meth:`note_rejection`)."""
    rejections_dropped: int = 0
    """Notices beyond those, counted but not listed."""
    refused: dict[str, dict[str, Any]] = field(
        default_factory=lambda: {
            kind: {"count": 0, "by_agent": {}} | ({"first": []} if kind == "misaddressed" else {})
            for kind in REFUSED_KINDS
        }
    )
    """Telemetry not checked, by why (:data:`REFUSED_KINDS`): ``misaddressed`` (its body names
    another agent than its key, :meth:`note_misaddressed`; by the key's agent, and ``first``
    lists the first :data:`REFUSED_NAMED` messages), ``unknown_agent`` (a sample, token or
    notice of an agent not in the mission: :attr:`references` names its agents; without them,
    past :data:`MAX_AGENTS_UNLISTED` agents), ``stamp`` (more than :data:`MAX_STAMP_SKEW_S`
    from its receive time), ``rate`` (its agent above :data:`MAX_RATE_HZ`), ``overload`` (the
    Zenoh loop's inbox was full: :meth:`note_overload`, not attributed to agents); each a count
    and, for the first :data:`REFUSED_NAMED` agents, their counts."""
    violations_dropped: int = 0
    """Violations beyond :data:`MAX_VIOLATIONS_KEPT`, counted but not listed."""
    _tracked: set[str] = field(default_factory=set)
    """Without a roster, the agents admitted so far (at most :data:`MAX_AGENTS_UNLISTED`)."""
    outages: list[dict[str, Any]] = field(default_factory=list)
    """The newest :data:`MAX_OUTAGES_KEPT` times the checker's router was unreachable (and,
    after a restart, the server's own gap): ``start_unix_s``, ``end_unix_s`` (None: not over)."""
    outages_dropped: int = 0
    """Older outages left off :attr:`outages`."""
    previous: dict[str, Any] | None = None
    """The report an earlier run of the server stored for this mission (see :meth:`resume`)."""
    motion_map: MotionMap | None = None
    references: dict[str, tuple[float, ...]] | None = None
    stopped: Stop | None = None
    """The stop the mission obeys (see :meth:`stop`), or None."""
    on_reaction: Callable[[str, wire.Violation], None] | None = None
    leaders: frozenset[str] = frozenset()
    """Leaders mode: the leaders' agent ids; one lost is the event ``"leader_lost"`` (the
    reaction policy's ``on_leader_lost``, a pause by default), not ``"agent_lost"``."""
    leader_references: dict[int, tuple[str, tuple[float, ...]]] = field(default_factory=dict)
    """Leaders mode: leader index k -> (its agent id, its reference position m): what
    :meth:`check_leader_state` compares the leaders' stream with."""
    reacted: set[str] = field(default_factory=set)
    """The events :attr:`on_reaction` was called for."""
    _open: dict[tuple[str, tuple[str, ...]], bool] = field(default_factory=dict)
    _min_sep: _Worst = field(default_factory=lambda: _Worst(math.inf))
    _max_cmd: _Worst = field(default_factory=lambda: _Worst(-math.inf))
    _min_cmd: _Worst = field(default_factory=lambda: _Worst(math.inf))
    _max_err: _Worst = field(default_factory=lambda: _Worst(-math.inf))
    _connected: bool = True
    _reconnected_at: float = -math.inf
    speed_bound_mps: float | None = None
    """The speed bound v_max of every agent, m/s, for the separation proof between samples
    (two agents sampled dt apart may have come at most 2 v_max dt closer than seen); None:
    1.25 times the plan's peak speed when the checker has ``motion_map`` and ``references``
    (sampled at 200 instants), else no proof is stated."""
    _max_gap_s: float = 0.0
    _slot_cache: dict[tuple[str, ...], np.ndarray] = field(default_factory=dict)
    _leaders_flagged: set[str] = field(default_factory=set)

    def __post_init__(self) -> None:
        lim = self.limits
        self._tab = _AgentTable(lim.dim, max(1, int(self.clock_window)))
        self._speed_source = "given" if self.speed_bound_mps is not None else None
        if self.speed_bound_mps is None and self.motion_map is not None and self.references:
            self.speed_bound_mps = 1.25 * _peak_speed(self.motion_map, self.references)
            self._speed_source = "plan"
        r = lim.radius_m
        self._domain = None
        self._inner: tuple[float, float, float, float] | None = None
        if lim.domain is not None:
            d = lim.domain.buffer(-r) if r > 0 else lim.domain
            self._domain = d
            shapely.prepare(d)
            self._inner = _inner_box(d)
        self._obstacles = []
        self._boundaries = []
        for ob in lim.obstacles:
            p = ob.polygon.buffer(r) if r > 0 else ob.polygon
            shapely.prepare(p)
            edge = p.boundary  # (a new geometry at each access: kept)
            shapely.prepare(edge)
            self._obstacles.append((ob, p))
            self._boundaries.append(edge)

    @property
    def agents(self) -> Mapping[str, _AgentView]:
        """Every agent the checker tracks, by id (read-only views of its table)."""
        return self._tab

    # -- helpers --------------------------------------------------------------------------

    def _t_mission(self, t: float) -> float | None:
        return None if self.start_time_unix_s is None else t - self.start_time_unix_s

    def _episode(
        self,
        check: str,
        agents: tuple[str, ...],
        active: bool,
        t: float,
        value: float,
        limit: float,
        unit: str,
        message: str | Callable[[], str],
        out: list[wire.Violation],
    ) -> None:
        """An episode keyed in :attr:`_open` (separation pairs): a violation when it opens."""
        key = (check, agents)
        if not active:
            self._open.pop(key, None)
            return
        if self._open.get(key):
            return
        self._open[key] = True
        self._emit(check, agents, t, value, limit, unit, message, out)

    def _emit(
        self,
        check: str,
        agents: tuple[str, ...],
        t: float,
        value: float,
        limit: float,
        unit: str,
        message: str | Callable[[], str],
        out: list[wire.Violation],
    ) -> None:
        """One violation (an episode opened at t, s): kept, returned and reacted to."""
        tm = self._t_mission(t)
        when = f"t = {tm:.3f} s" if tm is not None else f"t = {t:.3f}"
        v = wire.Violation(
            check=check,
            agents=agents,
            t_unix_s=t,
            t_mission_s=tm,
            value=float(value),
            limit=float(limit),
            unit=unit,
            mission_id=self.mission_id,
            message=f"{when}: {message() if callable(message) else message}",
        )
        if len(self.violations) < MAX_VIOLATIONS_KEPT:
            self.violations.append(v)
        else:
            self.violations_dropped += 1
        out.append(v)
        event = "agent_lost" if check in AGENT_LOST_CHECKS else "violation"
        if event == "agent_lost" and self.leaders.intersection(v.agents):
            event = "leader_lost"  # leaders mode: its followers depend on it
        if self.on_reaction is not None and event not in self.reacted:
            self.reacted.add(event)
            try:
                self.on_reaction(event, v)
            except Exception:  # the reaction must never stop the checking
                log.exception("mission %s: the %s reaction failed", self.mission_id, event)

    # -- the leaders' stream (leaders mode) -----------------------------------------------------

    def check_leader_state(self, msg: Any, rx_unix_s: float) -> list[wire.Violation]:
        """Judge one streamed leader state (a :class:`firmware_sim.leader_wire.LeaderStateMessage`
        received at rx_unix_s, s) against the plan: a position more than
        :data:`LEADER_STREAM_TOL_M` from what leader k streams for its time (the map's, or the
        stop's once one is published: a leader that had not heard the stop yet streams the
        map) is a ``leader_stream`` violation, once per leader."""
        out: list[wire.Violation] = []
        m = self.motion_map
        if m is None or self.start_time_unix_s is None:
            return out
        if self.mission_id is not None and msg.mission_id != self.mission_id:
            return out
        known = self.leader_references.get(msg.index)
        aid = known[0] if known is not None else f"leader-{msg.index}"
        if aid in self._leaders_flagged:
            return out
        if known is None:
            off = math.inf
        else:
            from firmware_sim.leader_wire import streamed_setpoint

            ways = [None] if self.stopped is None else [None, self.stopped]
            off = min(
                math.dist(msg.position, streamed_setpoint(m, stop, known[1], msg.t_s)[0])
                for stop in ways
            )
        if not off <= LEADER_STREAM_TOL_M:  # NaN or inf: off too
            self._leaders_flagged.add(aid)
            self._emit(
                "leader_stream",
                (aid,),
                rx_unix_s,
                off,
                LEADER_STREAM_TOL_M,
                "m",
                lambda: (
                    f"leader {msg.index} ({aid}) streamed a position {off:.3g} m off the plan "
                    f"for t = {msg.t_s:.3f} s (its followers follow it)"
                ),
                out,
            )
        return out

    # -- the stop ----------------------------------------------------------------------------

    def stop(self, t_h_s: float) -> Stop:
        """The server published a stop (pause or abort) of the mission's map at mission time
        t_h_s (s since the map's t = 0): from then on, samples at t > t_h are judged against
        the stop's setpoints.  Call it when the stop is published (before t_h); a later stop of
        a stopped map keeps the earlier t_h, as the agents do.

        Returns the stop (:func:`firmware_sim.stop.plan_stop` of the map and t_h).  Raises
        :class:`MonitorConfigError` when the checker was not given ``motion_map``,
        ``references`` and ``start_time_unix_s``, or t_h_s is not finite.
        """
        missing = [
            name
            for name in ("motion_map", "references", "start_time_unix_s")
            if getattr(self, name) is None
        ]
        if missing:
            raise MonitorConfigError(
                f"{', '.join(missing)}: a checker judges a stop only with the mission's map, "
                "its agents' reference positions and its start time; pass them to "
                "TelemetryChecker"
            )
        t_h = float(t_h_s)
        if not math.isfinite(t_h):
            raise MonitorConfigError(f"t_h_s: must be a finite mission time (s), got {t_h_s!r}")
        if self.stopped is not None and self.stopped.t_h_s <= t_h:
            return self.stopped
        assert self.motion_map is not None
        self.stopped = plan_stop(self.motion_map, t_h)
        log.info(
            "mission %s: judging samples after t_h = %.3f s against its stop (%s, at rest at "
            "t = %.3f s)",
            self.mission_id,
            t_h,
            self.stopped.kind,
            self.stopped.t_rest_s,
        )
        return self.stopped

    def check(
        self,
        samples: Sequence[wire.TelemetrySample],
        received_unix_s: Sequence[float] | None = None,
    ) -> list[wire.Violation]:
        """Check one batch of samples (any order, any agents); returns the new violations.

        received_unix_s: when the checker received each sample, s since the epoch (its own
            clock), one per sample; None skips the clock check.
        Samples of another dimension than the limits' are skipped; the rest are checked as
        columns (:meth:`check_columns`).
        """
        dim = self.limits.dim
        if received_unix_s is not None and len(received_unix_s) != len(samples):
            raise ValueError(
                f"received_unix_s: one receive time per sample, got {len(received_unix_s)} "
                f"for {len(samples)} samples"
            )
        keep = [i for i, s in enumerate(samples) if s.dim == dim]
        if not keep:
            return []
        rx = None if received_unix_s is None else [float(received_unix_s[i]) for i in keep]
        if len(keep) != len(samples):
            samples = [samples[i] for i in keep]
        return self.check_columns(wire.TelemetryColumns.from_samples(samples), rx)

    def check_columns(
        self,
        cols: wire.TelemetryColumns,
        received_unix_s: float | Sequence[float] | np.ndarray | None = None,
    ) -> list[wire.Violation]:
        """Check samples given as columns (a parsed batch, or several concatenated); returns
        the new violations.  Every rule is an array expression over the batch; an episode
        opens at a sample whose rule fails after a sample (of the same agent, in time order)
        where it held.

        received_unix_s: when the checker received them, s since the epoch (its own clock):
            one time for all, or one per sample; None skips the clock check.
        """
        n0 = len(cols)
        if n0 == 0 or cols.dim != self.limits.dim:
            return []
        rx = None
        if received_unix_s is not None:
            rx = np.broadcast_to(np.asarray(received_unix_s, dtype=float), (n0,))
        return self._check(cols, self._part_slots(cols), rx)

    def check_batches(
        self,
        parts: Sequence[wire.TelemetryColumns],
        received_unix_s: Sequence[float | np.ndarray] | None = None,
    ) -> list[wire.Violation]:
        """Check several parsed batches at one check instant (the Zenoh loop's drain), as one:
        one separation tree for all.  Returns the new violations.

        received_unix_s: when each batch arrived, s since the epoch (the checker's clock), one
            per batch (a number, or an array of one per sample); None skips the clock check.
        """
        dim = self.limits.dim
        keep = [k for k, p in enumerate(parts) if len(p) and p.dim == dim]
        if not keep:
            return []
        if received_unix_s is not None and len(received_unix_s) != len(parts):
            raise ValueError(
                f"received_unix_s: one receive time per batch, got {len(received_unix_s)} for "
                f"{len(parts)} batches"
            )
        chosen = [parts[k] for k in keep]
        if len(chosen) == 1:
            slots = self._part_slots(chosen[0])
        else:
            slots = np.concatenate([self._part_slots(p) for p in chosen])
        rx = None
        if received_unix_s is not None:
            given = [received_unix_s[k] for k in keep]
            if all(isinstance(r, float | int) for r in given):
                rx = np.repeat(np.array(given, dtype=float), [len(p) for p in chosen])
            else:
                rx = np.concatenate(
                    [
                        np.broadcast_to(np.asarray(r, dtype=float), (len(p),))
                        for r, p in zip(given, chosen, strict=True)
                    ]
                )
        return self._check(_Joined.of(chosen), slots, rx)

    def _part_slots(self, cols: wire.TelemetryColumns) -> np.ndarray:
        """Each sample's agent slot (added when new), or -1 for a sample not checked here: of
        another mission (skipped) or of an agent the checker does not track (refused,
        :meth:`_known`).  A batch whose agents are all known is looked up once per set of ids
        (a process sends the same ids every tick)."""
        mission = self.mission_id
        ok = None
        if mission is not None:
            map_ok = [m is None or m == mission for m, _ in cols.maps]
            if not all(map_ok):
                ok = np.array(map_ok, dtype=bool)[cols.map_index]
        ids = cols.agent_ids
        tab = self._tab
        if ok is None:
            hit = self._slot_cache.get(ids)
            if hit is not None:
                return hit
            slots = np.array([tab.add(a) if self._known(a) else -1 for a in ids], dtype=np.intp)
            if slots.size and slots.min() >= 0:
                if len(self._slot_cache) >= 1024:  # bounded: senders choose the id sets
                    self._slot_cache.clear()
                self._slot_cache[ids] = slots
            return slots
        slots = np.full(len(ids), -1, dtype=np.intp)
        for i in np.flatnonzero(ok).tolist():
            if self._known(ids[i]):
                slots[i] = tab.add(ids[i])
        return slots

    def _check(
        self,
        cols: wire.TelemetryColumns | _Joined,
        slots_all: np.ndarray,
        rx_all: np.ndarray | None,
    ) -> list[wire.Violation]:
        """Check cols (slots_all: each sample's slot or -1, :meth:`_part_slots`; rx_all: each
        sample's receive time, s, or None)."""
        out: list[wire.Violation] = []
        tab = self._tab
        ids = cols.agent_ids
        cand = np.flatnonzero(slots_all >= 0)
        if cand.size == 0:
            return out
        slots = slots_all[cand]
        if cand.size > 1 and int(np.bincount(slots).max()) > 1:
            # several ticks of one agent in this drain (a slow drain, a backlog): check them
            # round by round (each agent's first sample, then its second, ...), so separation
            # is judged at every tick, not only at the drain's newest
            order = np.lexsort((cols.t_unix_s[cand], slots))
            s_sorted = slots[order]
            first = np.ones(order.size, dtype=bool)
            first[1:] = s_sorted[1:] != s_sorted[:-1]
            group_start = np.maximum.accumulate(np.where(first, np.arange(order.size), 0))
            rank = np.empty(order.size, dtype=np.intp)
            rank[order] = np.arange(order.size) - group_start
            for r in range(int(rank.max()) + 1):
                part = np.full_like(slots_all, -1)
                pick = cand[rank == r]
                part[pick] = slots_all[pick]
                out += self._check(cols, part, rx_all)
            return out
        received_unix_s = rx_all
        t = cols.t_unix_s[cand]
        if received_unix_s is None:
            rx = t.copy()
        else:
            rx = received_unix_s[cand]
            skew = np.abs(t - rx) > MAX_STAMP_SKEW_S
            for i in np.flatnonzero(skew).tolist():
                self._refuse("stamp", ids[cand[i]])
            keep = np.flatnonzero(~skew)
            keep = keep[self._rate_ok(slots[keep], rx[keep])]
            cand, slots, t, rx = cand[keep], slots[keep], t[keep], rx[keep]
            if cand.size == 0:
                return out
        np.maximum.at(tab.heard, slots, rx)
        if received_unix_s is not None:
            self._check_clock(slots, t, rx, out)
        # the batch in time order (stable: equal stamps keep their arrival order)
        order = np.argsort(t, kind="stable")
        idx, sl, tt = cand[order], slots[order], t[order]
        n = idx.size
        self.samples_checked += n
        pos = _take_rows(cols.position, idx)
        codes = cols.state_codes[idx]
        t_before = tab.t[sl]
        unique = int(np.bincount(sl).max()) == 1
        self._update_agents(
            sl,
            tt,
            pos,
            _take_rows(cols.velocity, idx),
            _take_rows(cols.setpoint_acceleration, idx),
            codes,
            unique,
        )
        # by agent, then time: the order in which episodes open and close (any order when
        # every agent has one sample here, the usual drain)
        perm = np.arange(n) if unique else np.lexsort((np.arange(n), sl))
        if unique:
            self._note_gaps(sl, tt, t_before)
        else:
            self._note_gaps(sl[perm], tt[perm], t_before[perm])
        events: list[tuple[int, int, str, int]] = []
        ctx = _Batch(cols, idx, sl, tt, pos, codes, perm, tab, unique)
        self._check_samples(ctx, events)
        events.sort(key=lambda e: (e[0], e[1]))
        for _k, _o, rule, i in events:
            self._emit_sample_rule(ctx, rule, i, out)
        self._check_world(ctx, out)
        self._check_separation(float(tt[-1]), out)
        return out

    def _rate_ok(self, slots: np.ndarray, rx: np.ndarray) -> np.ndarray:
        """Which samples (slots, receive times rx s, in arrival order) pass their agent's rate
        limit (a token bucket: :data:`MAX_RATE_HZ`, burst :data:`RATE_BURST`); the others are
        refused (``rate``)."""
        tab = self._tab
        n = slots.size
        ok = np.ones(n, dtype=bool)
        if n == 0:
            return ok
        single, multi = _runs(slots)
        burst = float(RATE_BURST)
        if single.size:
            s, r = slots[single], rx[single]
            level, last = tab.level[s], tab.last_rx[s]
            fresh = np.isnan(level)
            level = np.where(fresh, burst, level)
            last = np.where(fresh, r, last)
            level = np.minimum(burst, level + (r - last) * MAX_RATE_HZ)
            passed = level >= 1.0
            tab.level[s] = np.where(passed, level - 1.0, level)
            tab.last_rx[s] = r
            ok[single] = passed
        for i in multi.tolist():  # an agent with several samples in one drain: in order
            k, r = int(slots[i]), float(rx[i])
            level, last = float(tab.level[k]), float(tab.last_rx[k])
            if math.isnan(level):
                level, last = burst, r
            level = min(burst, level + (r - last) * MAX_RATE_HZ)
            passed = level >= 1.0
            tab.level[k] = level - 1.0 if passed else level
            tab.last_rx[k] = r
            ok[i] = passed
        for i in np.flatnonzero(~ok).tolist():
            self._refuse("rate", tab.ids[int(slots[i])])
        return ok

    def _update_agents(
        self,
        sl: np.ndarray,
        tt: np.ndarray,
        pos: np.ndarray,
        vel: np.ndarray,
        acc: np.ndarray,
        codes: np.ndarray,
        unique: bool,
    ) -> None:
        """Each agent's newest state from samples in time order (slots sl, times tt s,
        positions m, velocities m/s, setpoint accelerations m/s^2, state codes; unique: each
        slot once), as the samples arriving one by one would."""
        tab, lim = self._tab, self.limits
        n = sl.size
        counts: np.ndarray | int
        if unique:
            uniq, last, counts = sl, np.arange(n), 1
        else:
            uniq, first_rev, cnt = np.unique(sl[::-1], return_index=True, return_counts=True)
            last, counts = n - 1 - first_rev, cnt
        newer = tt[last] >= tab.t[uniq]
        if unique and bool(newer.all()):  # the usual drain: every sample is its agent's newest
            tab.t[sl] = tt
            _put_rows(tab.pos, sl, pos)
            _put_rows(tab.vel, sl, vel)
            _put_rows(tab.acc, sl, acc)
            tab.state[sl] = codes
        else:
            u, lp = uniq[newer], last[newer]
            tab.t[u] = tt[lp]
            _put_rows(tab.pos, u, _take_rows(pos, lp))
            _put_rows(tab.vel, u, _take_rows(vel, lp))
            _put_rows(tab.acc, u, _take_rows(acc, lp))
            tab.state[u] = codes[lp]
        tab.samples[uniq] += counts
        tab.lost[uniq] = False
        tab.silent[uniq] = False  # a sample ends a silence
        landed = (codes == _LANDED_CODE) & ~tab.has_landed[sl]
        if landed.any():
            k, first = np.unique(sl[landed], return_index=True)
            tab.landed[k] = pos[np.flatnonzero(landed)[first]]
            tab.has_landed[k] = True
        if lim.goal_at_s is not None and self.start_time_unix_s is not None:
            there = (tt - self.start_time_unix_s >= lim.goal_at_s) & ~tab.has_at_goal[sl]
            if there.any():
                k, first = np.unique(sl[there], return_index=True)
                tab.at_goal[k] = pos[np.flatnonzero(there)[first]]
                tab.has_at_goal[k] = True

    def _note_gaps(self, ss: np.ndarray, ts: np.ndarray, before: np.ndarray) -> None:
        """The largest interval between two consecutive samples of one agent (s, at most
        ``stale_after_s``: a longer silence leaves the separation check), for the report's
        separation bound; ss, ts: slots and times by agent then time, before: each agent's
        newest time before the batch."""
        n = ss.size
        first = np.ones(n, dtype=bool)
        first[1:] = ss[1:] != ss[:-1]
        prev = np.empty(n)
        prev[1:] = ts[:-1]
        prev[first] = before[first]
        gap = ts - prev
        gap = gap[np.isfinite(gap) & (gap > 0) & (gap <= self.stale_after_s)]
        if gap.size:
            self._max_gap_s = max(self._max_gap_s, float(gap.max()))

    def _check_clock(
        self, slots: np.ndarray, t: np.ndarray, rx: np.ndarray, out: list[wire.Violation]
    ) -> None:
        """The ``clock`` rule for samples (slots, stamps t s, receive times rx s, in arrival
        order).

        A clock behind shows as a lag that holds steady over the window (within the latency
        bound); a backlog delivered at once after a partition (a session the router kept through
        a cut sends its queue when the link is back) shows lags that fall by one sample
        interval per sample, and is delivery, not a clock: it is not judged behind."""
        tab = self._tab
        w = tab.window
        lag = rx - t
        n = slots.size
        ahead = lag < -self.clock_ahead_s
        fastest = np.full(n, math.nan)
        rising = np.zeros(n, dtype=bool)
        opened = tab.opened("clock")
        single, multi = _runs(slots)
        if single.size:
            s = slots[single]
            count = tab.nlags[s]
            tab.lags[s, count % w] = lag[single]
            count += 1
            tab.nlags[s] = count
            act = ahead[single]
            # behind needs the window's fastest lag above the bound, and the sample's own lag is
            # in the window: only samples that arrived later than the bound (or NaN) and whose
            # window is full can be behind; the window's min and max are read for those only
            maybe = np.flatnonzero(~(lag[single] <= self.clock_latency_s) & (count >= w))
            if maybe.size:
                ring = tab.lags[s[maybe]]
                fast = ring.min(axis=1)
                steady = ring.max(axis=1) - fast <= self.clock_latency_s
                act[maybe] |= (fast > self.clock_latency_s) & steady
                fastest[single[maybe]] = fast
            rising[single] = act & ~opened[s]
            opened[s] = act
        for i in multi.tolist():
            k = int(slots[i])
            tab.lags[k, tab.nlags[k] % w] = lag[i]
            tab.nlags[k] += 1
            fast = float(tab.lags[k].min())
            steady = float(tab.lags[k].max()) - fast <= self.clock_latency_s
            act = bool(ahead[i]) or (tab.nlags[k] >= w and fast > self.clock_latency_s and steady)
            rising[i] = act and not opened[k]
            opened[k] = act
            fastest[i] = fast
        for i in np.flatnonzero(rising).tolist():
            aid = tab.ids[int(slots[i])]
            if ahead[i]:
                self._emit(
                    "clock",
                    (aid,),
                    float(t[i]),
                    float(lag[i]),
                    -self.clock_ahead_s,
                    "s",
                    f"{aid}'s sample is stamped {-lag[i]:.3f} s after the checker received "
                    f"it (tolerance {self.clock_ahead_s:.3g} s): its clock is ahead",
                    out,
                )
            else:
                self._emit(
                    "clock",
                    (aid,),
                    float(t[i]),
                    float(fastest[i]),
                    self.clock_latency_s,
                    "s",
                    f"{aid}'s last {w} samples all arrived at least {fastest[i]:.3f} s "
                    f"after their stamps (latency bound {self.clock_latency_s:.3g} s): its clock "
                    "is behind",
                    out,
                )

    def knows(self, agent_id: str) -> bool:
        """Whether telemetry on agent_id's key can be taken (:meth:`_known`); a refusal is
        counted as ``unknown_agent``.  The Zenoh loop asks before it parses a message."""
        return self._known(agent_id)

    def note_overload(self, count: int) -> None:
        """Count messages the Zenoh loop dropped unread because its inbox was full."""
        if count > 0:
            r = self.refused["overload"]
            if r["count"] == 0:
                log.warning("the checker's inbox is full: dropping telemetry unread")
            r["count"] += int(count)

    def _known(self, agent_id: str) -> bool:
        """Whether agent_id is one the checker tracks: in the roster (:attr:`references`)
        when it has one; else one of the first :data:`MAX_AGENTS_UNLISTED` agents heard from,
        with a name of at most :data:`MAX_NAME_CHARS` characters.  Otherwise the refusal is
        counted as ``unknown_agent`` and False returned: a flood of invented agents never
        grows what the checker keeps."""
        roster = self.references
        if roster:
            ok = agent_id in roster
        elif agent_id in self._tracked:
            ok = True
        else:
            ok = len(self._tracked) < MAX_AGENTS_UNLISTED and len(agent_id) <= MAX_NAME_CHARS
            if ok:
                self._tracked.add(agent_id)
        if not ok:
            self._refuse("unknown_agent", agent_id)
        return ok

    def _refuse(self, kind: str, agent_id: str) -> dict[str, Any]:
        """Count one refused message of kind (:data:`REFUSED_KINDS`) attributed to agent_id;
        returns the kind's entry in :attr:`refused`."""
        r = self.refused[kind]
        if r["count"] == 0:
            log.warning("refusing telemetry (%s), the first from %s", kind, _short(agent_id))
        r["count"] += 1
        by = r["by_agent"]
        name = _short(agent_id)
        if name in by or len(by) < REFUSED_NAMED:  # bounded under a flood
            by[name] = by.get(name, 0) + 1
        return r

    def _errors_from_plan(
        self,
        b: _Batch,
        tt: np.ndarray,
        codes: np.ndarray,
        judged: np.ndarray,
        err: np.ndarray,
    ) -> None:
        """err[i] (m) := the distance of sample i's position from the plan's setpoint of its
        agent at its mission time, for the judged samples of this mission from t = 0 on whose
        agent has a reference (:attr:`CheckLimits.judge_from_plan`)."""
        from firmware_sim.evaluator import affine_state

        m, refs = self.motion_map, self.references
        assert m is not None and refs is not None and self.start_time_unix_s is not None
        cols = b.cols
        t_m = tt - self.start_time_unix_s
        use = judged & (t_m >= 0.0)
        if self.mission_id is not None:
            mine = np.array([mm == self.mission_id for mm, _ in cols.maps], dtype=bool)
            use &= mine[cols.map_index[b.idx]]
        rows, X = [], []
        for i in np.flatnonzero(use).tolist():
            ref = refs.get(b.tab.ids[int(b.sl[i])])
            if ref is None or len(ref) != self.limits.dim or int(codes[i]) in _NOT_JOINED_CODES:
                continue
            rows.append(i)
            X.append(ref)
        if not rows:
            return
        st = affine_state(m, np.minimum(t_m[rows], m.duration_s))
        sp = np.einsum("kij,kj->ki", st.Q, np.asarray(X, dtype=float)) + st.D
        err[rows] = np.linalg.norm(np.asarray(b.pos[rows], dtype=float) - sp, axis=1)

    def _check_samples(self, b: _Batch, events: list[tuple[int, int, str, int]]) -> None:
        """The per-sample rules (force or thrust, tracking; after a stop, tracking against the
        stop's setpoint) as array expressions; events gets (time rank, rule rank, rule, i) for
        each sample that opens an episode; the report's worst figures are updated."""
        lim = self.limits
        cols, tt, codes = b.cols, b.tt, b.codes
        c = cols.command_N[b.idx]
        err = cols.tracking_error_m[b.idx].copy()
        following = _FLYING_LUT[codes]
        on_stop = np.zeros(tt.size, dtype=bool)
        if self.stopped is not None and self.start_time_unix_s is not None and self.references:
            # after t_h the stop is the plan: judged here from the plan, whatever the agent says
            stop, m = self.stopped, self.motion_map
            assert m is not None
            t_m = tt - self.start_time_unix_s
            later = t_m > stop.t_h_s
            if self.mission_id is not None:
                mine = np.array([mm == self.mission_id for mm, _ in cols.maps], dtype=bool)
                later &= mine[cols.map_index[b.idx]]
            for i in np.flatnonzero(later).tolist():
                X = self.references.get(b.tab.ids[int(b.sl[i])])
                if X is None or len(X) != lim.dim or int(codes[i]) in _NOT_JOINED_CODES:
                    continue
                sp = stop.setpoint(m, float(t_m[i]), X)[0]
                err[i] = math.dist(b.pos[i], sp)
                following[i] = on_stop[i] = True
        if (
            lim.judge_from_plan
            and self.motion_map is not None
            and self.start_time_unix_s is not None
            and self.references
        ):
            self._errors_from_plan(b, tt, codes, following & ~on_stop, err)
        tracked = following | _LANDING_LUT[codes]
        b.c, b.err, b.on_stop = c, err, on_stop
        self._worst(following, c, tt, b, "_max_cmd", np.argmax, lambda new, old: new > old)
        self._worst(following, c, tt, b, "_min_cmd", np.argmin, lambda new, old: new < old)
        self._worst(tracked, err, tt, b, "_max_err", np.argmax, lambda new, old: new > old)
        rules: list[tuple[str, np.ndarray]] = []
        if lim.dim == 2 and lim.max_force_N is not None:
            rules.append(("force", following & (c > lim.max_force_N * (1 + _REL_TOL))))
        if lim.dim == 3 and lim.max_thrust_N is not None:
            rules.append(("thrust_max", following & (c > lim.max_thrust_N * (1 + _THRUST_REL_TOL))))
        if lim.dim == 3 and lim.min_thrust_N is not None:
            # a waiting vehicle holds under its own controller before t = 0, possibly standing
            # disarmed on the ground (0 N): the thrust floor is the map's, not its; during a
            # take-off from the ground the vehicle stands there until the climb lifts it (PX4
            # idles near 0 N at t = 0, its spool-up and take-off ramp): the floor is a limit
            # of flight, the climb's own thrust is the certificate's
            low = following & (codes != _WAITING_CODE)
            low &= c < lim.min_thrust_N * (1 - _THRUST_REL_TOL)
            until = lim.floor_free_until_s
            if until is not None and self.start_time_unix_s is not None:
                low &= ~(tt - self.start_time_unix_s <= until)
            rules.append(("thrust_min", low))
        rules.append(("tracking", tracked & (err > lim.tracking_limit_m)))
        for rank, (rule, bad) in enumerate(rules):
            if b.unique:
                opens, _ = _edges(b.sl, bad, b.tab.opened(rule), unique=True)
            else:
                opens, _ = _edges(b.sl[b.perm], bad[b.perm], b.tab.opened(rule))
                opens = b.perm[opens]
            for i in opens.tolist():
                events.append((i, rank, rule, i))

    def _worst(
        self,
        mask: np.ndarray,
        values: np.ndarray,
        tt: np.ndarray,
        b: _Batch,
        name: str,
        pick: Callable[[np.ndarray], Any],
        better: Callable[[float, float], bool],
    ) -> None:
        """Update the worst figure name from values where mask (the first in time order of
        the batch's most extreme)."""
        f = np.flatnonzero(mask)
        if f.size == 0:
            return
        k = int(f[int(pick(values[f]))])
        v = float(values[k])
        if better(v, getattr(self, name).value):
            setattr(self, name, _Worst(v, float(tt[k]), (b.tab.ids[int(b.sl[k])],)))

    def _emit_sample_rule(self, b: _Batch, rule: str, i: int, out: list[wire.Violation]) -> None:
        """The violation of rule opened at batch sample i (time order)."""
        lim = self.limits
        aid = b.tab.ids[int(b.sl[i])]
        c, err, t = float(b.c[i]), float(b.err[i]), float(b.tt[i])
        if rule == "force":
            self._emit(
                rule,
                (aid,),
                t,
                c,
                lim.max_force_N,  # type: ignore[arg-type]
                "N",
                f"{aid} commands {c:.4g} N, above max_force_N {lim.max_force_N:.4g} N",
                out,
            )
        elif rule == "thrust_max":
            self._emit(
                rule,
                (aid,),
                t,
                c,
                lim.max_thrust_N,  # type: ignore[arg-type]
                "N",
                f"{aid} commands {c:.4g} N of thrust, above max_thrust_N {lim.max_thrust_N:.4g} N",
                out,
            )
        elif rule == "thrust_min":
            self._emit(
                rule,
                (aid,),
                t,
                c,
                lim.min_thrust_N,  # type: ignore[arg-type]
                "N",
                f"{aid} commands {c:.4g} N of thrust, below min_thrust_N {lim.min_thrust_N:.4g} N",
                out,
            )
        else:
            self._emit(
                rule,
                (aid,),
                t,
                err,
                lim.tracking_limit_m,
                "m",
                f"{aid} is {err:.4g} m off its {'stop ' if b.on_stop[i] else ''}setpoint, above "
                f"the budget {lim.tracking_error_m:.4g} m + slack {lim.tracking_slack_m:.4g} m",
                out,
            )

    def _check_world(self, b: _Batch, out: list[wire.Violation]) -> None:
        """Domain and obstacles (shapely, vectorised over the batch; z ranges in 3-D)."""
        lim = self.limits
        pos = b.pos
        x, y = pos[:, 0], pos[:, 1]
        z = pos[:, 2] if lim.dim == 3 else None
        r = lim.radius_m
        ss = b.sl if b.unique else b.sl[b.perm]

        def flag(
            key: Any, bad: np.ndarray, agents: Callable[[str], tuple[str, ...]], text: str
        ) -> None:
            if b.unique:
                opens, _ = _edges(ss, bad, b.tab.opened(key), unique=True)
            else:
                opens, _ = _edges(ss, bad[b.perm], b.tab.opened(key))
                opens = b.perm[opens]
            check = key if isinstance(key, str) else key[0]
            for i in np.sort(opens).tolist():
                aid = b.tab.ids[int(b.sl[i])]
                self._emit(
                    check,
                    agents(aid),
                    float(b.tt[i]),
                    0.0,
                    r,
                    "m",
                    text.format(aid=aid, at=_fmt(pos[i])),
                    out,
                )

        if self._domain is not None:
            inner = self._inner
            if inner is None:
                inside = shapely.contains_xy(self._domain, x, y)
            else:
                # a point strictly inside a box the domain contains is inside the domain: only
                # the others are asked of shapely
                x0, y0, x1, y1 = inner
                inside = (x > x0) & (x < x1) & (y > y0) & (y < y1)
                rest = np.flatnonzero(~inside)
                if rest.size:
                    inside[rest] = shapely.contains_xy(self._domain, x[rest], y[rest])
            if z is not None and lim.domain_z is not None:
                lo, hi = lim.domain_z
                floor_ok = z - r >= lo
                free = (lim.floor_free_until_s, lim.floor_free_after_s)
                if free != (None, None) and self.start_time_unix_s is not None:
                    # on the ground before and during the take-off, and once the autopilot
                    # lands after the map's end: the floor is no constraint then
                    t_m = b.tt - self.start_time_unix_s
                    if lim.floor_free_until_s is not None:
                        floor_ok |= t_m <= lim.floor_free_until_s
                    if lim.floor_free_after_s is not None:
                        floor_ok |= t_m >= lim.floor_free_after_s
                inside &= floor_ok & (z + r <= hi)
            flag(
                "domain",
                ~inside,
                lambda aid: (aid,),
                f"{{aid}} at {{at}} is outside the domain (radius {r:.3g} m)",
            )
        for (ob, p), edge in zip(self._obstacles, self._boundaries, strict=True):
            # only the points within the grown obstacle's bounding box can touch it
            x0, y0, x1, y1 = p.bounds
            near = np.flatnonzero((x >= x0) & (x <= x1) & (y >= y0) & (y <= y1))
            hit = np.zeros(x.size, dtype=bool)
            if near.size:
                xn, yn = x[near], y[near]
                hit[near] = shapely.contains_xy(p, xn, yn) | shapely.intersects_xy(edge, xn, yn)
            if z is not None and ob.z_range is not None:
                lo, hi = ob.z_range
                hit &= (z + r >= lo) & (z - r <= hi)
            name = ob.name
            flag(
                ("obstacle", name),
                hit,
                lambda aid, name=name: (aid, name),  # type: ignore[misc]
                f"{{aid}} at {{at}} touches obstacle {name.replace('{', '{{').replace('}', '}}')} "
                f"(radius {r:.3g} m)",
            )

    def _check_separation(self, t_ref: float, out: list[wire.Violation]) -> None:
        """Separation at t_ref (s, the batch's newest sample time): a cKDTree over every
        agent's newest position not older than ``stale_after_s``, each extrapolated to t_ref
        with its own velocity and setpoint acceleration (once a smallest separation is known,
        only over the agents that a grid of cells puts near each other:
        :func:`_pairs_closer`)."""
        tab = self._tab
        n = tab.n
        live = np.flatnonzero((t_ref - tab.t[:n] <= self.stale_after_s) & ~tab.lost[:n])
        if live.size < 2:
            return
        dt = (t_ref - tab.t[live])[:, None]
        # to second order: with the velocity alone, an agent whose newest sample is one
        # telemetry period (50 ms) old and that accelerates at 7 m/s^2 is placed 9 mm off,
        # enough for a false alarm (a 1,000-agent demo had 20); the map's acceleration, which
        # the agent tracks, leaves the jerk term, under a millimetre
        pts = (
            _take_rows(tab.pos, live)
            + _take_rows(tab.vel, live) * dt
            + 0.5 * _take_rows(tab.acc, live) * dt * dt
        )
        if not float(np.abs(pts).max()) <= _FAR_M:
            # a position beyond 1e150 m, or extrapolated past the float range (the wire refuses
            # non-finite numbers, not huge ones), is nowhere a vehicle can be, and the squares
            # of its distances overflow: it leaves the separation check
            fin = np.abs(pts[:, 0]) <= _FAR_M
            for k in range(1, pts.shape[1]):
                fin &= np.abs(pts[:, k]) <= _FAR_M
            live, pts = live[fin], pts[fin]
            if live.size < 2:
                return
        names = tab.ids
        lim_sep = self.limits.min_separation_m
        best = self._min_sep.value
        if math.isfinite(best):
            # only a pair closer than the smallest separation so far changes the report, and
            # only one closer than the limit is a violation: the pairs within the larger
            close, d = _pairs_closer(pts, max(best, lim_sep))
            if d.size and float(d.min()) < best:
                k = int(np.argmin(d))
                i, j = int(live[close[k, 0]]), int(live[close[k, 1]])
                self._min_sep = _Worst(float(d[k]), t_ref, tuple(sorted((names[i], names[j]))))
            under = d < lim_sep
            close, d = close[under], d[under]
        else:
            tree = cKDTree(pts, leafsize=8, balanced_tree=False, compact_nodes=False)
            dist, nn = tree.query(pts, k=2)
            k = int(np.argmin(dist[:, 1]))
            pair = tuple(sorted((names[int(live[k])], names[int(live[int(nn[k, 1])])])))
            self._min_sep = _Worst(float(dist[k, 1]), t_ref, pair)
            close, d = _pairs_closer(pts, lim_sep)
        now_close: set[tuple[str, ...]] = set()
        for (i, j), dd in zip(close.tolist(), d.tolist(), strict=True):
            a, b = int(live[i]), int(live[j])
            pair = tuple(sorted((names[a], names[b])))
            now_close.add(pair)
            # when: the newer of the pair's two samples, the one that brought them too close
            self._episode(
                "separation",
                pair,
                True,
                max(float(tab.t[a]), float(tab.t[b])),
                dd,
                lim_sep,
                "m",
                f"{pair[0]} and {pair[1]} are {dd:.4g} m apart, below min_separation_m "
                f"{lim_sep:.4g} m",
                out,
            )
        for key in [k for k in self._open if k[0] == "separation" and k[1] not in now_close]:
            self._open.pop(key, None)

    # -- liveliness, silence, rejections ------------------------------------------------------

    def agent_alive(self, agent_id: str, t_unix_s: float) -> None:
        """The agent's liveliness token appeared (or came back) at t_unix_s (s).  The token of
        an agent the checker does not track (:meth:`_known`) is counted as ``unknown_agent``
        and otherwise ignored."""
        tab = self._tab
        k = tab.slot.get(agent_id)
        if k is None:
            if not self._known(agent_id):
                return
            k = tab.add(agent_id)
        tab.alive[k], tab.gone_since[k] = 1, math.nan
        tab.lost[k] = False
        tab.vanished[k] = False

    def agent_gone(self, agent_id: str, t_unix_s: float) -> None:
        """The agent's liveliness token disappeared at t_unix_s (s)."""
        tab = self._tab
        k = tab.slot.get(agent_id)
        if k is not None and tab.alive[k] != 0:
            tab.alive[k], tab.gone_since[k] = 0, t_unix_s

    def set_connected(self, connected: bool, t_unix_s: float) -> None:
        """Whether the checker's own session reaches a router, as seen at t_unix_s (s)."""
        if connected == self._connected:
            return
        self._connected = connected
        if connected:
            self._reconnected_at = t_unix_s
            if self.outages and self.outages[-1]["end_unix_s"] is None:
                self.outages[-1]["end_unix_s"] = t_unix_s
            log.warning("checker reconnected to the router at %.3f", t_unix_s)
        else:
            self.outages.append({"start_unix_s": t_unix_s, "end_unix_s": None})
            if len(self.outages) > MAX_OUTAGES_KEPT:  # a flapping router: keep the newest
                del self.outages[0]
                self.outages_dropped += 1
            log.warning(
                "checker lost its router at %.3f; judging no agent until it is back", t_unix_s
            )

    def check_silence(self, now_unix_s: float) -> list[wire.Violation]:
        """Silent and vanished agents at now_unix_s (s); returns the new violations."""
        out: list[wire.Violation] = []
        if not self._connected:
            return out
        tab = self._tab
        n = tab.n
        alive, gone = tab.alive[:n], tab.gone_since[:n]
        # (also for an agent already lost to silence: a frozen one goes quiet first, and its
        # token follows after its lease)
        since = np.maximum(gone, self._reconnected_at)
        vanished = (alive == 0) & np.isfinite(gone) & ~tab.vanished[:n]
        vanished &= now_unix_s - since >= self.lost_after_s
        for k in np.flatnonzero(vanished).tolist():
            aid, g = tab.ids[k], float(gone[k])
            tab.lost[k] = tab.vanished[k] = True
            self._emit(
                "vanished",
                (aid,),
                g,
                now_unix_s - g,
                self.lost_after_s,
                "s",
                f"{aid} vanished (liveliness token gone) and did not come back within "
                f"{self.lost_after_s:.3g} s",
                out,
            )
        heard = tab.heard[:n]
        judged = ~tab.lost[:n] & np.isfinite(heard) & (alive != 0)
        # from when its own samples last arrived, not from their stamps: a stamp ahead (a
        # hijacker's, or a skewed clock's) must not hold off the silence
        quiet = now_unix_s - np.maximum(heard, self._reconnected_at)
        silent = judged & (quiet >= self.silent_after_s) & ~tab.silent[:n]
        for k in np.flatnonzero(silent).tolist():
            aid, q = tab.ids[k], float(quiet[k])
            tab.silent[k] = True
            self._emit(
                "silent",
                (aid,),
                float(tab.t[k]),
                q,
                self.silent_after_s,
                "s",
                f"{aid} sent no telemetry for {q:.3g} s (limit {self.silent_after_s:.3g} s)",
                out,
            )
        tab.lost[:n] |= judged & (quiet >= self.lost_after_s)
        return out

    def note_misaddressed(self, key_agent: str, body_agent: str, received_unix_s: float) -> None:
        """Record a message refused because its body names body_agent while it arrived on
        key_agent's key (at received_unix_s, s): it is not checked as either agent.  Counted in
        :attr:`refused` (``misaddressed``, by the key's agent), with the first
        :data:`REFUSED_NAMED` messages listed."""
        first = self._refuse("misaddressed", key_agent)["first"]
        if len(first) < REFUSED_NAMED:
            first.append(
                {
                    "key_agent": _short(key_agent),
                    "body_agent": _short(body_agent),
                    "t_unix_s": received_unix_s,
                }
            )

    def note_rejection(self, notice: wire.MapRejected) -> None:
        """Record an agent's rejected-map notice (reported, not a safety violation): the first
        :data:`MAX_REJECTIONS_KEPT` are listed, the rest counted; a notice of an agent the
        checker does not track is refused (``unknown_agent``)."""
        if not self._known(notice.agent_id):
            return
        if len(self.rejections) >= MAX_REJECTIONS_KEPT:
            self.rejections_dropped += 1
            return
        self.rejections.append(
            {
                "agent": notice.agent_id,
                "t_unix_s": notice.t_unix_s,
                "mission_id": None if notice.mission_id is None else _short(notice.mission_id),
                "plan_version": notice.plan_version,
                "reason": _short(notice.reason),
            }
        )

    # -- resuming after a server restart ---------------------------------------------------

    def resume(
        self, previous: dict[str, Any], gap_start_unix_s: float, gap_end_unix_s: float
    ) -> None:
        """Carry on from the report an earlier run stored (the server was restarted).

        Its violations, figures, outages and final positions stay in :meth:`report`, merged
        with what this checker sees; the time nothing was checked, from the stored report's
        last save (gap_start_unix_s, s) to this checker's start (gap_end_unix_s, s), is an
        outage with ``"cause": "server"``.
        """
        self.previous = previous
        gap = {"start_unix_s": gap_start_unix_s, "end_unix_s": gap_end_unix_s, "cause": "server"}
        outages = [*previous.get("outages", []), gap, *self.outages]
        self.outages_dropped += max(0, len(outages) - MAX_OUTAGES_KEPT)
        self.outages = outages[-MAX_OUTAGES_KEPT:]

    def _merged(self, rep: dict[str, Any]) -> dict[str, Any]:
        """rep (this run's figures) merged with :attr:`previous` (an earlier run's), within
        the same bounds as one run's report (violations, notices, refusals; per-agent figures
        only of the agents this checker tracks)."""
        prev = self.previous
        assert prev is not None

        def pick(key: str, better: Callable[[float, float], bool]) -> None:
            name = key.removesuffix("_m").removesuffix("_N")
            old = prev.get(name)
            if not isinstance(old, dict) or old.get("value") is None:
                return
            cur = rep.get(name)
            if cur is None or cur.get("value") is None or better(old["value"], cur["value"]):
                rep[name] = old
                rep[key] = old["value"]

        pick("min_separation_m", lambda a, b: a < b)
        pick("max_tracking_error_m", lambda a, b: a > b)
        for key in ("max_force_N", "max_thrust_N"):
            if key in rep:
                pick(key, lambda a, b: a > b)
        if "min_thrust_N" in rep:
            pick("min_thrust_N", lambda a, b: a < b)

        def kept(items: list[Any], cap: int, key: str) -> list[Any]:
            """items cut to cap, the rest added to rep[key]."""
            rep[key] = int(rep.get(key, 0)) + max(0, len(items) - cap)
            return items[:cap]

        rep["violations_dropped"] += int(prev.get("violations_dropped", 0))
        rep["violations"] = kept(
            [*prev.get("violations", []), *rep["violations"]],
            MAX_VIOLATIONS_KEPT,
            "violations_dropped",
        )
        rep["violation_count"] = len(rep["violations"]) + rep["violations_dropped"]
        rep["samples_checked"] += int(prev.get("samples_checked", 0))
        rep["map_rejections_dropped"] += int(prev.get("map_rejections_dropped", 0))
        rep["map_rejections"] = kept(
            [*prev.get("map_rejections", []), *rep["map_rejections"]],
            MAX_REJECTIONS_KEPT,
            "map_rejections_dropped",
        )
        # the outages (an earlier run's and the gap, see resume) are this checker's already
        rep["outages_dropped"] += int(prev.get("outages_dropped", 0))
        for kind, old in (prev.get("refused") or {}).items():
            cur = rep["refused"].get(kind)
            if cur is None or not isinstance(old, dict):
                continue
            cur["count"] += int(old.get("count", 0))
            by = dict(cur["by_agent"])
            for name, n in dict(old.get("by_agent") or {}).items():
                if name in by or len(by) < REFUSED_NAMED:
                    by[name] = by.get(name, 0) + int(n)
            cur["by_agent"] = dict(sorted(by.items()))
            if "first" in cur:
                cur["first"] = [*old.get("first", []), *cur["first"]][:REFUSED_NAMED]
        old_mis = prev.get("misaddressed")  # a report stored before it joined refused
        if isinstance(old_mis, dict):
            rep["refused"]["misaddressed"]["count"] += int(old_mis.get("count", 0))

        def ours(d: dict[str, Any]) -> dict[str, Any]:
            """d's entries of agents this checker may track (a stored report from before the
            report was bounded may name a flood's agents)."""
            roster = self.references
            if roster:
                return {k: v for k, v in d.items() if k in roster}
            return dict(list(d.items())[:MAX_AGENTS_UNLISTED])

        final = ours(dict(prev.get("final_positions", {}))) | rep["final_positions"]
        rep["final_positions"] = final
        at_goal = ours(dict(prev.get("goal_positions", prev.get("final_positions", {}))))
        at_goal |= rep["goal_positions"]
        rep["goal_positions"] = at_goal
        old_ids = ours(dict.fromkeys(prev.get("agent_ids", [])))
        rep["agent_ids"] = sorted(set(old_ids) | set(rep["agent_ids"]))
        rep["agents_seen"] = len(rep["agent_ids"])
        # an agent lost before the restart stays lost unless it was seen again since
        seen_now = set(self._seen())
        lost_before = set(ours(dict.fromkeys(prev.get("lost_agents", [])))) - seen_now
        rep["lost_agents"] = sorted(lost_before | set(rep["lost_agents"]))
        goal = {aid: self.in_goal(p) for aid, p in at_goal.items()}
        rep["agents_in_goal"] = sorted(a for a, g in goal.items() if g)
        rep["agents_not_in_goal"] = sorted(a for a, g in goal.items() if g is False)
        rep["server_restarts"] = int(prev.get("server_restarts", 0)) + 1
        return rep

    # -- the report -----------------------------------------------------------------------

    def _seen(self) -> list[str]:
        """The ids of the agents with a checked sample, sorted."""
        tab = self._tab
        return sorted(tab.ids[k] for k in np.flatnonzero(tab.samples[: tab.n] > 0).tolist())

    def in_goal(self, position: Sequence[float]) -> bool | None:
        """Whether a position (m) lies in the goal box, grown by the tracking limit (an agent
        on the box's edge in the plan may end a tracking error outside it); None when the goal
        has no size."""
        inside = self._in_goal_rows(np.asarray(position, dtype=float).reshape(1, -1))
        return None if inside is None else bool(inside[0])

    def _in_goal_rows(self, positions: np.ndarray) -> np.ndarray | None:
        """:meth:`in_goal` of each row of positions (m, shape (N, dim)): bools, shape (N,); None
        when the goal has no size.  (A NaN position is not in the goal.)"""
        lim = self.limits
        if lim.goal_center is None or lim.goal_size is None:
            return None
        d = positions - np.asarray(lim.goal_center, dtype=float)
        c, s = math.cos(lim.goal_yaw_rad), math.sin(lim.goal_yaw_rad)
        local = d.copy()
        local[:, 0], local[:, 1] = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        half = np.asarray(lim.goal_size, dtype=float) / 2 + lim.tracking_limit_m
        return np.all(np.abs(local) <= half, axis=1)

    def _goal_rows(self, slots: np.ndarray) -> np.ndarray:
        """Where the agents at slots (table rows, shape (N,)) are judged against the goal box:
        each one's position when a landing map's descent began (if it got that far), else its
        last position, m, shape (N, dim)."""
        tab = self._tab
        return np.where(tab.has_at_goal[slots][:, None], tab.at_goal[slots], tab.pos[slots])

    def _in_takeoff(self, t_unix_s: float) -> bool:
        """Whether t_unix_s (s) is within the map's take-off climb from the ground."""
        until = self.limits.floor_free_until_s
        t_m = self._t_mission(t_unix_s)
        return until is not None and t_m is not None and t_m <= until

    def all_landed(self) -> bool:
        """Whether every agent seen has sent a ``landed`` sample (False before any is seen)."""
        tab = self._tab
        seen = tab.samples[: tab.n] > 0
        return bool(seen.any()) and bool(tab.has_landed[: tab.n][seen].all())

    def separation_bound(self) -> dict[str, Any]:
        """The separation proof between samples: with the speed bound v_max (m/s) and the
        largest interval dt (s) between two consecutive samples of one agent, two agents may
        have come at most 2 v_max dt (m) closer than the checker saw between its check
        instants; ``min_separation_proven_m`` is the smallest separation seen less that."""
        v, dt = self.speed_bound_mps, self._max_gap_s
        margin = None if v is None else 2.0 * v * dt
        seen = self._min_sep.value
        proven = None if margin is None or not math.isfinite(seen) else seen - margin
        return {
            "v_max_mps": v,
            "v_max_source": self._speed_source,
            "dt_s": dt,
            "margin_m": margin,
            "min_separation_proven_m": proven,
            "proven": None if proven is None else bool(proven >= self.limits.min_separation_m),
        }

    def report(self) -> dict[str, Any]:
        """The final JSON report (module doc)."""
        lim = self.limits
        tab = self._tab
        seen = self._seen()
        # per agent, by table row: one array expression each (a 10,000-agent report so far,
        # stored every second from the checking loop, took 0.17 s agent by agent)
        rows = np.fromiter((tab.slot[a] for a in seen), np.intp, len(seen))
        final = dict(zip(seen, tab.pos[rows].tolist(), strict=True))
        judged = self._goal_rows(rows)
        goal_at = dict(zip(seen, judged.tolist(), strict=True))
        inside = self._in_goal_rows(judged)
        goal: dict[str, bool | None] = (
            dict.fromkeys(seen, None)
            if inside is None
            else dict(zip(seen, inside.tolist(), strict=True))
        )
        states = wire.AGENT_STATES

        def worst(w: _Worst) -> dict[str, Any]:
            ok = math.isfinite(w.value)
            return {
                "value": w.value if ok else None,
                "t_unix_s": w.t_unix_s,
                "t_mission_s": None if w.t_unix_s is None else self._t_mission(w.t_unix_s),
                "agents": list(w.agents),
            }

        rep: dict[str, Any] = {
            "mission_id": self.mission_id,
            "start_time_unix_s": self.start_time_unix_s,
            "agents_seen": len(seen),
            "agent_ids": seen,
            "samples_checked": self.samples_checked,
            "min_separation_m": worst(self._min_sep)["value"],
            "min_separation": worst(self._min_sep),
            "max_tracking_error_m": worst(self._max_err)["value"],
            "max_tracking_error": worst(self._max_err),
            "limits": {
                "min_separation_m": lim.min_separation_m,
                "tracking_budget_m": lim.tracking_error_m,
                "tracking_slack_m": lim.tracking_slack_m,
                "clock_latency_s": self.clock_latency_s,
            },
            "violations": [v.to_dict() for v in self.violations],
            "violation_count": len(self.violations) + self.violations_dropped,
            "violations_dropped": self.violations_dropped,
            "refused": {
                k: {"count": v["count"], "by_agent": dict(sorted(v["by_agent"].items()))}
                | ({"first": list(v["first"])} if "first" in v else {})
                for k, v in self.refused.items()
            },
            "lost_agents": sorted(tab.ids[k] for k in np.flatnonzero(tab.lost[: tab.n]).tolist()),
            "map_rejections": list(self.rejections),
            "map_rejections_dropped": self.rejections_dropped,
            "outages": [dict(o) for o in self.outages],
            "outages_dropped": self.outages_dropped,
            "final_positions": final,
            "goal_positions": goal_at,
            "agents_in_goal": sorted(a for a, g in goal.items() if g),
            "agents_not_in_goal": sorted(a for a, g in goal.items() if g is False),
            "final_states": dict(
                zip(seen, [states[c] for c in tab.state[rows].tolist()], strict=True)
            ),
            "landed": {
                aid: tab.landed[k].tolist()
                for aid, k in zip(seen, rows.tolist(), strict=True)
                if tab.has_landed[k]
            },
            "separation_bound": self.separation_bound(),
        }
        if lim.dim == 2:
            rep["max_force_N"] = worst(self._max_cmd)["value"]
            rep["max_force"] = worst(self._max_cmd)
            rep["limits"]["max_force_N"] = lim.max_force_N
        else:
            rep["max_thrust_N"] = worst(self._max_cmd)["value"]
            rep["max_thrust"] = worst(self._max_cmd)
            rep["min_thrust_N"] = worst(self._min_cmd)["value"]
            rep["min_thrust"] = worst(self._min_cmd)
            rep["limits"]["min_thrust_N"] = lim.min_thrust_N
            rep["limits"]["max_thrust_N"] = lim.max_thrust_N
        if self.previous is not None:
            rep = self._merged(rep)
        return rep


def _take_rows(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``a[idx]`` for the rows of a (shape (n, dim)): numpy's ``take``, about 10 times as fast
    as fancy indexing of rows of 2 or 3 numbers."""
    return np.take(a, idx, axis=0)


def _put_rows(a: np.ndarray, idx: np.ndarray, rows: np.ndarray) -> None:
    """``a[idx] = rows`` for the rows of a C-contiguous a (shape (n, dim)), each row written as
    one item (5 times as fast as fancy assignment in 2-D); idx distinct (else the last wins)."""
    if a.ndim != 2 or not a.flags.c_contiguous:
        a[idx] = rows
        return
    item = np.dtype((np.void, a.itemsize * a.shape[1]))
    src = np.ascontiguousarray(rows, dtype=a.dtype)
    a.view(item)[:, 0][idx] = src.view(item)[:, 0]


def _inner_box(domain: Polygon) -> tuple[float, float, float, float] | None:
    """An axis-aligned box (x0, y0, x1, y1), m, that the domain contains (GEOS's exact
    predicate): its bounding box, else that box shrunk towards a point inside the domain, by
    up to 8 steps; None when none is found (the domain test then asks shapely of every point).
    """
    if domain.is_empty:  # (a domain narrower than the agents: every point is outside)
        return None
    x0, y0, x1, y1 = domain.bounds
    cx, cy = domain.representative_point().coords[0]
    for f in (1.0, 0.9, 0.75, 0.6, 0.45, 0.3, 0.2, 0.1):
        b = (cx + (x0 - cx) * f, cy + (y0 - cy) * f, cx + (x1 - cx) * f, cy + (y1 - cy) * f)
        if b[0] < b[2] and b[1] < b[3] and domain.contains(shapely.box(*b)):
            return b
    return None


_FAR_M = 1e150
"""A position (m, ENU) with a coordinate beyond this leaves the separation check: no vehicle is
there, and the squares of its distances would overflow."""

_GRID_MARGIN = 1e-6
"""Relative margin of the separation grid's cell edge over the search radius: a cell of edge
r (1 + 1e-6) keeps two points within r in the same or adjacent cells whatever the rounding of
their cell coordinates (about 1e-16 relative, 1e-9 of a cell at 10^7 cells an axis)."""

_GRID_FROM = 2048
"""The grid serves from this many points on; below, a cKDTree over all is as fast (1,024
points of the benchmark's formation: 0.42 ms by the tree, 0.50 by the grid, whose 40-odd numpy
calls cost 0.3 ms whatever the size; 10,000: 3.2 against 1.0 ms)."""

_GRID_CELLS_PER_POINT = 4
"""The separation grid has at most this many cells a point (at least 4,096): its edge grows
past the radius for a sparse fleet (still sound: a larger cell only proves less)."""


def _half_stencil(dim: int) -> list[tuple[int, ...]]:
    """The neighbour offsets of a grid cell, one of each opposite pair ((1, 0), (0, 1),
    (1, 1), (1, -1) in 2-D; 13 in 3-D)."""
    offs = []
    for o in np.ndindex(*(3,) * dim):
        off = tuple(int(v) - 1 for v in o)
        nz = [v for v in off if v]
        if nz and nz[0] > 0:
            offs.append(off)
    return offs


_STENCILS = {d: _half_stencil(d) for d in (1, 2, 3)}


def _norms(dx: np.ndarray) -> np.ndarray:
    """The length of each row of dx (m, shape (m, dim)), shape (m,): the one formula of the
    separation rule, so that every path computes a distance alike (column by column: numpy's
    ``sum(axis=1)`` over 2 or 3 columns costs 40 times as much)."""
    s = dx[:, 0] * dx[:, 0]
    for k in range(1, dx.shape[1]):
        s += dx[:, k] * dx[:, k]
    return np.sqrt(s)


def _distances(pts: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """The distance of each pair (i, j) of pts, m, shape (pairs,)."""
    return _gap(_columns(pts), pairs[:, 0], pairs[:, 1])


def _columns(pts: np.ndarray) -> list[np.ndarray]:
    """The coordinates of pts (shape (n, dim)) as dim contiguous arrays (n,): a gather from a
    column is several times cheaper than one of rows of 2 or 3."""
    return [np.ascontiguousarray(pts[:, k]) for k in range(pts.shape[1])]


def _gap(cols: list[np.ndarray], a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The distance between points a and b (index arrays) of the columns cols, m: the same
    operations, in the same order, as :func:`_norms` of their difference."""
    dx = cols[0][a] - cols[0][b]
    s = dx * dx
    for c in cols[1:]:
        dx = c[a] - c[b]
        s += dx * dx
    return np.sqrt(s)


def _canonical(pairs: np.ndarray, d: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """pairs (any order, either way round) as (i < j) in lexicographic order, with their
    distances d along; n: how many points (i, j < n)."""
    if pairs.shape[0] == 0:
        return np.empty((0, 2), dtype=np.intp), np.empty(0)
    lo, hi = np.minimum(pairs[:, 0], pairs[:, 1]), np.maximum(pairs[:, 0], pairs[:, 1])
    order = np.argsort(lo.astype(np.int64) * n + hi)
    return np.stack((lo[order], hi[order]), axis=1), d[order]


def _tree_closer(pts: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_pairs_closer` by a cKDTree over all the points."""
    tree = cKDTree(pts, leafsize=8, balanced_tree=False, compact_nodes=False)
    cand = tree.query_pairs(r=r * (1.0 + 1e-9), output_type="ndarray").astype(np.intp)
    d = _distances(pts, cand)
    under = d < r
    return _canonical(cand[under], d[under], pts.shape[0])


def _pairs_closer(
    pts: np.ndarray, r: float, grid_from: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Every pair (i < j) of points pts (m, shape (n, dim)) closer than r (m) by
    :func:`_distances`, shape (pairs, 2) in lexicographic order, and their distances (m).

    By a grid of cells of edge h >= r (1 + :data:`_GRID_MARGIN`): two points within r lie in
    the same cell or in adjacent ones (their cell coordinates differ by at most 1 on every
    axis).  Each cell keeps one of its points; the pairs of kept points are read from
    neighbouring cells (half of the 3^dim - 1 offsets: each pair once); a point not kept (its
    cell holds several) is paired with the kept point of its own and of every neighbouring
    cell, and with the other points not kept by a cKDTree over them.  Non-finite points, fewer
    than grid_from (default :data:`_GRID_FROM`), a grid above :data:`_GRID_CELLS_PER_POINT`
    cells a point even with larger cells, or more than a quarter of the points not kept, take a
    cKDTree over all points.
    """
    n, dim = pts.shape
    if n < 2:
        return np.empty((0, 2), dtype=np.intp), np.empty(0)
    cols = _columns(pts)  # (min and max by column: see _norms)
    lo = np.array([float(c.min()) for c in cols])
    hi = np.array([float(c.max()) for c in cols])
    small = n < (_GRID_FROM if grid_from is None else max(2, grid_from))
    if small or not r > 0 or not math.isfinite(float(lo.sum() + hi.sum())) or dim > 3:
        return _tree_closer(pts, r)
    ext = hi - lo
    cap = max(4096, _GRID_CELLS_PER_POINT * n)
    h = r * (1.0 + _GRID_MARGIN)
    for _ in range(8):  # a sparse fleet: grow the cell until the grid fits the cap
        shape = np.floor(ext / h) + 3  # + an empty padding cell each side (float: no overflow)
        cells_f = float(np.prod(shape))
        if cells_f <= cap:
            break
        h *= (cells_f / cap) ** (1.0 / dim) * 1.01
    else:
        return _tree_closer(pts, r)
    shp = tuple(int(v) for v in shape)
    strides = np.cumprod((1, *shp[:0:-1]))[::-1]  # C order: the last axis varies fastest
    # each point's cell, 1 .. shape - 2 on each axis (a neighbour is in the grid), as one index
    key = ((cols[0] - lo[0]) / h).astype(np.intp) + 1
    for k in range(1, dim):
        key *= shp[k]
        key += ((cols[k] - lo[k]) / h).astype(np.intp) + 1
    everyone = np.arange(n)
    kept = np.full(math.prod(shp), -1, dtype=np.intp)
    kept[key] = everyone  # one point a cell (the last written)
    is_kept = kept[key] == everyone
    extra = np.flatnonzero(~is_kept)
    if extra.size > n // 4:
        return _tree_closer(pts, r)
    src = everyone if extra.size == 0 else np.flatnonzero(is_kept)
    src_key = key[src]
    offsets = [int(np.array(o) @ strides) for o in _STENCILS[dim]]
    found_i, found_j, found_d = [], [], []

    def near(i: np.ndarray, k: np.ndarray, off: int) -> None:
        """Points i (cells k) with the kept point of the cell off away, if closer than r."""
        nb = kept[k + off]
        have = np.flatnonzero(nb >= 0)
        if have.size:
            a, b = i[have], nb[have]
            d = _gap(cols, a, b)
            under = np.flatnonzero(d < r)
            if under.size:
                found_i.append(a[under])
                found_j.append(b[under])
                found_d.append(d[under])

    for off in offsets:  # kept with kept, each neighbouring pair once
        near(src, src_key, off)
    if extra.size:
        ek = key[extra]
        for off in (0, *offsets, *(-o for o in offsets)):  # an extra with every kept neighbour
            near(extra, ek, off)
        if extra.size >= 2:
            pe, de = _tree_closer(pts[extra], r)
            if pe.size:
                found_i.append(extra[pe[:, 0]])
                found_j.append(extra[pe[:, 1]])
                found_d.append(de)
    if not found_d:
        return np.empty((0, 2), dtype=np.intp), np.empty(0)
    pairs = np.stack((np.concatenate(found_i), np.concatenate(found_j)), axis=1)
    return _canonical(pairs, np.concatenate(found_d), n)


def _peak_speed(m: MotionMap, references: dict[str, tuple[float, ...]]) -> float:
    """The largest speed of the map's setpoints over the references (m/s), sampled at 200
    instants over the map."""
    from firmware_sim.evaluator import affine_state

    X = np.array(list(references.values()), dtype=float)
    if X.ndim != 2 or X.shape[1] != m.dim or not m.phases:
        return 0.0
    end = m.phases[-1].t0_s + m.phases[-1].duration_s
    st = affine_state(m, np.linspace(0.0, end, 200))
    _, v, _ = st.apply(X)
    return float(np.sqrt((np.asarray(v) ** 2).sum(axis=-1)).max(initial=0.0))


def _short(name: str) -> str:
    """name cut to :data:`MAX_NAME_CHARS` characters (a hostile one may be megabytes)."""
    return name if len(name) <= MAX_NAME_CHARS else name[: MAX_NAME_CHARS - 3] + "..."


def _fmt(p: Iterable[float]) -> str:
    return "(" + ", ".join(f"{v:.3f}" for v in p) + ")"


def summary_text(report: dict[str, Any]) -> str:
    """A few lines for people: the report's headline figures."""
    lines = [
        f"agents seen      {report['agents_seen']}",
        f"samples checked  {report['samples_checked']}",
    ]
    sep = report.get("min_separation") or {}
    if report.get("min_separation_m") is not None:
        tm = sep.get("t_mission_s")
        lines.append(
            f"min separation   {report['min_separation_m']:.4f} m"
            + (f" at t = {tm:.2f} s" if tm is not None else "")
            + (f" ({' / '.join(sep.get('agents', []))})" if sep.get("agents") else "")
            + f"  (limit {report['limits']['min_separation_m']:g} m)"
        )
    if "max_force_N" in report and report["max_force_N"] is not None:
        lines.append(
            f"max force        {report['max_force_N']:.4f} N  "
            f"(limit {report['limits'].get('max_force_N')} N)"
        )
    if report.get("max_thrust_N") is not None:
        lines.append(
            f"thrust           {report['min_thrust_N']:.4f} .. {report['max_thrust_N']:.4f} N  "
            f"(limits {report['limits'].get('min_thrust_N')} .. "
            f"{report['limits'].get('max_thrust_N')} N)"
        )
    if report.get("max_tracking_error_m") is not None:
        lines.append(f"max tracking err {report['max_tracking_error_m'] * 1000:.2f} mm")
    lines.append(
        f"in goal box      {len(report.get('agents_in_goal', []))} of {report['agents_seen']}"
    )
    lines.append(f"lost agents      {', '.join(report['lost_agents']) or 'none'}")
    if report.get("map_rejections"):
        n = len(report["map_rejections"]) + int(report.get("map_rejections_dropped", 0))
        lines.append(f"maps rejected    {n} notices")
    refused = {k: v.get("count", 0) for k, v in (report.get("refused") or {}).items()}
    if any(refused.values()):
        lines.append(
            f"refused          {sum(refused.values())} messages ("
            + ", ".join(f"{k} {n}" for k, n in refused.items() if n)
            + ")"
        )
    listed = len(report["violations"])
    count = int(report.get("violation_count", listed))
    lines.append(f"violations       {count}" + (f" ({listed} listed)" if count != listed else ""))
    for v in report["violations"][:20]:
        lines.append(f"  {v['check']:<10} {','.join(v['agents'])}: {v['message']}")
    return "\n".join(lines)


# -- readiness before a start ----------------------------------------------------------------

HOLDING_STATES = (
    wire.STATE_IDLE,
    wire.STATE_WAITING,
    wire.STATE_AT_GOAL,
    wire.STATE_WITHDRAWN,
    wire.STATE_EXPIRED,
    wire.STATE_PAUSED,
    wire.STATE_STOPPED,
)
"""States in which an agent holds where it is and takes a new map (a start may include it)."""

_BUSY_STATES = (wire.STATE_WAITING, wire.STATE_FLYING, wire.STATE_STOPPING)
"""States in which an agent is engaged in the mission it names."""


@dataclass(frozen=True)
class AgentNotReady:
    """One agent a start cannot count on, and why."""

    agent_id: str
    """The agent's id."""
    problem: str
    """``missing`` (no token, no telemetry), ``silent`` (token but no fresh telemetry),
    ``other_mission``, ``not_holding`` (flying, unsynced, missed_start, ...), ``out_of_place``."""
    message: str
    """The same, for people."""
    distance_m: float | None = None
    """Distance from its position to its setpoint at t = 0, m (``out_of_place``)."""
    budget_m: float | None = None
    """The tracking budget it must be within, m (``out_of_place``)."""

    def to_dict(self) -> dict[str, Any]:
        """JSON form (``AgentNotReadyOut``)."""
        return {
            "agent_id": self.agent_id,
            "problem": self.problem,
            "message": self.message,
            "distance_m": self.distance_m,
            "budget_m": self.budget_m,
        }


def readiness_problems(
    agent_ids: Sequence[str],
    setpoints_m: np.ndarray,
    latest: dict[str, tuple[wire.TelemetrySample, float]],
    alive: set[str],
    *,
    mission_id: str,
    now_unix_s: float,
    budget_m: float,
    fresh_s: float,
) -> list[AgentNotReady]:
    """Every agent of a mission that a start now could not count on (empty: all ready).

    An agent is ready when its telemetry is fresh, it holds (idle, waiting, at_goal,
    withdrawn or expired: it takes a new map), it is not waiting for or flying another
    mission, and its position is within budget_m of its setpoint at t = 0.

    agent_ids: the mission's agents by plan index, length N.
    setpoints_m: each agent's setpoint at the map's t = 0, m, shape (N, dim).
    latest: each agent's newest sample and when it was received (s, the checker's clock).
    alive: the agents whose liveliness token is present.
    mission_id: the mission to start.
    now_unix_s: now, s since the epoch.
    budget_m: the tracking budget an agent must be within, m.
    fresh_s: telemetry older than this (s) does not count.
    """
    out: list[AgentNotReady] = []
    for aid, sp in zip(agent_ids, np.asarray(setpoints_m, dtype=float), strict=True):
        got = latest.get(aid)
        age = None if got is None else now_unix_s - got[1]
        if got is None or age is None or age > fresh_s:
            if aid in alive:
                quiet = "no telemetry" if age is None else f"no telemetry for {age:.3g} s"
                out.append(
                    AgentNotReady(
                        aid, "silent", f"{aid} is alive but sent {quiet} (limit {fresh_s:.3g} s)"
                    )
                )
            else:
                out.append(
                    AgentNotReady(
                        aid,
                        "missing",
                        f"{aid} is missing (no liveliness token, no fresh telemetry)",
                    )
                )
            continue
        s = got[0]
        if s.mission_id not in (None, mission_id) and s.state in _BUSY_STATES:
            out.append(
                AgentNotReady(aid, "other_mission", f"{aid} is {s.state} on mission {s.mission_id}")
            )
            continue
        if s.state not in HOLDING_STATES:
            out.append(
                AgentNotReady(
                    aid,
                    "not_holding",
                    f"{aid} is {s.state}, not holding for a start (needs one of "
                    f"{', '.join(HOLDING_STATES)})",
                )
            )
            continue
        d = float(np.linalg.norm(np.asarray(s.position, dtype=float) - sp))
        if not d <= budget_m:
            out.append(
                AgentNotReady(
                    aid,
                    "out_of_place",
                    f"{aid} is out of place by {d:.4g} m against a budget of {budget_m:.4g} m "
                    f"(at {_fmt(s.position)}, its setpoint at t = 0 is {_fmt(sp)})",
                    distance_m=d,
                    budget_m=budget_m,
                )
            )
    return out
