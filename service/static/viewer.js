// Continuum Fleet viewer: plain JavaScript, no build step, no external fetches.
//
// Reads the mission server's API (same origin): GET /missions, /missions/{id}, /plan and
// /samples?format=json (positions come from the server's onboard evaluator; between two samples
// they are interpolated linearly), POST /missions and /missions/{id}/start with the token, and
// the live stream GET /missions/{id}/live (server-sent events).  State for tests and the curious
// is in window.viewer.
"use strict";

(function () {
  const $ = (id) => document.getElementById(id);
  const G = 9.80665; // m/s^2, as service.scenario.GRAVITY_MPS2
  const TARGET_SAMPLES = 400; // time samples fetched per mission
  const MAX_AGENT_SAMPLES = 150000; // samples x agents fetched (the server's JSON limit is 200000)
  const LOST_AFTER_MS = 2000; // an agent silent this long while the stream is up is lost
  const VIOLATION_HIGHLIGHT_MS = 3000;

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
    try {
      const [mission, plan] = await Promise.all([
        api("GET", `/missions/${id}`),
        api("GET", `/missions/${id}/plan`),
      ]);
      state.mission = mission;
      state.plan = plan;
      const T = mission.duration_s;
      const n = Math.max(mission.n_agents, 1);
      const K = Math.max(2, Math.min(TARGET_SAMPLES, Math.floor(MAX_AGENT_SAMPLES / n)));
      const dt = T / (K - 1);
      state.samples = await api("GET", `/missions/${id}/samples?dt=${dt}&format=json`);
      prepare();
      showMission();
      setTime(0);
      if (mission.state === "started") { $("live-toggle").checked = true; startLive(); }
    } catch (e) {
      $("mission-title").textContent = "cannot show this mission: " + plainError(e);
    }
  }

  function showMission() {
    const m = state.mission;
    $("mission-title").textContent = `${m.name} (${m.id})`;
    const st = $("mission-state");
    st.textContent = m.state;
    st.className = "badge " + m.state;
    $("start").disabled = m.state !== "planned";
    fillCertificate();
    drawChart();
  }

  // Solve the affine map x = Q X + D in the horizontal plane from three agents' samples (exact
  // for a motion map; x(0) = X), then carry the start box's corners with it.
  function prepare() {
    const S = state.samples;
    const x0 = S.x[0];
    const N = x0.length;
    const dim = state.plan.dim;
    const idx = pickAffineBasis(x0);
    const sc = state.plan.scenario;
    const corners0 = boxCorners(sc.start.center, sc.start.size, deg(sc.start.yaw_deg || 0));
    state.box = S.x.map((xk) => {
      if (!idx) return null;
      const [i, j, k] = idx;
      const A = [[x0[j][0] - x0[i][0], x0[k][0] - x0[i][0]], [x0[j][1] - x0[i][1], x0[k][1] - x0[i][1]]];
      const B = [[xk[j][0] - xk[i][0], xk[k][0] - xk[i][0]], [xk[j][1] - xk[i][1], xk[k][1] - xk[i][1]]];
      const Q = mul2(B, inv2(A));
      const D = [xk[i][0] - Q[0][0] * x0[i][0] - Q[0][1] * x0[i][1],
                 xk[i][1] - Q[1][0] * x0[i][0] - Q[1][1] * x0[i][1]];
      return corners0.map(([px, py]) => [Q[0][0] * px + Q[0][1] * py + D[0], Q[1][0] * px + Q[1][1] * py + D[1]]);
    });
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

  function pickAffineBasis(x0) {
    const N = x0.length;
    if (N < 3) return null;
    let best = null;
    let bestArea = 0;
    const limit = Math.min(N, 64);
    for (let j = 1; j < limit; j++) {
      for (let k = j + 1; k < limit; k++) {
        const area = Math.abs((x0[j][0] - x0[0][0]) * (x0[k][1] - x0[0][1]) - (x0[k][0] - x0[0][0]) * (x0[j][1] - x0[0][1]));
        if (area > bestArea) { bestArea = area; best = [0, j, k]; }
      }
    }
    return bestArea > 1e-9 ? best : null;
  }

  const inv2 = (A) => {
    const d = A[0][0] * A[1][1] - A[0][1] * A[1][0];
    return [[A[1][1] / d, -A[0][1] / d], [-A[1][0] / d, A[0][0] / d]];
  };
  const mul2 = (A, B) => [
    [A[0][0] * B[0][0] + A[0][1] * B[1][0], A[0][0] * B[0][1] + A[0][1] * B[1][1]],
    [A[1][0] * B[0][0] + A[1][1] * B[1][0], A[1][0] * B[0][1] + A[1][1] * B[1][1]],
  ];
  const deg = (d) => (d * Math.PI) / 180;

  function boxCorners(center, size, yaw) {
    const c = Math.cos(yaw), s = Math.sin(yaw);
    const hx = size[0] / 2, hy = size[1] / 2;
    return [[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]].map(([u, v]) => [center[0] + c * u - s * v, center[1] + s * u + c * v]);
  }

  // sample index and fraction for time t (s)
  function locate(t) {
    const ts = state.samples.t;
    if (t <= ts[0]) return [0, 0];
    const K = ts.length;
    if (t >= ts[K - 1]) return [K - 2, 1];
    let lo = 0, hi = K - 1;
    while (hi - lo > 1) {
      const mid = (lo + hi) >> 1;
      if (ts[mid] <= t) lo = mid; else hi = mid;
    }
    return [lo, (t - ts[lo]) / (ts[lo + 1] - ts[lo])];
  }

  function lerp(a, b, f) {
    return a.map((v, i) => v + f * (b[i] - v));
  }

  // every agent's planned position at t (s): [N][dim], m
  function positionsAt(t) {
    const S = state.samples;
    if (S.t.length < 2) return S.x[0];
    const [k, f] = locate(t);
    return S.x[k].map((p, n) => lerp(p, S.x[k + 1][n], f));
  }

  function boxAt(t) {
    if (!state.box || !state.box[0]) return null;
    if (state.box.length < 2) return state.box[0];
    const [k, f] = locate(t);
    return state.box[k].map((p, i) => lerp(p, state.box[k + 1][i], f));
  }

  // ---- drawing -----------------------------------------------------------------------------

  function fitView() {
    const sc = state.plan.scenario;
    const pts = [];
    if (sc.domain) pts.push(...sc.domain.polygon);
    for (const ob of sc.obstacles || []) pts.push(...ob.polygon);
    pts.push(...boxCorners(sc.start.center, sc.start.size, deg(sc.start.yaw_deg || 0)));
    if (sc.goal.size) pts.push(...boxCorners(sc.goal.center, sc.goal.size, deg(sc.goal.yaw_deg || 0)));
    else pts.push(sc.goal.center);
    for (const b of state.box || []) if (b) pts.push(...b);
    for (const xk of [state.samples.x[0], state.samples.x[state.samples.x.length - 1]]) pts.push(...xk);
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

  function draw() {
    const cv = $("map");
    const ctx = cv.getContext("2d");
    ctx.clearRect(0, 0, cv.width, cv.height);
    ctx.fillStyle = "#ffffff";
    ctx.fillRect(0, 0, cv.width, cv.height);
    if (!state.samples) return;
    const sc = state.plan.scenario;
    const c = state.plan.certificate;
    const t = state.t;
    const near = (tw) => tw !== null && tw !== undefined && Math.abs(t - tw) <= Math.max(0.02, state.mission.duration_s / 200);
    if (sc.domain) {
      pathPoly(ctx, sc.domain.polygon);
      ctx.setLineDash([8, 5]); ctx.strokeStyle = "#222"; ctx.lineWidth = 1.5; ctx.stroke(); ctx.setLineDash([]);
    }
    const labels = new Map(); // stacked prisms share a footprint: one label lists them all
    for (const ob of sc.obstacles || []) {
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
    pathPoly(ctx, boxCorners(sc.start.center, sc.start.size, deg(sc.start.yaw_deg || 0)));
    ctx.strokeStyle = "#2ca02c"; ctx.lineWidth = 2; ctx.stroke();
    if (sc.goal.size) {
      pathPoly(ctx, boxCorners(sc.goal.center, sc.goal.size, deg(sc.goal.yaw_deg || 0)));
      ctx.setLineDash([6, 3]); ctx.strokeStyle = "#d62728"; ctx.lineWidth = 2; ctx.stroke(); ctx.setLineDash([]);
    } else {
      const [u, w] = toPixel(sc.goal.center[0], sc.goal.center[1]);
      ctx.strokeStyle = "#d62728"; ctx.lineWidth = 2;
      ctx.beginPath(); ctx.moveTo(u - 6, w - 6); ctx.lineTo(u + 6, w + 6); ctx.moveTo(u + 6, w - 6); ctx.lineTo(u - 6, w + 6); ctx.stroke();
    }
    // the route of the box's centre
    if (state.box && state.box[0]) {
      ctx.beginPath();
      state.box.forEach((b, k) => {
        const cx = (b[0][0] + b[2][0]) / 2, cy = (b[0][1] + b[2][1]) / 2;
        const [u, w] = toPixel(cx, cy);
        if (k) ctx.lineTo(u, w); else ctx.moveTo(u, w);
      });
      ctx.strokeStyle = "rgba(31,119,180,0.45)"; ctx.lineWidth = 1.5; ctx.stroke();
      // where the worst clearance occurs: the box then, dashed red
      for (const tw of [c.min_obstacle_clearance_t_s, c.min_domain_clearance_t_s]) {
        if (tw === null || tw === undefined) continue;
        pathPoly(ctx, boxAt(tw));
        ctx.setLineDash([4, 3]); ctx.strokeStyle = "rgba(214,39,40,0.8)"; ctx.lineWidth = 1.2; ctx.stroke(); ctx.setLineDash([]);
      }
      pathPoly(ctx, boxAt(t));
      ctx.strokeStyle = "#1f77b4"; ctx.lineWidth = 1.5; ctx.stroke();
    }
    // the planned swarm
    const xs = positionsAt(t);
    const N = xs.length;
    const r = Math.max(2, Math.min(6, 120 / Math.sqrt(N)));
    ctx.fillStyle = "#1f77b4";
    for (const p of xs) {
      const [u, w] = toPixel(p[0], p[1]);
      ctx.beginPath(); ctx.arc(u, w, r, 0, 2 * Math.PI); ctx.fill();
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
    ctx.fillText(`t = ${t.toFixed(2)} s` + (state.plan.dim === 3 ? "   (top view, x east, y north)" : ""), 8, 18);
  }

  function drawLive(ctx, r) {
    const L = state.live;
    if (!L) return;
    const now = performance.now();
    for (const [id, a] of Object.entries(L.agents)) {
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
      ctx.fillStyle = "#333"; ctx.font = "10px sans-serif"; ctx.textAlign = "left";
      ctx.fillText(id, u + r + 4, w - r - 2);
    }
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
    ctx.beginPath(); ctx.moveTo(X(state.t), 8); ctx.lineTo(X(state.t), cv.height - 24); ctx.stroke();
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
      if (row.t !== null && row.t !== undefined) tr.addEventListener("click", () => setTime(Number(row.t)));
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
    const T = state.mission.duration_s || 1;
    const w = slider.offsetWidth || 600;
    const left = slider.offsetLeft;
    for (const row of worst()) {
      if (row.t === null || row.t === undefined) continue;
      const s = document.createElement("span");
      s.title = `${row.label} ${Number(row.value).toPrecision(4)} ${row.unit} at t = ${Number(row.t).toFixed(3)} s`;
      s.style.left = `${left + 7 + (row.t / T) * (w - 14)}px`;
      s.addEventListener("click", () => setTime(Number(row.t)));
      marks.appendChild(s);
    }
  }

  // ---- time --------------------------------------------------------------------------------

  function setTime(t) {
    if (!state.mission || !state.samples) return;
    const T = state.mission.duration_s;
    state.t = Math.min(Math.max(t, 0), T);
    $("time").value = String(Math.round((state.t / T) * 1000));
    $("time-label").textContent = `t = ${state.t.toFixed(2)} s`;
    draw();
    drawChart();
  }

  function frame(now) {
    if (state.playing) {
      const dt = state.lastFrame === null ? 0 : (now - state.lastFrame) / 1000;
      state.lastFrame = now;
      let t = state.t + dt;
      if (t >= state.mission.duration_s) { t = state.mission.duration_s; state.playing = false; $("play").textContent = "play"; }
      setTime(t);
    } else if (state.live) {
      draw(); // keeps lost/violation highlights current
    }
    requestAnimationFrame(frame);
  }

  function togglePlay() {
    if (!state.mission) return;
    state.playing = !state.playing;
    if (state.playing && state.t >= state.mission.duration_s) state.t = 0;
    state.lastFrame = null;
    $("play").textContent = state.playing ? "pause" : "play";
  }

  // ---- live --------------------------------------------------------------------------------

  function isLost(a, now) {
    if (a.alive === false) return true;
    return state.live && state.live.connected && now - a.seen > LOST_AFTER_MS;
  }

  function startLive() {
    stopLive();
    if (!state.id) return;
    const L = { agents: {}, violations: [], connected: false, lastT: null, messages: 0 };
    state.live = L;
    $("live-status").textContent = "connecting to live telemetry...";
    const src = new EventSource(`/missions/${state.id}/live`);
    L.source = src;
    src.addEventListener("hello", () => { L.connected = true; $("live-status").textContent = "live: waiting for telemetry"; });
    src.addEventListener("telemetry", (ev) => onTelemetry(JSON.parse(ev.data)));
    src.addEventListener("violation", (ev) => onViolation(JSON.parse(ev.data)));
    src.addEventListener("alive", (ev) => {
      const m = JSON.parse(ev.data);
      const a = agentRow(m.agent);
      a.alive = m.alive;
      a.seen = performance.now();
      renderLiveTable();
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

  function onTelemetry(m) {
    const L = state.live;
    if (!L) return;
    L.messages++;
    const a = agentRow(m.agent);
    Object.assign(a, { pos: m.pos, sp_pos: m.sp_pos, err: m.err_m, state: m.state, t_unix_s: m.t_unix_s, seen: performance.now(), alive: true });
    const start = state.mission.start_time_unix_s;
    if (start !== null && start !== undefined && (L.lastT === null || m.t_unix_s > L.lastT)) {
      L.lastT = m.t_unix_s;
      if (!state.playing) setTime(m.t_unix_s - start);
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
    const tb = $("live-table").querySelector("tbody");
    const now = performance.now();
    const ids = Object.keys(L.agents).sort();
    let lost = 0;
    tb.innerHTML = "";
    for (const id of ids) {
      const a = L.agents[id];
      const isL = isLost(a, now);
      const isV = now - (a.violationAt || -1e12) < VIOLATION_HIGHLIGHT_MS;
      lost += isL ? 1 : 0;
      const tr = document.createElement("tr");
      tr.dataset.agent = id;
      tr.className = isL ? "lost" : isV ? "violation" : "";
      const status = isL ? "lost" : isV ? "violation" : "ok";
      for (const text of [id, a.state || "", fmt(a.pos), fmt(a.sp_pos), a.err === undefined ? "" : a.err.toFixed(3), status]) {
        const td = document.createElement("td"); td.textContent = text; tr.appendChild(td);
      }
      tb.appendChild(tr);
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
    $("refresh").addEventListener("click", loadMissions);
    $("submit-form").addEventListener("submit", submitScenario);
    $("play").addEventListener("click", togglePlay);
    $("time").addEventListener("input", (ev) => {
      state.playing = false; $("play").textContent = "play";
      setTime((Number(ev.target.value) / 1000) * state.mission.duration_s);
    });
    $("start").addEventListener("click", startMission);
    $("live-toggle").addEventListener("change", (ev) => (ev.target.checked ? startLive() : stopLive()));
    window.addEventListener("resize", () => state.mission && placeWorstMarks());
    const hash = location.hash.replace(/^#/, "");
    loadMissions().then(() => { if (hash) openMission(hash); });
    window.addEventListener("hashchange", () => {
      const id = location.hash.replace(/^#/, "");
      if (id && id !== state.id) loadMissions().then(() => openMission(id));
    });
    requestAnimationFrame(frame);
  });

  window.viewer = { state, positionsAt, boxAt, toPixel, setTime, openMission, loadMissions, togglePlay };
})();
