// The calibration page (issue 7, "In the console"): live feeds with the detected board drawn over
// them, captures with thumbnails and per-view errors, the stereo calibration with a progress bar
// fed by the "calibration" WS events, the Table 3.1 results and Figs. 3.8–3.10, save / activate /
// compare / import / export, and the camera→robot re-fit (the stale banner offers it).
"use strict";

const cal = {
  status: null,
  captures: [],
  perView: {},          // capture_id -> {left_px, right_px} of the last run
  tasks: {},            // run_id -> kind (auto_capture | stereo | camera_robot)
  lastRun: null,        // the last finished stereo run's JSON
  detectTimer: null,
  clicks: { left: null, right: null },   // the operator's click on the marker, image pixels, per camera
};
window.mothershipCalibration = cal;

const BAR_FOR_KIND = { auto_capture: "capture-progress", stereo: "run-progress", camera_robot: "refit-progress" };
const STATUS_FOR_KIND = { auto_capture: "capture-status", stereo: "run-status", camera_robot: "refit-status" };

function setProgress(id, fraction, text, failed = false) {
  const node = document.getElementById(id);
  const percent = Math.round(100 * Math.max(0, Math.min(1, fraction || 0)));
  node.querySelector(".bar").style.width = `${percent}%`;
  node.querySelector(".label").textContent = `${percent}%${text ? ` · ${text}` : ""}`;
  node.setAttribute("aria-valuenow", String(percent));
  node.classList.toggle("failed", failed);
}

function say(id, text, kind = "") {
  const node = document.getElementById(id);
  node.textContent = text;
  node.className = `status ${kind}`;
}

// --- status and the stale banner ---------------------------------------------------------------

async function loadStatus() {
  const status = await api("GET", "/calibration");
  cal.status = status;
  // No active calibration (the console started without its file, issue 19): this page is how one is made.
  const active = document.getElementById("active");
  active.textContent = status.active == null ? "active: none — capture, run, save, then activate one" : `active: ${status.active}`;
  active.className = `pill${status.active == null ? " bad" : ""}`;
  active.title = status.calibration_error || "";
  document.getElementById("board").textContent = `board ${status.board} inner corners, ${status.square_mm} mm squares`;
  document.getElementById("stale-banner").hidden = !status.stale;
  document.getElementById("sim-tools").hidden = !status.sim;
  // No camera→robot transform: the re-fit can only start from the operator's click on the marker.
  const noTransform = status.T_robot_camera === null;
  document.getElementById("refit-no-transform").hidden = !noTransform;
  if (noTransform) document.getElementById("refit-click-mode").checked = true;
  renderSaved(status.saved, status.active);
  return status;
}

// --- live feeds and the detection overlay ------------------------------------------------------

function startFeeds() {
  for (const cam of ["left", "right"]) {
    document.querySelector(`#cal-${cam} img`).src = `${API}/cameras/${cam}/stream`;
  }
  const tick = async () => {
    for (const cam of ["left", "right"]) {
      try { drawDetection(cam, await api("GET", `/calibration/detect?cam=${cam}`)); }
      catch (e) { if (e.status === 401) return; }
    }
    cal.detectTimer = setTimeout(tick, 1000);
  };
  tick();
}

function drawDetection(cam, detection) {
  const figure = document.getElementById(`cal-${cam}`);
  const svg = figure.querySelector("svg");
  const [w, h] = detection.image_size_px;
  svg.setAttribute("viewBox", `0 0 ${w} ${h}`);
  svg.replaceChildren();
  const pill = figure.querySelector(".det");
  if (detection.found) {
    const ns = "http://www.w3.org/2000/svg";
    const line = document.createElementNS(ns, "polyline");
    line.setAttribute("points", detection.corners.map(([u, v]) => `${u},${v}`).join(" "));
    line.setAttribute("fill", "none"); line.setAttribute("stroke", "#39c36b"); line.setAttribute("stroke-width", "2");
    svg.append(line);
    for (const [u, v] of detection.corners) {
      const dot = document.createElementNS(ns, "circle");
      dot.setAttribute("cx", u); dot.setAttribute("cy", v); dot.setAttribute("r", "6");
      dot.setAttribute("fill", "none"); dot.setAttribute("stroke", "#ffd21f"); dot.setAttribute("stroke-width", "2");
      svg.append(dot);
    }
    pill.textContent = `board found (${detection.corners.length} corners)`;
    pill.className = "det pill good";
  } else {
    pill.textContent = "no board";
    pill.className = "det pill off";
    pill.title = detection.reason || "";
  }
  drawClick(cam);
}

