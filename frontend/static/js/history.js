// History: the patient's progress across sessions at the top; folded below, RMSE bar plots,
// the gains tried and, as they scroll into view, each run's recorded response beside the
// model's simulated response.
import { api, pageData, showError } from "./api.js";
import { AXES, CONFIG, COLORS, runTraces, twoPanelLayout } from "./plots.js";
import "./app.js";

const data = pageData("history-data");

function bars(id, ref) {
  const b = data.bars[ref];
  window.Plotly.newPlot(id, [
    { type: "bar", x: b.sessions, y: b.empirical, name: "empirical gains", marker: { color: COLORS.empirical } },
    { type: "bar", x: b.sessions, y: b.tuned, name: "tuned gains", marker: { color: COLORS.tuned } },
  ], {
    title: { text: `${ref} reference`, font: { size: 14 } }, barmode: "group", height: 320,
    margin: { t: 40, b: 45, l: 60, r: 15 }, legend: { orientation: "h", y: -0.25 },
    xaxis: { title: { text: AXES.session }, type: "category" }, yaxis: { title: { text: AXES.rmse }, rangemode: "tozero" },
  }, CONFIG);
}

const GAINS = ["alpha1", "alpha2", "ks", "beta"];
const SYMBOLS = { empirical: "square", tuned: "circle", proposal: "diamond" };

// the four gains of every run against the session (one panel each), coloured by the RMSE
function tried(id, ref) {
  const runs = data.learning[ref].tried;
  const el = document.getElementById(id);
  if (!runs.length) { el.textContent = `No controlled ${ref} run yet.`; return; }
  const rmse = runs.map((r) => r.rmse_deg);
  const finite = rmse.filter((v) => v !== null);
  const cmax = finite.length ? Math.max(...finite) : 1;
  const traces = GAINS.map((g, i) => ({
    type: "scatter", mode: "markers", x: runs.map((r) => r.session), y: runs.map((r) => r.gains[g]),
    yaxis: i ? `y${i + 1}` : "y", name: g, showlegend: false,
    text: runs.map((r) => `run ${r.run_id} (${r.origin}): RMSE ${r.rmse_deg === null ? "NC" : r.rmse_deg.toFixed(2) + " deg"}${r.complete ? "" : ", stopped: " + (r.stop_cause || "?")}`),
    hovertemplate: `%{text}<br>${g} %{y:.3f}<extra></extra>`,
    marker: { size: 9, color: rmse.map((v) => (v === null ? cmax : v)), cmin: 0, cmax,
              colorscale: "Viridis", showscale: i === 0, colorbar: i === 0 ? { title: { text: AXES.rmse } } : undefined,
              symbol: runs.map((r) => (r.rmse_deg === null ? "x" : SYMBOLS[r.origin] || "circle") + (r.complete ? "" : "-open")),
              line: { width: 1, color: "#333" } },
  }));
  // one x axis per panel (each anchored under its own panel, with its ticks; all four show
  // the same sessions), the axis title only under the last panel; the gaps between the
  // panels leave room for the tick labels
  const layout = { title: { text: `${ref}: gains tried (○ IGA, ◇ proposal, □ empirical)`, font: { size: 14 } },
                   height: 620, margin: { t: 40, b: 50, l: 60, r: 15 } };
  const sessions = runs.map((r) => r.session);
  const range = [Math.min(...sessions) - 0.5, Math.max(...sessions) + 0.5];
  const gap = 0.07, h = (1 - 3 * gap) / 4;
  GAINS.forEach((g, i) => {
    const top = 1 - i * (h + gap);
    const n = i ? String(i + 1) : "";
    layout[`yaxis${n}`] = { title: { text: g }, domain: [top - h, top], anchor: `x${n}` };
    layout[`xaxis${n}`] = { anchor: `y${n}`, dtick: 1, range, ...(i ? { matches: "x" } : {}),
                            ...(i === 3 ? { title: { text: AXES.session } } : {}) };
  });
  traces.forEach((t, i) => { t.xaxis = i ? `x${i + 1}` : "x"; });
  window.Plotly.newPlot(el, traces, layout, CONFIG);
}

