// rho tests: run a chosen PW or the automatic search; plot PW vs angle with rho_min/rho_max.
import { pageData, showError } from "./api.js";
import { AXES, CONFIG } from "./plots.js";
import { planAndRun, resumeActive } from "./runner.js";
import "./app.js";

const data = pageData();
const $ = (id) => document.getElementById(id);
const points = data.rho_points.filter((p) => p.angle_deg !== null);

function plotRho() {
  const ordered = points.slice().sort((a, b) => a.pw_us - b.pw_us);
  const rmin = Number($("rho_min_us").value) || null;
  const rmax = Number($("rho_max_us").value) || null;
  const full = ordered.filter((p) => p.complete !== false);
  const early = ordered.filter((p) => p.complete === false);
  const traces = [{ x: full.map((p) => p.pw_us), y: full.map((p) => p.angle_deg),
                    mode: "markers+lines", name: "step tests" }];
  if (early.length) {
    traces.push({ x: early.map((p) => p.pw_us), y: early.map((p) => p.angle_deg), mode: "markers",
                  name: "ended early (not used)", marker: { symbol: "x", size: 10, color: "#b26a00" } });
  }
  for (const [pw, theta, label] of [[rmin, data.theta_min_deg, "rho_min"], [rmax, data.theta_max_deg, "rho_max"]]) {
    if (pw) traces.push({ x: [pw], y: [theta], mode: "markers+text", name: label, text: [`${label} ${pw} µs`],
                          textposition: "top left", marker: { size: 12, symbol: "diamond" } });
  }
  const shapes = [data.theta_min_deg, data.theta_max_deg].map((y) => ({
    type: "line", xref: "paper", x0: 0, x1: 1, y0: y, y1: y, line: { dash: "dot", color: "#999", width: 1 } }));
  shapes.push({ type: "line", x0: data.pw_limit_us, x1: data.pw_limit_us, yref: "paper", y0: 0, y1: 1,
                line: { color: "#c62828", width: 1 } });
  window.Plotly.react($("rho-plot"), traces, {
    height: 320, margin: { t: 20, b: 45, l: 60, r: 15 }, shapes, showlegend: true,
    legend: { orientation: "h", y: 1.15 },
    xaxis: { title: { text: AXES.pw }, range: [0, data.pw_limit_us + 10] },
    yaxis: { title: { text: AXES.angleReached } },
  }, CONFIG);
}

// The default upper bound of the session's PW: nmes.protocols.session_pw_upper_us, with the
// server's parameters (page data), so that the clinic's default is the study's.
function defaultUpperUs(rhoMaxUs) {
  const rule = data.pw_upper_rule;
  return Math.min(Math.round(rhoMaxUs * (1 + rule.headroom_fraction) + rule.headroom_us), rule.limit_us);
}

function checkWarning() {
  const rmax = Number($("rho_max_us").value);
  $("rho-warning").hidden = !(rmax && rmax >= data.advice_fraction * data.pw_limit_us);
}

function applyResult(run) {
  const res = run.rho_result || {};
  for (const s of res.steps || []) points.push({ pw_us: s.pw_us, angle_deg: s.angle_deg, run_id: run.id, complete: run.complete });
  if (res.rho_min_us) $("rho_min_us").value = Math.round(res.rho_min_us);
  if (res.rho_max_us) { $("rho_max_us").value = Math.round(res.rho_max_us); $("pw_upper_us").value = defaultUpperUs(res.rho_max_us); }
  checkWarning();
  plotRho();
}

$("rho-test-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const form = ev.target;
  const mode = form.elements.mode.value;
  const body = { kind: "rho_test", mode, pw_upper_us: Number(form.elements.pw_upper_us.value) };
  if (mode === "single") body.pw_us = Number(form.elements.pw_us.value);
  try {
    const run = await planAndRun(data.session_id, body, { title: mode === "auto" ? "rho: automatic search" : `rho test at ${body.pw_us} µs` });
    if (run) window.location.reload(); // the server recomputes the points and the suggestion
  } catch (err) { showError(err); }
});

$("run-rho").dataset.runControl = "1";
for (const id of ["rho_min_us", "rho_max_us"]) $(id).addEventListener("input", () => { checkWarning(); plotRho(); });
$("rho_max_us").addEventListener("change", () => {
  // the session's default bound follows rho_max (the server's rule, nmes.protocols.session_pw_upper_us)
  const rmax = Number($("rho_max_us").value);
  if (rmax > 0) $("pw_upper_us").value = defaultUpperUs(rmax);
});
window.addEventListener("load", () => {
  // rho_max pre-filled from last session: its default bound with it
  const rmax = Number($("rho_max_us").value);
  if (!$("pw_upper_us").value && rmax > 0) $("pw_upper_us").value = defaultUpperUs(rmax);
  checkWarning();
  plotRho();
  resumeActive(data, "rho test").then((run) => { if (run) applyResult(run); }).catch(showError);
});
