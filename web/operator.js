// The operator page: live stereo feeds with zoom and pan, click the four teat ends in each image
// (thesis §3.2.3–3.2.5; zoom because §5.2 could not), results, cow, Apply, job progress, E-stop.
//
// Pixel convention (OpenCV's, as the server and core use): the centre of the top-left pixel is
// (0, 0), so the image spans [-0.5, W - 0.5] × [-0.5, H - 0.5]. A click at fraction f of the
// displayed image width is u = f·W − 0.5; the SVG overlay's viewBox starts at −0.5 so markers are
// drawn in the same coordinates as the server's pixels.
//
// The page shows the server's state, not its own: a selection, a freeze, the cow in the stall and a
// job arrive on the event socket whoever made them (this page, another operator's, the API) and are
// shown as they come; the shapes are server/schemas.py's (web/types.js, `mothership web-types`).
"use strict";

/** @typedef {import("./types.js").SelectionAnswer} SelectionAnswer */
/** @typedef {import("./types.js").LatestSelection} LatestSelection */
/** @typedef {import("./types.js").TeatAnswer} TeatAnswer */
/** @typedef {import("./types.js").Placement} Placement */
/** @typedef {import("./types.js").ArmPlacement} ArmPlacement */
/** @typedef {import("./types.js").Frozen} Frozen */
/** @typedef {import("./types.js").Epipolar} Epipolar */
/** @typedef {import("./types.js").Cameras} Cameras */
/** @typedef {import("./types.js").Detection} Detection */
/** @typedef {import("./types.js").Applied} Applied */
/** @typedef {import("./types.js").Job} Job */
/** @typedef {import("./types.js").JobCup} JobCup */
/** @typedef {import("./types.js").CupState} CupState */
/** @typedef {import("./types.js").ExecutorEvent} ExecutorEvent */
/** @typedef {import("./types.js").CowEvent} CowEvent */
/** @typedef {import("./types.js").Cow} Cow */
/** @typedef {import("./types.js").ControlHolder} ControlHolder */
/** @typedef {import("./types.js").ControlState} ControlState */
/** @typedef {import("./types.js").AutoApplySetting} AutoApplySetting */
/** @typedef {import("./types.js").HelloData} HelloData */

const CAMS = ["left", "right"];
const OTHER = { left: "right", right: "left" };
const TEAT_COLOURS = { 1: "#ff3b3b", 2: "#ffd21f", 3: "#3bd1ff", 4: "#ff5cf0" };
const MAX_ZOOM = 64;
const DRAG_THRESHOLD_PX = 4;
const SVG_NS = "http://www.w3.org/2000/svg";
const DETECT_PERIOD_MS = 500; // "detect on each new cow / new frame": at most 2 Hz, one request at a time
const MARKER_HIT_PX = 14;     // screen pixels: how near a click must land to take a detected teat's marker
// A job's state once it has ended: server/schemas.py FINAL_JOB_STATES (FinalJobState in types.js;
// tests/server/test_web_types.py holds the two together).
const FINAL_JOB_STATES = new Set(["done", "aborted", "fault", "interrupted"]);

const state = {
  size: { left: [1360, 1024], right: [1360, 1024] },
  view: { left: { s: 1, tx: 0, ty: 0 }, right: { s: 1, tx: 0, ty: 0 } },
  frozen: false,
  frameId: null,           // the frozen pair's frame id
  picksFrameId: null,      // the pair the points were placed on (a selection shown on live feeds has one too)
  picks: { left: [null, null, null, null], right: [null, null, null, null] }, // [u, v] per teat
  // Marked "not visible" in that image (outside it, or hidden by a leg): sent as null, the server
  // places the teat from the cow's stored pattern. A marked teat has no pick in that image.
  hidden: { left: [false, false, false, false], right: [false, false, false, false] },
  activeCam: null,         // the image the pointer was last over: where N marks a teat placed in both
  snapped: { left: [null, null, null, null], right: [null, null, null, null] },
  epipolar: { left: [null, null, null, null], right: [null, null, null, null] }, // polylines drawn IN that camera
  reprojected: { left: [null, null, null, null], right: [null, null, null, null] },
  history: [],             // undo stack: {cam, index, before, beforeHidden}
  teat: 1,
  /** @type {SelectionAnswer | null} */
  selection: null,         // the selection shown: this page's answer or the server's latest ("selection" event)
  selectionKey: "",        // the body of this page's POST /selection in flight or answered ("": none)
  selectionInFlight: 0,    // this page's POST /selection requests not answered yet
  /** @type {SelectionAnswer | null} */
  deferredSelection: null, // the server's newest selection, told while this page's own was in flight
  seenSelectionId: -1,     // the newest selection shown here: an event of it or an older one is not shown again
  jobId: null,
  /** @type {Job | null} */
  job: null,
  tracking: null,          // the live tracker's latest (state.tracking of /state): markers on both feeds
  stepStatus: {},          // job id → {step name → "running" | "done"} from the events
  retries: {},             // job id → [{attempt, missed_cups}] from its reattach events (until its record has them)
  role: sessionRole(),
  lastState: null,
  health: null,
  snap: false,
  // The last POST /teats/detect shown (issue 17): {frameId, teats: [{id, left, right, score, source}],
  // corrected: {left|right: [bool × 4]} (moved before Enter), confirmed, elapsedMs}; null: none.
  detection: null,
  correcting: null,        // {cam, index}: the next click in that image places teat index + 1
  detecting: false,        // a detection request in flight (never two at once)
  detectError: "",
  autoDetect: false,       // "detect on each new cow / new frame until confirmed" (remembered)
  cowTag: undefined,       // the cow in the stall as /state last said (undefined: not heard yet)
};
window.mothership = state; // for the browser tests and for looking around in the console

const feeds = {};
for (const cam of CAMS) {
  const root = document.getElementById(`feed-${cam}`);
  feeds[cam] = {
    root,
    viewport: root.querySelector(".viewport"),
    stage: root.querySelector(".stage"),
    img: root.querySelector("img.frame"),
    svg: root.querySelector("svg.overlay"),
    frameLabel: root.querySelector(".frame-id"),
    zoomLabel: root.querySelector(".zoom-level"),
    cursorLabel: root.querySelector(".cursor-px"),
  };
}

// --- images ----------------------------------------------------------------------------------

function liveUrl(cam) {
  return `${API}/cameras/${cam}/stream`;
}

function frozenUrl(cam, frameId) {
  // PNG: lossless, so a fraction-of-a-pixel pick sees the real pixels, not JPEG blocks.
  return `${API}/cameras/${cam}/frame.png?frame_id=${encodeURIComponent(frameId)}`;
}

function showLive() {
  for (const cam of CAMS) {
    feeds[cam].img.src = liveUrl(cam);
    feeds[cam].frameLabel.textContent = "";
  }
}

function showFrozen(frameId) {
  for (const cam of CAMS) {
    feeds[cam].img.src = frozenUrl(cam, frameId);
    feeds[cam].frameLabel.textContent = `frame ${frameId}`;
  }
}

// Freeze both feeds on the newest pair, or on pair `onFrameId` (a detection's; 422 once it has left the buffer).
async function freeze(onFrameId = null) {
  /** @type {Frozen} */
  const answer = await api("POST", "/cameras/freeze", onFrameId === null ? { frozen: true } : { frozen: true, frame_id: onFrameId });
  showFreeze(answer);
}

async function unfreeze() {
  showFreeze(await api("POST", "/cameras/freeze", { frozen: false }));
}

// The cameras frozen on a pair, or live: this page's freeze answer, the "frozen" event (whoever froze:
// the server's freeze is one for every page), or the state when the page (re)connects. Points belong
// to the pair they were placed on: a freeze on another pair, or live again, takes them away.
/** @param {Frozen} frozen */
function showFreeze(frozen) {
  const frameId = frozen.frozen ? frozen.frame_id : null;
  if (state.frozen === frozen.frozen && state.frameId === frameId) return; // told twice (answer and event)
  if (frameId === null || (state.picksFrameId !== null && state.picksFrameId !== frameId)) clearPicks();
  if (state.detection && state.detection.frameId !== frameId && frameId !== null) dropDetection(); // proposals belong to their pair
  state.frozen = frozen.frozen;
  state.frameId = frameId;
  if (frameId === null) showLive(); else showFrozen(frameId);
  renderFreeze();
}

function renderFreeze() {
  const button = document.getElementById("freeze");
  const status = document.getElementById("freeze-status");
  button.textContent = state.frozen ? "Unfreeze (F)" : "Freeze (F)";
  status.textContent = state.frozen ? `FROZEN · frame ${state.frameId}` : "LIVE";
  status.className = state.frozen ? "pill frozen" : "pill live";
  document.body.classList.toggle("frozen", state.frozen);
}

// --- zoom and pan ----------------------------------------------------------------------------

function baseScale(cam) {
  // CSS pixels per image pixel at zoom 1 (the image fills the viewport's width).
  return feeds[cam].viewport.clientWidth / state.size[cam][0];
}

