"""How TSDF fusion's accuracy answers its main parameters: the defaults against one-parameter changes, on the
same frames (the 4-camera rig's clothed subject, as ``bench_fusion``; default depth noise; cm).

Each variant changes one field of ``TSDFParams`` (two where they belong together: a smaller voxel with the
truncation kept near 2.4 cm). Accuracy = reconstruction -> truth, completeness = truth -> reconstruction,
Chamfer their mean; means over ``frames`` frames; ``fuse_ms`` the median time of one frame's fusion (the
defaults are the baseline measured in the same run: compare ratios).

    .venv/bin/python benchmarks/run.py fusion_params
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.bench_fusion import make_takes
from capture.reader import Take
from reconstruct.background import build_background
from reconstruct.cameras import load_cameras
from reconstruct.evaluation import gt_mesh_path
from reconstruct.fusion import TSDFFusion, TSDFParams
from reconstruct.meshdata import read_mesh
from reconstruct.metrics import evaluate
from reconstruct.volume import volume_from_rig_config

KEYS = ("chamfer_cm", "accuracy_cm", "completeness_cm", "fscore@1cm")
VARIANTS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("defaults", {}),
    ("edge_jump_rel=0.02", {"edge_jump_rel": 0.02}),
    ("edge_jump_rel=0.04", {"edge_jump_rel": 0.04}),
    ("carve_holes_px=1", {"carve_holes_px": 1}),
    ("carve_holes_px=5", {"carve_holes_px": 5}),
    ("carve_margin_px=2", {"carve_margin_px": 2}),
    ("trunc_voxels=3", {"trunc_voxels": 3.0}),
    ("trunc_voxels=5", {"trunc_voxels": 5.0}),
    ("voxel 5 mm, trunc 5", {"voxel_size_m": 0.005, "trunc_voxels": 4.8}),
    ("voxel 4 mm, trunc 6", {"voxel_size_m": 0.004, "trunc_voxels": 6.0}),
    ("bilateral_px=0", {"bilateral_px": 0}),
    ("depth_upsample=1", {"depth_upsample": 1}),
    ("weight_threshold=1.5", {"weight_threshold": 1.5}),
    ("close_smoothing=0", {"close_smoothing": 0}),
    ("close_smoothing=10", {"close_smoothing": 10}),
)


def run(frames: int = 2, repeats: int = 3) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="bench-fusion-params-") as tmp:
        subject, empty = make_takes("sim-4cam", Path(tmp), subject_frames=frames)
        take = Take.open(subject)
        cams = load_cameras(take, "gt")
        background = build_background(Take.open(empty), cams)
        volume = volume_from_rig_config(take.manifest.rig_config, [c.T_world_cam[:3, 3] for c in cams])
        indices = take.trigger_indices()[:frames]
        sets = [take.sync_set(i) for i in indices]
        truths = [read_mesh(gt_mesh_path(subject, i)) for i in indices]
    out: dict[str, Any] = {"rig": "sim-4cam", "frames": len(indices), "variants": {}}
    for name, change in VARIANTS:
        fusion = TSDFFusion(cams, TSDFParams(**change), volume, background)
        figures = []
        for sync_set, truth in zip(sets, truths, strict=True):
            m = evaluate(fusion.fuse(sync_set).mesh, truth, n_samples=50_000)
            figures.append([m[k] for k in KEYS])
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fusion.fuse(sets[0])
            times.append(time.perf_counter() - t0)
        fusion.close()
        mean = np.mean(figures, axis=0)
        out["variants"][name] = {k: round(float(v), 4) for k, v in zip(KEYS, mean, strict=True)} | {
            "fuse_ms": round(1e3 * float(np.median(times)), 1)
        }
    base = out["variants"]["defaults"]
    out["best_chamfer"] = min(out["variants"], key=lambda n: out["variants"][n]["chamfer_cm"])
    out["chamfer_vs_defaults"] = {
        n: round(v["chamfer_cm"] - base["chamfer_cm"], 4) for n, v in out["variants"].items()
    }
    return out
