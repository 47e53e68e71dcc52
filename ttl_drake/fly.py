"""`ttl-drake fly`: the filming pipeline on a real MAVLink drone (or the test emulator).

The diagram is MakeHardwareDiagram's: the same stages as the simulation, the vehicle block swapped
for the MAVLink vehicle and a real video source. It runs in real time; Ctrl-C or the end of the
run leaves the vehicle in its hold mode (BRAKE / AUTO.LOITER).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
from pydrake.systems.analysis import Simulator

from ttl_drake.hardware.config import MavlinkVehicle
from ttl_drake.scenario import Scenario, ScenarioError, ValidateScenario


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
    print(report.summary())
    return 0 if report.connected else 1


def fly(scenario: Scenario, out: Path, *, wait: float = 10.0, progress: bool = True, link=None) -> dict:
    """Builds the hardware diagram, waits for telemetry, runs ``scenario.duration`` in real time,
    releases the vehicle to hold and writes the run folder (video, signals, summary)."""
    from ttl_drake.diagrams import MakeHardwareDiagram

    if not isinstance(scenario.vehicle, MavlinkVehicle):
        raise ScenarioError("fly needs vehicle: !MavlinkVehicle (or --mavlink URL)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    hw = MakeHardwareDiagram(scenario, video_filename=out / "camera.mp4", link=link)
    vehicle = hw.mavlink_vehicle
    summary = {"connected": False}
    try:
        if not vehicle.WaitForTelemetry(wait):
            summary["error"] = f"no telemetry from {scenario.vehicle.url} within {wait} s"
            return summary
        simulator = Simulator(hw.diagram)
        simulator.set_target_realtime_rate(1.0)
        simulator.Initialize()
        start = time.monotonic()
        try:
            t = 0.0
            while t < scenario.duration:
                t = min(scenario.duration, t + 0.1)
                simulator.AdvanceTo(t)
                if progress and int(10 * t) % 10 == 0:
                    loc = hw.loggers["localization"].FindLog(simulator.get_context()).data()
                    status = ("initializing", "localized", "lost")[int(loc[4, -1])] if loc.shape[1] else "-"
                    print(f"\rt = {t:5.1f} s  subject: {status}   ", end="", flush=True)
        except KeyboardInterrupt:
            summary["interrupted_at_s"] = round(t, 2)
        context = simulator.get_context()
        summary.update(_summary(hw, context, time.monotonic() - start))
    finally:
        summary["released_to_hold"] = bool(vehicle.ReleaseToHold())
        hw.video_writer.close()
        hw.Close()
        (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
        if progress:
            print()
    return summary


def _summary(hw, context, wall: float) -> dict:
    signals = {}
    for name, logger in hw.loggers.items():
        log = logger.FindLog(context)
        signals[name] = log.data().T
        signals[f"{name}_t"] = log.sample_times()
    statuses = hw.abstract_loggers["link_status"].samples
    last = statuses[-1][1] if statuses else None
    loc = signals["localization"]
    localized = loc[:, 4] == 1 if len(loc) else np.zeros(0, bool)
    return {
        "connected": bool(last and last.connected),
        "wall_time_s": round(wall, 2),
        "link": dataclasses.asdict(last) if last else None,
        "link_lost_count": int(last.link_lost_count) if last else 0,
        "failsafe_reasons": sorted({s.failsafe_reason for _, s in statuses if s.failsafe_reason}),
        "localized_fraction": float(localized.mean()) if len(localized) else 0.0,
        "height_estimate_m": float(loc[localized][-1, 3]) if localized.any() else None,
        "distance_flown_m": float(
            np.sum(np.linalg.norm(np.diff(signals["vehicle_state"][:, :3], axis=0), axis=1))
        )
        if len(signals["vehicle_state"]) > 1
        else 0.0,
    }
