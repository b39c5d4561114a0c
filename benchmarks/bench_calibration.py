"""Calibration: solve time and accuracy against ground truth, with an OpenCV stereoCalibrate chain as baseline.

Synthetic sessions (``calibration.synthetic``): 4 and 8 cameras on a 2.4 m ring (1280x800, 80 degrees, radtan
distortion), a 6x6 AprilGrid moved through the volume facing the cameras in turn, true corners projected and
0.3 px Gaussian noise added (per axis). Both solvers get the same observations.

- rigcap: ``calibration.solve`` (intrinsics by calibrateCamera, IPPE + robust graph initialisation, pyceres
  bundle adjustment with a per-corner Huber loss and outlier rounds).
- baseline: what a script does with OpenCV alone: per camera ``cv2.calibrateCamera`` (same views), then
  ``cv2.stereoCalibrate`` (intrinsics fixed) for each neighbouring pair cam_i -> cam_i+1 on their shared views,
  chained from cam0.

Figures: wall time of each solve (same process, same machine), median/max camera rotation (deg) and translation
(mm) error after the best rigid alignment to the truth, and reprojection RMS (px).
"""

from __future__ import annotations

import time
from typing import Any

import cv2
import numpy as np

from calibration.intrinsics import calibrate_camera
from calibration.quality import pose_errors
from calibration.solve import solve
from calibration.synthetic import board_trajectory, ring_rig, synthesize
from calibration.target_io import load_target
from calibration.transforms import invert_T, make_T

NOISE_PX = 0.3


def _stereo_chain(session: Any, target: Any) -> tuple[dict[str, np.ndarray], float]:
    obs = session.observations
    intr = {
        c: calibrate_camera(c, obs.by_camera(c), target, obs.image_sizes[c]).intrinsics
        for c in obs.camera_ids
    }
    by = {(o.camera_id, o.view): o for o in obs.observations}
    T_world_cam = {obs.camera_ids[0]: np.eye(4)}
    errs: list[float] = []
    for a, b in zip(obs.camera_ids[:-1], obs.camera_ids[1:], strict=True):
        objs, pa, pb = [], [], []
        for (c, v), o in by.items():
            if c != a or (b, v) not in by:
                continue
            ob = by[(b, v)]
            common, ia, ib = np.intersect1d(o.corner_ids, ob.corner_ids, return_indices=True)
            if common.size < 6:
                continue
            objs.append(target.board_points(common).astype(np.float32))
            pa.append(o.pixels[ia].astype(np.float32))
            pb.append(ob.pixels[ib].astype(np.float32))
        ka, kb = intr[a], intr[b]
        rms, *_k, R, T, _E, _F = cv2.stereoCalibrate(
            objs, pa, pb, ka.K, ka.dist_array, kb.K, kb.dist_array, obs.image_sizes[a],
            flags=cv2.CALIB_FIX_INTRINSIC,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10),
        )  # fmt: skip
        errs.append(float(rms))
        T_b_a = make_T(R, T.ravel())
        T_world_cam[b] = T_world_cam[a] @ invert_T(T_b_a)
    return T_world_cam, float(np.mean(errs))


def _summary(errors: dict[str, dict[str, float]]) -> dict[str, float]:
    rot = [e["rotation_error_deg"] for e in errors.values()]
    tra = [e["translation_error_mm"] for e in errors.values()]
    return {
        "median_rotation_error_deg": round(float(np.median(rot)), 4),
        "max_rotation_error_deg": round(float(np.max(rot)), 4),
        "median_translation_error_mm": round(float(np.median(tra)), 3),
        "max_translation_error_mm": round(float(np.max(tra)), 3),
    }


def run() -> dict[str, Any]:
    target = load_target("configs/targets/aprilgrid-6x6.yaml")
    out: dict[str, Any] = {"noise_px": NOISE_PX, "expected_rms_px": round(NOISE_PX * np.sqrt(2), 4)}
    for n_cams, n_views in ((4, 360), (8, 240)):
        intr, poses = ring_rig(n_cams, heights_m=(1.3,) if n_cams == 4 else (0.9, 1.7))
        boards = board_trajectory(target, poses, n_views, seed=0)
        session = synthesize(target, intr, poses, boards, noise_px=NOISE_PX, seed=10)
        t0 = time.perf_counter()
        result = solve(session.observations, target)
        t_rigcap = time.perf_counter() - t0
        t0 = time.perf_counter()
        chain, chain_rms = _stereo_chain(session, target)
        t_chain = time.perf_counter() - t0
        out[f"{n_cams}_cameras"] = {
            "views": n_views,
            "observations": len(session.observations.observations),
            "corners": int(sum(len(o) for o in session.observations.observations)),
            "rigcap": {
                "solve_s": round(t_rigcap, 2),
                "stages_s": {k: round(v, 3) for k, v in result.timings_s.items()},
                "rms_px": round(result.overall()["rms_px"], 4),
                "board_distance_rmse_mm": round(result.board_distance_mm["all"]["rmse_mm"], 3),
                **_summary(pose_errors(result.T_world_cam, poses)),
            },
            "baseline_stereo_chain": {
                "solve_s": round(t_chain, 2),
                "mean_pair_rms_px": round(chain_rms, 4),
                **_summary(pose_errors(chain, poses)),
            },
            "time_ratio_rigcap_over_baseline": round(t_rigcap / t_chain, 2),
        }
    return out
