// Shared by every page (operator, dashboard, setup, calibration, experiments, sign-in): REST calls, the
// event WebSocket, the top bar with the E-stop. Plain browser JavaScript, no build step.
// The session is an HttpOnly cookie set by POST /api/v1/auth/signin, so every same-origin
// request (fetch and WebSocket) carries it; this code never sees the token after sign-in.
"use strict";

// The shapes of the server's messages (generated from server/schemas.py: `mothership web-types`).
/** @typedef {import("./types.js").AnyWsMessage} AnyWsMessage */
/** @typedef {import("./types.js").Health} Health */
/** @typedef {import("./types.js").Me} Me */
/** @typedef {import("./types.js").State} State */

const API = "/api/v1";
// Every request carries this header: the server refuses a cookie-signed request that changes something
// without it (CSRF defence beside SameSite=Strict; server/auth.py). Another site cannot add it.
const REQUEST_HEADERS = Object.freeze({ "X-Mothership-Request": "1" });

class ApiError extends Error {
  constructor(status, detail) {
    super(`${status}: ${ApiError.text(detail)}`);
    this.status = status;
    this.detail = detail;
  }

  // FastAPI's 422 detail is a list of {loc, msg}; say which field and why.
  static text(detail) {
    if (detail == null) return "";
    if (typeof detail === "string") return detail;
    if (Array.isArray(detail)) {
      return detail.map((d) => (d && d.msg ? `${(d.loc || []).slice(1).join(".") || "body"}: ${d.msg}` : JSON.stringify(d))).join("; ");
    }
    if (detail.detail !== undefined) return ApiError.text(detail.detail);
    if (detail.message) return detail.message;
    return JSON.stringify(detail);
  }
}

function goToSignIn() {
  const here = location.pathname.split("/").pop() || "index.html";
  if (here.startsWith("signin")) return;
  location.href = `signin.html?next=${encodeURIComponent(here + location.search)}`;
}

// fetch JSON from the API. 401 sends the browser to the sign-in page; other errors throw ApiError.
async function api(method, path, body) {
  const options = { method, headers: { ...REQUEST_HEADERS }, credentials: "same-origin" };
  if (body !== undefined) {
    options.headers["Content-Type"] = "application/json";
    options.body = JSON.stringify(body);
  }
  const response = await fetch(API + path, options);
  const type = response.headers.get("content-type") || "";
  const data = type.includes("json") ? await response.json().catch(() => null) : await response.text();
  if (response.status === 401) {
    goToSignIn();
    throw new ApiError(401, data);
  }
  if (!response.ok) throw new ApiError(response.status, data);
  return data;
}

// The event WebSocket, reconnected with back-off. Each (re)connection starts with a "hello" message
// (the state and the recent events: what a page catches up from).
/**
 * @param {(message: AnyWsMessage) => void} onMessage
 * @param {(online: boolean) => void} [onStatus]
 */
function connectEvents(onMessage, onStatus) {
  let socket = null;
  let delay_ms = 500;
  let closed = false;
  function open() {
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    socket = new WebSocket(`${scheme}://${location.host}${API}/ws`);
    socket.onopen = () => { delay_ms = 500; onStatus && onStatus(true); };
    socket.onmessage = (event) => {
      let message;
      try { message = JSON.parse(event.data); } catch (e) { return; }
      try { onMessage(message); } catch (e) { console.error("event handler", e); }
    };
    socket.onclose = (event) => {
      onStatus && onStatus(false);
      if (closed) return;
      if (event.code === 4401 || event.code === 1008) { goToSignIn(); return; }
      setTimeout(open, delay_ms);
      delay_ms = Math.min(delay_ms * 2, 5000);
    };
  }
  open();
  return { close() { closed = true; if (socket) socket.close(); } };
}

function fmt(x, digits = 1) {
  return Number.isFinite(x) ? Number(x).toFixed(digits) : "—";
}

function el(tag, attributes = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attributes)) {
    if (key === "class") node.className = value;
    else if (key === "text") node.textContent = value;
    else node.setAttribute(key, value);
  }
  for (const child of children) node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  return node;
}

// --- the top bar ------------------------------------------------------------------------------
// A page asks for it with <header class="topbar" data-page="operator|dashboard|setup|calibration|experiments">
// </header> before its scripts; this file fills it in as it loads, so the page's own script finds
// #estop, #reset, #estop-status, #mode, #role, #ws-status and #signout already there.

const TOPBAR_PAGES = {
  operator: {
    href: "index.html", link: "Operator page", brand: "Mothership", extra: { id: "faults", class: "faults" },
    reset: "Clear the E-stop latch once the cause is cleared", estop: "Stop every motion now (Esc)",
  },
  dashboard: { href: "dashboard.html", link: "Dashboard", brand: "Mothership · monitoring" },
  setup: { href: "setup.html", link: "Setup", brand: "Mothership · bring-up" },
  calibration: { href: "calibration.html", link: "Calibration", brand: "Mothership · calibration", extra: { id: "active", class: "pill" } },
  experiments: { href: "experiments.html", link: "Experiments", brand: "Mothership · experiments" },
};