// --- the operator's click on the marker (camera→robot start with no transform) --------------------

function clickMode() {
  return document.getElementById("refit-click-mode").checked;
}

function imageSize() {
  return (cal.status && cal.status.image_size_px) || [1360, 1024];
}

function drawClick(cam) {
  const svg = document.querySelector(`#cal-${cam} svg`);
  svg.querySelectorAll(".marker-click").forEach((node) => node.remove());
  const click = cal.clicks[cam];
  if (!click) return;
  if (!svg.getAttribute("viewBox")) svg.setAttribute("viewBox", `0 0 ${imageSize()[0]} ${imageSize()[1]}`);
  const ns = "http://www.w3.org/2000/svg";
  const [u, v] = click;
  for (const [x1, y1, x2, y2] of [[u - 18, v, u + 18, v], [u, v - 18, u, v + 18]]) {
    const line = document.createElementNS(ns, "line");
    line.setAttribute("class", "marker-click");
    line.setAttribute("x1", x1); line.setAttribute("y1", y1); line.setAttribute("x2", x2); line.setAttribute("y2", y2);
    line.setAttribute("stroke", "#ff4fd8"); line.setAttribute("stroke-width", "3");
    svg.append(line);
  }
}

function showClicks() {
  const text = ["left", "right"].map((cam) => {
    const c = cal.clicks[cam];
    return `${cam} ${c ? `(${c[0].toFixed(1)}, ${c[1].toFixed(1)})` : "—"}`;
  }).join(", ");
  document.getElementById("refit-clicks").textContent = text;
}

function onFeedClick(cam, event) {
  if (!clickMode()) return;
  const img = event.currentTarget;
  const rect = img.getBoundingClientRect();
  const [w, h] = imageSize();
  const u = Math.min(w - 1, Math.max(0, (event.clientX - rect.left) * (w / rect.width)));
  const v = Math.min(h - 1, Math.max(0, (event.clientY - rect.top) * (h / rect.height)));
  cal.clicks[cam] = [u, v];
  drawClick(cam);
  showClicks();
}

function refitBody() {
  const body = { points: Number(document.getElementById("refit-points").value),
    visits: Number(document.getElementById("refit-visits").value) };
  if (clickMode()) {
    if (!cal.clicks.left || !cal.clicks.right) return { error: "click the marker's dot in both images first" };
    body.click = { left: cal.clicks.left, right: cal.clicks.right };
  }
  return body;
}

// --- captures ------------------------------------------------------------------------------------

async function loadCaptures() {
  cal.captures = (await api("GET", "/calibration/captures")).captures;
  renderCaptures();
}

function renderCaptures() {
  const box = document.getElementById("thumbs");
  box.replaceChildren(...cal.captures.map((capture) => {
    const errors = cal.perView[capture.capture_id];
    const worst = errors ? Math.max(errors.left_px, errors.right_px) : null;
    const remove = el("button", { type: "button", title: "Delete this capture", text: "×" });
    remove.addEventListener("click", async () => {
      try { await api("DELETE", `/calibration/captures/${capture.capture_id}`); await loadCaptures(); }
      catch (e) { say("capture-status", `delete refused: ${e.message}`, "bad"); }
    });
    return el("div", { class: "thumb", "data-capture": String(capture.capture_id) },
      el("img", { src: `${API}/calibration/${capture.thumb}`, alt: `capture ${capture.capture_id}` }),
      el("div", { class: "meta" }, el("span", { text: `#${capture.capture_id} · ${capture.source}` }),
        el("span", { class: `err${worst !== null && worst > 3 * (cal.lastRun ? cal.lastRun.result.rms_px : 1) ? " high" : ""}`,
          text: errors ? `L ${fmt(errors.left_px, 3)} · R ${fmt(errors.right_px, 3)} px` : "" }),
        remove));
  }));
  document.getElementById("capture-count").textContent = String(cal.captures.length);
}

async function captureNow() {
  try {
    const capture = await api("POST", "/calibration/captures", {});
    say("capture-status", `captured #${capture.capture_id}`, "good");
    await loadCaptures();
  } catch (e) {
    say("capture-status", `not captured: ${e.message}`, "bad");
  }
}

// --- background tasks (auto-capture, calibration, re-fit) ---------------------------------------

