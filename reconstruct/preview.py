"""Pictures for a person comparing jobs: the same frames of several jobs side by side, and flicker over time.

Meshes are ray cast (Open3D ``RaycastingScene``, no display needed) with an orthographic camera looking
horizontally at the subject from a fixed viewpoint, the same for every tile of a picture (fitted to all the
meshes shown), and shaded by Lambert's law with each hit triangle's normal turned towards the camera (so a
mesh wound inside out still shades). The simulated subject faces -y with z up: azimuth 0 looks at its front, and
a positive azimuth moves the camera counter-clockwise seen from above.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import open3d as o3d

from capture.manifest import atomic_write_bytes
from reconstruct.errors import JobError, ReconstructError
from reconstruct.meshdata import MeshData, read_mesh, tensor

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]

BACKGROUND_RGB = (245, 245, 245)
SURFACE_RGB = np.array([185.0, 198.0, 218.0])
AMBIENT = 0.22
LABEL_PX = 160  # width of the row-label column
HEADER_PX = 30  # height of the column-label strip
PLOT_PX = 300  # height of the flicker plot
DEFAULT_TILE_PX = (220, 330)  # width, height of one rendering
DEFAULT_PICTURE_FRAMES = 6


@dataclass(frozen=True, slots=True)
class View:
    """An orthographic camera: rays along ``forward`` (unit, world), the image's x along ``right`` and y along
    ``-up``, ``centre_m`` at the image centre, ``metres_per_px`` square pixels."""

    centre_m: F64
    forward: F64
    right: F64
    up: F64
    metres_per_px: float
    width_px: int
    height_px: int
    depth_m: float  # rays start this far behind the centre (in front of every mesh)

    @classmethod
    def fitting(
        cls,
        meshes: Sequence[MeshData],
        width_px: int,
        height_px: int,
        azimuth_deg: float = 0.0,
        margin: float = 0.08,
    ) -> View:
        """The view that holds every vertex of ``meshes`` (with ``margin`` around), looking horizontally."""
        verts = [m.vertices_m for m in meshes if m.n_vertices]
        if not verts:
            raise ReconstructError("nothing to draw: every mesh of the picture is empty")
        if width_px < 8 or height_px < 8:
            raise ReconstructError(f"a picture tile must be at least 8x8 px, got {width_px}x{height_px}")
        az = math.radians(azimuth_deg)
        forward = np.array([-math.sin(az), math.cos(az), 0.0])
        up = np.array([0.0, 0.0, 1.0])
        right = np.cross(forward, up)
        lo = np.min([v.min(axis=0) for v in verts], axis=0)
        hi = np.max([v.max(axis=0) for v in verts], axis=0)
        centre = 0.5 * (lo + hi)
        half_w = max(float(np.abs((v - centre) @ right).max()) for v in verts)
        half_h = max(float(np.abs((v - centre) @ up).max()) for v in verts)
        mpp = max(2.0 * half_w / width_px, 2.0 * half_h / height_px, 1e-6) * (1.0 + margin)
        depth = float(np.linalg.norm(hi - lo)) + 1.0
        return cls(centre, forward, right, up, mpp, int(width_px), int(height_px), depth)

    def rays(self) -> npt.NDArray[np.float32]:
        """(H * W, 6) ray origins and directions, row by row from the top left."""
        j = (np.arange(self.width_px) + 0.5 - 0.5 * self.width_px) * self.metres_per_px
        i = (0.5 * self.height_px - np.arange(self.height_px) - 0.5) * self.metres_per_px
        origin = (
            self.centre_m
            - self.depth_m * self.forward
            + i[:, None, None] * self.up
            + j[None, :, None] * self.right
        ).reshape(-1, 3)
        direction = np.broadcast_to(self.forward, origin.shape)
        return np.concatenate([origin, direction], axis=1).astype(np.float32)


def render_mesh(mesh: MeshData | None, view: View) -> U8:
    """A Lambert-shaded rendering (H, W, 3) RGB of ``mesh`` (None or empty: background only)."""
    img = np.empty((view.height_px, view.width_px, 3), np.uint8)
    img[:] = BACKGROUND_RGB
    if mesh is None or mesh.n_triangles == 0:
        return img
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(tensor(mesh.vertices_m.astype(np.float32)), tensor(mesh.triangles.astype(np.uint32)))
    ans = scene.cast_rays(tensor(view.rays()))
    hit = np.isfinite(ans["t_hit"].numpy())
    n = ans["primitive_normals"].numpy().astype(np.float64)[hit]
    n *= np.where(n @ view.forward > 0.0, -1.0, 1.0)[:, None]  # towards the camera
    light = -view.forward + 0.6 * view.up - 0.35 * view.right
    light /= np.linalg.norm(light)
    shade = AMBIENT + (1.0 - AMBIENT) * np.clip(n @ light, 0.0, 1.0)
    flat = img.reshape(-1, 3)
    flat[hit] = np.clip(shade[:, None] * SURFACE_RGB[None, :], 0, 255).astype(np.uint8)
    return img


@dataclass(frozen=True, slots=True)
class FlickerSeries:
    """One job's flicker over time: ``frames[i]`` is the later trigger index t of pair (t-1, t), ``flicker_mm``
    its flicker; ``note`` says why there is none when empty."""

    label: str
    frames: tuple[int, ...]
    flicker_mm: tuple[float, ...]
    note: str = ""


def comparison_image(
    rows: Sequence[tuple[str, Sequence[MeshData | None]]],
    column_labels: Sequence[str],
    series: Sequence[FlickerSeries] = (),
    *,
    tile_px: tuple[int, int] = DEFAULT_TILE_PX,
    azimuth_deg: float = 0.0,
) -> U8:
    """An RGB picture (H, W, 3): a header of ``column_labels``, one row of renderings per ``(label, meshes)``
    (one mesh per column, all from one fixed view; None draws an empty tile marked "no mesh") and, given
    ``series``, the flicker-over-time plot below. W = 160 + columns x tile width; H = 30 + rows x tile height
    (+ 300 for the plot)."""
    if not rows or not column_labels:
        raise ReconstructError("a comparison picture needs at least one row and one column")
    n_cols = len(column_labels)
    for label, meshes in rows:
        if len(meshes) != n_cols:
            raise ReconstructError(f"row {label!r} has {len(meshes)} meshes for {n_cols} columns")
    tw, th = tile_px
    view = View.fitting([m for _, ms in rows for m in ms if m is not None], tw, th, azimuth_deg)
    width = LABEL_PX + n_cols * tw
    grid = np.empty((HEADER_PX + len(rows) * th, width, 3), np.uint8)
    grid[:] = 255
    for c, text in enumerate(column_labels):
        _put_text(grid, text, LABEL_PX + c * tw + 8, HEADER_PX - 10, tw - 16)
    for r, (label, meshes) in enumerate(rows):
        y0 = HEADER_PX + r * th
        _put_text(grid, label, 6, y0 + th // 2, LABEL_PX - 12)
        for c, mesh in enumerate(meshes):
            x0 = LABEL_PX + c * tw
            tile = render_mesh(mesh, view)
            if mesh is None:
                _put_text(tile, "no mesh", 8, th // 2, tw - 16)
            tile[[0, -1], :] = 200  # thin frame between tiles
            tile[:, [0, -1]] = 200
            grid[y0 : y0 + th, x0 : x0 + tw] = tile
    if not series:
        return grid
    return np.concatenate([grid, flicker_plot(series, width, PLOT_PX)], axis=0)


def flicker_plot(series: Sequence[FlickerSeries], width_px: int, height_px: int) -> U8:
    """Flicker over time of each series (mm against trigger index), an RGB image (H, W, 3) (matplotlib, Agg)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    dpi = 100
    fig = Figure(figsize=(width_px / dpi, height_px / dpi), dpi=dpi)
    canvas: Any = FigureCanvasAgg(fig)  # untyped methods (draw, buffer_rgba)
    ax = fig.add_subplot(1, 1, 1)
    top = 0.0
    for s in series:
        if s.flicker_mm:
            mean = float(np.mean(s.flicker_mm))
            ax.plot(s.frames, s.flicker_mm, marker="o", ms=3, label=f"{s.label}: mean {mean:.2f} mm")
            top = max(top, *s.flicker_mm)
        else:
            ax.plot([], [], label=f"{s.label}: {s.note or 'no flicker figures'}")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("trigger index t (pair t-1, t)")
    ax.set_ylabel("flicker (mm)")
    ax.set_title("flicker over time: mean |e_t - e_t-1| at fixed true surface points", fontsize=10)
    if top > 0:
        ax.set_ylim(0.0, 1.2 * top)  # room for the legend above the lines
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    canvas.draw()
    rgb = np.asarray(canvas.buffer_rgba())[..., :3]
    if rgb.shape[:2] != (height_px, width_px):  # figure sizes round to whole pixels
        rgb = cv2.resize(rgb, (width_px, height_px), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(rgb, dtype=np.uint8)


def write_png(path: Path, rgb: U8) -> None:
    """Writes an RGB image as PNG, atomically."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ReconstructError(f"could not encode the picture for {path}")
    atomic_write_bytes(Path(path), buf.tobytes())


def write_job_comparison(
    job_dirs: Sequence[Path],
    out_png: Path,
    *,
    gt_take: Path | None = None,
    frames: Sequence[int] | None = None,
    max_frames: int = DEFAULT_PICTURE_FRAMES,
    tile_px: tuple[int, int] = DEFAULT_TILE_PX,
    azimuth_deg: float = 0.0,
) -> dict[str, Any]:
    """A PNG of the same frames of each job side by side (one row per job, a first row of the truth given the
    simulated ``gt_take``) and the flicker over time recorded by ``rig eval`` in each job's manifest.
    ``frames`` default to the first ``max_frames`` trigger indices every job has done. Returns the path, frames
    and size in pixels."""
    from reconstruct.evaluation import gt_mesh_path
    from reconstruct.jobspec import read_job_manifest

    if not job_dirs:
        raise JobError("no job folder to draw: pass at least one job folder")
    manifests = [read_job_manifest(Path(d)) for d in job_dirs]
    meshes_of = [
        {
            r.trigger_index: r.outputs["mesh"]
            for r in m.frames.values()
            if r.status == "done" and "mesh" in r.outputs
        }
        for m in manifests
    ]
    if frames is None:
        common = sorted(set.intersection(*(set(d) for d in meshes_of)))
        if not common:
            raise JobError(
                "the jobs have no done frame in common: pass the frames to draw, or finish the jobs first"
            )
        frames = common[: max(1, max_frames)]
    frames = list(frames)
    if not frames:
        raise JobError("no frame to draw: pass at least one trigger index")
    labels = _job_labels([Path(d) for d in job_dirs])
    rows: list[tuple[str, list[MeshData | None]]] = []
    if gt_take is not None:
        rows.append(("truth", [read_mesh(gt_mesh_path(Path(gt_take), t)) for t in frames]))
    for label, job_dir, have in zip(labels, job_dirs, meshes_of, strict=True):
        rows.append((label, [read_mesh(Path(job_dir) / have[t]) if t in have else None for t in frames]))
    series = [_series(label, m.evaluation) for label, m in zip(labels, manifests, strict=True)]
    img = comparison_image(
        rows, [f"t = {t}" for t in frames], series, tile_px=tile_px, azimuth_deg=azimuth_deg
    )
    write_png(Path(out_png), img)
    return {
        "path": str(out_png),
        "frames": frames,
        "rows": [label for label, _ in rows],
        "width_px": int(img.shape[1]),
        "height_px": int(img.shape[0]),
    }


def _series(label: str, evaluation: dict[str, Any] | None) -> FlickerSeries:
    temporal = (evaluation or {}).get("temporal") or {}
    pairs, values = temporal.get("pairs") or [], temporal.get("pair_flicker_mm") or []
    if not values:
        note = temporal.get("skipped") or "not evaluated: run rig eval"
        return FlickerSeries(label, (), (), note)
    return FlickerSeries(label, tuple(int(p[1]) for p in pairs), tuple(float(v) for v in values))


def _job_labels(job_dirs: Sequence[Path]) -> list[str]:
    """Each job's folder name, or parent/name where names repeat."""
    names = [d.resolve().name for d in job_dirs]
    if len(set(names)) == len(names):
        return names
    return [f"{d.resolve().parent.name}/{d.resolve().name}" for d in job_dirs]


def _put_text(img: U8, text: str, x: int, y: int, max_width_px: int) -> None:
    """Dark text with its baseline at (x, y), shortened from the left ("...") to fit ``max_width_px``."""
    font, scale, thick = cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1
    shown = text
    while shown and cv2.getTextSize(shown, font, scale, thick)[0][0] > max_width_px:
        text = text[1:]
        shown = "..." + text
    cv2.putText(img, shown, (x, y), font, scale, (40, 40, 40), thick, cv2.LINE_AA)
