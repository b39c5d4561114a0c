"""Local quadric depth smoothing (reconstruct/depthfilter.py) on analytic depth with known truth."""

from __future__ import annotations

import cv2
import numpy as np

from reconstruct.depthfilter import quadric_smooth

F = 380.0  # focal length, px: one pixel is ~6 mm at 2.3 m, as the simulated OAK's depth
H, W = 200, 240


def _scene() -> tuple[np.ndarray, np.ndarray]:
    """True depth (mm) of a vertical cylinder (radius 6 cm, axis 2.3 m away) in front of a wall at 2.8 m, and
    the cylinder's mask."""
    u = (np.arange(W) - W / 2 + 0.5) / F  # x / z of each column's ray
    r, zc = 0.06, 2.3
    # ray (u, ., 1) meets the cylinder x^2 + (z - zc)^2 = r^2 at the smaller root
    a = u * u + 1.0
    b = -2.0 * zc
    c = zc * zc - r * r
    disc = b * b - 4.0 * a * c
    hit = disc > 0
    z_cyl = np.where(hit, (-b - np.sqrt(np.where(hit, disc, 0.0))) / (2.0 * a), np.inf)
    depth = np.where(hit, z_cyl, 2.8)[None, :].repeat(H, axis=0) * 1000.0
    return depth, np.broadcast_to(hit[None, :], (H, W)).copy()


def test_quadric_fit_is_unbiased_on_a_curved_surface_and_quieter_than_the_bilateral() -> None:
    truth, cyl = _scene()
    rng = np.random.default_rng(0)
    noisy = (truth + rng.normal(0.0, 10.0, truth.shape)).astype(np.float32)  # 10 mm iid, like stereo depth
    valid = np.ones(truth.shape, bool)
    bilateral = np.asarray(cv2.bilateralFilter(noisy, 5, 30.0, 2.0), np.float32)
    smoothed, fitted = quadric_smooth(noisy, valid, bilateral, radius_px=7, sigma_px=4.0)
    # the cylinder's middle (13 px either side of its axis is its whole width at this distance)
    cols = np.flatnonzero(cyl[0])
    centre = cols[len(cols) // 2 - 4 : len(cols) // 2 + 4]
    rows = slice(20, H - 20)
    err_q = (smoothed - truth)[rows][:, centre]
    err_b = (bilateral - truth)[rows][:, centre]
    assert fitted[rows][:, centre].all()
    assert np.sqrt(np.mean(err_q**2)) < 0.6 * np.sqrt(np.mean(err_b**2))
    assert abs(float(err_q.mean())) < 1.0
    # a plain Gaussian of the same width flattens the cylinder by several mm
    gauss = cv2.GaussianBlur(noisy, (15, 15), 4.0)
    assert float((gauss - truth)[rows][:, centre].mean()) > 2.0


def test_no_fit_across_a_depth_edge() -> None:
    truth, cyl = _scene()
    rng = np.random.default_rng(1)
    noisy = (truth + rng.normal(0.0, 10.0, truth.shape)).astype(np.float32)
    valid = np.ones(truth.shape, bool)
    bilateral = np.asarray(cv2.bilateralFilter(noisy, 5, 30.0, 2.0), np.float32)
    smoothed, fitted = quadric_smooth(noisy, valid, bilateral, radius_px=7, sigma_px=4.0)
    edge_cols = np.flatnonzero(np.diff(cyl[0].astype(int)) != 0)
    near_edge = np.zeros(W, bool)
    for c in edge_cols:
        near_edge[max(c - 1, 0) : c + 3] = True
    assert not fitted[:, near_edge].any()  # those keep the fallback's value
    np.testing.assert_array_equal(smoothed[:, near_edge], bilateral[:, near_edge])
    # nowhere is a depth between the two surfaces made up
    between = (smoothed > truth[:, cyl[0]].max() + 60.0) & (smoothed < 2800.0 - 60.0)
    assert not between.any()
    # invalid pixels stay 0
    valid[50:60, 100:110] = False
    smoothed, _ = quadric_smooth(noisy, valid, bilateral)
    assert np.all(smoothed[50:60, 100:110] == 0)
