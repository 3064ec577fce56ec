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
let daemonStarted = null; // a restarted daemon (another start time) gets its contact sheet fetched again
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
  if (job.kind === "guided") {
    const g = (job.progress || {}).guided || {};
    const ended = job.result && job.result.ended ? `, ${job.result.ended}` : "";
    return `guided calibration, ${g.framesets || 0} frameset(s)${ended}`;
  }
  if (job.kind === "solve") return `calibration solve, ${(r.captures || []).length} capture(s)`;
  if (job.kind === "model") return `model build, subjects ${r.subjects} at ${r.size}`;
  if (job.kind === "match") return `match to ${r.model}`;
  if (job.kind === "morph") return `morph, ${r.stages} stages`;
  if (job.kind === "lumigraph") return `lumigraph of ${r.capture}`;
  return "background plates";
}

function percent(job) {
  const p = job.progress || {};
  if (p.frames_total) return `${p.frames_done}/${p.frames_total}`;
  return p.total ? `${p.phase} ${p.done}/${p.total}` : "";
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
  const started = status.daemon && status.daemon.started;
  if (started && started !== daemonStarted) {
    daemonStarted = started;
    gridKey = ""; // a new daemon: its thumbnails (the newest capture on disk) are fetched again
  }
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
  showProcessing(status.processing);
  $("estop-clear").disabled = !status.estop;
  $("resume").disabled = !status.paused || !!status.estop;
  $("pause").disabled = status.paused;
  if (status.state === "estop") showMessage(`E-STOP: ${status.estop.reason}. Clear it to run jobs again.`, true);
}

function showRunning(job) {
  if (!job) {
    $("running").textContent = "none";
    hideGuided();
    return;
  }
  $("running").textContent = `job ${job.id}: ${describe(job)}`;
  showProgress(job.progress || {});
  if (job.kind === "guided") showGuided(job.id, (job.progress || {}).guided || {});
  else hideGuided();
}

// --- a guided calibration job: the planner's suggestion, the targets' progress, Take / Stop ------------------------
function hideGuided() {
  $("guided").hidden = true;
  delete $("guided").dataset.job;
}

function guidedPhase(g) {
  if (g.ended) return `ended: ${g.ended}`;
  if (g.stopping) return "stopping after the frameset in progress";
  if (g.waiting) return "waiting for Take";
  return g.takes_pending ? `taking a frameset (${g.takes_pending} more asked for)` : "taking a frameset";
}

function showGuided(jobId, g) {
  const box = $("guided");
  box.hidden = false;
  box.dataset.job = String(jobId);
  box.dataset.waiting = g.waiting ? "true" : "false";
  box.dataset.framesets = String(g.framesets || 0);
  $("running").textContent = `job ${jobId}: ${describe({ kind: "guided", progress: { guided: g } })}`;
  $("guided-state").textContent = `job ${jobId}: ${guidedPhase(g)}`;
  const suggestion = g.suggestion;
  $("guided-suggestion").textContent = suggestion ? suggestion.text : (g.targets_met ? "every camera meets the targets" : "");
  const pose = suggestion && suggestion.pose;
  $("guided-pose").textContent = pose ? `board centre at (${pose.centre_rig_m.map((v) => v.toFixed(2)).join(", ")}) m ` +
    `in the rig's frame, tilted ${Number(pose.tilt_deg).toFixed(0)}°, rolled ${Number(pose.roll_deg).toFixed(0)}°` +
    (pose.aimed_at ? `, for camera ${pose.aimed_at}` : "") : "";
  const coverage = g.coverage || {};
  const sigma = g.sigma;
  $("guided-progress").replaceChildren(...[
    ["framesets", `${g.framesets || 0} kept of ${g.attempts || 0} taken (at most ${text(g.max_framesets)})`],
    ["coverage", coverage.cameras ? `${coverage.cameras_met} of ${coverage.cameras} cameras meet the targets` : ""],
    ["σ", sigma ? (sigma.worst_ratio === null ? "no frameset yet" :
      `worst ratio ${Number(sigma.worst_ratio).toFixed(2)} (≤ 1 meets the targets)`) : "no planner"],
    ["last", g.last ? `frameset ${g.last.index}: ${g.last.kept ? `kept, ${g.last.views_seen} camera(s) saw the board` : "not kept"}` : ""],
  ].flatMap(([k, v]) => [element("dt", k), element("dd", v)]));
  $("guided-fraction").value = g.fraction || 0;
  const needs = Object.entries(coverage.needs || {});
  $("guided-needs").replaceChildren(...needs.map(([view, hints]) => element("li", `${view}: ${hints.join("; ")}`)));
  $("guided-take").disabled = !!(g.stopping || g.ended);
  $("guided-stop").disabled = !!(g.stopping || g.ended);
}

