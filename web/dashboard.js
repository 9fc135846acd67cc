// The monitoring dashboard (read-only role): live state, the history of applications, plots with
// uPlot (vendored in vendor/uplot), the event log. Every viewer has its own WebSocket; nothing
// here changes the machine except the E-stop bar.
"use strict";

// The shapes of the server's messages (generated from server/schemas.py: `mothership web-types`).
/** @typedef {import("./types.js").Job} Job */
/** @typedef {import("./types.js").JobCup} JobCup */
/** @typedef {import("./types.js").Jobs} Jobs */
/** @typedef {import("./types.js").LatestSelection} LatestSelection */
/** @typedef {import("./types.js").SelectionAnswer} SelectionAnswer */
/** @typedef {import("./types.js").ExecutorEvent} ExecutorEvent */

// A job's state once it has ended: server/schemas.py FINAL_JOB_STATES (FinalJobState in types.js;
// tests/server/test_web_types.py holds the two together).
const FINAL_JOB_STATES = new Set(["done", "aborted", "fault", "interrupted"]);
const TEAT_STROKES = ["#d62728", "#c9a100", "#1f9bd1", "#c238b5"];
const ROBOT_WINDOW_S = 60;
const LOG_LIMIT = 400;

const dash = {
  robot: [[], [], [], []],      // t, x, y, z
  traces: [],                   // {t, tips: [[x, y, z] × 4], source}
  jobs: [],
  jobsTotal: 0,                 // every job the console knows (GET /jobs total); jobs holds the newest
  helloSeen: false,
  lastStateAt: 0,
  plots: {},
};
window.mothershipDashboard = dash;

// --- plots -----------------------------------------------------------------------------------

function plotWidth(id) {
  return Math.max(300, document.getElementById(id).clientWidth - 4);
}

function makePlot(id, series, { xLabel, yLabel, time = false, bars = false } = {}) {
  const opts = {
    width: plotWidth(id),
    height: 220,
    scales: { x: { time } },
    // Application numbers are whole: ticks at 1, 2, 5, 10, … only.
    axes: [time ? { label: xLabel } : { label: xLabel, incrs: [1, 2, 5, 10, 20, 50, 100, 200, 500] }, { label: yLabel }],
    series: [{ label: xLabel }, ...series.map((s) => Object.assign({ width: 1.5, points: { show: !time } }, s))],
    legend: { live: true },
  };
  if (bars && uPlot.paths && uPlot.paths.bars) {
    for (const s of opts.series.slice(1)) s.paths = uPlot.paths.bars({ size: [0.35, 40] });
  }
  const data = [[], ...series.map(() => [])];
  return new uPlot(opts, data, document.getElementById(id));
}

function createPlots() {
  dash.plots.robot = makePlot("plot-robot", [
    { label: "x", stroke: "#d62728" }, { label: "y", stroke: "#2ca02c" }, { label: "z", stroke: "#1f77b4" },
  ], { xLabel: "time", yLabel: "mm", time: true });
  dash.plots.cycle = makePlot("plot-cycle", [
    { label: "job duration", stroke: "#1f77b4" }, { label: "cups-on time", stroke: "#ff7f0e" },
  ], { xLabel: "application #", yLabel: "s" });
  dash.plots.error = makePlot("plot-error", [1, 2, 3, 4].map((n) => ({ label: `cup ${n}`, stroke: TEAT_STROKES[n - 1] })),
    { xLabel: "application #", yLabel: "mm" });
  dash.plots.tracker = makePlot("plot-tracker", [1, 2, 3, 4].map((n) => ({ label: `teat ${n}`, stroke: TEAT_STROKES[n - 1] })),
    { xLabel: "time", yLabel: "mm", time: true });
  window.addEventListener("resize", () => {
    for (const [name, plot] of Object.entries(dash.plots)) plot.setSize({ width: plotWidth(`plot-${name}`), height: 220 });
  });
}

function redrawRobot() {
  const [t] = dash.robot;
  const cutoff = Date.now() / 1000 - ROBOT_WINDOW_S;
  let drop = 0;
  while (drop < t.length && t[drop] < cutoff) drop++;
  if (drop) for (const column of dash.robot) column.splice(0, drop);
  dash.plots.robot.setData(dash.robot);
}

