"""`rig demo` end to end: render, a real daemon, hardware-synced streaming, a report."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2


def test_demo_runs_the_whole_job(tmp_path: Path) -> None:
    rig = Path(sys.executable).parent / "rig"
    out = tmp_path / "demo"
    proc = subprocess.run(
        [str(rig), "demo", "--out", str(out), "--frames", "1", "--stream-seconds", "2",
         "--take-frames", "2", "--json"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout)
    assert report == json.loads((out / "report.json").read_text())
    assert Path(report["stages"]["render"]["sheets"][0]).is_file()
    stream = report["stages"]["stream"]
    assert set(stream["cameras"]) == {"cam0", "cam1", "cam2", "cam3"}
    assert all(c["fps"] > 25 for c in stream["cameras"].values())
    assert stream["sync"]["mode"] == "hardware" and stream["sync"]["complete_sets"] > 30
    assert stream["sync"]["spread_us_p95"] < 1000
    assert cv2.imread(stream["live_preview"]).shape == (800, 1280, 3)
    assert report["stages"]["daemon_exit_code"] == 0
    daemon_out = out / "daemon.out"  # it holds the login link with the token: for this user's eyes only
    assert "?token=" in daemon_out.read_text() and daemon_out.stat().st_mode & 0o077 == 0
    rec = report["stages"]["record"]
    assert rec["verified"], rec["problems"]
    assert rec["drops"] == 0 and set(rec["frames"].values()) == {90}  # 3 s at 30 fps, every camera
    assert rec["sync_sets"] == 90 and rec["sync_spread_max_us"] < 1000
    # incomplete sync sets are never silent: counted, and named in the verdict's notes
    assert rec["complete_sync_sets"] == 90 or any("sync sets are incomplete" in n for n in rec["notes"])
    take = report["stages"]["sim_take"]
    assert take["verified"], take["problems"]
    assert take["sync_sets"] == 2 and set(take["frames"]) == {"cam0", "cam1", "cam2", "cam3"}
    assert take["complete_sync_sets"] == 2
    rec3d = report["stages"]["reconstruct"]
    assert rec3d["status"] == "complete" and rec3d["frames"] == 2
    assert rec3d["chamfer_cm"] < 1.0 and rec3d["fscore@1cm"] > 0.8  # TSDF fusion against the true surface
    # temporal fusion on the same two frames: each fused with the other, tracked; both measured for flicker
    window = report["stages"]["reconstruct_tsdf-window"]
    assert window["status"] == "complete" and window["frames"] == 2
    assert window["chamfer_cm"] < rec3d["chamfer_cm"] and window["chamfer_vs_per_frame"] < 1.0, window
    assert rec3d["flicker_mm"] > 0 and window["flicker_mm"] > 0
    rgb, rgbd = report["stages"]["reconstruct_pifu"], report["stages"]["reconstruct_pifu-rgbd"]
    assert rgb["status"] == rgbd["status"] == "complete" and rgb["frames"] == rgbd["frames"] == 2
    # the shipped models on the demo's subject (a skirt: measured 2.0 cm RGB, 0.41 cm RGB-D, fusion 0.76 cm)
    assert rgb["chamfer_cm"] < 3.0 and rgbd["chamfer_cm"] < 0.6 and rgbd["chamfer_cm"] < rec3d["chamfer_cm"]
    cal = report["stages"]["calibrate"]
    assert Path(cal["calibration"]).is_file() and Path(cal["report"]).is_file()
    assert cal["median_rotation_error_deg"] < 0.2 and cal["median_translation_error_mm"] < 5.0, cal
    assert cal["rms_px_max"] < 1.0
    assert report["not_yet"] == []
