"""`rig calibrate`: target, solve (real videos + sync table; a simulated take with ground truth), report, export."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
import yaml

from calibration.calibfile import load_calibration
from tests.conftest import REPO, real_data_dir

RIG = str(Path(sys.executable).parent / "rig")
TARGETS = REPO / "configs" / "targets"


def _rig(*args: str, timeout: int = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run([RIG, *args], capture_output=True, text=True, timeout=timeout)


def test_target_writes_a_checked_printable_board(tmp_path: Path) -> None:
    r = _rig("calibrate", "target", "--target", str(TARGETS / "charuco-5x7.yaml"), "--out", str(tmp_path / "b.png"),
             "--dpi", "100", "--json")  # fmt: skip
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)
    assert data["self_test"]["ok"] and data["self_test"]["found"] == 24
    assert (tmp_path / "b.png").stat().st_size > 1000
    r = _rig("calibrate", "target", "--target", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "b.png"))
    assert r.returncode == 2 and "Traceback" not in r.stderr and "cannot read target file" in r.stderr


@pytest.mark.skipif(real_data_dir() is None, reason="shared real data not present")
def test_solve_report_export_on_real_videos_with_a_sync_table(tmp_path: Path) -> None:
    data_dir = real_data_dir()
    assert data_dir is not None
    videos = data_dir / "caliscope-charuco-4cam" / "calibration" / "extrinsic"
    out = tmp_path / "calib.yaml"
    # webcams: free-running, frames stamped on arrival, camera 1 one set late in the table (docs/calibration.md)
    r = _rig("calibrate", "solve", str(videos), "--target", str(TARGETS / "caliscope-charuco.yaml"), "--out",
             str(out), "--report", str(tmp_path / "report"), "--time-offsets", "--frame-jitter-ms", "5",
             "--fix-frame-shifts", "--json")  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout)
    assert set(summary["cameras"]) == {"0", "1", "2", "3"}
    # intrinsics too, from these frames only (12 corners per view): every camera within the bound of
    # caliscope's published error + 0.1 px (measured 0.350 / 0.418 / 0.443 / 0.400 px)
    published = tomllib.loads((data_dir / "caliscope-charuco-4cam" / "camera_array.toml").read_text())[
        "cameras"
    ]
    for cid, cam in summary["cameras"].items():
        assert cam["quality"]["rms_px"] <= published[cid]["error"] + 0.1, (cid, cam["quality"])
        assert "clock_offset_ms" in cam["quality"] and "frame_jitter_ms_rms" in cam["quality"]
    assert 15.0 < summary["cameras"]["2"]["quality"]["clock_offset_ms"] < 50.0
    assert [w.split(":")[0] for w in summary["warnings"]] == ["1"] and "1 sync set(s) late" in summary[
        "warnings"
    ][0]
    assert summary["board_distance_mm"]["rmse_mm"] < 1.0
    assert "## Frame times" in (tmp_path / "report" / "report.md").read_text()
    assert summary["ground_truth"] is None  # real data: no truth
    for name in ("report.md", "coverage.png", "covisibility.png", "residuals.png"):
        assert (tmp_path / "report" / name).stat().st_size > 500, name
    assert "| 3 |" in (tmp_path / "report" / "report.md").read_text()
    cal = load_calibration(out)
    assert cal.provenance["input"] == str(videos)
    r = _rig("calibrate", "report", str(out), "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["cameras"]["2"]["quality"]["n_views"] > 10
    r = _rig("calibrate", "report", str(out))
    assert (
        r.returncode == 0 and "RMS" in r.stdout and "clock" in r.stdout
    )  # (rich wraps headings at 80 columns)
    for fmt, name in (("opencv", "cv.yaml"), ("nerfstudio", "transforms.json"), ("colmap", "colmap")):
        r = _rig("calibrate", "export", str(out), "--format", fmt, "--out", str(tmp_path / name))
        assert r.returncode == 0, r.stderr
        assert (tmp_path / name).exists()
    r = _rig("calibrate", "export", str(out), "--format", "kalibr")  # k3 was estimated: refused, with the fix
    assert r.returncode == 2 and "--fix-k3" in r.stderr and "Traceback" not in r.stderr
    r = _rig("calibrate", "export", str(out), "--format", "ply")
    assert r.returncode == 2 and "unknown export format 'ply'" in r.stderr


def test_time_flags_need_frame_times(tmp_path: Path) -> None:
    data_dir = real_data_dir()
    assert data_dir is not None
    videos = data_dir / "caliscope-charuco-4cam" / "calibration" / "extrinsic"
    r = _rig("calibrate", "solve", str(videos), "--target", str(TARGETS / "caliscope-charuco.yaml"),
             "--frame-jitter-ms", "5", "--every", "10")  # fmt: skip
    assert r.returncode == 2 and "needs their clock offsets (--time-offsets)" in r.stderr, r.stderr
    table = tmp_path / "timestamps.csv"  # the same table without its frame_time column
    rows = (videos / "timestamps.csv").read_text().splitlines()
    table.write_text("\n".join(",".join(line.split(",")[:3]) for line in rows) + "\n")
    r = _rig("calibrate", "solve", str(videos), "--target", str(TARGETS / "caliscope-charuco.yaml"),
             "--sync-table", str(table), "--time-offsets", "--every", "10")  # fmt: skip
    assert r.returncode == 2 and "add the column (seconds), or drop --time-offsets" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_bad_inputs_are_one_line_errors(tmp_path: Path) -> None:
    r = _rig("calibrate", "solve", str(tmp_path / "missing"), "--target", str(TARGETS / "aprilgrid-6x6.yaml"))
    assert r.returncode == 2 and "does not exist" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "empty").mkdir()
    r = _rig("calibrate", "solve", str(tmp_path / "empty"), "--target", str(TARGETS / "aprilgrid-6x6.yaml"))
    assert r.returncode == 2 and "no camera subfolders" in r.stderr
    r = _rig(
        "calibrate", "solve", str(tmp_path), "--target", str(TARGETS / "aprilgrid-6x6.yaml"), "--model", "kb"
    )
    assert r.returncode == 2 and "unknown camera model" in r.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"format_version": 7, "cameras": {}}))
    r = _rig("calibrate", "report", str(bad))
    assert r.returncode == 2 and "upgrade rigcap" in r.stderr


def _sim_take(tmp_path: Path, rig: str, frames: int, rate_hz: float) -> Path:
    data = yaml.safe_load((REPO / "configs" / "rigs" / rig).read_text())
    data["trigger_box"]["rate_hz"] = rate_hz  # fewer frames over the same 90 s board trajectory
    config = tmp_path / "rig.yaml"
    config.write_text(yaml.safe_dump(data))
    r = _rig("sim", "take", "--config", str(config), "--scenario", "calibration", "--frames", str(frames),
             "--out", str(tmp_path / "takes"), "--take", "calib", timeout=1800)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    return tmp_path / "takes" / "calib"


@pytest.mark.slow
@pytest.mark.parametrize(
    ("rig", "frames", "rate_hz"), [("sim-4cam.yaml", 180, 2.0), ("sim-8cam.yaml", 135, 1.5)]
)
def test_simulated_take_meets_the_accuracy_claims_against_ground_truth(
    tmp_path: Path, rig: str, frames: int, rate_hz: float
) -> None:
    """The whole pipeline: rendered frames, detection, solve; errors against the simulator's gt/ in --json.

    The board's path lasts 90 s: 4 cameras need ~180 sync sets of it for the 1 mm median (135 gave 1.05 mm),
    8 cameras share more views and reach 0.26 mm with 135."""
    take = _sim_take(tmp_path, rig, frames, rate_hz)
    out = tmp_path / "calib.yaml"
    r = _rig("calibrate", "solve", str(take), "--target", "aprilgrid-6x6", "--out", str(out), "--report",
             str(tmp_path / "report"), "--json", timeout=1800)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout)
    gt = summary["ground_truth"]
    assert gt["median_rotation_error_deg"] <= 0.05, gt
    assert gt["median_translation_error_mm"] <= 1.0, gt
    assert set(gt["cameras"]) == set(summary["cameras"])
    # the simulator's depth is unbiased: the depth check must say so
    for cid, cam in summary["cameras"].items():
        d = cam["depth_check"]
        assert abs(d["error_at_1m_mm"]) < 3.0 and abs(d["error_at_2m_mm"]) < 5.0, (cid, d)
        assert np.hypot(*d["alignment_px"]) < 1.0, (cid, d)
    report = (tmp_path / "report" / "report.md").read_text()
    assert "rot err deg" in report and "## Depth check" in report
    assert load_calibration(out).ground_truth is not None


@pytest.mark.slow  # ~12 s: renders a take; the default run's budget is spent on the solver's accuracy
def test_a_take_too_short_to_calibrate_says_which_cameras_need_views(tmp_path: Path) -> None:
    """The take path (capture.reader.Take -> observations, depth, gt) on a tiny two-camera take."""
    from tests.conftest import two_camera_config

    r = _rig("sim", "take", "--config", str(two_camera_config(tmp_path)), "--scenario", "calibration",
             "--frames", "2", "--out", str(tmp_path / "takes"), "--take", "short")  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    r = _rig("calibrate", "solve", str(tmp_path / "takes" / "short"), "--target", "aprilgrid-6x6", "--out",
             str(tmp_path / "calib.yaml"))  # fmt: skip
    assert r.returncode == 2 and "Traceback" not in r.stderr
    message = " ".join(r.stderr.split())  # rich wraps the line at the terminal width
    assert "fewer than 3 views by cam0 (0 views), cam1 (2 views): move the board" in message
    assert not (tmp_path / "calib.yaml").exists()
