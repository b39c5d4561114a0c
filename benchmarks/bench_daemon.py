"""Daemon overhead: CPU per simulated camera streaming at 30 fps, and the most cameras streamed without drops.

A real daemon process (``rig daemon``) streams N simulated cameras, hardware-synced by the built-in trigger box;
frames come from pre-rendered clips (all cameras share one viewpoint here, so one clip is rendered once and
the simulator's rendering is not what is measured). For each N: achieved fps per camera, frames dropped
(sequence gaps seen by the daemon), incomplete sync sets, and CPU of the daemon and its workers (from
/proc, user+system) per camera. Baseline in the same run: the bare frame source without the daemon (one
process replaying the same clip for N cameras into a counting sink), its CPU per camera.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import yaml

from rig.client import wait_for_daemon

REPO = Path(__file__).resolve().parents[1]
HZ = os.sysconf("SC_CLK_TCK")


def _rig_yaml(n: int, path: Path) -> Path:
    base = yaml.safe_load((REPO / "configs" / "rigs" / "sim-4cam.yaml").read_text())
    cam = base["cameras"][0]
    base["name"] = f"bench-{n}cam"
    base["cameras"] = [{**cam, "id": f"cam{i}"} for i in range(n)]
    path.write_text(yaml.safe_dump(base))
    return path


def _cpu_s(pids: list[int]) -> float:
    total = 0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += int(fields[11]) + int(fields[12])  # utime + stime
        except (OSError, IndexError, ValueError):
            continue
    return total / HZ


def start_streaming(
    config: Path, state: Path, extra: tuple[str, ...] = ()
) -> tuple[subprocess.Popen[bytes], httpx.Client]:
    """A real daemon process streaming every camera of ``config`` (waits until all do at > 25 fps)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "rig.cli", "daemon", "--config", str(config), "--state-dir", str(state),
         "--port", "0", *extra],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        url = wait_for_daemon(proc, state, 60.0)
        token = (state / "token").read_text().strip()
        c = httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=120)
        c.post("/api/stream/start").raise_for_status()
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            st = c.get("/api/status").json()
            if all(v["status"] == "streaming" and v["fps"] > 25 for v in st["cameras"].values()):
                break
            time.sleep(0.5)
    except BaseException:
        stop(proc)
        raise
    return proc, c


def stop(proc: subprocess.Popen[bytes]) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(60)
    except subprocess.TimeoutExpired:
        proc.kill()


def _daemon_run(n: int, seconds: float, tmp: Path) -> dict[str, Any]:
    config = _rig_yaml(n, tmp / f"rig{n}.yaml")
    proc, c = start_streaming(config, tmp / f"state{n}")
    try:
        time.sleep(2.0)  # let start-up settle
        st0 = c.get("/api/status").json()
        pids = [proc.pid] + [v["pid"] for v in st0["cameras"].values() if v["pid"]]
        cpu0, t0 = _cpu_s(pids), time.monotonic()
        time.sleep(seconds)
        st1 = c.get("/api/status").json()
        cpu1, t1 = _cpu_s(pids), time.monotonic()
        frames = {k: st1["cameras"][k]["frames"] - st0["cameras"][k]["frames"] for k in st1["cameras"]}
        gaps = sum(st1["cameras"][k]["sequence_gaps"] - st0["cameras"][k]["sequence_gaps"] for k in frames)
        restarts = sum(v["restarts"] for v in st1["cameras"].values())
        sync0, sync1 = st0.get("sync") or {}, st1.get("sync") or {}
        sets = sync1.get("sets", 0) - sync0.get("sets", 0)
        complete = sync1.get("complete_sets", 0) - sync0.get("complete_sets", 0)
        c.post("/api/stream/stop")
        c.close()
        wall = t1 - t0
        return {
            "cameras": n,
            "seconds": round(wall, 1),
            "fps_per_camera_min": round(min(frames.values()) / wall, 2),
            "fps_per_camera_max": round(max(frames.values()) / wall, 2),
            "dropped_frames": gaps,
            "restarts": restarts,
            "incomplete_sets": sets - complete,
            "sync_spread_us_p95": sync1.get("spread_us_p95"),
            "cpu_per_camera_pct": round(100 * (cpu1 - cpu0) / wall / n, 2),
            "cpu_total_pct": round(100 * (cpu1 - cpu0) / wall, 1),
        }
    finally:
        stop(proc)


def _bare_source(n: int, seconds: float) -> dict[str, Any]:
    """The frame source alone: the same clip replayed for n cameras in this process into a counting sink."""
    from rig.backends.sim import DEFAULT_CLIP_FRAMES, load_or_render_clip
    from rig.config import load_rig_config
    from rig.sim.replay import RealtimeReplay
    from rig.sim.rigsim import SimRig
    from rig.sim.timing import PeriodicTrigger

    with tempfile.TemporaryDirectory() as tmp:
        rig = load_rig_config(_rig_yaml(n, Path(tmp) / "rig.yaml"))
        sim = SimRig.from_config(rig)
        clip = load_or_render_clip(rig, lambda: sim, "cam0", DEFAULT_CLIP_FRAMES, 30.0)
        counts = dict.fromkeys(sim.devices, 0)

        def sink(p: Any) -> None:
            counts[p.camera_id] += 1

        replay = RealtimeReplay(
            list(sim.devices.values()), dict.fromkeys(sim.devices, clip), sink, triggers=PeriodicTrigger(30.0)
        )
        cpu0, t0 = time.process_time(), time.monotonic()
        replay.start()
        time.sleep(seconds)
        replay.stop()
        cpu, wall = time.process_time() - cpu0, time.monotonic() - t0
    return {
        "cameras": n,
        "fps_per_camera_min": round(min(counts.values()) / wall, 2),
        "cpu_per_camera_pct": round(100 * cpu / wall / n, 2),
    }


def run(
    counts: tuple[int, ...] = (4, 8, 12), seconds: float = 20.0, long_seconds: float = 60.0
) -> dict[str, Any]:
    out: dict[str, Any] = {"runs": [], "baseline_bare_source": []}
    with tempfile.TemporaryDirectory() as tmp:
        best = 0
        for n in counts:
            r = _daemon_run(n, seconds, Path(tmp))
            out["runs"].append(r)
            if r["dropped_frames"] == 0 and r["restarts"] == 0 and r["fps_per_camera_min"] > 29.0:
                best = n
            out["baseline_bare_source"].append(_bare_source(n, min(seconds, 10.0)))
        if best:
            long = _daemon_run(best, long_seconds, Path(tmp))
            out["long_run"] = long
            ok = long["dropped_frames"] == 0 and long["restarts"] == 0 and long["fps_per_camera_min"] > 29.0
            out["max_cameras_30fps_zero_drops_60s"] = best if ok else None
    r4 = next((r for r in out["runs"] if r["cameras"] == 4), None)
    b4 = next((b for b in out["baseline_bare_source"] if b["cameras"] == 4), None)
    if r4 and b4:
        out["cpu_per_camera_daemon_vs_bare"] = round(
            r4["cpu_per_camera_pct"] / max(b4["cpu_per_camera_pct"], 1e-3), 1
        )
    return out


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
