"""Mutation testing of the safety-critical code: would the tests notice if it were broken?

Two parts, both run before calling a safety change done (not in CI: tens of minutes on 2 cores):

1. ``mutmut`` over the pure safety code (``[tool.mutmut]`` in pyproject.toml: the limits, the
   supervisor, the frames), each mutant against the fast tests that check them by hand and
   against independent references. Prints killed / survived / no tests per module and the score
   ``killed / (killed + survived)`` beside the target (>= 90 %), then the surviving mutants; each
   one left is explained (equivalent or accepted) in ``scripts/mutation_survivors.md``, and the
   score over the non-equivalent mutants is there too.
2. Behaviour mutations: one hand-written break at a time of what the review found untested —
   pilot authority in the link's thread, link liveness, TCP, arming reasons, the gimbal manager,
   engagement sequencing of the pipeline, exit codes — each applied to a copy of the package and
   run against the tests that should catch it (real-time emulator tests included).

Usage::

    .venv/bin/python scripts/mutation_score.py                 # both
    .venv/bin/python scripts/mutation_score.py --only mutmut   # or: --only behaviours
    .venv/bin/python scripts/mutation_score.py --no-run        # report the last mutmut run
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
TARGET = 0.90
MUTMUT = [sys.executable, "-m", "mutmut"]


@dataclass(frozen=True)
class Behaviour:
    """One deliberate break: ``old`` replaced by ``new`` in ``path``; ``tests`` should fail."""

    name: str
    path: str
    old: str
    new: str
    tests: tuple[str, ...]


LINK = "ttl_drake/hardware/mavlink_link.py"
VEHICLE = "ttl_drake/hardware/mavlink_vehicle.py"
SAFETY = "ttl_drake/safety/limits.py"
T = "tests/test_mavlink.py::"
BEHAVIOURS = [
    Behaviour("a pilot's mode change does not end control", LINK,
              "            elif self._in_control:\n                during",
              "            elif False:\n                during",
              (T + "test_the_link_alone_ends_control_on_the_pilots_mode_change",
               T + "test_a_pilot_mode_change_ends_control_at_once_and_is_never_reverted")),
    Behaviour("after a takeover the old intents come back (the mode is asked again)", LINK,
              "            if self._takeover or not control:", "            if not control:",
              (T + "test_the_link_alone_ends_control_on_the_pilots_mode_change",
               T + "test_a_pilot_mode_change_ends_control_at_once_and_is_never_reverted",
               T + "test_a_pilot_mode_change_or_disarm_during_takeoff_is_not_overridden")),
    Behaviour("a disarm does not end control (re-armed)", LINK,
              "        if not armed and self._in_control and self._armed_seen",
              "        if False and not armed and self._in_control and self._armed_seen",
              (T + "test_a_pilot_mode_change_or_disarm_during_takeoff_is_not_overridden",)),
    Behaviour("an accepted arm is not remembered (re-armed after a quick disarm)", LINK,
              "                self._armed_seen, self._armed_at, self._want_armed = True, self._clock(), False",
              "                self._want_armed = False",
              (T + "test_a_pilot_mode_change_or_disarm_during_takeoff_is_not_overridden",)),
    Behaviour("pymavlink's blocking TCP auto-reconnect", LINK,
              'if self.url.startswith("tcp:"):', "if False:",
              (T + "test_tcp_link_loss_is_detected_without_blocking_the_diagram_and_reconnects",)),
    Behaviour("link loss declared after 3x the timeout", LINK,
              "            and now - self._last_message <= self._link_timeout\n",
              "            and now - self._last_message <= 3 * self._link_timeout\n",
              (T + "test_killing_the_vehicle_link_gives_a_clean_failsafe_and_reconnect_holds",
               T + "test_tcp_link_loss_is_detected_without_blocking_the_diagram_and_reconnects")),
    Behaviour("the snapshot trusts a stalled thread", LINK,
              "            connected = self._connected and now - self._last_message <= self._link_timeout",
              "            connected = self._connected",
              (T + "test_a_stalled_link_thread_reads_as_a_lost_link",)),
    Behaviour("refusal reasons after the ack are dropped", LINK,
              "_REASON_GRACE = 0.5", "_REASON_GRACE = 0.0",
              (T + "test_arming_refusal_reasons_that_follow_the_ack_are_kept",)),
    Behaviour("targets stream without control", LINK,
              "                    self._service_stream(now)\n", "                    pass\n",
              (T + "test_closed_loop_from_the_ground_to_a_waypoint",)),
    Behaviour("the gimbal manager is not taken first", LINK,
              "        self._configure_gimbal_manager(then=lambda: attempt(0))", "        attempt(0)",
              (T + "test_gimbal_v2_takes_control_of_the_gimbal_manager_first",)),
    Behaviour("a reboot is only a jump of 10 s", LINK,
              "if old - boot_ms < REBOOT_JUMP_MS and self._connected:", "if old - boot_ms < 10**12:",
              (T + "test_the_autopilot_rebooting_mid_flight_ends_control",)),
    Behaviour("long STATUSTEXT chunks are not joined", LINK,
              "        if text_id == 0:", "        if True:",
              (T + "test_a_long_statustext_in_chunks_is_reassembled",)),
    Behaviour("acks for another ground station count", LINK,
              "        if getattr(msg, \"target_system\", 0) not in (0, self._ids[0]):", "        if False:",
              (T + "test_acks_for_another_ground_station_and_in_progress_acks",)),
    Behaviour("the supervisor ignores the link's takeover", VEHICLE,
              "        if ours and snap.takeover:", "        if False:",
              (T + "test_supervisor_ends_control_on_the_links_takeover_in_every_phase",)),
    Behaviour("hold is asked over a mode that is not ours", VEHICLE,
              "            if snap.mode == offboard and not (ours and snap.takeover):", "            if True:",
              (T + "test_supervisor_holds_without_fighting_the_pilot",)),
    Behaviour("takeoff decided by the altitude reading", VEHICLE,
              "    if snap.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND or not snap.armed:\n        return True",
              "    if False:\n        return True",
              (T + "test_landed_state_decides_the_takeoff_not_the_altitude_reading",)),
    Behaviour("the first target snaps into the safe set", SAFETY,
              "        p0 = measured.copy()", "        p0, _ = project_position(measured, limits, subject)",
              (T + "test_every_target_respects_the_speed_and_acceleration_limits_and_never_jumps",)),
    Behaviour("no descent limit near the floor", SAFETY,
              "    if v[2] < -max_descent:", "    if False:",
              (T + "test_engaging_from_a_climb_starts_at_the_vehicle_and_never_descends_below_the_floor",)),
    Behaviour("the yaw rate limit read in degrees", SAFETY,
              "            max_yaw_rate=math.radians(spec.max_yaw_rate_deg),",
              "            max_yaw_rate=spec.max_yaw_rate_deg,",
              (T + "test_safety_limits_from_the_spec_by_hand",)),
    Behaviour("min_subject_distance from the spec dropped", SAFETY,
              "            min_subject_distance=spec.min_subject_distance,\n", "",
              (T + "test_safety_limits_from_the_spec_by_hand",)),
    Behaviour("a second link loss after the link came back goes unreported", VEHICLE,
              '        and not sup.reason.startswith("link lost")\n', '        and not sup.reason.startswith("link")\n',
              ("tests/test_safety_edges.py::test_a_stale_hold_becomes_a_link_loss_and_the_link_coming_back_is_said",)),
    Behaviour("an engage request made while the link is down engages when it is back", VEHICLE,
              '    if sup.phase != "connecting":\n        s = dataclasses.replace(s, engage_seen=engage_requests)',
              '    if sup.phase != "connecting" and snap.connected:\n        s = dataclasses.replace(s, engage_seen=engage_requests)',
              ("tests/test_safety_math.py::test_an_engage_request_while_the_link_is_down_does_not_engage_when_it_comes_back",)),
    Behaviour("the planner keeps its pre-takeoff seed", "ttl_drake/planning/planner.py",
              "        fresh = not engaged or since != seeded_for", "        fresh = False",
              ("tests/test_engagement.py",)),
    Behaviour("the script's clock starts at t = 0, not at engagement", "ttl_drake/planning/commands.py",
              "        clock = context.get_time() - first", "        clock = context.get_time()",
              ("tests/test_engagement.py",)),
    Behaviour("a negative Content-Length is read until the client leaves", "ttl_drake/ui/through_the_lens_ui.py",
              "        if not 0 <= length <= _MAX_BODY:", "        if length > _MAX_BODY:",
              ("tests/test_ui.py::test_malformed_requests_get_a_clear_4xx_at_once_and_change_nothing",)),
    Behaviour("a JSON body that is not an object is taken", "ttl_drake/ui/through_the_lens_ui.py",
              "            if not isinstance(body, dict):", "            if False:",
              ("tests/test_ui.py::test_malformed_requests_get_a_clear_4xx_at_once_and_change_nothing",)),
    Behaviour("several clicks in one poll: only the last is latched", "ttl_drake/ui/through_the_lens_ui.py",
              "            return self.clicks.popleft() if self.clicks else None",
              "            return self.clicks.pop() if self.clicks else None",
              ("tests/test_ui.py::test_two_clicks_within_one_poll_are_two_commands_in_order",)),
    Behaviour("a negative frame number is accepted", "ttl_drake/localization/offline.py",
              "        if not (np.isfinite(f) and f >= 0 and f == int(f)):", "        if not np.isfinite(f):",
              ("tests/test_localize_recording.py::test_a_broken_recording_names_the_file_the_row_and_the_problem",)),
    Behaviour("non-positive intrinsics are accepted", "ttl_drake/localization/offline.py",
              "    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):", "    if False:",
              ("tests/test_localize_recording.py::test_a_broken_recording_names_the_file_the_row_and_the_problem",)),
    Behaviour("no second initialization manoeuvre", "ttl_drake/planning/viewpoint_mapper.py",
              "            elif s.init_requested and t - s.init_time > self._init_retry and pose_ready and not localized:",
              "            elif False:",
              ("tests/test_viewpoint_mapper.py::test_an_unlocalized_manoeuvre_is_flown_again_back_the_other_way",)),
    Behaviour("a left/right flip of the lifted pose is believed at once", "ttl_drake/planning/viewpoint_mapper.py",
              "        if abs(step) > np.radians(100):", "        if False:",
              ("tests/test_viewpoint_mapper.py::test_a_left_right_flip_of_the_lifted_pose_is_rejected_twice_then_believed",)),
    Behaviour("a flight that ended badly exits 0", "ttl_drake/fly.py",
              '    return 0 if summary.get("outcome", {}).get("ok") else EXIT_FLIGHT_ENDED_BADLY', "    return 0",
              ("tests/test_fly_cli.py", "tests/test_hardware_diagram.py")),
]  # fmt: skip


def run_mutmut(run: bool) -> None:
    if run:
        shutil.rmtree(ROOT / "mutants", ignore_errors=True)
        subprocess.run([*MUTMUT, "run", "--max-children", str(os.cpu_count() or 2)], cwd=ROOT, check=False)
    out = subprocess.run(
        [*MUTMUT, "results", "--all", "true"], cwd=ROOT, capture_output=True, text=True
    ).stdout
    per_module: dict[str, Counter] = defaultdict(Counter)
    survivors = []
    for line in out.splitlines():
        m = re.match(r"\s*([\w.]+?)\.x[_ǁ].*?__mutmut_\d+: (.+)$", line.strip())
        if not m:
            continue
        module, status = m.group(1), m.group(2).strip()
        per_module[module][status] += 1
        if status == "survived":
            survivors.append(line.strip().split(":")[0])
    print(f"\n{'module':40s} {'killed':>7s} {'survived':>9s} {'no tests':>9s} {'other':>6s}  score (target)")
    for module, c in sorted(per_module.items()):
        killed, survived = c["killed"], c["survived"]
        other = sum(c.values()) - killed - survived - c["no tests"]
        score = killed / max(killed + survived, 1)
        print(f"{module:40s} {killed:7d} {survived:9d} {c['no tests']:9d} {other:6d}  {100 * score:5.1f} % "
              f"(>= {100 * TARGET:.0f} %)")  # fmt: skip
    if survivors:
        print(f"\n{len(survivors)} surviving mutants (`mutmut show NAME` shows each):")
        for name in survivors:
            print("  " + name)


def run_behaviours() -> int:
    results = []
    for b in tqdm(BEHAVIOURS, desc="behaviour mutations", unit="mutation"):
        with tempfile.TemporaryDirectory() as tmp:
            copy = Path(tmp)
            shutil.copytree(ROOT / "ttl_drake", copy / "ttl_drake")
            shutil.copytree(ROOT / "tests", copy / "tests")
            for name in ("models", "diagrams"):
                (copy / name).symlink_to(ROOT / name)
            target = copy / b.path
            source = target.read_text()
            if source.count(b.old) != 1:
                results.append((b, "NOT APPLIED (the code changed: update the mutation)", 0.0))
                continue
            target.write_text(source.replace(b.old, b.new))
            env = dict(os.environ, PYTHONPATH=str(copy))
            start = time.monotonic()
            proc = subprocess.run(
                [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *b.tests],
                cwd=copy, env=env, capture_output=True, text=True, timeout=900,
            )  # fmt: skip
            status = "killed" if proc.returncode == 1 else ("SURVIVED" if proc.returncode == 0 else "error")
            results.append((b, status, time.monotonic() - start))
    print(f"\n{'behaviour mutation':70s} {'result':10s} time")
    for b, status, seconds in results:
        print(f"{b.name:70s} {status:10s} {seconds:5.1f} s")
    killed = sum(status == "killed" for _, status, _ in results)
    print(f"\nbehaviour mutations killed: {killed} / {len(results)} (target: all)")
    return 0 if killed == len(results) else 1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=("mutmut", "behaviours"))
    parser.add_argument("--no-run", action="store_true", help="report the last mutmut run, do not run it")
    args = parser.parse_args()
    code = 0
    if args.only in (None, "behaviours"):
        code = run_behaviours()
    if args.only in (None, "mutmut"):
        run_mutmut(not args.no_run)
    return code


if __name__ == "__main__":
    sys.exit(main())