function learning(id, ref) {
  const c = data.learning[ref].curve;
  const hasExpected = c.expected.some((v) => v !== null);
  const traces = [
    { x: c.sessions, y: c.tuned, name: "tuned gains", mode: "lines+markers", marker: { color: COLORS.tuned } },
    { x: c.sessions, y: c.empirical, name: "empirical gains", mode: "lines+markers", marker: { color: COLORS.empirical } },
    { x: c.sessions, y: c.best_so_far, name: "best so far", mode: "lines", line: { dash: "dot", color: "#333" } },
  ];
  if (hasExpected) {
    traces.push({ x: c.sessions, y: c.expected, name: "proposal: expected (90 %)", mode: "markers",
                  marker: { symbol: "diamond", color: COLORS.sim, size: 9 },
                  error_y: { type: "data", symmetric: false,
                             array: c.expected_hi.map((v, i) => (v === null ? null : v - c.expected[i])),
                             arrayminus: c.expected_lo.map((v, i) => (v === null ? null : c.expected[i] - v)) } });
  }
  window.Plotly.newPlot(id, traces, {
    title: { text: `${ref}: learning curve`, font: { size: 14 } }, height: 420,
    margin: { t: 40, b: 45, l: 60, r: 15 }, legend: { orientation: "h", y: -0.2 },
    xaxis: { title: { text: AXES.session }, type: "category" }, yaxis: { title: { text: AXES.rmse }, rangemode: "tozero" },
  }, CONFIG);
}

// the patient's progress: one chart, three panels over the sessions (by date) sharing the x
// axis: PW (rho_min, rho_max, bound), tracking RMSE per reference, current and comfort
function progress(id) {
  const p = data.progress;
  const el = document.getElementById(id);
  if (!p.sessions.length) { el.textContent = "No session yet."; return; }
  const x = p.sessions.map((s, i) => `${s}<br>${p.dates[i]}`);
  const line = (y, name, color, extra = {}) => ({ x, y, name, mode: "lines+markers", connectgaps: true,
    line: { color }, marker: { color, size: 8 }, ...extra });
  const traces = [
    line(p.rho_min_us, "rho_min (µs)", "#6a3d9a", { legendgroup: "pw" }),
    line(p.rho_max_us, "rho_max (µs)", "#1f5fa8", { legendgroup: "pw" }),
    line(p.pw_upper_us, "PW bound (µs)", "#c62828", { legendgroup: "pw", line: { color: "#c62828", dash: "dot" } }),
    line(p.rmse_sine_deg, "RMSE sine (deg)", "#2ca02c", { yaxis: "y2" }),
    line(p.rmse_step_deg, "RMSE step (deg)", "#ff7f0e", { yaxis: "y2" }),
    line(p.current_ma, "current (mA)", "#444444", { yaxis: "y3" }),
    line(p.comfort_0_10, "comfort / pain (0–10)", "#b26a00", { yaxis: "y4", line: { color: "#b26a00", dash: "dash" } }),
  ];
  window.Plotly.newPlot(el, traces, {
    height: 560, margin: { t: 20, b: 60, l: 70, r: 70 },
    legend: { orientation: "h", y: -0.14 },
    xaxis: { type: "category", anchor: "y3", title: { text: "" } },
    yaxis: { title: { text: AXES.pw }, domain: [0.70, 1], rangemode: "tozero" },
    yaxis2: { title: { text: AXES.rmse }, domain: [0.37, 0.63], rangemode: "tozero" },
    yaxis3: { title: { text: "current (mA)" }, domain: [0, 0.30], rangemode: "tozero" },
    yaxis4: { title: { text: "comfort / pain (0–10)" }, overlaying: "y3", side: "right", range: [0, 10.5],
              tickmode: "array", tickvals: [0, 2, 4, 6, 8, 10], showgrid: false },
  }, CONFIG);
}

async function plotRun(el) {
  const id = el.dataset.run;
  try {
    const s = await api("GET", `/api/v1/runs/${id}/samples?max_points=1500`);
    const sim = data.simulated[id] || null;
    const traces = runTraces(s.columns, { reference: el.dataset.reference === "1", simulated: sim });
    await window.Plotly.newPlot(el, traces, twoPanelLayout(sim ? "recorded vs simulated (model)" : "recorded"), CONFIG);
    el.dataset.plotted = "1";
  } catch (err) {
    el.textContent = `The samples of run ${id} could not be loaded: ${err.message}`;
  }
}

window.addEventListener("load", () => {
  try { progress("progress-chart"); } catch (err) { showError(err); }
  try { bars("bar-sine", "sine"); bars("bar-step", "step"); } catch (err) { showError(err); }
  try {
    for (const ref of ["sine", "step"]) { tried(`tried-${ref}`, ref); learning(`learning-${ref}`, ref); }
  } catch (err) { showError(err); }
  const lazy = document.querySelectorAll(".plot.lazy");
  const io = new IntersectionObserver((entries) => {
    for (const e of entries) {
      if (e.isIntersecting) { io.unobserve(e.target); plotRun(e.target); }
    }
  }, { rootMargin: "300px" });
  lazy.forEach((el) => io.observe(el));
  // plots drawn inside a folded section take their size when it opens
  for (const d of document.querySelectorAll("details.fold")) {
    d.addEventListener("toggle", () => {
      if (d.open) d.querySelectorAll(".js-plotly-plot").forEach((el) => window.Plotly.Plots.resize(el));
    });
  }
});