function redrawTracker() {
  const axis = Number(document.getElementById("trace-axis").value);
  const traces = dash.traces.slice(-2000);
  const data = [traces.map((p) => p.t)];
  for (let i = 0; i < 4; i++) data.push(traces.map((p) => (p.tips[i] ? p.tips[i][axis] : null)));
  dash.plots.tracker.setData(data);
}

function addTrace(tips, source, t = Date.now() / 1000) {
  if (!Array.isArray(tips) || tips.length !== 4) return;
  const clean = tips.map((p) => (Array.isArray(p) && p.length === 3 && p.every(Number.isFinite) ? p : null));
  if (clean.every((p) => p === null)) return;
  dash.traces.push({ t, tips: clean, source });
  if (dash.traces.length > 5000) dash.traces.splice(0, dash.traces.length - 5000);
}

// --- jobs ------------------------------------------------------------------------------------

/** @param {Job} job @returns {number | null} s of the console's clock from asked for to ended */
function jobDuration(job) {
  return Number.isFinite(job.ended_s) && Number.isFinite(job.created_s) ? job.ended_s - job.created_s : null;
}

/** @param {Job} job @returns {(JobCup | undefined)[]} cups 1–4 */
function cupsOf(job) {
  return [1, 2, 3, 4].map((n) => (job.cups || []).find((c) => c.cup === n));
}

// Per cup, the horizontal distance (mm) of its opening from the teat's true tip at the top of the rise
// (a simulation's figure: server/executor/cups.py `placement_errors`, rows {cup, horizontal_mm, ...}).
/** @param {Job} job @returns {(number | null)[]} */
function placementErrors(job) {
  const errors = job.placement_error_mm || [];
  return [1, 2, 3, 4].map((n) => {
    const row = errors.find((e) => e.cup === n);
    return row && Number.isFinite(row.horizontal_mm) ? row.horizontal_mm : null;
  });
}

/** @param {Job} job */
function jobFaults(job) {
  const parts = [];
  if (job.reason) parts.push(job.reason);
  for (const r of job.reasons || []) if (r !== job.reason) parts.push(r);
  if (job.stop) parts.push(`stopped: ${job.stop.source}`); // the E-stop's report (server/executor/estop.py)
  return parts.join("; ");
}

/** @param {Job} job */
function jobStarted(job) {
  return Number.isFinite(job.created_s) ? `t = ${job.created_s.toFixed(1)} s` : "—";
}

function renderJobs() {
  const body = document.querySelector("#jobs tbody");
  body.replaceChildren();
  const jobs = dash.jobs;
  for (const job of [...jobs].reverse()) {
    const cups = cupsOf(job).map((cup) => {
      const text = cup ? cup.state : "—";
      return el("td", { class: text === "attached" ? "good" : text === "dropped" || text === "held" ? "bad" : "", text });
    });
    const state = job.state;
    body.append(el("tr", {},
      el("td", { text: job.job_id }),
      el("td", { text: jobStarted(job) }),
      el("td", { text: job.cow_tag ?? "—" }),
      el("td", { class: "num", text: fmt(jobDuration(job), 2) }),
      el("td", { class: "num", text: fmt(job.cups_on_time_s, 2) }),
      el("td", { class: state === "done" ? "good" : FINAL_JOB_STATES.has(state) ? "bad" : "", text: state }),
      ...cups,
      el("td", { text: jobFaults(job) })));
  }
  const finished = jobs.filter((j) => FINAL_JOB_STATES.has(j.state));
  const index = finished.map((_, i) => i + 1);
  dash.plots.cycle.setData([index, finished.map((j) => jobDuration(j)), finished.map((j) => (Number.isFinite(j.cups_on_time_s) ? j.cups_on_time_s : null))]);
  const errors = finished.map(placementErrors);
  dash.plots.error.setData([index, ...[0, 1, 2, 3].map((c) => errors.map((e) => e[c]))]);
}

// The list: the newest JOBS_SHOWN jobs, read whole when the page loads, after a reconnection and on
// "refresh"; then each job that an event names is read alone (GET /jobs/{id}), 300 ms after its event, and
// merged in. The bus loses no job event (server/events.py), so no poll: twenty open dashboards cost the
// console one small request each per job event, not the whole list every 10 s (the soak bench measured that
// list, 52 KB after nine jobs, as the tail of every /state request's latency).
const JOBS_SHOWN = 100;