function clampView(cam) {
  const view = state.view[cam];
  const vp = feeds[cam].viewport;
  view.s = Math.min(MAX_ZOOM, Math.max(1, view.s));
  const w = vp.clientWidth, h = vp.clientHeight;
  view.tx = Math.min(0, Math.max(w - w * view.s, view.tx));
  view.ty = Math.min(0, Math.max(h - h * view.s, view.ty));
}

function applyView(cam) {
  clampView(cam);
  const view = state.view[cam];
  feeds[cam].stage.style.transform = `translate(${view.tx}px, ${view.ty}px) scale(${view.s})`;
  feeds[cam].zoomLabel.textContent = `×${view.s.toFixed(view.s < 10 ? 1 : 0)}`;
  // Pixels become visible squares when zoomed in, so the hole at the tip can be picked.
  feeds[cam].img.classList.toggle("pixelated", view.s * baseScale(cam) >= 2);
  drawOverlay(cam);
}

function zoomAt(cam, clientX, clientY, factor) {
  const view = state.view[cam];
  const vp = feeds[cam].viewport;
  const rect = vp.getBoundingClientRect();
  // The stage sits in the viewport's padding box, inside its border.
  const cx = clientX - rect.left - vp.clientLeft, cy = clientY - rect.top - vp.clientTop;
  const s = Math.min(MAX_ZOOM, Math.max(1, view.s * factor));
  // Keep the image point under the cursor where it is.
  view.tx = cx - (cx - view.tx) * (s / view.s);
  view.ty = cy - (cy - view.ty) * (s / view.s);
  view.s = s;
  applyView(cam);
}

function fitView(cam) {
  state.view[cam] = { s: 1, tx: 0, ty: 0 };
  applyView(cam);
}

// Client (CSS) coordinates → full-resolution image pixels (floats, OpenCV convention).
function clientToPixel(cam, clientX, clientY) {
  const rect = feeds[cam].stage.getBoundingClientRect(); // includes the zoom/pan transform
  const [W, H] = state.size[cam];
  return [((clientX - rect.left) / rect.width) * W - 0.5, ((clientY - rect.top) / rect.height) * H - 0.5];
}

function pixelToClient(cam, u, v) {
  const rect = feeds[cam].stage.getBoundingClientRect();
  const [W, H] = state.size[cam];
  return [rect.left + ((u + 0.5) / W) * rect.width, rect.top + ((v + 0.5) / H) * rect.height];
}
state.clientToPixel = clientToPixel;
state.pixelToClient = pixelToClient;

function wireFeed(cam) {
  const feed = feeds[cam];
  const vp = feed.viewport;
  vp.addEventListener("wheel", (event) => {
    event.preventDefault();
    const factor = Math.exp(-event.deltaY * (event.deltaMode === 1 ? 0.05 : 0.0015));
    zoomAt(cam, event.clientX, event.clientY, factor);
  }, { passive: false });

  let drag = null;
  vp.addEventListener("mousedown", (event) => {
    if (event.button !== 0 && event.button !== 1 && event.button !== 2) return;
    event.preventDefault();
    vp.focus();
    drag = { x: event.clientX, y: event.clientY, tx: state.view[cam].tx, ty: state.view[cam].ty, moved: false,
      button: event.button };
  });
  window.addEventListener("mousemove", (event) => {
    if (event.target && vp.contains(event.target)) {
      state.activeCam = cam;
      const [u, v] = clientToPixel(cam, event.clientX, event.clientY);
      feed.cursorLabel.textContent = `u ${u.toFixed(2)} v ${v.toFixed(2)}`;
    }
    if (!drag) return;
    const dx = event.clientX - drag.x, dy = event.clientY - drag.y;
    if (!drag.moved && Math.hypot(dx, dy) < DRAG_THRESHOLD_PX) return;
    drag.moved = true;
    vp.classList.add("panning");
    state.view[cam].tx = drag.tx + dx;
    state.view[cam].ty = drag.ty + dy;
    applyView(cam);
  });
  window.addEventListener("mouseup", (event) => {
    if (!drag) return;
    const wasClick = !drag.moved && drag.button === 0;
    drag = null;
    vp.classList.remove("panning");
    if (wasClick) onPick(cam, event.clientX, event.clientY);
  });
  vp.addEventListener("contextmenu", (event) => event.preventDefault());
  vp.addEventListener("mouseleave", () => { feed.cursorLabel.textContent = ""; });
  feed.img.addEventListener("load", () => {
    const w = feed.img.naturalWidth, h = feed.img.naturalHeight;
    if (w > 0 && h > 0 && (w !== state.size[cam][0] || h !== state.size[cam][1])) {
      state.size[cam] = [w, h];
      layoutOverlay(cam);
    }
  });
}

function layoutOverlay(cam) {
  const [W, H] = state.size[cam];
  feeds[cam].svg.setAttribute("viewBox", `-0.5 -0.5 ${W} ${H}`);
  feeds[cam].viewport.style.aspectRatio = `${W} / ${H}`;
  applyView(cam);
}

// --- picking ---------------------------------------------------------------------------------

async function onPick(cam, clientX, clientY) {
  const [u, v] = clientToPixel(cam, clientX, clientY);
  const [W, H] = state.size[cam];
  if (u < -0.5 || v < -0.5 || u > W - 0.5 || v > H - 0.5) return;
  if (!state.frozen) {
    // The clicks of one selection must come from one frame pair: freeze first (thesis: the
    // images are captured, then clicked) — on the pair of the proposals shown, if there are some.
    try { await freezeForClick(); } catch (e) { setHint(`cannot freeze: ${e.message}`, true); return; }
  }
  if (state.detection && onDetectionClick(cam, u, v, clientX, clientY)) return;
  setPick(cam, state.teat - 1, u, v);
  advanceTeat();
  picksChanged();
}

async function freezeForClick() {
  if (!state.detection) { await freeze(); return; }
  try { await freeze(state.detection.frameId); } catch (e) { await freeze(); } // that pair is gone: the newest
}

// Teat index `index` clicked at (u, v) in camera cam (undo takes it back).
function setPick(cam, index, u, v) {
  state.activeCam = cam;
  placeOnShownPair();
  state.history.push({ cam, index, before: state.picks[cam][index], beforeHidden: state.hidden[cam][index] });
  state.picks[cam][index] = [u, v];
  state.hidden[cam][index] = false;
  state.snapped[cam][index] = null;
  fetchEpipolar(cam, index, u, v);
}

// A point goes on the pair shown: the points of another pair (a selection made elsewhere, shown on
// other images) go first, so one selection's eight points always come from one pair.
function placeOnShownPair() {
  if (state.picksFrameId !== null && state.picksFrameId !== state.frameId) clearPicks(false);
  state.picksFrameId = state.frameId;
}

// Teat index i has a click or a "not visible" mark in camera cam.
function placed(cam, i) {
  return state.picks[cam][i] !== null || state.hidden[cam][i];
}

// The image a "not visible" mark of the selected teat goes to: the first one it still needs
// (left, then right, as the clicks go); once it is placed in both, the image the pointer was last over.
function markCam() {
  const missing = CAMS.find((cam) => !placed(cam, state.teat - 1));
  return missing || state.activeCam;
}

async function markNotVisible() {
  const cam = markCam();
  if (!cam) { setHint(`teat ${state.teat} is placed in both images: point at the image it is not visible in, then N`, true); return; }
  if (!state.frozen) {
    // Like a click, the mark belongs to the frame pair it was made on.
    try { await freeze(); } catch (e) { setHint(`cannot freeze: ${e.message}`, true); return; }
  }
  const index = state.teat - 1;
  placeOnShownPair();
  state.history.push({ cam, index, before: state.picks[cam][index], beforeHidden: state.hidden[cam][index] });
  state.picks[cam][index] = null;
  state.hidden[cam][index] = true;
  state.snapped[cam][index] = null;
  state.epipolar[OTHER[cam]][index] = null; // nothing clicked here to draw a curve from
  advanceTeat();
  picksChanged();
}

function advanceTeat() {
  const index = state.teat - 1;
  if (!(placed("left", index) && placed("right", index))) { selectTeat(state.teat); return; } // the other image next
  for (let k = 1; k <= 4; k++) {
    const next = ((index + k) % 4);
    if (!(placed("left", next) && placed("right", next))) { selectTeat(next + 1); return; }
  }
  selectTeat(state.teat);
}

function selectTeat(teat) {
  state.teat = teat;
  for (const button of document.querySelectorAll(".teat-pick")) {
    button.classList.toggle("selected", Number(button.dataset.teat) === teat);
    button.setAttribute("aria-pressed", Number(button.dataset.teat) === teat ? "true" : "false");
  }
  const missing = CAMS.filter((cam) => !placed(cam, teat - 1));
  if (missing.length) setHint(`click teat ${teat} in the ${missing.join(" and ")} image (N: not visible in the ${missing[0]} image)`);
  else if (picksComplete()) {
    const marks = CAMS.reduce((n, cam) => n + state.hidden[cam].filter(Boolean).length, 0);
    setHint(`all eight points are in${marks ? ` (${marks} marked not visible)` : ""}; a click moves teat ${teat}`);
  }
  else setHint(`teat ${teat} is placed in both images (a click moves it)`);
  const button = document.getElementById("not-visible");
  if (button) {
    const cam = markCam();
    button.title = cam ? `Teat ${teat} is not visible in the ${cam} image: place it from her stored pattern (N)`
      : `Teat ${teat} is not visible in the image the pointer is over: place it from her stored pattern (N)`;
  }
}

