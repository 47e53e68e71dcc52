"""Benchmark: our Table I (each stage's run time per frame on this machine) beside the paper's, and
the response time to a new viewpoint in simulation for the `paper` and `measured` budget presets.

    python scripts/bench_runtime.py [--frames 40] [--skip-response]

The run times feed the `measured` preset (ttl_drake/budgets.py: MEASURED_RUNTIME_MS).
"""

import argparse
import os
import statistics
import time

import numpy as np


def _median_ms(fn, repeats):
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(1e3 * (time.perf_counter() - start))
    return statistics.median(samples)


def stage_runtimes(frames: int) -> dict[str, float]:
    import torch

    torch.set_num_threads(1)
    from ttl_drake import skeleton as sk
    from ttl_drake.diagrams import MakeSimDiagram
    from ttl_drake.localization.scale_math import estimate_scale, subject_position, subject_reference
    from ttl_drake.perception.detector import BlazePoseFrameDetector, landmark_box
    from ttl_drake.perception.lifter import lift_window, load_lifter
    from ttl_drake.planning.messages import ViewpointRequest
    from ttl_drake.planning.planner import PlannerConfig, commanded_state, hover_trajectory, plan_viewpoint
    from ttl_drake.planning.viewpoint import ViewpointLimits, VirtualCamera, to_world
    from ttl_drake.scenario import LoadScenario

    # Rendered frames of the default scenario (the paper's 1280x720 camera).
    s = LoadScenario()
    sim = MakeSimDiagram(s)
    context = sim.diagram.CreateDefaultContext()
    sim.SetInitialConditions(context)
    vehicle = sim.diagram.GetSubsystemByName("vehicle")
    images = []
    for k in range(frames):
        context.SetTime(0.1 * k)
        images.append(
            vehicle.GetOutputPort("color_image")
            .Eval(vehicle.GetMyContextFromRoot(context))
            .data[:, :, :3]
            .copy()
        )
    out = {}
    for mode in ("downscale", "crop"):
        detector = BlazePoseFrameDetector(mode, (s.camera.processing_width, s.camera.processing_height))
        box, region = None, None
        times = []
        for rgb in images:
            start = time.perf_counter()
            result = detector.detect(rgb, box, region)
            times.append(1e3 * (time.perf_counter() - start))
            box = landmark_box(result.landmarks) if result is not None else None
            region = result.region if result is not None else None
        out[f"detector ({mode})"] = statistics.median(times[1:])
    model = load_lifter()
    uv = np.random.default_rng(0).normal(640, 50, (model.window, 14, 2))
    out["lifter"] = _median_ms(lambda: lift_window(model, uv), 50)
    # A 15-frame window from the localization experiment's geometry.
    rng = np.random.default_rng(1)
    P_hat = sk.normalize_pose(rng.normal(0, 0.3, (14, 3)))
    p_v = 700 * P_hat[:, :2] / 5.0
    R = np.tile(np.eye(3), (15, 1, 1))
    T_w = np.column_stack([np.linspace(0, 1.2, 15), np.zeros(15), np.zeros(15)])

    def scale_window():
        T_hat = np.array([subject_reference(p_v, P_hat, 700.0, 700.0) for _ in range(15)])
        estimate_scale(R, T_hat + rng.normal(0, 0.01, T_hat.shape), T_w, np.ones(15))

    out["scale"] = _median_ms(scale_window, 50)
    out["localization"] = _median_ms(
        lambda: subject_position(1.75, R[0], subject_reference(p_v, P_hat, 700.0, 700.0), T_w[0]), 200
    )
    v = VirtualCamera(0.5, 0.2, 4.0, np.radians(50))
    out["viewpoint"] = _median_ms(
        lambda: to_world(v, np.zeros(3), 0.3, 1.0, np.radians(50), ViewpointLimits()), 200
    )
    trajectory = hover_trajectory([5.0, 0.0, 2.0], np.pi, 0.0)
    request = ViewpointRequest(np.array([-1.0, 4.0, 2.5]), -2.0, np.array([0.0, 0.0, 1.0]), 0, 0.0)
    config = PlannerConfig()
    out["planning"] = _median_ms(
        # .trajectory: the plan's PiecewisePolynomial is built on first read (MinSnapResult).
        lambda: plan_viewpoint(commanded_state(trajectory, 0.0), 0.0, request, config).trajectory,
        20,
    )
    return out


def response_time(preset: str) -> float:
    """Seconds from a scripted View command to the start of the trajectory it causes."""
    from ttl_drake.scenario import LoadScenario
    from ttl_drake.simulate import run_simulation

    command_time = 9.0
    s = LoadScenario(
        data=f"""
duration: 12.0
camera: {{width: 320, height: 180, processing_width: 304, processing_height: 176}}
perception: {{detector: !ProjectedDetector {{noise_px: 0.5}}}}
flight: !ThroughTheLens {{commands: [!View {{at: {command_time}, azimuth_deg: 40}}]}}
output: {{video: false}}
budget: {{preset: {preset}}}
"""
    )
    import tempfile

    with tempfile.TemporaryDirectory() as out:
        summary = run_simulation(s, out, progress=False)
    planning = summary["planning"] or {}
    starts = [r for r in planning.get("responses", []) if r["command_time"] >= command_time - 1e-6]
    return starts[0]["response_s"] if starts else float("nan")


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--skip-response", action="store_true")
    args = parser.parse_args()
    from ttl_drake.budgets import PAPER_RUNTIME_MS

    print(f"cores: {os.cpu_count()}")
    ours = stage_runtimes(args.frames)
    paper = {
        "detector (downscale)": PAPER_RUNTIME_MS["detector"],
        "detector (crop)": PAPER_RUNTIME_MS["detector"],
        **{k: v for k, v in PAPER_RUNTIME_MS.items() if k != "detector"},
    }
    targets = {
        "detector (downscale)": 40,
        "detector (crop)": 40,
        "lifter": 3,
        "scale": 1,
        "localization": 1,
        "planning": 3,
    }
    print("\nTable I: run time per frame [ms]")
    print(f"{'module':24s} {'ours':>9s} {'target':>8s} {'paper':>9s}")
    for name, value in ours.items():
        target = targets.get(name)
        print(f"{name:24s} {value:9.2f} {target if target else '-':>8} {paper[name]:9.2f}")
    print(
        "\nscale + localization: "
        f"{ours['scale'] + ours['localization']:.2f} ms (target <= 1 ms; paper {28.16 + 9.40:.2f} ms)"
    )
    if not args.skip_response:
        for preset in ("paper", "measured"):
            r = response_time(preset)
            target = "<= 0.100 s" if preset == "measured" else "-"
            print(
                f"response to a new viewpoint, preset {preset:8s}: {r:.3f} s  (target {target}; paper ~0.3 s)"
            )


if __name__ == "__main__":
    main()
