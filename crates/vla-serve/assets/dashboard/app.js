// vla-serve dashboard: polls /v1/dashboard, draws SVG charts, sends test requests.
// Plain JS, no dependencies: the binary serves this file as is.
"use strict";

const POLL_MS = 2000;
const COLORS = ["#0072B2", "#009E73", "#E69F00", "#56B4E9", "#CC79A7", "#D55E00", "#999999"];
const TRIGGER = "#D62728";
const $ = (id) => document.getElementById(id);
let models = [];
let pendingRun = false;

function esc(s) {
  return String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
}

// The token comes from the field, remembered per browser; `#token=` in the URL fills it
// (a fragment never reaches the server's logs).
function initToken() {
  const field = $("token");
  const fromHash = new URLSearchParams(location.hash.slice(1)).get("token");
  field.value = fromHash || localStorage.getItem("vla-serve-token") || "";
  field.addEventListener("change", () => { localStorage.setItem("vla-serve-token", field.value); poll(); });
}

async function api(path, init = {}) {
  const headers = Object.assign({}, init.headers || {});
  const token = $("token").value.trim();
  if (token) headers["Authorization"] = "Bearer " + token;
  const r = await fetch(path, Object.assign({}, init, { headers }));
  const text = await r.text();
  let body;
  try { body = JSON.parse(text); } catch (_) { body = { error: { message: text } }; }
  return { status: r.status, body };
}

function setStatus(text, cls) {
  const s = $("status");
  s.textContent = text;
  s.className = "status " + cls;
}

async function poll() {
  try {
    const { status, body } = await api("/v1/dashboard");
    if (status === 401) return setStatus("unauthorized: enter the bearer token", "error");
    if (status !== 200) return setStatus("error " + status, "error");
    models = body.models;
    renderModels();
    fillModelSelect();
    setStatus("live · " + new Date().toLocaleTimeString(), "ok");
    if (pendingRun && models.some((m) => m.state === "ready")) {
      pendingRun = false;
      $("predict-form").requestSubmit();
    }
  } catch (e) {
    setStatus("offline: " + e.message, "error");
  }
}

// x = layer, y = entropy in [0, 1]; one curve per forward, the γ line; filled: the layers
// whose decision injected into the next layer (what the server did, overrides included).
function entropyChart(traces, gamma, numLayers, cls) {
  const W = 520, H = 220, L = 36, R = 10, T = 12, B = 26;
  const x = (l) => L + (W - L - R) * l / Math.max(1, numLayers - 1);
  const y = (u) => T + (H - T - B) * (1 - Math.min(1, Math.max(0, u)));
  let s = `<svg class="${cls}" viewBox="0 0 ${W} ${H}" role="img" aria-label="Action Entropy per layer">`;
  for (let i = 0; i <= 5; i++) {
    const u = i / 5;
    s += `<line x1="${L}" x2="${W - R}" y1="${y(u)}" y2="${y(u)}" stroke="#eee"/><text x="${L - 4}" y="${y(u) + 3}" text-anchor="end">${u.toFixed(1)}</text>`;
  }
  const step = Math.max(1, Math.ceil(numLayers / 16));
  for (let l = 0; l < numLayers; l += step) s += `<text x="${x(l)}" y="${H - 10}" text-anchor="middle">${l}</text>`;
  traces.forEach((layers, i) => {
    const pts = layers.filter((p) => p.entropy !== null && p.entropy !== undefined);
    const fired = new Set(layers.filter((p) => p.injected).map((p) => p.layer - 1));
    const color = COLORS[i % COLORS.length];
    s += `<polyline class="series" fill="none" stroke="${color}" stroke-opacity="0.7" points="${pts.map((p) => x(p.layer).toFixed(1) + "," + y(p.entropy).toFixed(1)).join(" ")}"/>`;
    for (const p of pts) {
      const hot = fired.has(p.layer);
      const at = `data-layer="${p.layer}" data-entropy="${p.entropy}" cx="${x(p.layer).toFixed(1)}" cy="${y(p.entropy).toFixed(1)}"`;
      s += hot ? `<circle class="point triggered" ${at} r="3.5" fill="${TRIGGER}"/>` : `<circle class="point" ${at} r="2.5" fill="#fff" stroke="${color}"/>`;
    }
  });
  if (gamma !== null) {
    s += `<line class="gamma" x1="${L}" x2="${W - R}" y1="${y(gamma)}" y2="${y(gamma)}" stroke="${TRIGGER}" stroke-dasharray="5 4"/>`;
    s += `<text x="${W - R - 2}" y="${y(gamma) - 4}" text-anchor="end" style="fill:${TRIGGER}">γ = ${gamma}</text>`;
  }
  return s + "</svg>";
}

