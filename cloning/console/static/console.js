// emu console page: shows only what the controller has (paper Fig. 3A) and sends one
// atomic action per key press. No build step, no external code.
"use strict";

// Keypad layout 7 8 9 / 4 6 / 1 2 3 and letters q w e / a d / z x c, in the paper's action order.
const KEY_ACTIONS = { "7": 0, "8": 1, "9": 2, "4": 3, "6": 4, "1": 5, "2": 6, "3": 7,
                      q: 0, w: 1, e: 2, a: 3, d: 4, z: 5, x: 6, c: 7 };
const CODE_ACTIONS = { Numpad7: 0, Numpad8: 1, Numpad9: 2, Numpad4: 3, Numpad6: 4, Numpad1: 5, Numpad2: 6, Numpad3: 7 };
const ROBOT = { length: 0.40, width: 0.26 };  // chassis footprint (m), drawn in its own frame
const $ = (id) => document.getElementById(id);
const state = { session: null, token: null, seq: 0, busy: true, done: false, info: null, frame: null };

/** POST (body given) or GET a JSON API path; throws Error(message) on a refusal. Requests on
 *  the run carry its token (X-Emu-Token), which only this page got when it started the run. */
async function api(path, body) {
  const headers = {};
  if (state.token && path.startsWith("/api/session/")) headers["X-Emu-Token"] = state.token;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const opts = body === undefined ? { method: "GET", headers }
    : { method: "POST", headers, body: JSON.stringify(body) };
  const r = await fetch(path, { ...opts, credentials: "omit", cache: "no-store" });
  let j;
  try { j = await r.json(); } catch (e) { j = { error: `HTTP ${r.status}` }; }
  if (!r.ok) { const err = new Error(j.error || `HTTP ${r.status}`); err.code = j.code; err.status = r.status; throw err; }
  return j;
}

function message(text, kind) {
  const m = $("message");
  m.textContent = text || "";
  m.className = "message " + (kind || "");
}

/** Disable every input while an action runs or after the run ended. */
function setBusy(busy) {
  state.busy = busy;
  document.body.dataset.busy = String(busy);
  for (const b of document.querySelectorAll("#keypad button")) b.disabled = busy || state.done;
  $("stuck").disabled = busy || state.done;
  $("newrun").disabled = busy;
}

function fmtDeg(rad) { return (rad * 180 / Math.PI).toFixed(1); }

/** Show one frame payload from the server. */
function render(j) {
  state.session = j.session; state.seq = j.seq; state.done = j.done; state.frame = j.frame;
  $("range").src = j.frame.range_png;
  $("reflectance").src = j.frame.reflectance_png;
  $("session").textContent = j.session;
  $("terrain").textContent = j.terrain_id;
  $("step").textContent = j.step;
  $("status").textContent = j.status;
  $("file").textContent = j.file;
  drawCorridor($("corridor"), j.frame);
  drawHorizon($("horizon"), j.frame.attitude);
  renderLast(j);
  document.body.dataset.step = String(j.step);
  document.body.dataset.done = String(j.done);
  document.body.dataset.status = j.status;
  if (j.done) {
    message(j.status === "solved" ? "Run complete: saved as a demonstration. Press New run (or Enter) for the next terrain."
      : `Run ended: ${j.status}. Press New run (or Enter) for the next terrain.`, j.status === "solved" ? "done" : "error");
  }
  const rule = $("rule");
  if (j.mode === "evaluation") {
    rule.hidden = false;
    rule.textContent = `Evaluation rule: at most ${j.max_reverse} reversing actions in a row ` +
      `(now ${j.reversing}); no random actions to free the robot - declare it stuck instead.`;
  }
}

function renderLast(j) {
  const el = $("last");
  if (!j.last) { el.textContent = "last action: - (robot placed at the start; drive to the far end of the corridor)"; return; }
  const o = j.last.outcome;
  const cls = o === "going" ? "going" : o === "stuck" ? "stuck" : o === "goal" ? "goal" : "bad";
  const what = o === "stuck" ? "no motion" : o.replace("_", " ");
  el.innerHTML = "";
  el.append(`last action: ${j.last.action || "-"} \u2192 `);
  const s = document.createElement("span"); s.className = cls; s.textContent = what; el.append(s);
  el.append(`  (moved ${j.last.moved_m.toFixed(2)} m, turned ${j.last.turned_deg.toFixed(1)}\u00b0)`);
}

