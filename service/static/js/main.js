// The console's wiring: key field, upload, parameter form, job polling, viewer and panels.

import { ApiError, apiKey, describe, get, parseNpyUint8, setApiKey, submitJob } from "./api.js";
import {
  COLOURS, centreOf, colour, css, displacementScale, jobAttributes, parsePly, rampCss, removedMask, thin,
} from "./clouds.js";
import { ParamsForm } from "./form.js";
import { RecentJobs, hideStats, showStats } from "./panels.js";
import { Viewer } from "./viewer.js";

const $ = (id) => document.getElementById(id);
const POLL_MS = 400;
/** Parsed inputs kept for reopening their jobs in this page (a 1M-point scan is ~30 MB). */
const KEEP_INPUTS = 4;
/** Points drawn per cloud at most (the "Draw at most" control; `?max_points=N` sets it). */
const maxPoints = () => Number($("max-points").value);
/** Problems about the uploaded file itself: shown next to the file control. */
const SCAN_PROBLEMS = new Set([
  "malformed-ply", "too-many-points", "upload-too-large", "unsupported-media-type", "degenerate-input",
  "malformed-scan", "unsupported-format", "format-not-installed", "everything-removed",
]);

const state = {
  file: null, // the picked File
  input: null, // its parsed cloud
  result: null, // the shown job's parsed result
  origin: [0, 0, 0],
  views: { input: null, result: null },
  attrs: { input: null, result: null },
  scale: 0,
  job: null, // the job shown
  inputs: new Map(), // job id -> { file, input, origin } of the last jobs submitted here
  downloads: null,
  poll: 0, // generation counter: a newer poll stops older ones
};

let form;
const viewer = new Viewer($("viewer"), $("canvas"));
const recent = new RecentJobs($("recent"), (id) => openJob(id));

// ---- messages -------------------------------------------------------------------------

function message(text, kind = "error") {
  const box = $("message");
  box.textContent = text || "";
  box.className = `message ${kind === "info" ? "info" : ""}`;
  box.hidden = !text;
}

function problemSlug(error) {
  return (error.problem?.type || "").split("/").pop();
}

/** Show an API error where it belongs: next to the field, file or key; else on top. */
function showError(error, context) {
  const text = context ? `${context}: ${describe(error)}` : describe(error);
  if (!(error instanceof ApiError)) return message(text);
  const slug = problemSlug(error);
  if (error.status === 401) {
    $("api-key-error").textContent = `Not authorised: ${error.problem.detail}.`;
    $("api-key").setAttribute("aria-invalid", "true");
    return message(text);
  }
  if (slug === "invalid-params") {
    const unmatched = form.showErrors(error.problem.errors || []);
    return message(unmatched.length
      ? `Invalid parameters: ${unmatched.join("; ")}`
      : "Some parameters are invalid: see the messages next to them.");
  }
  if (SCAN_PROBLEMS.has(slug) || error.problem.errors?.some((e) => e.field === "scan")) {
    $("scan-error").textContent = describe(error);
    $("scan-file").setAttribute("aria-invalid", "true");
    return message("The scan was not accepted: see the message next to the file.");
  }
  message(text);
}

function clearErrors() {
  message("");
  form?.clearErrors();
  for (const id of ["scan-error", "api-key-error"]) $(id).textContent = "";
  for (const id of ["scan-file", "api-key"]) $(id).removeAttribute("aria-invalid");
}

// ---- viewer ---------------------------------------------------------------------------

function decimationNote() {
  const parts = [];
  for (const side of ["input", "result"]) {
    const view = state.views[side];
    if (!view) continue;
    const name = side === "input" ? "Input" : "Cleaned";
    const drawn = view.index.length.toLocaleString("en-US");
    const total = view.total.toLocaleString("en-US");
    if (!view.index.length) {
      parts.push(`${name}: no drawable points.`);
      continue;
    }
    parts.push(view.stride > 1
      ? `${name}: showing ${drawn} of ${total} points (1 in ${view.stride}, thinned for display; see "Draw at most").`
      : `${name}: all ${drawn} points shown.`);
  }
  return parts.join(" ");
}

