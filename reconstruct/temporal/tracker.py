"""A multi-view non-rigid tracker: an embedded deformation (ED) graph fitted to every camera's depth of a target
frame (see docs/temporal.md).

``track(source, target, params)`` deforms a source surface (surfels: points with normals, e.g. the cleaned depth
of one frame voxel-averaged) onto a target frame (one :class:`DepthView` per camera) and returns a
:class:`WarpField` that warps any point near the source surface. The energy:

- a rigid pre-alignment of the whole subject (the same solver with one node);
- multi-view projective point-to-plane data: each warped surfel is projected into every camera it faces; the
  pixel's target point and normal give one residual (gated on distance and normal agreement, Huber loss);
- embedded-deformation smoothness between graph neighbours;
- optional sparse point-to-point matches (e.g. optical flow lifted with depth, :func:`flow_matches`) against
  tangential sliding.

Gauss-Newton with Levenberg-Marquardt damping; the normal equations are assembled in 6x6 node blocks and solved
by block-Jacobi preconditioned conjugate gradients, all in compiled kernels (:mod:`reconstruct.temporal.kernels`).
Pure: numpy, scipy, OpenCV, Numba; no rig imports.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from reconstruct.errors import ReconstructError
from reconstruct.temporal import kernels

F64 = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]
I32 = npt.NDArray[np.int32]
I64 = npt.NDArray[np.int64]
U8 = npt.NDArray[np.uint8]


class TrackingError(ReconstructError):
    """The tracker cannot run on its inputs (no source surface, no target depth)."""


class TrackParams(BaseModel):
    """Parameters of the ED tracker (TEMPORAL.md section 5.2 gives their origin)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    node_spacing_m: float = Field(0.045, gt=0.01, le=0.3, description="ED node spacing, metres")
    graph_k: int = Field(8, ge=2, le=16, description="graph neighbours per node (smoothness edges)")
    anchors: int = Field(4, ge=1, le=8, description="nodes each point is skinned to")
    surfel_spacing_m: float = Field(
        0.015, gt=0.003, le=0.1, description="voxel size the source depth is averaged to (surfels)"
    )
    rigid_iterations: int = Field(
        6, ge=0, le=50, description="Gauss-Newton iterations of the rigid pre-alignment"
    )
    rigid_max_distance_m: float = Field(
        0.12, gt=0.0, le=1.0, description="association distance gate of the rigid pre-alignment, metres"
    )
    iterations: int = Field(6, ge=0, le=50, description="Gauss-Newton iterations of the non-rigid solve")
    coarse_factor: float = Field(
        2.5, ge=1.0, le=10.0, description="coarse-to-fine: a first graph this many times wider, gated as wide"
    )
    coarse_iterations: int = Field(
        0, ge=0, le=50, description="Gauss-Newton iterations of the coarse graph (0: no coarse stage)"
    )
    pcg_iterations: int = Field(60, ge=1, le=500, description="conjugate-gradient iterations per step")
    max_distance_m: float = Field(
        0.05, gt=0.0, le=0.5, description="association gate: target point within this of the warped point"
    )
    min_normal_dot: float = Field(0.6, ge=-1.0, le=1.0, description="association gate on normal agreement")
    huber_m: float = Field(0.01, gt=0.0, description="Huber threshold of the data term, metres")
    smooth_weight: float = Field(
        10.0, gt=0.0, description="weight of the ED smoothness per graph edge, relative to one data residual"
    )
    feature_weight: float = Field(
        1.0, ge=0.0, description="weight of a sparse match (3 residuals), relative to one data residual"
    )
    feature_huber_m: float = Field(0.01, gt=0.0, description="Huber threshold of the match term, metres")
    damping: float = Field(1e-3, gt=0.0, description="initial Levenberg-Marquardt damping (share of diag)")


