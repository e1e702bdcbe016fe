// A run from the browser: plan -> confirmation -> confirm -> live plot with STOP -> metrics.
// The STOP button is fixed on screen during a run and bound to Space and Escape.
import { api, showError, sleep } from "./api.js";
import { LivePlot } from "./liveplot.js";

const TERMINAL = ["completed", "stopped", "cancelled"];
const ACTIVE = ["planned", "confirmed", "claimed", "running", "ending"];
let current = null; // {run, stopping}

const $ = (id) => document.getElementById(id);

function describeRun(run) {
  const rows = [["Kind", run.kind.replace("_", " ")]];
  if (run.reference) rows.push(["Reference", run.reference]);
  if (run.gains_source) rows.push(["Gains", run.gains_source]);
  if (run.alpha1 !== null && run.alpha1 !== undefined) {
    rows.push(["alpha1, alpha2, ks, beta", [run.alpha1, run.alpha2, run.ks, run.beta].map((g) => +g.toFixed(3)).join(", ")]);
  }
  if (run.mode) rows.push(["Mode", run.mode === "auto" ? "automatic search" : `one step at ${run.pw_us} us`]);
  if (run.pw0_us) rows.push(["Initial PW (rho_min)", `${run.pw0_us} us`]);
  rows.push(["PW upper bound", `${run.pw_upper_us} us`]);
  if (run.rho_min_us && run.kind === "identification") rows.push(["PW range", `${run.rho_min_us}–${run.rho_max_us} us`]);
  rows.push(["Planned duration", `${run.duration_s} s`]);
  if (run.current_ma) rows.push(["Current, frequency", `${run.current_ma} mA, ${run.frequency_hz} Hz`]);
  return "<dl class='props'>" + rows.map(([k, v]) => `<dt>${k}</dt><dd>${v}</dd>`).join("") + "</dl>";
}

export function confirmDialog(html, extraNote = "") {
  const dlg = $("confirm-dialog");
  $("confirm-body").innerHTML = html + (extraNote ? `<p class="banner warn">${extraNote}</p>` : "");
  return new Promise((resolve) => {
    dlg.addEventListener("close", () => resolve(dlg.returnValue === "confirm"), { once: true });
    dlg.returnValue = "";
    dlg.showModal();
    $("confirm-start").focus();
  });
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
  document.querySelectorAll("[data-run-control]").forEach((b) => { b.disabled = disabled; });
}

function renderMetrics(run) {
  const box = $("run-metrics");
  const m = run.metrics || {};
  const f = (v, nd) => (v === null || v === undefined ? "NC" : Number(v).toFixed(nd));
  let html = `<p><strong>Run ${run.id} ${run.status}</strong>${run.stop_cause ? ` (${run.stop_cause.replaceAll("_", " ")}${run.stop_t_s !== null ? ` at ${Number(run.stop_t_s).toFixed(2)} s` : ""})` : ""}, ${run.n_samples} samples.</p>`;
  if (run.kind === "controlled") {
    html += `<dl class="props metrics" id="metrics-${run.id}"><dt>RMSE</dt><dd>${f(m.rmse_deg, 2)} deg</dd><dt>TEC</dt><dd>${f(m.tec_s, 1)} s</dd>`;
    if (run.reference === "step") {
      const a = m.avstd_op_deg;
      html += `<dt>AvStd OP</dt><dd>${a ? `${f(a[0], 2)} (${f(a[1], 2)}) deg` : "—"}</dd>`;
    }
    html += "</dl>";
  } else if (run.rho_result) {
    const r = run.rho_result;
    html += `<p>rho_min ${r.rho_min_us ?? "not found"} us, rho_max ${r.rho_max_us ?? "not found"} us${r.advise_raise_current ? " — raise the current" : ""}.</p>`;
  }
  if (run.n_samples) html += `<p><a href="/api/v1/runs/${run.id}/samples.csv" download>Download the CSV</a></p>`;
  box.innerHTML = html;
}

