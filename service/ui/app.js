// posebank's page: the pose view (an image, a box, K → the pose drawn over it) and the objects view (register
// meshes, watch their builds, see their templates, delete). Plain ES modules; same-origin API calls only.

import { call, callJson, credentials, imageUrl } from "/ui/api.js";
import { drawPose, parseBox, parseK, squareCrop } from "/ui/draw.js";

const $ = (id) => document.getElementById(id);
const K_KEY = "posebank.K";
const POLL_MS = 1000;
const GALLERY_SIZE = 24;
const MIN_DRAG_PX = 3;

function element(tag, text, className) {
  const node = document.createElement(tag);
  if (text !== undefined && text !== null) node.textContent = String(text);
  if (className) node.className = className;
  return node;
}

function say(target, text, kind = "") {
  const node = $(target);
  node.textContent = text;
  node.className = `message ${kind}`;
}

const fmt = (x, digits = 3) => (typeof x === "number" ? x.toFixed(digits) : "–");

// ------------------------------------------------------------------ header: credentials, status, views
function setUpHeader() {
  $("admin-token").value = credentials.adminToken;
  $("api-key").value = credentials.apiKey;
  $("admin-token").addEventListener("change", () => {
    credentials.adminToken = $("admin-token").value.trim();
    meshState.clear();
    refreshObjects();
    if (pose.result) showCandidate(pose.shown);
  });
  $("api-key").addEventListener("change", () => { credentials.apiKey = $("api-key").value.trim(); });
  $("credentials").addEventListener("submit", (event) => event.preventDefault());
  window.addEventListener("hashchange", showView);
  showView();
  refreshStatus();
}

function showView() {
  const objects = location.hash === "#objects";
  $("view-pose").hidden = objects;
  $("view-objects").hidden = !objects;
  $("nav-pose").classList.toggle("active", !objects);
  $("nav-objects").classList.toggle("active", objects);
  refreshObjects();
}

async function refreshStatus() {
  try {
    const response = await fetch("/readyz", { cache: "no-store" });
    const body = await response.json();
    $("service-status").textContent = body.ready
      ? `service ready, model ${body.model ? body.model.name : "?"}`
      : `not ready: ${body.reason || "loading"}`;
  } catch (error) {
    $("service-status").textContent = `the service did not answer (${error.message})`;
  }
}

// ------------------------------------------------------------------ pose view
const pose = {
  file: null,       // the chosen image File
  bitmap: null,     // its decoded pixels
  result: null,     // the last /pose answer
  detections: null, // /detect's detections when no box was drawn
  overlay: null,    // the shown candidate's drawing: {candidate, mesh, layer, drawn}
  shown: 0,         // which candidate is drawn
  K: null,          // the K the answer was computed with
  box: null,        // the box the answer was computed with
  dragStart: null,  // where a box drag began (image pixels)
  boxBeforeDrag: "",
};
const meshState = new Map(); // object id → {mesh} (its coarse mesh) | {error}