@dataclass(frozen=True, slots=True)
class DepthView:
    """One camera's depth of one frame on an undistorted pinhole canvas: ``K`` (3, 3), ``T_world_cam`` (4, 4),
    ``depth_m`` (H, W) float32 (0 = no depth); ``colour`` (H, W, 3) uint8 RGB on the same canvas, if any;
    ``empty`` (H, W) bool where the camera is known to see empty space (background, outside the volume)."""

    camera_id: str
    K: F64
    T_world_cam: F64
    depth_m: F32
    colour: U8 | None = None
    empty: npt.NDArray[np.bool_] | None = None


@dataclass(frozen=True, slots=True)
class Surface:
    """Surfels: world points (S, 3) with unit normals (S, 3)."""

    points: F64
    normals: F64

    def __len__(self) -> int:
        return int(self.points.shape[0])


class TargetFrame:
    """A frame's cameras prepared for association: per camera world-space point and normal maps."""

    def __init__(self, views: list[DepthView], *, edge_jump_rel: float = 0.03) -> None:
        if not views:
            raise TrackingError("the target frame has no camera with depth")
        self.views = views
        self._surfaces: dict[float, Surface] = {}
        h = max(v.depth_m.shape[0] for v in views)
        w = max(v.depth_m.shape[1] for v in views)
        C = len(views)
        self.points = np.zeros((C, h, w, 3), np.float32)
        self.normals = np.zeros((C, h, w, 3), np.float32)
        self.depth = np.zeros((C, h, w), np.float32)
        # the smallest depth in each pixel's 3x3 neighbourhood (0: none): "in front of the surface" tests at
        # silhouettes, where a rounded projection may land on the surface behind
        self.depth_min = np.zeros((C, h, w), np.float32)
        self.empty = np.zeros((C, h, w), bool)
        # empty eroded by 2 pixels: away from the silhouette, where grazing surfaces project
        self.surely_empty = np.zeros((C, h, w), bool)
        self.sizes = np.array([v.depth_m.shape[:2] for v in views], np.int32)
        self.R_cw = np.empty((C, 3, 3))
        self.t_cw = np.empty((C, 3))
        self.k = np.empty((C, 4))
        self.centres = np.empty((C, 3))
        for c, v in enumerate(views):
            P, N = point_normal_maps(v, edge_jump_rel)
            hh, ww = v.depth_m.shape
            self.points[c, :hh, :ww] = P
            self.normals[c, :hh, :ww] = N
            self.depth[c, :hh, :ww] = v.depth_m
            z = np.where(v.depth_m > 0, v.depth_m, np.float32(np.inf)).astype(np.float32)
            self.depth_min[c, :hh, :ww] = np.where(np.isfinite(zmin := cv2.erode(z, _K3)), zmin, 0.0)
            if v.empty is not None:
                self.empty[c, :hh, :ww] = v.empty
                self.surely_empty[c, :hh, :ww] = cv2.erode(v.empty.astype(np.uint8), _K5).astype(bool)
            T_cw = np.linalg.inv(v.T_world_cam)
            self.R_cw[c] = T_cw[:3, :3]
            self.t_cw[c] = T_cw[:3, 3]
            self.k[c] = (v.K[0, 0], v.K[1, 1], v.K[0, 2], v.K[1, 2])
            self.centres[c] = v.T_world_cam[:3, 3]

    def surface(self, spacing_m: float) -> Surface:
        """The frame's depth as surfels: every camera's points and normals averaged per ``spacing_m`` voxel
        (computed once per spacing: a frame is the source of two trackings in a window)."""
        hit = self._surfaces.get(spacing_m)
        if hit is not None:
            return hit
        valid = np.any(self.normals != 0, axis=-1)
        surface = voxel_surfels(
            self.points[valid].astype(np.float64), self.normals[valid].astype(np.float64), spacing_m
        )
        self._surfaces[spacing_m] = surface
        return surface


_K3 = np.ones((3, 3), np.uint8)
_K5 = np.ones((5, 5), np.uint8)


