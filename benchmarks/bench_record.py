"""Recording: the most simulated cameras recorded at 30 fps for 60 s with zero drops, against the disk's speed.

A real daemon streams N simulated cameras (colour 1280x800 JPEG, depth 640x400 16-bit), hardware-synced by the
built-in trigger box, and records a take of ``seconds`` through the workers' writers (zstd MCAP, fsync every
0.5 s). For each N: frames written and dropped (from the committed manifest), MB/s written, the take's
complete sync sets, and the writers' CPU per camera (CPU of the daemon and workers while recording minus the
same while only streaming, per camera). Baseline in the same run: the disk's sequential write speed, measured
in the takes folder (4 MiB blocks, fsync every 64 MiB), so the ratio written/disk says how close to the
disk's limit the rig records.

Overload (``overload``): ``OVERLOAD_CAMERAS`` cameras with one core kept busy by other processes (issue 19: 12
where 8 fit): the take must still end by itself and commit soon after its duration (``commit_after_duration_s``,
the time from the take's end to its commit), hold at most duration x rate frames per camera, and account for
every frame it lost in a gap (``frames_accounted_min``: frames + gap frames, per camera, the least).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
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


OVERLOAD_CAMERAS = 12


def _busy(n: int, core: int) -> list[subprocess.Popen[bytes]]:
    """``n`` processes spinning on ``core`` (someone else's work on the machine)."""
    return [
        subprocess.Popen(
            [sys.executable, "-c", "while True: pass"], preexec_fn=lambda: os.sched_setaffinity(0, {core})
        )
        for _ in range(n)
    ]


def _record_run(n: int, seconds: float, tmp: Path, busy: int = 0) -> dict[str, Any]:
    config = _rig_yaml(n, tmp / f"rig{n}.yaml")
    takes = tmp / f"takes{n}{'-busy' if busy else ''}"
    proc, c = start_streaming(config, tmp / f"state{n}{'-busy' if busy else ''}", ("--takes-dir", str(takes)))
    spinners = _busy(busy, min(os.sched_getaffinity(0)))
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
        finishing: dict[str, Any] | None = None
        while time.monotonic() < deadline:
            st = c.get("/api/status").json()
            if (st.get("last_take") or {}).get("take") == "bench":
                break
            finishing = (st.get("recording") or {}).get("finishing") or finishing
            time.sleep(0.1)
        else:
            raise RuntimeError(
                f"the take did not commit: state {st['state']}, recording {st.get('recording')}"
            )
        committed_after_s = time.monotonic() - t0 - seconds
        rec_cpu = (_cpu_s(pids) - cpu0) / (time.monotonic() - t0)
        last = st["last_take"]
        restarts = sum(v["restarts"] for v in st["cameras"].values())
        c.post("/api/stream/stop")
        c.close()
    finally:
        for b in spinners:
            b.kill()
            b.wait()
        stop(proc)
    take_dir = takes / "bench"
    manifest = json.loads((take_dir / "take.json").read_text())
    events = [json.loads(line) for line in (tmp / f"state{n}{'-busy' if busy else ''}" / "logs" /
                                             "events.jsonl").read_text().splitlines()]  # fmt: skip
    watched = ("camera_hung", "camera_crashed", "record_resumed", "record_camera_lost", "record_error")
    began = next((i for i, e in enumerate(events) if e["kind"] == "record_started"), 0)
    seen = [e.get("alarm", e["kind"]) for e in events[began:]]  # during and after the take
    size = sum(p.stat().st_size for p in take_dir.rglob("*") if p.is_file())
    frames = manifest["frame_counts"]
    expected = round(seconds * 30.0)
    lost = {c: sum(g["count"] for g in manifest["drops"]["gaps"] if g["camera_id"] == c) for c in frames}
    out = {
        "cameras": n,
        "seconds": seconds,
        "frames_min": min(frames.values()),
        "frames_max": max(frames.values()),
        "frames_expected_per_camera": expected,
        "frames_accounted_min": min(frames[c] + lost[c] for c in frames),
        "frames_accounted_max": max(frames[c] + lost[c] for c in frames),
        "frames_without_trigger_index": sum(
            manifest["sync_stats"].get("frames_without_trigger_index", {}).values()
        ),
        "busy_processes": busy,
        "events": {k: seen.count(k) for k in watched},
        "commit_after_duration_s": round(committed_after_s, 2),
        "finishing_seen": finishing,
        "dropped_frames": manifest["drops"]["count"],
        "restarts": restarts,
        "complete_sync_sets": manifest["sync_stats"].get("complete_sets"),
        "incomplete_sync_sets": manifest["sync_stats"].get("incomplete_sets"),
        "written_mb": round(size / 1e6, 1),
        "written_mb_s": round(size / 1e6 / seconds, 1),
        "writer_cpu_per_camera_pct": round(100 * (rec_cpu - stream_cpu) / n, 2),
        "cpu_total_recording_pct": round(100 * rec_cpu, 1),
        "stop_reason": last["reason"],
    }
    for p in sorted(take_dir.rglob("*"), reverse=True):  # gigabytes: do not keep them
        if p.is_dir():
            p.rmdir()
        else:
            p.unlink()
    return out


def overload(n: int = OVERLOAD_CAMERAS, seconds: float = 10.0, busy: int = 1) -> dict[str, Any]:
    """One take of ``n`` cameras with ``busy`` processes spinning on one core."""
    with tempfile.TemporaryDirectory(dir=os.environ.get("RIG_BENCH_DIR")) as tmp:
        return _record_run(n, seconds, Path(tmp), busy=busy)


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
    out["overload"] = overload()
    if best is not None:
        out["at_max"] = {k: best[k] for k in ("written_mb_s", "written_vs_disk", "writer_cpu_per_camera_pct")}
    return out


if __name__ == "__main__":
    if sys.argv[1:2] == ["overload"]:  # python -m benchmarks.bench_record overload [cameras] [seconds] [busy]
        a = sys.argv[2:]
        print(json.dumps(overload(*(int(a[0]),) if a else (), *(float(x) for x in a[1:2]),
                                  *(int(x) for x in a[2:3])), indent=2))  # fmt: skip
    else:
        print(json.dumps(run(), indent=2))
