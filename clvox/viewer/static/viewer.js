// clvox view: the page. The server renders every frame (clvox.preview on the OpenCL device); this
// script only moves the camera, sends view requests over the socket and draws the frames it gets
// back: coarse JPEG frames while the camera moves, a full-size PNG frame once it stops.
// Protocol: clvox/viewer/server.py. Camera units: scene units; fov: vertical, degrees.
"use strict";

const STILL_MS = 180;          // no camera change for this long: ask for the full frame
const TARGET_MOVING_MS = 40;   // moving frames are scaled down to render in about this time
const ORBIT_RAD_PER_PX = 0.008;
const ZOOM_PER_PX = 0.0015;
const MAX_ELEVATION = Math.PI / 2 - 0.01;

const $ = (id) => document.getElementById(id);
const canvas = $("canvas");
const ctx = canvas.getContext("2d");

const add = (a, b) => a.map((x, i) => x + b[i]);
const sub = (a, b) => a.map((x, i) => x - b[i]);
const mul = (a, s) => a.map((x) => x * s);
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const len = (a) => Math.sqrt(dot(a, a));
const unit = (a) => mul(a, 1 / len(a));
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const srgbToLinear = (c) => (c <= 0.04045 ? c / 12.92 : Math.pow((c + 0.055) / 1.055, 2.4));

const view = {
  scene: null, cam: null, ws: null, seq: 0, drawnSeq: -1, sentAt: new Map(),
  moveScale: 0.5, spacing: null, frames: 0, stillFrames: 0, errorSeq: null, fpsTimes: [],
};
window.clvoxView = view;

// -- camera ------------------------------------------------------------------------------------
function basis(cam) {
  const f = unit(sub(cam.target, cam.eye));
  const r = unit(cross(f, cam.up));
  return [r, cross(r, f), f];
}

function orbit(dx, dy) {
  const up = unit(view.cam.up);
  const off = sub(view.cam.eye, view.cam.target);
  const dist = len(off);
  let el = Math.asin(Math.max(-1, Math.min(1, dot(off, up) / dist)));
  let h = sub(off, mul(up, dot(off, up)));
  if (len(h) < 1e-9 * dist) h = mul(basis(view.cam)[1], -1);
  h = unit(h);
  const a = -dx * ORBIT_RAD_PER_PX;  // turn the horizontal direction about up
  const side = cross(up, h);
  h = add(mul(h, Math.cos(a)), mul(side, Math.sin(a)));
  el = Math.max(-MAX_ELEVATION, Math.min(MAX_ELEVATION, el + dy * ORBIT_RAD_PER_PX));
  view.cam.eye = add(view.cam.target, mul(add(mul(h, Math.cos(el)), mul(up, Math.sin(el))), dist));
}

function pan(dx, dy) {
  const [r, u] = basis(view.cam);
  const dist = len(sub(view.cam.eye, view.cam.target));
  const px = 2 * dist * Math.tan(view.cam.fov * Math.PI / 360) / canvas.clientHeight;
  const d = add(mul(r, -dx * px), mul(u, dy * px));
  view.cam.eye = add(view.cam.eye, d);
  view.cam.target = add(view.cam.target, d);
}

function zoom(amount) {
  const off = sub(view.cam.eye, view.cam.target);
  const [lo, hi] = view.scene.bounds;
  const least = 1e-4 * len(sub(hi, lo));
  const dist = Math.max(least, len(off) * Math.exp(amount * ZOOM_PER_PX));
  view.cam.eye = add(view.cam.target, mul(unit(off), dist));
}

function frameCloth() {  // as clvox.Camera.framing: the whole box in view, from the current direction
  const [lo, hi] = view.scene.bounds;
  const centre = mul(add(lo, hi), 0.5);
  const radius = Math.max(len(sub(hi, lo)) / 2, 1e-9);
  const half = view.cam.fov * Math.PI / 360 * Math.min(1, canvas.width / canvas.height);
  const d = unit(sub(view.cam.eye, view.cam.target));
  view.cam.target = centre;
  view.cam.eye = add(centre, mul(d, radius / Math.sin(half)));
}

