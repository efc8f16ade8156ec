// The GeoGS viewer: lists a server's sessions, draws one's 3DGS map (Spark on three.js), its
// trajectory and keyframe frustums, follows a live session's events, and downloads its files.
// Everything goes through the REST API with `Authorization: Bearer`; nothing secret is put in
// a URL. The page marks what it shows on `document.body.dataset` (state, gaussians, …) so
// that tests and scripts can read it.

import * as THREE from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
import { SparkRenderer, SplatFileType, SplatMesh } from "@sparkjsdev/spark";
import { Api, ApiError, explain } from "./api.js";
import { readEvents } from "./sse.js";
import { cameraFromPose, frustumSegments, plyVertexCount, projectionFromIntrinsics } from "./camera.js";

const $ = (id) => document.getElementById(id);
const api = new Api();
const NEAR = 0.01;
const FAR = 1000;
/** The least time between two map fetches while a session is live (each is a whole PLY). */
const MAP_REFETCH_MS = 1500;

const state = {
  id: null,
  detail: null,
  keyframes: [],
  frames: [],
  mesh: null,
  drawn: 0,
  live: null, // AbortController of the event stream
  mapBusy: false,
  mapAgain: false,
  lastMapAt: 0,
  refreshTimer: null,
  wanted: null, // the session asked for, opened again when a key is given
  keyframeView: null, // the keyframe whose camera (pose and intrinsics) the view is in
  lastLag: null,
  sceneScale: 1,
};

// ---- three.js and Spark ---------------------------------------------------------------------

const canvas = $("view");
const renderer = new THREE.WebGLRenderer({ canvas, antialias: false, preserveDrawingBuffer: true });
renderer.setClearColor(0x000000, 1);
renderer.setPixelRatio(window.devicePixelRatio || 1);
const scene = new THREE.Scene();
const camera = new THREE.PerspectiveCamera(60, 1, NEAR, FAR);
// The service's world is the first camera's frame: y points down.
camera.up.set(0, -1, 0);
camera.position.set(0, 0, -1);
camera.lookAt(0, 0, 1);
// Matched to the service's rasteriser: the 0.3 px² low-pass without opacity compensation,
// α below 1/255 dropped, front-to-back by camera depth.
const spark = new SparkRenderer({
  renderer,
  preBlurAmount: 0.3,
  blurAmount: 0,
  minAlpha: 1 / 255,
  sortRadial: false,
  onDirty: () => markDirty(),
});
scene.add(spark);
const controls = new OrbitControls(camera, canvas);
controls.target.set(0, 0, 1);
controls.addEventListener("change", () => markDirty());
// The user takes the camera: it is no longer a keyframe's.
controls.addEventListener("start", () => leaveKeyframeView());
const trajectory = new THREE.Group();
scene.add(trajectory);

let dirty = true;
let dirtyAt = performance.now();
let renders = 0;
function markDirty() {
  dirty = true;
  dirtyAt = performance.now();
}

const keys = new Set();
window.addEventListener("keydown", (e) => {
  if (e.target instanceof HTMLInputElement) return;
  keys.add(e.key.toLowerCase());
});
window.addEventListener("keyup", (e) => keys.delete(e.key.toLowerCase()));

/** Fly mode: W A S D along the view, Q E down and up, the orbit target carried along. */
function fly(dt) {
  if (!$("fly").checked || keys.size === 0) return;
  const step = state.sceneScale * 0.5 * dt;
  const fwd = new THREE.Vector3();
  camera.getWorldDirection(fwd);
  const right = new THREE.Vector3().crossVectors(fwd, camera.up).normalize();
  const move = new THREE.Vector3();
  if (keys.has("w")) move.add(fwd);
  if (keys.has("s")) move.sub(fwd);
  if (keys.has("d")) move.add(right);
  if (keys.has("a")) move.sub(right);
  if (keys.has("e")) move.add(camera.up);
  if (keys.has("q")) move.sub(camera.up);
  if (move.lengthSq() === 0) return;
  leaveKeyframeView();
  move.normalize().multiplyScalar(step);
  camera.position.add(move);
  controls.target.add(move);
  controls.update();
  markDirty();
}

