// placemap's dashboard: plain JS over the REST API, no build step. Every
// number drawn comes from /v1 or /metrics; nothing here is computed that
// the server does not also answer. Text from the server goes in through
// textContent only (map names and sources are user input).
"use strict";

const SVG = "http://www.w3.org/2000/svg";
const W = 800, H = 600, PAD = 24;
const PALETTE = ["#2a6fdb", "#c2417a", "#2a9d8f", "#8a5cd1", "#e76f51", "#5c8a1f", "#b08900", "#3d5a80"];
const RATE_SAMPLES = 60;

const state = {
  key: sessionStorage.getItem("placemap.key") || "",
  map: null,
  maps: [],
  sessions: [],
  tracks: null,
  tracksFor: "",
  queries: [],
  prevLookups: null,
  rates: [],
};

class AuthNeeded extends Error {}

async function api(path, asText) {
  const headers = {};
  if (state.key) headers.Authorization = "Bearer " + state.key;
  const r = await fetch(path, { headers });
  if (r.status === 401 || r.status === 403) {
    const p = await r.json().catch(() => ({}));
    showAuth(p.detail || r.statusText);
    throw new AuthNeeded(p.detail);
  }
  if (!r.ok) {
    const p = await r.json().catch(() => ({ detail: r.statusText }));
    throw new Error(path + ": " + (p.detail || r.status));
  }
  return asText ? r.text() : r.json();
}

function showAuth(why) {
  const form = document.getElementById("auth");
  form.hidden = false;
  document.getElementById("auth-why").textContent = why || "";
}

function el(tag, attrs, text) {
  const e = tag.startsWith("svg:") ? document.createElementNS(SVG, tag.slice(4)) : document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}

function cells(tr, values) {
  for (const v of values) {
    const td = el("td");
    if (v instanceof Node) td.appendChild(v); else td.textContent = v;
    tr.appendChild(td);
  }
  return tr;
}

const clock = (t) => new Date(t * 1000).toLocaleTimeString([], { hour12: false });
const day = (t) => new Date(t * 1000).toISOString().slice(0, 16).replace("T", " ");
const colour = (i) => PALETTE[i % PALETTE.length];
const confClass = (c) => (c >= 0.7 ? "good" : c >= 0.3 ? "mid" : "bad");
const deg = (r) => (r * 180 / Math.PI).toFixed(0);

// --- maps and sessions ----------------------------------------------------

// Every page of a listing, following `next_cursor` (at most `pages`).
async function listAll(path, key, pages = 20) {
  let items = [], cursor = null;
  for (let i = 0; i < pages; i++) {
    const sep = path.includes("?") ? "&" : "?";
    const page = await api(path + sep + "limit=1000" + (cursor ? "&cursor=" + encodeURIComponent(cursor) : ""));
    items = items.concat(page[key]);
    cursor = page.next_cursor;
    if (!cursor) break;
  }
  return items;
}

async function refreshMaps() {
  state.maps = await listAll("/v1/maps", "maps");
  if (!state.map || !state.maps.some((m) => m.name === state.map)) {
    state.map = state.maps.length ? state.maps[0].name : null;
  }
  const body = document.querySelector("#maps tbody");
  body.replaceChildren();
  for (const m of state.maps) {
    const tr = cells(el("tr", { "data-map": m.name }), [m.name, m.sensor, String(m.indexed_keyframes), day(m.created)]);
    if (m.name === state.map) tr.classList.add("selected");
    tr.addEventListener("click", () => { state.map = m.name; state.tracksFor = ""; tick(); });
    body.appendChild(tr);
  }
}

async function refreshSessions() {
  const body = document.querySelector("#sessions tbody");
  document.getElementById("sessions-map").textContent = state.map ? "of " + state.map : "";
  if (!state.map) { body.replaceChildren(); state.sessions = []; return; }
  state.sessions = await listAll("/v1/maps/" + encodeURIComponent(state.map) + "/sessions", "sessions");
  body.replaceChildren();
  state.sessions.forEach((s, i) => {
    const sw = el("span", { class: "swatch track" });
    sw.style.background = colour(i);
    const row = cells(el("tr", { "data-session": String(s.id) }), [
      sw, String(s.id), s.source || "–", String(s.keyframes), s.complete ? "complete" : "open",
    ]);
    row.children[2].title = s.source;
    body.appendChild(row);
  });
}

// --- the bird's-eye plot --------------------------------------------------

