// Continuum Fleet viewer: plain JavaScript, no build step, no external fetches.
//
// Reads the mission server's API (same origin): GET /missions, /missions/{id}, /plan and
// /samples?format=json (positions come from the server's onboard evaluator; between two samples
// they are interpolated linearly), POST /missions and /missions/{id}/start with the token, and
// the live stream GET /missions/{id}/live (server-sent events: decimated frames of every agent's
// newest sample, violations and liveliness one by one), and the mission's history
// GET /missions/{id}/timeline with each plan version it flew (GET /missions/{id}/plans/{index}).
// The map animation covers the whole flight: each version's motion map is evaluated here from its
// own plan document (a port of firmware_sim/evaluator.py), and a stop with the rule of
// firmware_sim/stop.py (plan_stop), switching at the hand-overs.  State for tests and the curious
// is in window.viewer (the flight's timeline in viewer.state.timeline).
"use strict";

(function () {
  const $ = (id) => document.getElementById(id);
  const G = 9.80665; // m/s^2, as service.scenario.GRAVITY_MPS2
  const TARGET_SAMPLES = 400; // time samples fetched per mission
  const MAX_AGENT_SAMPLES = 150000; // samples x agents fetched (the server's JSON limit is 200000)
  const LOST_AFTER_MS = 2000; // an agent silent this long while the stream is up is lost
  const VIOLATION_HIGHLIGHT_MS = 3000;
  // the live table lists at most this many agents (the lost and the violating first): 10,000
  // table rows rebuilt ten times a second would freeze the page; the canvas draws every agent
  const LIVE_TABLE_ROWS = 100;
  const LIVE_RATE_HZ = 5; // frames a second asked of the live stream (the server's default)
  const LIVE_LABELS = 64; // agents' ids are written beside them up to this many agents
  // beyond this many agents, markers are stamped into the canvas's pixels (no anti-aliasing)
  // instead of drawn as paths: headless Chromium strokes 10,000 circles in 100 to 300 ms, and
  // 10,000 crosses on one spot in seconds; stamping them takes about 15 ms
  const VECTOR_AGENTS = 500;
  const LIVE_REDRAW_MS = 250; // without a new frame, the live map is redrawn this often
  const TIMELINE_POLL_MS = 2000; // the timeline is polled this often while started or paused
  const MAX_TIMELINE_POLLS = 1800; // ... at most this many times per opened mission (1 h)
  const MAX_PLAN_VERSIONS = 50; // plan versions fetched for one flight
  const VERSION_COLOURS = ["#1f77b4", "#2ca02c", "#8c564b", "#17becf", "#bcbd22", "#e377c2"];
  const POPUP = "#9467bd"; // pop-up obstacles

  const state = {
    missions: [],
    id: null,
    mission: null, // summary
    plan: null, // plan document
    samples: null, // {t: [K], x: [K][N][dim], a: [K][N][dim]}
    box: null, // per sample: corners [[x, y] x 4] of the containment box
    series: null, // per sample: actuator (N) and separation (m)
    t: 0,
    playing: false,
    lastFrame: null,
    view: null, // world -> canvas transform
    live: null, // {source, agents: {id: {...}}, violations: [], connected, lastT}
    flight: null, // {origin_unix_s, T, versions: [...], ref, X}: the whole flight (flight time t)
    timeline: null, // {entries, bands, stops, obstacles, states, polls}: what the strip shows
    error: null,
  };

  // ---- HTTP --------------------------------------------------------------------------------

  function token() {
    return $("token").value.trim();
  }

  async function api(method, path, body) {
    const headers = {};
    if (token()) headers["Authorization"] = "Bearer " + token();
    if (body !== undefined) headers["Content-Type"] = "application/json";
    const resp = await fetch(path, { method, headers, body });
    let data = null;
    const text = await resp.text();
    try { data = text ? JSON.parse(text) : null; } catch (e) { data = { detail: text }; }
    if (!resp.ok) {
      const err = new Error((data && data.detail) || resp.statusText);
      err.status = resp.status;
      err.body = data;
      throw err;
    }
    return data;
  }

  // ---- mission list ------------------------------------------------------------------------

  async function loadMissions() {
    const list = $("missions");
    try {
      const items = [];
      let offset = 0;
      while (offset !== null && items.length < 1000) {
        const page = await api("GET", `/missions?limit=200&offset=${offset}`);
        items.push(...page.items);
        offset = page.next_offset;
      }
      state.missions = items;
      $("server-status").textContent = `${items.length} mission${items.length === 1 ? "" : "s"}`;
      list.innerHTML = "";
      if (!items.length) list.innerHTML = '<li class="muted">no missions yet</li>';
      for (const m of items.slice().reverse()) {
        const li = document.createElement("li");
        li.dataset.id = m.id;
        li.className = m.id === state.id ? "selected" : "";
        li.innerHTML = `<b></b><span class="sub"></span>`;
        li.querySelector("b").textContent = m.name;
        li.querySelector(".sub").textContent =
          `${m.state} · ${m.n_agents} agents · ${m.dim}-D · ${m.duration_s.toFixed(2)} s`;
        li.addEventListener("click", () => openMission(m.id));
        list.appendChild(li);
      }
    } catch (e) {
      $("server-status").textContent = "cannot list missions: " + plainError(e);
    }
  }

  // ---- errors in plain words ---------------------------------------------------------------

  function plainError(e) {
    if (e.status === 401) return "the token is missing or wrong (use the one fleet serve printed)";
    if (e.status === 404) return "not found (was the mission deleted?)";
    if (e.status === 413) return "the file is too large for the server";
    if (e.status === 503) return (e.body && e.body.detail) || "the server cannot do this now";
    return e.message || String(e);
  }

  function showSubmitError(e) {
    const box = $("submit-result");
    box.className = "error";
    box.innerHTML = "";
    const head = document.createElement("p");
    const what = e.status === 422 ? "The scenario was refused." : "The submission failed.";
    head.textContent = `${what} ${plainError(e)}`;
    box.appendChild(head);
    const reasons = (e.body && e.body.reasons) || [];
    if (reasons.length) {
      const ul = document.createElement("ul");
      for (const r of reasons) {
        const li = document.createElement("li");
        const where = r.field && r.field !== "request" ? `${r.field}: ` : "";
        li.textContent = `${where}${r.message}${r.fix ? ". Fix: " + r.fix : ""}`;
        ul.appendChild(li);
      }
      box.appendChild(ul);
    }
  }

  async function submitScenario(ev) {
    ev.preventDefault();
    const box = $("submit-result");
    let text = $("scenario-text").value.trim();
    const file = $("scenario-file").files[0];
    if (file) text = await file.text();
    if (!text) {
      box.className = "error";
      box.textContent = "Choose a scenario file or paste one first.";
      return;
    }
    try {
      JSON.parse(text);
    } catch (e) {
      box.className = "error";
      box.textContent = `The file is not valid JSON: ${e.message}`;
      return;
    }
    box.className = "";
    box.textContent = "planning and certifying...";
    try {
      const created = await api("POST", "/missions", text);
      box.className = "ok";
      box.textContent = `Planned and certified safe: mission ${created.id}.`;
      await loadMissions();
      await openMission(created.id);
    } catch (e) {
      showSubmitError(e);
    }
  }

  // ---- one mission -------------------------------------------------------------------------

  async function openMission(id) {
    stopLive();
    stopPoll();
    state.playing = false;
    $("play").textContent = "play";
    state.id = id;
    if (location.hash !== "#" + id) history.replaceState(null, "", "#" + id);
    for (const li of $("missions").children) li.classList.toggle("selected", li.dataset.id === id);
    $("empty").hidden = true;
    $("mission").hidden = false;
    $("mission-title").textContent = "loading...";
    state.samples = null; // until the new mission's samples arrive, nothing old is drawn
    state.box = null;
    state.series = null;
    state.flight = null;
    state.timeline = null;
    state.planCache = { id, docs: new Map() };
    try {
      if (!(await loadMissionData(id))) return;
      setTime(0);
      if (state.mission.state === "started") { $("live-toggle").checked = true; startLive(); }
      startPoll(id);
    } catch (e) {
      $("mission-title").textContent = "cannot show this mission: " + plainError(e);
    }
  }

  // The mission, its current plan and samples (certificate, chart), its timeline and every plan
  // version it flew (the flight).  False when another mission was opened meanwhile.
  async function loadMissionData(id) {
    const [mission, plan, tl] = await Promise.all([
      api("GET", `/missions/${id}`),
      api("GET", `/missions/${id}/plan`),
      api("GET", `/missions/${id}/timeline`).catch(() => null),
    ]);
    let samples = state.plan && state.samples && state.id === id && JSON.stringify(state.plan) === JSON.stringify(plan) ? state.samples : null;
    if (!samples) {
      const T = mission.duration_s;
      const n = Math.max(mission.n_agents, 1);
      const K = Math.max(2, Math.min(TARGET_SAMPLES, Math.floor(MAX_AGENT_SAMPLES / n)));
      const dt = T / (K - 1);
      samples = await api("GET", `/missions/${id}/samples?dt=${dt}&format=json`);
    }
    const docs = await loadVersions(id, tl);
    if (state.id !== id) return false;
    state.mission = mission;
    state.plan = plan;
    state.samples = samples;
    buildFlight(tl, docs);
    buildTimeline(tl);
    prepare();
    showMission();
    return true;
  }

  // Plan documents of the timeline's plan versions, by plan_index (cached per mission).
  async function loadVersions(id, tl) {
    const cache = state.planCache && state.planCache.id === id ? state.planCache.docs : new Map();
    const wanted = ((tl && tl.entries) || []).filter((e) => e.kind === "plan" && Number.isInteger(e.plan_index))
      .map((e) => e.plan_index).slice(0, MAX_PLAN_VERSIONS);
    const missing = wanted.filter((i) => !cache.has(i));
    const docs = await Promise.all(missing.map((i) => api("GET", `/missions/${id}/plans/${i}`)));
    missing.forEach((i, n) => cache.set(i, docs[n]));
    return cache;
  }

  function showMission() {
    const m = state.mission;
    $("mission-title").textContent = `${m.name} (${m.id})`;
    const st = $("mission-state");
    st.textContent = m.state;
    st.className = "badge " + m.state;
    $("start").disabled = m.state !== "planned";
    const nv = state.flight.versions.length;
    $("chart-title").textContent = nv > 1 ? `Over time: plan version ${nv} (the current one), its own t` : "Over time";
    fillCertificate();
    drawChart();
    renderTimeline();
  }

  // ---- the flight: every plan version's map, evaluated here ----------------------------------

  const TWO_PI = 2 * Math.PI;
  const PROFILES = { // s(tau) and ds/dtau, as firmware_sim/profiles.py
    cycloid: (tau) => [tau - Math.sin(TWO_PI * tau) / TWO_PI, 1 - Math.cos(TWO_PI * tau)],
    min_jerk: (tau) => { const t2 = tau * tau; return [t2 * tau * (10 - 15 * tau + 6 * t2), 30 * t2 * (1 - tau) * (1 - tau)]; },
  };

  // profiles.Hermite5: the quintic with given (s'(0), s''(0), s'(1), s''(1)), map version 5
  function hermite5([v0, a0, v1, a1]) {
    const r0 = 1.0 - v0 - 0.5 * a0, r1 = v1 - v0 - a0, r2 = a1 - a0;
    const c1 = v0, c2 = 0.5 * a0, c3 = 10.0 * r0 - 4.0 * r1 + 0.5 * r2, c4 = -15.0 * r0 + 7.0 * r1 - r2, c5 = 6.0 * r0 - 3.0 * r1 + 0.5 * r2;
    return (tau) => [tau * (c1 + tau * (c2 + tau * (c3 + tau * (c4 + tau * c5)))),
      c1 + tau * (2.0 * c2 + tau * (3.0 * c3 + tau * (4.0 * c4 + tau * 5.0 * c5)))];
  }

  const flatPose = (p) => [...p.center, p.yaw_rad, ...p.scale];

  // a curved phase's power-basis coefficients c0..c4 per flattened feature (motion_map._power)
  function power(p) {
    const P = [flatPose(p.from), ...p.control.map(flatPose), flatPose(p.to)];
    return P[0].map((_, i) => {
      const [p0, p1, p2, p3, p4] = P.map((r) => r[i]);
      return [p0, 4.0 * (p1 - p0), 6.0 * (p2 - 2.0 * p1 + p0), 4.0 * (p3 - 3.0 * p2 + 3.0 * p1 - p0), p4 - 4.0 * p3 + 6.0 * p2 - 4.0 * p1 + p0];
    });
  }

  // a plan document's motion_map, packed as firmware_sim/motion_map.py packs it
  function parseMap(doc) {
    const phases = doc.phases.map((p) => {
      const prof = p.profile === "hermite5" ? hermite5(p.rates) : PROFILES[p.profile];
      if (!prof) throw new Error(`unknown timing profile ${p.profile}`);
      const rates = p.rates || [0, 0, 0, 0];
      return { t0: p.t0_s, T: p.duration_s, prof, beta: p.brake_s2 || 0, c0: p.from.center, psi0: p.from.yaw_rad, S0: p.from.scale,
        dc: p.to.center.map((v, i) => v - p.from.center[i]), dpsi: p.to.yaw_rad - p.from.yaw_rad, dS: p.to.scale.map((v, i) => v - p.from.scale[i]),
        curve: p.control ? power(p) : null, v0: rates[0], v1: rates[2] };
    });
    // brake segments (MotionMap.segment): runs of straight phases joined in motion
    const seg = [];
    phases.forEach((ph, k) => {
      const b = k ? phases[k - 1] : null;
      if (!b || b.v1 <= 0 || b.curve || ph.curve) seg.push([k, 0.0, 1.0]);
      else { const [f, s0, L] = seg[k - 1]; seg.push([f, s0 + L, (L * (b.v1 / b.T)) / (ph.v0 / ph.T)]); }
    });
    const last = phases[phases.length - 1];
    const psi0 = doc.reference.yaw_rad;
    return { dim: doc.dim, xbar: doc.reference.center, cr: Math.cos(psi0), sr: Math.sin(psi0), phases, seg, duration: last.t0 + last.T };
  }

  const restAfter = (m, k) => { let j = k; while (j < m.phases.length - 1 && m.phases[j].v1 !== 0) j++; return j; };
  const segmentEnd = (m, k) => { const f = m.seg[k][0]; let j = k; while (j + 1 < m.phases.length && m.seg[j + 1][0] === f) j++; return j; };
  function segmentBrake(m, k) {
    let b = Infinity;
    for (let j = m.seg[k][0]; j <= segmentEnd(m, k); j++) b = Math.min(b, m.phases[j].beta * m.seg[j][2]);
    return b;
  }
  // (phase j, its s) of a segment's sigma (stop._on_phase)
  function onPhase(m, first, last, sigma) {
    let j = first;
    while (j < last && m.seg[j + 1][1] <= sigma) j++;
    const [, s0, L] = m.seg[j];
    return [j, Math.min(Math.max((sigma - s0) / L, 0.0), 1.0)];
  }

  function phaseIndex(m, t) { // bisect_right(starts, t) - 1
    let lo = 0, hi = m.phases.length;
    while (hi - lo > 1) { const mid = (lo + hi) >> 1; if (m.phases[mid].t0 <= t) lo = mid; else hi = mid; }
    return lo;
  }

  // (phase, path parameter s, path rate ds/dt 1/s) of map m at its time t, s (evaluator.evaluate)
  function mapPath(m, t) {
    if (t <= 0) return { k: 0, s: m.phases[0].prof(0)[0], sd: 0 };
    if (t >= m.duration) return { k: m.phases.length - 1, s: m.phases[m.phases.length - 1].prof(1)[0], sd: 0 };
    const k = phaseIndex(m, t);
    const ph = m.phases[k];
    const [s, s1] = ph.prof((t - ph.t0) / ph.T);
    return { k, s, sd: s1 / ph.T };
  }

  // the certified stop of map m from its time t_h, s: firmware_sim/stop.py plan_stop, ported
  function planStop(m, t_h) {
    const P = m.phases.length;
    const rest = (k, s_h) => ({ t_h, phase: k, kind: "rest", s_h, rate: 0, delta: 0, duration: 0 });
    let out;
    if (t_h <= 0) out = rest(0, 0);
    else if (t_h >= m.duration) out = rest(P - 1, 1);
    else {
      const k = phaseIndex(m, t_h);
      const ph = m.phases[k];
      const [s_h, s1] = ph.prof((t_h - ph.t0) / ph.T);
      const r0 = s1 / ph.T;
      if (!(r0 > 0)) out = rest(k, s_h);
      else {
        const [first, sigma0, L] = m.seg[k];
        const last = segmentEnd(m, k);
        if (first === last) {
          if (ph.beta > 0) {
            const Tb = (2 * r0) / ph.beta;
            const delta = (r0 * Tb) / 3;
            if (s_h + delta <= 1) out = { t_h, phase: k, kind: "brake", s_h, rate: r0, delta, duration: Tb };
          }
        } else {
          const beta = segmentBrake(m, k);
          if (beta > 0) {
            const rate = L * r0;
            const Tb = (2.0 * rate) / beta;
            const delta = (rate * Tb) / 3.0;
            const sigma_h = sigma0 + L * s_h;
            const [, e0, eL] = m.seg[last];
            if (sigma_h + delta <= e0 + eL) {
              const [j, local] = onPhase(m, first, last, sigma_h + delta);
              out = { t_h, phase: j, kind: "brake", s_h: sigma_h, rate, delta, duration: Tb, segFirst: first, sRest: local };
            }
          }
        }
        const j = restAfter(m, k);
        if (!out) {
          const later = j === k ? null : nextBrake(m, k);
          if (later) out = Object.assign(later, { t_h, duration: later.duration + later.t_h - t_h });
          else out = { t_h, phase: j, kind: "finish", s_h, rate: r0, delta: 1 - s_h, duration: j === k ? ph.t0 + ph.T - t_h : m.phases[j].t0 + m.phases[j].T - t_h };
        }
        // a brake slower than flying the map on to its next rest is not taken (plan_stop)
        const restEnd = m.phases[j].t0 + m.phases[j].T;
        if (j > k && out.kind === "brake" && out.t_h + out.duration > restEnd) {
          out = { t_h, phase: j, kind: "finish", s_h, rate: r0, delta: 1 - s_h, duration: restEnd - t_h };
        }
      }
    }
    out.t_rest = out.t_h + out.duration;
    out.s_f = out.kind === "finish" ? 1 : out.sRest !== undefined ? out.sRest : out.s_h + out.delta;
    return out;
  }

  // the first brake that fits after phase k, begun at a straight segment's start (stop.next_brake)
  function nextBrake(m, k) {
    const rest = restAfter(m, k);
    for (let j = k + 1; j <= rest; j++) {
      const ph = m.phases[j];
      if (m.seg[j][0] !== j || ph.curve) continue;
      const rate = ph.prof(0.0)[1] / ph.T;
      const last = segmentEnd(m, j);
      const beta = last === j ? ph.beta : segmentBrake(m, j);
      if (!(rate > 0 && beta > 0)) continue;
      const Tb = (2.0 * rate) / beta;
      const delta = (rate * Tb) / 3.0;
      if (last === j) {
        if (delta <= 1.0) return { t_h: ph.t0, phase: j, kind: "brake", s_h: 0.0, rate, delta, duration: Tb, brakeFrom: ph.t0 };
        continue;
      }
      const [, e0, eL] = m.seg[last];
      if (delta <= e0 + eL) {
        const [r, local] = onPhase(m, j, last, delta);
        return { t_h: ph.t0, phase: r, kind: "brake", s_h: 0.0, rate, delta, duration: Tb, segFirst: j, sRest: local, brakeFrom: ph.t0 };
      }
    }
    return null;
  }

  // (phase, s, ds/dt) of map m stopped at stop.t_h, at its time t, s (Stop.setpoint's rule)
  function stopPath(m, stop, t) {
    if (t <= stop.t_h || (stop.brakeFrom !== undefined && t <= stop.brakeFrom)) return mapPath(m, t);
    const k = stop.phase;
    if (stop.kind === "brake") {
      if (t >= stop.t_rest) return { k, s: stop.s_f, sd: 0 };
      const tb = stop.brakeFrom !== undefined ? stop.brakeFrom : stop.t_h;
      const Tb = stop.brakeFrom !== undefined ? stop.duration - (stop.brakeFrom - stop.t_h) : stop.duration;
      const w = 1 - (t - tb) / Tb;
      const sigma = stop.s_h + stop.delta * (1 - w * w * w);
      if (stop.segFirst !== undefined) {
        const [j, local] = onPhase(m, stop.segFirst, k, sigma);
        return { k: j, s: local, sd: (stop.rate * w * w) / m.seg[j][2] };
      }
      return { k, s: sigma, sd: stop.rate * w * w };
    }
    if (stop.kind === "finish" && t < stop.t_rest) return mapPath(m, t);
    return { k, s: stop.s_f, sd: 0 };
  }

  // the flattened features (centre..., yaw, scale...) at path parameter s of phase k
  function features(m, k, s) {
    const ph = m.phases[k];
    if (ph.curve) return ph.curve.map(([a0, a1, a2, a3, a4]) => a0 + s * (a1 + s * (a2 + s * (a3 + s * a4))));
    return [...ph.c0.map((v, i) => v + s * ph.dc[i]), ph.psi0 + s * ph.dpsi, ...ph.S0.map((v, i) => v + s * ph.dS[i])];
  }

  // the box's pose at path parameter s of phase k: {center, yaw, scale}
  function pathPose(m, k, s) {
    const f = features(m, k, s);
    const n = m.dim;
    return { center: f.slice(0, n), yaw: f[n], scale: f.slice(n + 1) };
  }

  // positions of reference points X ([N][dim], m) at path parameter s of phase k (evaluate_on_path)
  function pathPositions(m, k, s, X) {
    const { xbar, cr, sr } = m;
    const f = features(m, k, s);
    const n = m.dim;
    const psi = f[n];
    const cp = Math.cos(psi), sp = Math.sin(psi);
    const Sx = f[n + 1], Sy = f[n + 2];
    const cx = f[0], cy = f[1];
    return X.map((P) => {
      const dx = P[0] - xbar[0], dy = P[1] - xbar[1];
      const bx = Sx * (cr * dx + sr * dy), by = Sy * (-sr * dx + cr * dy);
      const out = [cx + cp * bx - sp * by, cy + sp * bx + cp * by];
      if (m.dim === 3) out.push(f[2] + f[n + 3] * (P[2] - xbar[2]));
      return out;
    });
  }

  // reference positions from positions x0 ([N][dim], m) at map m's t = 0 (the map inverted)
  function recoverReference(m, x0) {
    const ph = m.phases[0];
    const { xbar, cr, sr } = m;
    const cp = Math.cos(ph.psi0), sp = Math.sin(ph.psi0);
    return x0.map((p) => {
      const rx = p[0] - ph.c0[0], ry = p[1] - ph.c0[1];
      const bx = (cp * rx + sp * ry) / ph.S0[0], by = (-sp * rx + cp * ry) / ph.S0[1];
      const out = [xbar[0] + cr * bx - sr * by, xbar[1] + sr * bx + cr * by];
      if (m.dim === 3) out.push(xbar[2] + (p[2] - ph.c0[2]) / ph.S0[2]);
      return out;
    });
  }

  // The flight from the timeline: version i flies its map from its hand-over (start_unix_s) until
  // the next version's; a stop after it (the next stop entry) switches its map to the stop at t_h.
  // Flight time t is s since the first version's start (0 for a mission not started yet).
  function buildFlight(tl, docs) {
    const versions = [];
    let last = null;
    for (const e of (tl && tl.entries) || []) {
      if (e.kind === "plan" && docs.has(e.plan_index)) {
        last = { index: e.plan_index, cause: e.cause, plan_version: e.plan_version, start_unix_s: e.start_unix_s,
          duration_s: e.duration_s, certificate_ok: e.certificate_ok, plan: docs.get(e.plan_index), stop: null, stopEntry: null };
        versions.push(last);
      } else if (e.kind === "stop" && last && !last.stopEntry) { // a later abort keeps the pause's t_h
        last.stopEntry = e;
      }
    }
    if (!versions.length) {
      versions.push({ index: null, cause: "planned", plan_version: null, start_unix_s: null, duration_s: state.plan.duration_s,
        certificate_ok: state.plan.certificate.ok, plan: state.plan, stop: null, stopEntry: null });
    }
    const origin = versions[0].start_unix_s;
    versions.forEach((v, i) => {
      v.map = parseMap(v.plan.motion_map);
      v.off = origin === null ? 0 : v.start_unix_s - origin;
      if (v.stopEntry) v.stop = planStop(v.map, v.stopEntry.t_h_s);
      v.end = v.off + (v.stop ? v.stop.t_rest : v.map.duration);
      v.colour = VERSION_COLOURS[i % VERSION_COLOURS.length];
    });
    versions.forEach((v, i) => { v.until = i + 1 < versions.length ? versions[i + 1].off : Infinity; });
    let T = 0;
    for (const v of versions) T = Math.max(T, Math.min(v.end, v.until));
    const sc0 = versions[0].plan.scenario;
    const agents = sc0.agents || {};
    const current = versions[versions.length - 1];
    const X = Array.isArray(agents.positions) && agents.positions.length === state.samples.x[0].length
      ? agents.positions : recoverReference(parseMap(state.plan.motion_map), state.samples.x[0]);
    const ref = sc0.start.reference || sc0.start;
    state.flight = { origin_unix_s: origin, T: T > 0 ? T : 1e-3, versions, current, X,
      ref: { center: ref.center, size: ref.size, yaw: deg(ref.yaw_deg || 0) } };
    for (const v of versions) { // each version's centre path: flown, and as planned
      const t1 = Math.min(v.until, v.end);
      v.flown = centrePath(v, v.off, t1);
      v.planned = centrePath(v, v.off, v.off + v.map.duration, true);
    }
  }

  function centrePath(v, t0, t1, planned) {
    const out = [];
    const K = 120;
    for (let j = 0; j <= K; j++) {
      const tm = t0 + ((t1 - t0) * j) / K - v.off;
      const p = planned || !v.stop ? mapPath(v.map, tm) : stopPath(v.map, v.stop, tm);
      out.push(pathPose(v.map, p.k, p.s).center);
    }
    return out;
  }

  // version, phase, s and ds/dt at flight time t, s
  function flightAt(t) {
    const F = state.flight;
    let v = F.versions[0];
    for (const w of F.versions) if (t >= w.off) v = w;
    const tm = t - v.off;
    const p = v.stop ? stopPath(v.map, v.stop, tm) : mapPath(v.map, tm);
    return { v, tm, ...p };
  }

  function poseAt(t) {
    const f = flightAt(t);
    return Object.assign(pathPose(f.v.map, f.k, f.s), { version: f.v.index, s: f.s, phase: f.k });
  }

  // offset of the current plan version on the flight's time axis, s
  const planOffset = () => (state.flight ? state.flight.current.off : 0);

  // ---- the timeline strip --------------------------------------------------------------------

  function buildTimeline(tl) {
    const F = state.flight;
    const o = F.origin_unix_s;
    const rel = (u) => (o === null || u === null || u === undefined ? null : u - o);
    const entries = (tl && tl.entries) || [];
    const bands = o === null ? [] : F.versions.map((v, i) => ({ n: i + 1, index: v.index, cause: v.cause, plan_version: v.plan_version,
      t0: v.off, t1: Math.min(v.off + v.duration_s, v.until), planned_end: v.off + v.duration_s, certificate_ok: v.certificate_ok, colour: v.colour }));
    const stops = entries.filter((e) => e.kind === "stop").map((e) => ({ action: e.action, stop_kind: e.stop_kind, t_h: rel(e.t_h_unix_s),
      t_rest: rel(e.t_rest_unix_s), t_h_s: e.t_h_s, t_rest_s: e.t_rest_s, rest_pose: e.rest_pose, plan_version: e.plan_version }));
    const obstacles = [];
    entries.forEach((e, n) => {
      if (e.kind !== "obstacle") return;
      // added when assessed: assessed_from_s on the clock of the version then flying (the last plan
      // entry before it that this obstacle did not cause)
      let start = null;
      for (let j = n - 1; j >= 0; j--) {
        const p = entries[j];
        if (p.kind === "plan" && p.obstacle !== e.obstacle.name) { start = p.start_unix_s; break; }
      }
      const added = start === null ? e.at_unix_s : start + e.assessed_from_s;
      obstacles.push({ name: e.obstacle.name, polygon: e.obstacle.polygon, z_range: e.obstacle.z_range || null, action: e.action,
        t: o === null ? 0 : Math.max(0, rel(added)), clearance_m: e.clearance_m, reasons: e.reasons || [] });
    });
    const states = entries.filter((e) => e.kind === "state").map((e) => ({ from: e.from, to: e.to, t: rel(e.at_unix_s) }));
    const handovers = o === null ? [] : F.versions.slice(1).map((v, i) => ({ n: i + 2, t: v.off, cause: v.cause, plan_version: v.plan_version }));
    const polls = state.timeline ? state.timeline.polls : 0;
    state.timeline = { state: tl ? tl.state : null, entries, bands, stops, obstacles, states, handovers, polls };
  }

  function renderTimeline() {
    const box = $("timeline");
    const TL = state.timeline;
    const F = state.flight;
    box.innerHTML = "";
    const list = $("tl-events");
    list.innerHTML = "";
    if (!TL || !F) return;
    const slider = $("time");
    const w = slider.offsetWidth || 600;
    const left = slider.offsetLeft + 7, width = w - 14;
    const X = (t) => left + (Math.min(Math.max(t, 0), F.T) / F.T) * width;
    const add = (cls, x0, x1, title, text) => {
      const d = document.createElement("div");
      d.className = cls;
      d.style.left = `${x0}px`;
      if (x1 !== null) d.style.width = `${Math.max(2, x1 - x0)}px`;
      d.title = title;
      if (text) d.textContent = text;
      box.appendChild(d);
      return d;
    };
    if (!TL.bands.length) {
      add("tl-empty muted", left, left + width, "", "not flown yet: the plan on its own clock");
    }
    for (const b of TL.bands) {
      const d = add("tl-band", X(b.t0), X(b.t1), `plan version ${b.n} (${b.cause}; published as ${b.plan_version}): ${b.t0.toFixed(2)} s to ${b.planned_end.toFixed(2)} s as planned`, b.cause);
      d.style.background = b.colour;
      d.dataset.cause = b.cause;
      d.dataset.index = b.index;
      d.addEventListener("click", () => setTime(b.t0));
    }
    for (const h of TL.handovers) add("tl-handover", X(h.t), null, `hand-over to plan version ${h.n} (${h.cause}) at ${h.t.toFixed(2)} s`);
    for (const s of TL.stops) {
      if (s.t_h === null) continue;
      if (s.t_rest !== null) add("tl-rest", X(s.t_h), X(s.t_rest), `stopping: at rest at ${s.t_rest.toFixed(2)} s`);
      const d = add("tl-stop", X(s.t_h), null, `${s.action} (${s.stop_kind}) at t_h = ${s.t_h.toFixed(2)} s, at rest at ${s.t_rest.toFixed(2)} s`, "");
      d.dataset.action = s.action;
      d.addEventListener("click", () => setTime(s.t_h));
    }
    for (const ob of TL.obstacles) {
      const d = add("tl-obstacle", X(ob.t), null, `pop-up obstacle ${ob.name} at ${ob.t.toFixed(2)} s: ${ob.action}`, "");
      d.dataset.action = ob.action;
      d.addEventListener("click", () => setTime(ob.t));
    }
    add("tl-cursor", X(state.t), null, "");
    // the same history in words
    const items = [];
    for (const b of TL.bands) items.push([b.t0, `plan version ${b.n} (${b.cause}) from t = ${b.t0.toFixed(2)} s, ${(b.planned_end - b.t0).toFixed(2)} s long${b.certificate_ok ? ", certified" : ", NOT certified"}`]);
    for (const s of TL.stops) if (s.t_h !== null) items.push([s.t_h, `${s.action}: a certified stop (${s.stop_kind}) at t = ${s.t_h.toFixed(2)} s, at rest at ${s.t_rest.toFixed(2)} s`]);
    for (const ob of TL.obstacles) items.push([ob.t, `pop-up obstacle ${ob.name} at t = ${ob.t.toFixed(2)} s: ${ob.action}` + (ob.clearance_m === null || ob.clearance_m === undefined ? "" : ` (clearance ${ob.clearance_m.toFixed(3)} m)`)]);
    for (const st of TL.states) if (st.t !== null && st.from) items.push([st.t, `${st.from} -> ${st.to}`]);
    items.sort((a, b) => a[0] - b[0]);
    for (const [, text] of items) { const li = document.createElement("li"); li.textContent = text; list.appendChild(li); }
  }

  function moveTimelineCursor() {
    const c = document.querySelector("#timeline .tl-cursor");
    if (!c || !state.flight) return;
    const slider = $("time");
    const w = slider.offsetWidth || 600;
    c.style.left = `${slider.offsetLeft + 7 + (state.t / state.flight.T) * (w - 14)}px`;
  }

  // while the mission is started or paused, its timeline is polled; a change reloads the flight
  let pollTimer = null;
  function stopPoll() { if (pollTimer !== null) clearTimeout(pollTimer); pollTimer = null; }
  function startPoll(id) {
    stopPoll();
    let n = 0;
    const active = () => state.id === id && state.mission && ["started", "paused"].includes(state.mission.state);
    const tick = async () => {
      pollTimer = null;
      if (!active() || n >= MAX_TIMELINE_POLLS) return;
      n++;
      if (state.timeline) state.timeline.polls = n;
      try {
        const tl = await api("GET", `/missions/${id}/timeline`);
        if (state.id !== id) return;
        if (tl.state !== state.mission.state || tl.entries.length !== state.timeline.entries.length) {
          const t = state.t;
          if (await loadMissionData(id)) { state.timeline.polls = n; setTime(t); loadMissions(); }
        }
      } catch (e) {
        $("live-status").textContent = "cannot read the timeline: " + plainError(e);
      }
      if (active() && pollTimer === null) pollTimer = setTimeout(tick, TIMELINE_POLL_MS);
    };
    if (active()) pollTimer = setTimeout(tick, TIMELINE_POLL_MS);
  }

  // The box over the flight (from the maps), and from the current plan's samples the largest
  // actuator value and the closest pair at each sample (the chart).
  function prepare() {
    const S = state.samples;
    const x0 = S.x[0];
    const N = x0.length;
    const dim = state.plan.dim;
    const F = state.flight;
    state.box = [];
    for (let j = 0; j < TARGET_SAMPLES; j++) state.box.push(boxAt((F.T * j) / (TARGET_SAMPLES - 1)));
    // per-sample actuator peak over the swarm and the smallest pairwise distance
    const mass = state.plan.agents.mass_kg;
    const act = [];
    const sep = [];
    const pairwise = N >= 2 && N <= 400;
    for (let k = 0; k < S.t.length; k++) {
      let peak = 0;
      for (let n = 0; n < N; n++) {
        const a = S.a[k][n];
        const az = dim === 3 ? a[2] + G : 0;
        const f = mass * Math.hypot(a[0], a[1], az);
        if (f > peak) peak = f;
      }
      act.push(peak);
      if (pairwise) {
        let best = Infinity;
        const xs = S.x[k];
        for (let p = 0; p < N; p++) {
          for (let q = p + 1; q < N; q++) {
            const d = Math.hypot(xs[p][0] - xs[q][0], xs[p][1] - xs[q][1], dim === 3 ? xs[p][2] - xs[q][2] : 0);
            if (d < best) best = d;
          }
        }
        sep.push(best);
      }
    }
    let zlo = null, zhi = null;
    if (dim === 3) {
      zlo = S.x.map((xk) => Math.min(...xk.map((p) => p[2])));
      zhi = S.x.map((xk) => Math.max(...xk.map((p) => p[2])));
    }
    state.series = { act, sep: pairwise ? sep : null, zlo, zhi };
    state.view = fitView();
    placeWorstMarks();
  }

  const deg = (d) => (d * Math.PI) / 180;

  function boxCorners(center, size, yaw) {
    const c = Math.cos(yaw), s = Math.sin(yaw);
    const hx = size[0] / 2, hy = size[1] / 2;
    return [[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]].map(([u, v]) => [center[0] + c * u - s * v, center[1] + s * u + c * v]);
  }

  // every agent's planned position at flight time t (s): [N][dim], m
  function positionsAt(t) {
    const f = flightAt(t);
    return pathPositions(f.v.map, f.k, f.s, state.flight.X);
  }

  // the containment box's corners at flight time t (s): [[x, y] x 4], m
  function boxAt(t) {
    const F = state.flight;
    const f = flightAt(t);
    const c = boxCorners(F.ref.center, F.ref.size, F.ref.yaw).map((p) => (f.v.map.dim === 3 ? [p[0], p[1], F.ref.center[2]] : p));
    return pathPositions(f.v.map, f.k, f.s, c).map((p) => [p[0], p[1]]);
  }

  // ---- drawing -----------------------------------------------------------------------------

  // the flight's start box (the first version's scenario start: a box, or a chained start pose)
  function firstBox() {
    const sc = state.flight.versions[0].plan.scenario;
    if (sc.start.center && sc.start.size) return boxCorners(sc.start.center, sc.start.size, deg(sc.start.yaw_deg || 0));
    return boxAt(0);
  }

  function fitView() {
    const sc = state.plan.scenario;
    const pts = [];
    if (sc.domain) pts.push(...sc.domain.polygon);
    for (const ob of sc.obstacles || []) pts.push(...ob.polygon);
    for (const ob of state.timeline.obstacles) pts.push(...ob.polygon);
    pts.push(...firstBox());
    if (sc.goal.size) pts.push(...boxCorners(sc.goal.center, sc.goal.size, deg(sc.goal.yaw_deg || 0)));
    else pts.push(sc.goal.center);
    for (const b of state.box || []) if (b) pts.push(...b);
    for (const t of [0, state.flight.T]) pts.push(...positionsAt(t));
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    for (const p of pts) { x0 = Math.min(x0, p[0]); x1 = Math.max(x1, p[0]); y0 = Math.min(y0, p[1]); y1 = Math.max(y1, p[1]); }
    const pad = 0.05 * Math.max(x1 - x0, y1 - y0, 1e-3);
    x0 -= pad; x1 += pad; y0 -= pad; y1 += pad;
    const cv = $("map");
    const scale = Math.min(cv.width / (x1 - x0), cv.height / (y1 - y0));
    const ox = (cv.width - scale * (x1 - x0)) / 2, oy = (cv.height - scale * (y1 - y0)) / 2;
    return { x0, y1, scale, ox, oy };
  }

  // world (m) -> canvas pixel
  function toPixel(x, y) {
    const v = state.view;
    return [v.ox + (x - v.x0) * v.scale, v.oy + (v.y1 - y) * v.scale];
  }

  function pathPoly(ctx, pts) {
    ctx.beginPath();
    pts.forEach((p, i) => { const [u, w] = toPixel(p[0], p[1]); if (i) ctx.lineTo(u, w); else ctx.moveTo(u, w); });
    ctx.closePath();
  }

  function worst() {
    const c = state.plan.certificate;
    const dim = state.plan.dim;
    const rows = [];
    const add = (label, value, unit, t, extra) => {
      if (value === null || value === undefined) return;
      rows.push({ label, value, unit, t, extra });
    };
    add("min separation", c.min_separation_m, "m", c.min_separation_t_s,
        c.closest_pair ? { pair: c.closest_pair, text: `agents ${c.closest_pair.join(" and ")}` } : null);
    if (dim === 2) add("max force", c.max_force_N, "N", c.max_force_t_s, { agent: c.max_force_agent, text: `agent ${c.max_force_agent}` });
    else {
      add("max thrust", c.max_thrust_N, "N", c.max_thrust_t_s, null);
      add("min thrust", c.min_thrust_N, "N", c.min_thrust_t_s, null);
    }
    add("min obstacle clearance", c.min_obstacle_clearance_m, "m", c.min_obstacle_clearance_t_s,
        { obstacle: c.closest_obstacle, text: c.closest_obstacle });
    add("min domain clearance", c.min_domain_clearance_m, "m", c.min_domain_clearance_t_s, null);
    add("min det Q", c.min_det_Q, "", c.min_det_Q_t_s, null);
    return rows;
  }

  let hatchPattern = null;
  function hatch(ctx) { // diagonal purple hatching: a pop-up obstacle
    if (!hatchPattern) {
      const c = document.createElement("canvas");
      c.width = c.height = 8;
      const g = c.getContext("2d");
      g.fillStyle = "rgba(148,103,189,0.18)"; g.fillRect(0, 0, 8, 8);
      g.strokeStyle = POPUP; g.lineWidth = 1.5;
      g.beginPath(); g.moveTo(0, 8); g.lineTo(8, 0); g.moveTo(-2, 2); g.lineTo(2, -2); g.moveTo(6, 10); g.lineTo(10, 6); g.stroke();
      hatchPattern = ctx.createPattern(c, "repeat");
    }
    return hatchPattern;
  }

  // the 3-D view's frame (viewer3d.js): the swarm at flight time t, the live agents, the
  // certificate's worst margins
  function draw3d() {
    const v3 = window.viewer3d;
    if (!v3) return;
    if (!state.samples || !state.plan || state.plan.dim !== 3) { v3.hide(); return; }
    const t = state.t;
    const F = state.flight;
    const f = flightAt(t);
    const [cx, cy, cz] = F.ref.center, [sx, sy, sz] = F.ref.size;
    const ring = boxCorners([cx, cy], [sx, sy], F.ref.yaw);
    const corners = [...ring.map((p) => [p[0], p[1], cz - sz / 2]), ...ring.map((p) => [p[0], p[1], cz + sz / 2])];
    const now = performance.now();
    const live = [];
    if (state.live) {
      for (const a of Object.values(state.live.agents)) {
        if (!a.pos || a.pos.length !== 3) continue;
        const status = isLost(a, now) ? "lost" : now - (a.violationAt || -1e12) < VIOLATION_HIGHLIGHT_MS ? "violation" : "ok";
        live.push({ pos: a.pos, status });
      }
    }
    const c = state.plan.certificate;
    const fmt = (v, unit) => (v === null || v === undefined ? "n/a" : `${Number(v).toFixed(3)} ${unit}`);
    const worst = [
      `min separation ${fmt(c.min_separation_m, "m")}`,
      `min obstacle clearance ${fmt(c.min_obstacle_clearance_m, "m")}`,
      `min domain clearance ${fmt(c.min_domain_clearance_m, "m")}`,
      `max thrust ${fmt(c.max_thrust_N, "N")}`,
    ];
    v3.render({ plan: state.plan, t, planned: positionsAt(t), box: pathPositions(f.v.map, f.k, f.s, corners), live, worst });
  }

  function draw() {
    draw3d();
    const cv = $("map");
    const ctx = cv.getContext("2d");
    ctx.clearRect(0, 0, cv.width, cv.height);
    ctx.fillStyle = "#ffffff";
    ctx.fillRect(0, 0, cv.width, cv.height);
    if (!state.samples) return;
    const sc = state.plan.scenario;
    const c = state.plan.certificate;
    const t = state.t;
    const F = state.flight;
    const off = planOffset(); // the current plan's certificate is on its own clock
    const near = (tw) => tw !== null && tw !== undefined && Math.abs(t - off - tw) <= Math.max(0.02, state.mission.duration_s / 200);
    const popups = new Set(state.timeline.obstacles.map((ob) => ob.name));
    if (sc.domain) {
      pathPoly(ctx, sc.domain.polygon);
      ctx.setLineDash([8, 5]); ctx.strokeStyle = "#222"; ctx.lineWidth = 1.5; ctx.stroke(); ctx.setLineDash([]);
    }
    const labels = new Map(); // stacked prisms share a footprint: one label lists them all
    for (const ob of sc.obstacles || []) {
      if (popups.has(ob.name)) continue; // drawn below, from the moment it was added
      pathPoly(ctx, ob.polygon);
      ctx.fillStyle = "#c8c8c8"; ctx.fill();
      const hot = ob.name === c.closest_obstacle && near(c.min_obstacle_clearance_t_s);
      ctx.strokeStyle = hot ? "#d62728" : "#555"; ctx.lineWidth = hot ? 3 : 1; ctx.stroke();
      const key = JSON.stringify(ob.polygon);
      if (!labels.has(key)) labels.set(key, { polygon: ob.polygon, lines: [] });
      labels.get(key).lines.push(ob.name + (ob.z_range ? ` (z ${ob.z_range[0]}-${ob.z_range[1]} m)` : ""));
    }
    for (const { polygon, lines } of labels.values()) {
      const cx = polygon.reduce((s, p) => s + p[0], 0) / polygon.length;
      const cy = polygon.reduce((s, p) => s + p[1], 0) / polygon.length;
      const [u, w] = toPixel(cx, cy);
      ctx.fillStyle = "#333"; ctx.font = "12px sans-serif"; ctx.textAlign = "center";
      lines.forEach((text, i) => ctx.fillText(text, u, w + (i - (lines.length - 1) / 2) * 14));
    }
    for (const ob of state.timeline.obstacles) {
      if (t < ob.t) continue;
      pathPoly(ctx, ob.polygon);
      ctx.fillStyle = hatch(ctx); ctx.fill();
      ctx.strokeStyle = POPUP; ctx.lineWidth = 2; ctx.stroke();
      const cx = ob.polygon.reduce((a, p) => a + p[0], 0) / ob.polygon.length;
      const cy = ob.polygon.reduce((a, p) => a + p[1], 0) / ob.polygon.length;
      const [u, w] = toPixel(cx, cy);
      ctx.fillStyle = POPUP; ctx.font = "bold 12px sans-serif"; ctx.textAlign = "center";
      ctx.fillText(`${ob.name} (${ob.action})`, u, w - 4 - 0.5 * Math.abs(toPixel(cx, Math.max(...ob.polygon.map((q) => q[1])))[1] - w));
    }
    pathPoly(ctx, firstBox());
    ctx.strokeStyle = "#2ca02c"; ctx.lineWidth = 2; ctx.stroke();
    if (sc.goal.size) {
      pathPoly(ctx, boxCorners(sc.goal.center, sc.goal.size, deg(sc.goal.yaw_deg || 0)));
      ctx.setLineDash([6, 3]); ctx.strokeStyle = "#d62728"; ctx.lineWidth = 2; ctx.stroke(); ctx.setLineDash([]);
    } else {
      const [u, w] = toPixel(sc.goal.center[0], sc.goal.center[1]);
      ctx.strokeStyle = "#d62728"; ctx.lineWidth = 2;
      ctx.beginPath(); ctx.moveTo(u - 6, w - 6); ctx.lineTo(u + 6, w + 6); ctx.moveTo(u + 6, w - 6); ctx.lineTo(u - 6, w + 6); ctx.stroke();
    }
    // the route of the box's centre: each plan version's in its own colour, as flown (solid) and
    // as it was planned (dotted, where a stop cut it short)
    {
      const line = (pts, dash, colour, width) => {
        ctx.beginPath();
        pts.forEach((p, k) => { const [u, w] = toPixel(p[0], p[1]); if (k) ctx.lineTo(u, w); else ctx.moveTo(u, w); });
        ctx.setLineDash(dash); ctx.strokeStyle = colour; ctx.lineWidth = width; ctx.stroke(); ctx.setLineDash([]);
      };
      const multi = F.versions.length > 1 || F.versions.some((v) => v.stop);
      for (const v of F.versions) {
        if (multi) line(v.planned, [2, 4], v.colour, 1);
        line(v.flown, [], multi ? v.colour : "rgba(31,119,180,0.45)", multi ? 2 : 1.5);
      }
      // the stops: the switch at t_h (a cross) and the rest pose (dotted box), once reached
      for (const v of F.versions) {
        if (!v.stop || t < v.off + v.stop.t_h) continue;
        const ph = pathPose(v.map, mapPath(v.map, v.stop.t_h).k, mapPath(v.map, v.stop.t_h).s).center;
        const [u, w] = toPixel(ph[0], ph[1]);
        ctx.strokeStyle = "#d62728"; ctx.lineWidth = 2;
        ctx.beginPath(); ctx.moveTo(u - 6, w - 6); ctx.lineTo(u + 6, w + 6); ctx.moveTo(u + 6, w - 6); ctx.lineTo(u - 6, w + 6); ctx.stroke();
        pathPoly(ctx, boxAt(v.off + v.stop.t_rest));
        ctx.setLineDash([2, 3]); ctx.strokeStyle = "#d62728"; ctx.lineWidth = 1.2; ctx.stroke(); ctx.setLineDash([]);
      }
      // where the worst clearance occurs: the box then, dashed red
      for (const tw of [c.min_obstacle_clearance_t_s, c.min_domain_clearance_t_s]) {
        if (tw === null || tw === undefined) continue;
        pathPoly(ctx, boxAt(tw + off));
        ctx.setLineDash([4, 3]); ctx.strokeStyle = "rgba(214,39,40,0.8)"; ctx.lineWidth = 1.2; ctx.stroke(); ctx.setLineDash([]);
      }
      pathPoly(ctx, boxAt(t));
      ctx.strokeStyle = "#1f77b4"; ctx.lineWidth = 1.5; ctx.stroke();
    }
    // the planned swarm
    const xs = positionsAt(t);
    const N = xs.length;
    const r = Math.max(2, Math.min(6, 120 / Math.sqrt(N)));
    if (N > VECTOR_AGENTS) {
      const px = pixels(ctx);
      const disc = stampOf("disc", r);
      for (const p of xs) { const [u, w] = toPixel(p[0], p[1]); px.stamp(disc, u, w, BLUE_PX); }
      px.put();
    } else {
      ctx.fillStyle = "#1f77b4";
      for (const p of xs) {
        const [u, w] = toPixel(p[0], p[1]);
        ctx.beginPath(); ctx.arc(u, w, r, 0, 2 * Math.PI); ctx.fill();
      }
    }
    // worst pair and binding agent, when the slider is at their moment
    if (c.closest_pair && near(c.min_separation_t_s)) {
      ctx.strokeStyle = "#d62728"; ctx.lineWidth = 2;
      for (const i of c.closest_pair) { const [u, w] = toPixel(xs[i][0], xs[i][1]); ctx.beginPath(); ctx.arc(u, w, r + 4, 0, 2 * Math.PI); ctx.stroke(); }
    }
    if (c.max_force_agent !== null && c.max_force_agent !== undefined && near(c.max_force_t_s)) {
      const p = xs[c.max_force_agent];
      const [u, w] = toPixel(p[0], p[1]);
      ctx.strokeStyle = "#d62728"; ctx.lineWidth = 2; ctx.strokeRect(u - r - 4, w - r - 4, 2 * r + 8, 2 * r + 8);
    }
    drawLive(ctx, r);
    ctx.fillStyle = "#333"; ctx.font = "13px sans-serif"; ctx.textAlign = "left";
    const fv = flightAt(t).v;
    const which = F.versions.length > 1 ? `   plan version ${F.versions.indexOf(fv) + 1} (${fv.cause})` : "";
    ctx.fillText(`t = ${t.toFixed(2)} s` + which + (state.plan.dim === 3 ? "   (top view, x east, y north)" : ""), 8, 18);
  }

  // ---- markers stamped into pixels (many agents) ------------------------------------------

  const rgbaPx = (r, g, b) => ((255 << 24) | (b << 16) | (g << 8) | r) >>> 0; // RGBA bytes as a little-endian uint32
  const BLUE_PX = rgbaPx(31, 119, 180), ORANGE_PX = rgbaPx(255, 127, 14), RED_PX = rgbaPx(214, 39, 40), GREY_PX = rgbaPx(136, 136, 136);
  const stamps = new Map();
  // the pixel offsets [dx0, dy0, dx1, dy1, ...] of a marker: "disc" (radius R px), "ring"
  // (radius R, 1 px wide) or "cross" (arms R px, 3 px wide)
  function stampOf(kind, R) {
    const key = kind + R;
    if (stamps.has(key)) return stamps.get(key);
    const out = [];
    const m = Math.ceil(R + 2);
    for (let y = -m; y <= m; y++) {
      for (let x = -m; x <= m; x++) {
        const d = Math.hypot(x, y);
        const on = kind === "disc" ? d <= R : kind === "ring" ? Math.abs(d - R) <= 0.6 : Math.abs(x) <= R && (Math.abs(x - y) <= 1 || Math.abs(x + y) <= 1);
        if (on) out.push(x, y);
      }
    }
    const offs = Int16Array.from(out);
    stamps.set(key, offs);
    return offs;
  }

  // the canvas's pixels, to stamp markers into and put back
  function pixels(ctx) {
    const W = ctx.canvas.width, H = ctx.canvas.height;
    const img = ctx.getImageData(0, 0, W, H);
    const px = new Uint32Array(img.data.buffer);
    const m = 16; // no stamp reaches further from its centre, px
    return {
      stamp(offs, u, w, colour) {
        const cu = Math.round(u), cw = Math.round(w), n = offs.length;
        if (cu >= m && cu < W - m && cw >= m && cw < H - m) { // wholly inside: no checks
          const c = cw * W + cu;
          for (let k = 0; k < n; k += 2) px[c + offs[k + 1] * W + offs[k]] = colour;
          return;
        }
        for (let k = 0; k < n; k += 2) {
          const x = cu + offs[k], y = cw + offs[k + 1];
          if (x >= 0 && x < W && y >= 0 && y < H) px[y * W + x] = colour;
        }
      },
      put() { ctx.putImageData(img, 0, 0); },
    };
  }

  // the live agents: planned (blue dot) joined to reported (orange ring; red in a violation,
  // a grey cross when lost); drawn as paths up to VECTOR_AGENTS agents, stamped beyond
  function drawLive(ctx, r) {
    const L = state.live;
    if (!L) return;
    const t0 = performance.now();
    const now = t0;
    const agents = Object.entries(L.agents);
    if (agents.length > VECTOR_AGENTS) {
      // small markers (a dense swarm's agents are a few pixels apart); the lost and the
      // violating stamped last, on top of their neighbours
      const dot = stampOf("disc", 1), ring = stampOf("ring", 2), cross = stampOf("cross", 3);
      const far = [], lostAt = [], hotAt = [];
      const px = pixels(ctx);
      const v = state.view; // toPixel, inlined: 10,000 agents, two points each
      const connected = L.connected;
      for (const id in L.agents) {
        const a = L.agents[id];
        let pu = NaN, pw = NaN;
        const sp = a.sp_pos, p = a.pos;
        if (sp) {
          pu = v.ox + (sp[0] - v.x0) * v.scale; pw = v.oy + (v.y1 - sp[1]) * v.scale;
          px.stamp(dot, pu, pw, BLUE_PX);
        }
        if (!p) continue;
        const u = v.ox + (p[0] - v.x0) * v.scale, w = v.oy + (v.y1 - p[1]) * v.scale;
        if (Math.abs(u - pu) + Math.abs(w - pw) > 3) far.push(pu, pw, u, w); // (false for NaN)
        if (a.alive === false || (connected && now - a.seen > LOST_AFTER_MS)) lostAt.push(u, w);
        else if (now - (a.violationAt || -1e12) < VIOLATION_HIGHLIGHT_MS) hotAt.push(u, w);
        else px.stamp(ring, u, w, ORANGE_PX);
      }
      for (let k = 0; k < lostAt.length; k += 2) px.stamp(cross, lostAt[k], lostAt[k + 1], GREY_PX);
      const hotRing = stampOf("disc", 3);
      for (let k = 0; k < hotAt.length; k += 2) px.stamp(hotRing, hotAt[k], hotAt[k + 1], RED_PX);
      px.put();
      if (far.length) { // the lines from setpoint to reported position, where one is visible
        ctx.strokeStyle = "rgba(0,0,0,0.4)"; ctx.lineWidth = 1; ctx.beginPath();
        for (let k = 0; k < far.length; k += 4) { ctx.moveTo(far[k], far[k + 1]); ctx.lineTo(far[k + 2], far[k + 3]); }
        ctx.stroke();
      }
      L.liveDrawMs = performance.now() - t0;
      return;
    }
    for (const [id, a] of agents) {
      const lost = isLost(a, now);
      const viol = now - (a.violationAt || -1e12) < VIOLATION_HIGHLIGHT_MS;
      if (a.sp_pos) {
        const [pu, pw] = toPixel(a.sp_pos[0], a.sp_pos[1]);
        ctx.fillStyle = "#1f77b4"; ctx.beginPath(); ctx.arc(pu, pw, Math.max(2, r * 0.6), 0, 2 * Math.PI); ctx.fill();
        if (a.pos) {
          const [u, w] = toPixel(a.pos[0], a.pos[1]);
          ctx.strokeStyle = "rgba(0,0,0,0.4)"; ctx.lineWidth = 1; ctx.beginPath(); ctx.moveTo(pu, pw); ctx.lineTo(u, w); ctx.stroke();
        }
      }
      if (!a.pos) continue;
      const [u, w] = toPixel(a.pos[0], a.pos[1]);
      if (lost) {
        ctx.strokeStyle = "#888"; ctx.lineWidth = 3;
        ctx.beginPath(); ctx.moveTo(u - 7, w - 7); ctx.lineTo(u + 7, w + 7); ctx.moveTo(u + 7, w - 7); ctx.lineTo(u - 7, w + 7); ctx.stroke();
      } else {
        ctx.strokeStyle = viol ? "#d62728" : "#ff7f0e"; ctx.lineWidth = viol ? 4 : 2.5;
        ctx.beginPath(); ctx.arc(u, w, r + 3, 0, 2 * Math.PI); ctx.stroke();
      }
      if (agents.length <= LIVE_LABELS) {
        ctx.fillStyle = "#333"; ctx.font = "10px sans-serif"; ctx.textAlign = "left";
        ctx.fillText(id, u + r + 4, w - r - 2);
      }
    }
    L.liveDrawMs = performance.now() - t0;
  }

  function drawChart() {
    const cv = $("chart");
    const wantH = state.series && state.series.zlo ? 450 : 300;
    if (cv.height !== wantH) cv.height = wantH;
    const ctx = cv.getContext("2d");
    ctx.clearRect(0, 0, cv.width, cv.height);
    ctx.fillStyle = "#fff"; ctx.fillRect(0, 0, cv.width, cv.height);
    if (!state.series || !state.samples) return;
    const plan = state.plan;
    const lim = plan.scenario.limits;
    const ts = state.samples.t;
    const T = ts[ts.length - 1] || 1;
    const left = 48, right = cv.width - 10;
    const panels = [
      { top: 10, h: 120, ys: state.series.act, lines: plan.dim === 2 ? [[lim.max_force_N, "max force"]] : [[lim.max_thrust_N, "max thrust"], [lim.min_thrust_N, "min thrust"]],
        label: plan.dim === 2 ? "force (N)" : "thrust (N)",
        worst: plan.dim === 2 ? [[plan.certificate.max_force_t_s, plan.certificate.max_force_N]] : [[plan.certificate.max_thrust_t_s, plan.certificate.max_thrust_N]] },
    ];
    if (state.series.sep) {
      panels.push({ top: 160, h: 110, ys: state.series.sep, lines: [[lim.min_separation_m, "min separation"]], label: "closest pair (m)",
        worst: [[plan.certificate.min_separation_t_s, plan.certificate.min_separation_m]] });
    }
    if (state.series.zlo) {
      const zr = plan.scenario.domain && plan.scenario.domain.z_range;
      panels.push({ top: panels[panels.length - 1].top + 150, h: 110, ys: state.series.zhi, ys2: state.series.zlo,
        lines: zr ? [[zr[1], "domain top"]] : [], label: "altitude of the swarm, lowest and highest (m)", worst: [] });
    }
    const X = (t) => left + (t / T) * (right - left);
    for (const p of panels) {
      const vals = p.ys.concat(p.lines.map((l) => l[0]).filter((v) => v !== null && v !== undefined));
      const y1 = Math.max(...vals) * 1.08 || 1;
      const Y = (v) => p.top + p.h - (v / y1) * p.h;
      ctx.strokeStyle = "#999"; ctx.lineWidth = 1; ctx.strokeRect(left, p.top, right - left, p.h);
      ctx.fillStyle = "#333"; ctx.font = "11px sans-serif"; ctx.textAlign = "left";
      ctx.fillText(p.label, left + 4, p.top + 12);
      ctx.textAlign = "right";
      ctx.fillText(y1.toPrecision(3), left - 3, p.top + 9); ctx.fillText("0", left - 3, p.top + p.h);
      for (const [v, name] of p.lines) {
        if (v === null || v === undefined) continue;
        ctx.strokeStyle = "#d62728"; ctx.setLineDash([5, 4]);
        ctx.beginPath(); ctx.moveTo(left, Y(v)); ctx.lineTo(right, Y(v)); ctx.stroke(); ctx.setLineDash([]);
        ctx.fillStyle = "#d62728"; ctx.textAlign = "right"; ctx.fillText(`${name} ${v}`, right - 4, Y(v) - 3);
      }
      for (const ys of [p.ys, p.ys2]) {
        if (!ys) continue;
        ctx.strokeStyle = "#1f77b4"; ctx.lineWidth = 1.5; ctx.beginPath();
        ys.forEach((v, k) => { if (k) ctx.lineTo(X(ts[k]), Y(v)); else ctx.moveTo(X(ts[k]), Y(v)); });
        ctx.stroke();
      }
      for (const [tw, vw] of p.worst) {
        if (tw === null || tw === undefined || vw === null || vw === undefined) continue;
        ctx.fillStyle = "#d62728"; ctx.beginPath();
        ctx.moveTo(X(tw) - 5, Y(vw) - 8); ctx.lineTo(X(tw) + 5, Y(vw) - 8); ctx.lineTo(X(tw), Y(vw)); ctx.closePath(); ctx.fill();
      }
    }
    ctx.fillStyle = "#333"; ctx.textAlign = "center";
    ctx.fillText("t (s)", (left + right) / 2, cv.height - 4);
    ctx.fillText("0", left, cv.height - 16); ctx.fillText(T.toFixed(2), right - 10, cv.height - 16);
    ctx.strokeStyle = "#333"; ctx.lineWidth = 1;
    const tc = Math.min(Math.max(state.t - planOffset(), 0), T);
    ctx.beginPath(); ctx.moveTo(X(tc), 8); ctx.lineTo(X(tc), cv.height - 24); ctx.stroke();
  }

  function fillCertificate() {
    const c = state.plan.certificate;
    const v = $("cert-verdict");
    v.textContent = c.ok ? "safe for all t" : "NOT SAFE";
    v.className = "badge " + (c.ok ? "ok" : "bad");
    const tb = $("cert-table").querySelector("tbody");
    tb.innerHTML = "";
    for (const row of worst()) {
      const tr = document.createElement("tr");
      tr.dataset.t = row.t;
      const cells = [row.label, `${Number(row.value).toPrecision(4)} ${row.unit}`,
        row.t === null || row.t === undefined ? "" : `t = ${Number(row.t).toFixed(3)} s`, row.extra ? row.extra.text || "" : ""];
      for (const text of cells) { const td = document.createElement("td"); td.textContent = text; tr.appendChild(td); }
      if (row.t !== null && row.t !== undefined) tr.addEventListener("click", () => setTime(Number(row.t) + planOffset()));
      tb.appendChild(tr);
    }
    for (const viol of c.violations || []) {
      const tr = document.createElement("tr");
      tr.className = "violated";
      const td = document.createElement("td"); td.colSpan = 4;
      td.textContent = `${viol.constraint} ${viol.status}: ${viol.value} vs ${viol.limit} at t = ${viol.t_s} s (${viol.binding}); fix: ${viol.fix}`;
      tr.appendChild(td); tb.appendChild(tr);
    }
  }

  function placeWorstMarks() {
    const marks = $("worst-marks");
    marks.innerHTML = "";
    const slider = $("time");
    const T = state.flight.T || 1;
    const off = planOffset();
    const w = slider.offsetWidth || 600;
    const left = slider.offsetLeft;
    for (const row of worst()) {
      if (row.t === null || row.t === undefined) continue;
      if (row.t + off < 0 || row.t + off > T) continue; // not flown (a stop cut the plan short)
      const s = document.createElement("span");
      s.title = `${row.label} ${Number(row.value).toPrecision(4)} ${row.unit} at t = ${Number(row.t).toFixed(3)} s`;
      s.style.left = `${left + 7 + ((row.t + off) / T) * (w - 14)}px`;
      s.addEventListener("click", () => setTime(Number(row.t) + off));
      marks.appendChild(s);
    }
  }

  // ---- time --------------------------------------------------------------------------------

  // t: flight time, s (since the first plan version's start; the plan's own t before a start)
  // (map: false leaves the map's redraw to the next animation frame, as the live view does)
  function setTime(t, map = true) {
    if (!state.mission || !state.samples || !state.flight) return;
    const T = state.flight.T;
    state.t = Math.min(Math.max(t, 0), T);
    $("time").value = String(Math.round((state.t / T) * 1000));
    $("time-label").textContent = `t = ${state.t.toFixed(2)} s`;
    if (map) draw();
    drawChart();
    moveTimelineCursor();
  }

  function frame(now) {
    if (state.playing) {
      const dt = state.lastFrame === null ? 0 : (now - state.lastFrame) / 1000;
      state.lastFrame = now;
      let t = state.t + dt;
      if (t >= state.flight.T) { t = state.flight.T; state.playing = false; $("play").textContent = "play"; }
      setTime(t);
    } else if (state.live && (state.live.dirty || now - (state.live.drawnAt || 0) >= LIVE_REDRAW_MS)) {
      liveDraw(); // a new frame, or keeping lost/violation highlights current
    }
    requestAnimationFrame(frame);
  }

  function togglePlay() {
    if (!state.mission || !state.flight) return;
    state.playing = !state.playing;
    if (state.playing && state.t >= state.flight.T) state.t = 0;
    state.lastFrame = null;
    $("play").textContent = state.playing ? "pause" : "play";
  }

  // ---- live --------------------------------------------------------------------------------

  // the map redrawn for the live view, timed (viewer.state.live.drawMs: the whole map, ms)
  function liveDraw() {
    const L = state.live;
    const t0 = performance.now();
    draw();
    if (!L) return;
    L.drawMs = performance.now() - t0;
    L.drawTimes.push(L.drawMs);
    if (L.drawTimes.length > 100) L.drawTimes.shift();
    L.drawnAt = t0;
    L.dirty = false;
    // the table too, now and then: an agent silent for LOST_AFTER_MS is lost though no event came
    if (t0 - (L.tableAt || 0) > 1000) scheduleTable();
  }

  function isLost(a, now) {
    if (a.alive === false) return true;
    return state.live && state.live.connected && now - a.seen > LOST_AFTER_MS;
  }

  function startLive() {
    stopLive();
    if (!state.id) return;
    // ids: the stream's agent ids by index (each frame names only the ids it adds); states: the
    // state names that frames give by code (from hello); frames, messages: frames and samples
    // received; drawTimes: the last 100 live redraws of the map, ms
    const L = { agents: {}, ids: [], states: [], violations: [], connected: false, lastT: null, messages: 0, frames: 0, dirty: false, drawTimes: [] };
    state.live = L;
    $("live-status").textContent = "connecting to live telemetry...";
    const src = new EventSource(`/missions/${state.id}/live?rate_hz=${LIVE_RATE_HZ}`);
    L.source = src;
    src.addEventListener("hello", (ev) => {
      const h = JSON.parse(ev.data);
      L.ids = []; // a new stream (also after a reconnect) names its ids afresh
      L.states = h.states || [];
      L.connected = true;
      $("live-status").textContent = "live: waiting for telemetry";
    });
    src.addEventListener("frame", (ev) => onFrame(JSON.parse(ev.data)));
    src.addEventListener("violation", (ev) => onViolation(JSON.parse(ev.data)));
    src.addEventListener("alive", (ev) => {
      const m = JSON.parse(ev.data);
      const a = agentRow(m.agent);
      a.alive = m.alive;
      a.seen = performance.now();
      scheduleTable(); // (a fleet's tokens come in a burst: one table per 100 ms, not per token)
    });
    src.onerror = () => {
      L.connected = false;
      $("live-status").textContent = "live telemetry unavailable (retrying)";
    };
  }

  function stopLive() {
    if (state.live && state.live.source) state.live.source.close();
    state.live = null;
    $("live-status").textContent = "";
    $("live-table").querySelector("tbody").innerHTML = "";
    $("violations").innerHTML = '<li class="muted">none</li>';
  }

  function agentRow(id) {
    const L = state.live;
    if (!L.agents[id]) L.agents[id] = { seen: performance.now(), alive: true };
    return L.agents[id];
  }

  // one frame of the live stream: the newest sample of each agent that reported since the last
  // frame, as columns (service/api/viewer.py LatestSamples.take; positions in mm)
  function onFrame(f) {
    const L = state.live;
    if (!L) return;
    const t0 = performance.now();
    for (const id of f.new_ids) L.ids.push(id);
    const index = []; // the samples' agent indices, from runs [start, count, ...]
    for (let r = 0; r < f.runs.length; r += 2) for (let i = f.runs[r]; i < f.runs[r] + f.runs[r + 1]; i++) index.push(i);
    const n = index.length;
    const dim = n ? f.pos_mm.length / n : 2;
    const seen = performance.now();
    for (let k = 0; k < n; k++) {
      const a = agentRow(L.ids[index[k]]);
      const pos = new Array(dim), sp = new Array(dim);
      for (let j = 0; j < dim; j++) {
        const mm = f.pos_mm[k * dim + j];
        pos[j] = mm / 1000;
        sp[j] = (mm + f.dsp_mm[k * dim + j]) / 1000;
      }
      a.pos = pos; a.sp_pos = sp; a.err = f.err_mm[k] / 1000;
      a.state = L.states[f.state[k]] || String(f.state[k]);
      a.t_unix_s = f.t_unix_s + f.t_ms[k] / 1000;
      a.seen = seen; a.alive = true;
    }
    L.messages += n;
    L.frames++;
    L.refused = f.refused;
    L.frameMs = performance.now() - t0; // decoding the frame, ms
    L.dirty = true;
    const start = state.flight && state.flight.origin_unix_s !== null ? state.flight.origin_unix_s : state.mission.start_time_unix_s;
    if (n && start !== null && start !== undefined && (L.lastT === null || f.t_unix_s > L.lastT)) {
      L.lastT = f.t_unix_s;
      if (!state.playing) setTime(f.t_unix_s - start, false); // the map: at the next animation frame
    }
    scheduleTable();
  }

  function onViolation(v) {
    const L = state.live;
    if (!L) return;
    L.violations.push(v);
    for (const id of v.agents || []) agentRow(id).violationAt = performance.now();
    const ul = $("violations");
    if (L.violations.length === 1) ul.innerHTML = "";
    const li = document.createElement("li");
    li.className = "v";
    li.textContent = `${v.check}: ${v.message}`;
    ul.prepend(li);
    scheduleTable();
  }

  let tablePending = false;
  function scheduleTable() {
    if (tablePending) return;
    tablePending = true;
    setTimeout(() => { tablePending = false; renderLiveTable(); }, 100);
  }

  const fmt = (p) => (p ? "(" + p.map((v) => v.toFixed(2)).join(", ") + ")" : "");

  function renderLiveTable() {
    const L = state.live;
    if (!L) return;
    L.tableAt = performance.now();
    const tb = $("live-table").querySelector("tbody");
    const now = performance.now();
    const ids = Object.keys(L.agents).sort();
    let lost = 0;
    const lostIds = [], violIds = [], okIds = [];
    for (const id of ids) {
      const a = L.agents[id];
      if (isLost(a, now)) { lost++; lostIds.push(id); }
      else if (now - (a.violationAt || -1e12) < VIOLATION_HIGHLIGHT_MS) violIds.push(id);
      else okIds.push(id);
    }
    const shown = lostIds.concat(violIds, okIds).slice(0, LIVE_TABLE_ROWS);
    tb.innerHTML = "";
    for (const id of shown) {
      const a = L.agents[id];
      const isL = isLost(a, now);
      const isV = now - (a.violationAt || -1e12) < VIOLATION_HIGHLIGHT_MS;
      const tr = document.createElement("tr");
      tr.dataset.agent = id;
      tr.className = isL ? "lost" : isV ? "violation" : "";
      const status = isL ? "lost" : isV ? "violation" : "ok";
      for (const text of [id, a.state || "", fmt(a.pos), fmt(a.sp_pos), a.err === undefined ? "" : a.err.toFixed(3), status]) {
        const td = document.createElement("td"); td.textContent = text; tr.appendChild(td);
      }
      tb.appendChild(tr);
    }
    if (ids.length > shown.length) {
      const tr = document.createElement("tr");
      tr.className = "more";
      const td = document.createElement("td"); td.colSpan = 6;
      td.textContent = `... and ${ids.length - shown.length} more agents (every agent is drawn on the map; the lost and the violating are listed first)`;
      tr.appendChild(td); tb.appendChild(tr);
    }
    const nv = L.violations.length;
    $("live-status").textContent = `live: ${ids.length} agents reporting, ${lost} lost, ${nv} violation${nv === 1 ? "" : "s"}`;
  }

  // ---- wiring ------------------------------------------------------------------------------

  async function startMission() {
    try {
      await api("POST", `/missions/${state.id}/start`);
      await loadMissions();
      const id = state.id;
      await openMission(id);
      $("live-toggle").checked = true;
      startLive();
    } catch (e) {
      $("live-status").textContent = "cannot start: " + plainError(e);
    }
  }

  window.addEventListener("DOMContentLoaded", () => {
    // the 3-D view's module may load after the first frame: draw again once it is there
    window.addEventListener("viewer3d-ready", () => { if (state.samples && state.flight) draw(); });
    $("refresh").addEventListener("click", loadMissions);
    $("submit-form").addEventListener("submit", submitScenario);
    $("play").addEventListener("click", togglePlay);
    $("time").addEventListener("input", (ev) => {
      state.playing = false; $("play").textContent = "play";
      setTime((Number(ev.target.value) / 1000) * state.flight.T);
    });
    $("start").addEventListener("click", startMission);
    $("live-toggle").addEventListener("change", (ev) => (ev.target.checked ? startLive() : stopLive()));
    window.addEventListener("resize", () => { if (state.mission && state.flight) { placeWorstMarks(); renderTimeline(); } });
    const hash = location.hash.replace(/^#/, "");
    loadMissions().then(() => { if (hash) openMission(hash); });
    window.addEventListener("hashchange", () => {
      const id = location.hash.replace(/^#/, "");
      if (id && id !== state.id) loadMissions().then(() => openMission(id));
    });
    requestAnimationFrame(frame);
  });

  window.viewer = { state, positionsAt, boxAt, poseAt, flightAt, planStop, toPixel, setTime, openMission, loadMissions, togglePlay, renderLiveTable, onFrame, liveDraw };
})();
