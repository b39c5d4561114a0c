"""Per-frame multi-view TSDF fusion on Open3D's block grid (``t.geometry.VoxelBlockGrid`` blocks).

For one sync set: every camera's depth is undistorted (nearest neighbour, precomputed map), cleaned (background
model, depth-edge / flying-pixel filter, edge-preserving bilateral smoothing), cut to the capture volume (floor
cut included), then integrated with colour into one TSDF, free space carved and unseen surface closed;
marching cubes, small components removed, optional decimation. Two engines build the same TSDF: ``numba``
(reconstruct/tsdfkernels.py: one compiled pass over the voxels for every camera; the default) and ``open3d``
(``VoxelBlockGrid.integrate`` per camera and Open3D's marching cubes). See docs/reconstruction.md.
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Literal

import cv2
import numpy as np
import numpy.typing as npt
import open3d as o3d
import open3d.core as o3c
from pydantic import BaseModel, ConfigDict, Field

from capture.records import Frame
from reconstruct import depthkernels, tsdfkernels
from reconstruct.background import BackgroundModel
from reconstruct.cameras import FusionCamera
from reconstruct.depthfilter import depth_range_3x3, quadric_smooth
from reconstruct.errors import ReconstructError
from reconstruct.meshdata import MeshData, tensor
from reconstruct.undistort import DepthUndistorter
from reconstruct.volume import CaptureVolume

log = logging.getLogger(__name__)

U8 = npt.NDArray[np.uint8]
U16 = npt.NDArray[np.uint16]
F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


class TSDFParams(BaseModel):
    """Parameters of TSDF fusion (method ``tsdf``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: str = Field("tsdf", description="method name (always 'tsdf' here)")
    voxel_size_m: float = Field(0.006, gt=0.0005, le=0.1, description="TSDF voxel edge length, metres")
    block_resolution: int = Field(8, ge=4, le=32, description="voxels per block edge (Open3D hash blocks)")
    trunc_voxels: float = Field(4.0, gt=1.0, le=20.0, description="truncation distance in voxels")
    weight_threshold: float = Field(
        0.5,
        gt=0.0,
        le=16.0,
        description="marching cubes skips voxels with less weight (one camera adds 1); Open3D's default 3 "
        "leaves a sparse rig with an empty mesh",
    )
    depth_max_m: float = Field(8.0, gt=0.1, le=65.0, description="depth beyond this is ignored, metres")
    edge_jump_rel: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="drop pixels whose 3x3 depth range exceeds this share of their depth (flying pixels at "
        "depth edges); 0 = off (the background and volume cuts already remove most flying pixels)",
    )
    depth_upsample: int = Field(
        2,
        ge=1,
        le=4,
        description="integrate depth upsampled this many times per axis (bilinear on smooth surfaces, "
        "nearest at edges): Open3D reads the nearest pixel's depth for each voxel, and at 1 that rounding "
        "is a systematic error of a few mm on slanted surfaces; 1 = off",
    )
    upsample_jump_rel: float = Field(
        0.03,
        gt=0.0,
        le=1.0,
        description="depth upsampling interpolates only where the 3x3 neighbourhood's depth range is "
        "within this share of the depth (elsewhere the nearest pixel: no new flying pixels)",
    )
    bilateral_px: int = Field(5, ge=0, le=15, description="bilateral depth filter window (0 = off)")
    bilateral_sigma_mm: float = Field(30.0, gt=0.0, description="bilateral filter range sigma, mm")
    bilateral_sigma_px: float = Field(2.0, gt=0.0, description="bilateral filter spatial sigma, pixels")
    quadric_radius_px: int = Field(
        0,
        ge=0,
        le=15,
        description="local quadric fit over a (2r+1)^2 window replaces the bilateral value away from depth "
        "edges (reconstruct/depthfilter.py: wide-window denoising without pulling curved surfaces flat); "
        "0 = bilateral only",
    )
    quadric_sigma_px: float = Field(4.0, gt=0.5, le=10.0, description="Gaussian window weight sigma, pixels")
    background_margin_mm: float = Field(
        30.0, ge=0.0, description="a pixel within this of the background depth (or behind it) is background"
    )
    background_margin_rel: float = Field(
        0.015, ge=0.0, le=0.5, description="... or within this share of the background depth, if larger"
    )
    carve_free_space: bool = Field(
        True,
        description="pixels cut as background or outside the volume are known empty: in a first pass every "
        "camera integrates them into every active block; voxels no surface observation reaches then count as "
        "free where a camera saw through them (free space never overrides a surface another camera sees)",
    )
    carve_holes_px: int = Field(
        3,
        ge=0,
        le=10,
        description="pixels without depth this close to an empty pixel carve too: stereo drops the pixels "
        "along depth edges, and without this a narrow gap (arm and torso, the legs) is never seen empty",
    )
    carve_margin_px: int = Field(
        0,
        ge=0,
        le=20,
        description="only pixels this far from any non-empty pixel carve: > 0 carves less near silhouettes "
        "(the closing then fills more)",
    )
    fill_unobserved: bool = Field(
        True,
        description="with carving: voxels of active blocks no camera observed (inside the body, hidden from "
        "every camera) count as inside, so the mesh closes over unseen surface along the carved hull",
    )
    close_smoothing: int = Field(
        5,
        ge=0,
        le=50,
        description="with carving: Jacobi iterations that relax the closed voxels' values (+1 free, -1 inside) "
        "towards the mean of their neighbours, seen voxels held fixed and free ones kept positive: the closed "
        "surface meets the seen one without a step and lies between voxels instead of on their faces; 0 = off",
    )
    engine: Literal["numba", "open3d"] = Field(
        "numba",
        description="'numba': compiled kernels (reconstruct/tsdfkernels.py) integrate every camera, carve and "
        "close in one pass over the voxels, then relax and mesh; 'open3d': Open3D's VoxelBlockGrid integrate "
        "and marching cubes (the reference: the same TSDF voxel for voxel, 2-3x slower on the CPU, "
        "device-agnostic)",
    )
    colour: bool = Field(True, description="fuse vertex colours from the colour images")
    min_component_triangles: int = Field(
        300, ge=0, description="drop connected components with fewer triangles"
    )
    min_component_share: float = Field(
        0.02, ge=0.0, le=1.0, description="... or with less than this share of the largest component"
    )
    decimate_triangles: int = Field(
        0, ge=0, description="quadric decimation to this many triangles (0 = off)"
    )
    point_cloud: bool = Field(False, description="also return (and save) the fused, cleaned point cloud")