// -- look --------------------------------------------------------------------------------------
function lightDirection() {
  const az = $("azimuth").value * Math.PI / 180, el = $("elevation").value * Math.PI / 180;
  const toLight = [Math.cos(el) * Math.cos(az), Math.cos(el) * Math.sin(az), Math.sin(el)];
  return mul(toLight, -1);  // the server takes the direction the light travels
}

function look() {
  const hex = $("background").value;
  const bg = [1, 3, 5].map((i) => srgbToLinear(parseInt(hex.substr(i, 2), 16) / 255));
  const overlays = [];
  if ($("overlay-blocks").checked) overlays.push("blocks");
  if ($("overlay-orientation").checked) overlays.push("orientation");
  return {mode: $("mode").value, spacing: view.spacing, shadows: $("shadows").checked, light: lightDirection(),
          exposure: Number($("exposure").value), background: bg, overlays};
}

function spacingFromSlider() {
  const s = view.scene.spacing, t = $("spacing").value / 1000;
  return s.min * Math.pow(s.max / s.min, t);
}

function showSpacing() {
  const s = view.spacing === null ? view.scene.spacing.default : view.spacing;
  const t = Math.log(s / view.scene.spacing.min) / Math.log(view.scene.spacing.max / view.scene.spacing.min);
  $("spacing").value = Math.round(t * 1000);
  $("spacing-value").textContent = s.toPrecision(3) + (view.spacing === null ? " (default)" : "");
}

function showValues() {
  $("azimuth-value").textContent = $("azimuth").value + "\u00b0";
  $("elevation-value").textContent = $("elevation").value + "\u00b0";
  const ev = Number($("exposure").value);
  $("exposure-value").textContent = (ev > 0 ? "+" : "") + ev.toFixed(1) + " EV";
}

// -- requests ----------------------------------------------------------------------------------
function message(type, quality) {
  const c = view.cam;
  return {type, seq: ++view.seq, quality, scale: quality === "moving" ? view.moveScale : 1,
          camera: {eye: c.eye, target: c.target, up: c.up, fov: c.fov}, size: [canvas.width, canvas.height],
          look: look()};
}

function send(quality) {
  if (!view.ws || view.ws.readyState !== WebSocket.OPEN) return;
  const msg = message("view", quality);
  view.sentAt.set(msg.seq, performance.now());
  view.ws.send(JSON.stringify(msg));
}

let movingQueued = false, stillTimer = null;
function moved() {  // the camera or a continuous control changed: a coarse frame now, the full one later
  if (!movingQueued) {
    movingQueued = true;
    requestAnimationFrame(() => { movingQueued = false; send("moving"); });
  }
  clearTimeout(stillTimer);
  stillTimer = setTimeout(() => send("still"), STILL_MS);
}

function changed() {  // a discrete control changed: the full frame
  clearTimeout(stillTimer);
  send("still");
}

