"""Camera models of the solver: projection agrees with OpenCV, analytic Jacobians agree with finite differences."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibration.bundle import ViewCost, pose_to_vec, rotvec_to_R, vec_to_pose
from calibration.camera import PinholeRadtan
from calibration.errors import CameraModelError
from calibration.models import Intrinsics

MODELS = {
    "pinhole-radtan": [-0.1, 0.02, 0.001, -0.0005, 0.003],
    "pinhole-radtan8": [-0.1, 0.02, 0.001, -0.0005, 0.003, 0.01, -0.002, 0.001],
    "fisheye": [0.05, -0.01, 0.002, -0.001],
}


def _points(n: int = 60) -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.asarray(np.c_[rng.uniform(-0.6, 0.6, (n, 2)), rng.uniform(1.0, 3.0, n)], dtype=np.float64)


@pytest.mark.parametrize("model", list(MODELS))
def test_projection_matches_opencv(model: str) -> None:
    intr = Intrinsics.from_params(model, 1280, 800, [700, 705, 640, 400, *MODELS[model]])
    P = _points()
    if model == "fisheye":
        ref = cv2.fisheye.projectPoints(
            P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intr.K, intr.dist_array
        )[0]
    else:
        ref = cv2.projectPoints(P, np.zeros(3), np.zeros(3), intr.K, intr.dist_array)[0]
    np.testing.assert_allclose(intr.project(P), ref.reshape(-1, 2), atol=1e-9)
    # undistort inverts project
    xy = intr.undistort_points(intr.project(P))
    np.testing.assert_allclose(xy, P[:, :2] / P[:, 2:], atol=1e-7)


@pytest.mark.parametrize("model", list(MODELS))
def test_projection_jacobians_match_finite_differences(model: str) -> None:
    intr = Intrinsics.from_params(model, 1280, 800, [700, 705, 640, 400, *MODELS[model]])
    P = _points()
    _uv, Jp, Jk = intr.project_with_jacobians(P)
    h = 1e-6
    nJp = np.stack([(intr.project(P + h * e) - intr.project(P - h * e)) / (2 * h) for e in np.eye(3)], -1)
    np.testing.assert_allclose(Jp, nJp, atol=1e-5)
    p = intr.params
    nJk = np.stack(
        [
            (
                Intrinsics.from_params(model, 1280, 800, p + h * e).project(P)
                - Intrinsics.from_params(model, 1280, 800, p - h * e).project(P)
            )
            / (2 * h)
            for e in np.eye(p.size)
        ],
        -1,
    )
    np.testing.assert_allclose(Jk, nJk, atol=1e-4 * np.abs(nJk).max())


@pytest.mark.parametrize("loss", ["none", "huber", "cauchy"])
@pytest.mark.parametrize("model", list(MODELS))
def test_view_cost_jacobians_with_robust_loss(model: str, loss: str) -> None:
    rng = np.random.default_rng(1)
    intr = Intrinsics.from_params(model, 1280, 800, [700, 705, 640, 400, *MODELS[model]])
    board = np.c_[rng.uniform(0, 0.5, (30, 2)), np.zeros(30)]
    cam = np.r_[0.1, -0.2, 0.3, 0.1, 0.05, 2.0]
    pose = np.r_[0.3, 0.2, -0.1, -0.2, -0.1, 0.1]
    cost = ViewCost(intr, board, np.zeros((30, 2)), loss, 1.0)  # type: ignore[arg-type]
    cost.pixels = -(cost.raw_errors(cam, pose, intr.params) + rng.normal(0, 2.0, (30, 2)))  # errors of ~2 px
    cost.mask[3] = False  # a rejected corner contributes nothing
    params = [cam, pose, intr.params.copy()]
    n = 60
    r = np.zeros(n)
    jac: list[np.ndarray | None] = [np.zeros(n * 6), np.zeros(n * 6), np.zeros(n * intr.n_params)]
    assert cost.Evaluate(params, r, jac)
    assert r[6] == 0.0 and r[7] == 0.0
    for b in range(3):
        k = params[b].size
        num = np.zeros((n, k))
        for j in range(k):
            hi = [x.copy() for x in params]
            lo = [x.copy() for x in params]
            hi[b][j] += 1e-6
            lo[b][j] -= 1e-6
            rh, rl = np.zeros(n), np.zeros(n)
            cost.Evaluate(hi, rh, None)
            cost.Evaluate(lo, rl, None)
            num[:, j] = (rh - rl) / 2e-6
        jb = jac[b]
        assert jb is not None
        np.testing.assert_allclose(jb.reshape(n, k), num, atol=1e-6 * max(1.0, np.abs(num).max()))
    # the robust residual's squared norm is the loss itself (Ceres minimises the robust cost)
    e = cost.raw_errors(cam, pose, intr.params)
    s = np.sum(e**2, axis=1)[cost.mask]
    rho = {"none": s, "huber": np.where(s <= 1, s, 2 * np.sqrt(s) - 1), "cauchy": np.log1p(s)}[loss]
    assert np.isclose(np.sum(r**2), rho.sum())


def test_view_cost_time_jacobians() -> None:
    """A frame with a time: the clock-offset and frame-jitter blocks' Jacobians against finite differences,
    with the board moving, turning and accelerating."""
    rng = np.random.default_rng(2)
    intr = Intrinsics.from_params(
        "pinhole-radtan", 1280, 800, [700, 705, 640, 400, *MODELS["pinhole-radtan"]]
    )
    board = np.c_[rng.uniform(0, 0.5, (20, 2)), np.zeros(20)]
    cam = np.r_[0.1, -0.2, 0.3, 0.1, 0.05, 2.0]
    pose = np.r_[0.3, 0.2, -0.1, -0.2, -0.1, 0.1]
    cost = ViewCost(intr, board, np.zeros((20, 2)), "huber", 1.0, dt_s=0.02, jitter=True)
    cost.w, cost.u, cost.dw, cost.du = (
        np.r_[1.5, -0.7, 0.9],
        np.r_[0.3, 0.2, -0.4],
        np.r_[4.0, 2.0, -3.0],
        np.r_[1.0, -2.0, 0.5],
    )
    params = [cam, pose, intr.params.copy(), np.r_[0.03], np.r_[-0.004]]
    cost.pixels = -(cost.raw_errors(*params) + rng.normal(0, 1.0, (20, 2)))
    n = 40
    r = np.zeros(n)
    jac: list[np.ndarray | None] = [None, None, None, np.zeros(n), np.zeros(n)]
    assert cost.Evaluate(params, r, jac)
    for b in (3, 4):
        hi = [x.copy() for x in params]
        lo = [x.copy() for x in params]
        hi[b][0] += 1e-7
        lo[b][0] -= 1e-7
        rh, rl = np.zeros(n), np.zeros(n)
        cost.Evaluate(hi, rh, None)
        cost.Evaluate(lo, rl, None)
        num = (rh - rl) / 2e-7
        jb = jac[b]
        assert jb is not None
        np.testing.assert_allclose(jb, num, atol=1e-5 * max(1.0, np.abs(num).max()))


def test_pose_vectors_round_trip() -> None:
    v = np.r_[0.4, -1.2, 2.0, 0.3, -0.2, 1.5]
    np.testing.assert_allclose(pose_to_vec(vec_to_pose(v)), v, atol=1e-12)
    np.testing.assert_allclose(rotvec_to_R(v[:3]), cv2.Rodrigues(v[:3])[0], atol=1e-12)


def test_model_errors_are_clear() -> None:
    with pytest.raises(CameraModelError, match="needs 4 distortion coefficients"):
        Intrinsics.from_params("fisheye", 640, 480, [500, 500, 320, 240, 0.1])
    with pytest.raises(CameraModelError, match="unknown camera model 'kannala'"):
        Intrinsics.from_params("kannala", 640, 480, [500, 500, 320, 240])
    pin = PinholeRadtan.from_fov(640, 400, 80.0, (-0.08, 0.02, 0.0, 0.0, 0.0))
    intr = Intrinsics.from_pinhole(pin)
    np.testing.assert_allclose(intr.project(_points()), pin.project(_points()), atol=1e-12)
    half = intr.scaled(320, 200)
    np.testing.assert_allclose(half.K, pin.scaled(320, 200).K)
