"""The drift check behind ``rig calibrate check``: a calibration's error on new views of the board.

In each view seen by two or more cameras the board's world pose is fitted to every camera's corners jointly; each
camera's reprojection error under those poses, and the disagreement of its own board pose, say whether it moved.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from calibration.errors import CalibrationError
from calibration.init import board_pose_candidates
from calibration.models import Intrinsics
from calibration.observations import Observation
from calibration.targets import AprilGridTarget, CharucoTarget
from calibration.transforms import apply_T, invert_T, make_T

F64 = npt.NDArray[np.float64]
TargetT = AprilGridTarget | CharucoTarget


@dataclass(frozen=True, slots=True)
class CameraCheck:
    """One camera's corners under the board poses fitted jointly from every camera that saw them."""

    camera_id: str
    n_views: int
    n_points: int
    rms_px: float
    median_px: float
    p95_px: float
    rotation_deg: float  # median angle between its own PnP board pose and the joint one
    translation_mm: float  # median distance between the board centres of those poses
    threshold_px: float
    drifted: bool
    exonerated: bool = False  # above its threshold only in views shared with a drifted camera

    def to_dict(self) -> dict[str, object]:
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in asdict(self).items()}


@dataclass(frozen=True, slots=True)
class CheckResult:
    cameras: dict[str, CameraCheck]  # cameras with at least one view shared with another camera
    drifted: list[str]
    unchecked: list[str]  # cameras that shared no view of the board with another camera
    n_views: int  # views used (seen by two or more cameras)
    verdict: str

    def to_json(self) -> dict[str, object]:
        return {
            "cameras": {k: v.to_dict() for k, v in self.cameras.items()},
            "drifted": self.drifted,
            "unchecked": self.unchecked,
            "n_views": self.n_views,
            "verdict": self.verdict,
        }


def check_calibration(
    intrinsics: dict[str, Intrinsics],
    T_world_cam: dict[str, F64],
    target: TargetT,
    views: list[dict[str, Observation]],
    *,
    threshold_px: float = 1.0,
    calibration_rms_px: dict[str, float] | None = None,
    min_corners: int = 6,
) -> CheckResult:
    """Measures a calibration's reprojection error on new views of the board and names the cameras that moved.

    In each view seen by two or more cameras the board's world pose is fitted to every camera's corners (best
    IPPE candidate, then a robust 6-DoF refinement; a camera far above the threshold is left out of the fit
    while three or more remain, so one moved camera cannot drag the pose). A camera is drifted when its RMS
    under those poses exceeds ``threshold_px``, or twice its own calibration RMS when ``calibration_rms_px``
    gives it (at least 0.5 px). A ring's views are often shared by two cameras only, and then a moved camera's
    error shows in its partner too: a flagged camera that also shared views with another camera within the
    thresholds is cleared (``exonerated``), so the camera named is the one inconsistent with every partner. Two
    cameras that only ever saw the board together cannot be told apart: both stay named.
    """
    cams = [c for c in T_world_cam if c in intrinsics]
    if len(cams) < 2:
        raise CalibrationError("a calibration check needs two or more cameras with intrinsics and poses")
    own_rms = calibration_rms_px or {}
    thr = {c: max(2.0 * own_rms[c], 0.5) if c in own_rms else threshold_px for c in cams}
    errs: dict[str, list[F64]] = {c: [] for c in cams}
    rot: dict[str, list[float]] = {c: [] for c in cams}
    trans: dict[str, list[float]] = {c: [] for c in cams}
    centre = target.centre_m[None]
    used = 0
    pair_rms: dict[tuple[str, str], list[tuple[float, float]]] = {}  # (a, b) -> per view (rms_a, rms_b)
    for det in views:
        obs = {c: o for c, o in det.items() if c in thr and len(o) >= min_corners}
        if len(obs) < 2:
            continue
        cands = {c: board_pose_candidates(intrinsics[c], o, target).T_cam_board for c, o in obs.items()}
        T_wb = _joint_board_pose(intrinsics, T_world_cam, target, obs, cands, thr)
        if T_wb is None:
            continue
        used += 1
        view_rms: dict[str, float] = {}
        for c, o in obs.items():
            T_cb = invert_T(T_world_cam[c]) @ T_wb
            e = intrinsics[c].project(apply_T(T_cb, target.board_points(o.corner_ids))) - o.pixels
            errs[c].append(np.linalg.norm(e, axis=1))
            view_rms[c] = float(np.sqrt(np.mean(np.sum(e * e, axis=1))))
            if cands[c]:  # its own PnP pose (the planar candidate nearer the joint one)
                angles = [_angle_deg(T[:3, :3].T @ T_cb[:3, :3]) for T in cands[c]]
                T_own = cands[c][int(np.argmin(angles))]
                rot[c].append(min(angles))
                trans[c].append(
                    1000.0 * float(np.linalg.norm(apply_T(T_own, centre) - apply_T(T_cb, centre)))
                )
        ids = sorted(view_rms)
        for i, a in enumerate(ids):
            for b in ids[i + 1 :]:
                pair_rms.setdefault((a, b), []).append((view_rms[a], view_rms[b]))
    out: dict[str, CameraCheck] = {}
    for c in cams:
        if not errs[c]:
            continue
        n = np.concatenate(errs[c])
        rms = float(np.sqrt(np.mean(n**2)))
        out[c] = CameraCheck(
            c, len(errs[c]), int(n.size), rms, float(np.median(n)), float(np.percentile(n, 95)),
            float(np.median(rot[c])) if rot[c] else 0.0, float(np.median(trans[c])) if trans[c] else 0.0,
            thr[c], rms > thr[c],
        )  # fmt: skip
    flagged = [c for c, r in out.items() if r.drifted]
    drifted = [c for c in flagged if not _consistent_with_someone(c, pair_rms, thr)]
    for c in flagged:
        if c not in drifted:
            out[c] = replace(out[c], drifted=False, exonerated=True)
    unchecked = [c for c in cams if c not in out]
    return CheckResult(out, drifted, unchecked, used, _verdict(out, drifted, unchecked, used))


