"""Import and export: accuracy against ground truth and real data, and speed, each with a baseline.

- **PLY accuracy** (simulated 2-camera subject take, true cameras from gt/): point-to-mesh distance of the
  exported cloud's subject points (within 5 cm of the true surface) to the true surface, median and p90 (mm);
  and the height of floor points (|z| < 10 cm, > 0.6 m from the centre: the image periphery, where the lens
  distortion matters) above the true floor z = 0. Baseline: the same back-projection through a pinhole model
  that ignores the lens distortion.
- **Azure Kinect** (the real recording in ../shared/data/real/azure-kinect-mkv): residuals of the radtan fit
  to the factory rational model (px); depth-edge / colour-edge alignment through the imported calibration
  (mean colour gradient where depth edges land), against the mean gradient of the image, the transform
  inverted, and the depth crop offset other readers use (224 instead of the SDK's 180 rows).
- **Speed**: MKV import against PyAV's bare demux of the same file; image export + folder import of the take
  against reading every frame of it (decoded); PLY export per sync set against reading the sync sets.
"""

from __future__ import annotations

import logging
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import open3d as o3d

from calibration.camera import PinholeRadtan
from capture.export import (
    export_images,
    export_ply,
)
from capture.geometry import CameraGeometry, TakeGeometry, backproject, transform_points
from capture.importers import azure, import_azure_kinect_mkv, import_folder
from capture.reader import Take

logger = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[1]
FRAMES = 3


def _real_mkv() -> Path | None:
    from tests.conftest import real_data_dir

    base = real_data_dir()
    p = None if base is None else base / "azure-kinect-mkv" / "recording.mkv"
    return p if p is not None and p.exists() else None


def _distances_mm(points: np.ndarray, mesh_path: Path) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(mesh_path)))
    d = scene.compute_distance(o3d.core.Tensor.from_numpy(points.astype(np.float32))).numpy()
    return np.asarray(d[d < 0.05] * 1000.0)


def _ply_accuracy(take: Take) -> dict[str, Any]:
    geo = TakeGeometry.from_gt(take)
    ours: list[np.ndarray] = []
    pinhole: list[np.ndarray] = []
    floor: dict[str, list[np.ndarray]] = {"ours": [], "pinhole": []}
    for ti in take.trigger_indices():
        sset = take.sync_set(ti)
        mesh = take.path / "gt" / f"subject_{ti:04d}.ply"
        for cid, fr in sset.items():
            g = geo.cameras[cid]
            assert g.depth is not None and fr.depth_mm is not None and g.T_world_cam is not None
            nodist = PinholeRadtan(
                g.depth.width, g.depth.height, g.depth.fx, g.depth.fy, g.depth.cx, g.depth.cy
            )
            for cam, out, key in (
                (g, ours, "ours"),
                (CameraGeometry(g.colour, nodist, g.T_world_cam), pinhole, "pinhole"),
            ):
                pts, _ = backproject(fr.depth_mm, cam, None)
                world = transform_points(g.T_world_cam, pts)
                out.append(_distances_mm(world, mesh))
                on_floor = (np.abs(world[:, 2]) < 0.1) & (np.hypot(world[:, 0], world[:, 1]) > 0.6)
                floor[key].append(np.abs(world[on_floor, 2]) * 1000.0)
    a, b = np.concatenate(ours), np.concatenate(pinhole)
    fa, fb = np.concatenate(floor["ours"]), np.concatenate(floor["pinhole"])
    return {
        "floor_points": int(fa.size),
        "floor_height_median_mm": round(float(np.median(fa)), 2),
        "floor_height_p90_mm": round(float(np.percentile(fa, 90)), 2),
        "baseline_no_distortion_floor_height_median_mm": round(float(np.median(fb)), 2),
        "baseline_no_distortion_floor_height_p90_mm": round(float(np.percentile(fb, 90)), 2),
        "subject_points": int(a.size),
        "median_mm": round(float(np.median(a)), 2),
        "p90_mm": round(float(np.percentile(a, 90)), 2),
        "baseline_no_distortion_median_mm": round(float(np.median(b)), 2),
        "baseline_no_distortion_p90_mm": round(float(np.percentile(b, 90)), 2),
    }


