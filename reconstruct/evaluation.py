"""Evaluation of a job's meshes against a simulated take's ground truth (``gt/subject_NNNN.ply``)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from capture.reader import Take
from reconstruct.errors import GroundTruthError, JobError
from reconstruct.jobspec import hold_job_folder, read_job_manifest, write_job_manifest
from reconstruct.meshdata import MeshData, read_mesh
from reconstruct.metrics import DEFAULT_SAMPLES, DEFAULT_SEED, evaluate

SUMMARY_KEYS = (
    "chamfer_cm",
    "accuracy_cm",
    "completeness_cm",
    "normal_consistency",
    "fscore@0.5cm",
    "fscore@1cm",
    "fscore@2cm",
    "completeness@1cm",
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
    recon = read_mesh(job_dir / mesh_rel)
    truth: MeshData = read_mesh(gt_mesh_path(take_path, trigger_index))
    return evaluate(recon, truth, n_samples, seed)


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
    Returns ``{"frames": {trigger_index: metrics}, "summary": ...}``."""
    job_dir = Path(job_dir)
    if not job_dir.is_dir():
        raise JobError(f"{job_dir} is not a folder: pass a job folder written by 'rig reconstruct'")
    with hold_job_folder(job_dir):  # job.json is written by one process at a time (a running job holds it)
        manifest = read_job_manifest(job_dir)
        done = [r for r in manifest.frames.values() if r.status == "done" and "mesh" in r.outputs]
        if not done:
            raise JobError(f"job {job_dir} has no finished frames to evaluate: run 'rig reconstruct' first")
        per_frame: dict[str, dict[str, Any]] = {}
        for n, rec in enumerate(sorted(done, key=lambda r: r.trigger_index)):
            m = evaluate_frame(job_dir, rec.outputs["mesh"], gt_take, rec.trigger_index, n_samples, seed)
            per_frame[str(rec.trigger_index)] = m
            manifest.frames[str(rec.trigger_index)].metrics = m
            if progress is not None:
                progress(n + 1, len(done))
        summary = summarise_metrics(list(per_frame.values()))
        manifest.evaluation = {
            "gt_take": str(Path(gt_take).resolve()),
            "samples": n_samples,
            "seed": seed,
            "conventions": "accuracy = reconstruction->truth, completeness = truth->reconstruction, "
            "chamfer = their mean (cm); fscore/completeness@1cm on closest-point distances",
            "summary": summary,
        }
        write_job_manifest(job_dir, manifest)
        return {"frames": per_frame, "summary": summary}
