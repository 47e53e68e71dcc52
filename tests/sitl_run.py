"""Real-autopilot flights for tests/test_sitl.py: ArduCopter or PX4 software in the loop.

Each flight boots the autopilot's own SITL build as a separate process (GPLv3 / BSD programs we
only run, never vendor), flies the real hardware diagram (``ttl_drake.fly.fly``: the MAVLink link,
the supervisor, the pipeline, here on Drake's rendered camera) against it, and measures what the
autopilot itself reports on a *second* MAVLink port (an observer, as a ground station would), not
what we sent. The observer also plays the pilot (a mode change from another ground station) and
the failures (SITL killed; for PX4 the link cut by pausing a UDP relay while PX4 runs on).

Run inside a network namespace with loopback up (test_sitl.py does ``unshare -n``); every socket
is on 127.0.0.1. Usage::

    python tests/sitl_run.py CASE AUTOPILOT OUT_DIR   # CASE: mission, pilot, kill, kill_twice, arming_refused

``AUTOPILOT`` is ``ardupilot`` (binary in TTL_ARDUCOPTER) or ``px4`` (build folder in TTL_PX4, with
bin/px4, etc/ and rootfs/). The report is OUT_DIR/report.json.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path

import numpy as np

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

from ttl_drake.hardware.mavlink_link import MavlinkLink  # noqa: E402
from ttl_drake.hardware.mavlink_protocol import mavlink, mode_name, set_mode_params  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SCENARIO = REPO / "diagrams" / "sitl.yaml"
# ArduCopter with a servo gimbal (tilt on SERVO9, pan on SERVO10), as on the first SITL flights.
ARDUPILOT_PARAMS = """MNT1_TYPE 1
SERVO9_FUNCTION 7
SERVO10_FUNCTION 6
MNT1_PITCH_MIN -90
MNT1_PITCH_MAX 20
MNT1_YAW_MIN -180
MNT1_YAW_MAX 180
"""
# Home facing east (+x in W), where the scenario's subject stands.
ARDUPILOT_HOME = "-35.363262,149.165237,584,90"


class Observer(threading.Thread):
    """A second ground station on another port: records the autopilot's own LOCAL_POSITION_NED,
    modes (HEARTBEAT, and CURRENT_MODE asked for at 50 Hz) and STATUSTEXT (time.monotonic), and
    acts as the pilot.

    Why CURRENT_MODE: PX4 refuses a faster HEARTBEAT and sends it at 1 Hz, so the observer saw a
    mode change up to a second late (Stops measured 0.29-0.97 s; with CURRENT_MODE 0.02-0.10 s).
    PX4 sends CURRENT_MODE when its vehicle status changes, at the rate asked. ArduPilot does not
    send it (its GCS_MAVLink has none) and honours the HEARTBEAT rate."""

    def __init__(self, url: str, timeout: float = 60.0):
        super().__init__(daemon=True)
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.conn = mavutil.mavlink_connection(
                    url, source_system=250, source_component=191, retries=0
                )
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.3)
        self._armed = False
        self.positions: list[tuple] = []  # (t, x, y, z, vx, vy, vz) NED
        self.modes: list[tuple[float, str, bool]] = []  # (t, mode, armed)
        self.texts: list[tuple[float, str]] = []
        self.landed: list[tuple[float, int]] = []
        self.autopilot = ""
        self.target = (1, 1)
        self._halt = threading.Event()
        self._lock = threading.RLock()

    def run(self) -> None:
        asked = 0.0
        while not self._halt.is_set():
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.1)
            except Exception:
                msg = None
                time.sleep(0.05)
            now = time.monotonic()
            if now - asked > 2.0 and self.autopilot:
                asked = now
                self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                for msg_id, hz in ((32, 20.0), (245, 2.0), (mavlink.MAVLINK_MSG_ID_CURRENT_MODE, 50.0)):
                    self.conn.mav.command_long_send(*self.target, 511, 0, msg_id, 1e6 / hz, 0, 0, 0, 0, 0)
            if msg is None:
                continue
            kind = msg.get_type()
            with self._lock:
                if kind == "HEARTBEAT" and msg.type != mavlink.MAV_TYPE_GCS and msg.autopilot != 8:
                    self.autopilot = "ardupilot" if msg.autopilot == 3 else "px4"
                    self.target = (msg.get_srcSystem(), msg.get_srcComponent())
                    self._armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                    self._record_mode(now, msg.custom_mode)
                elif kind == "CURRENT_MODE" and self.autopilot:
                    if (msg.get_srcSystem(), msg.get_srcComponent()) == self.target:
                        self._record_mode(now, msg.custom_mode)
                elif kind == "LOCAL_POSITION_NED":
                    self.positions.append((now, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
                elif kind == "STATUSTEXT":
                    self.texts.append((now, msg.text))
                elif kind == "EXTENDED_SYS_STATE":
                    self.landed.append((now, msg.landed_state))

    def _record_mode(self, now: float, custom_mode: int) -> None:
        mode = mode_name(self.autopilot, custom_mode)
        if not self.modes or self.modes[-1][1:] != (mode, self._armed):
            self.modes.append((now, mode, self._armed))

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=2)
        self.conn.close()

    def mode(self) -> str:
        with self._lock:
            return self.modes[-1][1] if self.modes else ""

    def pilot_set_mode(self, name: str) -> None:
        self.conn.mav.command_long_send(
            *self.target, mavlink.MAV_CMD_DO_SET_MODE, 0, *set_mode_params(self.autopilot, name), 0, 0, 0, 0
        )

    def set_param(self, name: str, value: float) -> None:
        self.conn.mav.param_set_send(*self.target, name.encode(), float(value), mavlink.MAV_PARAM_TYPE_REAL32)

    def wait(self, predicate, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if predicate(self):
                    return True
            time.sleep(0.05)
        return False

    def table(self) -> np.ndarray:
        with self._lock:
            return np.array(self.positions, float).reshape(-1, 7)


class UdpRelay(threading.Thread):
    """Forwards UDP between the autopilot (which sends to ``listen``) and our link's port; a pause
    drops everything both ways, as a link out of radio range."""

    def __init__(self, listen: int, link_port: int):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", listen))
        self.sock.settimeout(0.05)
        self.link = ("127.0.0.1", link_port)
        self.vehicle = None
        self.paused = threading.Event()
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if self.paused.is_set():
                continue
            if addr == self.link:
                if self.vehicle is not None:
                    self.sock.sendto(data, self.vehicle)
            else:
                self.vehicle = addr
                self.sock.sendto(data, self.link)

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=1)
        self.sock.close()


class Autopilot:
    """One SITL process, its observer, and the URL our link uses."""

    def __init__(self, kind: str, workdir: Path, transport: str = "tcp", params: dict | None = None):
        self.kind, self.workdir, self.transport = kind, workdir, transport
        self.params = dict(params or {})  # set at boot (ArduPilot: defaults file; PX4: PX4_PARAM_*)
        self.process: subprocess.Popen | None = None
        self.observer: Observer | None = None
        self.relay: UdpRelay | None = None
        self.log = open(workdir / f"{kind}.log", "w")  # noqa: SIM115 (kept open while it runs)

    def start(self) -> None:
        if self.kind == "ardupilot":
            self._start_ardupilot()
        else:
            self._start_px4()

    def _start_ardupilot(self) -> None:
        exe = Path(os.environ["TTL_ARDUCOPTER"])
        defaults = os.environ.get(
            "TTL_ARDUCOPTER_DEFAULTS", str(exe.parents[3] / "Tools/autotest/default_params/copter.parm")
        )
        extra = self.workdir / "gimbal.parm"
        extra.write_text(ARDUPILOT_PARAMS + "".join(f"{k} {v}\n" for k, v in self.params.items()))
        tcp = self.transport == "tcp"
        serial0 = "tcp:0" if tcp else "udpclient:127.0.0.1:14550"
        self.url = "tcp:127.0.0.1:5760" if tcp else "udpin:127.0.0.1:14550"
        # Over UDP the observer's port is UDP too: SITL's TCP ports cannot be bound again for a
        # minute after it was killed (TIME_WAIT), and kill_twice boots it again at once.
        serial1 = "tcp:2" if tcp else "udpclient:127.0.0.1:14552"
        observer_url = "tcp:127.0.0.1:5762" if tcp else "udpin:127.0.0.1:14552"
        # Boot at 10x so the EKF is using GPS in seconds, then real time for the flight.
        cmd = [
            str(exe),
            "--model",
            "+",
            "--speedup",
            "10",
            "--defaults",
            f"{defaults},{extra}",
            "-I0",
            "-w",
            "--home",
            ARDUPILOT_HOME,
            "--serial0",
            serial0,
            "--serial1",
            serial1,
        ]
        if not tcp:  # SERIAL2 would listen on TCP 5763 (nobody uses it here)
            cmd += ["--serial2", "udpclient:127.0.0.1:14553"]
        self.process = subprocess.Popen(cmd, cwd=self.workdir, stdout=self.log, stderr=subprocess.STDOUT)
        self.observer = Observer(observer_url)
        self.observer.start()
        ready = self.observer.wait(
            lambda o: len(o.positions) > 5 and any("using GPS" in t for _, t in o.texts), 90
        )
        if not ready:
            raise RuntimeError("ArduCopter SITL never reported a position (EKF using GPS)")
        time.sleep(2.0)  # 20 simulated seconds: the EKF settles
        self.observer.set_param("SIM_SPEEDUP", 1)
        time.sleep(1.0)

    def _start_px4(self) -> None:
        build = Path(os.environ["TTL_PX4"])
        rootfs = self.workdir / "rootfs"
        shutil.rmtree(rootfs, ignore_errors=True)
        rootfs.mkdir(parents=True)
        env = dict(
            os.environ, PX4_SIM_MODEL="sihsim_quadx", PX4_PARAM_MNT_MODE_IN="4", PX4_PARAM_MNT_MODE_OUT="0"
        )
        env.update({f"PX4_PARAM_{k}": str(v) for k, v in self.params.items()})
        self.process = subprocess.Popen(
            [str(build / "bin/px4"), "-d", str(build / "etc")],
            cwd=rootfs,
            env=env,
            stdout=self.log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
        )
        # PX4 sends its offboard link to 14540: through a relay we can cut, to our link on 14541.
        self.relay = UdpRelay(14540, 14541)
        self.relay.start()
        self.url = "udpin:127.0.0.1:14541"
        self.observer = Observer("udpin:127.0.0.1:14550")
        self.observer.start()
        if not self.observer.wait(lambda o: len(o.positions) > 5, 60):
            raise RuntimeError("PX4 SITL never reported a position")
        time.sleep(2.0)

    def kill(self) -> float:
        t = time.monotonic()
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(5)
        return t

    def stop(self) -> None:
        if self.observer is not None:
            self.observer.stop()
        if self.relay is not None:
            self.relay.stop()
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(5)
            except subprocess.TimeoutExpired:
                self.process.kill()
        self.log.close()


def _scenario(autopilot: Autopilot, duration: float):
    from ttl_drake.fly import hardware_scenario
    from ttl_drake.scenario import LoadScenario

    scenario = LoadScenario(SCENARIO)
    scenario.duration = duration
    scenario.flight.commands = [c for c in scenario.flight.commands if c.at < duration]
    # As `fly --allow-arming` does: no scenario file may allow arming.
    return hardware_scenario(scenario, url=autopilot.url, autopilot=autopilot.kind, allow_arming=True)


def _engaged(link: MavlinkLink, observer: Observer, takeoff: float):
    """Whether we fly the vehicle, up at the takeoff height (from the autopilot's own altitude)."""
    table = observer.table()
    up = len(table) and -table[-1, 3] >= 0.9 * takeoff
    return bool(up and link.snapshot().in_control and len(link.stream_times()))


def fly_case(case: str, kind: str, out: Path) -> dict:
    from ttl_drake.fly import exit_code, fly

    transport = "udp" if case in ("kill_udp", "kill_twice") else "tcp"
    # Arming the autopilot must refuse: ArduPilot's battery check above SITL's 12.6 V; PX4 asks
    # for a mission it does not have.
    refuse = {"ardupilot": {"BATT_ARM_VOLT": 20.0}, "px4": {"COM_ARM_MIS_REQ": 1}}[kind]
    autopilot = Autopilot(kind, out, transport, refuse if case == "arming_refused" else None)
    report: dict = {"case": case, "autopilot": kind, "transport": transport}
    try:
        autopilot.start()
        obs = autopilot.observer
        durations = {
            "mission": 45.0, "pilot": 30.0, "kill": 25.0, "kill_udp": 25.0, "kill_twice": 75.0,
            "looped_video": 40.0, "stall": 30.0,
        }  # fmt: skip
        duration = durations.get(case, 12.0)  # arming_refused: 12 s
        scenario = _scenario(autopilot, duration)
        if case == "looped_video":
            # A perception fault: a recorded clip of a person, looped, as the camera; what it shows
            # disagrees with where the drone is (a poster, a reflection, the wrong person), and at
            # each loop the "person" jumps.
            scenario.vehicle.video = str(_looped_clip(out))
            scenario.vehicle.video_loop = True
        if case == "arming_refused":
            scenario.vehicle.arming_timeout = 6.0
        # The flight's telemetry log, as `ttl-drake fly` writes it (compared with the autopilot's
        # own DataFlash log below).
        scenario.vehicle.telemetry_log = str(out / "run" / "flight.tlog")
        link = MavlinkLink.FromSpec(scenario.vehicle)
        events: dict = {}
        actor = threading.Thread(
            target=_act, args=(case, autopilot, link, scenario.vehicle, events), daemon=True
        )
        actor.start()
        summary = fly(scenario, out / "run", wait=30.0, progress=False, link=link)
        actor.join(timeout=5)
        report.update(_measure(obs, link, summary, scenario, events, out / "run"))
        report["exit_code"] = exit_code(summary)
        report["summary_outcome"] = summary.get("outcome")
        report["arming"] = (summary.get("link") or {}).get("arming")
    except Exception:
        report["error"] = traceback.format_exc()
        raise
    finally:
        autopilot.stop()
        if kind == "ardupilot" and case == "mission":
            try:
                report["logs"] = _compare_logs(out)
            except Exception:
                report["logs"] = {"error": traceback.format_exc()}
        (out / "report.json").write_text(json.dumps(report, indent=2, default=str))
    return report


def _compare_logs(out: Path) -> dict:
    """The camera poses from our telemetry log (what the link received) against those from the
    autopilot's own DataFlash log (EKF3 XKF1 + MNT, written on its side) on the boot clock: two
    records of one flight by two different writers."""
    from ttl_drake.localization.flight_log import camera_poses_at, read_dataflash, read_tlog

    bins = sorted((out / "logs").glob("*.BIN"), key=lambda f: f.stat().st_mtime)
    if not bins:
        return {"error": f"no DataFlash log in {out / 'logs'}"}
    mount = np.array([0.06, 0.0, -0.08])
    tlog, dataflash = read_tlog(out / "run" / "flight.tlog"), read_dataflash(bins[-1])
    start = max(tlog.position_t[0], dataflash.position_t[0], tlog.gimbal_t[0], dataflash.gimbal_t[0]) + 1.0
    end = min(tlog.position_t[-1], dataflash.position_t[-1], tlog.gimbal_t[-1], dataflash.gimbal_t[-1]) - 1.0
    times = np.arange(start, end, 0.1)
    a, b = camera_poses_at(tlog, times, mount), camera_poses_at(dataflash, times, mount)
    pairs = [(x, y) for x, y in zip(a, b, strict=True) if x is not None and y is not None]
    position = np.array([np.linalg.norm(x.translation() - y.translation()) for x, y in pairs])
    angle = np.array(
        [
            np.degrees(
                np.arccos(np.clip((np.trace(x.rotation().matrix().T @ y.rotation().matrix()) - 1) / 2, -1, 1))
            )
            for x, y in pairs
        ]
    )
    travel = np.ptp(np.array([x.translation() for x, _ in pairs]), axis=0) if pairs else np.zeros(3)
    return {
        "dataflash": bins[-1].name,
        "samples": len(pairs),
        "span_s": round(float(end - start), 2),
        "camera_travel_m": [round(float(v), 2) for v in travel],
        "position_m": {"median": float(np.median(position)), "p95": float(np.percentile(position, 95))},
        "attitude_deg": {"median": float(np.median(angle)), "p95": float(np.percentile(angle, 95))},
    }


def _act(case: str, autopilot: Autopilot, link: MavlinkLink, spec, events: dict) -> None:
    """The pilot and the failures, at times after engagement."""
    obs = autopilot.observer
    deadline = time.monotonic() + 60
    while not _engaged(link, obs, spec.takeoff_altitude) and time.monotonic() < deadline:
        time.sleep(0.05)
    events["engaged_at"] = time.monotonic()
    if case == "pilot":
        time.sleep(6.0)
        mode = "LOITER" if autopilot.kind == "ardupilot" else "AUTO.LOITER"
        events["pilot_command_at"] = time.monotonic()
        obs.pilot_set_mode(mode)
        obs.wait(lambda o: o.mode() == mode, 5.0)
        events["pilot_mode_seen_at"] = time.monotonic()
    elif case == "stall":
        # The whole process stopped for 2 s (as the system can stop it), link thread included.
        time.sleep(12.0)
        events["stall_at"] = time.monotonic()
        subprocess.Popen(["sh", "-c", f"kill -STOP {os.getpid()}; sleep 2; kill -CONT {os.getpid()}"])
        time.sleep(4.0)
    elif case in ("kill", "kill_udp", "kill_twice"):
        time.sleep(5.0)
        if autopilot.kind == "px4":
            autopilot.relay.paused.set()  # the link goes: PX4 runs on and decides for itself
            events["cut_at"] = time.monotonic()
            time.sleep(6.0)
            events["mode_while_cut"] = obs.mode()
            autopilot.relay.paused.clear()
            events["restored_at"] = time.monotonic()
        else:
            events["cut_at"] = autopilot.kill()
    if case == "kill_twice":
        # Lost; the autopilot boots again (the link reconnects by itself: "link back"); lost again.
        link.wait_for(lambda s: not s.connected, 5.0)
        events["first_lost_at"] = link.snapshot().lost_at
        autopilot.observer.stop()
        autopilot.start()
        events["back"] = (
            link.wait_for(lambda s: s.connected and "LOCAL_POSITION_NED" in s.messages, 60) is not None
        )
        time.sleep(3.0)
        events["cut_at"] = autopilot.kill()


def _measure(obs: Observer, link: MavlinkLink, summary: dict, scenario, events: dict, run: Path) -> dict:
    """Figures from the autopilot's own telemetry (NED -> up), and the link's timings."""
    spec = scenario.vehicle
    table = obs.table()
    t, p_ned, v_ned = table[:, 0], table[:, 1:4], table[:, 4:7]
    up = -p_ned[:, 2]
    speed = np.linalg.norm(v_ned, axis=1)
    result: dict = {"events": {k: v for k, v in events.items() if isinstance(v, str)}}
    took_off = np.nonzero(up >= 0.9 * spec.takeoff_altitude)[0]
    if len(took_off):
        after = slice(took_off[0], None)
        result["min_altitude_after_takeoff_m"] = round(float(up[after].min()), 3)
        result["max_speed_m_s"] = round(float(speed[after].max()), 3)
    result["ground_contact"] = any("hit ground" in s.lower() or "crash" in s.lower() for _, s in obs.texts)
    result["statustexts"] = [s for _, s in obs.texts][-30:]
    result["modes"] = [(round(ti - t[0], 2) if len(t) else 0, m, a) for ti, m, a in obs.modes]
    result["setpoint_interval_ms"] = summary.get("setpoint_interval_ms")
    sent = link.stream_times()
    if "pilot_mode_seen_at" in events:
        seen = [
            ti
            for ti, m, _ in obs.modes
            if ti >= events["pilot_command_at"] and m in ("LOITER", "AUTO.LOITER")
        ]
        t_mode = seen[0] if seen else events["pilot_mode_seen_at"]
        last = sent[sent <= t_mode + 5.0].max() if len(sent) else np.nan
        result["pilot_mode_to_last_target_s"] = round(float(last - t_mode), 3)
        # Mode changes after the pilot's (an arming change alone is not one: in SITL's LOITER with
        # the throttle stick low the copter descends, lands and disarms, as the pilot asked).
        pilot = obs.modes[[ti for ti, _, _ in obs.modes].index(t_mode)][1] if seen else ""
        later = [m for ti, m, _ in obs.modes if ti > t_mode]
        result["modes_after_pilot"] = [m for m in later if m != pilot]
    if "cut_at" in events:
        snap = link.snapshot()
        result["link_lost_detected_after_s"] = (
            round(float(snap.lost_at - events["cut_at"]), 3) if snap.lost_at else None
        )
        result["mode_while_cut"] = events.get("mode_while_cut")
        if "restored_at" in events:
            restored = events["restored_at"]

            # Each mode change with the landed state the autopilot reported just before it
            # (EXTENDED_SYS_STATE; 1 on the ground), as PX4 shows OFFBOARD again once landed.
            def landed_at(ti):
                before = [state for tl, state in obs.landed if tl <= ti]
                return before[-1] if before else 0

            result["modes_after_restore"] = [(m, a, landed_at(ti)) for ti, m, a in obs.modes if ti > restored]
            result["final_mode"] = obs.mode()
            # What our link asked of the vehicle once it was back (its own event log).
            result["our_requests_after_restore"] = [
                text for t, text in snap.events if t > restored and text.startswith(("asking", "takeoff"))
            ]
    if "first_lost_at" in events:
        snap = link.snapshot()
        result["link_back"] = events.get("back", False)
        result["link_lost_count"] = snap.counters.get("link_lost", 0)
        result["final_reason"] = (summary.get("link") or {}).get("reason")
        result["link_events"] = [text for _, text in snap.events if "link" in text][-10:]
    result["overshoot_m"] = _overshoot(run, obs, link)
    # What the promise is judged on, from the autopilot's own telemetry after the takeoff: the top
    # speed, the highest altitude against the ceiling; and from our side the loop's record.
    if len(took_off):
        result["max_altitude_m"] = round(float(up[took_off[0] :].max()), 3)
    result["ceiling_m"] = spec.max_altitude
    result["loop"] = summary.get("loop")
    result["autopilot_limits"] = summary.get("autopilot_limits")
    result["jump_back_m"] = _jump_back(link)
    result["takeover"] = (summary.get("link") or {}).get("takeover")
    return result


def _jump_back(link: MavlinkLink) -> float:
    """The largest step of the sent targets against their own direction of travel [m] (a new
    plan's first target behind where the stream had got to)."""
    log = link.stream_log()
    if len(log) < 3:
        return 0.0
    p, v = log[:, 1:4], log[:, 4:7]
    steps = np.diff(p, axis=0)
    speed = np.linalg.norm(v[:-1], axis=1)
    moving = speed > 0.2
    back = -(np.einsum("ij,ij->i", steps, v[:-1]) / np.maximum(speed, 1e-9))
    return round(float(back[moving].max(initial=0.0)), 3)


def _looped_clip(out: Path) -> Path:
    """A 6 s clip of a dancing person from the simulator's camera (640x360, 10 fps)."""
    from ttl_drake.scenario import LoadScenario
    from ttl_drake.simulate import run_simulation

    text = "duration: 6.0\ncamera: {width: 640, height: 360, fps: 10}\n"
    text += "output: {video_width: 640, video_height: 360, video_fps: 10}\n"
    scenario = LoadScenario(data=text)
    run_simulation(scenario, out / "clip", progress=False)
    return out / "clip" / "camera.mp4"


def _overshoot(run: Path, obs: Observer, link: MavlinkLink) -> float | None:
    """How far the vehicle went past the end of each planned move, along the move: the vehicle's
    position from the autopilot's own LOCAL_POSITION_NED (on the observer's port, turned into
    x east, y north, z up by hand), the plan from signals.npz."""
    if not (run / "signals.npz").exists():
        return None
    s = np.load(run / "signals.npz")
    sent, sent_t = link.stream_times(), s["targets_sent_t"]
    table = obs.table()
    if not len(sent) or not len(table):
        return None
    start = sent[0] - sent_t[0]  # the diagram's t = 0 on the monotonic clock
    t_obs = table[:, 0] - start
    p_obs = np.column_stack([table[:, 2], table[:, 1], -table[:, 3]])  # NED -> east, north, up
    sp, t_sp = s["setpoint"], s["setpoint_t"]
    moving = np.linalg.norm(sp[:, 3:6], axis=1) > 0.05
    worst = 0.0
    for k in np.nonzero(moving[:-1] & ~moving[1:])[0]:
        first = k
        while first > 0 and moving[first - 1]:
            first -= 1
        end_p, direction = sp[k + 1, 0:3], sp[k + 1, 0:3] - sp[first, 0:3]
        if np.linalg.norm(direction) < 0.3:
            continue
        direction /= np.linalg.norm(direction)
        later = np.nonzero(moving[k + 1 :])[0]
        until = min(t_sp[k] + 4.0, t_sp[k + 1 + later[0]] if len(later) else np.inf)  # the next move
        window = (t_obs > t_sp[first]) & (t_obs < until)
        if window.any():
            worst = max(worst, float(((p_obs[window] - end_p) @ direction).max()))
    return round(worst, 3)


if __name__ == "__main__":
    case, kind, out = sys.argv[1], sys.argv[2], Path(sys.argv[3])
    out.mkdir(parents=True, exist_ok=True)
    if os.environ.get("TTL_SITL_NETNS") == "1":
        subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
    print(json.dumps(fly_case(case, kind, out), indent=2, default=str))
