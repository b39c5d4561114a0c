"""TSDF fusion on a simulated take (4 cameras, clothed subject, the simulator's default depth noise) against
the simulator's ground truth."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from capture.reader import Take
from reconstruct.background import BackgroundModel, build_background
from reconstruct.cameras import FusionCamera, load_cameras
from reconstruct.evaluation import gt_mesh_path
from reconstruct.fusion import FusionResult, TSDFFusion, TSDFParams, upsample_depth, upsampled_K
from reconstruct.meshdata import read_mesh
from reconstruct.metrics import evaluate
from reconstruct.volume import CaptureVolume, volume_from_rig_config

from .conftest import SimTakes


class Rig:
    def __init__(self, takes: SimTakes) -> None:
        self.take = Take.open(takes.subject)
        self.cameras: list[FusionCamera] = load_cameras(self.take, "gt")
        self.background: BackgroundModel = build_background(Take.open(takes.empty), self.cameras)
        self.volume: CaptureVolume = volume_from_rig_config(
            self.take.manifest.rig_config, [c.T_world_cam[:3, 3] for c in self.cameras]
        )
        self.sync_set = self.take.sync_set(0)
        self.truth = read_mesh(gt_mesh_path(takes.subject, 0))

    def fuse(self, *, background: bool = True, volume: bool = True, **params: Any) -> FusionResult:
        fusion = TSDFFusion(
            self.cameras,
            TSDFParams(**params),
            self.volume if volume else None,
            self.background if background else None,
        )
        try:
            return fusion.fuse(self.sync_set)
        finally:
            fusion.close()


@pytest.fixture(scope="module")
def rig(sim_takes: SimTakes) -> Rig:
    return Rig(sim_takes)


@pytest.fixture(scope="module")
def default_result(rig: Rig) -> FusionResult:
    return rig.fuse(point_cloud=True)


@pytest.fixture(scope="module")
def plain_result(rig: Rig) -> FusionResult:
    """Fusion without carving and closing: each camera integrates only its own blocks."""
    return rig.fuse(carve_free_space=False, fill_unobserved=False)


@pytest.fixture(scope="module")
def default_metrics(rig: Rig, default_result: FusionResult) -> dict[str, Any]:
    return evaluate(default_result.mesh, rig.truth, n_samples=50_000)


def test_accuracy_against_ground_truth(default_metrics: dict[str, Any]) -> None:
    """The issue's goal: Chamfer <= 0.3 cm and F@1cm >= 0.95 against the truth's outer surface. Measured here:
    accuracy 0.284 cm, completeness 0.300, Chamfer 0.292 (with the clips' limb fit of docs/simulation.md; 0.264,
    0.314, 0.289 before it); about 2 % of the truth mesh's area lies inside the subject (the eyeballs, skin folds at
    joints, shoe and hair layers; 4.3 % before the fit, when skinned arms sank into the torso) and is not
    measured (reconstruct/solid.py). ~12 % of the true outer surface (top of head and shoulders, soles, inner
    limbs; bench_fusion_limits) is seen by no camera of this rig and is only closed along the carved hull
    (docs/reconstruction.md)."""
    m = default_metrics
    assert 0.01 < m["truth_buried_share"] < 0.05
    assert m["chamfer_cm"] <= 0.3  # the goal
    assert m["fscore@1cm"] >= 0.95  # the goal
    assert m["accuracy_cm"] < 0.3
    assert m["precision@1cm"] > 0.97
    assert m["fscore@2cm"] > 0.97
    assert m["completeness@1cm"] > 0.93
    assert m["normal_consistency"] > 0.8


def test_relaxing_the_closed_voxels_gains_accuracy(rig: Rig, default_metrics: dict[str, Any]) -> None:
    """The closing's +-1 voxels put the closed surface on voxel faces with a step where it meets the seen
    surface; relaxing them (close_smoothing, 5 Jacobi iterations) lets it lie between voxels. Measured here:
    accuracy 0.292 -> 0.264 cm, completeness unchanged (0.3135 both), normal consistency 0.824 -> 0.834."""
    assert TSDFParams().close_smoothing == 5
    off = evaluate(rig.fuse(close_smoothing=0).mesh, rig.truth, n_samples=50_000)
    assert default_metrics["accuracy_cm"] < off["accuracy_cm"] - 0.015
    assert default_metrics["completeness_cm"] < off["completeness_cm"] + 0.005
    assert default_metrics["normal_consistency"] > off["normal_consistency"] + 0.005


def test_depth_upsampling_removes_nearest_pixel_rounding(rig: Rig, default_metrics: dict[str, Any]) -> None:
    """Open3D reads each voxel's nearest pixel: at the depth's own resolution that rounding is a systematic error
    on slanted surfaces. Measured here: accuracy 0.30 -> 0.26 cm, Chamfer 0.32 -> 0.29 cm with 2x upsampling."""
    assert TSDFParams().depth_upsample == 2
    nearest = evaluate(rig.fuse(depth_upsample=1).mesh, rig.truth, n_samples=50_000)
    assert default_metrics["accuracy_cm"] < nearest["accuracy_cm"] - 0.02
    assert default_metrics["chamfer_cm"] < nearest["chamfer_cm"] - 0.01


def test_upsample_depth_interpolates_surfaces_only() -> None:
    """Bilinear on a smooth slanted surface (values where the upsampled K puts them), nearest at a depth step,
    at holes (0) and at known-empty pixels (far): no depth between two surfaces is made up."""
    far = 8500
    v, u = np.mgrid[0:40, 0:60].astype(np.float64)
    ramp = 2000.0 + 10.0 * u + 4.0 * v  # a plane seen obliquely, mm
    depth = np.round(ramp).astype(np.uint16)
    depth[:, 40:] = 1200  # a nearer surface: a 400+ mm step
    depth[5, 5] = 0  # a hole
    depth[30:, :10] = far  # known empty
    up = upsample_depth(depth, 2, far, 0.03)
    assert up.shape == (80, 120)
    K = np.array([[500.0, 0.0, 30.0], [0.0, 500.0, 20.0], [0.0, 0.0, 1.0]])
    K2 = upsampled_K(K, 2)
    # a ray through original pixel (u, v) goes through upsampled pixel (2u + 0.5, 2v + 0.5)
    np.testing.assert_allclose(K2[:2, :2], 2 * K[:2, :2])
    np.testing.assert_allclose(K2[:2, 2], 2 * K[:2, 2] + 0.5)
    # interior of the plane: the plane at the upsampled pixel centres (rounded to mm)
    uu, vv = np.meshgrid(np.arange(120), np.arange(80))
    expect = 2000.0 + 10.0 * (uu - 0.5) / 2.0 + 4.0 * (vv - 0.5) / 2.0
    inner = (uu >= 20) & (uu < 70) & (vv >= 16) & (vv < 56)
    assert np.abs(up[inner].astype(np.float64) - expect[inner]).max() <= 1.0
    # around the step only the two surfaces' own values
    band = up[:, 76:84]
    assert np.all((band == 1200) | (band >= 2300))
    assert not np.any((up > 1200) & (up < 2000))
    # hole and empty pixels stay what they were, as 2x2 blocks
    assert np.all(up[10:12, 10:12] == 0)
    assert np.all(up[60:, :20] == far)
    assert upsample_depth(depth, 1, far, 0.03) is depth


def test_mesh_is_the_subject_inside_the_capture_volume(rig: Rig, default_result: FusionResult) -> None:
    mesh = default_result.mesh
    assert mesh.n_triangles > 50_000
    lo, hi = mesh.vertices_m.min(axis=0), mesh.vertices_m.max(axis=0)
    tlo, thi = rig.truth.vertices_m.min(axis=0), rig.truth.vertices_m.max(axis=0)
    np.testing.assert_allclose(lo, tlo, atol=0.03)
    np.testing.assert_allclose(hi, thi, atol=0.03)
    # the depth is cut to the volume (its floor cut 1.5 cm up); the closing fills the feet down to the floor
    # (z = 0), and the fused surface reaches at most one truncation distance beyond the volume: no floor
    p = TSDFParams()
    band = p.trunc_voxels * p.voxel_size_m
    v = rig.volume
    to_floor = v.model_copy(update={"z_min_m": 0.0})
    grown = v.model_copy(update={"z_min_m": -band, "radius_m": v.radius_m + band})
    assert to_floor.contains(mesh.vertices_m).mean() > 0.99
    assert grown.contains(mesh.vertices_m).all()
    assert mesh.vertices_m[:, 2].min() > -0.002
    # small components are gone: everything is one body
    assert mesh.without_small_components(1, 0.0).n_triangles == mesh.n_triangles


def test_without_background_and_volume_cut_the_stage_comes_along(
    rig: Rig, default_metrics: dict[str, Any]
) -> None:
    coarse: dict[str, Any] = {"voxel_size_m": 0.02, "carve_free_space": False, "fill_unobserved": False}
    raw = rig.fuse(background=False, volume=False, **coarse)
    cut = rig.fuse(**coarse)
    assert raw.mesh.surface_area_m2() > 5 * cut.mesh.surface_area_m2()  # floor and backdrop
    m = evaluate(raw.mesh, rig.truth, n_samples=20_000)
    assert m["precision@2cm"] < 0.3 < default_metrics["precision@2cm"]


def test_background_model_alone_removes_the_floor(rig: Rig) -> None:
    """Background removal without any volume cut keeps the subject and drops nearly all of the stage."""
    only_bg = rig.fuse(volume=False)
    m = evaluate(only_bg.mesh, rig.truth, n_samples=20_000)
    assert m["precision@2cm"] > 0.9


def test_open3d_default_weight_threshold_loses_the_surface(rig: Rig, plain_result: FusionResult) -> None:
    """ANCHORS' trap: extract_triangle_mesh defaults to weight_threshold=3, but a surface voxel of a 4-camera
    rig is seen by 1-2 cameras; our default (0.5) keeps it."""
    assert TSDFParams().weight_threshold < 1.0
    strict = rig.fuse(weight_threshold=3.0, carve_free_space=False, fill_unobserved=False)
    assert strict.mesh.n_triangles < 0.2 * plain_result.mesh.n_triangles


def test_free_space_carving_closes_unseen_surface(
    rig: Rig, default_metrics: dict[str, Any], plain_result: FusionResult
) -> None:
    """Measured here: completeness 0.48 -> 0.31 cm, recall@1cm 0.88 -> 0.96 against fusion without carving and
    closing; without the closing (carving only) 0.35 cm."""
    plain = evaluate(plain_result.mesh, rig.truth, n_samples=50_000)
    assert default_metrics["completeness_cm"] < plain["completeness_cm"] - 0.1
    assert default_metrics["recall@1cm"] > plain["recall@1cm"] + 0.05
    unclosed = evaluate(rig.fuse(fill_unobserved=False).mesh, rig.truth, n_samples=50_000)
    assert default_metrics["completeness_cm"] < unclosed["completeness_cm"] - 0.02


def test_depth_edge_dropouts_beside_empty_pixels_carve(rig: Rig, default_metrics: dict[str, Any]) -> None:
    """Stereo drops pixels along depth edges: if they said nothing, narrow gaps (arm and torso, the legs) would
    never be seen empty and the closing would fill them. Measured here: accuracy 0.44 cm (Chamfer 0.38) with
    carve_holes_px=0, 0.26 (0.29) with the default 3."""
    assert TSDFParams().carve_holes_px == 3
    no_holes = evaluate(rig.fuse(carve_holes_px=0).mesh, rig.truth, n_samples=50_000)
    assert default_metrics["accuracy_cm"] < no_holes["accuracy_cm"] - 0.12
    assert default_metrics["chamfer_cm"] < no_holes["chamfer_cm"] - 0.06


def test_vertex_colours_come_from_the_colour_images(rig: Rig, default_result: FusionResult) -> None:
    """Project the fused vertices back into each camera where they are the visible surface: the vertex colour
    matches the (undistorted, RGB) colour pixel there."""
    mesh = default_result.mesh
    assert mesh.colours_rgb is not None
    fusion = TSDFFusion(rig.cameras, TSDFParams(), rig.volume, rig.background)
    diffs = []
    for cam in rig.cameras:
        frame = rig.sync_set[cam.camera_id]
        assert frame.colour_bgr is not None and frame.depth_mm is not None
        und = fusion._cams[cam.camera_id].undistort
        rgb = und.colour(frame.colour_bgr).astype(np.float64)
        depth = fusion.clean_depth(cam.camera_id, frame.depth_mm).astype(np.float64) / 1000.0
        T_cam_world = np.linalg.inv(cam.T_world_cam)
        pc = mesh.vertices_m @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        K = und.K
        u = np.round(K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]).astype(int)
        v = np.round(K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]).astype(int)
        ok = (pc[:, 2] > 0) & (u >= 0) & (u < und.width) & (v >= 0) & (v < und.height)
        ok[ok] &= np.abs(depth[v[ok], u[ok]] - pc[ok, 2]) < 0.01
        diffs.append(np.abs(rgb[v[ok], u[ok]] - mesh.colours_rgb[ok]).mean(axis=1))
    fusion.close()
    d = np.concatenate(diffs)
    assert d.size > 20_000
    assert np.median(d) < 12.0


def test_closed_surface_takes_the_colours_of_what_the_cameras_saw(
    default_result: FusionResult, plain_result: FusionResult
) -> None:
    """The patches the closing makes (top of the head, soles, gaps no camera saw) have no camera colour: their
    vertices take the nearest observed vertex's, so none is left black (a fused voxel's colour starts at 0)."""
    mesh = default_result.mesh
    assert mesh.colours_rgb is not None
    plain = plain_result.mesh
    assert mesh.n_vertices > 1.05 * plain.n_vertices  # the closing did add surface
    assert plain.colours_rgb is not None
    dark = (mesh.colours_rgb.max(axis=1) < 8).mean()
    assert dark <= max(1e-3, 2 * (plain.colours_rgb.max(axis=1) < 8).mean())


def test_fused_point_cloud_lies_on_the_surface(rig: Rig, default_result: FusionResult) -> None:
    from reconstruct.metrics import SurfaceQuery

    pts = default_result.points_m
    assert pts is not None and default_result.points_rgb is not None
    assert len(pts) == len(default_result.points_rgb) > 20_000
    assert rig.volume.contains(pts).mean() > 0.999  # subject points only, no 'empty space' markers
    d, _ = SurfaceQuery(rig.truth).closest(pts)
    assert np.median(d) < 0.005


def test_cameras_missing_from_a_sync_set_are_skipped(rig: Rig) -> None:
    fusion = TSDFFusion(rig.cameras, TSDFParams(), rig.volume, rig.background)
    partial = {k: v for k, v in rig.sync_set.items() if k != rig.cameras[0].camera_id}
    result = fusion.fuse(partial)
    fusion.close()
    assert result.stats["cameras"] == len(rig.cameras) - 1
    assert result.mesh.n_triangles > 10_000


def _two_block_grid(
    offset: tuple[int, int, int], r: int = 4
) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray]:
    """A grid with block A at the origin and block B beside it at ``offset``; A observed (weight 1), B not."""
    import open3d as o3d
    import open3d.core as o3c

    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=(o3c.SizeVector([1]), o3c.SizeVector([1]), o3c.SizeVector([3])),
        voxel_size=0.01,
        block_resolution=r,
        block_count=16,
    )
    keys = np.array([[0, 0, 0], list(offset)], dtype=np.int32)
    buf, _ = grid.hashmap().activate(o3c.Tensor.from_numpy(keys))
    idx = buf.numpy().astype(np.int64)
    for name in ("tsdf", "weight", "color"):
        grid.attribute(name).numpy()[idx] = 0.0
    grid.attribute("weight").numpy()[idx[0]] = 1.0
    return grid, idx, grid.attribute("tsdf").numpy(), grid.attribute("weight").numpy()


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_closed_voxels_relax_towards_their_neighbours_across_block_borders(axis: int) -> None:
    """Block B (closed: inside, -1) touches block A (seen: +0.5) along one axis. One Jacobi iteration gives B's
    voxels on the shared face the mean of their 6 neighbours - one of them in A - and leaves the rest of B and all
    of A as they were; with free B voxels and a negative A, many iterations never take them below the floor."""
    from reconstruct.fusion import FREE_FLOOR, _close

    r = 4
    offset = [0, 0, 0]
    offset[axis] = 1
    grid, idx, tsdf, weight = _two_block_grid((offset[0], offset[1], offset[2]), r)
    tsdf[idx[0]] = 0.5
    carved = np.zeros((2, r**3), dtype=bool)
    _close(grid, idx, carved, 0.5, True, None, 0.01, 1)
    a, b = tsdf[idx[0], ..., 0], tsdf[idx[1], ..., 0]  # [z, y, x]
    np.testing.assert_array_equal(a, 0.5)
    face = [slice(1, r - 1)] * 3  # interior of the face: 6 neighbours each
    face[2 - axis] = 0  # B's plane that touches A (arrays are [z, y, x], keys (x, y, z))
    np.testing.assert_allclose(b[tuple(face)], (0.5 - 5.0) / 6.0, rtol=1e-6)
    deeper = [slice(1, r - 1)] * 3
    deeper[2 - axis] = 1
    np.testing.assert_array_equal(b[tuple(deeper)], -1.0)
    assert np.all(weight[idx[1]] == 1.5)  # closed voxels count for marching cubes

    grid, idx, tsdf, weight = _two_block_grid((offset[0], offset[1], offset[2]), r)
    tsdf[idx[0]] = -1.0
    carved = np.zeros((2, r**3), dtype=bool)
    carved[1] = True  # B: a camera saw through it
    _close(grid, idx, carved, 0.5, True, None, 0.01, 50)
    b = tsdf[idx[1], ..., 0]
    assert b.min() == pytest.approx(float(FREE_FLOOR)) and b.max() < 1.0
    np.testing.assert_array_equal(tsdf[idx[0]], -1.0)


@pytest.mark.parametrize(
    "params",
    [
        {},
        {"close_smoothing": 0},
        {"carve_free_space": False, "fill_unobserved": False},
        {"depth_upsample": 1},
    ],
    ids=["defaults", "no-relaxing", "no-carving", "no-upsampling"],
)
def test_compiled_engine_is_open3d_voxel_for_voxel(rig: Rig, params: dict[str, Any]) -> None:
    """engine 'numba' (one pass over the voxels for every camera, carving and closing) and engine 'open3d'
    (VoxelBlockGrid integrate per camera, the closing in NumPy, Open3D's marching cubes) build the same TSDF:
    the same vertices to float rounding, the same number of triangles (the two marching cubes tables
    triangulate a cube's polygon differently, so triangles are not compared one by one), the same colours
    where a camera saw them."""
    from scipy.spatial import cKDTree

    fast = rig.fuse(engine="numba", **params).mesh
    ref = rig.fuse(engine="open3d", **params).mesh
    assert fast.n_vertices == ref.n_vertices > 50_000
    assert fast.n_triangles == ref.n_triangles
    d, j = cKDTree(ref.vertices_m).query(fast.vertices_m)
    assert d.max() < 1e-6
    assert np.unique(j).size == ref.n_vertices
    assert fast.colours_rgb is not None and ref.colours_rgb is not None
    diff = np.abs(fast.colours_rgb.astype(int) - ref.colours_rgb[j]).max(axis=1)
    # all but the closing's patches (~14 % of the vertices): their colour comes along the mesh's edges, which
    # the two tables' different diagonals change for about one in ten of them
    assert np.mean(diff <= 1) > 0.97


@pytest.mark.parametrize("engine", ["numba", "open3d"])
def test_an_empty_stage_gives_an_empty_mesh_and_a_blind_camera_is_left_out(rig: Rig, engine: str) -> None:
    """A sync set where no camera sees any surface (everyone left the stage) fuses to an empty mesh, not an
    Open3D error ("No block is touched"); a camera that sees nothing adds no blocks, and the others still fuse."""
    import dataclasses

    fusion = TSDFFusion(rig.cameras, TSDFParams(engine=engine), rig.volume, rig.background)
    try:
        blank = {
            cid: dataclasses.replace(f, depth_mm=np.zeros_like(f.depth_mm)) for cid, f in rig.sync_set.items()
        }
        empty = fusion.fuse(blank)
        assert empty.mesh.n_triangles == 0 and empty.stats["blocks"] == 0
        assert empty.mesh.colours_rgb is not None and empty.mesh.colours_rgb.shape == (0, 3)
        first = rig.cameras[0].camera_id
        one_blind = {**rig.sync_set, first: blank[first]}
        partial = fusion.fuse(one_blind)
        assert 0 < partial.stats["blocks"] < fusion.fuse(rig.sync_set).stats["blocks"]
        assert partial.mesh.n_triangles > 50_000
    finally:
        fusion.close()
