// lapsight session replay: a recorded session's video frame by frame, both tips' paths on a
// top-view map, the feedback events on a timeline, played at the session's own speed.
// Plain JavaScript with no build step. All text from the station is inserted as text, never as HTML.
"use strict";

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
const token = params.get("token");
const COLOURS = { left: "#4aa3ff", right: "#3fd07a" };
const EXPERT_COLOURS = { left: "#c3e1ff", right: "#bdf3d3" };
const KIND_COLOURS = {
  region: "#f85149", out_of_view: "#ff8c42", hidden: "#3b6ea8", speed: "#d29922", crossing: "#c678dd",
};
const KIND_NAMES = {
  region: "outside its region", out_of_view: "out of view", hidden: "hidden by the other",
  speed: "moving fast", crossing: "crossed",
};
const sid = decodeURIComponent(location.pathname.split("/").filter(Boolean).pop() || "");

// The page's state (tests read it): the shown time, s, and whether it plays.
const R = {
  data: null, t: 0, duration: 0, playing: false, wall0: 0, t0: 0,
  frameTimes: [], loading: false, wanted: -1, shown: -1,
  expert: false, bars: [], rows: [], mapKey: "", bannerKey: "",
};
window.replay = R;

function withToken(url) {
  if (!token) return url;
  return url + (url.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(token);
}

// The index of the last of the sorted ``a`` at or before ``t`` (-1: none).
function lastAtOrBefore(a, t) {
  let lo = 0, hi = a.length;
  while (lo < hi) {
    const mid = (lo + hi) >> 1;
    if (a[mid] <= t + 1e-6) lo = mid + 1; else hi = mid;
  }
  return lo - 1;
}

// A canvas sized to its box in CSS px (``height`` CSS px), drawn at the screen's resolution.
function fit(canvas, height) {
  const dpr = window.devicePixelRatio || 1;
  const w = Math.max(1, canvas.clientWidth);
  canvas.style.height = `${height}px`;
  canvas.width = Math.round(w * dpr);
  canvas.height = Math.round(height * dpr);
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  return { ctx, w, h: height };
}

// ---------------------------------------------------------------------------- the video frame --
// One frame request at a time: the next one is asked for only when the shown one has loaded,
// always the frame of the time shown then, so a slow link skips frames and never falls behind.
function requestFrame() {
  if (!R.data || !R.data.video || R.loading || !R.frameTimes.length) return;
  const i = Math.max(0, lastAtOrBefore(R.frameTimes, R.t));
  if (i === R.shown) return;
  R.loading = true;
  R.wanted = i;
  $("frame").src = withToken(`${R.data.frame_url}?t=${R.frameTimes[i].toFixed(3)}`);
}

$("frame").addEventListener("load", () => {
  R.loading = false;
  R.shown = R.wanted;
  $("frame").dataset.frame = String(R.shown);
  $("frame").dataset.frameTime = R.frameTimes[R.shown].toFixed(3);
  requestFrame();
});

$("frame").addEventListener("error", () => {
  R.loading = false;
  R.shown = R.wanted;
  $("status").textContent = `the frame at ${fmt(R.frameTimes[R.wanted], 2)} s could not be loaded`;
});

// ---------------------------------------------------------------------------- the readout -------
function buildReadout() {
  const body = $("readout").tBodies[0];
  body.replaceChildren();
  for (const name of Object.keys(R.data.paths)) {
    const tr = el("tr");
    tr.dataset.instrument = name;
    const swatch = el("td", name);
    swatch.style.color = COLOURS[name] || "";
    tr.append(swatch, el("td", "–", "status"));
    for (const axis of ["x", "y", "z"]) {
      const td = el("td", "–", "coord");
      td.dataset.axis = axis;
      tr.append(td);
    }
    body.append(tr);
  }
}

function renderReadout() {
  for (const tr of $("readout").tBodies[0].rows) {
    const p = R.data.paths[tr.dataset.instrument];
    const i = lastAtOrBefore(p.t, R.t);
    const status = i >= 0 ? p.status[i] : "–";
    tr.cells[1].textContent = status;
    tr.cells[1].className = "status status-" + status;
    ["x", "y", "z"].forEach((axis, k) => {
      const v = i >= 0 ? p[axis][i] : null;
      tr.cells[2 + k].textContent = fmt(v);
      tr.cells[2 + k].dataset.value = v === null ? "" : String(v);
    });
    tr.dataset.row = String(i);
  }
}

// ---------------------------------------------------------------------------- the map -----------
// Box frame: x right, y away from the trainee (up on the map). The fixed layer (pad, regions,
// axes with ticks in mm, a scale bar) is drawn once per size; the paths on it at each change.
let mapBase = null;

function mapLayout() {
  const [w, d] = R.data.pad_mm || [160, 120];
  const x0 = -w / 2, x1 = w / 2, y0 = -d / 2, y1 = d / 2;
  const font = Math.max(4, Math.min(w, d) / 18);
  const left = 3.2 * font, bottom = 5.2 * font, pad = 1.2 * font;
  const canvas = $("map");
  const cssW = Math.max(200, canvas.clientWidth);
  const s = cssW / (w + left + pad);
  const H = Math.round(s * (d + pad + bottom));
  return {
    w, d, x0, x1, y0, y1, font, s, H,
    px: (x) => (x - (x0 - left)) * s,
    py: (y) => (-y - (-y1 - pad)) * s,
  };
}

function drawMapBase() {
  const L = mapLayout();
  const { ctx, w: cw, h: ch } = fit($("map"), L.H);
  ctx.clearRect(0, 0, cw, ch);
  ctx.fillStyle = "rgba(201,119,143,0.35)";
  ctx.fillRect(L.px(L.x0), L.py(L.y1), L.w * L.s, L.d * L.s);
  ctx.lineWidth = 1.2;
  ctx.setLineDash([5, 3]);
  for (const [name, poly] of Object.entries(R.data.regions || {})) {
    ctx.strokeStyle = COLOURS[name] || "#fff";
    ctx.beginPath();
    poly.forEach(([x, y], k) => (k ? ctx.lineTo(L.px(x), L.py(y)) : ctx.moveTo(L.px(x), L.py(y))));
    ctx.closePath();
    ctx.stroke();
  }
  ctx.setLineDash([]);
  const fontPx = Math.min(13, Math.max(10, L.font * L.s));
  const tick = 0.5 * L.font * L.s;
  ctx.strokeStyle = ctx.fillStyle = "#8b96a3";
  ctx.lineWidth = 1;
  ctx.font = `${fontPx}px system-ui, sans-serif`;
  ctx.beginPath();
  ctx.moveTo(L.px(L.x0), L.py(L.y0)); ctx.lineTo(L.px(L.x1), L.py(L.y0));
  ctx.moveTo(L.px(L.x0), L.py(L.y0)); ctx.lineTo(L.px(L.x0), L.py(L.y1));
  const sx = niceStep(L.w, 6), sy = niceStep(L.d, 5);
  ctx.textAlign = "center";
  ctx.textBaseline = "top";
  for (let x = Math.ceil(L.x0 / sx) * sx; x <= L.x1 + 1e-9; x += sx) {
    ctx.moveTo(L.px(x), L.py(L.y0)); ctx.lineTo(L.px(x), L.py(L.y0) + tick);
    ctx.fillText(String(Math.round(x)), L.px(x), L.py(L.y0) + tick + 1);
  }
  ctx.textAlign = "right";
  ctx.textBaseline = "middle";
  for (let y = Math.ceil(L.y0 / sy) * sy; y <= L.y1 + 1e-9; y += sy) {
    ctx.moveTo(L.px(L.x0), L.py(y)); ctx.lineTo(L.px(L.x0) - tick, L.py(y));
    ctx.fillText(String(Math.round(y)), L.px(L.x0) - tick - 2, L.py(y));
  }
  ctx.stroke();
  ctx.textAlign = "right";
  ctx.textBaseline = "top";
  ctx.fillText("x, mm", L.px(L.x1), L.py(L.y0) + tick + fontPx + 2);
  ctx.textAlign = "left";
  ctx.fillText("y, mm", 2, 2);
  // The scale bar: the largest round length up to a third of the pad's width.
  const len = niceBelow(L.w / 3);
  const by = L.py(L.y0) + tick + 2.6 * fontPx;
  ctx.strokeStyle = ctx.fillStyle = "#e8ecf1";
  ctx.lineWidth = 1.5;
  ctx.beginPath();
  ctx.moveTo(L.px(L.x0), by); ctx.lineTo(L.px(L.x0 + len), by);
  ctx.moveTo(L.px(L.x0), by - tick); ctx.lineTo(L.px(L.x0), by + tick);
  ctx.moveTo(L.px(L.x0 + len), by - tick); ctx.lineTo(L.px(L.x0 + len), by + tick);
  ctx.stroke();
  ctx.textBaseline = "middle";
  ctx.fillText(`${len} mm`, L.px(L.x0 + len) + 6, by);
  $("map").dataset.scaleMm = String(len);
  mapBase = { L, image: ctx.getImageData(0, 0, $("map").width, $("map").height) };
}

// One path up to index ``i``, lifting the pen where the tip is unknown; its last known point.
function strokePath(ctx, L, p, i) {
  let pen = false, last = null;
  ctx.beginPath();
  for (let j = 0; j <= i; j++) {
    const x = p.x[j], y = p.y[j];
    if (x === null || y === null) { pen = false; continue; }
    const X = L.px(x), Y = L.py(y);
    if (pen) ctx.lineTo(X, Y); else ctx.moveTo(X, Y);
    pen = true;
    last = [X, Y, j];
  }
  ctx.stroke();
  return last;
}

function renderMap(force) {
  const idx = Object.values(R.data.paths).map((p) => lastAtOrBefore(p.t, R.t));
  const ex = R.expert && R.data.expert ? R.data.expert.paths : null;
  const exIdx = ex ? Object.values(ex).map((p) => lastAtOrBefore(p.t, R.t)) : [];
  const key = JSON.stringify([idx, exIdx]);
  if (!force && key === R.mapKey) return;
  R.mapKey = key;
  if (!mapBase) drawMapBase();
  const { L } = mapBase;
  const ctx = $("map").getContext("2d");
  ctx.putImageData(mapBase.image, 0, 0);
  ctx.lineJoin = "round";
  if (ex) {
    ctx.setLineDash([4, 3]);
    ctx.lineWidth = 1.2;
    Object.entries(ex).forEach(([name, p], k) => {
      ctx.strokeStyle = EXPERT_COLOURS[name] || "#ddd";
      const last = strokePath(ctx, L, p, exIdx[k]);
      if (last && last[2] === exIdx[k]) {
        ctx.setLineDash([]);
        ctx.beginPath();
        ctx.arc(last[0], last[1], 5, 0, 2 * Math.PI);
        ctx.stroke();
        ctx.setLineDash([4, 3]);
      }
    });
    ctx.setLineDash([]);
  }
  ctx.lineWidth = 1.6;
  Object.entries(R.data.paths).forEach(([name, p], k) => {
    ctx.strokeStyle = ctx.fillStyle = COLOURS[name] || "#fff";
    const last = strokePath(ctx, L, p, idx[k]);
    if (last && last[2] === idx[k]) { // the tip where it is now (known in this row)
      ctx.beginPath();
      ctx.arc(last[0], last[1], 5, 0, 2 * Math.PI);
      ctx.fill();
    }
  });
  $("map").dataset.rows = idx.join(",");
}

// ---------------------------------------------------------------------------- the timeline ------
// Each event from its start to its end (or the session's end) as a bar in its instrument's row
// (a third row for events of both instruments), coloured by kind; the shown time as a line.
const TL = { top: 4, row: 12, height: 56 };

function buildBars() {
  const open = new Map();
  const bars = [];
  const names = Object.keys(R.data.paths);
  R.rows = [...names, null];
  for (const e of R.data.events) {
    const key = `${e.kind}|${e.instrument || ""}`;
    if (e.state === "end") {
      const s = open.get(key);
      if (s) { bars.push({ t0: s.t_s, t1: e.t_s, ev: s }); open.delete(key); }
    } else if (e.state === "start") {
      if (!open.has(key)) open.set(key, e);
    } else {
      bars.push({ t0: e.t_s, t1: e.t_s, ev: e });
    }
  }
  for (const s of open.values()) bars.push({ t0: s.t_s, t1: R.duration, ev: s });
  bars.sort((a, b) => a.t0 - b.t0);
  bars.forEach((b) => { b.row = Math.max(0, R.rows.indexOf(b.ev.instrument || null)); });
  R.bars = bars;
}

function timeX(t, w) { return R.duration > 0 ? (t / R.duration) * w : 0; }

function fitTimeline() {
  Object.assign(TL, fit($("timeline"), TL.height));
}

function renderTimeline() {
  const { ctx, w, h } = TL;
  ctx.fillStyle = "#1b2027";
  ctx.fillRect(0, 0, w, h);
  for (const b of R.bars) {
    ctx.fillStyle = KIND_COLOURS[b.ev.kind] || "#aaa";
    const x0 = timeX(b.t0, w), x1 = Math.max(timeX(b.t1, w), x0 + 3);
    ctx.fillRect(x0, TL.top + b.row * TL.row + 1, x1 - x0, TL.row - 2);
  }
  // Seconds along the bottom.
  ctx.fillStyle = ctx.strokeStyle = "#8b96a3";
  ctx.lineWidth = 1;
  ctx.font = "10px system-ui, sans-serif";
  ctx.textBaseline = "bottom";
  const step = niceStep(Math.max(R.duration, 1), Math.max(2, Math.floor(w / 80)));
  ctx.beginPath();
  for (let t = 0; t <= R.duration + 1e-9; t += step) {
    const x = timeX(t, w);
    ctx.moveTo(x, h - 15); ctx.lineTo(x, h - 12);
    ctx.textAlign = t === 0 ? "left" : x > w - 20 ? "right" : "center";
    ctx.fillText(`${Math.round(t * 10) / 10} s`, x, h);
  }
  ctx.stroke();
  const x = timeX(R.t, w);
  ctx.strokeStyle = "#e8ecf1";
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.moveTo(x, 0); ctx.lineTo(x, h - 15);
  ctx.stroke();
}

// Where bar ``k`` starts, in the page's coordinates (tests click there).
R.markAt = (k) => {
  const b = R.bars[k];
  const r = $("timeline").getBoundingClientRect();
  return { x: r.left + timeX(b.t0, r.width) + 1.5, y: r.top + TL.top + b.row * TL.row + TL.row / 2, t: b.t0 };
};

$("timeline").addEventListener("click", (ev) => {
  if (!R.data) return;
  const r = ev.currentTarget.getBoundingClientRect();
  const x = ev.clientX - r.left, y = ev.clientY - r.top;
  const row = Math.floor((y - TL.top) / TL.row);
  const tol = 4; // px
  let hit = null;
  for (const b of R.bars) { // in the row clicked, the bar under the click
    if (b.row !== row) continue;
    const x0 = timeX(b.t0, r.width), x1 = Math.max(timeX(b.t1, r.width), x0 + 3);
    if (x >= x0 - tol && x <= x1 + tol && (!hit || b.t0 > hit.t0)) hit = b;
  }
  if (!hit) { // else a start near the click in any row
    let best = tol + 1;
    for (const b of R.bars) {
      const d = Math.abs(timeX(b.t0, r.width) - x);
      if (d < best) { best = d; hit = b; }
    }
  }
  seek(hit ? hit.t0 : (x / r.width) * R.duration);
});

// ---------------------------------------------------------------------------- events and banners
function buildEvents() {
  const list = $("events");
  list.replaceChildren();
  if (!R.bars.length) list.append(el("li", "no feedback events in this session", "muted"));
  for (const b of R.bars) {
    const li = el("li");
    const button = el("button", `${fmt(b.t0, 1)} s`, "jump");
    button.type = "button";
    button.title = "go to this event";
    button.style.borderColor = KIND_COLOURS[b.ev.kind] || "#aaa";
    button.addEventListener("click", () => seek(b.t0));
    li.append(button, el("span", ` ${b.ev.message}`));
    list.append(li);
  }
  const legend = $("legend");
  legend.replaceChildren();
  const kinds = [...new Set(R.bars.map((b) => b.ev.kind))];
  for (const kind of kinds) {
    const item = el("span", KIND_NAMES[kind] || kind, "legend-item");
    const dot = el("i");
    dot.style.background = KIND_COLOURS[kind] || "#aaa";
    item.prepend(dot);
    legend.append(item);
  }
  if (kinds.length) legend.append(el("span", `rows: ${R.rows.map((r) => r || "both").join(", ")}`));
}

function renderBanners() {
  const on = R.bars.filter((b) => b.t0 <= R.t + 1e-6 && (R.t < b.t1 || b.t0 === b.t1 && R.t - b.t0 < 0.5));
  const key = on.map((b) => `${b.t0}|${b.ev.kind}|${b.ev.instrument}`).join(",");
  if (key === R.bannerKey) return;
  R.bannerKey = key;
  const box = $("banners");
  box.replaceChildren();
  for (const b of on) {
    const div = el("div", b.ev.message, "banner kind-" + b.ev.kind);
    div.dataset.kind = b.ev.kind;
    box.append(div);
  }
}

// ---------------------------------------------------------------------------- time --------------
function setTime(t, fromSlider) {
  R.t = Math.min(Math.max(0, t), R.duration);
  if (!fromSlider) $("scrub").value = String(R.t);
  $("clock").textContent = `${fmt(R.t, 2)} / ${fmt(R.duration, 2)} s`;
  $("clock").dataset.t = R.t.toFixed(3);
  renderReadout();
  renderMap(false);
  renderTimeline();
  renderBanners();
  requestFrame();
}

// Go to ``t`` at once; playing goes on from there.
function seek(t) {
  setTime(t, false);
  if (R.playing) { R.t0 = R.t; R.wall0 = performance.now(); }
}

function setPlaying(on) {
  R.playing = on;
  document.body.dataset.playing = on ? "1" : "0";
  $("play").textContent = on ? "Pause" : "Play";
  if (on) {
    if (R.t >= R.duration - 1e-3) setTime(0, false);
    R.t0 = R.t;
    R.wall0 = performance.now();
  }
}

// At the session's own speed: the shown time is the session clock, whatever the frame rate.
function tick(now) {
  if (R.playing) {
    let t = R.t0 + (now - R.wall0) / 1000;
    if (t >= R.duration) { t = R.duration; setPlaying(false); }
    setTime(t, false);
  }
  requestAnimationFrame(tick);
}

$("play").addEventListener("click", () => setPlaying(!R.playing));
$("scrub").addEventListener("input", (ev) => {
  setTime(Number(ev.target.value), true);
  if (R.playing) { R.t0 = R.t; R.wall0 = performance.now(); }
});
$("expert").addEventListener("change", (ev) => {
  R.expert = ev.target.checked;
  renderMap(true);
});
window.addEventListener("resize", () => {
  if (!R.data) return;
  mapBase = null;
  renderMap(true);
  fitTimeline();
  renderTimeline();
});

// "2026-12-23T10:04:05+00:00" -> "2026-12-23 10:04" in the station's local time.
function localDate(iso) {
  const d = new Date(iso);
  if (!iso || isNaN(d)) return iso || "";
  const p = (n) => String(n).padStart(2, "0");
  return `${d.getFullYear()}-${p(d.getMonth() + 1)}-${p(d.getDate())} ${p(d.getHours())}:${p(d.getMinutes())}`;
}

async function load() {
  $("home").href = withToken(BOX_BASE + "/");
  let data;
  try {
    const r = await fetch(withToken(`${BOX_BASE}/api/sessions/${encodeURIComponent(sid)}/replay`));
    data = await r.json().catch(() => ({}));
    if (!r.ok) throw new Error(data.detail || data.error || r.statusText);
  } catch (e) {
    $("status").textContent = `cannot replay session ${sid}: ${e.message}`;
    return;
  }
  R.data = data;
  R.duration = data.duration_s || 0;
  R.frameTimes = data.frame_times_s || [];
  document.title = `lapsight replay: ${data.sid}`;
  $("title").textContent = data.trainee ? `${data.trainee} · ${data.task}` : data.task;
  $("meta").textContent = `${data.sid} · ${localDate(data.started_utc)} · ${fmt(R.duration, 1)} s` +
    (data.video ? ` · ${data.frames} frames` : " · no video");
  if (data.report_url) {
    $("report-link").href = withToken(data.report_url);
    $("report-link").classList.remove("hidden");
  }
  $("no-video").classList.toggle("hidden", !!data.video);
  $("frame").classList.toggle("hidden", !data.video);
  if (data.expert) {
    $("expert-box").classList.remove("hidden");
    $("expert-who").textContent = `(dashed: ${data.expert.trainee}, ${localDate(data.expert.date_utc)})`;
  }
  const problems = $("problems");
  problems.replaceChildren();
  for (const p of data.problems || []) problems.append(el("li", p));
  $("scrub").max = String(R.duration);
  $("scrub").disabled = $("play").disabled = false;
  buildReadout();
  buildBars();
  buildEvents();
  $("status").textContent = "";
  fitTimeline();
  document.body.dataset.ready = "1";
  setTime(0, false);
  requestAnimationFrame(tick);
}

load();
