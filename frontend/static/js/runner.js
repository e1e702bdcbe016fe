// A run from the browser: plan -> confirmation -> confirm -> live plot with STOP -> metrics.
// One click, one run: while a plan, a confirmation or a run is in progress further clicks are
// ignored (and the server refuses a second planned-or-active run of the session with 409).
// The STOP button is fixed on screen whenever a run of the session stimulates (also one
// started from another tab: the page looks for it on load, on focus and after each run) and
// bound to Space and Escape. The end of a run is pushed by the live stream (SSE status event
// with its stop cause), not polled: the page shows "stopped" as soon as the bridge reports it.
import { api, pageData, showError } from "./api.js";
import { feedbackForm } from "./feedback.js";
import { LivePlot } from "./liveplot.js";

// the run states' named sets, defined once in backend/states.py and handed over in the page data
const STATES = pageData().states;
const TERMINAL = STATES.run_terminal;
const ACTIVE = STATES.run_active;
const FALLBACK_POLL_MS = 2000; // only if the live stream is lost
let current = null; // {run, stopping, done}
let planning = false;
const page = pageData();
const CAUSES = page.stop_causes || {};
const RHO_REST_S = page.rho_rest_s; // the bridge's rest between two rho steps (s)
const RHO_STEPS = page.rho_search_steps; // the automatic search's budget of steps
const NEAR_FRACTION = page.near_bound_fraction || 0.95; // backend/services/pages.py
const NEAR_HOLD_S = page.near_bound_hold_s || 3;

const $ = (id) => document.getElementById(id);
const esc = (s) => String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));

function describeRun(run) {
  const rows = [["Kind", run.kind.replace("_", " ")]];
  if (run.reference) rows.push(["Reference", run.reference]);
  if (run.gains_source) rows.push(["Gains", run.gains_source]);
  if (run.alpha1 !== null && run.alpha1 !== undefined) {
    rows.push(["alpha1, alpha2, ks, beta", [run.alpha1, run.alpha2, run.ks, run.beta].map((g) => +g.toFixed(3)).join(", ")]);
  }
  if (run.mode) rows.push(["Mode", run.mode === "auto" ? "automatic search" : `one step at ${run.pw_us} µs`]);
  if (run.pw0_us) rows.push(["Initial PW (rho_min)", `${run.pw0_us} µs`]);
  rows.push(["PW upper bound", `${run.pw_upper_us} µs`]);
  if (run.rho_min_us && run.kind === "identification") rows.push(["PW range", `${run.rho_min_us}–${run.rho_max_us} µs`]);
  rows.push(["Planned duration", `${run.duration_s} s`]);
  if (run.current_ma) rows.push(["Current, frequency", `${run.current_ma} mA, ${run.frequency_hz} Hz`]);
  return "<dl class='props'>" + rows.map(([k, v]) => `<dt>${esc(k)}</dt><dd>${esc(v)}</dd>`).join("") + "</dl>";
}

export function confirmDialog(html, extraNote = "") {
  const dlg = $("confirm-dialog");
  if (dlg.open) return Promise.resolve(false); // one dialog at a time
  $("confirm-body").innerHTML = html + (extraNote ? `<p class="banner warn">${esc(extraNote)}</p>` : "");
  return new Promise((resolve) => {
    dlg.addEventListener("close", () => resolve(dlg.returnValue === "confirm"), { once: true });
    dlg.returnValue = "";
    dlg.showModal();
    $("confirm-start").focus();
  });
}

/** Why a run ended, in words, with what to do next (the cause table of the page data). */
export function stopWords(run) {
  if (!run.stop_cause) return "";
  const c = CAUSES[run.stop_cause] || { what: `Stopped (${run.stop_cause.replaceAll("_", " ")}).`, next: "Repeat the run when ready." };
  const at = run.stop_t_s !== null && run.stop_t_s !== undefined ? ` (at ${Number(run.stop_t_s).toFixed(1)} s of ${run.duration_s} s)` : "";
  // the bridge's account of a stall (how long the PW was held, where the time went)
  const detail = run.stop_detail ? ` <span class="stop-detail">${esc(run.stop_detail)}</span>` : "";
  return `<p class="stop-explained" data-stop-cause="${esc(run.stop_cause)}">${esc(c.what)}${at}${detail} <strong>Next:</strong> ${esc(c.next)}</p>`;
}

