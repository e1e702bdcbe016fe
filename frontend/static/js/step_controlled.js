// Controlled runs: the next planned run is the primary action (confirmation, live plot with
// STOP, metrics); any run can also be started from its own button; a rest timer between runs
// (its controls only while a rest runs); closing the session (secondary until every planned
// run is complete) says what is given up and starts preparing the next session.
import { api, pageData, showError } from "./api.js";
import { planAndRun, resumeActive, setRestOverride, stopWords } from "./runner.js";
import { bindFeedbackSlots } from "./feedback.js";
import "./app.js";

bindFeedbackSlots();

const data = pageData();
const plan = pageData("plan-data");
const $ = (id) => document.getElementById(id);
const REST_KEY = `nmes-rest-until-${data.session_id}`;
let restTimer = null;

function restLeftS() {
  const until = Number(sessionStorage.getItem(REST_KEY) || 0);
  return Math.max(0, (until - Date.now()) / 1000);
}

function fmt(s) {
  const m = Math.floor(s / 60);
  return `${m}:${String(Math.floor(s % 60)).padStart(2, "0")}`;
}

function tickRest() {
  const left = restLeftS();
  const el = $("rest-timer");
  if (left <= 0) {
    el.hidden = true; // rest controls only while a rest runs
    el.classList.remove("active");
    $("skip-rest").hidden = true;
    clearInterval(restTimer);
    restTimer = null;
    return;
  }
  el.textContent = `Rest: ${fmt(left)} left before the next run`;
  el.classList.add("active");
  el.hidden = false;
  $("skip-rest").hidden = false;
}

function startRest(seconds) {
  sessionStorage.setItem(REST_KEY, String(Date.now() + seconds * 1000));
  if (!restTimer) restTimer = setInterval(tickRest, 250);
  tickRest();
}

// the rest is the server's (it refuses a run until it has passed): ending it early needs a reason
$("skip-rest").addEventListener("click", () => {
  const reason = window.prompt("End the rest now? Say why (recorded in the audit log):");
  if (!reason || !reason.trim()) return;
  setRestOverride(reason.trim());
  sessionStorage.removeItem(REST_KEY);
  tickRest();
});

function empiricalGains() {
  const g = {};
  for (const k of ["alpha1", "alpha2", "ks", "beta"]) g[k] = Number($(`emp_${k}`).value);
  return g;
}

async function afterRun(run) {
  if (!run) return;
  const finished = data.states.run_finished.includes(run.status);
  // the rest follows the stimulation the muscle had: the full rest after a complete run, a
  // share of it after a run that ended early (none after a run stopped at once)
  const ranS = run.complete ? run.duration_s : Number(run.stop_t_s || 0);
  if (finished && ranS > 0) startRest(Math.round(data.rest.rest_s * Math.min(1, ranS / run.duration_s)));
  // the server-rendered table and the ✓ marks follow on the next load
  const row = document.createElement("tr");
  if (finished && !run.complete) row.className = "incomplete";
  const m = run.metrics || {};
  const f = (v, nd) => (v === null || v === undefined ? "NC" : Number(v).toFixed(nd));
  const state = `${run.status}${finished && !run.complete ? " · <strong>incomplete, not counted</strong>" : ""}${stopWords(run)}`;
  row.innerHTML = `<td>${run.id}</td><td>${run.reference}</td><td>${run.gains_source}</td><td>${state}</td><td>${f(m.rmse_deg, 2)}</td><td>${f(m.tec_s, 1)}</td><td>${m.avstd_op_deg ? `${f(m.avstd_op_deg[0], 2)} (${f(m.avstd_op_deg[1], 2)})` : ""}</td><td><a href="/api/v1/runs/${run.id}/samples.csv" download>CSV</a></td>`;
  const body = document.querySelector("#controlled-table tbody");
  if (body.rows.length === 1 && body.rows[0].cells.length === 1) body.innerHTML = "";
  body.append(row);
  if (run.complete) markDone(run.reference, run.gains_source);
  const btn = $(`run-${run.reference}-${run.gains_source}`);
  if (btn && run.complete && !btn.classList.contains("done")) { btn.classList.add("done"); btn.textContent += " ✓"; }
  if (btn && finished && !run.complete) btn.title = `Run ${run.id} was incomplete: click to repeat it`;
}

const planned = () => plan.items.filter((i) => i.available);
const todo = () => planned().filter((i) => !i.done);

/** A planned run got its complete run: the plan, the count and the next-run button follow. */
function markDone(reference, source) {
  const item = plan.items.find((i) => i.reference === reference && i.source === source);
  if (!item || item.done) return;
  item.done = true;
  const li = document.querySelector(`#run-plan li[data-reference="${reference}"][data-source="${source}"]`);
  if (li) { li.classList.add("done"); li.textContent = `${item.label} ✓`; }
  $("plan-count").textContent = `${planned().length - todo().length} of ${planned().length} planned runs complete`;
  const next = todo()[0];
  const btn = $("run-next");
  if (next && btn) {
    btn.dataset.reference = next.reference;
    btn.dataset.source = next.source;
    btn.textContent = `Start the next run: ${next.label}`;
  } else if (btn) {
    const done = document.createElement("p");
    done.className = "banner ok";
    done.id = "plan-done";
    done.textContent = "Every planned run is complete: close the session when the patient is done.";
    btn.replaceWith(done);
    $("close-session").classList.add("primary");
  }
}

async function startRun(reference, source) {
  const body = { kind: "controlled", reference, gains_source: source };
  if (source === "empirical") body.gains = empiricalGains();
  const left = restLeftS();
  const note = left > 0 ? `The rest is not over (${fmt(left)} left).` : "";
  try {
    afterRun(await planAndRun(data.session_id, body, { title: `${reference} reference, ${source} gains`, note }));
  } catch (err) { showError(err); }
}

for (const btn of document.querySelectorAll(".run-btn, #run-next")) {
  if (!btn.disabled) btn.dataset.runControl = "1";
  btn.addEventListener("click", () => startRun(btn.dataset.reference, btn.dataset.source));
}

$("close-session").addEventListener("click", async () => {
  const btn = $("close-session");
  // with every planned run complete nothing is given up: the button (then the primary one)
  // closes at once; before that the confirmation says what closing gives up
  const missing = todo().map((i) => i.label);
  if (missing.length) {
    const count = `${planned().length - missing.length} of ${planned().length} planned runs complete.`;
    const lost = ` Not run yet: ${missing.join("; ")}. Closing gives them up for this session: no run can be added afterwards, and the next session's tuning learns from fewer runs.`;
    if (!window.confirm(`Close the session? ${count}${lost}`)) return;
  }
  btn.disabled = true;
  try {
    await api("POST", `/api/v1/sessions/${data.session_id}/close`, {});
    const jobs = await api("GET", `/api/v1/patients/${data.patient_id}/jobs`);
    const queued = jobs.some((j) => j.kind === "prepare_next_session" && j.session_id === data.session_id);
    if (!queued) {
      await api("POST", `/api/v1/patients/${data.patient_id}/jobs`, { kind: "prepare_next_session", session_id: data.session_id, params: { target: "next" } });
    }
    sessionStorage.removeItem(REST_KEY);
    window.location.assign(`/sessions/${data.session_id}`);
  } catch (err) { showError(err); btn.disabled = false; }
});

window.addEventListener("load", () => {
  // the server's count of the rest left (the clinic's rest since the last run) is the truth
  if (data.rest.rest_left_s > 0) startRest(data.rest.rest_left_s);
  else sessionStorage.removeItem(REST_KEY);
  resumeActive(data, "controlled run").then(afterRun).catch(showError);
});
