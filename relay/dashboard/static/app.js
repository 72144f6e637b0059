// The relay's dashboard (issue 7): a live skeleton, the source at a glance, a contract
// picker and the subscriber table, all from the relay's own WebSocket stream and HTTP
// routes (subscriber-api.md). No network but the relay that serves this page.

import { RelaySocket, streamUrl } from "./stream.js";
import { SkeletonView } from "./view3d.js";
import { TimePlot } from "./plot.js";
import { Picker } from "./picker.js";
import { StatusPoller } from "./status.js";

const page = new URLSearchParams(window.location.search);
const token = page.get("token");
// The view's fixed display contract: three.js's own world (X left, Y up, Z forward, m).
const VIEW_COORDS = page.get("viewcoords") || "gltf";
// The view draws at most 30 frames a second: it asks for 60 (page option ?viewrate=N,
// 0 for the source's rate). Decimation keeps the relay's seq, so "in" is still the source's.
const VIEW_RATE = Number(page.get("viewrate") ?? 60);
const STALE_AFTER_S = 1.0;
const WINDOW_S = 2.0;

function withToken(query) {
  if (!token) return query;
  const q = new URLSearchParams(query);
  q.set("token", token);
  return q.toString();
}

const $ = (id) => document.getElementById(id);

// ---- state of the view's subscription ----
const st = {
  framesReceived: 0,
  lastFrame: null,
  lastFrameLocal: 0,
  hello: null,
  session: null,
  sourceKind: null,
  sourceRate: null,
  sourceState: null,
  connection: "connecting",
  connectionDetail: {},
  drops: 0,
  seqWindow: new Map(), // avatar -> [{t, seq}] (relay time)
  recv: [], // {at, t}: local receipt time and the frame's relay time, last WINDOW_S
  latency: [], // {at, value} seconds
  stateHistory: [],
  reconnects: 0,
  refusal: null,
};

const view = new SkeletonView($("view"));
if (!view.ok) {
  const el = $("view-error");
  el.hidden = false;
  el.textContent = `3D view unavailable (WebGL): ${view.error}. Numbers and tables still work.`;
}

const plot = new TimePlot($("plot"));

function viewQuery() {
  // No fields option: each source's own default, which is every field it really has (a
  // BVH source has no velocity or contacts, and asking for them would be refused).
  const q = new URLSearchParams({ coords: VIEW_COORDS });
  if (VIEW_RATE > 0) q.set("rate", String(VIEW_RATE));
  return withToken(q.toString());
}

const viewSocket = new RelaySocket(viewQuery(), {
  onHello: onViewHello,
  onFrame: onViewFrame,
  onStatus: (msg) => {
    if (msg.source) setSourceState(msg.source);
    if (msg.rate_hz !== undefined) st.sourceRate = msg.rate_hz;
  },
  onRefused: (info) => explainRefusal(info),
  onConnection: (state, detail) => {
    if (state === "reconnecting" && st.connection === "open") st.reconnects += 1;
    st.connection = state;
    st.connectionDetail = detail || {};
    renderConnection();
    renderState();
  },
});

/**
 * The socket closed before its hello. A browser cannot read a refused handshake, so ask
 * the relay for the same URL over HTTP: 401/403 (a token is needed or wrong) and 400
 * (options refused) stop the retries and say why; no answer means the relay is down and
 * the socket keeps retrying. Asked on the first failure and then every fifth.
 */
async function explainRefusal(info) {
  const attempt = viewSocket.attempt;
  if (attempt !== 0 && attempt % 5 !== 0) return;
  const http = new URL(info.url);
  http.protocol = http.protocol === "wss:" ? "https:" : "http:";
  let response;
  try {
    response = await fetch(http, { cache: "no-store" });
  } catch {
    return; // the relay is down: keep retrying
  }
  if (![400, 401, 403].includes(response.status)) return;
  let message = `HTTP ${response.status}`;
  try {
    const body = await response.json();
    if (body && body.message) message = body.message;
  } catch {
    // not JSON: keep the status
  }
  viewSocket.stop();
  picker.stopFor(`not subscribed: the relay refused the page's stream (HTTP ${response.status})`);
  st.refusal = { status: response.status, message };
  st.connection = "refused";
  renderConnection();
  renderState();
}

