"""Benchmark: the through-the-lens UI's response, from a click to the start of the new trajectory.

Runs `ttl-drake simulate diagrams/ui_demo.yaml --ui` in real time (compute budget preset
`measured`, or --preset), opens the page in headless Chromium (Debian's /usr/bin/chromium, driven
by Playwright), and after the subject is localized orbits the preview and clicks "Fly to this
view" --clicks times. For each click:

* click -> latched: the browser's clock at the click to the wall time the simulation latched the
  command in its state (HTTP post + the UI's poll period),
* latched -> trajectory: simulated time from the latched command to the start of the trajectory it
  caused (the run summary's planning ``responses``: mapper and planner periods and latencies),

and their sum, printed beside the target (<= 33 ms, issue 12) and the paper's (~300 ms). Without Chromium
(or with --http) the clicks are posted by plain HTTP instead, from the moment of the post.

    python scripts/bench_ui_response.py [--clicks 8] [--preset measured] [--http]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
from ttl_drake.ui.browser import CHROMIUM, CHROMIUM_ARGS  # noqa: E402

TARGET_S, PAPER_S = 0.033, 0.300
SPACING = 2.0  # simulated seconds between clicks
# The status the script waits on is refreshed at camera frames, and the pipeline runs once per
# frame: a random pause before each click keeps the clicks from locking to one phase of the frame.
_RNG = np.random.default_rng(0)


def _random_phase() -> None:
    time.sleep(_RNG.uniform(0.0, 0.1))


def status(url: str) -> dict:
    with urllib.request.urlopen(url + "status.json", timeout=5) as reply:
        return json.loads(reply.read())


def wait_status(url: str, predicate, timeout: float) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        s = status(url)
        if predicate(s):
            return s
        time.sleep(0.05)
    raise TimeoutError(f"last status: {s}")


def post(url: str, action: str) -> None:
    body = json.dumps({"action": action, "clicked_at_ms": time.time() * 1e3}).encode()
    request = urllib.request.Request(
        url + "command", data=body, headers={"Content-Type": "application/json", "X-TTL-Request": "1"}
    )
    with urllib.request.urlopen(request, timeout=5) as reply:
        if not json.loads(reply.read())["accepted"]:
            raise RuntimeError("click refused")


def click_in_browser(url: str, clicks: int) -> None:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 412, "height": 860})
        page.goto(url)
        page.wait_for_function("document.body.dataset.mode === 'view'", timeout=90_000)
        frame = next(f for f in page.frames if "tracked_camera=on" in f.url)
        frame.wait_for_function("window.viewer && window.viewer.camera", timeout=20_000)
        box = page.locator("#preview").bounding_box()
        cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        for k in range(clicks):
            s = status(url)
            # Orbit back and forth by about 20 degrees so every click asks for a new view.
            dx = (-1) ** k * 0.055 * box["height"]
            page.mouse.move(cx, cy)
            page.mouse.down()
            page.mouse.move(cx + dx, cy)
            page.mouse.up()
            wait_status(url, lambda s2, s=s: s2["sim_time"] >= s["sim_time"] + SPACING, 30)
            _random_phase()
            page.click("#fly")
            wait_status(url, lambda s2, k=k: len(s2["commands"]) > k, 10)
        browser.close()


def click_over_http(url: str, clicks: int) -> None:
    wait_status(url, lambda s: s["ready"], 90)
    for k in range(clicks):
        s = status(url)
        wait_status(url, lambda s2, s=s: s2["sim_time"] >= s["sim_time"] + SPACING, 30)
        _random_phase()
        post(url, "view")
        wait_status(url, lambda s2, k=k: len(s2["commands"]) > k, 10)


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--clicks", type=int, default=12)
    parser.add_argument("--preset", default="measured", choices=("measured", "paper"))
    parser.add_argument("--http", action="store_true", help="post the clicks by HTTP, without a browser")
    args = parser.parse_args()
    browser = CHROMIUM.exists() and not args.http
    # Localization takes about 8 s; a click about SPACING plus a second of browser work.
    duration = 15.0 + (SPACING + 1.5) * args.clicks
    with tempfile.TemporaryDirectory() as tmp:
        scenario = Path(tmp) / "scenario.yaml"
        text = (REPO / "diagrams" / "ui_demo.yaml").read_text()
        scenario.write_text(re.sub(r"preset: \w+", f"preset: {args.preset}", text))
        out = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "ttl_drake.cli", "simulate", str(scenario), "--ui", "--port", "0"]
        cmd += ["--duration", str(duration), "--out", str(out), "--quiet"]
        log = open(Path(tmp) / "sim.log", "w+")  # noqa: SIM115
        proc = subprocess.Popen(
            cmd, cwd=REPO, env=dict(os.environ, OMP_NUM_THREADS="1"), stdout=log, stderr=log
        )
        try:
            url = None
            while url is None and proc.poll() is None:
                time.sleep(0.2)
                log.seek(0)
                found = re.search(r"Through-the-lens UI: (http://\S+)", log.read())
                url = found.group(1) if found else None
            if url is None:
                log.seek(0)
                sys.exit(f"the simulation did not start:\n{log.read()}")
            print(f"cores: {os.cpu_count()}; {url}; clicks from {'Chromium' if browser else 'HTTP posts'}")
            try:
                (click_in_browser if browser else click_over_http)(url, args.clicks)
            except OSError as e:
                log.seek(0)
                sys.exit(f"lost the simulation ({e}); its log:\n{log.read()}")
            proc.wait(timeout=duration * 3 + 60)
        finally:
            if proc.poll() is None:
                proc.kill()
            log.close()
        commands = json.loads((out / "ui_commands.json").read_text())
        summary = json.loads((out / "summary.json").read_text())
    responses = {round(r["command_time"], 4): r["response_s"] for r in summary["planning"]["responses"]}
    rows = []
    for c in commands:
        server = c["received_wall"] - c["clicked_wall"]
        latch = c["latched_wall"] - c["received_wall"]
        plan = responses.get(round(c["sim_time"], 4), float("nan"))
        rows.append((c["sim_time"], server, latch, plan, latch + plan, server + latch + plan))
    rows = np.array(rows)
    print(f"\nreal-time factor {summary['real_time_factor']}, budget preset {args.preset}")
    header = ("sim t [s]", "click->server", "server->latched", "latched->traj", "server->traj", "click->traj")
    print(" ".join(f"{h:>15s}" for h in header) + "  [ms]")
    for t, *values in rows:
        print(f"{t:15.2f} " + " ".join(f"{1e3 * v:15.1f}" for v in values))
    for label, column in (("click", 5), ("server's receipt of the click", 4)):
        values = rows[:, column]
        print(
            f"response from the {label} to the new trajectory: median {1e3 * np.nanmedian(values):.0f} ms, "
            f"mean {1e3 * np.nanmean(values):.0f} ms, max {1e3 * np.nanmax(values):.0f} ms"
            f"  (target <= {1e3 * TARGET_S:.0f} ms; paper ~{1e3 * PAPER_S:.0f} ms)"
        )
    print(
        "latched->traj is the pipeline in simulated time: the mapper's command poll (half of the UI's"
        " 10 ms poll after the latch, no wait for a camera frame) + the mapper's latency (the planner"
        " polls just after the request shows) + the planner's latency (the preset's)"
    )


if __name__ == "__main__":
    main()
