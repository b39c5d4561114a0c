"""Temporal fusion: the ED tracker's end-point error and sliding-window fusion against per-frame TSDF fusion on
the same frames (issue 21's goals; TEMPORAL.md section 5.4 defines the figures).

Simulated takes of configs/rigs/sim-4cam.yaml (4 cameras, 640x400, the simulator's default depth noise), the
anny subject in trousers or a skirt, clips played from the middle (``time_offset_s``) at their own speed and at
3x (fast motion). Ground truth: the true mesh keeps its vertex order, so every true vertex is a correspondence.

- ``tracker``: frame pairs (t-1 -> t and t+1 -> t of 3-frame takes): end-point error of the true vertices of the
  source frame warped by the tracked field against their true positions at the target frame, over all vertices
  and over the visible ones (within 1.5 cm of the source depth), with the true motion beside it (the error of
  not moving), depth only, with the optical-flow term, and coarse to fine (a 2.5x wider graph first, 3
  iterations); ms per pair.
- ``chain``: 10 frames tracked one after another (the warped vertices carried from field to field) with and
  without the flow term: the end-point error after 1, 5 and 10 frames (drift).
- ``window``: per-frame TSDF (baseline, same run) against window fusion with the tracker (radius 1 and 2) and
  with the true motion (oracle, radius 1): Chamfer, completeness, completeness@1cm and flicker (mm, fixed true
  surface points) over the same frames; ratios to per-frame.
- ``function4d``: the shipped PIFu-RGBD model on each frame's own depth against the same model on the frame's
  window-fused depth (method ``function4d``), same frames: Chamfer and flicker.
- ``speed``: the same take reconstructed as a job (local executor, 2 worker processes: 2 frames in flight) by
  ``tsdf`` and ``tsdf-window``: seconds per output frame of each, and per-stage ms of the window frames.

    .venv/bin/python benchmarks/run.py temporal
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from capture.reader import Take
from reconstruct.background import build_background
from reconstruct.cameras import load_cameras
from reconstruct.evaluation import gt_mesh_path
from reconstruct.fusion import TSDFFusion
from reconstruct.jobs import JobSpec, run_job
from reconstruct.meshdata import MeshData, read_mesh
from reconstruct.metrics import evaluate
from reconstruct.temporal.tracker import Matches, track
from reconstruct.temporal.window import Neighbour, WindowFusion, WindowParams, window_matches
from reconstruct.temporal_metrics import FlickerMeter, end_point_error
from reconstruct.volume import volume_from_rig_config

RIG = Path(__file__).resolve().parents[1] / "configs" / "rigs" / "sim-4cam.yaml"
F64 = np.ndarray


def make_take(
    root: Path, name: str, motion: str, frames: int, offset_s: float, speed: float, skirt: bool
) -> Path:
    """A simulated take of ``frames`` triggers of ``motion`` from ``offset_s`` into the clip at ``speed``."""
    from rig.config import load_rig_config
    from rig.sim.garments import SkirtConfig, TrousersConfig
    from rig.sim.motion import get_motion
    from rig.sim.simtake import write_sim_take
    from rig.sim.subject import AnnySubjectConfig

    rig = load_rig_config(RIG)
    subject = rig.sim.subjects[0]
    assert isinstance(subject, AnnySubjectConfig)
    clip = get_motion(motion)
    bottom = SkirtConfig() if skirt else TrousersConfig()
    subject = subject.model_copy(
        update={
            "motion": motion,
            "motion_duration_s": clip.duration_s / speed,
            "time_offset_s": offset_s / speed,
            "garments": subject.garments.model_copy(update={"bottom": bottom}),
        }
    )
    cfg = rig.model_copy(update={"sim": rig.sim.model_copy(update={"subjects": [subject]})})
    if not (root / name / "take.json").is_file():
        write_sim_take(cfg, root, name, "subject", frames)
    if not (root / "empty" / "take.json").is_file():
        empty = rig.model_copy(update={"sim": rig.sim.model_copy(update={"subjects": []})})
        write_sim_take(empty, root, "empty", "subject", 2)
    return root / name


class _Rig:
    """A take's fusion (gt cameras, background from the empty take) and its prepared frames and truth."""

    def __init__(self, take_path: Path, empty: Path, params: WindowParams | None = None) -> None:
        self.path = take_path
        self.take = Take.open(take_path)
        cams = load_cameras(self.take, "gt")
        bg = build_background(Take.open(empty), cams)
        vol = volume_from_rig_config(self.take.manifest.rig_config, [c.T_world_cam[:3, 3] for c in cams])
        self.params = params or WindowParams()
        self.fusion = TSDFFusion(cams, self.params, vol, bg)
        self.window = WindowFusion(self.fusion, self.params)
        # frames prepared with their colour (the tracker's flow variants need it)
        self.triggers = self.take.trigger_indices()
        self.sets = {t: self.take.sync_set(t) for t in self.triggers}
        with_colour = WindowFusion(self.fusion, self.params.model_copy(update={"flow": True}))
        self.frames = {t: with_colour.prepare(self.sets[t]) for t in self.triggers}
        self.truth = {t: read_mesh(gt_mesh_path(take_path, t)) for t in self.triggers}

    def matches(self, s: int, t: int) -> Matches | None:
        return window_matches(self.frames[s], self.frames[t], self.params.flow_per_camera)