function onViewHello(hello) {
  if (hello.session !== st.session) {
    st.seqWindow.clear();
    st.latency = [];
  }
  st.hello = hello;
  st.session = hello.session;
  const src = hello.source || {};
  st.sourceKind = src.kind ?? null;
  st.sourceRate = src.rate_hz ?? null;
  setSourceState(src.state || null);
  view.setHello(hello);
  const bones = (hello.skeleton && hello.skeleton.bones) || [];
  picker.setBones(bones);
  // The picker subscribes once the source's fields are known (a BVH source has fewer).
  picker.setAbsent(src.absent || []);
  picker.start();
  fillBoneSelect($("plot-bone"), bones, $("plot-bone").value || "Hips");
  resetPlot();
  renderState();
}

function onViewFrame(frame, now) {
  st.framesReceived += 1;
  st.lastFrame = frame;
  st.lastFrameLocal = now;
  st.drops += Number(frame.dropped) || 0;
  if (frame.source && frame.source !== st.sourceState) setSourceState(frame.source);
  const avatar = frame.avatar ?? 0;
  let w = st.seqWindow.get(avatar);
  if (w === undefined) {
    w = [];
    st.seqWindow.set(avatar, w);
  }
  w.push({ t: Number(frame.t), seq: Number(frame.seq) });
  while (w.length > 2 && w[w.length - 1].t - w[0].t > WINDOW_S) w.shift();
  st.recv.push({ at: now, t: Number(frame.t) });
  while (st.recv.length && now - st.recv[0].at > WINDOW_S) st.recv.shift();
  const offset = viewSocket.clock.offset;
  if (offset !== null && Number.isFinite(Number(frame.t))) {
    st.latency.push({ at: now, value: now - offset - Number(frame.t) });
    while (st.latency.length && now - st.latency[0].at > WINDOW_S) st.latency.shift();
  }
  view.pushFrame(frame);
  plotSample(frame, now);
}

function setSourceState(state) {
  if (state === st.sourceState) return;
  st.sourceState = state;
  renderState();
}

/** The one word the page shows: the relay link first, then the source. */
function currentState() {
  if (st.connection !== "open") return st.connection; // connecting | reconnecting
  const now = Date.now() / 1000;
  if (st.sourceState === "live" && st.lastFrameLocal && now - st.lastFrameLocal > STALE_AFTER_S) {
    return "stale";
  }
  return st.sourceState || "connecting"; // never "live" unless the relay said so
}

let shownState = null;
function renderState() {
  const state = currentState();
  if (state !== shownState) {
    shownState = state;
    st.stateHistory.push({ state, at: Date.now() / 1000 });
    if (st.stateHistory.length > 100) st.stateHistory.shift();
  }
  const el = $("state");
  el.textContent = state;
  el.dataset.state = state;
  $("source-kind").textContent = st.sourceKind ?? "-";
}

function renderConnection() {
  const el = $("conn");
  const banner = $("banner");
  el.dataset.conn = st.connection;
  if (st.connection === "open") {
    el.textContent = "connected";
    banner.hidden = true;
    banner.textContent = "";
  } else if (st.connection === "reconnecting") {
    const d = st.connectionDetail;
    const next = d.delay !== undefined ? `, next try in ${d.delay.toFixed(1)} s` : "";
    el.textContent = `reconnecting (attempt ${d.attempt ?? "?"})`;
    banner.hidden = false;
    banner.dataset.kind = "reconnecting";
    const where = viewSocket.url.split("?")[0];
    banner.textContent = d.everOpened
      ? `Lost the relay at ${where}: reconnecting${next}. The figure shows the last frame received.`
      : `Cannot reach the relay at ${where}: retrying${next}.`;
  } else if (st.connection === "refused") {
    const r = st.refusal || {};
    el.textContent = `refused (${r.status ?? "?"})`;
    banner.hidden = false;
    banner.dataset.kind = "refused";
    const needsToken = r.status === 401 || r.status === 403;
    banner.innerHTML = `<span id="refusal">The relay refused the stream (HTTP ${escapeHtml(r.status ?? "?")}): ${escapeHtml(r.message ?? "")}</span>${
      needsToken
        ? ` <form id="token-form">access token <input id="token-input" type="password" autocomplete="off"> <button type="submit">connect</button></form>`
        : ""
    }`;
    const form = document.getElementById("token-form");
    if (form) {
      form.addEventListener("submit", (e) => {
        e.preventDefault();
        const url = new URL(window.location.href);
        url.searchParams.set("token", document.getElementById("token-input").value.trim());
        window.location.assign(url.toString());
      });
    }
  } else {
    el.textContent = "connecting";
  }
}