async function startTask(kind, path, body) {
  const bar = BAR_FOR_KIND[kind];
  setProgress(bar, 0, "starting");
  try {
    const task = await api("POST", path, body);
    cal.tasks[task.run_id] = kind;
    say(STATUS_FOR_KIND[kind], "running…");
    pollTask(task.run_id);
    return task;
  } catch (e) {
    setProgress(bar, 0, "", true);
    say(STATUS_FOR_KIND[kind], `refused: ${e.message}`, "bad");
    return null;
  }
}

// The WS events move the bar; polling is the fallback (a missed event, a reconnect) and the end.
async function pollTask(runId) {
  for (;;) {
    let task;
    try { task = await api("GET", `/calibration/runs/${runId}`); } catch (e) { return; }
    onTask(task);
    if (task.status !== "running") return;
    await new Promise((resolve) => setTimeout(resolve, 700));
  }
}

function onTask(task) {
  const kind = task.kind || cal.tasks[task.run_id];
  if (!BAR_FOR_KIND[kind]) return;
  cal.tasks[task.run_id] = kind;
  if (task.status === "running") {
    setProgress(BAR_FOR_KIND[kind], task.progress, task.message);
    return;
  }
  if (cal.tasks[`done-${task.run_id}`]) return;
  cal.tasks[`done-${task.run_id}`] = true;
  if (task.status === "failed") {
    setProgress(BAR_FOR_KIND[kind], task.progress, "failed", true);
    say(STATUS_FOR_KIND[kind], `failed: ${task.error}`, "bad");
    return;
  }
  setProgress(BAR_FOR_KIND[kind], 1, "done");
  if (kind === "auto_capture") {
    const refused = task.result.refused.length;
    say("capture-status", `captured ${task.result.captured.length} pairs${refused ? `, ${refused} refused` : ""}`, "good");
    loadCaptures();
  } else if (kind === "stereo") {
    showRun(task);
  } else if (kind === "camera_robot") {
    showRefit(task);
    loadStatus();
  }
}

// --- results ---------------------------------------------------------------------------------------

function pm(values, stds, digits) {
  return values.map((v, i) => `${fmt(v, digits)}${stds && Number.isFinite(stds[i]) ? ` ± ${fmt(stds[i], digits)}` : ""}`).join(", ");
}

function showRun(task) {
  cal.lastRun = task;
  const result = task.result;
  cal.perView = {};
  for (const view of result.per_view_rms_px) cal.perView[view.capture_id] = view;
  renderCaptures();
  document.getElementById("results").hidden = false;
  document.getElementById("rms").textContent = `${fmt(result.rms_px, 4)} px`;
  document.getElementById("views").textContent = String(result.views);
  document.getElementById("dropped").textContent = result.dropped_views.length ? `(dropped: ${result.dropped_views.join(", ")})` : "";
  const t = result.table_3_1;
  const rows = [
    ["focal length fc (px)", pm(t.left.fc_px, t.left.fc_std_px, 2), pm(t.right.fc_px, t.right.fc_std_px, 2)],
    ["principal point cc (px)", pm(t.left.cc_px, t.left.cc_std_px, 2), pm(t.right.cc_px, t.right.cc_std_px, 2)],
    ["skew alpha_c", pm([t.left.alpha_c], [t.left.alpha_c_std], 5), pm([t.right.alpha_c], [t.right.alpha_c_std], 5)],
    ["distortion kc", pm(t.left.kc, t.left.kc_std, 4), pm(t.right.kc, t.right.kc_std, 4)],
    ["image size (px)", t.left.image_size_px.join(" × "), t.right.image_size_px.join(" × ")],
    ["rotation om (rad)", pm(t.om_rad, t.om_std_rad, 5), ""],
    ["translation T (mm)", pm(t.T_mm, t.T_std_mm, 3), `baseline ${fmt(t.baseline_mm, 2)} mm`],
    ["RMS (px): stereo / mono", fmt(t.rms_px, 4), `${fmt(t.mono_rms_px[0], 4)} / ${fmt(t.mono_rms_px[1], 4)}`],
  ];
  document.querySelector("#results-table tbody").replaceChildren(...rows.map(([name, left, right]) =>
    el("tr", {}, el("td", { text: name }), el("td", { class: "num", text: left }), el("td", { class: "num", text: right }))));
  document.getElementById("plots").replaceChildren(...result.plots.map((plot) =>
    el("img", { src: `${API}/calibration/runs/${task.run_id}/${plot}`, alt: plot })));
  say("run-status", `calibrated from ${result.views} pairs: RMS ${fmt(result.rms_px, 4)} px`, "good");
}

