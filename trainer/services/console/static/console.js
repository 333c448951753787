// The host console: live figures over the /ws websocket, the graph page over /api.
"use strict";

// The token travels once, in the URL the host's ready line prints (/?token=...): the server
// answers it with an HttpOnly session cookie and a redirect to "/". A token still in the
// address bar here is one the server refused; it is taken out of the history all the same.
const REFUSED = new URLSearchParams(location.search).has("token");
if (REFUSED) history.replaceState(null, "", location.pathname);
const UNAUTHORISED = 4401;  // the websocket's close code for a missing or wrong token
const COLORS = ["#2a7", "#c52", "#37c", "#a3a", "#aa2", "#2aa"];
const $ = (sel) => document.querySelector(sel);
const fmt = (v, d = 2) => (v === null || v === undefined) ? "–" :
  (typeof v === "number" ? v.toFixed(d) : String(v));

async function api(path, body) {
  const opts = { headers: {}, credentials: "same-origin" };  // the session cookie
  if (body !== undefined) {
    opts.method = "POST";
    opts.headers["Content-Type"] = "application/json";
    opts.body = JSON.stringify(body);
  }
  const r = await fetch(path, opts);
  const data = await r.json().catch(() => ({ error: "HTTP " + r.status }));
  if (!r.ok) throw new Error(data.error || ("HTTP " + r.status));
  return data;
}

// --- tabs ------------------------------------------------------------------------------
document.querySelectorAll("#tabs button").forEach((b) => b.addEventListener("click", () => {
  document.querySelectorAll("#tabs button, .page").forEach((e) => e.classList.remove("active"));
  b.classList.add("active");
  $("#page-" + b.dataset.page).classList.add("active");
  if (b.dataset.page === "training") loadTraining();
}));

// --- charts ----------------------------------------------------------------------------
// A number as a person reads it: thousands grouped, three significant digits below that, and
// small values (a KL of 0.0012) not rounded to zero.
function fmtNum(v) {
  if (v === null || v === undefined || !Number.isFinite(v)) return "–";
  const a = Math.abs(v);
  if (a === 0) return "0";
  if (a >= 1000) return Math.round(v).toLocaleString("en-US");
  if (a < 1e-3) return v.toExponential(1);
  return String(Number(v.toPrecision(3)));
}

// About `n` round tick values in [lo, hi], 1, 2 or 5 times a power of ten apart (the step
// nearest (hi - lo) / n).
function niceTicks(lo, hi, n = 4) {
  if (!(hi > lo)) return [lo];
  const raw = (hi - lo) / n, mag = Math.pow(10, Math.floor(Math.log10(raw)));
  const step = [1, 2, 5, 10].map((k) => k * mag)
    .reduce((best, k) => (Math.abs(Math.log(k / raw)) < Math.abs(Math.log(best / raw)) ? k : best));
  const out = [];
  for (let t = Math.ceil(lo / step) * step; t <= hi + step * 1e-9; t += step) {
    out.push(Number(t.toPrecision(12)));
  }
  return out;
}

// Seconds before the newest point, for the live charts' time axis.
const ago = (t, newest) => {
  const s = newest - t;
  return Math.abs(s) < 0.05 ? "now" : `-${fmtNum(s >= 10 ? Math.round(s) : s)} s`;
};

