"""Global bundle adjustment with pyceres: camera poses, board poses and (optionally) intrinsics.

One residual block per observation (one camera, one view: all its corners at once), with analytic Jacobians
computed in numpy, so Python is called once per camera and view, never per corner. Ceres applies a loss
function to a whole block, so the robust loss (Huber or Cauchy) is applied per corner inside the block: each
corner's 2-vector e becomes ``sqrt(rho(|e|^2) / |e|^2) e``, whose squared norm is exactly ``rho`` (with the
exact Jacobian of that rescaling), so Ceres minimises the robust cost itself.

Outliers: after each solve, corners whose error exceeds ``reject_sigma`` robust standard deviations (from the
median error, Rayleigh-distributed for Gaussian pixel noise) are masked out and the problem is solved again,
until no corner is rejected or ``max_rounds`` is reached.

Parameters: poses are 6-vectors (rotation vector, translation); cameras ``T_cam_ref`` (the reference camera
held constant: the gauge), boards ``T_ref_board``; intrinsics ``[fx, fy, cx, cy, *dist]``.

Unsynchronised cameras (``time_offsets``): when observations carry frame times, each camera gets one clock
offset ``d_c`` (seconds; the reference camera's is 0), and the board of view v is seen by camera c at
``tau = (frame_time - view_time) + d_c`` after the view's instant, moved by the view's motion
(``X' = Rot(tau w + tau^2/2 dw) X + tau u + tau^2/2 du`` in the board frame: velocities and their rates from a
quadratic through the board poses of the views just before and after it in time, refreshed after every round;
the rounds go on until the offsets settle). Webcams stamp frames on arrival, so a per-camera latency is common;
``frame_jitter_s`` adds each frame's own correction ``j_cv`` to tau (arrival jitter), with a Gaussian prior
residual ``j_cv / sigma``: only differences between cameras that share a view are observable, the prior
keeps the rest at zero.

Intrinsics priors (``priors``): a camera whose factory calibration is known gets a Gaussian prior residual
``(p - p0) / sigma`` per parameter, so a session with few views cannot drag it to an unphysical optimum.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

from calibration._ceres import pyceres
from calibration.errors import CalibrationError
from calibration.models import Intrinsics, project_params
from calibration.observations import Observation
from calibration.transforms import invert_T, make_T

log = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]
LossName = Literal["huber", "cauchy", "none"]


# -- rotations ----------------------------------------------------------------------------------------------
def _skew3(w: F64) -> F64:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def rotvec_to_R(w: F64) -> F64:
    th = float(np.sqrt(w @ w))
    K = _skew3(w)
    if th < 1e-10:
        return np.asarray(np.eye(3) + K, dtype=np.float64)
    return np.asarray(
        np.eye(3) + np.sin(th) / th * K + (1.0 - np.cos(th)) / th**2 * (K @ K), dtype=np.float64
    )


def right_jacobian(w: F64) -> F64:
    """J_r(w): R(w + dw) ~ R(w) exp(J_r(w) dw)."""
    th = float(np.sqrt(w @ w))
    K = _skew3(w)
    if th < 1e-6:
        return np.asarray(np.eye(3) - 0.5 * K + (K @ K) / 6.0, dtype=np.float64)
    return np.asarray(
        np.eye(3) - (1.0 - np.cos(th)) / th**2 * K + (th - np.sin(th)) / th**3 * (K @ K), dtype=np.float64
    )


def _cross_matrix_times(a: F64, B: F64) -> F64:
    """[a_n]_x @ B for points a (N, 3) and one matrix B (3, K): (N, 3, K)."""
    return np.asarray(np.cross(a[:, None, :], B.T[None, :, :]).transpose(0, 2, 1), dtype=np.float64)


def pose_to_vec(T: F64) -> F64:
    from scipy.spatial.transform import Rotation

    return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]]).astype(np.float64)


def vec_to_pose(v: F64) -> F64:
    return make_T(rotvec_to_R(v[:3]), v[3:6])


# -- robust loss per corner ---------------------------------------------------------------------------------
def _robust_scale(s: F64, loss: LossName, c: float) -> tuple[F64, F64]:
    """g(s) = sqrt(rho(s) / s) and dg/ds for squared errors s (px^2)."""
    c2 = c * c
    if loss == "none":
        return np.ones_like(s), np.zeros_like(s)
    tiny = s < 1e-12
    ss = np.where(tiny, 1e-12, s)
    if loss == "huber":
        rho = np.where(ss <= c2, ss, 2.0 * c * np.sqrt(ss) - c2)
        drho = np.where(ss <= c2, 1.0, c / np.sqrt(ss))
    else:  # cauchy
        rho = c2 * np.log1p(ss / c2)
        drho = 1.0 / (1.0 + ss / c2)
    g = np.sqrt(rho / ss)
    dg = (drho * ss - rho) / (2.0 * ss * ss * g)
    g = np.where(tiny, 1.0, g)
    dg = np.where(tiny, 0.0 if loss == "huber" else -1.0 / (4.0 * c2), dg)
    return g, dg


class ViewCost(pyceres.CostFunction):  # type: ignore[misc]
    """Reprojection errors of all corners of one observation: params (camera pose, board pose, intrinsics)."""

    def __init__(
        self, intr: Intrinsics, board_pts: F64, pixels: F64, loss: LossName, scale_px: float,
        dt_s: float | None = None, jitter: bool = False,
    ) -> None:  # fmt: skip
        super().__init__()
        self.model, self.width, self.height = intr.model, intr.width, intr.height
        self.n_intr = intr.n_params
        self.board_pts = np.ascontiguousarray(board_pts, dtype=np.float64)
        self.pixels = np.ascontiguousarray(pixels, dtype=np.float64)
        self.mask = np.ones(len(pixels), dtype=bool)
        self.loss: LossName = loss
        self.scale_px = scale_px
        self.set_num_residuals(2 * len(pixels))
        # with a frame time: a 4th block (the camera's clock offset, s), with jitter a 5th (this frame's own
        # time correction, s), and the view's board velocity
        self.dt_s = dt_s
        self.w, self.u, self.dw, self.du = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)
        timed = [1] if dt_s is not None else []
        self.set_parameter_block_sizes([6, 6, self.n_intr] + timed + (timed if jitter else []))

    def moved_points(self, offset: F64 | None, jitter: F64 | None = None) -> tuple[F64, F64 | None]:
        """Board points at this camera's instant (N, 3) and their derivative by the offset (N, 3)."""
        if self.dt_s is None or offset is None:
            return self.board_pts, None
        tau = self.dt_s + float(offset[0]) + (float(jitter[0]) if jitter is not None else 0.0)
        theta = tau * (self.w + 0.5 * tau * self.dw)
        rotated = self.board_pts @ rotvec_to_R(theta).T
        # d/dtau R(theta) X = (J_l(theta) dtheta/dtau) x R(theta) X, with J_l(theta) = J_r(-theta)
        omega = right_jacobian(-theta) @ (self.w + tau * self.dw)
        return rotated + tau * (self.u + 0.5 * tau * self.du), np.cross(
            omega, rotated
        ) + self.u + tau * self.du

    def raw_errors(
        self, cam: F64, board: F64, intr_p: F64, offset: F64 | None = None, jitter: F64 | None = None
    ) -> F64:
        """Unmasked, un-robustified pixel errors (N, 2)."""
        Rb, Rc = rotvec_to_R(board[:3]), rotvec_to_R(cam[:3])
        Xb, _d = self.moved_points(offset, jitter)
        Xc = (Xb @ Rb.T + board[3:]) @ Rc.T + cam[3:]
        uv, _jp, _jk = project_params(self.model, np.asarray(intr_p, dtype=np.float64), Xc, want_jac=False)
        return np.asarray(uv - self.pixels, dtype=np.float64)

    def Evaluate(self, parameters: list[F64], residuals: F64, jacobians: list[F64 | None] | None) -> bool:
        cam, board, intr_p = parameters[0], parameters[1], parameters[2]
        if not (intr_p[0] > 0 and intr_p[1] > 0):
            return False
        Rb, Rc = rotvec_to_R(board[:3]), rotvec_to_R(cam[:3])
        Xb, dXb = self.moved_points(
            parameters[3] if len(parameters) > 3 else None, parameters[4] if len(parameters) > 4 else None
        )
        Xw = Xb @ Rb.T + board[3:]
        Xc = Xw @ Rc.T + cam[3:]
        if np.any(Xc[:, 2] <= 1e-6):
            return False
        want = jacobians is not None and any(j is not None for j in jacobians)
        uv, Jp, Jk = project_params(self.model, intr_p, Xc, want_jac=want)
        e = (uv - self.pixels) * self.mask[:, None]
        s = np.sum(e * e, axis=1)
        g, dg = _robust_scale(s, self.loss, self.scale_px)
        residuals[:] = (e * g[:, None]).ravel()
        if not want or jacobians is None:
            return True
        m = self.mask[:, None, None].astype(np.float64)
        all_quadratic = self.loss == "none" or (self.loss == "huber" and bool(np.all(s <= self.scale_px**2)))

        def robust(J: F64) -> F64:  # (N, 2, P) d e / d x -> d (g e) / d x
            J = J * m
            if all_quadratic:
                return J
            eJ = np.matmul(e[:, None, :], J)[:, 0, :]  # e^T J
            return np.asarray(
                g[:, None, None] * J + (2.0 * dg)[:, None, None] * e[:, :, None] * eJ[:, None, :]
            )

        n = len(self.pixels)
        assert Jp is not None and Jk is not None  # want
        if jacobians[0] is not None or jacobians[1] is not None:
            Jx = np.empty((n, 3, 12))  # d X_c / d (camera pose, board pose)
            Jx[:, :, 0:3] = -(Rc @ _cross_matrix_times(Xw, right_jacobian(cam[:3])))
            Jx[:, :, 3:6] = np.eye(3)
            Jx[:, :, 6:9] = -((Rc @ Rb) @ _cross_matrix_times(Xb, right_jacobian(board[:3])))
            Jx[:, :, 9:12] = Rc
            Jpose = robust(np.matmul(Jp, Jx))
            if jacobians[0] is not None:
                jacobians[0][:] = Jpose[:, :, :6].ravel()
            if jacobians[1] is not None:
                jacobians[1][:] = Jpose[:, :, 6:].ravel()
        if jacobians[2] is not None:
            jacobians[2][:] = robust(Jk).ravel()
        if len(jacobians) > 3 and dXb is not None and any(j is not None for j in jacobians[3:]):
            Jt = robust(
                np.matmul(Jp, (dXb @ (Rc @ Rb).T)[:, :, None])
            ).ravel()  # (N, 2, 1): offset, jitter alike
            for j in jacobians[3:]:
                if j is not None:
                    j[:] = Jt
        return True


