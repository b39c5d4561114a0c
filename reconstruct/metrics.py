"""Reconstruction metrics against a ground-truth surface, in centimetres.

Distances go from samples on one mesh to the closest point on the *triangles* of the other (Open3D
``RaycastingScene.compute_closest_points``), never sample-to-sample (which has a floor of a few mm).
Conventions (both reported, see docs/reconstruction.md):

- ``accuracy_cm``: mean distance reconstruction -> truth (PIFu/PIFuHD's "P2S");
- ``completeness_cm``: mean distance truth -> reconstruction (ICON/ECON's "P2S": penalises holes);
- ``chamfer_cm``: the mean of the two;
- ``fscore@T``: harmonic mean of precision (share of reconstruction samples within T of the truth) and recall
  (share of truth samples within T of the reconstruction), T = 0.5, 1, 2 cm;
- ``completeness@1cm``: share of the truth surface within 1 cm of the reconstruction (= recall at 1 cm);
- ``normal_consistency``: mean |cos| between each sample's face normal and the normal of the closest face on
  the other mesh, averaged over both directions (1 = perfect).

The truth is its outer surface (``reconstruct.solid.outer_surface``): triangles that lie inside the subject's
solid - a skinned limb sunk into the body it touches, the eyeballs in the head; 4-5 % of a simulated subject's
area - are dropped first, because no camera sees them and no reconstruction can hold them (with them, the
exact surface itself would score a completeness of ~0.07 cm). ``truth_buried_share`` says how much was dropped;
``outer_truth=False`` measures against every triangle.

Samples: ``n_samples`` points per mesh, area-uniform over triangles, from ``numpy.random.default_rng(seed)``, drawn
from the meshes in canonical order (the figures do not depend on vertex or triangle order).
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from typing import Any

import numpy as np
import numpy.typing as npt
import open3d as o3d

from reconstruct.errors import ReconstructError
from reconstruct.meshdata import MeshData, tensor
from reconstruct.solid import buried_triangles, outer_surface

F64 = npt.NDArray[np.float64]

THRESHOLDS_CM = (0.5, 1.0, 2.0)
DEFAULT_SAMPLES = 100_000
DEFAULT_SEED = 0


def sample_surface(mesh: MeshData, n: int, seed: int = DEFAULT_SEED) -> tuple[F64, F64]:
    """``n`` area-uniform samples on the mesh (points (n, 3), unit face normals (n, 3)), seeded."""
    v, t = mesh.vertices_m, mesh.triangles
    if mesh.n_triangles == 0:
        raise ReconstructError("cannot sample an empty mesh: the reconstruction has no triangles")
    cross = mesh.face_cross()
    area2 = np.linalg.norm(cross, axis=1)
    if not area2.sum() > 0:
        raise ReconstructError("cannot sample a mesh of zero area")
    rng = np.random.default_rng(seed)
    face = rng.choice(t.shape[0], size=n, p=area2 / area2.sum())
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    a = (1.0 - r1)[:, None]
    b = (r1 * (1.0 - r2))[:, None]
    c = (r1 * r2)[:, None]
    pts = a * v[t[face, 0]] + b * v[t[face, 1]] + c * v[t[face, 2]]
    normals = cross[face] / np.maximum(area2[face], 1e-30)[:, None]
    return pts, normals


class SurfaceQuery:
    """Closest points on one mesh's triangles (Open3D RaycastingScene, float32)."""

    def __init__(self, mesh: MeshData) -> None:
        if mesh.n_triangles == 0:
            raise ReconstructError("cannot measure distances to an empty mesh")
        self.origin = mesh.vertices_m.mean(axis=0)  # float32 precision near the data
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            tensor((mesh.vertices_m - self.origin).astype(np.float32)),
            tensor(mesh.triangles.astype(np.uint32)),
        )

    def closest(self, points: F64) -> tuple[F64, F64]:
        """Distance (n,) to the surface and the unit normal (n, 3) of the closest triangle."""
        offset, normals = self._closest_offset(points)
        return np.linalg.norm(offset, axis=1), normals

    def signed_distance(self, points: F64) -> F64:
        """Distance (n,) to the surface, positive where the point lies on the outer side of the closest
        triangle (its face normal; triangles wound counter-clockwise seen from outside), negative behind it.
        Needs no closed mesh (unlike ray parity), so it holds for open reconstructions with holes; a zero-area
        closest triangle (no normal) counts as outside."""
        offset, normals = self._closest_offset(points)
        d = np.linalg.norm(offset, axis=1)
        out: F64 = np.where(np.sum(offset * normals, axis=1) < 0.0, -d, d)
        return out

    def _closest_offset(self, points: F64) -> tuple[F64, F64]:
        """Per point, point minus its closest surface point (n, 3) and that triangle's unit normal (n, 3)."""
        rel = points - self.origin
        r = self.scene.compute_closest_points(tensor(rel.astype(np.float32)))
        offset: F64 = rel - r["points"].numpy().astype(np.float64)
        return offset, r["primitive_normals"].numpy().astype(np.float64)


