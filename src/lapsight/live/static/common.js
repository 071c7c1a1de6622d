// lapsight: what the dashboard (app.js) and the replay (replay.js) share. Plain JavaScript with
// no build step, loaded before either page's script. Text goes in as text, never as HTML.
"use strict";

// The box's prefix of the station's URLs: "" on the first (or only) box's page at /, "/box/ID"
// on a box's page at /box/ID/ (several boxes on one computer); its API, video and socket are
// under it.
const BOX_BASE = (location.pathname.match(/^\/box\/[A-Za-z0-9_-]+(?=\/)/) || [""])[0];

function el(tag, text, cls) {
  const e = document.createElement(tag);
  if (text !== undefined && text !== null) e.textContent = String(text);
  if (cls) e.className = cls;
  return e;
}

function fmt(v, d = 1) {
  return v === null || v === undefined ? "–" : Number(v).toFixed(d);
}

// A round step (1, 2 or 5 times a power of ten) at least span / n.
function niceStep(span, n) {
  const raw = span / n;
  const p = Math.pow(10, Math.floor(Math.log10(raw)));
  for (const m of [1, 2, 5, 10]) if (m * p >= raw) return m * p;
  return 10 * p;
}

// The largest round length (1, 2 or 5 times a power of ten) up to ``most``.
function niceBelow(most) {
  const p = Math.pow(10, Math.floor(Math.log10(most)));
  for (const m of [5, 2, 1]) if (m * p <= most) return m * p;
  return p;
}
