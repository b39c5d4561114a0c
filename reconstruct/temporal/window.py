"""Sliding-window fusion (Function4D's "dynamic sliding fusion"): frame t's TSDF fused from its own depth and its
neighbours' raw depth, warped into frame t by the ED tracker (see docs/temporal.md).

For each neighbour s of t (t-r .. t+r): track s -> t (source: s's cleaned depth as surfels; target: t's depth in
every camera; optional optical-flow matches), warp every raw depth sample of s into t, reject the samples that
disagree with what t's own cameras see (in front of a surface t sees, in space t sees empty, or far off t's
depth along their own camera's ray: an arm that moved away leaves no ghost), splat the rest into the camera
that saw them and integrate them beside t's own depth with the per-frame fusion (same cleaning, volume, carving,
colours). A neighbour whose tracking did not converge (mean residual over ``max_residual_m``) is left out and
the frame says so; a frame without neighbours is per-frame fusion.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import Field

from capture.records import Frame
from reconstruct.fusion import FusionResult, TSDFFusion, TSDFParams
from reconstruct.temporal.tracker import (
    DepthView,
    Matches,
    TargetFrame,
    TrackingError,
    TrackParams,
    flow_matches,
    track,
)
from reconstruct.temporal.views import depth_views

F64 = npt.NDArray[np.float64]
U16 = npt.NDArray[np.uint16]

#: warps a neighbour's points (P, 3) and normals into frame t: (warped points, confidence in [0, 1]), or None
Warper = Callable[[F64, F64], tuple[F64, F64]]


class WindowParams(TSDFParams):
    """Parameters of sliding-window fusion (method ``tsdf-window``): the TSDF's, the window and the tracker's
    main ones (the others keep :class:`TrackParams`' defaults)."""

    kind: str = Field("tsdf-window", description="method name (always 'tsdf-window' here)")
    radius: int = Field(1, ge=1, le=4, description="neighbours on each side of the frame (1: t-1, t, t+1)")
    node_spacing_m: float = Field(
        TrackParams().node_spacing_m, gt=0.01, le=0.3, description="tracker: ED node spacing, metres"
    )
    track_iterations: int = Field(
        TrackParams().iterations, ge=0, le=50, description="tracker: Gauss-Newton iterations (non-rigid)"
    )
    smooth_weight: float = Field(
        TrackParams().smooth_weight, gt=0.0, description="tracker: ED smoothness weight per graph edge"
    )
    feature_weight: float = Field(
        10.0, ge=0.0, description="tracker: weight of one flow match relative to one depth residual"
    )
    flow: bool = Field(
        False,
        description="optical-flow matches (OpenCV DIS, lifted with depth, tangential part only) in the tracking; "
        "off by default: on the simulator they made frame pairs and chains worse (benchmarks/bench_temporal.py)",
    )
    flow_per_camera: int = Field(3000, ge=0, le=100000, description="flow matches kept per camera")
    reject_m: float = Field(
        0.03,
        gt=0.0,
        le=0.5,
        description="a warped sample farther than this from frame t's depth along its camera's ray, or this "
        "far in front of a surface any camera of t sees, is rejected (topology consistency)",
    )
    min_confidence: float = Field(
        0.2, ge=0.0, le=1.0, description="warped samples of lower tracking confidence are rejected"
    )
    max_residual_m: float = Field(
        0.012,
        gt=0.0,
        description="a neighbour whose tracking ends with a larger mean point-to-plane residual is left out "
        "(tracking diverged)",
    )

    def track_params(self) -> TrackParams:
        return TrackParams(
            node_spacing_m=self.node_spacing_m,
            iterations=self.track_iterations,
            smooth_weight=self.smooth_weight,
            feature_weight=self.feature_weight,
        )


@dataclass(slots=True)
class Neighbour:
    """One neighbour frame's cleaned depth as views and as a prepared frame (its surfels and point maps)."""

    offset: int
    views: list[DepthView]
    frame: TargetFrame


@dataclass(slots=True)
class WindowReport:
    """What the window did for one frame: per neighbour its tracking and how many samples it gave."""

    neighbours: list[dict[str, Any]] = field(default_factory=list)
    fallback: str | None = None
    timings_s: dict[str, float] = field(default_factory=dict)

    def as_stats(self) -> dict[str, Any]:
        used = [n["offset"] for n in self.neighbours if n.get("used")]
        return {
            "window": {"used": used, "neighbours": self.neighbours, "fallback": self.fallback},
        }


class WindowFusion:
    """Window fusion of one rig: a :class:`TSDFFusion` plus the tracker; :meth:`fuse` per frame."""

    def __init__(self, fusion: TSDFFusion, params: WindowParams) -> None:
        self.fusion = fusion
        self.params = params
        self.track_params = params.track_params()

    def prepare(self, sync_set: dict[str, Frame], offset: int = 0) -> Neighbour:
        """A sync set's cleaned depth as views and point/normal maps (reusable as centre or neighbour)."""
        views = depth_views(self.fusion, sync_set, colour=self.params.flow)
        return Neighbour(offset, views, TargetFrame(views))

    def fuse(
        self,
        centre_set: dict[str, Frame],
        centre: Neighbour,
        neighbours: list[Neighbour],
        warpers: dict[int, Warper] | None = None,
    ) -> tuple[FusionResult, WindowReport]:
        """Frame t fused with its ``neighbours`` (prepared with :meth:`prepare`); ``warpers`` replace the
        tracker for some offsets (the benchmark's oracle: the true motion)."""
        report = WindowReport()
        extra: list[tuple[str, U16]] = []
        t_track = t_warp = 0.0
        for nb in neighbours:
            entry: dict[str, Any] = {"offset": nb.offset, "used": False}
            report.neighbours.append(entry)
            t0 = time.perf_counter()
            warper = (warpers or {}).get(nb.offset)
            if warper is None:
                warper = self._track(nb, centre, entry)
            t1 = time.perf_counter()
            t_track += t1 - t0
            if warper is None:
                continue
            kept = total = 0
            for k, view in enumerate(nb.views):
                c = _camera_index(centre, view.camera_id)
                if c is None:
                    continue
                valid = np.any(nb.frame.normals[k] != 0, axis=-1)
                h, w = view.depth_m.shape
                valid = valid[:h, :w]
                pts = nb.frame.points[k, :h, :w][valid].astype(np.float64)
                nrm = nb.frame.normals[k, :h, :w][valid].astype(np.float64)
                total += pts.shape[0]
                if pts.shape[0] == 0:
                    continue
                x, conf = warper(pts, nrm)
                depth, n_kept = self._splat(centre, c, x, conf)
                kept += n_kept
                if n_kept:
                    extra.append((view.camera_id, depth))
            t_warp += time.perf_counter() - t1
            entry.update({"used": kept > 0, "samples": int(total), "kept": int(kept)})
        if not any(n["used"] for n in report.neighbours):
            report.fallback = (
                "no neighbour frames in the take" if not neighbours else "no neighbour could be tracked"
            )
        t2 = time.perf_counter()
        result = self.fusion.fuse(centre_set, extra)
        report.timings_s = {"track": t_track, "warp": t_warp, "fuse": time.perf_counter() - t2}
        return result, report

    def _track(self, nb: Neighbour, centre: Neighbour, entry: dict[str, Any]) -> Warper | None:
        p = self.params
        source = nb.frame.surface(self.track_params.surfel_spacing_m)
        matches = None
        if p.flow and p.flow_per_camera > 0:
            matches = window_matches(nb, centre, p.flow_per_camera)
        try:
            wf = track(source, centre.frame, self.track_params, matches)
        except TrackingError as e:
            entry["error"] = str(e)
            return None
        residual = wf.stats["residual_mean_m"]
        entry.update(
            {
                "nodes": wf.stats["nodes"],
                "correspondences": wf.stats["correspondences"],
                "matches": wf.stats["matches"],
                "residual_mean_mm": None if residual is None else round(1e3 * residual, 3),
                "track_s": round(wf.stats["total_s"], 4),
            }
        )
        if residual is None or residual > p.max_residual_m:
            entry["error"] = (
                "tracking found no correspondences"
                if residual is None
                else f"tracking diverged (mean residual {1e3 * residual:.1f} mm > {1e3 * p.max_residual_m:.1f})"
            )
            return None

        def warp(points: F64, normals: F64) -> tuple[F64, F64]:
            x, _, conf = wf.warp(points, normals)
            return x, conf

        return warp

    def _splat(self, centre: Neighbour, c: int, x: F64, conf: F64) -> tuple[U16, int]:
        """Warped samples ``x`` kept by the consistency tests, z-buffered into camera ``c``'s canvas (mm)."""
        p = self.params
        frame = centre.frame
        keep = conf >= p.min_confidence
        own: tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], F64] | None = None
        for k in range(len(centre.views)):
            u, v, z, inside = _project(frame, k, x)
            # in space camera k of frame t surely sees empty (background beyond, or outside the volume)
            keep &= ~(inside & frame.surely_empty[k, v, u])
            if k == c:
                # along its own camera's ray: close to t's depth where t sees a surface there
                d = np.where(inside, frame.depth[k, v, u], np.float32(0.0))
                keep &= inside & (z > 0.05)
                keep &= (d <= 0) | (np.abs(z - d) <= p.reject_m)
                own = (u, v, z)
            else:
                # another camera of t sees a surface behind the sample (all around it): it is in free space
                d = np.where(inside, frame.depth_min[k, v, u], np.float32(0.0))
                keep &= ~((d > 0) & (z < d - p.reject_m))
        assert own is not None  # c is one of the centre's cameras
        h, w = centre.views[c].depth_m.shape
        u, v, z = own[0][keep], own[1][keep], own[2][keep]
        mm = np.round(z * 1000.0).astype(np.int64)
        out = np.full(h * w, np.iinfo(np.int64).max, np.int64)
        np.minimum.at(out, v * w + u, mm)
        depth = np.where(out == np.iinfo(np.int64).max, 0, np.clip(out, 0, 65535)).astype(np.uint16)
        return depth.reshape(h, w), int(keep.sum())


