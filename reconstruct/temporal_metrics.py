"""Temporal metrics against a simulated take's ground truth, in millimetres (TEMPORAL.md section 5.4).

The simulator's truth mesh keeps its vertex order and triangles from frame to frame, so a point given as a
triangle index and barycentric weights (:class:`SurfacePoints`) is one fixed point of the subject's surface whose
true position is known at every frame.

**Flicker** (works for per-frame meshes: nothing is asked of the reconstruction's topology). ``n_samples``
points p are drawn once, area-uniform, on the outer surface of the first frame's truth. At frame t,
``e_t(p)`` is the signed distance from p's true position to the reconstruction at t
(:meth:`reconstruct.metrics.SurfaceQuery.signed_distance`):

- sign: positive where p lies on the outer side of the closest reconstructed triangle (its face normal), i.e.
  where the reconstruction lies *inside* the truth; negative where it bulges out. A face normal needs no closed
  mesh, so the sign holds for open reconstructions with holes (ray parity would not);
- cap: ``e`` is clipped to +-``cap_mm`` (30 mm), so a point over a hole adds at most 30 mm to a frame's mean
  ``|e|`` and (a hole that opens or closes between two frames) about 30 mm to that pair's flicker, instead of the
  distance to the far side of the hole. ``capped_share`` says how often the cap was reached.

``flicker = mean over frame pairs (t-1, t) of consecutive trigger indices of mean_p |e_t(p) - e_t-1(p)|``: each
pair weighs the same. Like ``reconstruct.metrics.evaluate``, only the outer truth surface counts
(``reconstruct.solid.buried_triangles``: skin sunk into the body or under a closed garment, the eyeballs): a
point counts at frame t if its triangle is not buried at t, and in a pair if it counts at both frames (an arm
pressed to the torso buries points only while it is there).

**End-point error** (:func:`end_point_error`): tracker outputs against the true positions of the same points,
over all points and over the visible ones.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from reconstruct.errors import GroundTruthError, ReconstructError
from reconstruct.meshdata import MeshData
from reconstruct.metrics import DEFAULT_SEED, SurfaceQuery, buried_triangles_cached

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
B = npt.NDArray[np.bool_]

DEFAULT_CAP_MM = 30.0
DEFAULT_FLICKER_SAMPLES = 20_000


@dataclass(frozen=True, slots=True)
class SurfacePoints:
    """Fixed points on a mesh of fixed topology: ``triangle`` (N,) indices into its triangles and
    ``barycentric`` (N, 3) weights of the triangle's three vertices (rows sum to 1)."""

    triangle: I64
    barycentric: F64

    def __len__(self) -> int:
        return int(self.triangle.shape[0])

    def positions_m(self, mesh: MeshData) -> F64:
        """The points' positions (N, 3) on ``mesh`` (the same topology as the mesh they were drawn on)."""
        corners = mesh.vertices_m[mesh.triangles[self.triangle]]  # (N, 3 corners, 3)
        out: F64 = np.einsum("nk,nkj->nj", self.barycentric, corners)
        return out


def sample_surface_points(
    mesh: MeshData, n: int, seed: int = DEFAULT_SEED, triangle_mask: B | None = None
) -> SurfacePoints:
    """``n`` area-uniform points on the mesh's triangles (those where ``triangle_mask`` holds), seeded."""
    if n < 1:
        raise ReconstructError(f"the number of surface points must be positive, got {n}")
    area2 = np.linalg.norm(mesh.face_cross(), axis=1)
    if triangle_mask is not None:
        area2 = np.where(triangle_mask, area2, 0.0)
    if not area2.sum() > 0:
        raise ReconstructError("cannot draw surface points: the mesh (or its selected part) has no area")
    rng = np.random.default_rng(seed)
    face = rng.choice(mesh.n_triangles, size=n, p=area2 / area2.sum()).astype(np.int64)
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    bary = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1)
    return SurfacePoints(face, bary)


def signed_errors_mm(recon: MeshData | SurfaceQuery, points_m: F64, cap_mm: float = DEFAULT_CAP_MM) -> F64:
    """Signed distance (N,) in mm from each point to the reconstruction (positive: the point is on the outer
    side of the closest reconstructed triangle), clipped to +-``cap_mm``."""
    query = recon if isinstance(recon, SurfaceQuery) else SurfaceQuery(recon)
    out: F64 = np.clip(1000.0 * query.signed_distance(points_m), -cap_mm, cap_mm)
    return out


