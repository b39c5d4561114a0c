"""The calibration pipeline: observations -> intrinsics -> graph check -> initialisation -> bundle adjustment.

``solve(obs, target, options)`` returns a ``CalibrationResult`` with every camera's intrinsics and
``T_world_cam``, the per-view board poses, quality figures and diagnostics. The gauge is the reference camera
(``options.reference``, default the first) unless ``options.world`` names a view where the board lies on the
floor, which then defines the world (see ``worldframe``).

Failures say why before or instead of a silent bad result: a disconnected camera graph is reported before
solving (``DisconnectedGraphError``), and a solve whose residuals stay large raises ``SolveError`` naming the
cameras and their worst views; a merely poor camera is listed in ``result.warnings``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from calibration.bundle import BundleOptions, BundleResult, LossName, bundle_adjust
from calibration.errors import CalibrationError
from calibration.graph import CoVisibility, check_connected
from calibration.init import InitialGuess, frame_shifts, initialise
from calibration.intrinsics import IntrinsicsResult, calibrate_camera
from calibration.models import CameraModelName, Intrinsics
from calibration.observations import ObservationSet
from calibration.quality import ReprojectionStats, board_distance_errors_mm, reprojection_stats
from calibration.targets import AprilGridTarget, CharucoTarget
from calibration.worldframe import WorldFrameSpec, world_from_floor_board

log = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]


class SolveError(CalibrationError):
    """The solve did not reach a usable calibration; the message names the cameras and residuals."""


@dataclass
class SolveOptions:
    model: CameraModelName = "pinhole-radtan"
    optimise_intrinsics: bool = True
    fix_k3: bool = False  # pinhole-radtan with k3 = 0 (Kalibr's radtan, ROS plumb_bob with 4 terms)
    factory: dict[str, Intrinsics] = field(default_factory=dict)  # device calibrations to start from
    factory_prior: bool = True  # start the BA from them and keep them as a Gaussian prior (sigmas below)
    factory_sigma_f: float = 0.01  # focal lengths, relative
    factory_sigma_c_px: float = 10.0  # principal point
    factory_sigma_dist: float = 0.02  # each distortion coefficient
    fixed_intrinsics: dict[str, Intrinsics] = field(default_factory=dict)  # known, not estimated
    reference: str | None = None
    world: WorldFrameSpec | None = None
    loss: LossName = "huber"
    loss_scale_px: float = 1.0
    reject_sigma: float = 5.0
    max_rounds: int = 4
    min_views: int = 3
    max_intrinsic_views: int = 40
    fail_rms_px: float = 5.0  # any camera above this: SolveError
    warn_rms_px: float = 1.0  # above this, or 3x the rig's median: a warning
    time_offsets: bool = False  # per-camera clock offsets from the frame times (bundle.py), when all have one
    fix_frame_shifts: bool = (
        False  # relabel a camera whose frames are a whole sync set off (init.frame_shifts)
    )
    frame_jitter_ms: float | None = (
        None  # with time_offsets: each frame's own time correction (prior sigma, ms)
    )
    frame_shift_gain: float = 2.0  # ... when its poses agree this many times better at that shift


@dataclass
class CalibrationResult:
    target: AprilGridTarget | CharucoTarget
    camera_ids: list[str]
    reference: str
    intrinsics: dict[str, Intrinsics]
    T_world_cam: dict[str, F64]
    T_world_board: dict[int, F64]
    reprojection: dict[str, ReprojectionStats]
    board_distance_mm: dict[str, dict[str, float]]  # "all" and per camera: rmse, median_abs, p95_abs
    covisibility: CoVisibility
    intrinsics_init: dict[str, IntrinsicsResult]
    bundle: BundleResult
    init: InitialGuess
    world_from: str
    warnings: list[str]
    timings_s: dict[str, float]
    observations: ObservationSet
    model: CameraModelName
    time_offsets_s: dict[str, float] = field(default_factory=dict)  # per camera, when estimated

    def overall(self) -> dict[str, float]:
        errs = [e for e in self.bundle.errors.values()]
        masks = [self.bundle.inlier[k] for k in self.bundle.errors]
        norms = np.concatenate([np.linalg.norm(e, axis=1)[m] for e, m in zip(errs, masks, strict=True)])
        return {
            "rms_px": float(np.sqrt(np.mean(norms**2))),
            "median_px": float(np.median(norms)),
            "p95_px": float(np.percentile(norms, 95)),
            "n_points": int(norms.size),
            "n_rejected": int(self.bundle.rejected),
        }


def _distance_summary(err: F64) -> dict[str, float]:
    if err.size == 0:
        return {
            "rmse_mm": float("nan"),
            "median_abs_mm": float("nan"),
            "p95_abs_mm": float("nan"),
            "n_pairs": 0,
        }
    a = np.abs(err)
    return {
        "rmse_mm": float(np.sqrt(np.mean(err**2))),
        "median_abs_mm": float(np.median(a)),
        "p95_abs_mm": float(np.percentile(a, 95)),
        "n_pairs": int(err.size),
    }


def solve(
    obs: ObservationSet, target: AprilGridTarget | CharucoTarget, options: SolveOptions | None = None
) -> CalibrationResult:
    """Calibrates every camera of ``obs`` (intrinsics and extrinsics) from its views of ``target``."""
    opt = options or SolveOptions()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    if opt.reference is not None and opt.reference not in obs.camera_ids:
        raise CalibrationError(f"reference camera {opt.reference!r} is not among {', '.join(obs.camera_ids)}")
    ref = opt.reference or obs.camera_ids[0]
    _check_time_options(obs, opt)
    cov = check_connected(obs, min_views=opt.min_views)
    timings["graph"] = time.perf_counter() - t0
    # intrinsics
    t = time.perf_counter()
    intr_init: dict[str, IntrinsicsResult] = {}
    for cid in obs.camera_ids:
        if cid in opt.fixed_intrinsics:
            known = opt.fixed_intrinsics[cid].with_model(opt.model)
            intr_init[cid] = IntrinsicsResult(cid, known, float("nan"), 0, "fixed")
            continue
        intr_init[cid] = calibrate_camera(
            cid, obs.by_camera(cid), target, obs.image_sizes[cid], opt.model,
            factory=opt.factory.get(cid), max_views=opt.max_intrinsic_views, fix_k3=opt.fix_k3,
        )  # fmt: skip
        if cid in opt.factory and opt.factory_prior:
            intr_init[cid] = _start_within_prior(intr_init[cid], opt.factory[cid], opt)
    intrinsics = {c: r.intrinsics for c, r in intr_init.items()}
    timings["intrinsics"] = time.perf_counter() - t
    shifted: dict[str, int] = {}
    if opt.fix_frame_shifts:
        obs, shifted = _fix_frame_shifts(obs, intrinsics, target, opt.frame_shift_gain)
    # initialisation
    t = time.perf_counter()
    guess = initialise(obs, intrinsics, target, cov, reference=ref)
    timings["init"] = time.perf_counter() - t
    # bundle adjustment: extrinsics first (intrinsics fixed), then everything
    t = time.perf_counter()
    board_pts = {(o.camera_id, o.view): target.board_points(o.corner_ids) for o in obs.observations}
    fixed = set(opt.fixed_intrinsics)
    timed = opt.time_offsets and _has_times(obs)
    priors = {
        c: _factory_prior(opt.factory[c].with_model(opt.model), opt)
        for c in opt.factory
        if opt.factory_prior and c in intrinsics and c not in fixed
    }
    stage1 = bundle_adjust(
        obs.observations, board_pts, intrinsics, guess.T_ref_cam, guess.T_ref_board, ref,
        BundleOptions(optimise_intrinsics=False, loss=opt.loss, loss_scale_px=max(opt.loss_scale_px, 2.0),
                      max_rounds=1, max_iterations=30),
    )  # fmt: skip
    _check_consistency(stage1, obs.camera_ids, opt)
    result = bundle_adjust(
        obs.observations, board_pts, stage1.intrinsics, stage1.T_ref_cam, stage1.T_ref_board, ref,
        BundleOptions(optimise_intrinsics=opt.optimise_intrinsics, loss=opt.loss, loss_scale_px=opt.loss_scale_px,
                      reject_sigma=opt.reject_sigma, max_rounds=opt.max_rounds, fix_intrinsics_of=fixed,
                      fixed_params=(8,) if opt.fix_k3 and opt.model == "pinhole-radtan" else (),
                      time_offsets=timed, priors=priors,
                      frame_jitter_s=None if opt.frame_jitter_ms is None else opt.frame_jitter_ms / 1000.0),
    )  # fmt: skip
    timings["bundle"] = time.perf_counter() - t
    stats = {c: reprojection_stats(result.errors, result.inlier, c) for c in obs.camera_ids}
    warnings = _diagnose(stats, result, opt)
    warnings += [
        f"{c}: its clock offset ran to the {1000 * MAX_OFFSET_S:.0f} ms bound ({1000 * d:+.0f} ms): its frames are "
        "probably whole sync sets off in the sync table (try fix_frame_shifts / --fix-frame-shifts, on every "
        "sync set: not with --every)"
        for c, d in result.time_offsets_s.items()
        if abs(d) >= 0.98 * MAX_OFFSET_S
    ]
    warnings += [
        f"{c}: its frames are {abs(s)} sync set(s) {'late' if s < 0 else 'early'} in the sync table (its board "
        f"poses agree with the other cameras' only when moved {s:+d}): relabelled; fix the sync table / trigger"
        for c, s in shifted.items()
    ]
    # world frame
    T_world_ref = np.eye(4)
    world_from = f"camera {ref}"
    if opt.world is not None:
        if opt.world.view not in result.T_ref_board:
            raise CalibrationError(
                f"view {opt.world.view} (the floor board) has no board pose: no camera saw the board there; "
                f"views with a pose: {_ranges(sorted(result.T_ref_board))}"
            )
        centres = np.stack([T[:3, 3] for T in result.T_ref_cam.values()])
        T_world_ref = world_from_floor_board(result.T_ref_board[opt.world.view], target, opt.world, centres)
        world_from = f"floor board in view {opt.world.view} (origin: {opt.world.origin})"
    T_world_cam = {c: T_world_ref @ result.T_ref_cam[c] for c in obs.camera_ids}
    T_world_board = {v: T_world_ref @ T for v, T in result.T_ref_board.items()}
    # physical check
    inl_obs = [o for o in obs.observations if (o.camera_id, o.view) in result.inlier]
    all_err, per_cam = board_distance_errors_mm(inl_obs, result.intrinsics, result.T_ref_cam, target)
    dist = {"all": _distance_summary(all_err)}
    dist.update({c: _distance_summary(per_cam.get(c, np.zeros(0))) for c in obs.camera_ids})
    timings["total"] = time.perf_counter() - t0
    return CalibrationResult(
        target=target, camera_ids=list(obs.camera_ids), reference=ref, intrinsics=result.intrinsics, T_world_cam=T_world_cam,
        T_world_board=T_world_board, reprojection=stats, board_distance_mm=dist, covisibility=cov,
        intrinsics_init=intr_init, bundle=result, init=guess, world_from=world_from, warnings=warnings,
        timings_s=timings, observations=obs, model=opt.model, time_offsets_s=result.time_offsets_s,
    )  # fmt: skip


def _fix_frame_shifts(
    obs: ObservationSet,
    intrinsics: dict[str, Intrinsics],
    target: AprilGridTarget | CharucoTarget,
    gain: float,
) -> tuple[ObservationSet, dict[str, int]]:
    """Observations with each camera found a whole sync set off moved to the views it belongs to."""
    scores = frame_shifts(obs, intrinsics, target)
    shifted: dict[str, int] = {}
    for c, sc in scores.items():
        zero = sc[0][0]
        best = min((s for s in sc if s != 0 and np.isfinite(sc[s][0])), key=lambda s: sc[s][0], default=None)
        if best is not None and np.isfinite(zero) and sc[best][1] >= 3 and sc[best][0] * gain < zero:
            shifted[c] = best
    if not shifted or len(shifted) == len(obs.camera_ids):
        return obs, {}
    period = 0.0
    vt: dict[int, list[float]] = {}
    for o in obs.observations:
        vt.setdefault(o.view, []).append(o.time_s)
    views = sorted(vt)
    if len(views) > 1 and all(np.isfinite(o.time_s) for o in obs.observations):
        period = float(np.median(np.diff([np.mean(vt[v]) for v in views]) / np.diff(views)))
    moved = [
        replace(o, view=o.view + shifted[o.camera_id], time_s=o.time_s + shifted[o.camera_id] * period)
        if o.camera_id in shifted else o
        for o in obs.observations
    ]  # fmt: skip
    log.warning("frame shifts found (camera: sync sets): %s", shifted)
    return ObservationSet(list(obs.camera_ids), dict(obs.image_sizes), moved), shifted


MAX_OFFSET_S = BundleOptions().max_offset_s


def _check_time_options(obs: ObservationSet, opt: SolveOptions) -> None:
    if opt.frame_jitter_ms is not None and not opt.time_offsets:
        raise CalibrationError(
            "a frame jitter (--frame-jitter-ms) refines the frame times of free-running cameras: it needs "
            "their clock offsets (--time-offsets) too"
        )
    missing = sum(not np.isfinite(o.time_s) for o in obs.observations)
    if opt.time_offsets and missing:
        raise CalibrationError(
            f"clock offsets (--time-offsets) need a time for every frame; {missing} of "
            f"{len(obs.observations)} observations have none (a sync table without a frame_time column, or a "
            "take): add the column (seconds), or drop --time-offsets"
        )


def _has_times(obs: ObservationSet) -> bool:
    """Every observation has a frame time and some view was seen by two cameras at different times."""
    if not obs.observations or not all(np.isfinite(o.time_s) for o in obs.observations):
        return False
    times: dict[int, set[float]] = {}
    for o in obs.observations:
        times.setdefault(o.view, set()).add(o.time_s)
    return any(len(t) > 1 for t in times.values())


def _start_within_prior(found: IntrinsicsResult, factory: Intrinsics, opt: SolveOptions) -> IntrinsicsResult:
    """The calibrated start, or the factory calibration where the former strays beyond 3 prior sigmas."""
    mean, sigma = _factory_prior(factory.with_model(opt.model), opt)
    dev = np.abs(found.intrinsics.params - mean) / sigma
    if opt.fix_k3 and opt.model == "pinhole-radtan":
        dev[8] = 0.0
    if found.source == "factory" or float(dev.max()) <= 3.0:
        return found
    start = mean.copy()
    if opt.fix_k3 and opt.model == "pinhole-radtan":
        start[8] = 0.0
    log.info("%s: calibrated intrinsics %.0f sigmas from the factory's: starting from the factory's",
             found.camera_id, float(dev.max()))  # fmt: skip
    intr = Intrinsics.from_params(opt.model, factory.width, factory.height, start)
    return IntrinsicsResult(found.camera_id, intr, found.rms_px, found.views_used, "factory")


def _factory_prior(intr: Intrinsics, opt: SolveOptions) -> tuple[F64, F64]:
    """Mean and sigma of a factory calibration's parameters ``[fx, fy, cx, cy, *dist]``."""
    p = intr.params
    sigma = np.full(p.size, opt.factory_sigma_dist)
    sigma[:2] = opt.factory_sigma_f * np.abs(p[:2])
    sigma[2:4] = opt.factory_sigma_c_px
    return p.copy(), sigma


