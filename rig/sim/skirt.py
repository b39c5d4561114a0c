"""The loose skirt: a closed shell around an anny body, skinned to it and kept clear of it every frame.

The shell is an outer and an inner surface ``thickness_mm`` apart, joined at the waist and the hem (a torus,
so it is watertight). It is built around the rest pose, hugging the waist and flaring to the hem, skinned to
the pelvis near the waist and increasingly to the thighs further down, and pushed out of the dressed body
every frame (closest points on the body, Open3D, vectorised) so no vertex of it lies inside or within
``clearance_mm`` of the body. Its config, ``SkirtConfig``, sits with the other garments in ``rig.sim.garments``.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import open3d as o3d

from rig.sim.body import AnnyBody, PosedBody
from rig.sim.garments import BodyRegions, SkirtConfig, smoothstep
from rig.sim.scene import I32

F64 = npt.NDArray[np.float64]


def _tensor(array: npt.NDArray[np.generic]) -> o3d.core.Tensor:
    return o3d.core.Tensor(array)  # type: ignore[call-overload,no-any-return]


def _closest(scene: o3d.t.geometry.RaycastingScene, points: F64) -> tuple[F64, F64, F64]:
    """Closest surface points, their face normals, and the signed distance (negative inside)."""
    q = _tensor(points.astype(np.float32))
    ans = scene.compute_closest_points(q)
    closest = ans["points"].numpy().astype(np.float64)
    normals = ans["primitive_normals"].numpy().astype(np.float64)
    inside = scene.compute_occupancy(q, nsamples=5).numpy() > 0.5  # a vote: one ray may graze an edge
    d = np.linalg.norm(points - closest, axis=1)
    return closest, normals, np.where(inside, -d, d)


def _scene(vertices: F64, triangles: I32) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(_tensor(vertices.astype(np.float32)), _tensor(triangles.astype(np.uint32)))
    return scene


def _grid_smooth(field: F64) -> F64:
    """One Jacobi step over a (rings, segments, C) grid, periodic around the rings, clamped at the ends."""
    around = np.roll(field, 1, axis=1) + np.roll(field, -1, axis=1)
    up = np.concatenate([field[:1], field[:-1]])
    down = np.concatenate([field[1:], field[-1:]])
    return np.asarray((2.0 * field + around + up + down) / 6.0, dtype=np.float64)


def torus_grid_triangles(rows: int, cols: int) -> I32:
    """Triangles of a grid periodic in both directions (a torus: closed and watertight), vertex ``r * cols + c``.

    Oriented so that, with rows running down the outside of a skirt and columns counter-clockwise seen from
    above, normals point out of the shell.
    """
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    r1, c1 = (r + 1) % rows, (c + 1) % cols
    a, b, cc, d = r * cols + c, r1 * cols + c, r1 * cols + c1, r * cols + c1
    tris = np.concatenate([np.stack([a, b, cc], -1).reshape(-1, 3), np.stack([a, cc, d], -1).reshape(-1, 3)])
    return tris.astype(np.int32)


class SkirtShell:
    """A skirt around one body: rest geometry, skinning, and per-frame placement clear of the body."""

    def __init__(
        self, body: AnnyBody, regions: BodyRegions, dressed_rest_m: F64, config: SkirtConfig
    ) -> None:
        self.config = config
        K, N = config.rings, config.segments
        self.rings, self.segments = K, N
        half = config.thickness_mm * 5e-4
        self._need_m = config.clearance_mm * 1e-3 + half
        self._half_m = half
        heads = body.rest_bone_heads_m
        idx = body.model.bone_index
        hips = heads[[idx("upperleg01.L"), idx("upperleg01.R")]]
        centre = hips.mean(axis=0)
        z_waist = regions.hips_z_m + config.waist_above_hips_m
        theta = 2.0 * np.pi * np.arange(N) / N  # 0 at the subject's left (+x), counter-clockwise from above
        radial = np.stack([np.cos(theta), np.sin(theta), np.zeros(N)], -1)

        # The body's outline around the skirt's axis at each ring height, arms left out.
        not_arm = regions.arm.sum(axis=0) < 0.5
        keep = not_arm[body.triangles].all(axis=1)
        scene = _scene(dressed_rest_m, body.triangles[keep])
        drop = config.length_m * np.cos(np.deg2rad(config.flare_deg))
        z_rings = z_waist - drop * np.arange(K) / (K - 1)
        reach = 1.0
        origins = centre[None, None, :2] + radial[None, :, :2] * reach
        rays = np.concatenate(
            [
                origins.repeat(K, axis=0).reshape(K, N, 2),
                np.broadcast_to(z_rings[:, None, None], (K, N, 1)),
                np.broadcast_to(-radial[None], (K, N, 3)),
            ],
            axis=-1,
        ).reshape(-1, 6)
        t_hit = scene.cast_rays(_tensor(rays.astype(np.float32)))["t_hit"].numpy().reshape(K, N)
        body_r = np.where(np.isfinite(t_hit), reach - t_hit, 0.0)
        step = drop / (K - 1) * np.tan(np.deg2rad(config.flare_deg))
        radius = np.empty((K, N))
        radius[0] = body_r[0] + self._need_m
        for k in range(1, K):
            radius[k] = np.maximum(body_r[k] + self._need_m + 0.004, radius[k - 1] + step)
        for _ in range(3):  # round off the outline around each ring, never inside the body
            radius = np.maximum(
                (np.roll(radius, 1, 1) + 2.0 * radius + np.roll(radius, -1, 1)) / 4.0, body_r + self._need_m
            )
        mid = np.concatenate(
            [
                centre[None, None, :2] + radius[..., None] * radial[None, :, :2],
                np.broadcast_to(z_rings[:, None, None], (K, N, 1)),
            ],
            axis=-1,
        )
        self.rest_mid_m: F64 = mid  # (K, N, 3) body frame

        # Skinning: the waist follows the body under it; lower down, more and more the thigh on its side
        # (more at the front, which the thighs push, than at the back).
        W = body.skin_weights_dense()
        nearest = _nearest_vertices(body.rest_vertices_m, mid[0], candidates=regions.torso > 0.3)
        waist_w = W[nearest]  # (N, J)
        # Below the hip joints the cloth turns with the thighs (about the hip joint, so a lifted thigh carries
        # it up and over); above them it stays with the trunk. The switch is quick: a slow blend of the two
        # motions collapses into the crease between belly and thigh.
        down = smoothstep(regions.hips_z_m + 0.01, regions.hips_z_m - 0.05, z_rings)  # (K,)
        front = 0.5 * (1.0 - np.sin(theta))  # 1 at the front (-y), 0 at the back
        follow = down[:, None] * (0.35 + 0.6 * front[None, :])  # (K, N)
        left = smoothstep(-0.35, 0.35, np.cos(theta))
        thighs = np.zeros((N, W.shape[1]))
        thighs[:, idx("upperleg01.L")] = left
        thighs[:, idx("upperleg01.R")] = 1.0 - left
        self._weights = (
            (1.0 - follow)[..., None] * waist_w[None] + follow[..., None] * thighs[None]
        ).reshape(K * N, -1)
        self._bones = np.flatnonzero(self._weights.max(axis=0) > 0)
        self._weights = self._weights[:, self._bones]

        self.triangles: I32 = torus_grid_triangles(2 * K, N)
        self.rest_vertices_m: F64 = np.concatenate([mid, mid[::-1]]).reshape(-1, 3)  # texture coordinates

    def mid_surface(self, posed: PosedBody) -> F64:
        """The skirt's mid-surface (K, N, 3) skinned to the posed skeleton, before collision handling."""
        T = posed.bone_transforms[self._bones]  # (B, 4, 4)
        p = self.rest_mid_m.reshape(-1, 3)
        blended = np.einsum("nb,bij->nij", self._weights, T[:, :3, :])  # (n, 3, 4)
        out = np.einsum("nij,nj->ni", blended[:, :, :3], p) + blended[:, :, 3]
        return np.asarray(out.reshape(self.rings, self.segments, 3), dtype=np.float64)

    def at(self, posed: PosedBody, dressed_m: F64, lift_m: float, body_triangles: I32) -> F64:
        """Shell vertices (2 K N, 3), world frame, clear of the dressed body ``dressed_m`` by the clearance.

        ``lift_m`` is how far the dressed body was lifted above the posed skeleton (see :func:`rig.sim.garments.dress`).
        """
        mid = self.mid_surface(posed)
        mid[..., 2] += lift_m
        scene = _scene(dressed_m, body_triangles)
        need = self._need_m
        shape = mid.shape
        # Cloth inside the body leaves it along its own outward normal (so a skirt pushed by raised thighs
        # drapes over them rather than splitting above and below); cloth just too close steps off the surface.
        outward = _grid_normals(mid).reshape(-1, 3)
        flat = mid.reshape(-1, 3)
        check = np.arange(flat.shape[0])  # vertices to test: all, then only those that moved
        for smooth in (True, True, False, False, False):
            closest, normals, sd = _closest(scene, flat[check])
            bad = sd < need
            if not bad.any():
                break
            ids = check[bad]
            target = flat.copy()
            target[ids] = closest[bad] + normals[bad] * need
            inside = check[sd < 0.0]
            if inside.size:
                rays = np.concatenate([flat[inside], outward[inside]], axis=1).astype(np.float32)
                exit_m = scene.cast_rays(_tensor(rays))["t_hit"].numpy().astype(np.float64)
                hit = exit_m < 0.1  # a long way through (along a raised thigh): step off the surface instead
                target[inside[hit]] = flat[inside[hit]] + outward[inside[hit]] * (exit_m[hit, None] + need)
            delta = (target - flat).reshape(shape)
            if smooth:  # spread each push to its neighbours so the cloth bends instead of kinking
                for _ in range(2):
                    spread = _grid_smooth(delta)
                    longer = np.linalg.norm(spread, axis=-1) > np.linalg.norm(delta, axis=-1)
                    delta = np.where(longer[..., None], spread, delta)
            moved = delta.reshape(-1, 3)
            check = np.flatnonzero(np.abs(moved).max(axis=1) > 0.0)
            flat = flat + moved
        mid = flat.reshape(shape)
        n = _grid_normals(mid)
        outer, inner = mid + n * self._half_m, mid - n * self._half_m
        return np.concatenate([outer, inner[::-1]]).reshape(-1, 3)


def _grid_normals(grid: F64) -> F64:
    """Unit normals (K, N, 3) of a (K rings top to bottom, N counter-clockwise) grid, pointing outward."""
    along = np.gradient(grid, axis=0)  # down the skirt
    around = np.roll(grid, -1, axis=1) - np.roll(grid, 1, axis=1)
    n = np.cross(along, around)
    return np.asarray(n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12), dtype=np.float64)


def _nearest_vertices(vertices: F64, points: F64, candidates: npt.NDArray[np.bool_]) -> npt.NDArray[np.int64]:
    """Index of the nearest candidate vertex to each point (brute force over a few thousand points)."""
    ids = np.flatnonzero(candidates)
    d2 = ((points[:, None, :] - vertices[None, ids, :]) ** 2).sum(axis=-1)
    return np.asarray(ids[np.argmin(d2, axis=1)], dtype=np.int64)
