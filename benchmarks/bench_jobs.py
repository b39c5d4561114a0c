"""Batch job throughput: the Ray executor on a real local cluster with 1 and 2 workers (CPUs), and the local
process pool with 1 and 2 workers as the baseline, on the same simulated take (4 cameras, clothed subject).

Frames per second two ways: ``wall`` (job start to end: includes starting workers, importing Open3D, opening
the take) and ``steady`` (after each worker's first frame: (n - k) frames over the time from the k-th to the
last completion, k = workers). The goal: Ray with 2 workers >= 1.6x the throughput of 1 worker.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.bench_fusion import make_takes
from reconstruct.jobs import JobManifest, JobSpec, run_job
from reconstruct.raycluster import LocalRayCluster


def _throughput(manifest: JobManifest, workers: int, wall_s: float) -> dict[str, Any]:
    done = sorted(r.finished.timestamp() for r in manifest.frames.values() if r.finished is not None)
    n = len(done)
    steady = None
    if n > workers and done[-1] > done[workers - 1]:
        steady = (n - workers) / (done[-1] - done[workers - 1])
    return {
        "frames": n,
        "failed": manifest.summary["failed"],
        "wall_s": round(wall_s, 2),
        "wall_fps": round(n / wall_s, 3),
        "steady_fps": None if steady is None else round(steady, 3),
    }


def _job(subject: Path, empty: Path, out: Path, **kw: Any) -> tuple[JobManifest, float]:
    spec = JobSpec(take=subject, out=out, calib="gt", background=empty, **kw)
    t0 = time.perf_counter()
    manifest = run_job(spec)
    return manifest, time.perf_counter() - t0


def _best(runs: list[dict[str, Any]]) -> dict[str, Any]:
    best = max(runs, key=lambda r: r["steady_fps"] or r["wall_fps"])
    return {
        **best,
        "runs_steady_fps": [r["steady_fps"] for r in runs],
        "runs_wall_fps": [r["wall_fps"] for r in runs],
    }


def run(frames: int = 8, repeats: int = 2) -> dict[str, Any]:
    """Each configuration runs ``repeats`` times and reports its best run (the machine is shared: best-of-N
    is the least disturbed figure). Ray clusters are warmed with a 2-frame job first, so worker start-up is
    not in the measured runs; the local pool starts its workers in every job (that is how it runs)."""
    result: dict[str, Any] = {"frames": frames, "repeats": repeats, "load_average_start": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="bench-jobs-") as tmp:
        root = Path(tmp)
        subject, empty = make_takes("sim-4cam", root, subject_frames=frames, empty_frames=2)
        for workers in (1, 2):
            runs = []
            for rep in range(repeats):
                m, wall = _job(subject, empty, root / f"local{workers}-{rep}", workers=workers)
                runs.append(_throughput(m, workers, wall))
            result[f"local_{workers}_workers"] = _best(runs)
        for workers in (1, 2):
            with LocalRayCluster(num_cpus=workers) as address:
                ray_kw: dict[str, Any] = {"executor": "ray", "ray_address": address}
                _job(subject, empty, root / f"ray{workers}-warm", frames="0:2", **ray_kw)
                runs = []
                for rep in range(repeats):
                    m, wall = _job(subject, empty, root / f"ray{workers}-{rep}", **ray_kw)
                    runs.append(_throughput(m, workers, wall))
            result[f"ray_{workers}_workers"] = _best(runs)
    for kind in ("local", "ray"):
        one, two = result[f"{kind}_1_workers"], result[f"{kind}_2_workers"]
        result[f"{kind}_speedup_2_vs_1"] = {
            "wall": round(two["wall_fps"] / one["wall_fps"], 2),
            "steady": None
            if not (one["steady_fps"] and two["steady_fps"])
            else round(two["steady_fps"] / one["steady_fps"], 2),
        }
    result["load_average_end"] = os.getloadavg()
    return result