let last = performance.now();
function frame(now) {
  fly(Math.min(0.1, (now - last) / 1000));
  last = now;
  resize();
  if (dirty) {
    dirty = false;
    renderer.render(scene, camera);
    renders += 1;
    document.body.dataset.renders = String(renders);
  }
  // How long the picture has been still (no camera change, no new sort order): > 1 s means
  // what is on the canvas is the map as Spark draws it from here.
  document.body.dataset.stillMs = String(Math.round(performance.now() - dirtyAt));
  requestAnimationFrame(frame);
}
requestAnimationFrame(frame);

/** Keeps the drawing buffer at the canvas's size and the projection at its aspect. */
function resize() {
  const k = state.keyframeView !== null ? state.detail?.camera : null;
  const exact = k && $("exact").checked;
  canvas.classList.toggle("exact", Boolean(exact));
  let w;
  let h;
  if (exact) {
    // The camera's own pixel grid, one canvas pixel each, as `/render` draws it.
    [w, h] = [k.width, k.height];
    setPixelRatio(1);
    canvas.style.width = `${w}px`;
    canvas.style.height = `${h}px`;
  } else {
    canvas.style.width = "";
    canvas.style.height = "";
    const box = canvas.parentElement.getBoundingClientRect();
    [w, h] = [Math.max(1, Math.floor(box.width)), Math.max(1, Math.floor(box.height))];
    if (k) {
      // The keyframe's aspect, letterboxed in the panel.
      const s = Math.min(w / k.width, h / k.height);
      [w, h] = [Math.max(1, Math.floor(k.width * s)), Math.max(1, Math.floor(k.height * s))];
      canvas.style.width = `${w}px`;
      canvas.style.height = `${h}px`;
    }
    setPixelRatio(window.devicePixelRatio || 1);
  }
  const size = renderer.getSize(new THREE.Vector2());
  if (size.x === w && size.y === h && !resize.projectionStale) return;
  resize.projectionStale = false;
  renderer.setSize(w, h, false);
  if (k) {
    camera.projectionMatrix.set(...projectionFromIntrinsics(k, NEAR, FAR));
    camera.projectionMatrixInverse.copy(camera.projectionMatrix).invert();
  } else {
    const cam = state.detail?.camera;
    // The session camera's vertical field of view, at the panel's aspect.
    camera.fov = cam ? (2 * Math.atan(cam.height / (2 * cam.fy)) * 180) / Math.PI : 60;
    camera.aspect = w / h;
    camera.updateProjectionMatrix();
  }
  markDirty();
}
resize.projectionStale = true;

/** Changes the renderer's pixel ratio only when it differs: setting it resizes (and clears)
 * the drawing buffer. */
function setPixelRatio(r) {
  if (renderer.getPixelRatio() === r) return;
  renderer.setPixelRatio(r);
  resize.projectionStale = true;
}

// ---- messages -------------------------------------------------------------------------------

function show(text, kind = "error") {
  const m = $("message");
  m.textContent = text;
  m.className = kind;
  m.hidden = !text;
  document.body.dataset.message = text ? kind : "";
}

function setState(s) {
  document.body.dataset.state = s;
}

// ---- sessions -------------------------------------------------------------------------------

async function listSessions() {
  const ul = $("sessions");
  try {
    const list = await api.json("/v1/sessions?page_size=200");
    ul.replaceChildren(
      ...list.sessions.map((s) => {
        const li = document.createElement("li");
        li.textContent = `${s.name || s.session_id} · ${s.state} · ${s.keyframes} kf`;
        li.title = s.session_id;
        li.dataset.session = s.session_id;
        li.classList.toggle("open", s.session_id === state.id);
        li.addEventListener("click", () => openSession(s.session_id));
        return li;
      }),
    );
    if (!list.sessions.length) ul.textContent = "none yet";
    return true;
  } catch (e) {
    ul.replaceChildren();
    if (e instanceof ApiError && e.status === 401 && api.secret && !state.id) {
      show("Listing sessions needs the server's API key; with a session token, open the session by its id.", "info");
    } else if (!state.id) {
      show(explain(e, "Listing sessions"));
    }
    return false;
  }
}

