"""The simulated studio: a floor with a marked stage and a cylindrical backdrop."""

from __future__ import annotations

import numpy as np

from rig.sim.scene import F32, I32, MeshFrame, interpolate_attribute


def _hash_noise(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic per-cell value in [0, 1) (integer hash, vectorized)."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663) ^ (seed * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF).astype(np.float32) / 65536.0


class Floor:
    """A square floor at z = 0: grey tiles, 0.5 m grid lines, and a circle marking the stage edge."""

    name = "floor"
    static = True

    def __init__(self, size_m: float = 10.0, stage_radius_m: float = 1.0, seed: int = 0) -> None:
        h = size_m / 2.0
        self._vertices = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], dtype=np.float32)
        self._triangles = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
        self.stage_radius_m = stage_radius_m
        self.seed = seed

    def _albedo(self, tri: I32, uv: F32) -> F32:
        p = interpolate_attribute(self._triangles, self._vertices, tri, uv)
        x, y = p[:, 0], p[:, 1]
        tile = _hash_noise(np.floor(x / 0.5), np.floor(y / 0.5), self.seed)
        grey = 0.32 + 0.06 * tile
        line = (np.abs(x / 0.5 - np.round(x / 0.5)) < 0.012) | (np.abs(y / 0.5 - np.round(y / 0.5)) < 0.012)
        ring = np.abs(np.hypot(x, y) - self.stage_radius_m) < 0.015
        grey = np.where(line, 0.18, grey)
        out = np.stack([grey, grey * 0.98, grey * 0.95], axis=1)
        out[ring] = (0.75, 0.62, 0.12)
        return out.astype(np.float32)

    def mesh_at(self, t_s: float) -> MeshFrame:
        return MeshFrame(self.name, self._vertices, self._triangles, self._albedo)


class Backdrop:
    """An open cylinder around the stage, matte blue-grey with a faint cloth texture."""

    name = "backdrop"
    static = True

    def __init__(
        self, radius_m: float = 4.5, height_m: float = 3.0, segments: int = 96, seed: int = 0
    ) -> None:
        theta = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
        ring = np.stack([radius_m * np.cos(theta), radius_m * np.sin(theta)], axis=1)
        bottom = np.concatenate([ring, np.zeros((segments, 1))], axis=1)
        top = np.concatenate([ring, np.full((segments, 1), height_m)], axis=1)
        self._vertices = np.concatenate([bottom, top]).astype(np.float32)
        i = np.arange(segments)
        j = (i + 1) % segments
        self._triangles = np.concatenate(
            [np.stack([i, j, i + segments], 1), np.stack([j, j + segments, i + segments], 1)]
        ).astype(np.int32)
        self.seed = seed

    def _albedo(self, tri: I32, uv: F32) -> F32:
        p = interpolate_attribute(self._triangles, self._vertices, tri, uv)
        angle = np.arctan2(p[:, 1], p[:, 0])
        weave = _hash_noise(np.floor(angle * 400), np.floor(p[:, 2] * 60), self.seed + 1)
        shade = 0.22 + 0.04 * weave + 0.03 * np.sin(angle * 7.0)
        return np.stack([shade * 0.85, shade * 0.95, shade * 1.1], axis=1).astype(np.float32)

    def mesh_at(self, t_s: float) -> MeshFrame:
        return MeshFrame(self.name, self._vertices, self._triangles, self._albedo)
