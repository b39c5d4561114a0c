"""Triangle meshes as plain arrays: canonical order (so equal meshes are equal files), components, I/O."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numba as nb
import numpy as np
import numpy.typing as npt
import open3d as o3d
import open3d.core as o3c
import trimesh

from capture.manifest import atomic_write_bytes
from reconstruct.errors import ReconstructError

F64 = npt.NDArray[np.float64]
I32 = npt.NDArray[np.int32]
U8 = npt.NDArray[np.uint8]

MESH_FORMATS = ("ply", "obj", "glb")


def tensor(a: npt.NDArray[Any]) -> o3c.Tensor:
    """An Open3D tensor holding its own copy of a NumPy array."""
    return o3c.Tensor.from_numpy(np.ascontiguousarray(a)).clone()


@dataclass(frozen=True, slots=True)
class MeshData:
    """A triangle mesh: ``vertices_m`` (N, 3) world metres, ``triangles`` (M, 3) int32 (counter-clockwise seen
    from outside), ``colours_rgb`` (N, 3) uint8 or None."""

    vertices_m: F64
    triangles: I32
    colours_rgb: U8 | None = None

    @property
    def n_vertices(self) -> int:
        return int(self.vertices_m.shape[0])

    @property
    def n_triangles(self) -> int:
        return int(self.triangles.shape[0])

    def to_o3d(self) -> o3d.geometry.TriangleMesh:
        m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(self.vertices_m), o3d.utility.Vector3iVector(self.triangles)
        )
        if self.colours_rgb is not None:
            m.vertex_colors = o3d.utility.Vector3dVector(self.colours_rgb.astype(np.float64) / 255.0)
        return m

    @classmethod
    def from_o3d(cls, mesh: o3d.geometry.TriangleMesh) -> MeshData:
        colours = None
        if mesh.has_vertex_colors():
            colours = np.clip(np.round(np.asarray(mesh.vertex_colors) * 255.0), 0, 255).astype(np.uint8)
        return cls(
            np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.triangles, dtype=np.int32), colours
        )

    def canonical(self) -> MeshData:
        """The same mesh with vertices sorted by (x, y, z), each triangle starting at its smallest index
        (orientation kept) and triangles sorted: meshes equal up to ordering become equal arrays."""
        if self.n_vertices == 0:
            return self
        v = self.vertices_m
        order = np.lexsort((v[:, 2], v[:, 1], v[:, 0]))
        rank = np.empty_like(order)
        rank[order] = np.arange(order.size)
        t = rank[self.triangles]
        shift = np.argmin(t, axis=1)
        rows = np.arange(t.shape[0])[:, None]
        t = t[rows, (shift[:, None] + np.arange(3)[None, :]) % 3]
        n = np.int64(max(1, self.n_vertices))
        if n < 2_000_000:  # one int64 key (n^3 < 2^63)
            t = t[np.argsort((t[:, 0].astype(np.int64) * n + t[:, 1]) * n + t[:, 2], kind="stable")]
        else:
            t = t[np.lexsort((t[:, 2], t[:, 1], t[:, 0]))]
        colours = None if self.colours_rgb is None else self.colours_rgb[order]
        return MeshData(v[order], t.astype(np.int32), colours)

    def triangle_components(self) -> npt.NDArray[np.int64]:
        """The connected component (triangles sharing vertices) of every triangle, numbered from 0 in the order
        of their lowest vertex index."""
        labels = _vertex_components(np.ascontiguousarray(self.triangles, dtype=np.int32), self.n_vertices)
        out: npt.NDArray[np.int64] = labels[self.triangles[:, 0]]
        return out

    def without_small_components(self, min_triangles: int, min_share: float) -> MeshData:
        """Drops connected components (sharing vertices) with fewer than ``min_triangles`` triangles or less
        than ``min_share`` of the largest component's triangles; unreferenced vertices go too."""
        if self.n_triangles == 0:
            return self
        tri_label = self.triangle_components()
        counts = np.bincount(tri_label)
        keep_label = (counts >= min_triangles) & (counts >= min_share * counts.max())
        return self.select_triangles(keep_label[tri_label])

    def select_triangles(self, mask: npt.NDArray[np.bool_]) -> MeshData:
        """The triangles where ``mask`` holds, and the vertices they use (in their order)."""
        t, kept = _select(np.ascontiguousarray(self.triangles, dtype=np.int32), mask, self.n_vertices)
        colours = None if self.colours_rgb is None else np.take(self.colours_rgb, kept, axis=0)
        return MeshData(np.take(self.vertices_m, kept, axis=0), t, colours)

    def decimated(self, target_triangles: int) -> MeshData:
        """Quadric decimation (Open3D) to about ``target_triangles``; colours follow."""
        if target_triangles <= 0 or self.n_triangles <= target_triangles:
            return self
        out = self.to_o3d().simplify_quadric_decimation(target_number_of_triangles=int(target_triangles))
        return MeshData.from_o3d(out)

    def face_cross(self) -> F64:
        """Per triangle (a, b, c), (b - a) x (c - a): the face normal times twice the triangle's area."""
        v, t = self.vertices_m, self.triangles
        out: F64 = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
        return out

    def surface_area_m2(self) -> float:
        return float(0.5 * np.linalg.norm(self.face_cross(), axis=1).sum())


