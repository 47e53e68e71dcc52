"""`ttl-drake fly`: the filming pipeline on a real MAVLink drone (or an autopilot's simulator).

The diagram is MakeHardwareDiagram's: the same stages as the simulation, the vehicle block swapped
for the MAVLink vehicle and a real video source (or, with ``video: render``, Drake's renderer
looking from the autopilot's telemetry: software in the loop). It runs in real time; Ctrl-C or the
end of the run leaves the vehicle in its hold mode (BRAKE / AUTO.LOITER), unless the pilot or the
autopilot took it over, which is never undone.

The run folder has the simulation's layout: ``camera.mp4`` (with the detected skeleton),
``signals.npz`` (telemetry, setpoints, targets' engagement, gimbal, localization, plans, the link's
phase), ``timeline.csv`` (mode, armed, link, control and failsafe events), ``flight.png`` and
``summary.json``, whose ``outcome`` says whether arming failed, the link was lost or the pilot took
over (then the command exits non-zero). Also ``flight.tlog`` (every MAVLink message received) and
``recording/`` (the clean frames with each one's camera pose from telemetry): ``ttl-drake localize
RUN/recording`` localizes it again offline, and ``ttl-drake localize --log RUN/flight.tlog`` does
so from the log (``summary.json``'s ``autopilot_boot_s_at_start`` is the time offset of the
recording's clock).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
from pydrake.systems.analysis import InitializeParams, Simulator

from ttl_drake.errors import EXIT_FLIGHT_ENDED_BADLY, EXIT_NO_TELEMETRY  # noqa: F401 (the fly API)
from ttl_drake.hardware.config import MavlinkVehicle
from ttl_drake.localization.localizer import refused_fixes_summary
from ttl_drake.scenario import Scenario, ScenarioError, ValidateScenario

_PHASES = ("connecting", "engaging", "engaged", "hold")


def hardware_scenario(scenario: Scenario, **overrides) -> Scenario:
    """The scenario with its vehicle made a MAVLink vehicle (command-line ``overrides`` applied)."""
    spec = scenario.vehicle if isinstance(scenario.vehicle, MavlinkVehicle) else MavlinkVehicle()
    spec = dataclasses.replace(spec, **{k: v for k, v in overrides.items() if v is not None})
    scenario = dataclasses.replace(scenario, vehicle=spec)
    ValidateScenario(scenario, where="fly")
    return scenario


def dry_run(scenario: Scenario, timeout: float) -> int:
    from ttl_drake.hardware.mavlink_vehicle import DryRun

    report = DryRun(scenario.vehicle, scenario.gimbal, timeout=timeout)
    if not report.connected:
        print(
            f"ttl-drake fly: no autopilot heard on {scenario.vehicle.url} within {timeout:g} s: is it "
            "running and sending there? (--mavlink URL, --wait S)",
            file=sys.stderr,
        )
        return EXIT_NO_TELEMETRY
    print(report.summary())
    return 0


def exit_code(summary: dict) -> int:
    """0 for a flight that ended as planned; why not otherwise (see the module docstring)."""
    if not summary.get("connected_at_start"):
        return EXIT_NO_TELEMETRY
    return 0 if summary.get("outcome", {}).get("ok") else EXIT_FLIGHT_ENDED_BADLY


def fly(
    scenario: Scenario, out: Path, *, wait: float = 10.0, progress: bool = True, link=None, ui=None
) -> dict:
    """Builds the hardware diagram, waits for telemetry, runs ``scenario.duration`` in real time,
    releases the vehicle to hold and writes the run folder (video, signals, timeline, plot,
    summary). ``ui``: a ThroughTheLensUI (``hardware=True``) instead of the scripted commands; the
    caller closes it."""
    from ttl_drake.diagrams import MakeHardwareDiagram

    if not isinstance(scenario.vehicle, MavlinkVehicle):
        raise ScenarioError("fly needs vehicle: !MavlinkVehicle (or --mavlink URL)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # The link's thread must get the GIL back within a millisecond or two, not Python's default 5 ms
    # (the stream of position targets is timed by it).
    sys.setswitchinterval(0.001)
    if link is None and not scenario.vehicle.telemetry_log:
        # Everything the vehicle sent, for the record and for `ttl-drake localize --log`.
        vehicle_spec = dataclasses.replace(scenario.vehicle, telemetry_log=str(out / "flight.tlog"))
        scenario = dataclasses.replace(scenario, vehicle=vehicle_spec)
    hw = MakeHardwareDiagram(
        scenario,
        video_filename=out / "camera.mp4",
        link=link,
        user_commands=ui,
        recording_folder=out / "recording",
    )
    vehicle = hw.mavlink_vehicle
    summary: dict = {"connected_at_start": False}
    simulator, start = None, time.monotonic()
    try:
        if not vehicle.WaitForTelemetry(wait):
            summary["error"] = f"no telemetry from {scenario.vehicle.url} within {wait} s"
            return summary
        summary["connected_at_start"] = True
        simulator = Simulator(hw.diagram)
        simulator.set_target_realtime_rate(1.0)
        simulator.Initialize()
        start = time.monotonic()
        hw.video_writer.wall_clock_origin = start  # the recording's clock: boot time - this offset
        summary["autopilot_boot_s_at_start"] = _boot_time_at(vehicle.link.snapshot(), start)
        t = 0.0
        skips = summary["clock_skips"] = {"count": 0, "seconds": 0.0, "events": []}
        try:
            with _interrupts_end_the_flight() as interrupted:
                # One target period a step: the clock is checked against the wall clock as often
                # as a target goes out, so the vehicle block sees at most a period of lag.
                period = 1.0 / scenario.vehicle.stream_rate_hz
                while t < scenario.duration and not interrupted.is_set():
                    t = min(scenario.duration, t + period)
                    simulator.AdvanceTo(t)
                    t = _keep_real_time(simulator, start, period, skips)
                    if progress and int(t / period) % int(round(1.0 / period)) == 0:
                        print("\r" + _progress_line(hw, simulator.get_context(), t), end="", flush=True)
            if interrupted.is_set():
                summary["interrupted_at_s"] = round(t, 2)
        except KeyboardInterrupt:  # a second signal while a step hung
            summary["interrupted_at_s"] = round(t, 2)
    finally:
        # The final hold first, then the record of it (the summary must say how it ended).
        summary["released_to_hold"] = bool(vehicle.ReleaseToHold())
        snap = vehicle.link.snapshot()
        if simulator is not None:
            context = simulator.get_context()
            signals = _signals(hw, context, snap, start)
            np.savez_compressed(out / "signals.npz", **signals)
            skipped = summary.get("clock_skips", {}).get("events", [])
            summary.update(_summary(hw, signals, snap, time.monotonic() - start, start, skipped))
            if ui is not None:
                from ttl_drake.simulate import planning_responses

                ui.stop_recording()  # a segment still open belongs in the summary

                # Each command's response: from the latched command (diagram time, real time here)
                # to the start of the trajectory it caused, as in the simulation's summary.
                timing = dict(
                    signals,
                    command_times=np.array(ui.command_times),
                    planning_latency=np.array(hw.budgets.planning.latency),
                )
                summary["ui"] = {
                    "commands": ui.command_log,
                    "segments": ui.segments,
                    "responses": planning_responses(timing),
                }
            _write_timeline(out / "timeline.csv", summary["timeline"])
            plot_flight(signals, scenario, out / "flight.png")
        # Software in the loop renders a subject of known stature: the recording's ground truth.
        from ttl_drake.hardware.diagram import RENDERED_VIDEO

        rendered = scenario.vehicle.video == RENDERED_VIDEO
        hw.video_writer.close(scenario.subject.height if rendered else float("nan"))
        hw.Close()
        (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
        if progress:
            print()
    return summary


def _keep_real_time(simulator, start: float, period: float, skips: dict) -> float:
    """The diagram's time is the wall clock since ``start``: when the loop has fallen behind it by
    more than a target period (a loaded machine runs it slower than real time), its clock moves
    forward to now, as a real-time system drops the work it cannot do rather than act on the
    past: the perception stages take the newest frame, the plan is evaluated now, and the vehicle
    block, which took a late target on along the plan (or braked to a hold when it was too late),
    flies the plan again (the carrot follows within its limits). Returns the diagram's time."""
    context = simulator.get_mutable_context()
    lag = (time.monotonic() - start) - context.get_time()
    if lag > period:
        context.SetTime(context.get_time() + lag)
        # Events are scheduled again from the new time (no initialization events: nothing restarts).
        simulator.Initialize(InitializeParams(suppress_initialization_events=True))
        skips["count"] += 1
        skips["seconds"] = round(skips["seconds"] + lag, 3)
        if len(skips["events"]) < 200:
            wall = round(time.monotonic() - start, 3)
            skips["events"].append(
                (wall, round(context.get_time(), 3), f"clock moved {lag:.2f} s to real time")
            )
    return context.get_time()


