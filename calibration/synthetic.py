"""Synthetic calibration sessions with exact ground truth: a ring of cameras, a board moved through it.

The true corners are projected through the true camera models and Gaussian pixel noise of a known sigma is
added, so tests and benchmarks can check the solver's accuracy and its reprojection figures against the noise
that was injected. Rendered takes (``rig sim take --scenario calibration``) check the whole pipeline with
detection; this checks the solver alone, precisely.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from calibration.models import Intrinsics
from calibration.observations import Observation, ObservationSet
from calibration.targets import AprilGridTarget, CharucoTarget
from calibration.transforms import apply_T, invert_T, look_at_T_world_cam, make_T, rotation_about

F64 = npt.NDArray[np.float64]


@dataclass
class SyntheticSession:
    observations: ObservationSet
    intrinsics: dict[str, Intrinsics]
    T_world_cam: dict[str, F64]
    T_world_board: dict[int, F64]
    noise_px: float


def ring_rig(
    n_cameras: int,
    *,
    radius_m: float = 2.4,
    heights_m: tuple[float, ...] = (1.3,),
    width: int = 1280,
    height: int = 800,
    hfov_deg: float = 80.0,
    dist: tuple[float, ...] = (-0.08, 0.02, 0.0005, -0.0003, 0.0),
    model: str = "pinhole-radtan",
) -> tuple[dict[str, Intrinsics], dict[str, F64]]:
    """Cameras every 360/n degrees on a ring, looking at the centre at 0.95 m (like configs/rigs/sim-*cam)."""
    f = 0.5 * width / np.tan(np.deg2rad(hfov_deg) / 2.0)
    intr, poses = {}, {}
    for i in range(n_cameras):
        a = -np.pi / 2 + 2 * np.pi * i / n_cameras
        pos = (radius_m * np.cos(a), radius_m * np.sin(a), heights_m[i % len(heights_m)])
        cid = f"cam{i}"
        poses[cid] = look_at_T_world_cam(pos, (0.0, 0.0, 0.95))
        intr[cid] = Intrinsics.from_params(
            model,
            width,
            height,
            [
                f * (1 + 0.01 * i),
                f * (1 + 0.01 * i),
                (width - 1) / 2 + 3 * i,
                (height - 1) / 2 - 2 * i,
                *dist,
            ],
        )
    return intr, poses


def board_trajectory(
    target: AprilGridTarget | CharucoTarget,
    T_world_cam: dict[str, F64],
    n_views: int,
    *,
    seed: int = 0,
    max_tilt_deg: float = 45.0,
) -> dict[int, F64]:
    """Board poses facing the cameras in turn (and between neighbours), at varied distance, tilt and roll."""
    rng = np.random.default_rng(seed)
    cams = list(T_world_cam)
    centres = np.stack([T_world_cam[c][:3, 3] for c in cams])
    out: dict[int, F64] = {}
    for v in range(n_views):
        k = v % (2 * len(cams))
        a, b = centres[(k // 2) % len(cams)], centres[((k + 1) // 2) % len(cams)]
        aim = 0.5 * (a + b) if k % 2 else a
        d = rng.uniform(0.8, 1.9)
        direction = np.array([-aim[0], -aim[1], 0.0])
        direction /= np.linalg.norm(direction)
        centre = aim + d * direction + rng.normal(0.0, 0.15, 3)
        centre[2] = rng.uniform(0.7, 1.8)
        normal = aim - centre
        normal /= np.linalg.norm(normal)
        tilt_axis = np.cross(normal, rng.normal(size=3))
        tilt_axis /= np.linalg.norm(tilt_axis)
        normal = rotation_about(tilt_axis, np.deg2rad(rng.uniform(0, max_tilt_deg))) @ normal
        # face frame: z = normal (out of print), y roughly up, rolled
        up = np.array([0.0, 0.0, 1.0])
        x = np.cross(up, normal)
        x /= np.linalg.norm(x)
        y = np.cross(normal, x)
        R_world_face = np.stack([x, y, normal], axis=1) @ rotation_about(
            (0, 0, 1), np.deg2rad(rng.uniform(-40, 40))
        )
        R_world_board = R_world_face @ target.R_board_face.T
        t = centre - R_world_board @ target.centre_m
        out[v] = make_T(R_world_board, t)
    return out


def synthesize(
    target: AprilGridTarget | CharucoTarget,
    intrinsics: dict[str, Intrinsics],
    T_world_cam: dict[str, F64],
    T_world_board: dict[int, F64],
    *,
    noise_px: float = 0.3,
    seed: int = 0,
    min_corners: int = 8,
    max_view_angle_deg: float = 70.0,
) -> SyntheticSession:
    """Noisy observations of the board poses by every camera that sees the printed face."""
    rng = np.random.default_rng(seed)
    pts_b = target.corner_points_m
    face_normal_b = target.R_board_face[:, 2]  # out of the print, board frame
    obs: list[Observation] = []
    for v, T_wb in T_world_board.items():
        for cid, T_wc in T_world_cam.items():
            T_cb = invert_T(T_wc) @ T_wb
            pc = apply_T(T_cb, pts_b)
            n_c = T_cb[:3, :3] @ face_normal_b
            view_dir = -(T_cb[:3, 3] + T_cb[:3, :3] @ target.centre_m)
            cosang = float(n_c @ view_dir / np.linalg.norm(view_dir))
            if cosang < np.cos(np.deg2rad(max_view_angle_deg)) or np.any(pc[:, 2] < 0.2):
                continue
            intr = intrinsics[cid]
            px = intr.project(pc)
            inside = (
                (px[:, 0] >= 2)
                & (px[:, 1] >= 2)
                & (px[:, 0] <= intr.width - 3)
                & (px[:, 1] <= intr.height - 3)
            )
            if inside.sum() < min_corners:
                continue
            noisy = px[inside] + rng.normal(0.0, noise_px, (int(inside.sum()), 2))
            obs.append(Observation(cid, v, target.corner_ids[inside].astype(np.int32), noisy))
    sizes = {c: (i.width, i.height) for c, i in intrinsics.items()}
    return SyntheticSession(
        ObservationSet(list(intrinsics), sizes, obs), intrinsics, T_world_cam, T_world_board, noise_px
    )


@dataclass
class UnsyncedSession:
    """A board moved continuously past free-running cameras; frame times as a webcam's sync table has them."""

    session: (
        SyntheticSession  # observations with time_s (stamps); T_world_board at each view's nominal instant
    )
    phase_s: dict[str, float]  # per camera: its exposure of view v is this long after the view's instant
    latency_s: dict[str, float]  # per camera: stamp - exposure, constant part
    jitter_s: dict[tuple[str, int], float]  # (camera, view): the stamp's random part
    board_at: Callable[[float], F64]  # the true T_world_board at any instant (s)


