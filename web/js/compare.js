// Finished runs overlaid on one chart: theta of each run from its first setpoint change, with
// the mean and +- one standard deviation across runs (the repeatability experiment's view).

const COLORS = ["#1f5fbf", "#1d7a3a", "#a05a00", "#6a3fb0", "#00838f", "#c2185b", "#5d4037"];

/** Parse samples.csv into {t: number[], theta: number[], theta_d: number[]}. */
export function parseSamples(text) {
  const lines = text.split("\n").filter((l) => l.length);
  if (lines.length < 2) return { t: [], theta: [], theta_d: [] };
  const header = lines[0].split(",");
  const col = (name) => header.indexOf(name);
  const [it, ith, itd] = [col("t"), col("theta"), col("theta_d")];
  const out = { t: [], theta: [], theta_d: [] };
  for (const line of lines.slice(1)) {
    const cells = line.split(",");
    if (cells.length !== header.length) continue; // a partial last line
    const t = Number(cells[it]);
    const theta = cells[ith] === "" ? NaN : Number(cells[ith]);
    out.t.push(t);
    out.theta.push(theta);
    out.theta_d.push(Number(cells[itd]));
  }
  return out;
}

/** Time of the first change of theta_d (the step), else the first sample's. */
export function stepTime(run) {
  for (let i = 1; i < run.t.length; i++) {
    if (Math.abs(run.theta_d[i] - run.theta_d[i - 1]) > 1e-9) return run.t[i];
  }
  return run.t[0] ?? 0;
}

/** Linear interpolation of (xs, ys) at x; NaN outside. */
function interp(xs, ys, x) {
  if (!xs.length || x < xs[0] || x > xs[xs.length - 1]) return NaN;
  let lo = 0;
  let hi = xs.length - 1;
  while (hi - lo > 1) {
    const mid = (lo + hi) >> 1;
    if (xs[mid] <= x) lo = mid; else hi = mid;
  }
  const span = xs[hi] - xs[lo];
  return span > 0 ? ys[lo] + ((ys[hi] - ys[lo]) * (x - xs[lo])) / span : ys[lo];
}

/** Sample standard deviation of `values`; 0 for fewer than two. */
function stdev(values) {
  if (values.length < 2) return 0;
  const m = values.reduce((a, v) => a + v, 0) / values.length;
  return Math.sqrt(values.reduce((a, v) => a + (v - m) ** 2, 0) / (values.length - 1));
}

/** Runs aligned at their steps on a common grid: {aligned, grid, curves, mean, std}. */
export function overlay(runs, dt = 0.025) {
  const aligned = runs.map((r) => {
    const t0 = stepTime(r);
    return { t: r.t.map((t) => t - t0), theta: r.theta };
  });
  const start = Math.max(...aligned.map((r) => r.t[0] ?? 0), -1);
  const end = Math.min(...aligned.map((r) => r.t[r.t.length - 1] ?? 0));
  // Grid points by index, not by adding dt: the samples sit on the same 25 ms ticks, and a summed
  // grid can drift off them in the last bits.
  const grid = [];
  for (let i = 0; start + i * dt <= end + 1e-9; i++) grid.push(start + i * dt);
  const curves = aligned.map((r) => grid.map((x) => interp(r.t, r.theta, x)));
  const mean = grid.map((_, i) => curves.reduce((a, c) => a + c[i], 0) / curves.length);
  const std = grid.map((_, i) => stdev(curves.map((c) => c[i])));
  return { aligned, grid, curves, mean, std };
}

/** Spread across runs of theta at `s` seconds after their steps; NaN where a run has no sample. */
export function spreadAt(aligned, s) {
  return stdev(aligned.map((r) => interp(r.t, r.theta, s)));
}

/** Draw the overlay on `canvas`; returns a one-line summary. */
export function drawOverlay(canvas, ids, data) {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth || 600;
  const h = Number(canvas.getAttribute("height")) || 260;
  canvas.width = Math.round(w * dpr);
  canvas.height = Math.round(h * dpr);
  canvas.style.height = `${h}px`;
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, w, h);
  const { aligned, grid, curves, mean, std } = data;
  if (!grid.length) return "the runs do not overlap in time";
  const finite = curves.flat().filter(Number.isFinite);
  let lo = Math.min(0, ...finite);
  let hi = Math.max(...finite, lo + 1e-3);
  const pad = 0.05 * (hi - lo);
  lo -= pad; hi += pad;
  const left = 48, right = 10, top = 8, bottom = 22;
  const X = (x) => left + ((x - grid[0]) / (grid[grid.length - 1] - grid[0] || 1)) * (w - left - right);
  const Y = (y) => top + (1 - (y - lo) / (hi - lo)) * (h - top - bottom);
  ctx.strokeStyle = "#d0d4da";
  ctx.fillStyle = "#5a6270";
  ctx.font = "11px monospace";
  for (let i = 0; i <= 4; i++) {
    const y = lo + ((hi - lo) * i) / 4;
    ctx.beginPath(); ctx.moveTo(left, Y(y)); ctx.lineTo(w - right, Y(y)); ctx.stroke();
    ctx.fillText(y.toFixed(3), 2, Y(y) + 4);
  }
  ctx.fillText(`${grid[0].toFixed(1)} s`, left, h - 6);
  ctx.fillText(`${grid[grid.length - 1].toFixed(1)} s`, w - right - 40, h - 6);
  // The spread: mean +- one standard deviation, shaded.
  ctx.fillStyle = "rgba(208, 2, 27, 0.18)";
  ctx.beginPath();
  grid.forEach((x, i) => ctx.lineTo(X(x), Y(mean[i] + std[i])));
  for (let i = grid.length - 1; i >= 0; i--) ctx.lineTo(X(grid[i]), Y(mean[i] - std[i]));
  ctx.closePath();
  ctx.fill();
  curves.forEach((c, k) => {
    ctx.strokeStyle = COLORS[k % COLORS.length];
    ctx.lineWidth = 1.4;
    ctx.beginPath();
    c.forEach((y, i) => (Number.isFinite(y) ? ctx.lineTo(X(grid[i]), Y(y)) : ctx.moveTo(X(grid[i]), Y(0))));
    ctx.stroke();
  });
  ctx.strokeStyle = "#d0021b";
  ctx.lineWidth = 2;
  ctx.setLineDash([6, 4]);
  ctx.beginPath();
  mean.forEach((y, i) => ctx.lineTo(X(grid[i]), Y(y)));
  ctx.stroke();
  ctx.setLineDash([]);
  const worst = Math.max(...std.filter(Number.isFinite));
  const at = (s) => spreadAt(aligned, s);
  const summary = `${ids.length} runs · std of θ at 1 s ${fmt(at(1))} rad, at 2 s ${fmt(at(2))} rad,`
    + ` largest ${fmt(worst)} rad`;
  canvas.dataset.runs = String(ids.length);
  canvas.dataset.maxStd = String(worst);
  canvas.dataset.std1s = String(at(1));
  return summary;
}

const fmt = (v) => (typeof v === "number" && Number.isFinite(v) ? v.toFixed(4) : "—");
