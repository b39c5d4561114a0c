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
(mm) error after the best rigid alignment to the truth, and reprojection RMS (px). The issue's case is 8 cameras x
300 synchronized views (solve target <= 30 s on 2 cores). Detection: images of the 8-camera session's views made
by warping the printed board (``render_texture``) onto a noisy 1280x800 frame through each view's homography;
seconds per image serially and with a process pool over the machine's cores, and the corners found vs projected.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ProcessPoolExecutor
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


TARGET = "configs/targets/aprilgrid-6x6.yaml"
PPM = 800.0  # texture pixels per metre (near the images' scale: little aliasing in the warp)


def _images(session: Any, target: Any, n: int) -> list[tuple[np.ndarray, int]]:
    """``n`` frames (grey, 1280x800-like) showing the board where the session's observations put it."""
    tex = target.render_texture(PPM)
    rng = np.random.default_rng(1)
    obs = [o for o in session.observations.observations if len(o) >= 24]
    out = []
    for o in [obs[i] for i in rng.choice(len(obs), size=min(n, len(obs)), replace=False)]:
        w, h = session.observations.image_sizes[o.camera_id]
        src = target.texture_pixels(target.board_points(o.corner_ids), PPM).astype(np.float32)
        H, _ = cv2.findHomography(src, o.pixels.astype(np.float32))
        img = np.full((h, w), 110, np.uint8)
        warped = cv2.warpPerspective(tex, H, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)
        mask = cv2.warpPerspective(np.full(tex.shape, 255, np.uint8), H, (w, h), borderValue=0) > 0
        img[mask] = warped[mask]
        noisy = np.clip(img.astype(np.float32) + rng.normal(0.0, 3.0, img.shape), 0, 255).astype(np.uint8)
        out.append((noisy, len(o)))
    return out


def _detect(img: np.ndarray) -> int:
    from calibration.detect import detect_target

    return len(detect_target(load_target(TARGET), img))


def _detection(session: Any, target: Any, n: int = 48) -> dict[str, Any]:
    imgs = _images(session, target, n)
    t0 = time.perf_counter()
    found = [_detect(i) for i, _ in imgs]
    serial = (time.perf_counter() - t0) / len(imgs)
    workers = os.cpu_count() or 1
    with ProcessPoolExecutor(workers) as pool:
        list(pool.map(_detect, [imgs[0][0]] * workers))  # start-up and imports not timed
        t0 = time.perf_counter()
        list(pool.map(_detect, [i for i, _ in imgs], chunksize=4))
        parallel = (time.perf_counter() - t0) / len(imgs)
    return {
        "images": len(imgs),
        "size": [int(imgs[0][0].shape[1]), int(imgs[0][0].shape[0])],
        "serial_s_per_image": round(serial, 4),
        "parallel_s_per_image": round(parallel, 4),
        "workers": workers,
        "corners_found_of_projected": [int(sum(found)), int(sum(k for _, k in imgs))],
    }


def run() -> dict[str, Any]:
    target = load_target(TARGET)
    out: dict[str, Any] = {"noise_px": NOISE_PX, "expected_rms_px": round(NOISE_PX * np.sqrt(2), 4)}
    for n_cams, n_views in ((4, 360), (8, 300)):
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
        if n_cams == 8:
            out["detection"] = _detection(session, target)
    return out