async function refreshTracks() {
  if (!state.map) { state.tracks = null; return; }
  // refetch only when the map or its keyframe counts changed
  const stamp = state.map + "|" + state.sessions.map((s) => s.id + ":" + s.keyframes).join(",");
  if (stamp === state.tracksFor) return;
  state.tracks = await api("/v1/maps/" + encodeURIComponent(state.map) + "/tracks");
  state.tracksFor = stamp;
}

function drawPlot() {
  const plot = document.getElementById("plot");
  const layers = {};
  for (const name of ["tracks", "keyframes", "matches", "queries", "scale"]) {
    layers[name] = plot.querySelector("g." + name);
    layers[name].replaceChildren();
  }
  plot.querySelectorAll(".empty").forEach((e) => e.remove());
  const caption = document.getElementById("plot-caption");
  const t = state.tracks;
  const located = state.queries.filter((q) => q.map === state.map && q.pose);
  if (!t || !t.bounds) {
    caption.textContent = "";
    plot.appendChild(el("svg:text", { class: "empty", x: W / 2, y: H / 2, "text-anchor": "middle" },
      state.map ? "no keyframes in " + state.map + " yet" : "no maps yet"));
    return;
  }
  let [x0, y0, x1, y1] = t.bounds;
  for (const q of located) {
    const x = q.pose[3], y = q.pose[7];
    x0 = Math.min(x0, x); y0 = Math.min(y0, y); x1 = Math.max(x1, x); y1 = Math.max(y1, y);
  }
  const span = Math.max(x1 - x0, y1 - y0, 1);
  const s = Math.min((W - 2 * PAD) / Math.max(x1 - x0, span / 100), (H - 2 * PAD) / Math.max(y1 - y0, span / 100));
  const ox = (W - (x1 - x0) * s) / 2, oy = (H - (y1 - y0) * s) / 2;
  const px = (x) => ((x - x0) * s + ox);
  const py = (y) => (H - ((y - y0) * s + oy));

  const where = new Map();
  const order = new Map(state.sessions.map((x, i) => [x.id, i]));
  let drawn = 0, total = 0;
  const shownPoints = t.tracks.reduce((n, tr) => n + tr.points.length, 0);
  const radius = shownPoints < 300 ? 3 : shownPoints < 2000 ? 2 : 1.3;
  for (const track of t.tracks) {
    const c = colour(order.has(track.session) ? order.get(track.session) : track.session);
    total += track.keyframes;
    const pts = track.points.map((p) => px(p[1]).toFixed(1) + "," + py(p[2]).toFixed(1)).join(" ");
    const line = el("svg:polyline", { class: "track", "data-session": String(track.session), points: pts, stroke: c });
    line.appendChild(el("svg:title", {}, "session " + track.session + " · " + track.keyframes + " keyframes" + (track.complete ? "" : " · open")));
    layers.tracks.appendChild(line);
    // an anchored drive: its raw odometry, faded, beside the optimized
    // track, and its kept loop closures as thin lines
    if (track.odometry && track.odometry.length) {
      const raw = track.odometry.map((p) => px(p[1]).toFixed(1) + "," + py(p[2]).toFixed(1)).join(" ");
      const o = el("svg:polyline", { class: "track odometry", "data-session": String(track.session), points: raw, stroke: c });
      o.appendChild(el("svg:title", {}, "session " + track.session + " · its uploaded odometry, moved by map_from_session"));
      layers.tracks.appendChild(o);
    }
    for (const k of track.closures || []) {
      layers.tracks.appendChild(el("svg:line", { class: "closure", "data-session": String(track.session),
        x1: px(k[0]).toFixed(1), y1: py(k[1]).toFixed(1), x2: px(k[2]).toFixed(1), y2: py(k[3]).toFixed(1) }));
    }
    for (const p of track.points) {
      where.set(p[0], p);
      const dot = el("svg:circle", { class: "keyframe", "data-id": String(p[0]), cx: px(p[1]).toFixed(1), cy: py(p[2]).toFixed(1), r: radius });
      dot.appendChild(el("svg:title", {}, "keyframe " + p[0] + " · session " + track.session + " · (" + p[1].toFixed(1) + ", " + p[2].toFixed(1) + ") m"));
      layers.keyframes.appendChild(dot);
      drawn++;
    }
  }
  caption.textContent = state.map + ": " + total + " keyframes" + (drawn < total ? " (" + drawn + " drawn)" : "") +
    ", " + located.length + " relocalized queries" + (t.truncated ? "; later sessions not drawn" : "");

  for (const q of located) {
    const x = px(q.pose[3]), y = py(q.pose[7]);
    const yaw = Math.atan2(q.pose[4], q.pose[0]);
    const conf = q.best ? q.best[1] : 0;
    const g = el("svg:g", { class: "query-marker " + confClass(conf), "data-seq": String(q.seq) });
    // an arrow along the heading: screen y points down, so the sine flips
    const L = 14, w = 7, c = Math.cos(yaw), sn = -Math.sin(yaw);
    const tip = [x + c * L, y + sn * L], l = [x - c * 6 - sn * w, y - sn * 6 + c * w], r = [x - c * 6 + sn * w, y - sn * 6 - c * w];
    g.appendChild(el("svg:path", { d: "M" + tip + "L" + l + "L" + x + "," + y + "L" + r + "Z" }));
    g.appendChild(el("svg:title", {}, "query #" + q.seq + " · confidence " + conf.toFixed(2) + " · (" +
      q.pose[3].toFixed(1) + ", " + q.pose[7].toFixed(1) + ") m, yaw " + deg(yaw) + "°"));
    g.addEventListener("mouseenter", () => highlight(q.seq, true));
    g.addEventListener("mouseleave", () => highlight(q.seq, false));
    layers.queries.appendChild(g);
    const best = q.best && where.get(q.best[0]);
    if (best) {
      layers.matches.appendChild(el("svg:line", { class: "match", "data-seq": String(q.seq), x1: x, y1: y, x2: px(best[1]), y2: py(best[2]) }));
    }
  }

  // a scale bar of a round length near a fifth of the width
  const target = (W / 5) / s;
  const unit = Math.pow(10, Math.floor(Math.log10(target)));
  const len = [5, 2, 1].map((m) => m * unit).find((v) => v <= target) || unit;
  const bx = PAD, by = H - PAD / 2;
  layers.scale.appendChild(el("svg:line", { x1: bx, y1: by, x2: bx + len * s, y2: by }));
  layers.scale.appendChild(el("svg:text", { x: bx + len * s + 6, y: by + 4 }, len + " m"));
}