function legend(mode) {
  const box = $("legend");
  box.replaceChildren();
  const item = (rgb, text) => {
    const swatch = document.createElement("span");
    swatch.className = "swatch";
    swatch.style.background = typeof rgb === "string" ? rgb : css(rgb);
    box.append(swatch, text);
  };
  if (mode === "displacement" && state.scale > 0) {
    item(rampCss(0), "0");
    item(rampCss(0.5), (state.scale / 2).toPrecision(3));
    item(rampCss(1), `≥ ${state.scale.toPrecision(3)} (displacement, cloud units)`);
  } else if (mode === "segment" && state.attrs.result?.segment) {
    box.append("Kept points coloured by segment.");
  } else {
    item(COLOURS.kept, "kept");
  }
  if (state.attrs.input?.label || state.attrs.result?.label) {
    item(COLOURS.removed, "removed (outlier)");
    item(COLOURS.invalid, "invalid");
  }
}

function recolour() {
  const mode = $("colour-by").value;
  for (const side of ["input", "result"]) {
    const view = state.views[side];
    if (view) viewer.setColours(side, colour(view, state.attrs[side], mode, state.scale));
  }
  viewer.element.dataset.colour = mode;
  legend(mode);
}

function showCloud(side, cloud) {
  const view = cloud ? thin(cloud, maxPoints(), state.origin) : null;
  state.views[side] = view;
  if (view) {
    const colours = colour(view, state.attrs[side], $("colour-by").value, state.scale);
    viewer.setCloud(side, view, colours, removedMask(view, state.attrs[side]));
  } else viewer.setCloud(side, null);
  captions();
  $("viewer-note").textContent = decimationNote() || "Pick a scan to see it here.";
  viewer.element.dataset.decimated = String(Object.values(state.views).some((v) => v && v.stride > 1));
}

/** Name each half of the view after the cloud it shows. */
function captions() {
  const names = { input: "Input", result: "Cleaned" };
  const [left, right] = viewer.visibleSides().filter((side) => state.views[side]);
  $("caption-left").textContent = names[left] || "";
  $("caption-right").textContent = names[right] || "";
}

function setMode(mode) {
  $("view-mode").value = mode;
  viewer.setMode(mode);
  captions();
}

function toggle() {
  setMode($("view-mode").value === "input" ? "result" : "input");
}

// ---- the scan -------------------------------------------------------------------------

function size(bytes) {
  return bytes < 1e6 ? `${(bytes / 1e3).toFixed(1)} kB` : `${(bytes / 1e6).toFixed(2)} MB`;
}

async function pickFile(file) {
  clearErrors();
  state.poll++; // stop following the job shown: this file replaces it
  state.file = file;
  state.attrs = { input: null, result: null };
  state.scale = 0;
  state.job = null;
  state.result = null;
  hideStats();
  form?.showResolved(null);
  $("upload-progress").value = 0;
  $("scan-info").textContent = `${file.name}, ${size(file.size)}. Reading…`;
  showCloud("result", null);
  try {
    state.input = parsePly(await file.arrayBuffer());
    state.origin = centreOf(state.input.positions);
    showCloud("input", state.input);
    viewer.frame();
    const { count, declared } = state.input;
    const read = count === declared
      ? `${count.toLocaleString("en-US")} points`
      : `the browser could read only ${count} of the ${declared} points the header declares`;
    $("scan-info").textContent = `${file.name}, ${size(file.size)}, ${read}.`;
  } catch (error) {
    // The server is the judge of the file: say what the browser could not read, and let it
    // be submitted anyway.
    state.input = null;
    showCloud("input", null);
    $("scan-info").textContent = `${file.name}: no preview (${error.message}).`;
  }
}