def point_normal_maps(view: DepthView, edge_jump_rel: float = 0.03) -> tuple[F32, F32]:
    """World points and unit normals (H, W, 3) of a depth view; zero where there is no depth or no normal
    (an image border, a depth edge: a neighbour's depth differs by more than ``edge_jump_rel`` of it). Normals
    from central differences of the back-projected points, turned towards the camera (compiled:
    :func:`kernels.point_normal_maps`; :func:`point_normal_maps_numpy` is the same in NumPy)."""
    h, w = view.depth_m.shape
    P = np.empty((h, w, 3), np.float32)
    N = np.empty((h, w, 3), np.float32)
    K = view.K
    kernels.point_normal_maps(
        np.ascontiguousarray(view.depth_m, np.float32),
        np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.float64),
        np.ascontiguousarray(view.T_world_cam[:3, :3], np.float64),
        np.ascontiguousarray(view.T_world_cam[:3, 3], np.float64),
        float(edge_jump_rel),
        P,
        N,
    )
    return P, N


def point_normal_maps_numpy(view: DepthView, edge_jump_rel: float = 0.03) -> tuple[F32, F32]:
    """World points and unit normals (H, W, 3) of a depth view; zero where there is no depth or no normal
    (an image border, a depth edge: a neighbour's depth differs by more than ``edge_jump_rel`` of it). Normals
    from central differences of the back-projected points, turned towards the camera."""
    z = view.depth_m.astype(np.float32)
    h, w = z.shape
    K = view.K
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    pc = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)
    valid = z > 0
    ok = np.zeros_like(valid)
    zc = z[1:-1, 1:-1]
    lim = np.float32(edge_jump_rel) * zc
    neighbours = (z[1:-1, 2:], z[1:-1, :-2], z[2:, 1:-1], z[:-2, 1:-1])
    inner = valid[1:-1, 1:-1].copy()
    for nb in neighbours:
        inner &= (nb > 0) & (np.abs(nb - zc) <= lim)
    ok[1:-1, 1:-1] = inner
    du = np.zeros_like(pc)
    dv = np.zeros_like(pc)
    du[:, 1:-1] = pc[:, 2:] - pc[:, :-2]
    dv[1:-1] = pc[2:] - pc[:-2]
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1)
    ok &= norm > 0
    n = np.where(ok[..., None], n / np.maximum(norm, 1e-12)[..., None], 0.0)
    # towards the camera (at the origin): n . p < 0
    flip = np.sum(n * pc, axis=-1) > 0
    n[flip] *= -1.0
    R = view.T_world_cam[:3, :3].astype(np.float32)
    t = view.T_world_cam[:3, 3].astype(np.float32)
    P = np.where(valid[..., None], pc @ R.T + t, 0.0).astype(np.float32)
    N = (n @ R.T).astype(np.float32)
    N[~ok] = 0.0
    P[~ok] = 0.0
    return P, N


def _sums(groups: npt.NDArray[np.intp], values: F64, n: int) -> F64:
    """Per group (0..n-1) the sum of its rows of ``values`` (P, 3)."""
    return np.stack([np.bincount(groups, weights=values[:, i], minlength=n) for i in range(3)], axis=1)


def _voxel_keys(points: F64, spacing_m: float) -> npt.NDArray[np.int64]:
    """One int64 per point naming its voxel of ``spacing_m`` (21 bits per axis: +-1 million voxels)."""
    k = np.floor(points / spacing_m).astype(np.int64) + (1 << 20)
    out: npt.NDArray[np.int64] = (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]
    return out


