"""ThroughTheLensUI without a browser: its conversions, and the system with fixed inputs and HTTP clicks."""

import json
import urllib.error
import urllib.request

import cv2
import numpy as np
import pytest
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from pydrake.systems.sensors import ImageRgba8U

from ttl_drake import skeleton as sk
from ttl_drake.geometry import rotation_z
from ttl_drake.localization.camera_pose_history import PoseHistory
from ttl_drake.localization.localizer import LOC_SIZE, SCALE_SIZE, LocalizationStatus
from ttl_drake.localization.scale_math import normalized_stature
from ttl_drake.motion.clips import load_clip, retarget_height
from ttl_drake.perception.messages import Skeleton2d, Skeleton3d
from ttl_drake.planning.commands import HOLD, TRACK, VIEW
from ttl_drake.planning.messages import PlanStatus
from ttl_drake.planning.viewpoint import VirtualCamera
from ttl_drake.planning.viewpoint_mapper import INITIALIZING, VIEWING, MapperState
from ttl_drake.ui.through_the_lens_ui import (
    ThroughTheLensUI,
    model_joints_o,
    provisional_heading,
    segment_matrix,
    view_from_preview_camera,
)
from ttl_drake.world.gimbal import camera_rotation


def test_view_from_preview_camera_by_hand():
    # (0, 4, 3): straight along +y (azimuth 90), 3-4-5 triangle: elevation asin(3/5), distance 5.
    azimuth, elevation, distance = view_from_preview_camera([0.0, 4.0, 3.0])
    assert azimuth == pytest.approx(90.0)
    assert elevation == pytest.approx(np.degrees(np.arcsin(0.6)))
    assert distance == pytest.approx(5.0)
    # Behind the subject (-x) and below it: azimuth 180, negative elevation.
    azimuth, elevation, _ = view_from_preview_camera([-2.0, 0.0, -2.0])
    assert abs(azimuth) == pytest.approx(180.0)
    assert elevation == pytest.approx(-45.0)
    # Straight overhead is clipped to the elevations the mapper accepts.
    assert view_from_preview_camera([1e-9, 0.0, 3.0])[1] == pytest.approx(89.0)


def test_model_is_the_true_pose_in_frame_o():
    # A real pose seen by a camera 5 m away: the lifter's ideal output is the camera-frame pose,
    # normalized. The model must give back the metric pose about its pelvis, in frame o.
    joints_W = retarget_height(load_clip("walk"), 1.8).positions[10] + np.array([3.0, -1.0, 0.0])
    R_WC = camera_rotation(np.radians(200.0), np.radians(-12.0)).matrix()
    p_WC = sk.mid_hip(joints_W) - 5.0 * R_WC[:, 2]
    P_hat = sk.normalize_pose((joints_W - p_WC) @ R_WC)  # rows: R_CW (p - p_WC)
    heading = np.radians(20.0)
    model = model_joints_o(P_hat, R_WC, normalized_stature(joints_W), heading)
    expected = (joints_W - sk.mid_hip(joints_W)) @ rotation_z(-heading).T
    np.testing.assert_allclose(model, expected, atol=1e-9)
    # Before frame o exists: from the subject back toward the camera (200 deg - 180 = 20 deg).
    assert provisional_heading(R_WC) == pytest.approx(heading)


def test_segment_matrix_maps_the_unit_cylinder_onto_the_bone():
    a, b = np.array([1.0, 2.0, 0.5]), np.array([1.0, 2.6, 1.3])
    M = segment_matrix(a, b)
    ends = M @ np.array([[0, 0, -0.5, 1], [0, 0, 0.5, 1]]).T
    np.testing.assert_allclose(ends[:3].T, [a, b], atol=1e-12)


def _post(url, action):
    request = urllib.request.Request(
        url + "command",
        data=json.dumps({"action": action, "clicked_at_ms": 0}).encode(),
        headers={"Content-Type": "application/json", "X-TTL-Request": "1"},
    )
    with urllib.request.urlopen(request, timeout=5) as reply:
        return json.loads(reply.read())


def _get(url, path):
    with urllib.request.urlopen(url + path, timeout=5) as reply:
        return reply.headers["Content-Type"], reply.read()


@pytest.fixture
def ui():
    dut = ThroughTheLensUI(camera_fps=30.0, aspect=2.0, fov_y_deg=50.0, port=0)
    yield dut
    dut.close()