function highlight(seq, on) {
  document.querySelectorAll('[data-seq="' + seq + '"]').forEach((e) => e.classList.toggle("highlight", on));
}

// --- recent queries -------------------------------------------------------

async function refreshQueries() {
  const page = await api("/v1/queries?limit=50");
  state.queries = page.queries;
  const body = document.querySelector("#queries tbody");
  body.replaceChildren();
  for (const q of state.queries) {
    const score = el("span", {}, q.best ? q.best[1].toFixed(3) : "–");
    if (q.best && q.kind === "relocalize") score.className = "conf-" + confClass(q.best[1]);
    const pose = q.pose ? q.pose[3].toFixed(1) + ", " + q.pose[7].toFixed(1) + ", " + deg(Math.atan2(q.pose[4], q.pose[0])) : "–";
    const tr = cells(el("tr", { "data-seq": String(q.seq) }), [
      String(q.seq), clock(q.time), q.map, q.kind, String(q.k), q.best ? String(q.best[0]) : "–", score, q.ms.toFixed(1), pose,
    ]);
    tr.addEventListener("mouseenter", () => highlight(q.seq, true));
    tr.addEventListener("mouseleave", () => highlight(q.seq, false));
    body.appendChild(tr);
  }
}

// --- live metrics, from the Prometheus text -------------------------------

function parseProm(text) {
  const out = [];
  for (const line of text.split("\n")) {
    if (!line || line[0] === "#") continue;
    const m = line.match(/^([A-Za-z_:][\w:]*)(?:\{(.*)\})?\s+(\S+)$/);
    if (!m) continue;
    const labels = {};
    for (const kv of (m[2] || "").matchAll(/(\w+)="((?:[^"\\]|\\.)*)"/g)) labels[kv[1]] = kv[2];
    out.push({ name: m[1], labels, value: parseFloat(m[3]) });
  }
  return out;
}

const isLookup = (op, kind) => (kind === "relocalize" ? /relocalize$/i.test(op) : /(\/query|^Query)$/.test(op));

