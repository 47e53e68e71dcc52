"""Viewpoint mapping (Eq. 7-9) against hand calculations."""

import numpy as np
import pytest

from ttl_drake.planning.viewpoint import ViewpointLimits, VirtualCamera, record_in_frame, to_world

FOV = np.radians(50)
LIMITS = ViewpointLimits(min_altitude=1.0, min_distance=2.0, max_distance=30.0)


def test_frontal_view_by_hand():
    v = to_world(VirtualCamera(0.0, 0.0, 3.0, FOV), [1, 2, 1.5], 0.0, 1.0, FOV, LIMITS)
    np.testing.assert_allclose(v.p_WC, [4, 2, 1.5])
    assert v.yaw == pytest.approx(np.pi) and v.adjusted == ()


def test_heading_rotates_the_view_and_beta_scales_it():
    v = to_world(VirtualCamera(0.0, 0.0, 3.0, FOV), [1, 2, 1.5], np.pi / 2, 1.5, FOV, LIMITS)
    np.testing.assert_allclose(v.p_WC, [1, 6.5, 1.5], atol=1e-12)
    assert np.cos(v.yaw - 1.5 * np.pi) == pytest.approx(1.0)  # looks along -y, back at the subject


def test_zoom_keeps_apparent_size():
    # Halving tan(fov/2) of the virtual camera halves the world distance (subject twice as big).
    fov_zoomed = 2 * np.arctan(0.5 * np.tan(FOV / 2))
    v = to_world(VirtualCamera(0.0, 0.0, 8.0, fov_zoomed), [0, 0, 1.0], 0.0, 1.0, FOV, LIMITS)
    assert np.linalg.norm(v.p_WC - [0, 0, 1.0]) == pytest.approx(4.0)


def test_low_view_is_raised_to_the_altitude_floor_on_the_sphere():
    v = to_world(VirtualCamera(0.3, np.radians(-60), 3.0, FOV), [0, 0, 1.0], 0.0, 1.0, FOV, LIMITS)
    assert v.p_WC[2] == pytest.approx(1.0)
    assert np.linalg.norm(v.p_WC - [0, 0, 1.0]) == pytest.approx(3.0)
    assert np.arctan2(v.p_WC[1], v.p_WC[0]) == pytest.approx(0.3)
    assert any("altitude" in a for a in v.adjusted)


def test_too_close_is_pushed_out():
    v = to_world(VirtualCamera(0.0, 0.2, 0.5, FOV), [0, 0, 1.0], 0.0, 1.0, FOV, LIMITS)
    assert np.linalg.norm(v.p_WC - [0, 0, 1.0]) == pytest.approx(2.0)
    assert any("distance" in a for a in v.adjusted)


def test_record_then_map_round_trip():
    p_WS, heading = np.array([3.0, -1.0, 1.1]), 0.7
    p_WC = np.array([6.0, 2.0, 3.0])
    virtual = record_in_frame(p_WC, p_WS, heading, FOV)
    np.testing.assert_allclose(to_world(virtual, p_WS, heading, 1.0, FOV, LIMITS).p_WC, p_WC)
