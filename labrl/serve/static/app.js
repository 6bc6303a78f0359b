// labrl serve: the index of runs and sweeps, a run's page, a sweep's page.
// Routes by the URL's hash (#/, #/run/ID, #/sweep/ID); data from the JSON endpoints of
// labrl/serve/server.py, polled while the page is open. Charts are uPlot (static/vendor/).
// Text from run folders is put in the page as text, never as HTML.
"use strict";

const POLL_RUN_MS = 1000;
const POLL_IDLE_MS = 5000;
const POLL_INDEX_MS = 3000;
const POLL_SWEEP_MS = 2000;
const COLORS = ["#1f6feb", "#d1242f", "#1a7f37", "#8250df", "#bf8700", "#0a7ea4", "#cf5f00", "#57606a"];

// -- small helpers --------------------------------------------------------------------------
function el(tag, attrs, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined) continue;
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else e.setAttribute(k, v);
  }
  for (const c of children) {
    if (c === null || c === undefined) continue;
    e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return e;
}

function fmt(x, digits = 1) {
  if (x === null || x === undefined || Number.isNaN(x)) return "\u2013";
  if (typeof x !== "number") return String(x);
  return Number.isInteger(x) ? String(x) : x.toFixed(digits);
}

function ago(t) {
  if (!t) return "\u2013";
  const s = Date.now() / 1000 - t;
  if (s < 60) return `${Math.max(0, Math.round(s))} s ago`;
  if (s < 3600) return `${Math.round(s / 60)} min ago`;
  if (s < 86400) return `${(s / 3600).toFixed(1)} h ago`;
  return new Date(t * 1000).toISOString().slice(0, 16).replace("T", " ") + " UTC";
}

function when(t) {
  return t ? new Date(t * 1000).toISOString().slice(0, 19).replace("T", " ") + " UTC" : "\u2013";
}

function badge(status) {
  return el("span", { class: `badge ${status || ""}`, "data-status": status }, status || "unknown");
}

function fact(k, v, id) {
  return el("div", { class: "fact" }, el("div", { class: "k" }, k), el("div", { class: "v", id }, v));
}

async function getJSON(url) {
  const r = await fetch(url, { cache: "no-store" });
  const body = await r.json();
  if (!r.ok) throw new Error(body.error || r.statusText);
  return body;
}

function connected(ok) {
  document.getElementById("conn").hidden = ok;
}

// -- charts (uPlot) ---------------------------------------------------------------------------
// A chart keeps its uPlot, refits its width to its card, and records its point count in
// data-points (the browser test watches it grow).
class Chart {
  constructor(container, opts, data) {
    this.container = container;
    this.opts = opts;
    this.height = opts.height || 260;
    this.plot = new uPlot({ ...opts, width: this.width(), height: this.height }, data, container);
    this.count(data);
    Chart.all.add(this);
  }
  width() {
    return Math.max(280, this.container.clientWidth || this.container.parentElement.clientWidth - 28);
  }
  set(data) {
    this.plot.setData(data);
    this.count(data);
  }
  count(data) {
    this.container.dataset.points = String(data[0] ? data[0].length : 0);
  }
  fit() {
    this.plot.setSize({ width: this.width(), height: this.height });
  }
  destroy() {
    this.plot.destroy();
    Chart.all.delete(this);
  }
}
Chart.all = new Set();
window.addEventListener("resize", () => Chart.all.forEach((c) => c.fit()));

function line(label, color, extra) {
  return { label, stroke: color, width: 1.5, points: { show: false }, ...extra };
}

function dots(label, color, size = 4) {
  return { label, stroke: color, fill: color, width: 0, paths: () => null, points: { show: true, size, fill: color } };
}

function axis(label, extra) {
  return { label, labelSize: 18, size: 56, grid: { stroke: "#eef1f5" }, ticks: { stroke: "#d0d7de" }, ...extra };
}

// Episodes are whole numbers: ticks at 1, 2, 5, 10, ... apart, never at 2.5.
const EPISODE_INCRS = [1, 2, 5, 10, 20, 25, 50, 100, 200, 250, 500, 1000, 2000, 5000, 10000, 20000, 50000];
function episodeAxis() {
  return axis("episode", { incrs: EPISODE_INCRS });
}

// -- pages ------------------------------------------------------------------------------------
let page = null; // the current page: { stop() }