@dataclass(frozen=True, slots=True)
class FusionResult:
    """One frame's result: the mesh, optionally the fused points, per-stage timings (seconds)."""

    mesh: MeshData
    points_m: F64 | None = None  # (P, 3) world, the cleaned depth of every camera
    points_rgb: U8 | None = None  # (P, 3)
    timings_s: dict[str, float] = field(default_factory=dict)
    stats: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class _CameraPrep:
    camera: FusionCamera
    undistort: DepthUndistorter
    K: o3c.Tensor  # K of the undistorted pinhole image (undistort.K)
    K_up: o3c.Tensor  # K of that image upsampled ``depth_upsample`` times (integration)
    T_cam_world: o3c.Tensor  # extrinsic (world -> camera)
    R_world_cam: F32
    t_world_cam: F32
    R_cam_world: F32  # the extrinsic again, for the compiled kernels
    t_cam_world: F32
    k_up: F32  # fx, fy, cx, cy of K_up
    k: F32  # ... of K


@dataclass(frozen=True, slots=True)
class _Prepared:
    cam: _CameraPrep
    depth: U16  # cleaned, on the undistorted canvas (block selection, point clouds)
    up: U16  # it upsampled depth_upsample times (integrated): surface depth, far_mm where seen empty, 0 none
    colour: U8 | None


def _image(a: npt.NDArray[Any]) -> o3d.t.geometry.Image:
    """An Open3D image sharing the memory of a contiguous array (the caller keeps the array alive)."""
    return o3d.t.geometry.Image(o3c.Tensor.from_numpy(np.ascontiguousarray(a)))


def upsampled_K(K: F64, factor: int) -> F64:
    """K of an image resized ``factor`` times per axis (pixel centres at integers, as cv2.resize maps them)."""
    out = np.array(K, dtype=np.float64)
    out[:2, :2] *= factor
    out[:2, 2] = factor * out[:2, 2] + (factor - 1) / 2.0
    return out


