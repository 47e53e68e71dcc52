"""`ttl-drake fly` from the command line: flags become the vehicle spec, the dry run prints every
first command and sends none, and the exit code says how a flight ended (against the emulator)."""

from __future__ import annotations

import functools
import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mavlink_emulator import VehicleEmulator

from ttl_drake import cli
from ttl_drake.fly import EXIT_FLIGHT_ENDED_BADLY, EXIT_NO_TELEMETRY, exit_code, hardware_scenario
from ttl_drake.hardware.mavlink_protocol import mavlink
from ttl_drake.scenario import LoadScenario, ScenarioError

REPO = Path(__file__).resolve().parents[1]


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_flags_become_the_vehicle_spec():
    s = hardware_scenario(
        LoadScenario(None),
        url="tcp:127.0.0.1:5760",
        allow_arming=True,
        autopilot="px4",
        takeoff_altitude=4.0,
        geofence_radius=12.0,
        max_altitude=8.0,
        engage_on_start=False,
        video="render",
    )
    v = s.vehicle
    assert (v.url, v.allow_arming, v.autopilot, v.takeoff_altitude) == (
        "tcp:127.0.0.1:5760",
        True,
        "px4",
        4.0,
    )
    assert (v.geofence_radius, v.max_altitude, v.engage_on_start, v.video) == (12.0, 8.0, False, "render")
    # Not given: the spec's defaults (never armed without the flag).
    assert not hardware_scenario(LoadScenario(None), url="udpin:127.0.0.1:0").vehicle.allow_arming
    with pytest.raises(ScenarioError, match="takeoff_altitude"):
        hardware_scenario(
            LoadScenario(None), url="udpin:127.0.0.1:0", takeoff_altitude=30.0, max_altitude=10.0
        )


def test_dry_run_from_the_command_line_prints_the_first_commands_and_sends_none(capsys):
    port = _free_udp_port()
    emu = VehicleEmulator(port, position_ned=(0, 0, 0)).start()
    try:
        code = cli.main(["fly", "--dry-run", "--mavlink", f"udpin:127.0.0.1:{port}", "--wait", "5"])
    finally:
        emu.stop()
    out = capsys.readouterr().out
    assert code == 0, out
    for line in ("1. mode: STABILIZE -> GUIDED", "2. arm: NOT sent: allow_arming is false", "3. takeoff:",
                 "4. first target:", "MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW"):  # fmt: skip
        assert line in out, out
    assert {c for c, _ in emu.commands} == {mavlink.MAV_CMD_SET_MESSAGE_INTERVAL}
    assert not emu.targets and not emu.armed and emu.mode == "STABILIZE"


def test_dry_run_without_a_vehicle_says_so_in_one_line(capsys):
    port = _free_udp_port()
    url = f"udpin:127.0.0.1:{port}"
    assert cli.main(["fly", "--dry-run", "--mavlink", url, "--wait", "0.5"]) == EXIT_NO_TELEMETRY == 4
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"ttl-drake fly: no autopilot heard on {url} within 0.5 s: is it running and sending there? "
        "(--mavlink URL, --wait S)"
    ]


def test_exit_codes_say_how_the_flight_ended():
    assert exit_code({"connected_at_start": False}) == EXIT_NO_TELEMETRY
    assert exit_code({"connected_at_start": True, "outcome": {"ok": True}}) == 0
    assert exit_code({"connected_at_start": True, "outcome": {"ok": False}}) == EXIT_FLIGHT_ENDED_BADLY


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_flight_started_in_the_background_ends_cleanly_on_a_signal(tmp_path, sig):
    # A non-interactive shell starts background jobs with SIGINT ignored; `fly` must still end on
    # Ctrl-C (and on a service manager's SIGTERM) with its run folder written, not need a kill -9.
    port = _free_udp_port()
    emu = VehicleEmulator(port, position_ned=(0, 0, 0)).start()
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "ttl_drake.cli", "fly", str(REPO / "diagrams" / "sitl.yaml")]
    cmd += ["--mavlink", f"udpin:127.0.0.1:{port}", "--duration", "120", "--out", str(out), "--quiet"]
    ignore_sigint = functools.partial(signal.signal, signal.SIGINT, signal.SIG_IGN)
    proc = subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, preexec_fn=ignore_sigint
    )
    try:
        deadline = time.monotonic() + 90
        while not (out / "flight.tlog").exists() or (out / "flight.tlog").stat().st_size < 10_000:
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[0][-2000:]
            time.sleep(0.2)  # flying: the telemetry log grows
        proc.send_signal(sig)
        output = proc.communicate(timeout=45)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
        emu.stop()
    summary = json.loads((out / "summary.json").read_text())
    assert "interrupted_at_s" in summary, output[-2000:]
    assert (out / "signals.npz").exists()


def test_the_first_signal_asks_the_flight_to_end_and_a_second_interrupts_a_hung_step():
    import os

    from ttl_drake.fly import _interrupts_end_the_flight

    before = signal.getsignal(signal.SIGTERM)
    with _interrupts_end_the_flight() as interrupted:
        assert not interrupted.is_set()
        os.kill(os.getpid(), signal.SIGTERM)  # handled at the next bytecode: no exception here
        for _ in range(1000):
            if interrupted.is_set():
                break
            time.sleep(0.001)
        assert interrupted.is_set()
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):
                time.sleep(0.001)
    assert signal.getsignal(signal.SIGTERM) is before  # restored
