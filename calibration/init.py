"""Initial extrinsics: per-view board poses, relative camera poses, chaining over the camera graph.

1. Every observation gets its board pose from IPPE (``cv2.solvePnPGeneric``), which returns both planar-pose
   candidates; both are kept (the flip ambiguity of a small or distant board, ANCHORS.md).
2. For each pair of cameras, every shared view whose pose is unambiguous in both gives one estimate of
   ``T_ci_cj``; a robust consensus (the estimate closest to most others, then the mean of its inliers) is the
   pair's relative pose, its inlier count the edge weight.
3. A maximum spanning tree by inlier count, walked from the reference camera, chains the cameras.
4. Each view's board pose in the reference frame is the candidate (over all cameras and both planar poses)
   that reprojects best into every camera that saw it.
"""

from __future__ import annotations

import logging
from collections import defaultdict, deque
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from calibration.errors import CalibrationError
from calibration.graph import CoVisibility, DisconnectedGraphError
from calibration.models import Intrinsics
from calibration.observations import Observation, ObservationSet
from calibration.targets import AprilGridTarget, CharucoTarget
from calibration.transforms import apply_T, invert_T, make_T

log = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class PoseCandidates:
    """Board poses in one camera for one view: ``T_cam_board`` candidates, best first, with their RMS (px)."""

    T_cam_board: list[F64]
    rms_px: list[float]

    @property
    def ambiguous(self) -> bool:
        if len(self.rms_px) < 2:
            return False
        a, b = self.rms_px[0], self.rms_px[1]
        return b < max(2.0 * a, a + 0.5)


def reprojection_rms(intr: Intrinsics, T_cam_board: F64, board_pts: F64, pixels: F64) -> float:
    pc = apply_T(T_cam_board, board_pts)
    if np.any(pc[:, 2] <= 1e-6):
        return float("inf")
    e = intr.project(pc) - pixels
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


def board_pose_candidates(
    intr: Intrinsics, obs: Observation, target: AprilGridTarget | CharucoTarget
) -> PoseCandidates:
    """Both IPPE solutions of one observation (undistorted first), sorted by reprojection RMS."""
    pts = target.board_points(obs.corner_ids)
    xy = intr.undistort_points(obs.pixels)
    # IPPE wants the board's own plane z = 0: true for both target kinds
    try:
        n, rvecs, tvecs, _err = cv2.solvePnPGeneric(
            pts, xy.reshape(-1, 1, 2), np.eye(3), None, flags=cv2.SOLVEPNP_IPPE
        )
    except cv2.error:
        n = 0
    cands: list[tuple[float, F64]] = []
    for i in range(int(n)):
        T = make_T(cv2.Rodrigues(rvecs[i])[0], tvecs[i].ravel())
        if not np.all(np.isfinite(T)):
            continue
        cands.append((reprojection_rms(intr, T, pts, obs.pixels), T))
    cands.sort(key=lambda c: c[0])
    return PoseCandidates([c[1] for c in cands], [c[0] for c in cands])


def _robust_mean_pose(Ts: list[F64], weights: F64, rot_tol_deg: float, trans_tol_m: float) -> tuple[F64, int]:
    """Consensus of pose estimates: the one agreeing with most others, then the weighted mean of its inliers."""
    R = np.stack([T[:3, :3] for T in Ts])
    t = np.stack([T[:3, 3] for T in Ts])
    rel = np.einsum("aji,bjk->abik", R, R)  # R_a^T R_b
    cosang = np.clip((np.trace(rel, axis1=2, axis2=3) - 1.0) / 2.0, -1.0, 1.0)
    dang = np.rad2deg(np.arccos(cosang))
    dt = np.linalg.norm(t[:, None] - t[None], axis=2)
    scale = max(float(np.median(np.linalg.norm(t, axis=1))), 0.1)
    agree = (dang < rot_tol_deg) & (dt < trans_tol_m * scale)
    score = (agree * weights[None, :]).sum(axis=1)
    best = int(np.argmax(score))
    inl = agree[best]
    q = Rotation.from_matrix(R[inl]).mean(weights=weights[inl]).as_matrix()
    tm = (t[inl] * weights[inl, None]).sum(axis=0) / weights[inl].sum()
    return make_T(q, tm), int(inl.sum())


@dataclass
class InitialGuess:
    T_ref_cam: dict[str, F64]  # camera -> reference (camera 0) frame
    T_ref_board: dict[int, F64]  # view -> reference frame
    pair_inliers: dict[tuple[str, str], int]
    tree: list[tuple[str, str]]


