"""Methods ``pifu`` and ``pifu-rgbd``: multi-view pixel-aligned implicit functions as job methods.

Per frame: the sync set's views are prepared like fusion's input (:class:`reconstruct.pifu.views.ViewBuilder`:
undistortion, background model, capture-volume and floor cut), cropped to the model's ``image_size``; the box
to evaluate is the capture volume cut to the masks' visual hull (:func:`reconstruct.pifu.infer.hull_bounds`);
then :func:`reconstruct.pifu.infer.extract_surface` (coarse-to-fine occupancy, marching cubes, vertex colours).
The model is a checkpoint (:mod:`reconstruct.pifu.checkpoint`); by default the one shipped for the variant in
``reconstruct/models/``. The background model is prepared exactly as for ``tsdf`` (``--background``).
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from capture.reader import Take
from reconstruct.background import BackgroundModel
from reconstruct.cameras import load_cameras
from reconstruct.errors import ReconstructError
from reconstruct.meshdata import write_frame_mesh
from reconstruct.methods import FrameOutput, sync_set_of
from reconstruct.pifu.checkpoint import CheckpointError, load_checkpoint
from reconstruct.pifu.infer import DEFAULT_REFINE_BAND, extract_surface, hull_bounds, image_rect_in_crop
from reconstruct.pifu.model import Variant
from reconstruct.pifu.views import FrameViews, ViewBuilder
from reconstruct.tsdf_method import METHOD as TSDF_METHOD
from reconstruct.volume import volume_from_rig_config

MODELS_DIR = Path(__file__).resolve().parent / "models"


def shipped_model(variant: Variant) -> Path:
    """The model shipped in the repository for a variant (``reconstruct/models/pifu-rgb.pt`` / ``-rgbd.pt``)."""
    return MODELS_DIR / f"pifu-{variant}.pt"


class PifuParams(BaseModel):
    """Parameters of methods ``pifu`` and ``pifu-rgbd``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["pifu", "pifu-rgbd"] = Field("pifu", description="method name (pifu or pifu-rgbd)")
    model: str | None = Field(
        None,
        description="PIFu checkpoint file; default: the shipped model of the variant (reconstruct/models)",
    )
    voxel_m: float = Field(
        0.0075,
        ge=0.001,
        le=0.05,
        description="fine grid spacing of the occupancy, metres (5 mm: finer, ~2x slower)",
    )
    coarse_voxel_m: float = Field(
        0.04,
        ge=0.001,
        le=0.5,
        description="coarsest grid spacing (rounded to voxel_m times a power of two); = voxel_m: dense grid",
    )
    refine_band: float = Field(
        DEFAULT_REFINE_BAND,
        ge=0.0,
        le=0.5,
        description="a cell is refined when its corner values come this close to 0.5 (0 = they straddle it)",
    )
    hull_prefilter: bool = Field(
        True, description="points outside a view's silhouette get occupancy 0 without a network query"
    )
    hull_dilate_px: int = Field(
        2, ge=0, le=16, description="the silhouettes are dilated by this (crop pixels)"
    )
    bounds_margin_m: float = Field(
        0.04, ge=0.0, le=0.5, description="padding of the visual hull's box, metres"
    )
    colour: bool = Field(True, description="vertex colours from the model's colour head (if it has one)")
    view_size: int | None = Field(
        None,
        ge=32,
        le=1024,
        description="view crop size, pixels; must equal the model's image_size (default)",
    )
    threads: int = Field(
        1,
        ge=1,
        le=64,
        description="torch threads per worker process (the local pool runs a process per core)",
    )
    batch_points: int = Field(65536, ge=1024, le=4_194_304, description="points per network query")
    min_component_triangles: int = Field(
        300, ge=0, description="drop connected components with fewer triangles"
    )
    min_component_share: float = Field(
        0.02, ge=0.0, le=1.0, description="... or with less than this share of the largest component"
    )


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _check_view_size(view_size: int | None, image_size: int) -> None:
    if view_size is not None and view_size != image_size:
        raise ReconstructError(
            f"view_size {view_size} does not match the model's image_size {image_size}: leave view_size unset "
            "(the model's size is used) or pick a model trained at that size"
        )


