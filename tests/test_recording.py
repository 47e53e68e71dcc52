"""The camera video at its own size: frames resized, overlays drawn where the joints are."""

import cv2
import numpy as np
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from pydrake.systems.sensors import ImageRgba8U

from ttl_drake import skeleton as sk
from ttl_drake.recording import CameraVideoWriter, to_image_size


def test_pixel_centres_map_between_image_sizes():
    # Pixel-centre convention: at half size, video pixel 0 covers camera pixels 0 and 1; the
    # point between their centres (0.5) is video pixel 0's centre.
    np.testing.assert_allclose(to_image_size([[0.5, 0.5]], 0.5), [[0.0, 0.0]])
    np.testing.assert_allclose(to_image_size([[-0.5, 1279.5]], 0.5), [[-0.5, 639.5]])  # the edges
    np.testing.assert_allclose(to_image_size([[3.0, 7.0]], 1.0), [[3.0, 7.0]])


def test_the_video_is_written_at_its_own_size_with_the_overlay_scaled(tmp_path):
    camera_size, video_size, fps = (640, 360), (320, 180), 10.0
    f, cx, cy = 400.0, 319.5, 179.5
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])
    # The camera at the world origin looking along +z: a joint at (x, y, z) is at
    # u = f x / z + cx, v = f y / z + cy. All 14 joints on one spot, 100 px right of centre.
    joints_W = np.tile([0.25 * 4.0, 0.0, 4.0], (sk.NUM_JOINTS, 1))
    expected_camera = np.array([f * 0.25 + cx, cy])  # (419.5, 179.5)
    expected_video = (expected_camera + 0.5) * 0.5 - 0.5  # (209.5, 89.5)
    writer = CameraVideoWriter(
        tmp_path / "video.mp4", fps, K, camera_size, overlay_ground_truth=True, video_size=video_size
    )
    context = writer.CreateDefaultContext()
    writer.GetInputPort("color_image").FixValue(context, ImageRgba8U(*camera_size))  # black
    writer.GetInputPort("X_WC").FixValue(context, RigidTransform())
    writer.GetInputPort("joints_W").FixValue(context, joints_W.ravel())
    Simulator(writer, context).AdvanceTo(0.25)
    writer.close()
    video = cv2.VideoCapture(str(tmp_path / "video.mp4"))
    ok, frame = video.read()
    assert ok and frame.shape[:2] == (video_size[1], video_size[0])
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 3  # t = 0, 0.1, 0.2 at 10 fps
    b, g, r = (frame[..., i].astype(int) for i in range(3))
    green = (g > 120) & (r < 110) & (b < 110)  # the ground-truth colour, not the white text
    rows, cols = np.nonzero(green)
    assert len(rows) > 0
    np.testing.assert_allclose([cols.mean(), rows.mean()], expected_video, atol=1.0)
