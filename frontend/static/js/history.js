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
  const lazy = document.querySelectorAll(".plot.lazy");
  const io = new IntersectionObserver((entries) => {
    for (const e of entries) {
      if (e.isIntersecting) { io.unobserve(e.target); plotRun(e.target); }
    }
  }, { rootMargin: "300px" });
  lazy.forEach((el) => io.observe(el));
});