function showRefit(task) {
  const rigid = task.result.rigid;
  const ortho = Math.max(...rigid.orthogonality_errors.map(Math.abs));
  const r = task.result;
  say("refit-status", `re-fitted from ${r.points} positions × ${r.visits} visits and saved into ${r.saved_as}`, "good");
  const kv = document.getElementById("refit-kv");
  const rows = [];
  if (r.marker) rows.push(el("dt", { text: "marker snaps" }),
    el("dd", { text: `${r.marker.accepted} measured, ${r.marker.rejected} rejected (snap failed or epipolar error); ${r.rejected.length} positions dropped` }));
  if (r.sim_check) {
    const c = r.sim_check;
    rows.push(
      el("dt", { text: "tips vs robot-realised truth (acceptance)", title: c.what }),
      el("dd", { text: `median ${fmt(c.robot_mm.median, 3)} mm, p95 ${fmt(c.robot_mm.p95, 3)} mm — what cup placement sees`, id: "refit-robot-truth" }),
      el("dt", { text: "tips vs simulated world frame", title: c.what }),
      el("dd", { text: `median ${fmt(c.world_mm.median, 3)} mm, p95 ${fmt(c.world_mm.p95, 3)} mm (includes the robot's Table 5.4 mean error ${c.robot_mean_error_mm.map((v) => fmt(v, 2)).join(", ")} mm, invisible to a robot-referenced fit)` }));
  }
  kv.replaceChildren(...rows,
    el("dt", { text: "residual RMS" }), el("dd", { text: `${fmt(rigid.rms_mm, 3)} mm` }),
    el("dt", { text: "orthogonality error" }), el("dd", { text: ortho.toExponential(1) }),
    el("dt", { text: "thesis's least squares" }), el("dd", { text: `${fmt(task.result.affine.rms_mm, 3)} mm RMS, orthogonality ${Math.max(...task.result.affine.orthogonality_errors.map(Math.abs)).toExponential(1)}` }),
    el("dt", { text: "camera position (robot, mm)" }), el("dd", { text: rigid.T_robot_camera.slice(0, 3).map((r) => fmt(r[3], 1)).join(", ") }));
}

// --- saved calibrations ----------------------------------------------------------------------------

function renderSaved(saved, active) {
  const body = document.querySelector("#saved tbody");
  body.replaceChildren(...saved.map((entry) => {
    const actions = el("td", { class: "row" });
    const activate = el("button", { type: "button", text: entry.name === active ? "active" : "Activate" });
    activate.disabled = entry.name === active;
    activate.addEventListener("click", async () => {
      try { await api("POST", `/calibration/saved/${encodeURIComponent(entry.name)}/activate`); say("saved-status", `${entry.name} is active: re-fit the camera→robot transform`, "warn"); }
      catch (e) { say("saved-status", `activate refused: ${e.message}`, "bad"); }
      loadStatus();
    });
    const compare = el("button", { type: "button", text: "Compare with active" });
    compare.disabled = entry.name === active;
    compare.addEventListener("click", () => compareWith(entry.name));
    actions.append(activate, compare,
      el("a", { href: `${API}/calibration/saved/${encodeURIComponent(entry.name)}/export.yaml`, text: "YAML" }),
      el("a", { href: `${API}/calibration/saved/${encodeURIComponent(entry.name)}/export.mat`, text: ".mat" }));
    return el("tr", { "data-name": entry.name }, el("td", { text: entry.name }), el("td", { text: entry.source }), actions);
  }));
}

async function compareWith(name) {
  try {
    const result = await api("GET", `/calibration/compare?a=${encodeURIComponent(cal.status.active)}&b=${encodeURIComponent(name)}`);
    document.getElementById("compare").hidden = false;
    document.getElementById("compare-names").textContent = `${result.a} vs ${result.b}`;
    const camera = result.camera_frame;
    const rows = [
      ["points over the working volume", `${camera.points} (depth ${fmt(camera.depth_range_mm[0], 0)}–${fmt(camera.depth_range_mm[1], 0)} mm)`],
      ["camera frame, raw: median / p95", `${fmt(camera.raw_mm.median, 3)} / ${fmt(camera.raw_mm.p95, 3)} mm`],
      ["after fitting the frames: median / p95", `${fmt(camera.aligned_mm.median, 3)} / ${fmt(camera.aligned_mm.p95, 3)} mm`],
      ["frame fit", `${fmt(camera.fit_rotation_deg, 3)}°, ${fmt(camera.fit_translation_mm, 2)} mm`],
    ];
    if (result.robot_frame_mm) rows.push(["robot frame: median / p95", `${fmt(result.robot_frame_mm.median, 3)} / ${fmt(result.robot_frame_mm.p95, 3)} mm`]);
    document.getElementById("compare-kv").replaceChildren(...rows.flatMap(([k, v]) => [el("dt", { text: k }), el("dd", { text: v })]));
    say("saved-status", "");
  } catch (e) {
    say("saved-status", `compare failed: ${e.message}`, "bad");
  }
}

