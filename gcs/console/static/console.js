// The mavnav operator console. Plain JS, no dependencies: it must work offline.
// Protocol: see gcs/console/server.py. Stats for tests and people: window.mavnav.
"use strict";

const $ = (id) => document.getElementById(id);
const STALE_MS = 500;
const RC_PERIOD_MS = 100;
const STICK = { fb: 50, lr: 40, ud: 40, yaw: 60 };
const KEYMAP = {
  KeyW: ["fb", 1], ArrowUp: ["fb", 1], KeyS: ["fb", -1], ArrowDown: ["fb", -1],
  KeyD: ["lr", 1], ArrowRight: ["lr", 1], KeyA: ["lr", -1], ArrowLeft: ["lr", -1],
  KeyR: ["ud", 1], KeyF: ["ud", -1], KeyE: ["yaw", 1], KeyQ: ["yaw", -1],
};

const stats = (window.mavnav = {
  frames: 0, views: 0, ticks: 0, decisions: 0, lastDecisionSeq: -1,
  latencies: [], lastSeq: -1, inControl: false, rcSent: 0, connected: false, events: 0, mapBoxes: 0,
});

let ws = null;
let lastFrameAt = 0;
let lastFrameAge = 0;
let inControl = false;
let vehicle = null;
const held = new Set();
let sticksNonZero = false;
let emergencyArmed = 0;
const pathPts = [];
let outline = null;

function send(obj) {
  if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(obj));
}

function connect() {
  const token = new URLSearchParams(location.search).get("token");
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  const q = token ? `?token=${encodeURIComponent(token)}` : "";
  ws = new WebSocket(`${scheme}://${location.host}/ws${q}`);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => { stats.connected = true; pill("link", "connected", "ok"); };
  ws.onclose = () => {
    stats.connected = false;
    pill("link", "disconnected: retrying", "bad");
    setTimeout(connect, 1000);
  };
  ws.onmessage = (m) => {
    if (typeof m.data !== "string") return onImage(m.data);
    const msg = JSON.parse(m.data);
    if (msg.t === "map") { outline = msg; stats.mapBoxes = msg.boxes.length; drawPath(null); } else onTick(msg);
  };
}

function pill(id, text, cls) {
  const el = $(id);
  el.textContent = text;
  el.className = "pill " + (cls || "");
}

function onImage(buf) {
  const dv = new DataView(buf);
  const kind = dv.getUint8(0);
  const n = dv.getUint32(1, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 5, n)));
  const blob = new Blob([new Uint8Array(buf, 5 + n)], { type: kind === 1 ? "image/jpeg" : "image/png" });
  const img = kind === 1 ? $("camera") : $("view");
  const url = URL.createObjectURL(blob);
  img.onload = () => {
    URL.revokeObjectURL(url);
    if (kind === 1) {
      // Frame stamp (the sender's wall clock) to shown in this page: one host on loopback.
      if (header.stamp_ns > 0) {
        stats.latencies.push(Date.now() - header.stamp_ns / 1e6);
        if (stats.latencies.length > 2000) stats.latencies.shift();
      }
    }
  };
  img.src = url;
  if (kind === 1) {
    stats.frames += 1;
    stats.lastSeq = header.seq;
    lastFrameAt = performance.now();
    lastFrameAge = header.age_ms;
    $("cam-info").textContent = `${header.w}x${header.h} #${header.seq}`;
  } else {
    stats.views += 1;
    $("view-info").textContent = `${header.w}x${header.h}`;
  }
}

function fmt(v, digits = 1) {
  return v === null || v === undefined ? "-" : Number(v).toFixed(digits);
}

function onTick(t) {
  stats.ticks += 1;
  vehicle = t.vehicle;
  updateVehicles(t.vehicles, t.vehicle);
  inControl = t.control.you;
  stats.inControl = inControl;
  if (inControl) pill("control-state", "you have control", "you");
  else if (t.control.other) pill("control-state", "another page has control", "bad");
  else pill("control-state", t.latched ? "operator latched (no page in control)" : "watching", "");
  $("take").disabled = inControl || t.control.other;
  $("release").disabled = !inControl;
  $("takeoff").disabled = !inControl;
  $("land").disabled = !inControl;
  updateState(t);
  if (t.decision) updateGrid(t.decision);
  for (const e of t.events) addEvent(e);
  if (t.path.length) pathPts.push(...t.path);
  drawPath(t.state);
  if (!outline) $("path-label").textContent = t.pose_source || "no pose from this vehicle";
}

function updateVehicles(list, current) {
  const sel = $("vehicle");
  const ids = list.map((v) => v.id);
  if (!ids.includes(current)) ids.unshift(current);
  const have = Array.from(sel.options).map((o) => o.value);
  if (have.join() !== ids.join()) {
    sel.innerHTML = "";
    for (const id of ids) {
      const v = list.find((x) => x.id === id);
      const o = document.createElement("option");
      o.value = id;
      o.textContent = v ? `${id} (${v.roles.join(", ")})` : `${id} (not seen)`;
      sel.appendChild(o);
    }
  }
  sel.value = current;
}