def unsynced_session(
    target: AprilGridTarget | CharucoTarget,
    intrinsics: dict[str, Intrinsics],
    T_world_cam: dict[str, F64],
    *,
    n_views: int,
    fps: float = 10.0,
    key_every_s: float = 2.0,
    phase_s: dict[str, float] | None = None,
    latency_s: dict[str, float] | None = None,
    jitter_sigma_s: float = 0.004,
    noise_px: float = 0.3,
    seed: int = 0,
) -> UnsyncedSession:
    """Views every 1/fps s of a board moving smoothly through ``board_trajectory``'s poses (a cubic spline in
    position, a rotation spline in orientation, one key pose every ``key_every_s``). Free-running cameras: camera c
    exposes view v at t_v + ``phase_s[c]`` and stamps it ``latency_s[c]`` plus N(0, jitter_sigma_s) later
    (frames stamped on arrival). ``session.T_world_board[v]`` is the board at t_v."""
    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import Rotation, RotationSpline

    rng = np.random.default_rng(seed + 1)
    n_keys = int(np.ceil(n_views / fps / key_every_s)) + 2
    keys = board_trajectory(target, T_world_cam, n_keys, seed=seed, max_tilt_deg=35.0)
    kt = np.arange(n_keys) * key_every_s
    rot = RotationSpline(kt, Rotation.from_matrix(np.stack([keys[k][:3, :3] for k in range(n_keys)])))
    pos = CubicSpline(kt, np.stack([keys[k][:3, 3] for k in range(n_keys)]))

    def pose_at(t: float) -> F64:
        return make_T(rot(t).as_matrix(), pos(t))

    lat = latency_s or {c: 0.0 for c in T_world_cam}
    phase = phase_s or {c: 0.0 for c in T_world_cam}
    t_view = {v: key_every_s + v / fps for v in range(n_views)}
    obs: list[Observation] = []
    jitter: dict[tuple[str, int], float] = {}
    for v, t in t_view.items():
        for i, cid in enumerate(T_world_cam):  # each camera sees the board where it is at its own exposure
            te = t + phase.get(cid, 0.0)
            one = synthesize(target, {cid: intrinsics[cid]}, {cid: T_world_cam[cid]}, {v: pose_at(te)},
                             noise_px=noise_px, seed=(seed * 100003 + v) * 64 + i)  # fmt: skip
            for o in one.observations.observations:
                jitter[(cid, v)] = j = float(rng.normal(0.0, jitter_sigma_s))
                obs.append(replace(o, time_s=te + lat.get(cid, 0.0) + j))
    sizes = {c: (i.width, i.height) for c, i in intrinsics.items()}
    session = SyntheticSession(
        ObservationSet(list(intrinsics), sizes, obs), intrinsics, T_world_cam,
        {v: pose_at(t) for v, t in t_view.items()}, noise_px,
    )  # fmt: skip
    return UnsyncedSession(session, dict(phase), dict(lat), jitter, pose_at)
