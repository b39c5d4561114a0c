"""The pinhole + radtan model agrees with OpenCV and inverts exactly."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibration.camera import PinholeRadtan
from calibration.errors import CameraModelError
from calibration.transforms import apply_T, invert_T, look_at_T_world_cam

CAM = PinholeRadtan(1280, 800, 760.0, 758.0, 641.3, 398.7, (-0.08, 0.02, 0.0005, -0.0003, 0.001))


def test_projection_matches_opencv() -> None:
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-1, 1, 200), rng.uniform(-0.6, 0.6, 200), rng.uniform(1.0, 4.0, 200)])
    ours = CAM.project(pts)
    theirs, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), CAM.K, CAM.dist_array)
    np.testing.assert_allclose(ours, theirs.reshape(-1, 2), atol=1e-9)


def test_undistort_inverts_projection_over_the_whole_image() -> None:
    u, v = np.meshgrid(np.linspace(0, 1279, 41), np.linspace(0, 799, 27))
    px = np.column_stack([u.ravel(), v.ravel()])
    xy = CAM.undistort_to_normalized(px)
    back = CAM.project(np.column_stack([xy, np.ones(len(xy))]))
    assert np.max(np.abs(back - px)) < 1e-8


def test_scaled_keeps_the_field_of_view() -> None:
    half = CAM.scaled(640, 400)
    # the same ray hits the same relative image position
    p = np.array([[0.3, -0.2, 2.0]])
    full = CAM.project(p)[0]
    small = half.project(p)[0]
    np.testing.assert_allclose((small + 0.5) * 2.0 - 0.5, full, atol=1e-9)


def test_from_fov() -> None:
    cam = PinholeRadtan.from_fov(1280, 800, 90.0)
    assert cam.fx == pytest.approx(640.0)


@pytest.mark.parametrize(
    "kwargs",
    [dict(width=0, height=10, fx=1, fy=1, cx=0, cy=0), dict(width=10, height=10, fx=-1, fy=1, cx=0, cy=0)],
)
def test_invalid_parameters_raise(kwargs: dict[str, float]) -> None:
    with pytest.raises(CameraModelError):
        PinholeRadtan(**kwargs)  # type: ignore[arg-type]


def test_look_at_points_the_optical_axis() -> None:
    T = look_at_T_world_cam((0, -2.4, 1.3), (0, 0, 0.95))
    target_cam = apply_T(invert_T(T), [[0, 0, 0.95]])[0]
    assert abs(target_cam[0]) < 1e-12 and abs(target_cam[1]) < 1e-12 and target_cam[2] > 0
    # image y points down: a point above the target is in the upper half
    above = apply_T(invert_T(T), [[0, 0, 1.5]])[0]
    assert above[1] < 0
    with pytest.raises(ValueError):
        look_at_T_world_cam((0, 0, 1), (0, 0, 1))
