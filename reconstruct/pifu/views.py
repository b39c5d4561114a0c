"""One frame's camera views as the PIFu networks see them: square crops around the subject.

Every camera's depth and colour go through the same preparation as TSDF fusion (undistortion onto an ideal
pinhole image, background model, capture-volume and floor cut; :meth:`TSDFFusion.clean_depth`), so a rig that
fuses also feeds PIFu, and training data (simulated takes) and inference (any take) are prepared identically.
The foreground (valid cleaned depth) gives a mask; its bounding box, squared and padded, is cut out and resized
to ``size`` pixels; the pinhole ``K`` follows the crop. Points are projected with ``K`` and ``T_cam_world``
(OpenCV axes, metres).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from capture.records import Frame
from reconstruct.background import BackgroundModel
from reconstruct.cameras import FusionCamera
from reconstruct.errors import ReconstructError
from reconstruct.fusion import TSDFFusion, TSDFParams
from reconstruct.undistort import DepthUndistorter
from reconstruct.volume import CaptureVolume

F32 = npt.NDArray[np.float32]
U16 = npt.NDArray[np.uint16]

DEFAULT_SIZE = 256
CROP_PAD = 0.12  # the square crop is this much larger than the subject's bounding box, per side
MIN_COMPONENT_SHARE = 0.02  # blobs under this share of the largest are noise (floor speckle)


@dataclass(frozen=True, slots=True)
class FrameViews:
    """V views of one frame (float32). Outside the mask, ``rgb`` and ``depth_m`` are 0."""

    camera_ids: tuple[str, ...]
    rgb: F32  # (V, 3, S, S) in [0, 1]
    mask: F32  # (V, 1, S, S) 1 = subject
    depth_m: F32  # (V, 1, S, S) metres along the optical axis, 0 = none
    K: F32  # (V, 3, 3) pinhole of the crop, pixels (pixel centres at integers)
    T_cam_world: F32  # (V, 4, 4) world -> camera
    z_ref_m: F32  # (V,) a reference depth per view (median subject depth; the crop's centre depth)

    @property
    def n_views(self) -> int:
        return len(self.camera_ids)

    @property
    def size(self) -> int:
        return int(self.rgb.shape[-1])

    def select(self, idx: list[int]) -> FrameViews:
        """A subset of the views (in that order)."""
        return FrameViews(
            tuple(self.camera_ids[i] for i in idx),
            self.rgb[idx],
            self.mask[idx],
            self.depth_m[idx],
            self.K[idx],
            self.T_cam_world[idx],
            self.z_ref_m[idx],
        )

    def to_arrays(self, prefix: str = "") -> dict[str, Any]:
        """The stored encoding (rgb and mask uint8, depth uint16 mm), keys prefixed for sharing one .npz."""
        return {
            f"{prefix}camera_ids": np.array(self.camera_ids),
            f"{prefix}rgb": (self.rgb * 255.0 + 0.5).astype(np.uint8),
            f"{prefix}mask": self.mask.astype(np.uint8),
            f"{prefix}depth_mm": np.round(self.depth_m * 1000.0).astype(np.uint16),
            f"{prefix}K": self.K,
            f"{prefix}T_cam_world": self.T_cam_world,
            f"{prefix}z_ref_m": self.z_ref_m,
        }

    @classmethod
    def from_arrays(cls, z: Mapping[str, npt.NDArray[Any]], prefix: str = "") -> FrameViews:
        """The inverse of :meth:`to_arrays` (``z``: an opened .npz or a dict)."""
        return cls(
            tuple(str(c) for c in z[f"{prefix}camera_ids"]),
            z[f"{prefix}rgb"].astype(np.float32) / np.float32(255.0),
            z[f"{prefix}mask"].astype(np.float32),
            z[f"{prefix}depth_mm"].astype(np.float32) * np.float32(1e-3),
            z[f"{prefix}K"].astype(np.float32),
            z[f"{prefix}T_cam_world"].astype(np.float32),
            z[f"{prefix}z_ref_m"].astype(np.float32),
        )

    def save(self, path: Path) -> None:
        np.savez_compressed(path, **self.to_arrays())

    @classmethod
    def load(cls, path: Path) -> FrameViews:
        with np.load(path) as z:
            return cls.from_arrays(z)


def _main_components(mask: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
    """The mask without blobs under :data:`MIN_COMPONENT_SHARE` of the largest one (stereo speckle on the floor
    that passes the floor cut would otherwise enter the mask and grow the crop)."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    labels = np.asarray(lab, dtype=np.int64)
    if n <= 2:
        return mask
    area = stats[1:, cv2.CC_STAT_AREA]
    keep = np.zeros(n, dtype=bool)
    keep[1:] = area >= MIN_COMPONENT_SHARE * area.max()
    out: npt.NDArray[np.bool_] = keep[labels]
    return out


def _crop_box(mask: npt.NDArray[np.bool_]) -> tuple[float, float, float]:
    """(centre u, centre v, side) of the padded square around the mask (the whole image if it is empty)."""
    h, w = mask.shape
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return (w - 1) / 2.0, (h - 1) / 2.0, float(max(w, h))
    u0, u1, v0, v1 = cols[0], cols[-1], rows[0], rows[-1]
    side = max(u1 - u0 + 1, v1 - v0 + 1) * (1.0 + 2.0 * CROP_PAD)
    return (u0 + u1) / 2.0, (v0 + v1) / 2.0, float(max(side, 32.0))


