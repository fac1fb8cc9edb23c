"""Figures of a plan, like the paper's, and of a flight over its plan (matplotlib, headless).

Only the commands that write figures import this module, lazily: ``fleet plot`` and
``fleet demo --out``; no computing module does.  It uses matplotlib's object API with the Agg
canvas (no pyplot, no display, no global backend switch).

:func:`write_plan_figures` writes, for a plan document (``fleet plan``'s output):

- ``route.png``: the route of the box's centre with the domain, obstacles, start and goal boxes
  and the box at every phase boundary (the paper's figures 3 and 5); 3-D: top view plus the
  altitude of the box against time;
- ``swarm.png``: the agents and their box at chosen times (figures 6 and 7);
- ``eigenvalues.png``: the singular values of Q(t) (figure 8; Q = R U, so they are U's
  eigenvalues);
- ``force.png`` (2-D) or ``thrust.png`` (3-D): |m a| (2-D) or |m (a + g e_z)| (3-D) against time
  for each phase's binding agent and chosen agents, with the limits (figures 9 and 10);
- ``margins.png``: the separation (smallest pairwise distance and the certificate's bound) and
  the obstacle and domain clearances of the inflated box against time, with the limits, and the
  certificate's worst points marked.

:func:`write_telemetry_overlay` draws flown telemetry over the plan (``flight.png``), read by
:func:`service.flight_trace.load_telemetry` (samples on the map's clock, wire telemetry
messages, or the checker's report).

:func:`write_flight_history` draws a whole flight from a mission's timeline and its plan
versions (``flight-history.png``): each version's path, the stops, the hand-overs and the pop-up
obstacles, and the box centre's speed across versions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Polygon as PolygonPatch
from scipy.spatial import cKDTree

from firmware_sim.evaluator import affine_state
from service.certificate import box_pose_at
from service.errors import PlanFileError
from service.flight_trace import (
    FlightTrace,
    agent_index_from_id,
    load_telemetry,
)
from service.geometry import box_corners_xy
from service.pipeline import LoadedPlan, load_plan_document
from service.scenario import GRAVITY_MPS2
from service.schemas.plan import PlanDocument

__all__ = [
    "FIGURE_NAMES",
    "PlanSeries",
    "compute_series",
    "flight_versions",
    "write_flight_history",
    "write_plan_figures",
    "write_telemetry_overlay",
]

FIGURE_NAMES = ("route", "swarm", "eigenvalues", "actuator", "margins")
"""The figures :func:`write_plan_figures` writes (``actuator`` is ``force`` or ``thrust``)."""

DEFAULT_SAMPLES = 600
"""Time samples over the whole plan for the curves."""
MAX_PAIRWISE_AGENT_SAMPLES = 2_000_000
"""Largest samples x agents for which the exact smallest pairwise distance is computed."""
DPI = 110
"""Resolution of the written PNGs, dots per inch."""

_OBSTACLE = dict(facecolor="#c8c8c8", edgecolor="#555555", lw=1.0, zorder=1)
_DOMAIN = dict(fill=False, edgecolor="#222222", lw=1.2, ls="--", zorder=1)
_BOX = dict(fill=False, edgecolor="#1f77b4", lw=0.9, zorder=3)
_START = dict(fill=False, edgecolor="#2ca02c", lw=1.8, zorder=4)
_GOAL = dict(fill=False, edgecolor="#d62728", lw=1.8, ls="-.", zorder=4)


@dataclass(frozen=True, eq=False)
class PlanSeries:
    """Everything the figures draw, computed once from a plan (numpy only)."""

    plan: LoadedPlan
    """The plan."""
    t: np.ndarray
    """Times, s, shape (K,), phase boundaries included."""
    center: np.ndarray
    """Box centre, m, shape (K, dim)."""
    yaw: np.ndarray
    """Box yaw, rad, shape (K,)."""
    half: np.ndarray
    """Box half sizes, m, shape (K, dim)."""
    sigma: np.ndarray
    """Singular values of Q, 1, shape (K, dim), descending."""
    obstacle_clearance: np.ndarray | None
    """Clearance of the inflated box to the nearest obstacle, m, shape (K,); None: none."""
    domain_clearance: np.ndarray | None
    """Margin of the inflated box inside the domain, m, shape (K,); None: no domain."""
    separation_bound: np.ndarray | None
    """Certificate's separation bound sigma_min d_min - 2 e, m, shape (K,); None: one agent."""
    separation: np.ndarray | None
    """Smallest pairwise distance between agent centres, m, shape (K,); None: not computed."""
    boundaries: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Phase boundary times, s, shape (P + 1,)."""

    @property
    def dim(self) -> int:
        """Space dimension, 2 or 3."""
        return self.plan.scenario.dim


def _times(lp: LoadedPlan, n_samples: int) -> tuple[np.ndarray, np.ndarray]:
    m = lp.motion_map
    bounds = np.array([0.0] + [ph.t1_s for ph in m.phases])
    t = np.unique(np.concatenate([np.linspace(0.0, m.duration_s, n_samples), bounds]))
    return t, bounds


def compute_series(
    doc: dict[str, Any] | PlanDocument | LoadedPlan, n_samples: int = DEFAULT_SAMPLES
) -> PlanSeries:
    """The curves of a plan document.

    doc: a plan document (or one already loaded); n_samples: time samples, 1, >= 2.
    Raises PlanFileError for a malformed plan.
    """
    lp = doc if isinstance(doc, LoadedPlan) else load_plan_document(doc)
    sc = lp.scenario
    m = lp.motion_map
    t, bounds = _times(lp, max(int(n_samples), 2))
    center, yaw, half = box_pose_at(m, sc.start.size, t)
    st = affine_state(m, t)
    sigma = np.linalg.svd(st.Q, compute_uv=False)
    infl = sc.inflation_m
    ob = dom = None
    if sc.world.obstacles:
        ob = sc.world.obstacle_clearance(center, yaw, half)[0] - infl
    if sc.world.domain is not None:
        dom = sc.world.domain_clearance(center, yaw, half) - infl
    bound = sep = None
    stats = sc.stats
    if stats.closest_pair is not None:
        bound = sigma[:, -1] * stats.min_spacing_m - 2.0 * sc.limits.tracking_error_m
        X = lp.reference_positions
        if len(X) * len(t) <= MAX_PAIRWISE_AGENT_SAMPLES:
            x, _, _ = st.apply(X)
            sep = np.empty(len(t))
            for k in range(len(t)):
                d, _ = cKDTree(x[k]).query(x[k], k=2)
                sep[k] = float(d[:, 1].min())
    return PlanSeries(lp, t, center, yaw, half, sigma, ob, dom, bound, sep, bounds)


def actuator_series(series: PlanSeries, agents: Sequence[int]) -> np.ndarray:
    """|m a| (2-D) or |m (a + g e_z)| (3-D) of the given agents, N, shape (K, len(agents)).

    agents: indices into the plan's agents.
    """
    lp = series.plan
    X = lp.reference_positions[list(agents)]
    _, _, a = affine_state(lp.motion_map, series.t).apply(X)
    if series.dim == 3:
        a[..., 2] += GRAVITY_MPS2
    return lp.scenario.mass_kg * np.linalg.norm(a, axis=-1)


# -- drawing helpers ---------------------------------------------------------------------------


def _new_figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    return path


def _poly_xy(polygon: Any) -> np.ndarray:
    return np.asarray(polygon.exterior.coords)[:, :2]


def _draw_world(ax: Any, lp: LoadedPlan) -> None:
    sc = lp.scenario
    world = sc.world
    if world.domain is not None:
        ax.add_patch(
            PolygonPatch(_poly_xy(world.domain.polygon), closed=True, **_DOMAIN, label="domain")
        )
    labels: dict[Any, list[str]] = {}
    for k, ob in enumerate(world.obstacles):
        xy = _poly_xy(ob.polygon)
        ax.add_patch(
            PolygonPatch(xy, closed=True, **_OBSTACLE, label="obstacle" if k == 0 else None)
        )
        label = ob.name
        if ob.z_range is not None:
            label += f" (z {ob.z_range[0]:g} to {ob.z_range[1]:g} m)"
        # stacked prisms share a footprint: one label lists them all
        key = ob.polygon.normalize().wkb
        labels.setdefault(key, [])
        if not labels[key]:
            labels[key].append(str(k))
        labels[key].append(label)
    for lines in labels.values():
        ob = world.obstacles[int(lines[0])]
        c = ob.polygon.representative_point()
        ax.annotate(
            "\n".join(lines[1:]),
            (c.x, c.y),
            ha="center",
            va="center",
            fontsize=7,
            color="#333333",
            zorder=2,
        )
    _draw_box(ax, sc.start.center, sc.start.yaw_rad, sc.start.size / 2, _START, "start")
    goal = sc.goal
    if goal.size is not None:
        _draw_box(ax, goal.center, goal.yaw_rad or 0.0, goal.size / 2, _GOAL, "goal")
    else:
        ax.plot(
            [goal.center[0]],
            [goal.center[1]],
            "x",
            color="#d62728",
            ms=9,
            mew=2,
            label="goal",
            zorder=4,
        )


def _draw_box(
    ax: Any, center: np.ndarray, yaw: float, half: np.ndarray, style: dict, label: str | None = None
) -> None:
    corners = box_corners_xy(np.atleast_2d(center), np.array([yaw]), np.atleast_2d(half))[0]
    ax.add_patch(PolygonPatch(corners, closed=True, **style, label=label))


def _frame(ax: Any, lp: LoadedPlan, extra: np.ndarray | None = None) -> None:
    """Equal axes spanning the domain, obstacles, start, goal and extra points (m, (P, 2))."""
    sc = lp.scenario
    pts = [sc.start.center[None, :2], sc.goal.center[None, :2]]
    if sc.world.domain is not None:
        pts.append(_poly_xy(sc.world.domain.polygon))
    for ob in sc.world.obstacles:
        pts.append(_poly_xy(ob.polygon))
    if extra is not None:
        pts.append(np.asarray(extra)[:, :2])
    P = np.concatenate(pts)
    lo, hi = P.min(axis=0), P.max(axis=0)
    pad = 0.04 * float(max(hi - lo)) + 0.1
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (m, east)" if sc.dim == 3 else "x (m)")
    ax.set_ylabel("y (m, north)" if sc.dim == 3 else "y (m)")
    ax.grid(True, lw=0.3, alpha=0.5)


def _phase_lines(ax: Any, series: PlanSeries) -> None:
    for tb in series.boundaries[1:-1]:
        ax.axvline(tb, color="#999999", lw=0.6, ls=":", zorder=0)


def _title(lp: LoadedPlan, what: str) -> str:
    return f"{lp.scenario.name}: {what}"


def _legend(ax: Any, **kw: Any) -> None:
    handles, labels = ax.get_legend_handles_labels()
    seen: dict[str, Any] = {}
    for h, label in zip(handles, labels, strict=True):
        seen.setdefault(label, h)
    if seen:
        ax.legend(list(seen.values()), list(seen.keys()), fontsize=7, **kw)


# -- the figures ------------------------------------------------------------------------------


def plot_route(series: PlanSeries, path: Path) -> Path:
    """The box centre's route with the world (figures 3, 5); 3-D adds altitude against time."""
    lp = series.plan
    three = series.dim == 3
    fig = _new_figure(9.0, 7.5 if three else 5.6)
    if three:
        ax, az = fig.subplots(2, 1, height_ratios=[2.6, 1])
    else:
        ax = fig.subplots()
    _draw_world(ax, lp)
    ax.plot(
        series.center[:, 0],
        series.center[:, 1],
        color="#1f77b4",
        lw=1.6,
        label="route of the box's centre",
        zorder=5,
    )
    idx = np.searchsorted(series.t, series.boundaries)
    idx = np.clip(idx, 0, len(series.t) - 1)
    at: dict[tuple[float, ...], list[str]] = {}
    for j, k in enumerate(idx):
        _draw_box(
            ax,
            series.center[k],
            series.yaw[k],
            series.half[k],
            _BOX,
            "box at phase ends" if j == 1 else None,
        )
        ax.plot(*series.center[k, :2], "o", color="#1f77b4", ms=3, zorder=5)
        key = tuple(np.round(series.center[k, :2], 6))
        at.setdefault(key, []).append(f"{series.t[k]:.2f}")
    for xy, ts in at.items():
        ax.annotate(
            "t = " + ", ".join(ts) + " s",
            xy,
            textcoords="offset points",
            xytext=(4, -10),
            fontsize=7,
            color="#1f77b4",
            zorder=6,
            bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.8),
        )
    corners = box_corners_xy(series.center, series.yaw, series.half).reshape(-1, 2)
    _frame(ax, lp, corners)
    _legend(ax, loc="best")
    ax.set_title(_title(lp, "route of the containment box" + (" (top view)" if three else "")))
    if three:
        z = series.center[:, 2]
        h = series.half[:, 2]
        az.fill_between(series.t, z - h, z + h, color="#1f77b4", alpha=0.2, label="box extent")
        az.plot(series.t, z, color="#1f77b4", lw=1.5, label="box centre altitude")
        dom = lp.scenario.world.domain
        if dom is not None and dom.z_range is not None:
            for zz in dom.z_range:
                az.axhline(zz, color="#222222", ls="--", lw=1.0)
        _phase_lines(az, series)
        az.set_xlabel("t (s)")
        az.set_ylabel("altitude z (m)")
        az.grid(True, lw=0.3, alpha=0.5)
        _legend(az, loc="best")
    return _save(fig, path)