// histogram_quantile over both transports' buckets of one kind
function quantile(samples, kind, q) {
  const buckets = new Map();
  for (const s of samples) {
    if (s.name !== "placemap_request_duration_seconds_bucket" || !isLookup(s.labels.op, kind)) continue;
    const le = s.labels.le === "+Inf" ? Infinity : parseFloat(s.labels.le);
    buckets.set(le, (buckets.get(le) || 0) + s.value);
  }
  const les = [...buckets.keys()].sort((a, b) => a - b);
  const total = buckets.get(Infinity) || 0;
  if (!total) return null;
  const rank = q * total;
  let prevLe = 0, prevCount = 0;
  for (const le of les) {
    const c = buckets.get(le);
    if (c >= rank) {
      if (le === Infinity) return prevLe;
      return prevLe + (le - prevLe) * (rank - prevCount) / Math.max(c - prevCount, 1e-9);
    }
    prevLe = le; prevCount = c;
  }
  return null;
}

const gib = (b) => (b >= 1 << 30 ? (b / (1 << 30)).toFixed(1) + " GiB" : (b / (1 << 20)).toFixed(0) + " MiB");
const fmtMs = (s) => (s === null ? "–" : (s * 1000 < 10 ? (s * 1000).toFixed(1) : (s * 1000).toFixed(0)) + " ms");

async function refreshMetrics() {
  const samples = parseProm(await api("/metrics", true));
  const one = (name) => { const s = samples.find((x) => x.name === name); return s ? s.value : 0; };
  let requests = 0, errors = 0, lookups = 0;
  for (const s of samples) {
    if (s.name !== "placemap_requests_total") continue;
    requests += s.value;
    const st = s.labels.status;
    if (s.labels.transport === "rest" ? parseInt(st, 10) >= 400 : st !== "OK") errors += s.value;
    if (isLookup(s.labels.op, "relocalize") || isLookup(s.labels.op, "query")) lookups += s.value;
  }
  const now = performance.now() / 1000;
  if (state.prevLookups) {
    const dt = now - state.prevLookups.t;
    if (dt > 0) state.rates.push((lookups - state.prevLookups.n) / dt);
    if (state.rates.length > RATE_SAMPLES) state.rates.shift();
  }
  state.prevLookups = { t: now, n: lookups };
  const batchSum = one("placemap_relocalize_batch_size_sum"), batchCount = one("placemap_relocalize_batch_size_count");
  const shown = {
    maps: String(one("placemap_maps")),
    index_keyframes: String(one("placemap_index_keyframes")),
    keyframes_ingested: String(one("placemap_keyframes_ingested_total")),
    requests: String(requests),
    errors: String(errors),
    lookup_rate: state.rates.length ? state.rates[state.rates.length - 1].toFixed(1) : "–",
    relocalize_p50: fmtMs(quantile(samples, "relocalize", 0.5)),
    query_p50: fmtMs(quantile(samples, "query", 0.5)),
    batch_mean: batchCount ? (batchSum / batchCount).toFixed(2) : "–",
    disk_free: gib(one("placemap_store_free_bytes")) + " (reserve " + gib(one("placemap_store_min_free_bytes")) + ")",
    writable: one("placemap_store_writable") ? "taken" : "refused: disk full",
  };
  document.querySelector('dd[data-metric="writable"]').classList.toggle("conf-bad", !one("placemap_store_writable"));
  for (const [k, v] of Object.entries(shown)) document.querySelector('dd[data-metric="' + k + '"]').textContent = v;
  const top = Math.max(1, ...state.rates);
  const pts = state.rates.map((r, i) => (i * 240 / (RATE_SAMPLES - 1)).toFixed(1) + "," + (46 - r / top * 44).toFixed(1)).join(" ");
  document.querySelector("#rate-spark polyline").setAttribute("points", pts);
}

// --- the loop -------------------------------------------------------------

async function refreshStatus() {
  const pill = document.getElementById("status");
  try {
    const r = await fetch("/readyz");
    pill.textContent = await r.text();
    pill.className = "pill " + (r.ok ? "ok" : "down");
  } catch (e) {
    pill.textContent = "unreachable";
    pill.className = "pill down";
  }
}

let running = false;
async function tick() {
  if (running) return;
  running = true;
  try {
    await refreshStatus();
    await refreshMetrics();
    await refreshMaps();
    await refreshSessions();
    await refreshQueries();
    await refreshTracks();
    drawPlot();
    document.body.dataset.loaded = "true";
  } catch (e) {
    if (!(e instanceof AuthNeeded)) console.error(e);
  } finally {
    running = false;
  }
}

document.getElementById("auth").addEventListener("submit", (ev) => {
  ev.preventDefault();
  state.key = document.getElementById("key").value.trim();
  sessionStorage.setItem("placemap.key", state.key);
  document.getElementById("auth").hidden = true;
  state.tracksFor = "";
  tick();
});

tick();
setInterval(tick, 2000);