async function openSession(id) {
  closeSession();
  state.id = id;
  // Opened again once a key is given, if this one is refused.
  state.wanted = id;
  history.replaceState(null, "", `#session=${encodeURIComponent(id)}`);
  $("session-id").value = id;
  setState("opening");
  show("");
  for (const li of $("sessions").children) li.classList.toggle("open", li.dataset.session === id);
  try {
    await refreshDetail();
  } catch (e) {
    if (id !== state.id) return;
    setState("refused");
    show(explain(e, `Opening session ${id}`));
    state.id = null;
    return;
  }
  $("figures").hidden = false;
  $("view-controls").hidden = false;
  $("downloads").hidden = false;
  await Promise.all([refreshTrajectory(true), loadMap(), refreshThumbnail()]);
  // Another session was opened meanwhile: that one's opening goes on.
  if (id !== state.id || !state.detail) return;
  const live = ["created", "active", "closing"].includes(state.detail.state);
  setState(live ? "live" : "finished");
  if (live) follow(id);
}

function closeSession() {
  state.live?.abort();
  state.live = null;
  clearTimeout(state.refreshTimer);
  state.refreshTimer = null;
  if (state.mesh) {
    scene.remove(state.mesh);
    state.mesh.dispose();
    state.mesh = null;
  }
  trajectory.clear();
  state.detail = null;
  state.keyframes = [];
  state.frames = [];
  state.drawn = 0;
  state.keyframeView = null;
  state.lastLag = null;
  document.body.dataset.gaussians = "0";
  resize.projectionStale = true;
  markDirty();
}

async function refreshDetail() {
  const id = state.id;
  const d = await api.json(api.session(id));
  if (id !== state.id) return;
  state.detail = d;
  $("title").textContent = d.name ? `${d.name} (${d.session_id})` : d.session_id;
  $("f-state").textContent = d.state + (d.finishable ? " (finishable)" : "") + (d.error ? ` — ${d.error}` : "");
  $("f-frames").textContent = `${d.frames_processed} of ${d.frames_received}`;
  $("f-keyframes").textContent = String(d.keyframes);
  $("f-gaussians").textContent = String(d.gaussians) + (d.map_full ? " (map full)" : "");
  $("f-lag").textContent = state.lastLag === null ? "–" : `${state.lastLag} keyframes`;
  const l = d.loops;
  $("f-loops").textContent = l ? `${l.accepted} closed, ${l.corrections} corrections` : "–";
  resize.projectionStale = true;
}

async function refreshTrajectory(frameView) {
  const id = state.id;
  try {
    const [kf, all] = await Promise.all([
      api.json(`${api.session(id)}/trajectory?format=json&keyframes=true`),
      api.json(`${api.session(id)}/trajectory?format=json`),
    ]);
    if (id !== state.id) return;
    state.keyframes = kf.poses;
    state.frames = all.poses;
  } catch (e) {
    if (!(e instanceof ApiError && e.status === 409)) show(explain(e, "Reading the trajectory"));
    return;
  }
  $("keyframe").max = String(Math.max(0, state.keyframes.length - 1));
  drawTrajectory();
  if (frameView && state.keyframeView === null && state.frames.length) frameTrajectory();
}

/** The path through every frame and a frustum per keyframe, sized to the trajectory. */
function drawTrajectory() {
  trajectory.clear();
  const k = state.detail?.camera;
  const pts = state.frames.map((p) => p.position);
  // The trajectory's bounding-box diagonal sets the frustums' size and the fly speed.
  const lo = [Infinity, Infinity, Infinity];
  const hi = [-Infinity, -Infinity, -Infinity];
  for (const p of pts) for (let i = 0; i < 3; i++) [lo[i], hi[i]] = [Math.min(lo[i], p[i]), Math.max(hi[i], p[i])];
  const extent = pts.length ? Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) : 0;
  state.sceneScale = Math.max(0.2, extent);
  if (pts.length > 1) {
    const g = new THREE.BufferGeometry().setAttribute("position", new THREE.Float32BufferAttribute(pts.flat(), 3));
    trajectory.add(new THREE.Line(g, new THREE.LineBasicMaterial({ color: 0xffcc33 })));
  }
  if (k && state.keyframes.length) {
    const d = state.sceneScale * 0.05;
    const seg = state.keyframes.flatMap((p) => frustumSegments(p, k, d));
    const g = new THREE.BufferGeometry().setAttribute("position", new THREE.Float32BufferAttribute(seg, 3));
    trajectory.add(new THREE.LineSegments(g, new THREE.LineBasicMaterial({ color: 0x33ccff })));
  }
  trajectory.visible = $("show-trajectory").checked;
  markDirty();
}