def default_times(series: PlanSeries) -> list[float]:
    """Snapshot times when none are chosen: the phase boundaries, s."""
    return [float(t) for t in series.boundaries]


def plot_swarm(
    series: PlanSeries, path: Path, times: Sequence[float] | None = None, agents: Sequence[int] = ()
) -> Path:
    """The agents and their box at the given times (figures 6, 7).

    times: s since the map's start (default: the phase boundaries); agents: indices to label.
    """
    lp = series.plan
    times = list(times) if times else default_times(series)
    fig = _new_figure(9.0, 5.8)
    ax = fig.subplots()
    _draw_world(ax, lp)
    tt = np.asarray(times, dtype=float)
    c, y, h = box_pose_at(lp.motion_map, lp.scenario.start.size, tt)
    x, _, _ = affine_state(lp.motion_map, tt).apply(lp.reference_positions)
    cmap = _cmap(len(tt))
    pts = []
    ms = float(np.clip(60.0 / math.sqrt(max(len(lp.reference_positions), 1)), 0.5, 5.0))
    for k, tk in enumerate(tt):
        col = cmap[k]
        _draw_box(ax, c[k], y[k], h[k], dict(fill=False, edgecolor=col, lw=1.0, zorder=3))
        ax.plot(x[k, :, 0], x[k, :, 1], "o", color=col, ms=ms, zorder=5, label=f"t = {tk:.2f} s")
        for i in agents:
            ax.annotate(
                str(i),
                (x[k, i, 0], x[k, i, 1]),
                fontsize=6,
                xytext=(2, 2),
                textcoords="offset points",
                zorder=6,
            )
        pts.append(box_corners_xy(c[k : k + 1], y[k : k + 1], h[k : k + 1])[0])
    _frame(ax, lp, np.concatenate(pts))
    _legend(ax, loc="best")
    ax.set_title(_title(lp, f"{len(lp.reference_positions)} agents and their box"))
    return _save(fig, path)


