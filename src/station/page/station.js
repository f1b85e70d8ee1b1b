// The operator station's page: one EventSource (/events) brings a snapshot and then every
// update; buttons and keys POST /cmd. No framework, no build step.
"use strict";

const R_M = 6371000;
const TELEMETRY_STALE_MS = 1500; // telemetry is 5 Hz by default
const CAMERA_STALE_MS = 2000; // thumbnails are 2 Hz by default
const OFFLINE_AFTER_MS = 3000; // no telemetry for this long: the robot is offline
const TRACE_SPAN_MS = 60000;

const $ = (id) => document.getElementById(id);
const S = {
  threshold: 0.55,
  connected: false, // the page's event stream
  link: { connected: false, error: "connecting" },
  online: null, // robot status
  telemetry: null, teleAt: 0, // data, performance.now() minus the age at receipt
  camera: null, camAt: 0,
  route: [], track: [], mission: null, pending: [],
  trace: [], origin: null, view: null,
  events: [],
};

function now() { return performance.now(); }

// ---------------------------------------------------------------- the event stream
function connect() {
  const es = new EventSource("/events");
  es.onopen = () => { S.connected = true; render(); };
  es.onerror = () => { S.connected = false; render(); }; // EventSource retries by itself
  es.onmessage = (m) => {
    let u;
    try { u = JSON.parse(m.data); } catch (e) { console.warn("bad update", e); return; }
    apply(u);
    render();
  };
}

function apply(u) {
  switch (u.type) {
    case "snapshot":
      S.threshold = u.threshold;
      $("robotid").textContent = u.robot;
      S.link = u.link;
      S.online = u.online;
      S.telemetry = u.telemetry ? u.telemetry.data : null;
      S.teleAt = u.telemetry ? now() - u.telemetry.age_ms : 0;
      if (u.camera) setCamera(u.camera.data, u.camera.age_ms); else S.camera = null;
      S.route = u.route ? u.route.data.points : [];
      S.track = u.track || [];
      S.trace = u.trace || [];
      S.origin = u.origin || S.origin;
      S.mission = u.mission;
      S.events = u.events || [];
      break;
    case "link": S.link = { connected: u.connected, error: u.error }; break;
    case "status": S.online = u.data.state === "online"; break;
    case "telemetry": {
      const t = u.data;
      S.telemetry = t; S.teleAt = now();
      if (t.presence != null) {
        const last = S.trace.length ? S.trace[S.trace.length - 1][0] : -1;
        if (t.t_ms < last) S.trace = []; // the robot restarted
        if (t.t_ms !== last) S.trace.push([t.t_ms, t.presence]);
        while (S.trace.length && S.trace[0][0] + TRACE_SPAN_MS < t.t_ms) S.trace.shift();
      }
      if (t.lat != null && t.lon != null) {
        if (!S.origin) S.origin = [t.lat, t.lon];
        S.track.push([t.lat, t.lon]);
        if (S.track.length > 5000) S.track.shift();
      }
      break;
    }
    case "route": S.route = u.data.points; break;
    case "camera": setCamera(u.data, 0); break;
    case "event": S.events.push(u.data); if (S.events.length > 50) S.events.shift(); break;
    case "mission": S.mission = u.points; break;
  }
}

function setCamera(c, age) {
  S.camera = c; S.camAt = now() - age;
  const img = $("cam");
  // The frame number in the URL defeats any cache; the server sends its latest.
  img.onload = () => { img.dataset.frame = String(c.frame); img.dataset.presence = String(c.presence); };
  img.src = "/camera.jpg?f=" + c.frame;
}

// ---------------------------------------------------------------- commands
let busy = 0;
async function send(cmd, quiet) {
  busy++;
  try {
    const r = await fetch("/cmd", { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(cmd) });
    const text = await r.text();
    if (!quiet || !r.ok) status(cmd.cmd + ": " + text, !r.ok);
  } catch (e) {
    status(cmd.cmd + ": station unreachable", true);
  } finally { busy--; }
}
function status(text, err) { const s = $("cmdstatus"); s.textContent = text; s.className = err ? "err" : ""; }

