"""Offline rendering of the simulated rig, and whether real-time mode holds 30 fps with the real renderer.

Figures, in one process, on configs/rigs/sim-4cam.yaml (1280x800 colour, 640x400 aligned depth per camera):
- offline: seconds per 4-camera frame set (colour + depth + sensor models + ground truth), as the world
  renders it (one snapshot of the moving geometry per instant, the studio traced once per camera and cached);
- baseline in the same run: a plain loop that builds the whole scene and traces every camera from scratch;
- real time: bench_realtime's replay (pre-rendered clip through the timing model) fed by the real renderer,
  against its plain single-threaded live render loop as the baseline (achieved fps, CPU share).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from rig.config import load_rig_config
from rig.sim.build import build_world
from rig.sim.render import SceneSnapshot
from rig.sim.world import World, _frame_seed

RIG = Path(__file__).resolve().parents[1] / "configs" / "rigs" / "sim-4cam.yaml"


def _plain_frame_set(world: World, t_s: float) -> None:
    """The baseline: every camera builds the full scene and traces everything, no caches."""
    for head in world.cameras:
        rng = _frame_seed(world.seed, head.index, t_s)
        snap = SceneSnapshot(world.meshes_at(t_s), world.lighting)
        head.colour_sensor.capture(snap.render(head.colour_camera, head.T_world_cam).rgb, rng)
        dview = snap.render(head.depth_camera, head.T_world_cam, colour=False)
        if head.depth_sensor is not None:
            visible = world._stereo_visible(snap, head, dview.z_m)
            head.depth_sensor.measure(dview.z_m, visible, rng)


def _time(fn: Any, times: list[float]) -> float:
    out = []
    for t in times:
        t0 = time.perf_counter()
        fn(t)
        out.append(time.perf_counter() - t0)
    return float(np.median(out))


def run(frames: int = 6, realtime: bool = True) -> dict[str, Any]:
    rig = load_rig_config(RIG)
    world = build_world(rig)
    world.render(0.0)  # warm-up: model build, ray fields, studio cache
    _plain_frame_set(world, 0.0)
    times = [0.1 + i / 30.0 for i in range(frames)]
    cached = _time(world.render, times)
    plain = _time(lambda t: _plain_frame_set(world, t), [t + 1.0 for t in times])
    result: dict[str, Any] = {
        "rig": rig.name,
        "cameras": len(world.cameras),
        "colour": str(rig.cameras[0].colour.resolution),
        "depth": str(rig.cameras[0].depth.resolution),
        "objects": [o.name for o in world.objects],
        "offline_s_per_frame_set": round(cached, 3),
        "offline_frame_sets_per_s": round(1.0 / cached, 2),
        "baseline_plain_s_per_frame_set": round(plain, 3),
        "speedup_vs_plain": round(plain / cached, 2),
    }
    if realtime:
        from benchmarks import bench_realtime

        def factory(camera_id: str) -> Any:
            index = int(camera_id.removeprefix("cam")) % len(world.cameras)
            cam = world.cameras[index].camera_id

            def render_fn(t_s: float) -> tuple[np.ndarray, np.ndarray]:
                f = world.render_camera(cam, t_s)
                assert f.depth_mm is not None
                return f.colour_bgr, f.depth_mm

            return render_fn

        rt = bench_realtime.run(factory, seconds=5.0, sweep_seconds=2.0, clip_frames=15, baseline_seconds=4.0)
        result["realtime"] = rt
    return result


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