function setUpPose() {
  $("K").value = sessionStorage.getItem(K_KEY) || "";
  $("K").addEventListener("change", () => {
    const text = $("K").value.trim();
    if (text) sessionStorage.setItem(K_KEY, text); else sessionStorage.removeItem(K_KEY);
  });
  $("image-file").addEventListener("change", () => chooseImage($("image-file").files[0]));
  const zone = $("drop-zone");
  zone.addEventListener("dragover", (event) => { event.preventDefault(); zone.classList.add("dragging"); });
  zone.addEventListener("dragleave", () => zone.classList.remove("dragging"));
  zone.addEventListener("drop", (event) => {
    event.preventDefault();
    zone.classList.remove("dragging");
    if (event.dataTransfer.files.length) chooseImage(event.dataTransfer.files[0]);
  });
  const canvas = $("image-canvas");
  canvas.addEventListener("dragover", (event) => event.preventDefault());
  canvas.addEventListener("drop", (event) => {
    event.preventDefault();
    if (event.dataTransfer.files.length) chooseImage(event.dataTransfer.files[0]);
  });
  canvas.addEventListener("pointerdown", (event) => {
    if (!pose.bitmap) return;
    canvas.setPointerCapture(event.pointerId);
    pose.dragStart = imagePoint(event);
    pose.boxBeforeDrag = $("bbox").value;
  });
  canvas.addEventListener("pointermove", (event) => {
    if (!pose.dragStart) return;
    $("bbox").value = boxText(pose.dragStart, imagePoint(event));
    redraw();
  });
  canvas.addEventListener("pointerup", (event) => {
    if (!pose.dragStart) return;
    const text = boxText(pose.dragStart, imagePoint(event));
    pose.dragStart = null;
    const box = parseBox(text);
    // A click (or a slip of a few pixels) keeps the box there was.
    $("bbox").value = box && box[2] >= MIN_DRAG_PX && box[3] >= MIN_DRAG_PX ? text : pose.boxBeforeDrag;
    redraw();
  });
  $("bbox").addEventListener("input", redraw);
  $("clear-box").addEventListener("click", () => { $("bbox").value = ""; redraw(); });
  $("pose-form").addEventListener("submit", (event) => { event.preventDefault(); estimate(); });
  $("object-ids").addEventListener("input", syncChoicesFromText);
}

function imagePoint(event) {
  const canvas = $("image-canvas");
  const rect = canvas.getBoundingClientRect();
  const x = ((event.clientX - rect.left) * canvas.width) / rect.width;
  const y = ((event.clientY - rect.top) * canvas.height) / rect.height;
  return [Math.max(0, Math.min(canvas.width, x)), Math.max(0, Math.min(canvas.height, y))];
}

function boxText([x0, y0], [x1, y1]) {
  const x = Math.round(Math.min(x0, x1));
  const y = Math.round(Math.min(y0, y1));
  return `${x},${y},${Math.max(1, Math.round(Math.abs(x1 - x0)))},${Math.max(1, Math.round(Math.abs(y1 - y0)))}`;
}

async function chooseImage(file) {
  if (!file) return;
  pose.result = null;
  pose.detections = null;
  clearAnswer();
  try {
    pose.bitmap = await createImageBitmap(file);
  } catch {
    // Not decodable here; the service may still read it, and will say so if it cannot.
    pose.bitmap = null;
    say("pose-message", `this browser cannot show ${file.name}; it can still be sent`, "");
  }
  pose.file = file;
  const canvas = $("image-canvas");
  if (pose.bitmap) {
    canvas.width = pose.bitmap.width;
    canvas.height = pose.bitmap.height;
    say("pose-message", `${file.name}: ${pose.bitmap.width}×${pose.bitmap.height}; drag a box around the object`);
  }
  $("bbox").value = "";
  redraw();
}

function redraw() {
  const canvas = $("image-canvas");
  const ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  if (pose.bitmap) ctx.drawImage(pose.bitmap, 0, 0);
  const box = parseBox($("bbox").value);
  if (pose.result) drawShown(ctx);
  if (pose.detections) drawDetections(ctx, pose.detections);
  if (pose.result) drawCrop("crop-pose-canvas", canvas);
  if (box) {
    ctx.save();
    ctx.strokeStyle = "#ffffff";
    ctx.setLineDash([6, 4]);
    ctx.lineWidth = Math.max(1, canvas.width / 600);
    ctx.strokeRect(box[0], box[1], box[2], box[3]);
    ctx.restore();
  }
}

function clearAnswer() {
  $("candidates").tBodies[0].replaceChildren();
  $("timing").tBodies[0].replaceChildren();
  $("answer").replaceChildren();
  $("overlay-note").textContent = "";
  $("template-caption").textContent = "the matched template";
  const img = $("template-image");
  if (img.src.startsWith("blob:")) URL.revokeObjectURL(img.src);
  img.removeAttribute("src");
  for (const id of ["crop-canvas", "crop-pose-canvas"]) $(id).getContext("2d").clearRect(0, 0, 224, 224);
}

