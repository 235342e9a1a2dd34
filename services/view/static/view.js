// The live page of `gacqd view`: the state from /api/state, then what changes from /api/events (SSE).
"use strict";

// The names of phases, origins, operators and curves come with the state (`names`: services.run.metrics and
// archive_store.archive name them); an origin's colour is the palette's at its place among the origins.
const PALETTE = ["#9e9e9e", "#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b"];
const view = { rows: [], archive: null, elites: new Map(), series: [], selected: null, loaded: null, clickable: false,
  names: { phases: [], origins: [], operators: [], curves: [] }, remote: null };

function $(id) { return document.getElementById(id); }
function colourOf(origin) { return PALETTE[view.names.origins.indexOf(origin)] || "#000"; }
function fmt(v, digits = 1) {
  if (v === null || v === undefined) return "-";
  if (typeof v !== "number") return String(v);
  return Number.isInteger(v) ? v.toLocaleString("en") : v.toLocaleString("en", { maximumFractionDigits: digits });
}

// ---- the archive: one panel per pair of descriptor dimensions ------------------------------------

function pairs(d) {
  if (d <= 1) return [[0, 0]];
  if (d === 2) return [[0, 1]];
  const out = [];
  for (let i = 0; i < d; i++) for (let j = i + 1; j < d; j++) out.push([i, j]);
  return out;
}

function originScale(origins) {  // a discrete colour scale over origin codes 0..n-1 (zmin -0.5, zmax n-0.5)
  const n = origins.length;
  return origins.flatMap((o, k) => [[k / n, colourOf(o)], [(k + 1) / n, colourOf(o)]]);
}

// plotly's colour settings of a panel (`bound`: "z" for a heatmap, "c" for markers): fitness or origin
function colouring(a, k, bound) {
  if ($("color-by").value !== "origin")
    return { colorscale: "Viridis", showscale: k === 0, colorbar: { title: { text: "fitness" }, thickness: 12 } };
  return { colorscale: originScale(a.origins), [bound + "min"]: -0.5, [bound + "max"]: a.origins.length - 0.5,
    showscale: k === 0, colorbar: { thickness: 12, tickvals: a.origins.map((_, c) => c), ticktext: a.origins } };
}

function unravel(cell, per) {  // a grid cell's bin per dimension (row-major, as the archive numbers them)
  const index = new Array(per.length);
  for (let d = per.length - 1; d >= 0; d--) { index[d] = cell % per[d]; cell = Math.floor(cell / per[d]); }
  return index;
}

// A grid: a heatmap per pair of dimensions, each bin showing the fittest elite over the other dimensions.
function gridPanel(a, filled, i, j, k, axes) {
  const t = a.tessellation, per = t.cells_per_dim, two = t.descriptor_size > 1;
  const ni = per[i], nj = two ? per[j] : 1, byOrigin = $("color-by").value === "origin";
  const grid = (v) => Array.from({ length: nj }, () => new Array(ni).fill(v));
  const z = grid(null), cells = grid(null), best = grid(-Infinity), text = grid("");
  for (const e of filled) {
    const index = unravel(e.cell, per), bi = index[i], bj = two ? index[j] : 0;
    if (e.fitness <= best[bj][bi]) continue;
    best[bj][bi] = e.fitness; cells[bj][bi] = e.cell; z[bj][bi] = byOrigin ? e.origin : e.fitness;
    text[bj][bi] = `cell ${e.cell}<br>fitness ${fmt(e.fitness, 2)}<br>${a.origins[e.origin]}`;
  }
  const centres = (d, n) => Array.from({ length: n }, (_, b) => t.low[d] + (b + 0.5) * (t.high[d] - t.low[d]) / n);
  return [{ type: "heatmap", ...axes, x: centres(i, ni), y: two ? centres(j, nj) : [0], z, customdata: cells, text,
    hoverinfo: "text", hoverongaps: false, xgap: ni <= 50 ? 1 : 0, ygap: nj <= 50 ? 1 : 0, ...colouring(a, k, "z") }];
}

