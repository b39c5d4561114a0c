"""PIFu training examples: one frame's views plus point samples against its true surface, on disk and as a
torch dataset.

An example file (``<take_id>_<trigger:06d>.npz``, compressed) holds the frame's :class:`FrameViews` encoded as
``FrameViews.save`` encodes them (keys prefixed ``views_``: rgb and mask as uint8, depth as uint16 mm), the
occupancy samples (``points``, ``labels``), the colour samples (``colour_points``, ``colour_rgb``) and where it
came from (``take_id``, ``trigger_index``). :func:`build_examples` makes them from a simulated take with ground
truth, resumably; :class:`ExampleDataset` serves random balanced subsets of them per training step.
"""

from __future__ import annotations

import dataclasses
import io
import logging
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor
from torch.utils.data import Dataset

from capture.manifest import atomic_write_bytes
from capture.reader import Take
from reconstruct.background import BackgroundModel, build_background
from reconstruct.cameras import load_cameras
from reconstruct.errors import GroundTruthError, ReconstructError
from reconstruct.evaluation import gt_mesh_path
from reconstruct.meshdata import read_mesh
from reconstruct.pifu.model import ViewBatch
from reconstruct.pifu.samples import OccupancyOracle, colour_samples, occupancy_samples
from reconstruct.pifu.views import DEFAULT_SIZE, FrameViews, ViewBuilder
from reconstruct.volume import volume_from_rig_config

log = logging.getLogger(__name__)

F32 = npt.NDArray[np.float32]

DEFAULT_POINTS = 20_000
DEFAULT_COLOUR = 8_000
EXAMPLE_FORMAT = 1


@dataclass(frozen=True, slots=True)
class PifuExample:
    """One training frame: its views and samples against the truth (world metres, float32)."""

    views: FrameViews
    points: F32  # (N, 3) occupancy sample points
    labels: F32  # (N,) 1 = inside the subject
    colour_points: F32  # (M, 3) points near the surface
    colour_rgb: F32  # (M, 3) true colour there, [0, 1]
    take_id: str
    trigger_index: int

    @property
    def name(self) -> str:
        return example_name(self.take_id, self.trigger_index)

    def save(self, path: Path) -> None:
        """Writes one compressed .npz, atomically."""
        buf = io.BytesIO()
        np.savez_compressed(
            buf,
            format=np.int64(EXAMPLE_FORMAT),
            **self.views.to_arrays("views_"),  # the views exactly as FrameViews.save encodes them
            points=self.points.astype(np.float32),
            labels=self.labels.astype(np.float32),
            colour_points=self.colour_points.astype(np.float32),
            colour_rgb=self.colour_rgb.astype(np.float32),
            take_id=np.array(self.take_id),
            trigger_index=np.int64(self.trigger_index),
        )
        atomic_write_bytes(Path(path), buf.getvalue())

    @classmethod
    def load(cls, path: Path) -> PifuExample:
        try:
            z = np.load(path)
        except (OSError, ValueError) as e:
            raise ReconstructError(
                f"cannot read PIFu example {path}: {e} (delete it and build it again)"
            ) from e
        with z:
            if "format" not in z or int(z["format"]) != EXAMPLE_FORMAT:
                raise ReconstructError(
                    f"{path} is not a PIFu example of format {EXAMPLE_FORMAT}: build it again with "
                    "'rig pifu data'"
                )
            return cls(
                FrameViews.from_arrays(z, "views_"),
                z["points"],
                z["labels"],
                z["colour_points"],
                z["colour_rgb"],
                str(z["take_id"]),
                int(z["trigger_index"]),
            )


def example_name(take_id: str, trigger_index: int) -> str:
    return f"{take_id}_{trigger_index:06d}.npz"


def _example_rng(seed: int, take_id: str, trigger_index: int) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(take_id.encode()), trigger_index])