// The vehicle side's own landing (a failsafe, a low battery), typed in the state until the next
// take-off: the operator sees why it is coming down even if the land event went by unseen.
function flyingText(s) {
  if (!s.landing_cause) return s.flying ? "yes" : "no";
  return s.flying ? `landing (${s.landing_cause})` : `no (landed: ${s.landing_cause})`;
}

function updateState(t) {
  const s = t.state;
  const a = t.ages_s;
  const ext = (s && s.extra) || {};
  const rows = [
    ["flying", s ? flyingText(s) : "-"],
    ["battery", s ? `${fmt(s.battery_pct, 0)} %` : "-"],
    ["height", s ? `${fmt(s.height_cm, 0)} cm` : "-"],
    ["yaw", s ? `${fmt(s.yaw_deg, 0)} deg` : "-"],
    ["speed", s ? `${fmt(Math.hypot(s.vel_cm_s[0], s.vel_cm_s[1]), 0)} cm/s` : "-"],
    ["flight time", ext.flight_s !== undefined ? `${fmt(ext.flight_s, 0)} s` : "-"],
    ["collided", s && s.collided !== null ? (s.collided ? "yes" : "no") : "-"],
    ["age camera / state / heartbeat", `${fmt(a.camera, 2)} / ${fmt(a.state, 2)} / ${fmt(a.heartbeat, 2)} s`],
  ];
  const d = t.decision;
  if (d) {
    const l = d.latency_ms;
    rows.push(["latency depth / policy / total", `${fmt(l.depth)} / ${fmt(l.policy)} / ${fmt(l.total)} ms`]);
  }
  $("state").innerHTML = rows.map(([k, v]) => `<tr><td>${k}</td><td>${v}</td></tr>`).join("");
  const hold = $("hold");
  hold.textContent = t.hold ? `pilot holding: ${t.hold}` : "";
  hold.classList.toggle("hidden", !t.hold);
}

function updateGrid(d) {
  const grid = $("grid");
  if (grid.children.length !== 49) {
    grid.innerHTML = "";
    for (let i = 0; i < 49; i++) grid.appendChild(document.createElement("div"));
  }
  const p = d.probs;
  const max = Math.max(...p, 1e-9);
  for (let i = 0; i < 49; i++) {
    const cell = grid.children[i];
    const v = p[i] / max;
    // Dark blue (unlikely) to yellow (the policy's favourite), scaled to this decision's peak.
    cell.style.background = `rgb(${Math.round(40 + 215 * v)}, ${Math.round(40 + 190 * v)}, ${Math.round(90 * (1 - v))})`;
    cell.className = i === d.action ? "chosen" : "";
    cell.title = `action ${i}: p=${p[i].toFixed(3)}`;
  }
  if (d.seq !== stats.lastDecisionSeq) { stats.decisions += 1; stats.lastDecisionSeq = d.seq; }
  $("decision-info").textContent =
    `action ${d.action} p=${p[d.action].toFixed(2)} (${d.policy || d.mode})${reflexText(d)}`;
}

// What the pilot's reflex made of the decision (gcs fly --reflex); nothing when it is off.
function reflexText(d) {
  if (!d.reflex || d.reflex === "off") return "";
  if (d.reflex === "turn") {
    return ` · reflex: boxed in, turning ${d.turn_deg > 0 ? "right" : "left"} ${Math.abs(d.turn_deg)}° in place`;
  }
  if (d.reflex === "veto") return ` · reflex: veto of the policy's ${d.policy_action} (blocked)`;
  const c = d.clearance_m === null || d.clearance_m === undefined ? "" : `, ${fmt(d.clearance_m, 1)} m clear`;
  return ` · reflex: ${d.reflex}${c}`;
}

function addEvent(e) {
  stats.events += 1;
  const li = document.createElement("li");
  const bad = ["collision", "emergency", "land", "refused", "link_lost", "error"].includes(e.code);
  const warn = ["hover", "interrupted", "pilot_hold", "operator_latched"].includes(e.code);
  li.className = bad ? "bad" : warn ? "warn" : "";
  const when = new Date(e.stamp_ns / 1e6).toLocaleTimeString();
  const cause = e.cause ? ` (${e.cause})` : "";
  li.textContent = `${when} ${e.origin} ${e.code}${cause}: ${e.text}`;
  const list = $("events");
  list.appendChild(li);
  while (list.children.length > 300) list.removeChild(list.firstChild);
  list.scrollTop = list.scrollHeight;
}

