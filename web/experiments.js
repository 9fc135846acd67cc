// The experiments page (issue 8): start one of the thesis's experiments, a progress bar fed by the
// "experiment" WS events (polling as the fallback), then its report: the thesis's figures beside
// ours, the plots, and links to report.md, summary.json and the raw CSV.
"use strict";

const exp = { current: null, shown: null };
window.mothershipExperiments = exp;

function setProgress(fraction, text, failed = false) {
  const node = document.getElementById("experiment-progress");
  const percent = Math.round(100 * Math.max(0, Math.min(1, fraction || 0)));
  node.querySelector(".bar").style.width = `${percent}%`;
  node.querySelector(".label").textContent = `${percent}%${text ? ` · ${text}` : ""}`;
  node.setAttribute("aria-valuenow", String(percent));
  node.classList.toggle("failed", failed);
}

function say(text, kind = "") {
  const node = document.getElementById("run-status");
  node.textContent = text;
  node.className = `status ${kind}`;
}

function filePath(run, name) {
  return `${API}/experiments/${encodeURIComponent(run.experiment)}/runs/${run.run_id}/files/${encodeURIComponent(name)}`;
}

async function loadCatalogue() {
  const body = await api("GET", "/experiments");
  document.querySelector("#catalogue tbody").replaceChildren(...body.experiments.map((e) => {
    const button = el("button", { type: "button", text: "Start", "data-experiment": e.name });
    button.addEventListener("click", () => startRun(e.name));
    return el("tr", {}, el("td", { text: e.name }), el("td", { text: e.description }), el("td", {}, button));
  }));
  renderRuns(body.runs);
  const running = body.runs.find((r) => r.status === "running");
  if (running) follow(running);
}

function renderRuns(runs) {
  document.querySelector("#runs tbody").replaceChildren(...runs.slice().reverse().map((run) => {
    const show = el("button", { type: "button", text: "Show" });
    show.disabled = run.status !== "done";
    show.addEventListener("click", () => showReport(run));
    const seconds = run.finished_at ? run.finished_at - run.started_at : null;
    return el("tr", {}, el("td", { text: String(run.run_id) }), el("td", { text: run.experiment }),
      el("td", { text: String(run.seed) }), el("td", { text: run.quick ? "yes" : "no" }),
      el("td", { class: run.status === "failed" ? "bad" : run.status === "done" ? "good" : "", text: run.status }),
      el("td", { class: "num", text: seconds === null ? "" : fmt(seconds, 1) }), el("td", {}, show));
  }));
}

async function startRun(name) {
  const body = { seed: Number(document.getElementById("seed").value) || 0, quick: document.getElementById("quick").checked };
  try {
    const run = await api("POST", `/experiments/${encodeURIComponent(name)}/runs`, body);
    follow(run);
  } catch (e) {
    say(`not started: ${e.message}`, "bad");
  }
}

function follow(run) {
  exp.current = run;
  document.getElementById("run-name").textContent = `${run.experiment} · run ${run.run_id} · seed ${run.seed}`;
  document.getElementById("report").hidden = true;
  setProgress(run.progress, run.message);
  say("running…");
  poll(run);
}

async function poll(run) {
  for (;;) {
    let now;
    try { now = await api("GET", `/experiments/${encodeURIComponent(run.experiment)}/runs/${run.run_id}`); } catch (e) { return; }
    if (now.status !== "running") { finished(now); return; }
    if (exp.current && exp.current.run_id === now.run_id) setProgress(Math.max(now.progress, currentPercent() / 100), now.message);
    await new Promise((resolve) => setTimeout(resolve, 1000));
  }
}

function currentPercent() {
  return Number(document.getElementById("experiment-progress").getAttribute("aria-valuenow")) || 0;
}

function finished(run) {
  if (exp.shown === run.run_id) return;
  if (run.status === "failed") {
    setProgress(run.progress, "failed", true);
    say(`failed: ${run.error}`, "bad");
  } else {
    setProgress(1, "done");
    say(`done in ${fmt(run.summary.elapsed_s, 1)} s`, "good");
    showReport(run);
  }
  api("GET", "/experiments").then((body) => renderRuns(body.runs)).catch(() => {});
}

async function showReport(run) {
  exp.shown = run.run_id;
  document.getElementById("run-name").textContent = `${run.experiment} · run ${run.run_id} · seed ${run.seed}`;
  document.getElementById("report").hidden = false;
  const comparisons = Object.entries(run.summary.comparisons || {});
  document.querySelector("#comparisons tbody").replaceChildren(...comparisons.map(([key, c]) =>
    el("tr", {}, el("td", { text: key }), el("td", { class: "num", text: fmt(c.ours, 3) }),
      el("td", { class: "num", text: fmt(c.thesis, 3) }), el("td", { class: "num", text: fmt(c.difference, 3) }),
      el("td", { text: c.unit || "" }), el("td", { text: c.source || "" }))));
  document.getElementById("files").replaceChildren(...run.files.map((name) =>
    el("a", { href: filePath(run, name), target: "_blank", text: name })));
  document.getElementById("figures").replaceChildren(...run.files.filter((name) => name.endsWith(".png")).map((name) =>
    el("figure", {}, el("img", { src: filePath(run, name), alt: name }), el("figcaption", { class: "hint", text: name }))));
  try {
    const response = await fetch(filePath(run, "report.md"), { credentials: "same-origin" });
    document.getElementById("report-md").textContent = await response.text();
  } catch (e) { /* the links remain */ }
}

function onEvent(message) {
  if (message.type === "experiment") {
    const data = message.data;
    if (!exp.current || data.run_id !== exp.current.run_id) return;
    if (data.event === "progress") setProgress(data.progress, data.message);
    else if (data.event === "finished") finished(data);
  } else {
    estopBar.event(message);
  }
}

const estopBar = wireEstop();

async function start() {
  if (!(await fillTopbar())) return;
  document.getElementById("runs-refresh").addEventListener("click", () => api("GET", "/experiments").then((b) => renderRuns(b.runs)));
  connectEvents(onEvent, setEventsStatus);
  setProgress(0, "no run yet");
  await loadCatalogue();
}

start();
