"""PIFu inference against TSDF fusion on the same frames of a simulated 4-camera take with ground truth.

Methods, each a real job (:func:`reconstruct.jobs.run_job`, one local worker with ``threads`` torch threads,
evaluation in the worker): ``pifu`` (RGB) and ``pifu-rgbd`` from the given checkpoints (default: the shipped
ones in reconstruct/models/), and ``tsdf`` (default parameters) as the baseline. Per method: the time per frame
(median over frames of the method's own stages: read, views/fusion, surface, write; the first frame of a worker
also builds its runner, reported apart as ``setup_s``), the median of each stage, the points the network
evaluated coarse-to-fine against a dense grid, and the metrics against the true surface (accuracy = recon ->
truth, completeness = truth -> recon, their mean Chamfer, F@1cm, normal consistency).

``oracle``: the true occupancy (a steep sigmoid of the signed distance to the ground-truth surface) through the
same extraction on frame 0, densely and coarse to fine, with and without the hull prefilter: the points a sharp
occupancy makes coarse-to-fine evaluate, and the accuracy marching cubes at ``voxel_m`` allows by itself; each
PIFu row's ``grid_s_at_oracle_points`` is those points at that network's measured points per second (what a
trained network of that size would spend on the grid; a random one is near 0.5 everywhere inside the hull, so
its own run refines the whole hull: an upper bound).

Without a trained model, ``--random tiny|default`` makes a random-weights checkpoint (tiny: the test size; default:
PifuNetConfig's defaults) for each missing one: then the timings are real and the metrics meaningless. Times on a
shared machine: compare methods from one run.

    .venv/bin/python -m benchmarks.bench_pifu --take TAKE --background EMPTY_TAKE [--json]
    .venv/bin/python -m benchmarks.bench_pifu --random default --frames 1
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from reconstruct.jobs import JobManifest, JobSpec, run_job

METRICS = ("chamfer_cm", "accuracy_cm", "completeness_cm", "fscore@1cm", "normal_consistency")
STAGES = {  # the stages that make up a frame (others are parts of them)
    "tsdf": ("read", "fuse", "write"),
    "pifu": ("read", "views", "bounds", "surface", "write"),
}
TINY = {
    "image_size": 64,
    "stem_channels": 8,
    "hg_channels": 16,
    "hg_depth": 2,
    "feature_channels": 16,
    "view_mlp": (32, 32),
    "fused_mlp": (32, 16),
    "colour_channels": 8,
    "colour_mlp": (32, 16),
}


def random_checkpoint(variant: str, size: str, path: Path, seed: int = 0) -> Path:
    """A random-weights checkpoint of the tiny or the default network (for timings without a trained model)."""
    import torch

    from reconstruct.pifu.checkpoint import Checkpoint, save_checkpoint
    from reconstruct.pifu.model import MultiViewPifu, PifuNetConfig

    torch.manual_seed(seed)
    cfg = PifuNetConfig.model_validate({"variant": variant, **(TINY if size == "tiny" else {})})
    save_checkpoint(Checkpoint(cfg, MultiViewPifu(cfg).state_dict(), metrics={"random_weights": True}), path)
    return path


class OracleModel:
    """The true occupancy as a 'network' (inference's interface): a steep sigmoid of the signed distance to the
    ground-truth surface (Open3D RaycastingScene). Shows what coarse-to-fine extraction and marching cubes cost
    and lose by themselves, and how many points a sharp (trained) occupancy makes coarse-to-fine evaluate."""

    def __init__(self, truth: Any, width_m: float = 0.002) -> None:
        import open3d as o3d

        from reconstruct.pifu.model import PifuNetConfig

        self.cfg = PifuNetConfig(colour=False)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(truth.vertices_m.astype(np.float32)),
            o3d.core.Tensor(truth.triangles.astype(np.uint32)),
        )
        self.width = width_m

    def encode(self, views: Any) -> None:
        return None

    def occupancy(self, enc: Any, points: Any) -> Any:
        import open3d as o3d
        import torch

        sd = self.scene.compute_signed_distance(o3d.core.Tensor(points[0].numpy().astype(np.float32))).numpy()
        return torch.sigmoid(torch.from_numpy(-sd / self.width))[None]

    def query_colour(self, enc: Any, points: Any) -> Any:
        raise ValueError("the oracle has no colour")


def oracle_figures(
    take: Path, background: Path | None, voxel_m: float, coarse_voxel_m: float
) -> dict[str, Any]:
    """Dense vs coarse-to-fine (with and without the hull prefilter) on the true occupancy of frame 0."""
    from capture.reader import Take
    from reconstruct.background import build_background
    from reconstruct.cameras import load_cameras
    from reconstruct.evaluation import gt_mesh_path
    from reconstruct.meshdata import read_mesh
    from reconstruct.metrics import evaluate
    from reconstruct.pifu.infer import extract_surface, hull_bounds, image_rect_in_crop
    from reconstruct.pifu.views import ViewBuilder
    from reconstruct.undistort import DepthUndistorter
    from reconstruct.volume import volume_from_rig_config

    t = Take.open(take)
    cams = load_cameras(t, "gt")
    bg = build_background(Take.open(background), cams) if background is not None else None
    volume = volume_from_rig_config(t.manifest.rig_config, [c.T_world_cam[:3, 3] for c in cams])
    index = t.trigger_indices()[0]
    views = ViewBuilder(cams, volume, bg).build(t.sync_set(index))
    und = {c.camera_id: DepthUndistorter(c.depth) for c in cams}
    rects = np.stack(
        [
            image_rect_in_crop(views.K[i], und[c].K, und[c].width, und[c].height)
            for i, c in enumerate(views.camera_ids)
        ]
    )
    bounds = hull_bounds(views, volume, rects)
    if bounds is None:
        return {"error": "no subject in the views"}
    truth = read_mesh(gt_mesh_path(take, index))
    model = OracleModel(truth)
    out: dict[str, Any] = {"bounds_m": [b.round(3).tolist() for b in bounds], "voxel_m": voxel_m}
    for label, coarse, hull in (
        ("dense", voxel_m, False),
        ("coarse_to_fine", coarse_voxel_m, False),
        ("coarse_to_fine_hull", coarse_voxel_m, True),
    ):
        t0 = time.perf_counter()
        mesh, st = extract_surface(
            model, views, bounds_min=bounds[0], bounds_max=bounds[1], voxel_m=voxel_m, coarse_voxel_m=coarse,
            hull_prefilter=hull, image_rects=rects, colour=False,
        )  # fmt: skip
        wall = time.perf_counter() - t0
        m = evaluate(mesh, truth, n_samples=50_000)
        out[label] = {
            "points_evaluated": st["points_evaluated"],
            "points_dense": st["points_dense"],
            "points_share": round(st["points_evaluated"] / st["points_dense"], 4),
            "points_per_level": st["points_per_level"],
            "hull_skipped": st["hull_skipped"],
            "extract_s": round(wall, 3),
            "metrics": {k: round(float(m[k]), 4) for k in METRICS},
        }
    return out


def _figures(manifest: JobManifest, method: str) -> dict[str, Any]:
    recs = sorted((r for r in manifest.frames.values() if r.status == "done"), key=lambda r: r.trigger_index)
    failed = {str(r.trigger_index): r.error for r in manifest.frames.values() if r.status == "failed"}
    out: dict[str, Any] = {"frames": len(recs)}
    if failed:
        out["failed"] = failed
    if not recs:
        return out
    keys = STAGES["tsdf" if method == "tsdf" else "pifu"]
    frame_s = [sum(r.timings_s.get(k, 0.0) for k in keys) for r in recs]
    out["frame_s"] = round(float(np.median(frame_s)), 3)
    out["setup_s"] = round(
        max(0.0, recs[0].timings_s["total"] - recs[0].timings_s.get("evaluate", 0.0) - frame_s[0]), 3
    )
    stages = sorted({k for r in recs for k in r.timings_s} - {"total", "evaluate"})
    out["stages_s"] = {k: round(float(np.median([r.timings_s.get(k, 0.0) for r in recs])), 3) for k in stages}
    if method != "tsdf":
        st = recs[0].stats
        out["points_evaluated"] = st["points_evaluated"]
        out["points_dense"] = st["points_dense"]
        out["points_share"] = round(st["points_evaluated"] / max(1, st["points_dense"]), 4)
        out["hull_skipped"] = st["hull_skipped"]
        out["grid"] = st["grid"]
        grid_s = float(np.median([r.timings_s["grid"] for r in recs]))
        out["network_points_per_s"] = round(st["points_evaluated"] / max(grid_s, 1e-9))
    out["triangles"] = recs[0].stats.get("triangles")
    per = [r.metrics for r in recs if r.metrics]
    if per:
        out["metrics"] = {k: round(float(np.mean([m[k] for m in per])), 4) for k in METRICS}
    return out


def run(
    take: Path | None = None,
    background: Path | None = None,
    model_rgb: Path | None = None,
    model_rgbd: Path | None = None,
    random: str | None = None,
    frames: int = 1,
    threads: int = 2,
    params: dict[str, Any] | None = None,
    hull_ablation: bool = True,
    oracle: bool = True,
) -> dict[str, Any]:
    """The figures (see the module docstring). Without ``take``, renders a clothed-subject 4-camera take and an
    empty-stage take (as bench_fusion does)."""
    from reconstruct.pifu_method import shipped_model

    result: dict[str, Any] = {"load_average_start": os.getloadavg(), "threads": threads}
    with tempfile.TemporaryDirectory(prefix="bench-pifu-") as tmp_name:
        tmp = Path(tmp_name)
        if take is None:
            from benchmarks.bench_fusion import make_takes

            take, background = make_takes("sim-4cam", tmp, subject_frames=frames)
        models: dict[str, Path | None] = {"rgb": model_rgb, "rgbd": model_rgbd}
        random_weights: set[str] = set()
        for variant, given in list(models.items()):
            path = given or shipped_model(variant)  # type: ignore[arg-type]
            if not path.is_file() and random:
                path = random_checkpoint(variant, random, tmp / f"random-{variant}.pt")
                random_weights.add(variant)
                result[f"model_{variant}"] = f"random weights ({random})"
            elif path.is_file():
                result[f"model_{variant}"] = str(path)
            else:
                result[f"model_{variant}"] = (
                    f"missing: {path} (pass --model-{variant} or --random tiny|default)"
                )
                path = None
            models[variant] = path
        runs: list[tuple[str, str, dict[str, Any], bool]] = [("tsdf", "tsdf", {}, True)]
        for variant, method in (("rgb", "pifu"), ("rgbd", "pifu-rgbd")):
            path = models[variant]
            if path is None:
                continue
            p = {"model": str(path), "threads": threads, **(params or {})}
            evaluate = variant not in random_weights  # a random network's surface has no metrics worth having
            runs.append((method, method, p, evaluate))
            if hull_ablation and variant == "rgbd":
                runs.append(
                    (f"{method} (no hull prefilter)", method, {**p, "hull_prefilter": False}, evaluate)
                )
        for label, method, p, evaluate in runs:
            spec = JobSpec(
                take=take,
                out=tmp / f"job-{len(result)}",
                method=method,
                calib="gt",
                background=background,
                frames=f"0:{frames}",
                evaluate=evaluate,
                workers=1,
                params=p,
            )
            result[label] = _figures(run_job(spec), method)
        if oracle:
            p = {**(params or {})}
            from reconstruct.pifu_method import PifuParams

            defaults = PifuParams()
            voxel = float(p.get("voxel_m", defaults.voxel_m))
            coarse = float(p.get("coarse_voxel_m", defaults.coarse_voxel_m))
            orc = oracle_figures(take, background, voxel, coarse)
            result["oracle (true occupancy)"] = orc
            pts = orc.get("coarse_to_fine_hull", {}).get("points_evaluated")
            for label in ("pifu", "pifu-rgbd"):
                rate = result.get(label, {}).get("network_points_per_s")
                if pts and rate:  # what a sharp, trained occupancy would cost this network
                    result[label]["grid_s_at_oracle_points"] = round(pts / rate, 2)
    result["load_average_end"] = os.getloadavg()
    return result


def table(result: dict[str, Any]) -> str:
    cols = ("frame_s", "points_evaluated", "points_share", *METRICS)
    rows = [(k, v) for k, v in result.items() if isinstance(v, dict) and "frames" in v]
    head = f"{'method':<30}" + "".join(f"{c:>20}" for c in cols)
    lines = [head]
    for name, v in rows:
        vals = [v.get(c, v.get("metrics", {}).get(c, "")) for c in cols]
        lines.append(f"{name:<30}" + "".join(f"{x!s:>20}" for x in vals))
        if v.get("stages_s"):
            lines.append(f"{'':<30}stages: " + ", ".join(f"{k} {s:.3f}" for k, s in v["stages_s"].items()))
        if v.get("failed"):
            lines.append(f"{'':<30}failed: {v['failed']}")
    orc = result.get("oracle (true occupancy)")
    if isinstance(orc, dict) and "dense" in orc:
        lines.append(f"oracle (true occupancy, frame 0, voxel {orc['voxel_m']} m):")
        for label in ("dense", "coarse_to_fine", "coarse_to_fine_hull"):
            o = orc[label]
            vals = [
                o["extract_s"],
                o["points_evaluated"],
                o["points_share"],
                *(o["metrics"][k] for k in METRICS),
            ]
            lines.append(f"  {label:<28}" + "".join(f"{x!s:>20}" for x in vals))
    for k in ("model_rgb", "model_rgbd"):
        lines.append(f"{k}: {result.get(k)}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--take", type=Path, help="simulated take with gt/ (default: render one)")
    ap.add_argument("--background", type=Path, help="empty-stage take of the same rig (background model)")
    ap.add_argument("--model-rgb", type=Path, help="pifu checkpoint (default: the shipped one)")
    ap.add_argument("--model-rgbd", type=Path, help="pifu-rgbd checkpoint (default: the shipped one)")
    ap.add_argument("--random", choices=("tiny", "default"), help="random weights for a missing model")
    ap.add_argument("--frames", type=int, default=1, help="first N trigger indices")
    ap.add_argument("--threads", type=int, default=2, help="torch threads of the worker")
    ap.add_argument(
        "--param", action="append", default=[], help="extra PIFu parameter key=value (JSON value)"
    )
    ap.add_argument("--no-hull-ablation", action="store_true", help="skip the run without the hull prefilter")
    ap.add_argument("--json", action="store_true", help="print JSON instead of the table")
    a = ap.parse_args(argv)
    params = {}
    for kv in a.param:
        k, _, v = kv.partition("=")
        params[k] = json.loads(v) if v[:1] in '0123456789-tfn[{"' else v
    result = run(a.take, a.background, a.model_rgb, a.model_rgbd, a.random, a.frames, a.threads, params,
                 not a.no_hull_ablation)  # fmt: skip
    print(json.dumps(result, indent=2) if a.json else table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
