"""Debian's Chromium, headless, as the UI's test and benchmark drive it (through Playwright with
``executable_path``: a test tool's own browser download does not work offline)."""

from pathlib import Path

CHROMIUM = Path("/usr/bin/chromium")
# Headless, and no background connections: this machine's closed network refuses them.
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def three_to_drake(p):
    """three.js's y-up world to Drake's z-up one (Drake's Meshcat rotates its scene root by
    +90 deg about x): Drake (x, y, z) = three (x, -z, y)."""
    import numpy as np

    return np.array([p[0], -p[2], p[1]])


def preview_camera_position(frame):
    """The three.js camera's world position in the page's 3D preview (a Playwright frame of the
    Meshcat iframe), in Drake's frame (frame o)."""
    p = frame.evaluate(
        "() => { const c = window.viewer.camera; c.updateMatrixWorld();"
        " return c.getWorldPosition(c.position.clone()).toArray(); }"
    )
    return three_to_drake(p)


def view_of(p) -> tuple[float, float, float]:
    """(azimuth deg, elevation deg, distance) of a position relative to the origin."""
    import numpy as np

    p = np.asarray(p, float)
    d = np.linalg.norm(p)
    return float(np.degrees(np.arctan2(p[1], p[0]))), float(np.degrees(np.arcsin(p[2] / d))), float(d)


def orbit_preview(page, frame, degrees: float) -> None:
    """Drags in the preview: three.js turns 360 deg per canvas height of horizontal drag, leftward
    is counter-clockwise seen from above (+azimuth)."""
    height = frame.evaluate("window.viewer.renderer.domElement.clientHeight")
    box = page.locator("#preview").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    dx = degrees / 360.0 * height
    page.mouse.move(cx, cy)
    page.mouse.down()
    for k in range(1, 6):
        page.mouse.move(cx - dx * k / 5, cy)
    page.mouse.up()