def _background(take: Take, background: Path | None, calib: str) -> BackgroundModel | None:
    if background is None:
        return None
    if Path(background).suffix == ".npz":
        return BackgroundModel.load(Path(background))
    return build_background(Take.open(background), load_cameras(take, calib))


def build_examples(
    take_path: Path,
    out_dir: Path,
    *,
    frames: Sequence[int] | None = None,
    size: int = DEFAULT_SIZE,
    n_points: int = DEFAULT_POINTS,
    n_colour: int = DEFAULT_COLOUR,
    seed: int = 0,
    calib: str = "gt",
    background: Path | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[Path]:
    """One example per trigger index (``frames``: a subset) of a simulated take with ground truth, written to
    ``out_dir/<take_id>_<trigger:06d>.npz``. Examples already there are kept (resumable); the same seed gives
    the same samples. ``background``: an empty-stage take or a background .npz (as for fusion).
    Returns the example paths in trigger order."""
    take = Take.open(take_path)
    take_id = take.manifest.take_id
    if take.gt_path is None or not take.gt_path.is_dir():
        raise GroundTruthError(
            f"take {take_id} has no ground truth (gt/): PIFu training examples need a simulated take "
            "(rig sim take, or rig pifu data)"
        )
    available = take.trigger_indices()
    if frames is None:
        wanted = list(available)
    else:
        missing = sorted(set(frames) - set(available))
        if missing:
            raise ReconstructError(
                f"take {take_id} has no trigger indices {missing[:5]} (it has {len(available)}: "
                f"{available[0] if available else '-'}..{available[-1] if available else '-'})"
            )
        wanted = sorted(set(frames))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / example_name(take_id, ti) for ti in wanted]
    todo = [(ti, p) for ti, p in zip(wanted, paths, strict=True) if not p.is_file()]
    done = len(wanted) - len(todo)
    if progress is not None:
        progress(done, len(wanted))
    if not todo:
        return paths
    cams = load_cameras(take, calib)
    volume = volume_from_rig_config(take.manifest.rig_config, [c.T_world_cam[:3, 3] for c in cams])
    builder = ViewBuilder(cams, volume, _background(take, background, calib), size)
    try:
        for ti, path in todo:
            views = builder.build(take.sync_set(ti))
            mesh = read_mesh(gt_mesh_path(take.path, ti))
            rng = _example_rng(seed, take_id, ti)
            points, labels = occupancy_samples(mesh, n_points, rng, oracle=OccupancyOracle(mesh))
            cpoints, crgb = colour_samples(mesh, n_colour, rng)
            PifuExample(views, points, labels, cpoints, crgb, take_id, ti).save(path)
            log.debug("wrote PIFu example %s", path)
            done += 1
            if progress is not None:
                progress(done, len(wanted))
    finally:
        builder.close()
    return paths


# ---------------------------------------------------------------------------------------------- torch


