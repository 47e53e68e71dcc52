"""The through-the-lens page (paper Fig. 5(A)): camera view above, 3D model preview below.

One self-contained HTML document (no external assets: it must work offline and on a phone). The
preview is Meshcat in an iframe on the same host as the page; its three.js orbit controls do the
gestures (drag/one finger: orbit, scroll/pinch: zoom) and, with ``?tracked_camera=on``, report the
camera pose back to Drake. Only the controlling browser's preview reports its camera (a viewer's
orbiting must not change what "Fly to this view" means); a page takes control when it loads if
nobody has it. The buttons post to the page's own server; the status polls it. With an access
token (a non-loopback address) the page passes on the ``token`` of its own URL with every request.
"""

PAGE_TEMPLATE = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1, viewport-fit=cover">
<title>ttl_drake: through-the-lens control</title>
<style>
  * { box-sizing: border-box; }
  [hidden] { display: none !important; }
  html, body { margin: 0; height: 100%; background: #15171a; color: #e8e8e8;
    font: 14px/1.35 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; }
  main { display: grid; height: 100%; max-width: 960px; margin: 0 auto;
    grid-template-rows: auto auto minmax(200px, 1fr) auto auto; grid-template-columns: minmax(0, 1fr); }
  #banner { display: none; padding: 8px 10px; font-weight: 600; }
  #banner.bad { display: block; background: #8f1f19; } #banner.warn { display: block; background: #7a5a10; }
  .pane { position: relative; background: #000; }
  .label { position: absolute; left: 6px; bottom: 4px; z-index: 2; padding: 1px 6px; border-radius: 3px;
    background: rgba(0, 0, 0, 0.55); font-size: 12px; pointer-events: none; }
  #camera-pane { aspect-ratio: __ASPECT__; max-height: 40vh; width: 100%; margin: 0 auto; }
  #camera { display: block; width: 100%; height: 100%; object-fit: contain; }
  #guides { position: absolute; inset: 0; display: none; pointer-events: none; }
  #guides.on { display: block; }
  #rec-dot { position: absolute; right: 8px; top: 6px; display: none; color: #ff4a3d; font-weight: 700; }
  #rec-dot.on { display: block; }
  #preview-pane { border-top: 2px solid #2b2f36; }
  #preview { display: block; border: 0; width: 100%; height: 100%; }
  .controls { display: flex; flex-wrap: wrap; gap: 8px; padding: 8px 8px 0; }
  .controls button { flex: 1 1 0; min-width: 84px; min-height: 48px; padding: 6px 4px; border: 0;
    border-radius: 8px; font: 600 15px system-ui, sans-serif; color: #fff; cursor: pointer;
    touch-action: manipulation; background: #3a404a; }
  .controls button:disabled { opacity: 0.4; cursor: default; }
  .controls label { flex: 1 1 0; min-width: 84px; display: flex; align-items: center; justify-content: center;
    gap: 6px; min-height: 48px; border-radius: 8px; background: #2a2e35; }
  #fly { background: #2f7de1; } #track { background: #27a05a; } #stop { background: #c8413a; }
  #engage { background: #6b4fd8; } #land { background: #a0661f; }
  #record.on { background: #c8413a; }
  #shots:empty { display: none; }
  #shots button { flex: 0 1 auto; min-height: 40px; font-size: 13px; background: #2b5d8f; }
  #status { padding: 8px 10px 10px; font-size: 13px; }
  #status div { white-space: nowrap; overflow: hidden; text-overflow: ellipsis; }
  #status #vehicle, #status #phase, #status #message { white-space: normal; }
  #status .warn { color: #ffb454; } #status .bad { color: #ff6b61; }
  #mode { font-weight: 600; }
  #take-control { display: none; margin-left: 8px; padding: 2px 8px; }
</style>
</head>
<body>
<main>
  <div id="banner"></div>
  <div class="pane" id="camera-pane">
    <span class="label">Camera view</span>
    <img id="camera" alt="live camera view">
    <svg id="guides" viewBox="0 0 300 300" preserveAspectRatio="none" aria-hidden="true">
      <g stroke="rgba(255,255,255,0.55)" stroke-width="1" vector-effect="non-scaling-stroke">
        <line x1="100" y1="0" x2="100" y2="300"/><line x1="200" y1="0" x2="200" y2="300"/>
        <line x1="0" y1="100" x2="300" y2="100"/><line x1="0" y1="200" x2="300" y2="200"/>
        <line x1="140" y1="150" x2="160" y2="150"/><line x1="150" y1="140" x2="150" y2="160"/>
      </g>
    </svg>
    <span id="rec-dot">&#9679; REC</span>
  </div>
  <div class="pane" id="preview-pane">
    <span class="label">3D model preview: drag to orbit, scroll or pinch to zoom</span>
    <iframe id="preview" title="3D model preview"></iframe>
  </div>
  <div>
    <div class="controls">
      <button id="fly" disabled>Fly to this view</button>
      <button id="track" disabled>Track subject</button>
      <button id="stop">Stop</button>
    </div>
    <div class="controls" id="vehicle-controls" hidden>
      <button id="engage" disabled>Engage</button>
      <button id="land" disabled hidden>Land</button>
    </div>
    <div class="controls">
      <button id="record">&#9679; Record</button>
      <button id="save-shot" disabled>Save shot</button>
      <button id="drone-view" disabled>Drone's view</button>
      <label><input type="checkbox" id="guides-on"> Guides</label>
    </div>
    <div class="controls" id="shots"></div>
  </div>
  <div id="status">
    <div id="control"><span id="control-text">connecting...</span>
      <button id="take-control">Take control</button></div>
    <div id="vehicle"></div>
    <div id="phase"></div>
    <div id="mode">connecting...</div>
    <div id="localization"></div>
    <div id="height"></div>
    <div id="virtual"></div>
    <div id="plan"></div>
    <div id="adjusted"></div>
    <div id="recording"></div>
    <div id="message"></div>
    <div id="zoom-note">Zoom means distance (the paper's mapping, Eq. 7): scrolling or pinching moves the
      virtual camera in or out; the lens's field of view stays __FOV__ deg.</div>
  </div>
</main>
<script>
"use strict";
const MESHCAT_PORT = __MESHCAT_PORT__;
const HARDWARE = __HARDWARE__;
const ALLOW_ARMING = __ALLOW_ARMING__;
const TOKEN = new URLSearchParams(location.search).get("token") || "";
const CLIENT = sessionStorage.getItem("ttl-client") ||
  (crypto.randomUUID ? crypto.randomUUID() : String(Math.random()).slice(2));
sessionStorage.setItem("ttl-client", CLIENT);
function url(path, extra) {
  const q = new URLSearchParams(extra || {});
  if (TOKEN) { q.set("token", TOKEN); }
  const s = q.toString();
  return path + (s ? "?" + s : "");
}
document.getElementById("vehicle-controls").hidden = !HARDWARE;
document.getElementById("land").hidden = !ALLOW_ARMING;

// The preview reports its camera only in the controlling browser.
const preview = document.getElementById("preview");
let tracked = null;
function setPreview(track) {
  if (tracked === track) { return; }
  tracked = track;
  preview.src = location.protocol + "//" + location.hostname + ":" + MESHCAT_PORT + "/" +
    (track ? "?tracked_camera=on" : "");
}

// Camera view: fetch the next frame as soon as one has loaded (about 10 per second).
const camera = document.getElementById("camera");
function nextFrame() { camera.src = url("frame.jpg", { t: Date.now() }); }
camera.onload = () => setTimeout(nextFrame, 50);
camera.onerror = () => setTimeout(nextFrame, 500);
nextFrame();

function set(id, text, cls) {
  const el = document.getElementById(id);
  el.textContent = text || "";
  el.className = cls || "";
}
function send(action, extra) {
  const body = Object.assign({ action: action, client: CLIENT, clicked_at_ms: Date.now() }, extra || {});
  return fetch(url("command"), {
    method: "POST",
    headers: { "Content-Type": "application/json", "X-TTL-Token": TOKEN, "X-TTL-Request": "1" },
    body: JSON.stringify(body),
  }).then((r) => r.json()).then((reply) => {
    if (!reply.accepted) { set("message", reply.message, "warn"); }
    return reply;
  }).catch((e) => set("message", "cannot reach ttl-drake: " + e, "bad"));
}
const buttons = {
  fly: () => send("view"), track: () => send("track"), stop: () => send("stop"),
  engage: () => send("engage"), land: () => send("land"),
  "save-shot": () => send("save_shot"), "drone-view": () => send("preview_drone"),
  record: () => send(document.body.dataset.recording === "true" ? "record_stop" : "record_start"),
  "take-control": () => send("take_control").then((r) => { if (r && r.accepted) { setPreview(true); } }),
};
for (const [id, fn] of Object.entries(buttons)) { document.getElementById(id).addEventListener("click", fn); }
document.getElementById("guides-on").addEventListener("change", (e) => {
  document.getElementById("guides").classList.toggle("on", e.target.checked);
});

let shotsShown = "";
function showShots(shots) {
  const key = JSON.stringify(shots);
  if (key === shotsShown) { return; }
  shotsShown = key;
  const box = document.getElementById("shots");
  box.textContent = "";
  shots.forEach((s, i) => {
    const b = document.createElement("button");
    b.className = "shot";
    b.dataset.index = i;
    b.textContent = s.name + " (" + s.azimuth_deg.toFixed(0) + "\\u00b0, " + s.elevation_deg.toFixed(0) +
      "\\u00b0, " + s.distance.toFixed(1) + " m)";
    b.addEventListener("click", () => send("shot", { index: i }));
    box.appendChild(b);
  });
}

function poll() {
  fetch(url("status.json", { client: CLIENT }), { cache: "no-store" }).then((r) => r.json()).then((s) => {
    const mine = s.control === "you";
    document.body.dataset.mode = s.mode;
    document.body.dataset.localization = s.localization;
    document.body.dataset.control = s.control;
    document.body.dataset.recording = String(s.recording);
    setPreview(mine);
    for (const id of ["fly", "track", "save-shot", "drone-view"]) {
      document.getElementById(id).disabled = !s.ready || !mine;
    }
    document.getElementById("record").disabled = !mine;
    document.getElementById("record").classList.toggle("on", s.recording);
    document.getElementById("record").textContent = s.recording ? "\\u25a0 Stop recording" : "\\u25cf Record";
    document.getElementById("rec-dot").classList.toggle("on", s.recording);
    const v = s.vehicle;
    const engage = document.getElementById("engage");
    engage.disabled = !mine || !v || !v.can_engage;
    engage.textContent = v ? v.engage_label : "Engage";
    document.getElementById("land").disabled = !mine || !v || !v.can_land;
    set("control-text", mine ? "You are in control" : s.control === "free"
      ? "Nobody is in control" : "View only: another browser is in control (Stop still works)",
      mine ? "" : "warn");
    document.getElementById("take-control").style.display = mine || s.control === "taken" ? "none" : "inline";
    set("vehicle", v ? v.text : "", v && !v.connected ? "bad" : "");
    set("phase", v ? v.phase_text : "");
    set("banner", v ? v.banner : "", v ? v.banner_level : "");
    set("mode", s.mode_text);
    set("localization", s.localization_text, s.localization === "localized" ? "" : "warn");
    set("height", s.height_text);
    set("virtual", s.virtual_text);
    set("plan", s.plan_text, s.plan_feasible ? "" : "bad");
    set("adjusted", s.adjusted_text, "warn");
    const segs = s.segments || [];
    const last = segs.length ? segs[segs.length - 1].file : "";
    set("recording", segs.length ? segs.length + " segment(s) recorded, last: " + last : "");
    set("message", s.message, "warn");
    showShots(s.shots || []);
  }).catch(() => set("mode", "ttl-drake is not running", "bad"))
    .finally(() => setTimeout(poll, 200));
}
// Take control on load if nobody has it; then start polling.
send("take_control").finally(poll);
</script>
</body>
</html>
"""


def render_page(
    meshcat_port: int,
    aspect: float,
    fov_y_deg: float = 50.0,
    hardware: bool = False,
    allow_arming: bool = False,
) -> str:
    """The page for a Meshcat on ``meshcat_port`` and a camera of width/height ``aspect`` and
    vertical field of view ``fov_y_deg``; ``hardware`` adds the vehicle's status and Engage (and
    Land with ``allow_arming``)."""
    return (
        PAGE_TEMPLATE.replace("__MESHCAT_PORT__", str(int(meshcat_port)))
        .replace("__ASPECT__", f"{aspect:.4f}")
        .replace("__FOV__", f"{fov_y_deg:g}")
        .replace("__HARDWARE__", "true" if hardware else "false")
        .replace("__ALLOW_ARMING__", "true" if allow_arming else "false")
    )