function barChart(values, labels, cls, max, fmt) {
  const W = 260, H = 220, L = 34, R = 6, T = 12, B = 30;
  const n = Math.max(1, values.length);
  const bw = (W - L - R) / n;
  const top = max || Math.max(1e-9, ...values);
  let s = `<svg class="${cls}" viewBox="0 0 ${W} ${H}" role="img">`;
  s += `<text x="${L - 4}" y="${T + 4}" text-anchor="end">${fmt(top)}</text><text x="${L - 4}" y="${H - B}" text-anchor="end">0</text>`;
  s += `<line x1="${L}" x2="${W - R}" y1="${H - B}" y2="${H - B}" stroke="#999"/>`;
  const every = Math.max(1, Math.ceil(n / 5));
  values.forEach((v, i) => {
    const h = (H - T - B) * Math.min(1, v / top);
    s += `<rect class="bar" x="${(L + i * bw + 1).toFixed(1)}" y="${(H - B - h).toFixed(1)}" width="${Math.max(1, bw - 2).toFixed(1)}" height="${h.toFixed(1)}" fill="#0072B2"><title>${esc(labels[i])}: ${fmt(v)}</title></rect>`;
    if (i % every === 0) s += `<text x="${(L + (i + 0.5) * bw).toFixed(1)}" y="${H - B + 12}" text-anchor="middle">${esc(labels[i])}</text>`;
  });
  return s + "</svg>";
}

function modelCard(m) {
  const info = m.info || {};
  const u = m.uaor || {};
  const n = info.num_layers || 0;
  const gamma = u.enabled ? u.gamma : null;
  const head = `<div class="model-head"><span class="name">${esc(m.name)}</span><span class="pill">${esc(m.state)}</span>`
    + (info.family ? `<span class="pill">${esc(info.family)} · ${n} layers</span>` : "")
    + (u.enabled ? `<span class="pill uaor">γ = ${u.gamma} · α = ${u.alpha} · ${esc(u.trigger)}</span>` : `<span class="pill uaor">UaOR off</span>`)
    + `<span class="pill">${m.samples} traced</span>`
    + alertPill(m.alerts) + `</div>`;
  if (m.state !== "ready") return `<div class="card model-card" data-model="${esc(m.name)}">${head}</div>`;
  const rates = Array.from({ length: n }, (_, l) => (m.samples ? (m.injections[l] || 0) / m.samples : 0));
  const lat = m.latency;
  const dur = (b) => (b < 1 ? b * 1000 + "ms" : b + "s");
  const latLabels = lat.bounds_s.map((b) => "≤" + dur(b)).concat([">" + dur(lat.bounds_s[lat.bounds_s.length - 1])]);
  return `<div class="card model-card" data-model="${esc(m.name)}">${head}<div class="charts">`
    + `<div><h3>Action Entropy per layer (last ${m.recent.length} forwards; filled: triggered)</h3>${entropyChart(m.recent, gamma, n, "entropy")}</div>`
    + `<div><h3>Injection rate per layer</h3>${barChart(rates, rates.map((_, l) => String(l)), "trigger-rate", 1, (v) => (v * 100).toFixed(0) + "%")}</div>`
    + `<div><h3>Latency (${lat.count} requests)</h3>${barChart(lat.counts, latLabels, "latency", 0, (v) => String(Math.round(v)))}</div>`
    + `</div>${alertList(m.alerts)}</div>`;
}

// Answers whose mean Action Entropy passed the model's `uncertainty.alert`.
function alertPill(a) {
  if (!a || a.threshold == null) return `<span class="pill">no alert threshold</span>`;
  const cls = a.count ? "pill alert" : "pill";
  return `<span class="${cls}" title="answers with mean entropy above ${a.threshold}">${a.count} alerts (&gt; ${a.threshold})</span>`;
}

function alertList(a) {
  if (!a || !a.recent || !a.recent.length) return "";
  const rows = a.recent.slice().reverse().map((x) => `<li>${esc(new Date(x.at_ms).toLocaleTimeString())}: mean entropy ${x.mean_entropy.toFixed(3)} (max ${x.max_entropy.toFixed(3)}) &gt; ${x.threshold}</li>`);
  return `<div class="alerts"><h3>Recent alerts: needs attention</h3><ul>${rows.join("")}</ul></div>`;
}

function renderModels() {
  $("models").innerHTML = models.map(modelCard).join("");
}