function setHint(text, error = false) {
  const hint = document.getElementById("pick-hint");
  hint.textContent = text;
  hint.classList.toggle("error", error);
}

async function fetchEpipolar(cam, index, u, v) {
  const other = OTHER[cam];
  try {
    /** @type {Epipolar} */
    const answer = await api("GET", `/epipolar?cam=${cam}&u=${u}&v=${v}`);
    // Still the same click? (a fast second click must not get the first one's line)
    const pick = state.picks[cam][index];
    if (!pick || pick[0] !== u || pick[1] !== v) return;
    state.epipolar[other][index] = answer.points;
  } catch (e) {
    state.epipolar[other][index] = null;
  }
  drawOverlay(other);
}

function undo() {
  const last = state.history.pop();
  if (!last) return;
  state.picks[last.cam][last.index] = last.before;
  state.hidden[last.cam][last.index] = Boolean(last.beforeHidden);
  state.snapped[last.cam][last.index] = null;
  if (!last.before) state.epipolar[OTHER[last.cam]][last.index] = null;
  else fetchEpipolar(last.cam, last.index, last.before[0], last.before[1]);
  selectTeat(last.index + 1);
  picksChanged();
}

function clearPicks(render = true) {
  for (const cam of CAMS) {
    state.picks[cam] = [null, null, null, null];
    state.hidden[cam] = [false, false, false, false];
    state.snapped[cam] = [null, null, null, null];
    state.epipolar[cam] = [null, null, null, null];
    state.reprojected[cam] = [null, null, null, null];
  }
  state.picksFrameId = null;
  state.history = [];
  state.selectionKey = "";
  dropDetection(); // the proposals (and what was confirmed from them) go with the points
  if (render) {
    selectTeat(1);
    picksChanged();
  }
}

function picksComplete() {
  return CAMS.every((cam) => [0, 1, 2, 3].every((i) => placed(cam, i)));
}

function picksChanged() {
  renderPickTable();
  for (const cam of CAMS) drawOverlay(cam);
  const count = CAMS.reduce((n, cam) => n + [0, 1, 2, 3].filter((i) => placed(cam, i)).length, 0);
  const status = document.getElementById("selection-status");
  if (picksComplete()) submitSelection();
  else {
    if (state.selection) {
      // The results belong to the eight clicks they came from.
      state.selection = null;
      state.selectionKey = "";
      state.reprojected = { left: [null, null, null, null], right: [null, null, null, null] };
      document.querySelector("#results tbody").replaceChildren();
      document.getElementById("misid").textContent = "";
      document.getElementById("placement").textContent = "";
      document.getElementById("sources").textContent = "";
      for (const cam of CAMS) drawOverlay(cam);
      renderApply();
    }
    status.textContent = `${8 - count} click${8 - count === 1 ? "" : "s"} needed`;
    status.className = "pill";
  }
}

function renderPickTable() {
  const body = document.querySelector("#pick-table tbody");
  body.replaceChildren();
  for (let i = 0; i < 4; i++) {
    const cells = CAMS.map((cam) => {
      if (state.hidden[cam][i]) return el("td", { class: "not-visible", text: `teat ${i + 1} · not visible` });
      const p = state.picks[cam][i];
      const s = state.snapped[cam][i];
      let text = p ? `${p[0].toFixed(2)}, ${p[1].toFixed(2)}` : "—";
      if (s) text += ` → snapped ${s[0].toFixed(2)}, ${s[1].toFixed(2)}`;
      return el("td", { text });
    });
    body.append(el("tr", { class: `t${i + 1}` }, el("td", { text: String(i + 1) }), ...cells));
  }
}

// --- the overlay -----------------------------------------------------------------------------

function svg(tag, attributes) {
  const node = document.createElementNS(SVG_NS, tag);
  for (const [key, value] of Object.entries(attributes)) node.setAttribute(key, value);
  return node;
}

function drawOverlay(cam) {
  const overlay = feeds[cam].svg;
  overlay.replaceChildren();
  // Sizes in screen pixels, converted to image pixels at the current zoom.
  const px = 1 / (baseScale(cam) * state.view[cam].s || 1);
  for (let i = 0; i < 4; i++) {
    const colour = TEAT_COLOURS[i + 1];
    const line = state.epipolar[cam][i];
    if (line && line.length >= 2) {
      overlay.append(svg("polyline", {
        points: line.map((p) => `${p[0]},${p[1]}`).join(" "), fill: "none", stroke: colour,
        "stroke-width": 1.5 * px, "stroke-dasharray": `${6 * px} ${4 * px}`, opacity: 0.8, class: `epipolar t${i + 1}`,
      }));
    }
  }
  for (let i = 0; i < 4; i++) {
    const colour = TEAT_COLOURS[i + 1];
    const est = state.reprojected[cam][i];
    const residual = residualOf(i, cam);
    if (!est && residual !== null) {
      // No reprojected pixel from the server: the estimate lies `residual` px from the pixel used,
      // so draw that ring about it (green: the triangulated point agrees with the click).
      const used = state.snapped[cam][i] || state.picks[cam][i];
      if (used) {
        overlay.append(svg("circle", { cx: used[0], cy: used[1], r: Math.max(residual, 3 * px), fill: "none", stroke: "#00ff66",
          "stroke-width": 1.2 * px, "stroke-dasharray": `${2 * px} ${2 * px}`, class: `estimate t${i + 1}` }));
      }
    }
    if (est) {
      const r = 9 * px;
      // placed from her pattern, or repaired from it (the click was misidentified): not where a click put it
      const fromPattern = ["pattern", "repaired"].includes(sourceOf(i));
      const g = svg("g", { class: `estimate t${i + 1}${fromPattern ? " pattern" : ""}` });
      // A teat placed from the stored pattern: dashed, in the warning colour (nothing was clicked for it here).
      g.append(svg("rect", { x: est[0] - r, y: est[1] - r, width: 2 * r, height: 2 * r, fill: "none",
        stroke: fromPattern ? "#f3b33d" : "#00ff66", "stroke-width": 1.5 * px,
        ...(fromPattern ? { "stroke-dasharray": `${3 * px} ${2 * px}` } : {}) }));
      overlay.append(g);
    }
    const pick = state.picks[cam][i];
    if (pick) {
      const [u, v] = pick;
      const r = 7 * px, gap = 2.5 * px;
      const g = svg("g", { class: `marker t${i + 1}` });
      g.append(svg("circle", { cx: u, cy: v, r, fill: "none", stroke: colour, "stroke-width": 1.5 * px }));
      for (const [x1, y1, x2, y2] of [[u - 2 * r, v, u - gap, v], [u + gap, v, u + 2 * r, v], [u, v - 2 * r, u, v - gap], [u, v + gap, u, v + 2 * r]]) {
        g.append(svg("line", { x1, y1, x2, y2, stroke: colour, "stroke-width": 1 * px }));
      }
      const label = svg("text", { x: u + 2.2 * r, y: v - 1.2 * r, fill: colour, "font-size": 14 * px, "font-weight": "bold",
        stroke: "#000", "stroke-width": 0.6 * px, "paint-order": "stroke" });
      label.textContent = pickLabel(cam, i);
      g.append(label);
      overlay.append(g);
    }
    const snapped = state.snapped[cam][i];
    if (snapped) {
      overlay.append(svg("circle", { cx: snapped[0], cy: snapped[1], r: 2 * px, fill: colour, class: `snapped t${i + 1}` }));
    }
  }
  drawProposals(cam, overlay, px);
  drawCorrecting(cam, overlay, px);
  drawTrackedMarkers(cam, overlay, px);
}

// --- selection → results ---------------------------------------------------------------------

/** Teat index i's answer in the selection shown, or null. @returns {TeatAnswer | null} */
function teatOf(i) {
  return (state.selection && state.selection.teats.find((t) => t.id === i + 1)) || null;
}

// Reprojection residual (px) of teat index i in camera cam from the selection shown; null where not clicked.
function residualOf(i, cam) {
  const teat = teatOf(i);
  return teat ? teat.residual_px[cam === "left" ? 0 : 1] : null;
}

// "stereo", "pattern" or "repaired" for teat index i in the selection shown (null before one).
function sourceOf(i) {
  const teat = teatOf(i);
  return teat ? teat.source : null;
}