// series: [{label, points: [[x, y], ...]}]; xAxis: {label, tick(x, x1)} (default: the value).
function lineChart(canvas, series, title, xAxis = { label: "", tick: fmtNum }) {
  const ctx = canvas.getContext("2d");
  const w = canvas.width, h = canvas.height;
  const left = 52, right = 10, top = 34, bottom = xAxis.label ? 30 : 18;
  ctx.clearRect(0, 0, w, h);
  ctx.font = "12px sans-serif"; ctx.textBaseline = "alphabetic"; ctx.textAlign = "left";
  ctx.fillStyle = "#222"; ctx.fillText(title, 6, 13);
  // the legend on its own row under the title, so neither runs into the other
  let lx = 6;
  ctx.font = "11px sans-serif";
  series.forEach((s, i) => {
    if (lx > w - 40) return;
    ctx.fillStyle = COLORS[i % COLORS.length]; ctx.fillRect(lx, 20, 10, 3);
    ctx.fillStyle = "#444"; ctx.fillText(s.label, lx + 14, 26);
    lx += 24 + ctx.measureText(s.label).width;
  });
  const pts = series.flatMap((s) => s.points).filter((p) => Number.isFinite(p[1]));
  if (!pts.length) { ctx.fillText("no data yet", w / 2 - 30, h / 2 + 10); return; }
  const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
  const x0 = Math.min(...xs), x1 = Math.max(...xs);
  let y0 = Math.min(0, ...ys), y1 = Math.max(0, ...ys);
  if (y1 === y0) y1 = y0 + 1;
  const yt = niceTicks(y0, y1, 3);
  y0 = Math.min(y0, yt[0]); y1 = Math.max(y1, yt[yt.length - 1]);
  const X = (x) => left + (w - left - right) * (x - x0) / ((x1 - x0) || 1);
  const Y = (y) => h - bottom - (h - top - bottom) * (y - y0) / ((y1 - y0) || 1);
  // axes, grid and ticks
  ctx.strokeStyle = "#ddd"; ctx.fillStyle = "#555"; ctx.lineWidth = 1;
  ctx.textAlign = "right"; ctx.textBaseline = "middle";
  yt.forEach((t) => {
    ctx.beginPath(); ctx.moveTo(left, Y(t)); ctx.lineTo(w - right, Y(t)); ctx.stroke();
    ctx.fillText(fmtNum(t), left - 4, Y(t));
  });
  ctx.textAlign = "center"; ctx.textBaseline = "top";
  // a time axis counts back from the newest point, so its ticks are round seconds ago
  const xt = !(x1 > x0) ? [x0] : xAxis.fromNewest ?
    niceTicks(x0 - x1, 0, 5).map((v) => v + x1) : niceTicks(x0, x1, 5);
  xt.forEach((t) => ctx.fillText(xAxis.tick(t, x1), X(t), h - bottom + 3));
  if (xAxis.label) ctx.fillText(xAxis.label, left + (w - left - right) / 2, h - 13);
  ctx.strokeStyle = "#888";
  ctx.beginPath(); ctx.moveTo(left, top - 2); ctx.lineTo(left, h - bottom);
  ctx.lineTo(w - right, h - bottom); ctx.stroke();
  ctx.textAlign = "left"; ctx.textBaseline = "alphabetic";
  series.forEach((s, i) => {
    ctx.strokeStyle = COLORS[i % COLORS.length]; ctx.lineWidth = 1.5; ctx.beginPath();
    s.points.forEach((p, j) => (j ? ctx.lineTo(X(p[0]), Y(p[1])) : ctx.moveTo(X(p[0]), Y(p[1]))));
    ctx.stroke();
  });
  ctx.lineWidth = 1;
  canvas.dataset.yTicks = yt.map(fmtNum).join(" ");
  canvas.dataset.xTicks = xt.map((t) => xAxis.tick(t, x1)).join(" ");
}
const TIME_AXIS = { label: "seconds before the newest point", tick: ago, fromNewest: true };

function traceChart(canvas, events) {
  // per environment step of the latest episode: the acting unit (full bar) and the units
  // on the call stack above it (light bar) -- the call-trace timeline of thesis figure 8.2 c
  const ctx = canvas.getContext("2d");
  const w = canvas.width, h = canvas.height;
  ctx.clearRect(0, 0, w, h);
  ctx.font = "12px sans-serif"; ctx.fillStyle = "#444";
  const acts = events.filter((e) => e.event === "act");
  if (!acts.length) { ctx.fillText("no call trace yet", 10, 20); return 0; }
  const ep = acts[acts.length - 1].episode;
  const mine = events.filter((e) => e.episode === ep);
  const units = [...new Set(events.map((e) => e.unit))];
  const steps = mine.filter((e) => e.event === "act").map((e) => e.step);
  const s0 = Math.min(...steps), s1 = Math.max(...steps) + 1;
  const row = (h - 20) / units.length, bw = Math.max(1, (w - 100) / Math.max(1, s1 - s0));
  const X = (step) => 90 + (w - 100) * (step - s0) / Math.max(1, s1 - s0);
  units.forEach((u, i) => ctx.fillText(u, 2, 14 + i * row + row / 2));
  let stack = [];
  mine.forEach((e) => {
    if (e.event === "episode_start") stack = [e.unit];
    else if (e.event === "call") { if (!stack.length) stack = [e.unit]; stack.push(e.to); }
    else if (e.event === "return" || e.event === "forced_return") stack.pop();
    else if (e.event === "act") {
      const actor = e.by || e.unit;
      new Set([...stack, e.unit]).forEach((u) => {
        const i = units.indexOf(u);
        if (i < 0) return;
        ctx.fillStyle = COLORS[i % COLORS.length];
        ctx.globalAlpha = u === actor ? 1.0 : 0.3;
        ctx.fillRect(X(e.step), 4 + i * row, bw, row - 4);
      });
      ctx.globalAlpha = 1.0;
    }
  });
  ctx.fillStyle = "#444"; ctx.fillText(`episode ${ep}, steps ${s0}..${s1 - 1}`, 90, h - 4);
  return steps.length;
}