def _cmap(n: int) -> list[Any]:
    from matplotlib import colormaps

    cm = colormaps["viridis"]
    return [cm(v) for v in np.linspace(0.0, 0.9, max(n, 1))]


def plot_eigenvalues(series: PlanSeries, path: Path) -> Path:
    """The singular values of Q(t) against time (figure 8)."""
    lp = series.plan
    fig = _new_figure(8.0, 4.0)
    ax = fig.subplots()
    names = ["sigma_1 (largest)", "sigma_2", "sigma_3"]
    for j in range(series.dim):
        label = names[j] if j < series.dim - 1 else f"sigma_{series.dim} (smallest)"
        ax.plot(series.t, series.sigma[:, j], lw=1.6, label=label)
    cert = lp.document.certificate
    if cert.min_sigma_Q is not None:
        k = int(np.argmin(series.sigma[:, -1]))
        ax.plot(
            series.t[k],
            series.sigma[k, -1],
            "v",
            color="#d62728",
            ms=7,
            label=f"min sigma = {cert.min_sigma_Q:.4g}",
        )
    _phase_lines(ax, series)
    ax.axhline(0.0, color="#d62728", lw=0.8, ls="--", label="fold (0)")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("singular values of Q (1)")
    ax.set_ylim(bottom=-0.05)
    ax.grid(True, lw=0.3, alpha=0.5)
    _legend(ax, loc="best")
    ax.set_title(_title(lp, "eigenvalues of the stretch U (singular values of Q)"))
    return _save(fig, path)


