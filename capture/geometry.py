"""Camera geometry of a take: the camera models and poses behind every exporter (and anything that needs
points from depth): :class:`TakeGeometry` (from the manifest, an importer's calibration, or the simulator's
ground truth), :func:`backproject` (depth -> coloured points) and :func:`depth_in_colour`."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from calibration.camera import PinholeRadtan
from calibration.errors import CalibrationError
from capture.errors import TakeFormatError
from capture.manifest import StreamIntrinsics
from capture.reader import Take

F64 = npt.NDArray[np.float64]

NO_CALIBRATION_HINT = (
    "calibrate the rig (rig calibrate solve) and record with that calibration, pass --calib gt for a "
    "simulated take (poses from its gt/cameras.json), export a PLY per camera in its own frame "
    "(--camera-frame), or export images only"
)


def radtan_from_stream(s: StreamIntrinsics) -> PinholeRadtan:
    """The camera model of one stream of the manifest."""
    K = np.asarray(s.K, dtype=np.float64)
    dist = [float(v) for v in s.dist] + [0.0] * (5 - len(s.dist))
    if len(dist) != 5:
        raise TakeFormatError(
            f"stream distortion has {len(s.dist)} coefficients; rigcap's model takes 5 (k1 k2 p1 p2 k3)"
        )
    try:
        return PinholeRadtan(
            s.width,
            s.height,
            float(K[0, 0]),
            float(K[1, 1]),
            float(K[0, 2]),
            float(K[1, 2]),
            tuple(dist),  # type: ignore[arg-type]
        )
    except CalibrationError as e:
        raise TakeFormatError(f"invalid intrinsics in the take: {e}") from e


def _as_T(value: Any, what: str) -> F64:
    T = np.asarray(value, dtype=np.float64)
    if T.shape != (4, 4):
        raise TakeFormatError(f"{what} must be a 4x4 matrix, got shape {T.shape}")
    return T


@dataclass(frozen=True, slots=True)
class CameraGeometry:
    """One camera's geometry: colour (and depth) models, colour pose, depth -> colour transform."""

    colour: PinholeRadtan
    depth: PinholeRadtan | None
    T_world_cam: F64 | None  # (4, 4) colour camera -> world; None when uncalibrated
    T_colour_depth: F64 = field(default_factory=lambda: np.eye(4))  # (4, 4) depth camera -> colour camera

    @property
    def depth_aligned(self) -> bool:
        """Depth is registered to colour (same optical centre and lens, any resolution)."""
        if self.depth is None or not np.allclose(self.T_colour_depth, np.eye(4)):
            return False
        same = self.colour.scaled(self.depth.width, self.depth.height)
        return bool(np.allclose(same.K, self.depth.K, atol=1e-6) and np.allclose(same.dist, self.depth.dist))


@dataclass(frozen=True, slots=True)
class TakeGeometry:
    """Geometry of every camera of a take, and per-frame poses for moving cameras (by the frame's record
    number in its camera's MCAP, :attr:`capture.records.Frame.record`)."""

    cameras: dict[str, CameraGeometry]
    trajectories: dict[str, dict[int, F64]] = field(default_factory=dict)
    source: str = "manifest"

    def T_world_cam(self, camera_id: str, record: int) -> F64 | None:
        traj = self.trajectories.get(camera_id)
        if traj is not None and record in traj:
            return traj[record]
        return self.cameras[camera_id].T_world_cam

    def require_poses(self, camera_ids: list[str]) -> None:
        missing = [
            c for c in camera_ids if self.cameras[c].T_world_cam is None and not self.trajectories.get(c)
        ]
        if missing:
            raise TakeFormatError(
                f"the take has no calibration for {', '.join(missing)} (no T_world_cam in the "
                f"{self.source}): {NO_CALIBRATION_HINT}"
            )

    @classmethod
    def from_take(cls, take: Take) -> TakeGeometry:
        """From the manifest: stream intrinsics, ``T_world_cam``; and from ``manifest.calibration`` (as the
        importers write it) ``cameras.<id>.T_colour_depth`` and ``trajectories.<id>`` per-frame poses."""
        calib = take.calibration or {}
        extra = calib.get("cameras", {}) if isinstance(calib.get("cameras"), dict) else {}
        cams: dict[str, CameraGeometry] = {}
        for c in take.cameras:
            e = extra.get(c.camera_id)
            e = e if isinstance(e, dict) else {}
            T_cd = _as_T(e["T_colour_depth"], "T_colour_depth") if "T_colour_depth" in e else np.eye(4)
            cams[c.camera_id] = CameraGeometry(
                colour=radtan_from_stream(c.colour),
                depth=None if c.depth is None else radtan_from_stream(c.depth),
                T_world_cam=None if c.T_world_cam is None else _as_T(c.T_world_cam, "T_world_cam"),
                T_colour_depth=T_cd,
            )
        trajectories: dict[str, dict[int, F64]] = {}
        for cid, traj in (calib.get("trajectories") or {}).items():
            try:
                trajectories[cid] = {
                    int(s): _as_T(T, f"trajectory pose of {cid}")
                    for s, T in zip(traj["record"], traj["T_world_cam"], strict=True)
                }
            except (KeyError, TypeError, ValueError) as e:
                raise TakeFormatError(
                    f"take {take.manifest.take_id}: calibration.trajectories.{cid} is not "
                    f'{{"record": [...], "T_world_cam": [4x4, ...]}} ({e})'
                ) from e
        return cls(cams, trajectories, "manifest")

    @classmethod
    def from_gt(cls, take: Take) -> TakeGeometry:
        """From a simulated take's ``gt/cameras.json`` (true intrinsics and poses; depth aligned to colour)."""
        gt = take.gt_path
        path = None if gt is None else gt / "cameras.json"
        if path is None or not path.exists():
            raise TakeFormatError(
                f"take {take.manifest.take_id} has no ground truth (gt/cameras.json): --calib gt works for "
                "simulated takes only; use the manifest's calibration instead"
            )
        try:
            body = json.loads(path.read_text())
            cams = {}
            for c in body["cameras"]:
                cams[str(c["id"])] = CameraGeometry(
                    colour=_radtan_from_dict(c["colour"]),
                    depth=_radtan_from_dict(c["depth"]) if c.get("depth") else None,
                    T_world_cam=_as_T(c["T_world_cam"], "T_world_cam"),
                )
        except (OSError, ValueError, KeyError, TypeError, CalibrationError) as e:
            raise TakeFormatError(
                f"{path} is not a readable ground-truth camera file ({e})", path=path
            ) from e
        missing = [c for c in take.camera_ids if c not in cams]
        if missing:
            raise TakeFormatError(f"{path} has no cameras {missing}: the take and its ground truth disagree")
        return cls(cams, {}, "ground truth")