// When this page last asked for an e-stop (ms since the epoch), for the record and the test.
function estop() { document.body.dataset.estopAt = String(Date.now()); send({ cmd: "estop" }); }
$("estop").onclick = estop;
$("release").onclick = () => send({ cmd: "release" });
for (const m of ["hold", "manual", "auto"]) $(m).onclick = () => send({ cmd: "mode", mode: m });
$("upload").onclick = () => { send({ cmd: "waypoints", points: S.pending }); S.pending = []; render(); };
$("clear").onclick = () => { S.pending = []; render(); };

// Manual driving: keys (or the pad) held down drive; the page repeats the command every
// 100 ms (the robot's drive ttl is 400 ms) and sends a stop when the last is released.
const held = new Set();
const DRIVE_KEYS = { ArrowUp: "f", w: "f", ArrowDown: "b", s: "b", ArrowLeft: "l", a: "l", ArrowRight: "r", d: "r" };
function manual() { return S.telemetry && S.telemetry.mode === "manual"; }
function driveNow() {
  const dirs = new Set([...held].map((k) => DRIVE_KEYS[k]));
  const speed = (dirs.has("f") ? 0.4 : 0) - (dirs.has("b") ? 0.3 : 0);
  const steer = (dirs.has("r") ? 20 : 0) - (dirs.has("l") ? 20 : 0);
  send({ cmd: "drive", speed_mps: speed, steer_deg: steer }, true);
}
function press(k) { if (!held.has(k)) { held.add(k); if (manual()) driveNow(); } }
function lift(k) { if (held.delete(k) && held.size === 0 && manual()) driveNow(); }
setInterval(() => { if (held.size && manual()) driveNow(); }, 100);
// The robot holds a manual drive after 1.5 s without a heartbeat: this page is the operator.
setInterval(() => { if (manual() && S.link.connected) send({ cmd: "heartbeat" }, true); }, 250);

document.addEventListener("keydown", (e) => {
  if (e.key === " " || e.key === "Escape") { e.preventDefault(); estop(); return; }
  if (DRIVE_KEYS[e.key]) { e.preventDefault(); press(e.key); }
});
document.addEventListener("keyup", (e) => { if (DRIVE_KEYS[e.key]) lift(e.key); });
window.addEventListener("blur", () => { const any = held.size; held.clear(); if (any && manual()) driveNow(); });
for (const b of document.querySelectorAll(".pad button")) {
  const k = b.dataset.key;
  b.addEventListener("pointerdown", (e) => { e.preventDefault(); press(k); });
  for (const ev of ["pointerup", "pointerleave", "pointercancel"]) b.addEventListener(ev, () => lift(k));
}

// ---------------------------------------------------------------- the map
function toLocal(p) {
  const o = S.origin; if (!o) return [0, 0];
  const x = (p[1] - o[1]) * Math.PI / 180 * R_M * Math.cos(o[0] * Math.PI / 180);
  const y = (p[0] - o[0]) * Math.PI / 180 * R_M;
  return [x, y];
}
function toLatLon(x, y) {
  const o = S.origin;
  const lat = o[0] + y / R_M * 180 / Math.PI;
  const lon = o[1] + x / (R_M * Math.cos(o[0] * Math.PI / 180)) * 180 / Math.PI;
  return [lat, lon];
}
const svgPts = (pts) => pts.map((p) => { const [x, y] = toLocal(p); return x.toFixed(2) + "," + (-y).toFixed(2); }).join(" ");

$("map").addEventListener("click", (e) => {
  if (!S.origin || !S.view) return;
  const svg = $("map");
  const pt = svg.createSVGPoint(); pt.x = e.clientX; pt.y = e.clientY;
  const m = svg.getScreenCTM(); if (!m) return;
  const p = pt.matrixTransform(m.inverse());
  S.pending.push(toLatLon(p.x, -p.y));
  render();
});

