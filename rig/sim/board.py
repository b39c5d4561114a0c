"""A calibration board in the simulated world: static, or carried through the capture volume by an operator.

The board is a thin box whose front face carries the target's printed pattern, evaluated exactly at every ray
hit (``Target.sample`` of the hit's board coordinates, from its barycentrics); the renderer supersamples it
(``antialias=True``). The printed surface is the board frame's z = 0 plane; the box extends behind it.

Poses are ``T_world_board`` in the target's own board frame (Kalibr's for AprilGrids, OpenCV's for ChArUco, see
``calibration.targets``), so ``corners_world(t)`` are the exact ground truth of what a detector should find.

A carried board follows seeded keyframes joined by minimum-jerk moves (position and rotation, C2-smooth, at
rest at each keyframe). The operator walks around inside the ring of cameras, lap after lap: for each camera
in ring order, one pose square to it (tilt under 10 degrees), a few tilted ones (up to ``max_tilt_deg``), then
one facing between it and the next camera so that neighbours share views; at varied distances, heights, rolls
and speeds, holding still now and then. A lap takes roughly 5-8 s per camera: give ``duration_s`` at least one.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Annotated, Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, model_validator
from scipy.spatial.transform import Rotation

from calibration.targets import AprilGridTarget, CharucoTarget, Target
from calibration.transforms import make_T, rotation_about
from rig.errors import SimulationError
from rig.sim.scene import F32, I32, MeshFrame

log = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]
Vec3 = tuple[float, float, float]
Range = tuple[float, float]

_FROZEN = ConfigDict(extra="forbid", frozen=True)


class StaticBoardMotion(BaseModel):
    """A board that does not move: lying on the floor (the default) or standing on a stand."""

    model_config = _FROZEN

    kind: Literal["static"] = Field("static", description="Motion type discriminator.")
    centre_m: Vec3 = Field(
        (0.0, 0.0, 0.006),
        description="World position of the printed face's centre, metres (default: a 5 mm board lying on the floor).",
    )
    facing: Vec3 = Field(
        (0.0, 0.0, 1.0),
        description="World direction the printed face looks towards (need not be unit length).",
    )
    roll_deg: float = Field(
        0.0,
        description="Turn about the facing direction, degrees, from 'board top up' (top towards +y if flat).",
    )

    @model_validator(mode="after")
    def _nonzero_facing(self) -> StaticBoardMotion:
        if np.linalg.norm(self.facing) < 1e-9:
            raise ValueError("facing must be a non-zero direction, e.g. [0, 0, 1] for a board lying face up")
        return self


class CarriedBoardMotion(BaseModel):
    """A board carried through the capture volume, facing the cameras in turn (seeded, reproducible)."""

    model_config = _FROZEN

    kind: Literal["carried"] = Field("carried", description="Motion type discriminator.")
    seed: int = Field(0, description="Seed of the trajectory; the same seed gives the same trajectory.")
    duration_s: float = Field(
        90.0, gt=0, description="Length of the trajectory; afterwards the board stays put."
    )
    aim_at_m: tuple[Vec3, ...] | None = Field(
        None,
        description="World points the board faces in turn, taken in order of azimuth (camera positions); "
        "None: the rig's camera positions, given when the board is built.",
    )
    volume_radius_m: float | None = Field(
        None,
        gt=0,
        description="The board centre stays within this horizontal distance of the origin; "
        "None: 0.6 m inside the nearest aim point.",
    )
    height_range_m: Range = Field((0.6, 1.9), description="Heights of the board centre, metres.")
    distance_range_m: Range | None = Field(
        None,
        description="Distances from the board centre to the point it faces, metres; None: from the board's "
        "size L and smallest printed feature b (a tag bit): max(0.5, L) to max(1.2 L, 300 b), so that bits stay "
        "about 3 px wide on a 1280 px wide, 70 degree camera.",
    )
    view_cone_deg: float = Field(
        25.0,
        gt=0,
        lt=90,
        description="How far off the aim point's line to the stage centre the board may be.",
    )
    max_tilt_deg: float = Field(
        55.0,
        ge=0,
        lt=85,
        description="Largest angle between the board normal and the direction to its aim point.",
    )
    max_roll_deg: float = Field(45.0, ge=0, le=180, description="Largest turn of the board about its normal.")
    speed_range_m_s: Range = Field((0.1, 1.0), description="Mean speeds of the moves between poses, m/s.")
    max_turn_rate_deg_s: float = Field(90.0, gt=0, description="Largest mean turn rate of a move, degrees/s.")
    min_move_s: float = Field(0.6, gt=0, description="Shortest move between two poses, seconds.")
    poses_per_camera: tuple[int, int] = Field(
        (1, 3),
        description="Poses aimed at each camera per lap (the first square to it, the others tilted); "
        "then one pose between it and the next camera.",
    )
    between_poses: int = Field(
        1, ge=0, le=10, description="Poses per lap facing between two neighbouring cameras (seen by both)."
    )
    between_tilt_deg: float | None = Field(
        None,
        ge=0,
        lt=85,
        description="Largest tilt of those shared poses; None: max_tilt_deg. Small values keep the board "
        "readable by both cameras (cameras 90 degrees apart see a square shared pose at 45 degrees each).",
    )
    hold_probability: float = Field(0.4, ge=0, le=1, description="Chance the operator holds still at a pose.")
    hold_range_s: Range = Field((0.5, 2.0), description="How long a hold lasts, seconds.")

    @model_validator(mode="after")
    def _ordered_ranges(self) -> CarriedBoardMotion:
        for name in (
            "height_range_m",
            "distance_range_m",
            "speed_range_m_s",
            "poses_per_camera",
            "hold_range_s",
        ):
            value = getattr(self, name)
            if value is None:
                continue
            lo, hi = value
            if not 0 <= lo <= hi:
                raise ValueError(f"{name} must be [low, high] with 0 <= low <= high, got [{lo}, {hi}]")
        if self.speed_range_m_s[0] <= 0:
            raise ValueError("speed_range_m_s must be positive")
        if self.poses_per_camera[0] < 1:
            raise ValueError("poses_per_camera must be at least 1 (the pose square to the camera)")
        return self


BoardMotionConfig = Annotated[StaticBoardMotion | CarriedBoardMotion, Field(discriminator="kind")]
BOARD_MOTION_ADAPTER: TypeAdapter[StaticBoardMotion | CarriedBoardMotion] = TypeAdapter(BoardMotionConfig)


class CalibrationBoardConfig(BaseModel):
    """A simulated calibration board: which target, how it moves, what it is made of."""

    model_config = _FROZEN

    name: str = Field("board", description="Object name in the world (and in the ground truth).")
    target: Target = Field(..., description="The printed target (a configs/targets/*.yaml entry, inline).")
    motion: BoardMotionConfig = Field(default_factory=StaticBoardMotion, description="Static or carried.")
    black_albedo: float = Field(0.03, ge=0, le=1, description="Linear albedo of the ink.")
    white_albedo: float = Field(0.85, ge=0, le=1, description="Linear albedo of the paper.")
    back_albedo: float = Field(
        0.5, ge=0, le=1, description="Linear albedo of the back and edges of the board."
    )
    thickness_m: float = Field(0.005, gt=0, description="Board thickness, metres (behind the printed face).")


# -- trajectories -----------------------------------------------------------------------------------------
def face_rotation(facing: npt.ArrayLike, roll_deg: float = 0.0) -> F64:
    """R_world_face (3, 3) of a board facing ``facing``: face x right, y up (as upright as possible), z = facing."""
    z = np.asarray(facing, dtype=np.float64)
    z = z / np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0])
    y = up - z * (up @ z)
    if np.linalg.norm(y) < 1e-6:  # lying flat or face down: the board's top points along +y
        y = np.array([0.0, 1.0, 0.0]) - z * z[1]
    y /= np.linalg.norm(y)
    R = np.stack([np.cross(y, z), y, z], axis=1)
    return rotation_about(z, np.deg2rad(roll_deg)) @ R


def _min_jerk(tau: F64) -> F64:
    tau = np.clip(tau, 0.0, 1.0)
    return np.asarray(tau**3 * (10.0 + tau * (-15.0 + 6.0 * tau)), dtype=np.float64)


@dataclass(frozen=True, slots=True)
class PoseTrajectory:
    """Piecewise minimum-jerk moves between keyframe poses of the board's face frame (vectorized in t)."""

    times_s: F64  # (K,) keyframe times, increasing; segment k runs from times_s[k] to times_s[k + 1]
    positions_m: F64  # (K, 3) face-frame origin in the world
    rotations: Rotation  # (K,) R_world_face
    rel_rotvec: F64 = field(init=False, repr=False)  # (K - 1, 3) rotation of each segment, face frame

    def __post_init__(self) -> None:
        if len(self.times_s) < 2 or np.any(np.diff(self.times_s) < 0):
            raise SimulationError("a pose trajectory needs at least two keyframes at non-decreasing times")
        rel = self.rotations[:-1].inv() * self.rotations[1:]
        object.__setattr__(self, "rel_rotvec", rel.as_rotvec())

    @classmethod
    def constant(cls, position_m: npt.ArrayLike, R_world_face: npt.ArrayLike) -> PoseTrajectory:
        p = np.asarray(position_m, dtype=np.float64).reshape(1, 3)
        R = Rotation.from_matrix(np.asarray(R_world_face, dtype=np.float64)[None])
        return cls(np.array([0.0, 1.0]), np.repeat(p, 2, axis=0), R.concatenate([R, R]))

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1])

    def at(self, t_s: npt.ArrayLike) -> tuple[F64, F64]:
        """Positions (T, 3) and rotations R_world_face (T, 3, 3) at times (T,) (clamped to the keyframes)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        k = np.clip(np.searchsorted(self.times_s, t, side="right") - 1, 0, len(self.times_s) - 2)
        t0, t1 = self.times_s[k], self.times_s[k + 1]
        s = _min_jerk((t - t0) / np.maximum(t1 - t0, 1e-12))
        p = self.positions_m[k] + s[:, None] * (self.positions_m[k + 1] - self.positions_m[k])
        R = self.rotations[k] * Rotation.from_rotvec(s[:, None] * self.rel_rotvec[k])
        return p, R.as_matrix()


def _ring_order(points: F64) -> F64:
    return points[np.argsort(np.arctan2(points[:, 1], points[:, 0]))]


def _aim_point(ring: F64, phase: float) -> F64:
    """A point on the closed polyline through the ring's aim points; phase counts aim points (wraps)."""
    n = len(ring)
    i = int(np.floor(phase)) % n
    f = phase - np.floor(phase)
    return np.asarray((1.0 - f) * ring[i] + f * ring[(i + 1) % n], dtype=np.float64)


