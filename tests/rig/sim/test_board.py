"""The simulated calibration board: trajectories, mesh, printed albedo, and render-then-detect accuracy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from pydantic import ValidationError

from calibration.camera import PinholeRadtan
from calibration.detect import detect_target
from calibration.target_io import load_target
from calibration.targets import AprilGridTarget
from calibration.transforms import apply_T, invert_T, look_at_T_world_cam
from rig.errors import SimulationError
from rig.sim.board import (
    BOARD_MOTION_ADAPTER,
    CalibrationBoard,
    CalibrationBoardConfig,
    CarriedBoardMotion,
    StaticBoardMotion,
)
from rig.sim.scene import SceneObject

TARGETS = Path(__file__).resolve().parents[3] / "configs" / "targets"
RING = np.array(
    [[0.0, -2.4, 1.3], [2.4, 0.0, 1.3], [0.0, 2.4, 1.3], [-2.4, 0.0, 1.3]]
)  # configs/rigs/sim-4cam
DT = 0.005


def _grid() -> AprilGridTarget:
    t = load_target(TARGETS / "aprilgrid-6x6.yaml")
    assert isinstance(t, AprilGridTarget)
    return t


@pytest.fixture(scope="module")
def carried() -> CalibrationBoard:
    return CalibrationBoard(_grid(), CarriedBoardMotion(seed=3, duration_s=60.0), camera_positions_m=RING)


def _normals(board: CalibrationBoard, T: np.ndarray) -> np.ndarray:
    """World direction (N, 3) the printed face looks towards."""
    return np.asarray(T[:, :3, :3] @ board.target.R_board_face[:, 2])


def _centres(board: CalibrationBoard, T: np.ndarray) -> np.ndarray:
    return np.asarray(T[:, :3, :3] @ board.target.centre_m + T[:, :3, 3])


# -- trajectories ---------------------------------------------------------------------------------------------
def test_carried_trajectory_is_smooth(carried: CalibrationBoard) -> None:
    t = np.arange(0.0, carried.trajectory.duration_s, DT)
    T = carried.T_world_board_many(t)
    p = _centres(carried, T)
    v = np.diff(p, axis=0) / DT
    speed = np.linalg.norm(v, axis=1)
    assert speed.max() < 2.5  # a person carrying a board
    assert np.abs(np.diff(v, axis=0)).max() < 0.1  # velocity has no jumps (C1; accelerations < 20 m/s^2)
    R = T[:, :3, :3]
    cos = (np.einsum("nij,nij->n", R[1:], R[:-1]) - 1.0) / 2.0
    omega = np.arccos(np.clip(cos, -1.0, 1.0)) / DT
    assert np.rad2deg(omega).max() < 250.0
    assert np.abs(np.diff(omega)).max() < 0.1  # angular speed has no jumps either (< 20 rad/s^2)
    assert np.allclose(np.linalg.det(R), 1.0) and np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9)


def test_carried_board_stays_in_the_volume(carried: CalibrationBoard) -> None:
    t = np.arange(0.0, carried.trajectory.duration_s, 0.05)
    T = carried.T_world_board_many(t)
    c = _centres(carried, T)
    radius = np.min(np.linalg.norm(RING[:, :2], axis=1)) - 0.6
    assert np.hypot(c[:, 0], c[:, 1]).max() <= radius + 1e-9
    lo, hi = carried.motion.height_range_m  # type: ignore[union-attr]
    assert lo - 1e-9 <= c[:, 2].min() and c[:, 2].max() <= hi + 1e-9
    x0, y0, x1, y1 = carried.target.outline_m
    outline = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]])
    corners_z = np.einsum("nij,kj->nki", T[:, :3, :3], outline)[..., 2] + T[:, None, 2, 3]
    assert corners_z.min() > 0.05  # never through the floor


def test_carried_board_holds_still_sometimes(carried: CalibrationBoard) -> None:
    holds = carried.held_intervals_s
    assert len(holds) >= 2
    assert sum(b - a for a, b in holds) > 0.05 * carried.trajectory.duration_s
    a, b = holds[0]
    T = carried.T_world_board_many(np.linspace(a, b, 20))
    np.testing.assert_allclose(T, np.broadcast_to(T[0], T.shape), atol=1e-12)
    assert carried.is_held_still(0.5 * (a + b))


def test_carried_board_faces_every_camera_at_varied_tilts_distances_and_speeds(
    carried: CalibrationBoard,
) -> None:
    t = np.arange(0.0, carried.trajectory.duration_s, 0.05)
    T = carried.T_world_board_many(t)
    n, c = _normals(carried, T), _centres(carried, T)
    to_cam = RING[None, :, :] - c[:, None, :]  # (T, C, 3)
    dist = np.linalg.norm(to_cam, axis=2)
    angle = np.rad2deg(np.arccos(np.clip(np.einsum("tk,tck->tc", n, to_cam) / dist, -1, 1)))
    best = angle.min(axis=1)
    assert np.all(angle.min(axis=0) < 20.0), "every camera is faced squarely at some point"
    assert np.percentile(best, 10) < 15.0 and np.percentile(best, 90) > 30.0, "tilts vary"
    assert best.max() < 80.0, "the board always roughly faces some camera"
    faced = dist[np.arange(len(t)), angle.argmin(axis=1)]
    assert faced.max() - faced.min() > 1.0, "distances vary"
    keys = carried.trajectory.times_s
    moves = np.linalg.norm(np.diff(carried.trajectory.positions_m, axis=0), axis=1) / np.diff(keys)
    moves = moves[moves > 0]
    assert moves.min() < 0.3 and moves.max() > 0.6, "speeds vary"


def test_trajectories_are_seeded() -> None:
    a = CalibrationBoard(_grid(), CarriedBoardMotion(seed=5, duration_s=20), camera_positions_m=RING)
    b = CalibrationBoard(_grid(), CarriedBoardMotion(seed=5, duration_s=20), camera_positions_m=RING)
    c = CalibrationBoard(_grid(), CarriedBoardMotion(seed=6, duration_s=20), camera_positions_m=RING)
    np.testing.assert_array_equal(a.T_world_board(7.3), b.T_world_board(7.3))
    assert not np.allclose(a.T_world_board(7.3), c.T_world_board(7.3))
    with pytest.raises(SimulationError, match="aim_at_m"):
        CalibrationBoard(_grid(), CarriedBoardMotion())
    own = CarriedBoardMotion(seed=5, duration_s=20, aim_at_m=tuple(map(tuple, RING)))
    np.testing.assert_array_equal(CalibrationBoard(_grid(), own).T_world_board(7.3), a.T_world_board(7.3))


def test_static_boards() -> None:
    floor = CalibrationBoard(_grid())  # lying face up on the floor
    ids, pts = floor.corners_world(3.0)
    assert len(ids) == 144
    np.testing.assert_allclose(pts[:, 2], 0.006, atol=1e-12)  # printed face up, 5 mm board on the floor
    np.testing.assert_allclose(floor.T_world_board(0.0), floor.T_world_board(10.0))
    assert floor.is_held_still(1.0)
    stand = CalibrationBoard(
        load_target(TARGETS / "charuco-5x7.yaml"),
        StaticBoardMotion(centre_m=(0.0, -1.0, 1.2), facing=(0.0, -1.0, 0.0), roll_deg=10.0),
    )
    T = stand.T_world_board(0.0)
    np.testing.assert_allclose(T[:3, :3] @ stand.target.R_board_face[:, 2], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3] @ stand.target.centre_m + T[:3, 3], [0.0, -1.0, 1.2], atol=1e-12)


# -- mesh and albedo -----------------------------------------------------------------------------------------
def test_mesh_matches_T_world_board(carried: CalibrationBoard) -> None:
    assert isinstance(carried, SceneObject)
    t = 11.7
    mesh = carried.mesh_at(t)
    assert mesh.antialias and mesh.name == "board" and mesh.triangles.shape == (12, 3)
    T = carried.T_world_board(t)
    x0, y0, x1, y1 = carried.target.outline_m
    outline = apply_T(T, [[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]])
    front = mesh.vertices_m[:4].astype(np.float64)
    d = np.linalg.norm(front[:, None, :] - outline[None, :, :], axis=2)
    assert d.min(axis=1).max() < 1e-6
    v0, v1, v2 = (front[mesh.triangles[0, k]] for k in range(3))
    normal = np.cross(v1 - v0, v2 - v0)
    face_n = T[:3, :3] @ carried.target.R_board_face[:, 2]
    np.testing.assert_allclose(normal / np.linalg.norm(normal), face_n, atol=1e-6)
    _ids, corners = carried.corners_world(t)
    np.testing.assert_allclose((corners - v0) @ face_n, 0.0, atol=1e-6)  # on the printed surface


def test_albedo_samples_the_pattern_at_ray_hits(carried: CalibrationBoard) -> None:
    """Rays cast by Open3D at known board points come back with that point's printed colour."""
    t = 4.2
    target = carried.target
    assert isinstance(target, AprilGridTarget)
    s, g = target.tag_size_m, target.gap_m
    board_pts = np.array(
        [
            [-g / 2, -g / 2, 0],  # the corner square at tag 0's corner 1 (bottom left): ink
            [s + g / 2, s / 2, 0],  # gap between tags 0 and 1: paper
            [s * 0.05, s * 0.05, 0],  # just inside tag 0 at corner 1: ink (border)
            [s * 0.35, s * 0.45, 0],  # a data bit
            [s * 0.65, s * 0.55, 0],  # another
            [-g - 0.01, 0.3, 0],  # margin: paper
        ]
    )
    T = carried.T_world_board(t)
    n = T[:3, :3] @ target.R_board_face[:, 2]
    world = apply_T(T, board_pts)
    mesh = carried.mesh_at(t)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices_m), o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    rays = np.concatenate([world + 0.5 * n, np.broadcast_to(-n, world.shape)], axis=1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    tri = ans["primitive_ids"].numpy().astype(np.int32)
    uv = ans["primitive_uvs"].numpy().astype(np.float32)
    assert np.all(tri < 2)  # the printed face
    np.testing.assert_allclose(carried.board_xy_at_hits(tri, uv), board_pts[:, :2], atol=2e-6)
    expected = 0.03 + (0.85 - 0.03) * target.sample(board_pts)
    albedo = mesh.albedo(tri, uv)
    np.testing.assert_allclose(albedo, np.repeat(expected[:, None], 3, axis=1), atol=1e-6)
    assert set(np.round(expected, 2)) == {0.03, 0.85}
    # from behind: the plain back of the board
    back = np.concatenate([world - 0.5 * n, np.broadcast_to(n, world.shape)], axis=1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(back))
    tri_b = ans["primitive_ids"].numpy().astype(np.int32)
    assert np.all(tri_b >= 2)
    np.testing.assert_allclose(mesh.albedo(tri_b, ans["primitive_uvs"].numpy()), 0.5)


# -- configs ---------------------------------------------------------------------------------------------------
def test_board_configs_validate() -> None:
    m = BOARD_MOTION_ADAPTER.validate_python({"kind": "carried", "seed": 3, "max_tilt_deg": 50})
    assert isinstance(m, CarriedBoardMotion) and m.seed == 3
    assert isinstance(BOARD_MOTION_ADAPTER.validate_python({"kind": "static"}), StaticBoardMotion)
    with pytest.raises(ValidationError, match="speed_range"):
        BOARD_MOTION_ADAPTER.validate_python({"kind": "carried", "speed_range_m_s": [1.0, 0.5]})
    with pytest.raises(ValidationError, match="extra"):
        BOARD_MOTION_ADAPTER.validate_python({"kind": "static", "centre": [0, 0, 0]})
    cfg = CalibrationBoardConfig.model_validate(
        {
            "name": "grid",
            "target": _grid().model_dump(mode="json"),
            "motion": {"kind": "carried", "seed": 1, "duration_s": 10},
        }
    )
    board = CalibrationBoard.from_config(cfg, camera_positions_m=RING)
    assert board.name == "grid" and board.target == _grid()
    assert CalibrationBoardConfig.model_validate(cfg.model_dump(mode="json")) == cfg


# -- render then detect ----------------------------------------------------------------------------------------
CAMERA = PinholeRadtan.from_fov(1280, 800, 75.0, dist=(-0.12, 0.03, 0.0005, -0.0003, 0.0))


def _render_detect_errors(
    board: CalibrationBoard, t: float, T_world_cam: np.ndarray, *, refine: bool = True
) -> tuple[int, np.ndarray]:
    """Renders the board alone, detects it, and returns the corner count and each corner's error (px)."""
    from rig.sim.render import render

    view = render([board.mesh_at(t)], CAMERA, T_world_cam)
    grey = view.rgb.mean(axis=2)
    grey8 = np.clip(np.round(255.0 * grey / np.percentile(grey, 99.9)), 0, 255).astype(np.uint8)
    det = detect_target(board.target, grey8, refine=refine)
    ids, world = board.corners_world(t)
    truth = CAMERA.project(apply_T(invert_T(T_world_cam), world))
    rows = np.searchsorted(ids, det.corner_ids)
    return len(det), np.linalg.norm(truth[rows] - det.image_points_px, axis=1)


@pytest.mark.parametrize(
    ("name", "distance_m", "roll_deg"), [("aprilgrid-6x6", 1.7, 20.0), ("charuco-5x7", 0.9, -30.0)]
)
def test_render_then_detect_static_tilted_board(name: str, distance_m: float, roll_deg: float) -> None:
    cam_pos = np.array([0.0, -2.4, 1.3])
    T_world_cam = look_at_T_world_cam(cam_pos, (0.0, 0.0, 1.1))
    centre = cam_pos + distance_m * np.array([0.25, 1.0, -0.1]) / np.linalg.norm([0.25, 1.0, -0.1])
    tilted = np.array([np.sin(np.deg2rad(40.0)), -np.cos(np.deg2rad(40.0)), 0.15])  # 40 deg off the camera
    board = CalibrationBoard(
        load_target(TARGETS / f"{name}.yaml"),
        StaticBoardMotion(centre_m=tuple(centre), facing=tuple(tilted), roll_deg=roll_deg),
    )
    found, err = _render_detect_errors(board, 0.0, T_world_cam)
    assert found == board.target.n_corners
    assert np.median(err) < 0.3 and np.percentile(err, 95) < 0.6, f"median {np.median(err):.3f} px"
    if board.target.kind == "aprilgrid":
        assert err.max() < 0.5  # no outliers: every tag corner refined on its edges and X junction


def test_render_then_detect_carried_board(carried: CalibrationBoard) -> None:
    """At the moment the carried grid faces cam0 best, cam0 finds it where the optics put it."""
    t = np.arange(0.0, carried.trajectory.duration_s, 0.1)
    T = carried.T_world_board_many(t)
    n, c = _normals(carried, T), _centres(carried, T)
    to_cam = RING[0] - c
    cos = np.einsum("tk,tk->t", n, to_cam) / np.linalg.norm(to_cam, axis=1)
    best = float(t[np.argmax(cos)])
    found, err = _render_detect_errors(carried, best, look_at_T_world_cam(RING[0], (0.0, 0.0, 0.95)))
    assert found >= 100
    assert np.median(err) < 0.3 and err.max() < 0.5


def test_aruco_corners_alone_are_off_on_kalibr_grids() -> None:
    """Why AprilGrid corners are refined: aruco's raw corners of tags touching corner squares are biased."""
    cam_pos = np.array([0.0, -2.4, 1.3])
    board = CalibrationBoard(_grid(), StaticBoardMotion(centre_m=(0.0, -0.7, 1.2), facing=(0.3, -1.0, 0.2)))
    found, raw = _render_detect_errors(board, 0.0, look_at_T_world_cam(cam_pos, (0, 0, 1.1)), refine=False)
    assert found == 144 and np.median(raw) > 0.7