def binding_agents(lp: LoadedPlan) -> list[int]:
    """Each phase's binding agent (the actuator peak), without repeats, in phase order."""
    out: list[int] = []
    for ph in lp.document.phases:
        a = ph.binding_agent
        if 0 <= a < len(lp.reference_positions) and a not in out:
            out.append(a)
    return out


def _drawn_limit(value: float | None, field: str, dim: int) -> float:
    """An actuator limit the figure draws, N; the scenario validator requires it in this dim,
    so None means a scenario object built past the validator: refused, naming the field."""
    if value is None:
        raise ValueError(
            f"limits.{field}: missing, and the {dim}-D actuator figure draws it; give "
            f"{field} in the scenario (load_scenario requires it in {dim}-D)"
        )
    return value


def plot_actuator(series: PlanSeries, path: Path, agents: Sequence[int] = ()) -> Path:
    """Force (2-D) or thrust (3-D) against time, binding and chosen agents (figures 9, 10)."""
    lp = series.plan
    lim = lp.scenario.limits
    chosen = binding_agents(lp) + [a for a in agents if a not in binding_agents(lp)]
    if not chosen:
        chosen = [0]
    f = actuator_series(series, chosen)
    fig = _new_figure(8.0, 4.2)
    ax = fig.subplots()
    bind = set(binding_agents(lp))
    for j, a in enumerate(chosen):
        kind = "binding agent" if a in bind else "agent"
        ax.plot(series.t, f[:, j], lw=1.8 if a in bind else 1.1, label=f"{kind} {a}")
    if series.dim == 2:
        max_force = _drawn_limit(lim.max_force_N, "max_force_N", series.dim)
        ax.axhline(max_force, color="#d62728", ls="--", lw=1.2, label=f"max force {max_force:g} N")
        what, unit = "force |m a|", "force (N)"
    else:
        max_thrust = _drawn_limit(lim.max_thrust_N, "max_thrust_N", series.dim)
        min_thrust = _drawn_limit(lim.min_thrust_N, "min_thrust_N", series.dim)
        ax.axhline(
            max_thrust, color="#d62728", ls="--", lw=1.2, label=f"max thrust {max_thrust:g} N"
        )
        ax.axhline(
            min_thrust, color="#9467bd", ls="--", lw=1.2, label=f"min thrust {min_thrust:g} N"
        )
        what, unit = "thrust |m (a + g)|", "thrust (N)"
    for ph in lp.document.phases:
        peak = ph.peak_force_N if series.dim == 2 else ph.peak_thrust_N
        if peak is not None and ph.peak_t_s is not None:
            ax.plot(ph.peak_t_s, peak, "v", color="#d62728", ms=6)
    _phase_lines(ax, series)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(unit)
    ax.set_ylim(bottom=0.0)
    ax.grid(True, lw=0.3, alpha=0.5)
    _legend(ax, loc="best")
    ax.set_title(_title(lp, what + " (markers: each phase's proven peak)"))
    return _save(fig, path)