function fitView() {
  const all = [...S.track, ...S.route, ...(S.mission || []), ...S.pending].map(toLocal);
  let x0 = -5, x1 = 5, y0 = -5, y1 = 5;
  for (const [x, y] of all) { x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y); }
  const pad = 2;
  const v = [x0 - pad, -(y1 + pad), x1 - x0 + 2 * pad, y1 - y0 + 2 * pad];
  // Grow only: a view that jumps with each point is hard to click on.
  if (S.view) {
    const [a, b, w, h] = S.view;
    const nx0 = Math.min(a, v[0]), ny0 = Math.min(b, v[1]);
    v[2] = Math.max(a + w, v[0] + v[2]) - nx0; v[3] = Math.max(b + h, v[1] + v[3]) - ny0; v[0] = nx0; v[1] = ny0;
  }
  S.view = v;
  return v;
}

function circles(g, pts, cls) {
  g.innerHTML = "";
  pts.forEach((p, i) => {
    const [x, y] = toLocal(p);
    const c = document.createElementNS("http://www.w3.org/2000/svg", "circle");
    c.setAttribute("cx", x); c.setAttribute("cy", -y); c.setAttribute("r", 0.25); c.setAttribute("class", cls);
    g.appendChild(c);
    const t = document.createElementNS("http://www.w3.org/2000/svg", "text");
    t.setAttribute("x", x + 0.3); t.setAttribute("y", -y - 0.3); t.setAttribute("class", "wpl"); t.textContent = String(i + 1);
    g.appendChild(t);
  });
}

function renderMap() {
  const v = fitView();
  const svg = $("map");
  svg.setAttribute("viewBox", v.join(" "));
  const grid = $("grid"); grid.innerHTML = "";
  const step = v[2] > 60 ? 10 : v[2] > 25 ? 5 : 1;
  $("scale").textContent = "grid " + step + " m";
  for (let x = Math.ceil(v[0] / step) * step; x < v[0] + v[2]; x += step) line(grid, x, v[1], x, v[1] + v[3]);
  for (let y = Math.ceil(v[1] / step) * step; y < v[1] + v[3]; y += step) line(grid, v[0], y, v[0] + v[2], y);
  $("track").setAttribute("points", svgPts(S.track));
  $("route").setAttribute("points", svgPts(S.route));
  circles($("mission"), S.mission || [], "wp");
  circles($("pending"), S.pending, "wp pending");
  $("npending").textContent = S.pending.length;
  const t = S.telemetry, robot = $("robot");
  if (t && t.lat != null && t.lon != null) {
    const [x, y] = toLocal([t.lat, t.lon]);
    const h = t.heading_deg == null ? 0 : t.heading_deg; // compass: 0 north, 90 east
    robot.setAttribute("transform", `translate(${x.toFixed(2)},${(-y).toFixed(2)}) rotate(${(h - 90).toFixed(1)})`);
    robot.dataset.x = x.toFixed(3); robot.dataset.y = y.toFixed(3);
    robot.style.display = "";
  } else robot.style.display = "none";
}
function line(g, x1, y1, x2, y2) {
  const l = document.createElementNS("http://www.w3.org/2000/svg", "line");
  l.setAttribute("x1", x1); l.setAttribute("y1", y1); l.setAttribute("x2", x2); l.setAttribute("y2", y2);
  g.appendChild(l);
}

// ---------------------------------------------------------------- the trace
function renderTrace() {
  const c = $("trace"), g = c.getContext("2d"), w = c.width, h = c.height;
  g.clearRect(0, 0, w, h);
  const yOf = (p) => h - 4 - p * (h - 8);
  g.strokeStyle = "#c90"; g.setLineDash([4, 3]); g.beginPath();
  g.moveTo(0, yOf(S.threshold)); g.lineTo(w, yOf(S.threshold)); g.stroke(); g.setLineDash([]);
  c.dataset.points = String(S.trace.length);
  if (!S.trace.length) return;
  const tEnd = S.trace[S.trace.length - 1][0];
  g.strokeStyle = "#2a6fd6"; g.lineWidth = 1.5; g.beginPath();
  S.trace.forEach(([t, p], i) => {
    const x = w - (tEnd - t) / TRACE_SPAN_MS * w;
    if (i) g.lineTo(x, yOf(p)); else g.moveTo(x, yOf(p));
  });
  g.stroke();
}

