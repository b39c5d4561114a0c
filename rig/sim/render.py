"""CPU ray casting of the simulated world with Open3D's RaycastingScene, vectorized over pixels.

A ``SceneSnapshot`` is built once per instant and rendered from every camera: the BVH is shared, and each
camera's ray field (which carries its lens distortion: rays go through the *distorted* pixel centres) is cached.
Pixels that see a finely textured object (``MeshFrame.antialias``) and their neighbours are supersampled, so
that printed corners land where the optics put them, to a small fraction of a pixel.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import open3d as o3d
from scipy import ndimage

from calibration.camera import PinholeRadtan
from rig.sim.scene import F32, MeshFrame, interpolate_attribute

log = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]
NO_HIT = -1


@dataclass(frozen=True, slots=True)
class Lighting:
    """Studio lighting: ambient plus directional lights (unit vectors pointing towards each light, world frame)."""

    ambient: float = 0.35
    directions: tuple[tuple[float, float, float], ...] = ((0.3, -0.6, 0.75), (-0.5, 0.4, 0.6))
    intensities: tuple[float, ...] = (0.55, 0.3)


@dataclass(frozen=True, slots=True)
class RenderedView:
    """What one camera sees: noise-free radiance and geometry, before the sensor model."""

    rgb: F32  # (H, W, 3) float32 linear radiance in [0, ~1]
    z_m: F32  # (H, W) float32 z-depth along the optical axis, metres; inf where no surface
    object_index: npt.NDArray[np.int16]  # (H, W) index into ``names``; -1 where no surface
    names: tuple[str, ...]


def _tensor(array: np.ndarray) -> Any:
    """numpy -> Open3D tensor (Open3D's bundled stubs demand dtype and device arguments the runtime does not)."""
    return o3d.core.Tensor(array)  # type: ignore[call-overload]


@functools.lru_cache(maxsize=64)
def camera_rays(camera: PinholeRadtan) -> F32:
    """Unit-z ray directions (H, W, 3) through every distorted pixel centre, cached per camera model."""
    return np.asarray(camera.pixel_rays(), dtype=np.float32)


def _vertex_normals(vertices: F32, triangles: npt.NDArray[np.int32]) -> F32:
    v0, v1, v2 = (vertices[triangles[:, k]] for k in range(3))
    face_n = np.cross(v1 - v0, v2 - v0)  # area-weighted
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, triangles[:, k], face_n)
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.asarray(normals / np.maximum(norm, 1e-12), dtype=np.float32)


def _sample_grid(field: F32, uv: F64) -> F32:
    """Bilinear lookup of an (H, W, C) field at fractional pixel positions (K, 2) = (u, v)."""
    h, w = field.shape[:2]
    u = np.clip(uv[:, 0], 0, w - 1.000001)
    v = np.clip(uv[:, 1], 0, h - 1.000001)
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fu, fv = (u - u0)[:, None], (v - v0)[:, None]
    out = (
        field[v0, u0] * (1 - fu) * (1 - fv)
        + field[v0, u0 + 1] * fu * (1 - fv)
        + field[v0 + 1, u0] * (1 - fu) * fv
        + field[v0 + 1, u0 + 1] * fu * fv
    )
    return out.astype(np.float32)