// A CVT: each centroid a marker, grey where its cell is empty.
function cvtPanel(a, filled, empty, i, j, k, axes) {
  const t = a.tessellation, y = (c) => (t.descriptor_size > 1 ? c[j] : 0);
  const size = Math.max(3, Math.min(9, 1400 / Math.sqrt(t.num_cells) / 6));
  const values = filled.map((e) => ($("color-by").value === "origin" ? e.origin : e.fitness));
  return [
    { type: "scattergl", mode: "markers", ...axes, hoverinfo: "skip", x: empty.map((c) => t.centres[c][i]),
      y: empty.map((c) => y(t.centres[c])), marker: { size: size * 0.6, color: "#e3e3e3" } },
    { type: "scattergl", mode: "markers", ...axes, x: filled.map((e) => t.centres[e.cell][i]),
      y: filled.map((e) => y(t.centres[e.cell])), customdata: filled.map((e) => e.cell), hoverinfo: "text",
      text: filled.map((e) => `cell ${e.cell}<br>fitness ${fmt(e.fitness, 2)}<br>${a.origins[e.origin]}`),
      marker: { size, color: values, ...colouring(a, k, "c") } },
  ];
}

function drawArchive() {
  const a = view.archive;
  if (!a) {
    $("archive").textContent = view.remote ? `This run used the archive service at ${view.remote}: give --archive ${view.remote}.`
      : "This run has no archive on disk: give --archive HOST:PORT.";
    return;
  }
  const t = a.tessellation, d = t.descriptor_size, ps = pairs(d), columns = Math.min(3, ps.length);
  const filled = [...view.elites.values()].sort((x, y) => x.fitness - y.fitness);  // the fittest drawn last
  const filledCells = new Set(filled.map((e) => e.cell));
  const empty = t.kind === "grid" ? [] : t.centres.map((_, cell) => cell).filter((cell) => !filledCells.has(cell));
  const traces = [], layout = {
    grid: { rows: Math.ceil(ps.length / columns), columns, pattern: "independent" },
    margin: { l: 40, r: 20, t: 10, b: 35 }, showlegend: false, hovermode: "closest", plot_bgcolor: "#f3f3f3",
  };
  ps.forEach(([i, j], k) => {
    const axis = k === 0 ? "" : String(k + 1), axes = { xaxis: "x" + axis, yaxis: "y" + axis };
    traces.push(...(t.kind === "grid" ? gridPanel(a, filled, i, j, k, axes) : cvtPanel(a, filled, empty, i, j, k, axes)));
    layout["xaxis" + axis] = { title: { text: `d${i}` }, range: [t.low[i], t.high[i]], showgrid: false };
    layout["yaxis" + axis] = { title: { text: d > 1 ? `d${j}` : "" }, showgrid: false,
      range: d > 1 ? [t.low[j], t.high[j]] : [-1, 1] };
  });
  Plotly.react("archive", traces, layout, { responsive: true, displaylogo: false });
  if (!view.clickable) {  // Plotly gives the div its `on` with the first plot
    $("archive").on("plotly_click", (e) => {
      const p = e.points.find((q) => q.customdata !== undefined && q.customdata !== null);
      if (p) showElite(p.customdata);
    });
    view.clickable = true;
  }
  $("filled").textContent = `${filled.length} of ${t.num_cells} cells filled`;
  $("filled").dataset.filled = String(filled.length);
  $("archive-label").textContent = `${a.task || ""} · ${t.kind} · ${t.num_cells} cells`;
}