function route() {
  if (page) page.stop();
  Chart.all.forEach((c) => c.destroy());
  const app = document.getElementById("app");
  app.replaceChildren();
  const hash = decodeURIComponent(location.hash.slice(1) || "/");
  if (hash.startsWith("/run/")) page = runPage(app, hash.slice(5));
  else if (hash.startsWith("/sweep/")) page = sweepPage(app, hash.slice(7));
  else page = indexPage(app);
}

function poller(fn, interval) {
  let timer = null;
  let stopped = false;
  const tick = async () => {
    let next = interval;
    try {
      next = (await fn()) || interval;
      connected(true);
    } catch (err) {
      connected(!(err instanceof TypeError)); // a TypeError from fetch: no server
      if (!(err instanceof TypeError)) console.error(err);
    }
    if (!stopped) timer = setTimeout(tick, next);
  };
  tick();
  return { stop() { stopped = true; clearTimeout(timer); } };
}

function link(kind, id, text) {
  return el("a", { href: `#/${kind}/${encodeURIComponent(id)}` }, text);
}

// -- the index ----------------------------------------------------------------------------------
function indexPage(app) {
  const body = el("tbody", { id: "index-rows" });
  const table = el(
    "table", { id: "index" },
    el("thead", {}, el("tr", {},
      ...["started", "name", "kind", "task", "backend", "status"].map((h) => el("th", {}, h)),
      ...["episodes", "best 100-ep avg", "solved at", "updated"].map((h) => el("th", { class: "num" }, h)),
    )),
    body,
  );
  const empty = el("p", { class: "empty", hidden: "" }, "No runs or sweeps here yet.");
  app.append(el("h1", {}, "Runs and sweeps"), el("div", { class: "sub", id: "root" }), el("div", { class: "card" }, table, empty));
  return poller(async () => {
    const data = await getJSON("/api/index");
    document.getElementById("where").textContent = data.root;
    document.getElementById("root").textContent = `${data.entries.length} under ${data.root}, newest first`;
    empty.hidden = data.entries.length > 0;
    body.replaceChildren(...data.entries.map(indexRow));
    return POLL_INDEX_MS;
  }, POLL_INDEX_MS);
}

function indexRow(e) {
  const sweep = e.kind === "sweep";
  const episodes = sweep
    ? `${e.trials_done}/${fmt(e.trials_total)} trials`
    : `${e.episodes}${e.episodes_target ? "/" + e.episodes_target : ""}`;
  const solved = sweep ? `${e.solved} solved` : fmt(e.solved_at);
  return el("tr", { "data-kind": e.kind, "data-id": e.id },
    el("td", {}, when(e.started)),
    el("td", {}, link(e.kind, e.id, e.name), e.evaluates ? el("span", { class: "muted" }, " (eval)") : null),
    el("td", {}, e.kind),
    el("td", {}, fmt(e.env_id)),
    el("td", {}, fmt(e.backend)),
    el("td", {}, badge(e.status)),
    el("td", { class: "num" }, episodes),
    el("td", { class: "num" }, fmt(e.best_ma100)),
    el("td", { class: "num" }, solved),
    el("td", { class: "num" }, ago(e.updated)),
  );
}

// -- a run --------------------------------------------------------------------------------------
const TIMINGS = ["upload_ms", "arm_ms", "trigger_ms", "capture_ms", "fetch_ms", "extract_ms", "step_ms"];