@contextlib.contextmanager
def _interrupts_end_the_flight():
    """Ctrl-C (SIGINT) and SIGTERM end the flight the same way: the vehicle is put in hold and the
    run folder written. Both are handled even when the program was started in the background by a
    non-interactive shell, which leaves SIGINT ignored (it then could only be killed, with no hold
    and no record); SIGTERM is what a service manager or ``kill`` sends.

    Yields a ``threading.Event`` the first signal sets: the flight loop ends at its next 0.1 s
    step. No exception is thrown into whatever code the signal interrupts (an exception between a
    lock's acquire and its ``try`` would leave the lock held, and the hold that follows would wait
    on it forever). A second signal raises ``KeyboardInterrupt``, for a step that hangs.
    """
    interrupted = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield interrupted  # signal handlers can only be set from the main thread
        return

    def interrupt(signum, frame):
        if interrupted.is_set():
            raise KeyboardInterrupt
        interrupted.set()

    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    signal.signal(signal.SIGINT, interrupt)
    signal.signal(signal.SIGTERM, interrupt)
    try:
        yield interrupted
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _boot_time_at(snap, wall: float) -> float | None:
    """The autopilot's boot time [s] at the monotonic time ``wall``, from the newest
    LOCAL_POSITION_NED (its time_boot_ms and when it arrived; the link's latency is left in): the
    clock of a telemetry log, so that diagram time t of the recording is boot time t + this."""
    received = snap.messages.get("LOCAL_POSITION_NED")
    if received is None:
        return None
    return round(received.msg.time_boot_ms / 1e3 + (wall - received.time), 4)


