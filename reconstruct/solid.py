"""The solid a truth mesh encloses, and the part of its surface that bounds it.

A simulated subject's truth mesh is the dressed, skinned body plus separate closed parts (eyeballs and teeth,
which overlap the head; a skirt's closed shell). Ray parity over the merged mesh would call a point inside two
overlapping parts "outside", so :class:`OccupancyOracle` labels each connected component on its own and the solid
is their union (PIFu's training labels, ``reconstruct.pifu.samples``).

Not all of such a mesh is the subject's surface: linear blend skinning lets a limb sink into the body it touches
(an arm into the torso, the thighs into each other) and the eyeballs sit mostly inside the head. Those triangles
lie inside the solid - no camera sees them and no reconstruction of the subject can or should hold them - so
:func:`outer_surface` drops them before metrics compare a reconstruction with the truth
(``reconstruct.metrics``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
import open3d as o3d

from reconstruct.errors import ReconstructError
from reconstruct.meshdata import MeshData, tensor

OCCUPANCY_RAYS = 5  # random rays voting per point
MIN_COMPONENT_TRIANGLES = 8  # smaller loose pieces enclose nothing worth labelling
BURIED_OFFSET_M = 0.001  # a triangle is buried if its centre, this far out along its normal, is inside


class OccupancyOracle:
    """Inside/outside of a mesh's solid: the union of its connected components, each labelled by ray parity
    (``nsamples`` random rays voting). Coordinates are taken relative to the mesh centre (float32 precision).
    With ``closed_only`` components with a boundary edge (an open surface has no inside) are left out."""

    def __init__(self, mesh: MeshData, nsamples: int = OCCUPANCY_RAYS, closed_only: bool = False) -> None:
        if mesh.n_triangles == 0:
            raise ReconstructError("cannot label occupancy against an empty mesh (no triangles)")
        if nsamples < 1 or nsamples % 2 == 0:
            raise ReconstructError(
                f"occupancy rays per point must be odd and positive (a vote), got {nsamples}"
            )
        self.nsamples = nsamples
        self.origin = mesh.vertices_m.mean(axis=0)
        t = mesh.triangles
        self.triangle_labels = mesh.triangle_components()  # each triangle's connected component
        self.scenes: list[Any] = []
        verts = (mesh.vertices_m - self.origin).astype(np.float32)
        for comp in np.unique(self.triangle_labels):
            tris = t[self.triangle_labels == comp]
            if tris.shape[0] < MIN_COMPONENT_TRIANGLES or (closed_only and not _closed(tris)):
                continue
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(tensor(verts), tensor(tris.astype(np.uint32)))
            self.scenes.append(scene)
        if not self.scenes:
            raise ReconstructError("the mesh has no closed part large enough to hold an inside")

    @property
    def n_components(self) -> int:
        return len(self.scenes)

    def inside(self, points: npt.NDArray[np.floating[Any]]) -> npt.NDArray[np.bool_]:
        """(N, 3) world points -> (N,) inside the solid."""
        q = tensor((np.asarray(points, np.float64) - self.origin).astype(np.float32))
        out = np.zeros(q.shape[0], dtype=bool)
        for scene in self.scenes:
            occ = scene.compute_occupancy(q, nsamples=self.nsamples).numpy()
            out |= occ > 0.5
        return out


def _closed(tris: npt.NDArray[np.integer[Any]]) -> bool:
    """Every edge of these triangles is shared by exactly two of them."""
    edges = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1).astype(
        np.int64
    )
    _, counts = np.unique(edges[:, 0] * (int(edges.max()) + 1) + edges[:, 1], return_counts=True)
    return bool(np.all(counts == 2))


def buried_triangles(mesh: MeshData) -> npt.NDArray[np.bool_]:
    """Which triangles lie inside the mesh's solid rather than on its boundary: the centre moved
    :data:`BURIED_OFFSET_M` along the outward face normal is still inside (in another part of the solid).
    Only closed components count as solid; each is oriented by its signed volume first, so an inside-out part
    counts like an outward one."""
    try:
        oracle = OccupancyOracle(mesh, closed_only=True)
    except ReconstructError:  # empty, or nothing closed: nothing can be buried
        return np.zeros(mesh.n_triangles, dtype=bool)
    v, t = mesh.vertices_m, mesh.triangles
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    cross = mesh.face_cross()
    area2 = np.linalg.norm(cross, axis=1)
    normals = cross / np.maximum(area2, 1e-30)[:, None]
    labels = oracle.triangle_labels
    signed = np.bincount(labels, weights=np.einsum("ij,ij->i", a, np.cross(b, c)))  # 6 x signed volume
    normals *= np.where(signed[labels] < 0, -1.0, 1.0)[:, None]
    centres = (a + b + c) / 3.0
    buried: npt.NDArray[np.bool_] = oracle.inside(centres + BURIED_OFFSET_M * normals) & (area2 > 0)
    return buried


def outer_surface(mesh: MeshData, buried: npt.NDArray[np.bool_] | None = None) -> tuple[MeshData, float]:
    """The mesh without its buried triangles (:func:`buried_triangles`, or ``buried`` if given), and the share
    of its area they held."""
    if buried is None:
        buried = buried_triangles(mesh)
    if not buried.any():
        return mesh, 0.0
    area = np.linalg.norm(mesh.face_cross(), axis=1)
    share = float(area[buried].sum() / max(area.sum(), 1e-30))
    return mesh.select_triangles(~buried), share
