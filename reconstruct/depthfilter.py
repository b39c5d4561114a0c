"""Depth denoising by local quadric regression (a masked, weighted 2-D Savitzky-Golay filter).

Stereo depth noise is nearly independent from pixel to pixel, and large (the simulator's OAK model: ~12 mm at
2.3 m), so it wants a wide window; but an average over a wide window (a Gaussian or a bilateral filter) pulls a
curved surface towards its chord: on an arm of 4 cm radius a 2 cm Gaussian is biased by ~5 mm. A quadric
z = b0 + b1 x + b2 y + b3 x^2 + b4 xy + b5 y^2 fitted by weighted least squares in the window has no such bias
up to second order, and its value at the centre (b0) is the smoothed depth.

The fit at every pixel costs a few separable filters: with Gaussian window weights w(dx) w(dy) and the mask m of
usable pixels, the normal equations' entries are correlations of m (moments dx^a dy^b, a + b <= 4: 15 images)
and of m z (6 images), and the weighted residual needs one of m z^2. Per pixel, a 6x6 system is solved
(batched). Pixels are not used where a depth edge is near (the 3x3 range of the bilateral-smoothed depth over
``edge_rel`` of the depth, grown by ``edge_grow`` pixels: the fit would mix two surfaces); a fit whose weighted
RMS residual exceeds ``rms_factor`` times the image's median RMS (a window across a surface it does not
describe), or with too little support, is not used: those pixels, and those at edges, keep the fallback
(the bilateral filter's value).
"""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
B = npt.NDArray[np.bool_]

_BASIS = ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2))  # (power of dx, power of dy)
_MOMENTS = tuple(sorted({(a1 + a2, b1 + b2) for a1, b1 in _BASIS for a2, b2 in _BASIS}))


def depth_range_3x3(depth_mm: F32, valid: B) -> F32:
    """Per pixel, the range (max - min) of the valid depths in its 3x3 neighbourhood; invalid neighbours are
    ignored (-inf where none is valid: callers look at valid pixels only)."""
    k3 = np.ones((3, 3), np.uint8)
    d = np.asarray(depth_mm, np.float32)
    hi = cv2.dilate(np.where(valid, d, np.float32(0.0)), k3)
    lo = cv2.erode(np.where(valid, d, np.float32(np.inf)), k3)
    return np.asarray(hi - lo, np.float32)


def edge_pixels(smooth_mm: F32, valid: B, edge_rel: float, grow: int) -> B:
    """Valid pixels whose 3x3 depth range exceeds ``edge_rel`` of their depth, grown by ``grow`` pixels."""
    edge = (valid & (depth_range_3x3(smooth_mm, valid) > np.float32(edge_rel) * smooth_mm)).astype(np.uint8)
    if grow > 0:
        edge = np.asarray(cv2.dilate(edge, np.ones((2 * grow + 1, 2 * grow + 1), np.uint8)), np.uint8)
    return edge.astype(bool)


def quadric_smooth(
    depth_mm: F32,
    valid: B,
    fallback_mm: F32,
    *,
    radius_px: int = 7,
    sigma_px: float = 4.0,
    edge_rel: float = 0.02,
    edge_grow: int = 1,
    rms_factor: float = 1.6,
    min_support: float = 0.35,
) -> tuple[F32, B]:
    """Smoothed depth (h, w) float32 mm and the mask of pixels the quadric fit gave (the rest are
    ``fallback_mm``; invalid pixels are 0). ``depth_mm`` is the noisy depth, ``valid`` where it is surface,
    ``fallback_mm`` the bilateral-smoothed depth (also used to find edges)."""
    out = np.where(valid, fallback_mm, np.float32(0.0)).astype(np.float32)
    fitted = np.zeros(valid.shape, dtype=bool)
    rows, cols = np.nonzero(valid)
    if rows.size == 0:
        return out, fitted
    r = int(radius_px)
    h, w = valid.shape
    r0, r1 = max(int(rows.min()) - r, 0), min(int(rows.max()) + r + 1, h)
    c0, c1 = max(int(cols.min()) - r, 0), min(int(cols.max()) + r + 1, w)
    v = valid[r0:r1, c0:c1]
    use = v & ~edge_pixels(fallback_mm[r0:r1, c0:c1], v, edge_rel, edge_grow)
    if not use.any():
        return out, fitted
    d = depth_mm[r0:r1, c0:c1].astype(np.float64)
    ref = float(np.median(d[use]))  # keeps z^2 sums well conditioned
    m = use.astype(np.float64)
    z = np.where(use, d - ref, 0.0)
    offsets = np.arange(-r, r + 1, dtype=np.float64)
    gauss = np.exp(-0.5 * (offsets / sigma_px) ** 2)
    kernels = [gauss * (offsets / r) ** p for p in range(5)]

    def corr(img: F64, a: int, b: int) -> F64:
        return np.asarray(
            cv2.sepFilter2D(img, cv2.CV_64F, kernels[a], kernels[b], borderType=cv2.BORDER_CONSTANT),
            np.float64,
        )

    moments = {ab: corr(m, *ab) for ab in _MOMENTS}
    sel = use  # the fit is made where the pixel itself is usable
    n = int(sel.sum())
    M = np.empty((n, 6, 6))
    rhs = np.empty((n, 6))
    for p, (a1, b1) in enumerate(_BASIS):
        rhs[:, p] = corr(z, a1, b1)[sel]
        for q, (a2, b2) in enumerate(_BASIS[p:], start=p):
            M[:, p, q] = M[:, q, p] = moments[(a1 + a2, b1 + b2)][sel]
    support = M[:, 0, 0]
    enough = support > min_support * gauss.sum() ** 2
    M[~enough] = np.eye(6)
    rhs[~enough] = 0.0
    M += np.eye(6)[None] * (1e-9 * np.maximum(support, 1e-9))[:, None, None]
    beta = np.linalg.solve(M, rhs[..., None])[..., 0]
    rss = corr(z * z, 0, 0)[sel] - np.einsum("np,np->n", beta, rhs)
    rms = np.sqrt(np.maximum(rss, 0.0) / np.maximum(support, 1e-9))
    good = enough & (rms < rms_factor * float(np.median(rms[enough]))) if enough.any() else enough
    sub_out = out[r0:r1, c0:c1]
    sub_fit = fitted[r0:r1, c0:c1]
    idx = np.nonzero(sel)
    gi = (idx[0][good], idx[1][good])
    sub_out[gi] = (beta[good, 0] + ref).astype(np.float32)
    sub_fit[gi] = True
    return out, fitted