@nb.njit(cache=True)
def _vertex_components(triangles: I32, n_vertices: int) -> npt.NDArray[np.int64]:
    """Connected components of the vertices joined by triangle edges (union-find with path halving); labels
    numbered from 0 in the order of each component's lowest vertex (scipy's connected_components order)."""
    parent = np.arange(n_vertices)
    for i in range(triangles.shape[0]):
        for j in range(2):
            a = triangles[i, j]
            b = triangles[i, j + 1]
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            while parent[b] != b:
                parent[b] = parent[parent[b]]
                b = parent[b]
            if a != b:
                if a < b:
                    parent[b] = a
                else:
                    parent[a] = b
    labels = np.empty(n_vertices, np.int64)
    count = 0
    for v in range(n_vertices):
        root = v
        while parent[root] != root:
            root = parent[root]
        if root == v:
            labels[v] = count
            count += 1
        else:
            labels[v] = labels[root]  # the root is the component's lowest vertex: labelled already
    return labels


@nb.njit(cache=True)
def _select(
    triangles: I32, mask: npt.NDArray[np.bool_], n_vertices: int
) -> tuple[I32, npt.NDArray[np.int64]]:
    """The masked triangles renumbered onto the vertices they use, and those vertices' old indices (in order)."""
    new_index = np.full(n_vertices, -1, np.int32)
    m = 0
    for i in range(triangles.shape[0]):
        if mask[i]:
            m += 1
            for j in range(3):
                new_index[triangles[i, j]] = 0
    kept = np.empty(n_vertices, np.int64)
    k = 0
    for v in range(n_vertices):
        if new_index[v] == 0:
            new_index[v] = k
            kept[k] = v
            k += 1
    out = np.empty((m, 3), np.int32)
    m = 0
    for i in range(triangles.shape[0]):
        if mask[i]:
            for j in range(3):
                out[m, j] = new_index[triangles[i, j]]
            m += 1
    return out, kept[:k]


def write_frame_mesh(job_dir: Path, trigger_index: int, mesh: MeshData, mesh_format: str) -> str:
    """A job's mesh of one frame, ``<job>/frames/frame_NNNNNN.<format>`` in canonical order; returns its path
    relative to the job folder (as the manifest records it)."""
    frames = job_dir / "frames"
    frames.mkdir(exist_ok=True)
    path = frames / f"frame_{trigger_index:06d}.{mesh_format}"
    write_mesh(mesh.canonical(), path)
    return path.relative_to(job_dir).as_posix()


def write_mesh(mesh: MeshData, path: Path) -> None:
    """Writes PLY (binary), OBJ or glTF binary (``.glb``) with vertex colours, atomically."""
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in MESH_FORMATS:
        raise ReconstructError(
            f"mesh format {path.suffix!r} not supported: use one of {', '.join(MESH_FORMATS)}"
        )
    if fmt == "ply":
        atomic_write_bytes(path, ply_bytes(mesh))
        return
    colours = None
    if mesh.colours_rgb is not None:
        colours = np.concatenate([mesh.colours_rgb, np.full((mesh.n_vertices, 1), 255, np.uint8)], axis=1)
    tm = trimesh.Trimesh(mesh.vertices_m, mesh.triangles, vertex_colors=colours, process=False)
    atomic_write_bytes(path, _as_bytes(tm.export(file_type=fmt)))


def ply_bytes(mesh: MeshData) -> bytes:
    """Binary little-endian PLY: float32 x y z (+ uchar red green blue), faces as uchar-counted int lists."""
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if mesh.colours_rgb is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    verts = np.empty(mesh.n_vertices, dtype=fields)
    for i, axis in enumerate("xyz"):
        verts[axis] = mesh.vertices_m[:, i]
    if mesh.colours_rgb is not None:
        for i, c in enumerate(("red", "green", "blue")):
            verts[c] = mesh.colours_rgb[:, i]
    faces = np.empty(mesh.n_triangles, dtype=[("n", "u1"), ("v", "<i4", (3,))])
    faces["n"] = 3
    faces["v"] = mesh.triangles
    props = "".join(f"property {'float' if t == '<f4' else 'uchar'} {name}\n" for name, t in fields)
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment rigcap reconstruct\n"
        f"element vertex {mesh.n_vertices}\n{props}"
        f"element face {mesh.n_triangles}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    return header.encode() + verts.tobytes() + faces.tobytes()


def _as_bytes(data: Any) -> bytes:
    if isinstance(data, bytes):
        return data
    if isinstance(data, str):
        return data.encode()
    raise ReconstructError(f"mesh export produced {type(data).__name__}, expected bytes")


def read_mesh(path: Path) -> MeshData:
    """Reads a triangle mesh (PLY, OBJ, glTF, STL, OFF) through trimesh; scenes are merged."""
    try:
        loaded = trimesh.load(path, process=False)
    except Exception as e:  # trimesh raises many types for unreadable files
        raise ReconstructError(f"cannot read mesh {path}: {e}") from e
    if isinstance(loaded, trimesh.Scene):
        loaded = loaded.to_geometry()
    if not isinstance(loaded, trimesh.Trimesh):
        raise ReconstructError(f"{path} holds no triangle mesh")
    colours = None
    visual: Any = loaded.visual
    if getattr(visual, "kind", None) == "vertex":
        colours = np.asarray(visual.vertex_colors)[:, :3].astype(np.uint8)
    return MeshData(
        np.asarray(loaded.vertices, dtype=np.float64), np.asarray(loaded.faces, dtype=np.int32), colours
    )


def write_points(points_m: F64, colours_rgb: U8 | None, path: Path) -> None:
    """Writes a point cloud as binary PLY, atomically."""
    cloud: Any = trimesh.PointCloud
    atomic_write_bytes(path, _as_bytes(cloud(points_m, colors=colours_rgb).export(file_type="ply")))