// ---- rates, latency, drops ----
function rateIn(avatar) {
  const w = st.seqWindow.get(avatar);
  if (!w || w.length < 2) return null;
  const dt = w[w.length - 1].t - w[0].t;
  return dt > 0 ? (w[w.length - 1].seq - w[0].seq) / dt : null;
}

// Messages a second, by the relay's time of the frames received in the last WINDOW_S: a
// page whose main thread was held up (loading, drawing) handles a backlog of messages at
// once, and a count of receipts in the last second would then read double.
function rateOut() {
  const now = Date.now() / 1000;
  const recent = st.recv.filter((r) => now - r.at <= WINDOW_S && Number.isFinite(r.t));
  if (recent.length < 2) return recent.length;
  const span = Math.max(...recent.map((r) => r.t)) - Math.min(...recent.map((r) => r.t));
  return span > 0 ? Math.round((recent.length - 1) / span) : recent.length;
}

function latencyMedian() {
  if (!st.latency.length) return null;
  const v = st.latency.map((s) => s.value).sort((a, b) => a - b);
  return v[Math.floor(v.length / 2)];
}

function firstAvatar() {
  const keys = [...st.seqWindow.keys()].sort((a, b) => a - b);
  return keys.length ? keys[0] : 0;
}

function renderGlance() {
  const avatars = [...st.seqWindow.keys()].sort((a, b) => a - b);
  const rin = rateIn(firstAvatar());
  const src = st.sourceRate ? ` (source ${Number(st.sourceRate).toFixed(0)})` : "";
  const n = avatars.length > 1 ? ` x${avatars.length}` : "";
  $("rate-in").textContent = rin === null ? "-" : `${rin.toFixed(1)} Hz${src}${n}`;
  $("rate-out").textContent = `${rateOut()} msg/s`;
  const lat = latencyMedian();
  const rtt = viewSocket.clock.rtt;
  $("latency").textContent =
    lat === null ? (st.connection === "open" ? "syncing" : "-") : `${(lat * 1000).toFixed(1)} ms`;
  $("latency").title = rtt === null ? "" : `ping round trip ${(rtt * 1000).toFixed(1)} ms`;
  $("drops").textContent = String(st.drops);
  $("frames").textContent = String(st.framesReceived);
  const legend = avatars
    .map((a) => {
      const f = view.drawn(a);
      return f ? `<span class="avatar a${a % 6}">${escapeHtml(f.name)}</span>` : "";
    })
    .join(" ");
  const axes = view.axesInfo;
  const axesText = axes
    ? `axes of ${escapeHtml(String(axes.coords ?? "custom"))}: ${axes.axes
        .map((a) => `<span class="ax ax${a.axis}">${a.axis} ${escapeHtml(a.word)}</span>`)
        .join(" ")}${axes.handedness ? ` (${escapeHtml(axes.handedness)}-handed)` : ""}`
    : "";
  $("view-legend").innerHTML = `${legend}<br>${axesText}<br><span class="contact-dot"></span> foot on the ground`;
  renderState();
}