def plot_margins(series: PlanSeries, path: Path) -> Path:
    """Separation and clearances against time, with the limits and worst points."""
    lp = series.plan
    lim = lp.scenario.limits
    cert = lp.document.certificate
    fig = _new_figure(8.0, 6.4)
    ax_s, ax_c = fig.subplots(2, 1, sharex=True)
    if series.separation is not None:
        ax_s.plot(series.t, series.separation, lw=1.6, label="smallest pairwise distance")
    if series.separation_bound is not None:
        ax_s.plot(
            series.t,
            series.separation_bound,
            lw=1.2,
            ls="-.",
            label="certified bound sigma_min d_min - 2e",
        )
    ax_s.axhline(
        lim.min_separation_m,
        color="#d62728",
        ls="--",
        lw=1.2,
        label=f"min separation {lim.min_separation_m:g} m",
    )
    if lim.max_separation_m is not None:
        ax_s.axhline(
            lim.max_separation_m,
            color="#9467bd",
            ls="--",
            lw=1.0,
            label=f"max separation {lim.max_separation_m:g} m",
        )
    if cert.min_separation_m is not None:
        ax_s.plot(
            cert.min_separation_t_s,
            cert.min_separation_m,
            "v",
            color="#d62728",
            ms=7,
            label=f"worst {cert.min_separation_m:.4g} m",
        )
    ax_s.set_ylabel("distance (m)")
    ax_s.set_ylim(bottom=0.0)
    ax_s.grid(True, lw=0.3, alpha=0.5)
    _legend(ax_s, loc="best")
    ax_s.set_title(_title(lp, "separation and clearances"))
    if series.obstacle_clearance is not None:
        ax_c.plot(series.t, series.obstacle_clearance, lw=1.6, label="obstacle clearance")
        if cert.min_obstacle_clearance_m is not None:
            ax_c.plot(
                cert.min_obstacle_clearance_t_s,
                cert.min_obstacle_clearance_m,
                "v",
                color="#d62728",
                ms=7,
                label=f"worst {cert.min_obstacle_clearance_m:.3g} m ({cert.closest_obstacle})",
            )
    if series.domain_clearance is not None:
        ax_c.plot(series.t, series.domain_clearance, lw=1.3, label="domain clearance")
        if cert.min_domain_clearance_m is not None:
            ax_c.plot(
                cert.min_domain_clearance_t_s,
                cert.min_domain_clearance_m,
                "^",
                color="#ff7f0e",
                ms=7,
                label=f"worst domain {cert.min_domain_clearance_m:.3g} m",
            )
    ax_c.axhline(0.0, color="#d62728", ls="--", lw=1.2, label="limit 0 m (inflated box)")
    for ax in (ax_s, ax_c):
        _phase_lines(ax, series)
    ax_c.set_xlabel("t (s)")
    ax_c.set_ylabel("clearance (m)")
    ax_c.grid(True, lw=0.3, alpha=0.5)
    _legend(ax_c, loc="best")
    return _save(fig, path)


def write_plan_figures(
    doc: dict[str, Any] | PlanDocument,
    out_dir: Path | str,
    *,
    times: Sequence[float] | None = None,
    agents: Sequence[int] = (),
    n_samples: int = DEFAULT_SAMPLES,
) -> list[Path]:
    """Write every plan figure (module doc) into out_dir; returns the paths written.

    doc: a plan document; out_dir: directory (created if missing);
    times: snapshot times for ``swarm.png``, s (default: the phase boundaries);
    agents: agent indices to add to the force/thrust figure and label in the snapshots;
    n_samples: time samples for the curves, 1.
    Raises PlanFileError for a bad plan, ValueError for an agent index out of range.
    """
    series = compute_series(doc, n_samples)
    n = len(series.plan.reference_positions)
    bad = [a for a in agents if not 0 <= a < n]
    if bad:
        raise ValueError(f"agents {bad} out of range: the plan has agents 0 to {n - 1}")
    out = Path(out_dir)
    act = "force" if series.dim == 2 else "thrust"
    return [
        plot_route(series, out / "route.png"),
        plot_swarm(series, out / "swarm.png", times, agents),
        plot_eigenvalues(series, out / "eigenvalues.png"),
        plot_actuator(series, out / f"{act}.png", agents),
        plot_margins(series, out / "margins.png"),
    ]