class PriorCost(pyceres.CostFunction):  # type: ignore[misc]
    """Gaussian prior on one parameter block: residuals (p - mean) / sigma."""

    def __init__(self, mean: F64, sigma: F64) -> None:
        super().__init__()
        self.mean, self.inv = np.asarray(mean, dtype=np.float64), 1.0 / np.asarray(sigma, dtype=np.float64)
        self.set_num_residuals(self.mean.size)
        self.set_parameter_block_sizes([self.mean.size])

    def Evaluate(self, parameters: list[F64], residuals: F64, jacobians: list[F64 | None] | None) -> bool:
        residuals[:] = (parameters[0] - self.mean) * self.inv
        if jacobians is not None and jacobians[0] is not None:
            jacobians[0][:] = np.diag(self.inv).ravel()
        return True


def view_velocities(
    T_ref_board: dict[int, F64], view_time: dict[int, float]
) -> dict[int, tuple[F64, F64, F64, F64]]:
    """Each view's board motion in its board frame: angular velocity w (rad/s), velocity u (m/s) and their rates
    (rad/s^2, m/s^2), from a quadratic through the neighbouring views' poses (velocity only with one neighbour)."""
    from scipy.spatial.transform import Rotation

    out: dict[int, tuple[F64, F64, F64, F64]] = {}
    zero = np.zeros(3)
    order = sorted((v for v in T_ref_board if v in view_time), key=lambda v: (view_time[v], v))
    gaps = np.diff([view_time[v] for v in order])
    max_gap = 3.0 * float(np.median(gaps[gaps > 0])) if np.any(gaps > 0) else 0.0
    for i, v in enumerate(order):  # neighbours: the views just before and after in time (every n-th set kept)
        T = T_ref_board[v]
        steps = []
        for n in order[max(i - 1, 0) : i] + order[i + 1 : i + 2]:
            if 0.0 < abs(view_time[n] - view_time[v]) <= max_gap:
                rel = invert_T(T) @ T_ref_board[n]
                d = np.concatenate([Rotation.from_matrix(rel[:3, :3]).as_rotvec(), rel[:3, 3]])
                steps.append((view_time[n] - view_time[v], d))
        if len(steps) == 2:  # d(t) = t x + t^2 / 2 y through both neighbours
            (t1, d1), (t2, d2) = steps
            A = np.array([[t1, 0.5 * t1 * t1], [t2, 0.5 * t2 * t2]])
            x, y = np.linalg.solve(A, np.stack([d1, d2]))
            out[v] = (x[:3], x[3:], y[:3], y[3:])
        elif steps:
            t1, d1 = steps[0]
            out[v] = (d1[:3] / t1, d1[3:] / t1, zero, zero)
    return out