function showElite(cell) {
  const e = view.elites.get(cell), a = view.archive;
  view.selected = cell;
  if (!e) {
    $("elite").innerHTML = `<p class="hint">Cell ${cell} is empty.</p>`;
    Object.assign($("elite").dataset, { cell: String(cell), fitness: "", generation: "" });
    return;
  }
  const descriptor = e.descriptor.map((x) => x.toFixed(3)).join(", ");
  $("elite").innerHTML =
    `<b>cell ${e.cell}</b> · elite ${e.id} · fitness <b>${fmt(e.fitness, 3)}</b> · origin ${a.origins[e.origin]}` +
    ` · generation ${e.generation}<br>descriptor [${descriptor}]` +
    `<code>${a.playback} --cell ${e.cell}</code>`;
  Object.assign($("elite").dataset, { cell: String(cell), fitness: String(e.fitness), generation: String(e.generation) });
}

function setElites(columns) {  // an elite only ever gives way to a fitter one: older news cannot undo newer
  columns.cells.forEach((cell, k) => {
    const old = view.elites.get(cell);
    if (old && old.fitness > columns.fitness[k]) return;
    view.elites.set(cell, {
      cell, fitness: columns.fitness[k], descriptor: columns.descriptors[k], origin: columns.origin[k],
      generation: columns.generation[k], id: columns.ids[k],
    });
  });
}

// ---- the run: curves, rates, phases, utility, the last row ----------------------------

function line(x, y, name, extra = {}) { return { type: "scatter", mode: "lines", x, y, name, ...extra }; }

const MARGIN = { l: 50, r: 10, t: 25, b: 35 }, CONFIG = { responsive: true, displaylogo: false };
const titled = (text) => ({ margin: MARGIN, title: { text, font: { size: 12 } } });

function drawCurves(x, points, xTitle) {  // QD-score, coverage and max fitness side by side
  const CURVES = view.names.curves, axis = (k) => (k ? String(k + 1) : "");
  Plotly.react("curves", CURVES.map((m, k) => line(x, points.map((p) => p[m]), m, { xaxis: "x" + axis(k), yaxis: "y" + axis(k) })), {
    grid: { rows: 1, columns: CURVES.length, pattern: "independent" }, margin: MARGIN, showlegend: false,
    annotations: CURVES.map((m, k) => ({ text: m, xref: `x${axis(k)} domain`, yref: `y${axis(k)} domain`, x: 0.5, y: 1.12, showarrow: false })),
    ...Object.fromEntries(CURVES.map((_, k) => [`xaxis${axis(k)}`, { title: { text: xTitle } }])),
  }, CONFIG);
}

function drawRun() {
  const rows = view.rows, xKey = $("x-axis").value, xTitle = $("x-axis").selectedOptions[0].text;
  $("rate").style.display = rows.length ? "" : "none";
  if (rows.length) {
    drawCurves(rows.map((r) => r[xKey]), rows, xTitle);
    const rate = rows.slice(1).map((r, k) => (r.evaluations - rows[k].evaluations) / Math.max(r.time - rows[k].time, 1e-9));
    Plotly.react("rate", [line(rows.slice(1).map((r) => r[xKey]), rate, "evaluations/s")], titled("evaluations / s"), CONFIG);
    const g = rows.map((r) => r.generation);
    Plotly.react("phases", view.names.phases.filter((p) => rows.some((r) => r["time_" + p])).map((p) =>
      ({ type: "bar", name: p, x: g, y: rows.map((r) => r["time_" + p] || 0) })),
      { barmode: "stack", ...titled("seconds per phase, per generation") }, CONFIG);
    drawUtility(rows, g);
    drawLastRow(rows[rows.length - 1]);
  } else if (view.series.length) {  // an archive service alone: its metrics as its stream reported them
    drawCurves(view.series.map((m) => m.seq), view.series, "inserts (seq)");
  }
  const last = rows[rows.length - 1], m = view.archive && view.archive.metrics;
  $("summary").textContent = last ? `generation ${fmt(last.generation)} · ${fmt(last.evaluations)} evaluations · QD-score ${fmt(last.qd_score)}`
    : m ? `QD-score ${fmt(m.qd_score)} · seq ${fmt(m.seq)}` : "";
}

