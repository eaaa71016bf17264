// The ground-station page: the sessions, and for the selected one the latest camera frame,
// its tracks (boxes, ids, classes, existence, covariance ellipses), the uncertainty map of an
// occupancy session as an overlay, a table of the tracks (one row per track, `data-track-id`)
// and a plot of tracks and latency. Live from the session's SSE stream; the stream and the
// session list reconnect by themselves when the service restarts.

const SVG = "http://www.w3.org/2000/svg";
const POLL_MS = 1000;
const RETRY_MS = 1000;
const PLOT_SECONDS = 120;

const $ = (id) => document.getElementById(id);

const page = {
  /** Session id shown, or null. */
  selected: new URLSearchParams(location.search).get("session"),
  /** Session id → { info, rate_fps, at_ms }. */
  sessions: new Map(),
  /** The selected session's stream and what it has drawn. */
  events: null,
  retry: null,
  update: null,
  /** Size of the drawing, pixels of the session's images (never shrinks while shown). */
  width: 0,
  height: 0,
  scale: 1,
  /** Sequence number of the image shown, and whether one is being fetched. */
  imageSequence: null,
  imageBusy: false,
  imageAgainAt: 0,
  imageUrl: null,
  mapBusy: false,
  mapUrl: null,
  mapSequence: null,
  /** [{ t_s, tracks, latency_ms }] of the selected session, oldest first. */
  history: [],
};

function setStatus(state, text) {
  const s = $("status");
  s.dataset.state = state;
  s.textContent = text;
}

// ---------------------------------------------------------------- the session list

async function pollSessions() {
  try {
    const response = await fetch("/v1/sessions", { cache: "no-store" });
    if (!response.ok) throw new Error(`HTTP ${response.status}`);
    const list = await response.json();
    const now = performance.now();
    const next = new Map();
    for (const info of list) {
      const before = page.sessions.get(info.id);
      let rate = before ? before.rate_fps : null;
      if (before && now > before.at_ms) {
        const frames = info.frames_processed - before.info.frames_processed;
        rate = Math.max(0, (frames * 1000) / (now - before.at_ms));
      }
      next.set(info.id, { info, rate_fps: rate, at_ms: now });
    }
    page.sessions = next;
    renderSessions();
    const selected = page.selected && next.get(page.selected);
    if (selected) {
      record({ latency_ms: selected.info.latency_ms });
      if (!page.events) connect();
    }
    if (!page.events || page.events.readyState !== EventSource.CONNECTING) {
      setStatus("live", "live");
    }
  } catch (e) {
    setStatus("reconnecting", "service unreachable, retrying…");
  } finally {
    setTimeout(pollSessions, POLL_MS);
  }
}

function renderSessions() {
  const ul = $("sessions");
  const items = [];
  for (const [id, { info, rate_fps }] of page.sessions) {
    const li = document.createElement("li");
    li.dataset.sessionId = id;
    li.classList.toggle("selected", id === page.selected);
    const name = document.createElement("span");
    name.className = "id";
    name.textContent = id;
    const stats = document.createElement("span");
    stats.className = "stats";
    const rate = rate_fps == null ? "–" : rate_fps.toFixed(1);
    stats.textContent = `${info.mode} · ${rate} frames/s · ${info.tracks} tracks · ` +
      `${info.frames_dropped} dropped`;
    li.append(name, stats);
    li.addEventListener("click", () => select(id));
    items.push(li);
  }
  ul.replaceChildren(...items);
  $("no-sessions").hidden = page.sessions.size > 0;
}

function select(id) {
  if (id === page.selected && page.events) return;
  page.selected = id;
  history.replaceState(null, "", `/?session=${encodeURIComponent(id)}`);
  disconnect();
  Object.assign(page, {
    update: null, width: 0, height: 0, imageSequence: null, imageAgainAt: 0, mapSequence: null,
    history: [],
  });
  $("frame").hidden = true;
  $("uncertainty").hidden = true;
  renderSessions();
  connect();
}

// ---------------------------------------------------------------- the live stream

function connect() {
  disconnect();
  const id = page.selected;
  if (!id) return;
  $("session").hidden = false;
  $("session-title").textContent = id;
  const events = new EventSource(`/v1/sessions/${encodeURIComponent(id)}/events`);
  page.events = events;
  events.addEventListener("open", () => setStatus("live", "live"));
  events.addEventListener("track_update", (e) => {
    if (page.events === events) onUpdate(JSON.parse(e.data));
  });
  events.addEventListener("error", () => {
    if (page.events !== events) return;
    setStatus("reconnecting", "reconnecting…");
    // The browser retries a dropped stream itself; one it gave up on (the service answered
    // an error, e.g. while it restarts) is opened again here.
    if (events.readyState === EventSource.CLOSED) {
      disconnect();
      page.retry = setTimeout(connect, RETRY_MS);
    }
  });
}

