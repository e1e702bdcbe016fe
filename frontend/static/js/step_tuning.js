// Tuning: queue training and tuning jobs, follow their progress, show the ranked candidates
// with their simulated responses, and store the clinician's pick per reference.
import { api, pageData, showError } from "./api.js";
import { follow } from "./jobs.js";
import { AXES, CONFIG, COLORS } from "./plots.js";
import "./app.js";

const data = pageData();
const $ = (id) => document.getElementById(id);

function trace(c, settings) {
  const r = c.response || c;
  const t = r.t_s || settings.t_s;
  return r.angle_deg && t ? { t, angle: r.angle_deg, ref: r.ref_deg || settings.ref_deg } : null;
}

function plotCandidates(tr) {
  const el = $(`cand-plot-${tr.id}`);
  const picked = Number(document.querySelector(`input[name=pick-${tr.id}]:checked`)?.value ?? 0);
  const traces = [];
  let refDone = false;
  // the distinct candidates the table shows (near-duplicates merged), by their rank there
  (tr.shown || []).forEach((c, rank) => {
    const tc = trace(c, tr.settings || {});
    if (!tc) return;
    if (!refDone && tc.ref) {
      traces.push({ x: tc.t, y: tc.ref, name: "reference", mode: "lines", line: { dash: "dash", color: COLORS.ref } });
      refDone = true;
    }
    const mine = c.index === picked;
    traces.push({ x: tc.t, y: tc.angle, name: `#${rank + 1}${c.tracks ? "" : " (does not track)"}`, mode: "lines",
                  line: { width: mine ? 3 : 1, color: mine ? COLORS.sim : undefined, dash: c.tracks ? "solid" : "dot" },
                  opacity: mine ? 1 : 0.45 });
  });
  // the Bayesian optimiser's proposal (not a ranked candidate), simulated on the first model
  const prop = (tr.proposal?.rows || []).find((r) => r.key === "proposal");
  const tp = prop ? trace(prop, tr.settings || {}) : null;
  if (tp) {
    const mine = prop.index === picked;
    traces.push({ x: tp.t, y: tp.angle, name: "proposal", mode: "lines",
                  line: { width: mine ? 3 : 1.5, color: mine ? COLORS.sim : undefined, dash: "dashdot" },
                  opacity: mine ? 1 : 0.6 });
  }
  if (!traces.length) { el.textContent = "No simulated responses stored for these candidates."; return; }
  window.Plotly.react(el, traces, {
    height: 340, margin: { t: 50, b: 45, l: 60, r: 15 }, legend: { orientation: "h", y: 1.02, yanchor: "bottom" },
    xaxis: { title: { text: AXES.time } }, yaxis: { title: { text: `simulated ${AXES.angle}` } },
  }, CONFIG);
}

async function runJob(kind, params = {}) {
  const job = await api("POST", `/api/v1/patients/${data.patient_id}/jobs`, { kind, session_id: data.session_id, params });
  const box = document.createElement("div");
  box.className = "job-progress";
  box.id = `job-progress-${job.id}`;
  $("jobs").append(box);
  const fin = await follow(job.id, box);
  if (fin.state !== "succeeded") throw new Error(`${kind.replaceAll("_", " ")} ${fin.state}${fin.error ? ": " + fin.error : ""}`);
  return fin;
}

const startBtn = $("start-tuning");
if (startBtn) {
  startBtn.addEventListener("click", async () => {
    startBtn.disabled = true;
    try {
      // first session: train on the identification run, then tune both references (one
      // job, the same one the server queues when the identification run is stored)
      if (startBtn.dataset.train === "1") await runJob("prepare_next_session", { target: "current" });
      else await runJob("tune_gains", {});
      window.location.reload();
    } catch (err) { showError(err); startBtn.disabled = false; }
  });
}

// a job already running when the page opened: follow it, then reload
const running = data.jobs.filter((j) => data.states.job_pending.includes(j.state));

const form = $("choose-form");
if (form) {
  form.addEventListener("change", (ev) => {
    const tr = data.tuning.find((t) => ev.target.name === `pick-${t.id}`);
    if (tr) plotCandidates(tr);
    // the button says whether it runs the recommendation or the clinician's own pick
    const own = data.tuning.some((t) => Number(document.querySelector(`input[name=pick-${t.id}]:checked`)?.value ?? t.preselected) !== t.preselected);
    $("use-gains").textContent = own ? "Use the picked gains and continue" : $("use-gains").dataset.defaultLabel;
  });
  // a plot drawn while its details were closed takes its width when they open
  for (const el of document.querySelectorAll("details.tuning-details")) {
    el.addEventListener("toggle", () => {
      if (el.open) for (const p of el.querySelectorAll("[id^=cand-plot-]")) window.Plotly.Plots.resize(p);
    });
  }
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const btn = $("use-gains");
    btn.disabled = true;
    try {
      for (const tr of data.tuning) {
        const picked = Number(document.querySelector(`input[name=pick-${tr.id}]:checked`)?.value ?? 0);
        await api("POST", `/api/v1/tuning-results/${tr.id}/choose`, { candidate_index: picked });
      }
      await api("POST", `/api/v1/sessions/${data.session_id}/tuning/complete`, {});
      window.location.assign(`/sessions/${data.session_id}`);
    } catch (err) { showError(err); btn.disabled = false; }
  });
}
window.addEventListener("load", () => {
  data.tuning.forEach(plotCandidates);
  if (running.length && startBtn) startBtn.disabled = true;
});