@dataclass
class BundleOptions:
    optimise_intrinsics: bool = True
    loss: LossName = "huber"
    loss_scale_px: float = 1.0
    reject_sigma: float = 5.0
    min_reject_px: float = 0.5
    max_rounds: int = 4
    settle_fraction: float = 0.001  # stop the rounds when fewer than this share of corners was just rejected
    max_iterations: int = 50
    fix_intrinsics_of: set[str] = field(default_factory=set)
    fixed_params: tuple[int, ...] = ()  # intrinsic parameter indices held (e.g. (8,): k3 of pinhole-radtan)
    time_offsets: bool = False  # per-camera clock offsets, for observations with frame times (see above)
    max_offset_s: float = 0.1
    max_time_rounds: int = 10  # rounds allowed while the clock offsets still move
    offset_settle_s: float = 2e-4  # ... by more than this
    frame_jitter_s: float | None = (
        None  # with time_offsets: each frame's own time correction, this prior sigma
    )
    priors: dict[str, tuple[F64, F64]] = field(default_factory=dict)  # camera -> (mean, sigma) of its params


@dataclass
class BundleResult:
    T_ref_cam: dict[str, F64]
    T_ref_board: dict[int, F64]
    intrinsics: dict[str, Intrinsics]
    errors: dict[tuple[str, int], F64]  # (camera, view) -> (N, 2) final pixel errors
    inlier: dict[tuple[str, int], npt.NDArray[np.bool_]]
    rounds: int
    rejected: int
    converged: bool
    message: str
    iterations: int
    initial_cost: float
    final_cost: float
    time_offsets_s: dict[str, float] = field(default_factory=dict)  # per camera, when estimated
    frame_jitter_s: dict[tuple[str, int], float] = field(
        default_factory=dict
    )  # (camera, view), when estimated