async function estimate() {
  if (!pose.file) { say("pose-message", "choose an image first", "error"); return; }
  const form = new FormData();
  form.append("image", pose.file, pose.file.name);
  const boxField = $("bbox").value.trim();
  const kText = $("K").value.trim();
  if (boxField) form.append("bbox", boxField);
  if (kText) form.append("K", kText);
  const ids = $("object-ids").value.trim();
  if (ids) form.append("object_ids", ids);
  form.append("top_k", $("top-k").value || "1");
  if (!$("box-search").checked) form.append("box_search", "false");
  $("pose-submit").disabled = true;
  say("pose-message", "estimating…");
  pose.detections = null;
  const started = performance.now();
  try {
    const result = await callJson("/pose", { method: "POST", body: form, apiKey: true });
    const roundTrip = performance.now() - started;
    // No box drawn: /pose answered from the best detection; /detect lists them all, outlined over the image.
    if (!boxField) pose.detections = await findAll(kText, ids);
    pose.result = result;
    pose.shown = 0;
    pose.K = parseK(kText);
    pose.box = parseBox(boxField) || (pose.bitmap ? [0, 0, pose.bitmap.width, pose.bitmap.height] : null);
    showAnswer(result, roundTrip);
    say("pose-message", !matched(result)
      ? noMatchMessage(result)
      : `${result.object_name}: score ${fmt(result.score)}${"confidence" in result ? `, confidence ${fmt(result.confidence)}` : ""}`,
    "ok");
    // "No match" answers draw nothing at first; their candidates can still be drawn one by one.
    await showCandidate(matched(result) ? 0 : null);
  } catch (error) {
    pose.result = null;
    clearAnswer();
    say("pose-message", error.message, "error");
    redraw();
  } finally {
    $("pose-submit").disabled = false;
  }
}

async function findAll(kText, ids) {
  const form = new FormData();
  form.append("image", pose.file, pose.file.name);
  if (kText) form.append("K", kText);
  if (ids) form.append("object_ids", ids);
  try {
    const found = await callJson("/detect", { method: "POST", body: form, apiKey: true });
    return found.detections;
  } catch (error) {
    return null;  // the pose answer stands without the outlines
  }
}

function drawDetections(ctx, detections) {
  ctx.save();
  ctx.lineWidth = Math.max(1, ctx.canvas.width / 400);
  ctx.font = `${Math.max(11, Math.round(ctx.canvas.width / 50))}px sans-serif`;
  for (const d of detections) {
    const [x, y, w, h] = d.bbox;
    ctx.strokeStyle = "#ffd400";
    ctx.strokeRect(x, y, w, h);
    const label = `${d.object_name}${d.confidence === null ? "" : ` ${fmt(d.confidence)}`}`;
    ctx.fillStyle = "rgba(0, 0, 0, 0.6)";
    ctx.fillRect(x, Math.max(0, y - 16), ctx.measureText(label).width + 6, 16);
    ctx.fillStyle = "#ffd400";
    ctx.fillText(label, x + 3, Math.max(12, y - 4));
  }
  ctx.restore();
}

function showAnswer(result, roundTrip) {
  clearAnswer();
  const answer = $("answer");
  const add = (term, value) => { answer.append(element("dt", term), element("dd", value)); };
  if (!matched(result)) add("object", "no match");
  else add("object", `${result.object_name} (${result.object_id})`);
  if (result.rotation) {
    add("rotation frame", result.rotation.frame);
    add("quaternion w,x,y,z", result.rotation.quaternion.map((q) => q.toFixed(4)).join(", "));
  }
  add("translation (mm)", result.translation_mm ? result.translation_mm.map((t) => t.toFixed(1)).join(", ") : "– (needs K)");
  if (result.pose_source) add("pose from", result.pose_source === "correspondences" ? "patch correspondences" : "the templates (too few patch pairs agreed)");
  add("template", result.template_index ?? "–");
  if (result.boxes_tried) add("boxes tried", result.boxes_tried);
  if (result.model) add("model", `${result.model.name} ${result.model.hash.slice(0, 12)}`);

  const rows = $("candidates").tBodies[0];
  (result.candidates || []).forEach((candidate, rank) => {
    const row = element("tr");
    row.dataset.rank = rank;
    row.append(element("td", rank + 1), element("td", matched(candidate) ? candidate.object_name : "no match"),
      element("td", fmt(candidate.score)),
      element("td", "confidence" in candidate ? fmt(candidate.confidence) : "–"),
      element("td", candidate.template_index ?? "–"),
      element("td", candidate.translation_mm ? candidate.translation_mm.map((t) => t.toFixed(0)).join(", ") : "–"));
    row.title = "draw this candidate";
    row.addEventListener("click", () => showCandidate(rank));
    rows.append(row);
  });
  const timing = $("timing").tBodies[0];
  for (const [stage, ms] of Object.entries(result.timing_ms || {})) {
    const row = element("tr");
    row.append(element("th", stage), element("td", fmt(ms, 1)));
    timing.append(row);
  }
  const row = element("tr");
  row.append(element("th", "round trip (this browser)"), element("td", fmt(roundTrip, 1)));
  timing.append(row);
}

