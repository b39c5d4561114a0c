"""Cameras for fusion: sources, errors, and undistortion against the camera model."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from calibration.camera import PinholeRadtan
from capture.reader import Take
from reconstruct.cameras import load_cameras
from reconstruct.errors import CameraSetupError
from reconstruct.undistort import DepthUndistorter
from reconstruct.volume import DEFAULT_VOLUME, CaptureVolume, volume_from_rig_config

from .conftest import SimTakes


def test_gt_cameras_match_the_manifest_intrinsics(sim_takes: SimTakes) -> None:
    take = Take.open(sim_takes.subject)
    cams = load_cameras(take, "gt")
    assert [c.camera_id for c in cams] == take.camera_ids
    for cam, stream in zip(cams, take.cameras, strict=True):
        assert stream.depth is not None
        np.testing.assert_allclose(cam.depth.K, stream.depth.K)
        np.testing.assert_allclose(cam.colour.K, stream.colour.K)
        # cameras stand on a ring 2.4 m from the stage centre, 1.3 m high, looking inwards
        c = cam.T_world_cam[:3, 3]
        assert np.hypot(c[0], c[1]) == pytest.approx(2.4, abs=1e-6) and c[2] == pytest.approx(1.3)
        assert np.dot(cam.T_world_cam[:3, 2][:2], -c[:2]) > 0


def test_take_without_poses_says_what_to_do(sim_takes: SimTakes) -> None:
    take = Take.open(sim_takes.subject)  # simulated takes carry no T_world_cam in the manifest
    with pytest.raises(CameraSetupError, match="--calib"):
        load_cameras(take, "take")
    with pytest.raises(CameraSetupError, match="neither"):
        load_cameras(take, "/no/such/calibration.yaml")


def test_take_without_ground_truth_refuses_calib_gt(sim_takes: SimTakes, tmp_path: Path) -> None:
    copy = tmp_path / "nogt"
    shutil.copytree(sim_takes.subject, copy)
    shutil.rmtree(copy / "gt")
    manifest = json.loads((copy / "take.json").read_text())
    manifest["gt"] = None
    (copy / "take.json").write_text(json.dumps(manifest))
    with pytest.raises(CameraSetupError, match="not a simulated take"):
        load_cameras(Take.open(copy), "gt")


def test_undistortion_moves_depth_to_the_pinhole_projection() -> None:
    """A depth patch drawn where the distorted model projects a point lands where the undistorted pinhole
    projects it, keeping its exact value (nearest neighbour, no blending with the 0 background)."""
    cam = PinholeRadtan.from_fov(640, 400, 80.0, (-0.08, 0.02, 0.0005, -0.0003, 0.0))
    und = DepthUndistorter(cam)
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-0.9, 0.9, 50), rng.uniform(-0.5, 0.5, 50), np.full(50, 1.0)])
    uv = cam.project(pts)
    depth = np.zeros((400, 640), np.uint16)
    for u, v in np.round(uv).astype(int):
        depth[max(v - 2, 0) : v + 3, max(u - 2, 0) : u + 3] = 2345
    out = und.depth(depth)
    assert out.shape == (und.height, und.width)
    assert set(np.unique(out)) <= {0, 2345}
    K = und.K
    assert K[0, 0] == cam.fx and K[1, 1] == cam.fy  # same focal lengths, larger canvas
    ideal = np.column_stack([K[0, 0] * pts[:, 0] + K[0, 2], K[1, 1] * pts[:, 1] + K[1, 2]])
    inside = (uv[:, 0] >= 3) & (uv[:, 0] <= 636) & (uv[:, 1] >= 3) & (uv[:, 1] <= 396)  # whole patch drawn
    assert inside.sum() > 30
    for u, v in np.round(ideal[inside]).astype(int):
        assert out[v, u] == 2345
    assert und.ray_x[200, 320] == pytest.approx((320 - K[0, 2]) / K[0, 0])


def test_undistorted_canvas_keeps_the_whole_field_of_view() -> None:
    """With strong barrel distortion (an Azure Kinect-like k1 = -0.31) every sensor pixel still lands inside
    the undistorted image."""
    cam = PinholeRadtan(640, 576, 503.0, 503.0, 332.8, 348.8, (-0.31, 0.11, 0.0, -0.0001, -0.019))
    und = DepthUndistorter(cam)
    assert und.width > 640 and und.height > 576
    out = und.depth(np.full((576, 640), 1000, np.uint16))
    corners = np.array([[0.0, 0.0], [639.0, 0.0], [0.0, 575.0], [639.0, 575.0], [320.0, 0.0], [0.0, 288.0]])
    xy = cam.undistort_to_normalized(corners)
    u = np.round(xy[:, 0] * und.K[0, 0] + und.K[0, 2]).astype(int)
    v = np.round(xy[:, 1] * und.K[1, 1] + und.K[1, 2]).astype(int)
    assert ((u >= 0) & (u < und.width) & (v >= 0) & (v < und.height)).all()
    assert (out[v, u] == 1000).all()
    # no sensor pixel is lost: the remapped image covers at least as many pixels as the sensor
    assert (out > 0).sum() >= 640 * 576


def test_capture_volume_defaults_and_limits() -> None:
    vol = volume_from_rig_config({}, [[2.4, 0.0, 1.3], [0.0, -2.4, 1.3]])
    assert vol == DEFAULT_VOLUME
    near = volume_from_rig_config({}, [[1.0, 0.0, 1.3]])
    assert near.radius_m == pytest.approx(0.7)
    given = volume_from_rig_config({"volume": {"radius_m": 0.5, "z_max_m": 2.0}}, None)
    assert given == CaptureVolume(radius_m=0.5, z_max_m=2.0)
    pts = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.005], [1.5, 0.0, 1.0], [0.0, 0.0, 2.5]])
    np.testing.assert_array_equal(DEFAULT_VOLUME.contains(pts), [True, False, False, False])
    with pytest.raises(CameraSetupError, match="volume"):
        volume_from_rig_config({"volume": {"radius_m": -1}}, None)


def test_calibration_file_gives_the_same_cameras(sim_takes: SimTakes, tmp_path: Path) -> None:
    """A calibration file (calibration/calibfile.py) holding the true colour intrinsics and poses yields the
    same fusion cameras as gt/ (depth = the colour lens scaled to the depth resolution)."""
    from calibration.calibfile import CalibrationFile, camera_entry, now_iso, save_calibration
    from calibration.models import Intrinsics

    take = Take.open(sim_takes.subject)
    gt = load_cameras(take, "gt")
    entries = {c.camera_id: camera_entry(Intrinsics.from_pinhole(c.colour), c.T_world_cam) for c in gt}
    cal = CalibrationFile(
        created=now_iso(), cameras=entries, reference_camera=gt[0].camera_id, world_frame="test", target={}
    )
    path = save_calibration(cal, tmp_path / "calib.yaml")
    from_file = load_cameras(take, str(path))
    for a, b in zip(gt, from_file, strict=True):
        assert a.camera_id == b.camera_id
        np.testing.assert_allclose(a.T_world_cam, b.T_world_cam, atol=1e-12)
        np.testing.assert_allclose(a.depth.K, b.depth.K, atol=1e-9)
        assert a.depth.dist == pytest.approx(b.depth.dist)
    missing = CalibrationFile(
        created=now_iso(),
        cameras={k: v for k, v in entries.items() if k != gt[0].camera_id},
        reference_camera=gt[1].camera_id,
        world_frame="test",
        target={},
    )
    path2 = save_calibration(missing, tmp_path / "partial.yaml")
    with pytest.raises(CameraSetupError, match=f"no camera '{gt[0].camera_id}'"):
        load_cameras(take, str(path2))


def test_manifest_poses_are_used_with_calib_take(sim_takes: SimTakes, tmp_path: Path) -> None:
    """A take recorded with a calibration carries T_world_cam per camera in take.json: --calib take uses it."""
    copy = tmp_path / "posed"
    shutil.copytree(sim_takes.subject, copy)
    gt = load_cameras(Take.open(copy), "gt")
    manifest = json.loads((copy / "take.json").read_text())
    for cam, g in zip(manifest["cameras"], gt, strict=True):
        cam["T_world_cam"] = g.T_world_cam.tolist()
    (copy / "take.json").write_text(json.dumps(manifest))
    cams = load_cameras(Take.open(copy), "take")
    for a, b in zip(cams, gt, strict=True):
        np.testing.assert_allclose(a.T_world_cam, b.T_world_cam)
        np.testing.assert_allclose(a.depth.K, b.depth.K)
    manifest["cameras"][0]["T_world_cam"] = np.diag([2.0, 1.0, 1.0, 1.0]).tolist()  # not a rotation
    (copy / "take.json").write_text(json.dumps(manifest))
    with pytest.raises(CameraSetupError, match="orthonormal"):
        load_cameras(Take.open(copy), "take")
