"""BlazePose in torch (ttl_drake.perception.blazepose / blazepose_net) against MediaPipe itself.

The parity fixtures are MediaPipe's own output (``mp.solutions.pose``, static images, full
model), stored once by ``scripts/make_blazepose_fixtures.py``: rendered mannequin frames as
``SkeletonDetector2D`` hands them to BlazePose (3-11 m, both input modes) and Debian's real
photos. The pipeline's pieces are checked against hand-worked cases.
"""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

from ttl_drake.perception import blazepose as bp
from ttl_drake.perception.blazepose_net import TfliteGraph

FIXTURES = Path(__file__).parent / "fixtures" / "blazepose"
PHOTOS = Path("/usr/share/doc/opencv-doc/examples/data")


@pytest.fixture(scope="module")
def pose():
    return bp.BlazePose()


def _cases():
    expected = np.load(FIXTURES / "expected.npz")
    return [k for k in expected.files if not k.endswith(":found") and k != "mediapipe_version"]


def _image(name: str) -> np.ndarray:
    path = FIXTURES / f"{name}.png"
    if not path.exists():
        path = PHOTOS / name
        if not path.exists():
            pytest.skip(f"{path} missing: apt-get install opencv-doc (the real photos)")
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


@pytest.mark.parametrize("name", _cases())
def test_landmarks_match_mediapipe_within_a_pixel(pose, name):
    expected = np.load(FIXTURES / "expected.npz")
    rgb = _image(name)
    h, w = rgb.shape[:2]
    ours = pose.process(rgb)
    found = bool(expected[f"{name}:found"])
    assert (ours is not None) == found, f"MediaPipe {'found' if found else 'did not find'} a person"
    if not found:
        return
    theirs = expected[name]
    distance = np.hypot((ours.landmarks[:, 0] - theirs[:, 0]) * w, (ours.landmarks[:, 1] - theirs[:, 1]) * h)
    assert np.median(distance) <= 1.0, f"median {np.median(distance):.2f} px"
    assert np.percentile(distance, 90) <= 3.0, f"90th percentile {np.percentile(distance, 90):.2f} px"
    assert np.max(np.abs(ours.visibility - theirs[:, 3])) <= 0.05


def test_an_empty_image_has_no_person(pose):
    assert pose.process(np.full((240, 320, 3), 127, np.uint8)) is None


def test_a_wrong_image_is_refused_by_name(pose):
    with pytest.raises(ValueError, match="uint8 RGB"):
        pose.process(np.zeros((10, 10, 2), np.uint8))
    with pytest.raises(ValueError, match="uint8 RGB"):
        pose.process(np.zeros((10, 10), np.float32))


# --- The pipeline's pieces, by hand -------------------------------------------------------------


def test_anchors_are_the_centres_of_the_three_grids():
    anchors = bp.ssd_anchors()
    assert anchors.shape == (28 * 28 * 2 + 14 * 14 * 2 + 7 * 7 * 6, 2) == (2254, 2)
    np.testing.assert_allclose(anchors[0], [0.5 / 28, 0.5 / 28])
    np.testing.assert_allclose(anchors[1], anchors[0])  # two anchors per cell on the first grid
    np.testing.assert_allclose(anchors[2], [1.5 / 28, 0.5 / 28])
    np.testing.assert_allclose(anchors[1568], [0.5 / 14, 0.5 / 14])
    np.testing.assert_allclose(anchors[-1], [6.5 / 7, 6.5 / 7])
    np.testing.assert_allclose(anchors[1568 + 392 : 1568 + 392 + 6], [[0.5 / 7, 0.5 / 7]] * 6)