async function submitSelection() {
  const body = { frame_id: state.picksFrameId, left: state.picks.left, right: state.picks.right, snap: state.snap };
  const key = JSON.stringify(body);
  if (key === state.selectionKey) return;
  state.selectionKey = key;
  const status = document.getElementById("selection-status");
  status.textContent = "computing…";
  status.className = "pill busy";
  state.selectionInFlight += 1;
  let refusal = null;
  try {
    /** @type {SelectionAnswer} */
    const answer = await api("POST", "/selection", body);
    if (state.selectionKey !== key) return; // superseded by a newer click
    showSelection(answer);
  } catch (e) {
    if (state.selectionKey !== key) return;
    refusal = e;
    state.selection = null;
    status.textContent = e.status === 403 ? "your role cannot select" : "refused";
    status.className = "pill bad";
    document.getElementById("misid").textContent = e.message;
    document.querySelector("#results tbody").replaceChildren();
    document.getElementById("placement").textContent = "";
    document.getElementById("sources").textContent = "";
    renderApply();
  } finally {
    state.selectionInFlight -= 1;
    showDeferredSelection(refusal);
  }
}

// The server's selections, as the "selection" event tells every page (this one's own too). While this
// page's own POST /selection is in flight the newest is kept aside: that answer comes first, then
// what the server selected after it (another operator's, the API's) is shown.
/** @param {SelectionAnswer} answer */
function onSelectionEvent(answer) {
  if (answer.selection_id <= state.seenSelectionId) return; // shown already (this page's own), or older
  if (state.selectionInFlight > 0) {
    if (!state.deferredSelection || answer.selection_id > state.deferredSelection.selection_id) state.deferredSelection = answer;
    return;
  }
  showServerSelection(answer);
}

function showDeferredSelection(refusal) {
  const answer = state.deferredSelection;
  if (state.selectionInFlight > 0 || !answer) return;
  state.deferredSelection = null;
  if (answer.selection_id <= state.seenSelectionId) return; // this page's own answer came first
  showServerSelection(answer);
  if (refusal) setHint(`your selection was refused (${refusal.message}); shown: the server's latest`, true);
}

// A selection made elsewhere (another operator's page, the API) or before this page opened: its
// points become this page's, on the pair they were placed on, and its answer is shown as if clicked here.
/** @param {SelectionAnswer} answer */
function showServerSelection(answer) {
  for (const cam of CAMS) {
    const raw = answer.pixels[cam].raw;
    state.picks[cam] = raw.map((p) => (p === null ? null : [p[0], p[1]]));
    state.hidden[cam] = raw.map((p) => p === null); // sent as null: not visible in that image
    state.epipolar[cam] = [null, null, null, null];
  }
  dropDetection(); // its proposals are not what the server selected
  state.picksFrameId = answer.frame_id;
  state.history = [];
  // the body that selection came from: the same points sent again would be the same selection
  state.selectionKey = JSON.stringify({ frame_id: answer.frame_id, left: state.picks.left, right: state.picks.right, snap: answer.snap });
  selectTeat(1);
  showSelection(answer);
}

/** @param {SelectionAnswer} answer */
function showSelection(answer) {
  state.seenSelectionId = Math.max(state.seenSelectionId, answer.selection_id);
  state.selection = answer;
  readSelectionPixels(answer);
  renderSelection(answer);
}

/** @param {SelectionAnswer} answer */
function readSelectionPixels(answer) {
  // Snapped clicks (pixels.<cam>.used where pixels.<cam>.snap[i].found; no snap reports without snap)
  // and the estimates reprojected into each image (null: behind a camera).
  for (const cam of CAMS) {
    const side = answer.pixels[cam];
    state.snapped[cam] = side.used.map((p, i) => (answer.snap && p !== null && side.snap[i].found ? p : null));
    state.reprojected[cam] = answer.reprojected_px[cam].slice();
  }
  renderPickTable();
  for (const cam of CAMS) drawOverlay(cam);
}

/** @param {number[]} sigma_mm 1σ per robot axis */
function sigmaText(sigma_mm) {
  return sigma_mm.map((s) => fmt(s, 2)).join(", ");
}

/** @param {(number | null)[]} residual_px left, right; null where not clicked */
function residualText(residual_px) {
  return residual_px.map((r) => fmt(r, 2)).join(" / ");
}

/** @param {Placement} placement @returns {ArmPlacement | undefined} the arm that goes to teat index i */
function armOf(placement, index) {
  return placement.arms.find((a) => a.arm === index + 1);
}

/** @param {SelectionAnswer} answer */
function renderSelection(answer) {
  const body = document.querySelector("#results tbody");
  body.replaceChildren();
  const placement = answer.placement;
  const patternTeats = [];
  const repairedTeats = [];
  for (const teat of answer.teats) {
    const id = teat.id;
    const p = teat.robot_mm;
    const arm = armOf(placement, id - 1);
    let reach = "—";
    let reachClass = "";
    if (arm) {
      reach = arm.reachable ? "yes" : `no: ${arm.reasons.join("; ")}`;
      reachClass = arm.reachable ? "good" : "bad";
    }
    const source = teat.source;
    const unseen = CAMS.filter((cam) => state.hidden[cam][id - 1]);
    const sourceCell = el("td", { class: `source ${source}`, text: source });
    if (source === "pattern") {
      sourceCell.title = `placed from her stored teat pattern${unseen.length ? ` (not visible in the ${unseen.join(" and ")} image)` : ""}`;
      patternTeats.push(`teat ${id}${unseen.length ? ` (not visible in the ${unseen.join(" and ")} image)` : ""}`);
    } else if (source === "repaired") {
      // robot_mm is where her pattern puts it; measured_robot_mm is where the (misidentified) clicks put it
      const measured = teat.measured_robot_mm ? teat.measured_robot_mm.map((x) => fmt(x, 1)).join(", ") : "?";
      sourceCell.title = `misidentified: the clicks measured (${measured}) mm; replaced by her stored pattern's prediction`;
      repairedTeats.push(`teat ${id} (measured at ${measured} mm)`);
    }
    body.append(el("tr", { class: `t${id}${source === "pattern" || source === "repaired" ? " from-pattern" : ""}` },
      el("td", { text: String(id) }),
      el("td", { class: "num", text: p.map((x) => fmt(x, 1)).join(", ") }),
      el("td", { class: "num", text: sigmaText(teat.sigma_mm) }),
      el("td", { class: "num", text: residualText(teat.residual_px) }),
      sourceCell,
      el("td", { class: reachClass, text: reach })));
  }
  const sourcesNode = document.getElementById("sources");
  sourcesNode.textContent = [
    patternTeats.length ? `Placed from her stored pattern, not triangulated: ${patternTeats.join(", ")}.` : "",
    repairedTeats.length ? `Repaired from her stored pattern (misidentified): ${repairedTeats.join(", ")}.` : "",
  ].filter(Boolean).join(" ");
  sourcesNode.className = `status${patternTeats.length || repairedTeats.length ? " warn" : ""}`;
  // unchecked (no stored pattern for her), ok, repaired (a teat replaced by her pattern's) or rejected
  const misid = answer.misidentification;
  const misidNode = document.getElementById("misid");
  misidNode.textContent = `Misidentification: ${misid.status}${misid.reason ? ` — ${misid.reason}` : ""}`;
  misidNode.className = `status ${misid.status === "ok" ? "good" : misid.status === "rejected" ? "bad" : "warn"}`;
  const placementNode = document.getElementById("placement");
  placementNode.textContent = placement.reachable ? "Placement: reachable — the plan is ready."
    : `Placement: NOT reachable — ${placement.reasons.join("; ")}`;
  placementNode.className = `status ${placement.reachable ? "good" : "bad"}`;
  const status = document.getElementById("selection-status");
  const usable = selectionUsable();
  status.textContent = usable ? "plan ready" : "no valid plan";
  status.className = `pill ${usable ? "good" : "bad"}`;
  renderApply();
}

function selectionUsable() {
  return Boolean(state.selection && state.selection.usable);
}

// --- teat detection (issue 17) ---------------------------------------------------------------
// Detect (D) runs POST /teats/detect on the frozen pair (freezing first, as a click does) and draws
// its four proposals on both feeds with their labels and scores; a teat not found in one image is
// drawn only where it was found. Enter confirms them: they become the eight points (a pixel not
// found stays "not visible", placed from her pattern) and go to POST /selection exactly as
// detected, so the answer is the one eight clicks there would give. Clicking a detected teat's
// marker picks it in that image: the next click there places it (before Enter: the proposal moves;
// after: the point moves and the selection runs again).

function dropDetection() {
  state.detection = null;
  state.correcting = null;
  renderDetect();
}

async function detect({ auto = false } = {}) {
  if (state.detecting) return;
  state.detecting = true;
  state.detectError = "";
  renderDetect();
  try {
    if (!auto && !state.frozen) await freeze(); // one pair, as the click flow has it
    const frameId = state.frozen ? state.frameId : null; // live (auto only): the newest pair
    const response = await api("POST", "/teats/detect", frameId === null ? {} : { frame_id: frameId });
    if (detectionStillWanted(frameId, auto)) showDetection(response);
  } catch (e) {
    state.detectError = e.status === 403 ? "your role cannot detect" : `detection failed: ${e.message}`;
    if (e.status === 401 || e.status === 403) setAutoDetect(false);
  } finally {
    state.detecting = false;
    renderDetect();
  }
}