export async function watchRun(run, { title } = {}) {
  const panel = $("run-panel");
  panel.hidden = false;
  panel.scrollIntoView({ block: "start" });
  $("run-title").textContent = title || `Run ${run.id}`;
  $("run-metrics").innerHTML = "";
  const stopBtn = $("stop-button");
  current = { run, stopping: false };
  stopBtn.hidden = false;
  stopBtn.classList.remove("pressed");
  stopBtn.onclick = requestStop;
  stopBtn.focus({ preventScroll: true });
  setButtons(true);
  const progress = $("run-progress");
  const status = $("run-status");
  const plot = new LivePlot($("live-plot"), { title: "", reference: run.kind === "controlled",
                                              durationS: run.duration_s, tsS: run.ts_s });
  let finalStatus = TERMINAL.includes(run.status) ? run.status : null;
  const onChunk = (cols) => {
    plot.append(cols);
    const t = cols.t_s[cols.t_s.length - 1];
    progress.value = Math.min(100, (100 * t) / run.duration_s);
    if (!current) return; // the run is over: its final status stays shown
    status.textContent = `${current.stopping ? "Stopping… " : "Running: "}${t.toFixed(1)} s of ${run.duration_s} s`;
  };
  const es = new EventSource(`/api/v1/runs/${run.id}/live`);
  es.addEventListener("chunk", (ev) => onChunk(JSON.parse(ev.data)));
  es.addEventListener("status", (ev) => {
    const s = JSON.parse(ev.data).status;
    if (TERMINAL.includes(s)) finalStatus = s;
    else if (!(current && current.stopping)) status.textContent = `Status: ${s}${s === "confirmed" ? " (waiting for the device)" : ""}`;
  });
  // the stream starts now: what was recorded before comes from the stored samples
  if (run.n_samples || ["running", "ending"].includes(run.status)) {
    try {
      const s = await api("GET", `/api/v1/runs/${run.id}/samples?max_points=4000`);
      if (s.columns.t_s && s.columns.t_s.length) onChunk(s.columns);
    } catch (err) { showError(err); }
  }
  let fresh = run;
  while (!finalStatus || !TERMINAL.includes(fresh.status)) {
    await sleep(finalStatus ? 200 : 1000);
    try { fresh = await api("GET", `/api/v1/runs/${run.id}`); } catch (err) { showError(err); continue; }
    if (TERMINAL.includes(fresh.status)) finalStatus = fresh.status;
  }
  es.close();
  current = null;
  stopBtn.hidden = true;
  setButtons(false);
  progress.value = 100;
  status.textContent = `Run ${fresh.id} ${fresh.status}.`;
  try {
    const s = await api("GET", `/api/v1/runs/${run.id}/samples?max_points=4000`);
    if (s.columns.t_s && s.columns.t_s.length) onChunk(s.columns);
  } catch { /* the live data are shown already */ }
  renderMetrics(fresh);
  return fresh;
}

export async function planAndRun(sessionId, body, { title, note } = {}) {
  const run = await api("POST", `/api/v1/sessions/${sessionId}/runs`, body);
  const ok = await confirmDialog(describeRun(run), note);
  if (!ok) {
    await api("POST", `/api/v1/runs/${run.id}/stop`, {}); // a planned run is cancelled
    return null;
  }
  const confirmed = await api("POST", `/api/v1/runs/${run.id}/confirm`, {});
  return watchRun(confirmed, { title });
}

export function resumeActive(data, title) {
  if (data.active_run && ACTIVE.includes(data.active_run.status)) {
    return api("GET", `/api/v1/runs/${data.active_run.id}`).then((run) =>
      run.status === "planned"
        ? api("POST", `/api/v1/runs/${run.id}/stop`, {}).then(() => null)
        : watchRun(run, { title }));
  }
  return Promise.resolve(null);
}