def _progress_line(hw, context, t: float) -> str:
    statuses = hw.abstract_loggers["link_status"].samples
    status = statuses[-1][1] if statuses else None
    loc = hw.loggers["localization"].FindLog(context).data()
    subject = ("initializing", "localized", "lost")[int(loc[4, -1])] if loc.shape[1] else "-"
    phase = f"{status.phase} ({status.mode})" if status else "-"
    return f"t = {t:5.1f} s  vehicle: {phase:24s} subject: {subject}   "


def _signals(hw, context, snap, start: float) -> dict[str, np.ndarray]:
    from ttl_drake.simulate import _abstract_signals

    signals: dict[str, np.ndarray] = {}
    for name, logger in hw.loggers.items():
        log = logger.FindLog(context)
        signals[name] = log.data().T.copy()
        signals[f"{name}_t"] = log.sample_times().copy()
    for name, logger in hw.abstract_loggers.items():
        if name != "link_status":
            signals.update(_abstract_signals(name, logger.samples))
    statuses = hw.abstract_loggers["link_status"].samples
    signals["link_t"] = np.array([t for t, _ in statuses])
    signals["link_phase"] = np.array([_PHASES.index(s.phase) for _, s in statuses], int)
    signals["link_connected"] = np.array([s.connected for _, s in statuses], bool)
    signals["link_armed"] = np.array([s.armed for _, s in statuses], bool)
    signals["link_mode"] = np.array([s.mode for _, s in statuses])
    # When each position target left (on the link's clock, seconds since the run started).
    sent = hw.mavlink_vehicle.link.stream_log()
    signals["targets_sent_t"] = sent[:, 0] - start
    signals["targets_sent"] = sent[:, 1:]  # position, velocity, acceleration (W) as sent
    return signals


