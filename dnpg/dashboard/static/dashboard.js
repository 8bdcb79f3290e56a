// dnpg dashboard: one EventSource (snapshot, then updates), uPlot charts, a cytoscape graph, control buttons.
"use strict";
const TOKEN = document.querySelector('meta[name="dnpg-token"]').content;
const Q = "?token=" + encodeURIComponent(TOKEN);
const $ = (id) => document.getElementById(id);
const COLORS = { live: "#10b981", isolated: "#f97316", frozen: "#3b82f6", dead: "#ef4444", joining: "#eab308", unknown: "#9ca3af" };
const PALETTE = ["#2563eb", "#dc2626", "#059669", "#d97706", "#7c3aed", "#db2777", "#0891b2", "#65a30d", "#4b5563", "#9333ea"];
const fmt = (x, d = 5) => (x === null || x === undefined) ? "-" : Number(x).toFixed(d);

let S = null;           // the last state from the server
let rows = [];          // every metrics row so far
let charts = {};
let cy = null;
let phaseShown = null;  // null: follow the round's first phase

// ---- charts -----------------------------------------------------------------------------------------
function chart(id, series, opts = {}) {
  const el = $(id);
  const o = {
    width: Math.max(el.clientWidth, 300), height: 190, legend: { live: false },
    scales: { x: { time: false }, y: opts.log ? { distr: 3 } : {} },
    axes: [{ label: "round" }, { size: 64, values: opts.log ? (u, v) => v.map(x => x === null ? "" : x.toExponential(0)) : undefined }],
    series: [{ label: "round" }, ...series],
  };
  return new uPlot(o, [[], ...series.map(() => [])], el);
}

function makeCharts(n) {
  for (const c of Object.values(charts)) c.destroy();
  charts = {
    J: chart("chart-J", [{ label: "J", stroke: "#2563eb", width: 2, spanGaps: true }, { label: "J*", stroke: "#111827", dash: [6, 4] },
      { label: "J - MC 95%", stroke: "#93c5fd", spanGaps: true }, { label: "J + MC 95%", stroke: "#93c5fd", spanGaps: true }]),
    cons: chart("chart-cons", [{ label: "consensus error", stroke: "#7c3aed" }], { log: true }),
    td: chart("chart-td", [{ label: "TD error", stroke: "#059669" }], { log: true }),
    grad: chart("chart-grad", [{ label: "grad norm", stroke: "#d97706", spanGaps: true }], { log: true }),
    fp: chart("chart-fp", Array.from({ length: n }, (_, i) => ({ label: "agent " + (i + 1), stroke: PALETTE[i % PALETTE.length] }))),
  };
}

const pos = (x) => (x === null || x === undefined || !(x > 0)) ? null : x;  // log scales: no zeros

function drawCharts() {
  if (!S) return;
  const k = rows.map(r => r.round);
  const Jstar = S.status.J_star ?? (S.summary ? S.summary.J_star : null);
  const hw = rows.map(r => (r.J_half_width && r.J !== null) ? r.J_half_width : null);
  charts.J.setData([k, rows.map(r => r.J), rows.map(() => Jstar),
    rows.map((r, i) => hw[i] === null ? null : r.J - hw[i]), rows.map((r, i) => hw[i] === null ? null : r.J + hw[i])]);
  charts.cons.setData([k, rows.map(r => pos(r.consensus_error))]);
  charts.td.setData([k, rows.map(r => pos(r.td_error))]);
  charts.grad.setData([k, rows.map(r => pos(r.grad_norm))]);
  charts.fp.setData([k, ...Array.from({ length: S.n }, (_, i) => rows.map(r => r.forward_prob ? r.forward_prob[i] : null))]);
}

