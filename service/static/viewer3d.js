// Continuum Fleet viewer, the 3-D view of a 3-D plan: three.js (vendored in
// /static/vendor/three, no CDN), orbit and zoom with the mouse, and a top, side and free camera.
//
// viewer.js draws the plan's top view as before and hands each frame here
// (window.viewer3d.render): the domain (a wire prism), the obstacles (prisms of their
// footprint and z range), the swarm's containment box, the planned agents (blue), the live
// agents' reported positions (orange; red when violating, grey when lost), the start and goal
// boxes, and the worst margins (the closest pair now, and the certificate's figures beside the
// view).  Plan coordinates are ENU (x east, y north, z up), as three.js is given them with z up.
import * as THREE from "three";
import { OrbitControls } from "/static/vendor/three/OrbitControls.js";

const BLUE = 0x1f77b4, ORANGE = 0xff7f0e, RED = 0xd62728, GREY = 0x7f7f7f;

class View3D {
  constructor(wrap) {
    this.wrap = wrap;
    this.canvas = wrap.querySelector("canvas");
    this.renderer = new THREE.WebGLRenderer({ canvas: this.canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(1);
    this.renderer.setClearColor(0xffffff, 1);
    this.scene = new THREE.Scene();
    this.camera = new THREE.PerspectiveCamera(45, this.canvas.width / this.canvas.height, 0.05, 5000);
    this.camera.up.set(0, 0, 1);
    this.controls = new OrbitControls(this.camera, this.canvas);
    this.controls.addEventListener("change", () => this.draw());
    this.scene.add(new THREE.AmbientLight(0xffffff, 0.75));
    const sun = new THREE.DirectionalLight(0xffffff, 0.9);
    sun.position.set(0.4, -0.6, 1.0);
    this.scene.add(sun);
    this.static = new THREE.Group(); // the plan's geometry (rebuilt per plan)
    this.dynamic = new THREE.Group(); // the swarm now (rebuilt per frame)
    this.scene.add(this.static, this.dynamic);
    this.planKey = null;
    this.bounds = null;
    this.cameraName = "free";
    this.frames = 0;
  }

  // the plan's fixed geometry: domain, obstacles, start and goal boxes; the cameras' target
  setPlan(plan) {
    const key = JSON.stringify([plan.name, plan.scenario.obstacles, plan.scenario.domain, plan.duration_s]);
    if (key === this.planKey) return;
    this.planKey = key;
    this.static.clear();
    const sc = plan.scenario;
    const pts = [];
    const zr = sc.domain && sc.domain.z_range ? sc.domain.z_range : null;
    if (sc.domain) {
      this.static.add(prismEdges(sc.domain.polygon, zr || [0, 1], 0x222222, true));
      pts.push(...sc.domain.polygon.map((p) => [p[0], p[1], zr ? zr[0] : 0], ...[]));
      if (zr) pts.push(...sc.domain.polygon.map((p) => [p[0], p[1], zr[1]]));
    }
    for (const ob of sc.obstacles || []) {
      const z = ob.z_range || (zr ? zr : [0, 10]);
      this.static.add(prismSolid(ob.polygon, z, 0xb0b0b0, 0.55));
      this.static.add(prismEdges(ob.polygon, z, 0x555555, false));
      pts.push(...ob.polygon.map((p) => [p[0], p[1], z[1]]));
    }
    for (const [box, colour] of [[sc.start, 0x2ca02c], [sc.goal, 0x9467bd]]) {
      if (!box || !box.center || !box.size) continue;
      const c = boxCorners3(box.center, box.size, (box.yaw_deg || 0) * Math.PI / 180);
      this.static.add(boxEdges(c, colour, true));
      pts.push(...c);
    }
    this.static.add(groundGrid(pts));
    this.bounds = boundsOf(pts);
    this.setCamera(this.cameraName);
  }

  // the cameras: top (down the z axis), side (from the south), free (orbit from above-south-west)
  setCamera(name) {
    this.cameraName = name;
    const b = this.bounds;
    if (!b) return;
    const c = b.center, r = Math.max(b.radius, 1);
    const d = r / Math.tan((this.camera.fov * Math.PI) / 360) * 1.1;
    const at = { top: [c[0], c[1] - 1e-3 * d, c[2] + d], side: [c[0], c[1] - d, c[2]], free: [c[0] - 0.55 * d, c[1] - 0.75 * d, c[2] + 0.55 * d] }[name] || null;
    if (!at) return;
    this.camera.position.set(...at);
    this.controls.target.set(...c);
    this.controls.update();
    for (const b2 of this.wrap.querySelectorAll("button[data-camera]")) b2.classList.toggle("on", b2.dataset.camera === name);
    this.draw();
  }

  // one frame: snap = {plan, t, planned [[x, y, z]], box [8 corners], live [{pos, state}], worst}
  render(snap) {
    this.setPlan(snap.plan);
    this.dynamic.clear();
    if (snap.box) this.dynamic.add(boxEdges(snap.box, 0x1f77b4, false));
    const r = Math.max(snap.plan.agents.radius_m || 0.01, (this.bounds ? this.bounds.radius : 10) / 250);
    this.dynamic.add(spheres(snap.planned, r, BLUE));
    const live = snap.live || [];
    for (const [colour, which] of [[ORANGE, "ok"], [RED, "violation"], [GREY, "lost"]]) {
      const at = live.filter((a) => a.status === which).map((a) => a.pos);
      if (at.length) this.dynamic.add(spheres(at, r * 1.3, colour));
    }
    const pair = closestPair(snap.planned);
    if (pair) {
      const g = new THREE.BufferGeometry().setFromPoints(pair.map((p) => new THREE.Vector3(...p)));
      this.dynamic.add(new THREE.Line(g, new THREE.LineBasicMaterial({ color: RED })));
    }
    this.snapshot = { t: snap.t, agents: snap.planned.length, live: live.length, closest_m: pair ? dist(pair[0], pair[1]) : null };
    const worst = this.wrap.querySelector("#worst3d");
    if (worst && snap.worst) {
      const now = pair ? `; closest pair now ${dist(pair[0], pair[1]).toFixed(3)} m (red line)` : "";
      worst.textContent = `worst margins (certificate): ${snap.worst.join(", ")}${now}`;
    }
    this.draw();
  }

  draw() {
    this.renderer.render(this.scene, this.camera);
    this.frames += 1;
  }
}

function prismPositions(poly, z) {
  const lo = poly.map((p) => new THREE.Vector3(p[0], p[1], z[0]));
  const hi = poly.map((p) => new THREE.Vector3(p[0], p[1], z[1]));
  return { lo, hi };
}

// the edges of a prism: its bottom ring lo, its top ring hi (THREE.Vector3, in order around)
function ringEdges(lo, hi, colour, dashed, dash) {
  const seg = [];
  for (let i = 0; i < lo.length; i++) {
    const j = (i + 1) % lo.length;
    seg.push(lo[i], lo[j], hi[i], hi[j], lo[i], hi[i]);
  }
  const g = new THREE.BufferGeometry().setFromPoints(seg);
  const m = dashed
    ? new THREE.LineDashedMaterial({ color: colour, dashSize: dash[0], gapSize: dash[1] })
    : new THREE.LineBasicMaterial({ color: colour });
  const lines = new THREE.LineSegments(g, m);
  if (dashed) lines.computeLineDistances();
  return lines;
}

function prismEdges(poly, z, colour, dashed) {
  const { lo, hi } = prismPositions(poly, z);
  return ringEdges(lo, hi, colour, dashed, [0.4, 0.25]);
}

function prismSolid(poly, z, colour, opacity) {
  const shape = new THREE.Shape(poly.map((p) => new THREE.Vector2(p[0], p[1])));
  const g = new THREE.ExtrudeGeometry(shape, { depth: z[1] - z[0], bevelEnabled: false });
  g.translate(0, 0, z[0]);
  const m = new THREE.MeshLambertMaterial({ color: colour, transparent: true, opacity, depthWrite: false });
  return new THREE.Mesh(g, m);
}

function boxCorners3(center, size, yaw) {
  const c = Math.cos(yaw), s = Math.sin(yaw);
  const h = [size[0] / 2, size[1] / 2, (size[2] || 0) / 2];
  const out = [];
  for (const w of [-1, 1]) for (const [u, v] of [[-1, -1], [1, -1], [1, 1], [-1, 1]]) {
    const x = u * h[0], y = v * h[1];
    out.push([center[0] + c * x - s * y, center[1] + s * x + c * y, (center[2] || 0) + w * h[2]]);
  }
  return out;
}

// 8 corners: the bottom ring then the top ring, each in order around
function boxEdges(c, colour, dashed) {
  const V = c.map((p) => new THREE.Vector3(p[0], p[1], p[2]));
  return ringEdges(V.slice(0, 4), V.slice(4), colour, dashed, [0.2, 0.15]);
}

function spheres(points, r, colour) {
  const geo = new THREE.SphereGeometry(r, 12, 8);
  const mat = new THREE.MeshLambertMaterial({ color: colour });
  const mesh = new THREE.InstancedMesh(geo, mat, Math.max(points.length, 1));
  const m = new THREE.Matrix4();
  points.forEach((p, i) => mesh.setMatrixAt(i, m.makeTranslation(p[0], p[1], p[2] || 0)));
  mesh.count = points.length;
  return mesh;
}

function groundGrid(pts) {
  const b = boundsOf(pts);
  const size = Math.max(2, Math.ceil(b.radius * 2.4));
  const grid = new THREE.GridHelper(size, Math.min(size, 60), 0xdddddd, 0xeeeeee);
  grid.rotation.x = Math.PI / 2; // three.js grids lie in x-z; ours in x-y (z up)
  grid.position.set(b.center[0], b.center[1], b.min[2]);
  return grid;
}

function boundsOf(pts) {
  if (!pts.length) return { center: [0, 0, 0], radius: 10, min: [0, 0, 0] };
  const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  for (const p of pts) for (let k = 0; k < 3; k++) { lo[k] = Math.min(lo[k], p[k] || 0); hi[k] = Math.max(hi[k], p[k] || 0); }
  const center = lo.map((v, k) => (v + hi[k]) / 2);
  return { center, radius: Math.max(0.5, dist(lo, hi) / 2), min: lo };
}

function dist(a, b) {
  return Math.hypot(a[0] - b[0], a[1] - b[1], (a[2] || 0) - (b[2] || 0));
}

// the closest pair of points (O(N^2) up to 2,000 points; none beyond: a dense swarm's worst
// pair is in the certificate's figures)
function closestPair(P) {
  if (!P || P.length < 2 || P.length > 2000) return null;
  let best = Infinity, pair = null;
  for (let i = 0; i < P.length; i++) for (let j = i + 1; j < P.length; j++) {
    const d = dist(P[i], P[j]);
    if (d < best) { best = d; pair = [P[i], P[j]]; }
  }
  return pair;
}

let view = null;
window.viewer3d = {
  // draw one frame of a 3-D plan (viewer.js calls it after each top-view frame)
  render(snap) {
    const wrap = document.getElementById("view3d");
    if (!wrap) return;
    wrap.hidden = false;
    if (!view) {
      view = new View3D(wrap);
      for (const b of wrap.querySelectorAll("button[data-camera]")) b.addEventListener("click", () => view.setCamera(b.dataset.camera));
    }
    view.render(snap);
  },
  hide() {
    const wrap = document.getElementById("view3d");
    if (wrap) wrap.hidden = true;
  },
  camera(name) { if (view) view.setCamera(name); },
  get state() { return view ? { camera: view.cameraName, frames: view.frames, ...view.snapshot } : null; },
};
window.dispatchEvent(new Event("viewer3d-ready"));