def test_the_region_is_centred_on_the_hips_and_turned_upright():
    # 400 x 200 image; the hips at the centre, the scale point 80 px straight up.
    roi = bp.roi_from_keypoints(np.array([0.5, 0.5]), np.array([0.5, 0.1]), 400, 200)
    side = 2 * 80 * 1.25
    assert (roi.x_center, roi.y_center) == (0.5, 0.5)
    assert roi.width == pytest.approx(side / 400) and roi.height == pytest.approx(side / 200)
    assert roi.rotation == pytest.approx(0.0)
    # The scale point 80 px to the right: the body lies along +x, rotated +90 deg.
    lying = bp.roi_from_keypoints(np.array([0.5, 0.5]), np.array([0.7, 0.5]), 400, 200)
    assert lying.rotation == pytest.approx(math.pi / 2)
    assert lying.width == pytest.approx(side / 400)


def test_landmarks_are_projected_from_the_rotated_region():
    roi = bp.Roi(x_center=0.5, y_center=0.4, width=0.2, height=0.3, rotation=math.pi / 2)
    # The region's top-centre (0.5, 0) and right-centre (1, 0.5), z = 0.1.
    out = bp.project_from_roi(np.array([[0.5, 0.0, 0.1], [1.0, 0.5, 0.0]]), roi)
    # Rotating (0, -0.5) by +90 deg (image axes) gives (0.5, 0): the region's top lies to the right.
    np.testing.assert_allclose(out[0], [0.5 + 0.5 * 0.2, 0.4, 0.1 * 0.2], atol=1e-12)
    np.testing.assert_allclose(out[1], [0.5, 0.4 + 0.5 * 0.3, 0.0], atol=1e-12)


def test_heatmap_refinement_takes_the_confidence_weighted_cell():
    heatmaps = np.full((64, 64, 3), -20.0, np.float32)
    # Landmark 0: a confident blob of two equal cells at (row 10, cols 20 and 21).
    heatmaps[10, 20:22, 0] = 20.0
    # Landmark 1: nothing confident near it (peak sigmoid(-20)): left alone.
    xy = np.array([[20.5 / 64, 10.5 / 64], [0.3, 0.3], [-0.5, 0.2]])
    out = bp.refine_from_heatmaps(xy, heatmaps)
    # MediaPipe's weighted cell index over the heatmap size (no half cell).
    np.testing.assert_allclose(out[0], [20.5 / 64, 10 / 64], atol=1e-6)
    np.testing.assert_allclose(out[1:], xy[1:])  # not confident; outside the heatmap


def test_weighted_suppression_averages_the_overlapping_detections():
    boxes = np.array([[0.0, 0.0, 1.0, 1.0], [0.1, 0.0, 1.1, 1.0], [3.0, 3.0, 4.0, 4.0]])
    keypoints = np.zeros((3, 4, 2))
    keypoints[:, 0] = [[0.5, 0.5], [0.6, 0.5], [3.5, 3.5]]
    scores = np.array([0.6, 0.9, 0.95])
    # The best (0.95) stands alone: the other two (IoU 0.9 / 1.1 = 0.82) do not count.
    box, points, score = bp.first_weighted_detection(boxes, keypoints, scores)
    np.testing.assert_allclose(box, boxes[2])
    assert score == 0.95
    box, points, score = bp.first_weighted_detection(boxes[:2], keypoints[:2], scores[:2])
    w = np.array([0.6, 0.9]) / 1.5
    np.testing.assert_allclose(box, w @ boxes[:2])
    np.testing.assert_allclose(points[0], [0.5 * w[0] + 0.6 * w[1], 0.5])
    assert score == 0.9


def test_detections_are_decoded_relative_to_their_anchors():
    anchors = np.array([[0.25, 0.75], [0.5, 0.5]], np.float32)
    raw = np.zeros((2, 12), np.float32)
    raw[0, :4] = [22.4, -22.4, 44.8, 112.0]  # centre offset (0.1, -0.1), size (0.2, 0.5)
    raw[0, 4:6] = [11.2, 0.0]  # first keypoint 0.05 right of the anchor
    scores = np.array([2.0, -3.0], np.float32)  # sigmoid: 0.88 kept, 0.047 dropped
    boxes, keypoints, kept = bp.decode_detections(raw, scores, anchors, 0.5)
    np.testing.assert_allclose(kept, [1 / (1 + math.exp(-2.0))], rtol=1e-6)
    np.testing.assert_allclose(boxes[0], [0.25, 0.4, 0.45, 0.9], atol=1e-6)
    np.testing.assert_allclose(keypoints[0, 0], [0.30, 0.75], atol=1e-6)
    np.testing.assert_allclose(keypoints[0, 1], [0.25, 0.75], atol=1e-6)


