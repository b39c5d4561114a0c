"""Training samples for PIFu: occupancy-labelled points around a true surface, and colour samples on it.

Occupancy (PIFu's scheme, see ../shared/ANCHORS.md): area-weighted surface points moved by Gaussian offsets
(split over ``sigmas_m``: a large sigma for the global shape, a small one for detail) plus uniform points in the
padded bounding box, 16 near-surface points to 1 uniform one, then balanced to equal inside and outside counts
where the pools allow it. Labels come from Open3D's ``RaycastingScene.compute_occupancy`` with several random
rays voting (a single ray can graze an edge).

The solid. A simulated subject's truth mesh is the dressed body plus separate closed parts: eyeballs and teeth
(which overlap the head) and, for a skirt, a closed shell ``thickness_mm`` thick hanging from the waist. Ray
parity over the merged mesh would call a point inside two overlapping parts "outside", so each connected
component is labelled on its own and the solid is their union. The air under a skirt (between the legs, inside
the hem) is *outside*: the skirt is solid fabric only, exactly as the truth surface that evaluation measures
against. Filling the bell instead would give the reconstruction a hem disc (about 0.2 m^2) far from any true
surface, which costs more accuracy than the unseen inner surfaces ever could.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from reconstruct.errors import ReconstructError
from reconstruct.meshdata import MeshData
from reconstruct.solid import OCCUPANCY_RAYS, OccupancyOracle

__all__ = [
    "OCCUPANCY_RAYS",
    "OccupancyOracle",
    "SurfaceSamples",
    "colour_samples",
    "occupancy_samples",
    "sample_surface_bary",
]

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

DEFAULT_SIGMAS_M = (0.05, 0.01)
UNIFORM_RATIO = 1.0 / 16.0
BOUNDS_PAD_M = 0.1  # the uniform box is the mesh's bounding box grown by this much per side


@dataclass(frozen=True, slots=True)
class SurfaceSamples:
    """Area-uniform samples on a mesh: points (n, 3), unit face normals (n, 3), faces (n,), barycentrics (n, 3)."""

    points: F64
    normals: F64
    faces: I64
    barycentric: F64


def sample_surface_bary(mesh: MeshData, n: int, rng: np.random.Generator) -> SurfaceSamples:
    """``n`` area-uniform surface samples with their triangle and barycentric coordinates."""
    v, t = mesh.vertices_m, mesh.triangles
    if mesh.n_triangles == 0:
        raise ReconstructError("cannot sample an empty mesh (no triangles)")
    cross = mesh.face_cross()
    area2 = np.linalg.norm(cross, axis=1)
    total = float(area2.sum())
    if not total > 0:
        raise ReconstructError("cannot sample a mesh of zero area")
    face = rng.choice(t.shape[0], size=n, p=area2 / total).astype(np.int64)
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    bary = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1)
    tri = v[t[face]]  # (n, 3, 3)
    points = np.einsum("nk,nkj->nj", bary, tri)
    normals = cross[face] / np.maximum(area2[face], 1e-30)[:, None]
    return SurfaceSamples(points, normals, face, bary)


def _box(mesh: MeshData, bounds: tuple[npt.ArrayLike, npt.ArrayLike] | None) -> tuple[F64, F64]:
    if bounds is not None:
        lo, hi = (np.asarray(b, dtype=np.float64).reshape(3) for b in bounds)
        if not np.all(hi > lo):
            raise ReconstructError(f"sampling bounds need min < max on every axis, got {lo} and {hi}")
        return lo, hi
    v = mesh.vertices_m
    return v.min(axis=0) - BOUNDS_PAD_M, v.max(axis=0) + BOUNDS_PAD_M


def occupancy_samples(
    mesh: MeshData,
    n: int,
    rng: np.random.Generator,
    sigmas_m: tuple[float, ...] = DEFAULT_SIGMAS_M,
    uniform_ratio: float = UNIFORM_RATIO,
    bounds: tuple[npt.ArrayLike, npt.ArrayLike] | None = None,
    *,
    oracle: OccupancyOracle | None = None,
) -> tuple[F32, F32]:
    """``n`` points (n, 3) float32 with occupancy labels (n,) float32 (1 = inside), in random order.

    ``round(n * uniform_ratio / (1 + uniform_ratio))`` points are uniform in ``bounds`` (default: the mesh's
    bounding box padded by 10 cm), the rest surface samples with a Gaussian offset (the sigmas share them
    equally). The near-surface points are drawn so that inside and outside end up with ``n / 2`` each (the
    uniform points count too); if a class runs short (a tiny solid), the other fills in.
    """
    if n < 2:
        raise ReconstructError(f"ask for at least 2 occupancy samples, got {n}")
    if not sigmas_m or min(sigmas_m) <= 0:
        raise ReconstructError(f"sigmas must be positive, got {sigmas_m}")
    if uniform_ratio < 0:
        raise ReconstructError(f"uniform_ratio must be >= 0, got {uniform_ratio}")
    oracle = oracle or OccupancyOracle(mesh)
    lo, hi = _box(mesh, bounds)
    n_uniform = round(n * uniform_ratio / (1.0 + uniform_ratio))
    uni = lo + rng.random((n_uniform, 3)) * (hi - lo)
    uni_in = oracle.inside(uni)
    want_in = max(n // 2 - int(uni_in.sum()), 0)
    want_out = max((n - n // 2) - int((~uni_in).sum()), 0)
    n_near = n - n_uniform
    # near-surface pool: offsets straddle the surface, so about half of each sigma's points fall inside
    pool_n = max(2 * n_near, 64)
    surf = sample_surface_bary(mesh, pool_n, rng).points
    sig = np.repeat(np.asarray(sigmas_m, np.float64), -(-pool_n // len(sigmas_m)))[:pool_n]
    rng.shuffle(sig)
    near = surf + rng.normal(size=(pool_n, 3)) * sig[:, None]
    near_in = oracle.inside(near)
    idx_in = np.flatnonzero(near_in)
    idx_out = np.flatnonzero(~near_in)
    take_in = min(want_in, idx_in.size)
    take_out = min(want_out, idx_out.size)
    short = n_near - take_in - take_out  # a class ran short: the other fills in
    if short > 0:
        take_in = min(idx_in.size, take_in + short)
        take_out = min(idx_out.size, n_near - take_in)
    chosen = np.concatenate([idx_in[:take_in], idx_out[:take_out]])
    points = np.concatenate([uni, near[chosen]])
    labels = np.concatenate([uni_in, near_in[chosen]])
    order = rng.permutation(points.shape[0])
    return points[order].astype(np.float32), labels[order].astype(np.float32)


def colour_samples(
    mesh: MeshData, n: int, rng: np.random.Generator, sigma_m: float = 0.005
) -> tuple[F32, F32]:
    """``n`` points (n, 3) float32 near the surface (moved along the face normal by N(0, sigma)) with the
    mesh's vertex colour interpolated at their surface point, rgb (n, 3) float32 in [0, 1]."""
    if mesh.colours_rgb is None:
        raise ReconstructError(
            "colour samples need a mesh with vertex colours (the truth PLY of a simulated take)"
        )
    if n < 1:
        raise ReconstructError(f"ask for at least 1 colour sample, got {n}")
    s = sample_surface_bary(mesh, n, rng)
    offset = rng.normal(size=n) * sigma_m
    points = s.points + s.normals * offset[:, None]
    tri_colours = mesh.colours_rgb[mesh.triangles[s.faces]].astype(np.float64)  # (n, 3 corners, 3)
    rgb = np.einsum("nk,nkc->nc", s.barycentric, tri_colours) / 255.0
    return points.astype(np.float32), np.clip(rgb, 0.0, 1.0).astype(np.float32)
