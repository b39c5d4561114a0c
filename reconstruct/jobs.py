"""Batch reconstruction jobs: a spec, a job folder with a manifest, per-frame tasks on a local process pool or a
Ray cluster. Resumable (frames already done are skipped), outputs written atomically, one failing frame is
recorded and does not stop the job.

Job folder::

    <out>/job.json              manifest (JobManifest): spec, resolved parameters, per-frame status, timings,
                                metrics, summary; rewritten atomically after every frame
    <out>/frames/frame_NNNNNN.ply   one mesh per trigger index (PLY, OBJ or GLB), vertex colours
    <out>/frames/points_NNNNNN.ply  the fused point cloud (if the method was asked for it)
    <out>/background.npz        the background model the job used (if any)
    <out>/.job.lock             flock held by the run using the folder (one at a time); says who (JobOwner)
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from capture.reader import Take
from reconstruct.errors import JobError
from reconstruct.evaluation import summarise_metrics
from reconstruct.executors import LocalExecutor, RayExecutor
from reconstruct.jobspec import (
    MANIFEST_NAME,
    BatchSpec,
    FrameRecord,
    JobManifest,
    JobPreset,
    JobSpec,
    ResolvedJob,
    hold_job_folder,
    load_preset,
    load_yaml_model,
    now,
    parse_frames,
    read_job_manifest,
    software_versions,
    write_job_manifest,
)
from reconstruct.methods import get_method, validate_params

__all__ = [
    "BatchSpec",
    "FrameRecord",
    "JobManifest",
    "JobPreset",
    "JobSpec",
    "load_preset",
    "load_yaml_model",
    "parse_frames",
    "read_job_manifest",
    "run_job",
    "summarise",
    "write_job_manifest",
]

log = logging.getLogger(__name__)


ProgressFn = Callable[[FrameRecord, JobManifest], None]


def _identity(spec: JobSpec, params: dict[str, Any]) -> dict[str, Any]:
    """What must match for a job folder to be resumed."""
    return {
        "take": str(Path(spec.take).resolve()),
        "method": spec.method,
        "params": params,
        "calib": spec.calib,
        "background": None if spec.background is None else str(Path(spec.background).resolve()),
        "mesh_format": spec.mesh_format,
    }


def _outputs_exist(out: Path, rec: FrameRecord) -> bool:
    return bool(rec.outputs) and all((out / p).is_file() for p in rec.outputs.values())


def summarise(manifest: JobManifest, wall_s: float | None = None) -> dict[str, Any]:
    recs = list(manifest.frames.values())
    done = [r for r in recs if r.status == "done"]
    out: dict[str, Any] = {
        "frames": len(recs),
        "done": len(done),
        "failed": sum(r.status == "failed" for r in recs),
        "pending": sum(r.status == "pending" for r in recs),
    }
    stages = sorted({k for r in done for k in r.timings_s})
    out["mean_timings_s"] = {
        k: sum(r.timings_s.get(k, 0.0) for r in done) / max(1, len(done)) for k in stages
    }
    if wall_s is not None:
        out["wall_s"] = wall_s
    return out


def run_job(
    spec: JobSpec,
    *,
    progress: ProgressFn | None = None,
    cancel: threading.Event | None = None,
) -> JobManifest:
    """Runs (or resumes) a job; returns the final manifest (also in ``<out>/job.json``). The job folder is this
    run's alone while it runs: a second run on it raises JobFolderInUse naming this one."""
    cancel = cancel or threading.Event()
    method = get_method(spec.method)
    params = validate_params(method, spec.params)
    take = Take.open(spec.take)
    selected = parse_frames(spec.frames, take.trigger_indices())
    out = Path(spec.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    with hold_job_folder(out):  # before job.json is read: only the holder reads or writes it
        identity = _identity(spec, params)
        manifest: JobManifest | None = None
        if (out / MANIFEST_NAME).exists():
            manifest = read_job_manifest(out)
            if manifest.spec.get("_identity") != identity:
                raise JobError(
                    f"{out} holds a job with another take, method, parameters, calibration or format: "
                    "choose another --out folder (or delete that one)"
                )
        if manifest is None:
            manifest = JobManifest(
                take_id=take.manifest.take_id,
                spec={**spec.model_dump(mode="json"), "_identity": identity},
                params=params,
                status="running",
                created=now(),
                updated=now(),
                software=software_versions(),
            )
        manifest.spec = {**spec.model_dump(mode="json"), "_identity": identity}
        for i in selected:
            manifest.frames.setdefault(str(i), FrameRecord(trigger_index=i))
        todo = [
            i
            for i in selected
            if not (manifest.record(i).status == "done" and _outputs_exist(out, manifest.record(i)))
        ]
        log.info("job %s: %d frames selected, %d to do", out, len(selected), len(todo))
        manifest.status = "running"
        executor: LocalExecutor | RayExecutor | None = None
        if todo:  # connect first: a wrong cluster address fails before anything is written
            executor = (
                RayExecutor(spec.ray_address) if spec.executor == "ray" else LocalExecutor(spec.workers)
            )
        t0 = time.perf_counter()
        try:
            if todo and not _prepared(out, manifest.context):
                ctx = method.prepare(ResolvedJob(**_resolved_fields(spec, out, params, {})), params)
                manifest.context = {**ctx, "_prepared": True}
            write_job_manifest(out, manifest)
            resolved = ResolvedJob(**_resolved_fields(spec, out, params, manifest.context)).model_dump(
                mode="json"
            )
            t0 = time.perf_counter()
            if executor is not None:
                for raw in executor.run(resolved, todo, cancel):
                    rec = manifest.record(int(raw["trigger_index"]))
                    merged = FrameRecord.model_validate(
                        {**raw, "attempts": rec.attempts + 1, "finished": now().isoformat()}
                    )
                    manifest.frames[str(merged.trigger_index)] = merged
                    write_job_manifest(out, manifest)
                    if progress is not None:
                        progress(merged, manifest)
        finally:
            if executor is not None:
                executor.close()
        wall = time.perf_counter() - t0
        manifest.summary = summarise(manifest, wall)
        if todo:
            manifest.summary["frames_per_s"] = len(todo) / wall if wall > 0 else None
        _update_evaluation(manifest)
        statuses = {manifest.record(i).status for i in selected}
        manifest.status = (
            "cancelled" if cancel.is_set() else ("complete" if statuses == {"done"} else "partial")
        )
        write_job_manifest(out, manifest)
        return manifest


def _prepared(out: Path, context: dict[str, Any]) -> bool:
    """The method's one-off preparation is done and its files are still there."""
    if not context.get("_prepared"):
        return False
    return all((out / v).is_file() for k, v in context.items() if k != "_prepared" and isinstance(v, str))


def _resolved_fields(
    spec: JobSpec, out: Path, params: dict[str, Any], context: dict[str, Any]
) -> dict[str, Any]:
    calib = spec.calib
    if calib not in ("take", "gt"):
        calib = str(Path(calib).resolve())
    return {
        "take": str(Path(spec.take).resolve()),
        "out": str(out),
        "method": spec.method,
        "calib": calib,
        "background": None if spec.background is None else str(Path(spec.background).resolve()),
        "mesh_format": spec.mesh_format,
        "evaluate": spec.evaluate,
        "params": params,
        "context": context,
    }


def _update_evaluation(manifest: JobManifest) -> None:
    per_frame = [r.metrics for r in manifest.frames.values() if r.status == "done" and r.metrics]
    if per_frame:
        manifest.evaluation = {**(manifest.evaluation or {}), "summary": summarise_metrics(per_frame)}