def _ranges(values: list[int]) -> str:
    if not values:
        return "none"
    return f"{values[0]}..{values[-1]} ({len(values)} views)"


def _worst_views(result: BundleResult, cid: str, k: int = 3) -> str:
    rms = []
    for (c, v), e in result.errors.items():
        if c == cid:
            m = result.inlier[(c, v)]
            n = np.linalg.norm(e, axis=1)
            rms.append((float(np.sqrt(np.mean(n[m] ** 2))) if m.any() else float(np.sqrt(np.mean(n**2))), v))
    rms.sort(reverse=True)
    return ", ".join(f"view {v}: {r:.2f} px" for r, v in rms[:k])


def _check_consistency(stage1: BundleResult, cams: list[str], opt: SolveOptions) -> None:
    """After the extrinsics-only pass: a camera whose corners disagree with everyone else's is named."""
    med = {}
    for c in cams:
        e = [np.linalg.norm(v, axis=1) for (cc, _v), v in stage1.errors.items() if cc == c]
        if e:
            med[c] = float(np.median(np.concatenate(e)))
    if len(med) < 3:
        return
    for c, m in med.items():
        others = float(np.median([v for k, v in med.items() if k != c]))
        if m > max(opt.fail_rms_px, 5.0 * others):
            raise SolveError(
                f"{c}'s corners disagree with the other cameras: median error {m:.1f} px after fitting the "
                f"poses, against {others:.2f} px for the rest (worst {_worst_views(stage1, c)}). Its frames "
                f"are probably not from the same instants as the others' (check the sync table / trigger "
                f"wiring of {c}), or its lens model or target size is wrong"
            )