/** Looks at the trajectory from behind and above its first camera. */
function frameTrajectory() {
  const first = state.frames[0];
  const placed = cameraFromPose(first);
  const q = new THREE.Quaternion().fromArray(placed.quaternion);
  const back = new THREE.Vector3(0, 0, 1).applyQuaternion(q);
  const up = new THREE.Vector3(0, 1, 0).applyQuaternion(q);
  const c = new THREE.Vector3().fromArray(first.position);
  camera.position.copy(c).addScaledVector(back, state.sceneScale).addScaledVector(up, 0.5 * state.sceneScale);
  controls.target.copy(c).addScaledVector(back, -state.sceneScale);
  controls.update();
  markDirty();
}

async function loadMap() {
  if (state.mapBusy) {
    state.mapAgain = true;
    return;
  }
  const id = state.id;
  state.mapBusy = true;
  state.lastMapAt = performance.now();
  try {
    const r = await api.get(`${api.session(id)}/map.ply`, { accept: "application/octet-stream" });
    const bytes = new Uint8Array(await r.arrayBuffer());
    const count = plyVertexCount(bytes);
    if (count === null) throw new Error("the server's map.ply has no PLY header");
    const mesh = new SplatMesh({ fileBytes: bytes, fileType: SplatFileType.PLY });
    await mesh.initialized;
    if (id !== state.id) {
      mesh.dispose();
      return;
    }
    // The new map replaces the old one once it is ready: no blank frame in between.
    scene.add(mesh);
    if (state.mesh) {
      scene.remove(state.mesh);
      state.mesh.dispose();
    }
    state.mesh = mesh;
    state.drawn = count;
    $("f-drawn").textContent = String(count);
    document.body.dataset.gaussians = String(count);
    markDirty();
  } catch (e) {
    if (id === state.id) {
      if (e instanceof ApiError && e.status === 409) $("f-drawn").textContent = "no map yet";
      else show(explain(e, "Loading the map"));
    }
  } finally {
    state.mapBusy = false;
    if (state.mapAgain && id === state.id) {
      state.mapAgain = false;
      scheduleRefresh();
    }
  }
}

let thumbUrl = null;
async function refreshThumbnail() {
  const id = state.id;
  try {
    const r = await api.get(`${api.session(id)}/frames/latest.jpg`, { accept: "image/jpeg" });
    const url = URL.createObjectURL(await r.blob());
    if (id !== state.id) return URL.revokeObjectURL(url);
    $("thumb").src = url;
    if (thumbUrl) URL.revokeObjectURL(thumbUrl);
    thumbUrl = url;
  } catch {
    // No frame yet, or a session from before a restart: no thumbnail.
  }
}

/** After keyframes land: the figures, trajectory and map again, at most every MAP_REFETCH_MS. */
function scheduleRefresh() {
  if (state.refreshTimer !== null) return;
  const wait = Math.max(0, MAP_REFETCH_MS - (performance.now() - state.lastMapAt));
  state.refreshTimer = setTimeout(async () => {
    state.refreshTimer = null;
    if (!state.id) return;
    await Promise.all([refreshDetail().catch(() => {}), refreshTrajectory(false), loadMap(), refreshThumbnail()]);
  }, wait);
}