_BURIED_CACHE: OrderedDict[bytes, npt.NDArray[np.bool_]] = OrderedDict()
_BURIED_CACHE_SIZE = 4


def buried_triangles_cached(truth: MeshData) -> npt.NDArray[np.bool_]:
    """:func:`reconstruct.solid.buried_triangles` of a truth mesh, remembered for the last few truths (keyed by
    a digest of its arrays): benchmarks and tests score many reconstructions against one truth, and a job's
    evaluation asks for each truth twice (the per-frame figures and the flicker); the occupancy queries cost
    more than the scoring."""
    h = hashlib.blake2b(digest_size=16)
    h.update(np.ascontiguousarray(truth.vertices_m).tobytes())
    h.update(np.ascontiguousarray(truth.triangles).tobytes())
    key = h.digest()
    hit = _BURIED_CACHE.get(key)
    if hit is None:
        hit = buried_triangles(truth)
        _BURIED_CACHE[key] = hit
        while len(_BURIED_CACHE) > _BURIED_CACHE_SIZE:
            _BURIED_CACHE.popitem(last=False)
    else:
        _BURIED_CACHE.move_to_end(key)
    return hit


def _outer_surface_cached(truth: MeshData) -> tuple[MeshData, float]:
    """:func:`outer_surface` of a truth mesh, its buried triangles from :func:`buried_triangles_cached`."""
    return outer_surface(truth, buried_triangles_cached(truth))


def evaluate(
    recon: MeshData,
    truth: MeshData,
    n_samples: int = DEFAULT_SAMPLES,
    seed: int = DEFAULT_SEED,
    *,
    outer_truth: bool = True,
) -> dict[str, Any]:
    """All figures of the module docstring for one reconstruction against its ground truth (its outer surface
    unless ``outer_truth`` is false). Both meshes are taken in canonical order first, so the figures depend on
    the geometry only, not on the order of vertices and triangles (marching cubes' order changes with its
    threads)."""
    if recon.n_triangles == 0:
        raise ReconstructError("the reconstruction is empty (no triangles): nothing to evaluate")
    recon, truth = recon.canonical(), truth.canonical()
    buried_share = 0.0
    if outer_truth:
        truth, buried_share = _outer_surface_cached(truth)
    p_rec, n_rec = sample_surface(recon, n_samples, seed)
    p_gt, n_gt = sample_surface(truth, n_samples, seed + 1)
    d_rec_gt, n_gt_at_rec = SurfaceQuery(truth).closest(p_rec)
    d_gt_rec, n_rec_at_gt = SurfaceQuery(recon).closest(p_gt)
    # degenerate (zero-area) closest triangles have no normal: they do not vote
    nc_rec = np.nanmean(np.abs(np.sum(n_rec * n_gt_at_rec, axis=1)))
    nc_gt = np.nanmean(np.abs(np.sum(n_gt * n_rec_at_gt, axis=1)))
    acc = 100.0 * float(d_rec_gt.mean())
    comp = 100.0 * float(d_gt_rec.mean())
    out: dict[str, Any] = {
        "accuracy_cm": acc,
        "completeness_cm": comp,
        "chamfer_cm": 0.5 * (acc + comp),
        "accuracy_median_cm": 100.0 * float(np.median(d_rec_gt)),
        "completeness_median_cm": 100.0 * float(np.median(d_gt_rec)),
        "normal_consistency": float(0.5 * (nc_rec + nc_gt)),
    }
    for t_cm in THRESHOLDS_CM:
        t = t_cm / 100.0
        prec = float((d_rec_gt < t).mean())
        rec = float((d_gt_rec < t).mean())
        f = 0.0 if prec + rec == 0 else 2.0 * prec * rec / (prec + rec)
        out[f"precision@{t_cm:g}cm"] = prec
        out[f"recall@{t_cm:g}cm"] = rec
        out[f"fscore@{t_cm:g}cm"] = f
    out["completeness@1cm"] = out["recall@1cm"]
    out["truth_buried_share"] = buried_share
    out["samples"] = n_samples
    out["seed"] = seed
    return out