def _diagnose(stats: dict[str, ReprojectionStats], result: BundleResult, opt: SolveOptions) -> list[str]:
    rms = {c: s.rms_px for c, s in stats.items() if np.isfinite(s.rms_px)}
    bad = {c: r for c, r in rms.items() if r > opt.fail_rms_px}
    if bad:
        detail = "; ".join(f"{c}: RMS {r:.2f} px (worst {_worst_views(result, c)})" for c, r in bad.items())
        raise SolveError(
            f"the solve did not converge to a usable calibration ({result.message.strip() or 'no message'}): "
            f"{detail}. Check that the target file matches the printed board (size, rows/columns), that the "
            "frames of each sync set were taken at the same instant, and that the lens model fits "
            "(--model pinhole-radtan8 or fisheye for wide lenses)"
        )
    for c, n in stats.items():
        total = n.n_points + n.n_rejected
        if total and n.n_rejected > 0.5 * total:
            raise SolveError(
                f"{c}: {n.n_rejected} of {total} corners rejected as outliers: its observations do not fit the "
                "others; check its synchronisation and its detections (worst " + _worst_views(result, c) + ")"
            )
    warnings: list[str] = []
    if not result.converged:
        warnings.append(f"bundle adjustment stopped before convergence: {result.message.strip()}")
    med = float(np.median(list(rms.values()))) if rms else 0.0
    for c, r in rms.items():
        if r > opt.warn_rms_px or (len(rms) > 2 and r > 3.0 * med):
            warnings.append(
                f"{c}: reprojection RMS {r:.2f} px (rig median {med:.2f} px); worst {_worst_views(result, c)}: "
                "check its focus and motion blur, or drop those views"
            )
        n = stats[c]
        if opt.optimise_intrinsics and n.n_views < 10:
            warnings.append(
                f"{c}: only {n.n_views} views of the target: its intrinsics and pose are poorly constrained; "
                "show it the board more often (near and far, tilted, in every part of the image)"
            )
        if n.n_points and n.n_rejected > 0.05 * (n.n_points + n.n_rejected):
            warnings.append(f"{c}: {n.n_rejected} corners ({100 * n.n_rejected / (n.n_points + n.n_rejected):.0f} %) "
                            "rejected as outliers: look for misdetections or unsynchronised frames")  # fmt: skip
    return warnings
