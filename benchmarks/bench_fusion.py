"""TSDF fusion speed (and accuracy) on simulated sync sets, with Open3D's legacy TSDF volume as the baseline.

Per rig (configs/rigs/sim-4cam.yaml and sim-8cam.yaml; clothed subject in shirt and trousers, the simulator's
default depth noise, 640x400 aligned depth) and voxel size (4, 6, 10 mm), in one process:

- ``tsdf``: reconstruct.fusion.TSDFFusion with the default parameters (free-space carving, closing of unseen
  surface) - the full per-frame pipeline: undistort + clean depth, integrate, marching cubes, small components;
- ``tsdf_nearest``: the defaults but the depth integrated at its own resolution (``depth_upsample=1``: each
  voxel reads its nearest pixel's depth, the rounding the default 2x upsampling removes);
- ``tsdf_quadric``: the defaults plus the optional quadric depth smoothing (5 px radius, sigma 3 px);
- ``tsdf_plain``: the defaults without carving/closing (each camera integrates only its own blocks);
- ``tsdf_open3d``: the defaults on ``engine: open3d`` (Open3D's VoxelBlockGrid integrate per camera, the
  closing in NumPy, Open3D's marching cubes): the same TSDF as the default compiled engine, the in-run baseline
  of its speed-up;
- ``legacy``: the baseline, Open3D's legacy ``UniformTSDFVolume`` (a dense cube of 1.9 m around the subject;
  the legacy ScalableTSDFVolume returns empty volumes in this Open3D), fed the same cleaned depth and colour;
  it times integration + marching cubes only, so compare it with ``*_integrate_mesh_ms`` of ours. Skipped at
  4 mm (a 2 GB dense grid).

Times are medians of ``repeats`` runs after one warm-up (``*_min_ms``: the fastest of them); frames per second
= 1 / median. The machine is shared (load average printed; its hypervisor takes CPU time from it at random):
compare ratios from one run, not absolute times across runs.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d

from capture.reader import Take
from reconstruct.background import build_background
from reconstruct.cameras import load_cameras
from reconstruct.evaluation import gt_mesh_path
from reconstruct.fusion import TSDFFusion, TSDFParams
from reconstruct.meshdata import read_mesh
from reconstruct.metrics import evaluate
from reconstruct.volume import volume_from_rig_config

RIGS = Path(__file__).resolve().parents[1] / "configs" / "rigs"
VOXELS_MM = (4, 6, 10)
LEGACY_CUBE_M = 1.9


def make_takes(
    rig_name: str, root: Path, subject_frames: int = 1, empty_frames: int = 2
) -> tuple[Path, Path]:
    """A clothed-subject take and an empty-stage take of one rig (simulated, with ground truth)."""
    from rig.config import load_rig_config
    from rig.sim.garments import TrousersConfig
    from rig.sim.simtake import write_sim_take
    from rig.sim.subject import AnnySubjectConfig

    rig = load_rig_config(RIGS / f"{rig_name}.yaml")
    subject = rig.sim.subjects[0]
    assert isinstance(subject, AnnySubjectConfig)
    subject = subject.model_copy(
        update={"garments": subject.garments.model_copy(update={"bottom": TrousersConfig()})}
    )
    clothed = rig.model_copy(update={"sim": rig.sim.model_copy(update={"subjects": [subject]})})
    empty = rig.model_copy(update={"sim": rig.sim.model_copy(update={"subjects": []})})
    write_sim_take(clothed, root, f"{rig_name}-subject", "subject", subject_frames)
    write_sim_take(empty, root, f"{rig_name}-empty", "subject", empty_frames)
    return root / f"{rig_name}-subject", root / f"{rig_name}-empty"


def _median_ms(fn: Any, repeats: int, times_ms: list[float] | None = None) -> tuple[float, Any]:
    """Median wall time (ms) of ``repeats`` calls after a warm-up, and the last result; every time is appended
    to ``times_ms`` if given."""
    fn()  # warm-up (and the kernels' compilation or cache load)
    times, last = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        last = fn()
        times.append(1e3 * (time.perf_counter() - t0))
    if times_ms is not None:
        times_ms.extend(times)
    return float(np.median(times)), last


def _legacy(
    prepared: list[tuple[Any, np.ndarray, np.ndarray]],
    voxel_m: float,
    centre: np.ndarray,
    und_K: dict[str, Any],
) -> int:
    vol = o3d.pipelines.integration.UniformTSDFVolume(
        length=LEGACY_CUBE_M,
        resolution=round(LEGACY_CUBE_M / voxel_m),
        sdf_trunc=4.0 * voxel_m,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8,
        origin=centre - LEGACY_CUBE_M / 2.0,
    )
    image: Any = o3d.geometry.Image  # its stub wants a Buffer; numpy arrays are
    for cam, depth, rgb in prepared:
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            image(np.ascontiguousarray(rgb, dtype=np.uint8)),
            image(np.ascontiguousarray(depth, dtype=np.uint16)),
            1000.0,
            6.0,
            convert_rgb_to_intensity=False,
        )
        K, (h, w) = und_K[cam.camera_id], depth.shape
        intr = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        vol.integrate(rgbd, intr, np.linalg.inv(cam.T_world_cam))
    return len(vol.extract_triangle_mesh().triangles)


def _rig_figures(subject: Path, empty: Path, repeats: int) -> dict[str, Any]:
    take = Take.open(subject)
    cams = load_cameras(take, "gt")
    background = build_background(Take.open(empty), cams)
    volume = volume_from_rig_config(take.manifest.rig_config, [c.T_world_cam[:3, 3] for c in cams])
    sync_set = take.sync_set(take.trigger_indices()[0])
    truth = read_mesh(gt_mesh_path(subject, take.trigger_indices()[0]))
    centre = 0.5 * (truth.vertices_m.min(axis=0) + truth.vertices_m.max(axis=0))
    und_K: dict[str, Any] = {}
    out: dict[str, Any] = {"cameras": len(cams)}
    for vox_mm in VOXELS_MM:
        row: dict[str, Any] = {}
        for name, extra in (
            ("tsdf", {}),
            ("tsdf_nearest", {"depth_upsample": 1}),
            ("tsdf_quadric", {"quadric_radius_px": 5, "quadric_sigma_px": 3.0}),
            ("tsdf_plain", {"carve_free_space": False, "fill_unobserved": False}),
            ("tsdf_open3d", {"engine": "open3d"}),
        ):
            fusion = TSDFFusion(cams, TSDFParams(voxel_size_m=vox_mm / 1000.0, **extra), volume, background)
            times: list[float] = []
            total_ms, result = _median_ms(lambda f=fusion: f.fuse(sync_set), repeats, times)
            row[f"{name}_min_ms"] = round(min(times), 1)
            stages: dict[str, list[float]] = {k: [] for k in result.timings_s}
            for _ in range(repeats):
                r = fusion.fuse(sync_set)
                for k, v in r.timings_s.items():
                    stages[k].append(v)
            med = {k: 1e3 * float(np.median(v)) for k, v in stages.items()}
            row[f"{name}_ms"] = round(total_ms, 1)
            row[f"{name}_fps"] = round(1e3 / total_ms, 2)
            row[f"{name}_stages_ms"] = {k: round(v, 1) for k, v in med.items()}
            row[f"{name}_integrate_mesh_ms"] = round(med["integrate"] + med["mesh"], 1)
            row[f"{name}_triangles"] = result.stats["triangles"]
            if vox_mm == 6:
                m = evaluate(result.mesh, truth, n_samples=50_000)
                row[f"{name}_metrics"] = {
                    k: round(m[k], 4)
                    for k in ("chamfer_cm", "accuracy_cm", "completeness_cm", "fscore@1cm", "completeness@1cm",
                              "normal_consistency")
                }  # fmt: skip
            if name == "tsdf":
                prepared = []
                for c in cams:
                    frame = sync_set[c.camera_id]
                    assert frame.depth_mm is not None and frame.colour_bgr is not None
                    depth = fusion.clean_depth(c.camera_id, frame.depth_mm)
                    und = fusion._cams[c.camera_id].undistort
                    und_K[c.camera_id] = und.K
                    prepared.append((c, depth, und.colour(frame.colour_bgr)))
                # the legacy volume gets depth without the 'empty space' marker (it cannot use it)
                prepared = [
                    (c, np.where(d >= fusion.far_mm, 0, d).astype(np.uint16), rgb) for c, d, rgb in prepared
                ]
            fusion.close()
        if vox_mm >= 6:
            legacy_ms, tris = _median_ms(
                lambda v=vox_mm, p=prepared: _legacy(p, v / 1000.0, centre, und_K), max(1, repeats // 2)
            )
            row["legacy_integrate_mesh_ms"] = round(legacy_ms, 1)
            row["legacy_fps"] = round(1e3 / legacy_ms, 2)
            row["legacy_triangles"] = tris
            row["speedup_integrate_mesh_vs_legacy"] = round(legacy_ms / row["tsdf_integrate_mesh_ms"], 1)
        else:
            row["legacy"] = f"skipped: a dense {LEGACY_CUBE_M} m cube at {vox_mm} mm needs > 2 GB"
        out[f"{vox_mm}mm"] = row
    return out


def run(repeats: int = 5) -> dict[str, Any]:
    result: dict[str, Any] = {"load_average_start": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="bench-fusion-") as tmp:
        for rig_name in ("sim-4cam", "sim-8cam"):
            subject, empty = make_takes(rig_name, Path(tmp))
            result[rig_name] = _rig_figures(subject, empty, repeats)
    result["load_average_end"] = os.getloadavg()
    four = result["sim-4cam"]["6mm"]
    result["goal_4cam_6mm_le_100ms"] = {
        k: four[k]
        for k in (
            "tsdf_ms",
            "tsdf_min_ms",
            "tsdf_nearest_ms",
            "tsdf_quadric_ms",
            "tsdf_plain_ms",
            "tsdf_open3d_ms",
        )
    }
    result["goal_4cam_6mm_le_100ms"]["speedup_vs_open3d_engine"] = round(
        four["tsdf_open3d_ms"] / four["tsdf_ms"], 2
    )
    return result
