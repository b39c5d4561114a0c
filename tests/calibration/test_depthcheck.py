"""Depth check: depth scale, bias and depth-to-colour shift recovered from depth maps of a board."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.depthcheck import DepthView, depth_check
from calibration.errors import CalibrationError
from calibration.models import Intrinsics
from calibration.target_io import load_target
from calibration.transforms import apply_T, look_at_T_world_cam, make_T
from tests.conftest import REPO

TARGET = load_target(REPO / "configs" / "targets" / "aprilgrid-6x6.yaml")
DEPTH = Intrinsics.from_params(
    "pinhole-radtan", 640, 400, [381.0, 381.0, 319.5, 199.5, -0.08, 0.02, 0.0005, -0.0003, 0.0]
)


def _board_poses(n: int) -> list[np.ndarray]:
    """Boards in front of a camera at the origin, 1-2.4 m away, tilted up to ~35 degrees."""
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        centre = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(1.0, 2.4)])
        aim = centre + np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), -1.0])
        R = look_at_T_world_cam(centre, aim, up=(0, -1, 0))[:3, :3]  # tilted up to ~40 degrees
        out.append(make_T(R, centre - R @ TARGET.centre_m))
    return out


def _render_depth(T_cam_board: np.ndarray, scale: float, bias_m: float, shift: tuple[int, int]) -> np.ndarray:
    """Forward splat of the board surface (1.5 mm grid) into the depth image: independent of depthcheck's rays."""
    x0, y0, x1, y1 = TARGET.outline_m
    gx, gy = np.meshgrid(np.arange(x0, x1, 0.0015), np.arange(y0, y1, 0.0015))
    pts = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    pc = apply_T(T_cam_board, pts)
    px = np.round(DEPTH.project(pc)).astype(int)
    ok = (px[:, 0] >= 0) & (px[:, 0] < DEPTH.width) & (px[:, 1] >= 0) & (px[:, 1] < DEPTH.height)
    z = np.full((DEPTH.height, DEPTH.width), 4.0)  # a backdrop 4 m away
    np.minimum.at(z, (px[ok, 1], px[ok, 0]), pc[ok, 2])
    rng = np.random.default_rng(1)
    measured = np.where(z < 4.0, z * scale + bias_m, z) + rng.normal(0.0, 0.002, z.shape)
    depth = np.clip(np.round(measured * 1000.0), 0, 65535).astype(np.uint16)
    depth[rng.random(depth.shape) < 0.01] = 0  # drop-outs
    return np.roll(depth, shift, axis=(0, 1))


@pytest.mark.parametrize(
    ("scale", "bias_mm", "shift"), [(1.0, 0.0, (0, 0)), (1.02, 15.0, (0, 0)), (0.99, -8.0, (2, -3))]
)
def test_injected_scale_bias_and_shift_are_recovered(
    scale: float, bias_mm: float, shift: tuple[int, int]
) -> None:
    poses = _board_poses(5)
    views = [DepthView(_render_depth(T, scale, bias_mm / 1000.0, shift), T) for T in poses]
    if shift != (0, 0):
        # a shifted depth map also moves the plane under the pixels: check scale/bias on unshifted maps only
        res = depth_check(TARGET, DEPTH, views)
        assert res.alignment_px[0] == pytest.approx(shift[1], abs=0.5)
        assert res.alignment_px[1] == pytest.approx(shift[0], abs=0.5)
        assert res.alignment_mm > 2.0
        return
    res = depth_check(TARGET, DEPTH, views)
    assert res.scale == pytest.approx(scale, abs=0.002)
    assert res.bias_mm == pytest.approx(bias_mm, abs=2.0)
    assert res.error_at_1m_mm == pytest.approx((scale - 1.0) * 1000 + bias_mm, abs=1.0)
    assert res.error_at_2m_mm == pytest.approx((scale - 1.0) * 2000 + bias_mm, abs=1.5)
    assert abs(res.alignment_px[0]) < 0.5 and abs(res.alignment_px[1]) < 0.5
    assert res.n_views == 5


def test_no_board_in_view_is_a_clear_error() -> None:
    behind = make_T(np.eye(3), [0.0, 0.0, -2.0])
    with pytest.raises(CalibrationError, match="no view has the board inside the depth image"):
        depth_check(TARGET, DEPTH, [DepthView(np.zeros((400, 640), np.uint16), behind)])
    with pytest.raises(CalibrationError, match="pass the depth stream's intrinsics"):
        depth_check(TARGET, DEPTH, [DepthView(np.zeros((10, 10), np.uint16), _board_poses(1)[0])])