def bundle_adjust(
    observations: list[Observation],
    board_points: dict[tuple[str, int], F64],
    intrinsics: dict[str, Intrinsics],
    T_ref_cam: dict[str, F64],
    T_ref_board: dict[int, F64],
    reference: str,
    options: BundleOptions | None = None,
) -> BundleResult:
    """Refines everything jointly; the reference camera's pose is held fixed (gauge)."""
    opt = options or BundleOptions()
    cam_p = {c: pose_to_vec(invert_T(T)) for c, T in T_ref_cam.items()}  # T_cam_ref
    board_p = {v: pose_to_vec(T) for v, T in T_ref_board.items()}
    intr_p = {c: i.params.copy() for c, i in intrinsics.items()}
    timed = opt.time_offsets and all(np.isfinite(o.time_s) for o in observations)
    view_time = _view_times(observations) if timed else {}
    offset_p = {c: np.zeros(1) for c in cam_p} if timed else {}
    jitter_sigma = opt.frame_jitter_s if timed else None
    jitter_p: dict[tuple[str, int], F64] = {}
    problem = pyceres.Problem()
    costs: list[tuple[Observation, ViewCost]] = []
    for o in observations:
        if o.view not in board_p or o.camera_id not in cam_p:
            continue
        dt = o.time_s - view_time[o.view] if timed else None
        cost = ViewCost(intrinsics[o.camera_id], board_points[(o.camera_id, o.view)], o.pixels, opt.loss,
                        opt.loss_scale_px, dt, jitter=jitter_sigma is not None)  # fmt: skip
        blocks = [cam_p[o.camera_id], board_p[o.view], intr_p[o.camera_id]]
        if timed:
            blocks.append(offset_p[o.camera_id])
        if jitter_sigma is not None:
            jitter_p[(o.camera_id, o.view)] = j = np.zeros(1)
            blocks.append(j)
            problem.add_residual_block(PriorCost(np.zeros(1), np.array([jitter_sigma])), None, [j])
        problem.add_residual_block(cost, None, blocks)
        costs.append((o, cost))
    if not costs:
        raise CalibrationError("nothing to adjust: no observation has both a camera and a board pose")
    problem.set_parameter_block_constant(cam_p[reference])
    for c, p in intr_p.items():
        if not opt.optimise_intrinsics or c in opt.fix_intrinsics_of:
            problem.set_parameter_block_constant(p)
        else:
            if c in opt.priors:
                p_mean, p_sigma = opt.priors[c]
                keep = np.ones(p.size, dtype=bool)
                keep[list(opt.fixed_params)] = False
                problem.add_residual_block(PriorCost(p_mean, np.where(keep, p_sigma, 1.0)), None, [p])
            if opt.fixed_params:
                problem.set_manifold(p, pyceres.SubsetManifold(p.size, list(opt.fixed_params)))
    for c, p in offset_p.items():
        if c == reference:
            problem.set_parameter_block_constant(p)
        else:
            problem.set_parameter_lower_bound(p, 0, -opt.max_offset_s)
            problem.set_parameter_upper_bound(p, 0, opt.max_offset_s)

    def refresh_velocities() -> None:
        vel = view_velocities({v: vec_to_pose(b) for v, b in board_p.items()}, view_time)
        for o, cost in costs:
            cost.w, cost.u, cost.dw, cost.du = vel.get(o.view, (np.zeros(3),) * 4)

    def errors_of(o: Observation, cost: ViewCost) -> F64:
        return cost.raw_errors(
            cam_p[o.camera_id], board_p[o.view], intr_p[o.camera_id], offset_p.get(o.camera_id),
            jitter_p.get((o.camera_id, o.view)),
        )  # fmt: skip

    so = pyceres.SolverOptions()
    so.linear_solver_type = pyceres.LinearSolverType.DENSE_SCHUR
    so.max_num_iterations = opt.max_iterations
    so.function_tolerance = 1e-7
    so.gradient_tolerance = 1e-12
    so.parameter_tolerance = 1e-10
    so.minimizer_progress_to_stdout = False
    so.num_threads = 2
    rounds = rejected = iterations = 0
    converged, message, initial_cost, final_cost = False, "", float("nan"), float("nan")
    # with clock offsets the views' velocities come from the board poses being solved: each round refreshes them,
    # and the rounds go on (up to max_time_rounds) until the offsets settle
    last_offsets = {c: float("inf") for c in offset_p}
    for rounds in range(1, max(opt.max_rounds, opt.max_time_rounds if timed else 0) + 1):
        if timed:
            refresh_velocities()
        summary = pyceres.SolverSummary()
        pyceres.solve(so, problem, summary)
        iterations += summary.num_successful_steps + summary.num_unsuccessful_steps
        if rounds == 1:
            initial_cost = float(summary.initial_cost)
        final_cost = float(summary.final_cost)
        converged = summary.termination_type == pyceres.TerminationType.CONVERGENCE
        message = str(summary.message)
        errs = [errors_of(o, cost) for o, cost in costs]
        norms = np.concatenate(
            [np.linalg.norm(e, axis=1)[cost.mask] for e, (_o, cost) in zip(errs, costs, strict=True)]
        )
        sigma = float(np.median(norms)) / 1.1774 if norms.size else 0.0  # Rayleigh median = 1.1774 sigma
        thresh = max(opt.reject_sigma * sigma, opt.min_reject_px)
        new = 0
        for e, (_o, cost) in zip(errs, costs, strict=True):
            bad = cost.mask & (np.linalg.norm(e, axis=1) > thresh)
            if bad.any():
                cost.mask &= ~bad
                new += int(bad.sum())
        rejected += new
        log.info("bundle round %d: cost %.4g -> %.4g, %d corners rejected (> %.2f px)", rounds,
                 summary.initial_cost, summary.final_cost, new, thresh)  # fmt: skip
        moved = max((abs(float(p[0]) - last_offsets[c]) for c, p in offset_p.items()), default=0.0)
        last_offsets = {c: float(p[0]) for c, p in offset_p.items()}
        settled = new <= opt.settle_fraction * norms.size  # nothing (or a handful) left to reject
        if moved <= opt.offset_settle_s and (settled or rounds >= opt.max_rounds):  # no offsets: moved = 0
            break
    errors: dict[tuple[str, int], F64] = {}
    inlier: dict[tuple[str, int], npt.NDArray[np.bool_]] = {}
    for o, cost in costs:
        key = (o.camera_id, o.view)
        errors[key] = errors_of(o, cost)
        inlier[key] = cost.mask.copy()
    return BundleResult(
        T_ref_cam={c: invert_T(vec_to_pose(p)) for c, p in cam_p.items()},
        T_ref_board={v: vec_to_pose(p) for v, p in board_p.items()},
        intrinsics={
            c: Intrinsics.from_params(intrinsics[c].model, intrinsics[c].width, intrinsics[c].height, p)
            for c, p in intr_p.items()
        },
        errors=errors,
        inlier=inlier,
        rounds=rounds,
        rejected=rejected,
        converged=converged,
        message=message,
        iterations=iterations,
        initial_cost=initial_cost,
        final_cost=final_cost,
        time_offsets_s={c: float(p[0]) for c, p in offset_p.items()},
        frame_jitter_s={k: float(p[0]) for k, p in jitter_p.items()},
    )


def _view_times(observations: list[Observation]) -> dict[int, float]:
    """Each view's instant: the mean frame time of the cameras that saw the board in it."""
    acc: dict[int, list[float]] = {}
    for o in observations:
        acc.setdefault(o.view, []).append(o.time_s)
    return {v: float(np.mean(t)) for v, t in acc.items()}