async function loadJobs() {
  const status = document.getElementById("jobs-status");
  try {
    /** @type {Jobs} */
    const answer = await api("GET", `/jobs?limit=${JOBS_SHOWN}`);
    dash.jobs = answer.jobs;
    dash.jobsTotal = answer.total;
    showJobs();
  } catch (e) {
    status.textContent = e.status === 503 ? "no executor in this build" : `cannot list jobs: ${e.message}`;
    status.className = "status bad";
  }
}

function showJobs() {
  const status = document.getElementById("jobs-status");
  dash.jobs.sort((a, b) => (a.created_s ?? 0) - (b.created_s ?? 0));
  const total = Math.max(dash.jobsTotal ?? 0, dash.jobs.length);
  const shown = total > dash.jobs.length ? ` (the newest ${dash.jobs.length} shown)` : "";
  status.textContent = `${total} application${total === 1 ? "" : "s"}${shown}`;
  status.className = "status";
  renderJobs();
}

/** @param {string} jobId */
async function loadJob(jobId) {
  try {
    /** @type {Job} */
    const job = await api("GET", `/jobs/${encodeURIComponent(jobId)}`);
    const at = dash.jobs.findIndex((j) => j.job_id === job.job_id);
    if (at >= 0) dash.jobs[at] = job;
    else {
      dash.jobs.push(job);
      dash.jobsTotal = (dash.jobsTotal ?? 0) + 1;
      if (dash.jobs.length > JOBS_SHOWN) dash.jobs.splice(0, dash.jobs.length - JOBS_SHOWN);
    }
    showJobs();
  } catch (e) {
    if (e.status === 404) return; // not this console's (a job id from before a restart)
    loadJobsSoon();
  }
}

let jobsTimer = null;
function loadJobsSoon() {
  clearTimeout(jobsTimer);
  jobsTimer = setTimeout(loadJobs, 300);
}

const jobTimers = new Map();
/** @param {string | null | undefined} jobId */
function loadJobSoon(jobId) {
  if (!jobId) return;
  clearTimeout(jobTimers.get(jobId));
  jobTimers.set(jobId, setTimeout(() => { jobTimers.delete(jobId); loadJob(jobId); }, 300));
}

/** The newest job in the list, if it has not ended (an E-stop or a reset changes it). */
function runningJobId() {
  const last = dash.jobs[dash.jobs.length - 1];
  return last && !FINAL_JOB_STATES.has(last.state) ? last.job_id : null;
}

// --- live state ------------------------------------------------------------------------------

function deg(rad) { return Number.isFinite(rad) ? (rad * 180 / Math.PI).toFixed(1) : "—"; }

