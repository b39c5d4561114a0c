"""Quality figures of a calibration: reprojection statistics, a physical check, errors against ground truth.

- Reprojection: per camera RMS (OpenCV's convention: sqrt of the mean squared point error, px), median and
  95th percentile of the point error, over the inlier corners, plus how many corners were rejected.
- Board-distance error (mm): in every view seen by two or more cameras, the corners seen by at least two are
  triangulated with the calibrated cameras (linear, multi-view) and the distances between all pairs of them are
  compared with the board's true distances. It checks scale and geometry with no reference to the solver's
  own board poses.
- Against ground truth (simulated takes): per camera rotation (degrees) and translation (mm) errors after the
  best rigid alignment of the whole rig to the truth (so the choice of gauge hides nothing), and the
  intrinsics' errors.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from calibration.models import Intrinsics
from calibration.observations import Observation
from calibration.targets import AprilGridTarget, CharucoTarget
from calibration.transforms import invert_T, make_T

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class ReprojectionStats:
    rms_px: float
    median_px: float
    p95_px: float
    max_px: float
    n_points: int
    n_views: int
    n_rejected: int

    def to_dict(self) -> dict[str, float | int]:
        return {
            "rms_px": round(self.rms_px, 4),
            "median_px": round(self.median_px, 4),
            "p95_px": round(self.p95_px, 4),
            "max_px": round(self.max_px, 4),
            "n_points": self.n_points,
            "n_views": self.n_views,
            "n_rejected": self.n_rejected,
        }


def reprojection_stats(
    errors: dict[tuple[str, int], F64], inlier: dict[tuple[str, int], npt.NDArray[np.bool_]], camera_id: str
) -> ReprojectionStats:
    keys = [k for k in errors if k[0] == camera_id]
    if not keys:
        nan = float("nan")
        return ReprojectionStats(nan, nan, nan, nan, 0, 0, 0)
    norms = np.concatenate([np.linalg.norm(errors[k], axis=1)[inlier[k]] for k in keys])
    rejected = int(sum(int((~inlier[k]).sum()) for k in keys))
    if norms.size == 0:
        nan = float("nan")
        return ReprojectionStats(nan, nan, nan, nan, 0, len(keys), rejected)
    return ReprojectionStats(
        float(np.sqrt(np.mean(norms**2))),
        float(np.median(norms)),
        float(np.percentile(norms, 95)),
        float(norms.max()),
        int(norms.size),
        len(keys),
        rejected,
    )


def triangulate(P_list: list[F64], xy_list: list[F64]) -> F64:
    """Linear multi-view triangulation of M points seen in V views: P (V, 3, 4) normalized, xy (V, M, 2)."""
    P = np.stack(P_list)  # (V, 3, 4)
    xy = np.stack(xy_list)  # (V, M, 2)
    rows_x = xy[..., 0:1] * P[:, None, 2, :] - P[:, None, 0, :]  # (V, M, 4)
    rows_y = xy[..., 1:2] * P[:, None, 2, :] - P[:, None, 1, :]
    A = np.concatenate([rows_x, rows_y], axis=0).transpose(1, 0, 2)  # (M, 2V, 4)
    _u, _s, vt = np.linalg.svd(A)
    X = vt[:, -1, :]
    return np.asarray(X[:, :3] / X[:, 3:4], dtype=np.float64)


def board_distance_errors_mm(
    observations: list[Observation],
    intrinsics: dict[str, Intrinsics],
    T_ref_cam: dict[str, F64],
    target: AprilGridTarget | CharucoTarget,
) -> tuple[F64, dict[str, F64]]:
    """Errors (mm) of all corner-pair distances from triangulation; also per camera taking part."""
    by_view: dict[int, list[Observation]] = defaultdict(list)
    for o in observations:
        by_view[o.view].append(o)
    all_err: list[F64] = []
    per_cam: dict[str, list[F64]] = defaultdict(list)
    for olist in by_view.values():
        if len(olist) < 2:
            continue
        common = olist[0].corner_ids
        for o in olist[1:]:
            common = np.intersect1d(common, o.corner_ids)
        if common.size < 4:
            continue
        Ps, xys = [], []
        for o in olist:
            sel = np.searchsorted(o.corner_ids, common)
            xys.append(intrinsics[o.camera_id].undistort_points(o.pixels[sel]))
            Ps.append(invert_T(T_ref_cam[o.camera_id])[:3, :])
        X = triangulate(Ps, xys)
        B = target.board_points(common)
        iu = np.triu_indices(common.size, 1)
        d_est = np.linalg.norm(X[:, None] - X[None], axis=2)[iu]
        d_true = np.linalg.norm(B[:, None] - B[None], axis=2)[iu]
        err = (d_est - d_true) * 1000.0
        all_err.append(err)
        for o in olist:
            per_cam[o.camera_id].append(err)
    flat = np.concatenate(all_err) if all_err else np.zeros(0)
    return flat, {c: np.concatenate(v) for c, v in per_cam.items()}


def align_rigid(T_est: dict[str, F64], T_gt: dict[str, F64]) -> F64:
    """T_gt_est minimising the camera pose differences (rotation mean, then centroid of the centres)."""
    cams = [c for c in T_est if c in T_gt]
    R = (
        Rotation.from_matrix(np.stack([T_gt[c][:3, :3] @ T_est[c][:3, :3].T for c in cams]))
        .mean()
        .as_matrix()
    )
    c_est = np.stack([T_est[c][:3, 3] for c in cams])
    c_gt = np.stack([T_gt[c][:3, 3] for c in cams])
    t = (c_gt - c_est @ R.T).mean(axis=0)
    return make_T(R, t)


def pose_errors(
    T_est: dict[str, F64], T_gt: dict[str, F64], *, align: bool = True
) -> dict[str, dict[str, float]]:
    """Per camera rotation (deg) and translation (mm) error of ``T_world_cam`` against the truth.

    The alignment is robust: fitted once, then again without cameras whose error is over 3x the median, so
    one badly observed camera does not spread its error over the others.
    """
    if not align:
        return _pose_errors(T_est, T_gt, np.eye(4))
    A = align_rigid(T_est, T_gt)
    first = _pose_errors(T_est, T_gt, A)
    rot = np.median([e["rotation_error_deg"] for e in first.values()])
    tra = np.median([e["translation_error_mm"] for e in first.values()])
    good = {
        c: T
        for c, T in T_est.items()
        if c in first
        and first[c]["rotation_error_deg"] <= 3 * rot + 1e-9
        and first[c]["translation_error_mm"] <= 3 * tra + 1e-9
    }
    if 2 <= len(good) < len(first):
        A = align_rigid(good, T_gt)
    return _pose_errors(T_est, T_gt, A)


def _pose_errors(T_est: dict[str, F64], T_gt: dict[str, F64], A: F64) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for c, T in T_est.items():
        if c not in T_gt:
            continue
        Ta = A @ T
        dR = Ta[:3, :3].T @ T_gt[c][:3, :3]
        ang = float(np.rad2deg(np.arccos(np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0))))
        out[c] = {
            "rotation_error_deg": ang,
            "translation_error_mm": float(np.linalg.norm(Ta[:3, 3] - T_gt[c][:3, 3]) * 1000.0),
        }
    return out


def intrinsics_errors(est: Intrinsics, gt: Intrinsics) -> dict[str, float]:
    """Focal and principal point errors (px) and the largest pixel displacement over the image (px)."""
    u, v = np.meshgrid(np.linspace(0, est.width - 1, 17), np.linspace(0, est.height - 1, 11))
    px = np.stack([u.ravel(), v.ravel()], axis=1)
    rays = gt.undistort_points(px)
    pts = np.concatenate([rays, np.ones((rays.shape[0], 1))], axis=1)
    disp = np.linalg.norm(est.project(pts) - px, axis=1)
    return {
        "fx_error_px": est.fx - gt.fx,
        "fy_error_px": est.fy - gt.fy,
        "cx_error_px": est.cx - gt.cx,
        "cy_error_px": est.cy - gt.cy,
        "max_pixel_error_px": float(disp.max()),
    }


def ground_truth_errors(result: Any, gt: dict[str, Any]) -> dict[str, Any]:
    """A solve's errors against ground truth ``{"T_world_cam": {...}, "intrinsics": {...}}`` (simulated input):
    per camera pose (after the best rigid alignment) and intrinsics errors, medians and maxima."""
    pose = pose_errors(result.T_world_cam, gt["T_world_cam"])
    cams = {}
    for cid, p in pose.items():
        entry: dict[str, Any] = dict(p)
        if cid in gt["intrinsics"] and result.intrinsics[cid].model != "fisheye":
            entry.update(intrinsics_errors(result.intrinsics[cid], gt["intrinsics"][cid]))
        cams[cid] = entry
    rot = [c["rotation_error_deg"] for c in cams.values()]
    tra = [c["translation_error_mm"] for c in cams.values()]
    return {
        "alignment": "best rigid alignment of the rig to the truth (refitted without cameras over 3x the median error)",
        "cameras": cams,
        "median_rotation_error_deg": float(np.median(rot)),
        "median_translation_error_mm": float(np.median(tra)),
        "max_rotation_error_deg": float(np.max(rot)),
        "max_translation_error_mm": float(np.max(tra)),
    }