// The answer is still for what the page shows: the same frozen pair, or (asked live) still live and,
// for an automatic run, nothing placed meanwhile.
function detectionStillWanted(frameId, auto) {
  if (frameId !== null) return state.frozen && state.frameId === frameId;
  return !state.frozen && (!auto || (state.autoDetect && nothingPlaced()));
}

/** @param {Detection} answer */
function showDetection(answer) {
  const teats = [0, 1, 2, 3].map((i) => {
    const t = answer.teats.find((x) => x.id === i + 1);
    return { id: i + 1, left: t.left, right: t.right, score: t.score, source: t.source, robot_mm: t.robot_mm ?? null };
  });
  state.detection = { frameId: answer.frame_id, teats, confirmed: false, elapsedMs: answer.elapsed_ms,
    corrected: { left: [false, false, false, false], right: [false, false, false, false] } };
  state.correcting = null;
  const unseen = teats.filter((t) => !t.left || !t.right).map((t) => t.id);
  setHint(`${4 - unseen.length} of 4 teats found in both images${unseen.length ? ` (teat ${unseen.join(", ")} not in both)` : ""}: `
    + "Enter confirms the four; click a proposal's marker to move it in that image");
  for (const cam of CAMS) drawOverlay(cam);
  renderDetect();
}

// Teat index i's pixel in cam as the detection has it now: its proposal, or once confirmed the point.
function detectedPixel(cam, i) {
  const d = state.detection;
  if (!d) return null;
  return d.confirmed ? state.picks[cam][i] : d.teats[i][cam];
}

async function confirmDetection() {
  const d = state.detection;
  if (!d || d.confirmed) return;
  if (!state.frozen || state.frameId !== d.frameId) {
    try { await freeze(d.frameId); } catch (e) {
      setHint(`the pair of these proposals is gone (${e.message}): detect again`, true);
      return;
    }
    if (state.detection !== d) return; // replaced meanwhile
  }
  for (const cam of CAMS) {
    for (let i = 0; i < 4; i++) {
      const p = d.teats[i][cam];
      state.picks[cam][i] = p ? [p[0], p[1]] : null;
      state.hidden[cam][i] = !p; // not found in this image: sent as null, placed from her stored pattern
      state.snapped[cam][i] = null;
      state.epipolar[OTHER[cam]][i] = null;
      if (p) fetchEpipolar(cam, i, p[0], p[1]);
    }
  }
  state.history = [];
  state.picksFrameId = d.frameId;
  d.confirmed = true;
  state.correcting = null;
  const nowhere = d.teats.findIndex((t) => !t.left && !t.right);
  selectTeat(nowhere >= 0 ? nowhere + 1 : 1);
  picksChanged(); // all eight in: POST /selection with exactly these pixels
  setHint(nowhere >= 0 ? `teat ${nowhere + 1} was found in neither image: click it`
    : "confirmed; click a teat's marker to correct it in that image (the next click places it)");
  renderDetect();
}

// A click on a page showing a detection: true when it was handled here.
function onDetectionClick(cam, u, v, clientX, clientY) {
  const pending = state.correcting;
  state.correcting = null;
  if (pending && pending.cam === cam) { placeDetected(cam, pending.index, u, v); return true; }
  const near = markerNear(cam, clientX, clientY);
  if (near !== null) { startCorrection(cam, near); return true; }
  if (detectedPixel(cam, state.teat - 1) === null) { placeDetected(cam, state.teat - 1, u, v); return true; }
  if (pending) { for (const c of CAMS) drawOverlay(c); }
  setHint("click a teat's marker to correct it in that image; keys 1–4 then a click place a teat not found there", true);
  return true;
}

// The index of the detected teat whose marker is within MARKER_HIT_PX (screen) of the click, or null.
function markerNear(cam, clientX, clientY) {
  let best = null;
  let bestDistance = MARKER_HIT_PX;
  for (let i = 0; i < 4; i++) {
    const p = detectedPixel(cam, i);
    if (!p) continue;
    const [x, y] = pixelToClient(cam, p[0], p[1]);
    const distance = Math.hypot(x - clientX, y - clientY);
    if (distance <= bestDistance) { best = i; bestDistance = distance; }
  }
  return best;
}

function startCorrection(cam, index) {
  selectTeat(index + 1);
  state.correcting = { cam, index };
  setHint(`teat ${index + 1}, ${cam} image: click where its tip is`);
  for (const c of CAMS) drawOverlay(c);
}

function placeDetected(cam, index, u, v) {
  const d = state.detection;
  if (d.confirmed) {
    setPick(cam, index, u, v);
    picksChanged(); // the selection again, with this one point moved
  } else {
    d.teats[index][cam] = [u, v];
    d.corrected[cam][index] = true;
    for (const c of CAMS) drawOverlay(c);
  }
  setHint(`teat ${index + 1} placed in the ${cam} image${d.confirmed ? "" : "; Enter confirms the four"}`);
}

function samePixel(a, b) {
  return Boolean(a && b && a[0] === b[0] && a[1] === b[1]);
}

function scoreText(score) {
  return Number.isFinite(score) ? score.toFixed(2) : "?";
}

// A point's label: its number, and its detection score while it is where the detection put it.
function pickLabel(cam, i) {
  const d = state.detection;
  if (!d || !d.confirmed || d.corrected[cam][i] || !samePixel(state.picks[cam][i], d.teats[i][cam])) return String(i + 1);
  return `${i + 1} · ${scoreText(d.teats[i].score)}`;
}

// Called by drawOverlay: the proposals not yet confirmed, a dashed diamond with a dot on the tip.
function drawProposals(cam, overlay, px) {
  const d = state.detection;
  if (!d || d.confirmed) return;
  d.teats.forEach((t, i) => {
    const p = t[cam];
    if (!p) return;
    const [u, v] = p;
    const colour = TEAT_COLOURS[i + 1];
    const r = 10 * px;
    const g = svg("g", { class: `proposal t${i + 1}`, "data-teat": i + 1 });
    g.append(svg("path", { d: `M ${u} ${v - r} L ${u + r} ${v} L ${u} ${v + r} L ${u - r} ${v} Z`, fill: "none",
      stroke: colour, "stroke-width": 1.8 * px, "stroke-dasharray": `${4 * px} ${2 * px}` }));
    g.append(svg("circle", { cx: u, cy: v, r: 1.5 * px, fill: colour }));
    const label = svg("text", { x: u + 1.4 * r, y: v - 1.1 * r, fill: colour, "font-size": 14 * px, "font-weight": "bold",
      stroke: "#000", "stroke-width": 0.6 * px, "paint-order": "stroke", class: "proposal-label" });
    label.textContent = `${i + 1} · ${d.corrected[cam][i] ? "moved" : scoreText(t.score)}`;
    g.append(label);
    overlay.append(g);
  });
}

// Called by drawOverlay: a white ring on the marker whose teat the next click places.
function drawCorrecting(cam, overlay, px) {
  const c = state.correcting;
  const p = c && c.cam === cam ? detectedPixel(cam, c.index) : null;
  if (!p) return;
  overlay.append(svg("circle", { class: `correcting t${c.index + 1}`, cx: p[0], cy: p[1], r: 16 * px, fill: "none",
    stroke: "#fff", "stroke-width": 2 * px, "stroke-dasharray": `${3 * px} ${3 * px}` }));
}

function renderDetect() {
  const button = document.getElementById("detect");
  if (!button) return;
  button.hidden = !isOperator();
  button.disabled = state.detecting;
  document.getElementById("auto-detect-label").hidden = !isOperator();
  const status = document.getElementById("detect-status");
  const d = state.detection;
  let text = state.detectError;
  let kind = state.detectError ? "bad" : "";
  if (state.detecting) { text = "detecting…"; kind = "busy"; }
  else if (d && d.confirmed) { text = `detection of frame ${d.frameId} confirmed`; kind = "good"; }
  else if (d) { text = `proposals · frame ${d.frameId} · ${fmt(d.elapsedMs, 0)} ms · Enter confirms`; kind = "busy"; }
  status.textContent = text;
  status.className = `pill ${kind}`;
  status.hidden = !text;
}

// --- detect on each new cow / new frame until confirmed (the page option) ---------------------

function nothingPlaced() {
  return CAMS.every((cam) => [0, 1, 2, 3].every((i) => !placed(cam, i)));
}

// Due: the option is on, nothing is in flight, no job runs, the operator has placed nothing (no
// click, nothing confirmed) and is not moving a proposal; live: each tick; frozen: once per pair.
function autoDetectDue() {
  if (!state.autoDetect || state.detecting || !isOperator() || jobRunning() || !nothingPlaced()) return false;
  const d = state.detection;
  if (d && (state.correcting || d.corrected.left.some(Boolean) || d.corrected.right.some(Boolean))) return false;
  if (state.frozen) return !(d && d.frameId === state.frameId);
  return true;
}