function rows(tbody, items, cells, key) {
  tbody.innerHTML = "";
  items.forEach((it) => {
    const tr = document.createElement("tr");
    tr.dataset.key = key(it);
    cells.forEach(([cls, f]) => {
      const td = document.createElement("td");
      td.className = cls; td.textContent = f(it); tr.appendChild(td);
    });
    tbody.appendChild(tr);
  });
}

// --- what each device sees ------------------------------------------------------------
// A device whose records name a thumbnail (`device run --thumbnail-every`, the emulated-device
// service) gets a picture: its latest captured frame, the crop it encodes outlined in red,
// and the action its sink sent last. Fetched with the session cookie, once per new record.
function showDevices(devices) {
  const box = $("#device-view");
  devices.filter((d) => d.thumbnail).forEach((d) => {
    const id = d.device_id || d.source;
    let fig = box.querySelector(`figure[data-device="${CSS.escape(id)}"]`);
    if (!fig) {
      fig = document.createElement("figure"); fig.dataset.device = id;
      fig.innerHTML = "<img width='320'><figcaption></figcaption>";
      box.appendChild(fig);
    }
    const stamp = `${d.decisions}`;
    if (fig.dataset.stamp !== stamp) {
      fig.dataset.stamp = stamp;
      fig.querySelector("img").src = `/api/thumbnail/${encodeURIComponent(id)}?at=${stamp}`;
    }
    const action = Array.isArray(d.last_action) ? d.last_action.map(fmtNum).join(", ") :
      (d.last_action === null || d.last_action === undefined ? "none yet" : String(d.last_action));
    fig.querySelector("figcaption").textContent =
      `what ${id} sees (red: the crop it encodes); last action sent: ${action}`;
  });
}

// --- live updates ----------------------------------------------------------------------
function render(msg) {
  const m = msg.metrics, st = msg.status;
  const u = $("#updated");
  u.dataset.ticks = String(Number(u.dataset.ticks) + 1);
  u.textContent = "updated " + new Date(m.t * 1000).toLocaleTimeString();
  rows($("#devices-table tbody"), m.devices, [
    ["name", (d) => d.device_id || d.source],
    ["connected", (d) => (d.connected === false || d.stale_s > 5) ? "no" : "yes"],
    ["dps", (d) => fmt(d.decisions_per_s, 1)], ["p50", (d) => fmt(d.latency_ms_p50)],
    ["p95", (d) => fmt(d.latency_ms_p95)], ["decisions", (d) => fmt(d.decisions, 0)],
    ["timeouts", (d) => fmt(d.timeouts, 0)], ["fallbacks", (d) => fmt(d.fallbacks, 0)],
    ["sink", (d) => d.sink ? Object.entries(d.sink).map(([k, v]) => `${k}=${v}`).join(" ") : "–"],
  ], (d) => d.device_id || d.source);
  rows($("#servers-table tbody"), m.servers, [
    ["name", (s) => s.name || s.source], ["handler", (s) => s.handler || "–"],
    ["sessions", (s) => fmt(s.sessions, 0)], ["requests", (s) => fmt(s.requests, 0)],
    ["batches", (s) => fmt(s.batches, 0)], ["batch", (s) => fmt(s.batch_size_mean)],
    ["q50", (s) => fmt(s.queue_ms_p50, 3)], ["q95", (s) => fmt(s.queue_ms_p95, 3)],
    ["c50", (s) => fmt(s.compute_ms_p50, 3)],
  ], (s) => s.source);
  rows($("#links-table tbody"), m.links, [
    ["name", (l) => l.link], ["packets", (l) => fmt(l.packets, 0)],
    ["loss", (l) => fmt(l.loss, 3)],
    ["up", (l) => `${fmt(l.uplink_ms_p50, 3)} / ${fmt(l.uplink_ms_p95, 3)}`],
    ["down", (l) => `${fmt(l.downlink_ms_p50, 3)} / ${fmt(l.downlink_ms_p95, 3)}`],
    ["rtt", (l) => fmt(l.rtt_ms_p50, 3)],
  ], (l) => l.link);
  showDevices(m.devices);
  const hist = (prefix, suffix) => Object.entries(m.history)
    .filter(([k]) => k.startsWith(prefix) && k.endsWith(suffix))
    .map(([k, pts]) => ({ label: k, points: pts }));
  const serverNames = Object.fromEntries(m.servers.map((s) => [s.source, s.name || s.source]));
  const named = (items, names = {}) => items.map((it) => {
    const id = it.label.split("/")[1];
    return { ...it, label: names[id] || id };
  });
  lineChart($("#chart-devices"), named(hist("device/", "decisions_per_s")),
    "decisions per second, per device", TIME_AXIS);
  lineChart($("#chart-servers"), named(hist("server/", "/batch_size"), serverNames),
    "batch size (decisions answered together), per server", TIME_AXIS);
  const traces = Object.entries(m.traces);
  const n = traces.length ? traceChart($("#chart-trace"), traces[0][1]) : traceChart($("#chart-trace"), []);
  $("#trace-info").textContent = traces.length ? `${traces[0][0]}: ${n} actions in the latest episode` : "";
  lineChart($("#chart-episodes"), Object.entries(m.episodes).map(([k, v]) => ({ label: k, points: v })),
    "episode return", { label: "episode", tick: fmtNum });
  rows($("#services-table tbody"), st.services, [
    ["name", (s) => s.name], ["module", (s) => s.module], ["kind", (s) => s.kind],
    ["state", (s) => s.state], ["pid", (s) => s.pid || "–"], ["restarts", (s) => s.restarts],
    ["uptime", (s) => fmt(s.uptime_s, 1)], ["stop", () => "stop"],
  ], (s) => s.name);
  document.querySelectorAll("#services-table tbody tr").forEach((tr) => {
    const td = tr.querySelector(".stop"), st2 = tr.querySelector(".state");
    st2.classList.add("state-" + st2.textContent);
    td.innerHTML = "<button>stop</button>";
    td.firstChild.onclick = () => api(`/api/services/${tr.dataset.key}/stop`, {});
  });
  rows($("#routes-table tbody"), Object.entries(st.routes), [
    ["name", (r) => r[0]], ["fwd", (r) => r[1].forwarded], ["drop", (r) => r[1].dropped],
  ], (r) => r[0]);
}

