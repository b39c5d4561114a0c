"""Depth check: each camera's depth map against the board plane known from the colour calibration.

For every view with a board pose, the depth pixels inside the board's outline (shrunk by a few pixels to stay
off its edges) are compared with the plane's true depth along each pixel's ray. A line fitted to
``z_measured = scale * z_plane + bias`` over all views (robustly: trimmed by the median absolute deviation)
gives the depth scale error and bias, reported as the error in mm at 1 m and 2 m.

Depth-to-colour alignment: the board's silhouette in the depth map (pixels close to the plane, in a band around
the outline) is matched against the outline projected with the colour calibration, over integer shifts and a
parabolic sub-pixel peak of the overlap; the shift is the alignment error (depth pixels; and mm at the board).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from calibration.errors import CalibrationError
from calibration.models import Intrinsics
from calibration.targets import AprilGridTarget, CharucoTarget
from calibration.transforms import apply_T

F64 = npt.NDArray[np.float64]
U16 = npt.NDArray[np.uint16]


@dataclass(frozen=True, slots=True)
class DepthView:
    """One view: the depth map (aligned to colour) and the board pose in the colour camera."""

    depth_mm: U16  # (h, w) uint16 millimetres, 0 = invalid
    T_cam_board: F64  # (4, 4) board -> colour camera


@dataclass(frozen=True, slots=True)
class DepthCheck:
    scale: float  # z_measured / z_true
    bias_mm: float
    error_at_1m_mm: float
    error_at_2m_mm: float
    residual_rms_mm: float
    n_pixels: int
    n_views: int
    alignment_px: tuple[float, float]  # (du, dv) shift of the depth map against colour, depth pixels
    alignment_mm: float  # that shift at the median board distance
    z_range_m: tuple[float, float]

    def to_dict(self) -> dict[str, object]:
        return {
            "scale": round(self.scale, 6),
            "bias_mm": round(self.bias_mm, 3),
            "error_at_1m_mm": round(self.error_at_1m_mm, 3),
            "error_at_2m_mm": round(self.error_at_2m_mm, 3),
            "residual_rms_mm": round(self.residual_rms_mm, 3),
            "n_pixels": self.n_pixels,
            "n_views": self.n_views,
            "alignment_px": [round(self.alignment_px[0], 3), round(self.alignment_px[1], 3)],
            "alignment_mm": round(self.alignment_mm, 3),
            "z_range_m": [round(self.z_range_m[0], 3), round(self.z_range_m[1], 3)],
        }


def _outline_polygon(
    target: AprilGridTarget | CharucoTarget, intr: Intrinsics, T_cam_board: F64, *, whole_board: bool = False
) -> F64:
    """The corners' hull (or, ``whole_board``, the board with its margin) in the depth image, densely sampled."""
    if whole_board:
        x0, y0, x1, y1 = target.outline_m
    else:
        pts = target.corner_points_m
        x0, y0 = pts[:, 0].min(), pts[:, 1].min()
        x1, y1 = pts[:, 0].max(), pts[:, 1].max()
    s = np.linspace(0.0, 1.0, 24)
    edge = np.concatenate([
        np.stack([x0 + (x1 - x0) * s, np.full_like(s, y0)], 1), np.stack([np.full_like(s, x1), y0 + (y1 - y0) * s], 1),
        np.stack([x1 - (x1 - x0) * s, np.full_like(s, y1)], 1), np.stack([np.full_like(s, x0), y1 - (y1 - y0) * s], 1),
    ])  # fmt: skip
    pc = apply_T(T_cam_board, np.concatenate([edge, np.zeros((edge.shape[0], 1))], axis=1))
    return intr.project(pc)


def _plane_depth(intr: Intrinsics, T_cam_board: F64) -> F64:
    """True z-depth (h, w) of the board plane along every pixel's ray (inf where it is behind)."""
    u, v = np.meshgrid(np.arange(intr.width, dtype=np.float64), np.arange(intr.height, dtype=np.float64))
    xy = intr.undistort_points(np.stack([u.ravel(), v.ravel()], axis=1))
    n = T_cam_board[:3, 2]
    d = float(n @ T_cam_board[:3, 3])
    denom = xy @ n[:2] + n[2]
    z = np.where(np.abs(denom) > 1e-9, d / np.where(np.abs(denom) > 1e-9, denom, 1.0), np.inf)
    z = np.where(z > 0, z, np.inf)
    return z.reshape(intr.height, intr.width)


def _mask(poly: F64, shape: tuple[int, int], erode_px: int) -> npt.NDArray[np.bool_]:
    m = np.zeros(shape, np.uint8)
    cv2.fillPoly(m, [np.round(poly).astype(np.int32).reshape(-1, 1, 2)], 1)
    if erode_px > 0:
        m = np.asarray(cv2.erode(m, np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8)), dtype=np.uint8)
    return np.asarray(m, dtype=bool)


