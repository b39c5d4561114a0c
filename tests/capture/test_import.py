"""Imports: the real Azure Kinect MKV, and TUM / Open3D / rigcap folders built with known content."""

from __future__ import annotations

import json
from pathlib import Path

import av
import cv2
import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from capture.errors import TakeFormatError
from capture.export import export_images
from capture.geometry import CameraGeometry, TakeGeometry, backproject
from capture.importers import import_azure_kinect_mkv, import_folder
from capture.importers.common import associate_nearest
from capture.reader import Take
from capture.verify import verify
from tests.conftest import real_data_dir

K = [[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]]
W, H = 320, 240


def _mkv_dir() -> Path:
    base = real_data_dir()
    if base is None or not (base / "azure-kinect-mkv" / "recording.mkv").exists():
        pytest.fail("the real Azure Kinect recording is missing: set RIGCAP_REAL_DATA to ../shared/data/real")
    return base / "azure-kinect-mkv"


@pytest.fixture(scope="module")
def k4a_take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("k4a")
    import_azure_kinect_mkv(_mkv_dir() / "recording.mkv", out, "k4a")
    return out / "k4a"


def test_azure_kinect_mkv_becomes_an_ordinary_take(k4a_take: Path) -> None:
    report = verify(k4a_take)
    assert report.ok, report.problems
    take = Take.open(k4a_take)
    cam = take.cameras[0]
    assert cam.device_id == "001514394512" and (cam.colour.width, cam.colour.height) == (1280, 720)
    assert cam.depth is not None and (cam.depth.width, cam.depth.height) == (640, 576)
    frames = list(take.frames("k4a"))
    assert len(frames) == 1
    # an independent reader: FFmpeg's own MJPG demuxer and b16g decoder through PyAV
    with av.open(str(_mkv_dir() / "recording.mkv")) as c:
        colour_s = c.streams.video[0]
        packet = next(p for p in c.demux(colour_s) if p.size)
        assert packet.pts is not None and packet.time_base is not None
        jpeg, pts_s = bytes(packet), float(packet.pts * packet.time_base)
        offset_s = int(c.metadata["K4A_START_OFFSET_NS"]) * 1e-9
    with av.open(str(_mkv_dir() / "recording.mkv")) as c:
        depth_ref = next(iter(c.decode(c.streams.video[1]))).to_ndarray()
    fr = frames[0]
    assert fr.colour_data == jpeg  # MJPG stored as is
    assert fr.depth_mm is not None and fr.depth_mm.dtype == np.uint16
    assert np.array_equal(fr.depth_mm, depth_ref)
    assert 500 < np.median(fr.depth_mm[fr.depth_mm > 0]) < 5000  # millimetres of a room, not swapped bytes
    assert fr.rig_ts_s == pytest.approx(pts_s + offset_s, abs=1e-6)
    calib = take.calibration
    assert calib is not None and calib["cameras"]["k4a"]["depth_aligned_to_colour"] is False
    assert "T_colour_depth" in calib["cameras"]["k4a"] and "not aligned" in take.manifest.notes.lower()


def test_azure_radtan_fit_is_close_to_the_factory_model(k4a_take: Path) -> None:
    fit = Take.open(k4a_take).calibration["cameras"]["k4a"]["radtan_fit"]  # type: ignore[index]
    assert fit["colour"]["rms_px"] < 0.5 and fit["depth"]["rms_px"] < 0.5
    assert fit["colour"]["p95_px"] < 1.0 and fit["depth"]["p95_px"] < 1.0


def _edge_score(geo: CameraGeometry, depth: np.ndarray, bgr: np.ndarray) -> float:
    """Mean colour gradient where depth discontinuities land in the colour image."""
    d = depth.astype(np.float32)
    jump = np.maximum(np.abs(np.diff(d, axis=1, prepend=d[:, :1])), np.abs(np.diff(d, axis=0, prepend=d[:1])))
    edges = np.where((jump > 80) & (d > 0), depth, 0).astype(np.uint16)
    pts, _ = backproject(edges, geo, None)
    uv = np.rint(geo.colour.project(pts)).astype(int)
    h, w = bgr.shape[:2]
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
    grad = cv2.GaussianBlur(
        np.hypot(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1)), (5, 5), 0
    )
    return float(grad[uv[ok, 1], uv[ok, 0]].mean())