/** @param {import("./types.js").State} s */
function renderState(s) {
  dash.lastStateAt = Date.now();
  renderRecovery(s.recovery); // recovery.js: after a restart that found an interrupted job
  const rows = [];
  const robot = s.robot || {};
  rows.push(["robot toolplate (mm)", robot.xyz_mm ? robot.xyz_mm.map((x) => fmt(x, 1)).join(", ") : robot.error || "—"]);
  rows.push(["robot moving", robot.moving === undefined ? "—" : robot.moving ? "yes" : "no"]);
  const effector = s.effector || {};
  rows.push(["linear axes (mm)", effector.linear_mm ? effector.linear_mm.map((x) => fmt(x, 1)).join(", ") : effector.linear_error || "—"]);
  rows.push(["arm angles θ (°)", effector.theta_rad ? effector.theta_rad.map(deg).join(", ") : effector.servo_error || "—"]);
  const vacuum = s.vacuum || {};
  rows.push(["vacuum outputs", Object.entries(vacuum).map(([k, v]) => `${k}: ${v ? "on" : "off"}`).join(", ") || "—"]);
  const cups = Array.isArray(s.cups) ? s.cups : [];
  rows.push(["cups", cups.map((c, i) => `${c.cup ?? i + 1}: ${c.state ?? "?"}${c.teat ? ` (teat ${c.teat})` : ""}`).join(", ") || "—"]);
  const job = s.job;
  rows.push(["job", job ? `${job.job_id} ${job.state}` : "none"]);
  const estop = s.estop;
  rows.push(["E-stop", estop.latched ? `LATCHED (${estop.source || "?"}, ${estop.at || ""})` : "clear"]);
  rows.push(["cow in stall", s.cow ?? "—"]);
  const cams = s.cameras;
  // idle: nobody streams, selects or tracks, so the console does not grab (or render) frames
  const rate = cams.idle ? "idle (no viewer)" : `${fmt(cams.fps, 1)} frames/s`;
  rows.push(["cameras", `${rate} · frame ${cams.latest_frame_id ?? "—"}${cams.frozen ? ` · FROZEN at ${cams.frozen_frame_id}` : ""}`]);
  const faults = Array.isArray(s.faults) ? s.faults : [];
  rows.push(["recent faults", faults.length ? faults.slice(-3).map((f) => (typeof f === "string" ? f : `${f.source || ""}: ${String(f.message || "").slice(0, 120)}`)).join(" | ") : "none"]);
  const list = document.getElementById("live");
  list.replaceChildren(...rows.flatMap(([k, v]) => [el("dt", { text: k }), el("dd", { text: v })]));
  estopBar.show(Boolean(estop.latched));
  renderDevices(s);

  if (robot.xyz_mm && robot.xyz_mm.length === 3) {
    const t = Date.now() / 1000;
    dash.robot[0].push(t);
    for (let i = 0; i < 3; i++) dash.robot[i + 1].push(robot.xyz_mm[i]);
  }
  // the console's teat tracker (server/teat_tracking.py): its latest estimate's tips_mm
  if (s.tracker) addTrace(s.tracker.tips_mm, "tracker");
}

// --- devices (issue 19): each one's state, Reconnect, Home axes, and what stops Apply ----------

function renderDevices(s) {
  showDevices(s);
  const body = document.querySelector("#devices-table tbody");
  if (!body || !s.devices) return;
  const operator = ["", "operator", "admin"].includes(sessionRole());
  body.replaceChildren(...Object.entries(s.devices).map(([name, d]) => {
    const button = el("button", { type: "button", class: "reconnect", "data-device": name,
      title: `Close and open ${name} now (operator role); disconnected devices are also retried by themselves` }, "Reconnect");
    button.hidden = !operator;
    const retry = d.state === "disconnected" && Number.isFinite(d.retry_in_s) ? ` (next try in ${fmt(d.retry_in_s, 0)} s)` : "";
    return el("tr", {},
      el("td", { text: name }),
      el("td", { class: d.state === "connected" ? "good" : "bad", text: d.state + retry }),
      el("td", { text: d.port || "—" }),
      el("td", { text: d.since ? new Date(d.since).toLocaleTimeString() : "—" }),
      el("td", { text: d.error ? `${d.error}${d.fix ? ` — fix: ${d.fix}` : ""}` : "" }),
      el("td", {}, button));
  }));
  const bringup = s.bringup;
  const calibration = s.calibration || {};
  const blockers = Array.isArray(s.apply_blockers) ? s.apply_blockers : [];
  const rows = [
    ["axes", `${bringup.state || "?"}${bringup.error ? ` — ${bringup.error}` : ""}`],
    ["calibration", calibration.active === false ? `none — ${calibration.error || ""}` : calibration.stale ? "stale camera→robot transform" : "active"],
    ["Apply", blockers.length ? `refused: ${blockers.map((b) => b.message).join(" | ")}` : "ready"],
  ];
  document.getElementById("readiness").replaceChildren(...rows.flatMap(([k, v]) => [el("dt", { text: k }), el("dd", { text: v })]));
}

async function devicesAction(path, label) {
  const status = document.getElementById("devices-status");
  status.textContent = `${label}…`;
  status.className = "status";
  try {
    await api("POST", path);
    status.textContent = `${label}: ok`;
    status.className = "status good";
  } catch (e) {
    status.textContent = `${label}: ${e.message}`;
    status.className = "status bad";
  }
  try { renderState(await api("GET", "/state")); } catch (e) { /* the socket brings it */ }
}

// --- the event log ---------------------------------------------------------------------------

