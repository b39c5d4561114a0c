"""Batch jobs on the local executor: manifest, resumability, a failing frame, spec checks, one run per folder."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
import psutil
import pytest

from capture.index import IndexEntry, add_entry, read_index, write_index
from reconstruct.errors import JobError, JobFolderInUse
from reconstruct.jobs import BatchSpec, JobSpec, load_preset, parse_frames, read_job_manifest, run_job
from reconstruct.jobspec import LOCK_NAME, JobOwner, hold_job_folder
from reconstruct.meshdata import MeshData, read_mesh, write_mesh

from .conftest import SimTakes


def test_job_writes_meshes_and_a_manifest_with_metrics(job_dir: Path) -> None:
    m = read_job_manifest(job_dir)
    assert m.status == "complete" and set(m.frames) == {"0", "1"}
    for rec in m.frames.values():
        assert rec.status == "done" and rec.attempts == 1
        mesh = read_mesh(job_dir / rec.outputs["mesh"])
        assert mesh.n_triangles > 50_000 and mesh.colours_rgb is not None
        assert rec.timings_s["integrate"] > 0 and rec.timings_s["mesh"] > 0
        assert rec.metrics is not None and rec.metrics["fscore@1cm"] > 0.9
    assert m.summary["done"] == 2 and m.summary["failed"] == 0
    assert m.evaluation is not None and m.evaluation["summary"]["frames"] == 2
    assert (job_dir / "background.npz").is_file()
    assert m.params["weight_threshold"] == 0.5  # validated and completed with defaults
    assert "open3d" in m.software


def test_rerun_skips_done_frames_and_redoes_missing_outputs(job_dir: Path, sim_takes: SimTakes) -> None:
    spec = JobSpec(take=sim_takes.subject, out=job_dir, calib="gt", background=sim_takes.empty, workers=1)
    mesh0 = job_dir / "frames" / "frame_000000.ply"
    mesh1 = job_dir / "frames" / "frame_000001.ply"
    before = mesh1.stat().st_mtime_ns
    again = run_job(spec)
    assert again.status == "complete" and "frames_per_s" not in again.summary  # nothing to do
    assert all(r.attempts == 1 for r in again.frames.values())
    data0 = mesh0.read_bytes()
    mesh0.unlink()
    third = run_job(spec)
    assert third.record(0).attempts == 2 and third.record(1).attempts == 1
    assert mesh1.stat().st_mtime_ns == before
    assert mesh0.read_bytes() == data0  # deterministic: the same bytes again


def test_another_spec_in_the_same_folder_is_refused(job_dir: Path, sim_takes: SimTakes) -> None:
    spec = JobSpec(
        take=sim_takes.subject,
        out=job_dir,
        calib="gt",
        background=sim_takes.empty,
        params={"voxel_size_m": 0.01},
    )
    with pytest.raises(JobError, match="another --out folder"):
        run_job(spec)


def test_a_failing_frame_is_recorded_and_the_job_goes_on(sim_takes: SimTakes, tmp_path: Path) -> None:
    """A trigger index whose frames are missing from the MCAPs (a damaged index) fails alone."""
    take = tmp_path / "damaged"
    shutil.copytree(sim_takes.subject, take)
    index = read_index(take)
    assert index is not None
    cams = sorted(index[0])
    for cid in cams:
        add_entry(index, 99, cid, IndexEntry(10_000, index[1][cid].log_time_ns + 10**9))
    write_index(take, index, cams)
    out = tmp_path / "job"
    spec = JobSpec(take=take, out=out, calib="gt", workers=1, params={"fill_unobserved": False})
    m = run_job(spec)
    assert m.status == "partial"
    assert m.record(99).status == "failed" and "no depth" in (m.record(99).error or "")
    assert m.record(0).status == "done" and m.record(1).status == "done"
    assert m.summary["failed"] == 1
    on_disk = json.loads((out / "job.json").read_text())
    assert on_disk["frames"]["99"]["status"] == "failed"


def test_unknown_method_lists_the_known_ones(sim_takes: SimTakes, tmp_path: Path) -> None:
    with pytest.raises(JobError, match="choose one of function4d, pifu, pifu-rgbd, tsdf, tsdf-window"):
        run_job(JobSpec(take=sim_takes.subject, out=tmp_path, method="nerf"))


def test_bad_parameter_is_named(sim_takes: SimTakes, tmp_path: Path) -> None:
    with pytest.raises(JobError, match="voxel_sise_m"):
        run_job(JobSpec(take=sim_takes.subject, out=tmp_path, params={"voxel_sise_m": 0.01}))


def test_frame_ranges() -> None:
    avail = [0, 1, 2, 3, 5, 8]
    assert parse_frames(None, avail) == avail
    assert parse_frames("1:4", avail) == [1, 2, 3]
    assert parse_frames("3:", avail) == [3, 5, 8]
    assert parse_frames(":2", avail) == [0, 1]
    assert parse_frames("5", avail) == [5]
    for bad in ("4:2", "a:b", "20:30", "4"):
        with pytest.raises(JobError):
            parse_frames(bad, avail)


def test_batch_spec_gives_each_take_its_folder(tmp_path: Path) -> None:
    one = BatchSpec(takes=[tmp_path / "a"], out=tmp_path / "out").jobs()
    assert [j.out for j in one] == [tmp_path / "out"]
    two = BatchSpec(takes=[tmp_path / "a", tmp_path / "b"], out=tmp_path / "out", frames="0:3").jobs()
    assert [j.out for j in two] == [tmp_path / "out" / "a", tmp_path / "out" / "b"]
    assert all(j.frames == "0:3" for j in two)


@pytest.mark.parametrize("fmt", ["ply", "obj", "glb"])
def test_mesh_formats_round_trip_with_colours(fmt: str, tmp_path: Path) -> None:
    s = MeshData.from_o3d(o3d.geometry.TriangleMesh.create_sphere(0.3, 20))
    rng = np.random.default_rng(0)
    mesh = MeshData(s.vertices_m, s.triangles, rng.integers(0, 255, (s.n_vertices, 3), dtype=np.uint8))
    path = tmp_path / f"m.{fmt}"
    write_mesh(mesh, path)
    back = read_mesh(path)
    assert back.n_triangles == mesh.n_triangles
    assert back.colours_rgb is not None
    # files may store float32: compare in a canonical order of the rounded coordinates
    a = MeshData(np.round(mesh.vertices_m, 5) + 0.0, mesh.triangles, mesh.colours_rgb).canonical()
    b = MeshData(np.round(back.vertices_m, 5) + 0.0, back.triangles, back.colours_rgb).canonical()
    np.testing.assert_allclose(a.vertices_m, b.vertices_m, atol=1e-5)
    np.testing.assert_array_equal(a.triangles, b.triangles)
    np.testing.assert_array_equal(a.colours_rgb, b.colours_rgb)


def test_canonical_order_ignores_vertex_and_triangle_order() -> None:
    s = MeshData.from_o3d(o3d.geometry.TriangleMesh.create_sphere(0.3, 20))
    rng = np.random.default_rng(1)
    perm = rng.permutation(s.n_vertices)
    inv = np.argsort(perm)
    shuffled = MeshData(s.vertices_m[perm], inv[s.triangles][rng.permutation(s.n_triangles)].astype(np.int32))
    shuffled = MeshData(shuffled.vertices_m, np.roll(shuffled.triangles, 1, axis=1))  # same orientation
    a, b = s.canonical(), shuffled.canonical()
    np.testing.assert_array_equal(a.vertices_m, b.vertices_m)
    np.testing.assert_array_equal(a.triangles, b.triangles)


CONFIGS = sorted((Path(__file__).resolve().parents[2] / "configs" / "reconstruct").glob("*.yaml"))
PRESETS = [p for p in CONFIGS if not p.stem.startswith("pifu-")]


@pytest.mark.parametrize("path", PRESETS, ids=[p.stem for p in PRESETS])
def test_every_preset_validates(path: Path) -> None:
    preset = load_preset(path)
    assert preset.method == "tsdf" and preset.description


@pytest.mark.parametrize("name", ["pifu-data", "pifu-rgbd"])
def test_a_pifu_config_is_not_taken_for_a_preset(name: str) -> None:
    with pytest.raises(JobError, match=r"is a PIFu (dataset|training) config .*not a reconstruction preset"):
        load_preset(CONFIGS[0].parent / f"{name}.yaml")


def test_a_bad_preset_names_file_and_field(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("kind: reconstruct-preset\nmethod: tsdf\nparams: {voxel_size_m: 0.006, trunc: 3}\n")
    with pytest.raises(JobError, match=r"bad.yaml.*trunc"):
        load_preset(bad)


# ---------------------------------------------------------------- one run per job folder

RIG = Path(sys.executable).parent / "rig"
FAST = {"voxel_size_m": 0.02, "carve_free_space": False, "fill_unobserved": False, "depth_upsample": 1}

# A real run in its own process that stops after its first frame (recorded in job.json) and keeps the folder.
HOLDER = """
import sys, threading
from reconstruct.jobs import JobSpec, run_job

