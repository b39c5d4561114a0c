"""A calibration file to other tools: OpenCV YAML, Kalibr camchain, COLMAP, nerfstudio ``transforms.json``.

- OpenCV (``cv2.FileStorage``): per camera ``<cam>_camera_matrix``, ``<cam>_distortion_coefficients``,
  ``<cam>_image_size``, ``<cam>_R`` / ``<cam>_T`` (world -> camera, ``x_cam = R X + T``, as
  ``cv2.stereoCalibrate`` reports) and ``<cam>_T_world_cam``; ``cameras`` lists the ids.
- Kalibr camchain: ``cam0, cam1, ...`` in file order with ``camera_model: pinhole``, ``intrinsics
  [fu, fv, pu, pv]``, ``distortion_model`` radtan (k1 k2 r1 r2: k3 must be 0, solve with ``fix_k3``) or
  equidistant, ``resolution``, ``rostopic`` and, from the second camera on, ``T_cn_cnm1`` (previous camera's
  points into this camera), plus ``cam_overlaps``.
- COLMAP and nerfstudio through ``calibration.interchange`` (pinhole-radtan cameras only; one image per camera
  named ``<cam>.png``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import yaml

from calibration.calibfile import CalibrationFile
from calibration.camera import PinholeRadtan
from calibration.errors import CalibrationError
from calibration.transforms import invert_T

ExportFormat = Literal["opencv", "kalibr", "colmap", "nerfstudio"]
FORMATS: tuple[str, ...] = ("opencv", "kalibr", "colmap", "nerfstudio")


def export_opencv(cal: CalibrationFile, path: Path) -> Path:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if not fs.isOpened():
        raise CalibrationError(f"cannot write {path}: check the folder exists and is writable")
    try:
        fs.write("format", "rigcap calibration, OpenCV conventions")
        fs.write("cameras", ",".join(cal.cameras))
        for cid, cam in cal.cameras.items():
            key = _fs_key(cid)
            T_wc = cam.T_world_cam_array()
            T_cw = invert_T(T_wc)
            fs.write(f"{key}_model", cam.model)
            fs.write(f"{key}_image_size", np.array([cam.width, cam.height], dtype=np.int32))
            fs.write(f"{key}_camera_matrix", np.asarray(cam.K, dtype=np.float64))
            fs.write(f"{key}_distortion_coefficients", np.asarray(cam.dist, dtype=np.float64).reshape(1, -1))
            fs.write(f"{key}_R", T_cw[:3, :3])
            fs.write(f"{key}_T", T_cw[:3, 3:4])
            fs.write(f"{key}_T_world_cam", T_wc)
    finally:
        fs.release()
    return path


def _fs_key(cid: str) -> str:
    key = "".join(ch if ch.isalnum() or ch == "_" else "_" for ch in cid)
    return key if key[:1].isalpha() else f"cam_{key}"


def kalibr_camchain(cal: CalibrationFile) -> dict[str, Any]:
    out: dict[str, Any] = {}
    ids = list(cal.cameras)
    for n, cid in enumerate(ids):
        cam = cal.cameras[cid]
        if cam.model == "fisheye":
            dmodel, coeffs = "equidistant", list(cam.dist)
        elif cam.model == "pinhole-radtan":
            if abs(cam.dist[4]) > 1e-12:
                raise CalibrationError(
                    f"{cid} has k3 = {cam.dist[4]:.3g}, which Kalibr's radtan (k1 k2 r1 r2) cannot hold: "
                    "solve again with k3 fixed (rig calibrate solve --fix-k3) to export to Kalibr"
                )
            dmodel, coeffs = "radtan", list(cam.dist[:4])
        else:
            raise CalibrationError(
                f"{cid} uses {cam.model}, which Kalibr has no model for: solve with --model pinhole-radtan --fix-k3"
            )
        K = np.asarray(cam.K)
        entry: dict[str, Any] = {
            "camera_model": "pinhole",
            "intrinsics": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])],
            "distortion_model": dmodel,
            "distortion_coeffs": [float(c) for c in coeffs],
            "resolution": [cam.width, cam.height],
            "rostopic": f"/{cid}/image_raw",
            "cam_overlaps": [k for k in range(len(ids)) if k != n],
        }
        if n > 0:
            prev = cal.cameras[ids[n - 1]]
            T = invert_T(cam.T_world_cam_array()) @ prev.T_world_cam_array()
            entry["T_cn_cnm1"] = T.tolist()
        out[f"cam{n}"] = entry
    return out


def export_kalibr(cal: CalibrationFile, path: Path) -> Path:
    path.write_text(
        yaml.safe_dump(kalibr_camchain(cal), sort_keys=False, default_flow_style=None), encoding="utf-8"
    )
    return path


def _views(cal: CalibrationFile) -> list[Any]:
    from calibration.interchange import CameraView

    views = []
    for cid, cam in cal.cameras.items():
        if cam.model != "pinhole-radtan":
            raise CalibrationError(
                f"{cid} uses {cam.model}: COLMAP / nerfstudio export here takes pinhole-radtan cameras only; "
                "solve with --model pinhole-radtan"
            )
        K = np.asarray(cam.K)
        pin = PinholeRadtan(cam.width, cam.height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                            tuple(float(d) for d in cam.dist))  # type: ignore[arg-type]  # fmt: skip
        views.append(
            CameraView(name=f"{cid}.png", camera=pin, T_world_cam=cam.T_world_cam_array(), camera_id=cid)
        )
    return views


def export(cal: CalibrationFile, fmt: str, out: Path) -> Path:
    """Writes ``cal`` in ``fmt`` to ``out`` (a file; a folder for COLMAP); returns what was written."""
    if fmt not in FORMATS:
        raise CalibrationError(f"unknown export format {fmt!r}: use one of {', '.join(FORMATS)}")
    out = Path(out)
    if fmt != "colmap":
        out.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "opencv":
        return export_opencv(cal, out)
    if fmt == "kalibr":
        return export_kalibr(cal, out)
    from calibration import interchange

    if fmt == "colmap":
        return interchange.write_colmap(_views(cal), out)
    out.write_text(json.dumps(interchange.nerfstudio_transforms(_views(cal)), indent=2), encoding="utf-8")
    return out


def default_name(fmt: str) -> str:
    return {"opencv": "calibration_opencv.yaml", "kalibr": "camchain.yaml", "colmap": "colmap",
            "nerfstudio": "transforms.json"}[fmt]  # fmt: skip
