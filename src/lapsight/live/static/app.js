// lapsight live dashboard: state over a WebSocket, video as MJPEG, a small JSON API.
// Plain JavaScript with no build step. All text from the station is inserted as text, never as HTML.
"use strict";

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
const token = params.get("token");
const q = token ? `?token=${encodeURIComponent(token)}` : "";
const COLOURS = { left: "#4aa3ff", right: "#3fd07a" };
let calibrating = null;
let lastState = null;

function el(tag, text, cls) {
  const e = document.createElement(tag);
  if (text !== undefined && text !== null) e.textContent = String(text);
  if (cls) e.className = cls;
  return e;
}

function fmt(v, d = 1) {
  return v === null || v === undefined ? "–" : Number(v).toFixed(d);
}

async function api(path, body) {
  const sep = path.includes("?") ? "&" : "?";
  const url = token ? `${path}${sep}token=${encodeURIComponent(token)}` : path;
  const r = await fetch(url, {
    method: body === undefined ? "GET" : "POST",
    headers: { "Content-Type": "application/json" },
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  const data = await r.json().catch(() => ({}));
  if (!r.ok) throw new Error(data.detail || data.error || r.statusText);
  return data;
}

function renderTips(s) {
  const body = $("tips").tBodies[0];
  body.replaceChildren();
  for (const [name, t] of Object.entries(s.tips || {})) {
    const tr = el("tr");
    tr.dataset.instrument = name;
    tr.append(el("td", name), el("td", t.status, "status-" + t.status));
    const xyz = t.tip_mm || [];
    for (let i = 0; i < 3; i++) tr.append(el("td", fmt(xyz[i]), "coord"));
    tr.append(el("td", fmt((t.sd_mm || [])[2], 2)));
    body.append(tr);
  }
}

function svg(tag, attrs) {
  const e = document.createElementNS("http://www.w3.org/2000/svg", tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  return e;
}

function renderMap(s) {
  const map = $("map");
  map.replaceChildren();
  const [w, d] = s.pad_mm || [160, 120];
  // Box frame: x right, y away from the trainee (up on the map): draw with y flipped.
  map.append(svg("rect", { x: -w / 2, y: -d / 2, width: w, height: d, fill: "#c9778f", opacity: 0.35 }));
  for (const [name, poly] of Object.entries(s.regions || {})) {
    const pts = poly.map(([x, y]) => `${x},${-y}`).join(" ");
    map.append(svg("polygon", { points: pts, fill: "none", stroke: COLOURS[name] || "#fff", "stroke-dasharray": "3 2", "stroke-width": 0.8 }));
  }
  for (const [name, t] of Object.entries(s.tips || {})) {
    const trail = t.trail || [];
    if (trail.length > 1) {
      const pts = trail.map(([x, y]) => `${x},${-y}`).join(" ");
      map.append(svg("polyline", { points: pts, fill: "none", stroke: COLOURS[name] || "#fff", "stroke-width": 1, opacity: 0.7 }));
    }
    const p = t.tip_mm;
    if (p && p[0] !== null) {
      const c = svg("circle", { cx: p[0], cy: -p[1], r: 3, fill: COLOURS[name] || "#fff" });
      c.setAttribute("data-instrument", name);
      map.append(c);
    }
  }
}

function renderBanners(s) {
  const box = $("banners");
  box.replaceChildren();
  for (const b of s.banners || []) {
    const div = el("div", b.message, "banner " + b.kind);
    div.dataset.kind = b.kind;
    box.append(div);
  }
}

function renderMetrics(s) {
  const body = $("metrics").tBodies[0];
  body.replaceChildren();
  const r = s.running || {};
  const add = (k, v) => { const tr = el("tr"); tr.append(el("td", k), el("td", v)); body.append(tr); };
  add("task time", fmt(r.task_time_s) + " s" + (r.target_time_s ? ` / ${fmt(r.target_time_s, 0)} s` : ""));
  for (const [name, m] of Object.entries(r.instruments || {})) {
    add(`${name} path`, fmt(m.path_length_mm, 0) + " mm");
    add(`${name} speed`, fmt(m.speed_mm_s, 0) + " mm/s");
    add(`${name} in region`, m.region_share === null ? "–" : fmt(100 * m.region_share, 0) + " %");
    add(`${name} excursions`, fmt(m.region_excursions, 0));
  }
  add("crossings", fmt((r.bimanual || {}).crossings, 0));
}

function renderSessions(sessions, s) {
  sessions.replaceChildren();
  for (const x of s.sessions || []) {
    const li = el("li", `${x.sid}: ${x.trainee}, ${x.task}, ${x.frames} frames `);
    if (x.report) {
      const a = el("a", "report");
      a.href = `/sessions/${encodeURIComponent(x.sid)}/report${q}`;
      a.target = "_blank";
      a.className = "report-link";
      li.append(a);
    } else if (x.problems && x.problems.length) {
      li.append(el("span", "(" + x.problems.join("; ") + ")", "muted"));
    }
    sessions.append(li);
  }
  for (const u of s.unfinished || []) {
    const why = u.why === "interrupted" ? "unfinished (the station stopped while recording)" : "not stored in the database";
    sessions.append(el("li", `${u.sid}: ${u.trainee}, ${u.task}, about ${u.frames} frames: ${why}; restart with --recover to store it`, "unfinished"));
  }
}

function renderLists(s) {
  const recent = $("recent");
  recent.replaceChildren();
  for (const e of (s.recent || []).slice(-8).reverse()) {
    recent.append(el("li", `${fmt(e.t_s)} s ${e.state === "end" ? "✓" : "!"} ${e.message}`));
  }
  const sessions = $("sessions");
  // Rebuilt only when it changed: a link must not be replaced under the cursor every update.
  const key = JSON.stringify([s.sessions || [], s.unfinished || []]);
  if (sessions.dataset.key !== key) {
    sessions.dataset.key = key;
    renderSessions(sessions, s);
  }
  const msgs = $("messages");
  msgs.replaceChildren();
  for (const m of (s.messages || []).slice(-6)) msgs.append(el("li", m));
  const rec = s.recording;
  $("session-state").textContent = rec ? `recording ${rec.sid} (${rec.frames} frames)` : (s.alert || "not recording");
  $("session-state").classList.toggle("alert", !rec && !!s.alert);
  $("start").disabled = !!rec;
  $("stop").disabled = !rec;
}

function render(s) {
  lastState = s;
  $("conn").textContent = s.state === "live" ? "live" : s.state;
  $("conn").className = "pill " + (s.state === "live" ? "live" : "down");
  $("rate").textContent = `${fmt(s.fps)} fps · latency ${fmt((s.latency_ms || {}).median, 0)} ms · dropped ${s.dropped || 0} · frame ${s.frame ?? "–"}`;
  $("rate").dataset.frame = s.frame ?? "";
  renderTips(s);
  renderMap(s);
  renderBanners(s);
  renderMetrics(s);
  renderLists(s);
  const sel = $("calib-instrument");
  if (!sel.options.length) for (const name of Object.keys(s.tips || {})) sel.append(new Option(name, name));
}

function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/ws${q}`);
  ws.onmessage = (m) => render(JSON.parse(m.data));
  ws.onclose = () => {
    $("conn").textContent = "reconnecting…";
    $("conn").className = "pill down";
    setTimeout(connect, 1000);
  };
}

$("session-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  try {
    await api("/api/session/start", { trainee: $("trainee").value, task: $("task").value });
  } catch (e) { alert(e.message); }
});

$("stop").addEventListener("click", async () => {
  $("stop").disabled = true;
  $("session-state").textContent = "saving and assessing…";
  try {
    const r = await api("/api/session/stop", {});
    $("session-state").textContent = r.report_url ? "saved" : "saved (" + (r.problems || []).join("; ") + ")";
  } catch (e) { alert(e.message); }
});

$("calib-start").addEventListener("click", () => {
  calibrating = $("calib-instrument").value;
  $("calib-name").textContent = calibrating;
  $("calib-hint").classList.remove("hidden");
});

$("video").addEventListener("click", async (ev) => {
  if (!calibrating) return;
  const r = ev.target.getBoundingClientRect();
  const u = (ev.clientX - r.left) / r.width, v = (ev.clientY - r.top) / r.height;
  const name = calibrating;
  calibrating = null;
  $("calib-hint").classList.add("hidden");
  try {
    const res = await api("/api/calibrate", { instrument: name, u, v });
    $("calib-result").textContent = `${name}: HSV ${res.hsv_low.join(",")} … ${res.hsv_high.join(",")}`;
  } catch (e) { $("calib-result").textContent = e.message; }
});

$("history-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const body = $("history").tBodies[0];
  body.replaceChildren();
  try {
    const r = await api("/api/history?trainee=" + encodeURIComponent($("history-name").value));
    for (const x of r.sessions) {
      const tr = el("tr");
      tr.append(el("td", x.date || x.started || ""), el("td", x.task || ""), el("td", x.verdict || ""));
      body.append(tr);
    }
  } catch (e) { body.append(el("tr", e.message)); }
});

$("video").src = "/video.mjpg" + q;
connect();