def _summary(hw, signals, snap, wall: float, start: float, summary_skips=()) -> dict:
    statuses = [s for _, s in hw.abstract_loggers["link_status"].samples]
    last = statuses[-1] if statuses else None
    loc = signals["localization"]
    localized = loc[:, 4] == 1 if len(loc) else np.zeros(0, bool)
    state = signals["vehicle_state"]
    sent = signals["targets_sent_t"]
    gaps = np.diff(sent) if len(sent) > 1 else np.zeros(0)
    engaged = bool(np.any(signals["link_phase"] == _PHASES.index("engaged")))
    takeovers = sorted({s.takeover for s in statuses if s.takeover} | ({snap.takeover} - {""}))
    arming_failed = next((s.arming_failed for s in statuses if s.arming_failed), "")
    outcome = {
        "engaged": engaged,
        "arming_failed": arming_failed,
        "link_lost": int(snap.counters.get("link_lost", 0)),
        "pilot_took_over": takeovers,
        "failsafes": sorted({s.failsafe_reason for s in statuses if s.failsafe_reason}),
    }
    outcome["ok"] = engaged and not arming_failed and not outcome["link_lost"] and not takeovers
    # One clock: the wall clock since the start of the run (the link's events are on it; each
    # status carries the wall time of its update, so a diagram running behind real time does not
    # shift its entries), with the diagram's own time beside it where there is one.
    timeline = [(round(t - start, 3), None, text) for t, text in snap.events]
    phase, note = None, ""
    for t, s in hw.abstract_loggers["link_status"].samples:
        wall_t = round(s.wall_time - start, 3) if math.isfinite(s.wall_time) else None
        if s.phase != phase:
            timeline.append((wall_t, round(t, 3), f"phase {s.phase}" + (f": {s.reason}" if s.reason else "")))
            phase = s.phase
        kind = next((k for k in ("behind", "late", "stalled") if k in s.loop_note), "")
        if kind != note:
            entry = s.loop_note or "loop back in step: the plan's targets again"
            timeline.append((wall_t, round(t, 3), entry))
            note = kind
    timeline += [tuple(e) for e in summary_skips]
    timeline = [e for e in timeline if e[0] is not None]
    timeline.sort(key=lambda e: e[0])
    return {
        "connected": bool(snap.connected),
        "wall_time_s": round(wall, 2),
        "outcome": outcome,
        # The link as it is at the end, after the final hold (the last status logged during the
        # run, with the vehicle's state and our control now).
        "link": {
            **dataclasses.asdict(last),
            "connected": bool(snap.connected),
            "mode": snap.mode,
            "armed": bool(snap.armed),
            "in_control": bool(snap.in_control),
            "phase": last.phase if snap.in_control else f"released ({last.phase} at the end of the run)",
        }
        if last
        else None,
        "final_mode": snap.mode,
        "link_lost_count": int(snap.counters.get("link_lost", 0)),
        "failsafe_reasons": outcome["failsafes"],
        "setpoint_interval_ms": {
            "p50": round(1e3 * float(np.percentile(gaps, 50)), 1) if len(gaps) else None,
            "p99": round(1e3 * float(np.percentile(gaps, 99)), 1) if len(gaps) else None,
            "max": round(1e3 * float(gaps.max()), 1) if len(gaps) else None,
            "targets": int(len(sent)),
        },
        "min_altitude_engaged_m": _engaged_min(signals, 2),
        "max_speed_m_s": float(np.nanmax(np.linalg.norm(state[:, 6:9], axis=1))) if len(state) else None,
        "localized_fraction": float(localized.mean()) if len(localized) else 0.0,
        "height_estimate_m": float(loc[localized][-1, 3]) if localized.any() else None,
        # Fixes that could not be a person (localizer.implausible_fix), never handed on.
        "refused_fixes": refused_fixes_summary(hw.diagram.GetSubsystemByName("subject_localizer")),
        "distance_flown_m": float(np.nansum(np.linalg.norm(np.diff(state[:, :3], axis=0), axis=1)))
        if len(state) > 1
        else 0.0,
        "timeline": timeline,
        # The autopilot's own limits we set at engagement (name -> confirmed or why not), their
        # values before, and their restoring at the end.
        "autopilot_limits": {
            "set": dict(hw.mavlink_vehicle.params_set),
            "before": dict(snap.params_original),
            "restored": dict(hw.mavlink_vehicle.params_restored),
        },
        # The loop against the wall clock: how far behind it fell, how many late updates took the
        # plan on to real time (<= 0.15 s late), how many braked to a hold for it (later), how many
        # restarted the targets after a stall (> 0.3 s without an update).
        "loop": {
            "max_lag_s": round(max((s.max_loop_lag for s in statuses), default=0.0), 3),
            "behind_updates": max((s.behind_updates for s in statuses), default=0),
            "caught_up_updates": max((s.caught_up_updates for s in statuses), default=0),
            "stalls": max((s.stalls for s in statuses), default=0),
        },
    }


def _engaged_min(signals, column: int):
    """The lowest vehicle altitude while engaged (after any takeoff)."""
    state, t = signals["vehicle_state"], signals["vehicle_state_t"]
    engagement = signals["engagement"]
    engaged = np.interp(t, signals["engagement_t"], engagement[:, 0]) > 0.5 if len(engagement) else []
    values = state[engaged, column] if np.any(engaged) else np.zeros(0)
    return float(np.nanmin(values)) if len(values) else None


def _write_timeline(filename: Path, timeline) -> None:
    lines = ["t_s,diagram_t_s,event"] + [
        f"{t},{'' if d is None else d},{json.dumps(text)}" for t, d, text in timeline
    ]
    filename.write_text("\n".join(lines) + "\n")