def write_telemetry_overlay(
    doc: dict[str, Any] | PlanDocument,
    telemetry: Any,
    path: Path | str,
    *,
    start_time_unix_s: float | None = None,
) -> Path:
    """Draw flown telemetry over the plan (``flight.png``): planned paths thin, flown paths
    thick, violations marked; a second panel shows each agent's distance from its plan.

    doc: a plan document; telemetry: a :class:`FlightTrace`, a path, or decoded JSON
    (:func:`load_telemetry`); path: the PNG to write; start_time_unix_s: the map's t = 0 as
    Unix time, s, for wire messages.
    """
    lp = load_plan_document(doc)
    trace = (
        telemetry
        if isinstance(telemetry, FlightTrace)
        else load_telemetry(telemetry, lp, start_time_unix_s=start_time_unix_s)
    )
    m = lp.motion_map
    X = lp.reference_positions
    fig = _new_figure(9.0, 8.0)
    ax, ae = fig.subplots(2, 1, height_ratios=[2.4, 1])
    _draw_world(ax, lp)
    tp = np.linspace(0.0, m.duration_s, 300)
    xs, _, _ = affine_state(m, tp).apply(X)
    idx = sorted(trace.tracks)
    for j, i in enumerate(idx):
        ax.plot(
            xs[:, i, 0],
            xs[:, i, 1],
            color="#7f7f7f",
            lw=0.6,
            label="planned" if j == 0 else None,
            zorder=4,
        )
    cmap = _cmap(len(idx))
    pts = [xs.reshape(-1, lp.scenario.dim)]
    for j, i in enumerate(idx):
        t, p = trace.tracks[i]
        pts.append(p)
        style = "o" if trace.final_only or len(t) == 1 else "-"
        ax.plot(
            p[:, 0],
            p[:, 1],
            style,
            color=cmap[j],
            lw=1.5,
            ms=4,
            label="flown" if j == 0 else None,
            zorder=5,
        )
        planned, _, _ = affine_state(m, t).apply(X[i : i + 1])
        err = np.linalg.norm(p - planned[:, 0, :], axis=-1)
        ae.plot(t, err, style, color=cmap[j], lw=1.0, ms=4)
    for v in trace.violations:
        tm = v.get("t_mission_s")
        for aid in v.get("agents") or []:
            agent = agent_index_from_id(aid, len(X))
            if tm is None or agent is None:
                continue
            x, _, _ = affine_state(m, [tm]).apply(X[agent : agent + 1])
            ax.plot(x[0, 0, 0], x[0, 0, 1], "X", color="#d62728", ms=9, zorder=7, label="violation")
        if tm is not None:
            ae.axvline(tm, color="#d62728", lw=0.8, ls="--")
    budget = lp.scenario.limits.tracking_error_m
    ae.axhline(budget, color="#d62728", ls="--", lw=1.0, label=f"tracking budget {budget:g} m")
    _frame(ax, lp, np.concatenate(pts))
    _legend(ax, loc="best")
    lost = f"; lost: {', '.join(trace.lost_agents)}" if trace.lost_agents else ""
    ax.set_title(_title(lp, f"flown telemetry of {len(idx)} agents over the plan{lost}"))
    ae.set_xlabel("t (s since the map's start)")
    ae.set_ylabel("distance from plan (m)")
    ae.grid(True, lw=0.3, alpha=0.5)
    _legend(ae, loc="best")
    return _save(fig, Path(path))


# -- a flight's history: plan versions, stops, hand-overs, pop-up obstacles -------------------

HISTORY_SAMPLES = 300
"""Time samples per plan version in ``flight-history.png``."""
_VERSION_COLOURS = ("#1f77b4", "#2ca02c", "#8c564b", "#17becf", "#bcbd22", "#e377c2")
_POPUP = "#9467bd"


@dataclass(frozen=True, eq=False)
class FlownVersion:
    """One plan version of a flight as flown: its map from its hand-over, until the next
    version's hand-over, stopped at its stop's t_h if it has one."""

    entry: dict[str, Any]
    """Its timeline entry (``kind`` plan: ``cause``, ``start_unix_s``, ``plan_index``, ...)."""
    plan: LoadedPlan
    """Its plan document, loaded."""
    offset_s: float
    """Its map's t = 0 on the flight's clock (s since the first version's start)."""
    until_s: float
    """Flight time of the next version's hand-over, s (inf for the last)."""
    stop: dict[str, Any] | None
    """The stop entry that stopped it (``t_h_s``, ``t_rest_s``, ``rest_pose``, ...), if any."""
    t: np.ndarray
    """Flight times flown, s, shape (K,)."""
    center: np.ndarray
    """The box centre then, m, shape (K, dim)."""
    speed: np.ndarray
    """The box centre's speed then, m/s, shape (K,)."""
    planned: np.ndarray
    """The centre over the whole map as planned, m, shape (K, dim)."""

    @property
    def end_s(self) -> float:
        """The flight time this version's flying ends: the next hand-over, or its own end (the
        stop's rest, or the map's end), s."""
        m = self.plan.motion_map
        own = self.offset_s + (
            float(self.stop["t_rest_s"]) if self.stop is not None else m.duration_s
        )
        return min(own, self.until_s)