class _Runner:
    def __init__(self, job: Any, params: dict[str, Any], context: dict[str, Any], variant: Variant) -> None:
        self.job = job
        self.params = p = PifuParams.model_validate(params)
        torch.set_num_threads(p.threads)
        self.take = Take.open(job.take)
        cams = load_cameras(self.take, job.calib)
        ck = load_checkpoint(Path(context["model_path"]), variant=variant)
        self.model = ck.model()
        size = self.model.cfg.image_size
        _check_view_size(p.view_size, size)
        bg_name = context.get("background")
        background = BackgroundModel.load(Path(job.out) / bg_name) if bg_name else None
        self.volume = volume_from_rig_config(
            self.take.manifest.rig_config, [c.T_world_cam[:3, 3] for c in cams]
        )
        self.builder = ViewBuilder(cams, self.volume, background, size)
        self._image = {}
        for c in cams:
            und = self.builder.undistorter(c.camera_id)
            self._image[c.camera_id] = (und.K, und.width, und.height)

    def run(self, trigger_index: int) -> FrameOutput:
        p = self.params
        out_dir = Path(self.job.out)
        t0 = time.perf_counter()
        sync_set = sync_set_of(self.take, trigger_index)
        t1 = time.perf_counter()
        views, extra_timings, extra_stats = self._views(trigger_index, sync_set)
        t_views = time.perf_counter()
        rects = np.stack(
            [image_rect_in_crop(views.K[i], *self._image[cid]) for i, cid in enumerate(views.camera_ids)]
        )
        bounds = hull_bounds(
            views, self.volume, rects, margin_m=p.bounds_margin_m, dilate_px=p.hull_dilate_px
        )
        t2 = time.perf_counter()
        if bounds is None:
            raise ReconstructError(
                f"trigger {trigger_index}: no view shows a subject inside the capture volume (empty silhouettes): "
                "check the background take and the calibration, or leave this frame out"
            )
        mesh, stats = extract_surface(
            self.model,
            views,
            bounds_min=bounds[0],
            bounds_max=bounds[1],
            voxel_m=p.voxel_m,
            coarse_voxel_m=p.coarse_voxel_m,
            batch_points=p.batch_points,
            colour=p.colour,
            refine_band=p.refine_band,
            hull_prefilter=p.hull_prefilter,
            hull_dilate_px=p.hull_dilate_px,
            image_rects=rects,
            min_component_triangles=p.min_component_triangles,
            min_component_share=p.min_component_share,
        )
        t3 = time.perf_counter()
        mesh_rel = write_frame_mesh(out_dir, trigger_index, mesh, self.job.mesh_format)
        t4 = time.perf_counter()
        stage = stats.pop("timings_s")
        timings = {
            "read": t1 - t0,
            **extra_timings,
            "views": t_views - t1,
            "bounds": t2 - t_views,
            **stage,
            "surface": t3 - t2,
            "write": t4 - t3,
        }
        stats.update(
            cameras=views.n_views,
            bounds_m=[[round(float(x), 4) for x in b] for b in bounds],
            **extra_stats,
        )
        return FrameOutput({"mesh": mesh_rel}, timings, stats)

    def _views(
        self, trigger_index: int, sync_set: dict[str, Any]
    ) -> tuple[FrameViews, dict[str, float], dict[str, Any]]:
        """The frame's network input, with extra timings and stats (Function4D's window fusion overrides it)."""
        return self.builder.build(sync_set), {}, {}


class PifuMethod:
    params_model = PifuParams

    def __init__(self, name: str, variant: Variant) -> None:
        self.name = name
        self.variant: Variant = variant

    def prepare(self, job: Any, params: dict[str, Any]) -> dict[str, Any]:
        """Checks the model once in the parent (a missing or wrong model fails the job before any frame) and
        builds the background model like ``tsdf``."""
        raw = params.get("model")
        path = Path(raw).expanduser().resolve() if raw else shipped_model(self.variant)
        if not raw and not path.is_file():
            raise CheckpointError(
                f"the shipped {self.name} model {path} is not there: train one (rig pifu train) and pass "
                "--param model=FILE, or restore reconstruct/models/ from the repository"
            )
        ck = load_checkpoint(path, variant=self.variant)
        _check_view_size(params.get("view_size"), ck.net.image_size)
        ctx = TSDF_METHOD.prepare(job, params)
        info = {"sha256": _sha256(path), "net": ck.net.model_dump(mode="json"), "epoch": ck.epoch}
        return {**ctx, "model_path": str(path), "model_info": info}

    def runner(self, job: Any, params: dict[str, Any], context: dict[str, Any]) -> _Runner:
        return _Runner(job, params, context, self.variant)


PIFU = PifuMethod("pifu", "rgb")
PIFU_RGBD = PifuMethod("pifu-rgbd", "rgbd")
