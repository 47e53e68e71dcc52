"""Rendered mannequin pixels lie where the ground-truth joints project with the camera intrinsics."""

import numpy as np
import pytest

from ttl_drake import skeleton as sk
from ttl_drake.diagrams import MakeSimDiagram
from ttl_drake.scenario import LoadScenario
from ttl_drake.world.mannequin import LIMBS, SEGMENT_LABELS

MANNEQUIN = set(SEGMENT_LABELS.values())


def _project_by_hand(X_WC, p_W, width, height, fov_y):
    """Pinhole projection written out independently of ttl_drake.camera."""
    f = 0.5 * height / np.tan(0.5 * fov_y)
    cx, cy = 0.5 * width - 0.5, 0.5 * height - 0.5
    p_C = X_WC.inverse().multiply(p_W)
    return np.array([f * p_C[0] / p_C[2] + cx, f * p_C[1] / p_C[2] + cy])


@pytest.fixture(scope="module")
def rendered():
    s = LoadScenario()
    s.camera.width, s.camera.height = 640, 360
    s.camera.processing_width, s.camera.processing_height = 320, 180
    s.flight.radius = 4.0
    frames = []
    for t, azimuth in [(0.0, 0.0), (0.7, 60.0), (1.3, 150.0)]:
        s.flight.start_azimuth_deg = azimuth
        sim = MakeSimDiagram(s)
        context = sim.diagram.CreateDefaultContext()
        sim.SetInitialConditions(context)
        context.SetTime(t)
        vehicle = sim.diagram.GetSubsystemByName("vehicle")
        vctx = vehicle.GetMyContextFromRoot(context)
        human = sim.diagram.GetSubsystemByName("human_motion")
        joints = human.GetOutputPort("joints_W").Eval(human.GetMyContextFromRoot(context)).reshape(-1, 3)
        label = vehicle.GetOutputPort("label_image").Eval(vctx).data[:, :, 0].copy()
        X_WC = vehicle.GetOutputPort("X_WC").Eval(vctx)
        frames.append((label, X_WC, joints))
    return s, frames


def _label_near(label, uv, radius=2):
    u, v = np.round(uv).astype(int)
    patch = label[max(v - radius, 0) : v + radius + 1, max(u - radius, 0) : u + radius + 1]
    return set(np.unique(patch).tolist())


def test_limb_midpoints_land_on_their_segment(rendered):
    s, frames = rendered
    hits, total = 0, 0
    for label, X_WC, joints in frames:
        for name, a, b in LIMBS:
            mid = 0.5 * (sk.joint(joints, a) + sk.joint(joints, b))
            uv = _project_by_hand(X_WC, mid, s.camera.width, s.camera.height, np.radians(s.camera.fov_y_deg))
            near = _label_near(label, uv)
            # Occluded limbs still project onto some part of the mannequin.
            assert near & MANNEQUIN, f"{name} projects off the mannequin"
            hits += SEGMENT_LABELS[name] in near
            total += 1
    assert hits / total >= 0.8


def test_head_and_silhouette_match_projected_joints(rendered):
    s, frames = rendered
    for label, X_WC, joints in frames:
        uv = np.array(
            [
                _project_by_hand(X_WC, p, s.camera.width, s.camera.height, np.radians(s.camera.fov_y_deg))
                for p in joints
            ]
        )
        crown, nose = sk.joint(uv, "head"), sk.joint(uv, "nose")
        assert SEGMENT_LABELS["head"] in _label_near(label, 0.5 * (crown + nose), radius=3)
        body = np.argwhere(np.isin(label, list(MANNEQUIN)))  # (v, u)
        # The silhouette's extent matches the joints' extent within the body's thickness (~12 px at 4 m).
        assert abs(body[:, 0].min() - uv[:, 1].min()) < 12
        assert abs(body[:, 0].max() - uv[:, 1].max()) < 15
        assert abs(body[:, 1].min() - uv[:, 0].min()) < 15
        assert abs(body[:, 1].max() - uv[:, 0].max()) < 15