def test_the_letterbox_pads_the_short_side_equally():
    centre, side, (pad_x, pad_y) = bp.letterbox(400, 100)
    assert centre == (200.0, 50.0) and side == 400.0
    assert pad_x == 0.0 and pad_y == pytest.approx(0.375)
    _, side, (pad_x, pad_y) = bp.letterbox(100, 200)
    assert side == 200.0 and pad_x == pytest.approx(0.25) and pad_y == 0.0


def test_warping_an_axis_aligned_region_is_a_plain_resize():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)
    # A region exactly the image: the corners map to the output's corners (scale 1).
    out = bp.warp_roi(image, (32.0, 32.0), (64.0, 64.0), 0.0, 64, cv2.BORDER_REPLICATE)
    np.testing.assert_array_equal(out, image)


# --- The converted graphs' operators ---------------------------------------------------------------


def _graph(program, input_shape, outputs, constants=None):
    return TfliteGraph(
        {
            "input": 0,
            "input_shape": input_shape,
            "outputs": outputs,
            "program": program,
            "constants": constants or {},
        }
    )


def _conv_step(stride, padding, activation) -> dict:
    """A convolution from tensor 0 to tensor 1 with constants "w" and "b"."""
    return {
        "op": "conv",
        "input": 0,
        "output": 1,
        "weight": "w",
        "bias": "b",
        "stride": stride,
        "padding": padding,
        "groups": 1,
        "activation": activation,
    }


def test_depth_to_space_orders_channels_as_tensorflow_does():
    # TensorFlow: output[h * 2 + i, w * 2 + j, c] = input[h, w, (i * 2 + j) * C + c].
    x = np.arange(8, dtype=np.float32).reshape(1, 1, 1, 8)  # C = 2
    graph = _graph([{"op": "depth_to_space", "input": 0, "block": 2, "output": 1}], (1, 1, 1, 8), {"y": 1})
    y = graph(torch.from_numpy(x))["y"].numpy()
    assert y.shape == (1, 2, 2, 2)
    np.testing.assert_array_equal(y[0, :, :, 0], [[0, 2], [4, 6]])
    np.testing.assert_array_equal(y[0, :, :, 1], [[1, 3], [5, 7]])


def test_reshape_flattens_in_tensorflow_memory_order():
    x = np.arange(12, dtype=np.float32).reshape(1, 2, 2, 3)
    graph = _graph([{"op": "reshape", "input": 0, "shape": (1, 12), "output": 1}], (1, 2, 2, 3), {"y": 1})
    np.testing.assert_array_equal(graph(torch.from_numpy(x))["y"].numpy(), x.reshape(1, 12))


@pytest.mark.parametrize("batch", [1, 2])
def test_a_strided_same_convolution_pads_after_as_tensorflow_does(batch):
    # 4x4 input, 3x3 kernel, stride 2, SAME: 2x2 output, the one padding row/column after.
    rng = np.random.default_rng(1)
    x = rng.normal(size=(batch, 4, 4, 2)).astype(np.float32)
    weight = rng.normal(size=(3, 2, 3, 3)).astype(np.float32)  # O I H W
    bias = np.array([0.5, -0.5, 0.0], np.float32)
    step = _conv_step(stride=(2, 2), padding=(0, 1, 0, 1), activation="relu6")
    graph = _graph(
        [step], (1, 4, 4, 2), {"y": 1}, {"w": torch.from_numpy(weight), "b": torch.from_numpy(bias)}
    )
    padded = np.pad(x, ((0, 0), (0, 1), (0, 1), (0, 0)))
    expected = np.zeros((batch, 2, 2, 3), np.float32)
    for i in range(2):
        for j in range(2):
            patch = padded[:, 2 * i : 2 * i + 3, 2 * j : 2 * j + 3, :]  # N H W I
            expected[:, i, j] = np.einsum("nhwi,oihw->no", patch, weight) + bias
    expected = np.clip(expected, 0.0, 6.0)
    with torch.inference_mode():
        y = graph(torch.from_numpy(x))["y"].numpy()
    np.testing.assert_allclose(y, expected, atol=1e-5)