def _radtan_from_dict(d: dict[str, Any]) -> PinholeRadtan:
    K = np.asarray(d["K"], dtype=np.float64)
    dist = tuple(float(v) for v in d.get("dist_k1_k2_p1_p2_k3", d.get("dist", [0.0] * 5)))
    return PinholeRadtan(
        int(d["width"]),
        int(d["height"]),
        float(K[0, 0]),
        float(K[1, 1]),
        float(K[0, 2]),
        float(K[1, 2]),
        dist,  # type: ignore[arg-type]
    )


def transform_points(T: F64, points: F64) -> F64:
    """``T`` applied to points (N, 3). ``einsum`` rather than ``points @ R.T``: OpenBLAS takes ~4x longer on
    such thin products (measured: 128 ms vs 31 ms for 256k points on 2 cores). Identity is a no-op."""
    if np.array_equal(T, np.eye(4)):
        return points
    return np.asarray(np.einsum("ij,nj->ni", T[:3, :3], points) + T[:3, 3], dtype=np.float64)


class RayCache:
    """Unit-z rays through every pixel of a depth camera, computed once per camera model."""

    def __init__(self) -> None:
        self._rays: dict[PinholeRadtan, F64] = {}

    def rays(self, cam: PinholeRadtan) -> F64:
        if cam not in self._rays:
            self._rays[cam] = cam.pixel_rays().reshape(-1, 3)
        return self._rays[cam]


def backproject(
    depth_mm: npt.NDArray[np.uint16],
    geometry: CameraGeometry,
    colour_bgr: npt.NDArray[np.uint8] | None,
    *,
    rays: F64 | None = None,
    stride: int = 1,
) -> tuple[F64, npt.NDArray[np.uint8]]:
    """Depth pixels -> points in the colour camera frame (metres, (N, 3)) and their RGB colours ((N, 3)).

    Rays go through the depth camera's model with its distortion (exact Newton inverse); points move to the
    colour camera by ``T_colour_depth`` and take the colour of the pixel they project to (through the colour
    model with distortion); points outside the colour image are grey. Vectorized over all pixels.
    """
    cam = geometry.depth
    if cam is None:
        raise TakeFormatError("the camera has no depth stream: nothing to back-project")
    if depth_mm.shape != (cam.height, cam.width):
        raise TakeFormatError(
            f"depth image is {depth_mm.shape[1]}x{depth_mm.shape[0]} but its intrinsics say "
            f"{cam.width}x{cam.height}: the take's depth intrinsics are wrong"
        )
    r = cam.pixel_rays().reshape(-1, 3) if rays is None else rays
    z = depth_mm.reshape(-1).astype(np.float64) / 1000.0
    keep = z > 0
    if stride > 1:
        grid = np.zeros((cam.height, cam.width), dtype=bool)
        grid[::stride, ::stride] = True
        keep &= grid.reshape(-1)
    pts = transform_points(geometry.T_colour_depth, r[keep] * z[keep, None])
    rgb = np.full((pts.shape[0], 3), 128, dtype=np.uint8)
    if colour_bgr is not None and pts.shape[0]:
        front = pts[:, 2] > 1e-6
        uv = np.full((pts.shape[0], 2), -1.0)
        uv[front] = geometry.colour.project(pts[front])
        iu, iv = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
        h, w = colour_bgr.shape[:2]
        inside = front & (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
        rgb[inside] = colour_bgr[iv[inside], iu[inside], ::-1]
    return pts, rgb


def depth_in_colour(depth_mm: npt.NDArray[np.uint16], geometry: CameraGeometry) -> npt.NDArray[np.uint16]:
    """Depth re-rendered in the colour camera: (H, W) uint16 z-depth in millimetres at colour resolution.

    Every depth pixel is back-projected, moved by ``T_colour_depth``, projected through the colour model
    (with distortion) and splatted to its nearest colour pixel, the nearest surface winning (a z-buffer by
    ``np.minimum.at``). Colour pixels no depth pixel lands on stay 0 (no depth): expect a sparse pattern of
    holes where colour is finer than depth.
    """
    pts, _ = backproject(depth_mm, geometry, None)
    cam = geometry.colour
    front = pts[:, 2] > 1e-6
    pts = pts[front]
    uv = np.rint(cam.project(pts)).astype(np.int64)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    zbuf = np.full(cam.width * cam.height, np.inf)
    np.minimum.at(zbuf, uv[inside, 1] * cam.width + uv[inside, 0], pts[inside, 2] * 1000.0)
    out = np.where(np.isfinite(zbuf), np.clip(np.rint(zbuf), 0, 65535), 0).astype(np.uint16)
    return out.reshape(cam.height, cam.width)
