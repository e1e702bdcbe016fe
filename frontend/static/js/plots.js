// Plot helpers: every axis has its unit (the same labels as nmes.report).
export const AXES = {
  time: "time (s)", angle: "knee angle (deg)", pw: "pulse width (us)",
  angleReached: "angle reached (deg)", rmse: "RMSE (deg)", session: "session",
};

export const COLORS = { angle: "#1f77b4", ref: "#444444", pw: "#2ca02c", sim: "#ff7f0e",
                        empirical: "#9aa5b1", tuned: "#1f5fa8" };

export const CONFIG = { responsive: true, displaylogo: false };

export function twoPanelLayout(title, { durationS } = {}) {
  const x = { title: { text: AXES.time }, anchor: "y2" };
  if (durationS) x.range = [0, durationS];
  return {
    title: { text: title, font: { size: 14 } },
    height: 420, margin: { t: 40, b: 45, l: 60, r: 15 },
    legend: { orientation: "h", y: 1.12 },
    xaxis: x,
    yaxis: { title: { text: AXES.angle }, domain: [0.4, 1] },
    yaxis2: { title: { text: AXES.pw }, domain: [0, 0.3] },
  };
}

export function runTraces(cols, { reference = true, simulated = null } = {}) {
  const traces = [];
  if (reference && cols.ref_deg) {
    traces.push({ x: cols.t_s, y: cols.ref_deg, name: "reference", mode: "lines",
                  line: { dash: "dash", color: COLORS.ref }, yaxis: "y" });
  }
  traces.push({ x: cols.t_s, y: cols.angle_deg, name: "knee angle (recorded)", mode: "lines",
                line: { color: COLORS.angle }, yaxis: "y" });
  if (simulated) {
    traces.push({ x: simulated.t_s, y: simulated.angle_deg, name: "model (simulated)",
                  mode: "lines", line: { color: COLORS.sim }, yaxis: "y" });
  }
  traces.push({ x: cols.t_s, y: cols.pw_us, name: "delivered PW", mode: "lines",
                line: { color: COLORS.pw }, xaxis: "x", yaxis: "y2" });
  if (simulated && simulated.pw_us) {
    traces.push({ x: simulated.t_s, y: simulated.pw_us, name: "PW (simulated)", mode: "lines",
                  line: { color: COLORS.sim, dash: "dot" }, yaxis: "y2" });
  }
  return traces;
}

export function decimate(arr, step) {
  if (step <= 1) return arr;
  const out = [];
  for (let i = 0; i < arr.length; i += step) out.push(arr[i]);
  return out;
}
