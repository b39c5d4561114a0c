"""The main job on a simulated rig, end to end as far as the project goes today.

1. Render the simulated stage from every camera: contact sheets and ground truth.
2. Start a real daemon process on a free loopback port, stream every camera hardware-synced by the built-in
   trigger box (an emulator on a pseudo-terminal), wait for sync sets, take a live preview, stop, shut down.
3. Record a short take through the daemon (every camera's worker writes its MCAP) and verify it.
4. Calibrate: a simulated calibration take (an operator carrying an AprilGrid through the volume, at a
   reduced rate) solved by ``rig calibrate solve``, its camera errors measured against the simulator's truth.
5. Write a short take of the simulated person straight from the world (``rig sim take``, with ground truth),
   verify it, fuse it (TSDF) and measure the meshes against the true surface.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rig.client import DaemonClient, wait_for_daemon
from rig.config import RigConfig
from rig.errors import RigError
from rig.sim.build import build_world
from rig.sim.preview import write_preview


def run_demo(
    rig: RigConfig,
    config_path: Path,
    out: Path,
    frames: int,
    stream_s: float = 5.0,
    take_frames: int = 6,
    record_s: float = 3.0,
    calib_frames: int = 40,
    progress: Callable[[str], None] = lambda _msg: None,
) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {"rig": rig.name, "stages": {}}

    progress("rendering the simulated stage")
    world = build_world(rig, base_dir=config_path.parent)
    fps = rig.trigger_box.rate_hz if rig.trigger_box else rig.cameras[0].fps
    t0 = time.perf_counter()
    sheets = write_preview(world, out / "preview", frames, fps)
    report["stages"]["render"] = {
        "frames": frames,
        "cameras": [c.camera_id for c in world.cameras],
        "objects": [o.name for o in world.objects],
        "seconds": round(time.perf_counter() - t0, 2),
        "sheets": [str(s) for s in sheets],
        "ground_truth": str(out / "preview" / "gt"),
    }

    state_dir = out / "daemon-state"
    progress("starting the rig daemon")
    cmd = [sys.executable, "-m", "rig.cli", "daemon", "--config", str(config_path), "--state-dir", str(state_dir),
           "--port", "0", "--takes-dir", str(out / "takes")]  # fmt: skip
    # the daemon prints its login link, token included, to its output: a file only this user can read
    fd = os.open(out / "daemon.out", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(fd, 0o600)  # an earlier run's file keeps its mode otherwise
    with os.fdopen(fd, "wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
    try:
        url = wait_for_daemon(proc, state_dir, 60.0)
        client = DaemonClient(url, state_dir, timeout_s=30.0)
        progress("streaming (first run renders each camera's clip: a minute on 2 cores)")
        client.post("/api/stream/start")
        deadline = time.monotonic() + 300.0
        while time.monotonic() < deadline:
            status = client.get("/api/status")
            cams = status["cameras"].values()
            if all(c["status"] == "streaming" and c["fps"] > 25 for c in cams):
                break
            time.sleep(0.5)
        else:
            raise RigError(f"cameras did not all stream within 5 minutes: see {state_dir}/logs/")
        progress(f"streaming for {stream_s:.0f} s")
        time.sleep(stream_s)
        status = client.get("/api/status")
        preview = client.request("GET", f"/api/cameras/{rig.cameras[0].id}/preview.jpg").content
        (out / f"live_{rig.cameras[0].id}.jpg").write_bytes(preview)
        report["stages"]["record"] = _record(client, out / "takes", record_s, progress)
        client.post("/api/stream/stop")
        sync = status.get("sync") or {}
        report["stages"]["stream"] = {
            "url": url,
            "seconds": stream_s,
            "cameras": {
                k: {"fps": v["fps"], "frames": v["frames"], "drops": v["sequence_gaps"]}
                for k, v in status["cameras"].items()
            },
            "trigger_box": status.get("trigger_box"),
            "sync": {
                k: sync.get(k) for k in ("mode", "complete_sets", "spread_us_p50", "spread_us_p95", "alarms")
            },
            "live_preview": str(out / f"live_{rig.cameras[0].id}.jpg"),
        }
        client.close()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
    report["stages"]["daemon_exit_code"] = proc.returncode

    if calib_frames > 0:
        report["stages"]["calibrate"] = _calibrate(rig, config_path, out, calib_frames, progress)

    progress("writing a short simulated take (offline, with ground truth) and verifying it")
    from capture.verify import verify
    from rig.sim.simtake import write_sim_take

    t0 = time.perf_counter()
    manifest = write_sim_take(
        rig, out / "takes", "demo-subject", "subject", take_frames, base_dir=config_path.parent
    )
    check = verify(out / "takes" / "demo-subject")
    calib = "gt"
    report["stages"]["sim_take"] = {
        "take": str(out / "takes" / "demo-subject"),
        "frames": manifest.frame_counts,
        "seconds": round(time.perf_counter() - t0, 2),
        "verified": check.ok,
        "problems": check.problems,
        "notes": check.notes,
        "sync_sets": check.sync_sets,
        "complete_sync_sets": check.complete_sync_sets,
    }
    report["stages"]["reconstruct"] = _reconstruct(
        out / "takes" / "demo-subject", out / "reconstruct", calib, progress
    )
    # temporal fusion on the same frames: each fused with its tracked neighbours, measured beside per-frame
    window = _reconstruct(
        out / "takes" / "demo-subject", out / "reconstruct-window", calib, progress, "tsdf-window"
    )
    per_frame = report["stages"]["reconstruct"]
    for key in ("chamfer_cm", "flicker_mm"):
        if window.get(key) is not None and per_frame.get(key):
            window[f"{key.split('_')[0]}_vs_per_frame"] = round(window[key] / per_frame[key], 3)
    report["stages"]["reconstruct_tsdf-window"] = window
    for method in PIFU_METHODS:  # the shipped models, on the same frames
        report["stages"][f"reconstruct_{method}"] = _reconstruct(
            out / "takes" / "demo-subject", out / f"reconstruct-{method}", calib, progress, method
        )
    report["not_yet"] = [x for x in ("calibrate",) if x not in report["stages"]]
    if "calibrate" in report["stages"]:
        report["notes"] = [
            "the fusion uses the simulator's true cameras (calib gt): the solved calibration's world frame is its "
            "first camera's, not the stage's, and the meshes are measured in the stage's frame"
        ]
    (out / "report.json").write_text(json.dumps(report, indent=2))
    return report


def _record(
    client: DaemonClient, takes_dir: Path, seconds: float, progress: Callable[[str], None]
) -> dict[str, Any]:
    """Records ``seconds`` of every camera through the daemon, waits for the commit, verifies the take."""
    from capture.verify import verify

    take_id = time.strftime("demo-%Y%m%d-%H%M%S")
    progress(f"recording take {take_id} through the daemon for {seconds:.0f} s")
    client.post("/api/record/start", {"take": take_id, "duration_s": seconds, "notes": "rig demo"})
    deadline = time.monotonic() + seconds + 60.0
    while time.monotonic() < deadline:
        status = client.get("/api/status")
        if status["state"] != "recording" and (status.get("last_take") or {}).get("take") == take_id:
            break
        time.sleep(0.5)
    else:
        raise RigError(f"take {take_id} did not finish in time: see the daemon's logs")
    last = status["last_take"]
    check = verify(takes_dir / take_id)
    return {
        "take": last["path"],
        "seconds": seconds,
        "frames": last["frames"],
        "drops": last["drops"],
        "verified": check.ok,
        "problems": check.problems,
        "notes": check.notes,
        "sync_sets": check.sync_sets,
        "complete_sync_sets": check.complete_sync_sets,
        "sync_spread_max_us": None
        if check.sync_spread_max_s is None
        else round(check.sync_spread_max_s * 1e6, 1),
    }


PIFU_METHODS = ("pifu", "pifu-rgbd")
METHOD_NAMES = {
    "tsdf": "TSDF fusion",
    "tsdf-window": "sliding-window TSDF fusion (tracked neighbours)",
    "pifu": "PIFu (RGB, shipped model)",
    "pifu-rgbd": "PIFu-RGBD (shipped model)",
}


def _reconstruct(
    take: Path, job_dir: Path, calib: str, progress: Callable[[str], None], method: str = "tsdf"
) -> dict[str, Any]:
    """``method`` on every sync set of ``take`` through the job machinery, with metrics against its truth."""
    from reconstruct.jobs import run_job
    from reconstruct.jobspec import JobSpec

    progress(
        f"reconstructing {take.name} ({METHOD_NAMES[method]}, calibration: {calib}) and measuring it against "
        "the truth"
    )
    t0 = time.perf_counter()
    # fusion is measured after the job, over all its frames at once (that adds the flicker of consecutive
    # frames); the other methods' frames are measured in the job's workers
    temporal = method.startswith("tsdf")
    manifest = run_job(JobSpec(take=take, out=job_dir, method=method, calib=calib, evaluate=not temporal))
    summary = (manifest.evaluation or {}).get("summary", {})
    if temporal and manifest.summary.get("done"):
        from reconstruct.evaluation import evaluate_job

        summary = evaluate_job(job_dir, take)["summary"]

    def mean(key: str) -> float | None:
        v = summary.get(key)
        return None if v is None else round(float(v["mean"]), 4)

    return {
        "job": str(job_dir),
        "method": method,
        "calibration": calib,
        "status": manifest.status,
        "frames": len(manifest.frames),
        "seconds": round(time.perf_counter() - t0, 2),
        "chamfer_cm": mean("chamfer_cm"),
        "accuracy_cm": mean("accuracy_cm"),
        "completeness_cm": mean("completeness_cm"),
        "fscore@1cm": mean("fscore@1cm"),
        "completeness@1cm": mean("completeness@1cm"),
        "flicker_mm": mean("flicker_mm"),
    }


CALIB_RATE_HZ = 0.5  # the board's path lasts ~90 s: a reduced rate spreads the views over all of it


def _calibrate(
    rig: RigConfig, config_path: Path, out: Path, frames: int, progress: Callable[[str], None]
) -> dict[str, Any]:
    """A simulated calibration take solved by ``rig calibrate solve``; errors against the simulator's truth."""
    from rig.sim.simtake import write_sim_take

    box = rig.trigger_box
    cal_rig = (
        rig
        if box is None
        else rig.model_copy(update={"trigger_box": box.model_copy(update={"rate_hz": CALIB_RATE_HZ})})
    )
    progress(f"rendering a calibration take ({frames} sync sets of an operator carrying an AprilGrid)")
    t0 = time.perf_counter()
    write_sim_take(
        cal_rig, out / "takes", "demo-calibration", "calibration", frames, base_dir=config_path.parent
    )
    render_s = time.perf_counter() - t0
    progress("calibrating every camera from it (rig calibrate solve)")
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "rig.cli", "calibrate", "solve", str(out / "takes" / "demo-calibration"),
           "--target", "aprilgrid-6x6", "--out", str(out / "calib.yaml"), "--report", str(out / "calibration"),
           "--json"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    if proc.returncode != 0:
        raise RigError(f"calibration failed: {proc.stderr.strip()[-2000:]}")
    summary = json.loads(proc.stdout)
    gt = summary.get("ground_truth") or {}
    rms = {c: (v.get("quality") or {}).get("rms_px") for c, v in summary.get("cameras", {}).items()}
    return {
        "calibration": str(out / "calib.yaml"),
        "report": summary.get("report"),
        "sync_sets": frames,
        "render_seconds": round(render_s, 1),
        "solve_seconds": round(time.perf_counter() - t0, 1),
        "median_rotation_error_deg": _rounded(gt.get("median_rotation_error_deg"), 4),
        "median_translation_error_mm": _rounded(gt.get("median_translation_error_mm"), 3),
        "reprojection_rms_px": rms,
        "rms_px_max": max((r for r in rms.values() if r is not None), default=None),
    }


def _rounded(value: Any, digits: int) -> float | None:
    return None if value is None else round(float(value), digits)