def _fix_inputs(dut, context, mapper: MapperState):
    X_WC = RigidTransform(camera_rotation(np.pi, -0.2), [5.0, 0.0, 2.0])
    history = PoseHistory().appended(0.0, X_WC.rotation().matrix(), X_WC.translation(), 3.0)
    dut.GetInputPort("camera_pose_history").FixValue(context, history)
    image = ImageRgba8U(64, 32)
    image.mutable_data[:] = 200
    dut.GetInputPort("color_image").FixValue(context, image)
    dut.GetInputPort("joints_2d").FixValue(context, Skeleton2d())
    dut.GetInputPort("pose_3d_normalized").FixValue(context, Skeleton3d())
    scale = np.array([1.74, 1.74, 1.0, 0.01, 2.0])
    assert len(scale) == SCALE_SIZE
    dut.GetInputPort("scale").FixValue(context, scale)
    loc = np.array([0.0, 0.0, 0.95, 1.74, LocalizationStatus.LOCALIZED, 0.0])
    assert len(loc) == LOC_SIZE
    dut.GetInputPort("localization").FixValue(context, loc)
    dut.GetInputPort("mapper_state").FixValue(context, mapper)
    dut.GetInputPort("plan_status").FixValue(
        context, PlanStatus(3, 4, False, 2, "subject distance 1.2 < 2.0 m")
    )


def test_clicks_become_latched_user_commands(ui):
    context = ui.CreateDefaultContext()
    virtual = VirtualCamera(0.0, np.radians(14.0), 4.8, np.radians(50.0))
    mapper = MapperState(mode=VIEWING, frame_heading=0.3, virtual=virtual, note="view", adjusted=("raised",))
    _fix_inputs(ui, context, mapper)
    simulator = Simulator(ui, context)
    simulator.AdvanceTo(0.05)
    assert ui.GetOutputPort("user_command").Eval(context).command_id == -1

    # No browser has reported a camera: "Fly to this view" flies to the preview's virtual camera.
    assert _post(ui.url, "view")["accepted"]
    simulator.AdvanceTo(0.1)
    command = ui.GetOutputPort("user_command").Eval(context)
    assert (command.mode, command.command_id) == (VIEW, 0)
    assert command.azimuth_deg == pytest.approx(0.0)
    assert command.elevation_deg == pytest.approx(14.0)
    assert command.distance == pytest.approx(4.8)
    assert command.time == pytest.approx(0.06, abs=0.011)  # latched at the next 10 ms poll

    assert _post(ui.url, "track")["accepted"]
    simulator.AdvanceTo(0.15)
    command = ui.GetOutputPort("user_command").Eval(context)
    assert (command.mode, command.command_id, command.azimuth_deg) == (TRACK, 1, None)
    assert _post(ui.url, "stop")["accepted"]
    simulator.AdvanceTo(0.2)
    assert ui.GetOutputPort("user_command").Eval(context).mode == HOLD
    assert ui.command_times == pytest.approx([0.06, 0.11, 0.16], abs=0.011)

    # The status the page shows, and the camera view.
    _, body = _get(ui.url, "status.json")
    status = json.loads(body)
    assert status["ready"] and status["mode"] == VIEWING and status["localization"] == "localized"
    assert status["height_text"].startswith("Estimated height: 1.74 m")
    assert status["plan_text"] == "Request 4 infeasible: subject distance 1.2 < 2.0 m"
    assert not status["plan_feasible"]
    assert status["adjusted_text"] == "Adjusted: raised"
    kind, jpeg = _get(ui.url, "frame.jpg")
    assert kind == "image/jpeg"
    frame = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert frame.shape == (32, 64, 3) and abs(int(frame.mean()) - 200) <= 2
    kind, page = _get(ui.url, "")
    assert kind.startswith("text/html") and b"Fly to this view" in page
    assert f"MESHCAT_PORT = {ui.meshcat.port()}".encode() in page


def test_clicks_before_localization_are_refused(ui):
    context = ui.CreateDefaultContext()
    _fix_inputs(ui, context, MapperState(mode=INITIALIZING, note="initialization manoeuvre"))
    simulator = Simulator(ui, context)
    simulator.AdvanceTo(0.2)
    status = json.loads(_get(ui.url, "status.json")[1])
    assert not status["ready"]
    assert status["mode_text"].startswith("Initializing: initialization manoeuvre")
    reply = _post(ui.url, "view")
    assert not reply["accepted"] and "not localized" in reply["message"]
    simulator.AdvanceTo(0.3)
    assert ui.GetOutputPort("user_command").Eval(context).command_id == -1


