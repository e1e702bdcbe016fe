// The session clock of the wizard pages: time since the session started and the total
// stimulation time (finished runs from the server, plus the live run's time as it goes:
// runner.js sends "nmes:run-time" events).
const el = document.getElementById("session-clock");
if (el) {
  const started = Date.parse(el.dataset.started);
  const baseS = Number(el.dataset.stimulationS || 0);
  const live = new Map(); // run id -> seconds it has stimulated so far (not in baseS yet)
  const fmt = (s) => {
    const h = Math.floor(s / 3600), m = Math.floor((s % 3600) / 60), sec = Math.floor(s % 60);
    return `${h ? `${h}:${String(m).padStart(2, "0")}` : m}:${String(sec).padStart(2, "0")}`;
  };
  const tick = () => {
    document.getElementById("clock-elapsed").textContent = fmt(Math.max(0, (Date.now() - started) / 1000));
    let stim = baseS;
    for (const s of live.values()) stim += s;
    document.getElementById("clock-stim").textContent = fmt(stim);
  };
  window.addEventListener("nmes:run-time", (ev) => { live.set(ev.detail.runId, ev.detail.ranS); tick(); });
  tick();
  setInterval(tick, 1000);
}
