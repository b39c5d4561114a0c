"""`rig takes import|export` through the real console command."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from calibration.transforms import look_at_T_world_cam
from rig.cli_io import parse_frames
from rig.errors import RigError
from tests.conftest import real_data_dir

RIG = str(Path(sys.executable).parent / "rig")
W, H = 160, 120
K = [[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]]


def rig(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "COLUMNS": "1000"}  # rich wraps error lines at the terminal width
    return subprocess.run([RIG, *args], capture_output=True, text=True, timeout=300, env=env)


def _folder(root: Path) -> Path:
    """Two posed cameras, three frames each, in rigcap's folder layout."""
    for n, cid in enumerate(("left", "right")):
        d = root / cid
        (d / "colour").mkdir(parents=True)
        (d / "depth").mkdir()
        for i in range(3):
            cv2.imwrite(str(d / "colour" / f"{i:06d}.jpg"), np.full((H, W, 3), 30 * i + n, np.uint8))
            cv2.imwrite(str(d / "depth" / f"{i:06d}.png"), np.full((H, W), 1500 + i, np.uint16))
        T = look_at_T_world_cam((1.5 * (2 * n - 1), -2.0, 1.2), (0.0, 0.0, 1.0))
        stream = {"width": W, "height": H, "K": K, "dist": [0.01, 0.0, 0.0, 0.0, 0.0]}
        (d / "intrinsics.json").write_text(
            json.dumps({"colour": stream, "depth": stream, "T_world_cam": T.tolist()})
        )
    return root


def test_import_and_export_a_folder(tmp_path: Path) -> None:
    src = _folder(tmp_path / "src")
    r = rig("takes", "import", str(src), "--out", str(tmp_path / "takes"), "--take", "posed", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["frames"] == {"left": 3, "right": 3}
    take = tmp_path / "takes" / "posed"
    assert rig("takes", "verify", str(take)).returncode == 0
    r = rig("takes", "import", str(src), "--out", str(tmp_path / "takes"), "--take", "posed")
    assert r.returncode == 2 and "already exists" in r.stderr  # never overwrites a take
    r = rig(
        "takes",
        "export",
        str(take),
        "--format",
        "colmap",
        "--sync-set",
        "2",
        "--out",
        str(tmp_path / "c"),
        "--json",
    )
    assert r.returncode == 0, r.stderr
    rec = pycolmap.Reconstruction(json.loads(r.stdout)["sparse"])
    assert sorted(im.name for im in rec.images.values()) == ["left/000002.jpg", "right/000002.jpg"]
    r = rig(
        "takes",
        "export",
        str(take),
        "--format",
        "nerfstudio",
        "--frames",
        "1:3",
        "--out",
        str(tmp_path / "n"),
        "--json",
    )
    assert r.returncode == 0, r.stderr
    body = json.loads((tmp_path / "n" / "transforms.json").read_text())
    assert len(body["frames"]) == 4 and all("depth_file_path" in f for f in body["frames"])
    r = rig(
        "takes",
        "export",
        str(take),
        "--format",
        "ply",
        "--frames",
        "0:1",
        "--out",
        str(tmp_path / "p"),
        "--json",
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["points"] == 2 * W * H
    r = rig("takes", "export", str(take), "--format", "images", "--out", str(tmp_path / "i"), "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["frames"] == {"left": 3, "right": 3}
    assert (tmp_path / "i" / "left" / "colour" / "000001.jpg").read_bytes() == (
        src / "left" / "colour" / "000001.jpg"
    ).read_bytes()


def test_import_azure_kinect_mkv(tmp_path: Path) -> None:
    base = real_data_dir()
    assert base is not None, "the real data folder is missing: set RIGCAP_REAL_DATA"
    mkv = base / "azure-kinect-mkv" / "recording.mkv"
    r = rig("takes", "import", str(mkv), "--format", "azure-mkv", "--out", str(tmp_path), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["take"].endswith("recording") and out["frames"] == {"k4a": 1}
    take = tmp_path / "recording"
    r = rig("takes", "export", str(take), "--format", "ply", "--out", str(tmp_path / "ply"))
    assert r.returncode == 2 and "no calibration" in r.stderr and "--camera-frame" in r.stderr
    assert "Traceback" not in r.stderr
    r = rig(
        "takes",
        "export",
        str(take),
        "--format",
        "ply",
        "--camera-frame",
        "--out",
        str(tmp_path / "ply"),
        "--json",
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["points"] > 100_000


def test_user_errors_are_one_line_and_exit_2(tmp_path: Path) -> None:
    src = _folder(tmp_path / "src")
    (src / "left" / "intrinsics.json").unlink()
    r = rig("takes", "import", str(src), "--out", str(tmp_path / "takes"), "--take", "x")
    assert r.returncode == 2 and "intrinsics.json is missing" in r.stderr and "Traceback" not in r.stderr
    r = rig("takes", "import", str(tmp_path / "nowhere"), "--format", "tum", "--out", str(tmp_path / "takes"))
    assert r.returncode == 2 and "not a folder" in r.stderr
    r = rig("takes", "export", str(tmp_path / "nowhere"), "--format", "ply", "--frames", "3:1")
    assert r.returncode == 2 and "end must be after the start" in r.stderr


def test_parse_frames() -> None:
    assert parse_frames("2:5") == (2, 5)
    assert parse_frames(":4") == (0, 4)
    assert parse_frames("7:")[0] == 7  # type: ignore[index]
    assert parse_frames(None) is None
    for bad in ("5", "a:b", ":", "4:4"):
        with pytest.raises(RigError):
            parse_frames(bad)