def _raw(ui, request: bytes) -> tuple[int, bytes, float]:
    """Sends ``request`` as it is over a socket to the UI; (status, body, seconds to answer)."""
    import socket
    import time

    host, port = ui._server.server_address[:2]
    start = time.monotonic()
    with socket.create_connection((host, port), timeout=5) as sock:
        sock.sendall(request)
        reply = b""
        while chunk := sock.recv(65536):
            reply += chunk
    head, _, body = reply.partition(b"\r\n\r\n")
    return int(head.split()[1]), body, time.monotonic() - start


def test_malformed_requests_get_a_clear_4xx_at_once_and_change_nothing(ui):
    context = ui.CreateDefaultContext()
    mapper = MapperState(mode=VIEWING, frame_heading=0.3, virtual=VirtualCamera(0.0, 0.2, 4.8, 0.9))
    _fix_inputs(ui, context, mapper)
    simulator = Simulator(ui, context)
    # Before the first published frame: the camera view says so (503), it does not hang.
    status, _, _ = _raw(ui, b"GET /frame.jpg HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
    assert status == 503
    simulator.AdvanceTo(0.05)
    post = (
        b"POST /command HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n"
        b"Content-Type: application/json\r\nX-TTL-Request: 1\r\n"
    )
    huge = b'{"action": "stop", "clicked_at_ms": 1' + b"0" * 400 + b"}"
    cases = [
        (post + b"Content-Length: -1\r\n\r\n", 400),  # used to block until the client left
        (post + b"\r\n", 411),
        (post + b"Content-Length: 100000\r\n\r\n", 413),
        (post + b"Content-Length: 9\r\n\r\n{action: ", 400),  # not JSON
        (post + b"Content-Length: 6\r\n\r\n[1, 2]", 400),  # not an object
        (post + b'Content-Length: 17\r\n\r\n{"action": "fly"}', 400),  # unknown action
        (post + b'Content-Length: 18\r\n\r\n{"action": "land"}', 400),  # no vehicle in a simulation
        (post + b"Content-Length: %d\r\n\r\n%s" % (len(huge), huge), 400),  # float() overflows
        # Without our header (a form or a "simple" cross-site request) or from a renamed host.
        (
            b"POST /command HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 18\r\nConnection: close\r\n"
            b'Content-Type: text/plain\r\n\r\n{"action": "stop"}',
            403,
        ),
        (b"GET /status.json HTTP/1.1\r\nHost: evil.example:8000\r\nConnection: close\r\n\r\n", 403),
        (
            b"POST /nowhere HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 2\r\nConnection: close\r\n\r\n{}",
            404,
        ),
        (b"GET /nowhere HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n", 404),
    ]
    for request, code in cases:
        status, body, seconds = _raw(ui, request)
        assert status == code and seconds < 1.0, (request, status, body)
    simulator.AdvanceTo(0.2)
    assert ui.GetOutputPort("user_command").Eval(context).command_id == -1  # nothing latched


def test_two_clicks_within_one_poll_are_two_commands_in_order(ui):
    context = ui.CreateDefaultContext()
    mapper = MapperState(mode=VIEWING, frame_heading=0.3, virtual=VirtualCamera(0.0, 0.2, 4.8, 0.9))
    _fix_inputs(ui, context, mapper)
    simulator = Simulator(ui, context)
    simulator.AdvanceTo(0.05)
    assert _post(ui.url, "track")["accepted"] and _post(ui.url, "stop")["accepted"]
    simulator.AdvanceTo(0.1)
    assert ui.GetOutputPort("user_command").Eval(context).command_id == 1
    log = ui.command_log
    assert [(e["mode"], e["command_id"]) for e in log] == [(TRACK, 0), (HOLD, 1)]
    assert log[1]["sim_time"] > log[0]["sim_time"]  # one poll each


def test_the_page_is_served_on_loopback_by_default(ui):
    # The socket itself, not a URL string: bound to 127.0.0.1 only.
    assert ui._server.server_address[0] == "127.0.0.1"
    assert ui.url.startswith("http://127.0.0.1:")
    with pytest.raises(urllib.error.HTTPError) as error:
        urllib.request.urlopen(
            urllib.request.Request(
                ui.url + "command",
                data=b'{"action": "fly"}',
                headers={"Content-Type": "application/json", "X-TTL-Request": "1"},
            ),
            timeout=5,
        )
    assert error.value.code == 400


def test_cli_refuses_the_ui_for_a_scripted_orbit(tmp_path, capsys):
    from ttl_drake.cli import main

    # A !ScriptedOrbit flight takes no commands: nothing for the UI to do.
    scenario = tmp_path / "orbit.yaml"
    scenario.write_text("flight: !ScriptedOrbit {radius: 4.0}\n")
    assert main(["simulate", str(scenario), "--ui", "--port", "0", "--out", str(tmp_path / "out")]) == 2
    assert not (tmp_path / "out").exists()
    err = capsys.readouterr().err
    assert "!ThroughTheLens" in err and "!ScriptedOrbit" in err


def test_planning_responses_pair_each_command_with_its_own_trajectory():
    from ttl_drake.simulate import planning_responses

    # Mapper updates every 0.1 s; the command at 1.0 s issued request 5 at 1.1 s, which the planner
    # made active at 1.3 s (+ 0.05 s latency); the command at 2.0 s was ignored (subject lost): the
    # request 6 at 3.2 s came from a third command at 3.15 s.
    t_map = np.round(np.arange(0.0, 4.0, 0.1), 3)
    ids = np.where(t_map < 1.1, 4, np.where(t_map < 3.2, 5, 6))
    t_plan = np.round(np.arange(0.0, 4.0, 0.1), 3)
    active = np.where(t_plan < 1.3, 4, np.where(t_plan < 3.4, 5, 6))
    signals = dict(
        mapper_state_t=t_map,
        mapper_state_request_id=ids,
        plan_status_t=t_plan,
        plan_status_active_request=active,
        planning_latency=np.array(0.05),
        command_times=np.array([1.0, 2.0, 3.15]),
    )
    assert planning_responses(signals) == [
        {"command_time": 1.0, "request": 5, "response_s": 0.35},
        {"command_time": 3.15, "request": 6, "response_s": 0.3},
    ]
    # With the plan's own start time logged (the planner polls faster than the log samples):
    # request 5 was planned at 1.12 s and flew from 1.17 s, request 6 from 3.21 s.
    starts = np.where(active == 5, 1.17, np.where(active == 6, 3.21, np.nan))
    assert planning_responses(dict(signals, plan_status_start_time=starts)) == [
        {"command_time": 1.0, "request": 5, "response_s": 0.17},
        {"command_time": 3.15, "request": 6, "response_s": 0.06},
    ]


def test_vehicle_status_lines_and_banners_by_hand():
    from ttl_drake.hardware.mavlink_vehicle import LinkStatus
    from ttl_drake.ui.through_the_lens_ui import vehicle_status

    flying = LinkStatus(connected=True, mode="GUIDED", armed=True, phase="engaged", telemetry_age=0.034,
                        battery_voltage=15.61, battery_remaining=64.0, gps_fix=3, gps_satellites=14,
                        landed_state=2)  # fmt: skip
    v = vehicle_status(flying, allow_arming=True)
    assert v["text"] == (
        "Vehicle: GUIDED, armed, link ok (telemetry 0.03 s old), battery 15.6 V 64 %, "
        "GPS 3D fix, 14 satellites"
    )
    assert v["banner"] == "" and not v["can_engage"] and v["can_land"] and v["engage_label"] == "Engage"
    # The pilot's mode change: a red banner with the reason; nothing to land (not ours).
    pilot = LinkStatus(connected=True, mode="LOITER", armed=True, phase="hold", landed_state=2,
                       takeover="pilot took over: mode changed to LOITER",
                       failsafe_reason="pilot took over: mode changed to LOITER")  # fmt: skip
    v = vehicle_status(pilot, allow_arming=True)
    assert v["banner"] == "The pilot has control: pilot took over: mode changed to LOITER. We send nothing."
    assert v["banner_level"] == "bad" and v["can_engage"]
    # A link loss: the failsafe banner; the link line says LOST.
    lost = LinkStatus(connected=False, phase="hold", failsafe_reason="link lost", link_lost_count=1,
                      reason="link lost; hold until RequestEngage()", armed=True)  # fmt: skip
    v = vehicle_status(lost, allow_arming=False)
    assert "link LOST" in v["text"] and v["banner"] == "Failsafe: link lost. Holding; Engage to fly again."
    assert not v["can_engage"] and not v["can_land"]
    # The operator's Stop is not a failsafe; on the ground, Engage is "Take off" only with arming.
    stopped = LinkStatus(connected=True, mode="BRAKE", armed=True, phase="hold", landed_state=2,
                         reason="operator: stop (hold); hold until RequestEngage()")  # fmt: skip
    assert vehicle_status(stopped, allow_arming=False)["banner"] == "Stopped: holding. Engage to fly again."
    ground = LinkStatus(connected=True, mode="STABILIZE", armed=False, phase="hold", landed_state=1)
    assert vehicle_status(ground, allow_arming=True)["engage_label"] == "Take off"
    assert vehicle_status(ground, allow_arming=False)["engage_label"] == "Engage"
    assert not vehicle_status(ground, allow_arming=True)["can_land"]


def test_the_operators_commands_are_checked_before_anything_changes(tmp_path):
    dut = ThroughTheLensUI(camera_fps=30.0, aspect=2.0, fov_y_deg=50.0, port=0, log_folder=tmp_path)
    try:
        context = dut.CreateDefaultContext()
        mapper = MapperState(mode=VIEWING, frame_heading=0.3, virtual=VirtualCamera(0.0, 0.2, 4.8, 0.9))
        _fix_inputs(dut, context, mapper)
        simulator = Simulator(dut, context)
        simulator.AdvanceTo(0.05)

        def post(body):
            request = urllib.request.Request(
                dut.url + "command",
                json.dumps(body).encode(),
                {"Content-Type": "application/json", "X-TTL-Request": "1"},
            )
            try:
                with urllib.request.urlopen(request, timeout=5) as reply:
                    return reply.status, json.loads(reply.read())
            except urllib.error.HTTPError as e:
                return e.code, json.loads(e.read())

        mine = {"client": "A"}
        assert post({"action": "shot", "index": 0, **mine})[0] == 400  # no shot saved yet
        assert post({"action": "shot", "index": "0", **mine})[0] == 400
        assert post({"action": "save_shot", "name": "x" * 41, **mine})[0] == 400
        assert post({"action": "record_stop", **mine})[0] == 409  # not recording
        assert post({"action": "engage", **mine})[0] == 400  # a simulation: no vehicle
        assert post({"action": "land", **mine})[0] == 400
        assert post({"action": "view", "client": 7})[0] == 400
        # A second browser may not command while A is in control, but may stop.
        assert post({"action": "view", "client": "B"})[0] == 409
        assert post({"action": "take_control", "client": "B"})[0] == 409
        assert post({"action": "stop", "client": "B"}) == (200, {"accepted": True})
        # A saves a shot (the mapper's virtual camera: the browser never reported one).
        assert post({"action": "save_shot", "name": "wide", **mine})[0] == 200
        simulator.AdvanceTo(0.1)
        status = json.loads(_get(dut.url, "status.json?client=A")[1])
        assert status["control"] == "you"
        assert status["shots"] == [
            {
                "name": "wide",
                "azimuth_deg": 0.0,
                "elevation_deg": pytest.approx(np.degrees(0.2)),
                "distance": 4.8,
            }
        ]
        assert json.loads((tmp_path / "shots.json").read_text())[0]["name"] == "wide"
        assert post({"action": "shot", "index": 1, **mine})[0] == 400
        assert post({"action": "shot", "index": 0, **mine})[0] == 200
        simulator.AdvanceTo(0.15)
        command = dut.GetOutputPort("user_command").Eval(context)
        assert command.mode == VIEW and command.distance == pytest.approx(4.8)
        # Recording: a segment of the frames between start and stop, listed with its times.
        assert post({"action": "record_start", **mine})[0] == 200
        assert post({"action": "record_start", **mine})[0] == 409
        simulator.AdvanceTo(0.5)
        assert post({"action": "record_stop", **mine})[0] == 200
        simulator.AdvanceTo(0.6)
        (segment,) = dut.segments
        assert segment["file"] == "recordings/segment_001.mp4"
        video = cv2.VideoCapture(str(tmp_path / segment["file"]))
        assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == segment["frames"]
        # Frames at 30 fps from the first after the start (t = 0.167) to the last before the stop.
        assert 9 <= segment["frames"] <= 12 and segment["end_time"] <= 0.5 + 1e-9
    finally:
        dut.close()
