"""`rig sim take`: a simulated take through capture's writer, read back by mcap's own reader, verified."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from mcap.reader import make_reader

from capture.reader import Take
from capture.verify import verify
from tests.conftest import two_camera_config

REPO = Path(__file__).resolve().parents[3]
RIG = str(Path(sys.executable).parent / "rig")


def test_calibration_take_is_complete_with_ground_truth(tmp_path: Path) -> None:
    config = two_camera_config(tmp_path)
    r = subprocess.run(
        [RIG, "sim", "take", "--config", str(config), "--scenario", "calibration", "--frames", "3",
         "--out", str(tmp_path / "takes"), "--take", "calib", "--json"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    take_dir = tmp_path / "takes" / "calib"
    for cam in ("cam0", "cam1"):
        with (take_dir / f"{cam}.mcap").open("rb") as fh:
            reader = make_reader(fh)
            schemas = {s.name for s in reader.get_summary().schemas.values()}
            counts = reader.get_summary().statistics.channel_message_counts
        assert {"foxglove.CompressedImage", "foxglove.RawImage", "foxglove.CameraCalibration"} <= schemas
        assert sum(counts.values()) >= 3 * 3
    report = verify(take_dir)
    assert report.ok, report.problems
    take = Take.open(take_dir)
    sets = list(take.sync_sets())
    assert len(sets) == 3 and all(set(s) == {"cam0", "cam1"} for s in sets)
    truth = json.loads((take_dir / "gt" / "frame_0000.json").read_text())
    assert truth["targets"]["calibration-board"]["corners_world_m"]
    assert not (take_dir / "gt" / "subject_0000.ply").exists()  # no people in a calibration take
    r = subprocess.run([RIG, "takes", "verify", str(take_dir)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    r = subprocess.run([RIG, "takes", "list", str(tmp_path / "takes"), "--json"], capture_output=True, text=True,
                       timeout=120)  # fmt: skip
    assert json.loads(r.stdout)[0]["status"] == "complete"


def test_bad_take_name_is_refused_clearly(tmp_path: Path) -> None:
    r = subprocess.run(
        [RIG, "sim", "take", "--config", str(two_camera_config(tmp_path)), "--frames", "1", "--out", str(tmp_path),
         "--take", "../escape"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert not (tmp_path.parent / "escape").exists()