function wireUpload() {
  $("scan-file").addEventListener("change", (e) => e.target.files[0] && pickFile(e.target.files[0]));
  const zone = $("drop-zone");
  for (const type of ["dragenter", "dragover"]) {
    zone.addEventListener(type, (e) => {
      e.preventDefault();
      zone.classList.add("over");
    });
  }
  zone.addEventListener("dragleave", () => zone.classList.remove("over"));
  zone.addEventListener("drop", (e) => {
    e.preventDefault();
    zone.classList.remove("over");
    const file = e.dataTransfer.files[0];
    if (!file) return;
    const list = new DataTransfer();
    list.items.add(file);
    $("scan-file").files = list.files; // keep the picker showing what will be sent
    pickFile(file);
  });
}

// ---- jobs -----------------------------------------------------------------------------

async function submit(event) {
  event.preventDefault();
  clearErrors();
  if (!state.file) {
    $("scan-error").textContent = "Choose a scan first.";
    $("scan-file").setAttribute("aria-invalid", "true");
    $("scan-file").focus();
    return;
  }
  $("submit").disabled = true;
  $("job-status").textContent = "Uploading…";
  let job;
  try {
    job = await submitJob(state.file, viewable(form.params()), (f) => { $("upload-progress").value = f; });
  } catch (error) {
    $("job-status").textContent = "Not submitted.";
    return showError(error);
  } finally {
    $("submit").disabled = false;
  }
  $("upload-progress").value = 1;
  state.inputs.set(job.id, { file: state.file, input: state.input, origin: state.origin });
  if (state.inputs.size > KEEP_INPUTS) state.inputs.delete(state.inputs.keys().next().value);
  recent.remember(job);
  await follow(job.id).catch((error) => showError(error, `Job ${job.id.slice(0, 8)}…`));
}

/**
 * The params with the result asked for as PLY, unless they choose a format: the page reads
 * and offers the result as PLY, and the service answers in the scan's own format (a LAS scan
 * succeeded, and the page then said its result was "not a PLY file").
 */
function viewable(params) {
  if (params.output?.format) return params;
  return { ...params, output: { ...params.output, format: "ply" } };
}

const STAGES = {
  queued: "waiting in the queue",
  starting: "starting",
  large_scale: "stage 1 (large-scale noise)",
  small_scale: "stage 2 (small-scale noise)",
  done: "done",
};

function showProgress(job) {
  const p = job.progress;
  const stage = STAGES[p.stage] || p.stage;
  const where = {
    queued: `: ${stage}`,
    running: `: ${stage} ${Math.round(100 * p.fraction)} %`,
    failed: ` (in ${stage})`,
  }[job.status] || "";
  $("job-status").textContent = `Job ${job.id.slice(0, 8)}… ${job.status}${where}`;
  $("job-status").dataset.status = job.status;
  $("job").dataset.jobId = job.id;
  $("job-progress").value = job.status === "succeeded" ? 1 : p.fraction;
}

/** Poll a job until it is finished, then show it. */
async function follow(id) {
  const generation = ++state.poll;
  for (;;) {
    const job = await get(`/v1/jobs/${id}`);
    if (generation !== state.poll) return;
    showProgress(job);
    if (["succeeded", "failed", "cancelled"].includes(job.status)) {
      recent.remember(job);
      if (job.status === "succeeded") await showResult(job);
      else if (job.error) showError(new ApiError(job.error.status, job.error, null), `Job ${job.status}`);
      return;
    }
    await new Promise((r) => setTimeout(r, POLL_MS));
  }
}

async function openJob(id) {
  clearErrors();
  const picked = state.inputs.get(id);
  if (picked) Object.assign(state, picked);
  else {
    state.file = null;
    state.input = null;
  }
  state.result = null;
  showCloud("input", null);
  showCloud("result", null);
  hideStats();
  try {
    await follow(id);
  } catch (error) {
    showError(error, `Job ${id.slice(0, 8)}…`);
  }
}