let autoDetectTimer = null;
function scheduleAutoDetect(delay_ms) {
  clearTimeout(autoDetectTimer);
  if (state.autoDetect) autoDetectTimer = setTimeout(autoDetectTick, delay_ms);
}

async function autoDetectTick() {
  const started = performance.now();
  if (autoDetectDue()) await detect({ auto: true });
  scheduleAutoDetect(Math.max(0, DETECT_PERIOD_MS - (performance.now() - started)));
}

function setAutoDetect(on) {
  state.autoDetect = on;
  document.getElementById("auto-detect").checked = on;
  try { localStorage.setItem("mothership.autoDetect", on ? "on" : "off"); } catch (e) { /* ignore */ }
  if (on) scheduleAutoDetect(0); else clearTimeout(autoDetectTimer);
}

// The cow in the stall, from /state and the "cow" event (whoever said she arrived): shown in the cow
// panel; a new one (with the option on and no job running) starts the search again on live frames —
// the previous cow's points go.
/** @param {string | null} tag */
async function noteCow(tag) {
  const before = state.cowTag;
  state.cowTag = tag;
  if (tag !== before && tag !== null) loadCow(tag);
  if (before === undefined || tag === before || tag === null || !state.autoDetect || jobRunning()) return;
  try {
    if (state.frozen) await unfreeze(); else clearPicks();
  } catch (e) { setHint(`cannot unfreeze for the new cow: ${e.message}`, true); }
  scheduleAutoDetect(0);
}

// --- automatic apply (server side, opt-in: POST /teats/auto_apply) ---------------------------

async function loadAutoApply() {
  try { showAutoApply(await api("GET", "/teats/auto_apply")); } catch (e) { showAutoApply(null, e.message); }
}

function showAutoApply(setting, error = "") {
  const box = document.getElementById("auto-apply");
  const min = document.getElementById("auto-apply-min");
  const status = document.getElementById("auto-apply-status");
  box.disabled = min.disabled = !isOperator() || !setting;
  if (setting) {
    box.checked = Boolean(setting.enabled);
    min.value = String(setting.min_score);
  }
  status.textContent = error || (setting && setting.enabled
    ? `on (every teat score ≥ ${setting.min_score}; switched on by ${setting.changed_by})` : "off");
  status.className = `status ${error ? "bad" : setting && setting.enabled ? "warn" : ""}`;
}

async function switchAutoApply() {
  const enabled = document.getElementById("auto-apply").checked;
  const minScore = Number(document.getElementById("auto-apply-min").value);
  try {
    showAutoApply(await api("POST", "/teats/auto_apply", { enabled, min_score: minScore }));
  } catch (e) {
    let setting = null; // what the server has now, beside why it refused
    try { setting = await api("GET", "/teats/auto_apply"); } catch (again) { /* shown as refused */ }
    showAutoApply(setting, `refused: ${ApiError.text(e.detail) || e.message}`);
  }
}

// --- cow ------------------------------------------------------------------------------------

document.getElementById("cow-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  const tag = document.getElementById("cow-tag").value.trim();
  const status = document.getElementById("cow-status");
  if (!tag) { status.textContent = "enter her tag"; return; }
  try {
    showCow(await api("POST", `/cows/${encodeURIComponent(tag)}/arrive`));
    rememberTag(tag);
    state.selectionKey = ""; // the verdict depends on the cow: recompute with the same clicks
    if (picksComplete()) submitSelection();
  } catch (e) {
    status.textContent = `refused: ${e.message}`;
    status.className = "status bad";
  }
});

// The cow in the stall and whether her stored pattern feeds the misidentification check: this page's
// arrival answer, or GET /cows/{tag} when the server says another arrived or her pattern was stored.
/** @param {Cow} cow */
function showCow(cow) {
  const status = document.getElementById("cow-status");
  status.textContent = `Cow ${cow.tag} is in the stall.` + (cow.pattern
    ? ` Her stored teat pattern (revision ${cow.pattern.revision}) feeds the misidentification check.`
    : " No stored pattern yet (no misidentification check).");
  status.className = "status good";
  const input = document.getElementById("cow-tag");
  if (document.activeElement !== input) input.value = cow.tag;
}

async function loadCow(tag) {
  try {
    /** @type {Cow} */
    const cow = await api("GET", `/cows/${encodeURIComponent(tag)}`);
    if (state.cowTag === tag) showCow(cow);
  } catch (e) { /* shown by the next cow event or state */ }
}

/** @param {CowEvent} event */
function onCowEvent(event) {
  if (event.event === "arrived") noteCow(event.tag);
  else if (event.event === "pattern" && event.tag === state.cowTag) loadCow(event.tag);
}

function rememberTag(tag) {
  let tags = [];
  try { tags = JSON.parse(localStorage.getItem("mothership.cows") || "[]"); } catch (e) { tags = []; }
  tags = [tag, ...tags.filter((t) => t !== tag)].slice(0, 30);
  try { localStorage.setItem("mothership.cows", JSON.stringify(tags)); } catch (e) { /* ignore */ }
  fillTags(tags);
}

function fillTags(tags) {
  const list = document.getElementById("cow-tags");
  list.replaceChildren(...tags.map((t) => el("option", { value: t })));
}

// --- Apply and the job -----------------------------------------------------------------------
// The job shown is the one the server runs, whoever started it: its record comes with every state
// message (`job`), its steps and cups as they happen with the "job" events; none is polled. After a
// reconnection GET /jobs/{id} once catches up on what the socket missed.

function isOperator() {
  return state.role === "" || state.role === "operator" || state.role === "admin";
}

/** @param {Job | null} job */
function isTerminal(job) {
  return Boolean(job) && FINAL_JOB_STATES.has(job.state);
}

function jobRunning() {
  return Boolean(state.job) && !isTerminal(state.job);
}

function renderApply() {
  const button = document.getElementById("apply");
  button.hidden = !isOperator();
  button.disabled = !selectionUsable() || jobRunning() || estopLatched() || bringingUp();
  const blockers = applyBlockers();
  button.title = blockers.length ? `Apply is refused now: ${blockers.join("; ")}` : bringingUp() ? "the lab is still being brought up (homing)" : "";
  const list = document.getElementById("apply-blockers");
  if (list) list.replaceChildren(...blockers.map((text) => el("li", { text })));
}

// What the server would refuse Apply for now (server/readiness.py, in /state): no calibration, a
// stale transform, a device not connected, axes not homed — each in words with what to do.
function applyBlockers() {
  const s = state.lastState;
  return s && Array.isArray(s.apply_blockers) ? s.apply_blockers.map((b) => b.message) : [];
}

// The server refuses Apply (409) while it homes the devices after start-up or a reset.
function bringingUp() {
  const s = state.lastState;
  return Boolean(s && s.bringup && s.bringup.state === "running");
}

function estopLatched() {
  return Boolean(state.lastState && state.lastState.estop.latched);
}

document.getElementById("apply").addEventListener("click", async () => {
  const status = document.getElementById("apply-status");
  try {
    const selectionId = state.selection && state.selection.selection_id;
    /** @type {Applied} */
    const answer = await api("POST", "/apply", selectionId != null ? { selection_id: selectionId } : {});
    followJob(answer.job_id);
    status.textContent = `job ${answer.job_id} started`;
    status.className = "status good";
    renderJob();
  } catch (e) {
    status.textContent = e.status === 409 ? `refused: ${ApiError.text(e.detail)}` : e.status === 422 ? `no valid plan: ${ApiError.text(e.detail)}` : e.message;
    status.className = "status bad";
  }
});

// A job as known before its record comes: the record's lists, empty (the fields Job may leave out).
/** @returns {Job} */
function newJob(id) {
  return { job_id: id, schedule: "", state: "idle", reasons: [], states: [], steps: [], cups: [], planned: {} };
}

// Show job `id` from now (its record comes with the next state message).
function followJob(id) {
  if (state.jobId === id) return; // its job_started event came first
  state.jobId = id;
  state.job = newJob(id);
}

// The job's record: the state's `job` (the executor's current job), or GET /jobs/{id} after a reconnection.
/** @param {Job} job */
function mergeJob(job) {
  if (job.job_id !== state.jobId) {
    if (jobRunning()) return; // another job (started elsewhere) is followed once ours has ended
    state.jobId = job.job_id;
  }
  const same = state.job && state.job.job_id === job.job_id;
  // Answers and events can cross: a job that has ended never goes back to running.
  if (same && isTerminal(state.job) && !isTerminal(job)) return;
  state.job = Object.assign(same ? state.job : newJob(job.job_id), job);
  renderJob();
}