def initialise(
    obs: ObservationSet,
    intrinsics: dict[str, Intrinsics],
    target: AprilGridTarget | CharucoTarget,
    cov: CoVisibility,
    reference: str | None = None,
) -> InitialGuess:
    """Camera poses and board poses in the reference camera's frame, robustly from the observations."""
    cams = obs.camera_ids
    ref = reference or cams[0]
    cand: dict[tuple[str, int], PoseCandidates] = {}
    by_view: dict[int, list[Observation]] = defaultdict(list)
    for o in obs.observations:
        pc = board_pose_candidates(intrinsics[o.camera_id], o, target)
        if pc.T_cam_board:
            cand[(o.camera_id, o.view)] = pc
            by_view[o.view].append(o)
    # 2. relative poses per pair from unambiguous shared views
    est: dict[tuple[int, int], list[tuple[F64, float]]] = defaultdict(list)
    index = {c: i for i, c in enumerate(cams)}
    for v, olist in by_view.items():
        good = [o for o in olist if not cand[(o.camera_id, v)].ambiguous]
        for a in good:
            for b in good:
                ia, ib = index[a.camera_id], index[b.camera_id]
                if ia < ib:
                    Ta = cand[(a.camera_id, v)].T_cam_board[0]
                    Tb = cand[(b.camera_id, v)].T_cam_board[0]
                    est[(ia, ib)].append((Ta @ invert_T(Tb), float(min(len(a), len(b)))))
    n = len(cams)
    inliers = np.zeros((n, n), dtype=np.int64)
    rel: dict[tuple[int, int], F64] = {}
    for (ia, ib), all_est in est.items():
        lst = [e for e in all_est if np.all(np.isfinite(e[0]))]
        if not lst:
            continue
        T, k = _robust_mean_pose([e[0] for e in lst], np.array([e[1] for e in lst]), 2.0, 0.05)
        rel[(ia, ib)], rel[(ib, ia)] = T, invert_T(T)
        inliers[ia, ib] = inliers[ib, ia] = k
    np.fill_diagonal(inliers, np.diag(cov.shared_views))
    tree_cov = CoVisibility(cams, inliers)
    groups = tree_cov.components()
    if len(groups) > 1:
        names = "; ".join("{" + ", ".join(g) + "}" for g in groups)
        raise DisconnectedGraphError(
            f"no consistent relative pose links these camera groups: {names}. The board was seen by both "
            "sides only where its pose is ambiguous (too small or too far): hold it closer where both see it",
            groups,
        )
    # 3. chain over the maximum spanning tree from the reference camera
    adj: dict[int, list[int]] = defaultdict(list)
    for i, j in tree_cov.spanning_tree():
        adj[i].append(j)
        adj[j].append(i)
    T_ref_cam: dict[str, F64] = {ref: np.eye(4)}
    tree: list[tuple[str, str]] = []
    queue = deque([index[ref]])
    while queue:
        i = queue.popleft()
        for j in adj[i]:
            if cams[j] not in T_ref_cam:
                # rel[(i, j)] = T_ci_cj
                T_ref_cam[cams[j]] = T_ref_cam[cams[i]] @ rel[(i, j)]
                tree.append((cams[i], cams[j]))
                queue.append(j)
    missing = [c for c in cams if c not in T_ref_cam]
    if missing:
        raise CalibrationError(f"cameras {missing} were not reached from {ref} by the spanning tree (a bug)")
    # 4. board pose per view: best candidate over all cameras that saw it
    T_ref_board: dict[int, F64] = {}
    for v, olist in by_view.items():
        options = [T_ref_cam[o.camera_id] @ T for o in olist for T in cand[(o.camera_id, v)].T_cam_board]
        best, best_cost = None, np.inf
        for T in options:
            cost = 0.0
            for o in olist:
                r = reprojection_rms(
                    intrinsics[o.camera_id],
                    invert_T(T_ref_cam[o.camera_id]) @ T,
                    target.board_points(o.corner_ids),
                    o.pixels,
                )
                cost += min(r, 1e3) ** 2 * len(o)
            if cost < best_cost:
                best, best_cost = T, cost
        if best is not None:
            T_ref_board[v] = best
    pairs = {
        (cams[i], cams[j]): int(inliers[i, j]) for i in range(n) for j in range(i + 1, n) if inliers[i, j]
    }
    return InitialGuess(T_ref_cam, T_ref_board, pairs, tree)


def frame_shifts(
    obs: ObservationSet,
    intrinsics: dict[str, Intrinsics],
    target: AprilGridTarget | CharucoTarget,
    shifts: tuple[int, ...] = (-1, 0, 1),
) -> dict[str, dict[int, tuple[float, int]]]:
    """How well each camera's board poses agree with the other cameras' when its views are relabelled by ``s``
    sync sets (its frame of view v put in view v + s): {camera: {s: (median rotation disagreement in degrees
    of the per-view relative pose estimates from their consensus, number of estimates)}}. A camera whose
    frames are a whole sync set late or early in the sync table agrees far better at that shift than at 0."""
    poses: dict[tuple[str, int], F64] = {}
    for o in obs.observations:
        pc = board_pose_candidates(intrinsics[o.camera_id], o, target)
        if pc.T_cam_board and not pc.ambiguous:
            poses[(o.camera_id, o.view)] = pc.T_cam_board[0]
    out: dict[str, dict[int, tuple[float, int]]] = {}
    for cam in obs.camera_ids:
        out[cam] = {}
        for s in shifts:
            devs: list[float] = []
            for d in obs.camera_ids:
                est = [
                    poses[(d, v + s)] @ invert_T(T)
                    for (c, v), T in poses.items()
                    if c == cam and d != cam and (d, v + s) in poses
                ]
                if len(est) < 3:
                    continue
                mean, _k = _robust_mean_pose(est, np.ones(len(est)), 2.0, 0.05)
                R = np.stack([e[:3, :3] for e in est])
                cosang = (np.trace(np.einsum("ji,njk->nik", mean[:3, :3], R), axis1=1, axis2=2) - 1.0) / 2.0
                devs.extend(np.rad2deg(np.arccos(np.clip(cosang, -1.0, 1.0))).tolist())
            out[cam][s] = (float(np.median(devs)) if devs else float("nan"), len(devs))
    return out