/** Corridor edges and desired heading in the robot frame (forward up, left left), from the tracked pose. */
function drawCorridor(cv, frame) {
  const g = cv.getContext("2d"), W = cv.width, H = cv.height, k = 80;  // px per m
  const [x, y, yaw] = frame.pose, [ymin, ymax, heading] = frame.goal;
  const cx = W / 2, cy = H * 0.62, c = Math.cos(yaw), s = Math.sin(yaw);
  const toScreen = (X, Y) => {  // world -> robot frame -> screen
    const dx = X - x, dy = Y - y, f = c * dx + s * dy, l = -s * dx + c * dy;
    return [cx - l * k, cy - f * k];
  };
  g.clearRect(0, 0, W, H);
  const L = 4, p = [toScreen(x - L, ymin), toScreen(x + L, ymin), toScreen(x + L, ymax), toScreen(x - L, ymax)];
  g.fillStyle = "rgba(79,163,255,0.12)";
  g.beginPath(); g.moveTo(...p[0]); for (const q of p.slice(1)) g.lineTo(...q); g.closePath(); g.fill();
  g.strokeStyle = "#4fa3ff"; g.lineWidth = 2;
  for (const [a, b] of [[p[0], p[1]], [p[3], p[2]]]) { g.beginPath(); g.moveTo(...a); g.lineTo(...b); g.stroke(); }
  g.setLineDash([5, 5]); g.strokeStyle = "rgba(79,163,255,0.6)"; g.lineWidth = 1;
  const m0 = toScreen(x - L, (ymin + ymax) / 2), m1 = toScreen(x + L, (ymin + ymax) / 2);
  g.beginPath(); g.moveTo(...m0); g.lineTo(...m1); g.stroke(); g.setLineDash([]);
  // desired heading arrow
  const err = Math.atan2(Math.sin(heading - yaw), Math.cos(heading - yaw)), r = 0.7 * k;
  const hx = cx - Math.sin(err) * r, hy = cy - Math.cos(err) * r;
  g.strokeStyle = "#5fd38d"; g.fillStyle = "#5fd38d"; g.lineWidth = 3;
  g.beginPath(); g.moveTo(cx, cy); g.lineTo(hx, hy); g.stroke();
  const a = Math.atan2(hy - cy, hx - cx);
  g.beginPath(); g.moveTo(hx, hy);
  g.lineTo(hx - 10 * Math.cos(a - 0.4), hy - 10 * Math.sin(a - 0.4));
  g.lineTo(hx - 10 * Math.cos(a + 0.4), hy - 10 * Math.sin(a + 0.4)); g.closePath(); g.fill();
  // the robot's own footprint, forward up
  g.strokeStyle = "#e6e6e6"; g.lineWidth = 2;
  g.strokeRect(cx - ROBOT.width / 2 * k, cy - ROBOT.length / 2 * k, ROBOT.width * k, ROBOT.length * k);
  g.beginPath(); g.moveTo(cx - 6, cy - ROBOT.length / 2 * k + 8); g.lineTo(cx, cy - ROBOT.length / 2 * k + 2);
  g.lineTo(cx + 6, cy - ROBOT.length / 2 * k + 8); g.stroke();
  const off = y - (ymin + ymax) / 2;
  $("corridor-text").textContent = `corridor, robot frame: heading error ${fmtDeg(err)}\u00b0, ` +
    `${Math.abs(off).toFixed(2)} m ${off >= 0 ? "left" : "right"} of centre`;
}

