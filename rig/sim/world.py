"""The simulated world: stage, subjects and targets seen by a ring of simulated OAK-like RGB-D cameras.

``World.from_config(rig)`` builds everything a rig config describes. ``World.render(t)`` renders every
camera at one instant (one shared BVH) through the sensor models and returns frames with their ground truth.
Everything is seeded: the same config, seed and time give identical frames, whatever order cameras render in.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from calibration.camera import PinholeRadtan
from calibration.transforms import invert_T, look_at_T_world_cam
from rig.config import RigConfig, SimCameraConfig
from rig.sim.render import Lighting, RenderedView, SceneSnapshot, camera_rays
from rig.sim.scene import MeshFrame
from rig.sim.sensor import U8, U16, ColourSensorModel, StereoDepthModel
from rig.sim.stage import Backdrop, Floor

log = logging.getLogger(__name__)

#: instants closer than this share one snapshot of the moving geometry (see World._snapshot_at)
SNAPSHOT_QUANTUM_S = 1e-4
F64 = npt.NDArray[np.float64]


class MultiMeshObject(Protocol):
    """A world object made of several meshes (a dressed subject: body plus a loose garment)."""

    name: str

    def meshes_at(self, t_s: float) -> list[MeshFrame]: ...


class SingleMeshObject(Protocol):
    name: str

    def mesh_at(self, t_s: float) -> MeshFrame: ...


WorldObject = MultiMeshObject | SingleMeshObject


def meshes_of(obj: WorldObject, t_s: float) -> list[MeshFrame]:
    if hasattr(obj, "meshes_at"):
        return list(obj.meshes_at(t_s))
    return [obj.mesh_at(t_s)]


@dataclass(frozen=True, slots=True)
class SimCameraHead:
    """One simulated RGB-D camera: colour lens, depth aligned to it, stereo pair, sensors, pose."""

    camera_id: str
    index: int
    colour_camera: PinholeRadtan
    depth_camera: PinholeRadtan  # the colour lens at the depth resolution (depth is aligned to colour)
    T_world_cam: F64  # (4, 4) colour camera to world
    colour_sensor: ColourSensorModel
    depth_sensor: StereoDepthModel | None
    baseline_m: float

    @classmethod
    def from_config(cls, cfg: SimCameraConfig, index: int) -> SimCameraHead:
        res = cfg.colour.resolution
        w, h = res.width, res.height
        f = 0.5 * w / np.tan(np.deg2rad(cfg.lens.hfov_deg) / 2.0)
        ox, oy = cfg.lens.principal_offset_px
        colour = PinholeRadtan(w, h, f, f, (w - 1) / 2.0 + ox, (h - 1) / 2.0 + oy, cfg.lens.distortion)
        dres = cfg.depth.resolution
        depth_cam = colour.scaled(dres.width, dres.height)
        stereo_f = 0.5 * dres.width / np.tan(np.deg2rad(cfg.stereo.stereo_hfov_deg) / 2.0)
        depth_sensor = None
        if cfg.depth.enabled:
            depth_sensor = StereoDepthModel(
                baseline_m=cfg.stereo.baseline_m,
                stereo_focal_px=float(stereo_f),
                disparity_sigma_px=cfg.stereo.disparity_sigma_px,
                subpixel_fraction_bits=cfg.depth.subpixel_fraction_bits if cfg.depth.subpixel else 0,
                min_depth_m=cfg.depth.min_depth_mm / 1000.0,
                max_depth_m=cfg.depth.max_depth_mm / 1000.0,
                edge_hole_prob=cfg.stereo.edge_hole_prob,
                edge_flying_prob=cfg.stereo.edge_flying_prob,
                random_hole_prob=cfg.stereo.random_hole_prob,
                depth_scale=cfg.stereo.depth_error.scale,
                depth_bias_m=cfg.stereo.depth_error.bias_mm / 1000.0,
                depth_shift_px=cfg.stereo.depth_error.shift_px,
            )
        sensor = ColourSensorModel(exposure_us=cfg.exposure.exposure_us, iso=cfg.exposure.iso)
        T = look_at_T_world_cam(cfg.pose.position_m, cfg.pose.look_at_m, roll_deg=cfg.pose.roll_deg)
        return cls(cfg.id, index, colour, depth_cam, T, sensor, depth_sensor, cfg.stereo.baseline_m)

    @property
    def T_cam_world(self) -> F64:
        return invert_T(self.T_world_cam)

    def stereo_imager_positions(self) -> F64:
        """World positions (2, 3) of the left and right stereo imagers, either side of the colour camera."""
        R, c = self.T_world_cam[:3, :3], self.T_world_cam[:3, 3]
        half = 0.5 * self.baseline_m * R[:, 0]
        return np.stack([c - half, c + half])

    def gt_dict(self) -> dict[str, object]:
        return {
            "id": self.camera_id,
            "colour": self.colour_camera.to_dict(),
            "depth": self.depth_camera.to_dict(),
            "T_world_cam": self.T_world_cam.tolist(),
            "stereo_baseline_m": self.baseline_m,
            "depth_error": self.depth_error_dict(),
        }

    def depth_error_dict(self) -> dict[str, object]:
        """The depth calibration error injected into this camera (none: scale 1, bias 0, no shift)."""
        s = self.depth_sensor
        if s is None:
            return {"scale": 1.0, "bias_mm": 0.0, "shift_px": [0, 0]}
        return {
            "scale": s.depth_scale,
            "bias_mm": round(s.depth_bias_m * 1000.0, 6),
            "shift_px": list(s.depth_shift_px),
        }


@dataclass(frozen=True, slots=True)
class SensorFrame:
    """One camera's frame as the device would deliver it, with the truth behind it."""

    camera_id: str
    t_s: float  # true capture time (mid exposure), rig clock
    colour_bgr: U8  # (H, W, 3) uint8
    depth_mm: U16 | None  # (h, w) uint16 millimetres, 0 = invalid; aligned to colour
    z_true_m: npt.NDArray[np.float32] | None  # (h, w) noise-free z-depth, inf where empty
    subject_mask: npt.NDArray[np.bool_]  # (H, W) pixels that see the subject