def voxel_surfels(points: F64, normals: F64, spacing_m: float) -> Surface:
    """Points and normals averaged per voxel of ``spacing_m`` (normals renormalised; voxels whose normals
    cancel are dropped)."""
    if points.shape[0] == 0:
        return Surface(np.zeros((0, 3)), np.zeros((0, 3)))
    _, inverse, counts = np.unique(_voxel_keys(points, spacing_m), return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    n = counts.shape[0]
    p = _sums(inverse, points, n) / counts[:, None]
    nn = _sums(inverse, normals, n)
    norm = np.linalg.norm(nn, axis=1)
    keep = norm > 0.5 * counts  # normals that mostly agree
    return Surface(p[keep], nn[keep] / norm[keep, None])


# ------------------------------------------------------------------------------------------- the graph


@dataclass(frozen=True, slots=True)
class DeformationGraph:
    """ED nodes (N, 3) on the source surface, their directed smoothness edges (E, 2) and skinning sigma."""

    nodes: F64
    edges: I32
    sigma_m: float
    anchors: int

    @classmethod
    def sample(cls, surface: Surface, spacing_m: float, k: int, anchors: int) -> DeformationGraph:
        """Nodes one per ``spacing_m`` voxel of the surface (the surfel nearest the voxel's mean), edges to each
        node's ``k`` nearest nodes."""
        if len(surface) == 0:
            raise TrackingError("the source surface is empty: nothing to track")
        keys = _voxel_keys(surface.points, spacing_m)
        _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
        inverse = inverse.ravel()
        mean = _sums(inverse, surface.points, counts.shape[0]) / counts[:, None]
        _, nearest = cKDTree(surface.points).query(mean, k=1)
        nodes = surface.points[np.unique(nearest)]
        kk = min(k, nodes.shape[0] - 1)
        if kk >= 1:
            _, nbr = cKDTree(nodes).query(nodes, k=kk + 1)
            nbr = np.asarray(nbr).reshape(nodes.shape[0], kk + 1)[:, 1:]
            edges = np.stack([np.repeat(np.arange(nodes.shape[0]), kk), nbr.ravel()], axis=1).astype(np.int32)
        else:
            edges = np.zeros((0, 2), np.int32)
        return cls(nodes, edges, float(spacing_m), int(anchors))

    def skin(self, points: F64) -> tuple[I32, F64, F64]:
        """Each point's ``anchors`` nearest nodes (P, K), their weights exp(-d^2 / 2 sigma^2) normalised (P, K),
        and the distance to the nearest node (P,)."""
        k = min(self.anchors, self.nodes.shape[0])
        d, idx = cKDTree(self.nodes).query(points, k=k)
        d = np.asarray(d, np.float64).reshape(points.shape[0], k)
        idx = np.asarray(idx).reshape(points.shape[0], k).astype(np.int32)
        w = np.exp(-(d**2) / (2.0 * self.sigma_m**2))
        total = w.sum(axis=1, keepdims=True)
        # a point far from every node: the nearest node alone moves it
        far = total[:, 0] < 1e-8
        w = np.where(total > 1e-8, w / np.maximum(total, 1e-300), 0.0)
        w[far, 0] = 1.0
        return idx, w, d[:, 0]


@dataclass(slots=True)
class WarpField:
    """A fitted deformation: node rest positions, rotations and translations, per-node residuals and support,
    the rigid pre-alignment (4x4), and statistics of the solve."""

    graph: DeformationGraph
    R: F64  # (N, 3, 3)
    t: F64  # (N, 3)
    node_residual_m: F64  # (N,) mean |point-to-plane residual| of the data each node took part in
    node_support: F64  # (N,) total anchor weight of that data (0: no camera saw it)
    rigid: F64  # (4, 4)
    stats: dict[str, Any] = field(default_factory=dict)

    @property
    def nodes(self) -> F64:
        return self.graph.nodes

    def node_confidence(self, huber_m: float = 0.01, support_half: float = 2.0) -> F64:
        """Per node in [0, 1]: support / (support + ``support_half``) times exp(-(residual / huber)^2)."""
        s = self.node_support
        return (s / (s + support_half)) * np.exp(-((self.node_residual_m / huber_m) ** 2))

    def warp(self, points: F64, normals: F64 | None = None) -> tuple[F64, F64 | None, F64]:
        """Warped points (P, 3), warped normals (or None) and a per-point confidence in [0, 1]: the anchor
        weighted node confidence, zero for points farther than two node spacings from every node."""
        pts = np.ascontiguousarray(points, np.float64)
        idx, w, dmin = self.graph.skin(pts)
        out_x = np.empty_like(pts)
        nrm = np.zeros((0, 3)) if normals is None else np.ascontiguousarray(normals, np.float64)
        out_n = np.empty_like(nrm)
        kernels.warp_points(pts, nrm, idx, w, self.graph.nodes, self.R, self.t, out_x, out_n)
        conf = np.sum(w * self.node_confidence()[idx], axis=1)
        conf[dmin > 2.0 * self.graph.sigma_m] = 0.0
        return out_x, (out_n if normals is not None else None), conf


def identity_field(graph: DeformationGraph) -> WarpField:
    n = graph.nodes.shape[0]
    return WarpField(
        graph,
        np.broadcast_to(np.eye(3), (n, 3, 3)).copy(),
        np.zeros((n, 3)),
        np.zeros(n),
        np.zeros(n),
        np.eye(4),
    )


# --------------------------------------------------------------------------------------------- solving


@dataclass(frozen=True, slots=True)
class Matches:
    """Sparse correspondences: source points (M, 3) at the source frame and their targets (M, 3); with the
    target's unit normals (M, 3) only their tangential part counts (zero rows: all of it)."""

    source: F64
    target: F64
    normals: F64 | None = None

    def __len__(self) -> int:
        return int(self.source.shape[0])

    @staticmethod
    def concatenate(parts: list[Matches]) -> Matches:
        """Several cameras' matches as one set (normals kept where every part has them)."""
        if not parts:
            return Matches(np.zeros((0, 3)), np.zeros((0, 3)))
        normals = None
        if all(m.normals is not None for m in parts):
            normals = np.concatenate([m.normals for m in parts if m.normals is not None])
        return Matches(
            np.concatenate([m.source for m in parts]), np.concatenate([m.target for m in parts]), normals
        )


def _pattern(n: int, groups: list[I32], edges: I32) -> tuple[I64, I32]:
    """Block CSR pattern (row_ptr, cols) of the normal equations: every pair of nodes sharing a point, every
    edge in both directions, the diagonal."""
    pairs: list[npt.NDArray[np.integer[Any]]] = [np.stack([np.arange(n), np.arange(n)], axis=1)]
    for a in groups:
        if a.size:
            K = a.shape[1]
            pairs.append(np.stack([np.repeat(a, K, axis=1).ravel(), np.tile(a, (1, K)).ravel()], axis=1))
    if edges.size:
        pairs.append(edges)
        pairs.append(edges[:, ::-1])
    allp = np.concatenate(pairs).astype(np.int64)
    key = np.unique(allp[:, 0] * n + allp[:, 1])
    rows = key // n
    cols = (key % n).astype(np.int32)
    row_ptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(rows, minlength=n), out=row_ptr[1:])
    return row_ptr, cols


