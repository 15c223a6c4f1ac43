// Safety and record health, shown while they last: input saturation, theta
// outside the profile's envelope, setpoints the chambers cannot hold, and a run that stopped
// being written (disk full, folder deleted, read-only). Reads GET /api/status once a second.
import * as api from "./api.js";

const POLL_MS = 1000;

function item(kind, text) {
  const li = document.createElement("li");
  li.dataset.kind = kind;
  li.textContent = text;
  return li;
}

function fmt(x, digits = 3) {
  return typeof x === "number" && Number.isFinite(x) ? x.toPrecision(digits) : "—";
}

/** The warnings the status holds now, each [kind, text]. */
export function safetyItems(st) {
  const out = [];
  const rec = st?.recorder;
  if (rec?.problem) out.push(["recorder", `Recording: ${rec.problem}`]);
  else if (rec?.last_failure) {
    const f = rec.last_failure;
    out.push(["recorder", `Run ${f.run_id} is incomplete: ${f.reason} (at ${f.at}, ${f.rows_kept} rows kept)`]);
  }
  const sat = st?.saturation;
  if (sat) {
    const t = typeof sat.since_s === "number" ? ` since t = ${sat.since_s.toFixed(1)} s` : "";
    out.push(["saturation", `Input saturated (${sat.kind})${t}: the law asks u = ${fmt(sat.requested_u)} N m, the chambers give ${fmt(sat.applied_u)} N m`]);
  }
  const env = st?.envelope;
  if (env && env.outside_ticks > 0) {
    out.push(["envelope", `θ outside the safe range [${fmt(env.theta_min_rad)}, ${fmt(env.theta_max_rad)}] rad for ${env.outside_ticks} tick(s); FAULT at ${env.fault_after_ticks}`]);
  }
  for (const w of st?.setpoint?.warnings ?? []) out.push(["setpoint", `Setpoint: ${w}`]);
  return out;
}

let lastKey = "";

function render(st) {
  const banner = document.querySelector('[data-testid="safety"]');
  if (!banner) return;
  const items = safetyItems(st);
  const key = JSON.stringify(items);
  if (key === lastKey) return;
  lastKey = key;
  const list = banner.querySelector("ul");
  list.replaceChildren(...items.map(([kind, text]) => item(kind, text)));
  banner.hidden = items.length === 0;
  banner.dataset.kinds = items.map(([kind]) => kind).join(" ");
}

async function poll() {
  try {
    render(await api.get("/api/status"));
  } catch {
    // The connection indicator (app.js) says when the daemon is away.
  }
}

poll();
setInterval(poll, POLL_MS);