def _camera_index(frame: Neighbour, camera_id: str) -> int | None:
    for i, v in enumerate(frame.views):
        if v.camera_id == camera_id:
            return i
    return None


def window_matches(source: Neighbour, target: Neighbour, per_camera: int) -> Matches | None:
    """Optical-flow matches (:func:`flow_matches`) from every camera of ``source`` that ``target`` has too,
    lifted with both frames' depth and carrying the target's normals; None if no camera is shared."""
    found = []
    for k, view in enumerate(source.views):
        c = _camera_index(target, view.camera_id)
        if c is not None:
            found.append(
                flow_matches(
                    view,
                    target.views[c],
                    source.frame.points[k],
                    target.frame.points[c],
                    target.frame.normals[c],
                    per_camera=per_camera,
                    seed=k,
                )
            )
    return Matches.concatenate(found) if found else None


def _project(
    frame: TargetFrame, k: int, x: F64
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], F64, npt.NDArray[np.bool_]]:
    """Pixel (u, v) (rounded, clipped), depth z and in-image flag of world points ``x`` in camera ``k``."""
    pc = x @ frame.R_cw[k].T + frame.t_cw[k]
    z = pc[:, 2]
    zs = np.where(z > 1e-6, z, 1e-6)
    fx, fy, cx, cy = frame.k[k]
    uf = fx * pc[:, 0] / zs + cx
    vf = fy * pc[:, 1] / zs + cy
    h, w = frame.sizes[k]
    u = np.floor(uf + 0.5).astype(np.int64)
    v = np.floor(vf + 0.5).astype(np.int64)
    inside = (z > 1e-6) & (u >= 0) & (v >= 0) & (u < w) & (v < h)
    return np.clip(u, 0, w - 1), np.clip(v, 0, h - 1), z, inside