async function showResult(job) {
  const [resultBuffer, labelsBuffer] = await Promise.all([
    get(`/v1/jobs/${job.id}/result`, { binary: true }),
    get(`/v1/jobs/${job.id}/labels?format=npy`, { binary: true }),
  ]);
  state.job = job;
  const result = parsePly(resultBuffer);
  const labels = parseNpyUint8(labelsBuffer);
  // A preview the browser read only in part cannot be matched with the labels: leave it out.
  if (state.input && state.input.count !== labels.length) state.input = null;
  if (!state.input) state.origin = centreOf(result.positions);
  state.attrs = jobAttributes(state.input, result, labels);
  state.scale = displacementScale(state.attrs.input.displacement, state.attrs.result.displacement);
  showCloud("input", state.input);
  state.result = result;
  showCloud("result", result);
  recolour();
  viewer.frame();
  if (!state.input) {
    message("This page has no preview of the job's input (picked in another page, or not a PLY): only the cleaned cloud is shown.", "info");
    if ($("view-mode").value === "input") setMode("result");
  }
  showStats(job);
  form.showResolved(job.resolved_params);
  const stem = (job.input.filename || "scan").replace(/\.ply$/i, "");
  state.downloads = {
    result: () => save(new Blob([resultBuffer]), `${stem}.clean.ply`),
    labels: () => save(new Blob([labelsBuffer]), `${stem}.labels.npy`),
    labelsJson: async () => {
      const body = JSON.stringify(await get(`/v1/jobs/${job.id}/labels`));
      save(new Blob([body], { type: "application/json" }), `${stem}.labels.json`);
    },
  };
}

function save(blob, name) {
  const a = document.createElement("a");
  a.href = URL.createObjectURL(blob);
  a.download = name;
  a.click();
  setTimeout(() => URL.revokeObjectURL(a.href), 10_000);
}

// ---- start ----------------------------------------------------------------------------

async function start() {
  const key = $("api-key");
  key.value = apiKey();
  key.addEventListener("change", () => {
    setApiKey(key.value.trim());
    $("api-key-error").textContent = "";
    key.removeAttribute("aria-invalid");
  });
  $("key-form").addEventListener("submit", (e) => e.preventDefault());
  wireUpload();
  $("job-form").addEventListener("submit", submit);
  $("reset-params").addEventListener("click", () => form.reset());
  $("view-mode").addEventListener("change", (e) => setMode(e.target.value));
  $("toggle").addEventListener("click", toggle);
  $("colour-by").addEventListener("change", recolour);
  $("point-size").addEventListener("input", (e) => viewer.setPointSize(Number(e.target.value)));
  document.addEventListener("keydown", (e) => {
    if (e.key === "t" && !["INPUT", "SELECT", "TEXTAREA"].includes(document.activeElement.tagName)) toggle();
  });
  $("download-result").addEventListener("click", () => state.downloads?.result());
  $("download-labels").addEventListener("click", () => state.downloads?.labels());
  $("download-labels-json").addEventListener("click", () => {
    state.downloads?.labelsJson().catch((e) => showError(e));
  });
  const given = Number(new URLSearchParams(location.search).get("max_points"));
  if (given > 0) $("max-points").add(new Option(`${given.toLocaleString("en-US")} points`, given, true, true));
  $("max-points").addEventListener("change", () => {
    showCloud("input", state.input);
    showCloud("result", state.result);
  });
  setMode("side");
  viewer.setPointSize(Number($("point-size").value));
  try {
    // The schema is public (no key needed), like the page itself.
    form = new ParamsForm($("params"), await get("/v1/params/schema"));
  } catch (error) {
    $("params").textContent = `Could not load the parameter schema: ${describe(error)}`;
  }
  document.body.dataset.ready = "true";
}

start();
