"""Sliding-window fusion (method ``tsdf-window``) on simulated takes: better than per-frame fusion on the same
frames, and every kind of bad input (a frame without neighbours, no subject, tracking that diverges, a missing
camera) is a per-frame fallback the frame's stats explain, never a failed job."""

from __future__ import annotations

from pathlib import Path

import pytest

from capture.reader import Take
from reconstruct.background import build_background
from reconstruct.cameras import load_cameras
from reconstruct.errors import JobError
from reconstruct.fusion import TSDFFusion
from reconstruct.jobs import JobSpec, read_job_manifest, run_job
from reconstruct.methods import get_method, validate_params
from reconstruct.temporal.window import WindowFusion, WindowParams
from reconstruct.volume import volume_from_rig_config

from .conftest import SimTakes


@pytest.fixture(scope="module")
def window_jobs(sim_takes: SimTakes, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A tsdf-window job and a per-frame tsdf job of the shared take (their own folders: the session's shared
    job folder is rerun by other tests)."""
    root = tmp_path_factory.mktemp("window-jobs")
    for method in ("tsdf-window", "tsdf"):
        spec = JobSpec(
            take=sim_takes.subject,
            out=root / method,
            method=method,
            calib="gt",
            background=sim_takes.empty,
            evaluate=True,
            workers=2,
        )
        assert run_job(spec).status == "complete"
    return root / "tsdf-window", root / "tsdf"


def test_window_frames_fuse_their_tracked_neighbour_and_beat_per_frame_fusion(
    window_jobs: tuple[Path, Path],
) -> None:
    window = read_job_manifest(window_jobs[0])
    per_frame = read_job_manifest(window_jobs[1])  # tsdf on the same take, frames and calibration
    for t, other in ((0, 1), (1, 0)):
        rec = window.record(t)
        assert rec.status == "done"
        w = rec.stats["window"]
        assert w["fallback"] is None and w["used"] == [other - t], w
        (nb,) = w["neighbours"]
        assert nb["kept"] > 0.8 * nb["samples"] and nb["residual_mean_mm"] < 6.0, nb
        assert rec.stats["extra_depth_maps"] == 4
        assert rec.metrics is not None and per_frame.record(t).metrics is not None
        chamfer_w = rec.metrics["chamfer_cm"]
        chamfer_1 = per_frame.record(t).metrics["chamfer_cm"]  # type: ignore[index]
        print(f"frame {t}: Chamfer per-frame {chamfer_1:.3f} cm, window {chamfer_w:.3f} cm")
        assert chamfer_w < 0.97 * chamfer_1
        assert rec.metrics["completeness@1cm"] >= per_frame.record(t).metrics["completeness@1cm"] - 0.005  # type: ignore[index]
    assert window.params["radius"] == 1 and window.params["kind"] == "tsdf-window"


def test_window_parameters_are_validated() -> None:
    method = get_method("tsdf-window")
    p = validate_params(method, {"radius": 2, "node_spacing_m": 0.04})
    assert p["radius"] == 2 and p["node_spacing_m"] == 0.04 and p["voxel_size_m"] == 0.006
    with pytest.raises(JobError, match="radius"):
        validate_params(method, {"radius": 0})
    with pytest.raises(JobError, match="radious"):
        validate_params(method, {"radious": 2})


def _fusion(take_path: Path, empty: Path) -> tuple[Take, TSDFFusion]:
    take = Take.open(take_path)
    cams = load_cameras(take, "gt")
    volume = volume_from_rig_config(take.manifest.rig_config, [c.T_world_cam[:3, 3] for c in cams])
    return take, TSDFFusion(cams, WindowParams(), volume, build_background(Take.open(empty), cams))


def test_bad_windows_fall_back_to_per_frame_fusion_and_say_why(sim_takes: SimTakes) -> None:
    take, fusion = _fusion(sim_takes.subject, sim_takes.empty)
    s0, s1 = take.sync_set(0), take.sync_set(1)
    # no neighbours (a take too short for the window)
    wf = WindowFusion(fusion, WindowParams())
    result, report = wf.fuse(s0, wf.prepare(s0), [])
    assert report.fallback == "no neighbour frames in the take" and result.mesh.n_triangles > 50_000
    assert "extra_depth_maps" not in result.stats
    # tracking that does not converge to the threshold: the neighbour is left out, with the reason
    strict = WindowFusion(fusion, WindowParams(max_residual_m=1e-5))
    result, report = strict.fuse(s0, strict.prepare(s0), [strict.prepare(s1, 1)])
    (nb,) = report.neighbours
    assert not nb["used"] and "diverged" in nb["error"], nb
    assert report.fallback == "no neighbour could be tracked" and result.mesh.n_triangles > 50_000
    # a neighbour without the subject (it left the volume): nothing to track, per-frame fusion
    _, empty_fusion = _fusion(sim_takes.empty, sim_takes.empty)
    e0 = Take.open(sim_takes.empty).sync_set(0)
    result, report = wf.fuse(s0, wf.prepare(s0), [WindowFusion(empty_fusion, WindowParams()).prepare(e0, 1)])
    (nb,) = report.neighbours
    assert not nb["used"] and "too few" in nb["error"], nb
    # the centre frame misses a camera: the others still fuse, the neighbour's samples of the missing
    # camera are not used
    partial = {k: v for k, v in s0.items() if k != "cam3"}
    result, report = wf.fuse(partial, wf.prepare(partial), [wf.prepare(s1, 1)])
    (nb,) = report.neighbours
    assert nb["used"] and result.stats["cameras"] == 3 and result.stats["extra_depth_maps"] == 3, (
        nb,
        result.stats,
    )


def test_function4d_feeds_the_window_fused_depth_to_pifu_rgbd(sim_takes: SimTakes, tmp_path: Path) -> None:
    """Method function4d: every frame fused with its tracked neighbour, that surface rendered into every camera
    as the shipped PIFu-RGBD model's depth; a sensible mesh (the model's figures are in bench_temporal)."""
    spec = JobSpec(
        take=sim_takes.subject,
        out=tmp_path / "f4d",
        method="function4d",
        calib="gt",
        background=sim_takes.empty,
        evaluate=True,
        workers=1,
    )
    m = run_job(spec)
    assert m.status == "complete", {k: r.error for k, r in m.frames.items()}
    for t, other in ((0, 1), (1, 0)):
        rec = m.record(t)
        assert rec.stats["window"]["used"] == [other - t] and rec.stats["fused_depth_cameras"] == 4, rec.stats
        assert rec.metrics is not None and rec.metrics["chamfer_cm"] < 0.6, rec.metrics
        assert rec.timings_s["render_depth"] > 0 and rec.timings_s["window_track"] > 0
    assert m.params["radius"] == 1 and m.params["kind"] == "function4d"