def _balanced_subset(labels: F32, n: int, rng: np.random.Generator) -> npt.NDArray[np.int64]:
    """``n`` indices (fewer if there are fewer labels), half inside and half outside where possible."""
    n = min(n, labels.size)
    inside = np.flatnonzero(labels > 0.5)
    outside = np.flatnonzero(labels <= 0.5)
    k_in = min(n // 2, inside.size)
    k_out = min(n - k_in, outside.size)
    k_in = min(n - k_out, inside.size)
    idx = np.concatenate(
        [rng.choice(inside, k_in, replace=False), rng.choice(outside, k_out, replace=False)]
    ).astype(np.int64)
    rng.shuffle(idx)
    return idx


def jitter_colour(views: FrameViews, rng: np.random.Generator, strength: float = 0.2) -> FrameViews:
    """Random brightness and contrast per view (factors in [1 - strength, 1 + strength]); 0 stays outside
    the mask."""
    v = views.n_views
    bright = rng.uniform(1.0 - strength, 1.0 + strength, v).astype(np.float32)[:, None, None, None]
    contrast = rng.uniform(1.0 - strength, 1.0 + strength, v).astype(np.float32)[:, None, None, None]
    m = views.mask
    area = np.maximum(m.sum(axis=(1, 2, 3), keepdims=True), 1.0)
    mean = (views.rgb * m).sum(axis=(1, 2, 3), keepdims=True) / (3.0 * area)
    rgb = np.clip(((views.rgb - mean) * contrast + mean) * bright, 0.0, 1.0) * m
    return dataclasses.replace(views, rgb=rgb.astype(np.float32))


class ExampleDataset(Dataset[PifuExample]):
    """The examples of a folder (every ``*.npz``) or a list of files. Each item is its example with a random
    balanced subset of ``points_per_step`` occupancy samples and ``colour_per_step`` colour samples, drawn from
    a generator seeded by (seed, epoch, index): call :meth:`set_epoch` every epoch for fresh subsets.
    ``augment``: random colour jitter of the views. ``cache``: keep loaded examples in memory."""

    def __init__(
        self,
        source: Path | Sequence[Path],
        *,
        points_per_step: int = 5000,
        colour_per_step: int = 2000,
        seed: int = 0,
        augment: bool = False,
        cache: bool = False,
    ) -> None:
        if isinstance(source, (str, Path)):
            folder = Path(source)
            if not folder.is_dir():
                raise ReconstructError(
                    f"PIFu example folder {folder} does not exist: build it with 'rig pifu data'"
                )
            files = sorted(folder.glob("*.npz"))
            if not files:
                raise ReconstructError(
                    f"{folder} holds no PIFu examples (*.npz): build them with 'rig pifu data'"
                )
        else:
            files = [Path(p) for p in source]
            if not files:
                raise ReconstructError("no PIFu example files given")
        self.files = files
        self.points_per_step = points_per_step
        self.colour_per_step = colour_per_step
        self.seed = seed
        self.augment = augment
        self.epoch = 0
        self._cache: dict[int, PifuExample] | None = {} if cache else None

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.files)

    def full(self, index: int) -> PifuExample:
        """The stored example, every sample."""
        if self._cache is not None and index in self._cache:
            return self._cache[index]
        ex = PifuExample.load(self.files[index])
        if self._cache is not None:
            self._cache[index] = ex
        return ex

    def __getitem__(self, index: int) -> PifuExample:
        ex = self.full(index)
        rng = np.random.default_rng([self.seed, self.epoch, index])
        idx = _balanced_subset(ex.labels, self.points_per_step, rng)
        cidx = rng.choice(
            ex.colour_points.shape[0], min(self.colour_per_step, ex.colour_points.shape[0]), replace=False
        )
        views = jitter_colour(ex.views, rng) if self.augment else ex.views
        return dataclasses.replace(
            ex,
            views=views,
            points=ex.points[idx],
            labels=ex.labels[idx],
            colour_points=ex.colour_points[cidx],
            colour_rgb=ex.colour_rgb[cidx],
        )


def collate(
    examples: list[PifuExample], device: torch.device | str = "cpu"
) -> tuple[ViewBatch, Tensor, Tensor, Tensor, Tensor]:
    """A batch: views, points (B, N, 3), labels (B, N), colour points (B, M, 3), colour rgb (B, M, 3).
    Every example of a batch needs the same view count and sample counts (as :class:`ExampleDataset` gives)."""
    if not examples:
        raise ReconstructError("cannot collate an empty batch")
    for name in ("points", "colour_points"):
        counts = {getattr(e, name).shape[0] for e in examples}
        if len(counts) != 1:
            raise ReconstructError(f"examples of one batch have different {name} counts {sorted(counts)}")

    def st(name: str) -> Tensor:
        return torch.from_numpy(np.stack([getattr(e, name) for e in examples])).to(device)

    views = ViewBatch.from_views([e.views for e in examples], device)
    return views, st("points"), st("labels"), st("colour_points"), st("colour_rgb")
