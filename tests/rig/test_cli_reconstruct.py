"""`rig reconstruct` and `rig eval` as a user runs them (real subprocesses on a simulated take)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from tests.reconstruct.conftest import SimTakes, shared_sim_takes

RIG = Path(sys.executable).parent / "rig"


def rig(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(RIG), *map(str, args)], capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def takes(tmp_path_factory: pytest.TempPathFactory) -> SimTakes:
    return shared_sim_takes(tmp_path_factory)


@pytest.fixture(scope="module")
def job(takes: SimTakes, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cli-job") / "job"
    proc = rig(
        "reconstruct", takes.subject, "--out", out, "--calib", "gt", "--background", takes.empty,
        "--preset", "tsdf-fast", "--param", "voxel_size_m=0.008", "--frames", "0:1", "--workers", "1", "--json",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["status"] == "complete" and result["summary"]["done"] == 1
    return out


def test_reconstruct_writes_a_job_folder(job: Path) -> None:
    manifest = json.loads((job / "job.json").read_text())
    assert manifest["params"]["voxel_size_m"] == 0.008  # --param over the preset
    assert manifest["params"]["decimate_triangles"] == 60000  # from configs/reconstruct/tsdf-fast.yaml
    mesh = job / manifest["frames"]["0"]["outputs"]["mesh"]
    assert mesh.suffix == ".ply" and mesh.stat().st_size > 100_000


def test_eval_prints_and_records_metrics(job: Path, takes: SimTakes) -> None:
    proc = rig("eval", job, "--gt", takes.subject, "--samples", "20000", "--json")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    m = report["frames"]["0"]
    assert m["fscore@1cm"] > 0.85 and m["chamfer_cm"] < 0.6 and m["samples"] == 20000
    assert set(report["summary"]) >= {"chamfer_cm", "fscore@1cm", "completeness@1cm", "normal_consistency"}
    manifest = json.loads((job / "job.json").read_text())
    assert manifest["frames"]["0"]["metrics"]["chamfer_cm"] == m["chamfer_cm"]
    assert manifest["evaluation"]["summary"]["frames"] == 1
    # one frame: no flicker, and the reason is recorded
    assert "flicker_mm" not in report["summary"] and "consecutive" in report["temporal"]["skipped"]
    assert manifest["evaluation"]["temporal"] == report["temporal"]
    table = rig("eval", job, "--gt", takes.subject, "--samples", "5000")
    assert table.returncode == 0 and "completeness" in table.stdout and "chamfer" in table.stdout
    assert "no flicker" in table.stdout


@pytest.fixture(scope="module")
def two_jobs(takes: SimTakes, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A job of frames 0 and 1, and a copy of it whose frame 1 mesh is moved 4 mm outwards (a flickering method)."""
    import shutil

    import numpy as np
    import open3d as o3d

    from reconstruct.meshdata import MeshData, read_mesh, write_mesh

    root = tmp_path_factory.mktemp("cli-two")
    a, b = root / "per-frame", root / "pushed"
    proc = rig(
        "reconstruct", takes.subject, "--out", a, "--calib", "gt", "--background", takes.empty,
        "--preset", "tsdf-fast", "--param", "voxel_size_m=0.008", "--frames", "0:2", "--workers", "1", "--json",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    shutil.copytree(a, b)
    rel = json.loads((b / "job.json").read_text())["frames"]["1"]["outputs"]["mesh"]
    mesh = read_mesh(b / rel)
    o3 = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(mesh.vertices_m), o3d.utility.Vector3iVector(mesh.triangles)
    )
    o3.compute_vertex_normals()  # frame 1 moved 4 mm outwards: every fixed point's error changes by ~4 mm
    write_mesh(MeshData(mesh.vertices_m + 0.004 * np.asarray(o3.vertex_normals), mesh.triangles), b / rel)
    return a, b


def test_eval_compares_two_jobs_with_flicker_and_a_picture(
    two_jobs: tuple[Path, Path], takes: SimTakes, tmp_path: Path
) -> None:
    a, b = two_jobs
    png = tmp_path / "cmp.png"
    proc = rig(
        "eval", a, "--gt", takes.subject, "--samples", "5000", "--compare", b, "--picture", png, "--json"
    )
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert "flicker_mm" not in report["frames"]["0"] and report["frames"]["1"]["flicker_mm"] > 0
    assert report["temporal"]["pairs"] == [[0, 1]]
    flicker_a = report["summary"]["flicker_mm"]["mean"]
    assert 0.3 < flicker_a < 10.0
    other = report["compare"]
    assert other["job"] == str(b) and other["summary"]["flicker_mm"]["mean"] > flicker_a + 1.0
    assert json.loads((b / "job.json").read_text())["evaluation"]["temporal"]["flicker_mm"] is not None
    pic = report["picture"]
    assert pic["frames"] == [0, 1] and pic["rows"] == ["truth", "per-frame", "pushed"]
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = rig("eval", a, "--gt", takes.subject, "--samples", "1000", "--compare", b)
    assert table.returncode == 0, table.stderr
    assert "flicker" in table.stdout and "second / first" in table.stdout
    proc = rig(
        "eval", a, "--gt", takes.subject, "--samples", "5000", "--picture", png, "--picture-frames", "5:9"
    )
    assert (
        proc.returncode == 2 and "selects no trigger index" in proc.stderr and "Traceback" not in proc.stderr
    )


def test_second_run_from_a_spec_file_has_nothing_to_do(job: Path, takes: SimTakes, tmp_path: Path) -> None:
    """The same job written as a spec file (preset and --param spelt out) resumes the folder: all done."""
    spec = tmp_path / "job.yaml"
    spec.write_text(
        yaml.safe_dump(
            {
                "takes": [str(takes.subject)],
                "out": str(job),
                "frames": "0:1",
                "calib": "gt",
                "background": str(takes.empty),
                "params": {
                    "voxel_size_m": 0.008,
                    "carve_free_space": False,
                    "fill_unobserved": False,
                    "depth_upsample": 1,
                    "decimate_triangles": 60000,
                },
            }
        )
    )
    proc = rig("reconstruct", "--spec", spec)
    assert proc.returncode == 0, proc.stderr
    assert "nothing to do" in proc.stdout
    bad = tmp_path / "bad.yaml"
    bad.write_text(f"takes: [{takes.subject}]\nout: {tmp_path / 'o'}\nframe: '0:1'\n")
    proc = rig("reconstruct", "--spec", bad)
    assert proc.returncode == 2 and "frame" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--method", "nerf"], "choose one of function4d, pifu, pifu-rgbd, tsdf, tsdf-window"),
        (["--frames", "5:3"], "B must be greater than A"),
        (["--param", "voxel_size_m=-1"], "voxel_size_m"),
        (["--preset", "no-such-preset"], "configs/reconstruct"),
    ],
)
def test_user_errors_are_one_line(takes: SimTakes, tmp_path: Path, args: list[str], message: str) -> None:
    proc = rig("reconstruct", takes.subject, "--out", tmp_path / "x", "--calib", "gt", *args)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr and "Traceback" not in proc.stderr


def test_eval_needs_a_job_folder_and_ground_truth(takes: SimTakes, tmp_path: Path, job: Path) -> None:
    proc = rig("eval", tmp_path, "--gt", takes.subject)
    assert proc.returncode == 2 and "job folder" in proc.stderr
    proc = rig("eval", job, "--gt", takes.empty)  # an empty stage has no subject surface
    assert proc.returncode == 2 and "no subject surface" in proc.stderr and "Traceback" not in proc.stderr
