"""The cameras a reconstruction uses: per camera the depth and colour models and the pose ``T_world_cam``.

Three sources:

- ``take``: the take manifest's intrinsics and ``T_world_cam`` (a take recorded with a calibration loaded);
- ``gt``: ``gt/cameras.json`` of a simulated take (the perfect calibration);
- a calibration file (``calibration/calibfile.py``, versioned YAML): :func:`cameras_from_calibration_file`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from calibration.camera import PinholeRadtan
from calibration.errors import CalibrationError
from capture.manifest import StreamIntrinsics
from capture.reader import Take
from reconstruct.errors import CameraSetupError

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class FusionCamera:
    """One camera as fusion sees it. ``depth`` is aligned to colour (same lens, depth resolution)."""

    camera_id: str
    depth: PinholeRadtan
    colour: PinholeRadtan
    T_world_cam: F64  # (4, 4) maps camera points (metres, OpenCV axes) into the world frame


def _dist5(dist: list[float]) -> tuple[float, float, float, float, float]:
    d = [float(x) for x in dist] + [0.0] * (5 - len(dist))
    if len(d) != 5:
        raise CameraSetupError(f"expected at most 5 radtan coefficients (k1 k2 p1 p2 k3), got {len(dist)}")
    return (d[0], d[1], d[2], d[3], d[4])


def model_from_K(width: int, height: int, K: Any, dist: list[float]) -> PinholeRadtan:
    """A :class:`PinholeRadtan` from a 3x3 camera matrix and OpenCV plumb_bob coefficients."""
    k = np.asarray(K, dtype=np.float64).reshape(3, 3)
    try:
        return PinholeRadtan(width, height, k[0, 0], k[1, 1], k[0, 2], k[1, 2], _dist5(dist))
    except CalibrationError as e:
        raise CameraSetupError(str(e)) from e


def _from_stream(s: StreamIntrinsics) -> PinholeRadtan:
    return model_from_K(s.width, s.height, s.K, s.dist)


def _pose(value: Any, where: str) -> F64:
    T = np.asarray(value, dtype=np.float64)
    if T.shape != (4, 4) or not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise CameraSetupError(f"{where}: T_world_cam must be a 4x4 rigid transform, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5):
        raise CameraSetupError(f"{where}: the rotation of T_world_cam is not orthonormal")
    return T


def cameras_from_manifest(take: Take) -> list[FusionCamera]:
    """Cameras from the take manifest (intrinsics and ``T_world_cam`` recorded with the take)."""
    out = []
    for cam in take.cameras:
        if cam.depth is None:
            raise CameraSetupError(
                f"camera {cam.camera_id} of take {take.manifest.take_id} has no depth stream: "
                "TSDF fusion needs depth from every camera (drop it from the rig or use another method)"
            )
        if cam.T_world_cam is None:
            raise CameraSetupError(
                f"take {take.manifest.take_id} has no pose for camera {cam.camera_id}: record with a "
                "calibration loaded, or pass --calib FILE (a calibration file) or --calib gt (simulated takes)"
            )
        out.append(
            FusionCamera(
                cam.camera_id,
                _from_stream(cam.depth),
                _from_stream(cam.colour),
                _pose(cam.T_world_cam, f"{take.path}/take.json camera {cam.camera_id}"),
            )
        )
    return out


def _model_from_gt(d: dict[str, Any]) -> PinholeRadtan:
    return model_from_K(int(d["width"]), int(d["height"]), d["K"], list(d["dist_k1_k2_p1_p2_k3"]))


def cameras_from_gt(take: Take) -> list[FusionCamera]:
    """Cameras from ``gt/cameras.json`` of a simulated take: the perfect calibration."""
    gt = take.gt_path
    path = None if gt is None else gt / "cameras.json"
    if path is None or not path.is_file():
        raise CameraSetupError(
            f"take {take.manifest.take_id} has no gt/cameras.json (not a simulated take): "
            "use --calib take or --calib FILE"
        )
    data = json.loads(path.read_text())
    by_id = {c["id"]: c for c in data["cameras"]}
    out = []
    for cid in take.camera_ids:
        if cid not in by_id:
            raise CameraSetupError(f"{path} has no camera {cid!r}; it has {sorted(by_id)}")
        c = by_id[cid]
        out.append(
            FusionCamera(
                cid,
                _model_from_gt(c["depth"]),
                _model_from_gt(c["colour"]),
                _pose(c["T_world_cam"], str(path)),
            )
        )
    return out


def cameras_from_calibration_file(take: Take, path: Path) -> list[FusionCamera]:
    """Cameras from a calibration file (:mod:`calibration.calibfile`: per camera K, dist, size, ``T_world_cam``
    of the colour camera). Depth is aligned to colour, so its model is the colour lens scaled to the depth
    resolution recorded in the take."""
    from calibration.calibfile import load_calibration

    try:
        calib = load_calibration(path)
    except CalibrationError as e:
        raise CameraSetupError(f"{path}: {e}") from e
    out = []
    for stream in take.cameras:
        entry = calib.cameras.get(stream.camera_id)
        if entry is None:
            raise CameraSetupError(
                f"calibration {path} has no camera {stream.camera_id!r} (it has {sorted(calib.cameras)}): "
                "calibrate every camera of the take"
            )
        if entry.model != "pinhole-radtan":
            raise CameraSetupError(
                f"calibration {path}: camera {stream.camera_id} uses the {entry.model} model; fusion reads "
                "pinhole-radtan (k1 k2 p1 p2 k3) calibrations: solve with that model"
            )
        if stream.depth is None:
            raise CameraSetupError(
                f"camera {stream.camera_id} of take {take.manifest.take_id} has no depth stream"
            )
        colour = model_from_K(entry.width, entry.height, entry.K, list(entry.dist))
        depth = colour.scaled(stream.depth.width, stream.depth.height)
        out.append(
            FusionCamera(
                stream.camera_id, depth, colour, _pose(entry.T_world_cam, f"{path} camera {stream.camera_id}")
            )
        )
    return out


def load_cameras(take: Take, calib: str) -> list[FusionCamera]:
    """Cameras for ``take`` from ``calib``: ``take`` (the manifest), ``gt`` (simulated takes) or a file path."""
    if calib == "take":
        return cameras_from_manifest(take)
    if calib == "gt":
        return cameras_from_gt(take)
    path = Path(calib)
    if not path.is_file():
        raise CameraSetupError(
            f"calibration source {calib!r} is neither 'take', 'gt' nor an existing calibration file"
        )
    return cameras_from_calibration_file(take, path)