export async function requestStop() {
  if (!current || current.stopping) return;
  current.stopping = true;
  window.__nmesStop = { clickedAt: Date.now(), runId: current.run.id };
  $("stop-button").classList.add("pressed");
  $("run-status").textContent = "Stopping…";
  try {
    await api("POST", `/api/v1/runs/${current.run.id}/stop`, {});
  } catch (err) {
    if (err.status !== 409) { current.stopping = false; showError(err); }
  }
}

function isTextField(el) {
  return el && (el.tagName === "TEXTAREA" || el.tagName === "SELECT" ||
    (el.tagName === "INPUT" && !["radio", "checkbox", "button", "submit"].includes(el.type)));
}

document.addEventListener("keydown", (ev) => {
  if (!current) return;
  if (ev.key === "Escape" || (ev.key === " " && !isTextField(ev.target))) {
    ev.preventDefault();
    requestStop();
  }
});

function setButtons(disabled) {
  document.querySelectorAll("[data-run-control]").forEach((b) => {
    if (disabled) { if (!b.disabled) { b.disabled = true; b.dataset.lockedByRun = "1"; } }
    else if (b.dataset.lockedByRun) { b.disabled = false; delete b.dataset.lockedByRun; }
  });
}

function renderMetrics(run) {
  const box = $("run-metrics");
  const m = run.metrics || {};
  const f = (v, nd) => (v === null || v === undefined ? "NC" : Number(v).toFixed(nd));
  const finished = STATES.run_finished.includes(run.status);
  let html = `<p><strong>Run ${run.id} ${esc(run.status)}</strong>, ${run.n_samples} samples.`;
  if (finished && !run.complete) html += ` <span class="badge warn" id="run-incomplete">incomplete: not counted</span> The run did not reach its planned duration; repeat it with the same button.`;
  html += "</p>" + stopWords(run);
  if (run.kind === "controlled") {
    html += `<dl class="props metrics" id="metrics-${run.id}"><dt>RMSE</dt><dd>${f(m.rmse_deg, 2)} deg</dd><dt>TEC</dt><dd>${f(m.tec_s, 1)} s</dd>`;
    if (run.reference === "step") {
      const a = m.avstd_op_deg;
      html += `<dt>AvStd OP</dt><dd>${a ? `${f(a[0], 2)} (${f(a[1], 2)}) deg` : "—"}</dd>`;
    }
    html += "</dl>";
  } else if (run.rho_result) {
    const r = run.rho_result;
    html += `<p>rho_min ${r.rho_min_us ?? "not found"} µs, rho_max ${r.rho_max_us ?? "not found"} µs${r.advise_raise_current ? " — raise the current" : ""}.</p>`;
  }
  if (run.n_samples) html += `<p><a href="/api/v1/runs/${run.id}/samples.csv" download>Download the CSV</a></p>`;
  box.innerHTML = html;
  if (finished) box.append(feedbackForm("run", run.id, run)); // ask the patient how it felt
}

function endWords(ev, run) {
  if (ev.status === "ending" && !ev.stop_cause) return "Finished: saving the last samples…";
  const cause = ev.stop_cause ? ` — ${(CAUSES[ev.stop_cause] || {}).what || ev.stop_cause.replaceAll("_", " ")}` : "";
  return `Run ${run.id} ${ev.stop_cause ? "stopped" : ev.status}${cause}`;
}

/** The automatic rho search's rest, explained: why it rests, the countdown, what comes next
 * (``null`` hides it). */
