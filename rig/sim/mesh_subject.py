"""Bring-your-own subjects: a static mesh file, or a numbered sequence of them played at ``fps``.

Files load through trimesh (OBJ, PLY, glTF/GLB, STL, OFF), in the file's units and up axis, and are placed on
the stage once from the first frame (centred, standing on the floor, turned by ``heading_deg``). Colours come
from the file when it has them (a UV texture, vertex or face colours), else ``colour``. Loaded frames are
memoised per index, so the cameras of one instant share one load.
"""

from __future__ import annotations

import logging
import re
import threading
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal, TypeVar

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from rig.sim.body import SubjectError
from rig.sim.scene import F32, I32, AlbedoFn, MeshFrame, constant_albedo, interpolate_attribute, vertex_albedo
from rig.sim.textures import RGB, srgb_to_linear

log = logging.getLogger(__name__)
F64 = npt.NDArray[np.float64]
T = TypeVar("T")

MESH_SUFFIXES = (".ply", ".obj", ".glb", ".gltf", ".stl", ".off")


class MeshLoadError(SubjectError):
    """A bring-your-own mesh file is missing or cannot be read."""

    def __init__(self, path: str | Path, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"cannot load subject mesh {self.path}: {reason}")


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class MeshSubjectConfig(_Frozen):
    """A subject from mesh files: one static mesh, or a numbered sequence played at ``fps``."""

    kind: Literal["mesh"] = Field("mesh", description="bring-your-own mesh (OBJ, PLY, glTF/GLB, STL, OFF)")
    name: str = Field("scan", min_length=1, description="name of the subject's mesh in the world")
    path: str = Field(
        description="a mesh file, a folder of them, or a glob like 'scans/scan_*.ply' (frames in numeric order); "
        "relative paths are taken from the config file's folder"
    )
    fps: float = Field(30.0, gt=0.0, le=1000.0, description="frame rate of a sequence")
    loop: bool = Field(True, description="repeat a sequence; otherwise hold its last frame")
    time_offset_s: float = Field(0.0, description="sequence time at world time 0, seconds")
    units: Literal["m", "cm", "mm"] = Field("m", description="length unit of the file's coordinates")
    up_axis: Literal["z", "y"] = Field(
        "z", description="the file's up axis: z (ours), or y (glTF, most scanners; +z front becomes -y)"
    )
    place_on_floor: bool = Field(True, description="move the first frame's lowest point to z = 0")
    centre: bool = Field(True, description="move the first frame's bounding-box centre to position_m")
    position_m: tuple[float, float] = Field((0.0, 0.0), description="where it stands, world x y metres")
    heading_deg: float = Field(
        0.0, description="turn about the vertical, degrees counter-clockwise from above"
    )
    colour: RGB = Field((0.5, 0.5, 0.5), description="linear RGB used when the file has no colours")


class InstantCache:
    """A small thread-safe memo of values per instant; concurrent requests for one instant compute once.

    Shared with the anny subject (``rig.sim.subject``), which memoises its posed meshes per instant.
    """

    def __init__(self, size: int = 8) -> None:
        self._size = size
        self._items: OrderedDict[float, Any] = OrderedDict()
        self._lock = threading.Lock()
        self._compute_lock = threading.Lock()

    def get(self, key: float, compute: Callable[[], T]) -> T:
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]  # type: ignore[no-any-return]
        with self._compute_lock:
            with self._lock:
                if key in self._items:
                    return self._items[key]  # type: ignore[no-any-return]
            value = compute()
            with self._lock:
                self._items[key] = value
                while len(self._items) > self._size:
                    self._items.popitem(last=False)
            return value


def _natural_key(path: Path) -> list[object]:
    return [int(tok) if tok.isdigit() else tok for tok in re.split(r"(\d+)", path.name)]


def resolve_mesh_files(pattern: str, base_dir: Path | None = None) -> list[Path]:
    """The mesh files a path, folder or glob names, in numeric order."""
    path = Path(pattern).expanduser()
    if not path.is_absolute() and base_dir is not None:
        path = base_dir / path
    if any(ch in path.name for ch in "*?["):
        files = [p for p in path.parent.glob(path.name) if p.is_file()]
    elif path.is_dir():
        files = [p for p in path.iterdir() if p.suffix.lower() in MESH_SUFFIXES]
    elif path.is_file():
        files = [path]
    else:
        raise MeshLoadError(
            path, "no such file or folder; check the subject's path (relative to the config file)"
        )
    if not files:
        raise MeshLoadError(path, f"no mesh files match (looked for {', '.join(MESH_SUFFIXES)})")
    return sorted(files, key=_natural_key)


def _up_to_z(up_axis: str) -> F64:
    """Rotation from the file's axes to ours: y-up files have x right, y up, +z toward the viewer."""
    if up_axis == "y":
        return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    return np.eye(3)