async function connect() {
  try { await api("/api/status"); } catch (e) {
    $("#conn").textContent = (REFUSED ? "token refused: " : "no session: ") + e.message;
    return;
  }
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${scheme}://${location.host}/ws`);  // the cookie goes along
  ws.onopen = () => { $("#conn").textContent = "live"; };
  ws.onmessage = (e) => render(JSON.parse(e.data));
  ws.onclose = (e) => {
    if (e.code === UNAUTHORISED) {  // retrying cannot help: a new URL from the host is needed
      $("#conn").textContent = "token refused: " + (e.reason || "open the URL the host prints");
      return;
    }
    $("#conn").textContent = "disconnected; retrying";
    setTimeout(connect, 1000);
  };
}

// --- the graph page --------------------------------------------------------------------
const wiring = { nodes: [], links: [] };
let library = {};

function portOptions(select, dir) {
  select.innerHTML = "";
  wiring.nodes.forEach((n) => (library[n.module][dir] || []).forEach((p) => {
    const o = document.createElement("option");
    o.value = o.textContent = `${n.id}.${p}`;
    select.appendChild(o);
  }));
}

function drawWiring() {
  const ul = $("#graph-nodes"); ul.innerHTML = "";
  wiring.nodes.forEach((n, i) => {
    const li = document.createElement("li");
    li.textContent = `${n.id} (${n.module}, ${library[n.module].kind}) `;
    const b = document.createElement("button"); b.textContent = "remove";
    b.onclick = () => {
      wiring.nodes.splice(i, 1);
      wiring.links = wiring.links.filter((l) => !l.from.startsWith(n.id + ".") && !l.to.startsWith(n.id + "."));
      drawWiring();
    };
    li.appendChild(b); ul.appendChild(li);
  });
  const ll = $("#graph-links"); ll.innerHTML = "";
  wiring.links.forEach((l, i) => {
    const li = document.createElement("li");
    li.className = "link"; li.dataset.link = `${l.from}>${l.to}`;
    li.textContent = `${l.from} → ${l.to} `;
    const b = document.createElement("button"); b.textContent = "remove";
    b.onclick = () => { wiring.links.splice(i, 1); drawWiring(); };
    li.appendChild(b); ll.appendChild(li);
  });
  portOptions($("#link-from"), "outputs");
  portOptions($("#link-to"), "inputs");
  drawGraph();
}

