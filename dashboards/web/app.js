// The coordinator's read-only dashboard: polls its JSON API once a second and redraws.
// Plain JavaScript, no framework, nothing loaded from outside the coordinator.
"use strict";

const LEVELS = ["MG", "G", "OTG", "MTG"];
const cache = new Map(); // artifact id -> parsed JSON (artifacts never change)

const el = (tag, attrs = {}, ...kids) => {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v; else e.setAttribute(k, v);
  }
  for (const k of kids) e.append(k instanceof Node ? k : document.createTextNode(String(k)));
  return e;
};
const svgEl = (tag, attrs = {}) => {
  const e = document.createElementNS("http://www.w3.org/2000/svg", tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  return e;
};
const taskName = (t) => `${t.pipeline}@${t.revision}/${t.stage}/${t.shard}`;

async function get(path) {
  const r = await fetch(path, { cache: "no-store" });
  if (!r.ok) throw new Error(`${path}: ${r.status}`);
  return r.json();
}

async function artifact(id) {
  if (cache.has(id)) return cache.get(id);
  const r = await fetch(`/api/json/${id}`);
  const v = r.ok ? await r.json() : null; // not JSON (a checkpoint): remembered as null
  cache.set(id, v);
  return v;
}

function bar(fraction) {
  const b = el("span", { class: "bar" }, el("span"));
  b.firstChild.style.width = `${Math.round(100 * Math.max(0, Math.min(1, fraction)))}%`;
  return b;
}

function dag(p, tasks) {
  const stages = p.spec.stages;
  const depth = {};
  for (const name of p.order) {
    const s = stages.find((x) => x.name === name);
    depth[name] = s && s.inputs.length ? 1 + Math.max(...s.inputs.map((i) => depth[i] ?? 0)) : 0;
  }
  const cols = {};
  for (const s of stages) (cols[depth[s.name]] ??= []).push(s);
  const W = 170, H = 46, GX = 40, GY = 14;
  const ncol = Object.keys(cols).length;
  const nrow = Math.max(...Object.values(cols).map((c) => c.length));
  const svg = svgEl("svg", { width: ncol * (W + GX), height: nrow * (H + GY) + 10, class: "dag" });
  const pos = {};
  for (const [c, list] of Object.entries(cols)) {
    list.forEach((s, r) => (pos[s.name] = [c * (W + GX) + 5, r * (H + GY) + 5]));
  }
  for (const s of stages) {
    for (const i of s.inputs) {
      const [x1, y1] = pos[i], [x2, y2] = pos[s.name];
      svg.append(svgEl("line", { x1: x1 + W, y1: y1 + H / 2, x2, y2: y2 + H / 2, stroke: "#9aa3b2" }));
    }
  }
  for (const s of stages) {
    const mine = tasks.filter((t) => t.task.stage === s.name);
    const done = mine.filter((t) => t.state === "completed").length;
    const failed = mine.filter((t) => t.state === "failed").length;
    const [x, y] = pos[s.name];
    const fill = failed ? "#f9d7d4" : done === mine.length && mine.length ? "#d8f2e2" : "#eef3fb";
    svg.append(svgEl("rect", { x, y, width: W, height: H, rx: 5, fill, stroke: "#7d8797" }));
    const t1 = svgEl("text", { x: x + 8, y: y + 18, "font-size": 12, "font-weight": 600 });
    t1.textContent = `${s.name} (${s.kind})`;
    const t2 = svgEl("text", { x: x + 8, y: y + 35, "font-size": 11, fill: "#455" });
    t2.textContent = `${done}/${mine.length} done${failed ? `, ${failed} failed` : ""}`;
    svg.append(t1, t2);
  }
  return svg;
}

function renderPipelines(status, pipelines) {
  const box = document.getElementById("pipelines");
  if (!status.pipelines.length) return;
  box.replaceChildren();
  for (const p of status.pipelines) {
    const spec = pipelines.find((x) => x.name === p.name);
    const counts = Object.entries(p.counts).map(([k, v]) => `${v} ${k}`).join(", ");
    box.append(el("h3", {}, `${p.name} (revision ${p.revision}): ${counts}`));
    if (p.waiting.length) box.append(el("p", { class: "muted" }, `waiting: ${p.waiting.join("; ")}`));
    if (spec) box.append(dag(spec, p.tasks));
  }
}

// How long a task's last attempt ran (h:mm:ss): from its lease to its end, or until now
// while it is leased; empty for a task that never ran (waiting, or served from the cache).
function ran(t) {
  if (t.started_ms == null) return "";
  const end = t.finished_ms ?? (t.state === "leased" ? Date.now() : null);
  if (end == null || end < t.started_ms) return "";
  const s = Math.floor((end - t.started_ms) / 1000);
  const two = (n) => String(n).padStart(2, "0");
  return `${Math.floor(s / 3600)}:${two(Math.floor(s / 60) % 60)}:${two(s % 60)}`;
}

function renderTasks(status) {
  const body = document.querySelector("#tasks tbody");
  body.replaceChildren();
  for (const p of status.pipelines) {
    for (const t of p.tasks) {
      const progress = t.state === "completed" ? 1 : t.progress ?? 0;
      body.append(
        el("tr", { "data-state": t.state },
          el("td", {}, taskName(t.task)),
          el("td", {}, el("span", { class: `state ${t.state}` }, t.state + (t.cached ? " (cache)" : ""))),
          el("td", {}, t.attempt),
          el("td", {}, t.worker ?? ""),
          el("td", {}, bar(progress)),
          el("td", { class: "ran" }, ran(t)),
          el("td", { class: "error" }, t.error ?? "")));
    }
  }
}

function renderWorkers(workers) {
  const body = document.querySelector("#workers tbody");
  body.replaceChildren();
  for (const w of workers ?? []) {
    const i = w.info;
    body.append(el("tr", {},
      el("td", {}, i.worker), el("td", {}, i.capabilities.join(", ")), el("td", {}, i.slots),
      el("td", {}, `${w.leases} of ${i.slots}`), el("td", {}, i.kinds.join(", ")),
      el("td", {}, i.version), el("td", {}, i.metrics_addr ?? "")));
  }
}

function curve(name, history) {
  const W = 360, H = 160, P = 30;
  const svg = svgEl("svg", { width: W, height: H });
  const steps = history.map((h) => h.step);
  const maxStep = Math.max(...steps, 1);
  const maxLoss = Math.max(...history.map((h) => Math.max(h.bc, h.track)), 1e-6);
  const line = (key, dash) => {
    const pts = history.map((h) => `${P + ((W - P - 5) * h.step) / maxStep},${H - P - ((H - P - 10) * h[key]) / maxLoss}`);
    svg.append(svgEl("polyline", { points: pts.join(" "), fill: "none", stroke: "#2f6fd6", "stroke-dasharray": dash }));
  };
  svg.append(svgEl("rect", { x: P, y: 5, width: W - P - 5, height: H - P - 5, fill: "#fafbfc", stroke: "#dde1e8" }));
  line("bc", "");
  if (history.some((h) => h.track > 0)) line("track", "4 3");
  const label = svgEl("text", { x: P, y: H - 8, "font-size": 11 });
  const last = history[history.length - 1];
  label.textContent = `${name}: ${last.step} steps, bc ${last.bc.toFixed(3)}, track ${last.track.toFixed(3)}`;
  svg.append(label);
  return el("div", { class: "curve" }, svg);
}

async function renderCurves() {
  const outs = await get("/api/outputs?kind=train");
  const box = document.getElementById("curves");
  const runs = [];
  for (const o of outs) {
    const v = await artifact(o.id);
    if (v && v.format === "gen2act.train" && v.history.length) runs.push([taskName(o.task), v]);
  }
  if (!runs.length) return;
  runs.sort((a, b) => a[0].localeCompare(b[0]));
  box.replaceChildren(...runs.map(([name, v]) => curve(`${name} (${v.variant})`, v.history)));
}

// Table 1 of each pipeline as the report crate writes it (`/api/report`): the page shows the
// cells the markdown report prints, computed once, in Rust. A pipeline's report is fetched
// again only when its revision or its completed tasks' outputs change.
const reports = new Map(); // pipeline -> { key, table }

function successTable(name, report) {
  const table = el("table", { class: "success-table", "data-pipeline": name },
    el("caption", {}, `${name}: ${report.episodes} episodes; generator ${report.generators.join(", ")}`),
    el("thead", {}, el("tr", {}, el("th", {}, "policy"), ...LEVELS.map((l) => el("th", {}, l)), el("th", {}, "Avg"))));
  const body = el("tbody");
  for (const row of report.table1) {
    body.append(el("tr", { "data-policy": row.policy }, el("td", {}, row.label.replaceAll("`", "")),
      ...row.cells.map((c) => el("td", {}, c)), el("td", {}, row.average)));
  }
  table.append(body);
  return table;
}

async function renderSuccess(status) {
  for (const p of status.pipelines) {
    const done = p.tasks.filter((t) => t.state === "completed").flatMap((t) => t.outputs);
    const key = `${p.revision}:${done.join(",")}`;
    if (reports.get(p.name)?.key === key) continue;
    const r = await fetch(`/api/report?pipeline=${encodeURIComponent(p.name)}`, { cache: "no-store" });
    if (r.ok) reports.set(p.name, { key, table: successTable(p.name, await r.json()) });
    else if (r.status === 404) reports.set(p.name, { key, table: null }); // no completed evaluation yet
    // Another failure is asked again on the next tick.
  }
  const tables = [...reports.values()].map((v) => v.table).filter(Boolean);
  if (tables.length) document.getElementById("success").replaceChildren(...tables);
}

async function renderPreviews() {
  const outs = await get("/api/outputs?kind=eval");
  const box = document.getElementById("episodes");
  const have = new Set([...box.querySelectorAll("img")].map((i) => i.dataset.id));
  for (const o of outs) {
    const v = await artifact(o.id);
    if (!v || v.format !== "gen2act.eval") continue;
    for (const e of v.episodes.filter((e) => e.preview && !have.has(e.preview))) {
      if (!have.size) box.replaceChildren();
      have.add(e.preview);
      box.append(el("figure", { class: "episode" },
        el("img", { src: `/api/image/${e.preview}`, "data-id": e.preview, alt: `${e.policy} ${e.level} ${e.task}` }),
        el("figcaption", {}, `${e.policy} · ${e.level} · ${e.task} seed ${e.seed}: ${e.success ? "success" : `failure (${e.reason})`}, ${e.steps} steps, video ${e.plausibility}${e.closest_cm == null ? "" : `, closest approach ${e.closest_cm.toFixed(1)} cm`}`)));
    }
  }
}

async function tick() {
  const live = document.getElementById("live");
  try {
    const [status, pipelines, workers] = await Promise.all([get("/api/status"), get("/api/pipelines"), get("/api/workers")]);
    renderPipelines(status, pipelines);
    renderTasks(status);
    renderWorkers(workers);
    await renderCurves();
    await renderSuccess(status);
    await renderPreviews();
    live.textContent = "live";
    live.className = "live ok";
    document.getElementById("updated").textContent = `updated ${new Date().toLocaleTimeString()}`;
  } catch (e) {
    live.textContent = `coordinator unreachable (${e.message})`;
    live.className = "live down";
  }
}

tick();
setInterval(tick, 1000);
