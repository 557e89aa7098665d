// compass_rl live: draws the frames the server sends over /ws and sends the operator's
// commands and controls back. Frame fields: see compass_rl/live/session.py (build_frame).
"use strict";

const $ = (id) => document.getElementById(id);
const canvas = $("fleet");
const ctx = canvas.getContext("2d");

// What the page knows; window.liveState is read by people and by the browser test.
const state = {
  connected: false, frame: null, frames: 0, comVel: null, comHeading: null, meanSpeed: null,
  message: "", messageLevel: "info", selected: [], path: [], episode: null, statusId: -1,
};
window.liveState = state;

let view = { cx: 0, cy: 0, scale: 4, fresh: true };  // world (m, x east, y north) -> screen
let drag = null;                          // the selection box being drawn, screen px
let socket = null;
let retryMs = 1000;                       // the wait before the next reconnection

// ------------------------------------------------------------------ the connection
// the run's token, from the address live.py printed (?token=...); the websocket asks for it
const token = new URLSearchParams(location.search).get("token");

function connect() {
  if (!token) {
    showMessage("error", "this address has no token: open the address live.py printed " +
                "(it ends in ?token=...)");
    return;
  }
  const proto = location.protocol === "https:" ? "wss" : "ws";
  socket = new WebSocket(`${proto}://${location.host}/ws?token=${encodeURIComponent(token)}`);
  socket.onopen = () => {
    state.connected = true;
    retryMs = 1000;
    showMessage("info", "connected");
  };
  socket.onclose = () => {
    // a socket refused before it opened (a stale token, another address) retries ever
    // more slowly, up to every 30 s
    if (!state.connected) retryMs = Math.min(2 * retryMs, 30000);
    state.connected = false;
    showMessage("error", "disconnected from the server (or refused: see its log): " +
                "reconnecting…");
    setTimeout(connect, retryMs);
  };
  socket.onmessage = (event) => {
    const data = JSON.parse(event.data);
    if (data.type === "frame") onFrame(data);
    else showMessage(data.type, data.message);
  };
}

function send(message) {
  if (!socket || socket.readyState !== WebSocket.OPEN) {
    showMessage("error", "not connected to the server");
    return;
  }
  socket.send(JSON.stringify(message));
}

function showMessage(level, text) {
  state.message = text;
  state.messageLevel = level;
  const box = $("message");
  box.textContent = text;
  box.className = level;
}

// ------------------------------------------------------------------ frames and readouts
function onFrame(frame) {
  if (frame.episode !== state.episode) { state.path = []; state.episode = frame.episode; }
  if (!frame.paused || state.path.length === 0) {
    state.path.push(frame.com);
    if (state.path.length > 6000) state.path.splice(0, 1000);
  }
  state.frame = frame;
  state.frames += 1;
  state.comVel = frame.com_vel;
  state.comHeading = frame.com_heading;
  state.meanSpeed = frame.mean_speed;
  if (frame.status && frame.status.id !== state.statusId) {
    state.statusId = frame.status.id;
    showMessage(frame.status.level, frame.status.text);
  }
  readouts(frame);
  requestAnimationFrame(draw);
}

const fmt = (x, digits, unit) => (x === null || x === undefined ? "—" : x.toFixed(digits) + unit);

function readouts(f) {
  $("policy").textContent = `${f.policy}, N = ${f.n}`;
  $("clock").textContent = `t = ${f.t.toFixed(1)} s`;
  $("paused-tag").hidden = !f.paused;
  $("pause").textContent = f.paused ? "Resume" : "Pause";
  const err = $("r-heading-error");
  err.textContent = fmt(f.heading_error, 1, "°");
  err.title = f.heading_error === null ? "no single moving command (stop, or several headings)" : "";
  $("r-com-heading").textContent = fmt(f.com_heading, 1, "°");
  $("r-fragments").textContent = String(f.fragments);
  $("r-mean-speed").textContent = fmt(f.mean_speed, 2, " m/s");
  $("r-confidence").textContent = fmt(f.confidence, 2, "");
  $("r-step").textContent = f.step_ms === null ? "—" :
    `${f.step_ms.toFixed(1)} ms (max ${f.step_ms_max.toFixed(0)})`;
  const rate = $("r-rate");
  rate.textContent = `${fmt(f.control_hz, 1, " Hz")} / ${f.target_hz.toFixed(1)} Hz`;
  const rtf = $("r-rtf");
  rtf.textContent = `${fmt(f.real_time_factor, 2, "")} / ×${f.rate}`;
  const behind = !f.paused && f.real_time_factor !== null && f.real_time_factor < 0.95 * f.rate;
  rate.classList.toggle("behind", behind);
  rtf.classList.toggle("behind", behind);
  $("rate").textContent = `×${f.rate}`;
  const groups = $("groups");
  groups.replaceChildren(...f.groups.map((g) => {
    const row = document.createElement("div");
    const heading = g.speed > 0 ? `${g.heading.toFixed(0)}°` : "stop";
    row.innerHTML = "<span></span><span></span>";
    row.children[0].textContent = `“${g.command}” · ${g.robots} robots`;
    row.children[1].textContent = `${heading}` + (g.error === null ? "" : `, off ${g.error.toFixed(1)}°`)
      + (g.confidence === null ? "" : `, confidence ${g.confidence.toFixed(2)}`)
      + (g.held ? " · holding: not understood" : "");
    row.classList.toggle("held", g.held === true);
    return row;
  }));
  const faults = f.faults;
  for (const id of ["loss", "delay", "faults-apply"]) $(id).disabled = !faults.available;
  $("faults-note").textContent = faults.available ?
    `now: loss p = ${faults.loss}, delay k = ${faults.delay}` : faults.reason;
}

