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
from ttl_drake.localization.localizer import LocalizationStatus, refused_fixes_summary
from ttl_drake.localization.subject_filter import (
    STATE_ACCEPTED,
    STATE_POSITION_STD,
    STATE_REJECTED,
    STATE_STATUS,
)
from ttl_drake.safety.layer import interventions_summary
from ttl_drake.scenario import Scenario


def default_run_folder() -> Path:
    return Path("runs") / datetime.now().strftime("%Y%m%d-%H%M%S")


def run_simulation(
    scenario: Scenario,
    out: Path,
    *,
    meshcat=None,
    progress: bool = True,
    realtime: bool = False,
    user_commands=None,
) -> dict:
    """Builds and runs the simulated diagram; writes the run folder; returns the summary.

    Args:
        realtime: pace the simulation at the wall clock (Simulator target realtime rate 1).
        user_commands: a user-command source to use instead of the scenario's script (the browser
            UI, MakeSimDiagram's ``user_commands``); its ``command_times`` (simulated times of
            the commands it gave), if it has them, feed the summary's planning ``responses``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    video = out / "camera.mp4" if scenario.output.video else None
    recording = out / "recording" if scenario.output.recording else None
    sim = MakeSimDiagram(
        scenario,
        video_filename=video,
        meshcat=meshcat,
        recording_folder=recording,
        user_commands=user_commands,
    )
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
        interrupted_at = None
        try:
            for k in range(1, steps + 1):
                t = min(scenario.duration, k * 0.1)
                simulator.AdvanceTo(t)
                bar.update(t - bar.n)
        except KeyboardInterrupt:
            # Ctrl-C: the run folder is still written, up to where the simulation got.
            interrupted_at = round(context.get_time(), 2)
    wall = time.perf_counter() - wall_start
    sim.video_writer.close(subject_height=scenario.subject.height)
    if meshcat is not None:
        meshcat.StopRecording()
        meshcat.PublishRecording()

    signals = collect_signals(sim, context)
    signals["true_height"] = np.array(scenario.subject.height)
    signals["planning_latency"] = np.array(sim.budgets.planning.latency)
    if user_commands is not None and hasattr(user_commands, "command_times"):
        signals["command_times"] = np.array(user_commands.command_times)
    else:
        commands = getattr(scenario.flight, "commands", [])
        signals["command_times"] = np.array([c.at for c in commands])
    np.savez_compressed(out / "signals.npz", **signals)
    summary = summarize(sim, signals, wall)
    if interrupted_at is not None:
        summary["interrupted_at_s"] = interrupted_at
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
    for name, logger in sim.abstract_loggers.items():
        signals.update(_abstract_signals(name, logger.samples))
    w = sim.video_writer
    signals["frame_t"] = np.array(w.frame_times)
    signals["ground_truth_pixels"] = (
        np.array(w.ground_truth_pixels) if w.ground_truth_pixels else np.zeros((0, 14, 2))
    )
    signals["render_seconds"] = np.array(w.render_seconds)
    detector = sim.diagram.GetSubsystemByName("detector")
    signals["detector_seconds"] = np.array(getattr(detector, "runtime_seconds", []))
    return signals


def _abstract_signals(name: str, samples) -> dict[str, np.ndarray]:
    """Structured messages as arrays: Skeleton2d, Skeleton3d, PlanStatus, MapperState."""
    t = np.array([time for time, _ in samples])
    values = [v for _, v in samples]
    out = {f"{name}_t": t}
    if name == "joints_2d":
        out[f"{name}_uv"] = np.array([v.uv for v in values]).reshape(len(values), 14, 2)
        out[f"{name}_observed"] = np.array([v.observed for v in values]).reshape(len(values), 14)
        out[f"{name}_person_found"] = np.array([v.person_found for v in values], bool)
        out[f"{name}_capture_t"] = np.array([v.time for v in values])
    elif name == "pose_3d_normalized":
        out[name] = np.array([v.joints for v in values]).reshape(len(values), 14, 3)
        out[f"{name}_valid"] = np.array([v.valid for v in values], bool)
        out[f"{name}_capture_t"] = np.array([v.time for v in values])
    elif name == "plan_status":
        out[f"{name}_active_request"] = np.array([v.active_request_id for v in values])
        out[f"{name}_last_request"] = np.array([v.last_request_id for v in values])
        out[f"{name}_feasible"] = np.array([v.feasible for v in values], bool)
        out[f"{name}_reason"] = np.array([v.reason for v in values])
        out[f"{name}_start_time"] = np.array([v.start_time for v in values], float)
    elif name == "mapper_state":
        out[f"{name}_mode"] = np.array([v.mode for v in values])
        out[f"{name}_request_id"] = np.array([v.request.request_id for v in values])
        out[f"{name}_desired_W"] = np.array([v.request.camera_position_W for v in values]).reshape(
            len(values), 3
        )
        # Tracking: the viewpoint Eq. 9 gives at each update (requests lead it); NaN otherwise.
        nan3 = np.full(3, np.nan)
        out[f"{name}_target_W"] = np.array(
            [nan3 if v.target_W is None or v.mode != "tracking" else v.target_W for v in values]
        ).reshape(len(values), 3)
        out[f"{name}_note"] = np.array([v.note for v in values])
    return out


def _estimate_errors(estimate: np.ndarray, truth: np.ndarray) -> dict | None:
    """Error of a localization-layout log against the true pelvis, and its jitter: how much the
    estimate's step between two updates differs from the subject's true step (zero for a
    perfect estimate, whatever the subject does)."""
    localized = estimate[:, 4] == 1
    if not localized.any():
        return None
    error = np.linalg.norm(estimate[localized, 0:3] - truth[localized], axis=1)
    # The samples where the estimate changed (one per update), compared update to update.
    changed = np.flatnonzero(np.any(np.diff(estimate[:, 0:3], axis=0) != 0, axis=1) & localized[1:]) + 1
    jitter = np.linalg.norm(np.diff(estimate[changed, 0:3], axis=0) - np.diff(truth[changed], axis=0), axis=1)
    return {
        "median": _r(np.median(error)),
        "mean": _r(error.mean()),
        "max": _r(error.max()),
        "jitter_median": _r(np.median(jitter)) if len(jitter) else None,
    }


def _localization_summary(s: dict[str, np.ndarray], true_height: float) -> dict:
    loc, centre = s["localization"], s["skeleton_centre_W"]
    t = s["localization_t"]
    localized = loc[:, 4] == 1
    scale = s["scale"]
    valid_scale = scale[:, 2] > 0.5
    out = {
        "first_localized_s": _r(t[localized][0]) if localized.any() else None,
        "localized_fraction": _r(localized.mean()),
        "height_estimate_m": _r(scale[valid_scale][-1, 1]) if valid_scale.any() else None,
        "height_true_m": _r(true_height),
        "scale_windows_accepted": int(scale[-1, 4]) if len(scale) else 0,
    }
    if out["height_estimate_m"] is not None:
        out["height_error_m"] = _r(out["height_estimate_m"] - true_height)
    errors = _estimate_errors(loc, centre)
    if errors is not None:
        out["position_error_m"] = errors  # the raw per-frame fixes, ~0.35 s old when they arrive
    if "subject_state" in s:
        state = s["subject_state"]
        out["filtered"] = {
            "position_error_m": _estimate_errors(state[:, :6], centre),  # predicted to now
            "fixes_accepted": int(state[-1, STATE_ACCEPTED]),
            "fixes_rejected": int(state[-1, STATE_REJECTED]),
        }
    return out


def _perception_summary(s: dict[str, np.ndarray]) -> dict:
    found = s.get("joints_2d_person_found", np.zeros(0, bool))
    valid = s.get("pose_3d_normalized_valid", np.zeros(0, bool))
    return {
        "detector_frames": int(len(found)),
        "person_found_fraction": _r(found.mean()) if len(found) else None,
        "pose_3d_valid_fraction": _r(valid.mean()) if len(valid) else None,
    }


def _planning_summary(s: dict[str, np.ndarray]) -> dict | None:
    if "plan_status_t" not in s or not len(s["plan_status_t"]):
        return None
    last = s["plan_status_last_request"]
    feasible = s["plan_status_feasible"]
    handled = {}
    for rid, ok, reason in zip(last, feasible, s["plan_status_reason"], strict=True):
        if rid >= 0:
            handled[int(rid)] = (bool(ok), str(reason))
    modes = s["mapper_state_mode"]
    changes = [
        (float(t), str(m))
        for i, (t, m) in enumerate(zip(s["mapper_state_t"], modes, strict=True))
        if i == 0 or m != modes[i - 1]
    ]
    return {
        "requests": len(handled),
        "responses": planning_responses(s),
        "infeasible": [{"request": k, "reason": r} for k, (ok, r) in handled.items() if not ok],
        "modes": [{"t": _r(t), "mode": m} for t, m in changes],
        "tracking_request_steps_m": _tracking_request_steps(s),
    }


def _tracking_request_steps(s: dict[str, np.ndarray]) -> dict | None:
    """How far each new tracking request's camera position is from the one before it: a smooth
    shot asks for nearby viewpoints (issue 12's target: no step over 0.2 m)."""
    tracking = s["mapper_state_mode"] == "tracking"
    ids, desired = s["mapper_state_request_id"], s["mapper_state_desired_W"]
    new = np.flatnonzero(tracking[1:] & (np.diff(ids) > 0)) + 1
    if len(new) < 2:
        return None
    steps = np.linalg.norm(np.diff(desired[new], axis=0), axis=1)
    return {"requests": int(len(new)), "median": _r(np.median(steps)), "max": _r(steps.max())}


def planning_responses(s: dict[str, np.ndarray]) -> list[dict]:
    """For each user command: when it was given, and when the trajectory it caused took effect.

    A command changes the mapper's note at its update; the request it issues becomes the planner's
    active request at a planner update, and the plan takes effect ``planning latency`` later: at
    the status's own ``start_time`` where logged (the logs sample the status once a frame, later
    than the planner's poll made the plan), else at the log sample plus the latency.
    """
    out = []
    t_map, ids = s["mapper_state_t"], s["mapper_state_request_id"]
    t_plan, active = s["plan_status_t"], s["plan_status_active_request"]
    latency = float(s.get("planning_latency", 0.0))
    command_times = list(s.get("command_times", []))
    for k, command_time in enumerate(command_times):
        before = ids[t_map < command_time - 1e-9]
        previous = before[-1] if len(before) else -1
        # The first request the mapper issued at or after the command, before the next command (a
        # command the mapper ignored, e.g. with the subject lost, has no response)...
        until = command_times[k + 1] - 1e-9 if k + 1 < len(command_times) else np.inf
        later = np.nonzero((t_map >= command_time - 1e-9) & (t_map < until) & (ids > previous))[0]
        if not len(later):
            continue
        rid = ids[later[0]]
        # ...and the planner update that made it the active plan.
        effective = np.nonzero(active >= rid)[0]
        if not len(effective):
            continue
        start = float(t_plan[effective[0]]) + latency
        starts = s.get("plan_status_start_time")
        if starts is not None and np.isfinite(starts[effective[0]]):
            start = float(starts[effective[0]])
        out.append(
            {"command_time": _r(command_time), "request": int(rid), "response_s": _r(start - command_time)}
        )
    return out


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
        "video": {
            "size": list(sim.video_writer.video_size),
            "fps": sim.video_writer.fps,
        },
        # BlazePose's time per frame (the image's render not included), when it runs.
        "detector_ms_per_frame": (
            {
                "median": round(1e3 * float(np.median(s["detector_seconds"])), 2),
                "p90": round(1e3 * float(np.percentile(s["detector_seconds"], 90)), 2),
            }
            if len(s.get("detector_seconds", [])) > 0
            else None
        ),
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
        "perception": _perception_summary(s),
        "localization": {
            **_localization_summary(s, sim.scenario.subject.height),
            # Fixes that could not be a person (localizer.implausible_fix), never handed on.
            "refused_fixes": refused_fixes_summary(sim.diagram.GetSubsystemByName("subject_localizer")),
        },
        # How often the safety layer changed the plan's targets, and why (seconds per reason).
        "safety_layer": interventions_summary(
            sim.diagram.GetSubsystemByName("vehicle").GetSubsystemByName("safety_layer").interventions
        ),
        "planning": _planning_summary(s),
        "budget": {
            "preset": scenario.budget.preset,
            "stages": {
                name: {"period_ms": _r(1e3 * b.period), "latency_ms": _r(1e3 * b.latency)}
                for name, b in (
                    (n, sim.budgets.stage(n))
                    for n in ("detector", "lifter", "scale", "localization", "viewpoint", "planning")
                )
            },
        },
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


def plot_subject_filter_path(a, s: dict[str, np.ndarray]) -> None:
    """The filtered subject path in a top view (nothing without the filter's log)."""
    if "subject_state" in s and len(s["subject_state"]):
        f = s["subject_state"]
        ok = f[:, STATE_STATUS] == LocalizationStatus.LOCALIZED
        a.plot(f[ok, 0], f[ok, 1], "g-", lw=1, label="subject (filtered)")


def plot_subject_filter_errors(a, s: dict[str, np.ndarray], truth: np.ndarray | None) -> None:
    """The filter's 1-sigma, its rejected fixes and, given the true pelvis at the filter's log
    times, its error (simulation and software in the loop; a real flight has no truth)."""
    if "subject_state" not in s or not len(s["subject_state"]):
        return
    f, t_f = s["subject_state"], s["subject_state_t"]
    ok = f[:, STATE_STATUS] == LocalizationStatus.LOCALIZED
    if truth is not None:
        a.plot(t_f[ok], np.linalg.norm(f[ok, 0:3] - truth[ok], axis=1), "g", label="filtered error [m]")
    a.plot(t_f[ok], np.linalg.norm(f[ok][:, STATE_POSITION_STD], axis=1), "g:", label="filter 1-sigma [m]")
    rejected = np.flatnonzero(np.diff(f[:, STATE_REJECTED]) > 0) + 1
    a.plot(t_f[rejected], np.zeros(len(rejected)), "rv", ms=5, label="fix rejected")


def plot_flight(s: dict[str, np.ndarray], filename: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    state, setpoint, subject = s["vehicle_state"], s["setpoint"], s["subject_position_W"]
    t = s["vehicle_state_t"]
    fig, ax = plt.subplots(3, 2, figsize=(12, 12))
    a = ax[0, 0]
    a.plot(setpoint[:, 0], setpoint[:, 1], "k--", lw=1, label="commanded")
    a.plot(state[:, 0], state[:, 1], "b", label="drone")
    a.plot(subject[:, 0], subject[:, 1], "r", label="subject (true)")
    a.plot(subject[0, 0], subject[0, 1], "ro")
    loc = s["localization"]
    localized = loc[:, 4] == 1
    if localized.any():
        a.plot(loc[localized, 0], loc[localized, 1], "m.", ms=3, label="subject (raw fixes)")
    plot_subject_filter_path(a, s)
    if "mapper_state_desired_W" in s:
        d = s["mapper_state_desired_W"]
        a.plot(d[:, 0], d[:, 1], "kx", ms=5, label="requested viewpoints")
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
    a = ax[2, 0]
    t_loc = s["localization_t"]
    error = np.linalg.norm(loc[:, 0:3] - s["skeleton_centre_W"], axis=1)
    a.plot(t_loc[localized], error[localized], "m", lw=1, label="raw fix error [m]")
    plot_subject_filter_errors(a, s, s.get("skeleton_centre_W"))
    a.plot(
        s["scale_t"],
        np.where(s["scale"][:, 2] > 0.5, s["scale"][:, 1], np.nan),
        "b",
        label="height estimate [m]",
    )
    a.axhline(s["true_height"], color="b", ls="--", lw=1, label="true height")
    a.set(xlabel="t [s]", title="Localization")
    a.legend()
    a = ax[2, 1]
    if "joints_2d_t" in s and len(s["joints_2d_t"]):
        a.plot(
            s["joints_2d_t"],
            s["joints_2d_person_found"].astype(float),
            "g",
            drawstyle="steps-post",
            label="person found",
        )
        a.plot(
            s["pose_3d_normalized_t"],
            s["pose_3d_normalized_valid"].astype(float) * 0.9,
            "c",
            drawstyle="steps-post",
            label="3D pose valid",
        )
        a.plot(
            s["joints_2d_t"],
            s["joints_2d_observed"].mean(axis=1) * 0.8,
            "k",
            lw=1,
            label="joints observed (x0.8)",
        )
    a.set(xlabel="t [s]", title="Perception", ylim=(-0.05, 1.1))
    a.legend()
    fig.tight_layout()
    fig.savefig(filename, dpi=90)
    plt.close(fig)