def carried_trajectory(
    cfg: CarriedBoardMotion,
    aim_points_m: npt.ArrayLike,
    board_size_m: tuple[float, float],
    smallest_feature_m: float,
) -> tuple[PoseTrajectory, tuple[tuple[float, float], ...]]:
    """Keyframes of an operator carrying the board; returns the trajectory and the held-still intervals."""
    ring = _ring_order(np.asarray(aim_points_m, dtype=np.float64).reshape(-1, 3))
    if len(ring) == 0:
        raise SimulationError("a carried board needs at least one point to face: set aim_at_m or add cameras")
    radius = cfg.volume_radius_m
    if radius is None:
        radius = float(np.min(np.linalg.norm(ring[:, :2], axis=1))) - 0.6
        if radius < 0.3:
            raise SimulationError(
                "the aim points are too close to the stage centre to walk inside them: set volume_radius_m"
            )
    rng = np.random.default_rng(cfg.seed)
    z_lo, z_hi = cfg.height_range_m
    half_diag = 0.5 * float(np.hypot(*board_size_m))
    z_lo = max(z_lo, half_diag + 0.1)  # keep the board's corners off the floor however it is turned
    if z_lo > z_hi:
        raise SimulationError(
            f"a {board_size_m[0]:.2f} m board does not fit height_range_m {cfg.height_range_m}"
        )
    size = max(board_size_m)
    distance_range = cfg.distance_range_m or (max(0.5, size), max(1.2 * size, 300.0 * smallest_feature_m))
    cos_cone = np.cos(np.deg2rad(cfg.view_cone_deg))
    stage_centre = np.array([0.0, 0.0, 0.5 * (z_lo + z_hi)])

    def pose(phase: float, tilt_range_deg: Range) -> tuple[F64, F64]:
        aim = _aim_point(ring, phase)
        # candidate positions in the volume; keep those in the aimed camera's view, at a drawn distance
        m = 512
        r = radius * np.sqrt(rng.random(m))
        a = rng.uniform(0.0, 2 * np.pi, m)
        cand = np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(z_lo, z_hi, m)], axis=1)
        axis = stage_centre - aim
        axis /= np.linalg.norm(axis)
        rel = cand - aim
        dist = np.linalg.norm(rel, axis=1)
        in_cone = (rel @ axis) / np.maximum(dist, 1e-9) >= cos_cone
        want = rng.uniform(*distance_range)
        score = np.abs(dist - want) + np.where(in_cone, 0.0, 10.0)
        p = cand[int(np.argmin(score))]
        # face the aim point, tilt about a random in-plane axis, then roll about the new normal
        n = aim - p
        n /= np.linalg.norm(n)
        R = face_rotation(n)
        phi = rng.uniform(0.0, 2 * np.pi)
        tilt_axis = R[:, 0] * np.cos(phi) + R[:, 1] * np.sin(phi)
        R = rotation_about(tilt_axis, np.deg2rad(rng.uniform(*tilt_range_deg))) @ R
        R = face_rotation(R[:, 2], rng.uniform(-cfg.max_roll_deg, cfg.max_roll_deg))
        return p, R

    def plan() -> Iterator[tuple[float, Range]]:
        """Aim phases and tilt ranges, lap after lap: each camera squarely, then tilted, then towards the next."""
        square = (0.0, min(10.0, cfg.max_tilt_deg))
        tilted = (square[1], cfg.max_tilt_deg)
        lo, hi = cfg.poses_per_camera
        cam = int(rng.integers(len(ring)))
        while True:
            yield cam + rng.uniform(-0.05, 0.05), square
            for _ in range(int(rng.integers(lo, hi + 1)) - 1):
                yield cam + rng.uniform(-0.35, 0.35), tilted
            shared = (0.0, cfg.max_tilt_deg if cfg.between_tilt_deg is None else cfg.between_tilt_deg)
            for _ in range(cfg.between_poses):
                yield cam + 0.5 + rng.uniform(-0.1, 0.1), shared  # seen by two neighbours
            cam += 1

    steps = plan()
    p, R = pose(*next(steps))
    times, positions, rotations = [0.0], [p], [R]
    holds: list[tuple[float, float]] = []
    t = 0.0
    while t < cfg.duration_s:
        if rng.random() < cfg.hold_probability or (not holds and len(times) >= 3):
            hold = float(rng.uniform(*cfg.hold_range_s))
            holds.append((t, t + hold))
            t += hold
            times.append(t)
            positions.append(positions[-1])
            rotations.append(rotations[-1])
        p, R = pose(*next(steps))
        dist = float(np.linalg.norm(p - positions[-1]))
        angle = float(np.linalg.norm(Rotation.from_matrix(rotations[-1].T @ R).as_rotvec()))
        duration = max(
            dist / rng.uniform(*cfg.speed_range_m_s),
            np.rad2deg(angle) / cfg.max_turn_rate_deg_s,
            cfg.min_move_s,
        )
        t += duration
        times.append(t)
        positions.append(p)
        rotations.append(R)
    if len(times) < 3 * len(ring):
        log.warning(
            "carried board trajectory of %.0f s is too short to face all %d cameras: raise duration_s",
            cfg.duration_s,
            len(ring),
        )
    traj = PoseTrajectory(
        np.asarray(times), np.asarray(positions), Rotation.from_matrix(np.asarray(rotations))
    )
    return traj, tuple(holds)