class _Problem:
    """One graph's solve state: surfels and matches skinned to the nodes, the target, the block pattern."""

    def __init__(
        self,
        graph: DeformationGraph,
        source: Surface,
        target: TargetFrame,
        matches: Matches | None,
        params: TrackParams,
    ) -> None:
        self.graph = graph
        self.p = params
        self.target = target
        self.v = np.ascontiguousarray(source.points, np.float64)
        self.n = np.ascontiguousarray(source.normals, np.float64)
        self.idx, self.w, _ = graph.skin(self.v)
        if matches is not None and len(matches) and params.feature_weight > 0:
            self.mv = np.ascontiguousarray(matches.source, np.float64)
            self.mt = np.ascontiguousarray(matches.target, np.float64)
            mn = matches.normals if matches.normals is not None else np.zeros_like(self.mt)
            self.mn = np.ascontiguousarray(mn, np.float64)
            self.midx, self.mw, _ = graph.skin(self.mv)
        else:
            self.mv = np.zeros((0, 3))
            self.mt = np.zeros((0, 3))
            self.mn = np.zeros((0, 3))
            self.midx = np.zeros((0, self.idx.shape[1]), np.int32)
            self.mw = np.zeros((0, self.idx.shape[1]))
        N = graph.nodes.shape[0]
        self.row_ptr, self.cols = _pattern(N, [self.idx, self.midx], graph.edges)
        S, C = self.v.shape[0], target.R_cw.shape[0]
        self.a_point = np.empty(S * C, np.int32)
        self.a_q = np.empty((S * C, 3))
        self.a_qn = np.empty((S * C, 3))
        self.x = np.empty_like(self.v)
        self.nx = np.empty_like(self.n)
        self.mx = np.empty_like(self.mv)

    def warp(self, R: F64, t: F64) -> None:
        g = self.graph.nodes
        kernels.warp_points(self.v, self.n, self.idx, self.w, g, R, t, self.x, self.nx)
        if self.mv.shape[0]:
            kernels.warp_points(self.mv, np.zeros((0, 3)), self.midx, self.mw, g, R, t, self.mx, self.mx[:0])

    def associate(self, max_distance: float) -> int:
        T = self.target
        count: int = kernels.associate(
            self.x,
            self.nx,
            T.R_cw,
            T.t_cw,
            T.k,
            T.centres,
            T.points,
            T.normals,
            T.sizes,
            max_distance,
            self.p.min_normal_dot,
            self.a_point,
            self.a_q,
            self.a_qn,
        )
        return count

    def energy(self, R: F64, t: F64, count: int, smooth: bool, warped: bool = False) -> float:
        """The robust energy of the ``count`` fixed correspondences at (R, t); ``warped``: the points are
        already warped to (R, t)."""
        if not warped:
            self.warp(R, t)
        p = self.p
        e: float = kernels.point_to_plane_energy(
            self.a_point, self.a_q, self.a_qn, count, self.x, 1.0, p.huber_m
        )
        if self.mv.shape[0]:
            e += kernels.point_to_point_energy(self.mx, self.mt, self.mn, p.feature_weight, p.feature_huber_m)
        if smooth:
            e += kernels.smoothness_energy(self.graph.edges, self.graph.nodes, R, t, p.smooth_weight)
        return e

    def solve(
        self, R: F64, t: F64, iterations: int, max_distance: float, smooth: bool, log: list[dict[str, Any]]
    ) -> tuple[F64, F64, int]:
        """``iterations`` LM steps from (R, t), re-associating before each; returns the state and the last
        association count."""
        p = self.p
        g = self.graph.nodes
        N = g.shape[0]
        nblocks = self.cols.shape[0]
        mu = p.damping
        count = 0
        for _ in range(iterations):
            t0 = time.perf_counter()
            self.warp(R, t)
            count = self.associate(max_distance)
            e = self.energy(R, t, count, smooth, warped=True)
            t1 = time.perf_counter()
            H = np.zeros((nblocks, 6, 6))
            b = np.zeros((N, 6))
            kernels.assemble_point_to_plane(
                H, b, self.row_ptr, self.cols, self.a_point, self.a_q, self.a_qn, count,
                self.x, self.v, self.idx, self.w, g, R, 1.0, p.huber_m,
            )  # fmt: skip
            if self.mv.shape[0]:
                kernels.assemble_point_to_point(
                    H, b, self.row_ptr, self.cols, self.mx, self.mt, self.mn, self.mv, self.midx, self.mw, g, R,
                    p.feature_weight, p.feature_huber_m,
                )  # fmt: skip
            if smooth and self.graph.edges.size:
                kernels.assemble_smoothness(
                    H, b, self.row_ptr, self.cols, self.graph.edges, g, R, t, p.smooth_weight
                )
            t2 = time.perf_counter()
            dpos = _diag_blocks(self.row_ptr, self.cols)
            six = np.arange(6)
            Hd = H[dpos[:, None], six[None, :], six[None, :]]  # (N, 6) diagonals
            scale = float(np.mean(Hd)) if Hd.size else 1.0
            accepted = False
            used = 0
            for _try in range(4):
                Hs = H.copy()
                Hs[dpos[:, None], six[None, :], six[None, :]] += mu * Hd + 1e-6 * scale + 1e-12
                dx, used = kernels.pcg(Hs, self.row_ptr, self.cols, -b, p.pcg_iterations, 1e-6)
                R_new = np.empty_like(R)
                t_new = np.empty_like(t)
                kernels.apply_increment(R, t, dx, R_new, t_new)
                e_new = self.energy(R_new, t_new, count, smooth)
                if e_new <= e or count == 0:
                    R, t = R_new, t_new
                    mu = max(mu / 3.0, 1e-7)
                    accepted = True
                    break
                mu *= 10.0
            t3 = time.perf_counter()
            log.append(
                {
                    "nodes": N,
                    "correspondences": count,
                    "energy": e,
                    "accepted": accepted,
                    "pcg": int(used),
                    "associate_s": t1 - t0,
                    "assemble_s": t2 - t1,
                    "solve_s": t3 - t2,
                }
            )
        return R, t, count