// ------------------------------------------------------------------ drawing
function speedColour(s) {
  const hue = 240 * (1 - Math.min(s / 7.5, 1));
  return `hsl(${hue.toFixed(0)} 80% 58%)`;
}

function fitView(f) {
  const w = canvas.width, h = canvas.height;
  let reach = 0;
  for (const [x, y] of f.pos) reach = Math.max(reach, Math.hypot(x - f.com[0], y - f.com[1]));
  const target = (0.5 * Math.min(w, h)) / (reach * 1.15 + 2 * f.r_c);
  view.scale = view.fresh ? target : 0.9 * view.scale + 0.1 * target;
  view.fresh = false;
  view.cx = f.com[0];
  view.cy = f.com[1];
}

const toScreen = (x, y) => [canvas.width / 2 + (x - view.cx) * view.scale,
                            canvas.height / 2 - (y - view.cy) * view.scale];

function drawGrid() {
  const w = canvas.width, h = canvas.height;
  const span = w / view.scale;
  const step = Math.pow(10, Math.floor(Math.log10(span / 4)));
  ctx.strokeStyle = "#1d252d";
  ctx.lineWidth = 1;
  ctx.beginPath();
  const x0 = Math.floor((view.cx - w / 2 / view.scale) / step) * step;
  for (let x = x0; x < view.cx + w / 2 / view.scale; x += step) {
    const [sx] = toScreen(x, 0); ctx.moveTo(sx, 0); ctx.lineTo(sx, h);
  }
  const y0 = Math.floor((view.cy - h / 2 / view.scale) / step) * step;
  for (let y = y0; y < view.cy + h / 2 / view.scale; y += step) {
    const [, sy] = toScreen(0, y); ctx.moveTo(0, sy); ctx.lineTo(w, sy);
  }
  ctx.stroke();
  ctx.fillStyle = "#56626e";
  ctx.font = `${12 * devicePixelRatio}px system-ui`;
  ctx.fillText(`grid ${step} m · N ↑`, canvas.width - 120 * devicePixelRatio, 20 * devicePixelRatio);
}

function drawGraph(f) {
  // neighbours within r_c through a grid of r_c cells
  const rc = f.r_c, cells = new Map();
  f.pos.forEach(([x, y], i) => {
    const key = `${Math.floor(x / rc)},${Math.floor(y / rc)}`;
    if (!cells.has(key)) cells.set(key, []);
    cells.get(key).push(i);
  });
  ctx.strokeStyle = "rgba(120, 160, 200, 0.35)";
  ctx.lineWidth = 1;
  ctx.beginPath();
  f.pos.forEach(([x, y], i) => {
    const cx = Math.floor(x / rc), cy = Math.floor(y / rc);
    for (let dx = -1; dx <= 1; dx++) for (let dy = -1; dy <= 1; dy++) {
      for (const j of cells.get(`${cx + dx},${cy + dy}`) || []) {
        if (j <= i) continue;
        const [u, v] = f.pos[j];
        if ((u - x) ** 2 + (v - y) ** 2 <= rc * rc) {
          const [ax, ay] = toScreen(x, y), [bx, by] = toScreen(u, v);
          ctx.moveTo(ax, ay); ctx.lineTo(bx, by);
        }
      }
    }
  });
  ctx.stroke();
}

function arrow(x, y, vx, vy, colour, dash) {
  const [sx, sy] = toScreen(x, y);
  const k = 3 * view.scale;  // 3 s of travel
  const ex = sx + vx * k, ey = sy - vy * k;
  const len = Math.hypot(ex - sx, ey - sy);
  ctx.strokeStyle = colour;
  ctx.fillStyle = colour;
  ctx.lineWidth = 2.5 * devicePixelRatio;
  ctx.setLineDash(dash ? [8, 6] : []);
  ctx.beginPath(); ctx.moveTo(sx, sy); ctx.lineTo(ex, ey); ctx.stroke();
  ctx.setLineDash([]);
  if (len < 4) return;
  const ux = (ex - sx) / len, uy = (ey - sy) / len, head = 10 * devicePixelRatio;
  ctx.beginPath();
  ctx.moveTo(ex, ey);
  ctx.lineTo(ex - head * ux - 0.5 * head * uy, ey - head * uy + 0.5 * head * ux);
  ctx.lineTo(ex - head * ux + 0.5 * head * uy, ey - head * uy - 0.5 * head * ux);
  ctx.closePath(); ctx.fill();
}

