// The rig daemon's status page: plain JavaScript, no build step. Reads /api/status, /api/jobs, /api/captures,
// follows /api/events (Server-Sent Events) and keeps the contact sheet of every camera's latest frame up to date.
"use strict";

const TOKEN_KEY = "rig-daemon-token";
const $ = (id) => document.getElementById(id);
let token = localStorage.getItem(TOKEN_KEY) || "";
let gridKey = "";
let refreshTimer = null;
const pendingThumbs = new Map(); // view -> version, drawn on the next animation frame
let thumbFrame = null;

// A token handed over in the address (#token=..., as `rig daemon` prints it at its first start) is kept, then hidden.
(function takeTokenFromHash() {
  const match = location.hash.match(/token=([^&]+)/);
  if (match) {
    token = decodeURIComponent(match[1]);
    localStorage.setItem(TOKEN_KEY, token);
    history.replaceState(null, "", location.pathname + location.search);
  }
})();

function showMessage(text, isError) {
  const box = $("message");
  box.textContent = text;
  box.className = isError ? "error" : "";
  box.hidden = !text;
}

function text(value) {
  return value === null || value === undefined ? "" : String(value);
}

async function getJSON(path) {
  const response = await fetch(path, { cache: "no-store" });
  if (!response.ok) throw new Error(`${path}: ${response.status}`);
  return response.json();
}