class ViewBuilder:
    """Builds :class:`FrameViews` from sync sets of one rig (per-camera maps are computed once)."""

    def __init__(
        self,
        cameras: list[FusionCamera],
        volume: CaptureVolume | None = None,
        background: BackgroundModel | None = None,
        size: int = DEFAULT_SIZE,
    ) -> None:
        if size < 32 or size % 16:
            raise ReconstructError(f"PIFu view size {size} must be a multiple of 16, at least 32")
        self.size = size
        # the same cleaning as fusion (no carving marks: empty pixels are just 0 here)
        params = TSDFParams(carve_free_space=False, colour=True)
        self._fusion = TSDFFusion(cameras, params, volume, background)
        self._cams = {c.camera_id: c for c in cameras}

    @property
    def camera_ids(self) -> list[str]:
        return self._fusion.camera_ids

    def close(self) -> None:
        self._fusion.close()

    def undistorter(self, camera_id: str) -> DepthUndistorter:
        """The camera's undistortion (the pinhole image the crops are cut from)."""
        return self._fusion.undistorter(camera_id)

    def view(
        self, camera_id: str, frame: Frame, fused_depth: U16 | None = None
    ) -> tuple[F32, F32, F32, F32, F32, float]:
        """One camera's crop: rgb (3,S,S), mask (1,S,S), depth (1,S,S), K (3,3), T_cam_world (4,4), z_ref.

        ``fused_depth`` (uint16 mm on the undistorted canvas, 0 = none): depth to use instead of the frame's own
        (Function4D: a temporally fused surface rendered into the camera), inside the frame's own silhouette:
        the silhouette is the frame's (the shipped models rely on the sensor's silhouette: a silhouette taken
        from the fused surface cost them 0.1 cm of Chamfer), the depth within it the fused one where the fused
        surface is there."""
        if frame.depth_mm is None or frame.colour_bgr is None:
            raise ReconstructError(f"{camera_id}: PIFu needs colour and depth in every frame")
        undistort = self.undistorter(camera_id)
        depth: U16 = self._fusion.clean_depth(camera_id, frame.depth_mm)
        colour = undistort.colour(frame.colour_bgr)
        mask = _main_components(depth > 0)
        if fused_depth is not None:
            if fused_depth.shape != depth.shape:
                raise ReconstructError(
                    f"{camera_id}: fused depth is {fused_depth.shape[1]}x{fused_depth.shape[0]}, the camera's "
                    f"canvas {depth.shape[1]}x{depth.shape[0]}"
                )
            # the frame's own silhouette stays (the network relies on it); inside it the fused depth where the
            # fused surface is there, the frame's own depth where it is not
            depth = np.where(fused_depth > 0, fused_depth, depth).astype(np.uint16)
        depth = np.where(mask, depth, 0).astype(np.uint16)
        cu, cv, side = _crop_box(mask)
        s = self.size / side
        # pixel centres: u' = (u - (cu - side/2) + 0.5) * s - 0.5
        A = np.array(
            [[s, 0.0, (side / 2.0 - cu + 0.5) * s - 0.5], [0.0, s, (side / 2.0 - cv + 0.5) * s - 0.5]]
        )
        dsize = (self.size, self.size)
        rgb = cv2.warpAffine(colour, A, dsize, flags=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
        d = cv2.warpAffine(depth, A, dsize, flags=cv2.INTER_NEAREST, borderValue=0)
        m = d > 0
        rgb = np.where(m[..., None], rgb, 0).astype(np.float32) / np.float32(255.0)
        K = np.vstack([A, [0.0, 0.0, 1.0]]) @ undistort.K
        T_cam_world = np.linalg.inv(self._cams[camera_id].T_world_cam)
        dm = d.astype(np.float32) * np.float32(1e-3)
        z_ref = float(np.median(dm[m])) if m.any() else 2.0
        return (
            np.ascontiguousarray(rgb.transpose(2, 0, 1)),
            m[None].astype(np.float32),
            dm[None],
            K.astype(np.float32),
            T_cam_world.astype(np.float32),
            z_ref,
        )

    def build(self, sync_set: dict[str, Frame], fused_depth: dict[str, U16] | None = None) -> FrameViews:
        """The views of every calibrated camera in the sync set (cameras missing from the set are skipped);
        ``fused_depth`` replaces some cameras' depth (:meth:`view`)."""
        ids = [cid for cid in self.camera_ids if cid in sync_set]
        if not ids:
            raise ReconstructError(
                f"sync set has no calibrated camera (in set: {sorted(sync_set)}, calibrated: {self.camera_ids})"
            )
        fused = fused_depth or {}
        parts = [self.view(cid, sync_set[cid], fused.get(cid)) for cid in ids]
        return FrameViews(
            tuple(ids),
            np.stack([p[0] for p in parts]),
            np.stack([p[1] for p in parts]),
            np.stack([p[2] for p in parts]),
            np.stack([p[3] for p in parts]),
            np.stack([p[4] for p in parts]),
            np.array([p[5] for p in parts], np.float32),
        )