def _pair(rig: _Rig, s: int, t: int, flow: bool, coarse: bool = False) -> dict[str, Any]:
    tp = rig.params.track_params()
    if coarse:
        tp = tp.model_copy(update={"coarse_iterations": 3})
    source = rig.frames[s].frame.surface(tp.surfel_spacing_m)
    t0 = time.perf_counter()
    m = rig.matches(s, t) if flow else None
    t1 = time.perf_counter()
    field = track(source, rig.frames[t].frame, tp, m)
    t2 = time.perf_counter()
    gs, gt = rig.truth[s].vertices_m, rig.truth[t].vertices_m
    visible = cKDTree(source.points).query(gs)[0] < 0.015
    x, _, _ = field.warp(gs)
    epe = end_point_error(x, gt, visible)
    return {
        "true_motion_mm": float(1e3 * np.linalg.norm(gt - gs, axis=1).mean()),
        "epe_mm": epe["mean_mm"],
        "epe_visible_mm": epe["visible_mean_mm"],
        "epe_p95_mm": epe["p95_mm"],
        "flow_ms": 1e3 * (t1 - t0),
        "track_ms": 1e3 * (t2 - t1),
        "nodes": field.stats["nodes"],
    }


def _tracker(root: Path, empty: Path) -> dict[str, Any]:
    cases = [
        ("walk_in_place", 1.0), ("walk_in_place", 3.0), ("turn_around", 1.0), ("turn_around", 3.0),
        ("wave", 1.0), ("wave", 3.0),
    ]  # fmt: skip
    out: dict[str, Any] = {}
    for skirt in (False, True):
        for motion, speed in cases:
            offset = {"walk_in_place": 1.3, "turn_around": 3.0, "wave": 1.0}[motion]
            name = f"pair-{motion}-{speed:g}x-{'skirt' if skirt else 'trousers'}"
            rig = _Rig(make_take(root, name, motion, 3, offset, speed, skirt), empty)
            row: dict[str, Any] = {}
            for key, flow, coarse in (
                ("depth_only", False, False),
                ("flow", True, False),
                ("coarse", False, True),
            ):
                pairs = [_pair(rig, 0, 1, flow, coarse), _pair(rig, 2, 1, flow, coarse)]
                row[key] = {k: round(float(np.mean([p[k] for p in pairs])), 2) for k in pairs[0]}
            out[name] = row
            d, f, c = row["depth_only"], row["flow"], row["coarse"]
            print(f"  {name}: true motion {d['true_motion_mm']:.1f} mm; end-point error {d['epe_mm']:.2f} "
                  f"(visible {d['epe_visible_mm']:.2f}) depth only, {f['epe_mm']:.2f} ({f['epe_visible_mm']:.2f}) "
                  f"with flow, {c['epe_mm']:.2f} ({c['epe_visible_mm']:.2f}) coarse to fine; "
                  f"{d['track_ms']:.0f} / {c['track_ms']:.0f} ms, flow {f['flow_ms']:.0f} ms")  # fmt: skip
    return out