function showRest(rest) {
  const box = $("rho-rest");
  if (!box) return;
  if (!rest) { box.hidden = true; return; }
  const next = rest.nextPw > 0
    ? `Next: step ${rest.step + 1} at ${Math.round(rest.nextPw)} µs, chosen from the angle reached by the steps so far (it aims at the next target angle along their slope).`
    : "";
  box.innerHTML = `<strong>Rest: next step in <span id="rho-rest-left">${Math.ceil(rest.left)}</span> s.</strong> ` +
    `After each 4 s step the stimulation is off for ${RHO_REST_S} s so that the muscle recovers: a tired muscle extends the knee less, and the next step would find too high a rho. ` +
    `${next} Keep the leg relaxed and ask the patient about comfort; STOP ends the search at any time.`;
  box.hidden = false;
}

/** The large state line of the run panel: ``on`` (pulses go out), ``rest`` (a run without
 * pulses for now), ``wait`` or ``off``. */
function setStimState(kind, words) {
  const box = $("stim-state");
  if (!box) return;
  box.className = `stim-state ${kind}`;
  $("stim-words").textContent = words;
}

/** The live readouts and the fatigue cue: the PW at (near) its bound for seconds means the
 * controller has no room left, the muscle is tiring. */
class Readouts {
  constructor(run) {
    this.bound = run.pw_upper_us;
    this.nearSince = null;
    this.reference = run.kind === "controlled";
    // only the controller rides the bound; an open-loop step at a chosen PW sits there by plan
    this.watchBound = run.kind === "controlled";
    if (!$("readouts")) return;
    document.querySelectorAll("#readouts .ro-ref").forEach((el) => { el.hidden = !this.reference; });
    $("ro-bound").textContent = Math.round(this.bound);
    for (const id of ["ro-angle", "ro-ref", "ro-error", "ro-pw"]) $(id).textContent = "—";
    $("near-bound").hidden = true;
  }

  update(cols, i) {
    if (!$("readouts")) return;
    const angle = cols.angle_deg[i], pw = cols.pw_us[i], t = cols.t_s[i];
    $("ro-angle").textContent = angle.toFixed(1);
    $("ro-pw").textContent = Math.round(pw);
    if (this.reference && cols.ref_deg) {
      const ref = cols.ref_deg[i];
      $("ro-ref").textContent = ref.toFixed(1);
      $("ro-error").textContent = (ref - angle).toFixed(1);
    }
    if (this.watchBound && pw >= NEAR_FRACTION * this.bound) {
      if (this.nearSince === null) this.nearSince = t;
    } else this.nearSince = null;
    const held = this.nearSince === null ? 0 : t - this.nearSince;
    const warn = $("near-bound");
    if (held >= NEAR_HOLD_S) {
      warn.textContent = `The PW has stayed at its bound (${Math.round(this.bound)} µs) for ${held.toFixed(0)} s: the controller has no room left and the muscle may be tiring (fatigue). Watch the knee; stop and let the patient rest if it sinks.`;
      warn.hidden = false;
    } else if (this.nearSince === null) warn.hidden = true;
    return pw > 0;
  }
}

export function watchRun(run, { title } = {}) {
  if (current && current.run.id === run.id) return current.done; // watched already
  const panel = $("run-panel");
  panel.hidden = false;
  panel.scrollIntoView({ block: "start" });
  $("run-title").textContent = title || `Run ${run.id}`;
  $("run-metrics").innerHTML = "";
  const stopBtn = $("stop-button");
  const state = { run, stopping: false, done: null };
  current = state;
  stopBtn.hidden = false;
  stopBtn.classList.remove("pressed");
  stopBtn.onclick = requestStop;
  stopBtn.focus({ preventScroll: true });
  setButtons(true);
  state.done = follow(state, title);
  return state.done;
}