def test_azure_depth_lands_on_colour_edges_through_the_factory_calibration(k4a_take: Path) -> None:
    """Real data check of intrinsics, crop offsets and the depth -> colour direction: depth edges carried into
    the colour image by the imported calibration sit on colour edges; with the transform inverted they don't."""
    take = Take.open(k4a_take)
    fr = next(take.frames("k4a"))
    assert fr.depth_mm is not None and fr.colour_bgr is not None
    geo = TakeGeometry.from_take(take).cameras["k4a"]
    good = _edge_score(geo, fr.depth_mm, fr.colour_bgr)
    wrong = CameraGeometry(
        geo.colour, geo.depth, None, np.asarray(np.linalg.inv(geo.T_colour_depth), np.float64)
    )
    grey = cv2.cvtColor(fr.colour_bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
    mean_grad = float(np.hypot(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1)).mean())
    bad = _edge_score(wrong, fr.depth_mm, fr.colour_bgr)
    assert good > 1.5 * bad, (good, bad)
    assert good > 2.0 * mean_grad, (good, mean_grad)


def test_calibration_json_given_separately_matches_the_attachment(k4a_take: Path, tmp_path: Path) -> None:
    m = import_azure_kinect_mkv(
        _mkv_dir() / "recording.mkv", tmp_path, "sep", calibration_json=_mkv_dir() / "calibration.json"
    )
    ref = Take.open(k4a_take).manifest.cameras[0]
    np.testing.assert_allclose(m.cameras[0].colour.K, ref.colour.K, rtol=1e-6)
    assert m.cameras[0].depth is not None and ref.depth is not None
    np.testing.assert_allclose(m.cameras[0].depth.K, ref.depth.K, rtol=1e-6)


def test_mkv_without_depth_track_is_refused(tmp_path: Path) -> None:
    src = av.open(str(_mkv_dir() / "recording.mkv"))
    dst = av.open(str(tmp_path / "colour_only.mkv"), "w")
    out = dst.add_stream_from_template(src.streams.video[0])
    out.metadata["title"] = "COLOR"
    for p in src.demux(src.streams.video[0]):
        if p.dts is not None:
            p.stream = out
            dst.mux(p)
    dst.close()
    src.close()
    with pytest.raises(TakeFormatError, match="no DEPTH track"):
        import_azure_kinect_mkv(tmp_path / "colour_only.mkv", tmp_path / "takes", "x")
    assert not (tmp_path / "takes" / "x").exists()
    with pytest.raises(TakeFormatError, match="does not exist"):
        import_azure_kinect_mkv(tmp_path / "missing.mkv", tmp_path / "takes", "x")


# -- synthetic folders -----------------------------------------------------------------------------------
def _colour(i: int) -> np.ndarray:
    img = np.zeros((H, W, 3), np.uint8)
    img[:, :, 1] = 40 + 10 * i
    cv2.putText(img, str(i), (100, 150), cv2.FONT_HERSHEY_SIMPLEX, 3, (255, 255, 255), 5)
    return img


def _depth(i: int, scale: float = 1.0) -> np.ndarray:
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    return np.asarray(np.rint((1000 + 2 * u + 3 * v + 50 * i) * scale), dtype=np.uint16)