def hold(rec, manifest):
    print(rec.trigger_index, flush=True)
    threading.Event().wait()

run_job(JobSpec.model_validate_json(sys.argv[1]), progress=hold)
"""


@dataclass(frozen=True)
class Holder:
    proc: subprocess.Popen[str]
    spec: JobSpec
    first: int  # the trigger index it finished before stopping


@pytest.fixture
def holder(sim_takes: SimTakes, tmp_path: Path) -> Iterator[Holder]:
    spec = JobSpec(take=sim_takes.subject, out=tmp_path / "job", calib="gt", workers=1, params=FAST)
    with (tmp_path / "holder.log").open("w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-c", HOLDER, spec.model_dump_json()],
            stdout=subprocess.PIPE,
            stderr=log,
            text=True,
            start_new_session=True,  # its own process group: its pool workers go with it at the end
        )
    try:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], 300)
        line = proc.stdout.readline() if ready else ""
        assert line.strip(), f"the first run reported no frame: {(tmp_path / 'holder.log').read_text()}"
        yield Holder(proc, spec, int(line))
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # the run and its pool workers
        proc.communicate(timeout=30)


def test_a_second_process_is_refused_and_told_who_holds_the_folder(holder: Holder) -> None:
    out = holder.spec.out
    owner = JobOwner.model_validate_json((out / LOCK_NAME).read_text())
    assert owner.pid == holder.proc.pid and owner.host == socket.gethostname() and owner.command[0] == "-c"
    before = (out / "job.json").read_bytes()
    assert json.loads(before)["frames"][str(holder.first)]["status"] == "done"
    proc = subprocess.run(
        [str(RIG), "reconstruct", str(holder.spec.take), "--out", str(out), "--calib", "gt"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2, proc.stderr
    assert f"job folder {out} is in use by pid {holder.proc.pid} on host {owner.host} since" in proc.stderr
    assert "wait for it or stop it" in proc.stderr and "Traceback" not in proc.stderr
    assert (out / "job.json").read_bytes() == before  # the refused run wrote nothing
    assert holder.proc.poll() is None  # and the first one runs on


def test_a_killed_run_leaves_no_stale_lock_and_its_job_resumes(holder: Holder) -> None:
    out = holder.spec.out
    first = out / read_job_manifest(out).record(holder.first).outputs["mesh"]
    mtime = first.stat().st_mtime_ns
    workers = psutil.Process(holder.proc.pid).children(recursive=True)
    holder.proc.send_signal(signal.SIGKILL)  # the run only: its pool workers live on for now
    holder.proc.wait(30)
    assert workers and all(w.is_running() for w in workers)
    with hold_job_folder(out) as me:  # free although the killed run's workers are still alive
        assert me.pid == os.getpid()
    os.killpg(holder.proc.pid, signal.SIGKILL)
    m = run_job(holder.spec)
    assert m.status == "complete"
    others = [i for i in (0, 1) if i != holder.first]
    assert m.record(holder.first).attempts == 1 and first.stat().st_mtime_ns == mtime  # not done again
    assert all(m.record(i).status == "done" and m.record(i).attempts == 1 for i in others)
    assert read_job_manifest(out).status == "complete"


def test_a_second_run_in_the_same_process_is_refused_before_job_json_is_read(
    job_dir: Path, sim_takes: SimTakes
) -> None:
    other = JobSpec(take=sim_takes.subject, out=job_dir, calib="gt", params={"voxel_size_m": 0.01})
    before = (job_dir / "job.json").read_bytes()
    with hold_job_folder(job_dir), pytest.raises(JobFolderInUse) as e:
        run_job(other)  # another spec: refused for the lock, not for the spec (job.json is not read yet)
    assert e.value.pid == os.getpid() and e.value.folder == job_dir.resolve()
    assert f"in use by pid {os.getpid()} on host {socket.gethostname()}" in str(e.value)
    assert (job_dir / "job.json").read_bytes() == before
    assert (job_dir / LOCK_NAME).read_text() == ""  # released: nobody named
    with pytest.raises(JobError, match="another --out folder"):
        run_job(other)  # the folder is free again: now the spec is checked


def test_a_holder_that_has_not_named_itself_yet_still_refuses(sim_takes: SimTakes, tmp_path: Path) -> None:
    out = tmp_path / "job"
    out.mkdir()
    with (out / LOCK_NAME).open("w") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)  # locked, owner not written yet
        with pytest.raises(JobFolderInUse, match="in use by another run") as e:
            run_job(JobSpec(take=sim_takes.subject, out=out, calib="gt"))
    assert e.value.pid is None
    assert not (out / "job.json").exists()


def test_evaluating_a_job_folder_another_run_holds_is_refused(job_dir: Path, sim_takes: SimTakes) -> None:
    """`rig eval` rewrites job.json too: it waits its turn like a run does, and leaves the file as it was."""
    from reconstruct.evaluation import evaluate_job

    before = (job_dir / "job.json").read_bytes()
    with hold_job_folder(job_dir), pytest.raises(JobFolderInUse):
        evaluate_job(job_dir, sim_takes.subject)
    assert (job_dir / "job.json").read_bytes() == before
    with pytest.raises(JobError, match="is not a folder"):
        evaluate_job(job_dir / "missing", sim_takes.subject)