function drawUtility(rows, g) {
  const used = view.names.operators.filter((o) => rows.some((r) => r["offspring_" + o]));
  Plotly.react("utility", used.map((o) => line(g, rows.map((r) => (r["offspring_" + o] ? 100 * (r["added_" + o] || 0) / r["offspring_" + o] : null)), o,
    { line: { color: colourOf(o) } })),
  titled("% of each operator's offspring added"), CONFIG);
  const body = used.map((o) => {
    const later = rows.filter((r) => r.generation > 0);
    const offspring = later.reduce((s, r) => s + (r["offspring_" + o] || 0), 0), added = later.reduce((s, r) => s + (r["added_" + o] || 0), 0);
    return `<tr><td>${o}</td><td>${fmt(offspring)}</td><td>${fmt(added)}</td><td>${offspring ? fmt(100 * added / offspring) : "-"}%</td></tr>`;
  }).join("");
  $("utility-table").innerHTML = `<tr><th>operator</th><th>offspring</th><th>added</th><th>utility</th></tr>${body}`;
}

function drawLastRow(row) {
  $("last-row").innerHTML = Object.entries(row).filter(([, v]) => !Array.isArray(v))
    .map(([k, v]) => `<tr><td>${k}</td><td data-key="${k}" data-value="${v === null ? "" : v}">${fmt(v, 4)}</td></tr>`).join("");
}

// ---- state and events ---------------------------------------------------------------------------
// The event stream opens first and every (re)connection loads the whole state again; events wait for that
// load (`view.loaded`), so none falls between the state and the stream.

async function load() {
  const state = await (await fetch("api/state")).json();
  $("title").textContent = `GAC-QD · ${state.label}`;
  view.rows = state.rows || [];
  view.names = state.names;
  view.remote = state.remote_archive || null;
  view.archive = state.archive || null;
  view.elites.clear();
  if (view.archive) {
    setElites(view.archive.elites);
    view.series = [...(view.archive.metrics_series || [])];
    addPoint(view.archive.metrics);
  }
  $("config").textContent = state.config || "(an archive service: no run config)";
  $("run-section").style.display = state.kind === "run" ? "" : "none";
  drawArchive(); drawRun();
  if (view.selected !== null) showElite(view.selected);
}

function addRows(rows) {
  const last = view.rows.length ? view.rows[view.rows.length - 1].generation : -1;
  view.rows.push(...rows.filter((r) => r.generation > last));
  drawRun();
}

function addElites(data) {
  setElites(data.elites);
  setMetrics(data.metrics);
  drawArchive();
  if (view.selected !== null) showElite(view.selected);
}

function addPoint(metrics) {  // one point per archive seq (the periodic reports repeat the last one)
  const last = view.series[view.series.length - 1];
  if (last && last.seq === metrics.seq) view.series[view.series.length - 1] = metrics;
  else view.series.push(metrics);
}

function setMetrics(metrics) {
  if (view.archive) view.archive.metrics = metrics;
  addPoint(metrics);
  drawRun();
}

function connect() {
  const events = new EventSource("api/events");
  const on = (kind, apply) => events.addEventListener(kind, async (e) => { await view.loaded; apply(JSON.parse(e.data)); });
  events.onopen = () => {
    view.loaded = load().then(() => { document.body.dataset.ready = "1"; });
    $("status").textContent = "live"; $("status").className = "status live";
  };
  events.onerror = () => { $("status").textContent = "reconnecting"; $("status").className = "status"; };
  on("rows", (data) => addRows(data.rows));
  on("elites", addElites);
  on("metrics", (data) => setMetrics(data.metrics));
  on("reset", () => { view.loaded = load(); });
  on("closed", () => { $("status").textContent = "archive stream closed"; $("status").className = "status closed"; });
}

$("color-by").addEventListener("change", drawArchive);
$("x-axis").addEventListener("change", drawRun);
connect();
