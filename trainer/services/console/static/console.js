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
function lineChart(canvas, series, title) {
  const ctx = canvas.getContext("2d");
  const w = canvas.width, h = canvas.height;
  ctx.clearRect(0, 0, w, h);
  ctx.fillStyle = "#444"; ctx.font = "12px sans-serif"; ctx.fillText(title, 6, 14);
  const pts = series.flatMap((s) => s.points);
  if (!pts.length) { ctx.fillText("no data yet", w / 2 - 30, h / 2); return; }
  const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
  const x0 = Math.min(...xs), x1 = Math.max(...xs) || 1;
  const y0 = Math.min(0, ...ys), y1 = Math.max(...ys) || 1;
  const X = (x) => 40 + (w - 50) * (x - x0) / ((x1 - x0) || 1);
  const Y = (y) => h - 16 - (h - 36) * (y - y0) / ((y1 - y0) || 1);
  ctx.fillText(fmt(y1), 2, 28); ctx.fillText(fmt(y0), 2, h - 16);
  series.forEach((s, i) => {
    ctx.strokeStyle = COLORS[i % COLORS.length]; ctx.beginPath();
    s.points.forEach((p, j) => (j ? ctx.lineTo(X(p[0]), Y(p[1])) : ctx.moveTo(X(p[0]), Y(p[1]))));
    ctx.stroke();
    ctx.fillStyle = ctx.strokeStyle; ctx.fillText(s.label, 120 + 180 * i, 14);
  });
}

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
    ["name", (s) => s.source], ["handler", (s) => s.handler || "–"],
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
  const hist = (prefix, suffix) => Object.entries(m.history)
    .filter(([k]) => k.startsWith(prefix) && k.endsWith(suffix))
    .map(([k, pts]) => ({ label: k, points: pts }));
  lineChart($("#chart-devices"), hist("device/", "decisions_per_s"), "decisions/s per device");
  lineChart($("#chart-servers"), hist("server/", "/batch_size"), "batch size per server");
  const traces = Object.entries(m.traces);
  const n = traces.length ? traceChart($("#chart-trace"), traces[0][1]) : traceChart($("#chart-trace"), []);
  $("#trace-info").textContent = traces.length ? `${traces[0][0]}: ${n} actions in the latest episode` : "";
  lineChart($("#chart-episodes"), Object.entries(m.episodes).map(([k, v]) => ({ label: k, points: v })),
    "episode return");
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
      lineChart(c, [{ label: tag, points: pts }], run.split("/").slice(-2).join("/"));
    }));
  } catch (e) { $("#training-info").textContent = e.message; }
}

loadLibrary().then(drawWiring).catch((e) => message(e.message, false));
connect();
