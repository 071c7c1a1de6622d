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
let taskTouched = false; // the trainee chose a task: the station's no longer preselects it
let stopping = false; // "Stop & save" sent, its answer not back yet

async function api(path, body) {
  const sep = path.includes("?") ? "&" : "?";
  const url = BOX_BASE + (token ? `${path}${sep}token=${encodeURIComponent(token)}` : path);
  const r = await fetch(url, {
    method: body === undefined ? "GET" : "POST",
    headers: { "Content-Type": "application/json" },
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  const data = await r.json().catch(() => ({}));
  if (!r.ok) throw new Error(data.detail || data.error || r.statusText);
  return data;
}

function withToken(url) {
  return url + q;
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

function svg(tag, attrs, text) {
  const e = document.createElementNS("http://www.w3.org/2000/svg", tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = String(text);
  return e;
}

// The map's fixed layer (pad, regions, axes with ticks in mm, a scale bar), drawn again only
// when the pad or the regions change; the tips and trails go in #map-live.
function renderMapFrame(map, s) {
  const [w, d] = s.pad_mm || [160, 120];
  const x0 = -w / 2, x1 = w / 2, y0 = -d / 2, y1 = d / 2;
  const font = Math.max(4, Math.min(w, d) / 18);
  const left = 3.2 * font, bottom = 5.2 * font, pad = 1.2 * font;
  // Box frame: x right, y away from the trainee (up on the map): drawn with y flipped.
  map.setAttribute("viewBox", `${x0 - left} ${-y1 - pad} ${w + left + pad} ${d + pad + bottom}`);
  map.replaceChildren();
  map.append(svg("rect", { x: x0, y: -y1, width: w, height: d, fill: "#c9778f", opacity: 0.35, class: "pad" }));
  for (const [name, poly] of Object.entries(s.regions || {})) {
    const pts = poly.map(([x, y]) => `${x},${-y}`).join(" ");
    map.append(svg("polygon", { points: pts, fill: "none", stroke: COLOURS[name] || "#fff", "stroke-dasharray": "3 2", "stroke-width": 0.8 }));
  }
  const axes = svg("g", { class: "axes", stroke: "#8b96a3", "stroke-width": 0.4, fill: "#8b96a3", "font-size": font });
  const tick = font * 0.5;
  axes.append(svg("line", { x1: x0, y1: -y0, x2: x1, y2: -y0, class: "x-axis" }));
  axes.append(svg("line", { x1: x0, y1: -y0, x2: x0, y2: -y1, class: "y-axis" }));
  const sx = niceStep(w, 6), sy = niceStep(d, 5);
  for (let x = Math.ceil(x0 / sx) * sx; x <= x1 + 1e-9; x += sx) {
    axes.append(svg("line", { x1: x, y1: -y0, x2: x, y2: -y0 + tick }));
    axes.append(svg("text", { x, y: -y0 + tick + font, "text-anchor": "middle", stroke: "none", class: "x-tick" }, Math.round(x)));
  }
  for (let y = Math.ceil(y0 / sy) * sy; y <= y1 + 1e-9; y += sy) {
    axes.append(svg("line", { x1: x0, y1: -y, x2: x0 - tick, y2: -y }));
    axes.append(svg("text", { x: x0 - tick - font * 0.3, y: -y + font * 0.35, "text-anchor": "end", stroke: "none", class: "y-tick" }, Math.round(y)));
  }
  axes.append(svg("text", { x: x1, y: -y0 + tick + 2.2 * font, "text-anchor": "end", stroke: "none" }, "x, mm"));
  axes.append(svg("text", { x: x0 - left + font * 0.2, y: -y1 - pad + font, stroke: "none" }, "y, mm"));
  map.append(axes);
  // The scale bar: the largest round length up to a third of the pad's width.
  const len = niceBelow(w / 3);
  const by = -y0 + tick + 3.8 * font;
  const bar = svg("g", { class: "scale-bar", "data-mm": len, stroke: "#e8ecf1", "stroke-width": 0.8, fill: "#e8ecf1", "font-size": font });
  bar.append(svg("line", { x1: x0, y1: by, x2: x0 + len, y2: by, class: "scale-line" }));
  bar.append(svg("line", { x1: x0, y1: by - tick, x2: x0, y2: by + tick }));
  bar.append(svg("line", { x1: x0 + len, y1: by - tick, x2: x0 + len, y2: by + tick }));
  bar.append(svg("text", { x: x0 + len + font * 0.5, y: by + font * 0.35, stroke: "none", class: "scale-label" }, `${len} mm`));
  map.append(bar);
  map.append(svg("g", { id: "map-live" }));
}

function renderMap(s) {
  const map = $("map");
  const key = JSON.stringify([s.pad_mm || null, s.regions || null]);
  if (map.dataset.key !== key) {
    map.dataset.key = key;
    renderMapFrame(map, s);
  }
  const live = $("map-live");
  live.replaceChildren();
  for (const [name, t] of Object.entries(s.tips || {})) {
    const trail = t.trail || [];
    if (trail.length > 1) {
      const pts = trail.map(([x, y]) => `${x},${-y}`).join(" ");
      live.append(svg("polyline", { points: pts, fill: "none", stroke: COLOURS[name] || "#fff", "stroke-width": 1, opacity: 0.7 }));
    }
    const p = t.tip_mm;
    if (p && p[0] !== null) {
      const c = svg("circle", { cx: p[0], cy: -p[1], r: 3, fill: COLOURS[name] || "#fff" });
      c.setAttribute("data-instrument", name);
      live.append(c);
    }
  }
}

function renderBanners(s) {
  const box = $("banners");
  box.replaceChildren();
  for (const b of s.banners || []) {
    // "kind-" + kind: a kind's name must not meet the page's own classes ("hidden").
    const div = el("div", b.message, "banner kind-" + b.kind);
    div.dataset.kind = b.kind;
    if (b.instrument) div.dataset.instrument = b.instrument;
    box.append(div);
  }
}

function metricRows(body, r) {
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

// The running metrics run only while a session is recorded; after one, its values as they
// stood at its stop; before any, nothing.
function renderMetrics(s) {
  const table = $("metrics");
  const body = table.tBodies[0];
  body.replaceChildren();
  const last = s.last_running;
  if (s.recording && s.running) {
    table.dataset.state = "live";
    $("metrics-note").textContent = `recording ${s.recording.sid}`;
    metricRows(body, s.running);
  } else if (!s.recording && last && last.running) {
    table.dataset.state = "stopped";
    $("metrics-note").textContent = `session ${last.sid}, as it stopped`;
    metricRows(body, last.running);
  } else {
    table.dataset.state = "idle";
    $("metrics-note").textContent = "";
    const tr = el("tr");
    tr.append(el("td", s.recording ? "starting…" : "not recording: they run while a session is recorded", "muted"));
    body.append(tr);
  }
}

function renderTasks(s) {
  const sel = $("task");
  const tasks = s.tasks || [];
  const key = JSON.stringify(tasks);
  if (tasks.length && sel.dataset.key !== key) {
    sel.dataset.key = key;
    const keep = sel.value;
    sel.replaceChildren();
    for (const t of tasks) {
      const o = new Option(t.name.replace(/-/g, " "), t.name);
      o.title = t.title;
      sel.append(o);
    }
    if (keep) sel.value = keep;
  }
  // The station's task, until the trainee picks another.
  if (!taskTouched && s.task && sel.value !== s.task) sel.value = s.task;
}

// A link to a session's replay (its video, both tips' paths and its events: replay.html).
function replayLink(url) {
  const a = el("a", "replay", "replay-link");
  a.href = withToken(url);
  a.target = "_blank";
  a.rel = "noopener";
  return a;
}

function renderSessions(sessions, s) {
  sessions.replaceChildren();
  for (const x of s.sessions || []) {
    const li = el("li", `${x.sid}: ${x.trainee}, ${x.task}, ${x.frames} frames `);
    if (x.report_url) {
      const a = el("a", "report");
      a.href = withToken(x.report_url);
      a.target = "_blank";
      a.className = "report-link";
      li.append(a);
      if (x.verdict) li.append(el("span", ` · ${x.verdict}`, "muted"));
    } else if (x.problems && x.problems.length) {
      li.append(el("span", "(" + x.problems.join("; ") + ")", "muted"));
    }
    if (x.replay_url) li.append(replayLink(x.replay_url));
    sessions.append(li);
  }
  for (const u of s.unfinished || []) {
    const why = u.why === "interrupted" ? "unfinished (the station stopped while recording)" : "not stored in the database";
    sessions.append(el("li", `${u.sid}: ${u.trainee}, ${u.task}, about ${u.frames} frames: ${why}; restart with --recover to store it`, "unfinished"));
  }
}

// Recording, then saving and assessing, then the report: said by the station's state, so every
// open page shows the same.
function renderSessionState(s) {
  const rec = s.recording;
  const saving = s.saving || [];
  const done = (s.sessions || [])[(s.sessions || []).length - 1];
  const state = $("session-state");
  const button = $("open-report");
  let text, mode;
  if (rec) {
    text = `recording ${rec.sid} (${rec.frames} frames)`;
    if (rec.video_mb !== null && rec.video_mb !== undefined) {
      const per = (s.video || {}).mb_per_minute;
      text += ` · video ${fmt(rec.video_mb, 1)} MB` + (per ? ` (about ${fmt(per, 0)} MB a minute)` : "");
    } else if (rec.video_stopped) {
      text += " · video stopped";
    }
    mode = "recording";
  } else if (saving.length || stopping) {
    text = saving.length ? `saving and assessing ${saving.map((x) => x.sid).join(", ")}…` : "saving and assessing…";
    mode = "saving";
  } else if (s.alert) {
    text = s.alert;
    mode = "alert";
  } else if (done) {
    text = done.report_url
      ? `saved ${done.sid}` + (done.verdict ? `: ${done.verdict}` : "")
      : `saved ${done.sid}` + (done.problems && done.problems.length ? ` (${done.problems.join("; ")})` : "");
    mode = "saved";
  } else {
    text = "not recording";
    mode = "idle";
  }
  state.textContent = text;
  state.dataset.state = mode;
  state.className = mode === "alert" ? "alert" : mode === "saving" ? "saving" : "muted";
  const ready = !rec && !saving.length && !stopping && done && done.report_url;
  button.classList.toggle("hidden", !ready);
  if (ready) {
    const href = withToken(done.report_url);
    if (button.getAttribute("href") !== href) button.setAttribute("href", href);
    button.dataset.sid = done.sid;
    button.title = `the report of session ${done.sid}`;
  }
  $("start").disabled = !!rec;
  $("stop").disabled = !rec || stopping;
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
  renderSessionState(s);
}

// The tabs of the boxes on this computer (the page has them only when there are several): each
// says its box's state as the station pushes it; the links keep the page's token.
function renderBoxes(s) {
  for (const b of s.boxes || []) {
    const tab = document.querySelector(`#boxes a[data-box="${CSS.escape(b.id)}"]`);
    const status = tab && tab.querySelector(".box-status");
    if (!status) continue;
    if (status.textContent !== b.state) status.textContent = b.state;
    status.dataset.status = b.state;
    status.classList.toggle("recording", !!b.recording);
    tab.title = b.recording ? `${b.station}: recording ${b.recording}` : `${b.station}: ${b.state}`;
  }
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
  renderTasks(s);
  renderLists(s);
  renderBoxes(s);
  const sel = $("calib-instrument");
  if (!sel.options.length) for (const name of Object.keys(s.tips || {})) sel.append(new Option(name, name));
}

function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}${BOX_BASE}/ws${q}`);
  ws.onmessage = (m) => render(JSON.parse(m.data));
  ws.onclose = () => {
    $("conn").textContent = "reconnecting…";
    $("conn").className = "pill down";
    setTimeout(connect, 1000);
  };
}

$("task").addEventListener("change", () => { taskTouched = true; });

$("session-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  try {
    await api("/api/session/start", { trainee: $("trainee").value, task: $("task").value });
  } catch (e) { alert(e.message); }
});

$("stop").addEventListener("click", async () => {
  stopping = true;
  if (lastState) renderSessionState(lastState);
  try {
    await api("/api/session/stop", {});
  } catch (e) {
    alert(e.message);
  } finally {
    stopping = false;
    if (lastState) renderSessionState(lastState);
  }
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

// "2026-12-23T10:04:05+00:00" -> "2026-12-23 10:04" in the station's local time.
function localDate(iso) {
  const d = new Date(iso);
  if (isNaN(d)) return iso || "";
  const p = (n) => String(n).padStart(2, "0");
  return `${d.getFullYear()}-${p(d.getMonth() + 1)}-${p(d.getDate())} ${p(d.getHours())}:${p(d.getMinutes())}`;
}

$("history-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const table = $("history");
  const body = table.tBodies[0];
  body.replaceChildren();
  table.tHead.classList.add("hidden");
  try {
    const r = await api("/api/history?trainee=" + encodeURIComponent($("history-name").value));
    if (!r.sessions.length) body.append(el("tr", "no stored sessions", "muted"));
    for (const x of r.sessions) {
      const tr = el("tr");
      const date = el("td", localDate(x.date_utc), "date");
      date.title = x.date_utc;
      const verdict = el("td", x.verdict || "", "verdict verdict-" + (x.verdict || "none").replace(/ /g, "-"));
      if (x.verdict_reason) verdict.title = x.verdict_reason;
      tr.append(date, el("td", x.task || "", "task"), el("td", x.station || "–", "station"), el("td", x.duration_s === null ? "–" : fmt(x.duration_s, 0) + " s"), verdict);
      const links = el("td", null, "links");
      if (x.replay_url) links.append(replayLink(x.replay_url));
      if (x.report_url) {
        const a = el("a", "report", "report-link-past");
        a.href = withToken(x.report_url);
        a.target = "_blank";
        a.rel = "noopener";
        links.append(a);
      }
      tr.append(links);
      body.append(tr);
    }
    table.tHead.classList.toggle("hidden", !r.sessions.length);
  } catch (e) { body.append(el("tr", e.message)); }
});

for (const a of document.querySelectorAll("#boxes a.tab")) a.href = withToken(a.getAttribute("href"));
$("video").src = BOX_BASE + "/video.mjpg" + q;
connect();
