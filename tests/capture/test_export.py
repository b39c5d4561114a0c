"""Exports: COLMAP and nerfstudio writers (read back independently), PLY against the simulator's true surface,
images -> folder import round trip (bit for bit)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pycolmap
import pytest

from calibration.camera import PinholeRadtan
from calibration.errors import CalibrationError
from calibration.interchange import CameraView, nerfstudio_transforms, read_colmap, write_colmap
from calibration.transforms import apply_T, invert_T, look_at_T_world_cam
from capture.errors import TakeFormatError
from capture.export import (
    export_colmap,
    export_images,
    export_nerfstudio,
    export_ply,
)
from capture.geometry import CameraGeometry, TakeGeometry, backproject
from capture.importers import import_folder
from capture.reader import Take
from capture.verify import verify
from tests.conftest import two_camera_config


@pytest.fixture(scope="module")
def sim_take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from rig.config import load_rig_config
    from rig.sim.simtake import write_sim_take

    tmp = tmp_path_factory.mktemp("simtake")
    config = two_camera_config(tmp)
    write_sim_take(load_rig_config(config), tmp / "takes", "sim", "subject", 2, base_dir=config.parent)
    return tmp / "takes" / "sim"


def _views() -> list[CameraView]:
    a = PinholeRadtan(640, 480, 500.0, 505.0, 321.3, 238.7, (-0.1, 0.02, 0.001, -0.0005, 0.0))
    b = PinholeRadtan(800, 600, 610.0, 612.0, 401.0, 297.5, (0.05, -0.01, 0.0, 0.0, 0.003))  # k3: FULL_OPENCV
    Ta = look_at_T_world_cam((0.0, -2.5, 1.4), (0.0, 0.0, 1.0))
    Tb = look_at_T_world_cam((2.2, 0.3, 1.1), (0.0, 0.1, 0.9), roll_deg=12.0)
    return [
        CameraView("a/000000.jpg", a, Ta, "a", "depth/a/000000.png"),
        CameraView("b/000000.jpg", b, Tb, "b"),
        CameraView("a/000001.jpg", a, Ta, "a"),
    ]


def test_colmap_files_read_back_by_pycolmap(tmp_path: Path) -> None:
    views = _views()
    write_colmap(views, tmp_path, text=True)
    rec = pycolmap.Reconstruction(str(tmp_path))
    assert rec.num_cameras() == 2 and rec.num_images() == 3  # views of one camera share it
    assert {c.model.name for c in rec.cameras.values()} == {"OPENCV", "FULL_OPENCV"}
    point = np.array([[0.1, 0.05, 1.0]])
    for v in views:
        im = rec.find_image_with_name(v.name)
        assert im is not None
        np.testing.assert_allclose(np.asarray(im.projection_center()), v.T_world_cam[:3, 3], atol=1e-9)
        # the same world point lands on the same pixel in COLMAP (+0.5: its pixel centres) and in rigcap
        p_cam = apply_T(invert_T(v.T_world_cam), point)
        uv_colmap = np.asarray(rec.cameras[im.camera_id].img_from_cam(p_cam), dtype=np.float64)
        np.testing.assert_allclose(uv_colmap, np.asarray(v.camera.project(p_cam) + 0.5), atol=1e-6)
    back = read_colmap(tmp_path)
    assert [v.name for v in back] == [v.name for v in views]
    for got, want in zip(back, views, strict=True):
        np.testing.assert_allclose(got.T_world_cam, want.T_world_cam, atol=1e-9)
        np.testing.assert_allclose(got.camera.K, want.camera.K, atol=1e-9)
        np.testing.assert_allclose(got.camera.dist, want.camera.dist, atol=1e-12)


def test_nerfstudio_transform_is_opengl_camera_to_world() -> None:
    views = _views()
    body = nerfstudio_transforms(views)
    assert body["camera_model"] == "OPENCV" and len(body["frames"]) == 3
    world = np.array([0.2, -0.1, 1.2])
    for v, f in zip(views, body["frames"], strict=True):
        assert {
            "file_path",
            "transform_matrix",
            "fl_x",
            "fl_y",
            "cx",
            "cy",
            "w",
            "h",
            "k1",
            "k2",
            "p1",
            "p2",
        } <= set(f)
        assert f["w"] == v.camera.width and f["h"] == v.camera.height
        c2w = np.asarray(f["transform_matrix"])
        np.testing.assert_allclose(c2w[:3, 3], v.T_world_cam[:3, 3])  # camera centre
        # OpenGL camera: the point is in front at -z, image y is up: u = fx x/-z + cx, v = -fy y/-z + cy
        x, y, z = (invert_T(c2w) @ np.append(world, 1.0))[:3]
        assert z < 0
        uv_ns = np.array([f["fl_x"] * x / -z + f["cx"], -f["fl_y"] * y / -z + f["cy"]])
        pinhole = PinholeRadtan(
            v.camera.width, v.camera.height, v.camera.fx, v.camera.fy, v.camera.cx, v.camera.cy
        )
        uv_cv = pinhole.project(apply_T(invert_T(v.T_world_cam), world[None]))[0]
        np.testing.assert_allclose(uv_ns, uv_cv + 0.5, atol=1e-9)
    assert body["frames"][0]["depth_file_path"] == "depth/a/000000.png"
    assert "depth_file_path" not in body["frames"][1]


def test_interchange_refuses_bad_views() -> None:
    v = _views()[0]
    with pytest.raises(CalibrationError, match="unique"):
        nerfstudio_transforms([v, v])
    with pytest.raises(CalibrationError, match="rigid"):
        nerfstudio_transforms([CameraView("x.jpg", v.camera, np.eye(4) * 2, "a")])
    with pytest.raises(CalibrationError, match="no camera views"):
        write_colmap([], Path("/nonexistent"))


def test_ply_matches_the_true_surface(sim_take: Path, tmp_path: Path) -> None:
    take = Take.open(sim_take)
    summary = export_ply(take, tmp_path, geometry=TakeGeometry.from_gt(take), stride=2)
    assert len(summary["files"]) == 2
    for f in summary["files"]:
        ti = int(Path(f).stem.split("_")[1])
        mesh = o3d.io.read_triangle_mesh(sim_take / "gt" / f"subject_{ti:04d}.ply")
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        pc = o3d.io.read_point_cloud(f)
        pts = np.asarray(pc.points, dtype=np.float32)
        assert pc.has_colors() and len(pts) > 50_000
        d = scene.compute_distance(o3d.core.Tensor.from_numpy(pts)).numpy()
        on_subject = d < 0.05  # the rest is floor and backdrop
        assert on_subject.sum() > 3_000
        assert np.median(d[on_subject]) < 0.01, np.median(d[on_subject])


def test_backprojection_through_a_depth_to_colour_transform() -> None:
    """A plane 2 m in front of an offset depth camera lands where the colour camera sees it."""
    colour = PinholeRadtan(320, 240, 300.0, 300.0, 160.0, 120.0, (-0.05, 0.01, 0.0, 0.0, 0.0))
    depth_cam = PinholeRadtan(160, 120, 150.0, 150.0, 80.0, 60.0, (0.1, 0.0, 0.0, 0.0, 0.0))
    T_colour_depth = np.eye(4)
    T_colour_depth[:3, 3] = (0.05, 0.0, 0.0)
    depth = np.full((120, 160), 2000, np.uint16)
    bgr = np.zeros((240, 320, 3), np.uint8)
    bgr[:, :, 2] = (np.arange(320) // 2).astype(np.uint8)[None, :]  # red channel encodes the column
    pts, rgb = backproject(depth, CameraGeometry(colour, depth_cam, None, T_colour_depth), bgr)
    np.testing.assert_allclose(pts[:, 2], 2.0, atol=1e-9)  # z-depth kept through distortion and translation
    uv = colour.project(pts)
    inside = (uv[:, 0] > 1) & (uv[:, 0] < 318)
    np.testing.assert_array_equal(rgb[inside, 0], np.rint(uv[inside, 0]).astype(int) // 2)


def test_colmap_and_nerfstudio_exports_of_a_simulated_take(sim_take: Path, tmp_path: Path) -> None:
    take = Take.open(sim_take)
    geo = TakeGeometry.from_gt(take)
    s = export_colmap(take, tmp_path / "colmap", sync_set=1, geometry=geo)
    rec = pycolmap.Reconstruction(s["sparse"])
    frames = take.sync_set(1)
    assert rec.num_images() == 2
    for cid, fr in frames.items():
        im = rec.find_image_with_name(f"{cid}/000001.jpg")
        T = geo.cameras[cid].T_world_cam
        assert im is not None and T is not None
        np.testing.assert_allclose(np.asarray(im.projection_center()), T[:3, 3], atol=1e-9)
        assert (tmp_path / "colmap" / "images" / cid / "000001.jpg").read_bytes() == fr.colour_data
    ns = export_nerfstudio(take, tmp_path / "ns", geometry=geo)  # default: the first sync set
    body = json.loads((tmp_path / "ns" / "transforms.json").read_text())
    assert ns["depth_images"] == 2 and len(body["frames"]) == 2
    first = take.sync_set(take.trigger_indices()[0])
    for f in body["frames"]:
        depth = cv2.imread(str(tmp_path / "ns" / f["depth_file_path"]), cv2.IMREAD_UNCHANGED)
        cid = f["file_path"].split("/")[0]
        want = first[cid].depth_mm
        assert depth is not None and want is not None
        assert depth.dtype == np.uint16 and np.array_equal(depth, want)


def test_exports_without_calibration_say_what_to_do(sim_take: Path, tmp_path: Path) -> None:
    take = Take.open(sim_take)  # simulated takes carry no T_world_cam in the manifest
    for export in (export_ply, export_colmap, export_nerfstudio):
        with pytest.raises(TakeFormatError, match=r"no calibration .*--calib gt"):
            export(take, tmp_path / export.__name__)
    with pytest.raises(TakeFormatError, match="sync set 99 is not in take"):
        export_colmap(take, tmp_path / "x", sync_set=99, geometry=TakeGeometry.from_gt(take))
    cams = export_ply(take, tmp_path / "camframe", sync_set=0, camera_frame=True, stride=4)
    assert len(cams["files"]) == 2


def test_images_round_trip_through_the_folder_importer(sim_take: Path, tmp_path: Path) -> None:
    summary = export_images(sim_take, tmp_path / "images")
    assert summary["frames"] == {"cam0": 2, "cam1": 2}
    import_folder(tmp_path / "images", tmp_path / "takes", "again")
    assert verify(tmp_path / "takes" / "again").ok
    a, b = Take.open(sim_take), Take.open(tmp_path / "takes" / "again")
    assert a.manifest.cameras == b.manifest.cameras
    for cid in a.camera_ids:
        for fa, fb in zip(a.frames(cid), b.frames(cid), strict=True):
            assert fa.colour_data == fb.colour_data  # JPEG bit for bit
            assert fa.depth_mm is not None and fb.depth_mm is not None
            assert np.array_equal(fa.depth_mm, fb.depth_mm)  # depth bit for bit
            assert (fa.sequence, fa.session, fa.trigger_index) == (fb.sequence, fb.session, fb.trigger_index)
            assert (fa.rig_ts_s, fa.device_ts_s, fa.record) == (fb.rig_ts_s, fb.device_ts_s, fb.record)
    assert a.trigger_indices() == b.trigger_indices()
    one = export_images(sim_take, tmp_path / "one", sync_set=1)
    assert one["frames"] == {"cam0": 1, "cam1": 1}


def test_depth_rerendered_in_a_rotated_colour_camera() -> None:
    """A plane 2 m in front of the depth camera, seen by a colour camera turned 5 degrees and shifted."""
    from calibration.transforms import make_T, rotation_about
    from capture.geometry import depth_in_colour

    colour = PinholeRadtan(320, 240, 300.0, 300.0, 160.0, 120.0, (-0.05, 0.01, 0.0, 0.0, 0.0))
    depth_cam = PinholeRadtan(400, 300, 380.0, 380.0, 200.0, 150.0, (0.1, 0.0, 0.0, 0.0, 0.0))
    T_cd = make_T(rotation_about((0.0, 1.0, 0.0), np.deg2rad(5.0)), (0.03, -0.01, 0.002))
    z_mm = depth_in_colour(
        np.full((300, 400), 2000, np.uint16), CameraGeometry(colour, depth_cam, None, T_cd)
    )
    assert z_mm.shape == (240, 320)
    filled = z_mm > 0
    assert filled[40:200, 40:280].mean() > 0.95  # depth finer than colour: no holes where both see
    n_c = T_cd[:3, :3] @ np.array([0.0, 0.0, 1.0])  # the plane z_d = 2 in the colour frame
    rays = colour.pixel_rays().reshape(-1, 3)
    want = 1000.0 * (2.0 + T_cd[:3, 3] @ n_c) / (rays @ n_c)
    err = np.abs(z_mm.reshape(-1).astype(float) - want)[filled.reshape(-1)]
    assert np.median(err) < 1.0 and err.max() < 3.0  # pixel snapping on a 5 degree slope: ~1 mm per pixel


def test_h265_takes_are_refused_clearly(tmp_path: Path) -> None:
    from capture.manifest import CameraStream, StreamIntrinsics
    from capture.records import FrameRecord
    from capture.writer import TakeWriter

    intr = StreamIntrinsics(width=64, height=48, K=[[50.0, 0, 32.0], [0, 50.0, 24.0], [0, 0, 1.0]])
    w = TakeWriter.create(tmp_path, "h265", rig_config={}, cameras=[
        CameraStream(camera_id="cam0", colour_encoding="h265", colour=intr, depth=intr)])  # fmt: skip
    w.write(FrameRecord("cam0", 0, 0, 0, 0.0, 0.0, 0.0, None, "h265", b"\x00\x00\x00\x01\x40\x01", None))
    w.close()
    with pytest.raises(TakeFormatError, match=r"H\.265 takes cannot be exported yet"):
        export_images(tmp_path / "h265", tmp_path / "out")