async function follow(state, title) {
  const { run } = state;
  const stopBtn = $("stop-button");
  const progress = $("run-progress");
  const status = $("run-status");
  const plot = new LivePlot($("live-plot"), { title: "", reference: run.kind === "controlled",
                                              durationS: run.duration_s, tsS: run.ts_s,
                                              pwUpperUs: run.pw_upper_us });
  let over = false; // the bridge reported the end: stimulation is off
  const readouts = new Readouts(run);
  const settings = $("stim-settings");
  if (settings) settings.textContent = run.current_ma ? `${run.current_ma} mA · ${run.frequency_hz} Hz` : "";
  setStimState("wait", "Waiting for the device");
  let lastStep = 0; // the automatic rho search's step number (column step; 0 while resting)
  const onChunk = (cols) => {
    plot.append(cols);
    const i = cols.t_s.length - 1;
    const t = cols.t_s[i];
    progress.value = Math.min(100, (100 * t) / run.duration_s);
    if (over) return; // the run is over: its end stays shown
    const pulses = readouts.update(cols, i);
    setStimState(pulses ? "on" : "rest", pulses ? "STIMULATING" : "No pulses now (PW 0)");
    window.dispatchEvent(new CustomEvent("nmes:run-time", { detail: { runId: run.id, ranS: t } }));
    let what = `${t.toFixed(1)} s of ${run.duration_s} s`;
    if (run.mode === "auto" && cols.step) {
      const step = cols.step[i];
      const left = cols.rest_left_s ? cols.rest_left_s[i] : 0; // the bridge's own count
      if (step > 0) {
        lastStep = step;
        what = `step ${step} of at most ${RHO_STEPS}: ${Math.round(cols.pw_us[i])} µs for 4 s, ${t.toFixed(1)} s of at most ${run.duration_s} s`;
        showRest(null);
      } else if (left > 0) {
        what = `resting after step ${lastStep || "?"}: next step in ${Math.ceil(left)} s`;
        showRest({ left, step: lastStep, nextPw: cols.next_pw_us ? cols.next_pw_us[i] : 0 });
      }
    }
    status.textContent = `${state.stopping ? "Stopping… " : "Running: "}${what}`;
  };
  let resolveEnd;
  const ended = new Promise((r) => { resolveEnd = r; });
  const showEnd = (ev) => {
    showRest(null);
    setStimState("off", "Stimulation off");
    if (!over) {
      over = true;
      stopBtn.hidden = true; // the bridge reported the end (PW 0, stimulator stopped)
      if (!window.__nmesStopShown || window.__nmesStopShown.runId !== run.id) {
        window.__nmesStopShown = { at: Date.now(), runId: run.id, status: ev.status, cause: ev.stop_cause || null };
      }
    }
    status.textContent = endWords(ev, run);
  };
  const es = new EventSource(`/api/v1/runs/${run.id}/live`);
  es.addEventListener("chunk", (ev) => onChunk(JSON.parse(ev.data)));
  es.addEventListener("stop_delivered", (ev) => {
    // the bridge took the stop: its safety layer sets PW 0 at its next control tick (5 ms)
    const e = JSON.parse(ev.data);
    if (over) return;
    const words = (CAUSES[e.stop_cause] || {}).what || "Stopped.";
    status.textContent = `${words} The device has the stop: stimulation off; saving the last samples…`;
    setStimState("off", "Stimulation off");
    if (!window.__nmesStopShown || window.__nmesStopShown.runId !== run.id) {
      window.__nmesStopShown = { at: Date.now(), runId: run.id, status: "stop_delivered", cause: e.stop_cause || null };
    }
    stopBtn.classList.add("pressed");
  });
  es.addEventListener("status", (ev) => {
    const e = JSON.parse(ev.data);
    if (e.status === "ending" || TERMINAL.includes(e.status)) showEnd(e);
    else if (!state.stopping) status.textContent = `Status: ${e.status}${e.status === "confirmed" ? " (waiting for the device)" : ""}`;
    if (TERMINAL.includes(e.status)) resolveEnd();
  });
  // the stream starts now: what was recorded before comes from the stored samples
  if (run.n_samples || ["running", "ending"].includes(run.status)) {
    try {
      const s = await api("GET", `/api/v1/runs/${run.id}/samples?max_points=4000`);
      if (s.columns.t_s && s.columns.t_s.length) onChunk(s.columns);
    } catch (err) { showError(err); }
  }
  let fresh = run;
  while (!TERMINAL.includes(fresh.status)) {
    // the live stream says when the run ends; the poll only covers a lost stream
    const timeout = new Promise((r) => setTimeout(() => r("poll"), FALLBACK_POLL_MS));
    await Promise.race([ended, timeout]);
    try { fresh = await api("GET", `/api/v1/runs/${run.id}`); } catch (err) { showError(err); }
  }
  es.close();
  showEnd(fresh);
  current = null;
  stopBtn.hidden = true;
  setButtons(false);
  progress.value = 100;
  try {
    const s = await api("GET", `/api/v1/runs/${run.id}/samples?max_points=4000`);
    if (s.columns.t_s && s.columns.t_s.length) onChunk(s.columns);
  } catch { /* the live data are shown already */ }
  renderMetrics(fresh);
  watchSession(page.session_id, title); // another run of the session may stimulate
  return fresh;
}

