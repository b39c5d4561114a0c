"""Method ``tsdf``: per-frame multi-view TSDF fusion as a job method (see :mod:`reconstruct.fusion`)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from capture.reader import Take
from reconstruct.background import BackgroundModel, build_background
from reconstruct.cameras import load_cameras
from reconstruct.fusion import TSDFFusion, TSDFParams
from reconstruct.meshdata import write_frame_mesh, write_points
from reconstruct.methods import FrameOutput, sync_set_of
from reconstruct.volume import volume_from_rig_config

BACKGROUND_FILE = "background.npz"


def job_fusion(job: Any, params: TSDFParams, context: dict[str, Any]) -> tuple[Take, TSDFFusion]:
    """A job's take and the fusion of its rig: the job's cameras, the capture volume of the take's rig config,
    the background model :meth:`TSDFMethod.prepare` wrote (if any)."""
    take = Take.open(job.take)
    cams = load_cameras(take, job.calib)
    bg_name = context.get("background")
    background = BackgroundModel.load(Path(job.out) / bg_name) if bg_name else None
    volume = volume_from_rig_config(take.manifest.rig_config, [c.T_world_cam[:3, 3] for c in cams])
    return take, TSDFFusion(cams, params, volume, background)


class _Runner:
    def __init__(self, job: Any, params: dict[str, Any], context: dict[str, Any]) -> None:
        self.job = job
        p = TSDFParams.model_validate(params)
        self.take, self.fusion = job_fusion(job, p, context)
        self.params = p

    def run(self, trigger_index: int) -> FrameOutput:
        out_dir = Path(self.job.out)
        t0 = time.perf_counter()
        sync_set = sync_set_of(self.take, trigger_index)
        t1 = time.perf_counter()
        result = self.fusion.fuse(sync_set)
        t2 = time.perf_counter()
        outputs = {"mesh": write_frame_mesh(out_dir, trigger_index, result.mesh, self.job.mesh_format)}
        if result.points_m is not None:
            pts_path = out_dir / "frames" / f"points_{trigger_index:06d}.ply"
            write_points(result.points_m, result.points_rgb, pts_path)
            outputs["points"] = pts_path.relative_to(out_dir).as_posix()
        t3 = time.perf_counter()
        timings = {"read": t1 - t0, **result.timings_s, "fuse": t2 - t1, "write": t3 - t2}
        return FrameOutput(outputs, timings, result.stats)


class TSDFMethod:
    name = "tsdf"
    params_model = TSDFParams

    def prepare(self, job: Any, params: dict[str, Any]) -> dict[str, Any]:
        """Builds the background model once (from an empty-stage take) into the job folder."""
        if job.background is None:
            return {}
        src = Path(job.background)
        dst = Path(job.out) / BACKGROUND_FILE
        if src.suffix == ".npz":
            BackgroundModel.save(BackgroundModel.load(src), dst)
        else:
            take = Take.open(job.take)
            cams = load_cameras(take, job.calib)
            build_background(Take.open(src), cams).save(dst)
        return {"background": BACKGROUND_FILE}

    def runner(self, job: Any, params: dict[str, Any], context: dict[str, Any]) -> _Runner:
        return _Runner(job, params, context)


METHOD = TSDFMethod()