/** Attitude indicator. Pitch > 0 is nose down (horizon moves up); roll > 0 is left side up. */
function drawHorizon(cv, attitude) {
  const g = cv.getContext("2d"), W = cv.width, H = cv.height, R = W / 2 - 6, kp = 3 * 180 / Math.PI;  // 3 px/deg
  const [roll, pitch] = attitude;
  g.clearRect(0, 0, W, H);
  g.save();
  g.beginPath(); g.arc(W / 2, H / 2, R, 0, 2 * Math.PI); g.clip();
  g.translate(W / 2, H / 2); g.rotate(-roll); g.translate(0, -pitch * kp);
  g.fillStyle = "#3b78b5"; g.fillRect(-2 * W, -2 * H, 4 * W, 2 * H);   // sky
  g.fillStyle = "#8a5a2b"; g.fillRect(-2 * W, 0, 4 * W, 2 * H);        // ground
  g.strokeStyle = "#fff"; g.lineWidth = 2; g.beginPath(); g.moveTo(-2 * W, 0); g.lineTo(2 * W, 0); g.stroke();
  g.lineWidth = 1; g.font = "10px sans-serif"; g.fillStyle = "#fff";
  for (let d = -30; d <= 30; d += 10) {  // pitch ladder, every 10 deg
    if (d === 0) continue;
    const yy = -d * 3, w = 24;
    g.beginPath(); g.moveTo(-w, yy); g.lineTo(w, yy); g.stroke(); g.fillText(String(d), w + 3, yy + 3);  // nose-up degrees
  }
  g.restore();
  g.strokeStyle = "#ffc857"; g.lineWidth = 3;  // the robot's fixed reference mark
  g.beginPath(); g.moveTo(W / 2 - 50, H / 2); g.lineTo(W / 2 - 15, H / 2); g.lineTo(W / 2, H / 2 + 10);
  g.lineTo(W / 2 + 15, H / 2); g.lineTo(W / 2 + 50, H / 2); g.stroke();
  g.strokeStyle = "#555"; g.lineWidth = 2; g.beginPath(); g.arc(W / 2, H / 2, R, 0, 2 * Math.PI); g.stroke();
  $("attitude-text").textContent = `pitch ${fmtDeg(Math.abs(pitch))}\u00b0 nose ${pitch > 0 ? "down" : "up"}, ` +
    `roll ${fmtDeg(Math.abs(roll))}\u00b0 ${roll > 0 ? "left" : "right"} side up`;
}

async function newRun() {
  if (state.busy && state.session) return;
  setBusy(true); message("placing the robot on a new terrain ...");
  try {
    const j = await api("/api/session", {});
    state.token = j.token;
    render(j);
    if (!state.done) message("");
  }
  catch (e) { message(e.message, "error"); }
  finally { setBusy(false); }
}

/** Run one atomic action; input stays disabled until its frame is shown. */
async function act(action) {
  if (state.busy || state.done || !state.session) return;
  const btn = document.querySelector(`#keypad button[data-action="${action}"]`);
  setBusy(true); btn.classList.add("pressed"); message("");
  try { render(await api(`/api/session/${state.session}/step`, { seq: state.seq, action })); }
  catch (e) { message(e.message, e.code === "rule" ? "" : "error"); }
  finally { btn.classList.remove("pressed"); setBusy(false); }
}

async function declareStuck() {
  if (state.busy || state.done || !state.session) return;
  setBusy(true);
  try { render(await api(`/api/session/${state.session}/finish`, { seq: state.seq, reason: "stuck" })); }
  catch (e) { message(e.message, "error"); }
  finally { setBusy(false); }
}

function onKey(ev) {
  if (ev.ctrlKey || ev.altKey || ev.metaKey) return;
  let a = CODE_ACTIONS[ev.code];
  if (a === undefined) a = KEY_ACTIONS[ev.key.toLowerCase()];
  if (a !== undefined) { ev.preventDefault(); if (!ev.repeat) act(a); return; }
  if (ev.key === "Enter" && state.done) { ev.preventDefault(); newRun(); }
}

async function start() {
  for (const b of document.querySelectorAll("#keypad button")) b.addEventListener("click", () => { b.blur(); act(Number(b.dataset.action)); });  // blur: Enter must not repeat it
  $("stuck").addEventListener("click", declareStuck);
  $("newrun").addEventListener("click", () => {
    if (!state.done && state.seq > 0 && !confirm("Leave this run unfinished? It stays saved, marked incomplete.")) return;
    state.busy = false; newRun();
  });
  document.addEventListener("keydown", onKey);
  try {
    state.info = await api("/api/info");
    $("mode").textContent = state.info.mode;
    $("mode").classList.add(state.info.mode);
    $("range-legend").src = state.info.range_legend;
    $("reflectance-legend").src = state.info.reflectance_legend;
    $("range-scale").textContent = `${state.info.range_scale_m[0]} \u2026 ${state.info.range_scale_m[1]} m`;
  } catch (e) { message(e.message, "error"); return; }
  state.busy = false;
  await newRun();
}

start();