def _diag_blocks(row_ptr: I64, cols: I32) -> I64:
    """Index of each row's diagonal block in the CSR pattern."""
    n = row_ptr.shape[0] - 1
    rows = np.repeat(np.arange(n), np.diff(row_ptr))
    pos = np.flatnonzero(cols == rows)
    return pos.astype(np.int64)


def track(
    source: Surface,
    target: TargetFrame,
    params: TrackParams | None = None,
    matches: Matches | None = None,
) -> WarpField:
    """Deforms ``source`` onto ``target``: a rigid pre-alignment, then the ED solve (see the module text)."""
    p = params or TrackParams()
    if len(source) < 10:
        raise TrackingError(f"the source surface has {len(source)} surfels: too few to track")
    t_start = time.perf_counter()
    log: list[dict[str, Any]] = []
    # rigid: one node at the centroid, every surfel fully anchored to it
    centre = source.points.mean(axis=0)
    rigid_graph = DeformationGraph(centre[None, :], np.zeros((0, 2), np.int32), 1e9, 1)
    R = np.eye(3)[None].copy()
    t = np.zeros((1, 3))
    if p.rigid_iterations:
        rigid = _Problem(rigid_graph, source, target, matches, p)
        R, t, _ = rigid.solve(R, t, p.rigid_iterations, p.rigid_max_distance_m, False, log)
    T_rigid = np.eye(4)
    T_rigid[:3, :3] = R[0]
    T_rigid[:3, 3] = centre + t[0] - R[0] @ centre
    t_rigid = time.perf_counter()
    graph = DeformationGraph.sample(source, p.node_spacing_m, p.graph_k, p.anchors)
    N = graph.nodes.shape[0]
    problem = _Problem(graph, source, target, matches, p)
    Rn = np.broadcast_to(R[0], (N, 3, 3)).copy()
    # node k: R (g_k - c) + c + t_rigid = g_k + t_k
    tn = (graph.nodes - centre) @ R[0].T + centre + t[0] - graph.nodes
    if p.coarse_iterations and p.coarse_factor > 1.0:
        # coarse to fine: a graph of wider spacing, gated wider, follows what moved beyond the fine gate first;
        # the fine nodes start where it moved them (rotation of the nearest coarse node)
        coarse = DeformationGraph.sample(source, p.node_spacing_m * p.coarse_factor, p.graph_k, p.anchors)
        Nc = coarse.nodes.shape[0]
        Rc = np.broadcast_to(R[0], (Nc, 3, 3)).copy()
        tc = (coarse.nodes - centre) @ R[0].T + centre + t[0] - coarse.nodes
        cp = _Problem(coarse, source, target, matches, p)
        Rc, tc, _ = cp.solve(Rc, tc, p.coarse_iterations, p.coarse_factor * p.max_distance_m, True, log)
        cfield = WarpField(coarse, Rc, tc, np.zeros(Nc), np.zeros(Nc), T_rigid)
        moved, _, _ = cfield.warp(graph.nodes)
        tn = moved - graph.nodes
        _, nearest = cKDTree(coarse.nodes).query(graph.nodes)
        Rn = Rc[np.asarray(nearest)].copy()
    t_graph = time.perf_counter()
    count = 0
    if p.iterations:
        Rn, tn, count = problem.solve(Rn, tn, p.iterations, p.max_distance_m, True, log)
    # final association at the solution: per-node residuals and support
    problem.warp(Rn, tn)
    count = problem.associate(p.max_distance_m)
    res, support = kernels.node_residuals(
        problem.a_point, problem.a_q, problem.a_qn, count, problem.x, problem.idx, problem.w, N
    )
    t_end = time.perf_counter()
    r_all = np.abs(
        np.sum(problem.a_qn[:count] * (problem.x[problem.a_point[:count]] - problem.a_q[:count]), axis=1)
    )
    stats = {
        "surfels": len(source),
        "nodes": N,
        "edges": int(graph.edges.shape[0]),
        "matches": 0 if matches is None else len(matches),
        "correspondences": int(count),
        "residual_mean_m": float(r_all.mean()) if count else None,
        "residual_p90_m": float(np.percentile(r_all, 90)) if count else None,
        "observed_share": float(np.mean(support > 0)),
        "rigid_s": t_rigid - t_start,
        "graph_s": t_graph - t_rigid,
        "solve_s": t_end - t_graph,
        "total_s": t_end - t_start,
        "iterations": log,
    }
    return WarpField(graph, Rn, tn, res, support, T_rigid, stats)