def _chain(root: Path, empty: Path) -> dict[str, Any]:
    rig = _Rig(make_take(root, "chain-turn_around-1x-trousers", "turn_around", 11, 2.5, 1.0, False), empty)
    tp = rig.params.track_params()
    out: dict[str, Any] = {}
    for flow in (False, True):
        x = rig.truth[0].vertices_m.copy()
        errors = {}
        for k in range(10):
            source = rig.frames[k].frame.surface(tp.surfel_spacing_m)
            field = track(source, rig.frames[k + 1].frame, tp, rig.matches(k, k + 1) if flow else None)
            x, _, _ = field.warp(x)
            if k + 1 in (1, 5, 10):
                e = end_point_error(x, rig.truth[k + 1].vertices_m)
                errors[f"after_{k + 1}"] = {
                    "mean_mm": round(e["mean_mm"], 2),
                    "p95_mm": round(e["p95_mm"], 2),
                }
        motion = np.linalg.norm(rig.truth[10].vertices_m - rig.truth[0].vertices_m, axis=1).mean()
        errors["true_motion_over_10_mm"] = round(float(1e3 * motion), 2)
        out["flow" if flow else "depth_only"] = errors
        print(f"  chain {'flow' if flow else 'depth only'}: {errors}")
    return out


def _oracle(rig: _Rig, s: int, t: int) -> Any:
    """Warps points of frame s into t with the true motion (nearest true vertices' displacement, IDW)."""
    a, b = rig.truth[s].vertices_m, rig.truth[t].vertices_m
    tree = cKDTree(a)

    def warp(points: F64, normals: F64) -> tuple[F64, F64]:
        d, j = tree.query(points, k=4)
        w = 1.0 / np.maximum(d, 1e-4)
        w /= w.sum(axis=1, keepdims=True)
        return points + np.sum((b[j] - a[j]) * w[..., None], axis=1), np.ones(points.shape[0])

    return warp


def _window(root: Path, empty: Path, motion: str, offset: float) -> dict[str, Any]:
    rig = _Rig(make_take(root, f"window-{motion}-1x-trousers", motion, 7, offset, 1.0, False), empty)
    frames = rig.triggers[2:-2]  # every variant has two neighbours on each side
    variants: dict[str, list[MeshData]] = {"per_frame": [], "window_r1": [], "window_r2": [], "oracle_r1": []}
    ms: dict[str, list[float]] = {k: [] for k in variants}
    for t in frames:
        for name in variants:
            radius = 2 if name.endswith("r2") else 1
            nbs = [
                Neighbour(o, rig.frames[t + o].views, rig.frames[t + o].frame)
                for o in range(-radius, radius + 1)
                if o != 0 and name != "per_frame"
            ]
            warpers = (
                {n.offset: _oracle(rig, t + n.offset, t) for n in nbs} if name.startswith("oracle") else None
            )
            t0 = time.perf_counter()
            if name == "per_frame":
                mesh = rig.fusion.fuse(rig.sets[t]).mesh
            else:
                mesh = rig.window.fuse(rig.sets[t], rig.frames[t], nbs, warpers)[0].mesh
            ms[name].append(1e3 * (time.perf_counter() - t0))
            variants[name].append(mesh)
    out: dict[str, Any] = {"frames": frames}
    for name, meshes in variants.items():
        metrics = [evaluate(m, rig.truth[t]) for m, t in zip(meshes, frames, strict=True)]
        meter = FlickerMeter()
        for m, t in zip(meshes, frames, strict=True):
            meter.add(t, m, rig.truth[t])
        row = {
            k: float(np.mean([m[k] for m in metrics]))
            for k in ("chamfer_cm", "accuracy_cm", "completeness_cm", "completeness@1cm", "fscore@0.5cm")
        }
        row["flicker_mm"] = meter.result().flicker_mm
        row["ms_per_frame_in_process"] = float(np.median(ms[name]))
        out[name] = {k: round(v, 4) for k, v in row.items()}
    base = out["per_frame"]
    for name in ("window_r1", "window_r2", "oracle_r1"):
        out[name]["chamfer_ratio"] = round(out[name]["chamfer_cm"] / base["chamfer_cm"], 3)
        out[name]["flicker_ratio"] = round(out[name]["flicker_mm"] / base["flicker_mm"], 3)
    for name in variants:
        r = out[name]
        print(f"  {motion} {name}: Chamfer {r['chamfer_cm']:.3f} cm ({r.get('chamfer_ratio', 1.0):.3f}x), "
              f"completeness {r['completeness_cm']:.3f} cm, compl@1cm {r['completeness@1cm']:.3f}, flicker "
              f"{r['flicker_mm']:.2f} mm ({r.get('flicker_ratio', 1.0):.3f}x), {r['ms_per_frame_in_process']:.0f} ms")  # fmt: skip
    return out