# --- The converter's sparse-weight decoding ------------------------------------------------------


def _convert_script():
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "scripts" / "convert_blazepose.py"
    spec = importlib.util.spec_from_file_location("convert_blazepose", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _dense_level(size):
    return SimpleNamespace(Format=lambda: 0, DenseSize=lambda: size)


def _sparsity(order, block_map, levels):
    return SimpleNamespace(
        TraversalOrderAsNumpy=lambda: np.array(order),
        BlockMapAsNumpy=lambda: np.array(block_map),
        BlockMapLength=lambda: len(block_map),
        DimMetadataLength=lambda: len(levels),
        DimMetadata=lambda i: levels[i],
    )


def test_densify_reads_csr_and_block_sparse_tensors(monkeypatch):
    convert = _convert_script()
    monkeypatch.setattr(
        convert,
        "_index_vector",
        lambda meta, kind: meta.segments if kind == "ArraySegments" else meta.indices,
    )
    # TFLite's CSR example: rows dense, columns compressed.
    csr = SimpleNamespace(
        Format=lambda: 1, segments=np.array([0, 3, 4, 5, 6]), indices=np.array([0, 2, 3, 1, 2, 3])
    )
    dense = convert.densify(
        np.arange(1, 7, dtype=np.float32), (4, 4), _sparsity([0, 1], [], [_dense_level(4), csr])
    )
    np.testing.assert_array_equal(dense, [[1, 0, 2, 3], [0, 4, 0, 0], [0, 0, 5, 0], [0, 0, 0, 6]])
    # 2x2 blocks: block rows dense, block columns compressed, each block dense row-major.
    blocks = SimpleNamespace(Format=lambda: 1, segments=np.array([0, 1, 2]), indices=np.array([0, 1]))
    sparsity = _sparsity([0, 1, 2, 3], [0, 1], [_dense_level(2), blocks, _dense_level(2), _dense_level(2)])
    dense = convert.densify(np.arange(1, 9, dtype=np.float32), (4, 4), sparsity)
    np.testing.assert_array_equal(dense, [[1, 2, 0, 0], [3, 4, 0, 0], [0, 0, 5, 6], [0, 0, 7, 8]])


def test_a_residual_add_fused_into_its_convolution_adds_then_activates():
    # y = relu6(conv1x1(x) + x): one step after fusion, the same numbers as by hand.
    x = np.linspace(-4.0, 4.0, 1 * 2 * 2 * 2, dtype=np.float32).reshape(1, 2, 2, 2)
    weight = np.array([[[[2.0]], [[0.0]]], [[[0.0]], [[3.0]]]], np.float32)  # O I 1 1: scales channels
    program = [
        _conv_step(stride=(1, 1), padding=(0, 0, 0, 0), activation=None),
        {"op": "add", "inputs": [1, 0], "output": 2, "activation": "relu6"},
    ]
    constants = {"w": torch.from_numpy(weight), "b": torch.zeros(2)}
    graph = _graph(program, (1, 2, 2, 2), {"y": 2}, constants)
    assert [step["op"] for step in graph._program] == ["conv"]  # fused
    expected = np.clip(x * np.array([2.0 + 1.0, 3.0 + 1.0], np.float32), 0.0, 6.0)
    with torch.inference_mode():
        np.testing.assert_allclose(graph(torch.from_numpy(x))["y"].numpy(), expected, atol=1e-6)
        two = np.concatenate([x, x])  # the plain nn.Conv2d path
        np.testing.assert_allclose(
            graph(torch.from_numpy(two))["y"].numpy(), np.concatenate([expected] * 2), atol=1e-6
        )