async function post(path, body) {
  if (!token) {
    $("token-box").hidden = false;
    showMessage("Enter the daemon's token first (it is in <data>/daemon/token).", true);
    throw new Error("no token");
  }
  const response = await fetch(path, {
    method: "POST",
    headers: { "Authorization": `Bearer ${token}`, "Content-Type": "application/json" },
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  const answer = await response.json().catch(() => ({}));
  if (response.status === 401) {
    $("token-box").hidden = false;
    showMessage("The daemon refused the token; enter the one in <data>/daemon/token.", true);
    throw new Error("unauthorized");
  }
  if (!response.ok) {
    showMessage(answer.error || `${path}: ${response.status}`, true);
    throw new Error(answer.error || String(response.status));
  }
  return answer;
}

function describe(job) {
  const r = job.request || {};
  if (job.kind === "capture") return `light field, subject ${r.subject}`;
  if (job.kind === "sweep") return `sweep ${r.start_deg}:${r.stop_deg}:${r.step_deg}, subject ${r.subject}`;
  if (job.kind === "calibration") return `calibration, ${r.poses} poses`;
  return "background plates";
}

function percent(job) {
  const p = job.progress || {};
  return p.frames_total ? `${p.frames_done}/${p.frames_total}` : "";
}

// --- the contact sheet -------------------------------------------------------------------------------------------
function buildSheet(rig) {
  const key = `${rig.rows}x${rig.cols}`;
  if (key === gridKey) return;
  gridKey = key;
  const sheet = $("sheet");
  sheet.style.gridTemplateColumns = `repeat(${rig.cols}, 1fr)`;
  sheet.replaceChildren();
  for (const view of rig.views) {
    const figure = document.createElement("figure");
    figure.id = `cell-${view}`;
    const img = document.createElement("img");
    img.id = `thumb-${view}`;
    img.className = "thumb";
    img.alt = view;
    img.dataset.version = "0";
    const caption = document.createElement("figcaption");
    caption.textContent = view;
    figure.append(img, caption);
    sheet.append(figure);
  }
  getJSON("/api/thumbnails").then((answer) => {
    for (const [view, version] of Object.entries(answer.views)) queueThumb(view, version);
  }).catch(() => {});
}

function queueThumb(view, version) {
  pendingThumbs.set(view, version);
  if (thumbFrame === null) thumbFrame = requestAnimationFrame(drawThumbs);
}

function drawThumbs() {
  thumbFrame = null;
  for (const [view, version] of pendingThumbs) {
    const img = $(`thumb-${view}`);
    if (!img || Number(img.dataset.version) >= version) continue;
    img.dataset.version = String(version);
    img.src = `/api/thumbnails/${view}?v=${version}`;
    const cell = $(`cell-${view}`);
    cell.classList.add("fresh");
    setTimeout(() => cell.classList.remove("fresh"), 600);
  }
  pendingThumbs.clear();
}

// --- state, queue, captures --------------------------------------------------------------------------------------
function showStatus(status) {
  const badge = $("state");
  badge.textContent = status.state;
  badge.dataset.state = status.state;
  const rig = status.rig;
  $("rig-name").textContent = `${rig.name} (${rig.backend}, ${rig.rows}×${rig.cols})`;
  const facts = {
    backend: rig.backend, cameras: `${rig.rows}×${rig.cols} at ${rig.image_size.join("×")}`, config: rig.config,
    "data root": status.daemon.data_root, turntable: rig.turntable ? `${rig.turntable.state} at ` +
      `${Number(rig.turntable.position_deg).toFixed(1)}°` : (rig.turntable_enabled ? "idle" : "none"),
    "e-stop": status.estop ? `since ${status.estop.since}: ${status.estop.reason}` : "clear",
  };
  $("rig").replaceChildren(...Object.entries(facts).flatMap(([k, v]) => {
    const dt = document.createElement("dt"); dt.textContent = k;
    const dd = document.createElement("dd"); dd.textContent = text(v);
    return [dt, dd];
  }));
  buildSheet(rig);
  showRunning(status.job);
  $("estop-clear").disabled = !status.estop;
  $("resume").disabled = !status.paused || !!status.estop;
  $("pause").disabled = status.paused;
  if (status.state === "estop") showMessage(`E-STOP: ${status.estop.reason}. Clear it to run jobs again.`, true);
}

function showRunning(job) {
  if (!job) {
    $("running").textContent = "none";
    return;
  }
  $("running").textContent = `job ${job.id}: ${describe(job)}`;
  showProgress(job.progress || {});
}

function showProgress(p) {
  $("progress").value = p.fraction || 0;
  $("progress-text").textContent = p.frames_total ? `${p.frames_done} of ${p.frames_total} frames — ${text(p.message)}` : text(p.message);
}

function cell(row, value, className) {
  const td = document.createElement("td");
  if (value instanceof Node) td.append(value); else td.textContent = text(value);
  if (className) td.className = className;
  row.append(td);
  return td;
}

function showQueue(jobs) {
  const body = $("queue").querySelector("tbody");
  body.replaceChildren(...jobs.map((job) => {
    const row = document.createElement("tr");
    row.dataset.job = job.id;
    cell(row, job.id); cell(row, describe(job)); cell(row, job.state); cell(row, percent(job));
    const cancel = document.createElement("button");
    cancel.type = "button";
    cancel.textContent = "Cancel";
    cancel.addEventListener("click", () => post(`/api/jobs/${job.id}/cancel`).then(scheduleRefresh).catch(() => {}));
    cell(row, cancel);
    return row;
  }));
}

function showRecent(jobs) {
  const body = $("recent").querySelector("tbody");
  body.replaceChildren(...jobs.map((job) => {
    const row = document.createElement("tr");
    cell(row, job.id); cell(row, describe(job)); cell(row, job.state);
    if (job.error) cell(row, job.error, "error");
    else if (job.capture_id) {
      const link = document.createElement("a");
      link.href = `/api/captures/${job.capture_id}`;
      link.textContent = job.capture_id;
      cell(row, link);
    } else cell(row, "");
    return row;
  }));
}

function showCaptures(captures) {
  $("captures").replaceChildren(...captures.map((c) => {
    const item = document.createElement("li");
    const link = document.createElement("a");
    link.href = `/api/captures/${c.capture_id}`;
    link.textContent = c.capture_id;
    const who = c.subject !== null ? `subject ${c.subject}` : c.kind;
    item.append(link, ` ${who}, ${c.kind}, ${c.status}, ${c.framesets} frameset(s) `);
    if (c.views > 0) {
      const first = document.createElement("a");
      first.href = `/api/captures/${c.capture_id}/frames/0/r0c0`;
      first.textContent = "r0c0";
      item.append(first);
    }
    return item;
  }));
}

async function refresh() {
  refreshTimer = null;
  try {
    const [status, queued, recent, captures] = await Promise.all([
      getJSON("/api/status"),
      getJSON("/api/jobs?state=queued&limit=100"),
      getJSON("/api/jobs?newest_first=true&limit=15"),
      getJSON("/api/captures?limit=10"),
    ]);
    showStatus(status);
    showQueue([...(status.job ? [status.job] : []), ...queued.jobs]);
    showRecent(recent.jobs.filter((j) => j.state !== "queued" && j.state !== "running"));
    showCaptures(captures.captures);
  } catch (error) {
    showMessage(`cannot reach the daemon: ${error.message}`, true);
  }
}

function scheduleRefresh() {
  if (refreshTimer === null) refreshTimer = setTimeout(refresh, 150);
}

// --- live events -------------------------------------------------------------------------------------------------
function listen() {
  const events = new EventSource("/api/events");
  events.addEventListener("thumbnail", (e) => {
    const data = JSON.parse(e.data);
    queueThumb(data.view, data.version);
  });
  events.addEventListener("progress", (e) => showProgress(JSON.parse(e.data)));
  events.addEventListener("job", scheduleRefresh);
  events.addEventListener("status", scheduleRefresh);
  events.addEventListener("open", () => { if ($("message").textContent.startsWith("cannot reach")) showMessage(""); scheduleRefresh(); });
  events.addEventListener("error", () => showMessage("cannot reach the daemon: reconnecting…", true));
}

// --- controls ----------------------------------------------------------------------------------------------------
function control(id, path) {
  $(id).addEventListener("click", () => post(path).then((status) => { showMessage(""); showStatus(status); scheduleRefresh(); }).catch(() => {}));
}

function kindChanged() {
  const kind = $("kind").value;
  $("subject").disabled = kind === "background" || kind === "calibration";
  $("sweep-fields").hidden = kind !== "sweep";
  $("poses-field").hidden = kind !== "calibration";
}

$("submit-form").addEventListener("submit", (event) => {
  event.preventDefault();
  const kind = $("kind").value;
  const request = { kind };
  if (kind === "capture" || kind === "sweep") request.subject = Number($("subject").value);
  if (kind === "sweep") Object.assign(request, { start_deg: Number($("start").value), stop_deg: Number($("stop").value), step_deg: Number($("step").value) });
  if (kind === "calibration") request.poses = Number($("poses").value);
  post("/api/jobs", request).then((answer) => { showMessage(`queued job ${answer.id}`); scheduleRefresh(); }).catch(() => {});
});
$("kind").addEventListener("change", kindChanged);
$("token-save").addEventListener("click", () => {
  token = $("token").value.trim();
  localStorage.setItem(TOKEN_KEY, token);
  $("token-box").hidden = true;
  showMessage("");
});
control("estop", "/api/estop");
control("estop-clear", "/api/estop/clear");
control("pause", "/api/pause");
control("resume", "/api/resume");
$("token-box").hidden = !!token;
kindChanged();
refresh();
listen();