@dataclass(frozen=True, slots=True)
class FrameSetTruth:
    """Ground truth of one instant: subject surface, targets, cameras."""

    t_s: float
    subject_meshes: tuple[MeshFrame, ...]
    target_poses: dict[str, F64] = field(default_factory=dict)  # name -> T_world_board (4, 4)
    target_corners_world: dict[str, tuple[npt.NDArray[np.int32], F64]] = field(default_factory=dict)


def _frame_seed(seed: int, camera_index: int, t_s: float) -> np.random.Generator:
    return np.random.default_rng([seed, camera_index, round(t_s * 1e6) & 0x7FFFFFFFFFFF])


class World:
    """The stage, its objects, and the cameras looking at it."""

    def __init__(
        self,
        cameras: Sequence[SimCameraHead],
        objects: Iterable[WorldObject],
        *,
        seed: int = 0,
        lighting: Lighting | None = None,
        motion_blur_samples: int = 1,
    ) -> None:
        self.cameras = tuple(cameras)
        self.objects = list(objects)
        self.seed = seed
        self.lighting = lighting or Lighting()
        self.motion_blur_samples = max(1, motion_blur_samples)
        self._static: SceneSnapshot | None = None
        self._lock = threading.Lock()
        self._snapshot_cache: tuple[int, list[MeshFrame], SceneSnapshot] | None = None
        self._static_cache: dict[str, tuple[RenderedView, RenderedView, npt.NDArray[np.bool_]]] = {}

    @classmethod
    def from_config(cls, rig: RigConfig, extra_objects: Iterable[WorldObject] = ()) -> World:
        sim_cams = [c for c in rig.cameras if isinstance(c, SimCameraConfig)]
        heads = [SimCameraHead.from_config(c, i) for i, c in enumerate(sim_cams)]
        stage = rig.sim.stage
        objects: list[WorldObject] = [Floor(stage.floor_size_m, seed=rig.sim.seed)]
        if stage.backdrop_radius_m > 0:
            objects.append(Backdrop(stage.backdrop_radius_m, stage.backdrop_height_m, seed=rig.sim.seed))
        objects.extend(extra_objects)
        lighting = Lighting(ambient=stage.lighting_ambient)
        return cls(heads, objects, seed=rig.sim.seed, lighting=lighting)

    def camera(self, camera_id: str) -> SimCameraHead:
        for cam in self.cameras:
            if cam.camera_id == camera_id:
                return cam
        raise KeyError(
            f"no simulated camera '{camera_id}'; cameras: {', '.join(c.camera_id for c in self.cameras)}"
        )

    def meshes_at(self, t_s: float) -> list[MeshFrame]:
        out: list[MeshFrame] = []
        for obj in self.objects:
            out.extend(meshes_of(obj, t_s))
        return out

    def truth_at(self, t_s: float, meshes: Sequence[MeshFrame] | None = None) -> FrameSetTruth:
        meshes = self.meshes_at(t_s) if meshes is None else meshes
        poses: dict[str, F64] = {}
        corners: dict[str, tuple[npt.NDArray[np.int32], F64]] = {}
        for obj in self.objects:
            pose_fn = getattr(obj, "T_world_board", None)
            if pose_fn is not None:
                poses[obj.name] = np.asarray(pose_fn(t_s), dtype=np.float64)
            corner_fn = getattr(obj, "corners_world", None)
            if corner_fn is not None:
                ids, pts = corner_fn(t_s)
                corners[obj.name] = (np.asarray(ids, dtype=np.int32), np.asarray(pts, dtype=np.float64))
        return FrameSetTruth(t_s, tuple(m for m in meshes if m.is_subject), poses, corners)

    def render(
        self, t_s: float, camera_ids: Sequence[str] | None = None, *, exposure_s: float | None = None
    ) -> tuple[dict[str, SensorFrame], FrameSetTruth]:
        """Renders the chosen cameras (all by default) at true time ``t_s`` (mid exposure).

        Static objects (the studio) are traced once per camera and cached; each instant re-traces only what
        moves and composites it in front of them by depth.
        """
        heads = self.cameras if camera_ids is None else tuple(self.camera(c) for c in camera_ids)
        meshes, snapshot = self._snapshot_at(t_s)
        blur_snapshots: list[SceneSnapshot] = []
        if self.motion_blur_samples > 1:
            span = (
                exposure_s
                if exposure_s is not None
                else max(h.colour_sensor.exposure_us for h in heads) * 1e-6
            )
            offsets = (np.arange(self.motion_blur_samples) + 0.5) / self.motion_blur_samples - 0.5
            blur_snapshots = [
                SceneSnapshot(self._dynamic_meshes(t_s + o * span), self.lighting) for o in offsets
            ]
        static_count = len(self._static_snapshot().meshes)
        subject_ids = np.array(
            [False] * static_count + [m.is_subject for m in snapshot.meshes] + [False], dtype=bool
        )
        frames = {
            h.camera_id: self._render_head(h, t_s, snapshot, blur_snapshots, subject_ids) for h in heads
        }
        return frames, self.truth_at(t_s, meshes)

    def _snapshot_at(self, t_s: float) -> tuple[list[MeshFrame], SceneSnapshot]:
        """All meshes and the moving geometry's BVH at ``t_s``, shared by cameras rendering the same instant.

        Instants closer than SNAPSHOT_QUANTUM_S share one snapshot: hardware-synced cameras expose within
        ~10 us of each other, and a body moving at 2 m/s moves 0.2 mm in 100 us.
        """
        key = round(t_s / SNAPSHOT_QUANTUM_S)
        with self._lock:
            cached = self._snapshot_cache
            if cached is not None and cached[0] == key:
                return cached[1], cached[2]
        t_q = key * SNAPSHOT_QUANTUM_S
        meshes = self.meshes_at(t_q)
        snapshot = SceneSnapshot([m for m in meshes if not self._mesh_is_static(m)], self.lighting)
        with self._lock:
            self._snapshot_cache = (key, meshes, snapshot)
        return meshes, snapshot

    def render_camera(self, camera_id: str, t_s: float) -> SensorFrame:
        """One camera at one instant (what a SimDevice's render function calls)."""
        frames, _ = self.render(t_s, [camera_id])
        return frames[camera_id]

    # -- static studio cache ------------------------------------------------------------------------------
    def _is_static(self, obj: WorldObject) -> bool:
        return bool(getattr(obj, "static", False))

    def _mesh_is_static(self, mesh: MeshFrame) -> bool:
        return mesh.name in self._static_snapshot().names

    def _dynamic_meshes(self, t_s: float) -> list[MeshFrame]:
        out: list[MeshFrame] = []
        for obj in self.objects:
            if not self._is_static(obj):
                out.extend(meshes_of(obj, t_s))
        return out

    def _static_snapshot(self) -> SceneSnapshot:
        if self._static is None:
            meshes = [m for obj in self.objects if self._is_static(obj) for m in meshes_of(obj, 0.0)]
            self._static = SceneSnapshot(meshes, self.lighting)
        return self._static

    def _static_views(self, head: SimCameraHead) -> tuple[RenderedView, RenderedView, npt.NDArray[np.bool_]]:
        """The studio from one camera: colour view, depth view, and stereo visibility of its surface."""
        cached = self._static_cache.get(head.camera_id)
        if cached is None:
            static = self._static_snapshot()
            colour = static.render(head.colour_camera, head.T_world_cam)
            depth = static.render(head.depth_camera, head.T_world_cam, colour=False)
            visible = self._stereo_visible(static, head, depth.z_m)
            cached = (colour, depth, visible)
            self._static_cache[head.camera_id] = cached
        return cached

    def _render_head(
        self,
        head: SimCameraHead,
        t_s: float,
        snapshot: SceneSnapshot,
        blur_snapshots: Sequence[SceneSnapshot],
        subject_ids: npt.NDArray[np.bool_],
    ) -> SensorFrame:
        rng = _frame_seed(self.seed, head.index, t_s)
        bg_colour, bg_depth, bg_visible = self._static_views(head)
        view = snapshot.render(head.colour_camera, head.T_world_cam, background=bg_colour)
        rgb = view.rgb
        if blur_snapshots:
            rgb = np.mean(
                [
                    s.render(head.colour_camera, head.T_world_cam, background=bg_colour).rgb
                    for s in blur_snapshots
                ],
                axis=0,
            )
        colour = head.colour_sensor.capture(rgb, rng)
        depth_mm = z_true = None
        if head.depth_sensor is not None:
            dview = snapshot.render(head.depth_camera, head.T_world_cam, colour=False, background=bg_depth)
            z_true = dview.z_m
            # stereo visibility: moving geometry is tested against moving geometry (the studio cannot hide a
            # subject inside it); studio pixels keep their cached studio visibility and may be hidden by movers
            moving = dview.object_index >= len(bg_depth.names)
            near_movers = snapshot.footprint(
                head.depth_camera,
                head.T_world_cam,
                shadow_px_m=head.depth_sensor.stereo_focal_px * head.baseline_m,
            )
            visible = self._stereo_visible(snapshot, head, dview.z_m, near_movers)
            visible &= moving | bg_visible
            depth_mm = head.depth_sensor.measure(dview.z_m, visible, rng)
        mask = subject_ids[view.object_index]
        return SensorFrame(head.camera_id, t_s, colour, depth_mm, z_true, mask)

    @staticmethod
    def _stereo_visible(
        snapshot: SceneSnapshot,
        head: SimCameraHead,
        z_m: npt.NDArray[np.float32],
        pixels: npt.NDArray[np.intp] | None = None,
    ) -> npt.NDArray[np.bool_]:
        """A depth pixel is measurable only where both stereo imagers see its surface point.

        ``pixels`` limits the occlusion tests to those flat indices (others count as visible): the pixels
        near moving geometry, outside which it cannot shadow anything.
        """
        finite = np.isfinite(z_m)
        visible = finite.copy()
        idx = np.flatnonzero(finite.ravel())
        if pixels is not None:
            idx = np.intersect1d(idx, pixels, assume_unique=True)
        if idx.size == 0:
            return visible
        rays = camera_rays(head.depth_camera).reshape(-1, 3)[idx]
        p_cam = rays * z_m.ravel()[idx, None]
        R, c = head.T_world_cam[:3, :3], head.T_world_cam[:3, 3]
        p_world = (p_cam @ R.T + c).astype(np.float32)
        ok = np.ones(idx.size, dtype=bool)
        for imager in head.stereo_imager_positions():
            origins = np.broadcast_to(imager.astype(np.float32), p_world.shape)
            ok &= ~snapshot.occluded(origins, p_world)
        visible.ravel()[idx] = ok
        return visible