export function escapeHtml(s) {
  return String(s).replace(/[&<>"']/g, (c) => `&#${c.charCodeAt(0)};`);
}

// ---- plot ----
function fillBoneSelect(select, bones, chosen) {
  const current = chosen && bones.includes(chosen) ? chosen : bones[0];
  const same =
    select.options.length === bones.length && [...select.options].every((o, i) => o.value === bones[i]);
  if (!same) {
    select.innerHTML = bones.map((b) => `<option value="${escapeHtml(b)}">${escapeHtml(b)}</option>`).join("");
  }
  if (current !== undefined) select.value = current;
}

function plotLabel() {
  const comp = "xyz"[Number($("plot-component").value)];
  const unit = $("plot-quantity").value === "velocity" ? "m/s" : "m";
  return `avatar ${firstAvatar()} ${$("plot-bone").value} ${$("plot-quantity").value}.${comp} (${unit})`;
}

function resetPlot() {
  plot.seconds = Number($("plot-seconds").value);
  plot.clear(plotLabel());
}

function plotSample(frame, now) {
  if ((frame.avatar ?? 0) !== firstAvatar() || !st.hello) return;
  const quantity = $("plot-quantity").value;
  const rows = frame[quantity];
  if (!Array.isArray(rows)) return;
  const sub = st.hello.subscription || {};
  const bones = Array.isArray(sub.bones) ? sub.bones : st.hello.skeleton.bones;
  const k = bones.indexOf($("plot-bone").value);
  if (k < 0 || !rows[k]) return;
  plot.add(now, Number(rows[k][Number($("plot-component").value)]));
}

for (const id of ["plot-bone", "plot-quantity", "plot-component", "plot-seconds"]) {
  $(id).addEventListener("change", resetPlot);
}

// ---- controls of the view ----
$("follow").addEventListener("change", (e) => {
  view.follow = e.target.checked;
});
$("pause").addEventListener("click", (e) => {
  view.setPaused(!view.paused);
  e.target.textContent = view.paused ? "resume" : "pause";
  e.target.classList.toggle("on", view.paused);
});
$("reset-camera").addEventListener("click", () => view.resetCamera());

// ---- contract picker and relay status ----
const picker = new Picker({
  withToken,
  onContract: (subscription) => view.setFrameAxes(subscription),
  relayUp: () => st.connection === "open",
});
const status = new StatusPoller({ token, sessionHint: () => st.session });

// ---- loops ----
setInterval(renderGlance, 250);
setInterval(() => {
  plot.draw(Date.now() / 1000);
}, 100);
renderConnection();
renderState();
viewSocket.start();
status.start();

// ---- read-only test hook (and a console handle for people) ----
const clone = (x) => (x === null || x === undefined ? x : JSON.parse(JSON.stringify(x)));
window.relayDashboard = Object.freeze({
  get framesReceived() {
    return st.framesReceived;
  },
  get lastFrame() {
    return clone(st.lastFrame);
  },
  get hello() {
    return clone(st.hello);
  },
  get state() {
    return currentState();
  },
  get connection() {
    return st.connection;
  },
  get sourceState() {
    return st.sourceState;
  },
  get stateHistory() {
    return clone(st.stateHistory);
  },
  get refusal() {
    return clone(st.refusal);
  },
  get reconnects() {
    return st.reconnects;
  },
  get drops() {
    return st.drops;
  },
  get rateOut() {
    return rateOut();
  },
  rateIn(avatar = 0) {
    return rateIn(avatar);
  },
  get latency() {
    return latencyMedian();
  },
  get clockOffset() {
    return viewSocket.clock.offset;
  },
  get viewUrl() {
    return viewSocket.url;
  },
  get webgl() {
    return view.ok;
  },
  avatars() {
    return view.avatarIndices();
  },
  /** The frame drawn for an avatar: seq, session and each joint's world position. */
  drawn(avatar = 0) {
    return view.drawn(avatar);
  },
  jointWorldPositions(avatar = 0) {
    const d = view.drawn(avatar);
    return d ? d.positions : null;
  },
  jointScreenPositions(avatar = 0) {
    return view.screenPositions(avatar);
  },
  get axes() {
    return clone(view.axesInfo);
  },
  get paused() {
    return view.paused;
  },
  get contract() {
    return clone(picker.subscription);
  },
  get pickerUrl() {
    return picker.socket.url;
  },
  get pickerFrame() {
    return clone(picker.lastFrame);
  },
  get pickerFrames() {
    return picker.framesReceived;
  },
  get pickerError() {
    return picker.error;
  },
  get status() {
    return clone(status.last);
  },
  get statusPolls() {
    return status.polls;
  },
  get plotPoints() {
    return plot.points;
  },
  streamUrl,
});
