"""Recording: the most simulated cameras recorded at 30 fps for 60 s with zero drops, against the disk's speed.

A real daemon streams N simulated cameras (colour 1280x800 JPEG, depth 640x400 16-bit), hardware-synced by the
built-in trigger box, and records a take of ``seconds`` through the workers' writers (zstd MCAP, fsync every
0.5 s). For each N: frames written and dropped (from the committed manifest), MB/s written, the take's
complete sync sets, and the writers' CPU per camera (CPU of the daemon and workers while recording minus the
same while only streaming, per camera). Baseline in the same run: the disk's sequential write speed, measured
in the takes folder (4 MiB blocks, fsync every 64 MiB), so the ratio written/disk says how close to the
disk's limit the rig records.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.bench_daemon import _cpu_s, _rig_yaml, start_streaming, stop


def disk_write_mb_s(folder: Path, total_mb: int = 1024) -> float:
    """Sequential write speed with fsync (random data: nothing compresses it on the way)."""
    block = os.urandom(4 * 1024 * 1024)
    path = folder / "disk-speed.tmp"
    t0 = time.perf_counter()
    with path.open("wb") as fh:
        for i in range(total_mb // 4):
            fh.write(block)
            if i % 16 == 15:
                fh.flush()
                os.fsync(fh.fileno())
        fh.flush()
        os.fsync(fh.fileno())
    dt = time.perf_counter() - t0
    path.unlink()
    return total_mb * 1.048576 / dt


def _record_run(n: int, seconds: float, tmp: Path) -> dict[str, Any]:
    config = _rig_yaml(n, tmp / f"rig{n}.yaml")
    takes = tmp / f"takes{n}"
    proc, c = start_streaming(config, tmp / f"state{n}", ("--takes-dir", str(takes)))
    try:
        time.sleep(2.0)
        st = c.get("/api/status").json()
        pids = [proc.pid] + [v["pid"] for v in st["cameras"].values() if v["pid"]]
        cpu0, t0 = _cpu_s(pids), time.monotonic()
        time.sleep(10.0)
        stream_cpu = (_cpu_s(pids) - cpu0) / (time.monotonic() - t0)
        c.post("/api/record/start", json={"take": "bench", "duration_s": seconds}).raise_for_status()
        cpu0, t0 = _cpu_s(pids), time.monotonic()
        deadline = time.monotonic() + seconds + 180
        while time.monotonic() < deadline:
            st = c.get("/api/status").json()
            if (st.get("last_take") or {}).get("take") == "bench":
                break
            time.sleep(0.5)
        else:
            raise RuntimeError(
                f"the take did not commit: state {st['state']}, recording {st.get('recording')}"
            )
        rec_cpu = (_cpu_s(pids) - cpu0) / (time.monotonic() - t0)
        last = st["last_take"]
        restarts = sum(v["restarts"] for v in st["cameras"].values())
        c.post("/api/stream/stop")
        c.close()
    finally:
        stop(proc)
    take_dir = takes / "bench"
    manifest = json.loads((take_dir / "take.json").read_text())
    size = sum(p.stat().st_size for p in take_dir.iterdir() if p.is_file())
    frames = manifest["frame_counts"]
    expected = round(seconds * 30.0)
    out = {
        "cameras": n,
        "seconds": seconds,
        "frames_min": min(frames.values()),
        "frames_expected_per_camera": expected,
        "dropped_frames": manifest["drops"]["count"],
        "restarts": restarts,
        "complete_sync_sets": manifest["sync_stats"].get("complete_sets"),
        "written_mb": round(size / 1e6, 1),
        "written_mb_s": round(size / 1e6 / seconds, 1),
        "writer_cpu_per_camera_pct": round(100 * (rec_cpu - stream_cpu) / n, 2),
        "cpu_total_recording_pct": round(100 * rec_cpu, 1),
        "stop_reason": last["reason"],
    }
    for p in take_dir.iterdir():  # gigabytes: do not keep them
        p.unlink()
    return out


def run(counts: tuple[int, ...] = (4, 8, 12, 16), seconds: float = 60.0) -> dict[str, Any]:
    out: dict[str, Any] = {"runs": []}
    with tempfile.TemporaryDirectory(dir=os.environ.get("RIG_BENCH_DIR")) as tmp:
        out["disk_sequential_write_mb_s"] = round(disk_write_mb_s(Path(tmp)), 1)
        best = None
        for n in counts:
            r = _record_run(n, seconds, Path(tmp))
            r["written_vs_disk"] = round(r["written_mb_s"] / out["disk_sequential_write_mb_s"], 3)
            out["runs"].append(r)
            ok = (
                r["dropped_frames"] == 0
                and r["restarts"] == 0
                and r["frames_min"] >= r["frames_expected_per_camera"]
            )
            if not ok:
                break
            best = r
    out["max_cameras_30fps_zero_drops"] = None if best is None else best["cameras"]
    if best is not None:
        out["at_max"] = {k: best[k] for k in ("written_mb_s", "written_vs_disk", "writer_cpu_per_camera_pct")}
    return out


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
