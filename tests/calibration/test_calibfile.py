"""The calibration file (versioned YAML) and the exports: OpenCV, Kalibr camchain, COLMAP, nerfstudio."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from calibration.calibfile import (
    CalibrationFile,
    CalibrationFileError,
    from_result,
    load_calibration,
    save_calibration,
)
from calibration.errors import CalibrationError
from calibration.exports import export, kalibr_camchain
from calibration.solve import CalibrationResult, SolveOptions, solve
from calibration.synthetic import board_trajectory, ring_rig, synthesize
from calibration.target_io import load_target
from calibration.transforms import invert_T
from tests.conftest import REPO


@cache
def _result(fix_k3: bool = True) -> CalibrationResult:
    target = load_target(REPO / "configs" / "targets" / "aprilgrid-6x6.yaml")
    intr, poses = ring_rig(3)
    s = synthesize(target, intr, poses, board_trajectory(target, poses, 60, seed=2), noise_px=0.3, seed=3)
    return solve(s.observations, target, SolveOptions(fix_k3=fix_k3))


def _cal() -> CalibrationFile:
    return from_result(_result(), provenance={"input": "synthetic"}, ground_truth={"cameras": {}})


def test_round_trip_keeps_every_number(tmp_path: Path) -> None:
    cal = _cal()
    path = save_calibration(cal, tmp_path / "calib.yaml")
    back = load_calibration(path)
    assert back == cal
    data = yaml.safe_load(path.read_text())
    assert data["format_version"] == 1
    cam = data["cameras"]["cam1"]
    assert {"model", "K", "dist", "dist_names", "T_world_cam", "quality"} <= set(cam)
    assert cam["quality"]["rms_px"] > 0 and cam["quality"]["n_points"] > 0
    np.testing.assert_allclose(back.cameras["cam1"].T_world_cam_array(), _result().T_world_cam["cam1"])
    assert back.provenance["input"] == "synthetic" and "pyceres" in back.provenance["software"]


def test_wrong_version_and_typos_are_clear(tmp_path: Path) -> None:
    path = save_calibration(_cal(), tmp_path / "calib.yaml")
    data = yaml.safe_load(path.read_text())
    newer = dict(data, format_version=2)
    (tmp_path / "v2.yaml").write_text(yaml.safe_dump(newer))
    with pytest.raises(CalibrationFileError, match=r"newer than this rigcap reads.*upgrade rigcap"):
        load_calibration(tmp_path / "v2.yaml")
    typo = dict(data)
    typo["cameras"] = dict(data["cameras"])
    cam = dict(typo["cameras"]["cam0"])
    cam["T_wrld_cam"] = cam.pop("T_world_cam")
    typo["cameras"]["cam0"] = cam
    (tmp_path / "typo.yaml").write_text(yaml.safe_dump(typo))
    with pytest.raises(CalibrationFileError, match=r"cameras\.cam0\.T_wrld_cam.*did you mean 'T_world_cam'"):
        load_calibration(tmp_path / "typo.yaml")
    with pytest.raises(CalibrationFileError, match="cannot read"):
        load_calibration(tmp_path / "missing.yaml")


def test_opencv_export_reads_back_with_filestorage(tmp_path: Path) -> None:
    cal = _cal()
    path = export(cal, "opencv", tmp_path / "cv.yaml")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        assert fs.getNode("cameras").string() == "cam0,cam1,cam2"
        K = fs.getNode("cam1_camera_matrix").mat()
        R, T = fs.getNode("cam1_R").mat(), fs.getNode("cam1_T").mat()
    finally:
        fs.release()
    np.testing.assert_allclose(K, cal.cameras["cam1"].K)
    T_cam_world = invert_T(cal.cameras["cam1"].T_world_cam_array())
    np.testing.assert_allclose(R, T_cam_world[:3, :3], atol=1e-12)
    np.testing.assert_allclose(T.ravel(), T_cam_world[:3, 3], atol=1e-12)


def test_kalibr_camchain_chains_back_to_the_poses(tmp_path: Path) -> None:
    cal = _cal()
    chain = yaml.safe_load(export(cal, "kalibr", tmp_path / "camchain.yaml").read_text())
    assert list(chain) == ["cam0", "cam1", "cam2"]
    assert chain["cam0"]["distortion_model"] == "radtan" and len(chain["cam0"]["distortion_coeffs"]) == 4
    assert "T_cn_cnm1" not in chain["cam0"]
    # composing the chain recovers T_cam2_cam0
    T = np.asarray(chain["cam2"]["T_cn_cnm1"]) @ np.asarray(chain["cam1"]["T_cn_cnm1"])
    expected = invert_T(cal.cameras["cam2"].T_world_cam_array()) @ cal.cameras["cam0"].T_world_cam_array()
    np.testing.assert_allclose(T, expected, atol=1e-9)
    with_k3 = from_result(_result(fix_k3=False))
    with pytest.raises(CalibrationError, match="--fix-k3"):
        kalibr_camchain(with_k3)


def test_colmap_and_nerfstudio_exports(tmp_path: Path) -> None:
    from calibration.interchange import read_colmap

    cal = _cal()
    out = export(cal, "colmap", tmp_path / "colmap")
    views = read_colmap(out)
    assert [v.camera_id for v in views] == ["1", "2", "3"]
    for v, cam in zip(views, cal.cameras.values(), strict=True):
        np.testing.assert_allclose(v.T_world_cam, cam.T_world_cam_array(), atol=1e-9)
        assert v.camera.fx == pytest.approx(cam.K[0][0])
    ns = json.loads(export(cal, "nerfstudio", tmp_path / "transforms.json").read_text())
    assert len(ns["frames"]) == 3 and ns["frames"][0]["file_path"] == "cam0.png"
    with pytest.raises(CalibrationError, match="unknown export format 'ply'"):
        export(cal, "ply", tmp_path / "x")
