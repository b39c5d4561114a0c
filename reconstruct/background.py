"""Background model: per camera and pixel, the median depth of an empty stage.

Built from an empty-stage take (the same rig, nobody on stage), in the undistorted depth image space fusion
uses. Pixels of a later frame whose depth is within a margin of the background (or behind it) are removed.
"""

from __future__ import annotations

import io
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from capture.manifest import atomic_write_bytes
from capture.reader import Take
from reconstruct.cameras import FusionCamera
from reconstruct.errors import ReconstructError
from reconstruct.undistort import DepthUndistorter

log = logging.getLogger(__name__)

U16 = npt.NDArray[np.uint16]


@dataclass(frozen=True, slots=True)
class BackgroundModel:
    """Median empty-stage depth per camera, ``depth_mm[camera_id]`` (h, w) uint16, 0 = unknown."""

    depth_mm: dict[str, U16]
    source_take: str

    def foreground(
        self, camera_id: str, depth_mm: U16, margin_mm: float = 30.0, margin_rel: float = 0.015
    ) -> npt.NDArray[np.bool_]:
        """Pixels of ``depth_mm`` (undistorted) that are nearer than the background by more than the margin
        (``max(margin_mm, margin_rel * depth)``); pixels with no background estimate count as foreground."""
        bg = self.depth_for(camera_id, depth_mm.shape)
        d = depth_mm.astype(np.float32)
        b = bg.astype(np.float32)
        margin = np.maximum(np.float32(margin_mm), np.float32(margin_rel) * b)
        fg: npt.NDArray[np.bool_] = (b == 0) | (d < b - margin)
        return fg

    def depth_for(self, camera_id: str, shape: tuple[int, ...]) -> U16:
        """The background depth of ``camera_id`` for undistorted frames of ``shape`` (h, w)."""
        bg = self.depth_mm.get(camera_id)
        if bg is None:
            raise ReconstructError(
                f"background model (from take {self.source_take}) has no camera {camera_id!r}: "
                "record the empty-stage take with every camera of the rig"
            )
        if bg.shape != shape:
            raise ReconstructError(
                f"background of {camera_id} is {bg.shape[1]}x{bg.shape[0]}, frames are "
                f"{shape[1]}x{shape[0]}: record the empty stage at the same depth resolution"
            )
        return bg

    def save(self, path: Path) -> None:
        buf = io.BytesIO()
        arrays: dict[str, Any] = {"source_take": np.array(self.source_take), **self.depth_mm}
        np.savez_compressed(buf, **arrays)
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path: Path) -> BackgroundModel:
        try:
            with np.load(path) as z:
                source = str(z["source_take"])
                depth = {k: z[k].astype(np.uint16) for k in z.files if k != "source_take"}
        except (OSError, ValueError, KeyError) as e:
            raise ReconstructError(
                f"{path} is not a background model (.npz from 'build_background'): rebuild it ({e})"
            ) from e
        return cls(depth, source)


def build_background(
    take: Take, cameras: list[FusionCamera], max_frames: int = 15, min_valid_share: float = 0.5
) -> BackgroundModel:
    """Median undistorted depth of up to ``max_frames`` sync sets of an empty-stage take. A pixel valid in fewer
    than ``min_valid_share`` of the frames gets no background (0)."""
    undist = {c.camera_id: DepthUndistorter(c.depth) for c in cameras}
    stacks: dict[str, list[U16]] = {c.camera_id: [] for c in cameras}
    for n, sync_set in enumerate(take.sync_sets()):
        if n >= max_frames:
            break
        for cid, frame in sync_set.items():
            if cid in stacks and frame.depth_mm is not None:
                stacks[cid].append(undist[cid].depth(frame.depth_mm))
    out: dict[str, U16] = {}
    for cid, frames in stacks.items():
        if not frames:
            raise ReconstructError(
                f"empty-stage take {take.manifest.take_id} has no depth frames from {cid}: record at least a "
                "few frames with every camera"
            )
        stack = np.stack(frames).astype(np.float32)
        valid = stack > 0
        ok = valid.mean(axis=0) >= min_valid_share
        stack[~valid] = np.nan
        stack[:, ~valid.any(axis=0)] = 0.0  # no all-NaN columns for nanmedian
        med = np.nanmedian(stack, axis=0)
        out[cid] = np.where(ok & np.isfinite(med), np.round(med), 0).astype(np.uint16)
        log.debug("background %s: %d frames, %.1f%% pixels known", cid, len(frames), 100 * ok.mean())
    return BackgroundModel(out, take.manifest.take_id)