def _consistent_with_someone(
    c: str, pair_rms: dict[tuple[str, str], list[tuple[float, float]]], thr: dict[str, float]
) -> bool:
    """True when ``c`` shared views with another camera in which both were within their thresholds (median)."""
    for (a, b), rows in pair_rms.items():
        if c not in (a, b):
            continue
        ra, rb = np.median(np.asarray(rows), axis=0)
        if ra <= thr[a] and rb <= thr[b]:
            return True
    return False


def _angle_deg(R: F64) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def _verdict(out: dict[str, CameraCheck], drifted: list[str], unchecked: list[str], used: int) -> str:
    if not out:
        return (
            "no view was seen by two or more cameras: hold the board where several see it, then check again"
        )
    if drifted:
        detail = ", ".join(
            f"{c} (RMS {out[c].rms_px:.2f} px, its own view of the board off by {out[c].rotation_deg:.2f} deg)"
            for c in drifted
        )
        verdict = f"drift: {detail}: refresh the extrinsics (wizard mode 'extrinsics') or recalibrate"
    else:
        w = max(out.values(), key=lambda r: r.rms_px)
        verdict = f"ok: {len(out)} cameras within threshold over {used} views (worst {w.camera_id}: {w.rms_px:.2f} px)"
    if unchecked:
        verdict += f"; not checked (no view shared with another camera): {', '.join(unchecked)}"
    return verdict


def _joint_board_pose(
    intrinsics: dict[str, Intrinsics],
    T_world_cam: dict[str, F64],
    target: TargetT,
    obs: dict[str, Observation],
    cands: dict[str, list[F64]],
    thr: dict[str, float],
) -> F64 | None:
    """T_world_board fitting every camera's corners: best candidate, then robust Gauss-Newton (Huber, 1 px)."""
    pts = {c: target.board_points(o.corner_ids) for c, o in obs.items()}
    T_cw = {c: invert_T(T_world_cam[c]) for c in obs}
    options = [T_world_cam[c] @ T for c in obs for T in cands[c]]
    if not options:
        return None

    def per_cam(T_wb: F64, c: str) -> F64:
        pc = apply_T(T_cw[c] @ T_wb, pts[c])
        pc[:, 2] = np.maximum(pc[:, 2], 1e-3)
        return (intrinsics[c].project(pc) - obs[c].pixels).ravel()

    def pose(x: F64) -> F64:
        return make_T(Rotation.from_rotvec(x[:3]).as_matrix(), x[3:])

    keep = list(obs)
    best = min(options, key=lambda T: sum(float(np.minimum(per_cam(T, c) ** 2, 1e4).sum()) for c in keep))
    while True:
        x0 = np.concatenate([Rotation.from_matrix(best[:3, :3]).as_rotvec(), best[:3, 3]])
        sol = least_squares(
            lambda x, cams: np.concatenate([per_cam(pose(x), c) for c in cams]),
            x0, loss="huber", f_scale=1.0, x_scale="jac", max_nfev=50, args=(tuple(keep),),
        )  # fmt: skip
        best = pose(sol.x)
        if len(keep) < 3:
            return best
        # a camera far off while three or more remain is left out, so that it cannot drag the pose
        rms = {c: float(np.sqrt(2.0 * np.mean(per_cam(best, c) ** 2))) for c in keep}
        worst = max(rms, key=lambda c: rms[c] / thr[c])
        if rms[worst] <= 2.0 * thr[worst]:
            return best
        keep.remove(worst)