function drawGraph() {
  const c = $("#chart-graph"), ctx = c.getContext("2d");
  ctx.clearRect(0, 0, c.width, c.height);
  const pos = {};
  wiring.nodes.forEach((n, i) => {
    pos[n.id] = [70 + i * (c.width - 140) / Math.max(1, wiring.nodes.length - 1 || 1), 60 + (i % 2) * 100];
  });
  ctx.font = "12px sans-serif";
  wiring.links.forEach((l) => {
    const a = pos[l.from.split(".")[0]], b = pos[l.to.split(".")[0]];
    if (!a || !b) return;
    ctx.strokeStyle = l.from.endsWith(".calls") ? "#c52" : "#37c";
    ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
    ctx.fillStyle = "#666";
    ctx.fillText(l.from.split(".")[1], (2 * a[0] + b[0]) / 3, (2 * a[1] + b[1]) / 3);
  });
  wiring.nodes.forEach((n) => {
    const [x, y] = pos[n.id];
    ctx.fillStyle = library[n.module].kind === "policy-unit" ? "#dfe" : "#def";
    ctx.fillRect(x - 50, y - 15, 100, 30); ctx.strokeStyle = "#333"; ctx.strokeRect(x - 50, y - 15, 100, 30);
    ctx.fillStyle = "#222"; ctx.fillText(n.id, x - 44, y + 4);
  });
}

function currentWiring() {
  const md = $("#max-depth").value.trim();
  return { name: $("#graph-name").value.trim() || "graph", max_depth: md ? Number(md) : null,
           nodes: wiring.nodes, links: wiring.links };
}

function message(text, ok) {
  const m = $("#graph-message");
  m.textContent = text; m.className = ok ? "ok" : "error";
}

async function validate() {
  try {
    const r = await api("/api/graph/validate", currentWiring());
    $("#graph-toml").textContent = r.graph_toml;
    message(`valid: root ${r.root || "–"}; services ${r.services.map((s) => s[0]).join(", ")}`, true);
    return true;
  } catch (e) { message("refused: " + e.message, false); return false; }
}

async function deploy() {
  try {
    const r = await api("/api/graph/deploy", currentWiring());
    $("#graph-toml").textContent = r.graph_toml ? `# ${r.graph_toml}\n${r.graph_toml_text}` : "";
    message(`deployed ${r.deployed}: services ${r.services.join(", ")}`, true);
  } catch (e) { message("refused: " + e.message, false); }
}

async function loadLibrary() {
  const mods = await api("/api/modules");
  library = Object.fromEntries(mods.map((m) => [m.name, m]));
  rows($("#library-table tbody"), mods, [
    ["name", (m) => m.name], ["kind", (m) => m.kind], ["in", (m) => m.inputs.join(", ")],
    ["out", (m) => m.outputs.join(", ")], ["desc", (m) => m.description],
  ], (m) => m.name);
  const sel = $("#module-select"); sel.innerHTML = "";
  mods.forEach((m) => { const o = document.createElement("option"); o.value = o.textContent = m.name; sel.appendChild(o); });
}

$("#add-node").onclick = () => {
  const module = $("#module-select").value;
  const id = $("#node-id").value.trim() || module.replace(/[^a-z0-9_-]/g, "");
  if (wiring.nodes.some((n) => n.id === id)) { message(`id ${id} is already used`, false); return; }
  wiring.nodes.push({ id, module, params: {} });
  $("#node-id").value = "";
  drawWiring();
};
$("#add-link").onclick = () => {
  wiring.links.push({ from: $("#link-from").value, to: $("#link-to").value });
  drawWiring();
};
$("#validate").onclick = validate;
$("#deploy").onclick = deploy;

async function loadTraining() {
  try {
    const runs = await api("/api/training");
    const box = $("#training-charts"); box.innerHTML = "";
    const names = Object.keys(runs);
    $("#training-info").textContent = names.length ? `${names.length} run(s)` :
      "no TensorBoard runs under the watched paths (pinfactory host start --watch RUNS)";
    names.forEach((run) => Object.entries(runs[run]).forEach(([tag, pts]) => {
      const c = document.createElement("canvas"); c.width = 700; c.height = 120;
      c.className = "training-chart"; box.appendChild(c);
      lineChart(c, [{ label: tag, points: pts }], `${run.split("/").slice(-2).join("/")}: ${tag}`,
        { label: "environment step", tick: fmtNum });
    }));
  } catch (e) { $("#training-info").textContent = e.message; }
}

loadLibrary().then(drawWiring).catch((e) => message(e.message, false));
connect();
