// History: RMSE bar plots and, as they scroll into view, each run's recorded response beside
// the model's simulated response.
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
  const layout = { title: { text: `${ref}: gains tried (○ IGA, ◇ proposal, □ empirical)`, font: { size: 14 } },
                   height: 420, margin: { t: 40, b: 45, l: 60, r: 15 },
                   xaxis: { title: { text: AXES.session }, dtick: 1 } };
  GAINS.forEach((g, i) => {
    layout[i ? `yaxis${i + 1}` : "yaxis"] = { title: { text: g }, domain: [1 - (i + 1) * 0.25 + 0.03, 1 - i * 0.25] };
  });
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
});
