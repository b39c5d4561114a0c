"""Compiled (Numba) per-pixel kernels of the depth preparation for fusion: the background and capture-volume
cut in one pass, and the edge-aware depth upsampling. They release the GIL: the cameras of a sync set are
prepared in threads."""

from __future__ import annotations

import numba as nb
import numpy as np
import numpy.typing as npt

U16 = npt.NDArray[np.uint16]
F32 = npt.NDArray[np.float32]


@nb.njit(cache=True, nogil=True)
def cut_depth(
    depth: U16,
    background: U16,  # (h, w), or (0, 0) for none
    margin_mm: float,
    margin_rel: float,
    ray_x: F32,
    ray_y: F32,
    R: F32,  # (3, 3) camera -> world
    t: F32,  # (3,)
    volume: F32,  # (5,) centre x, y, radius^2, z min, z max; (0,) for none
) -> tuple[F32, npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
    """Undistorted depth (mm, 0 none) -> (valid depth as float32 or 0, valid, empty): a measured pixel is empty if it lies within the margin
    (``max(margin_mm, margin_rel * background)``) of the background depth or behind it (a pixel without a
    background estimate is foreground), or if its point lies outside the capture volume (a vertical cylinder);
    valid = measured and not empty."""
    h, w = depth.shape
    out = np.zeros((h, w), np.float32)
    valid = np.zeros((h, w), np.bool_)
    empty = np.zeros((h, w), np.bool_)
    with_bg = background.shape[0] > 0
    with_vol = volume.shape[0] > 0
    m_mm = np.float32(margin_mm)
    m_rel = np.float32(margin_rel)
    for i in range(h):
        for j in range(w):
            dm = depth[i, j]
            if dm == 0:
                continue
            d = np.float32(dm)
            if with_bg:
                b = np.float32(background[i, j])
                if b != 0 and not d < b - max(m_mm, m_rel * b):
                    empty[i, j] = True
                    continue
            if with_vol:
                z = d * np.float32(1e-3)
                px = ray_x[i, j] * z
                py = ray_y[i, j] * z
                wx = R[0, 0] * px + R[0, 1] * py + R[0, 2] * z + t[0] - volume[0]
                wy = R[1, 0] * px + R[1, 1] * py + R[1, 2] * z + t[1] - volume[1]
                wz = R[2, 0] * px + R[2, 1] * py + R[2, 2] * z + t[2]
                if not (wx * wx + wy * wy <= volume[2] and wz >= volume[3] and wz <= volume[4]):
                    empty[i, j] = True
                    continue
            valid[i, j] = True
            out[i, j] = d
    return out, valid, empty


@nb.njit(cache=True, nogil=True)
def upsample(depth: U16, factor: int, far_mm: int, jump_rel: float) -> U16:
    """``depth`` (0 none, ``far_mm`` known empty) resized ``factor`` times per axis: bilinear (pixel centres as
    cv2.resize maps them, rounded to mm) where the source pixel's whole 3x3 neighbourhood is surface with a
    depth range within ``jump_rel`` of its depth, its own value everywhere else."""
    h, w = depth.shape
    f = factor
    out = np.empty((h * f, w * f), np.uint16)
    rel = np.float32(jump_rel)
    for i in range(h):
        for j in range(w):
            d = depth[i, j]
            smooth = 0 < i < h - 1 and 0 < j < w - 1 and 0 < d < far_mm
            if smooth:
                lo = d
                hi = d
                for di in range(-1, 2):
                    for dj in range(-1, 2):
                        q = depth[i + di, j + dj]
                        if q == 0 or q >= far_mm:
                            smooth = False
                        lo = min(lo, q)
                        hi = max(hi, q)
                smooth = smooth and np.float32(hi - lo) <= rel * np.float32(d)
            for a in range(f):
                for b in range(f):
                    if not smooth:
                        out[i * f + a, j * f + b] = d
                        continue
                    # source coordinates of this output pixel's centre: (dst + 0.5) / f - 0.5
                    sy = (np.float32(i * f + a) + np.float32(0.5)) / np.float32(f) - np.float32(0.5)
                    sx = (np.float32(j * f + b) + np.float32(0.5)) / np.float32(f) - np.float32(0.5)
                    y0 = int(np.floor(sy))
                    x0 = int(np.floor(sx))
                    fy = sy - np.float32(y0)
                    fx = sx - np.float32(x0)
                    top = np.float32(depth[y0, x0]) * (1 - fx) + np.float32(depth[y0, x0 + 1]) * fx
                    bottom = np.float32(depth[y0 + 1, x0]) * (1 - fx) + np.float32(depth[y0 + 1, x0 + 1]) * fx
                    out[i * f + a, j * f + b] = np.uint16(top * (1 - fy) + bottom * fy + np.float32(0.5))
    return out