// An executor event of WS /ws "job": a job started (here, on another page, through the API) is
// followed; its steps, cups and end are shown as they come.
/** @param {ExecutorEvent} event */
function onJobEvent(event) {
  const id = event.job_id;
  if (id === null) return; // the executor's own (no job)
  if (id !== state.jobId && (event.type === "job_started" || !jobRunning())) followJob(id);
  if (id !== state.jobId) return;
  const job = state.job;
  const live = (state.stepStatus[id] = state.stepStatus[id] || {});
  if (event.type === "step_started") live[event.step] = "running";
  else if (event.type === "step_done") live[event.step] = "done";
  else if (event.type === "reattach") {
    state.retries[id] = [...(state.retries[id] || []), { attempt: event.attempt, missed_cups: event.missed_cups }];
  } else if (event.type === "abort") job.reason = event.reason;
  if (event.type === "cups" || event.type === "job_finished") job.cups = event.cups;
  if (event.type === "job_finished") {
    Object.assign(job, { state: event.result, reason: event.reason, outcome: event.outcome,
      cups_on_time_s: event.cups_on_time_s, placement_error_mm: event.placement_error_mm });
  } else if (!isTerminal(job)) job.state = event.state;
  renderJob();
}

// After a reconnection: the followed job's record once (events sent while offline are not resent).
async function catchUpJob() {
  const id = state.jobId;
  if (id === null) return;
  try { mergeJob(await api("GET", `/jobs/${encodeURIComponent(id)}`)); } catch (e) { /* the state messages bring it */ }
}

// The job's steps as planned (job.planned.steps), each with its status: what the job record says
// for the steps already done (job.steps), else what the step_started / step_done events said.
/** @param {Job} job */
function stepsOf(job) {
  const planned = job.planned && job.planned.steps;
  const live = state.stepStatus[job.job_id] || {};
  if (!planned) return job.steps;
  return planned.map((step) => {
    const record = job.steps.find((d) => d.name === step.name);
    if (record) {
      const took = Number.isFinite(record.ended_s) && Number.isFinite(record.started_s) ? record.ended_s - record.started_s : null;
      return Object.assign({}, step, record, { duration_s: took ?? step.duration_s });
    }
    // A job that has ended runs nothing: the step it was in when it stopped (no record: it never
    // ended) was stopped, not still running.
    const status = live[step.name] === "running" && isTerminal(job) ? "stopped" : live[step.name];
    return Object.assign({}, step, { status: status || "pending" });
  });
}

function renderJob() {
  const job = state.job;
  const status = document.getElementById("job-status");
  if (!job) { status.textContent = "idle"; status.className = "pill"; return; }
  const text = job.state;
  status.textContent = `job ${job.job_id}: ${text}`;
  status.className = `pill ${text === "done" ? "good" : isTerminal(job) ? "bad" : "busy"}`;
  const list = document.getElementById("job-steps");
  list.replaceChildren();
  for (const step of stepsOf(job)) {
    const s = String(step.status || "pending");
    const duration = step.duration_s;
    list.append(el("li", { class: `step ${s}` }, el("span", { class: "step-name", text: `${step.phase} · ${step.name}` }),
      el("span", { class: "step-status", text: s + (Number.isFinite(duration) ? ` · ${duration.toFixed(2)} s` : "") })));
  }
  // Cups no teat went into at the top of the rise, tried again (server/executor/reattach.py).
  const retries = (job.planned && job.planned.reattach && job.planned.reattach.attempts) || state.retries[job.job_id] || [];
  for (const r of retries) {
    const cups = r.missed_cups.join(", ");
    const after = Array.isArray(r.engaged_after) ? r.missed_cups.map((n) => r.engaged_after[n - 1]) : null;
    const s = after == null ? "running" : after.every(Boolean) ? "done" : "missed";
    list.append(el("li", { class: `step reattach ${s}` },
      el("span", { class: "step-name", text: `applying · retry ${r.attempt} for cup ${cups}` }),
      el("span", { class: "step-status", text: after == null ? "re-aiming" : after.every(Boolean) ? "on" : "not on" })));
  }
  if (job.cups.length) renderCups(job.cups);
  // Why it ended as it did, in words: an abort's reason, or the cups left off (job.outcome).
  const reason = document.getElementById("job-reason");
  const outcome = job.outcome || null;
  // An ended job says all of it: why it stopped, each cup left off with its reason (the outcome's
  // summary), and, after an abort or fault, that the effector went back out from under the cow.
  const parts = job.reason ? [job.reason] : [];
  if (outcome && isTerminal(job) && outcome.summary && outcome.summary !== job.reason) parts.push(outcome.summary);
  if (isTerminal(job) && job.state !== "done" && job.retracted === true) parts.push("the effector retracted");
  const words = parts.join(" — ");
  reason.hidden = !words;
  reason.textContent = words ? `${isTerminal(job) ? "ended" : "now"}: ${words}` : "";
  reason.className = `status ${(outcome && !outcome.complete) || (isTerminal(job) && job.state !== "done") ? "bad" : ""}`;
  renderApply();
}

// The live tracker (server/live_tracking.py): each tip's marker follows the teat on both feeds.
function renderTracking(tracking) {
  const node = document.getElementById("tracking-status");
  if (!tracking) { node.textContent = "tracking: off"; drawTracked(null); return; }
  if (!tracking.following) {
    node.textContent = `tracking: ${tracking.error || tracking.stopped || "not following"}`;
    drawTracked(null);
    return;
  }
  const measured = tracking.measured || [];
  const seen = measured.filter(Boolean).length;
  const rate = Number.isFinite(tracking.rate_hz) ? `${tracking.rate_hz.toFixed(1)} Hz` : "—";
  const latency = Number.isFinite(tracking.latency_ms) ? `${Math.round(tracking.latency_ms)} ms` : "—";
  const lost = (tracking.lost_too_long || []).length ? ` · lost: teat ${tracking.lost_too_long.join(", ")}` : "";
  node.textContent = `tracking: ${seen} of 4 tips in the last pair · ${rate} · latency ${latency}${lost}`;
  drawTracked(tracking);
}

function drawTracked(tracking) {
  state.tracking = tracking;
  for (const cam of CAMS) drawOverlay(cam);
}

// Called by drawOverlay: a ring per tracked tip (solid: measured in the last pair; dashed: predicted).
function drawTrackedMarkers(cam, overlay, px) {
  const tracking = state.tracking;
  const pixels = tracking && tracking.pixels && tracking.pixels[cam];
  if (!Array.isArray(pixels)) return;
  pixels.forEach((p, i) => {
    if (!Array.isArray(p)) return;
    const seen = Boolean(tracking.measured && tracking.measured[i]);
    overlay.append(svg("circle", { class: `tracked ${seen ? "seen" : "lost"}`, cx: p[0], cy: p[1], r: 11 * px,
      fill: "none", stroke: TEAT_COLOURS[i + 1], "stroke-width": 1.5 * px,
      "stroke-dasharray": seen ? "" : `${4 * px} ${3 * px}`, "data-teat": i + 1 }));
  });
}

// Each cup's state, in its column: the job's cups (JobCup) or the world's from the state (CupState;
// an entry without `cup` is the world not read).
/** @param {(JobCup | CupState)[]} cups */
function renderCups(cups) {
  const cells = document.querySelectorAll("#cups tbody td");
  for (const cup of cups) {
    if (!cup.cup) continue;
    const cell = cells[cup.cup - 1];
    cell.textContent = cup.state;
    cell.className = cup.state === "attached" ? "good" : cup.state === "dropped" ? "bad" : "";
  }
}

// --- control of the robot (issue 18) ----------------------------------------------------------
// One operator in control at a time: the pill in the top bar says who (GET /control at start, then
// `control` of each state and the "control" event). Another holder's name means this session's
// selections and Apply are refused until Take control (POST /control/take, in the audit log).

const control = { you: null, holder: null };

function renderControl() {
  const pill = document.getElementById("control");
  const take = document.getElementById("take-control");
  if (!pill || !take) return;
  const holder = control.holder;
  const mine = Boolean(holder && control.you && holder.token_id === control.you.token_id);
  pill.textContent = !holder ? "control: free" : mine ? "control: you" : `control: ${holder.name}`;
  pill.className = `pill ${!holder ? "" : mine ? "good" : "busy"}`;
  pill.title = holder ? `${holder.name} (${holder.role}) holds control of the robot since ${holder.since}`
    : "no one holds control: the first operator to select or apply takes it";
  take.hidden = !isOperator() || !holder || mine;
}

/** @param {ControlHolder | ControlState} value */
function noteControl(value) {
  control.holder = value.holder;
  renderControl();
}

async function takeControl() {
  try {
    /** @type {ControlState} */
    const answer = await api("POST", "/control/take");
    control.you = answer.you;
    noteControl(answer);
  } catch (e) { setHint(`take control failed: ${e.message}`, true); }
}

async function showControl() {
  document.getElementById("role").after(
    el("span", { id: "control", class: "pill", role: "status" }, "control: …"),
    el("button", { id: "take-control", type: "button", hidden: "", title: "Hold control of the robot from now (recorded)" }, "Take control"));
  document.getElementById("take-control").addEventListener("click", takeControl);
  try {
    /** @type {ControlState} */
    const answer = await api("GET", "/control");
    control.you = answer.you;
    noteControl(answer);
  } catch (e) { /* shown from the state once it comes */ }
}

// --- state and events -----------------------------------------------------------------------

const estop = wireEstop(() => refreshState());