// ---- the graph -----------------------------------------------------------------------------------------
function drawGraph() {
  const g = S.graph, n = S.n;
  $("graph-round").textContent = g.round; $("period").textContent = g.period; $("phase0").textContent = g.phase0;
  $("tc").textContent = g.T_c;
  const ph = $("phases");
  if (ph.childElementCount !== g.period) {
    ph.innerHTML = "";
    for (let p = 0; p < g.period; p++) {
      const b = document.createElement("button");
      b.textContent = "phase " + p; b.id = "phase-" + p;
      b.onclick = () => { phaseShown = (phaseShown === p) ? null : p; drawGraph(); };
      ph.appendChild(b);
    }
  }
  const p = phaseShown === null ? g.phase0 : phaseShown;
  for (let q = 0; q < g.period; q++) $("phase-" + q).className = q === p ? "on" : "";
  const phase = g.phases[p];
  const els = [];
  for (let i = 1; i <= n; i++) {
    const a = S.agents[i - 1];
    const ang = 2 * Math.PI * (i - 1) / n - Math.PI / 2;
    els.push({ group: "nodes", data: { id: "a" + i, label: i + "\n" + phase.self[i - 1].toFixed(2), color: COLORS[a.state] || "#999" },
      position: { x: 120 * Math.cos(ang), y: 120 * Math.sin(ang) } });
  }
  const have = new Set(phase.edges.map(([i, j]) => i + "-" + j));
  for (const [i, j, w] of phase.edges) els.push({ group: "edges", data: { id: "e" + i + "-" + j, source: "a" + i, target: "a" + j, label: w.toFixed(3), cut: 0 } });
  for (const [i, j] of phase.schedule_edges)  // an edge of the schedule that carries no weight now (isolated or dead end)
    if (!have.has(i + "-" + j)) els.push({ group: "edges", data: { id: "e" + i + "-" + j, source: "a" + i, target: "a" + j, label: "0", cut: 1 } });
  if (!cy) {
    cy = cytoscape({ container: $("graph"), elements: els, layout: { name: "preset" }, userZoomingEnabled: false,
      style: [
        { selector: "node", style: { "background-color": "data(color)", label: "data(label)", "text-wrap": "wrap", "text-valign": "center",
          "text-halign": "center", color: "#111827", "font-size": 13, width: 50, height: 50, "border-width": 1, "border-color": "#374151" } },
        { selector: "edge", style: { width: 3, "line-color": "#6b7280", label: "data(label)", "font-size": 12, "text-background-color": "#fff",
          "text-background-opacity": 1, "curve-style": "bezier" } },
        { selector: "edge[cut = 1]", style: { "line-style": "dashed", "line-color": "#d1d5db", width: 1, color: "#9ca3af" } },
      ] });
  } else {
    cy.json({ elements: els });
  }
  cy.fit(undefined, 30);
}

// ---- tables ----------------------------------------------------------------------------------------------
function drawAgents() {
  const tb = $("agents").tBodies[0];
  const last = rows.length ? rows[rows.length - 1] : null;
  if (tb.rows.length !== S.n) {
    tb.innerHTML = "";
    for (let i = 1; i <= S.n; i++) {
      const tr = tb.insertRow();
      tr.id = "agent-" + i;
      tr.innerHTML = `<td><input type="checkbox" id="sel-${i}"></td><td>${i}</td><td class="state" id="state-${i}"></td>` +
        `<td class="num" id="pid-${i}"></td><td class="num" id="fp-${i}"></td><td class="num" id="rej-${i}"></td>` +
        `<td><button id="kill-${i}" class="danger">kill</button> <button id="restart-${i}">restart</button></td>`;
      $("kill-" + i).onclick = () => send({ action: "kill", who: String(i) });
      $("restart-" + i).onclick = () => send({ action: "restart", who: String(i) });
    }
  }
  for (const a of S.agents) {
    const el = $("state-" + a.id);
    el.textContent = a.state; el.className = "state " + a.state;
    $("pid-" + a.id).textContent = a.pid ?? "-";
    $("fp-" + a.id).textContent = last && last.forward_prob ? fmt(last.forward_prob[a.id - 1], 3) : "-";
    const rej = S.rejected_by_agent[String(a.id)] || {};
    $("rej-" + a.id).textContent = Object.values(rej).reduce((x, y) => x + y, 0);
    $("kill-" + a.id).disabled = !S.controls || a.state === "dead";
    $("restart-" + a.id).disabled = !S.controls || a.state !== "dead";
  }
  for (const id of ["isolate", "heal", "stop"]) $(id).disabled = !S.controls;
  const sc = $("service-controls");
  if (!sc.childElementCount) {
    for (const who of ["router", "coordinator", "envserver"]) {
      const span = document.createElement("span");
      span.innerHTML = `${who} <button id="kill-${who}" class="danger">kill</button> <button id="restart-${who}">restart</button> &nbsp; `;
      sc.appendChild(span);
      span.querySelector("#kill-" + who).onclick = () => send({ action: "kill", who });
      span.querySelector("#restart-" + who).onclick = () => send({ action: "restart", who });
    }
  }
  for (const who of ["router", "coordinator", "envserver"]) {
    const up = S.services[who] === "up";
    $("kill-" + who).disabled = !S.controls || !up; $("restart-" + who).disabled = !S.controls || up;
  }
}