_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}


class MeshSubject:
    """A subject from mesh files: static, or a sequence of frames (one file per frame) at ``fps``."""

    def __init__(self, config: MeshSubjectConfig, base_dir: Path | None = None) -> None:
        self.config = config
        self.name = config.name
        self.files = resolve_mesh_files(config.path, base_dir)
        self._axes = _up_to_z(config.up_axis) * _UNITS[config.units]
        self._cache: InstantCache = InstantCache(size=8)
        first = self._load_vertices_triangles(self.files[0])[0] @ self._axes.T
        offset = np.zeros(3)
        if config.centre:
            lo, hi = first.min(axis=0), first.max(axis=0)
            offset[:2] = -(lo[:2] + hi[:2]) / 2.0
        if config.place_on_floor:
            offset[2] = -first[:, 2].min()
        c, s = np.cos(np.deg2rad(config.heading_deg)), np.sin(np.deg2rad(config.heading_deg))
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        self._R = R @ self._axes
        self._t = R @ offset + np.array([config.position_m[0], config.position_m[1], 0.0])
        log.debug("mesh subject %s: %d frame(s) from %s", self.name, len(self.files), self.files[0])

    @property
    def frame_count(self) -> int:
        return len(self.files)

    def frame_index(self, t_s: float) -> int:
        """Which file shows at ``t_s``."""
        n = len(self.files)
        i = int(np.floor((t_s + self.config.time_offset_s) * self.config.fps + 1e-9))
        return i % n if self.config.loop else min(max(i, 0), n - 1)

    def _load_vertices_triangles(self, path: Path) -> tuple[F64, I32, Any]:
        import trimesh

        try:
            mesh = trimesh.load(str(path), force="mesh", process=False)
        except Exception as e:  # trimesh raises many kinds for unreadable files
            raise MeshLoadError(path, f"{type(e).__name__}: {e}") from e
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise MeshLoadError(path, "the file holds no triangles (a point cloud?); give a mesh")
        return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int32), mesh

    def _load(self, index: int) -> MeshFrame:
        path = self.files[index]
        vertices, triangles, mesh = self._load_vertices_triangles(path)
        world = (vertices @ self._R.T + self._t).astype(np.float32)
        return MeshFrame(self.name, world, triangles, self._albedo(mesh, triangles), is_subject=True)

    def _albedo(self, mesh: Any, triangles: I32) -> AlbedoFn:
        visual = getattr(mesh, "visual", None)
        kind = getattr(visual, "kind", None)
        if kind == "texture":
            uv = getattr(visual, "uv", None)
            material = getattr(visual, "material", None)
            image = getattr(material, "image", None) or getattr(material, "baseColorTexture", None)
            if uv is not None and image is not None and len(uv) == len(mesh.vertices):
                return texture_albedo(
                    triangles, np.asarray(uv, dtype=np.float32), np.asarray(image.convert("RGB"))
                )
        if kind == "vertex" and visual is not None:
            rgb = srgb_to_linear(np.asarray(visual.vertex_colors)[:, :3] / 255.0)
            return vertex_albedo(triangles, rgb)
        if kind == "face" and visual is not None:
            face_rgb = srgb_to_linear(np.asarray(visual.face_colors)[:, :3] / 255.0)
            return lambda tri, uv: face_rgb[tri]
        return constant_albedo(self.config.colour)

    def mesh_at(self, t_s: float) -> MeshFrame:
        index = self.frame_index(t_s)
        return self._cache.get(float(index), lambda: self._load(index))

    def meshes_at(self, t_s: float) -> list[MeshFrame]:
        return [self.mesh_at(t_s)]


def texture_albedo(triangles: I32, uv: F32, image_srgb8: npt.NDArray[np.uint8]) -> AlbedoFn:
    """Albedo from a texture image (H, W, 3) sRGB uint8 sampled bilinearly at each hit's interpolated UV."""
    linear = srgb_to_linear(image_srgb8.astype(np.float32) / 255.0)
    h, w = linear.shape[:2]

    def albedo(tri: I32, bary: F32) -> F32:
        st = interpolate_attribute(triangles, uv, tri, bary)
        x = (st[:, 0] - np.floor(st[:, 0])) * w - 0.5
        y = (1.0 - (st[:, 1] - np.floor(st[:, 1]))) * h - 0.5  # v runs up the image
        x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
        fx, fy = (x - x0)[:, None], (y - y0)[:, None]
        x0, x1 = np.clip(x0, 0, w - 1), np.clip(x0 + 1, 0, w - 1)
        y0, y1 = np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)
        top = linear[y0, x0] * (1 - fx) + linear[y0, x1] * fx
        bottom = linear[y1, x0] * (1 - fx) + linear[y1, x1] * fx
        return np.asarray(top * (1 - fy) + bottom * fy, dtype=np.float32)

    return albedo