class SceneSnapshot:
    """The world frozen at one instant, ready to be rendered from any number of cameras."""

    def __init__(self, meshes: Sequence[MeshFrame], lighting: Lighting | None = None) -> None:
        self.meshes = tuple(meshes)
        self.names = tuple(m.name for m in self.meshes)
        self.lighting = lighting or Lighting()
        self._scene = o3d.t.geometry.RaycastingScene()
        self._geometry_to_mesh: dict[int, int] = {}
        self._normals: list[F32] = []
        for index, mesh in enumerate(self.meshes):
            gid = self._scene.add_triangles(
                _tensor(np.ascontiguousarray(mesh.vertices_m, dtype=np.float32)),
                _tensor(np.ascontiguousarray(mesh.triangles, dtype=np.uint32)),
            )
            self._geometry_to_mesh[int(gid)] = index
            normals = (
                _vertex_normals(mesh.vertices_m, mesh.triangles) if mesh.is_subject else mesh.vertices_m[:0]
            )
            self._normals.append(normals)
        # geometry ids are small consecutive integers; a lookup table maps them to mesh indices
        size = max(self._geometry_to_mesh, default=0) + 2
        self._gid_lut = np.full(size, NO_HIT, dtype=np.int16)
        for gid, index in self._geometry_to_mesh.items():
            self._gid_lut[gid] = index
        self._antialias = np.array([m.antialias for m in self.meshes] + [False], dtype=bool)

    # -- primitives -------------------------------------------------------------------------------------
    def cast(self, origins: F32, directions: F32) -> dict[str, np.ndarray]:
        """Casts rays (K, 3) and returns hit distance t (in units of the direction length), mesh index, triangle, uv."""
        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        ans = self._scene.cast_rays(_tensor(rays), nthreads=0)
        t = ans["t_hit"].numpy()
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        gid = np.where(np.isfinite(t), gid, len(self._gid_lut) - 1)
        return {
            "t": t,
            "mesh": self._gid_lut[np.clip(gid, 0, len(self._gid_lut) - 1)],
            "triangle": ans["primitive_ids"].numpy().view(np.int32),
            "uv": ans["primitive_uvs"].numpy(),
            "normal": ans["primitive_normals"].numpy(),
        }

    def occluded(self, origins: F32, targets: F32, eps_m: float = 2e-3) -> npt.NDArray[np.bool_]:
        """True where the segment from each origin to its target (K, 3) is blocked before the target."""
        d = (targets - origins).astype(np.float32)
        length = np.linalg.norm(d, axis=1)
        unit = d / np.maximum(length, 1e-9)[:, None]
        rays = np.concatenate([origins, unit], axis=1).astype(np.float32)
        ans = self._scene.cast_rays(_tensor(rays), nthreads=0)
        t = ans["t_hit"].numpy()
        return np.asarray(t < length - eps_m)

    def shade(self, hit: dict[str, np.ndarray], directions: F32) -> F32:
        """Albedo times Lambertian studio lighting for hits (K,), black where nothing was hit.

        Subject meshes are shaded smoothly (interpolated vertex normals); props and the stage use face normals.
        """
        k = hit["t"].shape[0]
        rgb = np.zeros((k, 3), dtype=np.float32)
        light = self.lighting
        dirs = np.asarray(light.directions, dtype=np.float32)
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        intensities = np.asarray(light.intensities, dtype=np.float32)
        for index, mesh in enumerate(self.meshes):
            sel = np.flatnonzero(hit["mesh"] == index)
            if sel.size == 0:
                continue
            tri, uv = hit["triangle"][sel], hit["uv"][sel]
            albedo = mesh.albedo(tri, uv)
            if mesh.is_subject:
                n = interpolate_attribute(mesh.triangles, self._normals[index], tri, uv)
                n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
            else:
                n = hit["normal"][sel]
            # two-sided: orient the normal towards the viewer
            flip = np.einsum("ij,ij->i", n, directions[sel]) > 0
            n[flip] *= -1
            diffuse = np.clip(n @ dirs.T, 0.0, None) @ intensities
            rgb[sel] = albedo * (light.ambient + diffuse)[:, None]
        return rgb

    # -- cameras ----------------------------------------------------------------------------------------
    def render(
        self,
        camera: PinholeRadtan,
        T_world_cam: npt.ArrayLike,
        *,
        colour: bool = True,
        supersample: int = 3,
        background: RenderedView | None = None,
    ) -> RenderedView:
        """Renders one camera. ``supersample`` n casts n x n sub-rays at pixels near antialiased objects.

        ``background`` is a view of other (static) geometry from the same camera, e.g. the studio rendered once:
        this snapshot's surfaces are composited in front of it by depth, so only moving objects are re-traced.
        Lighting has no shadows, so the composite is exact wherever the two do not interpenetrate.
        """
        T = np.asarray(T_world_cam, dtype=np.float64)
        R = T[:3, :3].astype(np.float32)
        origin = T[:3, 3].astype(np.float32)
        rays_cam = camera_rays(camera)
        h, w = camera.height, camera.width
        flat_rays = rays_cam.reshape(-1, 3)
        bg_z = bg_rgb = None
        names = self.names
        if background is None:
            dirs = (flat_rays @ R.T).astype(np.float32)
            hit = self.cast(np.broadcast_to(origin, dirs.shape), dirs)
            z = hit["t"]  # ray direction has unit z in the camera frame: t is z-depth
            index = hit["mesh"]
            rgb = self.shade(hit, dirs) if colour else np.zeros((h * w, 3), np.float32)
        else:
            # only the pixels whose rays can meet this snapshot's geometry are traced
            bg_z = background.z_m.reshape(-1)
            bg_rgb = background.rgb.reshape(-1, 3)
            n_bg = len(background.names)
            names = background.names + self.names
            z = bg_z.copy()
            index = background.object_index.reshape(-1).copy()
            rgb = bg_rgb.copy() if colour else np.zeros((h * w, 3), np.float32)
            pix = self._footprint(rays_cam, T, camera)
            if pix.size:
                dirs = (flat_rays[pix] @ R.T).astype(np.float32)
                hit = self.cast(np.broadcast_to(origin, dirs.shape), dirs)
                front = hit["t"] < bg_z[pix]
                hit = {k: v[front] for k, v in hit.items()}
                sel = pix[front]
                z[sel] = hit["t"]
                index[sel] = hit["mesh"] + n_bg
                if colour:
                    rgb[sel] = self.shade(hit, dirs[front])
        if colour and supersample > 1 and self._antialias.any():
            own = index.astype(np.int32) - (len(background.names) if background is not None else 0)
            mine = (own >= 0) & (own < len(self.meshes))
            aa = np.zeros(h * w, dtype=bool)
            aa[mine] = self._antialias[own[mine]]
            aa = ndimage.binary_dilation(aa.reshape(h, w), iterations=1)
            pix = np.flatnonzero(aa.ravel())
            if pix.size:
                bg = None if bg_z is None or bg_rgb is None else (bg_z[pix], bg_rgb[pix])
                rgb[pix] = self._supersampled(rays_cam, R, origin, pix, w, supersample, bg)
        return RenderedView(
            rgb=rgb.reshape(h, w, 3),
            z_m=z.reshape(h, w),
            object_index=index.reshape(h, w),
            names=names,
        )

    def footprint(
        self,
        camera: PinholeRadtan,
        T_world_cam: npt.ArrayLike,
        margin_px: float = 2.0,
        shadow_px_m: float = 0.0,
    ) -> npt.NDArray[np.intp]:
        """Flat indices of the pixels whose rays can hit this snapshot's meshes.

        A pixel qualifies when its ray lies inside the bounding box of a mesh's vertices in undistorted
        normalized coordinates (a triangle projects inside its vertices' box, whatever the lens distortion),
        widened by ``margin_px`` plus ``shadow_px_m / z_nearest`` (a stereo pair's disparity at 1 m, for the
        occlusion shadow the geometry casts beside itself). Every pixel when a mesh reaches behind the camera.
        """
        rays_cam = camera_rays(camera)
        return self._footprint(
            rays_cam, np.asarray(T_world_cam, dtype=np.float64), camera, margin_px, shadow_px_m
        )

    def _footprint(
        self,
        rays_cam: F32,
        T_world_cam: F64,
        camera: PinholeRadtan,
        margin_px: float = 2.0,
        shadow_px_m: float = 0.0,
    ) -> npt.NDArray[np.intp]:
        T_cam_world = np.linalg.inv(T_world_cam)
        ray_x, ray_y = rays_cam[..., 0].reshape(-1), rays_cam[..., 1].reshape(-1)
        mask = np.zeros(ray_x.shape, dtype=bool)
        for mesh in self.meshes:
            p = mesh.vertices_m.astype(np.float64) @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
            if p.shape[0] == 0:
                continue
            if np.any(p[:, 2] <= 1e-3):
                return np.arange(ray_x.size)
            margin = margin_px + shadow_px_m / float(p[:, 2].min())
            margin_x, margin_y = margin / camera.fx, margin / camera.fy
            x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
            inside_x = (ray_x >= x.min() - margin_x) & (ray_x <= x.max() + margin_x)
            mask |= inside_x & (ray_y >= y.min() - margin_y) & (ray_y <= y.max() + margin_y)
        return np.flatnonzero(mask)

    def _supersampled(
        self,
        rays_cam: F32,
        R: F32,
        origin: F32,
        pix: npt.NDArray[np.intp],
        width: int,
        n: int,
        background: tuple[F32, F32] | None = None,
    ) -> F32:
        offsets = (np.arange(n) + 0.5) / n - 0.5
        du, dv = np.meshgrid(offsets, offsets)
        u = (pix % width).astype(np.float64)[:, None] + du.ravel()[None, :]
        v = (pix // width).astype(np.float64)[:, None] + dv.ravel()[None, :]
        sub = _sample_grid(rays_cam, np.stack([u.ravel(), v.ravel()], axis=1))
        dirs = (sub @ R.T).astype(np.float32)
        hit = self.cast(np.broadcast_to(origin, dirs.shape), dirs)
        rgb = self.shade(hit, dirs)
        if background is not None:
            # sub-rays that miss this snapshot (or hit behind the background) see the background pixel
            bg_z, bg_rgb = (np.repeat(a, n * n, axis=0) for a in background)
            behind = bg_z <= hit["t"]
            rgb[behind] = bg_rgb[behind]
        return np.asarray(rgb.reshape(pix.size, n * n, 3).mean(axis=1), dtype=np.float32)


def render(
    meshes: Sequence[MeshFrame],
    camera: PinholeRadtan,
    T_world_cam: npt.ArrayLike,
    *,
    lighting: Lighting | None = None,
    supersample: int = 3,
) -> RenderedView:
    """Renders meshes from one camera (builds a one-off snapshot; use SceneSnapshot for many cameras)."""
    return SceneSnapshot(meshes, lighting).render(camera, T_world_cam, supersample=supersample)