def _speed(take: Path, empty: Path, root: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for method in ("tsdf", "tsdf-window"):
        job = root / f"job-{method}"
        shutil.rmtree(job, ignore_errors=True)  # a kept folder of another run may hold other parameters
        spec = JobSpec(take=take, out=job, method=method, calib="gt", background=empty, workers=2)
        run_job(spec)  # warm-up: compiled kernels' caches, the background model
        for f in (job / "frames").iterdir():
            f.unlink()
        (job / "job.json").unlink()
        t0 = time.perf_counter()
        m = run_job(spec)
        wall = time.perf_counter() - t0
        n = len(m.frames)
        stages: dict[str, float] = {}
        for rec in m.frames.values():
            for k, v in rec.timings_s.items():
                stages[k] = stages.get(k, 0.0) + v / n
        out[method] = {
            "frames": n,
            "s_per_frame_2_workers": round(wall / n, 3),
            "stage_ms": {k: round(1e3 * v, 1) for k, v in stages.items()},
        }
        print(f"  {method}: {wall / n:.2f} s per frame with 2 frames in flight ({n} frames)")
    out["window_over_tsdf"] = round(
        out["tsdf-window"]["s_per_frame_2_workers"] / out["tsdf"]["s_per_frame_2_workers"], 2
    )
    return out


def _function4d(take: Path, empty: Path, root: Path) -> dict[str, Any]:
    """PIFu-RGBD on each frame's own depth against PIFu-RGBD on its window-fused depth (method function4d), the
    same frames and shipped model: Chamfer, completeness, flicker."""
    from reconstruct.evaluation import evaluate_job

    out: dict[str, Any] = {}
    for method in ("pifu-rgbd", "function4d"):
        job = root / f"job-{method}"
        shutil.rmtree(job, ignore_errors=True)
        spec = JobSpec(
            take=take, out=job, method=method, calib="gt", background=empty, workers=1, frames="2:5"
        )
        t0 = time.perf_counter()
        m = run_job(spec)
        wall = time.perf_counter() - t0
        summary = evaluate_job(job, take)["summary"]
        out[method] = {
            "frames": len(m.frames),
            "s_per_frame_1_worker": round(wall / len(m.frames), 2),
            **{
                k: round(summary[k]["mean"], 4)
                for k in ("chamfer_cm", "accuracy_cm", "completeness_cm", "flicker_mm")
            },
        }
    a, b = out["pifu-rgbd"], out["function4d"]
    out["chamfer_ratio"] = round(b["chamfer_cm"] / a["chamfer_cm"], 3)
    out["flicker_ratio"] = round(b["flicker_mm"] / a["flicker_mm"], 3)
    for method in ("pifu-rgbd", "function4d"):
        r = out[method]
        print(f"  {method}: Chamfer {r['chamfer_cm']:.3f} cm (accuracy {r['accuracy_cm']:.3f}, completeness "
              f"{r['completeness_cm']:.3f}), flicker {r['flicker_mm']:.2f} mm, {r['s_per_frame_1_worker']} s/frame")  # fmt: skip
    return out


def run() -> dict[str, Any]:
    root = Path(os.environ.get("RIGCAP_BENCH_TAKES", tempfile.mkdtemp(prefix="bench-temporal-")))
    root.mkdir(parents=True, exist_ok=True)
    empty = root / "empty"
    result: dict[str, Any] = {"load_avg_1m": round(os.getloadavg()[0], 2)}
    print("tracker (frame pairs):")
    result["tracker"] = _tracker(root, empty)
    print("chained tracking:")
    result["chain"] = _chain(root, empty)
    print("window fusion vs per-frame (same frames):")
    result["window"] = {
        "walk_in_place": _window(root, empty, "walk_in_place", 1.3),
        "turn_around": _window(root, empty, "turn_around", 3.0),
    }
    print("speed (jobs, 2 workers):")
    result["speed"] = _speed(root / "window-walk_in_place-1x-trousers", empty, root)
    print("Function4D input (PIFu-RGBD on window-fused depth) vs PIFu-RGBD:")
    result["function4d"] = _function4d(root / "window-walk_in_place-1x-trousers", empty, root)
    result["load_avg_1m_end"] = round(os.getloadavg()[0], 2)
    return result


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
