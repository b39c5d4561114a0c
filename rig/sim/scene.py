"""What the renderer sees: meshes at an instant, each with a way to colour its surface.

Conventions used across the simulated world:
- World frame: metres, z up, the floor is z = 0, the stage centre is the origin. A standing subject faces -y.
- Camera frame: OpenCV (x right, y down, z forward). Poses are named by direction: ``T_world_cam`` maps
  camera coordinates to world coordinates.
- Albedo is linear RGB in [0, 1], float32.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

F32 = npt.NDArray[np.float32]
I32 = npt.NDArray[np.int32]

#: Colours hit points: (triangle ids (K,) int32, barycentric (u, v) (K, 2) float32) -> albedo (K, 3) float32.
AlbedoFn = Callable[[I32, F32], F32]


@dataclass(frozen=True, slots=True)
class MeshFrame:
    """One object's surface at one instant, in world coordinates.

    ``albedo`` is evaluated only at the hit points the renderer finds, so objects can carry detail far finer
    than their triangles (a tag pattern, a procedural cloth weave) without a texture atlas. Barycentrics follow
    Open3D's RaycastingScene: a hit at ``(1 - u - v) * v0 + u * v1 + v * v2`` of triangle ``(v0, v1, v2)``.
    """

    name: str
    vertices_m: F32  # (N, 3) float32, world frame
    triangles: I32  # (M, 3) int32
    albedo: AlbedoFn
    #: Fine texture (e.g. a calibration board): the renderer supersamples the pixels that see it.
    antialias: bool = False
    #: Part of the subject's ground-truth geometry (bodies, garments) rather than props or the stage.
    is_subject: bool = False


@runtime_checkable
class SceneObject(Protocol):
    """Anything in the simulated world that can say what it looks like at time ``t_s`` (seconds)."""

    name: str

    def mesh_at(self, t_s: float) -> MeshFrame: ...


def constant_albedo(rgb: tuple[float, float, float]) -> AlbedoFn:
    """An albedo function giving one colour everywhere."""
    colour = np.asarray(rgb, dtype=np.float32)

    def albedo(tri: I32, uv: F32) -> F32:
        return np.broadcast_to(colour, (tri.shape[0], 3)).astype(np.float32)

    return albedo


def vertex_albedo(triangles: I32, vertex_rgb: F32) -> AlbedoFn:
    """An albedo function interpolating per-vertex colours (N, 3) with the hit's barycentrics."""

    def albedo(tri: I32, uv: F32) -> F32:
        return interpolate_attribute(triangles, vertex_rgb, tri, uv)

    return albedo


def interpolate_attribute(triangles: I32, attribute: npt.NDArray[np.float32], tri: I32, uv: F32) -> F32:
    """Interpolates any per-vertex attribute (N, C) at hit points, e.g. rest-pose positions for solid textures."""
    corners = triangles[tri]
    w0 = (1.0 - uv[:, 0] - uv[:, 1])[:, None]
    out = w0 * attribute[corners[:, 0]] + uv[:, :1] * attribute[corners[:, 1]]
    out += uv[:, 1:2] * attribute[corners[:, 2]]
    return out.astype(np.float32)
