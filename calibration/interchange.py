"""Calibrated cameras to other tools: COLMAP sparse models and nerfstudio ``transforms.json``.

The input is a list of :class:`CameraView`: one image seen by a calibrated camera
(:class:`calibration.camera.PinholeRadtan` + ``T_world_cam``, OpenCV axes, metres). Views that share a
``camera_id`` are the same physical camera at different instants and share one COLMAP camera.

Conventions (each one a classic trap, so spelled out):

- Pixel origin. OpenCV (and this project) puts the centre of the top-left pixel at (0, 0); COLMAP and
  nerfstudio put it at (0.5, 0.5). Writers add 0.5 to ``cx, cy``; :func:`read_colmap` subtracts it.
- COLMAP model: ``OPENCV`` (fx, fy, cx, cy, k1, k2, p1, p2) when k3 == 0, else ``FULL_OPENCV``
  (fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6) with k4..k6 = 0. Poses are stored world -> camera
  (``cam_from_world``, quaternion + translation), the inverse of ``T_world_cam``.
- nerfstudio: ``transform_matrix`` is camera -> world in the OpenGL camera convention (x right, y up,
  z backwards), i.e. ``T_world_cam @ diag(1, -1, -1, 1)``; intrinsics are written per frame
  (``fl_x, fl_y, cx, cy, w, h, k1, k2, k3, p1, p2``, ``camera_model: OPENCV``); depth images are
  referenced by ``depth_file_path`` (16-bit PNG in millimetres: nerfstudio's default
  ``depth_unit_scale_factor`` of 1e-3 reads them as metres).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pycolmap

from calibration.camera import PinholeRadtan
from calibration.errors import CalibrationError
from calibration.transforms import invert_T

F64 = npt.NDArray[np.float64]

#: OpenCV camera axes (x right, y down, z forward) -> OpenGL camera axes (x right, y up, z backwards).
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True, slots=True)
class CameraView:
    """One image of a calibrated camera, ready for export.

    ``name`` is the image path relative to the export's image folder (e.g. ``"cam0/000007.jpg"``);
    ``depth_name`` the matching depth image (nerfstudio only); ``camera_id`` groups views of one camera.
    """

    name: str
    camera: PinholeRadtan
    T_world_cam: F64  # (4, 4) camera -> world, OpenCV axes, metres
    camera_id: str
    depth_name: str | None = None


def _check_views(views: Sequence[CameraView]) -> None:
    if not views:
        raise CalibrationError("no camera views to export: pass at least one CameraView")
    names = [v.name for v in views]
    if len(set(names)) != len(names):
        raise CalibrationError(f"image names must be unique, got duplicates in {names}: rename them")
    by_cam: dict[str, PinholeRadtan] = {}
    for v in views:
        T = np.asarray(v.T_world_cam, dtype=np.float64)
        if T.shape != (4, 4) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
            raise CalibrationError(
                f"view {v.name}: T_world_cam must be a 4x4 rigid transform (orthonormal rotation), got {T.tolist()}"
            )
        seen = by_cam.setdefault(v.camera_id, v.camera)
        if seen != v.camera:
            raise CalibrationError(
                f"camera {v.camera_id!r} has two different models among the views: "
                "give views of different cameras different camera_id"
            )


def colmap_camera_params(camera: PinholeRadtan) -> tuple[str, list[float]]:
    """COLMAP model name and parameters for a radtan camera (pixel centres moved to COLMAP's +0.5)."""
    k1, k2, p1, p2, k3 = camera.dist
    base = [camera.fx, camera.fy, camera.cx + 0.5, camera.cy + 0.5, k1, k2, p1, p2]
    if k3 == 0.0:
        return "OPENCV", base
    return "FULL_OPENCV", [*base, k3, 0.0, 0.0, 0.0]


def write_colmap(views: Sequence[CameraView], out_dir: Path | str, *, text: bool = False) -> Path:
    """Writes a COLMAP sparse model (``cameras``, ``images``, empty ``points3D``, plus pycolmap's ``rigs``
    and ``frames``) as binary files into ``out_dir`` (and as text too with ``text=True``); returns ``out_dir``.

    Camera ids are numbered 1.. in order of first appearance, image ids 1.. in the order given.
    """
    _check_views(views)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rec = pycolmap.Reconstruction()
    cam_ids: dict[str, int] = {}
    for image_id, v in enumerate(views, start=1):
        if v.camera_id not in cam_ids:
            cam_ids[v.camera_id] = len(cam_ids) + 1
            model, params = colmap_camera_params(v.camera)
            rec.add_camera_with_trivial_rig(
                pycolmap.Camera(
                    model=model,
                    width=v.camera.width,
                    height=v.camera.height,
                    params=params,
                    camera_id=cam_ids[v.camera_id],
                )
            )
        T_cam_world = invert_T(v.T_world_cam)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(T_cam_world[:3, :3]), T_cam_world[:3, 3])
        image = pycolmap.Image(name=v.name, camera_id=cam_ids[v.camera_id], image_id=image_id)
        rec.add_image_with_trivial_frame(image, pose)
    rec.write_binary(str(out))
    if text:
        rec.write_text(str(out))
    return out


