"""PIFu inference: one frame's views -> a coloured triangle mesh, by coarse-to-fine evaluation of the occupancy.

The encoder runs once per frame; then the occupancy is evaluated on a grid over ``bounds``, coarse to fine as PIFu
does: every point of a coarse grid (``coarse_voxel_m``, rounded to ``voxel_m`` times a power of two) is
evaluated, and each level halves the spacing. Going from one level to the next, the values are first upsampled
trilinearly (exact at the points already known, the mean of the neighbours in between); then only the points of
*refined* cells are evaluated by the network: cells whose eight corner values come within ``refine_band`` of the
0.5 level (``max >= 0.5 - band`` and ``min <= 0.5 + band``; band 0 = the corners straddle 0.5). The other cells
keep their upsampled values, so the fine grid is complete and marching cubes (scikit-image, level 0.5) runs on it
as on a dense evaluation. Since the criterion is re-evaluated on every level's complete grid, a surface that
crosses into an unrefined cell through a refined neighbour's face is followed at the next level.

Visual-hull prefilter (``hull_prefilter``): a point that projects into a view's crop but outside that view's
(slightly dilated) mask is outside the subject, and gets occupancy 0 without a network query. Views that do not
see the point (behind the camera, or outside the crop: the crop only holds the subject's surroundings) say
nothing, unless the view's full image rectangle is known (``image_rects``, in crop pixels): then a point inside
the camera's image but outside the crop is outside too (the crop contains the whole mask). Points hidden from
every view are never carved. Depth dropouts inside a silhouette would carve the subject: ``hull_dilate_px``
closes small ones.

Bounds (:func:`hull_bounds`): the capture volume's bounding box intersected with the bounding box of the visual
hull of the masks (points of a 3 cm grid inside the silhouettes of two views and outside none that sees them,
with the full image rectangles: space no camera sees, e.g. above the cameras' fields of view, is left out),
padded by a margin. Both variants use it (the RGB one has no depth); for RGB-D the silhouettes are those of the
cleaned depth, so the box also holds the fused depth points.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F
from scipy import ndimage
from torch import Tensor

from reconstruct.errors import ReconstructError
from reconstruct.meshdata import MeshData
from reconstruct.pifu.model import PifuNetConfig, ViewBatch
from reconstruct.pifu.views import FrameViews
from reconstruct.volume import CaptureVolume

log = logging.getLogger(__name__)

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

LEVEL = 0.5
DEFAULT_REFINE_BAND = 0.25


class ImplicitModel(Protocol):
    """What inference needs of a network (:class:`reconstruct.pifu.model.MultiViewPifu` is one)."""

    cfg: PifuNetConfig

    def encode(self, views: ViewBatch) -> Any: ...

    def occupancy(self, enc: Any, points: Tensor) -> Tensor: ...

    def query_colour(self, enc: Any, points: Tensor) -> Tensor: ...


def image_rect_in_crop(K_crop: F32, K_image: F64, width: int, height: int) -> F32:
    """The full (undistorted) camera image ``width`` x ``height`` with pinhole ``K_image`` as a rectangle
    [u0, v0, u1, v1] in the pixels of a crop whose pinhole is ``K_crop`` (the crop is a scale and a shift)."""
    su = float(K_crop[0, 0]) / float(K_image[0, 0])
    sv = float(K_crop[1, 1]) / float(K_image[1, 1])
    ou = float(K_crop[0, 2]) - su * float(K_image[0, 2])
    ov = float(K_crop[1, 2]) - sv * float(K_image[1, 2])
    return np.array(
        [-0.5 * su + ou, -0.5 * sv + ov, (width - 0.5) * su + ou, (height - 0.5) * sv + ov], np.float32
    )


class _Hull:
    """Visual-hull test of world points against the views' masks (torch, vectorized over points and views)."""

    def __init__(self, views: FrameViews, dilate_px: int, image_rects: F32 | None) -> None:
        mask = torch.from_numpy(np.ascontiguousarray(views.mask))  # (V, 1, S, S)
        if dilate_px > 0:
            k = 2 * dilate_px + 1
            mask = F.max_pool2d(mask, k, stride=1, padding=dilate_px)
        self.mask = mask[:, 0] > 0.5  # (V, S, S)
        self.size = views.size
        T = torch.from_numpy(np.ascontiguousarray(views.T_cam_world, np.float32))
        self.R = T[:, :3, :3]
        self.t = T[:, :3, 3]
        self.K = torch.from_numpy(np.ascontiguousarray(views.K, np.float32))
        self.rects = None if image_rects is None else torch.from_numpy(np.asarray(image_rects, np.float32))

    def test(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """(N, 3) world points -> outside (N,) bool: outside the silhouette of at least one view that sees the
        point, and inside (N,) int: the number of views whose silhouette holds the point."""
        p = points.to(self.R.dtype)
        pc = torch.einsum("vij,nj->vni", self.R, p) + self.t[:, None, :]  # (V, N, 3)
        z = pc[..., 2]
        front = z > 1e-3
        zs = z.clamp(min=1e-3)
        u = self.K[:, 0, 0, None] * pc[..., 0] / zs + self.K[:, 0, 2, None]
        v = self.K[:, 1, 1, None] * pc[..., 1] / zs + self.K[:, 1, 2, None]
        s = self.size
        in_crop = front & (u >= -0.5) & (u < s - 0.5) & (v >= -0.5) & (v < s - 0.5)
        iu = torch.round(u).clamp(0, s - 1).long()
        iv = torch.round(v).clamp(0, s - 1).long()
        vidx = torch.arange(self.mask.shape[0])[:, None].expand_as(iu)
        in_mask = self.mask[vidx, iv, iu] & in_crop
        out = in_crop & ~in_mask
        if self.rects is not None:
            r = self.rects[:, None, :]
            in_image = front & (u >= r[..., 0]) & (u < r[..., 2]) & (v >= r[..., 1]) & (v < r[..., 3])
            out |= in_image & ~in_crop
        return out.any(dim=0), in_mask.sum(dim=0)

    def outside(self, points: Tensor) -> Tensor:
        return self.test(points)[0]


def hull_bounds(
    views: FrameViews,
    volume: CaptureVolume,
    image_rects: F32 | None = None,
    *,
    step_m: float = 0.03,
    margin_m: float = 0.04,
    dilate_px: int = 2,
    batch_points: int = 262_144,
) -> tuple[F64, F64] | None:
    """The box to evaluate: the capture volume's bounding box cut to the box of the visual hull (points of a
    ``step_m`` grid inside the silhouettes of at least two views (one if there is one) and outside none that
    sees them: a stray pixel in one view's mask does not widen the box; components under 5% of the largest
    are dropped), padded by
    ``margin_m`` + ``step_m``; None if no point of the volume is in the hull (nobody there). Without
    ``image_rects``, a point outside a view's crop counts as outside (the subject must be in every view's
    field of view)."""
    lo, hi = volume.bounds()
    if image_rects is None:
        big = 1e9
        image_rects = np.tile(np.array([-big, -big, big, big], np.float32), (views.n_views, 1))
    hull = _Hull(views, dilate_px, image_rects)
    min_inside = min(2, views.n_views)  # a stray mask pixel of one view does not widen the box
    axes = [np.arange(lo[i], hi[i] + 0.5 * step_m, step_m) for i in range(3)]
    shape = tuple(a.size for a in axes)
    inside = np.zeros(shape, dtype=bool)
    gx, gy = np.meshgrid(axes[0], axes[1], indexing="ij")
    per_slab = max(1, batch_points // gx.size)
    with torch.inference_mode():
        for k0 in range(0, shape[2], per_slab):  # a loop over slabs of z, not over points
            zs = axes[2][k0 : k0 + per_slab]
            pts = np.stack(
                np.broadcast_arrays(gx[..., None], gy[..., None], zs[None, None, :]), axis=-1
            ).reshape(-1, 3)
            outside, n_inside = hull.test(torch.from_numpy(pts.astype(np.float32)))
            keep = ((n_inside >= min_inside) & ~outside).numpy() & volume.contains(pts)
            inside[:, :, k0 : k0 + per_slab] = keep.reshape(shape[0], shape[1], -1)
    if not inside.any():
        return None
    # specks (stray mask pixels of two views meeting) go: keep components with >= 5% of the largest's cells
    labels, n = ndimage.label(inside)
    if n > 1:
        counts = np.bincount(labels.ravel())[1:]
        inside = np.isin(labels, 1 + np.flatnonzero(counts >= 0.05 * counts.max()))
    idx = np.argwhere(inside)
    bmin = np.array([axes[i][idx[:, i].min()] for i in range(3)]) - (margin_m + step_m)
    bmax = np.array([axes[i][idx[:, i].max()] for i in range(3)]) + (margin_m + step_m)
    return np.maximum(bmin, lo), np.minimum(bmax, hi)


def _levels(voxel_m: float, coarse_voxel_m: float) -> int:
    if voxel_m <= 0 or coarse_voxel_m < voxel_m:
        raise ReconstructError(
            f"coarse_voxel_m ({coarse_voxel_m}) must be at least voxel_m ({voxel_m}), both positive"
        )
    return max(0, round(math.log2(coarse_voxel_m / voxel_m)))


def _empty_mesh(colour: bool) -> MeshData:
    return MeshData(
        np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.uint8) if colour else None
    )


def extract_surface(
    model: ImplicitModel,
    views: FrameViews,
    *,
    bounds_min: npt.ArrayLike,
    bounds_max: npt.ArrayLike,
    voxel_m: float = 0.005,
    coarse_voxel_m: float = 0.04,
    batch_points: int = 65536,
    colour: bool = True,
    refine_band: float = DEFAULT_REFINE_BAND,
    hull_prefilter: bool = True,
    hull_dilate_px: int = 2,
    image_rects: F32 | None = None,
    min_component_triangles: int = 300,
    min_component_share: float = 0.02,
) -> tuple[MeshData, dict[str, Any]]:
    """The surface (occupancy 0.5) of one frame in world metres, with vertex colours from the colour head when
    the model has one and ``colour``; see the module docstring. ``coarse_voxel_m == voxel_m`` evaluates the
    fine grid densely. Stats: grid shape, levels, points evaluated per level (network queries), points the hull
    skipped, triangles before/after small components went, and ``timings_s`` per stage (encode, grid, mesh,
    colour)."""
    t0 = time.perf_counter()
    b_min = np.asarray(bounds_min, np.float64).reshape(3)
    b_max = np.asarray(bounds_max, np.float64).reshape(3)
    if not np.all(b_max > b_min):
        raise ReconstructError(
            f"empty bounds {b_min.tolist()} .. {b_max.tolist()}: bounds_max must exceed bounds_min"
        )
    levels = _levels(voxel_m, coarse_voxel_m)
    stride = 2**levels
    coarse = voxel_m * stride
    n0 = np.maximum(np.ceil((b_max - b_min) / coarse).astype(np.int64) + 1, 2)
    n_fine = (n0 - 1) * stride + 1
    origin = b_min
    want_colour = colour and bool(model.cfg.colour)
    stats: dict[str, Any] = {
        "grid": [int(x) for x in n_fine],
        "voxel_m": voxel_m,
        "coarse_voxel_m": coarse,
        "levels": levels + 1,
        "points_dense": int(np.prod(n_fine)),
        "points_per_level": [],
        "hull_skipped": 0,
    }
    with torch.inference_mode():
        enc = model.encode(ViewBatch.from_views([views]))
        t1 = time.perf_counter()
        hull = _Hull(views, hull_dilate_px, image_rects) if hull_prefilter else None

        def evaluate(idx: Tensor, step: float) -> Tensor:
            """Occupancy at integer grid indices (N, 3) of a level with spacing ``step``."""
            pts = (torch.from_numpy(origin)[None, :] + idx.double() * step).float()
            out = torch.zeros(idx.shape[0], dtype=torch.float32)
            todo = torch.arange(idx.shape[0])
            if hull is not None:
                outside = hull.outside(pts)
                stats["hull_skipped"] += int(outside.sum())
                todo = todo[~outside]
            for s in range(0, todo.numel(), batch_points):
                sel = todo[s : s + batch_points]
                occ = model.occupancy(enc, pts[sel][None])
                out[sel] = occ[0].float()
            stats["points_per_level"].append(int(todo.numel()))
            return out

        # level 0: every point of the coarse grid
        g = torch.stack(torch.meshgrid(*[torch.arange(int(n)) for n in n0], indexing="ij"), dim=-1)
        grid = evaluate(g.reshape(-1, 3), coarse).reshape(*[int(n) for n in n0])
        step = coarse
        for _ in range(levels):
            shape = [2 * s - 1 for s in grid.shape]
            up = F.interpolate(grid[None, None], size=shape, mode="trilinear", align_corners=True)[0, 0]
            g5 = grid[None, None]
            cmax = F.max_pool3d(g5, 2, stride=1)
            cmin = -F.max_pool3d(-g5, 2, stride=1)
            refine = (cmax >= LEVEL - refine_band) & (cmin <= LEVEL + refine_band)  # (1, 1, n-1, n-1, n-1)
            centres = torch.zeros((1, 1, *shape), dtype=torch.float32)
            centres[..., 1::2, 1::2, 1::2] = refine.float()
            need = F.max_pool3d(centres, 3, stride=1, padding=1)[0, 0] > 0  # the 3x3x3 points of each cell
            need[::2, ::2, ::2] = False  # known from the coarser level
            step /= 2.0
            idx = torch.nonzero(need)
            if idx.shape[0]:
                up[need] = evaluate(idx, step)
            else:
                stats["points_per_level"].append(0)
            grid = up
        stats["points_evaluated"] = int(sum(stats["points_per_level"]))
        t2 = time.perf_counter()
        mesh = _marching_cubes(grid.numpy(), origin, voxel_m, want_colour)
        stats["triangles_raw"] = mesh.n_triangles
        if mesh.n_triangles and (min_component_triangles > 0 or min_component_share > 0):
            mesh = mesh.without_small_components(min_component_triangles, min_component_share)
        t3 = time.perf_counter()
        if want_colour and mesh.n_vertices:
            verts = torch.from_numpy(mesh.vertices_m).float()
            rgb = torch.cat(
                [
                    model.query_colour(enc, verts[s : s + batch_points][None])[0]
                    for s in range(0, verts.shape[0], batch_points)
                ]
            )
            colours = np.clip(np.round(rgb.numpy() * 255.0), 0, 255).astype(np.uint8)
            mesh = MeshData(mesh.vertices_m, mesh.triangles, colours)
        t4 = time.perf_counter()
    stats.update(
        triangles=mesh.n_triangles,
        vertices=mesh.n_vertices,
        timings_s={"encode": t1 - t0, "grid": t2 - t1, "mesh": t3 - t2, "colour": t4 - t3},
    )
    log.debug("PIFu surface: %s", stats)
    return mesh, stats


def _marching_cubes(values: F32, origin: F64, voxel_m: float, colour: bool) -> MeshData:
    """Marching cubes at 0.5 on the complete grid; a layer of 0 around it closes the surface at the bounds.
    Triangles counter-clockwise seen from outside (outside = low occupancy)."""
    from skimage.measure import marching_cubes as _mc

    marching_cubes: Any = _mc  # untyped

    if not (values.max() >= LEVEL and values.min() <= LEVEL):
        return _empty_mesh(colour)
    padded = np.pad(values, 1, mode="constant", constant_values=0.0)
    verts, faces, _, _ = marching_cubes(padded, level=LEVEL, spacing=(voxel_m,) * 3)
    v = verts.astype(np.float64) - voxel_m + origin[None, :]
    # scikit-image orients faces for a high-inside field so that they wind clockwise from outside: flip them
    t = np.ascontiguousarray(faces[:, ::-1]).astype(np.int32)
    return MeshData(v, t, np.zeros((v.shape[0], 3), np.uint8) if colour else None)