def test_tum_layout_associates_converts_depth_and_interpolates_poses(tmp_path: Path) -> None:
    src = tmp_path / "rgbd_dataset_freiburg1_xyz"
    (src / "rgb").mkdir(parents=True)
    (src / "depth").mkdir()
    t_rgb = 1305031102.175304 + np.arange(6) / 30.0
    t_dep = t_rgb[[0, 1, 3, 4, 5]] + 0.007  # frame 2 has no depth; one stray depth frame far away
    t_dep = np.append(t_dep, t_rgb[-1] + 1.0)
    rgb_lines, dep_lines = ["# color images", "# timestamp filename"], ["# depth maps"]
    for i, t in enumerate(t_rgb):
        cv2.imwrite(str(src / "rgb" / f"{t:.6f}.png"), _colour(i))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
    for i, t in enumerate(t_dep):
        cv2.imwrite(str(src / "depth" / f"{t:.6f}.png"), _depth(i, 5.0))  # TUM: 5000 units per metre
        dep_lines.append(f"{t:.6f} depth/{t:.6f}.png")
    (src / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (src / "depth.txt").write_text("\n".join(dep_lines) + "\n")
    # ground truth at 100 Hz: moving along x at 0.5 m/s, turning about z at 0.3 rad/s
    t_gt = np.arange(t_rgb[0] - 0.1, t_rgb[-1] + 0.1, 0.01)

    def pose(t: np.ndarray) -> tuple[np.ndarray, Rotation]:
        dt = t - t_rgb[0]
        return np.stack([0.5 * dt, 0.1 + 0 * dt, 1.5 + 0 * dt], 1), Rotation.from_rotvec(
            np.outer(0.3 * dt, [0, 0, 1])
        )

    xyz, rot = pose(t_gt)
    q = rot.as_quat()
    (src / "groundtruth.txt").write_text(
        "# timestamp tx ty tz qx qy qz qw\n"
        + "\n".join(
            f"{t:.6f} " + " ".join(f"{v:.9f}" for v in (*p, *r)) for t, p, r in zip(t_gt, xyz, q, strict=True)
        )
    )
    with pytest.raises(TakeFormatError, match="no intrinsics"):
        import_folder(src, tmp_path / "takes", "tum", "tum")
    intr = tmp_path / "fr1.json"
    intr.write_text(
        json.dumps({"colour": {"width": W, "height": H, "K": K, "dist": [0.26, -0.95, 0, 0, 1.16]}})
    )
    import_folder(src, tmp_path / "takes", "tum", "tum", intrinsics=intr)
    take = Take.open(tmp_path / "takes" / "tum")
    assert verify(take).ok
    frames = list(take.frames("cam0"))
    assert len(frames) == 5  # rgb frame 2 had no depth within 20 ms
    kept = [0, 1, 3, 4, 5]
    for fr, i, j in zip(frames, kept, range(5), strict=True):
        assert fr.depth_mm is not None and np.array_equal(fr.depth_mm, _depth(j))  # 5000/m -> mm
        assert fr.rig_ts_s == pytest.approx(t_rgb[i] - t_rgb[0], abs=1e-6)
    geo = TakeGeometry.from_take(take)
    want_xyz, want_rot = pose(t_rgb[kept])
    for k, fr in enumerate(frames):
        T = geo.T_world_cam("cam0", fr.record)
        assert T is not None
        np.testing.assert_allclose(T[:3, 3], want_xyz[k], atol=1e-5)  # frame times ~1.3e9 s: float64 steps
        np.testing.assert_allclose(T[:3, :3], want_rot[k].as_matrix(), atol=1e-6)
    # the per-frame poses survive export -> folder import (as poses.json)
    export_images(take, tmp_path / "images")
    import_folder(tmp_path / "images", tmp_path / "takes", "tum2")
    again = TakeGeometry.from_take(Take.open(tmp_path / "takes" / "tum2"))
    for fr in frames:
        T1, T2 = again.T_world_cam("cam0", fr.record), geo.T_world_cam("cam0", fr.record)
        assert T1 is not None and T2 is not None and np.array_equal(T1, T2)


def test_open3d_layout_reads_open3ds_own_intrinsic_file(tmp_path: Path) -> None:
    src = tmp_path / "o3d"
    (src / "color").mkdir(parents=True)
    (src / "depth").mkdir()
    for i in range(3):
        cv2.imwrite(str(src / "color" / f"{i:05d}.jpg"), _colour(i))
        cv2.imwrite(str(src / "depth" / f"{i:05d}.png"), _depth(i, 0.5))  # depth_scale 500 units per metre
    o3d.io.write_pinhole_camera_intrinsic(
        src / "camera_intrinsic.json",
        o3d.camera.PinholeCameraIntrinsic(W, H, 310.0, 305.0, 158.0, 121.0),
    )
    (src / "config.json").write_text(json.dumps({"name": "test", "depth_scale": 500.0, "max_depth": 3.0}))
    m = import_folder(src, tmp_path / "takes", "o3d", "open3d")
    assert m.cameras[0].colour.K == [[310.0, 0.0, 158.0], [0.0, 305.0, 121.0], [0.0, 0.0, 1.0]]
    take = Take.open(tmp_path / "takes" / "o3d")
    assert verify(take).ok
    for i, fr in enumerate(take.frames("cam0")):
        assert fr.colour_data == (src / "color" / f"{i:05d}.jpg").read_bytes()
        np.testing.assert_array_equal(fr.depth_mm, np.rint(_depth(i, 0.5) * 2.0).astype(np.uint16))
    (src / "depth" / "00002.png").unlink()
    with pytest.raises(TakeFormatError, match=r"3 colour images .* 2 depth images"):
        import_folder(src, tmp_path / "takes", "o3d2", "open3d")


def _rigcap_camera(
    root: Path, cid: str, times: list[float] | None, n: int = 4, depth_n: int | None = None
) -> None:
    d = root / cid
    (d / "colour").mkdir(parents=True)
    (d / "depth").mkdir()
    for i in range(n):
        cv2.imwrite(str(d / "colour" / f"{i:06d}.png"), _colour(i))
    for i in range(n if depth_n is None else depth_n):
        cv2.imwrite(str(d / "depth" / f"{i:06d}.png"), _depth(i))
    (d / "intrinsics.json").write_text(json.dumps({"colour": {"width": W, "height": H, "K": K, "dist": []}}))
    if times is not None:
        (d / "timestamps.csv").write_text(
            "frame,timestamp_s\n" + "".join(f"{i:06d},{t}\n" for i, t in enumerate(times))
        )


def test_rigcap_folder_syncs_cameras_by_timestamp(tmp_path: Path) -> None:
    src = tmp_path / "src"
    _rigcap_camera(src, "camA", [0.0, 1 / 30, 2 / 30, 3 / 30])
    _rigcap_camera(src, "camB", [0.004, 2 / 30 + 0.003, 3 / 30 - 0.002, 0.5])  # missed frame 1; a stray last
    import_folder(src, tmp_path / "takes", "two")
    take = Take.open(tmp_path / "takes" / "two")
    assert verify(take).ok
    sets = {ti: sorted(take.sync_set(ti)) for ti in take.trigger_indices()}
    assert sets == {0: ["camA", "camB"], 1: ["camA"], 2: ["camA", "camB"], 3: ["camA", "camB"]}
    assert [f.trigger_index for f in take.frames("camB")] == [0, 2, 3, None]


def test_folder_errors_are_clear_and_leave_no_take(tmp_path: Path) -> None:
    src = tmp_path / "src"
    _rigcap_camera(src, "cam0", None, n=4, depth_n=3)
    with pytest.raises(TakeFormatError, match=r"4 colour images but 3 depth images.*000003"):
        import_folder(src, tmp_path / "takes", "bad")
    (src / "cam0" / "depth" / "000003.png").write_bytes((src / "cam0" / "depth" / "000002.png").read_bytes())
    (src / "cam0" / "intrinsics.json").unlink()
    with pytest.raises(TakeFormatError, match=r"intrinsics\.json is missing"):
        import_folder(src, tmp_path / "takes", "bad")
    (src / "cam0" / "intrinsics.json").write_text(json.dumps({"colour": {"width": 640, "height": H, "K": K}}))
    with pytest.raises(TakeFormatError, match="320x240 but the intrinsics say 640x240"):
        import_folder(src, tmp_path / "takes", "bad")
    assert not (tmp_path / "takes" / "bad").exists()  # a failed import removes its half-written take
    (src / "cam0" / "intrinsics.json").write_text(json.dumps({"colour": {"width": W, "height": H, "K": K}}))
    cv2.imwrite(str(src / "cam0" / "depth" / "000001.png"), np.zeros((H, W), np.uint8))
    with pytest.raises(TakeFormatError, match=r"000001\.png is uint8 .* 16-bit PNG"):
        import_folder(src, tmp_path / "takes", "bad")
    assert not (tmp_path / "takes" / "bad").exists()
    with pytest.raises(TakeFormatError, match="not a folder"):
        import_folder(tmp_path / "nothing", tmp_path / "takes", "bad")
    with pytest.raises(TakeFormatError, match="unknown folder layout"):
        import_folder(src, tmp_path / "takes", "bad", "kitti")  # type: ignore[arg-type]


def test_associate_nearest_is_unique_and_bounded() -> None:
    ref = np.array([0.0, 0.1, 0.2, 0.3])
    other = np.array([0.01, 0.02, 0.19, 0.5])
    assert associate_nearest(ref, other, 0.03).tolist() == [0, -1, 2, -1]  # 0.1 is 80 ms from 0.02
    assert associate_nearest(ref, np.array([0.09, 0.105]), 0.02).tolist() == [-1, 1, -1, -1]  # closer wins
    assert associate_nearest(ref, np.array([]), 0.1).tolist() == [-1, -1, -1, -1]


def test_azure_nerfstudio_export_renders_depth_into_colour(k4a_take: Path, tmp_path: Path) -> None:
    from capture.export import export_nerfstudio

    take = Take.open(k4a_take)
    g = TakeGeometry.from_take(take).cameras["k4a"]
    posed = TakeGeometry({"k4a": CameraGeometry(g.colour, g.depth, np.eye(4), g.T_colour_depth)})
    summary = export_nerfstudio(take, tmp_path, geometry=posed)
    assert summary["depth_reprojected_to_colour"] == 1
    frame = json.loads((tmp_path / "transforms.json").read_text())["frames"][0]
    d = cv2.imread(str(tmp_path / frame["depth_file_path"]), cv2.IMREAD_UNCHANGED)
    assert d is not None and d.dtype == np.uint16 and d.shape == (720, 1280)
    raw = next(take.frames("k4a")).depth_mm
    assert raw is not None
    assert abs(float(np.median(d[d > 0])) - float(np.median(raw[raw > 0]))) < 50  # the same room, in mm


def _multi_capture_mkv(path: Path) -> list[float]:
    """The real recording's colour and depth packets repeated as 4 captures 200 ms apart (depth 5 ms after
    colour, capture 2 without depth), with the original track and file metadata; no calibration attachment.
    Returns the colour times in seconds as Matroska stores them (ms)."""
    src = av.open(str(_mkv_dir() / "recording.mkv"))
    cs, ds = src.streams.video[0], src.streams.video[1]
    packets = {p.stream.index: (bytes(p), p.pts) for p in src.demux(cs, ds) if p.size}
    dst = av.open(str(path), "w", options={"allow_raw_vfw": "1"})  # b16g depth is raw video (VFW mode)
    for k, v in src.metadata.items():
        dst.metadata[k] = v
    out = {0: dst.add_stream_from_template(cs), 1: dst.add_stream_from_template(ds)}
    for i, s in ((0, cs), (1, ds)):
        for k, v in s.metadata.items():
            out[i].metadata[k] = v
    times = []
    for n in range(4):
        for i, delay_us in ((0, 0), (1, 5000)):
            if i == 1 and n == 2:
                continue
            data, pts = packets[i]
            assert pts is not None and cs.time_base is not None
            p = av.Packet(data)
            p.stream, p.time_base = out[i], cs.time_base
            p.pts = p.dts = pts + n * 200_000 + delay_us
            dst.mux(p)
            if i == 0:
                times.append(round((pts + n * 200_000) / 1000) / 1000)
    dst.close()
    src.close()
    return times


def test_azure_captures_pair_colour_and_depth_by_time(tmp_path: Path) -> None:
    times = _multi_capture_mkv(tmp_path / "multi.mkv")
    with pytest.raises(TakeFormatError, match=r"no calibration\.json attachment"):
        import_azure_kinect_mkv(tmp_path / "multi.mkv", tmp_path / "takes", "multi")
    import_azure_kinect_mkv(
        tmp_path / "multi.mkv", tmp_path / "takes", "multi", calibration_json=_mkv_dir() / "calibration.json"
    )
    take = Take.open(tmp_path / "takes" / "multi")
    assert verify(take).ok
    frames = list(take.frames("k4a"))
    assert [f.trigger_index for f in frames] == [0, 1, 2, 3]
    assert [f.depth_mm is not None for f in frames] == [True, True, False, True]
    offset_s = 0.336277  # K4A_START_OFFSET_NS of the recording
    np.testing.assert_allclose([f.rig_ts_s for f in frames], np.array(times) + offset_s, atol=1e-9)
    with av.open(str(_mkv_dir() / "recording.mkv")) as c:
        depth_ref = next(iter(c.decode(c.streams.video[1]))).to_ndarray()
    assert all(np.array_equal(f.depth_mm, depth_ref) for f in frames if f.depth_mm is not None)
    # a frame recorded without depth survives export -> folder import (timestamps.csv has_depth = 0) ...
    export_images(take, tmp_path / "images")
    import_folder(tmp_path / "images", tmp_path / "takes", "again")
    again = list(Take.open(tmp_path / "takes" / "again").frames("k4a"))
    assert [f.depth_mm is not None for f in again] == [True, True, False, True]
    assert (
        TakeGeometry.from_take(Take.open(tmp_path / "takes" / "again")).cameras["k4a"].depth_aligned is False
    )
    # ... but a depth image missing where the folder does not say so is an error
    (tmp_path / "images" / "k4a" / "timestamps.csv").unlink()
    with pytest.raises(TakeFormatError, match=r"colour without depth: \['000002'\]"):
        import_folder(tmp_path / "images", tmp_path / "takes", "again2")