@dataclass(frozen=True, slots=True)
class FlickerResult:
    """Flicker and fixed-point errors of a sequence of reconstructions (mm); see the module docstring.

    ``flicker_mm``: mean of ``pair_flicker_mm`` (NaN without a pair); ``pair_flicker_mm`` (P,): per pair
    ``pairs[i] = (key t-1, key t)``, the mean over the points of ``|e_t - e_t-1|`` (flicker over time);
    ``abs_error_mm``: mean of ``frame_abs_error_mm`` (T,), each frame's mean ``|e_t|``;
    ``frame_signed_error_mm`` (T,): each frame's mean ``e_t`` (> 0: the reconstruction lies inside the truth);
    ``capped_share``: share of the (frame, point) errors at the cap; ``pair_points``: points counted per pair."""

    flicker_mm: float
    pair_flicker_mm: F64
    pairs: tuple[tuple[int, int], ...]
    pair_points: tuple[int, ...]
    abs_error_mm: float
    frame_keys: tuple[int, ...]
    frame_abs_error_mm: F64
    frame_signed_error_mm: F64
    capped_share: float
    n_samples: int
    seed: int
    cap_mm: float

    def to_json(self) -> dict[str, Any]:
        """Plain JSON types (NaN as None), for manifests and ``--json`` output."""
        return {
            "flicker_mm": _finite_or_none(self.flicker_mm),
            "abs_error_mm": _finite_or_none(self.abs_error_mm),
            "pairs": [list(p) for p in self.pairs],
            "pair_flicker_mm": [float(x) for x in self.pair_flicker_mm],
            "pair_points": list(self.pair_points),
            "frames": list(self.frame_keys),
            "frame_abs_error_mm": [float(x) for x in self.frame_abs_error_mm],
            "frame_signed_error_mm": [float(x) for x in self.frame_signed_error_mm],
            "capped_share": self.capped_share,
            "samples": self.n_samples,
            "seed": self.seed,
            "cap_mm": self.cap_mm,
        }


class FlickerMeter:
    """Flicker over frames added one at a time in increasing trigger order (only the previous frame's errors
    are kept, so a long take never holds more than two frames). The points are drawn on the first truth added;
    every later truth must have its topology (the simulator's)."""

    def __init__(
        self,
        n_samples: int = DEFAULT_FLICKER_SAMPLES,
        seed: int = DEFAULT_SEED,
        *,
        cap_mm: float = DEFAULT_CAP_MM,
        outer_truth: bool = True,
    ) -> None:
        if n_samples < 1:
            raise ReconstructError(f"flicker needs at least one surface point, got n_samples={n_samples}")
        if not cap_mm > 0:
            raise ReconstructError(f"the error cap must be positive (mm), got {cap_mm}")
        self.n_samples, self.seed, self.cap_mm, self.outer_truth = n_samples, seed, float(cap_mm), outer_truth
        self._points: SurfacePoints | None = None
        self._triangles: npt.NDArray[np.int32] | None = None
        self._prev: tuple[int, F64, B] | None = None
        self._keys: list[int] = []
        self._abs: list[float] = []
        self._signed: list[float] = []
        self._capped = 0
        self._counted = 0
        self._pairs: list[tuple[int, int]] = []
        self._pair_mm: list[float] = []
        self._pair_points: list[int] = []

    def add(self, key: int, recon: MeshData, truth: MeshData) -> dict[str, float]:
        """Scores frame ``key`` (its trigger index); returns its figures: ``fixed_point_abs_error_mm``,
        ``fixed_point_signed_error_mm`` and, if frame ``key - 1`` was the last one added, ``flicker_mm`` of
        that pair."""
        if self._prev is not None and key <= self._prev[0]:
            raise ReconstructError(
                f"frames must be added in increasing trigger order: {key} after {self._prev[0]}"
            )
        if recon.n_triangles == 0:
            raise ReconstructError(f"the reconstruction of frame {key} is empty (no triangles)")
        outer = (
            ~buried_triangles_cached(truth) if self.outer_truth else np.ones(truth.n_triangles, dtype=bool)
        )
        if self._points is None or self._triangles is None:
            self._points = sample_surface_points(truth, self.n_samples, self.seed, outer)
            self._triangles = truth.triangles
        elif not np.array_equal(truth.triangles, self._triangles):
            raise GroundTruthError(
                f"the truth mesh of frame {key} has other triangles than the first frame's: flicker needs a "
                "truth whose topology stays fixed (the simulator's subject surface)"
            )
        valid = outer[self._points.triangle]
        if not valid.any():
            raise GroundTruthError(f"none of the fixed surface points lies on the outer truth at frame {key}")
        e = signed_errors_mm(recon, self._points.positions_m(truth), self.cap_mm)
        ev = e[valid]
        out = {
            "fixed_point_abs_error_mm": float(np.abs(ev).mean()),
            "fixed_point_signed_error_mm": float(ev.mean()),
        }
        self._keys.append(key)
        self._abs.append(out["fixed_point_abs_error_mm"])
        self._signed.append(out["fixed_point_signed_error_mm"])
        self._capped += int(np.count_nonzero(np.abs(ev) >= self.cap_mm))
        self._counted += int(ev.size)
        if self._prev is not None and self._prev[0] == key - 1:
            both = valid & self._prev[2]
            if both.any():
                out["flicker_mm"] = float(np.abs(e[both] - self._prev[1][both]).mean())
                self._pairs.append((key - 1, key))
                self._pair_mm.append(out["flicker_mm"])
                self._pair_points.append(int(np.count_nonzero(both)))
        self._prev = (key, e, valid)
        return out

    @property
    def n_pairs(self) -> int:
        return len(self._pairs)

    def result(self) -> FlickerResult:
        pair_mm = np.array(self._pair_mm, dtype=np.float64)
        abs_mm = np.array(self._abs, dtype=np.float64)
        return FlickerResult(
            flicker_mm=float(pair_mm.mean()) if pair_mm.size else math.nan,
            pair_flicker_mm=pair_mm,
            pairs=tuple(self._pairs),
            pair_points=tuple(self._pair_points),
            abs_error_mm=float(abs_mm.mean()) if abs_mm.size else math.nan,
            frame_keys=tuple(self._keys),
            frame_abs_error_mm=abs_mm,
            frame_signed_error_mm=np.array(self._signed, dtype=np.float64),
            capped_share=self._capped / self._counted if self._counted else 0.0,
            n_samples=self.n_samples,
            seed=self.seed,
            cap_mm=self.cap_mm,
        )


