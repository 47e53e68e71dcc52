"""Running a scenario and writing its run folder (video, signal log, plots, summary, diagram)."""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from datetime import datetime
from pathlib import Path

import numpy as np
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from tqdm import tqdm

from ttl_drake import skeleton as sk
from ttl_drake.diagrams import MakeSimDiagram, SimDiagram
from ttl_drake.scenario import Scenario


def default_run_folder() -> Path:
    return Path("runs") / datetime.now().strftime("%Y%m%d-%H%M%S")


def run_simulation(
    scenario: Scenario, out: Path, *, meshcat=None, progress: bool = True, realtime: bool = False
) -> dict:
    """Builds and runs the simulated diagram; writes the run folder; returns the summary."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    video = out / "camera.mp4" if scenario.output.video else None
    sim = MakeSimDiagram(scenario, video_filename=video, meshcat=meshcat)
    write_diagram_picture(sim, out)

    simulator = Simulator(sim.diagram)
    ApplySimulatorConfig(scenario.simulator, simulator)
    if realtime:
        simulator.set_target_realtime_rate(1.0)
    context = simulator.get_mutable_context()
    sim.SetInitialConditions(context)
    simulator.Initialize()
    if meshcat is not None:
        meshcat.StartRecording()

    wall_start = time.perf_counter()
    steps = max(1, int(np.ceil(scenario.duration / 0.1)))
    with tqdm(
        total=scenario.duration,
        unit="sim s",
        disable=not progress,
        mininterval=1.0,
        bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s [{elapsed}<{remaining}]",
    ) as bar:
        for k in range(1, steps + 1):
            t = min(scenario.duration, k * 0.1)
            simulator.AdvanceTo(t)
            bar.update(t - bar.n)
    wall = time.perf_counter() - wall_start
    sim.video_writer.close()
    if meshcat is not None:
        meshcat.StopRecording()
        meshcat.PublishRecording()

    signals = collect_signals(sim, context)
    np.savez_compressed(out / "signals.npz", **signals)
    summary = summarize(sim, signals, wall)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    plot_flight(signals, out / "flight.png")
    return summary


def collect_signals(sim: SimDiagram, context) -> dict[str, np.ndarray]:
    """Every logged signal as ``<name>`` (samples x size) and ``<name>_t`` (times)."""
    signals = {}
    for name, logger in sim.loggers.items():
        log = logger.FindLog(context)
        signals[name] = log.data().T.copy()
        signals[f"{name}_t"] = log.sample_times().copy()
    w = sim.video_writer
    signals["frame_t"] = np.array(w.frame_times)
    signals["ground_truth_pixels"] = (
        np.array(w.ground_truth_pixels) if w.ground_truth_pixels else np.zeros((0, 14, 2))
    )
    signals["render_seconds"] = np.array(w.render_seconds)
    return signals


def summarize(sim: SimDiagram, s: dict[str, np.ndarray], wall_seconds: float) -> dict:
    scenario = sim.scenario
    state, setpoint = s["vehicle_state"], s["setpoint"]
    position_error = np.linalg.norm(state[:, 0:3] - setpoint[:, 0:3], axis=1)
    joints = s["joints_W"].reshape(-1, sk.NUM_JOINTS, 3)
    subject = s["subject_position_W"]
    distance = np.linalg.norm(state[:, 0:3] - subject, axis=1)
    speed = np.linalg.norm(state[:, 6:9], axis=1)
    info_w, info_h = scenario.camera.width, scenario.camera.height
    uv = s["ground_truth_pixels"]
    inside = np.all(
        (uv[..., 0] >= 0) & (uv[..., 0] < info_w) & (uv[..., 1] >= 0) & (uv[..., 1] < info_h), axis=1
    )
    render = s["render_seconds"]
    # The first render builds VTK's pipeline: report it apart from the steady per-frame cost.
    steady = render[1:] if len(render) > 1 else render
    return {
        "scenario": {
            "clip": scenario.subject.clip,
            "height_m": scenario.subject.height,
            "duration_s": scenario.duration,
        },
        "wall_time_s": round(wall_seconds, 3),
        "real_time_factor": round(scenario.duration / wall_seconds, 3) if wall_seconds > 0 else None,
        "frames": int(len(render)),
        "video_codec": sim.video_writer.codec,
        "render_ms_per_frame": {
            "median": round(1e3 * float(np.median(steady)), 2) if len(steady) else None,
            "max": round(1e3 * float(np.max(steady)), 2) if len(steady) else None,
            "first": round(1e3 * float(render[0]), 2) if len(render) else None,
        },
        "tracking_error_m": {"rms": _r(np.sqrt(np.mean(position_error**2))), "max": _r(position_error.max())},
        "camera_subject_distance_m": {
            "min": _r(distance.min()),
            "mean": _r(distance.mean()),
            "max": _r(distance.max()),
        },
        "drone_speed_max_mps": _r(speed.max()),
        "drone_altitude_min_m": _r(state[:, 2].min()),
        "subject_fully_in_frame_fraction": _r(inside.mean()) if len(inside) else None,
        "subject_height_true_m": _r(sim.scenario.subject.height),
        "subject_travel_m": _r(np.linalg.norm(subject[-1, :2] - subject[0, :2])),
        "joint_height_range_m": [_r(joints[..., 2].min()), _r(joints[..., 2].max())],
        "ground_truth_shortcuts": sim.ground_truth_shortcuts,
    }


def _r(x) -> float:
    return round(float(x), 4)


def write_diagram_picture(sim: SimDiagram, out: Path) -> None:
    """The diagram's Graphviz source, and an SVG when Graphviz's ``dot`` is installed."""
    dot = out / "diagram.dot"
    dot.write_text(sim.diagram.GetGraphvizString(max_depth=2))
    if shutil.which("dot"):
        subprocess.run(["dot", "-Tsvg", str(dot), "-o", str(out / "diagram.svg")], check=False)


def plot_flight(s: dict[str, np.ndarray], filename: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    state, setpoint, subject = s["vehicle_state"], s["setpoint"], s["subject_position_W"]
    t = s["vehicle_state_t"]
    fig, ax = plt.subplots(2, 2, figsize=(12, 8))
    a = ax[0, 0]
    a.plot(setpoint[:, 0], setpoint[:, 1], "k--", lw=1, label="commanded")
    a.plot(state[:, 0], state[:, 1], "b", label="drone")
    a.plot(subject[:, 0], subject[:, 1], "r", label="subject (true)")
    a.plot(subject[0, 0], subject[0, 1], "ro")
    a.set_aspect("equal")
    a.set(xlabel="x [m]", ylabel="y [m]", title="Top view")
    a.legend()
    a = ax[0, 1]
    a.plot(t, state[:, 2], "b", label="drone altitude")
    a.plot(t, setpoint[:, 2], "k--", lw=1, label="commanded")
    a.plot(t, np.linalg.norm(state[:, 0:3] - subject, axis=1), "g", label="camera-subject distance")
    a.set(xlabel="t [s]", ylabel="[m]", title="Altitude and distance")
    a.legend()
    a = ax[1, 0]
    err = np.linalg.norm(state[:, 0:3] - setpoint[:, 0:3], axis=1)
    a.plot(t, 100 * err, "b", label="position tracking error [cm]")
    a.plot(t, np.linalg.norm(state[:, 6:9], axis=1) * 100, "c", lw=1, label="speed [cm/s]")
    a.set(xlabel="t [s]", title="Tracking")
    a.legend()
    a = ax[1, 1]
    g, gc = s["gimbal_angles"], s["gimbal_command"]
    a.plot(s["gimbal_angles_t"], np.degrees(np.unwrap(g[:, 0])), "b", label="gimbal yaw")
    a.plot(s["gimbal_command_t"], np.degrees(np.unwrap(gc[:, 0])), "b--", lw=1, label="yaw command")
    a.plot(s["gimbal_angles_t"], np.degrees(g[:, 1]), "m", label="gimbal pitch")
    a.plot(s["gimbal_command_t"], np.degrees(gc[:, 1]), "m--", lw=1, label="pitch command")
    a.set(xlabel="t [s]", ylabel="[deg]", title="Gimbal")
    a.legend()
    fig.tight_layout()
    fig.savefig(filename, dpi=90)
    plt.close(fig)