function disconnect() {
  if (page.events) page.events.close();
  page.events = null;
  clearTimeout(page.retry);
}

function onUpdate(update) {
  page.update = update;
  record({ tracks: update.tracks.length });
  const info = page.sessions.get(update.session)?.info;
  const occupancy = (info?.mode ?? update.mode) === "occupancy";
  $("overlay-switch").hidden = !occupancy;
  $("sequence").textContent = `frame ${update.sequence}`;
  fetchImage(update.sequence);
  if (occupancy && $("show-uncertainty").checked) fetchMap(update.sequence);
  $("uncertainty").hidden = !(occupancy && $("show-uncertainty").checked && page.mapUrl);
  for (const t of update.tracks) {
    growTo(t.bbox.center_x + t.bbox.size_x / 2, t.bbox.center_y + t.bbox.size_y / 2);
  }
  renderDrawing(update);
  renderTable(update);
  renderPlot();
}

// ---------------------------------------------------------------- images

/** The latest camera frame, one request at a time (frames that pass meanwhile are skipped). */
async function fetchImage(sequence) {
  if (page.imageBusy || page.imageSequence === sequence) return;
  // A session without images is asked again every few seconds, not at every update.
  if (performance.now() < page.imageAgainAt) return;
  page.imageBusy = true;
  try {
    const id = page.selected;
    const response = await fetch(`/v1/sessions/${encodeURIComponent(id)}/image`, {
      cache: "no-store",
    });
    if (response.status === 204) page.imageAgainAt = performance.now() + 3000;
    if (response.status !== 200 || id !== page.selected) return;
    const shown = Number(response.headers.get("x-sequence"));
    if (shown === page.imageSequence) return;
    const url = URL.createObjectURL(await response.blob());
    await showImage($("frame"), url);
    if (page.imageUrl) URL.revokeObjectURL(page.imageUrl);
    page.imageUrl = url;
    page.imageSequence = shown;
  } catch (e) {
    // The next update tries again.
  } finally {
    page.imageBusy = false;
  }
}

async function fetchMap(sequence) {
  if (page.mapBusy || page.mapSequence === sequence) return;
  page.mapBusy = true;
  try {
    const id = page.selected;
    const response = await fetch(`/v1/sessions/${encodeURIComponent(id)}/uncertainty.png`, {
      cache: "no-store",
    });
    if (response.status !== 200 || id !== page.selected) return;
    const url = URL.createObjectURL(await response.blob());
    await showImage($("uncertainty"), url);
    if (page.mapUrl) URL.revokeObjectURL(page.mapUrl);
    page.mapUrl = url;
    page.mapSequence = sequence;
    $("uncertainty").hidden = !$("show-uncertainty").checked;
  } catch (e) {
    // The next update tries again.
  } finally {
    page.mapBusy = false;
  }
}

function showImage(img, url) {
  return new Promise((resolve, reject) => {
    img.onload = () => {
      growTo(img.naturalWidth, img.naturalHeight);
      img.hidden = false;
      resolve();
    };
    img.onerror = reject;
    img.src = url;
  });
}

/** The drawing covers at least `w × h` image pixels. */
function growTo(w, h) {
  const width = Math.max(page.width, Math.ceil(w));
  const height = Math.max(page.height, Math.ceil(h));
  if (width === page.width && height === page.height) return;
  page.width = width;
  page.height = height;
  $("drawing").setAttribute("viewBox", `0 0 ${width} ${height}`);
  layout();
}

/** Screen pixels per image pixel: the drawing fills the width, up to 60 % of the window's height. */
function layout() {
  if (!page.width || !page.height) return;
  const scale = Math.min(
    $("session").clientWidth / page.width,
    (0.6 * window.innerHeight) / page.height,
  );
  page.scale = scale > 0 ? scale : 1;
  $("view").style.width = `${Math.floor(page.width * page.scale)}px`;
  $("view").style.height = `${Math.floor(page.height * page.scale)}px`;
  if (page.update) renderDrawing(page.update);
}

// ---------------------------------------------------------------- drawing, table, plot

function colour(id) {
  return `hsl(${(id * 137.508) % 360}deg 90% 60%)`;
}

function svg(name, attributes) {
  const e = document.createElementNS(SVG, name);
  for (const [k, v] of Object.entries(attributes)) e.setAttribute(k, v);
  return e;
}

/**
 * The 2σ ellipse of a track's centre from its covariance (row-major 4 × 4 over centre x,
 * centre y, width, height): radii and angle of the top-left 2 × 2 block.
 */
