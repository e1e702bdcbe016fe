// Motor point: click (or arrow keys on) the thigh diagram to place the electrode spot.
// SVG units are mm: x = 100 - svg_x (0 = midline, + = lateral), y = 372 - svg_y (above the
// patella). A right thigh seen from the front has its lateral side on the viewer's left.
import "./app.js";

const svg = document.getElementById("thigh");
const spot = document.getElementById("spot");
const xIn = document.getElementById("x_mm");
const yIn = document.getElementById("y_mm");
const X0 = 100, Y0 = 372;

function place(xMm, yMm, { fill = true } = {}) {
  xMm = Math.max(-100, Math.min(100, Math.round(xMm)));
  yMm = Math.max(0, Math.min(360, Math.round(yMm)));
  spot.setAttribute("transform", `translate(${X0 - xMm},${Y0 - yMm})`);
  spot.hidden = false;
  spot.removeAttribute("hidden");
  spot.style.display = ""; // hidden until placed: no stray mark at the diagram's origin
  if (fill) { xIn.value = xMm; yIn.value = yMm; }
  svg.setAttribute("aria-valuetext", `x ${xMm} mm, y ${yMm} mm`);
}

svg.addEventListener("click", (ev) => {
  const pt = svg.createSVGPoint();
  pt.x = ev.clientX; pt.y = ev.clientY;
  const p = pt.matrixTransform(svg.getScreenCTM().inverse());
  place(X0 - p.x, Y0 - p.y);
});

svg.addEventListener("keydown", (ev) => {
  // on screen: left is lateral (+x), right is medial
  const moves = { ArrowLeft: [5, 0], ArrowRight: [-5, 0], ArrowUp: [0, 5], ArrowDown: [0, -5] };
  const m = moves[ev.key];
  if (!m) return;
  ev.preventDefault();
  const x = Number(xIn.value || 0), y = Number(yIn.value || 150);
  place(x + m[0], y + m[1]);
});

for (const input of [xIn, yIn]) {
  input.addEventListener("input", () => {
    if (xIn.value !== "" && yIn.value !== "") place(Number(xIn.value), Number(yIn.value), { fill: false });
  });
}

const prevEl = document.getElementById("prev-data");
const useStored = document.getElementById("use-stored");
if (prevEl && useStored) {
  const prev = JSON.parse(prevEl.textContent);
  useStored.addEventListener("click", () => {
    if (prev.x_mm !== null && prev.x_mm !== undefined) place(prev.x_mm, prev.y_mm);
    if (prev.threshold_ma !== null && prev.threshold_ma !== undefined) document.getElementById("threshold_ma").value = prev.threshold_ma;
    if (prev.description) document.getElementById("description").value = prev.description;
  });
}
