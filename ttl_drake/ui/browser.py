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
