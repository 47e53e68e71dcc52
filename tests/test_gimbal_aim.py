"""GimbalAim in isolation: the command points the camera at the detected subject."""

import numpy as np
from pydrake.systems.analysis import Simulator

from ttl_drake.control.gimbal_aim import GimbalAim
from ttl_drake.localization.camera_pose_history import PoseHistory
from ttl_drake.localization.localizer import LocalizationStatus
from ttl_drake.perception.messages import Skeleton2d
from ttl_drake.world.gimbal import camera_rotation

F, CX, CY = 772.0, 639.5, 359.5
K = np.array([[F, 0, CX], [0, F, CY], [0, 0, 1.0]])


def _setup(subject_W, person_found=True, localized=True):
    # Camera at the origin 2 m up, looking along +x, level; it has since moved 0.5 m to +y.
    R = camera_rotation(0.0, 0.0).matrix()
    history = (
        PoseHistory()
        .appended(0.0, R, np.array([0.0, 0.0, 2.0]), 10)
        .appended(0.3, R, np.array([0, 0.5, 2.0]), 10)
    )
    # The subject's centre projected by hand into the capture-time camera (x right = -y world, y down = -z).
    d = subject_W - np.array([0.0, 0.0, 2.0])
    uv_centre = np.array([F * -d[1] / d[0] + CX, F * -d[2] / d[0] + CY])
    uv = uv_centre + np.random.default_rng(0).normal(0, 20, (14, 2))
    uv += uv_centre - uv.mean(axis=0)  # exact centre
    skeleton = Skeleton2d(
        uv=uv, confidence=np.ones(14), observed=np.ones(14, bool), person_found=person_found, time=0.0
    )
    dut = GimbalAim(K, period=0.1, initial_command=[0.3, -0.2])
    context = dut.CreateDefaultContext()
    dut.GetInputPort("joints_2d").FixValue(context, skeleton)
    dut.GetInputPort("camera_pose_history").FixValue(context, history)
    status = LocalizationStatus.LOCALIZED if localized else LocalizationStatus.INITIALIZING
    dut.GetInputPort("localization").FixValue(context, [*subject_W, 1.75, status, 0.0])
    Simulator(dut, context).AdvanceTo(0.05)
    return dut.GetOutputPort("attitude_command").Eval(context)


def test_aims_at_the_localized_subject_from_the_current_position():
    subject = np.array([6.0, 1.0, 1.0])
    command = _setup(subject)
    d = subject - np.array([0.0, 0.5, 2.0])  # from where the camera is now
    np.testing.assert_allclose(
        command, [np.arctan2(d[1], d[0]), np.arctan2(d[2], np.hypot(d[0], d[1]))], atol=1e-9
    )


def test_without_localization_uses_the_ray_direction():
    subject = np.array([0.0, 0.0, 2.0]) + 5.0 * np.array([5.0, 0.0, -1.0]) / np.sqrt(26)  # 5 m along the ray
    command = _setup(subject, localized=False)
    d = subject - np.array([0.0, 0.5, 2.0])
    np.testing.assert_allclose(
        command, [np.arctan2(d[1], d[0]), np.arctan2(d[2], np.hypot(d[0], d[1]))], atol=1e-9
    )


def test_no_person_holds_the_command():
    np.testing.assert_array_equal(_setup(np.array([6.0, 1.0, 1.0]), person_found=False), [0.3, -0.2])
