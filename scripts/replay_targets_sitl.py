"""Replays a stream of position targets on a real autopilot's SITL and records how it flew them.

The identification experiment behind ``ttl_drake/control/autopilot_model.py``: the targets of a
run (``signals.npz``'s ``target`` of ``ttl-drake simulate``, or ``targets_sent`` of ``ttl-drake
fly``: position, velocity, acceleration in W) are sent to ArduCopter (GUIDED) or PX4 (OFFBOARD) at
20 Hz as SET_POSITION_TARGET_LOCAL_NED, shifted so that they start where the vehicle hovers after
its takeoff, and the autopilot's own LOCAL_POSITION_NED is recorded on a second MAVLink port.
``scripts/fit_autopilot_model.py`` fits the model to the result; ``tests/fixtures/autopilot/``
keeps short excerpts of it for the tests.

Needs a SITL build (README, "Software in the loop": TTL_ARDUCOPTER or TTL_PX4) and runs it inside
a network namespace of its own when it can (``unshare -n``: loopback only)::

    python scripts/replay_targets_sitl.py RUN/signals.npz --autopilot ardupilot --out runs/replay_ap
    python scripts/replay_targets_sitl.py RUN/signals.npz --autopilot px4 --feed-forward velocity

Writes OUT/replay.npz: ``sent_t``, ``sent`` (N, 9: p, v, a in W as sent), ``measured_t``,
``measured`` (M, 6: p, v in W from the autopilot), ``params`` (what the autopilot reported).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _targets(path: Path, start: float, duration: float) -> tuple[np.ndarray, np.ndarray]:
    """(times from 0, targets (N, 9): p, v, a in W) of a simulate or fly run's signals."""
    s = np.load(path)
    if "targets_sent" in s:
        t, x = s["targets_sent_t"], s["targets_sent"]
    else:
        t, x = s["target_t"], s["target"][:, :9]
    keep = (t >= start) & (t <= start + duration)
    t, x = t[keep], x[keep]
    # One target per 20 Hz period (a 30 Hz log of a 20 Hz stream repeats some).
    grid = np.arange(t[0], t[-1], 0.05)
    index = np.minimum(np.searchsorted(t, grid, side="right") - 1, len(t) - 1)
    return grid - grid[0], x[index]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("signals", type=Path, help="signals.npz of a simulate or fly run")
    parser.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot")
    parser.add_argument("--start", type=float, default=0.0, help="first target's time in the run [s]")
    parser.add_argument("--duration", type=float, default=30.0, help="how much of the run to replay [s]")
    parser.add_argument(
        "--feed-forward",
        choices=("acceleration", "velocity"),
        default="acceleration",
        help="send p, v and a (type_mask 0), or p and v only (the acceleration ignored)",
    )
    parser.add_argument("--out", type=Path, default=Path("runs/replay"))
    args = parser.parse_args()
    if os.environ.get("TTL_REPLAY_IN_NETNS") != "1" and shutil.which("unshare") and os.geteuid() == 0:
        env = dict(os.environ, TTL_REPLAY_IN_NETNS="1")
        return subprocess.call(["unshare", "-n", sys.executable, *sys.argv], env=env)
    if os.environ.get("TTL_REPLAY_IN_NETNS") == "1":
        subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
    sys.path.insert(0, str(REPO / "tests"))
    from sitl_run import Autopilot  # the SITL harness of tests/test_sitl.py

    from ttl_drake.hardware import frames
    from ttl_drake.hardware.mavlink_protocol import mavlink, set_mode_params

    args.out.mkdir(parents=True, exist_ok=True)
    times, targets = _targets(args.signals, args.start, args.duration)
    autopilot = Autopilot(args.autopilot, args.out)
    autopilot.start()
    obs = autopilot.observer
    conn = obs.conn  # the observer's port doubles as our ground station for this experiment
    target = obs.target
    try:
        offboard = "GUIDED" if args.autopilot == "ardupilot" else "OFFBOARD"

        def command(cmd, *params):
            conn.mav.command_long_send(*target, cmd, 0, *params, *([0] * (7 - len(params))))

        def hover_at(p_ned, yaw_ned):
            conn.mav.set_position_target_local_ned_send(
                0,
                *target,
                mavlink.MAV_FRAME_LOCAL_NED,
                0b0000110111111000,
                *p_ned,
                0,
                0,
                0,
                0,
                0,
                0,
                yaw_ned,
                0,
            )

        takeoff = 3.0
        if args.autopilot == "ardupilot":
            command(mavlink.MAV_CMD_DO_SET_MODE, *set_mode_params("ardupilot", offboard))
            time.sleep(1.0)
            for _ in range(60):
                command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                if obs.wait(lambda o: o.modes and o.modes[-1][2], 2.0):
                    break
            command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, takeoff)
        else:
            p0 = obs.table()[-1, 1:4]
            for _ in range(30):  # PX4 needs a stream of setpoints before OFFBOARD
                hover_at([p0[0], p0[1], -takeoff], 0.0)
                time.sleep(0.05)
            command(mavlink.MAV_CMD_DO_SET_MODE, *set_mode_params("px4", offboard))
            for _ in range(60):
                command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                hover_at([p0[0], p0[1], -takeoff], 0.0)
                if obs.wait(lambda o: o.modes and o.modes[-1][2], 1.0):
                    break
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and -obs.table()[-1, 3] < 0.95 * takeoff:
            if args.autopilot == "px4":
                hover_at([p0[0], p0[1], -takeoff], 0.0)
            time.sleep(0.05)
        here = obs.table()[-1]
        for _ in range(60):  # settle in a hover for 3 s
            hover_at(here[1:4], 0.0)
            time.sleep(0.05)
        here = obs.table()[-1]
        # The replay: the run's targets shifted to start at the hover point (W = ENU of NED).
        origin_W = frames.ned_to_world(here[1:4]) - targets[0, 0:3]
        # Position, velocity (and acceleration); the heading left as it is (yaw and yaw rate ignored).
        mask = 0b0000110000000000 if args.feed_forward == "acceleration" else 0b0000110111000000
        sent_t, sent = [], []
        t0 = time.monotonic()
        for t, x in zip(times, targets, strict=True):
            while time.monotonic() - t0 < t:
                time.sleep(0.001)
            p = frames.world_to_ned(x[0:3] + origin_W)
            v, a = frames.world_to_ned(x[3:6]), frames.world_to_ned(x[6:9])
            if args.feed_forward == "velocity":
                a = np.zeros(3)
            conn.mav.set_position_target_local_ned_send(
                0, *target, mavlink.MAV_FRAME_LOCAL_NED, mask, *p, *v, *a, 0, 0
            )
            sent_t.append(time.monotonic())
            sent.append(np.concatenate([x[0:3] + origin_W, x[3:6], frames.ned_to_world(a)]))
        end = sent[-1]
        for _ in range(60):  # hold the last position 3 s: the stop is part of the response
            conn.mav.set_position_target_local_ned_send(
                0, *target, mavlink.MAV_FRAME_LOCAL_NED, 0b0000110111111000,
                *frames.world_to_ned(end[0:3]), 0, 0, 0, 0, 0, 0, 0, 0,
            )  # fmt: skip
            time.sleep(0.05)
        table = obs.table()
        measured_t = table[:, 0]
        measured = np.column_stack([frames.ned_to_world(table[:, 1:4]), frames.ned_to_world(table[:, 4:7])])
        np.savez_compressed(
            args.out / "replay.npz",
            sent_t=np.array(sent_t),
            sent=np.array(sent),
            measured_t=measured_t,
            measured=measured,
            autopilot=args.autopilot,
            feed_forward=args.feed_forward,
        )
        window = (measured_t >= sent_t[0]) & (measured_t <= sent_t[-1] + 3.0)
        v_sent = np.linalg.norm(np.array(sent)[:, 3:6], axis=1).max()
        v_flown = np.linalg.norm(measured[window, 3:6], axis=1).max()
        print(
            f"{args.autopilot}: targets' top speed {v_sent:.2f} m/s, flown {v_flown:.2f} m/s",
            f"-> {args.out}/replay.npz",
        )
    finally:
        autopilot.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
