"""The Ray executor against a real local Ray cluster (``ray start --head`` on 127.0.0.1, started here): the job
connects by address, workers read the take from the shared path, outputs equal the local executor's bytes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from reconstruct.jobs import read_job_manifest
from reconstruct.raycluster import LocalRayCluster, _cluster_pids

from .conftest import SimTakes

RIG = Path(sys.executable).parent / "rig"


@pytest.fixture(scope="module")
def ray_address() -> Iterator[str]:
    cluster = LocalRayCluster(num_cpus=2)
    address = cluster.start()
    try:
        yield address
    finally:
        cluster.stop()
        assert _cluster_pids(str(cluster.temp_dir)) == []


def test_ray_job_matches_the_local_executor_byte_for_byte(
    ray_address: str, sim_takes: SimTakes, job_dir: Path, tmp_path: Path
) -> None:
    out = tmp_path / "ray-job"
    cmd = [
        str(RIG),
        "reconstruct",
        str(sim_takes.subject),
        "--out",
        str(out),
        "--calib",
        "gt",
        "--background",
        str(sim_takes.empty),
        "--ray-address",
        ray_address,
        "--json",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["status"] == "complete"
    ray_m = read_job_manifest(out)
    local_m = read_job_manifest(job_dir)
    assert ray_m.spec["executor"] == "ray" and local_m.spec["executor"] == "local"
    for key in ("0", "1"):
        rec = ray_m.frames[key]
        assert rec.status == "done"
        assert (out / rec.outputs["mesh"]).read_bytes() == (
            job_dir / local_m.frames[key].outputs["mesh"]
        ).read_bytes()
    assert (out / "background.npz").read_bytes() == (job_dir / "background.npz").read_bytes()
    # frames ran in Ray worker processes, not in this one
    assert all(r.worker and not r.worker.endswith(f":{os.getpid()}") for r in ray_m.frames.values())


def test_unreachable_cluster_is_a_clear_error(sim_takes: SimTakes, tmp_path: Path) -> None:
    from reconstruct.raycluster import free_port

    cmd = [
        str(RIG),
        "reconstruct",
        str(sim_takes.subject),
        "--out",
        str(tmp_path / "job"),
        "--calib",
        "gt",
        "--ray-address",
        f"127.0.0.1:{free_port()}",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert "Ray cluster" in proc.stderr and "Traceback" not in proc.stderr


def test_pifu_job_on_ray_matches_the_local_executor(
    ray_address: str, sim_takes: SimTakes, tmp_path: Path
) -> None:
    """The shipped PIFu-RGBD model runs in Ray workers (the model is read from the path in the job context)."""
    from reconstruct.jobs import JobSpec, run_job

    common = {
        "take": sim_takes.subject,
        "method": "pifu-rgbd",
        "frames": "0:1",
        "calib": "gt",
        "background": sim_takes.empty,
        "params": {"voxel_m": 0.02, "coarse_voxel_m": 0.08, "colour": True},
    }
    local = run_job(JobSpec(out=tmp_path / "local", workers=1, **common))  # type: ignore[arg-type]
    ray = run_job(JobSpec(out=tmp_path / "ray", executor="ray", ray_address=ray_address, **common))  # type: ignore[arg-type]
    assert local.status == ray.status == "complete"
    a, b = local.frames["0"], ray.frames["0"]
    assert b.worker and not b.worker.endswith(f":{os.getpid()}")
    assert (tmp_path / "ray" / b.outputs["mesh"]).read_bytes() == (
        tmp_path / "local" / a.outputs["mesh"]
    ).read_bytes()


def test_window_job_on_ray_matches_the_local_executor(
    ray_address: str, sim_takes: SimTakes, tmp_path: Path
) -> None:
    """Sliding-window fusion in Ray workers: each frame reads its neighbour from the shared take and tracks it
    there; the mesh equals the local executor's byte for byte (the tracker is deterministic)."""
    from reconstruct.jobs import JobSpec, run_job

    common = {
        "take": sim_takes.subject,
        "method": "tsdf-window",
        "frames": "0:1",
        "calib": "gt",
        "background": sim_takes.empty,
    }
    local = run_job(JobSpec(out=tmp_path / "local", workers=1, **common))  # type: ignore[arg-type]
    ray = run_job(JobSpec(out=tmp_path / "ray", executor="ray", ray_address=ray_address, **common))  # type: ignore[arg-type]
    assert local.status == ray.status == "complete"
    a, b = local.frames["0"], ray.frames["0"]
    assert b.worker and not b.worker.endswith(f":{os.getpid()}")
    assert b.stats["window"]["used"] == [1] == a.stats["window"]["used"]
    assert (tmp_path / "ray" / b.outputs["mesh"]).read_bytes() == (
        tmp_path / "local" / a.outputs["mesh"]
    ).read_bytes()