function runPage(app, id) {
  const st = { n: 0, cols: {}, ma100: [], sps: [], charts: {}, traceStep: null, traceAt: 0, built: false };
  const head = el("div", {});
  const facts = el("div", { class: "facts" });
  const sections = el("div", {});
  app.append(head, facts, sections);

  function reset() {
    st.n = 0; st.cols = {}; st.ma100 = []; st.sps = [];
  }

  function append(d) {
    for (const c of d.columns) (st.cols[c] = st.cols[c] || []).push(...(d.rows[c] || []));
    st.ma100.push(...d.ma100);
    st.sps.push(...d.steps_per_s);
    st.n += (d.rows.episode || []).length;
  }

  function build(d) {
    head.replaceChildren(
      el("h1", {}, d.name, " ", badge(d.status)),
      el("div", { class: "sub" }, d.id),
    );
    document.getElementById("where").textContent = d.id;
    const reward = el("div", { class: "chart", id: "chart-reward" });
    const explore = el("div", { class: "chart", id: "chart-explore" });
    sections.append(
      el("div", { class: "card row" }, el("h2", {}, "Reward per episode and its 100-episode average"), reward),
      el("div", { class: "card row" }, el("h2", {}, "Exploration rate \u03b5 and training speed"), explore),
    );
    const threshold = d.reward_threshold;
    st.charts.reward = new Chart(reward, {
      height: 300,
      scales: { x: { time: false } },
      series: [
        { label: "episode" },
        line("return", "#8fb8f5", { width: 1 }),
        line("100-episode average", "#0b3d91", { width: 2.5 }),
        line(`solved (${threshold})`, "#8c959f", { dash: [6, 4], width: 1, show: threshold !== null }),
      ],
      axes: [episodeAxis(), axis(d.env_id && d.env_id.startsWith("MountainCar") ? "return (\u2212steps)" : "return")],
    }, [[], [], [], []]);
    st.charts.explore = new Chart(explore, {
      height: 220,
      scales: { x: { time: false }, eps: { range: [0, 1] }, sps: { distr: 3 } },
      series: [
        { label: "episode" },
        line("\u03b5", "#8250df", { scale: "eps" }),
        line("steps/s", "#1a7f37", { scale: "sps" }),
      ],
      axes: [episodeAxis(), axis("\u03b5", { scale: "eps" }), axis("steps/s", { scale: "sps", side: 1, grid: { show: false } })],
    }, [[], [], []]);
    if (d.columns.includes("step_ms")) buildAwgOsc(d);
    const details = el("div", { class: "grid" },
      el("div", { class: "card" }, el("h2", {}, "Recipe (resolved, as run)"), el("pre", { id: "recipe" }, d.recipe || "")),
      el("div", { class: "card" }, el("h2", {}, "meta.json"), el("pre", { id: "meta" }, JSON.stringify(d.meta || {}, null, 2))),
    );
    sections.append(details);
    st.built = true;
  }

  function buildAwgOsc(d) {
    const timing = el("div", { class: "chart", id: "chart-timing" });
    const faults = el("div", { class: "chart", id: "chart-faults" });
    sections.append(el("div", { class: "grid row" },
      el("div", { class: "card" }, el("h2", {}, "Per-step timings (mean over each episode)"), timing),
      el("div", { class: "card" }, el("h2", {}, "Retries and clipped AWG samples"), faults),
    ));
    st.charts.timing = new Chart(timing, {
      height: 240,
      scales: { x: { time: false } },
      series: [{ label: "episode" }, ...TIMINGS.map((k, i) => line(k.replace("_ms", ""), COLORS[i], { width: k === "step_ms" ? 2.5 : 1.3 }))],
      axes: [episodeAxis(), axis("ms")],
    }, [[], ...TIMINGS.map(() => [])]);
    st.charts.faults = new Chart(faults, {
      height: 240,
      scales: { x: { time: false }, pct: {}, n: { range: (u, lo, hi) => [0, Math.max(1, hi)] } },
      series: [{ label: "episode" }, line("clipped %", "#cf5f00", { scale: "pct" }), { ...dots("retries", "#d1242f", 6), scale: "n" }],
      axes: [episodeAxis(), axis("clipped samples, %", { scale: "pct" }), axis("retries", { scale: "n", side: 1, grid: { show: false } })],
    }, [[], [], []]);
    const record = el("div", { class: "chart", id: "chart-record" });
    const zoom = el("div", { class: "chart", id: "chart-record-zoom" });
    const nodes = el("div", { class: "chart", id: "chart-nodes" });
    st.traceNote = el("div", { class: "note", id: "trace-note" }, "no trace kept (set backend.awg_osc.trace_every)");
    sections.append(el("div", { class: "card row" },
      el("h2", {}, "Newest captured scope record"), st.traceNote, record,
      el("div", { class: "note" }, "Orange: the Barker-13 preamble; blue: the samples averaged into each node (each node's guard samples left out, grey). Drag to zoom, double-click to zoom out."),
    ));
    sections.append(el("div", { class: "grid row" },
      el("div", { class: "card" }, el("h2", {}, "The preamble and the first nodes"), zoom),
      el("div", { class: "card" }, el("h2", {}, "The node states it gave"), nodes),
    ));
    st.recordEl = record;
    st.zoomEl = zoom;
    st.nodesEl = nodes;
    const cal = d.calibration;
    const calCard = el("div", { class: "card row", id: "calibration" }, el("h2", {}, "Calibration (MZM transfer curve and delay)"));
    sections.append(calCard);
    if (!cal) calCard.append(el("p", { class: "muted" }, "This run uses nominal values (no calibration_file)."));
    else if (!cal.found) calCard.append(el("p", { class: "muted" }, `The calibration file ${cal.file} was not found from here.`));
    else buildCalibration(calCard, cal);
  }

  function buildCalibration(card, cal) {
    const kv = el("div", { class: "kv" });
    const rows = [
      ["file", cal.file], ["created", cal.created_utc],
      ["V\u03c0", `${fmt(cal.v_pi_v, 3)} V (gain ${fmt(cal.amplifier_gain_db, 1)} dB assumed, ${fmt(cal.amplitude_vpp, 2)} Vpp)`],
      ["bias", `${fmt(cal.bias_phase_rad, 3)} rad (quadrature \u22120.785)`],
      ["peak / dark", `${fmt(cal.peak_volts * 1e3, 1)} mV / ${fmt(cal.dark_volts * 1e3, 2)} mV`],
      ["fit rms", `${fmt((cal.fit_rms_v || 0) * 1e3, 2)} mV`],
      ["delay", `preamble at scope sample ${fmt(cal.delay_samples)} (calibration), ${fmt(cal.run_delay_samples)} (this run)`],
    ];
    for (const [k, v] of rows) kv.append(el("div", { class: "k" }, k), el("div", {}, v));
    const chart = el("div", { class: "chart", id: "chart-calibration" });
    card.append(el("div", { class: "grid" }, el("div", {}, chart), el("div", {}, kv)));
    new Chart(chart, {
      height: 240,
      scales: { x: { time: false } },
      series: [{ label: "AWG level s" }, line("fit", "#1f6feb", { width: 2 }), dots("measured", "#cf5f00", 7)],
      axes: [axis("AWG level s"), axis("detector, mV")],
    }, [cal.curve_s, cal.curve_fit_v.map((v) => v * 1e3), cal.curve_measured_v.map((v) => (v === null ? null : v * 1e3))]);
  }

  function redraw() {
    const x = st.cols.episode || [];
    st.charts.reward.set([x, st.cols.return || [], st.ma100, x.map(() => st.threshold)]);
    st.charts.explore.set([x, st.cols.epsilon || [], st.sps]);
    if (st.charts.timing) {
      st.charts.timing.set([x, ...TIMINGS.map((k) => st.cols[k] || [])]);
      const pct = (st.cols.clipped_fraction || []).map((v) => (v === null ? null : v * 100));
      st.charts.faults.set([x, pct, st.cols.retries || []]);
    }
  }

  function showFacts(d) {
    const last = st.ma100.length ? st.ma100[st.ma100.length - 1] : null;
    const sps = st.sps.length ? st.sps[st.sps.length - 1] : null;
    facts.replaceChildren(
      fact("task", fmt(d.env_id)),
      fact("backend", fmt(d.backend)),
      fact("episodes", `${st.n}${d.episodes_target ? " / " + d.episodes_target : ""}`, "run-episodes"),
      fact("100-ep avg now", fmt(last)),
      fact("best 100-ep avg", fmt(d.best_ma100)),
      fact("solved at", fmt(d.solved_at)),
      fact("steps/s", fmt(sps, 0)),
      fact("started", when(d.started)),
      fact("updated", ago(d.updated)),
    );
    head.querySelector(".badge").replaceWith(badge(d.status));
  }

  async function trace(info) {
    if (!st.recordEl || !info) return;
    if (info.step === st.traceStep || Date.now() - st.traceAt < 2000) return;
    st.traceAt = Date.now();
    const t = await getJSON(`/api/trace?id=${encodeURIComponent(id)}`);
    st.traceStep = t.step;
    const ns = 1e9 / (t.sample_rate_hz || 1);
    const x = t.record.map((_, i) => i * ns);
    const pre = t.record.map(() => null);
    for (let i = t.preamble[0]; i < t.preamble[1] && i < pre.length; i++) pre[i] = t.record[i];
    const win = t.record.map(() => null);
    for (const [a, b] of t.node_windows) for (let i = a; i < b && i < win.length; i++) win[i] = t.record[i];
    st.traceNote.textContent = `step ${t.step} (episode ${fmt(t.episode)}, step ${fmt(t.step_in_episode)} of it); ` +
      `${t.count} traces kept; ${t.record.length} samples at ${fmt(t.sample_rate_hz / 1e9, 0)} GS/s; ` +
      `${fmt(t.clipped_samples)} AWG samples clipped`;
    const recordData = [x, t.record.map((v) => v * 1e3), pre.map((v) => (v === null ? null : v * 1e3)), win.map((v) => (v === null ? null : v * 1e3))];
    // The zoom: from just before the preamble to the end of the eighth node.
    const z0 = Math.max(0, t.preamble[0] - 40);
    const z1 = t.node_windows.length > 8 ? t.node_windows[7][1] + 20 : Math.min(t.record.length, z0 + 600);
    const zoomData = recordData.map((a) => a.slice(z0, z1));
    const idx = t.nodes.map((_, i) => i);
    const nodeData = [idx, t.nodes, t.u];
    if (st.charts.record) {
      st.charts.record.set(recordData);
      st.charts.zoom.set(zoomData);
      st.charts.nodes.set(nodeData);
      return;
    }
    const recordOpts = (height) => ({
      height,
      scales: { x: { time: false } },
      series: [{ label: "t, ns", value: (u, v) => fmt(v, 2) }, line("record", "#afb8c1", { width: 1 }), line("preamble", "#cf5f00", { width: 1.8 }), line("node windows", "#1f6feb", { width: 1.8 })],
      axes: [axis("time after trigger, ns"), axis("detector, mV")],
    });
    st.charts.record = new Chart(st.recordEl, recordOpts(280), recordData);
    st.charts.zoom = new Chart(st.zoomEl, recordOpts(240), zoomData);
    st.charts.nodes = new Chart(st.nodesEl, {
      height: 240,
      scales: { x: { time: false }, u: {} },
      series: [
        { label: "node" },
        { ...line("node state v_n", "#1f6feb", { width: 0.6 }), points: { show: true, size: 3, fill: "#1f6feb" } },
        line("drive u_n (click to show)", "#cf5f00", { width: 1, scale: "u", show: false }),
      ],
      axes: [axis("node n"), axis("v (fraction of peak)"), axis("u (model units)", { scale: "u", side: 1, grid: { show: false } })],
    }, nodeData);
  }

  return poller(async () => {
    const d = await getJSON(`/api/run?id=${encodeURIComponent(id)}&since=${st.n}`);
    if (d.reset) reset();
    if (!st.built) build(d);
    st.threshold = d.reward_threshold;
    append(d);
    redraw();
    showFacts(d);
    await trace(d.trace).catch((err) => console.error(err));
    return d.status === "running" ? POLL_RUN_MS : POLL_IDLE_MS;
  }, POLL_RUN_MS);
}