// -- socket ------------------------------------------------------------------------------------
function connect() {
  const ws = new WebSocket((location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws");
  ws.binaryType = "arraybuffer";
  ws.onopen = () => { $("stats").textContent = "connected"; changed(); };
  ws.onmessage = (ev) => (typeof ev.data === "string" ? onText(JSON.parse(ev.data)) : onFrame(ev.data));
  ws.onclose = () => {
    $("stats").textContent = "disconnected";
    showError("the connection to the server closed (is clvox view still running?); reload the page to reconnect");
  };
  view.ws = ws;
}

async function onFrame(buf) {
  const n = new DataView(buf).getUint32(0);
  const h = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
  if (h.seq < view.drawnSeq) return;
  const bmp = await createImageBitmap(new Blob([new Uint8Array(buf, 4 + n)], {type: "image/" + h.format}));
  if (h.seq < view.drawnSeq) { bmp.close(); return; }
  view.drawnSeq = h.seq;
  ctx.drawImage(bmp, 0, 0, canvas.width, canvas.height);
  bmp.close();
  const now = performance.now();
  const sent = view.sentAt.get(h.seq);
  for (const k of view.sentAt.keys()) if (k <= h.seq) view.sentAt.delete(k);
  view.fpsTimes.push(now);
  while (view.fpsTimes.length > 1 && now - view.fpsTimes[0] > 2000) view.fpsTimes.shift();
  const fps = view.fpsTimes.length > 1 ? (view.fpsTimes.length - 1) * 1000 / (now - view.fpsTimes[0]) : 0;
  if (h.quality === "still") {
    view.moveScale = Math.max(0.25, Math.min(1, Math.sqrt(TARGET_MOVING_MS / Math.max(h.render_ms, 1e-3))));
    view.stillFrames += 1;
  }
  view.frames += 1;
  const what = h.mode === "voxels" ? "voxel ray cast"
    : `${h.slices.toLocaleString()} slices (${h.visible.toLocaleString()} visible)`;
  $("stats").textContent = `${h.width}\u00d7${h.height} ${h.quality} \u00b7 frame ${h.render_ms.toFixed(0)} ms ` +
    `(+${h.encode_ms.toFixed(0)} ms ${h.format}` + (sent ? `, ${(now - sent).toFixed(0)} ms round trip` : "") +
    `) \u00b7 ${fps.toFixed(1)} fps \u00b7 ${what}`;
  if (view.errorSeq !== null && h.seq > view.errorSeq) hideError();
  Object.assign(document.body.dataset, {frames: view.frames, stillFrames: view.stillFrames, lastQuality: h.quality,
                                        lastMode: h.mode});
}

function onText(msg) {
  if (msg.type === "error") {
    showError((msg.param ? msg.param + ": " : "") + msg.error, msg.seq);
  } else if (msg.type === "progress") {
    showProgress(msg);
  } else if (msg.type === "job") {
    hideProgress(msg.job);
    if (msg.state === "failed") {
      showError(`${msg.job} failed: ${msg.error}`);
      if (msg.job === "voxelize") {
        $("mode").value = "slices";
        $("overlay-blocks").checked = $("overlay-orientation").checked = false;
      }
    }
    if (msg.job === "prep") {
      $("prep").disabled = !view.scene.prep;
      $("prep-status").textContent = msg.state === "done" ? `written to ${msg.dir} (${msg.seconds.toFixed(1)} s)`
        : "prep failed";
    }
  } else if (msg.type === "state") {
    for (const job of msg.jobs) showProgress(job);
  }
}

// -- page elements -----------------------------------------------------------------------------
function showError(text, seq = null) {
  $("error-text").textContent = text;
  $("error").hidden = false;
  view.errorSeq = seq;
  document.body.dataset.error = text;
}

function hideError() {
  $("error").hidden = true;
  view.errorSeq = null;
  delete document.body.dataset.error;
}

const jobNames = {voxelize: "voxelizing the grid", prep: "writing clvox prep output"};
function showProgress(msg) {
  const box = $("progress");
  let row = box.querySelector(`[data-job="${msg.job}"]`);
  if (!row) {
    row = document.createElement("div");
    row.dataset.job = msg.job;
    row.innerHTML = '<div class="label"></div><div class="bar"><div class="fill"></div></div>';
    box.appendChild(row);
  }
  const part = msg.total ? ` ${msg.done}/${msg.total}` : "";
  row.querySelector(".label").textContent = `${jobNames[msg.job] || msg.job}: ${msg.stage}${part}, ` +
    `${msg.elapsed.toFixed(1)} s`;
  row.querySelector(".fill").style.width = (msg.total ? 100 * msg.done / msg.total : 0) + "%";
  box.hidden = false;
  if (msg.job === "prep") {
    $("prep").disabled = true;
    $("prep-status").textContent = `writing into ${view.scene.prep_dir} ...`;
  }
}

function hideProgress(job) {
  const row = $("progress").querySelector(`[data-job="${job}"]`);
  if (row) row.remove();
  $("progress").hidden = !$("progress").children.length;
}

function resize() {
  const w = Math.max(1, Math.min(view.scene.max_side, Math.round(canvas.clientWidth)));
  const h = Math.max(1, Math.min(view.scene.max_side, Math.round(canvas.clientHeight)));
  if (w === canvas.width && h === canvas.height) return;
  canvas.width = w;
  canvas.height = h;
  changed();
}

// -- input -------------------------------------------------------------------------------------
function bindPointer() {
  let drag = null;
  canvas.addEventListener("contextmenu", (e) => e.preventDefault());
  canvas.addEventListener("pointerdown", (e) => {
    drag = {x: e.clientX, y: e.clientY, pan: e.button === 2 || e.button === 1 || e.shiftKey};
    canvas.setPointerCapture(e.pointerId);
    canvas.classList.add("dragging");
  });
  canvas.addEventListener("pointermove", (e) => {
    if (!drag) return;
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    drag.x = e.clientX;
    drag.y = e.clientY;
    if (drag.pan || e.shiftKey) pan(dx, dy); else orbit(dx, dy);
    moved();
  });
  const end = (e) => {
    if (!drag) return;
    drag = null;
    canvas.releasePointerCapture(e.pointerId);
    canvas.classList.remove("dragging");
  };
  canvas.addEventListener("pointerup", end);
  canvas.addEventListener("pointercancel", end);
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    zoom(e.deltaY * (e.deltaMode === 1 ? 16 : e.deltaMode === 2 ? 400 : 1));
    moved();
  }, {passive: false});
  canvas.addEventListener("dblclick", () => { frameCloth(); changed(); });
}