// ---------------------------------------------------------------- everything else
const fmt = (v, d, unit) => (v == null ? "–" : Number(v).toFixed(d) + (unit || ""));
function ageText(ms) { return ms < 1000 ? Math.round(ms) + " ms" : (ms / 1000).toFixed(1) + " s"; }

function offlineReason(teleAge) {
  if (!S.connected) return "station unreachable";
  if (!S.link.connected) return "broker unreachable" + (S.link.error ? ": " + S.link.error : "");
  if (S.online === false) return "robot offline";
  if (!S.telemetry) return "no telemetry yet";
  if (teleAge > OFFLINE_AFTER_MS) return "no telemetry for " + ageText(teleAge);
  return null;
}

function render() {
  const t = S.telemetry, n = now();
  const teleAge = t ? n - S.teleAt : Infinity;
  const reason = offlineReason(teleAge);
  document.body.dataset.online = reason ? "false" : "true";
  $("offline").textContent = reason ? "OFFLINE: " + reason + " (data below is the last known, greyed with its age)" : "";
  const link = $("link");
  link.textContent = reason ? "offline" : "online";
  link.className = "badge " + (reason ? "off" : "on");
  $("thr").textContent = S.threshold;

  $("mode").textContent = t ? t.mode : "?";
  $("fix").textContent = t ? (t.fix_quality == null ? "none" : "quality " + t.fix_quality) : "?";
  $("hdop").textContent = t ? fmt(t.hdop, 1) : "?";
  $("speed").textContent = t ? fmt(t.speed_mps, 2, " m/s") : "?";
  $("steer").textContent = t ? fmt(t.steer_deg, 1, "°") : "?";
  $("lat").textContent = t ? fmt(t.latency_p50_ms, 0) + " / " + fmt(t.latency_p99_ms, 0, " ms") : "?";
  $("fage").textContent = t ? fmt(t.frame_age_ms, 0, " ms") : "?";
  $("wp").textContent = t ? (t.waypoint_index == null ? "none" : "#" + (t.waypoint_index + 1) + ", " + fmt(t.waypoint_distance_m, 1, " m")) : "?";
  $("avoid").textContent = t ? (t.avoiding ? "yes" : "no") : "?";
  const teleStale = !t || teleAge > TELEMETRY_STALE_MS || !!reason;
  $("telepanel").classList.toggle("stale", teleStale);
  $("teleage").textContent = t ? (teleStale ? "STALE: " : "") + "telemetry " + ageText(teleAge) + " old" : "no telemetry";
  $("teleage").classList.toggle("stale-text", teleStale);

  const c = S.camera;
  const camAge = c ? n - S.camAt : Infinity;
  const camStale = !c || camAge > CAMERA_STALE_MS || !!reason;
  $("campanel").classList.toggle("stale", camStale);
  $("camage").textContent = c ? (camStale ? "STALE: " : "") + "thumbnail " + ageText(camAge) + " old" : "no thumbnail (mqtt.camera_enabled off?)";
  $("camage").classList.toggle("stale-text", camStale);
  if (c) {
    const p = c.presence;
    $("camtext").textContent = "frame " + c.frame + " · presence " + (p == null ? "–" : p.toFixed(2)) + (p != null && p > S.threshold ? " > " : " ≤ ") + S.threshold;
    $("pfill").style.width = (p == null ? 0 : Math.min(1, p) * 100) + "%";
    $("pfill").classList.toggle("over", p != null && p > S.threshold);
  }
  $("pthr").style.left = S.threshold * 100 + "%";

  const ev = $("events"); ev.innerHTML = "";
  for (const e of S.events.slice().reverse()) {
    const li = document.createElement("li");
    li.textContent = e.kind + (e.detail ? ": " + e.detail : "");
    if (e.kind === "failsafe" || e.kind === "fault" || e.kind === "command_rejected") li.className = "bad";
    ev.appendChild(li);
  }
  renderMap();
  renderTrace();
}

setInterval(render, 250); // ages and staleness move on without updates
connect();
render();