# ------------------------------------------------------------------------------------------ flow matches


def flow_matches(
    source: DepthView,
    target: DepthView,
    source_points: F32,
    target_points: F32,
    target_normals: F32 | None = None,
    *,
    per_camera: int = 600,
    max_motion_m: float = 0.15,
    fb_max_px: float = 1.0,
    seed: int = 0,
) -> Matches:
    """Sparse 3-D matches from dense optical flow (OpenCV DIS) between one camera's colour at the source and
    the target frame, lifted with each frame's depth (``*_points``: world point maps (H, W, 3), zero = none;
    with ``target_normals`` the matches carry the target's normals, so only their tangential part counts):
    forward-backward consistent to ``fb_max_px``, moving less than ``max_motion_m``, at most ``per_camera``
    of them spread at random over the pixels with depth in both frames."""
    if source.colour is None or target.colour is None:
        return Matches(np.zeros((0, 3)), np.zeros((0, 3)))
    g0 = cv2.cvtColor(source.colour, cv2.COLOR_RGB2GRAY)
    g1 = cv2.cvtColor(target.colour, cv2.COLOR_RGB2GRAY)
    dis = cv2.DISOpticalFlow.create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    fwd = np.asarray(dis.calc(g0, g1, None), np.float32)  # type: ignore[call-overload]
    bwd = np.asarray(dis.calc(g1, g0, None), np.float32)  # type: ignore[call-overload]
    h, w = g0.shape
    valid0 = np.any(source_points[:h, :w] != 0, axis=-1)
    rows, cols = np.nonzero(valid0)
    if rows.size == 0:
        return Matches(np.zeros((0, 3)), np.zeros((0, 3)))
    u1 = cols + fwd[rows, cols, 0]
    v1 = rows + fwd[rows, cols, 1]
    ui = np.round(u1).astype(np.int64)
    vi = np.round(v1).astype(np.int64)
    inside = (ui >= 0) & (vi >= 0) & (ui < w) & (vi < h)
    rows, cols, u1, v1, ui, vi = rows[inside], cols[inside], u1[inside], v1[inside], ui[inside], vi[inside]
    back = bwd[vi, ui]
    fb = np.hypot(u1 + back[:, 0] - cols, v1 + back[:, 1] - rows)
    p0 = source_points[rows, cols].astype(np.float64)
    p1 = target_points[vi, ui].astype(np.float64)
    n1 = np.zeros_like(p1) if target_normals is None else target_normals[vi, ui].astype(np.float64)
    ok = (fb <= fb_max_px) & np.any(p1 != 0, axis=1) & (np.linalg.norm(p1 - p0, axis=1) <= max_motion_m)
    p0, p1, n1 = p0[ok], p1[ok], n1[ok]
    if p0.shape[0] > per_camera:
        pick = np.random.default_rng(seed).choice(p0.shape[0], per_camera, replace=False)
        p0, p1, n1 = p0[pick], p1[pick], n1[pick]
    return Matches(p0, p1, n1 if target_normals is not None else None)