def read_colmap(model_dir: Path | str) -> list[CameraView]:
    """Reads a COLMAP model (binary or text) written by any tool, for ``OPENCV``, ``FULL_OPENCV`` (with
    k4..k6 = 0), ``PINHOLE``, ``SIMPLE_PINHOLE``, ``SIMPLE_RADIAL`` and ``RADIAL`` cameras; back to OpenCV's
    pixel convention. Views come sorted by image id; ``camera_id`` is COLMAP's camera id as a string."""
    path = Path(model_dir)
    if not (path / "cameras.bin").exists() and not (path / "cameras.txt").exists():
        raise CalibrationError(
            f"{path} holds no COLMAP model (cameras.bin or cameras.txt): pass the sparse folder"
        )
    rec = pycolmap.Reconstruction(str(path))
    cams: dict[int, PinholeRadtan] = {cid: _radtan_from_colmap(c) for cid, c in rec.cameras.items()}
    views = []
    for iid in sorted(rec.images):
        im = rec.images[iid]
        if not im.has_pose:
            continue
        T_cam_world = np.eye(4)
        T_cam_world[:3, :] = im.cam_from_world().matrix()
        views.append(CameraView(im.name, cams[im.camera_id], invert_T(T_cam_world), str(im.camera_id)))
    return views


def _radtan_from_colmap(c: Any) -> PinholeRadtan:
    name = c.model.name
    p = [float(x) for x in c.params]
    if name == "SIMPLE_PINHOLE":
        f, cx, cy, dist = p[0], p[1], p[2], (0.0, 0.0, 0.0, 0.0, 0.0)
        fx = fy = f
    elif name == "PINHOLE":
        fx, fy, cx, cy, dist = p[0], p[1], p[2], p[3], (0.0, 0.0, 0.0, 0.0, 0.0)
    elif name in ("SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        dist = (p[3], p[4] if name == "RADIAL" else 0.0, 0.0, 0.0, 0.0)
    elif name == "OPENCV":
        fx, fy, cx, cy = p[:4]
        dist = (p[4], p[5], p[6], p[7], 0.0)
    elif name == "FULL_OPENCV" and not any(p[9:12]):
        fx, fy, cx, cy = p[:4]
        dist = (p[4], p[5], p[6], p[7], p[8])
    else:
        raise CalibrationError(
            f"COLMAP camera {c.camera_id} uses model {name} {p}, which is not pinhole + radtan: "
            "re-run COLMAP with the OPENCV camera model"
        )
    return PinholeRadtan(int(c.width), int(c.height), fx, fy, cx - 0.5, cy - 0.5, dist)


def nerfstudio_frame_intrinsics(camera: PinholeRadtan) -> dict[str, Any]:
    """nerfstudio's per-frame intrinsics keys for an ``OPENCV`` camera (pixel centres at +0.5)."""
    k1, k2, p1, p2, k3 = camera.dist
    return {
        "fl_x": camera.fx,
        "fl_y": camera.fy,
        "cx": camera.cx + 0.5,
        "cy": camera.cy + 0.5,
        "w": camera.width,
        "h": camera.height,
        "k1": k1,
        "k2": k2,
        "k3": k3,
        "k4": 0.0,
        "p1": p1,
        "p2": p2,
    }


def nerfstudio_transforms(views: Sequence[CameraView]) -> dict[str, Any]:
    """A nerfstudio ``transforms.json`` body (JSON-ready dict) for the views, in the order given.

    Each frame carries its own intrinsics, ``file_path`` (the view's name), ``transform_matrix``
    (camera -> world, OpenGL axes) and, where the view has one, ``depth_file_path``.
    """
    _check_views(views)
    frames = []
    for v in views:
        T_gl = np.asarray(v.T_world_cam, dtype=np.float64) @ CV_TO_GL
        frame: dict[str, Any] = {
            "file_path": v.name,
            "transform_matrix": T_gl.tolist(),
            "camera_id": v.camera_id,
            **nerfstudio_frame_intrinsics(v.camera),
        }
        if v.depth_name is not None:
            frame["depth_file_path"] = v.depth_name
        frames.append(frame)
    return {"camera_model": "OPENCV", "frames": frames}