function bindControls() {
  for (const id of ["mode", "shadows", "background", "overlay-blocks", "overlay-orientation"]) {
    $(id).addEventListener("change", changed);
  }
  for (const id of ["azimuth", "elevation", "exposure"]) {
    $(id).addEventListener("input", () => { showValues(); moved(); });
  }
  $("spacing").addEventListener("input", () => {
    $("spacing-value").textContent = spacingFromSlider().toPrecision(3);
  });
  $("spacing").addEventListener("change", () => { view.spacing = spacingFromSlider(); showSpacing(); changed(); });
  $("spacing-reset").addEventListener("click", () => { view.spacing = null; showSpacing(); changed(); });
  $("error-close").addEventListener("click", hideError);
  $("prep").addEventListener("click", () => {
    if (!view.ws || view.ws.readyState !== WebSocket.OPEN) return;
    view.ws.send(JSON.stringify(message("prep", "still")));
  });
}

async function main() {
  const scene = await (await fetch("/scene.json")).json();
  view.scene = scene;
  const c = scene.camera;
  view.cam = {eye: c.eye, target: c.target, up: c.up, fov: c.fov};
  const toLight = unit(mul(scene.light, -1));
  $("azimuth").value = Math.round(Math.atan2(toLight[1], toLight[0]) * 180 / Math.PI);
  $("elevation").value = Math.round(Math.asin(Math.max(-1, Math.min(1, toLight[2]))) * 180 / Math.PI);
  $("title").textContent = scene.name;
  document.title = `${scene.name} - clvox view`;
  $("prep").disabled = !scene.prep;
  $("prep").title = scene.prep ? `writes into ${scene.prep_dir}` : "start clvox view with --prep-out DIR to use this";
  $("prep-status").textContent = scene.prep ? `into ${scene.prep_dir}` : "no --prep-out DIR given";
  showSpacing();
  showValues();
  bindPointer();
  bindControls();
  new ResizeObserver(resize).observe(canvas);
  resize();
  connect();
}

main().catch((e) => showError("could not start the viewer: " + e));