def _history_error(problem: str, fix: str | None = None) -> PlanFileError:
    from service.errors import Reason

    return PlanFileError(Reason("timeline", problem, fix))


def flight_versions(
    timeline: dict[str, Any], plans: Sequence[dict[str, Any] | PlanDocument]
) -> list[FlownVersion]:
    """The plan versions of a mission's timeline (``GET /missions/{id}/timeline``) as flown.

    timeline: the timeline's JSON; plans: the plan documents of its plan entries, in
    ``plan_index`` order (``GET /missions/{id}/plans/{index}``).  A stop entry belongs to the
    plan version before it; each version is evaluated with the onboard evaluator, a stopped one
    with :func:`firmware_sim.stop.plan_stop`'s rule from its t_h.
    Raises PlanFileError saying what does not fit (no plan entries, a count that differs, a
    malformed plan).
    """
    from firmware_sim.stop import plan_stop

    entries = timeline.get("entries") if isinstance(timeline, dict) else None
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise _history_error(
            "not a mission timeline: expected an object with a list of entries",
            "save GET /missions/{id}/timeline's answer",
        )
    plan_entries = [e for e in entries if e.get("kind") == "plan"]
    if not plan_entries:
        raise _history_error(
            "the timeline has no plan version: the mission has not flown",
            "start the mission first, or plot its plan without --timeline",
        )
    if len(plans) != len(plan_entries):
        raise _history_error(
            f"the timeline has {len(plan_entries)} plan versions but {len(plans)} plan files "
            "were given",
            "give every version, in order: GET /missions/{id}/plans/0, /1, ...",
        )
    stops: dict[int, dict[str, Any]] = {}
    k = -1
    for e in entries:
        if e.get("kind") == "plan":
            k += 1
        elif e.get("kind") == "stop" and k >= 0 and k not in stops:
            stops[k] = e
    try:
        origin = float(plan_entries[0]["start_unix_s"])
        offsets = [float(e["start_unix_s"]) - origin for e in plan_entries]
    except (KeyError, TypeError, ValueError):
        raise _history_error("a plan entry has no start_unix_s") from None
    out = []
    for i, (e, doc) in enumerate(zip(plan_entries, plans, strict=True)):
        lp = load_plan_document(doc)
        m = lp.motion_map
        if abs(m.duration_s - float(e.get("duration_s", m.duration_s))) > 1e-6:
            raise _history_error(
                f"plan file {i + 1} lasts {m.duration_s:.3f} s but version {i} of the timeline "
                f"lasts {float(e['duration_s']):.3f} s",
                "give the plan files in the timeline's order",
            )
        until = offsets[i + 1] if i + 1 < len(offsets) else math.inf
        stop = stops.get(i)
        rule = None if stop is None else plan_stop(m, float(stop["t_h_s"]))
        own_end = m.duration_s if rule is None else rule.t_rest_s
        t_end = min(offsets[i] + own_end, until)
        tm = np.linspace(0.0, max(t_end - offsets[i], 0.0), HISTORY_SAMPLES)
        st = affine_state(m, tm) if rule is None else rule.state(m, tm)
        planned = affine_state(m, np.linspace(0.0, m.duration_s, HISTORY_SAMPLES)).c
        out.append(
            FlownVersion(
                entry=e,
                plan=lp,
                offset_s=offsets[i],
                until_s=until,
                stop=stop,
                t=tm + offsets[i],
                center=st.c,
                speed=np.linalg.norm(st.dc, axis=-1),
                planned=planned,
            )
        )
    return out