// Why an answer names no object: its best candidate's confidence is below the threshold the server applied.
function noMatchMessage(result) {
  const best = (result.candidates || [])[0];
  if (best && best.confidence != null && result.min_confidence != null) {
    return `no match: the best candidate's confidence ${fmt(best.confidence)} is below min_confidence ${fmt(result.min_confidence)}`;
  }
  return "no match: no object scored high enough";
}

// An answer or candidate names an object (a "no match" answer has object_id null).
const matched = (answer) => answer.object_id !== null && answer.object_id !== undefined;

// rank null: the answer itself.
function candidateAt(rank) {
  const result = pose.result;
  return (rank !== null && result.candidates && result.candidates[rank]) || result;
}

async function showCandidate(rank) {
  pose.shown = rank;
  for (const row of $("candidates").tBodies[0].rows) row.classList.toggle("shown", Number(row.dataset.rank) === rank);
  const candidate = candidateAt(rank);
  drawCrop("crop-canvas", pose.bitmap);
  await showTemplate(candidate);
  if (matched(candidate) && !meshState.has(candidate.object_id)) await loadMeshState(candidate.object_id);
  redraw();
}

// Draw the shown candidate: with its mesh's outline when the admin token lets the page read the mesh.
function drawShown(ctx) {
  const candidate = candidateAt(pose.shown);
  const note = $("overlay-note");
  if (!matched(candidate) || !candidate.rotation || !pose.box) {
    note.textContent = "no match: nothing to draw";
    return;
  }
  const entry = meshState.get(candidate.object_id);
  const mesh = entry && entry.mesh;
  // The drawing depends on the answer, the candidate and its mesh only: made once, laid over at each redraw
  // (a box being dragged redraws at every pointer move).
  if (!pose.overlay || pose.overlay.candidate !== candidate || pose.overlay.mesh !== mesh) {
    const layer = document.createElement("canvas");
    layer.width = ctx.canvas.width;
    layer.height = ctx.canvas.height;
    const view = { R: candidate.rotation.matrix, t: candidate.translation_mm, frame: candidate.rotation.frame };
    pose.overlay = { candidate, mesh, layer, drawn: drawPose(layer.getContext("2d"), view, pose.K, pose.box, mesh) };
  }
  ctx.drawImage(pose.overlay.layer, 0, 0);
  const { drawn } = pose.overlay;
  const view = candidate.rotation;
  const frameText = view.frame === "camera" && candidate.translation_mm
    ? "projected with K at the estimated rotation and translation"
    : "crop frame (no K): drawn at the box centre, scaled to the box";
  let why = "";
  if (!drawn.outline) {
    why = !credentials.adminToken
      ? " — axes only: enter the admin token to draw the mesh's outline (the mesh is an admin resource)"
      : entry && entry.error ? ` — axes only: the mesh could not be read (${entry.error})` : " — axes only";
  }
  note.textContent = `${candidate.object_name}, template ${candidate.template_index}: ${frameText}; axes x red, y green, z blue${why}`;
}

// The coarse mesh (an admin resource) of an object into meshState; a failure is kept too
// (and says why the outline is missing) until the token changes.
async function loadMeshState(objectId) {
  if (!credentials.adminToken) { meshState.set(objectId, { error: "no admin token" }); return; }
  try {
    const mesh = await callJson(`/objects/${encodeURIComponent(objectId)}/coarse-mesh`, { admin: true });
    meshState.set(objectId, { mesh });
  } catch (error) {
    meshState.set(objectId, { error: error.message });
  }
}