function guidedAction(action) {
  const jobId = $("guided").dataset.job;
  if (!jobId) return;
  post(`/api/jobs/${jobId}/${action}`).then((answer) => {
    if (action === "take") {
      showGuided(jobId, ((answer.job || {}).progress || {}).guided || {});
    } else {
      showMessage(`guided job ${jobId} ${answer.state}` + (answer.result && answer.result.ended ? `: ${answer.result.ended}` : ""));
      scheduleRefresh();
    }
  }).catch(() => {});
}

function showProcessing(job) {
  if (!job) {
    $("processing").textContent = "none";
    $("processing-progress").value = 0;
    $("processing-text").textContent = "";
    return;
  }
  $("processing").textContent = `job ${job.id}: ${describe(job)}`;
  showProcessingProgress(job.progress || {});
}

function showProcessingProgress(p) {
  $("processing-progress").value = p.fraction || 0;
  $("processing-text").textContent = text(p.message);
}

function showProgress(p) {
  $("progress").value = p.fraction || 0;
  let message = text(p.message);
  if (p.guided && p.guided.suggestion && p.guided.suggestion.text === message) message = ""; // shown in its panel
  $("progress-text").textContent = p.frames_total ? `${p.frames_done} of ${p.frames_total} frames — ${message}` : message;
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
    row.dataset.job = job.id;
    cell(row, job.id); cell(row, describe(job)); cell(row, job.state);
    const browse = job.result && job.result.browse;
    if (job.error) cell(row, job.error, "error");
    else if (browse) cell(row, resultLink(browse.area, browse.id, browse.id));
    else if (job.capture_id) cell(row, captureLink(job.capture_id));
    else cell(row, "");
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
  latestCaptures = captures;
  $("captures").replaceChildren(...captures.map((c) => {
    const item = document.createElement("li");
    const who = c.subject !== null ? `subject ${c.subject}` : c.kind;
    const json = document.createElement("a");
    json.href = `/api/captures/${c.capture_id}`;
    json.dataset.view = "json";
    json.textContent = "manifest";
    item.append(captureLink(c.capture_id), ` ${who}, ${c.kind}, ${c.status}, ${c.framesets} frameset(s) `, json);
    return item;
  }));
  fillCaptureChoices(captures);
}

