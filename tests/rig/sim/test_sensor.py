"""Measured sensor statistics match the models' parameters."""

from __future__ import annotations

import numpy as np
import pytest

from rig.sim.sensor import ColourSensorModel, StereoDepthModel


def test_depth_noise_grows_with_distance_squared_as_modelled() -> None:
    model = StereoDepthModel(edge_hole_prob=0.0, edge_flying_prob=0.0, random_hole_prob=0.0)
    rng = np.random.default_rng(1)
    step = 1.0 / (1 << model.subpixel_fraction_bits)
    for z in (1.0, 2.0, 3.0, 4.5):
        truth = np.full((400, 640), z, dtype=np.float32)
        mm = model.measure(truth, np.ones(truth.shape, bool), rng)
        err = mm.astype(np.float64) / 1000.0 - z
        # disparity noise plus the sub-pixel quantisation step (uniform), to first order in depth
        sigma_d = np.sqrt(model.disparity_sigma_px**2 + step**2 / 12.0)
        expected = z * z * sigma_d / (model.stereo_focal_px * model.baseline_m)
        expected = np.sqrt(expected**2 + (0.001**2) / 12.0)  # whole-millimetre output
        assert err.std() == pytest.approx(expected, rel=0.12), z
        assert abs(err.mean()) < 0.2 * expected + 0.0006


def test_depth_is_whole_millimetres_and_range_limited() -> None:
    model = StereoDepthModel(
        min_depth_m=0.5, max_depth_m=3.0, random_hole_prob=0.0, edge_hole_prob=0.0, edge_flying_prob=0.0
    )
    z = np.array([[0.3, 1.0, 2.0, 5.0, np.inf]], dtype=np.float32).repeat(50, axis=0)
    mm = model.measure(z, np.ones(z.shape, bool), np.random.default_rng(0))
    assert mm.dtype == np.uint16
    assert np.all(mm[:, 0] == 0) and np.all(mm[:, 3] == 0) and np.all(mm[:, 4] == 0)
    assert np.all(mm[:, 1] > 0) and np.all(mm[:, 2] > 0)


def test_occluded_pixels_are_holes_and_edges_fly() -> None:
    model = StereoDepthModel(random_hole_prob=0.0, edge_hole_prob=0.3, edge_flying_prob=0.5)
    z = np.full((200, 200), 3.0, dtype=np.float32)
    z[:, :100] = 1.5  # a depth edge down the middle
    visible = np.ones(z.shape, bool)
    visible[:, 100:104] = False  # the stereo shadow beside it
    mm = model.measure(z, visible, np.random.default_rng(2)).astype(np.float64) / 1000.0
    assert np.all(mm[:, 100:104] == 0)
    edge = mm[:, 99]  # the foreground pixel next to the jump (its 3x3 window sees both surfaces)
    flying = (edge > 1.6) & (edge < 2.9)
    holes = edge == 0
    assert 0.2 < holes.mean() < 0.42
    assert 0.35 < flying.mean() < 0.65
    interior = mm[:, 10:90]
    assert np.all(interior > 0)


def test_colour_exposure_scales_brightness_and_noise_is_shot_limited() -> None:
    grey = np.full((200, 200, 3), 0.2, dtype=np.float32)
    rng = np.random.default_rng(0)
    short = ColourSensorModel(exposure_us=2000).capture(grey, rng).astype(np.float64)
    long = ColourSensorModel(exposure_us=8000).capture(grey, rng).astype(np.float64)
    assert long.mean() > short.mean() + 30
    # relative noise falls with more light (shot noise), in linear terms
    lin = lambda img: ((img / 255.0 + 0.055) / 1.055) ** 2.4  # noqa: E731
    rel_short = lin(short).std() / lin(short).mean()
    rel_long = lin(long).std() / lin(long).mean()
    assert rel_long < rel_short
    clean = ColourSensorModel(exposure_us=8000, enabled_noise=False).capture(grey, rng)
    assert clean.std() == 0