function summarise(type, data) {
  if (data == null) return "";
  if (type === "selection") {
    // robot_mm is each teat's final estimate; a teat not triangulated as clicked says why (pattern, repaired)
    const tips = (data.teats || []).map((t) => `${t.id}${t.source && t.source !== "stereo" ? ` (${t.source})` : ""}: `
      + `${(t.robot_mm || []).map((x) => fmt(x, 1)).join(", ")}`).join(" | ");
    return `frame ${data.frame_id} · ${tips} · ${data.usable ? "usable" : "no valid plan"}`;
  }
  if (type === "job") {
    /** @type {ExecutorEvent} */
    const event = data;
    return [event.job_id, event.type, event.step, event.state, event.result, event.reason]
      .filter((x) => x !== undefined && x !== null && x !== "").join(" · ");
  }
  // the console's fault {source, message} or the executor's fault event {reason}
  if (type === "fault") return "message" in data ? `${data.source}: ${data.message}` : `executor: ${data.reason}`;
  if (type === "device") return `${data.name}: ${data.was} → ${data.state}${data.error ? ` · ${data.error}` : ""}`;
  if (type === "estop") return `E-STOP by ${data.source || "?"}${data.errors && data.errors.length ? ` · errors: ${data.errors.join("; ")}` : ""}`;
  const text = JSON.stringify(data);
  return text.length > 240 ? `${text.slice(0, 240)}…` : text;
}

function logEvent(message) {
  const type = String(message.type || "?");
  const list = document.getElementById("log");
  const time = typeof message.t === "number" ? new Date(message.t * 1000) : new Date();
  const item = el("li", { class: type }, `${time.toLocaleTimeString()}  ${type.padEnd(9)} ${summarise(type, message.data)}`);
  list.prepend(item);
  while (list.children.length > LOG_LIMIT) list.lastChild.remove();
}

// --- events ----------------------------------------------------------------------------------

const estopBar = wireEstop(() => {});

function onEvent(message) {
  const type = message.type;
  const data = message.data;
  if (type === "state") { renderState(data); return; }
  if (type === "hello") {
    if (dash.helloSeen) loadJobsSoon(); // a reconnection: what ended while the socket was down
    dash.helloSeen = true;
    if (data && data.role) document.getElementById("role").textContent = `role: ${data.role}`;
    if (data && data.state) renderState(data.state);
    for (const old of (data && data.recent) || []) if (old && old.type !== "state") logEvent(old);
    return;
  }
  logEvent(message);
  if (type === "selection") {
    /** @type {SelectionAnswer} */
    const answer = data;
    addTrace(answer.teats.map((t) => t.robot_mm), "selection", message.t ?? undefined);
    redrawTracker();
  }
  if (type === "job" && ["job_finished", "job_started", "abort", "fault"].includes(data.type)) loadJobSoon(data.job_id);
  if (type === "estop" || type === "reset") loadJobSoon(runningJobId());
  if (type === "reset") estopBar.show(false);
}

async function start() {
  document.getElementById("jobs-refresh").addEventListener("click", loadJobs);
  document.getElementById("devices-table").addEventListener("click", (event) => {
    const name = event.target && event.target.dataset && event.target.dataset.device;
    if (name) devicesAction(`/devices/${encodeURIComponent(name)}/reconnect`, `reconnect ${name}`);
  });
  document.getElementById("home-axes").addEventListener("click", () => devicesAction("/bringup", "home axes"));
  document.getElementById("home-axes").hidden = !["", "operator", "admin"].includes(sessionRole());
  document.getElementById("trace-axis").addEventListener("change", redrawTracker);
  createPlots();
  if (!(await fillTopbar())) return;
  try {
    /** @type {LatestSelection} */
    const latest = await api("GET", "/teats");
    if (latest.selection_id !== null) addTrace(latest.teats.map((t) => t.robot_mm), "selection");
  } catch (e) { /* no selection yet */ }
  try { renderState(await api("GET", "/state")); } catch (e) { /* the socket will bring it */ }
  redrawTracker();
  loadJobs();
  connectEvents(onEvent, setEventsStatus);
  setInterval(() => {
    redrawRobot();
    const age = (Date.now() - dash.lastStateAt) / 1000;
    const pill = document.getElementById("state-age");
    pill.textContent = dash.lastStateAt ? `${age.toFixed(1)} s old` : "no state yet";
    pill.className = `pill ${age < 3 ? "good" : "off"}`;
  }, 500);
}

start();