def _edge_score(geo: CameraGeometry, depth: np.ndarray, grad: np.ndarray) -> float:
    d = depth.astype(np.float32)
    jump = np.maximum(np.abs(np.diff(d, axis=1, prepend=d[:, :1])), np.abs(np.diff(d, axis=0, prepend=d[:1])))
    edges = np.where((jump > 80) & (d > 0), depth, 0).astype(np.uint16)
    pts, _ = backproject(edges, geo, None)
    uv = np.rint(geo.colour.project(pts)).astype(int)
    h, w = grad.shape
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    return round(float(grad[uv[ok, 1], uv[ok, 0]].mean()), 2)


def _azure(mkv: Path, tmp: Path) -> dict[str, Any]:
    import av

    t0 = time.perf_counter()
    with av.open(str(mkv)) as c:
        n = sum(1 for p in c.demux(*c.streams.video[:2]) if p.size)
    demux_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    import_azure_kinect_mkv(mkv, tmp, "k4a")
    import_s = time.perf_counter() - t0
    take = Take.open(tmp / "k4a")
    fr = next(take.frames("k4a"))
    assert fr.depth_mm is not None and fr.colour_bgr is not None
    calib = take.calibration or {}
    geo = TakeGeometry.from_take(take).cameras["k4a"]
    grey = cv2.cvtColor(fr.colour_bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
    grad = cv2.GaussianBlur(
        np.hypot(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1)), (5, 5), 0
    )
    cams = {c["Location"]: c for c in calib["azure_kinect"]["CalibrationInformation"]["Cameras"]}
    other_crop, _ = azure.fit_radtan(
        azure.rational_model(cams["CALIBRATION_CameraLocationD0"], ((1024, 1024), (192, 224), (640, 576)))
    )
    inverted = CameraGeometry(geo.colour, geo.depth, None, np.asarray(np.linalg.inv(geo.T_colour_depth)))
    return {
        "packets": n,
        "import_s": round(import_s, 3),
        "baseline_pyav_demux_s": round(demux_s, 3),
        "radtan_fit_px": calib["cameras"]["k4a"]["radtan_fit"],
        "edge_alignment": {
            "imported_calibration": _edge_score(geo, fr.depth_mm, grad),
            "baseline_image_mean_gradient": round(float(grad.mean()), 2),
            "baseline_T_colour_depth_inverted": _edge_score(inverted, fr.depth_mm, grad),
            "baseline_depth_crop_224_rows": _edge_score(
                CameraGeometry(geo.colour, other_crop, None, geo.T_colour_depth), fr.depth_mm, grad
            ),
        },
    }


def run() -> dict[str, Any]:
    from rig.config import load_rig_config
    from rig.sim.simtake import write_sim_take
    from tests.conftest import two_camera_config

    logging.getLogger("capture").setLevel(logging.WARNING)
    result: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        config = two_camera_config(tmp)
        write_sim_take(
            load_rig_config(config), tmp / "takes", "sim", "subject", FRAMES, base_dir=config.parent
        )
        take = Take.open(tmp / "takes" / "sim")
        result["ply_accuracy_gt_cameras"] = _ply_accuracy(take)

        t0 = time.perf_counter()
        n = sum(1 for cid in take.camera_ids for _ in take.frames(cid))
        read_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        export_images(take, tmp / "images")
        export_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        import_folder(tmp / "images", tmp / "takes", "again")
        import_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        sets = sum(1 for _ in take.sync_sets())
        sets_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        export_ply(take, tmp / "ply", geometry=TakeGeometry.from_gt(take))
        ply_s = time.perf_counter() - t0
        result["speed"] = {
            "frames": n,
            "export_images_s_per_frame": round(export_s / n, 4),
            "import_folder_s_per_frame": round(import_s / n, 4),
            "baseline_read_decoded_s_per_frame": round(read_s / n, 4),
            "export_ply_s_per_sync_set": round(ply_s / sets, 3),
            "baseline_read_sync_set_s": round(sets_s / sets, 3),
        }
        mkv = _real_mkv()
        result["azure_kinect_mkv"] = _azure(mkv, tmp / "k4a") if mkv else "real data missing"
    return result
