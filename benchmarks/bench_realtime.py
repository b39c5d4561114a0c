"""Real-time replay of simulated cameras: does it hold 30 fps, how many cameras, at what CPU cost?

Measures, in one process:
- replay of 4 hardware-triggered cameras at 30 fps for ~5 s: achieved fps per camera, late packets (handed
  over more than 5 ms after their arrival time), CPU share of the process (process_time / wall);
- the largest number of cameras (of 4, 8, 16, 32) replayed at 30 fps with zero late packets;
- baseline: a plain single-threaded loop calling a live ``render_fn`` per frame for 4 cameras (its fps);
- baseline: a bare thread waking at 120 Hz on ``Event.wait``, counting wake-ups more than 5 ms late: the floor
  of lateness the machine itself imposes (a shared VM sometimes wakes threads tens of ms late).

``run(render_fn_factory)`` takes a factory ``camera_id -> render_fn`` (default: a cheap synthetic frame source;
pass the real renderer to see the gap that pre-rendering closes).
"""

from __future__ import annotations

import json
import logging
import threading
import time
import zlib
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from rig.sim.clock import ClockConfig
from rig.sim.device import RenderFn, SimDevice, SimDeviceConfig
from rig.sim.replay import Clip, RealtimeReplay
from rig.sim.timing import PeriodicTrigger

logger = logging.getLogger(__name__)

RenderFnFactory = Callable[[str], RenderFn]


def synthetic_render_fn(camera_id: str, width: int = 640, height: int = 400) -> RenderFn:
    """A cheap frame source: a moving gradient bar on a textured background, and a matching depth plane."""
    rng = np.random.default_rng(zlib.crc32(camera_id.encode()))
    background = rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)
    cols = np.arange(width)

    def render(t_s: float) -> tuple[np.ndarray, np.ndarray]:
        colour = background.copy()
        x0 = int((t_s * 200.0) % width)
        bar = (cols >= x0) & (cols < x0 + 40)
        colour[:, bar, :] = 255
        depth = np.full((height, width), 2000, dtype=np.uint16)
        depth[:, bar] = 1500
        return colour, depth

    return render


def _devices(n: int) -> list[SimDevice]:
    return [
        SimDevice(f"cam{i}", SimDeviceConfig(seed=i, clock=ClockConfig(drift_ppm=float(i % 7) * 5.0 - 15.0)))
        for i in range(n)
    ]


def _replay(
    n_cameras: int, clips: Sequence[Clip], seconds: float, fps: float, warmup_s: float = 0.3
) -> dict[str, Any]:
    devices = _devices(n_cameras)
    counts = dict.fromkeys((d.camera_id for d in devices), 0)

    def sink(packet: Any) -> None:
        counts[packet.camera_id] += 1

    clip_map = {d.camera_id: clips[i % len(clips)] for i, d in enumerate(devices)}
    replay = RealtimeReplay(devices, clip_map, sink, triggers=PeriodicTrigger(fps))
    replay.start()
    time.sleep(warmup_s)
    s0, w0, c0 = replay.stats(), time.monotonic(), time.process_time()
    time.sleep(seconds)
    s1, w1, c1 = replay.stats(), time.monotonic(), time.process_time()
    final = replay.stop()
    wall = w1 - w0
    fps_per_camera = [(s1.delivered[k] - s0.delivered[k]) / wall for k in s1.delivered]
    return {
        "cameras": n_cameras,
        "seconds": round(wall, 3),
        "fps_per_camera_min": round(min(fps_per_camera), 2),
        "fps_per_camera_max": round(max(fps_per_camera), 2),
        "late_packets": int(sum(final.late.values())),
        "delivered_packets": int(sum(final.delivered.values())),
        "max_lateness_ms": round(final.max_lateness_s * 1e3, 3),
        "cpu_share": round((c1 - c0) / wall, 4),
    }


def _timer_baseline(
    seconds: float, period_s: float = 1.0 / 120.0, late_after_s: float = 0.005
) -> dict[str, Any]:
    """How often a bare thread sleeping on ``Event.wait`` wakes up late on this machine (no replay at all).

    Replay lateness cannot be better than this: on a shared VM the OS itself sometimes wakes threads tens of ms
    late, so read the replay's late counts against it.
    """
    event = threading.Event()
    wakeups = late = 0
    worst = 0.0
    t_next = time.monotonic() + period_s
    t_end = time.monotonic() + seconds
    while t_next < t_end:
        event.wait(max(t_next - time.monotonic(), 0.0))
        over = time.monotonic() - t_next
        worst = max(worst, over)
        late += over > late_after_s
        wakeups += 1
        t_next += period_s
    return {"wakeups": wakeups, "late_wakeups": late, "max_oversleep_ms": round(worst * 1e3, 3)}


def _live_baseline(factory: RenderFnFactory, n_cameras: int, seconds: float, fps: float) -> dict[str, Any]:
    renders = [factory(f"cam{i}") for i in range(n_cameras)]
    frames = 0
    t0 = time.perf_counter()
    k = 0
    while time.perf_counter() - t0 < seconds:
        for r in renders:
            r(k / fps)
            frames += 1
        k += 1
    wall = time.perf_counter() - t0
    return {
        "cameras": n_cameras,
        "seconds": round(wall, 3),
        "fps_per_camera": round(k / wall, 2),
        "frames_per_s_total": round(frames / wall, 2),
    }


def run(
    render_fn_factory: RenderFnFactory | None = None,
    *,
    seconds: float = 5.0,
    sweep_seconds: float = 2.0,
    camera_counts: Sequence[int] = (4, 8, 16, 32),
    clip_frames: int = 60,
    fps: float = 30.0,
    baseline_seconds: float = 2.0,
) -> dict[str, Any]:
    """Runs the benchmark and returns its figures (see the module docstring)."""
    factory = render_fn_factory or synthetic_render_fn
    t0 = time.perf_counter()
    clips = [Clip.render(factory(f"cam{i}"), n_frames=clip_frames, fps=fps) for i in range(4)]
    clip_render_s = time.perf_counter() - t0
    logger.info("rendered 4 clips of %d frames in %.2f s", clip_frames, clip_render_s)

    main = _replay(4, clips, seconds, fps)
    sweep = []
    max_zero_late = 0
    for n in camera_counts:
        result = _replay(n, clips, sweep_seconds, fps)
        sweep.append(result)
        if result["late_packets"] == 0:
            max_zero_late = max(max_zero_late, n)
        logger.info("replay %d cameras: %s", n, result)
    baseline = _live_baseline(factory, 4, baseline_seconds, fps)
    timer = _timer_baseline(seconds)
    live_fps = baseline["fps_per_camera"]
    return {
        "fps_target": fps,
        "clip": {
            "frames_per_camera": clip_frames,
            "render_s": round(clip_render_s, 3),
            "mb_per_camera": round(sum(c.nbytes for c in clips) / len(clips) / 1e6, 2),
        },
        "replay_4": main,
        "sweep": sweep,
        "max_cameras_zero_late": max_zero_late,
        "live_render_baseline": baseline,
        "bare_timer_baseline": timer,
        "replay_vs_live_fps_ratio": round(main["fps_per_camera_min"] / live_fps, 2) if live_fps > 0 else None,
    }


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    print(json.dumps(run(), indent=2))