def upsample_depth(depth: U16, factor: int, far_mm: int, jump_rel: float) -> U16:
    """Cleaned depth (0 = none, ``far_mm`` = known empty) resized ``factor`` times per axis: bilinear where a
    pixel's whole 3x3 neighbourhood is surface with a depth range within ``jump_rel`` of its depth, nearest
    elsewhere (edges, holes and empty pixels keep their values: interpolation makes no flying pixels)."""
    if factor == 1:
        return depth
    out: U16 = depthkernels.upsample(np.ascontiguousarray(depth), int(factor), int(far_mm), float(jump_rel))
    return out


class TSDFFusion:
    """Fuses sync sets of one rig: per-camera maps are computed once, then :meth:`fuse` per frame."""

    def __init__(
        self,
        cameras: list[FusionCamera],
        params: TSDFParams | None = None,
        volume: CaptureVolume | None = None,
        background: BackgroundModel | None = None,
    ) -> None:
        if not cameras:
            raise ReconstructError("no cameras to fuse: the take needs at least one camera with depth")
        self.params = params or TSDFParams()
        self.volume = volume
        self.background = background
        self._cams: dict[str, _CameraPrep] = {}
        for cam in cameras:
            T = cam.T_world_cam
            T_inv = np.linalg.inv(T)
            undistort = DepthUndistorter(cam.depth)
            K_up = upsampled_K(undistort.K, self.params.depth_upsample)
            self._cams[cam.camera_id] = _CameraPrep(
                cam,
                undistort,
                tensor(undistort.K),
                tensor(K_up),
                tensor(T_inv),
                T[:3, :3].astype(np.float32),
                T[:3, 3].astype(np.float32),
                np.ascontiguousarray(T_inv[:3, :3], dtype=np.float32),
                np.ascontiguousarray(T_inv[:3, 3], dtype=np.float32),
                _fxfycxcy(K_up),
                _fxfycxcy(undistort.K),
            )
        # computes block coordinates only (its own hash map stays empty)
        self._probe = self._new_grid(16)
        # closing fills down to the floor (z = 0) even where the depth is cut higher (the floor cut): feet stand on it
        self._fill_bounds = (
            None if volume is None else volume.model_copy(update={"z_min_m": min(volume.z_min_m, 0.0)})
        )
        self._volume_params = (
            np.zeros(0, np.float32)
            if volume is None
            else np.array(
                [volume.centre_m[0], volume.centre_m[1], volume.radius_m**2, volume.z_min_m, volume.z_max_m],
                np.float32,
            )
        )
        self._grid: o3d.t.geometry.VoxelBlockGrid | None = None  # reused from frame to frame (_grid_for)
        self._grid_capacity = 0
        # per-camera preparation in threads: OpenCV and NumPy release the GIL on whole images
        self._threads = ThreadPoolExecutor(max_workers=min(4, len(cameras)), thread_name_prefix="tsdf-prep")

    @property
    def camera_ids(self) -> list[str]:
        return list(self._cams)

    def camera(self, camera_id: str) -> FusionCamera:
        """The camera as calibrated (``T_world_cam``, depth and colour models)."""
        return self._cams[camera_id].camera

    def undistorter(self, camera_id: str) -> DepthUndistorter:
        """The camera's undistortion onto its pinhole canvas (``K``, ``width``, ``height``, ``colour``)."""
        return self._cams[camera_id].undistort

    def _new_grid(self, block_count: int) -> o3d.t.geometry.VoxelBlockGrid:
        p = self.params
        return o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=(o3c.SizeVector([1]), o3c.SizeVector([1]), o3c.SizeVector([3])),
            voxel_size=p.voxel_size_m,
            block_resolution=p.block_resolution,
            block_count=int(block_count),
        )

    def _grid_for(self, union: npt.NDArray[np.int32]) -> o3d.t.geometry.VoxelBlockGrid:
        """The frame's grid with exactly the ``union`` blocks active and zeroed: one grid is kept and reused
        (allocating one costs ~30 ms a frame); its hash map stays under half full (a nearly full Open3D hash
        map is several times slower)."""
        need = max(64, 2 * int(union.shape[0]) + 64)
        if self._grid is None or self._grid_capacity < need:
            self._grid_capacity = need + need // 2
            self._grid = self._new_grid(self._grid_capacity)
        else:
            hashmap = self._grid.hashmap()
            active = hashmap.active_buf_indices().numpy().astype(np.int64)
            if active.size:
                hashmap.erase(
                    o3c.Tensor.from_numpy(np.ascontiguousarray(hashmap.key_tensor().numpy()[active]))
                )
        grid = self._grid
        if union.shape[0]:
            buf, _ = grid.hashmap().activate(o3c.Tensor.from_numpy(np.ascontiguousarray(union)))
            idx = buf.numpy().astype(np.int64)
            for name in ("tsdf", "weight", "color"):
                grid.attribute(name).numpy()[idx] = 0.0
        return grid

    def _prepare_one(self, job: tuple[_CameraPrep, Frame]) -> _Prepared:
        cp, frame = job
        assert frame.depth_mm is not None
        depth = self.clean_depth(cp.camera.camera_id, frame.depth_mm)
        colour = None
        if self.params.colour and frame.colour_bgr is not None:
            colour = cp.undistort.colour(frame.colour_bgr)
        p = self.params
        up = upsample_depth(depth, p.depth_upsample, self.far_mm, p.upsample_jump_rel)
        return _Prepared(cp, depth, up, colour)

    def close(self) -> None:
        self._threads.shutdown(wait=False)

    @property
    def far_mm(self) -> int:
        """Depth written into pixels known to look at empty space (background, outside the volume)."""
        return round(self.params.depth_max_m * 1000.0) + 500

    def clean_depth(self, camera_id: str, depth_mm: U16) -> U16:
        """Undistorted, cleaned depth (h, w) uint16 mm of one camera: background removed, cut to the capture
        volume, flying pixels dropped, smoothed. 0 = no depth; with ``carve_free_space``, pixels known to see
        empty space (background, outside the volume) hold :attr:`far_mm`."""
        cp = self._cams[camera_id]
        p = self.params
        if depth_mm.shape != (cp.camera.depth.height, cp.camera.depth.width):
            raise ReconstructError(
                f"{camera_id}: depth frame is {depth_mm.shape[1]}x{depth_mm.shape[0]}, the calibration says "
                f"{cp.camera.depth.width}x{cp.camera.depth.height}: use the calibration of this take"
            )
        d = cp.undistort.depth(depth_mm)
        bg = _NO_BACKGROUND
        if self.background is not None:
            bg = self.background.depth_for(camera_id, d.shape)
        df, valid, empty = depthkernels.cut_depth(
            np.ascontiguousarray(d),
            bg,
            p.background_margin_mm,
            p.background_margin_rel,
            cp.undistort.ray_x,
            cp.undistort.ray_y,
            cp.R_world_cam,
            cp.t_world_cam,
            self._volume_params,
        )
        if p.edge_jump_rel > 0:
            valid &= depth_range_3x3(df, valid) <= np.float32(p.edge_jump_rel) * df
        if p.bilateral_px > 0:
            smooth = np.asarray(
                cv2.bilateralFilter(df, p.bilateral_px, p.bilateral_sigma_mm, p.bilateral_sigma_px),
                np.float32,
            )
        else:
            smooth = df
        if p.quadric_radius_px > 0:
            smooth, _ = quadric_smooth(
                df, valid, smooth, radius_px=p.quadric_radius_px, sigma_px=p.quadric_sigma_px
            )
        df = smooth
        result = np.where(valid, np.round(df), 0).astype(np.uint16)
        if p.carve_free_space:
            if p.carve_holes_px > 0:  # depth-edge dropouts beside empty pixels: most look at empty space
                k = 2 * p.carve_holes_px + 1
                near = cv2.dilate(empty.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
                empty |= near & (result == 0)
            if p.carve_margin_px > 0:  # keep carving rays off the silhouette: they would erode the surface
                k = 2 * p.carve_margin_px + 1
                empty = cv2.erode(empty.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
            result[empty] = self.far_mm
        return result

    def fuse(self, sync_set: dict[str, Frame], extra: list[tuple[str, U16]] | None = None) -> FusionResult:
        """Fuses one sync set ({camera_id: frame}); cameras missing from the set are skipped. ``extra``: more
        depth maps to integrate beside the set's own, each (camera id, depth): already cleaned, on that
        camera's undistorted canvas (:meth:`undistorter`), uint16 mm, 0 = no depth (they carve nothing), seen
        through that camera and coloured by its image of this set (sliding-window fusion's warped neighbours)."""
        p = self.params
        t0 = time.perf_counter()
        jobs = [
            (cp, frame)
            for cid, cp in self._cams.items()
            if (frame := sync_set.get(cid)) is not None and frame.depth_mm is not None
        ]
        inputs = list(self._threads.map(self._prepare_one, jobs))
        colour_of = {prep.cam.camera.camera_id: prep.colour for prep in inputs}
        for cid, depth in extra or []:
            if cid not in colour_of:
                raise ReconstructError(f"extra depth for camera {cid}, which has no frame in this sync set")
            up = upsample_depth(depth, p.depth_upsample, self.far_mm, p.upsample_jump_rel)
            inputs.append(_Prepared(self._cams[cid], depth, up, colour_of[cid]))
        if not inputs:
            raise ReconstructError(
                f"sync set has no depth from any calibrated camera (cameras in set: {sorted(sync_set)}, "
                f"calibrated: {sorted(self._cams)})"
            )
        t1 = time.perf_counter()
        # blocks from the depth at its own resolution (the same geometry, a quarter of the pixels); 'empty'
        # pixels (far_mm) lie beyond depth_max_m, so they select no blocks
        block_sets = [self._blocks_of(prep) for prep in inputs]
        coords = [b.numpy() for b in block_sets]
        union, inverse = np.unique(np.concatenate(coords, axis=0), axis=0, return_inverse=True)
        n_blocks = int(union.shape[0])
        use_colour = all(prep.colour is not None for prep in inputs)
        if n_blocks == 0:  # no camera sees any surface (an empty stage): an empty mesh
            empty_colours = np.zeros((0, 3)) if use_colour else None
            mesh = _mesh_data(np.zeros((0, 3)), np.zeros((0, 3), np.int32), empty_colours)
            t2 = time.perf_counter()
        elif p.engine == "numba":
            in_view = np.zeros((n_blocks, len(inputs)), dtype=bool)
            start = 0
            for c, cc in enumerate(coords):
                in_view[inverse.ravel()[start : start + len(cc)], c] = True
                start += len(cc)
            mesh, t2 = self._fuse_numba(inputs, union.astype(np.int32), in_view, use_colour)
        else:
            grid = self._integrate_open3d(inputs, block_sets, union, use_colour)
            t2 = time.perf_counter()
            mesh = _mesh_from_grid(grid, p.weight_threshold, use_colour)
        t3 = time.perf_counter()
        n_raw = mesh.n_triangles
        if p.min_component_triangles > 0 or p.min_component_share > 0:
            mesh = mesh.without_small_components(p.min_component_triangles, p.min_component_share)
        if p.decimate_triangles:
            mesh = mesh.decimated(p.decimate_triangles)
        t4 = time.perf_counter()
        points = rgb = None
        if p.point_cloud:
            points, rgb = self._points(inputs)
        timings = {"prepare": t1 - t0, "integrate": t2 - t1, "mesh": t3 - t2, "clean": t4 - t3}
        stats = {
            "cameras": len(jobs),
            **({"extra_depth_maps": len(extra)} if extra else {}),
            "blocks": n_blocks,
            "triangles_raw": n_raw,
            "triangles": mesh.n_triangles,
            "vertices": mesh.n_vertices,
        }
        log.debug("fused %d depth maps: %s", len(inputs), stats)
        return FusionResult(mesh, points, rgb, timings, stats)

    def _blocks_of(self, prep: _Prepared) -> o3c.Tensor:
        """The blocks (n, 3) int32 within the truncation of a camera's surface depth; none without surface."""
        p = self.params
        if not np.any((prep.depth > 0) & (prep.depth <= round(p.depth_max_m * 1000.0))):
            # Open3D refuses an image that touches no block
            return o3c.Tensor.from_numpy(np.zeros((0, 3), np.int32))
        return self._probe.compute_unique_block_coordinates(
            _image(prep.depth), prep.cam.K, prep.cam.T_cam_world, 1000.0, p.depth_max_m, p.trunc_voxels
        )

    def _fuse_numba(
        self,
        inputs: list[_Prepared],
        keys: npt.NDArray[np.int32],
        in_view: npt.NDArray[np.bool_],
        use_colour: bool,
    ) -> tuple[MeshData, float]:
        """Integration, carving, closing and relaxing with the compiled kernels; the mesh and the time the
        integration stage ended."""
        p = self.params
        r = p.block_resolution
        n = int(keys.shape[0])
        tsdfkernels.use_threads()
        depth = _stack([prep.up for prep in inputs])
        sizes = np.array([prep.up.shape[:2] for prep in inputs], np.int32)
        if use_colour:
            colours = [prep.colour for prep in inputs if prep.colour is not None]
            colour = _stack(colours)
            colour_sizes = np.array([c.shape[:2] for c in colours], np.int32)
        else:
            colour = np.zeros((len(inputs), 0, 0, 3), np.uint8)
            colour_sizes = np.zeros((len(inputs), 2), np.int32)
        vol = self._fill_bounds
        if vol is None:
            fill_xy_r2 = np.array([0.0, 0.0, np.inf], np.float32)
            fill_z = np.array([-np.inf, np.inf], np.float32)
        else:
            fill_xy_r2 = np.array([vol.centre_m[0], vol.centre_m[1], vol.radius_m**2], np.float32)
            fill_z = np.array([vol.z_min_m, vol.z_max_m], np.float32)
        tsdf = np.empty((n, r**3), np.float32)
        weight = np.empty((n, r**3), np.float32)
        rgb = np.empty((n, r**3, 3), np.float32)
        state = np.empty((n, r**3), np.uint8)
        tsdfkernels.integrate(
            keys,
            r,
            p.voxel_size_m,
            in_view,
            np.stack([prep.cam.R_cam_world for prep in inputs]),
            np.stack([prep.cam.t_cam_world for prep in inputs]),
            np.stack([prep.cam.k_up for prep in inputs]),
            np.stack([prep.cam.k for prep in inputs]),
            depth,
            sizes,
            colour,
            colour_sizes,
            self.far_mm,
            p.depth_max_m,
            p.trunc_voxels * p.voxel_size_m,
            p.carve_free_space,
            p.fill_unobserved,
            fill_xy_r2,
            fill_z,
            p.weight_threshold + 1.0,
            CLOSED_COLOUR,
            tsdf,
            weight,
            rgb,
            state,
        )
        neighbours = tsdfkernels.block_neighbours(keys)
        if p.carve_free_space and p.close_smoothing > 0:
            tsdfkernels.relax(
                neighbours, r, tsdf, weight, state, p.weight_threshold, float(FREE_FLOOR), p.close_smoothing
            )
        t_end = time.perf_counter()
        v, t, raw = tsdfkernels.marching_cubes(
            keys, neighbours, r, p.voxel_size_m, tsdf, weight, rgb, p.weight_threshold
        )
        return _mesh_data(v, t, raw / np.float32(255.0) if use_colour else None), t_end

    def _integrate_open3d(
        self,
        inputs: list[_Prepared],
        block_sets: list[o3c.Tensor],
        union: npt.NDArray[np.int32],
        use_colour: bool,
    ) -> o3d.t.geometry.VoxelBlockGrid:
        """Integration, carving, closing and relaxing on Open3D's VoxelBlockGrid (``engine: open3d``)."""
        p = self.params
        trunc = p.trunc_voxels
        grid = self._grid_for(union)
        far = np.uint16(self.far_mm)
        carved = None
        if p.carve_free_space and union.shape[0]:
            union_t = o3c.Tensor.from_numpy(union)
            far_limit = (self.far_mm + 1) / 1000.0
            for prep in inputs:
                cp = prep.cam
                carve = np.where(prep.up == far, far, np.uint16(0))
                grid.integrate(union_t, _image(carve), cp.K_up, cp.T_cam_world, 1000.0, far_limit, trunc)
            carved = _take_weights(grid)  # (active buffer indices, voxels seen empty)
        for prep, blocks in zip(inputs, block_sets, strict=True):
            if blocks.shape[0] == 0:  # this camera sees no surface
                continue
            cp = prep.cam
            dimg = _image(np.where(prep.up == far, np.uint16(0), prep.up))
            if use_colour:
                assert prep.colour is not None
                cimg = _image(prep.colour)
                grid.integrate(
                    blocks, dimg, cimg, cp.K_up, cp.K, cp.T_cam_world, 1000.0, p.depth_max_m, trunc
                )
            else:
                grid.integrate(blocks, dimg, cp.K_up, cp.T_cam_world, 1000.0, p.depth_max_m, trunc)
        if carved is not None:
            _close(
                grid,
                *carved,
                p.weight_threshold,
                p.fill_unobserved,
                self._fill_bounds,
                p.voxel_size_m,
                p.close_smoothing,
            )
        return grid

    def _points(self, inputs: list[_Prepared]) -> tuple[F64, U8 | None]:
        pts, cols = [], []
        for prep in inputs:
            cp, depth, colour = prep.cam, prep.depth, prep.colour
            rows, cc = np.nonzero((depth > 0) & (depth < self.far_mm))
            z = depth[rows, cc].astype(np.float64) * 1e-3
            pc = np.stack([cp.undistort.ray_x[rows, cc] * z, cp.undistort.ray_y[rows, cc] * z, z], axis=1)
            T = cp.camera.T_world_cam
            pts.append(pc @ T[:3, :3].T + T[:3, 3])
            if colour is not None:
                cols.append(colour[rows, cc])
        points = np.concatenate(pts) if pts else np.zeros((0, 3))
        rgb = np.concatenate(cols).astype(np.uint8) if cols and len(cols) == len(pts) else None
        return points, rgb


_NO_BACKGROUND = np.zeros((0, 0), np.uint16)

# colour of voxels the closing decided: marks the vertices next to them (_mesh_from_grid)
CLOSED_COLOUR = -1000.0
FREE_FLOOR = np.float32(0.02)  # a relaxed closed voxel a camera saw through stays at least this far outside


def _voxels(grid: o3d.t.geometry.VoxelBlockGrid, name: str) -> npt.NDArray[np.float32]:
    """An attribute as (capacity * r^3, channels), sharing the grid's memory; a block's voxels are consecutive,
    x fastest, then y, then z."""
    a = grid.attribute(name).numpy()
    flat: npt.NDArray[np.float32] = a.reshape(-1, a.shape[-1])
    return flat


def _take_weights(grid: o3d.t.geometry.VoxelBlockGrid) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """The active blocks' buffer indices and which of their voxels got weight (n, r^3); resets their tsdf
    and weight. (The order of ``active_buf_indices`` may change from call to call under parallel hash map
    code: the mask is only meaningful with the indices returned with it.)"""
    active = grid.hashmap().active_buf_indices().numpy().astype(np.int64)
    r3 = int(np.prod(grid.attribute("weight").numpy().shape[1:4]))
    weight = _voxels(grid, "weight").reshape(-1, r3)
    seen: npt.NDArray[np.bool_] = weight[active] > 0
    weight[active] = 0.0
    _voxels(grid, "tsdf").reshape(-1, r3)[active] = 0.0
    return active, seen


def _close(
    grid: o3d.t.geometry.VoxelBlockGrid,
    active: npt.NDArray[np.int64],
    carved: npt.NDArray[np.bool_],
    weight_threshold: float,
    fill: bool,
    volume: CaptureVolume | None,
    voxel_size_m: float,
    smoothing: int = 0,
) -> None:
    """After the surface pass: voxels no surface observation reached are free (tsdf +1) where a camera saw
    through them (``carved``), and with ``fill`` inside (tsdf -1) where none did and they lie in ``volume``
    (the capture volume down to the floor), so marching cubes closes the surface along the carved hull. Their
    weight is one above the threshold (marching cubes skips voxels whose weight is not above it), their colour
    the sentinel :data:`CLOSED_COLOUR`. ``smoothing`` > 0 then relaxes their values (:func:`_relax_closed`)."""
    r = int(grid.attribute("weight").numpy().shape[1])
    r3 = r**3
    weight = _voxels(grid, "weight")
    tsdf = _voxels(grid, "tsdf")
    unseen = weight.reshape(-1, r3)[active] == 0  # (n, r^3)
    if not fill:
        unseen &= carved
    a, off = np.nonzero(unseen)
    flat = active[a] * r3 + off
    free = carved[a, off]
    if fill and volume is not None:
        keys = grid.hashmap().key_tensor().numpy()[active[a[~free]]].astype(np.float64)
        o = off[~free]
        local = np.stack([o % r, (o // r) % r, o // (r * r)], axis=1)
        outside = ~volume.contains((keys * r + local) * voxel_size_m)
        free[np.flatnonzero(~free)[outside]] = True
    tsdf[flat, 0] = np.where(free, np.float32(1.0), np.float32(-1.0))
    weight[flat, 0] = np.float32(weight_threshold + 1.0)
    _voxels(grid, "color")[flat] = CLOSED_COLOUR
    if smoothing > 0 and flat.size:
        _relax_closed(grid, active, a, off, free, weight_threshold, smoothing)


def _relax_closed(
    grid: o3d.t.geometry.VoxelBlockGrid,
    active: npt.NDArray[np.int64],
    a: npt.NDArray[np.int64],
    off: npt.NDArray[np.int64],
    free: npt.NDArray[np.bool_],
    weight_threshold: float,
    iterations: int,
) -> None:
    """The closed voxels (block ``active[a]``, voxel ``off``; ``free`` where a camera saw through them) relaxed
    on the grid's buffers by the compiled engine's Jacobi iterations (:func:`tsdfkernels.relax`)."""
    r = int(grid.attribute("weight").numpy().shape[1])
    r3 = r**3
    tsdf = _voxels(grid, "tsdf").reshape(-1, r3)
    values = tsdf[active]  # (n, r^3) copies in the order of ``active``
    weight = _voxels(grid, "weight").reshape(-1, r3)[active]
    state = np.ones(values.shape, np.uint8)  # 1: fixed; 2: closed and free, 3: closed inside
    state[a, off] = np.where(free, np.uint8(2), np.uint8(3))
    keys = np.ascontiguousarray(grid.hashmap().key_tensor().numpy()[active], dtype=np.int32)
    neighbours = tsdfkernels.block_neighbours(keys)
    tsdfkernels.relax(neighbours, r, values, weight, state, weight_threshold, float(FREE_FLOOR), iterations)
    tsdf[active] = values


def _fxfycxcy(K: F64) -> F32:
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.float32)


def _stack(images: list[npt.NDArray[Any]]) -> npt.NDArray[Any]:
    """Images of one dtype in one (C, H, W, ...) array, padded with zeros to the largest."""
    if all(im.shape == images[0].shape for im in images):
        return np.stack(images)
    h = max(im.shape[0] for im in images)
    w = max(im.shape[1] for im in images)
    out = np.zeros((len(images), h, w, *images[0].shape[2:]), images[0].dtype)
    for i, im in enumerate(images):
        out[i, : im.shape[0], : im.shape[1]] = im
    return out


def _mesh_from_grid(grid: o3d.t.geometry.VoxelBlockGrid, weight_threshold: float, colour: bool) -> MeshData:
    tm = grid.extract_triangle_mesh(weight_threshold=weight_threshold)
    if "positions" not in tm.vertex or tm.vertex.positions.shape[0] == 0:
        return _mesh_data(np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros((0, 3)) if colour else None)
    v = tm.vertex.positions.numpy().astype(np.float64)
    t = tm.triangle.indices.numpy().astype(np.int32)
    raw = tm.vertex.colors.numpy() if colour and "colors" in tm.vertex else None
    return _mesh_data(v, t, raw)


def _mesh_data(v: F64, t: npt.NDArray[np.int32], raw: npt.NDArray[np.floating[Any]] | None) -> MeshData:
    """The mesh from marching cubes' output; ``raw`` vertex colours in [0, 1], negative next to voxels only
    the closing decided (:data:`CLOSED_COLOUR`)."""
    colours = None
    if raw is not None:
        colours = np.clip(np.round(raw * 255.0), 0, 255).astype(np.uint8)
        # vertices next to voxels only the closing decided carry the sentinel: they take the colour of the
        # nearest vertex a camera saw
        unseen = np.asarray((raw < -1e-3).any(axis=1), dtype=bool)
        if unseen.any():
            tsdfkernels.fill_unseen_colours(v, np.ascontiguousarray(t, np.int32), colours, unseen)
    return MeshData(v, t, colours)
