"""A sync set as the tracker sees it: every camera's depth cleaned exactly as per-frame fusion cleans it
(background, capture volume, flying pixels, smoothing: :meth:`reconstruct.fusion.TSDFFusion.clean_depth`), on
the undistorted pinhole canvas, in metres, with the colour undistorted onto the same canvas."""

from __future__ import annotations

import numpy as np

from capture.records import Frame
from reconstruct.fusion import TSDFFusion
from reconstruct.temporal.tracker import DepthView


def depth_views(fusion: TSDFFusion, sync_set: dict[str, Frame], colour: bool = True) -> list[DepthView]:
    """One :class:`DepthView` per calibrated camera of the set that has depth (in the fusion's camera order)."""
    views = []
    far = fusion.far_mm
    for cid in fusion.camera_ids:
        frame = sync_set.get(cid)
        if frame is None or frame.depth_mm is None:
            continue
        d = fusion.clean_depth(cid, frame.depth_mm)
        depth_m = np.where((d > 0) & (d < far), d.astype(np.float32) * np.float32(1e-3), np.float32(0.0))
        und = fusion.undistorter(cid)
        rgb = und.colour(frame.colour_bgr) if colour and frame.colour_bgr is not None else None
        T = fusion.camera(cid).T_world_cam
        views.append(DepthView(cid, und.K, T, depth_m.astype(np.float32), rgb, d >= far))
    return views