function renderTopbar() {
  const bar = document.querySelector("header.topbar[data-page]");
  if (!bar) return null;
  const page = TOPBAR_PAGES[bar.dataset.page];
  if (!page) throw new Error(`topbar: data-page ${JSON.stringify(bar.dataset.page)} is not one of ${Object.keys(TOPBAR_PAGES).join(", ")}`);
  const links = Object.values(TOPBAR_PAGES).map((p) => el("a", p === page ? { href: p.href, class: "here" } : { href: p.href }, p.link));
  bar.replaceChildren(
    el("span", { class: "brand" }, page.brand),
    el("span", { id: "mode", class: "pill" }, "…"),
    el("span", { id: "role", class: "pill" }),
    el("span", { id: "ws-status", class: "pill off" }, "events: offline"),
    el("a", { id: "devices", class: "pill", href: "setup.html", title: "devices and calibration" }, "devices: …"),
    ...(page.extra ? [el("span", page.extra)] : []),
    el("span", { class: "spacer" }),
    el("span", { id: "estop-status", class: "estop-status", role: "status" }),
    el("button", { id: "reset", type: "button", title: page.reset || "Clear the E-stop latch (operator role)" }, "Reset"),
    el("button", { id: "estop", type: "button", class: "estop", title: page.estop || "Stop every motion now" }, "E-STOP"),
    el("nav", {}, ...links),
    el("button", { id: "signout", type: "button" }, "Sign out"),
  );
  return bar;
}

renderTopbar();

// The events pill: live or offline.
function setEventsStatus(online) {
  const pill = document.getElementById("ws-status");
  pill.textContent = online ? "events: live" : "events: offline";
  pill.className = `pill ${online ? "good" : "off"}`;
}

// Sign out, the server's mode and this session's role in the top bar. Returns {health, me} (either
// null when its request failed), or null after a 401 (the page is on its way to the sign-in page).
async function fillTopbar() {
  document.getElementById("signout").addEventListener("click", signOut);
  const mode = document.getElementById("mode");
  /** @type {Health | null} */
  let health = null;
  /** @type {Me | null} */
  let me = null;
  try {
    health = await api("GET", "/health");
    mode.textContent = `${health.mode} · v${health.version}`;
  } catch (e) { mode.textContent = "server unreachable"; }
  try {
    me = await api("GET", "/auth/me");
    document.getElementById("role").textContent = `role: ${me.role}`;
  } catch (e) { if (e.status === 401) return null; }
  watchDevices();
  return { health, me };
}

// The devices pill of the top bar (issue 19): every device connected, or which are not (and no
// calibration), with the port, the error and the fix in its tooltip. `s` is a GET /state snapshot;
// fillTopbar polls it, and pages with the event socket call this on each state message too.
/** @param {State} s */
function showDevices(s) {
  const pill = document.getElementById("devices");
  if (!pill || !s || !s.devices) return;
  const down = Object.entries(s.devices).filter(([, d]) => d.state !== "connected");
  const noCalibration = Boolean(s.calibration && s.calibration.active === false);
  const parts = down.map(([name, d]) => `${name} ${d.state}`);
  if (noCalibration) parts.push("no calibration");
  pill.textContent = parts.length ? parts.join(" · ") : "devices: connected";
  pill.className = `pill ${parts.length ? "bad" : "good"}`;
  const lines = down.map(([name, d]) => `${name} (${d.port}): ${d.error || d.state}${d.fix ? ` — fix: ${d.fix}` : ""}`);
  if (noCalibration) lines.push(`no active calibration: ${s.calibration.error || "make one on the calibration page"}`);
  pill.title = lines.join("\n") || "every device answers";
}

function watchDevices(period_ms = 3000) {
  const look = async () => { try { showDevices(await api("GET", "/state")); } catch (e) { /* shown by the other pills */ } };
  look();
  return setInterval(look, period_ms);
}

// The E-stop bar every page shows: E-STOP (any signed-in role) and Reset after an E-stop.
function wireEstop(onChange) {
  const stop = document.getElementById("estop");
  const reset = document.getElementById("reset");
  const status = document.getElementById("estop-status");
  async function press() {
    stop.classList.add("pressed");
    try {
      await api("POST", "/estop");
      status.textContent = "E-STOP latched";
      status.className = "estop-status latched";
    } catch (e) {
      status.textContent = `E-stop request failed: ${e.message} — use the hardware E-stop`;
      status.className = "estop-status error";
    } finally {
      stop.classList.remove("pressed");
      onChange && onChange();
    }
  }
  stop.addEventListener("click", press);
  if (reset) {
    reset.addEventListener("click", async () => {
      try {
        await api("POST", "/reset");
        status.textContent = "reset";
        status.className = "estop-status";
      } catch (e) {
        status.textContent = `reset refused: ${e.message}`;
        status.className = "estop-status error";
      }
      onChange && onChange();
    });
  }
  function show(latched) {
    if (latched === true) { status.textContent = "E-STOP latched"; status.className = "estop-status latched"; }
    else if (latched === false && status.classList.contains("latched")) { status.textContent = "clear"; status.className = "estop-status"; }
    document.body.classList.toggle("estopped", latched === true);
  }
  return {
    press,
    show,
    // An "estop" or "reset" message from the event socket: shown; false for any other message.
    event(message) {
      if (message.type !== "estop" && message.type !== "reset") return false;
      show(message.type === "estop");
      return true;
    },
  };
}

// The role of this session, remembered by the sign-in page (only to hide buttons; the server decides).
function sessionRole() {
  try { return sessionStorage.getItem("mothership.role") || localStorage.getItem("mothership.role") || ""; }
  catch (e) { return ""; }
}

async function signOut() {
  try { await api("POST", "/auth/signout"); } catch (e) { /* the cookie may already be gone */ }
  try { sessionStorage.removeItem("mothership.role"); localStorage.removeItem("mothership.role"); } catch (e) { /* ignore */ }
  location.href = "signin.html";
}