// The answer's box as the engine crops it (square, margin 1.1), from source (the image, or the image with
// the pose drawn), into the 224 px canvas target.
function drawCrop(target, source) {
  const ctx = $(target).getContext("2d");
  ctx.fillStyle = "#000";
  ctx.fillRect(0, 0, 224, 224);
  if (!source || !pose.box) return;
  const crop = squareCrop(pose.box);
  ctx.drawImage(source, crop.x0, crop.y0, crop.side, crop.side, 0, 0, 224, 224);
}

async function showTemplate(candidate) {
  const img = $("template-image");
  if (img.src.startsWith("blob:")) URL.revokeObjectURL(img.src);
  img.removeAttribute("src");
  const caption = $("template-caption");
  if (!matched(candidate)) { caption.textContent = "no match"; return; }
  if (!credentials.adminToken) {
    caption.textContent = `template ${candidate.template_index}: enter the admin token to see it`;
    return;
  }
  try {
    img.src = await imageUrl(`/objects/${encodeURIComponent(candidate.object_id)}/templates/${candidate.template_index}.png`);
    caption.textContent = `template ${candidate.template_index} of ${candidate.object_name}`;
  } catch (error) {
    caption.textContent = `template ${candidate.template_index}: ${error.message}`;
  }
}

// ------------------------------------------------------------------ objects view
let objectsTimer = null;

function setUpObjects() {
  $("register-form").addEventListener("submit", (event) => { event.preventDefault(); registerMesh(); });
  $("mesh-file").addEventListener("change", () => {
    const file = $("mesh-file").files[0];
    if (file && !$("mesh-name").value) $("mesh-name").value = file.name.replace(/\.[^.]+$/, "");
  });
}

async function registerMesh() {
  const file = $("mesh-file").files[0];
  if (!file) { say("objects-message", "choose a mesh file first", "error"); return; }
  const form = new FormData();
  form.append("mesh", file, file.name);
  form.append("name", $("mesh-name").value);
  if ($("mesh-units").value) form.append("units", $("mesh-units").value);
  if ($("mesh-views").value.trim()) form.append("views", $("mesh-views").value.trim());
  if ($("mesh-inplane").value.trim()) form.append("inplane_step_deg", $("mesh-inplane").value.trim());
  $("register-submit").disabled = true;
  say("objects-message", `uploading ${file.name}…`);
  try {
    const created = await callJson("/objects", { method: "POST", body: form, admin: true });
    const mesh = created.mesh
      ? ` (${created.mesh.units}${created.mesh.units_inferred ? ", inferred" : ""}, ${created.mesh.extent_mm.map((e) => e.toFixed(0)).join("×")} mm, ${created.mesh.faces} faces)`
      : "";
    const warnings = created.warnings.length ? ` Warnings: ${created.warnings.join(" ")}` : "";
    say("objects-message", `registered ${created.id}${mesh}: building.${warnings}`, "ok");
    await refreshObjects();
  } catch (error) {
    say("objects-message", error.message, "error");
  } finally {
    $("register-submit").disabled = false;
  }
}

async function refreshObjects() {
  clearTimeout(objectsTimer);
  objectsTimer = null;
  if (!credentials.adminToken) {
    $("objects-table").tBodies[0].replaceChildren();
    $("object-choices").replaceChildren();
    if (!$("view-objects").hidden) say("objects-message", "enter the admin token at the top of the page to manage objects");
    return;
  }
  let objects;
  try {
    objects = (await callJson("/objects", { admin: true })).objects;
  } catch (error) {
    say("objects-message", error.message, "error");
    return;
  }
  renderObjects(objects);
  renderChoices(objects);
  if (objects.some((o) => ["queued", "rendering", "embedding"].includes(o.status))) {
    objectsTimer = setTimeout(refreshObjects, POLL_MS);
  } else {
    refreshStatus();
  }
}