/** Follows a live session's `/events` until it ends, the page opens another, or the stream fails. */
async function follow(id) {
  const ctl = new AbortController();
  state.live = ctl;
  let lastThumb = 0;
  try {
    const r = await api.get(`${api.session(id)}/events`, { accept: "text/event-stream", signal: ctl.signal });
    await readEvents(
      r,
      (name, ev) => {
        if (id !== state.id) return;
        if (name === "frame") {
          state.lastLag = ev.mapping_lag;
          $("f-lag").textContent = `${ev.mapping_lag} keyframes`;
          $("f-gaussians").textContent = String(ev.gaussians);
          if (performance.now() - lastThumb > 1000) {
            lastThumb = performance.now();
            refreshThumbnail();
          }
        } else if (["keyframe", "keyframes_updated", "loop", "lagged"].includes(name)) {
          scheduleRefresh();
        } else if (name === "end") {
          setState("finished");
          scheduleRefresh();
        }
      },
      ctl.signal,
    );
  } catch (e) {
    if (e.name !== "AbortError" && id === state.id) show(explain(e, "Following the session"));
  }
}

// ---- views ----------------------------------------------------------------------------------

/** Puts the view in keyframe `n`'s camera: its pose and the session's intrinsics. */
function viewFromKeyframe(n) {
  const pose = state.keyframes[n];
  if (!pose || !state.detail?.camera) {
    show(`There is no keyframe ${n}: the session has ${state.keyframes.length} (numbered from 0).`);
    return;
  }
  show("");
  const placed = cameraFromPose(pose);
  camera.position.fromArray(placed.position);
  camera.quaternion.fromArray(placed.quaternion);
  camera.updateMatrixWorld(true);
  const fwd = new THREE.Vector3(0, 0, -1).applyQuaternion(camera.quaternion);
  controls.target.copy(camera.position).addScaledVector(fwd, state.sceneScale * 0.5);
  state.keyframeView = n;
  document.body.dataset.keyframeView = String(n);
  resize.projectionStale = true;
  markDirty();
}

function leaveKeyframeView() {
  if (state.keyframeView === null) return;
  state.keyframeView = null;
  delete document.body.dataset.keyframeView;
  resize.projectionStale = true;
  markDirty();
}

async function download(what) {
  const id = state.id;
  const [path, name] = {
    "map.ply": ["map.ply", `${id}-map.ply`],
    trajectory: ["trajectory?format=tum", `${id}-trajectory.txt`],
    "log.mcap": ["log.mcap", `${id}-log.mcap`],
  }[what];
  try {
    const r = await api.get(`${api.session(id)}/${path}`);
    const url = URL.createObjectURL(await r.blob());
    const a = document.createElement("a");
    a.href = url;
    a.download = name;
    a.click();
    setTimeout(() => URL.revokeObjectURL(url), 10_000);
  } catch (e) {
    show(explain(e, `Downloading ${what}`));
  }
}

// ---- wiring ---------------------------------------------------------------------------------

$("auth").addEventListener("submit", async (e) => {
  e.preventDefault();
  api.secret = $("secret").value.trim();
  // Kept for this tab only, never in the URL.
  sessionStorage.setItem("geogs.secret", api.secret);
  show("");
  await listSessions();
  if (state.wanted) openSession(state.wanted);
});
$("open").addEventListener("submit", (e) => {
  e.preventDefault();
  const id = $("session-id").value.trim();
  if (id) openSession(id);
});
$("refresh-list").addEventListener("click", () => listSessions());
$("view-keyframe").addEventListener("click", () => viewFromKeyframe(Number($("keyframe").value)));
$("exact").addEventListener("change", () => {
  resize.projectionStale = true;
  markDirty();
});
$("show-trajectory").addEventListener("change", () => {
  trajectory.visible = $("show-trajectory").checked;
  markDirty();
});
for (const b of document.querySelectorAll("[data-download]")) {
  b.addEventListener("click", () => download(b.dataset.download));
}
window.addEventListener("resize", () => markDirty());

api.secret = sessionStorage.getItem("geogs.secret") || "";
$("secret").value = api.secret;
/** The session the URL's fragment names (`#session=ID`; an id is no secret). */
function fromHash() {
  return new URLSearchParams(location.hash.slice(1)).get("session");
}
window.addEventListener("hashchange", () => {
  const id = fromHash();
  if (id && id !== state.id) openSession(id);
});
setState("ready");
listSessions().then(() => {
  const id = fromHash();
  if (id) openSession(id);
});