# -- the board ------------------------------------------------------------------------------------------------
class CalibrationBoard:
    """A printed target on a thin board, as a ``SceneObject`` with exact ground truth."""

    def __init__(
        self,
        target: AprilGridTarget | CharucoTarget,
        motion: StaticBoardMotion | CarriedBoardMotion | None = None,
        *,
        name: str = "board",
        camera_positions_m: npt.ArrayLike | None = None,
        black_albedo: float = 0.03,
        white_albedo: float = 0.85,
        back_albedo: float = 0.5,
        thickness_m: float = 0.005,
    ) -> None:
        self.name = name
        self.target = target
        self.motion = motion if motion is not None else StaticBoardMotion()
        self.black_albedo, self.white_albedo, self.back_albedo = black_albedo, white_albedo, back_albedo
        # board frame -> face frame (origin at the outline centre, x right, y up, z out of the print)
        R_face_board = target.R_board_face.T
        self.T_face_board = make_T(R_face_board, -R_face_board @ target.centre_m)
        self.held_intervals_s: tuple[tuple[float, float], ...] = ()
        if isinstance(self.motion, StaticBoardMotion):
            R = face_rotation(self.motion.facing, self.motion.roll_deg)
            self.trajectory = PoseTrajectory.constant(self.motion.centre_m, R)
        else:
            aim = self.motion.aim_at_m if self.motion.aim_at_m is not None else camera_positions_m
            if aim is None:
                raise SimulationError(
                    f"carried board '{name}' has nothing to face: set motion.aim_at_m or build the board with "
                    "the rig's camera positions"
                )
            self.trajectory, self.held_intervals_s = carried_trajectory(
                self.motion, aim, target.size_m, target.smallest_feature_m
            )
        self._build_mesh(thickness_m)

    @classmethod
    def from_config(
        cls, cfg: CalibrationBoardConfig, camera_positions_m: npt.ArrayLike | None = None
    ) -> CalibrationBoard:
        return cls(
            cfg.target,
            cfg.motion,
            name=cfg.name,
            camera_positions_m=camera_positions_m,
            black_albedo=cfg.black_albedo,
            white_albedo=cfg.white_albedo,
            back_albedo=cfg.back_albedo,
            thickness_m=cfg.thickness_m,
        )

    def _build_mesh(self, thickness_m: float) -> None:
        w, h = self.target.size_m
        quad = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
        front = np.concatenate([quad, np.zeros((4, 1))], axis=1)
        back = np.concatenate([quad, np.full((4, 1), -thickness_m)], axis=1)
        self._vertices_face = np.concatenate([front, back])  # (8, 3)
        tris = [[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6]]  # front (print, normal +z), back
        for a in range(4):
            b = (a + 1) % 4
            tris += [[a, a + 4, b + 4], [a, b + 4, b]]  # edges
        self._triangles = np.asarray(tris, dtype=np.int32)
        # board-frame xy of every vertex (only the front ones are sampled)
        T_board_face = np.linalg.inv(self.T_face_board)
        self._vertex_board_xy = (self._vertices_face @ T_board_face[:3, :3].T + T_board_face[:3, 3])[:, :2]

    # -- ground truth ---------------------------------------------------------------------------------------
    def T_world_face(self, t_s: float) -> F64:
        """Pose (4, 4) of the face frame (outline centre, x right, y up, z out of the print)."""
        p, R = self.trajectory.at(t_s)
        return make_T(R[0], p[0])

    def T_world_board(self, t_s: float) -> F64:
        """Pose (4, 4) of the target's board frame at time ``t_s``: maps board points to world points."""
        return self.T_world_face(t_s) @ self.T_face_board

    def T_world_board_many(self, t_s: npt.ArrayLike) -> F64:
        """Poses (T, 4, 4) at many times, vectorized."""
        p, R = self.trajectory.at(t_s)
        T = np.zeros((len(p), 4, 4))
        T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, p, 1.0
        return np.asarray(T @ self.T_face_board, dtype=np.float64)

    def corners_world(self, t_s: float) -> tuple[npt.NDArray[np.int32], F64]:
        """Ids (N,) and world positions (N, 3) of every target corner at time ``t_s``."""
        T = self.T_world_board(t_s)
        pts = self.target.corner_points_m @ T[:3, :3].T + T[:3, 3]
        return np.asarray(self.target.corner_ids, dtype=np.int32), np.asarray(pts, dtype=np.float64)

    def is_held_still(self, t_s: float) -> bool:
        """True while the board does not move (always for a static board)."""
        if isinstance(self.motion, StaticBoardMotion):
            return True
        return any(a <= t_s <= b for a, b in self.held_intervals_s)

    # -- rendering ------------------------------------------------------------------------------------------
    def albedo(self, tri: I32, uv: F32) -> F32:
        """Linear RGB (K, 3): the printed pattern on the front triangles (0, 1), the back colour elsewhere."""
        out = np.full((tri.shape[0], 3), self.back_albedo, dtype=np.float32)
        front = tri < 2
        if np.any(front):
            intensity = self.target.sample(self.board_xy_at_hits(tri[front], uv[front]))
            grey = self.black_albedo + (self.white_albedo - self.black_albedo) * intensity
            out[front] = grey.astype(np.float32)[:, None]
        return out

    def board_xy_at_hits(self, tri: I32, uv: F32) -> F64:
        """Board-frame xy (K, 2) of hits on the front face (barycentric interpolation, exact for a plane)."""
        corners = self._triangles[tri]
        w0 = (1.0 - uv[:, 0].astype(np.float64) - uv[:, 1])[:, None]
        xy = self._vertex_board_xy
        out = w0 * xy[corners[:, 0]] + uv[:, :1] * xy[corners[:, 1]] + uv[:, 1:2] * xy[corners[:, 2]]
        return np.asarray(out, dtype=np.float64)

    def mesh_at(self, t_s: float) -> MeshFrame:
        T = self.T_world_face(t_s)
        vertices = (self._vertices_face @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        return MeshFrame(self.name, vertices, self._triangles, self.albedo, antialias=True)


def board_from_config(
    cfg: CalibrationBoardConfig, camera_positions_m: Sequence[Vec3] | npt.ArrayLike | None = None
) -> CalibrationBoard:
    """Builds a board from its config; a carried board without aim points faces ``camera_positions_m``."""
    return CalibrationBoard.from_config(cfg, camera_positions_m)