/** @param {State} s */
function onState(s) {
  state.lastState = s;
  estop.show(s.estop.latched);
  showDevices(s);
  document.getElementById("faults").textContent = s.faults.length ? `faults: ${s.faults.map((f) => f.message).join("; ")}` : "";
  renderCups(s.cups);
  if (s.job) mergeJob(s.job);
  renderTracking(s.tracking ?? null);
  noteCow(s.cow);
  if (s.control) noteControl(s.control);
  renderRecovery(s.recovery); // recovery.js: after a restart that found an interrupted job
  renderApply();
}

// The freeze a state says (when the page opens or comes back: the "frozen" events say it from then on).
/** @param {State} s */
function freezeOfState(s) {
  showFreeze({ frozen: s.cameras.frozen, frame_id: s.cameras.frozen_frame_id });
}

/** @param {AnyWsMessage} message */
function onEvent(message) {
  const { type, data } = message;
  if (type === "state") onState(data);
  else if (type === "job") onJobEvent(data);
  else if (type === "selection") onSelectionEvent(data);
  else if (type === "frozen") showFreeze(data);
  else if (type === "cow") onCowEvent(data);
  else if (type === "hello") onHello(data);
  else if (type === "estop") {
    estop.show(true);
    refreshState();
  } else if (type === "reset") {
    estop.show(false);
    refreshState();
  } else if (type === "control") {
    noteControl(data); // taken or released, here or by another operator
  } else if (type === "auto_apply") {
    showAutoApply(data); // switched here or by another operator
  } else if (type === "fault") {
    // the console's fault {source, message} or the executor's fault event {reason}
    document.getElementById("faults").textContent = `fault: ${"message" in data ? data.message : data.reason}`;
  }
}

// The socket (re)connected: who this is, the state then and the recent events. The page catches up
// from them: the freeze, the latest selection (unless a freeze since took its points away), the job.
/** @param {HelloData} hello */
function onHello(hello) {
  state.role = hello.role;
  document.getElementById("role").textContent = `role: ${hello.role}`;
  renderApply(); renderDetect(); renderControl();
  const composed_s = hello.state ? Date.parse(hello.state.at) / 1000 : -Infinity;
  if (hello.state) { onState(hello.state); freezeOfState(hello.state); }
  const recent = hello.recent;
  for (const m of recent) if (m.type === "frozen" && m.t > composed_s) showFreeze(m.data); // after the snapshot
  const last = recent.map((m) => m.type).lastIndexOf("selection");
  if (last >= 0) {
    /** @type {SelectionAnswer} */
    const latest = recent[last].data;
    const cleared = recent.slice(last + 1).some((m) => m.type === "frozen" && !(m.data.frozen && m.data.frame_id === latest.frame_id));
    if (!cleared) onSelectionEvent(latest);
  } else catchUpSelection();
  catchUpJob();
}

// GET /teats: the latest selection when the recent events no longer hold it (shown unless the
// cameras are frozen on another pair: its points would not be on the images shown).
async function catchUpSelection() {
  try {
    /** @type {LatestSelection} */
    const latest = await api("GET", "/teats");
    if (latest.selection_id === null || (state.frozen && state.frameId !== latest.frame_id)) return;
    onSelectionEvent(/** @type {SelectionAnswer} */ (latest));
  } catch (e) { /* a viewer sees it with the next selection */ }
}

async function refreshState() {
  try { onState(await api("GET", "/state")); } catch (e) { /* offline: shown by the events pill */ }
}

// --- the 3D view -----------------------------------------------------------------------------

/** @param {Health | null} health @returns {string} the viser client's URL on this browser's host */
function viserUrl(health) {
  const port = health && Number.isInteger(health.viser_port) && health.viser_port > 0 ? health.viser_port : 8080;
  return `${location.protocol}//${location.hostname}:${port}/`;
}

// --- keys -----------------------------------------------------------------------------------

document.addEventListener("keydown", (event) => {
  if (event.key === "Escape") { event.preventDefault(); estop.press(); return; }
  const target = event.target;
  // typing goes to a text field; a checkbox just ticked (e.g. the detect option) leaves the keys to the page
  const typing = target && target.tagName === "INPUT" && !["checkbox", "radio"].includes(target.type);
  if (target && (typing || target.tagName === "TEXTAREA" || target.isContentEditable)) return;
  if (event.ctrlKey || event.metaKey || event.altKey) return;
  if (event.key === "Enter" && state.detection && !state.detection.confirmed) { event.preventDefault(); confirmDetection(); }
  else if (event.key === "d" || event.key === "D") { detect(); event.preventDefault(); }
  else if (["1", "2", "3", "4"].includes(event.key)) { selectTeat(Number(event.key)); event.preventDefault(); }
  else if (event.key === "z" || event.key === "Z" || event.key === "Backspace") { undo(); event.preventDefault(); }
  else if (event.key === "c" || event.key === "C") { clearPicks(); event.preventDefault(); }
  else if (event.key === "n" || event.key === "N") { markNotVisible(); event.preventDefault(); }
  else if (event.key === "f" || event.key === "F") { toggleFreeze(); event.preventDefault(); }
  else if (event.key === "s" || event.key === "S") { const box = document.getElementById("snap"); box.checked = !box.checked; box.dispatchEvent(new Event("change")); }
  else if (event.key === "0") { CAMS.forEach(fitView); }
});

async function toggleFreeze() {
  try {
    if (state.frozen) await unfreeze();
    else await freeze();
  } catch (e) {
    setHint(`freeze failed: ${e.message}`, true);
  }
}

// --- start ----------------------------------------------------------------------------------

async function start() {
  document.getElementById("freeze").addEventListener("click", toggleFreeze);
  document.getElementById("detect").addEventListener("click", () => detect());
  document.getElementById("auto-detect").addEventListener("change", (event) => setAutoDetect(event.target.checked));
  document.getElementById("auto-apply").addEventListener("change", switchAutoApply);
  document.getElementById("auto-apply-min").addEventListener("change", switchAutoApply);
  document.getElementById("undo").addEventListener("click", undo);
  document.getElementById("not-visible").addEventListener("click", markNotVisible);
  document.getElementById("clear").addEventListener("click", () => clearPicks());
  document.getElementById("reset-view").addEventListener("click", () => CAMS.forEach(fitView));
  document.getElementById("snap").addEventListener("change", (event) => {
    state.snap = event.target.checked;
    if (picksComplete()) submitSelection();
  });
  for (const button of document.querySelectorAll(".teat-pick")) {
    button.addEventListener("click", () => selectTeat(Number(button.dataset.teat)));
  }
  try { fillTags(JSON.parse(localStorage.getItem("mothership.cows") || "[]")); } catch (e) { /* ignore */ }

  const bar = await fillTopbar();
  if (!bar) return;
  state.health = bar.health;
  state.role = (bar.me && bar.me.role) || state.role;
  document.getElementById("role").textContent = state.role ? `role: ${state.role}` : "";
  await showControl();
  try {
    /** @type {Cameras} */
    const cameras = await api("GET", "/cameras");
    for (const c of cameras.cameras) if (CAMS.includes(c.name)) state.size[c.name] = [c.width_px, c.height_px];
    if (cameras.frozen) {
      state.frozen = true;
      state.frameId = cameras.frozen_frame_id;
    }
  } catch (e) {
    if (e.status === 401) return;
  }
  for (const cam of CAMS) { wireFeed(cam); layoutOverlay(cam); }
  window.addEventListener("resize", () => CAMS.forEach(applyView));
  if (state.frozen) showFrozen(state.frameId); else showLive();
  renderFreeze();
  selectTeat(1);
  renderPickTable();
  renderApply();
  renderDetect();
  loadAutoApply();
  let autoDetect = null;
  try { autoDetect = localStorage.getItem("mothership.autoDetect"); } catch (e) { /* ignore */ }
  setAutoDetect(autoDetect === "on" && isOperator()); // off by default

  const url = viserUrl(state.health);
  document.getElementById("scene-link").href = url;
  const sceneOn = document.getElementById("scene-on");
  let remembered = null;
  try { remembered = localStorage.getItem("mothership.scene"); } catch (e) { /* ignore */ }
  sceneOn.checked = remembered !== "off";
  function showScene() {
    const frame = document.getElementById("scene");
    // An empty iframe costs nothing; the viser client renders with WebGL all the time it is loaded.
    if (sceneOn.checked) { if (frame.getAttribute("src") !== url) frame.src = url; frame.hidden = false; }
    else { frame.removeAttribute("src"); frame.src = "about:blank"; frame.hidden = true; }
    try { localStorage.setItem("mothership.scene", sceneOn.checked ? "on" : "off"); } catch (e) { /* ignore */ }
  }
  sceneOn.addEventListener("change", showScene);
  showScene();
  state.viserUrl = url;

  // Each (re)connection's hello brings the state (the job among it) and the recent events.
  connectEvents(onEvent, setEventsStatus);
  refreshState();
  // The WebSocket carries state; this slow poll only covers a dropped socket.
  setInterval(() => { if (!document.getElementById("ws-status").classList.contains("good")) refreshState(); }, 2000);
}

start();
