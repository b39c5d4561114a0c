"""Evaluation of a job's meshes against a simulated take's ground truth (``gt/subject_NNNN.ply``): the
per-frame figures of :mod:`reconstruct.metrics` and, over frames with consecutive trigger indices, the flicker of
:mod:`reconstruct.temporal_metrics`."""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from capture.reader import Take
from reconstruct.errors import GroundTruthError, JobError
from reconstruct.jobspec import hold_job_folder, read_job_manifest, write_job_manifest
from reconstruct.meshdata import MeshData, read_mesh
from reconstruct.metrics import DEFAULT_SAMPLES, DEFAULT_SEED, evaluate
from reconstruct.temporal_metrics import DEFAULT_CAP_MM, FlickerMeter

log = logging.getLogger(__name__)

TEMPORAL_FRAME_KEYS = ("flicker_mm", "fixed_point_abs_error_mm", "fixed_point_signed_error_mm")

SUMMARY_KEYS = (
    "chamfer_cm",
    "accuracy_cm",
    "completeness_cm",
    "normal_consistency",
    "fscore@0.5cm",
    "fscore@1cm",
    "fscore@2cm",
    "completeness@1cm",
    "flicker_mm",  # frames whose previous trigger index was evaluated too (rig eval)
    "fixed_point_abs_error_mm",
)


def gt_mesh_path(take_path: Path, trigger_index: int) -> Path:
    """The true subject surface of one trigger index of a simulated take."""
    take = Take.open(take_path)
    gt = take.gt_path
    if gt is None or not gt.is_dir():
        raise GroundTruthError(
            f"take {take.manifest.take_id} has no ground truth (gt/): only simulated takes can be evaluated"
        )
    frame_json = gt / f"frame_{trigger_index:04d}.json"
    name = f"subject_{trigger_index:04d}.ply"
    if frame_json.is_file():
        name = json.loads(frame_json.read_text()).get("subject_mesh_file") or name
    path = gt / name
    if not path.is_file():
        raise GroundTruthError(
            f"take {take.manifest.take_id} has no subject surface for trigger {trigger_index} ({path})"
        )
    return path


def evaluate_frame(
    job_dir: Path,
    mesh_rel: str,
    take_path: Path,
    trigger_index: int,
    n_samples: int = DEFAULT_SAMPLES,
    seed: int = DEFAULT_SEED,
) -> dict[str, Any]:
    recon, truth = read_frame_meshes(job_dir, mesh_rel, take_path, trigger_index)
    return evaluate(recon, truth, n_samples, seed)


def read_frame_meshes(
    job_dir: Path, mesh_rel: str, take_path: Path, trigger_index: int
) -> tuple[MeshData, MeshData]:
    """A job's mesh of one frame and the true subject surface of that trigger index."""
    return read_mesh(job_dir / mesh_rel), read_mesh(gt_mesh_path(take_path, trigger_index))


def summarise_metrics(per_frame: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean, worst and count of the main figures over frames."""
    out: dict[str, Any] = {"frames": len(per_frame)}
    for k in SUMMARY_KEYS:
        vals = np.array([m[k] for m in per_frame if k in m], dtype=np.float64)
        if vals.size:
            higher_better = k.startswith(("fscore", "completeness@", "normal"))
            out[k] = {
                "mean": float(vals.mean()),
                "worst": float(vals.min() if higher_better else vals.max()),
            }
    return out


def evaluate_job(
    job_dir: Path,
    gt_take: Path,
    n_samples: int = DEFAULT_SAMPLES,
    seed: int = DEFAULT_SEED,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Metrics of every done frame of a job folder against ``gt_take``; written into ``job.json`` too.
    Frames whose previous trigger index is done too add ``flicker_mm`` (that pair's flicker), and every frame
    ``fixed_point_abs_error_mm`` / ``fixed_point_signed_error_mm`` (:class:`FlickerMeter`, ``n_samples`` fixed
    true surface points); ``temporal`` holds the flicker over the job (its series per frame pair), or why there
    is none. Returns ``{"frames": {trigger_index: metrics}, "summary": ..., "temporal": ...}``."""
    job_dir = Path(job_dir)
    if not job_dir.is_dir():
        raise JobError(f"{job_dir} is not a folder: pass a job folder written by 'rig reconstruct'")
    with hold_job_folder(job_dir):  # job.json is written by one process at a time (a running job holds it)
        manifest = read_job_manifest(job_dir)
        done = [r for r in manifest.frames.values() if r.status == "done" and "mesh" in r.outputs]
        if not done:
            raise JobError(f"job {job_dir} has no finished frames to evaluate: run 'rig reconstruct' first")
        per_frame: dict[str, dict[str, Any]] = {}
        meter: FlickerMeter | None = FlickerMeter(n_samples, seed)
        skipped: str | None = None
        for n, rec in enumerate(sorted(done, key=lambda r: r.trigger_index)):
            recon, truth = read_frame_meshes(job_dir, rec.outputs["mesh"], gt_take, rec.trigger_index)
            m = evaluate(recon, truth, n_samples, seed)
            if meter is not None:
                try:
                    m.update(meter.add(rec.trigger_index, recon, truth))
                except (
                    GroundTruthError
                ) as e:  # a truth without fixed topology: the per-frame figures still hold
                    log.warning("no flicker for %s: %s", job_dir, e)
                    meter, skipped = None, str(e)
            per_frame[str(rec.trigger_index)] = m
            manifest.frames[str(rec.trigger_index)].metrics = m
            if progress is not None:
                progress(n + 1, len(done))
        if meter is not None and meter.n_pairs > 0:
            temporal: dict[str, Any] = meter.result().to_json()
        else:
            temporal = {
                "skipped": skipped or "fewer than two frames with consecutive trigger indices are done"
            }
        if skipped is not None:  # figures of the frames before the truth changed would be a partial answer
            for m in per_frame.values():
                for k in TEMPORAL_FRAME_KEYS:
                    m.pop(k, None)
        summary = summarise_metrics(list(per_frame.values()))
        manifest.evaluation = {
            "gt_take": str(Path(gt_take).resolve()),
            "samples": n_samples,
            "seed": seed,
            "conventions": "accuracy = reconstruction->truth, completeness = truth->reconstruction, "
            "chamfer = their mean (cm); fscore/completeness@1cm on closest-point distances; flicker = mean "
            "over frame pairs (t-1, t) of |e_t - e_t-1| at fixed true surface points, e = signed distance to the "
            f"reconstruction (mm, positive where the reconstruction lies inside the truth, capped at "
            f"{DEFAULT_CAP_MM:g} mm)",
            "summary": summary,
            "temporal": temporal,
        }
        write_job_manifest(job_dir, manifest)
        return {"frames": per_frame, "summary": summary, "temporal": temporal}