function renderObjects(objects) {
  const rows = $("objects-table").tBodies[0];
  rows.replaceChildren();
  for (const o of objects) {
    const row = element("tr");
    row.dataset.id = o.id;
    const progress = element("td");
    const bar = element("progress");
    bar.max = 1;
    bar.value = o.progress;
    progress.append(bar, element("span", ` ${Math.round(o.progress * 100)} %`));
    const mesh = o.mesh
      ? `${o.mesh.extent_mm.map((e) => e.toFixed(0)).join("×")} mm, ${o.mesh.faces} faces, ${o.mesh.appearance}`
      : "–";
    const notes = [o.reason, ...(o.warnings || [])].filter(Boolean).join(" ");
    const actions = element("td");
    if (o.status === "ready") {
      const show = element("button", "Templates");
      show.type = "button";
      show.addEventListener("click", () => showGallery(o));
      actions.append(show);
    }
    const remove = element("button", "Delete", "danger");
    remove.type = "button";
    remove.addEventListener("click", () => deleteObject(o));
    actions.append(remove);
    row.append(element("td", o.name), element("td", o.id, "mono"), element("td", o.status, `status-${o.status}`),
      progress, element("td", `${o.template_count} (${o.views}, ${o.inplane_step_deg}°)`), element("td", mesh),
      element("td", notes), actions);
    rows.append(row);
  }
  // The hint never replaces a message the user has not seen yet (e.g. "deleted ape" of the last object).
  if (!objects.length && !$("view-objects").hidden && !$("objects-message").textContent) {
    say("objects-message", "no objects yet: register a mesh");
  }
}

// Ready objects as checkboxes of the pose view's subset field.
function renderChoices(objects) {
  const box = $("object-choices");
  box.replaceChildren();
  const chosen = new Set($("object-ids").value.split(",").map((s) => s.trim()).filter(Boolean));
  for (const o of objects.filter((x) => x.status === "ready")) {
    const label = element("label");
    const check = element("input");
    check.type = "checkbox";
    check.value = o.id;
    check.checked = chosen.has(o.id);
    check.addEventListener("change", () => {
      $("object-ids").value = [...box.querySelectorAll("input:checked")].map((c) => c.value).join(",");
    });
    label.append(check, element("span", o.name));
    box.append(label);
  }
}

function syncChoicesFromText() {
  const chosen = new Set($("object-ids").value.split(",").map((s) => s.trim()));
  for (const check of $("object-choices").querySelectorAll("input")) check.checked = chosen.has(check.value);
}

async function deleteObject(o) {
  if (!window.confirm(`Delete "${o.name}" (${o.id})? It stops being served and its files are removed.`)) return;
  try {
    await call(`/objects/${encodeURIComponent(o.id)}`, { method: "DELETE", admin: true });
    say("objects-message", `deleted ${o.name}`, "ok");
    meshState.delete(o.id);
    if ($("gallery").dataset.id === o.id) $("gallery").hidden = true;
  } catch (error) {
    say("objects-message", error.message, "error");
  }
  await refreshObjects();
}

async function showGallery(o) {
  const gallery = $("gallery");
  const images = $("gallery-images");
  for (const img of images.querySelectorAll("img")) URL.revokeObjectURL(img.src);
  images.replaceChildren();
  gallery.hidden = false;
  gallery.dataset.id = o.id;
  const count = Math.min(GALLERY_SIZE, o.template_count);
  $("gallery-title").textContent = `${o.name}: ${count} of ${o.template_count} templates`;
  const indices = [...new Set(Array.from({ length: count }, (_, i) => Math.floor((i * o.template_count) / count)))];
  for (const index of indices) {
    const figure = element("figure");
    const img = element("img");
    img.alt = `template ${index}`;
    figure.append(img, element("figcaption", `#${index}`));
    images.append(figure);
    imageUrl(`/objects/${encodeURIComponent(o.id)}/templates/${index}.png`)
      .then((url) => { img.src = url; })
      .catch((error) => { figure.lastChild.textContent = `#${index}: ${error.message}`; });
  }
}

setUpHeader();
setUpPose();
setUpObjects();