def write_flight_history(
    timeline: dict[str, Any],
    plans: Sequence[dict[str, Any] | PlanDocument],
    path: Path | str,
    *,
    telemetry: Any = None,
) -> Path:
    """Draw a flight with its stops and replans (``flight-history.png``): the route view with
    each plan version's path in its own colour (flown solid, the rest as planned dotted), the
    stops (the switch at t_h, the rest pose's box), the pop-up obstacles (hatched, labelled with
    what was done); below, the speed of the box's centre against the flight's time with the
    versions as bands, the stops, the time to rest and the hand-overs marked.

    timeline, plans: as for :func:`flight_versions`; path: the PNG to write; telemetry: flown
    telemetry (as ``--telemetry``: a path or decoded JSON, wire messages with Unix times are put
    on the flight's clock), drawn thin over the route.  Raises PlanFileError (module doc of
    ``fleet plot``), TelemetryFormatError for bad telemetry.
    """
    versions = flight_versions(timeline, plans)
    first = versions[0].plan
    origin = float(versions[0].entry["start_unix_s"])
    entries = timeline["entries"]
    fig = _new_figure(9.0, 8.4)
    ax, av = fig.subplots(2, 1, height_ratios=[2.3, 1])
    _draw_world(ax, first)
    pts = []
    half = np.asarray(first.scenario.start.size, dtype=float) / 2
    for i, v in enumerate(versions):
        colour = _VERSION_COLOURS[i % len(_VERSION_COLOURS)]
        name = f"version {i + 1} ({v.entry.get('cause')})"
        ax.plot(v.planned[:, 0], v.planned[:, 1], ":", color=colour, lw=1.0, zorder=4)
        ax.plot(v.center[:, 0], v.center[:, 1], color=colour, lw=2.0, label=name, zorder=5)
        pts += [v.center, v.planned]
        av.axvspan(v.offset_s, v.end_s, color=colour, alpha=0.12, lw=0)
        av.plot(v.t, v.speed, color=colour, lw=1.6, label=name)
        av.annotate(
            str(v.entry.get("cause")),
            (v.offset_s, 1.0),
            xycoords=("data", "axes fraction"),
            xytext=(3, -10),
            textcoords="offset points",
            fontsize=7,
            color=colour,
        )
        if i > 0:
            av.axvline(v.offset_s, color="#333333", ls="--", lw=1.0, label="hand-over")
        if v.stop is not None:
            th = float(v.stop["t_h_s"])
            c_h = affine_state(v.plan.motion_map, [th]).c[0]
            ax.plot(c_h[0], c_h[1], "X", color="#d62728", ms=9, zorder=7, label="stop at t_h")
            pose = v.stop.get("rest_pose") or {}
            if "center" in pose:
                _draw_box(
                    ax,
                    np.asarray(pose["center"], dtype=float),
                    float(pose.get("yaw_rad", 0.0)),
                    half * np.asarray(pose.get("scale", [1.0] * len(half)), dtype=float),
                    dict(fill=False, edgecolor="#d62728", lw=1.2, ls="--", zorder=6),
                    "rest pose",
                )
            t_h = v.offset_s + th
            t_rest = v.offset_s + float(v.stop["t_rest_s"])
            av.axvline(t_h, color="#d62728", lw=1.4, label=f"{v.stop.get('action')} at t_h")
            av.axvspan(t_h, t_rest, facecolor="none", edgecolor="#d62728", hatch="///", lw=0)
    for n, e in enumerate(entries):
        if e.get("kind") != "obstacle" or not isinstance(e.get("obstacle"), dict):
            continue
        ob = e["obstacle"]
        xy = np.asarray(ob["polygon"], dtype=float)
        ax.add_patch(
            PolygonPatch(
                xy,
                closed=True,
                facecolor="none",
                edgecolor=_POPUP,
                hatch="////",
                lw=1.6,
                zorder=3,
                label="pop-up obstacle",
            )
        )
        ax.annotate(
            f"{ob['name']} ({e.get('action')})",
            (xy[:, 0].mean(), xy[:, 1].max()),
            xytext=(0, 4),
            textcoords="offset points",
            ha="center",
            fontsize=7,
            color=_POPUP,
            zorder=8,
        )
        pts.append(xy)
        # when it was assessed, on the clock of the version then flying
        start = next(
            (
                float(p["start_unix_s"])
                for p in reversed(entries[:n])
                if p.get("kind") == "plan" and p.get("obstacle") != ob["name"]
            ),
            None,
        )
        at = (
            start + float(e["assessed_from_s"])
            if start is not None and "assessed_from_s" in e
            else float(e["at_unix_s"])
        )
        av.plot(
            [at - origin],
            [0.0],
            "^",
            color=_POPUP,
            ms=9,
            clip_on=False,
            zorder=6,
            label="pop-up obstacle",
        )
    if telemetry is not None:
        trace = load_telemetry(telemetry, first, start_time_unix_s=origin)
        for j, i in enumerate(sorted(trace.tracks)):
            _, p = trace.tracks[i]
            ax.plot(p[:, 0], p[:, 1], color="#ff7f0e", lw=0.7, label="flown" if j == 0 else None)
            pts.append(p)
    _frame(ax, first, np.concatenate([np.asarray(p)[:, :2] for p in pts]))
    _legend(ax, loc="best")
    n_stops = sum(v.stop is not None for v in versions)
    nv = len(versions)
    what = f"the flight: {nv} plan version{'s' if nv != 1 else ''}, "
    what += f"{n_stops} stop{'s' if n_stops != 1 else ''}"
    ax.set_title(_title(first, what))
    av.set_xlabel("t (s since the first version's start)")
    av.set_ylabel("speed of the box's centre (m/s)")
    av.set_ylim(bottom=0.0)
    av.grid(True, lw=0.3, alpha=0.5)
    _legend(av, loc="upper right")
    return _save(fig, Path(path))