function fillModelSelect() {
  const sel = $("f-model");
  const names = models.map((m) => m.name);
  if ([...sel.options].map((o) => o.value).join() === names.join()) return;
  const want = sel.value || new URLSearchParams(location.search).get("model");
  sel.innerHTML = names.map((n) => `<option>${esc(n)}</option>`).join("");
  if (names.includes(want)) sel.value = want;
}

// A deterministic colourful test picture per camera, at the model's input size.
function syntheticImage(size, cam) {
  const c = document.createElement("canvas");
  c.width = c.height = size;
  const g = c.getContext("2d");
  const grad = g.createLinearGradient(0, 0, size, size);
  grad.addColorStop(0, cam ? "#6a8caf" : "#c9a66b");
  grad.addColorStop(1, cam ? "#20334a" : "#5b3a29");
  g.fillStyle = grad;
  g.fillRect(0, 0, size, size);
  g.fillStyle = "#1b1b1b";
  g.beginPath();
  g.arc(size * (0.4 + 0.2 * cam), size * 0.55, size * 0.15, 0, 2 * Math.PI);
  g.fill();
  return c.toDataURL("image/png").split(",")[1];
}

function fileBase64(file) {
  return new Promise((resolve, reject) => {
    const r = new FileReader();
    r.onload = () => resolve(String(r.result).split(",")[1]);
    r.onerror = () => reject(r.error);
    r.readAsDataURL(file);
  });
}

async function requestBody(m) {
  const info = m.info;
  const files = [...$("f-images").files];
  const images = files.length
    ? await Promise.all(files.map(async (f) => ({ [f.type === "image/jpeg" ? "jpeg" : "png"]: await fileBase64(f) })))
    : info.cameras.map((_, i) => ({ png: syntheticImage(info.image_size, i) }));
  const typed = $("f-proprio").value.trim();
  const proprio = typed ? typed.split(",").map(Number) : Array(info.proprio_dim || 0).fill(0);
  const uaor = {};
  if ($("f-gamma").value !== "") uaor.gamma = Number($("f-gamma").value);
  if ($("f-alpha").value !== "") uaor.alpha = Number($("f-alpha").value);
  if ($("f-trigger").value) uaor.trigger = $("f-trigger").value;
  return { model: m.name, instruction: $("f-instruction").value, images, proprio, uaor, trace: true };
}

function traceLayers(trace) {
  if (!trace) return [];
  return trace.steps ? trace.steps.map((s) => s.layers) : [trace.layers];
}

function renderAnswer(m, status, body, gamma) {
  const res = $("result");
  if (status !== 200) {
    res.dataset.status = "error";
    const e = body.error || {};
    res.innerHTML = `<p class="error">${status}: ${esc(e.message || JSON.stringify(body))}${e.field ? " (" + esc(e.field) + ")" : ""}</p>`;
    return;
  }
  const rows = body.actions.map((r, t) => `<tr><th>t=${t}</th>${r.map((v) => `<td>${v.toFixed(4)}</td>`).join("")}</tr>`).join("");
  const layers = traceLayers(body.trace);
  const injected = layers.flat().filter((l) => l.injected).map((l) => l.layer);
  const n = m.info.num_layers;
  res.dataset.status = "ok";
  res.innerHTML = `<p class="summary">model <b>${esc(body.model)}</b> · ${body.shape[0]}×${body.shape[1]} actions · ${body.timing_ms.total.toFixed(1)} ms · γ = ${gamma} · injected layers: <span class="injected">${injected.join(", ") || "none"}</span></p>`
    + `<div class="result-grid"><table class="actions">${rows}</table><div><h3>This request's trace</h3>${entropyChart(layers, gamma, n, "answer-trace")}</div></div>`;
}

async function submit(ev) {
  ev.preventDefault();
  const m = models.find((x) => x.name === $("f-model").value);
  if (!m || m.state !== "ready") return renderAnswer(m, 503, { error: { message: "model not ready" } }, null);
  $("result").dataset.status = "sending";
  const body = await requestBody(m);
  const gamma = body.uaor.gamma !== undefined ? body.uaor.gamma : (m.uaor && m.uaor.enabled ? m.uaor.gamma : null);
  const { status, body: answer } = await api("/v1/predict", { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
  renderAnswer(m, status, answer, gamma);
  poll();
}

// `?gamma=&alpha=&trigger=&instruction=&model=` prefill the form; `run=1` sends it once.
function initForm() {
  const q = new URLSearchParams(location.search);
  for (const k of ["gamma", "alpha", "trigger", "instruction", "proprio"]) if (q.has(k)) $("f-" + k).value = q.get(k);
  pendingRun = q.get("run") === "1";
  $("predict-form").addEventListener("submit", submit);
}

initToken();
initForm();
poll();
setInterval(poll, POLL_MS);
