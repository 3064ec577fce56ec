// The rig daemon's status page: plain JavaScript, no build step. Reads /api/status, /api/jobs, /api/captures,
// follows /api/events (Server-Sent Events) and keeps the contact sheet of every camera's latest frame up to date.
// Every read but the public status needs the token, sent as an Authorization header (never in a URL or a cookie):
// the event stream is read with fetch() and parsed here, thumbnails, manifests and frames are fetched and shown as
// blob URLs.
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

function authHeaders() {
  return token ? { "Authorization": `Bearer ${token}` } : {};
}

function askForToken(text) {
  $("token-box").hidden = false;
  showMessage(text, true);
}

async function authFetch(path) {
  const response = await fetch(path, { cache: "no-store", headers: authHeaders() });
  if (response.status === 401) {
    askForToken(token ? "The daemon refused the token; enter the one in <data>/daemon/token." :
      "Enter the daemon's token to see jobs, captures and the contact sheet (it is in <data>/daemon/token).");
    throw new Error("unauthorized");
  }
  if (!response.ok) throw new Error(`${path}: ${response.status}`);
  return response;
}

async function getJSON(path) {
  return (await authFetch(path)).json();
}

async function post(path, body) {
  if (!token) {
    askForToken("Enter the daemon's token first (it is in <data>/daemon/token).");
    throw new Error("no token");
  }
  const response = await fetch(path, {
    method: "POST",
    headers: { "Authorization": `Bearer ${token}`, "Content-Type": "application/json" },
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  const answer = await response.json().catch(() => ({}));
  if (response.status === 401) {
    askForToken("The daemon refused the token; enter the one in <data>/daemon/token.");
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
  if (!token) return;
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
    authFetch(`/api/thumbnails/${view}?v=${version}`).then((r) => r.blob()).then((blob) => {
      if (Number(img.dataset.version) !== version) return; // a newer one is on its way
      if (img.src.startsWith("blob:")) URL.revokeObjectURL(img.src);
      img.src = URL.createObjectURL(blob);
    }).catch(() => {});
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
    backend: rig.backend, cameras: `${rig.rows}×${rig.cols}` + (rig.image_size ? ` at ${rig.image_size.join("×")}` : ""),
    config: rig.config,
    "data root": status.daemon.data_root || "(with the token)", turntable: rig.turntable ? `${rig.turntable.state} at ` +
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
      link.dataset.view = "json";
      link.textContent = job.capture_id;
      cell(row, link);
    } else cell(row, "");
    return row;
  }));
}

// Manifests and frames need the token, which a plain link cannot carry: a click fetches them and shows them here.
function viewer(event) {
  const link = event.target.closest("a[data-view]");
  if (!link) return;
  event.preventDefault();
  const path = link.getAttribute("href");
  authFetch(path).then(async (response) => {
    const box = $("viewer");
    $("viewer-title").textContent = path;
    if (link.dataset.view === "image") {
      const img = document.createElement("img");
      img.alt = path;
      img.src = URL.createObjectURL(await response.blob());
      $("viewer-body").replaceChildren(img);
    } else {
      const pre = document.createElement("pre");
      pre.textContent = JSON.stringify(await response.json(), null, 1);
      $("viewer-body").replaceChildren(pre);
    }
    box.hidden = false;
  }).catch((error) => showMessage(`${path}: ${error.message}`, true));
}

function showCaptures(captures) {
  $("captures").replaceChildren(...captures.map((c) => {
    const item = document.createElement("li");
    const link = document.createElement("a");
    link.href = `/api/captures/${c.capture_id}`;
    link.dataset.view = "json";
    link.textContent = c.capture_id;
    const who = c.subject !== null ? `subject ${c.subject}` : c.kind;
    item.append(link, ` ${who}, ${c.kind}, ${c.status}, ${c.framesets} frameset(s) `);
    if (c.views > 0) {
      const first = document.createElement("a");
      first.href = `/api/captures/${c.capture_id}/frames/0/r0c0`;
      first.dataset.view = "image";
      first.textContent = "r0c0";
      item.append(first);
    }
    return item;
  }));
}

async function refresh() {
  refreshTimer = null;
  try {
    const status = await getJSON("/api/status");
    showStatus(status);
    if (!token) return;
    const [queued, recent, captures] = await Promise.all([
      getJSON("/api/jobs?state=queued&limit=100"),
      getJSON("/api/jobs?newest_first=true&limit=15"),
      getJSON("/api/captures?limit=10"),
    ]);
    showQueue([...(status.job ? [status.job] : []), ...queued.jobs]);
    showRecent(recent.jobs.filter((j) => j.state !== "queued" && j.state !== "running"));
    showCaptures(captures.captures);
  } catch (error) {
    if (error.message !== "unauthorized") showMessage(`cannot reach the daemon: ${error.message}`, true);
  }
}

function scheduleRefresh() {
  if (refreshTimer === null) refreshTimer = setTimeout(refresh, 150);
}

// --- live events -------------------------------------------------------------------------------------------------
// An EventSource cannot send the token, so the stream is read with fetch() and parsed here (the text/event-stream
// format: "field: value" lines, an empty line ends an event); it reconnects after a second with ?since= the last id.
const handlers = {
  thumbnail: (data) => queueThumb(data.view, data.version),
  progress: (data) => showProgress(data),
  job: () => scheduleRefresh(),
  status: () => scheduleRefresh(),
};
let lastEventId = null;
let listening = false;

function dispatch(block) {
  let kind = "message", data = "", id = null;
  for (const line of block.split("\n")) {
    if (!line || line.startsWith(":")) continue;
    const colon = line.indexOf(":");
    const field = colon < 0 ? line : line.slice(0, colon);
    const value = colon < 0 ? "" : line.slice(colon + 1).replace(/^ /, "");
    if (field === "event") kind = value;
    else if (field === "data") data += (data ? "\n" : "") + value;
    else if (field === "id") id = value;
  }
  if (id !== null) lastEventId = id;
  if (data && handlers[kind]) handlers[kind](JSON.parse(data));
}

async function listen() {
  if (listening || !token) return;
  listening = true;
  try {
    for (;;) {
      try {
        const query = lastEventId === null ? "" : `?since=${encodeURIComponent(lastEventId)}`;
        const response = await authFetch(`/api/events${query}`);
        if ($("message").textContent.startsWith("cannot reach")) showMessage("");
        scheduleRefresh();
        const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
        let buffer = "";
        for (;;) {
          const { value, done } = await reader.read();
          if (done) break;
          buffer = (buffer + value).replace(/\r\n?/g, "\n");
          let end;
          while ((end = buffer.indexOf("\n\n")) >= 0) {
            dispatch(buffer.slice(0, end));
            buffer = buffer.slice(end + 2);
          }
        }
      } catch (error) {
        if (error.message === "unauthorized") return;
        showMessage("cannot reach the daemon: reconnecting…", true);
      }
      await new Promise((resolve) => setTimeout(resolve, 1000));
    }
  } finally {
    listening = false;
  }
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
  gridKey = ""; // fetch the thumbnails again, with the token
  refresh();
  listen();
});
document.addEventListener("click", viewer);
$("viewer-close").addEventListener("click", () => { $("viewer").hidden = true; });
control("estop", "/api/estop");
control("estop-clear", "/api/estop/clear");
control("pause", "/api/pause");
control("resume", "/api/resume");
$("token-box").hidden = !!token;
kindChanged();
refresh();
listen();