def _alignment(
    on_board: npt.NDArray[np.bool_],
    model: npt.NDArray[np.bool_],
    band: npt.NDArray[np.bool_],
    valid: npt.NDArray[np.bool_],
    r: int,
) -> tuple[float, float]:
    """Shift (du, dv) of the measured silhouette relative to the model (and its band), maximising agreement
    over the valid depth pixels of the band."""
    ys, xs = np.nonzero(band)
    if ys.size == 0:
        return float("nan"), float("nan")
    y0, y1, x0, x1 = max(ys.min() - r, 0), ys.max() + r + 1, max(xs.min() - r, 0), xs.max() + r + 1
    meas = on_board[y0:y1, x0:x1].astype(np.float32)
    mod = model[y0:y1, x0:x1].astype(np.float32)
    bnd = band[y0:y1, x0:x1].astype(np.float32)
    val = valid[y0:y1, x0:x1].astype(np.float32)
    score = np.zeros((2 * r + 1, 2 * r + 1))
    for i, dv in enumerate(range(-r, r + 1)):
        for j, du in enumerate(range(-r, r + 1)):
            shifted = np.roll(np.roll(mod, dv, axis=0), du, axis=1)
            sb = np.roll(np.roll(bnd, dv, axis=0), du, axis=1) * val
            score[i, j] = float(((shifted == meas) * sb).sum() / max(sb.sum(), 1.0))
    i, j = (int(x) for x in np.unravel_index(int(np.argmax(score)), score.shape))

    def peak(a: float, b: float, c: float) -> float:
        den = a - 2 * b + c
        return 0.0 if abs(den) < 1e-12 else 0.5 * (a - c) / den

    di = peak(score[i - 1, j], score[i, j], score[i + 1, j]) if 0 < i < 2 * r else 0.0
    dj = peak(score[i, j - 1], score[i, j], score[i, j + 1]) if 0 < j < 2 * r else 0.0
    return float(j - r + dj), float(i - r + di)


def depth_check(
    target: AprilGridTarget | CharucoTarget,
    depth_intrinsics: Intrinsics,
    views: list[DepthView],
    *,
    erode_px: int = 4,
    max_shift_px: int = 6,
    min_pixels: int = 500,
) -> DepthCheck:
    """Depth scale, bias and depth-to-colour alignment of one camera over its views of the board."""
    z_true, z_meas = [], []
    shifts, dists = [], []
    used = 0
    for view in views:
        depth = np.asarray(view.depth_mm)
        if depth.shape != (depth_intrinsics.height, depth_intrinsics.width):
            raise CalibrationError(
                f"depth map is {depth.shape[1]}x{depth.shape[0]} but the depth camera is "
                f"{depth_intrinsics.width}x{depth_intrinsics.height}: pass the depth stream's intrinsics"
            )
        poly = _outline_polygon(target, depth_intrinsics, view.T_cam_board)
        inner = _mask(poly, depth.shape, erode_px)
        if inner.sum() < 50:
            continue
        zp = _plane_depth(depth_intrinsics, view.T_cam_board)
        zm = depth.astype(np.float64) / 1000.0
        sel = inner & (depth > 0) & np.isfinite(zp)
        if sel.sum() < 50:
            continue
        used += 1
        z_true.append(zp[sel])
        z_meas.append(zm[sel])
        # silhouette alignment in a band around the outline
        board_poly = _outline_polygon(target, depth_intrinsics, view.T_cam_board, whole_board=True)
        full = _mask(board_poly, depth.shape, 0)
        grown = cv2.dilate(full.astype(np.uint8), np.ones((2 * max_shift_px + 5,) * 2, np.uint8)).astype(bool)
        band = grown & ~_mask(board_poly, depth.shape, max_shift_px + 2)
        plane_z = np.where(np.isfinite(zp), zp, 0.0)
        on_board = np.abs(zm - plane_z) < np.maximum(0.10, 0.05 * plane_z)  # the backdrop is metres behind
        shifts.append(_alignment(on_board & (depth > 0), full, band, depth > 0, max_shift_px))
        dists.append(float(np.median(zp[sel])))
    if used == 0:
        raise CalibrationError("no view has the board inside the depth image: cannot check depth")
    zt, zm_all = np.concatenate(z_true), np.concatenate(z_meas)
    if zt.size < min_pixels:
        raise CalibrationError(
            f"only {zt.size} depth pixels on the board (need {min_pixels}): hold the board closer"
        )
    keep = np.ones(zt.size, bool)
    for _ in range(4):
        A = np.stack([zt[keep], np.ones(int(keep.sum()))], axis=1)
        (s, b), *_ = np.linalg.lstsq(A, zm_all[keep], rcond=None)
        r = zm_all - (s * zt + b)
        mad = float(np.median(np.abs(r[keep] - np.median(r[keep])))) * 1.4826
        keep = np.abs(r) < max(4.0 * mad, 0.002)
    res = zm_all[keep] - (s * zt[keep] + b)
    sh = np.array(shifts, dtype=np.float64)
    good = np.isfinite(sh).all(axis=1)
    du, dv = np.median(sh[good], axis=0) if good.any() else (float("nan"), float("nan"))
    f = 0.5 * (depth_intrinsics.fx + depth_intrinsics.fy)
    zmed = float(np.median(dists))
    return DepthCheck(
        scale=float(s),
        bias_mm=float(b * 1000.0),
        error_at_1m_mm=float((s * 1.0 + b - 1.0) * 1000.0),
        error_at_2m_mm=float((s * 2.0 + b - 2.0) * 1000.0),
        residual_rms_mm=float(np.sqrt(np.mean(res**2)) * 1000.0),
        n_pixels=int(keep.sum()),
        n_views=used,
        alignment_px=(float(du), float(dv)),
        alignment_mm=float(np.hypot(du, dv) / f * zmed * 1000.0),
        z_range_m=(float(zt.min()), float(zt.max())),
    )