async function saveRun() {
  const name = document.getElementById("save-name").value.trim();
  if (!cal.lastRun) return;
  try {
    const overwrite = document.getElementById("save-overwrite").checked;
    await api("POST", "/calibration/saved", { run_id: cal.lastRun.run_id, name, overwrite });
    say("save-status", `saved as ${name}`, "good");
    loadStatus();
  } catch (e) { say("save-status", `not saved: ${e.message}`, "bad"); }
}

async function importFile() {
  const file = document.getElementById("import-file").files[0];
  const name = document.getElementById("import-name").value.trim() || (file ? file.name.replace(/\.[^.]+$/, "") : "");
  if (!file) { say("import-status", "choose a .mat or .yaml file first", "bad"); return; }
  const response = await fetch(`${API}/calibration/import?name=${encodeURIComponent(name)}&filename=${encodeURIComponent(file.name)}`,
    { method: "POST", credentials: "same-origin", headers: { ...REQUEST_HEADERS, "Content-Type": "application/octet-stream" }, body: file });
  const data = await response.json().catch(() => null);
  if (response.ok) { say("import-status", `imported as ${data.name}`, "good"); loadStatus(); }
  else say("import-status", `not imported: ${ApiError.text(data)}`, "bad");
}

// --- events and start ------------------------------------------------------------------------------

function onEvent(message) {
  if (message.type === "calibration") {
    const data = message.data;
    if (data.event === "progress" || data.event === "finished") onTask(data);
    else if (data.event === "captured") loadCaptures();
    else if (data.event === "stale" || data.event === "fresh") loadStatus();
  } else {
    estopBar.event(message);
  }
}

const estopBar = wireEstop();

async function start() {
  if (!(await fillTopbar())) return;
  document.getElementById("capture").addEventListener("click", captureNow);
  document.getElementById("auto-capture").addEventListener("click", () => startTask("auto_capture", "/calibration/sim/auto-capture",
    { n_pairs: Number(document.getElementById("auto-n").value), seed: Number(document.getElementById("auto-seed").value) }));
  document.getElementById("clear-captures").addEventListener("click", async () => {
    try { await api("DELETE", "/calibration/captures"); } catch (e) { say("capture-status", e.message, "bad"); }
    cal.perView = {};
    loadCaptures();
  });
  document.getElementById("run").addEventListener("click", () => startTask("stereo", "/calibration/runs",
    { drop_outliers: document.getElementById("drop-outliers").checked }));
  const refit = () => {
    const body = refitBody();
    if (body.error) { say("refit-status", body.error, "bad"); return null; }
    return startTask("camera_robot", "/calibration/camera-robot", body);
  };
  for (const cam of ["left", "right"]) {
    document.querySelector(`#cal-${cam} img`).addEventListener("click", (event) => onFeedClick(cam, event));
  }
  document.getElementById("refit-click-mode").addEventListener("change", () => {
    document.body.classList.toggle("clicking-marker", clickMode());
  });
  document.getElementById("refit-clear-clicks").addEventListener("click", () => {
    cal.clicks = { left: null, right: null };
    drawClick("left"); drawClick("right"); showClicks();
  });
  document.getElementById("refit").addEventListener("click", refit);
  document.getElementById("stale-refit").addEventListener("click", () => { document.getElementById("refit-panel").scrollIntoView(); refit(); });
  document.getElementById("stale-keep").addEventListener("click", async () => {
    try { await api("POST", "/calibration/camera-robot/keep"); } catch (e) { document.getElementById("stale-text").textContent = `keep refused: ${e.message}`; }
    loadStatus();
  });
  document.getElementById("save").addEventListener("click", saveRun);
  document.getElementById("saved-refresh").addEventListener("click", loadStatus);
  document.getElementById("import").addEventListener("click", importFile);
  connectEvents(onEvent, setEventsStatus);
  try { await loadStatus(); } catch (e) { say("run-status", `status: ${e.message}`, "bad"); }
  await loadCaptures();
  // a run still going (or just done) when the page opens
  for (const task of (cal.status && cal.status.runs) || []) if (task.status === "running") pollTask(task.run_id);
  startFeeds();
}

start();