function drawPath(state) {
  const c = $("path");
  const g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  const pts = pathPts.slice();
  if (state && state.pose_m) pts.push([state.pose_m[0], state.pose_m[1]]);
  else if (state && state.extra && state.extra.est_x_m !== undefined) pts.push([state.extra.est_x_m, state.extra.est_y_m]);
  let [x0, y0, x1, y1] = [Infinity, Infinity, -Infinity, -Infinity];
  if (outline) [x0, x1, y0, y1] = outline.extent;  // the whole arena, fixed
  else for (const [x, y] of pts) { x0 = Math.min(x0, x); y0 = Math.min(y0, y); x1 = Math.max(x1, x); y1 = Math.max(y1, y); }
  if (!outline && !pts.length) return;
  const span = Math.max(x1 - x0, y1 - y0, 2);
  const k = (c.width - 20) / span;
  const px = ([x, y]) => [10 + (x - x0) * k, c.height - 10 - (y - y0) * k];
  if (outline) {
    g.fillStyle = "#59606a";
    for (const [bx0, by0, bx1, by1] of outline.boxes) {
      const [u0, v0] = px([bx0, by1]);
      g.fillRect(u0, v0, (bx1 - bx0) * k, (by1 - by0) * k);
    }
    $("path-label").textContent = `simulator pose, ${outline.arena}`;
  }
  if (!pts.length) return;
  g.strokeStyle = "#4aa3ff";
  g.lineWidth = 2;
  g.beginPath();
  pts.forEach((p, i) => { const [u, v] = px(p); if (i) g.lineTo(u, v); else g.moveTo(u, v); });
  g.stroke();
  const [su, sv] = px(pts[0]);
  g.fillStyle = "#2ecc40"; g.fillRect(su - 4, sv - 4, 8, 8);
  const [eu, ev] = px(pts[pts.length - 1]);
  g.fillStyle = "#ffffff"; g.beginPath(); g.arc(eu, ev, 4, 0, 2 * Math.PI); g.fill();
}

// ------------------------------------------------------------ control

function sticks() {
  const s = { lr: 0, fb: 0, ud: 0, yaw: 0 };
  for (const code of held) { const [axis, sign] = KEYMAP[code]; s[axis] = sign * STICK[axis]; }
  return s;
}

function zeroSticks() {
  held.clear();
  if (sticksNonZero) { send({ t: "rc", lr: 0, fb: 0, ud: 0, yaw: 0 }); sticksNonZero = false; }
}

// A fixed rate while a key is held, never the keyboard's auto-repeat; the server's rc ttl ends a
// command that is not renewed, so a closed tab or a dropped socket cannot leave the drone flying.
setInterval(() => {
  if (!inControl) { held.clear(); sticksNonZero = false; return; }
  if (held.size) { send({ t: "rc", ...sticks() }); sticksNonZero = true; stats.rcSent += 1; }
  else if (sticksNonZero) zeroSticks();
}, RC_PERIOD_MS);

setInterval(() => {
  const stale = !lastFrameAt || performance.now() - lastFrameAt > STALE_MS || lastFrameAge > STALE_MS;
  $("stale").classList.toggle("hidden", !stale);
  if (emergencyArmed && performance.now() > emergencyArmed) {
    emergencyArmed = 0;
    $("emergency").classList.remove("armed");
    $("emergency").textContent = "Emergency";
  }
}, 100);

document.addEventListener("keydown", (e) => {
  if (e.target.tagName === "SELECT") return;
  if (e.code === "Space") { e.preventDefault(); send({ t: "cmd", kind: "stop" }); zeroSticks(); return; }
  if (KEYMAP[e.code] && inControl) { e.preventDefault(); held.add(e.code); }
});
document.addEventListener("keyup", (e) => { held.delete(e.code); });
window.addEventListener("blur", zeroSticks);
document.addEventListener("visibilitychange", () => { if (document.hidden) zeroSticks(); });

$("take").onclick = () => send({ t: "control", take: true });
$("release").onclick = () => { zeroSticks(); send({ t: "control", take: false }); };
$("takeoff").onclick = () => send({ t: "cmd", kind: "takeoff" });
$("land").onclick = () => { zeroSticks(); send({ t: "cmd", kind: "land" }); };
$("hover").onclick = () => { zeroSticks(); send({ t: "cmd", kind: "stop" }); };
$("emergency").onclick = () => {
  // Two presses within 3 s: motors off is not undone.
  if (emergencyArmed) {
    send({ t: "cmd", kind: "emergency" });
    emergencyArmed = 0;
    $("emergency").classList.remove("armed");
    $("emergency").textContent = "Emergency";
  } else {
    emergencyArmed = performance.now() + 3000;
    $("emergency").classList.add("armed");
    $("emergency").textContent = "Confirm: motors off";
  }
};
$("vehicle").onchange = (e) => { pathPts.length = 0; $("events").innerHTML = ""; send({ t: "select", vehicle: e.target.value }); };

connect();