def plot_flight(s: dict[str, np.ndarray], scenario: Scenario, filename: Path) -> None:
    """Top view, altitude with the floor, speed with its limit, link phase, gimbal, localization."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ttl_drake.simulate import plot_subject_filter_errors, plot_subject_filter_path

    spec = scenario.vehicle
    state, setpoint, t = s["vehicle_state"], s["setpoint"], s["vehicle_state_t"]
    fig, ax = plt.subplots(3, 2, figsize=(12, 11))
    a = ax[0, 0]
    a.plot(setpoint[:, 0], setpoint[:, 1], "k--", lw=1, label="planned")
    a.plot(state[:, 0], state[:, 1], "b", label="vehicle (telemetry)")
    loc = s["localization"]
    localized = loc[:, 4] == 1 if len(loc) else np.zeros(0, bool)
    if localized.any():
        a.plot(loc[localized, 0], loc[localized, 1], "m.", ms=3, label="subject (raw fixes)")
    plot_subject_filter_path(a, s)
    if "subject_position_W" in s:
        subject = s["subject_position_W"]
        a.plot(subject[:, 0], subject[:, 1], "r", label="subject (rendered)")
        a.plot(subject[-1, 0], subject[-1, 1], "ro")
    a.set_aspect("equal", adjustable="datalim")
    a.set(xlabel="x east [m]", ylabel="y north [m]", title="Top view")
    a.legend(fontsize=8)
    a = ax[0, 1]
    a.plot(t, state[:, 2], "b", label="altitude (telemetry)")
    a.plot(t, setpoint[:, 2], "k--", lw=1, label="planned")
    a.axhline(spec.min_altitude, color="r", lw=1, label="floor")
    a.set(xlabel="t [s]", ylabel="[m]", title="Altitude")
    a.legend(fontsize=8)
    a = ax[1, 0]
    a.plot(t, np.linalg.norm(state[:, 6:9], axis=1), "b", label="speed (telemetry)")
    a.axhline(spec.max_speed, color="r", lw=1, label="max_speed")
    a.axhline(1.1 * spec.max_speed, color="r", ls=":", lw=1, label="+10 %")
    a.set(xlabel="t [s]", ylabel="[m/s]", title="Speed")
    a.legend(fontsize=8)
    a = ax[1, 1]
    a.plot(s["link_t"], s["link_phase"], "k", drawstyle="steps-post", label="phase")
    a.plot(s["link_t"], s["link_connected"] * 3.2, "g", drawstyle="steps-post", lw=1, label="link up")
    a.plot(s["link_t"], s["link_armed"] * 3.4, "r", drawstyle="steps-post", lw=1, label="armed")
    a.set_yticks(range(len(_PHASES)), _PHASES)
    a.set(xlabel="t [s]", title="Engagement")
    a.legend(fontsize=8)
    a = ax[2, 0]
    g, gc = s["gimbal_angles"], s["gimbal_command"]
    a.plot(s["gimbal_angles_t"], np.degrees(g[:, 1]), "m", label="gimbal pitch")
    a.plot(s["gimbal_command_t"], np.degrees(gc[:, 1]), "m--", lw=1, label="pitch command")
    a.plot(s["gimbal_angles_t"], np.degrees(np.unwrap(g[:, 0])), "b", label="gimbal yaw")
    a.plot(s["gimbal_command_t"], np.degrees(np.unwrap(gc[:, 0])), "b--", lw=1, label="yaw command")
    a.set(xlabel="t [s]", ylabel="[deg]", title="Gimbal")
    a.legend(fontsize=8)
    a = ax[2, 1]
    scale = s["scale"]
    a.plot(s["scale_t"], np.where(scale[:, 2] > 0.5, scale[:, 1], np.nan), "b", label="height estimate [m]")
    if "subject_position_W" in s and localized.any():
        subject, t_subject = s["subject_position_W"], s["subject_position_W_t"]
        truth = np.column_stack([np.interp(s["localization_t"], t_subject, subject[:, i]) for i in range(3)])
        error = np.linalg.norm(loc[:, 0:3] - truth, axis=1)
        a.plot(s["localization_t"][localized], error[localized], "m", lw=1, label="raw fix error [m]")
    truth = None
    if "subject_state" in s and "subject_position_W" in s:
        subject, t_subject = s["subject_position_W"], s["subject_position_W_t"]
        truth = np.column_stack([np.interp(s["subject_state_t"], t_subject, subject[:, i]) for i in range(3)])
    plot_subject_filter_errors(a, s, truth)
    a.set(xlabel="t [s]", title="Localization")
    a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(filename, dpi=80)
    plt.close(fig)