/** Plan, confirm and watch one run; clicks while one is in progress are ignored. */
let restOverride = null;
/** The clinician ended the rest early, saying why: the next plan carries the reason (audited). */
export function setRestOverride(reason) { restOverride = reason || null; }

export async function planAndRun(sessionId, body, { title, note } = {}) {
  if (planning || current) return null;
  planning = true;
  setButtons(true);
  try {
    let run;
    try {
      const plan = restOverride ? { ...body, rest_override_reason: restOverride } : body;
      try {
        run = await api("POST", `/api/v1/sessions/${sessionId}/runs`, plan);
      } catch (err) {
        // the server holds the run until the clinic's rest has passed: start it anyway only
        // with the clinician's reason (the server audits it)
        if (err.status !== 409 || !err.data || err.data.rest_left_s === undefined) throw err;
        const reason = window.prompt(`${err.message}\n\nTo start it now, say why (recorded in the audit log):`);
        if (!reason || !reason.trim()) return null;
        run = await api("POST", `/api/v1/sessions/${sessionId}/runs`, { ...body, rest_override_reason: reason.trim() });
      }
      restOverride = null;
    } catch (err) {
      if (err.status === 409 && err.data && err.data.run_id) {
        const other = await api("GET", `/api/v1/runs/${err.data.run_id}`);
        if (other.status !== "planned") { planning = false; return watchRun(other, { title }); }
      }
      throw err;
    }
    const ok = await confirmDialog(describeRun(run), note);
    if (!ok) {
      await api("POST", `/api/v1/runs/${run.id}/stop`, {}); // a planned run is cancelled
      return null;
    }
    const confirmed = await api("POST", `/api/v1/runs/${run.id}/confirm`, {});
    planning = false;
    return await watchRun(confirmed, { title });
  } finally {
    planning = false;
    if (!current) setButtons(false);
  }
}

/** Watch the session's stimulating run, if any (STOP on screen for a run of another tab). */
export async function watchSession(sessionId, title) {
  if (current || planning || !sessionId) return null;
  let list;
  try { list = await api("GET", `/api/v1/sessions/${sessionId}/runs`); } catch { return null; }
  const active = list.find((r) => ACTIVE.includes(r.status) && r.status !== "planned");
  return active && !current && !planning ? watchRun(active, { title }) : null;
}

export function resumeActive(data, title) {
  const recheck = () => { if (document.visibilityState === "visible") watchSession(data.session_id, title); };
  document.addEventListener("visibilitychange", recheck);
  window.addEventListener("focus", recheck);
  if (data.active_run && ACTIVE.includes(data.active_run.status)) {
    return api("GET", `/api/v1/runs/${data.active_run.id}`).then((run) =>
      run.status === "planned"
        ? api("POST", `/api/v1/runs/${run.id}/stop`, {}).then(() => null)
        : watchRun(run, { title }));
  }
  return Promise.resolve(null);
}
