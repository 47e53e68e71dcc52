"""The through-the-lens page (paper Fig. 5(A)): camera view above, 3D model preview below.

One self-contained HTML document (no external assets: it must work offline and on a phone). The
preview is Meshcat in an iframe on the same host as the page; its three.js orbit controls do the
gestures (drag/one finger: orbit, scroll/pinch: zoom) and, with ``?tracked_camera=on``, report the
camera pose back to Drake. The buttons post to the page's own server; the status polls it.
"""

PAGE_TEMPLATE = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1, viewport-fit=cover">
<title>ttl_drake: through-the-lens control</title>
<style>
  * { box-sizing: border-box; }
  html, body { margin: 0; height: 100%; background: #15171a; color: #e8e8e8;
    font: 14px/1.35 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; }
  main { display: grid; height: 100%; max-width: 960px; margin: 0 auto;
    grid-template-rows: auto minmax(200px, 1fr) auto auto; grid-template-columns: minmax(0, 1fr); }
  .pane { position: relative; background: #000; }
  .label { position: absolute; left: 6px; bottom: 4px; z-index: 2; padding: 1px 6px; border-radius: 3px;
    background: rgba(0, 0, 0, 0.55); font-size: 12px; pointer-events: none; }
  #camera-pane { aspect-ratio: __ASPECT__; max-height: 40vh; width: 100%; margin: 0 auto; }
  #camera { display: block; width: 100%; height: 100%; object-fit: contain; }
  #preview-pane { border-top: 2px solid #2b2f36; }
  #preview { display: block; border: 0; width: 100%; height: 100%; }
  #controls { display: flex; gap: 8px; padding: 8px; }
  #controls button { flex: 1 1 0; min-height: 48px; padding: 6px 4px; border: 0; border-radius: 8px;
    font: 600 15px system-ui, sans-serif; color: #fff; cursor: pointer; touch-action: manipulation; }
  #controls button:disabled { opacity: 0.4; cursor: default; }
  #fly { background: #2f7de1; } #track { background: #27a05a; } #stop { background: #c8413a; }
  #status { padding: 0 10px 10px; font-size: 13px; }
  #status div { white-space: nowrap; overflow: hidden; text-overflow: ellipsis; }
  #status .warn { color: #ffb454; } #status .bad { color: #ff6b61; }
  #mode { font-weight: 600; }
</style>
</head>
<body>
<main>
  <div class="pane" id="camera-pane">
    <span class="label">Camera view</span>
    <img id="camera" alt="live camera view">
  </div>
  <div class="pane" id="preview-pane">
    <span class="label">3D model preview: drag to orbit, scroll or pinch to zoom</span>
    <iframe id="preview" title="3D model preview"></iframe>
  </div>
  <div id="controls">
    <button id="fly" disabled>Fly to this view</button>
    <button id="track" disabled>Track subject</button>
    <button id="stop" disabled>Stop</button>
  </div>
  <div id="status">
    <div id="mode">connecting...</div>
    <div id="localization"></div>
    <div id="height"></div>
    <div id="virtual"></div>
    <div id="plan"></div>
    <div id="adjusted"></div>
    <div id="message"></div>
  </div>
</main>
<script>
"use strict";
const MESHCAT_PORT = __MESHCAT_PORT__;
document.getElementById("preview").src =
  location.protocol + "//" + location.hostname + ":" + MESHCAT_PORT + "/?tracked_camera=on";

// Camera view: fetch the next frame as soon as one has loaded (about 10 per second).
const camera = document.getElementById("camera");
function nextFrame() { camera.src = "frame.jpg?t=" + Date.now(); }
camera.onload = () => setTimeout(nextFrame, 50);
camera.onerror = () => setTimeout(nextFrame, 500);
nextFrame();

function send(action) {
  return fetch("command", {
    method: "POST",
    headers: { "Content-Type": "application/json" },
    body: JSON.stringify({ action: action, clicked_at_ms: Date.now() }),
  }).then((r) => r.json()).then((reply) => {
    if (!reply.accepted) { set("message", reply.message, "warn"); }
  }).catch((e) => set("message", "cannot reach the simulation: " + e, "bad"));
}
document.getElementById("fly").addEventListener("click", () => send("view"));
document.getElementById("track").addEventListener("click", () => send("track"));
document.getElementById("stop").addEventListener("click", () => send("stop"));

function set(id, text, cls) {
  const el = document.getElementById(id);
  el.textContent = text || "";
  el.className = cls || "";
}
function poll() {
  fetch("status.json", { cache: "no-store" }).then((r) => r.json()).then((s) => {
    document.body.dataset.mode = s.mode;
    document.body.dataset.localization = s.localization;
    for (const id of ["fly", "track", "stop"]) { document.getElementById(id).disabled = !s.ready; }
    set("mode", s.mode_text);
    set("localization", s.localization_text, s.localization === "localized" ? "" : "warn");
    set("height", s.height_text);
    set("virtual", s.virtual_text);
    set("plan", s.plan_text, s.plan_feasible ? "" : "bad");
    set("adjusted", s.adjusted_text, "warn");
    set("message", s.message, "warn");
  }).catch(() => set("mode", "simulation not running", "bad"))
    .finally(() => setTimeout(poll, 200));
}
poll();
</script>
</body>
</html>
"""


def render_page(meshcat_port: int, aspect: float) -> str:
    """The page for a Meshcat on ``meshcat_port`` and a camera of width/height ``aspect``."""
    return PAGE_TEMPLATE.replace("__MESHCAT_PORT__", str(int(meshcat_port))).replace(
        "__ASPECT__", f"{aspect:.4f}"
    )
