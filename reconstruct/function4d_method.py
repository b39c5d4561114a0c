"""Method ``function4d``: Function4D's two halves, sliding-window fusion feeding the PIFu-RGBD network.

Per frame: the frame is fused with its tracked neighbours (:mod:`reconstruct.temporal.window`, as method
``tsdf-window``); the fused surface is rendered (ray cast) into every camera's undistorted canvas, and that depth,
within the frame's own silhouette, replaces the camera's depth as the shipped (or given) PIFu-RGBD model's input:
its depth channel and truncated projective SDF feature see the window's less noisy, less holed depth. The rest
is method ``pifu-rgbd``. The window's report is in each frame's stats (``window``), as for ``tsdf-window``.
"""

from __future__ import annotations

import time
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import open3d as o3d
from pydantic import Field

from reconstruct.errors import ReconstructError
from reconstruct.meshdata import MeshData, tensor
from reconstruct.pifu.views import FrameViews
from reconstruct.pifu_method import PifuMethod, PifuParams
from reconstruct.pifu_method import _Runner as PifuRunner
from reconstruct.temporal.tracker import TrackParams
from reconstruct.temporal.window import WindowParams
from reconstruct.window_method import _Runner as WindowRunner

F64 = npt.NDArray[np.float64]
U16 = npt.NDArray[np.uint16]

_WINDOW = WindowParams()


class Function4DParams(PifuParams):
    """Parameters of method ``function4d``: PIFu-RGBD's, and the window's main ones (TSDF defaults otherwise)."""

    kind: Literal["function4d"] = Field("function4d", description="method name (always 'function4d')")  # type: ignore[assignment]
    radius: int = Field(_WINDOW.radius, ge=1, le=4, description="window: neighbours on each side")
    node_spacing_m: float = Field(
        TrackParams().node_spacing_m, gt=0.01, le=0.3, description="window tracker: ED node spacing, metres"
    )
    track_iterations: int = Field(
        TrackParams().iterations, ge=0, le=50, description="window tracker: iterations"
    )
    reject_m: float = Field(
        _WINDOW.reject_m, gt=0.0, le=0.5, description="window: rejection distance, metres"
    )
    max_residual_m: float = Field(
        _WINDOW.max_residual_m, gt=0.0, description="window: a neighbour tracked worse than this is left out"
    )

    def window_params(self) -> dict[str, Any]:
        keys = ("radius", "node_spacing_m", "track_iterations", "reject_m", "max_residual_m")
        return WindowParams(**{k: getattr(self, k) for k in keys}).model_dump(mode="json")


def render_depth(mesh: MeshData, K: F64, T_world_cam: F64, width: int, height: int) -> U16:
    """The mesh's depth (uint16 mm along the optical axis, 0 = no surface) in a pinhole camera."""
    if mesh.n_triangles == 0:
        return np.zeros((height, width), np.uint16)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        tensor(np.ascontiguousarray(mesh.vertices_m, np.float32)),
        tensor(np.ascontiguousarray(mesh.triangles, np.uint32)),
    )
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    d_world = d_cam @ T_world_cam[:3, :3].T  # unit z in the camera: the hit distance is the depth
    origins = np.broadcast_to(T_world_cam[:3, 3], d_world.shape)
    rays = np.concatenate([origins, d_world], axis=-1).astype(np.float32)
    t = scene.cast_rays(tensor(rays))["t_hit"].numpy()
    ok = np.isfinite(t) & (t > 0)
    return np.where(ok, np.clip(np.round(t * 1000.0), 0, 65535), 0).astype(np.uint16)


class _Runner(PifuRunner):
    def __init__(self, job: Any, params: dict[str, Any], context: dict[str, Any]) -> None:
        p = Function4DParams.model_validate(params)
        pifu_params = p.model_dump(mode="json", include=set(PifuParams.model_fields) - {"kind"})
        super().__init__(job, {**pifu_params, "kind": "pifu-rgbd"}, context, "rgbd")
        self.window = WindowRunner(job, p.window_params(), context)

    def _views(
        self, trigger_index: int, sync_set: dict[str, Any]
    ) -> tuple[FrameViews, dict[str, float], dict[str, Any]]:
        result, report, timings = self.window.fuse(trigger_index)
        t0 = time.perf_counter()
        fused: dict[str, U16] = {}
        for cid in sync_set:
            if cid not in self._image:
                continue
            K, width, height = self._image[cid]
            T = self.window.window.fusion.camera(cid).T_world_cam
            fused[cid] = render_depth(result.mesh, K, T, width, height)
        if not fused:
            raise ReconstructError(f"trigger {trigger_index}: no calibrated camera in the sync set")
        t1 = time.perf_counter()
        views = self.builder.build(sync_set, fused)
        window_timings = {
            f"window_{k}": v for k, v in timings.items() if k in ("read", "track", "warp", "window")
        }
        stats = {**report.as_stats(), "fused_depth_cameras": len(fused)}
        return views, {**window_timings, "render_depth": t1 - t0}, stats


class Function4DMethod(PifuMethod):
    params_model = Function4DParams

    def __init__(self) -> None:
        super().__init__("function4d", "rgbd")

    def runner(self, job: Any, params: dict[str, Any], context: dict[str, Any]) -> _Runner:
        return _Runner(job, params, context)


METHOD = Function4DMethod()
