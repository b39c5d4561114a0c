"""What limits TSDF fusion's accuracy on a simulated rig: the same pipeline fed the sensor's depth and fed exact
depth, and how much of the true surface no camera sees.

On the 4-camera rig's clothed subject (as ``bench_fusion``; one frame; cm):

- ``sensor``: reconstruct.fusion.TSDFFusion with the defaults on the simulated stereo depth (the baseline);
- ``exact_depth``: the same, every camera's cleaned depth replaced by the true depth (the truth mesh ray-cast
  through each undistorted pixel, to the mm), with the same empty pixels (background, outside the volume) - what
  the pipeline would make of a perfect depth sensor;
- ``outliers_exact``: the sensor's depth with only its outliers (pixels more than 2 cm from the exact depth)
  replaced by the exact depth: what a perfect outlier filter could gain at most;
- ``unseen_share``: the share of the true (outer) surface (area samples) that no camera sees: a camera sees a sample if
  it is in its image, the first hit of the ray from the camera, and faces it (incidence cos > 0.2);
  ``completeness_unseen_cm`` is the completeness figure's part from those samples (its mean over all samples
  counts them with weight unseen_share);
- ``sensor_depth_error``: per camera, the cleaned sensor depth minus the exact depth on the pixels where both
  see the subject (mm): median, 1st/99th percentiles, the share of pixels more than 2 cm off (self-occlusion
  edges, where stereo gives a foreground pixel the depth behind it) and their share of the absolute error.

    .venv/bin/python benchmarks/run.py fusion_limits
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d

from benchmarks.bench_fusion import make_takes
from capture.reader import Take
from reconstruct.background import build_background
from reconstruct.cameras import load_cameras
from reconstruct.evaluation import gt_mesh_path
from reconstruct.fusion import TSDFFusion, TSDFParams
from reconstruct.meshdata import MeshData, read_mesh, tensor
from reconstruct.metrics import SurfaceQuery, evaluate, sample_surface
from reconstruct.solid import outer_surface
from reconstruct.volume import volume_from_rig_config

OUTLIER_MM = 20.0  # a cleaned depth pixel this far from the exact depth is an outlier
KEYS = ("chamfer_cm", "accuracy_cm", "completeness_cm", "fscore@1cm", "completeness@1cm")


def _scene(mesh: MeshData) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(tensor(mesh.vertices_m.astype(np.float32)), tensor(mesh.triangles.astype(np.uint32)))
    return scene


def _seen_by_any(truth: MeshData, cams: list[Any], points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    scene = _scene(truth)
    seen = np.zeros(len(points), dtype=bool)
    for c in cams:
        origin = c.T_world_cam[:3, 3]
        rays = points - origin
        dist = np.linalg.norm(rays, axis=1)
        rays /= dist[:, None]
        cast = np.concatenate([np.broadcast_to(origin, points.shape), rays], axis=1).astype(np.float32)
        hit = scene.cast_rays(tensor(cast))["t_hit"].numpy()
        pc = (points - origin) @ c.T_world_cam[:3, :3]
        u = c.depth.fx * pc[:, 0] / pc[:, 2] + c.depth.cx
        v = c.depth.fy * pc[:, 1] / pc[:, 2] + c.depth.cy
        in_image = (pc[:, 2] > 0) & (u >= 0) & (u < c.depth.width) & (v >= 0) & (v < c.depth.height)
        seen |= in_image & (np.abs(hit - dist) < 0.003) & (-(rays * normals).sum(axis=1) > 0.2)
    return seen


def run() -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="bench-fusion-limits-") as tmp:
        subject, empty = make_takes("sim-4cam", Path(tmp))
        take = Take.open(subject)
        cams = load_cameras(take, "gt")
        background = build_background(Take.open(empty), cams)
        volume = volume_from_rig_config(take.manifest.rig_config, [c.T_world_cam[:3, 3] for c in cams])
        index = take.trigger_indices()[0]
        sync_set = take.sync_set(index)
        truth = read_mesh(gt_mesh_path(subject, index))
    out: dict[str, Any] = {"rig": "sim-4cam", "frame": index}
    fusion = TSDFFusion(cams, TSDFParams(), volume, background)
    sensor = fusion.fuse(sync_set).mesh
    out["sensor"] = {k: round(evaluate(sensor, truth, n_samples=50_000)[k], 4) for k in KEYS}
    # exact depth: the truth ray-cast through every pixel of the undistorted canvas
    scene = _scene(truth)
    exact: dict[str, np.ndarray] = {}
    for c in cams:
        und = fusion.undistorter(c.camera_id)
        d = np.stack([und.ray_x, und.ray_y, np.ones_like(und.ray_x)], axis=-1).astype(np.float64)
        dw = d @ c.T_world_cam[:3, :3].T
        rays = np.concatenate([np.broadcast_to(c.T_world_cam[:3, 3], dw.shape), dw], axis=-1)
        exact[c.camera_id] = scene.cast_rays(tensor(rays.astype(np.float32)))["t_hit"].numpy() * 1000.0
    real_clean = fusion.clean_depth

    def exact_clean(camera_id: str, depth_mm: np.ndarray) -> np.ndarray:
        cleaned = real_clean(camera_id, depth_mm)
        z = exact[camera_id]
        result = np.where(np.isfinite(z), np.round(z), 0).astype(np.uint16)
        result[~np.isfinite(z) & (cleaned > 0)] = fusion.far_mm  # the sensor's empty pixels stay empty
        return result

    # the cleaned sensor depth against the exact depth, where both see the subject (mm)
    errors = {}
    for c in cams:
        raw = sync_set[c.camera_id].depth_mm
        assert raw is not None
        cleaned = real_clean(c.camera_id, raw).astype(np.float64)
        z = exact[c.camera_id]
        both = (cleaned > 0) & (cleaned < fusion.far_mm) & np.isfinite(z)
        e = cleaned[both] - z[both]
        errors[c.camera_id] = {
            "pixels": int(both.sum()),
            "median_mm": round(float(np.median(e)), 2),
            "p01_p99_mm": [round(float(x), 1) for x in np.percentile(e, [1, 99])],
            "share_over_20mm": round(float((np.abs(e) > OUTLIER_MM).mean()), 4),
            "share_of_abs_error_from_over_20mm": round(
                float(np.abs(e)[np.abs(e) > OUTLIER_MM].sum() / np.abs(e).sum()), 3
            ),
        }
    out["sensor_depth_error"] = errors

    def outliers_exact(camera_id: str, depth_mm: np.ndarray) -> np.ndarray:
        cleaned = real_clean(camera_id, depth_mm)
        z = exact[camera_id]
        bad = (cleaned > 0) & (cleaned < fusion.far_mm) & np.isfinite(z) & (np.abs(cleaned - z) > OUTLIER_MM)
        cleaned[bad] = np.round(z[bad]).astype(np.uint16)
        return cleaned

    fusion.clean_depth = outliers_exact  # type: ignore[method-assign]
    fixed = fusion.fuse(sync_set).mesh
    out["outliers_exact"] = {k: round(evaluate(fixed, truth, n_samples=50_000)[k], 4) for k in KEYS}
    fusion.clean_depth = exact_clean  # type: ignore[method-assign]
    perfect = fusion.fuse(sync_set).mesh
    fusion.close()
    out["exact_depth"] = {k: round(evaluate(perfect, truth, n_samples=50_000)[k], 4) for k in KEYS}
    outer, _ = outer_surface(truth)  # as evaluate measures: the truth's outer surface
    points, normals = sample_surface(outer, 50_000, 1)
    seen = _seen_by_any(truth, cams, points + 1e-4 * normals, normals)
    dist, _ = SurfaceQuery(sensor).closest(points)
    out["unseen_share"] = round(float((~seen).mean()), 4)
    out["completeness_unseen_cm"] = round(100.0 * float(dist[~seen].mean()), 4)
    out["completeness_seen_cm"] = round(100.0 * float(dist[seen].mean()), 4)
    return out
