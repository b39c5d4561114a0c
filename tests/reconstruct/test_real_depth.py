"""Fusion on real depth: an Azure Kinect recording (../shared/data/real/azure-kinect-mkv, imported through
capture's importer). Depth there is in the depth camera's own geometry with a strong lens (k1 ~ -0.31), so this
checks undistortion and integration against an independent back-projection of the raw pixels through the
camera model (Newton inversion of the distortion, not OpenCV's map)."""

from __future__ import annotations

import numpy as np
import pytest

from capture.reader import Take
from reconstruct.cameras import FusionCamera, model_from_K
from reconstruct.fusion import TSDFFusion, TSDFParams
from reconstruct.metrics import SurfaceQuery, sample_surface
from tests.conftest import real_data_dir

REAL = real_data_dir()
# a cluttered room, not a subject on a stage: no volume, no carving, keep every component
PLAIN = TSDFParams(
    voxel_size_m=0.01,
    colour=False,
    carve_free_space=False,
    fill_unobserved=False,
    bilateral_px=0,
    min_component_triangles=0,
    min_component_share=0.0,
)
MKV = None if REAL is None else REAL / "azure-kinect-mkv"


@pytest.fixture(scope="module")
def k4a_take(tmp_path_factory: pytest.TempPathFactory) -> Take:
    if MKV is None or not (MKV / "recording.mkv").is_file():
        pytest.skip("real data not present (../shared/data/real/azure-kinect-mkv)")
    from capture.importers.azure import import_azure_kinect_mkv

    root = tmp_path_factory.mktemp("real")
    import_azure_kinect_mkv(MKV / "recording.mkv", root, "k4a", calibration_json=MKV / "calibration.json")
    return Take.open(root / "k4a")


def test_fused_surface_agrees_with_the_raw_real_depth(k4a_take: Take) -> None:
    stream = k4a_take.cameras[0]
    assert stream.depth is not None
    depth_model = model_from_K(stream.depth.width, stream.depth.height, stream.depth.K, stream.depth.dist)
    cam = FusionCamera(stream.camera_id, depth_model, depth_model, np.eye(4))
    params = PLAIN
    fusion = TSDFFusion([cam], params)
    sync_set = next(iter(k4a_take.sync_sets()))
    frame = sync_set[stream.camera_id]
    assert frame.depth_mm is not None
    result = fusion.fuse(sync_set)
    fusion.close()
    mesh = result.mesh
    assert mesh.n_triangles > 10_000

    # the raw pixels, back-projected through the camera model itself
    valid = (frame.depth_mm > 0) & (frame.depth_mm < params.depth_max_m * 1000)
    rays = depth_model.pixel_rays()[valid]
    pts = rays * (frame.depth_mm[valid].astype(np.float64) / 1000.0)[:, None]
    rng = np.random.default_rng(0)
    pts = pts[rng.choice(len(pts), size=min(20_000, len(pts)), replace=False)]
    d_data_to_mesh, _ = SurfaceQuery(mesh).closest(pts)
    assert np.median(d_data_to_mesh) < 0.005  # half a voxel: the mesh runs through the measured points
    assert np.mean(d_data_to_mesh < 0.02) > 0.97  # periphery included (measured: 0.99)

    # and the mesh stays on the data (reconstruction -> data points, via a kd-tree of the dense points)
    from scipy.spatial import cKDTree

    dense = depth_model.pixel_rays()[valid] * (frame.depth_mm[valid].astype(np.float64) / 1000.0)[:, None]
    samples, _ = sample_surface(mesh, 20_000, seed=0)
    d_mesh_to_data, _ = cKDTree(dense).query(samples)
    assert np.median(d_mesh_to_data) < 0.01


def test_wrong_distortion_is_visible(k4a_take: Take) -> None:
    """The same check fails when the distortion is ignored: the test can tell a right model from a wrong one."""
    stream = k4a_take.cameras[0]
    assert stream.depth is not None
    right = model_from_K(stream.depth.width, stream.depth.height, stream.depth.K, stream.depth.dist)
    wrong = model_from_K(stream.depth.width, stream.depth.height, stream.depth.K, [0.0] * 5)
    params = PLAIN
    fusion = TSDFFusion([FusionCamera(stream.camera_id, wrong, wrong, np.eye(4))], params)
    sync_set = next(iter(k4a_take.sync_sets()))
    mesh = fusion.fuse(sync_set).mesh
    fusion.close()
    frame = sync_set[stream.camera_id]
    assert frame.depth_mm is not None
    valid = (frame.depth_mm > 0) & (frame.depth_mm < params.depth_max_m * 1000)
    pts = right.pixel_rays()[valid] * (frame.depth_mm[valid].astype(np.float64) / 1000.0)[:, None]
    pts = pts[np.random.default_rng(0).choice(len(pts), size=min(20_000, len(pts)), replace=False)]
    d, _ = SurfaceQuery(mesh).closest(pts)
    assert np.mean(d < 0.02) < 0.8