function centreEllipse(covariance) {
  if (!covariance || covariance.length < 6) return null;
  const [a, b, d] = [covariance[0], covariance[1], covariance[5]];
  const mean = (a + d) / 2;
  const spread = Math.sqrt(((a - d) / 2) ** 2 + b * b);
  const l1 = Math.max(mean + spread, 0);
  const l2 = Math.max(mean - spread, 0);
  const angle = (0.5 * Math.atan2(2 * b, a - d) * 180) / Math.PI;
  return { rx: 2 * Math.sqrt(l1), ry: 2 * Math.sqrt(l2), angle };
}

function renderDrawing(update) {
  const drawing = $("drawing");
  const shapes = [];
  for (const t of update.tracks) {
    const { center_x: cx, center_y: cy, size_x: w, size_y: h } = t.bbox;
    const stroke = colour(t.id);
    const g = svg("g", { "data-track-id": t.id, stroke, fill: "none" });
    g.append(svg("rect", {
      x: cx - w / 2, y: cy - h / 2, width: w, height: h,
      "stroke-width": 2, "stroke-opacity": 0.35 + 0.65 * t.existence_probability,
    }));
    const e = centreEllipse(t.covariance);
    if (e) {
      g.append(svg("ellipse", {
        cx, cy, rx: e.rx, ry: e.ry, "stroke-width": 1.5,
        "stroke-dasharray": "4 3", transform: `rotate(${e.angle} ${cx} ${cy})`,
      }));
    }
    // Labels keep their screen size whatever the image's scale.
    const label = svg("text", {
      x: cx - w / 2, y: cy - h / 2 - 4 / page.scale, fill: stroke, "font-size": 12 / page.scale,
    });
    label.textContent = `${t.id} ${t.class_id} ${t.existence_probability.toFixed(2)}`;
    g.append(label);
    shapes.push(g);
  }
  drawing.replaceChildren(...shapes);
}

function renderTable(update) {
  const rows = update.tracks.map((t) => {
    const tr = document.createElement("tr");
    tr.dataset.trackId = t.id;
    tr.dataset.classId = t.class_id;
    tr.dataset.existence = t.existence_probability;
    const { center_x: cx, center_y: cy, size_x: w, size_y: h } = t.bbox;
    const cells = [
      t.id, t.class_id, t.existence_probability.toFixed(3),
      (cx - w / 2).toFixed(1), (cy - h / 2).toFixed(1), w.toFixed(1), h.toFixed(1),
      t.velocity_x.toFixed(1), t.velocity_y.toFixed(1), t.age_frames,
    ];
    for (const c of cells) {
      const td = document.createElement("td");
      td.textContent = c;
      tr.append(td);
    }
    const swatch = tr.firstChild;
    swatch.style.color = colour(t.id);
    return tr;
  });
  const table = $("tracks");
  table.dataset.sequence = update.sequence;
  table.tBodies[0].replaceChildren(...rows);
}

/** Adds a point to the plot's history (tracks from updates, latency from the list). */
function record(point) {
  const t_s = performance.now() / 1000;
  const last = page.history.at(-1);
  if (last && t_s - last.t_s < 0.25) Object.assign(last, point);
  else page.history.push({ t_s, ...point });
  while (page.history.length && page.history[0].t_s < t_s - PLOT_SECONDS) page.history.shift();
}

function renderPlot() {
  const plot = $("plot");
  const [W, H, pad] = [320, 120, 4];
  const now = performance.now() / 1000;
  // The time axis spans what there is, from 10 s up to PLOT_SECONDS.
  const first = page.history.length ? page.history[0].t_s : now;
  const span = Math.min(PLOT_SECONDS, Math.max(10, now - first));
  const x = (t) => pad + ((t - (now - span)) / span) * (W - 2 * pad);
  const line = (key, colourName) => {
    const points = page.history.filter((p) => typeof p[key] === "number");
    const top = Math.max(1, ...points.map((p) => p[key]));
    const y = (v) => H - pad - (v / (1.2 * top)) * (H - 2 * pad);
    const path = svg("polyline", {
      points: points.map((p) => `${x(p.t_s).toFixed(1)},${y(p[key]).toFixed(1)}`).join(" "),
      fill: "none", stroke: colourName, "stroke-width": 1.5, "data-series": key,
    });
    const label = svg("text", { x: W - pad, y: key === "tracks" ? 14 : 28, fill: colourName,
      "text-anchor": "end", "font-size": 11 });
    label.textContent = `max ${top.toFixed(key === "tracks" ? 0 : 1)}`;
    return [path, label];
  };
  plot.replaceChildren(...line("tracks", "#39f"), ...line("latency_ms", "#e63"));
}

window.addEventListener("resize", layout);
$("show-uncertainty").addEventListener("change", () => {
  $("uncertainty").hidden = !($("show-uncertainty").checked && page.mapUrl);
});

if (page.selected) connect();
pollSessions();
