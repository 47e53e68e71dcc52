"""ViewpointMapper in isolation: init manoeuvre, view commands (Eq. 7), hold, bad navigation."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from ttl_drake import skeleton as sk
from ttl_drake.localization.camera_pose_history import PoseHistory
from ttl_drake.localization.localizer import LocalizationStatus
from ttl_drake.motion.clips import load_clip, retarget_height
from ttl_drake.perception.messages import Skeleton3d
from ttl_drake.planning.commands import UserCommand
from ttl_drake.planning.viewpoint_mapper import ViewpointMapper
from ttl_drake.world.gimbal import camera_rotation, look_angles

FOV = np.radians(50)
SUBJECT = np.array([0.0, 0.0, 0.95])
CAMERA = np.array([5.0, 0.0, 2.0])  # east of the subject, looking west


def _setup(localized=True, nav_ok=True, command=None, **mapper):
    R = camera_rotation(*look_angles(CAMERA, SUBJECT)).matrix()
    p = CAMERA if nav_ok else np.full(3, np.nan)
    history = PoseHistory().appended(0.0, R, p, 100).appended(50.0, R, p, 100)
    body = retarget_height(load_clip("walk"), 1.8).positions[0]
    pose = Skeleton3d(joints=sk.normalize_pose((body - CAMERA) @ R), valid=True, time=0.0)
    dut = ViewpointMapper(**{"period": 0.1, "fov_y": FOV, "init_start": 0.0, **mapper})
    context = dut.CreateDefaultContext()
    status = LocalizationStatus.LOCALIZED if localized else LocalizationStatus.INITIALIZING
    dut.GetInputPort("localization").FixValue(context, [*SUBJECT, 1.8, status, 0.0])
    dut.GetInputPort("pose_3d_normalized").FixValue(context, pose)
    dut.GetInputPort("camera_pose_history").FixValue(context, history)
    dut.GetInputPort("user_command").FixValue(context, command or UserCommand())
    return dut, context


def _step(dut, context, t):
    Simulator(dut, context).AdvanceTo(t)
    return dut.GetOutputPort("viewpoint_request").Eval(context), dut.GetOutputPort("mapper_state").Eval(
        context
    )


def test_initialization_manoeuvre_is_sideways_and_level():
    dut, context = _setup(localized=False)
    request, state = _step(dut, context, 0.05)
    assert state.mode == "initializing" and request.request_id == 0
    # 1.2 m of arc about a guess 5 m ahead, no elevation change.
    assert request.camera_position_W[2] == pytest.approx(CAMERA[2])
    assert np.linalg.norm(request.camera_position_W[:2] - CAMERA[:2]) == pytest.approx(1.2, rel=0.01)


def test_view_command_orbits_the_virtual_camera():
    dut, context = _setup(command=UserCommand("view", azimuth_deg=90.0, command_id=0))
    request, state = _step(dut, context, 0.25)
    assert state.mode == "view"
    assert dut.GetOutputPort("camera_follows_subject").Eval(context)[0] == 0.0
    # Frame o's x points from the subject to the camera (+x here): azimuth 90 deg is due north,
    # same distance and elevation, facing the subject (worked out by hand).
    d = CAMERA - SUBJECT
    expected = SUBJECT + np.array([0.0, np.hypot(d[0], d[1]), d[2]])
    np.testing.assert_allclose(request.camera_position_W, expected, atol=1e-6)
    assert np.cos(request.camera_yaw + np.pi / 2) == pytest.approx(1.0)  # looks south
    np.testing.assert_allclose(request.subject_position_W, SUBJECT)


def test_hold_stays_put():
    dut, context = _setup(command=UserCommand("hold", command_id=0))
    request, state = _step(dut, context, 0.25)
    assert state.mode == "hold"
    np.testing.assert_allclose(request.camera_position_W, CAMERA, atol=1e-9)


def test_nan_navigation_issues_nothing():
    dut, context = _setup(nav_ok=False, command=UserCommand("view", azimuth_deg=90.0, command_id=0))
    request, _ = _step(dut, context, 0.25)
    assert request.request_id == -1


def test_an_unlocalized_manoeuvre_is_flown_again_back_the_other_way():
    dut, context = _setup(localized=False)
    simulator = Simulator(dut, context)
    simulator.AdvanceTo(0.05)
    first = dut.GetOutputPort("viewpoint_request").Eval(context)
    simulator.AdvanceTo(4.9)  # within init_retry (5 s): no second request
    assert dut.GetOutputPort("viewpoint_request").Eval(context).request_id == first.request_id
    simulator.AdvanceTo(5.25)
    again = dut.GetOutputPort("viewpoint_request").Eval(context)
    assert again.request_id == first.request_id + 1
    # The same 1.2 m arc about the same guess, mirrored: the two targets lie on either side of the
    # camera's line of sight (here the x axis, looking west), at the same height.
    assert np.sign(again.camera_position_W[1]) == -np.sign(first.camera_position_W[1]) != 0
    assert again.camera_position_W[2] == pytest.approx(first.camera_position_W[2])
    assert np.linalg.norm(again.camera_position_W[:2] - CAMERA[:2]) == pytest.approx(1.2, rel=0.01)


def test_a_left_right_flip_of_the_lifted_pose_is_rejected_twice_then_believed():
    dut, context = _setup()
    simulator = Simulator(dut, context)
    simulator.AdvanceTo(0.15)
    heading = dut.GetOutputPort("mapper_state").Eval(context).subject_heading
    assert np.isfinite(heading)
    pose = dut.GetInputPort("pose_3d_normalized").Eval(context)

    # The lifter's typical mistake: the same points with left and right swapped. The body then
    # faces the other way: a jump of 180 deg in one frame.
    def swapped(name):
        return name.replace("left", "@").replace("right", "left").replace("@", "right")

    flipped = np.array(pose.joints)[[sk.JOINT_INDEX[swapped(n)] for n in sk.JOINT_NAMES]]
    for k, t in enumerate([1.0, 2.0]):
        dut.GetInputPort("pose_3d_normalized").FixValue(
            context, Skeleton3d(joints=flipped, valid=True, time=t)
        )
        simulator.AdvanceTo(t + 0.15)
        state = dut.GetOutputPort("mapper_state").Eval(context)
        assert state.subject_heading == pytest.approx(heading) and state.heading_outliers == k + 1
    dut.GetInputPort("pose_3d_normalized").FixValue(context, Skeleton3d(joints=flipped, valid=True, time=3.0))
    simulator.AdvanceTo(3.15)
    state = dut.GetOutputPort("mapper_state").Eval(context)
    turned = abs(np.angle(np.exp(1j * (state.subject_heading - heading))))
    assert turned > np.radians(100) and state.heading_outliers == 0


def test_a_command_while_the_subject_is_not_localized_is_refused_and_nothing_is_requested():
    dut, context = _setup()
    simulator = Simulator(dut, context)
    simulator.AdvanceTo(0.15)
    assert dut.GetOutputPort("mapper_state").Eval(context).mode == "view"
    before = dut.GetOutputPort("viewpoint_request").Eval(context).request_id  # the manoeuvre's
    dut.GetInputPort("localization").FixValue(context, [*SUBJECT, 1.8, LocalizationStatus.LOST, 0.0])
    dut.GetInputPort("user_command").FixValue(context, UserCommand("view", azimuth_deg=90.0, command_id=0))
    simulator.AdvanceTo(0.35)
    state = dut.GetOutputPort("mapper_state").Eval(context)
    assert state.note == "command ignored: the subject is not localized"
    assert dut.GetOutputPort("viewpoint_request").Eval(context).request_id == before
    # Tracking refuses as well, and hold still works (it needs no subject).
    dut.GetInputPort("user_command").FixValue(context, UserCommand("track", command_id=1))
    simulator.AdvanceTo(0.55)
    assert dut.GetOutputPort("mapper_state").Eval(context).mode == "view"
    dut.GetInputPort("user_command").FixValue(context, UserCommand("hold", command_id=2))
    simulator.AdvanceTo(0.75)
    assert dut.GetOutputPort("mapper_state").Eval(context).mode == "hold"


def test_tracking_moves_the_view_with_the_subject():
    """Eq. 8-9: the view recorded in the subject frame moves with the subject. The subject steps
    1 m north without turning (same pose): once it has stopped, the requested camera is the old
    one moved by the same 1 m (to within the replan distance), facing the same way."""
    dut, context = _setup(command=UserCommand("track", command_id=0))
    simulator = Simulator(dut, context)
    simulator.AdvanceTo(0.35)
    state = dut.GetOutputPort("mapper_state").Eval(context)
    assert state.mode == "tracking"
    # ... which tells the scale estimator that the camera now follows the subject.
    assert dut.GetOutputPort("camera_follows_subject").Eval(context)[0] == 1.0
    # The view recorded is the one last asked for (here the initialization manoeuvre's).
    first = dut.GetOutputPort("viewpoint_request").Eval(context)
    step = np.array([0.0, 1.0, 0.0])
    for k in range(1, 11):  # walks 1 m north in 1 s, then stands
        p = SUBJECT + step * k / 10
        dut.GetInputPort("localization").FixValue(
            context, [*p, 1.8, LocalizationStatus.LOCALIZED, 0.35 + 0.1 * k]
        )
        simulator.AdvanceTo(0.35 + 0.1 * k)
    simulator.AdvanceTo(8.0)
    last = dut.GetOutputPort("viewpoint_request").Eval(context)
    assert last.request_id > first.request_id
    assert np.linalg.norm(last.camera_position_W - (first.camera_position_W + step)) <= 0.15 + 1e-6
    assert np.cos(last.camera_yaw - first.camera_yaw) == pytest.approx(1.0)
    np.testing.assert_allclose(last.subject_position_W, SUBJECT + step)


@pytest.mark.parametrize("moving_goal", [True, False])
def test_tracking_requests_carry_the_viewpoints_velocity_and_lead_it(moving_goal):
    """A subject walking north at 0.5 m/s without turning: its view moves at the same velocity.
    After 3.5 s (the velocity filter's 0.8 s time constant: 1.3 % left) a request is the view
    0.6 s ahead (the lookahead) and carries (0, 0.5, 0) m/s and the time it is there, or nothing
    with moving_goal off."""
    dut, context = _setup(command=UserCommand("track", command_id=0), moving_goal=moving_goal)
    simulator = Simulator(dut, context)
    simulator.AdvanceTo(0.35)
    first = dut.GetOutputPort("viewpoint_request").Eval(context)
    velocity = np.array([0.0, 0.5, 0.0])
    for k in range(1, 41):
        t = 0.35 + 0.1 * k
        dut.GetInputPort("localization").FixValue(
            context, [*(SUBJECT + velocity * 0.1 * k), 1.8, LocalizationStatus.LOCALIZED, t]
        )
        simulator.AdvanceTo(t)
    last = dut.GetOutputPort("viewpoint_request").Eval(context)
    # About the subject's fix it used: the view's offset plus the lead (the estimated velocity
    # lags the true one by 1.3 %, the lead with it: 4 mm).
    offset = first.camera_position_W - SUBJECT
    np.testing.assert_allclose(
        last.camera_position_W - last.subject_position_W, offset + 0.6 * velocity, atol=0.01
    )
    expected = velocity if moving_goal else np.zeros(3)
    np.testing.assert_allclose(last.camera_velocity_W, expected, atol=0.02)
    # And when the viewpoint is at the request: the lookahead after issuing it.
    if moving_goal:
        assert last.position_time == pytest.approx(last.time + 0.6)
    else:
        assert np.isnan(last.position_time)


def test_tracking_requests_step_at_most_the_limit_and_then_arrive():
    """The subject's estimate jumps 1 m north at once: the requests walk there in steps of at
    most 0.25 m (1 / 0.25 = 4 requests, then none: the view is reached)."""
    dut, context = _setup(command=UserCommand("track", command_id=0), lookahead=0.0, max_request_step=0.25)
    simulator = Simulator(dut, context)
    simulator.AdvanceTo(0.35)
    first = dut.GetOutputPort("viewpoint_request").Eval(context)
    dut.GetInputPort("localization").FixValue(
        context, [*(SUBJECT + [0.0, 1.0, 0.0]), 1.8, LocalizationStatus.LOCALIZED, 0.4]
    )
    positions = [first.camera_position_W]
    for k in range(1, 31):
        simulator.AdvanceTo(0.35 + 0.1 * k)
        request = dut.GetOutputPort("viewpoint_request").Eval(context)
        if not np.array_equal(request.camera_position_W, positions[-1]):
            positions.append(request.camera_position_W)
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    assert len(steps) == 4 and np.all(steps <= 0.25 + 1e-9), steps
    np.testing.assert_allclose(positions[-1], first.camera_position_W + [0.0, 1.0, 0.0], atol=1e-9)


def _published_at(dut, context, command, until):
    """Fixes ``command`` at 1.03 s (between the 0.1 s frames) and returns the time its request first
    shows on ``viewpoint_request`` (stepping 1 ms), and that request."""
    simulator = Simulator(dut, context)
    simulator.AdvanceTo(1.03)
    before = dut.GetOutputPort("viewpoint_request").Eval(context).request_id
    dut.GetInputPort("user_command").FixValue(context, command)
    for t in np.arange(1.031, until, 0.001):
        simulator.AdvanceTo(t)
        request = dut.GetOutputPort("viewpoint_request").Eval(context)
        if request.request_id != before:
            return t, request
    return None, None


def test_a_command_between_frames_is_applied_at_once_and_published_after_the_latency():
    view = UserCommand("view", azimuth_deg=90.0, command_id=0)
    # Frame updates only: the command waits for the next frame (1.1 s).
    dut, context = _setup()
    t, _ = _published_at(dut, context, view, 1.2)
    assert t == pytest.approx(1.1, abs=1.5e-3)
    # Polled every 2 ms with a 10 ms stage latency: issued at the first poll from 1.03 s on (1.03
    # itself, a poll instant: Drake runs its events at the start of the next step), shown 10 ms
    # later (1.04), never before.
    dut, context = _setup(command_period=0.002, latency=0.01)
    t, request = _published_at(dut, context, view, 1.2)
    assert 1.04 - 1e-6 <= t <= 1.042 + 1e-6
    assert request.time == pytest.approx(1.03, abs=1e-9)
    d = CAMERA - SUBJECT  # the same Eq. 7 view as from a frame update (worked out by hand above)
    np.testing.assert_allclose(
        request.camera_position_W, SUBJECT + [0.0, np.hypot(d[0], d[1]), d[2]], atol=1e-6
    )


def test_a_request_shows_exactly_its_latency_after_it_was_issued():
    # 10.5 ms is not a whole number of 2 ms polls: issued at 1.03, the request shows at 1.0405
    # (the first 1 ms step from then is 1.041), not at the next poll (1.042).
    dut, context = _setup(command_period=0.002, latency=0.0105)
    t, request = _published_at(dut, context, UserCommand("view", azimuth_deg=90.0, command_id=0), 1.2)
    assert request.time == pytest.approx(1.03, abs=1e-9)
    assert t == pytest.approx(1.041, abs=1e-6)
    # And it stays shown (the port reads the state and the time, no event republishes it).
    simulator = Simulator(dut, context)
    simulator.AdvanceTo(1.2)
    assert dut.GetOutputPort("viewpoint_request").Eval(context).request_id == request.request_id


def test_the_command_poll_leaves_the_frame_filters_alone():
    # Tracking's velocity filter and the heading filter run on the frame period only: the same
    # run with and without the 2 ms poll ends in the same filter state.
    states = []
    for mapper in ({}, {"command_period": 0.002}):
        dut, context = _setup(command=UserCommand("track", command_id=0), **mapper)
        simulator = Simulator(dut, context)
        for k in range(1, 8):
            shifted = [*(SUBJECT + [0.1 * k, 0.0, 0.0]), 1.8, LocalizationStatus.LOCALIZED, 0.1 * k]
            dut.GetInputPort("localization").FixValue(context, shifted)
            simulator.AdvanceTo(0.1 * k + 0.05)
        states.append(dut.GetOutputPort("mapper_state").Eval(context))
    assert states[0].mode == states[1].mode == "tracking"
    np.testing.assert_allclose(states[1].target_velocity_W, states[0].target_velocity_W, atol=1e-12)
    assert states[1].subject_heading == pytest.approx(states[0].subject_heading, abs=1e-12)
    assert states[1].request.request_id == states[0].request.request_id


def test_a_latency_without_a_poll_is_refused():
    with pytest.raises(ValueError, match="command_period"):
        ViewpointMapper(period=0.1, fov_y=FOV, latency=0.01)