async function refresh() {
  refreshTimer = null;
  try {
    const status = await getJSON("/api/status");
    showStatus(status);
    if (!token) return;
    const [queued, recent, captures, models] = await Promise.all([
      getJSON("/api/jobs?state=queued&limit=100"),
      getJSON("/api/jobs?newest_first=true&limit=15"),
      getJSON("/api/captures?limit=100"),
      getJSON("/api/results/models?limit=50"),
    ]);
    fillModelChoices(models.results);
    showQueue([...(status.job ? [status.job] : []), ...(status.processing ? [status.processing] : []), ...queued.jobs]);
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
  progress: (data) => {
    if (data.phase !== undefined) return showProcessingProgress(data);
    showProgress(data);
    if (data.guided && String(data.job_id) === $("guided").dataset.job) showGuided(data.job_id, data.guided);
  },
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

// --- processing jobs -----------------------------------------------------------------------------------------------
let latestCaptures = [];

function option(value, label) {
  const item = document.createElement("option");
  item.value = value;
  item.textContent = label;
  return item;
}

function keepChoices(select, options) {
  const chosen = [...select.selectedOptions].map((o) => o.value);
  select.replaceChildren(...options);
  for (const item of select.options) item.selected = chosen.includes(item.value);
  if (!select.multiple && !chosen.some((v) => [...select.options].some((o) => o.value === v)) && select.options.length) {
    select.options[0].selected = true;
  }
}

function captureLabel(c) {
  return `${c.capture_id} (${c.subject !== null ? `subject ${c.subject}` : c.kind}, ${c.framesets} frameset(s))`;
}

function fillCaptureChoices(captures) {
  const complete = captures.filter((c) => c.complete);
  const sweeps = complete.filter((c) => c.kind !== "calibration" && c.kind !== "background");
  keepChoices($("solve-captures"), complete.filter((c) => c.kind === "calibration").map((c) => option(c.capture_id, captureLabel(c))));
  for (const id of ["morph-source", "morph-target", "lumigraph-capture"]) {
    keepChoices($(id), sweeps.map((c) => option(c.capture_id, captureLabel(c))));
  }
}

function fillModelChoices(models) {
  keepChoices($("match-model"), models.map((m) => {
    const info = m.document || {};
    const subjects = (info.subjects || []).map((s) => (typeof s === "object" ? s.subject : s)).join(",");
    return option(m.id, `${m.id}${subjects ? ` (subjects ${subjects})` : ""}`);
  }));
}

function processingKindChanged() {
  const kind = $("proc-kind").value;
  for (const fields of document.querySelectorAll("#proc-form [data-for]")) fields.hidden = fields.dataset.for !== kind;
}

function readAsBase64(file) {
  return new Promise((resolve, reject) => {
    const reader = new FileReader();
    reader.onload = () => resolve(String(reader.result).replace(/^data:[^,]*,/, ""));
    reader.onerror = () => reject(new Error(`cannot read ${file.name}`));
    reader.readAsDataURL(file);
  });
}

async function submitProcessing() {
  const kind = $("proc-kind").value;
  const request = { kind };
  if (kind === "model") {
    Object.assign(request, { subjects: $("model-subjects").value.trim(), size: $("model-size").value, masks: $("model-masks").value });
  } else if (kind === "match") {
    const file = $("match-photo").files[0];
    if (!file) throw new Error("choose a photo to match first");
    if (!$("match-model").value) throw new Error("no model to match to: build one first");
    const upload = await post("/api/uploads", { image_base64: await readAsBase64(file) });
    Object.assign(request, { model: $("match-model").value, upload: upload.upload_id, view: $("match-view").value.trim() || "auto" });
  } else if (kind === "solve") {
    request.captures = [...$("solve-captures").selectedOptions].map((o) => o.value);
    if (!request.captures.length) throw new Error("choose the calibration capture(s) to solve");
  } else if (kind === "morph") {
    Object.assign(request, { source: $("morph-source").value, target: $("morph-target").value, stages: Number($("morph-stages").value), video: $("morph-video").checked });
  } else if (kind === "lumigraph") {
    request.capture = $("lumigraph-capture").value;
  }
  return post("/api/jobs", request);
}

// --- browsing: captures and results ------------------------------------------------------------------------------
function captureLink(captureId) {
  const link = document.createElement("a");
  link.href = "#";
  link.dataset.capture = captureId;
  link.textContent = captureId;
  return link;
}

function resultLink(area, id, label) {
  const link = document.createElement("a");
  link.href = "#";
  link.dataset.result = `${area}/${id}`;
  link.textContent = label;
  return link;
}

function element(tag, content, className) {
  const node = document.createElement(tag);
  if (content instanceof Node) node.append(content); else if (content !== undefined) node.textContent = text(content);
  if (className) node.className = className;
  return node;
}

function facts(entries) {
  const list = document.createElement("dl");
  for (const [key, value] of entries) {
    if (value === undefined) continue;
    list.append(element("dt", key), element("dd", typeof value === "object" && value !== null ? JSON.stringify(value) : value));
  }
  return list;
}

function openViewer(title, ...children) {
  $("viewer-title").textContent = title;
  $("viewer-body").replaceChildren(...children);
  $("viewer").hidden = false;
  $("viewer").scrollIntoView({ block: "start" });
}

const viewOrder = (a, b) => {
  const [, ra, ca] = a.match(/^r(\d+)c(\d+)/).map(Number);
  const [, rb, cb] = b.match(/^r(\d+)c(\d+)/).map(Number);
  return ra - rb || ca - cb;
};

// A grid of images at the cameras' places (views r<row>c<col>), each fetched with the token as a blob.
function viewGrid(id, views, urlOf) {
  const sorted = [...views].filter((v) => /^r\d+c\d+$/.test(v)).sort(viewOrder);
  const cols = 1 + Math.max(0, ...sorted.map((v) => Number(v.match(/c(\d+)$/)[1])));
  const grid = element("div", undefined, "views");
  grid.id = id;
  grid.style.gridTemplateColumns = `repeat(${cols}, 1fr)`;
  for (const view of sorted) {
    const figure = document.createElement("figure");
    const img = document.createElement("img");
    img.alt = view;
    img.dataset.view = view;
    figure.append(img, element("figcaption", view));
    grid.append(figure);
    authFetch(urlOf(view)).then((r) => r.blob()).then((blob) => { img.src = URL.createObjectURL(blob); }).catch(() => {});
  }
  return grid;
}

async function showCapture(captureId) {
  const answer = await getJSON(`/api/captures/${captureId}`);
  const m = answer.manifest;
  const framesets = (m.framesets || []).filter((f) => f && typeof f === "object");
  const summary = facts([
    ["capture", m.capture_id], ["subject", m.subject], ["kind", m.kind], ["status", m.status],
    ["complete", m.complete ? "yes" : "no"], ["created", m.created], ["backend", m.backend],
    ["calibration", m.calibration_id || "none"], ["framesets", framesets.length],
    ["scene", m.sim ? m.sim.scene : undefined],
  ]);
  summary.id = "capture-summary";
  const verify = element("div", "verifying…", "verify");
  verify.id = "capture-verify";
  getJSON(`/api/captures/${captureId}/verify`).then((v) => {
    verify.textContent = v.intact ? "verified: every file matches its sha256" : `NOT intact: ${v.problems.length} problem(s)`;
    verify.dataset.state = v.intact ? "intact" : "damaged";
    if (!v.intact) verify.append(element("pre", v.problems.join("\n")));
  }).catch((e) => { verify.textContent = `cannot verify: ${e.message}`; verify.dataset.state = "error"; });
  const select = document.createElement("select");
  select.id = "frameset-select";
  framesets.forEach((f, i) => select.append(option(String(i), `frameset ${f.index}` + (f.turntable_deg !== null && f.turntable_deg !== undefined ? ` at ${Number(f.turntable_deg).toFixed(1)}°` : ""))));
  const holder = element("div");
  const draw = () => {
    const f = framesets[Number(select.value)];
    if (!f) { holder.replaceChildren(element("p", "no frameset stored")); return; }
    holder.replaceChildren(viewGrid("capture-views", Object.keys(f.views || {}), (v) => `/api/captures/${captureId}/frames/${f.index}/${v}`));
  };
  select.addEventListener("change", draw);
  draw();
  const label = element("label", "Frameset ");
  label.append(select);
  openViewer(`capture ${captureId}`, summary, verify, label, holder);
}

async function browse(area) {
  const list = $("browse-list");
  if (area === "captures") {
    const answer = await getJSON("/api/captures?limit=100");
    list.replaceChildren(...answer.captures.map((c) => element("li", captureLink(c.capture_id))));
    list.querySelectorAll("li").forEach((li, i) => li.append(` ${captureLabel(answer.captures[i]).replace(/^\S+ /, "")}`));
    return;
  }
  const answer = await getJSON(`/api/results/${area}?limit=100`);
  list.replaceChildren(...answer.results.map((r) => element("li", resultLink(area, r.id, `${singular(area)} ${r.id}`))));
  if (!answer.results.length) list.replaceChildren(element("li", `no ${area} yet`));
}

function singular(area) {
  return area === "matches" ? "match" : area.slice(0, -1);
}

function fileUrl(area, id, name) {
  return `/api/results/${area}/${id}/files/${name}`;
}

async function dataUrl(path) {
  const blob = await (await authFetch(path)).blob();
  return new Promise((resolve) => { const r = new FileReader(); r.onload = () => resolve(r.result); r.readAsDataURL(blob); });
}

async function showResult(area, id) {
  const answer = await getJSON(`/api/results/${area}/${id}`);
  const doc = answer.document || {};
  const files = answer.files;
  const parts = [];
  if (area === "calibrations") {
    parts.push(facts([["calibration", id], ["RMS", doc.rms_px !== undefined ? `${Number(doc.rms_px).toFixed(3)} px` : undefined],
      ["cameras", Object.keys(doc.cameras || {}).length], ["created", doc.created], ["warnings", (doc.warnings || []).join("; ") || "none"]]));
    const figures = element("div", undefined, "figures");
    for (const name of files.filter((f) => f.endsWith(".png"))) {
      const img = document.createElement("img");
      img.alt = name;
      dataUrl(fileUrl(area, id, name)).then((u) => { img.src = u; }).catch(() => {});
      figures.append(element("figure", img), element("figcaption", name));
    }
    if (files.includes("report.html")) {
      const frame = document.createElement("iframe");
      frame.id = "calibration-report";
      frame.title = "calibration report";
      frame.setAttribute("sandbox", "");
      (async () => {
        const html = await (await authFetch(fileUrl(area, id, "report.html"))).text();
        const page = new DOMParser().parseFromString(html, "text/html");
        for (const img of page.querySelectorAll("img[src]")) {
          const src = img.getAttribute("src");
          if (files.includes(src)) img.setAttribute("src", await dataUrl(fileUrl(area, id, src)));
        }
        frame.srcdoc = "<!doctype html>" + page.documentElement.outerHTML;
      })().catch(() => {});
      parts.push(element("h3", "Report"), frame);
    }
    parts.push(element("h3", "Per-camera figures"), figures);
  } else if (area === "models") {
    const boot = doc.bootstrap || {};
    parts.push(facts([["model", id], ["subjects", (doc.subjects || []).map((s) => (typeof s === "object" ? s.subject : s)).join(", ")],
      ["views", (doc.views || []).length], ["size", (doc.size || []).join("×")], ["flow", doc.flow || doc.method],
      ["created", doc.created], ["all converged", boot.all_converged], ["iterations (max)", boot.max_iterations_used]]));
    const log = element("pre", JSON.stringify(boot, null, 1));
    log.id = "model-convergence";
    parts.push(element("h3", "Bootstrap convergence"), log);
  } else if (area === "matches") {
    const pose = doc.pose || {};
    const summary = facts([["match", id], ["pose view", pose.view], ["row, col", pose.row !== undefined ? `${pose.row}, ${pose.col}` : undefined],
      ["pose method", pose.method], ["confidence", doc.low_confidence ? `LOW: ${(doc.reasons || []).join("; ")}` : "ok"],
      ["solver", doc.solver], ["model", doc.model]]);
    summary.id = "match-pose";
    const views = files.filter((f) => /^views\/r\d+c\d+\.png$/.test(f)).map((f) => f.slice(6, -4));
    parts.push(summary, element("h3", `${views.length} inferred views`), viewGrid("match-views", views, (v) => fileUrl(area, id, `views/${v}.png`)));
  } else if (area === "morphs") {
    const stages = [...new Set(files.map((f) => f.match(/^stages\/(\d+)\//)).filter(Boolean).map((m) => m[1]))].sort();
    parts.push(facts([["morph", id], ["stages", stages.length], ["views", (doc.views || []).length],
      ["pairs", doc.correspondences ? doc.correspondences.pairs : undefined]]));
    if (files.includes("morph.mp4")) {
      const video = document.createElement("video");
      video.id = "morph-video-player";
      video.controls = true;
      video.loop = true;
      const download = element("a", "download morph.mp4");
      download.id = "morph-video-link";
      authFetch(fileUrl(area, id, "morph.mp4")).then((r) => r.blob()).then((blob) => {
        video.src = URL.createObjectURL(blob);
        download.href = video.src;
        download.download = `${id}.mp4`;
      }).catch(() => {});
      parts.push(element("h3", "Video"), video, element("p", download));
    }
    const select = document.createElement("select");
    select.id = "stage-select";
    stages.forEach((k) => select.append(option(k, `stage ${k}`)));
    const holder = element("div");
    const draw = () => {
      const k = select.value;
      const views = files.filter((f) => f.startsWith(`stages/${k}/views/`) && f.endsWith(".png")).map((f) => f.split("/").pop().slice(0, -4));
      holder.replaceChildren(viewGrid("stage-views", views.filter((v) => /^r\d+c\d+/.test(v)).slice(0, 96), (v) => fileUrl(area, id, `stages/${k}/views/${v}.png`)));
    };
    select.addEventListener("change", draw);
    if (stages.length) draw();
    parts.push(element("h3", "Stages"), select, holder);
  } else {
    const views = files.filter((f) => /^views\/[^/]+\.png$/.test(f)).map((f) => f.slice(6, -4));
    parts.push(facts([["lumigraph", id], ["views", views.length]]));
    const strip = element("div", undefined, "strip");
    for (const view of views.slice(0, 96)) {
      const img = document.createElement("img");
      img.alt = view;
      img.title = view;
      authFetch(fileUrl(area, id, `views/${view}.png`)).then((r) => r.blob()).then((b) => { img.src = URL.createObjectURL(b); }).catch(() => {});
      strip.append(img);
    }
    parts.push(strip);
  }
  openViewer(`${singular(area)} ${id}`, ...parts);
}

document.addEventListener("click", (event) => {
  const capture = event.target.closest("a[data-capture]");
  const result = event.target.closest("a[data-result]");
  if (!capture && !result) return;
  event.preventDefault();
  const shown = capture ? showCapture(capture.dataset.capture) : showResult(...result.dataset.result.split("/"));
  shown.catch((error) => showMessage(error.message, true));
});

// --- controls ----------------------------------------------------------------------------------------------------
function control(id, path) {
  $(id).addEventListener("click", () => post(path).then((status) => { showMessage(""); showStatus(status); scheduleRefresh(); }).catch(() => {}));
}

function kindChanged() {
  const kind = $("kind").value;
  $("subject").disabled = kind === "background" || kind === "calibration" || kind === "guided";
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
$("proc-kind").addEventListener("change", processingKindChanged);
$("proc-form").addEventListener("submit", (event) => {
  event.preventDefault();
  submitProcessing().then((answer) => { showMessage(`queued job ${answer.id}`); scheduleRefresh(); })
    .catch((error) => { if (error.message !== "unauthorized") showMessage(error.message, true); });
});
for (const button of document.querySelectorAll("#browse button[data-area]")) {
  button.addEventListener("click", () => browse(button.dataset.area).catch((e) => showMessage(e.message, true)));
}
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
$("guided-take").addEventListener("click", () => guidedAction("take"));
$("guided-stop").addEventListener("click", () => guidedAction("stop"));
control("estop", "/api/estop");
control("estop-clear", "/api/estop/clear");
control("pause", "/api/pause");
control("resume", "/api/resume");
$("token-box").hidden = !!token;
kindChanged();
processingKindChanged();
refresh();
listen();