function drawRejected() {
  const t = $("rejected"), by = S.rejected_by_agent;
  const reasons = [...new Set(Object.values(by).flatMap(r => Object.keys(r)))].sort();
  t.tHead.innerHTML = "<tr><th>agent</th>" + (reasons.length ? reasons.map(r => `<th>${r}</th>`).join("") : "<th>rejected</th>") + "</tr>";
  const tb = t.tBodies[0]; tb.innerHTML = "";
  for (let i = 1; i <= S.n; i++) {
    const r = by[String(i)] || {};
    const tr = tb.insertRow();
    tr.innerHTML = `<td>${i}</td>` + (reasons.length ? reasons.map(x => `<td class="num">${r[x] || 0}</td>`).join("") : "<td class='num'>0</td>");
  }
}

function drawTimeline() {
  const tb = $("timeline").tBodies[0]; tb.innerHTML = "";
  const ev = S.timeline;
  if (!ev.length) { tb.insertRow().innerHTML = "<td colspan=5>no faults recorded</td>"; return; }
  for (const e of ev.slice().reverse()) {
    const tr = tb.insertRow();
    for (const x of [e.round, e.event, e.who, e.detail, e.source]) { const td = tr.insertCell(); td.textContent = x ?? ""; }
  }
}

function drawHeader() {
  const st = S.status;
  $("scenario").textContent = S.scenario; $("run").textContent = S.run;
  const last = rows.length ? rows[rows.length - 1] : null;
  $("round").textContent = S.finished && last ? last.round : (st.round ?? (last ? last.round : "-"));
  $("rounds").textContent = st.rounds ?? (S.summary ? S.summary.rounds : "-");
  $("live-count").textContent = S.live_count; $("n-agents").textContent = S.n;
  const ev = S.last_eval, star = st.J_star ?? (S.summary ? S.summary.J_star : null);
  // a Monte Carlo J (no J*: a PettingZoo env, a world too large to enumerate) is shown with its 95% interval
  $("last-j").textContent = ev && ev.half_width > 0 ? `${fmt(ev.J, 4)} \u00b1 ${fmt(ev.half_width, 4)} (round ${ev.round}, MC 95%)`
    : fmt(st.last_J ?? (last ? last.J : null), 6);
  $("j-star").textContent = star === null || star === undefined ? "none (Monte Carlo J)" : fmt(star, 6);
  $("round-s").textContent = S.median_round_s ? (1000 * S.median_round_s).toFixed(0) + " ms" : "-";
  const rs = $("run-state");
  rs.textContent = S.finished ? (S.summary && S.summary.gap !== null ? `finished, gap ${(100 * S.summary.gap).toFixed(2)}%` : "finished") : "running";
  rs.className = "pill " + (S.finished ? "finished" : "running");
  $("services").innerHTML = S.finished ? "" : Object.entries(S.services).map(([k, v]) => `<span class="svc ${v}">${k} ${v}</span>`).join("");
}

function render() { drawHeader(); drawAgents(); drawGraph(); drawCharts(); drawRejected(); drawTimeline(); }

// ---- controls ----------------------------------------------------------------------------------------------
function answer(text, ok) {
  const li = document.createElement("li");
  li.className = ok ? "ok" : "err"; li.textContent = text;
  const ol = $("answers"); ol.insertBefore(li, ol.firstChild);
}

async function send(ask) {
  const what = ask.action + " " + (ask.who ?? (ask.agents || []).join(",")) + (ask.rounds ? " --rounds " + ask.rounds : "");
  answer(what + ": sent", true);
  try {
    const r = await fetch("/api/control" + Q, { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(ask) });
    const res = await r.json();
    answer(what + ": " + (res.ok ? res.answer : "error: " + res.error), res.ok);
  } catch (e) { answer(what + ": " + e, false); }
}

const selected = () => Array.from({ length: S ? S.n : 0 }, (_, i) => i + 1).filter(i => $("sel-" + i) && $("sel-" + i).checked);
$("isolate").onclick = () => send({ action: "isolate", agents: selected(), rounds: $("iso-rounds").value.trim() || null });
$("heal").onclick = () => send({ action: "heal", agents: selected() });
$("stop").onclick = () => { if (confirm("Stop the run after the current round?")) send({ action: "stop" }); };

// ---- the event stream ----------------------------------------------------------------------------------------
function connect() {
  const es = new EventSource("/events" + Q);
  es.addEventListener("snapshot", (m) => {
    const d = JSON.parse(m.data);
    const fresh = !S || S.n !== d.n;
    rows = d.rows; delete d.rows; S = d;
    if (fresh) makeCharts(S.n);
    render();
  });
  es.addEventListener("update", (m) => {
    const d = JSON.parse(m.data);
    rows.push(...d.rows); delete d.rows; S = d;
    render();
  });
  es.onerror = () => { const rs = $("run-state"); if (!S || !S.finished) { rs.textContent = "reconnecting"; rs.className = "pill lost"; } };
}
connect();
window.addEventListener("resize", () => { if (S) { makeCharts(S.n); drawCharts(); } });