// -- a sweep ------------------------------------------------------------------------------------
function sweepPage(app, id) {
  const st = { chart: null, key: null };
  const head = el("div", {});
  const facts = el("div", { class: "facts" });
  const chartEl = el("div", { class: "chart", id: "chart-sweep" });
  const note = el("div", { class: "note" });
  const body = el("tbody", { id: "trials" });
  app.append(head, facts,
    el("div", { class: "card row" }, el("h2", { id: "sweep-title" }, "Best 100-episode average against the grid key"), chartEl, note),
    el("div", { class: "card" }, el("h2", {}, "Trials"), el("table", {},
      el("thead", {}, el("tr", {}, ...["trial", "status", "seed"].map((h) => el("th", {}, h)),
        ...["episodes", "best 100-ep avg", "solved at"].map((h) => el("th", { class: "num" }, h)), el("th", {}, "message"))),
      body)));

  function figure(d) {
    const f = d.figure;
    const curves = f.curves || [];
    const xsText = [];
    for (const c of curves) c.x_text.forEach((t, i) => { if (!xsText.includes(t)) xsText.push(t); });
    const numeric = curves.length > 0 && curves.every((c) => c.x_text.every((t) => t.trim() !== "" && !Number.isNaN(Number(t))));
    const xs = numeric ? [...new Set(curves.flatMap((c) => c.x))].sort((a, b) => a - b) : xsText.map((_, i) => i);
    // One empty x beyond each end, so the solved line spans the plot even for one point.
    const pad = xs.length > 1 ? (xs[xs.length - 1] - xs[0]) * 0.06 : 0.5;
    const xPadded = xs.length ? [xs[0] - pad, ...xs, xs[xs.length - 1] + pad] : [];
    const data = [xPadded];
    const series = [{ label: f.x || "x" }];
    const bands = [];
    curves.forEach((c, i) => {
      const at = (arr) => [null, ...xs.map((x, j) => {
        const k = numeric ? c.x.indexOf(x) : c.x_text.indexOf(xsText[j]);
        return k < 0 ? null : arr[k];
      }), null];
      const color = COLORS[i % COLORS.length];
      const name = f.curve ? `${f.curve} = ${c.value}` : "median over trials";
      data.push(at(c.median), at(c.max), at(c.min));
      series.push(
        { label: name, stroke: color, width: 2, points: { show: true, size: 7, fill: color } },
        { label: "max", stroke: color + "55", width: 1, points: { show: false }, dash: [2, 3] },
        { label: "min", stroke: color + "55", width: 1, points: { show: false }, dash: [2, 3] },
      );
      const hi = series.length - 2;
      bands.push({ series: [hi, hi + 1], fill: color + "22" });
    });
    const threshold = d.reward_threshold;
    if (threshold !== null && threshold !== undefined) {
      data.push(xPadded.map(() => threshold));
      series.push(line(`solved (${threshold})`, "#8c959f", { dash: [6, 4], width: 1 }));
    }
    const key = JSON.stringify([series.map((s) => s.label), numeric, xsText]);
    if (st.chart && st.key === key) st.chart.set(data);
    else {
      if (st.chart) st.chart.destroy();
      st.key = key;
      st.chart = makeSweepChart(data, series, bands, numeric, xs, xsText, f);
    }
    chartEl.dataset.points = String(curves.reduce((s, c) => s + c.x.length, 0));
  }

  function makeSweepChart(data, series, bands, numeric, xs, xsText, f) {
    return new Chart(chartEl, {
      height: 320,
      scales: { x: { time: false } },
      series, bands,
      axes: [
        axis(f.x || "grid key", numeric ? { splits: () => xs } : { splits: () => xs, values: (u, v) => v.map((i) => xsText[i] || "") }),
        axis(f.metric === "mean_return" ? "mean return (runs < 100 episodes)" : "best 100-episode average"),
      ],
    }, data);
  }

  return poller(async () => {
    const d = await getJSON(`/api/sweep?id=${encodeURIComponent(id)}`);
    document.getElementById("where").textContent = d.id;
    head.replaceChildren(el("h1", {}, d.name, " ", badge(d.status)), el("div", { class: "sub" }, d.id));
    const c = d.counts;
    facts.replaceChildren(
      fact("done", String(c.completed), "sweep-done"),
      fact("running", String(c.running), "sweep-running"),
      fact("failed", String(c.failed), "sweep-failed"),
      fact("interrupted", String(c.interrupted)),
      fact("pending", String(c.pending)),
      fact("task", fmt(d.env_id)),
      fact("backend", fmt(d.backend)),
      fact("episodes per trial", fmt(d.episodes)),
      fact("grid", Object.entries(d.grid).map(([k, v]) => `${k} = ${v.join(", ")}`).join("; ") || "\u2013"),
    );
    figure(d);
    const n = (d.figure.curves || []).reduce((s, cv) => Math.max(s, ...cv.n), 0);
    note.textContent = n ? `Markers: median over the completed trials of each point (up to ${n}); shaded: min to max.` : "No completed trial yet.";
    body.replaceChildren(...d.trials.map((t) => el("tr", { "data-status": t.status },
      el("td", {}, link("run", t.run, t.name)),
      el("td", {}, badge(t.status)),
      el("td", {}, fmt(t.seed)),
      el("td", { class: "num" }, `${fmt(t.episodes)}${t.episodes_target ? "/" + t.episodes_target : ""}`),
      el("td", { class: "num" }, fmt(t.best_ma100)),
      el("td", { class: "num" }, fmt(t.solved_at)),
      el("td", { class: "muted" }, t.message || ""),
    )));
    return POLL_SWEEP_MS;
  }, POLL_SWEEP_MS);
}

window.addEventListener("hashchange", route);
route();
