// magma report: the page's logic. Data files call MAGMA.overview(...),
// MAGMA.tasks(...) and MAGMA.task(...) (script tags, since Chromium refuses
// to fetch file:// URLs from a page); a task's file is loaded when its tree
// is opened.
// Charts are Vega-Lite specs rendered by the vendored vega-embed; the tree
// is plain SVG drawn here.
"use strict";
window.MAGMA = (function () {
  const S = { overview: null, tasks: null, cache: new Map(), waiting: new Map(), filtered: null, page: 0, zoom: 1, current: null };
  const PAGE_ROWS = 100;

  // ---- small helpers -------------------------------------------------
  const $ = (id) => document.getElementById(id);
  function el(tag, attrs, ...kids) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (v === null || v === undefined || v === false) continue;
      if (k === "text") e.textContent = v;
      else if (k === "class") e.className = v;
      else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
      else e.setAttribute(k, v);
    }
    for (const k of kids.flat(Infinity)) if (k !== null && k !== undefined) e.append(k instanceof Node ? k : String(k));
    return e;
  }
  const SVGNS = "http://www.w3.org/2000/svg";
  function sv(tag, attrs) {
    const e = document.createElementNS(SVGNS, tag);
    for (const [k, v] of Object.entries(attrs || {})) if (v !== null && v !== undefined) e.setAttribute(k, v);
    return e;
  }
  const pct = (x) => (x === null || x === undefined ? "-" : (100 * x).toFixed(1) + "%");
  const runName = (i) => (S.overview && S.overview.runs[i] ? S.overview.runs[i].run : String(i));
  function fail(message) {
    const box = $("error");
    box.hidden = false;
    box.textContent = message;
  }

  // ---- registration --------------------------------------------------
  function overview(d) { S.overview = d; }
  function tasks(d) { S.tasks = d; }
  function task(d) {
    const key = d.run + "/" + d.task;
    S.cache.set(key, d);
    const w = S.waiting.get(key);
    if (w) { S.waiting.delete(key); w.resolve(d); }
  }
  function loadTask(run, t) {
    const key = run + "/" + t;
    if (S.cache.has(key)) return Promise.resolve(S.cache.get(key));
    if (S.waiting.has(key)) return S.waiting.get(key).promise;
    let resolve, reject;
    const promise = new Promise((a, b) => { resolve = a; reject = b; });
    S.waiting.set(key, { promise, resolve, reject });
    const s = el("script", { src: "data/r" + run + "/t" + t + ".js" });
    s.onerror = () => { S.waiting.delete(key); reject(new Error("no data file for run " + runName(run) + " task " + t)); };
    document.head.append(s);
    return promise;
  }

  // ---- routing: #overview, #tasks, #task/RUN/TASK[/NODE] --------------
  function route() {
    const h = location.hash.replace(/^#/, "") || "overview";
    const parts = h.split("/");
    for (const v of ["overview", "tasks", "task"]) $("view-" + v).hidden = v !== parts[0];
    $("nav-overview").classList.toggle("active", parts[0] === "overview");
    $("nav-tasks").classList.toggle("active", parts[0] === "tasks" || parts[0] === "task");
    if (parts[0] === "overview" && !S.chartsDrawn) { S.chartsDrawn = true; renderCharts(S.overview); }
    if (parts[0] === "tasks") renderTaskList();
    if (parts[0] === "task") openTask(Number(parts[1]), Number(parts[2]), parts[3]);
  }

  function start() {
    window.addEventListener("error", (e) => fail("error: " + e.message));
    if (!S.overview || !S.tasks) { fail("data/overview.js or data/tasks.js did not load"); return; }
    $("lake-name").textContent = S.overview.lake ? "— " + S.overview.lake : "";
    renderOverview();
    setupFilters();
    window.addEventListener("hashchange", route);
    route();
  }

  // ---- overview -------------------------------------------------------
  function renderOverview() {
    const o = S.overview;
    const t = o.totals || { tasks: 0, nodes: 0 };
    $("summary").textContent = o.runs.length === 0
      ? "This lake has no runs yet: nothing to show. Collect one with `magma gen`."
      : o.runs.length + " run(s), " + t.tasks + " tasks, " + t.nodes + " nodes.";
    const runs = el("table", { class: "grid", id: "runs-table" },
      el("thead", {}, el("tr", {}, ["run", "collector", "policy", "coach", "seed", "plan", "B", "tasks"].map((h) => el("th", { text: h })))),
      el("tbody", {}, o.runs.map((r, i) => el("tr", { class: "link", onclick: () => { $("f-run").value = String(i); location.hash = "#tasks"; } },
        [r.run, r.collector, r.policy, r.coach, r.seed, r.plan || "-", r.branching ?? "-", r.tasks].map((v) => el("td", { text: v }))))));
    $("runs").replaceChildren(runs);
    if (o.table2) {
      const head = el("thead", {}, el("tr", {}, el("th", { text: "" }), o.table2.runs.map((c) => el("th", {}, c[0], el("br"), el("small", { text: c[1] }), el("br"), el("small", { text: c[2] })))));
      const body = el("tbody", {}, o.table2.rows.map(([label, cells]) => el("tr", {}, el("td", { text: label }), cells.map((c) => el("td", { text: c })))));
      $("table2").replaceChildren(el("table", { class: "grid", id: "table2-table" }, head, body));
    } else {
      $("table2").replaceChildren(el("p", { class: "note", text: "No runs." }));
    }
    // One table: a pair of columns (ours, the paper's) per run of the paper's plan.
    const labels = [];
    for (const p of o.paper) for (const [label] of p.rows) if (!labels.includes(label)) labels.push(label);
    const cellOf = (p, label, k) => { const r = p.rows.find((x) => x[0] === label); return r ? r[k] : "-"; };
    const paper = o.paper.length === 0 ? [] : [
      el("h3", { text: "Beside the paper's Table 2 (runs of the " + o.paper_plan + " plan)" }),
      el("p", { class: "note", text: "The paper's numbers (line " + o.paper[0].line + " of its text) are means over four generation runs; ours are one run each. 20B calls: the coach and the large stand-in policy; 4B: the small one." }),
      el("table", { class: "grid", id: "paper-table" },
        el("thead", {},
          el("tr", {}, el("th", { text: "" }), o.paper.map((p) => el("th", { colspan: 2, text: p.run + " (" + p.collector + ")" }))),
          el("tr", {}, el("th", { text: "" }), o.paper.map(() => [el("th", { text: "ours" }), el("th", { text: "paper" })]))),
        el("tbody", {}, labels.map((label) => el("tr", {}, el("td", { text: label }),
          o.paper.map((p) => [el("td", { text: cellOf(p, label, 1) }), el("td", { class: "paper", text: cellOf(p, label, 2) })]))))),
    ];
    $("paper").replaceChildren(...paper);
  }

  function chart(id, spec, emptyText) {
    const box = $(id);
    if (!spec) { box.replaceChildren(el("p", { class: "note", text: emptyText })); return; }
    spec.$schema = undefined;
    spec.config = Object.assign({ view: { stroke: null }, axis: { labelFontSize: 11 } }, spec.config || {});
    vegaEmbed(box, spec, { actions: false, renderer: "svg" }).catch((e) => fail("chart " + id + ": " + e.message));
  }

  function renderCharts(o) {
    const c = o.charts || {};
    const runOrder = o.runs.map((r) => r.run);
    const color = { field: "run", type: "nominal", scale: { domain: runOrder }, legend: { orient: "bottom", columns: 4 } };
    const has = (rows) => rows && rows.length > 0;
    const cov = (rows) => rows.map((r) => Object.assign({}, r, {
      reached_share: r.planned ? r.reached / r.planned : 0,
      completed_share: r.planned ? r.completed / r.planned : 0,
    }));
    chart("chart-coverage-scenario", has(c.coverage_scenario) && {
      data: { values: cov(c.coverage_scenario) }, width: "container", height: 220,
      mark: { type: "bar", tooltip: true },
      encoding: {
        x: { field: "scenario", type: "nominal", axis: { labelAngle: -30 }, title: null },
        xOffset: { field: "run", type: "nominal", scale: { domain: runOrder } },
        y: { field: "reached_share", type: "quantitative", title: "coverage", axis: { format: "%" }, scale: { domain: [0, 1] } },
        color,
        tooltip: [{ field: "run" }, { field: "scenario" }, { field: "planned" }, { field: "reached" }, { field: "completed" }, { field: "reached_share", format: ".1%", title: "coverage" }],
      },
    }, "No planned stages.");
    const stageRows = has(c.coverage_stage) ? cov(c.coverage_stage).map((r) => Object.assign(r, { stage_number: r.stage + 1 })) : [];
    chart("chart-coverage-stage", stageRows.length > 0 && {
      data: { values: stageRows }, width: "container", height: 220,
      transform: [{ fold: ["reached_share", "completed_share"], as: ["measure", "share"] }],
      mark: { type: "line", point: true, tooltip: true },
      encoding: {
        x: { field: "stage_number", type: "ordinal", title: "stage" },
        y: { field: "share", type: "quantitative", axis: { format: "%" }, scale: { domain: [0, 1] }, title: "share of planned" },
        color,
        strokeDash: { field: "measure", type: "nominal", title: null, legend: { orient: "bottom" } },
        tooltip: [{ field: "run" }, { field: "stage_number", title: "stage" }, { field: "planned" }, { field: "reached" }, { field: "completed" }],
      },
    }, "No planned stages.");
    const stops = has(c.stops) ? c.stops.map((r) => Object.assign({}, r, {
      where: r.stop === null ? "all completed" : "stage " + (r.stop + 1),
      order: r.stop === null ? 1e9 : r.stop,
    })) : [];
    chart("chart-stops", stops.length > 0 && {
      data: { values: stops }, width: "container", height: 220,
      mark: { type: "bar", tooltip: true },
      encoding: {
        x: { field: "where", type: "ordinal", sort: { field: "order", op: "min" }, title: null, axis: { labelAngle: 0 } },
        xOffset: { field: "run", type: "nominal", scale: { domain: runOrder } },
        y: { field: "tasks", type: "quantitative", title: "tasks" },
        color,
      },
    }, "No tasks.");
    chart("chart-failures", has(c.failures) && {
      data: { values: c.failures }, width: "container", height: Math.max(120, 28 * runOrder.length),
      mark: { type: "bar", tooltip: true },
      encoding: {
        y: { field: "run", type: "nominal", sort: runOrder, title: null },
        x: { field: "rollouts", type: "quantitative", stack: "normalize", axis: { format: "%" }, title: "share of failed stage rollouts" },
        color: { field: "failure_class", type: "nominal", title: "failure class", legend: { orient: "bottom", columns: 3 } },
        tooltip: [{ field: "run" }, { field: "failure_class" }, { field: "rollouts" }],
      },
    }, "No failed rollouts.");
    chart("chart-depth", has(c.depth) && {
      data: { values: c.depth }, width: "container", height: 220,
      mark: { type: "line", point: true, tooltip: true },
      encoding: {
        x: { field: "step", type: "quantitative", title: "step within the stage", axis: { tickMinStep: 1 } },
        y: { field: "succ_mean", type: "quantitative", title: "mean subtree success", scale: { domain: [0, 1] } },
        color,
        tooltip: [{ field: "run" }, { field: "step" }, { field: "actions" }, { field: "actions_succeeding" }, { field: "succ_mean", format: ".3f" }],
      },
    }, "No evaluated actions.");
    const served = has(c.served) ? c.served.map((r) => Object.assign({}, r, { who: r.run + " · " + r.role + " (" + r.model + ")" })) : [];
    chart("chart-served", served.length > 0 && {
      data: { values: served },
      hconcat: [
        {
          width: 240, height: { step: 20 },
          layer: [
            { mark: { type: "rule" }, encoding: { x: { field: "latency_ms_p50", type: "quantitative", title: "latency ms (bar p50, rule to p90)" }, x2: { field: "latency_ms_p90" } } },
            { mark: { type: "bar", tooltip: true }, encoding: { x: { field: "latency_ms_p50", type: "quantitative" } } },
          ],
          encoding: { y: { field: "who", type: "nominal", title: null }, color },
        },
        {
          width: 200, height: { step: 20 },
          transform: [{ fold: ["prompt_tokens", "completion_tokens"], as: ["kind", "tokens"] }],
          mark: { type: "bar", tooltip: true },
          encoding: {
            y: { field: "who", type: "nominal", title: null, axis: null },
            x: { field: "tokens", type: "quantitative", stack: true, title: "tokens (prompt + completion)" },
            color: { field: "kind", type: "nominal", title: null, legend: { orient: "bottom" } },
          },
        },
      ],
      resolve: { scale: { color: "independent" } },
    }, "No served model calls: the stand-in models report no latency or tokens.");
  }

  // ---- task list ------------------------------------------------------
  function column(name) { return (S.tasks.columns && S.tasks.columns[name]) || []; }
  function setupFilters() {
    const runs = S.tasks.runs || [];
    $("f-run").replaceChildren(el("option", { value: "", text: "all" }),
      runs.map((r, i) => el("option", { value: String(i), text: r + (S.overview.runs[i] ? " (" + S.overview.runs[i].collector + ")" : "") })));
    const scenarios = [...new Set(column("scenario"))].sort();
    $("f-scenario").replaceChildren(el("option", { value: "", text: "all" }), scenarios.map((s) => el("option", { value: s, text: s })));
    for (const id of ["f-run", "f-scenario", "f-succeeded", "f-interventions"]) $(id).addEventListener("change", () => { S.page = 0; renderTaskList(); });
    $("f-search").addEventListener("input", () => { S.page = 0; renderTaskList(); });
    $("page-prev").addEventListener("click", () => { S.page = Math.max(0, S.page - 1); renderTaskList(); });
    $("page-next").addEventListener("click", () => { S.page += 1; renderTaskList(); });
  }

  function renderTaskList() {
    const c = S.tasks.columns || {};
    const n = (c.task || []).length;
    const fr = $("f-run").value, fs = $("f-scenario").value, fok = $("f-succeeded").value, fi = $("f-interventions").value;
    const q = $("f-search").value.trim().toLowerCase();
    const rows = [];
    for (let i = 0; i < n; i++) {
      if (fr !== "" && c.run[i] !== Number(fr)) continue;
      if (fs !== "" && c.scenario[i] !== fs) continue;
      const ok = c.completed[i] === c.stages[i];
      if (fok === "yes" && !ok) continue;
      if (fok === "no" && ok) continue;
      if (fi === "yes" && !(c.interventions[i] > 0)) continue;
      if (fi === "no" && c.interventions[i] > 0) continue;
      if (q && !(String(c.task[i]) === q || String(c.block[i]).toLowerCase().includes(q) || String(c.seed[i]) === q)) continue;
      rows.push(i);
    }
    const pages = Math.max(1, Math.ceil(rows.length / PAGE_ROWS));
    S.page = Math.min(S.page, pages - 1);
    const from = S.page * PAGE_ROWS, to = Math.min(rows.length, from + PAGE_ROWS);
    $("page-info").textContent = rows.length === 0 ? "no task matches" : "tasks " + (from + 1) + "–" + to + " of " + rows.length + " (page " + (S.page + 1) + " of " + pages + ")";
    const heads = ["run", "task", "scenario", "block", "seed", "stages completed / reached / planned", "nodes", "interventions", "positives (labels)"];
    $("task-table").tHead.replaceChildren(el("tr", {}, heads.map((h) => el("th", { text: h }))));
    $("task-table").tBodies[0].replaceChildren(...rows.slice(from, to).map((i) => el("tr", {
      class: "link", "data-run": c.run[i], "data-task": c.task[i],
      onclick: () => { location.hash = "#task/" + c.run[i] + "/" + c.task[i]; },
    }, [runName(c.run[i]), c.task[i], c.scenario[i], c.block[i], c.seed[i],
      c.completed[i] + " / " + c.reached[i] + " / " + c.stages[i], c.nodes[i], c.interventions[i],
      c.positives[i] + (c.labels[i] ? " (" + c.labels[i] + ")" : "")].map((v) => el("td", { text: v })))));
  }

  // ---- one task ---------------------------------------------------------
  function openTask(run, t, nodeId) {
    const key = run + "/" + t;
    if (S.current && S.current.key === key) { if (nodeId) selectNode(nodeId); return; }
    $("task-head").replaceChildren(el("p", { class: "note", text: "loading task " + t + " of run " + runName(run) + " ..." }));
    $("tree-box").replaceChildren();
    $("node-panel").replaceChildren(el("p", { class: "note", text: "Click a node." }));
    loadTask(run, t).then((d) => {
      S.current = prepare(d, key);
      renderTask(S.current);
      if (nodeId) selectNode(nodeId);
    }).catch((e) => fail(e.message));
  }

  // Indexes a task's nodes: children, the stage starts, interventions by leaf.
  function prepare(d, key) {
    const byId = new Map();
    d.nodes.forEach((n, i) => { n.index = i; n.children = []; byId.set(n.id, n); });
    for (const n of d.nodes) if (n.parent !== null) d.nodes[n.parent].children.push(n);
    const stageStart = new Map();
    for (const s of d.stage_list) stageStart.set(s.node + "/" + s.stage, s);
    const byLeaf = new Map();
    for (const i of d.interventions) { if (!byLeaf.has(i.leaf)) byLeaf.set(i.leaf, []); byLeaf.get(i.leaf).push(i); }
    const labelsAt = new Map();
    for (const l of d.labels) { if (!labelsAt.has(l.node)) labelsAt.set(l.node, []); labelsAt.get(l.node).push(l); }
    const calls = new Map(d.calls.map((c) => [c.id, c]));
    return { key, d, byId, stageStart, byLeaf, labelsAt, calls };
  }

  function renderTask(T) {
    const d = T.d;
    const info = S.overview.runs[d.run] || {};
    const done = d.stage_list.length;
    $("task-head").replaceChildren(
      el("h2", { text: "Task " + d.task + " of run " + runName(d.run) + " (" + (info.collector || "?") + ")" }),
      el("p", {}, el("a", { href: "#tasks", text: "← task list" }), " · scenario " + d.scenario + " · block " + d.block + " · seed " + d.seed +
        " · " + d.nodes.length + " nodes · " + d.stages + " stages planned, " + done + " started · " + d.interventions.length + " interventions" +
        (d.replay_mismatches ? " · REPLAY MISMATCHES: " + d.replay_mismatches : "")));
    const rows = d.stage_list.map((s) => {
      const perts = Array.isArray(s.perturbations) ? s.perturbations : [];
      return el("tr", {}, el("td", { text: "stage " + (s.stage + 1) }), el("td", { class: "instruction", text: s.instruction }),
        el("td", { text: s.steps_min + " / " + s.steps_budget }),
        el("td", { class: "instruction", text: perts.length ? perts.map((p) => JSON.stringify(p)).join("; ") : "none" }));
    });
    $("task-stages").replaceChildren(el("table", { class: "grid" },
      el("thead", {}, el("tr", {}, ["stage", "instruction the policy read", "steps min / budget", "perturbations"].map((h) => el("th", { text: h })))),
      el("tbody", {}, rows)));
    renderLegend();
    drawTree(T);
  }

  function succColor(s) {
    if (s === null || s === undefined) return "#c7ccd1";
    // red (0) -> amber (0.5) -> green (1)
    const stops = [[215, 48, 39], [254, 200, 80], [26, 152, 80]];
    const x = Math.max(0, Math.min(1, s)) * 2, i = Math.min(1, Math.floor(x)), f = x - i;
    const c = stops[i].map((v, k) => Math.round(v + f * (stops[i + 1][k] - v)));
    return "rgb(" + c.join(",") + ")";
  }

  const R = 6;
  function shape(origin, fill) {
    switch (origin) {
      case "coach_correction": return sv("rect", { class: "shape", x: -R, y: -R, width: 2 * R, height: 2 * R, fill });
      case "coach_recovery": return sv("polygon", { class: "shape", points: `0,${-R - 2} ${R + 2},0 0,${R + 2} ${-R - 2},0`, fill });
      case "replacement": return sv("polygon", { class: "shape", points: `0,${-R - 1} ${R + 1},${R} ${-R - 1},${R}`, fill });
      case "repair": return sv("polygon", { class: "shape", points: `0,${R + 1} ${R + 1},${-R} ${-R - 1},${-R}`, fill });
      default: return sv("circle", { class: "shape", r: origin === "root" ? R + 1 : R, fill });
    }
  }

  function renderLegend() {
    const item = (svgKids, text) => {
      const s = sv("svg", { width: 22, height: 18, class: "tree swatch" });
      const g = sv("g", { transform: "translate(11,9)" });
      for (const k of svgKids) g.append(k);
      s.append(g);
      return el("span", {}, s, " " + text);
    };
    const nodeOf = (origin, fill) => { const g = sv("g", { class: "node " + origin }); g.append(shape(origin, fill)); return g; };
    const line = (cls) => sv("path", { class: "edge " + cls, d: "M-10,0 L10,0" });
    $("legend").replaceChildren(
      item([nodeOf("policy_sample", succColor(0))], "succ 0"), item([nodeOf("policy_sample", succColor(0.5))], "0.5"),
      item([nodeOf("policy_sample", succColor(1))], "1 (subtree success of the edge in)"), item([nodeOf("policy_sample", succColor(null))], "no rollout"),
      item([nodeOf("coach_correction", "#fff")], "coach correction"), item([nodeOf("coach_recovery", "#fff")], "coach recovery"),
      item([nodeOf("retry", "#fff")], "retry"), item([nodeOf("replacement", "#fff")], "replacement"), item([nodeOf("repair", "#fff")], "repair"),
      item([line("validated")], "selected (validated)"), item([line("label")], "label (unvalidated)"),
      el("span", { text: "S2: stage start · ⚡n: perturbations · ✓/✗: stage closed ok/failed · C: coach diagnosed here" }));
  }

  function drawTree(T) {
    const d = T.d;
    const roots = d.nodes.filter((n) => n.parent === null);
    // A tidy layout: leaves left to right in id order, a parent centred
    // over its children, depth downwards.
    const DX = 20, DY = 38, PAD = 30;
    let next = 0;
    const ghosts = [];
    function place(n) {
      n.children.sort((a, b) => (a.id.length - b.id.length) || (a.id < b.id ? -1 : 1));
      const labels = T.labelsAt.get(n.id) || [];
      for (const c of n.children) place(c);
      const xs = n.children.map((c) => c.x);
      for (const l of labels) { const g = { label: l, parent: n, x: next++ * DX }; ghosts.push(g); xs.push(g.x); }
      n.x = xs.length ? (Math.min(...xs) + Math.max(...xs)) / 2 : next++ * DX;
    }
    // Iterative for deep trees would be kinder, but depth is bounded by the
    // plan's step caps (tens of steps), far below the JS stack.
    for (const r of roots) place(r);
    const maxDepth = Math.max(0, ...d.nodes.map((n) => n.depth));
    const width = Math.max(1, next) * DX + 2 * PAD + 80, height = (maxDepth + 1) * DY + 2 * PAD;
    const svg = sv("svg", { class: "tree", id: "tree", viewBox: `${-PAD} ${-PAD} ${width} ${height}`, width, height });
    svg.dataset.width = width; svg.dataset.height = height;
    const edges = sv("g", {}), nodesG = sv("g", {});
    const y = (n) => n.depth * DY;
    for (const n of d.nodes) {
      if (n.parent === null) continue;
      const p = d.nodes[n.parent];
      const cls = "edge" + (n.stage % 2 ? " stage-odd" : "") + (n.selected === "validated" ? " validated" : n.selected === "label" ? " label" : "");
      edges.append(sv("path", { class: cls, d: `M${p.x},${y(p)} V${y(p) + DY / 2} H${n.x} V${y(n)}` }));
    }
    for (const g of ghosts) {
      const p = g.parent;
      edges.append(sv("path", { class: "edge label", d: `M${p.x},${y(p)} V${y(p) + DY / 2} H${g.x} V${y(p) + DY}` }));
      const gg = sv("g", { class: "ghost", transform: `translate(${g.x},${y(p) + DY})` });
      gg.append(shape(g.label.origin === "coach_recovery" ? "coach_recovery" : "coach_correction", "#fff"));
      const tip = sv("title", {}); tip.textContent = "label (never executed): " + g.label.origin + ": " + g.label.action;
      gg.append(tip);
      nodesG.append(gg);
    }
    for (const n of d.nodes) {
      const g = sv("g", { class: "node " + n.origin, "data-id": n.id, transform: `translate(${n.x},${y(n)})` });
      g.append(shape(n.origin, n.parent === null ? "#445" : succColor(n.succ)));
      const tip = sv("title", {});
      tip.textContent = "node " + n.id + " · " + n.origin + " · stage " + (n.stage + 1) + " · depth " + n.depth +
        (n.edge ? "\n" + n.edge.action : "") + "\nsucc " + (n.succ === null ? "-" : n.succ.toFixed(2)) + (n.rollouts !== null ? " over " + n.rollouts + " rollouts" : "");
      g.append(tip);
      const st = T.stageStart.get(n.id + "/" + n.stage);
      if (st) {
        const tag = sv("text", { class: "stage-tag", x: R + 3, y: -R - 1 }); tag.textContent = "S" + (st.stage + 1); g.append(tag);
        const k = Array.isArray(st.perturbations) ? st.perturbations.length : 0;
        if (k) { const p = sv("text", { class: "pert", x: R + 3, y: R + 8 }); p.textContent = "⚡" + k; g.append(p); }
      }
      if (n.leaf) {
        const m = sv("text", { class: n.leaf[0] ? "leaf-ok" : "leaf-fail", x: -4, y: R + 12 }); m.textContent = n.leaf[0] ? "✓" : "✗"; g.append(m);
      }
      if (T.byLeaf.has(n.id)) { const c = sv("text", { class: "coach-tag", x: -R - 9, y: -R }); c.textContent = "C"; g.append(c); }
      g.addEventListener("click", () => { location.hash = "#task/" + d.run + "/" + d.task + "/" + n.id; });
      nodesG.append(g);
    }
    svg.append(edges, nodesG);
    $("tree-box").replaceChildren(svg);
    S.zoom = 1;
    $("zoom-in").onclick = () => zoom(S.zoom * 1.3);
    $("zoom-out").onclick = () => zoom(S.zoom / 1.3);
    $("zoom-fit").onclick = () => zoom(Math.min(1, $("tree-box").clientWidth / width));
  }

  function zoom(z) {
    const svg = $("tree");
    if (!svg) return;
    S.zoom = Math.max(0.05, Math.min(4, z));
    svg.setAttribute("width", svg.dataset.width * S.zoom);
    svg.setAttribute("height", svg.dataset.height * S.zoom);
  }

  // The chat at a node: the messages logged along its root path, by
  // position (a conversation is a root path).
  function chatAt(T, n) {
    const msgs = [];
    for (let m = n; m; m = m.parent === null ? null : T.d.nodes[m.parent]) for (const x of m.messages) msgs.push([x, m === n]);
    return msgs.sort((a, b) => a[0].position - b[0].position);
  }

  // The text `magma replay state` prints: the node's head, the history
  // lines of its root path, and the nearest privileged tail.
  function replayedText(T, n) {
    if (!n.state) return null;
    const lines = [];
    let tail = null;
    for (let m = n; m; m = m.parent === null ? null : T.d.nodes[m.parent]) {
      lines.push(m.state ? m.state[1] : "");
      if (tail === null && m.state && m.state[2] !== null) tail = m.state[2];
    }
    return n.state[0] + lines.reverse().join("") + (tail || "");
  }

  function dl(pairs) {
    return el("dl", {}, pairs.filter((p) => p[1] !== null && p[1] !== undefined && p[1] !== "").map(([k, v]) => [el("dt", { text: k }), el("dd", {}, v instanceof Node ? v : String(v))]));
  }

  function selectNode(id) {
    const T = S.current;
    const n = T && T.byId.get(id);
    if (!n) { fail("task has no node " + id); return; }
    for (const g of document.querySelectorAll("svg.tree .node.current")) g.classList.remove("current");
    const g = document.querySelector(`svg.tree .node[data-id="${id}"]`);
    if (g) { g.classList.add("current"); }
    const d = T.d, e = n.edge;
    const kids = [];
    kids.push(el("h3", { text: "Node " + id }));
    kids.push(dl([["origin", n.origin], ["stage", n.stage + 1], ["depth", n.depth], ["state hash", el("code", { text: n.hash })],
      ["replay", n.state ? (n.state[0].includes("(matches the log)") ? "the replayed hash matches the log" : "REPLAYED HASH DIFFERS") : "not replayed"],
      ["see also", el("code", { text: "magma replay state --lake " + (S.overview.lake || "LAKE") + " --run " + runName(d.run) + " --node " + id })]]));
    if (e) {
      const fb = e.feedback;
      kids.push(el("h3", { text: "The step into this node" }));
      kids.push(dl([
        ["action", el("code", { text: e.action })],
        ["raw output", e.raw && e.raw !== e.action ? el("pre", { text: e.raw }) : null],
        ["feedback", fb ? fb.status + " · " + fb.code + (fb.text ? " · " + fb.text : "") : "none"],
        ["valid", e.valid ? "yes" : "no"],
        ["failure class", e.failure_class || "none"],
        ["stage", e.closed ? "closed, " + (e.stage_success ? "succeeded" : "failed" + (e.stage_failure ? " (" + e.stage_failure + ")" : "")) : "open"],
        ["subtree success", n.succ === null ? "no rollout passed" : n.succ.toFixed(3) + " (" + n.successes + " / " + n.rollouts + " rollouts)"],
        ["selected", n.selected ? (n.selected === "validated" ? "yes: the best action of its state (an SFT example)" : "as a label (unvalidated)") : "no"],
      ]));
      const call = e.call && T.calls.get(e.call);
      if (call) {
        kids.push(el("h3", { text: "The model call that chose it" }));
        kids.push(dl([["call", call.id], ["role", call.role], ["model", call.model], ["chat sent", call.messages + " messages"],
          ["latency", call.latency_ms ? call.latency_ms.toFixed(1) + " ms" : null],
          ["tokens", call.prompt_tokens !== null || call.completion_tokens !== null ? (call.prompt_tokens ?? "-") + " prompt, " + (call.completion_tokens ?? "-") + " completion" : null],
          ["parse error", call.parse_error], ["response", call.response ? el("pre", { text: call.response }) : "the raw output above"]]));
      }
    }
    for (const i of T.byLeaf.get(id) || []) {
      kids.push(el("h3", { text: "Coach intervention " + i.id + " (this leaf failed)" }));
      kids.push(dl([["failure class", i.failure_class || "-"], ["diagnosed step", i.diagnosed_step], ["diagnosis", i.diagnosis],
        ["candidates", el("div", {}, i.candidates.map((c) => el("div", {}, c.kind + " at " + c.node + ": ", el("code", { text: c.action }),
          c.child ? el("a", { href: "#task/" + d.run + "/" + d.task + "/" + c.child, text: " → " + c.child }) : " (not executed)")))]]));
    }
    for (const l of T.labelsAt.get(id) || []) {
      kids.push(el("h3", { text: "Label at this state (never executed)" }));
      kids.push(dl([["origin", l.origin], ["action", el("code", { text: l.action })], ["intervention", l.intervention]]));
    }
    if (n.children.length) {
      kids.push(el("h3", { text: "Branches from here (" + n.children.length + ")" }));
      kids.push(el("table", { class: "grid" }, el("tbody", {}, n.children.map((c) => el("tr", { class: "link", onclick: () => { location.hash = "#task/" + d.run + "/" + d.task + "/" + c.id; } },
        el("td", {}, el("code", { text: c.edge ? c.edge.action : "" })), el("td", { text: c.origin }),
        el("td", { text: c.succ === null ? "-" : c.succ.toFixed(2) }), el("td", { text: c.selected || "" }))))));
    }
    const chat = chatAt(T, n);
    kids.push(el("h3", { text: "The chat the policy was given here (" + chat.length + " messages; the step's own in yellow)" }));
    kids.push(el("div", { id: "chat" }, chat.map(([x, own]) => {
      const m = x.message;
      const calls = (m.tool_calls || []).map((c) => c.function.name + "(" + c.function.arguments + ")").join(", ");
      return el("div", { class: "msg " + m.role + (own ? " new" : "") },
        el("div", { class: "role", text: x.position + " · " + m.role + (m.tool_call_id ? " · " + m.tool_call_id : "") }),
        m.content ? el("div", { class: "content", text: m.content }) : null,
        calls ? el("div", { class: "calls", text: "→ " + calls }) : null);
    })));
    const text = replayedText(T, n);
    kids.push(el("h3", { text: "The replayed state (as `magma replay state` prints it)" }));
    kids.push(el("pre", { id: "replayed-state", text: text === null ? "not replayed" : text }));
    $("node-panel").replaceChildren(...kids);
    $("node-panel").scrollTop = 0;
  }

  return { overview, tasks, task, start };
})();