function draw() {
  const f = state.frame;
  if (!f) return;
  fitView(f);
  ctx.fillStyle = "#101418";
  ctx.fillRect(0, 0, canvas.width, canvas.height);
  drawGrid();
  if ($("graph").checked) drawGraph(f);
  if ($("path").checked && state.path.length > 1) {
    ctx.strokeStyle = "rgba(230, 230, 230, 0.8)";
    ctx.lineWidth = 1.5 * devicePixelRatio;
    ctx.beginPath();
    state.path.forEach(([x, y], i) => {
      const [sx, sy] = toScreen(x, y);
      if (i === 0) ctx.moveTo(sx, sy); else ctx.lineTo(sx, sy);
    });
    ctx.stroke();
  }
  const radius = Math.max(2 * devicePixelRatio, 0.45 * view.scale);
  const selected = new Set(state.selected);
  f.pos.forEach(([x, y], i) => {
    const [sx, sy] = toScreen(x, y);
    ctx.fillStyle = speedColour(f.speed[i]);
    ctx.beginPath(); ctx.arc(sx, sy, radius, 0, 2 * Math.PI); ctx.fill();
    if (selected.has(i)) {
      ctx.strokeStyle = "#ffffff"; ctx.lineWidth = 1.5 * devicePixelRatio; ctx.stroke();
    }
  });
  arrow(f.com[0], f.com[1], f.com_vel[0], f.com_vel[1], "#ff9f43", false);
  const one = f.groups.length === 1 ? f.groups[0] : null;
  if (one && one.speed > 0) {  // dashed, over the velocity: both show where they agree
    const t = (one.heading * Math.PI) / 180;
    arrow(f.com[0], f.com[1], one.speed * Math.sin(t), one.speed * Math.cos(t), "#5fc8ff", true);
  }
  if (drag) {
    ctx.strokeStyle = "#ffd34d";
    ctx.lineWidth = 1;
    ctx.strokeRect(drag.x0, drag.y0, drag.x1 - drag.x0, drag.y1 - drag.y0);
  }
}

function resize() {
  canvas.width = canvas.clientWidth * devicePixelRatio;
  canvas.height = canvas.clientHeight * devicePixelRatio;
  draw();
}

// ------------------------------------------------------------------ selection
function canvasPoint(event) {
  const box = canvas.getBoundingClientRect();
  return [(event.clientX - box.left) * devicePixelRatio, (event.clientY - box.top) * devicePixelRatio];
}

canvas.addEventListener("mousedown", (event) => {
  const [x, y] = canvasPoint(event);
  drag = { x0: x, y0: y, x1: x, y1: y, add: event.shiftKey };
});
canvas.addEventListener("mousemove", (event) => {
  if (!drag) return;
  [drag.x1, drag.y1] = canvasPoint(event);
  draw();
});
window.addEventListener("mouseup", () => {
  if (!drag || !state.frame) { drag = null; return; }
  const [lx, hx] = [Math.min(drag.x0, drag.x1), Math.max(drag.x0, drag.x1)];
  const [ly, hy] = [Math.min(drag.y0, drag.y1), Math.max(drag.y0, drag.y1)];
  const inside = [];
  if (hx - lx > 3 && hy - ly > 3) {
    state.frame.pos.forEach(([x, y], i) => {
      const [sx, sy] = toScreen(x, y);
      if (sx >= lx && sx <= hx && sy >= ly && sy <= hy) inside.push(i);
    });
  }
  select(drag.add ? [...new Set([...state.selected, ...inside])] : inside);
  drag = null;
  draw();
});

function select(robots) {
  state.selected = robots.sort((a, b) => a - b);
  const n = state.selected.length;
  $("target").textContent = n ? `${n} selected robot${n > 1 ? "s" : ""}` : "the fleet";
  $("clear-selection").disabled = n === 0;
}

// ------------------------------------------------------------------ controls
$("command-form").addEventListener("submit", (event) => {
  event.preventDefault();
  const raw = $("heading").value.trim();
  const heading = raw === "" ? null : (Number.isFinite(Number(raw)) ? Number(raw) : raw);
  send({ type: "command", text: $("command").value, heading,
         robots: state.selected.length ? state.selected : null });
});
$("clear-selection").addEventListener("click", () => { select([]); draw(); });
$("pause").addEventListener("click", () => send({ type: "pause", paused: !(state.frame && state.frame.paused) }));
$("reset").addEventListener("click", () => send({ type: "reset" }));
$("slower").addEventListener("click", () => send({ type: "rate", value: (state.frame ? state.frame.rate : 1) / 2 }));
$("faster").addEventListener("click", () => send({ type: "rate", value: (state.frame ? state.frame.rate : 1) * 2 }));
$("faults-apply").addEventListener("click", () => send({
  type: "faults", loss: Number($("loss").value), delay: Number($("delay").value) }));
$("graph").addEventListener("change", draw);
$("path").addEventListener("change", draw);
window.addEventListener("resize", resize);

resize();
connect();
