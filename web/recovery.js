// The recovery after a restart (server/crash_recovery.py; issue 18, "Crashes"): when the console started
// after a job it never saw end (killed, crashed, or stopped after a job left the arms where an E-stop
// stopped them), nothing moves until an operator confirms the retract. Every page that shows the state
// (operator, dashboard) shows this panel under the top bar: which job, what the retract will do, and, for
// an operator, the button that confirms it (POST /api/v1/recovery {"confirm": true}); then its progress
// and its outcome, every cup accounted for or what to look at. The server decides: a viewer's click would
// be refused (403), so the button is shown only to operators and admins.
"use strict";

/** @typedef {import("./types.js").Recovery} Recovery */
/** @typedef {import("./types.js").RecoveryCup} RecoveryCup */

const recoveryPanel = (() => {
  /** @type {HTMLElement | null} */
  let panel = null;
  let asking = false;   // a POST /recovery is on its way
  let refused = "";     // the server's reason for refusing the last confirmation (shown until the next state)

  function build() {
    if (panel) return panel;
    panel = el("section", { id: "recovery", class: "recovery", role: "alert", "aria-live": "assertive" },
      el("p", { id: "recovery-text" }),
      el("ul", { id: "recovery-cups" }),
      el("button", { id: "recovery-confirm", type: "button",
                     title: "Retract from where the devices are now: down, arms folded, out through the cow's "
                       + "entry point if under her; then every cup is checked" }, "Confirm recovery: retract now"),
      el("span", { id: "recovery-status", class: "status", role: "status" }));
    panel.hidden = true;
    const bar = document.querySelector("header.topbar");
    if (bar) bar.after(panel); else document.body.prepend(panel);
    panel.querySelector("#recovery-confirm").addEventListener("click", confirmRecovery);
    return panel;
  }

  async function confirmRecovery() {
    const status = document.getElementById("recovery-status");
    asking = true;
    refused = "";
    document.getElementById("recovery-confirm").disabled = true;
    status.textContent = "asking the console to retract…";
    status.className = "status";
    try {
      show(/** @type {Recovery} */ (await api("POST", "/recovery", { confirm: true })));
    } catch (error) {
      refused = error instanceof ApiError ? ApiError.text(error.detail) : String(error);
      status.textContent = `refused: ${refused}`;
      status.className = "status bad";
    } finally {
      asking = false;
      const button = document.getElementById("recovery-confirm");
      if (button) button.disabled = false;
    }
  }

  function mayConfirm() {
    const role = sessionRole();
    return role === "" || role === "operator" || role === "admin";
  }

  /** @param {RecoveryCup} cup */
  function cupLine(cup) {
    const was = cup.last_known_state ? ` (last recorded: ${cup.last_known_state})` : "";
    return el("li", { class: cup.accounted ? "" : "bad", text: `cup ${cup.cup}: ${cup.state}${was}` });
  }

  // /state's (or the POST's) `recovery`: shown while one is needed, running or failed; its outcome once done.
  /** @param {Recovery | null | undefined} recovery */
  function show(recovery) {
    const node = build();
    if (!recovery || recovery.state === "not needed") { node.hidden = true; return; }
    node.hidden = false;
    node.dataset.state = recovery.state;
    const jobs = (recovery.job_ids || []).join(", ") || "a job";
    const result = recovery.result || null;
    const text = document.getElementById("recovery-text");
    const status = document.getElementById("recovery-status");
    const button = document.getElementById("recovery-confirm");
    const cups = document.getElementById("recovery-cups");
    cups.replaceChildren(...((result && Array.isArray(result.cups)) ? result.cups.map(cupLine) : []));
    if (recovery.state === "needed") {
      text.textContent = `Job ${jobs} did not end while the console ran (it was killed, crashed, or stopped with `
        + "the arms where an E-stop left them). Nothing moves — no homing, no job, no reset — until an operator "
        + "confirms the recovery: the arms go down, fold, and leave through the cow's entry point if they are "
        + "under her; then every cup is checked. Clear the stall of people first.";
      button.hidden = !mayConfirm();
      if (!asking && !refused) { status.textContent = mayConfirm() ? "" : "an operator must confirm it"; status.className = "status"; }
    } else if (recovery.state === "running") {
      text.textContent = `Recovering job ${jobs}: retracting from where the devices are…`;
      button.hidden = true;
      status.textContent = "running (E-STOP stops it)";
      status.className = "status warn";
    } else if (recovery.state === "failed") {
      const why = (result && result.reason) || "the retract did not finish";
      text.textContent = `The recovery of job ${jobs} failed: ${why}. Nothing moves until it is confirmed again; `
        + "fix the cause first (reset a device, release the E-stop button).";
      button.hidden = !mayConfirm();
      button.textContent = "Confirm the recovery again";
      status.textContent = "failed";
      status.className = "status bad";
    } else if (recovery.state === "done") {
      const how = result && result.way_out ? ` (${result.way_out})` : "";
      text.textContent = `Recovery done: job ${jobs} retracted${how}, every cup accounted for. `
        + "Look at the cups below before the next cow.";
      button.hidden = true;
      status.textContent = "done";
      status.className = "status ok";
    }
  }

  return { show };
})();

// What a page calls with each state (GET /state or a /ws state message).
/** @param {Recovery | null | undefined} recovery */
function renderRecovery(recovery) {
  recoveryPanel.show(recovery);
}