def flicker(
    recon_meshes: Sequence[MeshData],
    truth_meshes: Sequence[MeshData],
    n_samples: int = DEFAULT_FLICKER_SAMPLES,
    seed: int = DEFAULT_SEED,
    *,
    keys: Sequence[int] | None = None,
    cap_mm: float = DEFAULT_CAP_MM,
    outer_truth: bool = True,
) -> FlickerResult:
    """Flicker of reconstructions against their truths, frame by frame (see the module docstring). ``keys``
    are the frames' trigger indices (default 0, 1, 2, ...: all consecutive); only frames whose keys differ by
    one form a pair."""
    if len(recon_meshes) != len(truth_meshes):
        raise ReconstructError(
            f"{len(recon_meshes)} reconstructions but {len(truth_meshes)} truth meshes: pass one truth per frame"
        )
    keys = list(range(len(recon_meshes))) if keys is None else list(keys)
    if len(keys) != len(recon_meshes):
        raise ReconstructError(f"{len(keys)} keys for {len(recon_meshes)} frames: pass one key per frame")
    meter = FlickerMeter(n_samples, seed, cap_mm=cap_mm, outer_truth=outer_truth)
    for key, recon, truth in zip(keys, recon_meshes, truth_meshes, strict=True):
        meter.add(key, recon, truth)
    if meter.n_pairs == 0:
        raise ReconstructError("flicker needs at least two frames with consecutive trigger indices")
    return meter.result()


def end_point_error(predicted_m: F64, true_m: F64, visible: B | None = None) -> dict[str, Any]:
    """3-D end-point error of tracked points (N, 3) against their true positions (N, 3), both in metres:
    ``mean_mm``, ``median_mm``, ``p95_mm`` and ``points`` over all points and, given a ``visible`` (N,) mask,
    the same with a ``visible_`` prefix over the visible ones (None when no point is visible)."""
    predicted_m, true_m = np.asarray(predicted_m, np.float64), np.asarray(true_m, np.float64)
    if predicted_m.ndim != 2 or predicted_m.shape[1] != 3 or predicted_m.shape != true_m.shape:
        raise ReconstructError(
            f"end-point error needs two (N, 3) arrays of the same points, got {predicted_m.shape} and "
            f"{true_m.shape}"
        )
    if predicted_m.shape[0] == 0:
        raise ReconstructError("end-point error of no points: pass at least one tracked point")
    if not (np.isfinite(predicted_m).all() and np.isfinite(true_m).all()):
        raise ReconstructError(
            "end-point error got non-finite positions: drop lost points or mark them not visible and pass finite "
            "positions"
        )
    err_mm = 1000.0 * np.linalg.norm(predicted_m - true_m, axis=1)
    out: dict[str, Any] = _stats_mm(err_mm, "")
    if visible is not None:
        mask = np.asarray(visible)
        if mask.dtype != np.bool_ or mask.shape != err_mm.shape:
            raise ReconstructError(
                f"the visible mask must be a boolean array of shape ({err_mm.size},), got {mask.dtype} "
                f"{mask.shape}"
            )
        out.update(_stats_mm(err_mm[mask], "visible_"))
    return out


def _stats_mm(err_mm: F64, prefix: str) -> dict[str, Any]:
    if err_mm.size == 0:
        return {f"{prefix}{k}": None for k in ("mean_mm", "median_mm", "p95_mm")} | {f"{prefix}points": 0}
    return {
        f"{prefix}mean_mm": float(err_mm.mean()),
        f"{prefix}median_mm": float(np.median(err_mm)),
        f"{prefix}p95_mm": float(np.percentile(err_mm, 95)),
        f"{prefix}points": int(err_mm.size),
    }


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None
