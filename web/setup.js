// The bring-up checklist (issue 19): GET /api/v1/setup's steps — devices connected → homed → stereo
// calibration → camera→robot transform → ready — each with its state, why, and its link or button.
// The rules live on the server (server/setup_steps.py over server/readiness.py); this page only shows
// them and sends the buttons' requests, then asks again.
"use strict";

const STEP_PILL = { done: "good", todo: "off", failed: "bad", waiting: "", running: "busy", skipped: "" };
const API_PREFIX = "/api/v1";
const setupState = { body: null, loadedAt: 0, loading: null };
window.mothershipSetup = setupState;

function actionNode(action) {
  if (action.kind === "link") return el("a", { class: "setup-link", href: action.href }, action.label);
  const button = el("button", { type: "button", class: "setup-action", "data-path": action.path,
    title: `${action.method} ${action.path} (${action.role} role)` }, action.label);
  if (action.device) button.dataset.device = action.device;
  if (!["", "operator", "admin"].includes(sessionRole())) {
    button.disabled = true;
    button.title = `needs the ${action.role} role: ${action.method} ${action.path}`;
  }
  return button;
}

function renderSetup(body) {
  setupState.body = body;
  setupState.loadedAt = Date.now();
  const ready = document.getElementById("setup-ready");
  ready.textContent = body.ready ? "ready for Apply" : "not ready";
  ready.className = `pill ${body.ready ? "good" : "bad"}`;
  document.getElementById("setup-steps").replaceChildren(...body.steps.map((step) => el("li",
    { class: `setup-step ${step.state}`, "data-step": step.id, "data-state": step.state },
    el("div", { class: "row" },
      el("span", { class: "step-title" }, step.title),
      el("span", { class: `pill step-state ${STEP_PILL[step.state] || ""}` }, step.state),
      ...step.actions.map(actionNode)),
    el("p", { class: "why" }, step.why))));
}

async function loadSetup() {
  if (setupState.loading) return setupState.loading;  // one request at a time
  setupState.loading = (async () => {
    try {
      renderSetup(await api("GET", "/setup"));
    } catch (e) {
      const status = document.getElementById("setup-status");
      status.textContent = `GET /setup failed: ${e.message}`;
      status.className = "status bad";
    } finally {
      setupState.loading = null;
    }
  })();
  return setupState.loading;
}

async function runAction(button) {
  const full = button.dataset.path;
  const path = full.startsWith(API_PREFIX) ? full.slice(API_PREFIX.length) : full;  // api() adds the prefix
  const status = document.getElementById("setup-status");
  status.textContent = `${button.textContent}…`;
  status.className = "status";
  button.disabled = true;
  try {
    await api("POST", path);
    status.textContent = `${button.textContent}: ok`;
    status.className = "status good";
  } catch (e) {
    status.textContent = `${button.textContent}: ${e.message}`;
    status.className = "status bad";
  } finally {
    button.disabled = false;
  }
  await loadSetup();
}

const estopBar = wireEstop(() => loadSetup());

function onEvent(message) {
  if (estopBar.event(message)) { loadSetup(); return; }
  if (message.type === "state") { showDevices(message.data); return; }
  if (message.type === "hello" && message.data && message.data.role) {
    document.getElementById("role").textContent = `role: ${message.data.role}`;
  }
  // what moves a step: a device coming or going, a calibration activated or re-fitted, a fault
  if (["hello", "device", "calibration", "fault"].includes(message.type)) loadSetup();
}

async function start() {
  document.getElementById("setup-refresh").addEventListener("click", loadSetup);
  document.getElementById("setup-steps").addEventListener("click", (event) => {
    const button = event.target.closest("button.setup-action");
    if (button && !button.disabled) runAction(button);
  });
  if (!(await fillTopbar())) return;
  await loadSetup();
  connectEvents(onEvent, setEventsStatus);
  setInterval(loadSetup, 2000);  // homing and the background reconnects change steps between events
}

start();
