"""Training of the multi-view PIFu networks (``rig pifu train --config configs/reconstruct/pifu-*.yaml``).

A training config names the network (:class:`PifuNetConfig`), the example folders (``rig pifu data``), and the
optimisation. A run folder holds ``last.pt`` (written atomically every ``checkpoint_every`` steps and at every
epoch end; a killed run resumes from it), ``best.pt`` (best validation loss), ``history.json`` (one row per
epoch) and ``curve.png`` (training and validation curves). Runs are deterministic for a seed on one device
(seeded torch, per-epoch seeded sampling). Resuming with another network config is refused.

Losses: binary cross-entropy on occupancy logits for every hourglass stack (intermediate supervision), L1 on
colour (the colour head sees detached shape features: Tex-PIFu's frozen shape features). Validation per epoch:
the same losses, occupancy accuracy and IoU at 0.5 on the held-out examples' sample points.
"""

from __future__ import annotations

import json
import logging
import math
import random
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from capture.manifest import atomic_write_bytes
from reconstruct.errors import ReconstructError
from reconstruct.pifu.checkpoint import (
    Checkpoint,
    CheckpointError,
    load_checkpoint,
    net_differences,
    save_checkpoint,
)
from reconstruct.pifu.model import MultiViewPifu, PifuNetConfig

log = logging.getLogger(__name__)

LAST = "last.pt"
BEST = "best.pt"
PLOT_EVERY_S = 30.0  # curve.png is redrawn at most this often (and at the end)


class OptimConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    epochs: int = Field(40, ge=1, le=100000, description="passes over the training examples")
    batch_size: int = Field(2, ge=1, le=64, description="frames per step")
    lr: float = Field(1e-3, gt=0.0, le=1.0, description="Adam learning rate")
    lr_final_ratio: float = Field(0.1, gt=0.0, le=1.0, description="cosine decay to lr * this at the end")
    weight_decay: float = Field(0.0, ge=0.0, description="Adam weight decay")
    points_per_step: int = Field(4096, ge=64, description="occupancy samples per frame per step")
    colour_per_step: int = Field(2048, ge=0, description="colour samples per frame per step")
    colour_weight: float = Field(1.0, ge=0.0, description="weight of the colour L1 loss")
    augment: bool = Field(True, description="colour jitter of the training views")
    seed: int = Field(0, description="seed of weights, sampling and order")
    threads: int = Field(0, ge=0, le=256, description="torch CPU threads (0: torch's default)")
    device: str = Field("auto", description="auto (cuda when present), cpu or cuda")
    checkpoint_every: int = Field(200, ge=1, description="steps between checkpoints (and at every epoch end)")
    max_views: int = Field(0, ge=0, description="train on random subsets of this many views (0: all)")


class TrainConfig(BaseModel):
    """A training run: network, data, optimisation (``configs/reconstruct/pifu-*.yaml``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["pifu-training"] = Field("pifu-training", description="what this file is")
    description: str = Field("", description="what this run is for")
    name: str = Field(..., description="run name (the default output folder is runs/pifu/<name>)")
    net: PifuNetConfig = Field(default_factory=PifuNetConfig)
    train_data: list[Path] = Field(..., min_length=1, description="folders of training examples (.npz)")
    val_data: list[Path] = Field(default_factory=list, description="folders of held-out examples")
    optim: OptimConfig = Field(default_factory=OptimConfig)
    init: Path | None = Field(
        None,
        description="warm start: the weights of this checkpoint or model file (the same network config); the "
        "optimizer, learning-rate schedule and history start fresh",
    )


def load_train_config(path: Path, overrides: dict[str, Any] | None = None) -> TrainConfig:
    """The config at ``path`` (relative data paths are relative to the config file's folder)."""
    try:
        raw = yaml.safe_load(path.read_text())
    except OSError as e:
        raise ReconstructError(f"cannot read training config {path}: {e.strerror}") from e
    except yaml.YAMLError as e:
        raise ReconstructError(f"{path} is not valid YAML: {e}") from e
    if not isinstance(raw, dict):
        raise ReconstructError(f"{path}: a training config is a mapping (name, net, train_data, optim)")
    for key, value in (overrides or {}).items():
        node = raw
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    for key in ("train_data", "val_data"):
        if isinstance(raw.get(key), str):
            raw[key] = [raw[key]]
        raw[key] = [str(_resolve(path.parent, Path(p))) for p in raw.get(key) or []]
    if isinstance(raw.get("init"), str):
        raw["init"] = str(_resolve(path.parent, Path(raw["init"])))
    try:
        return TrainConfig.model_validate(raw)
    except ValidationError as e:
        fields = "; ".join(f"{'.'.join(str(x) for x in err['loc'])}: {err['msg']}" for err in e.errors())
        raise ReconstructError(f"{path}: {fields}") from e


def _resolve(base: Path, p: Path) -> Path:
    p = p.expanduser()
    return p if p.is_absolute() else (base / p)


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ReconstructError("device 'cuda' asked for, but torch sees no GPU here: use device auto or cpu")
    return torch.device(name)


def _example_files(folders: list[Path], what: str) -> list[Path]:
    files: list[Path] = []
    for f in folders:
        if not f.is_dir():
            raise ReconstructError(f"{what} folder {f} does not exist: build it with `rig pifu data`")
        files += sorted(f.glob("*.npz"))
    return files


def _jitter(rgb: torch.Tensor, mask: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Brightness/contrast/per-channel gain jitter inside the mask (B, V, 3, S, S)."""
    b, v = rgb.shape[:2]
    gain = 1.0 + 0.25 * (torch.rand(b, v, 3, 1, 1, generator=gen) * 2 - 1)
    bias = 0.08 * (torch.rand(b, v, 1, 1, 1, generator=gen) * 2 - 1)
    return ((rgb * gain.to(rgb) + bias.to(rgb)).clamp(0.0, 1.0)) * mask


class Trainer:
    """One training run in ``out`` (see the module docstring)."""

    def __init__(self, cfg: TrainConfig, out: Path, *, resume: bool = True) -> None:
        from reconstruct.pifu.dataset import ExampleDataset

        self.cfg = cfg
        self.out = out
        o = cfg.optim
        if o.threads:
            torch.set_num_threads(o.threads)
        self.device = _device(o.device)
        train_files = _example_files(cfg.train_data, "training data")
        if not train_files:
            raise ReconstructError(
                f"no training examples (*.npz) in {', '.join(map(str, cfg.train_data))}: build them with "
                "`rig pifu data`"
            )
        self.val_files = _example_files(cfg.val_data, "validation data")
        self.train_set = ExampleDataset(
            train_files,
            points_per_step=o.points_per_step,
            colour_per_step=o.colour_per_step,
            seed=o.seed,
            cache=True,
        )
        self.val_set = (
            ExampleDataset(
                self.val_files,
                points_per_step=o.points_per_step,
                colour_per_step=o.colour_per_step,
                seed=o.seed + 7919,
                cache=True,
            )
            if self.val_files
            else None
        )
        first = self.train_set[0]
        if first.views.size != cfg.net.image_size:
            raise ReconstructError(
                f"training examples hold {first.views.size} px views, the network takes {cfg.net.image_size}: "
                "set net.image_size to match, or rebuild the data with that view size"
            )
        torch.manual_seed(o.seed)
        self.model = MultiViewPifu(cfg.net).to(self.device)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=o.lr, weight_decay=o.weight_decay)
        self.steps_per_epoch = math.ceil(len(self.train_set) / o.batch_size)
        self.total_steps = self.steps_per_epoch * o.epochs
        self.epoch = 0  # epochs completed
        self.step = 0
        self.history: list[dict[str, Any]] = []
        self.best_val = math.inf
        self._plotted = -math.inf
        last = out / LAST
        if last.exists():
            if not resume:
                raise ReconstructError(
                    f"{out} already holds a training run ({LAST}): resume it (drop --no-resume) or choose "
                    "another --out"
                )
            self._resume(last)
        elif cfg.init is not None:
            self._warm_start(cfg.init)

    # ---- state
    def _warm_start(self, path: Path) -> None:
        ck = load_checkpoint(path)
        if ck.net != self.cfg.net:
            raise CheckpointError(
                f"init {path} holds another network ({net_differences(ck.net, self.cfg.net)} in this "
                "config): a warm start needs the same net config as the model it starts from; copy its net section, or drop init"
            )
        self.model.load_state_dict(ck.state_dict)
        log.info("warm start from %s (trained %d epochs)", path, ck.epoch)

    def _resume(self, path: Path) -> None:
        ck = load_checkpoint(path, expect=self.cfg.net)
        self.model.load_state_dict(ck.state_dict)
        if ck.optimizer:
            self.opt.load_state_dict(ck.optimizer)
        self.epoch, self.step, self.history = ck.epoch, ck.step, ck.history
        vals = [h["val_loss"] for h in self.history if h.get("val_loss") is not None]
        self.best_val = min(vals) if vals else math.inf
        log.info("resumed %s at epoch %d, step %d", path, self.epoch, self.step)

    def _checkpoint(self, path: Path, metrics: dict[str, Any] | None = None) -> None:
        state = {k: v.detach().cpu() for k, v in self.model.state_dict().items()}
        save_checkpoint(
            Checkpoint(
                self.cfg.net,
                state,
                self.cfg.model_dump(mode="json"),
                self.epoch,
                self.step,
                self.opt.state_dict(),
                self.history,
                metrics or {},
            ),
            path,
        )

    def _lr(self) -> float:
        o = self.cfg.optim
        frac = min(1.0, self.step / max(1, self.total_steps))
        return o.lr * (o.lr_final_ratio + (1 - o.lr_final_ratio) * 0.5 * (1 + math.cos(math.pi * frac)))

    # ---- steps
    def _losses(self, batch: Any, train: bool, gen: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Losses of a batch that :func:`collate` put on the training device."""
        views, points, labels, cpoints, crgb = batch
        if train and self.cfg.optim.augment and gen is not None:
            views = replace(views, rgb=_jitter(views.rgb, views.mask, gen))
        enc = self.model.encode(views)
        stacks = self.model.query_all_stacks(enc, points) if train else [self.model.query(enc, points)]
        occ = sum(F.binary_cross_entropy_with_logits(lg, labels) for lg in stacks) / len(stacks)
        out = {"occ": occ, "logits": stacks[-1].detach(), "labels": labels}
        if self.cfg.net.colour and cpoints.shape[1] > 0:
            pred = self.model.query_colour(enc, cpoints)
            out["colour"] = F.l1_loss(pred, crgb)
        return out

    def _loss(self, parts: dict[str, torch.Tensor]) -> torch.Tensor:
        loss = parts["occ"]
        if "colour" in parts:
            loss = loss + self.cfg.optim.colour_weight * parts["colour"]
        return loss

    def validate(self) -> dict[str, float]:
        """Losses, occupancy accuracy and IoU over the held-out examples."""
        from reconstruct.pifu.dataset import collate

        assert self.val_set is not None
        self.model.eval()
        self.val_set.set_epoch(0)  # the same samples every epoch: comparable figures
        tot: dict[str, float] = {"occ": 0.0, "colour": 0.0}
        inter = union = correct = count = 0.0
        n = 0
        with torch.inference_mode():
            for i in range(len(self.val_set)):
                parts = self._losses(collate([self.val_set[i]], self.device), train=False)
                tot["occ"] += float(parts["occ"].detach())
                tot["colour"] += float(parts.get("colour", torch.tensor(0.0)).detach())
                pred = parts["logits"] > 0
                lab = parts["labels"] > 0.5
                inter += float((pred & lab).sum())
                union += float((pred | lab).sum())
                correct += float((pred == lab).sum())
                count += lab.numel()
                n += 1
        self.model.train()
        res = {f"val_{k}": v / max(n, 1) for k, v in tot.items()}
        res["val_loss"] = res["val_occ"] + self.cfg.optim.colour_weight * res["val_colour"]
        res["val_iou"] = inter / max(union, 1.0)
        res["val_accuracy"] = correct / max(count, 1.0)
        return res

    def run(
        self, progress: Callable[[dict[str, Any]], None] | None = None, max_steps: int | None = None
    ) -> None:
        """Trains until the configured epochs are done (or ``max_steps`` more steps were taken)."""
        from reconstruct.pifu.dataset import collate

        o = self.cfg.optim
        self.out.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(
            self.out / "config.json", json.dumps(self.cfg.model_dump(mode="json"), indent=2).encode()
        )
        self.model.train()
        taken = 0
        while self.epoch < o.epochs:
            epoch = self.epoch
            order = list(range(len(self.train_set)))
            random.Random(o.seed * 1_000_003 + epoch).shuffle(order)
            self.train_set.set_epoch(epoch)
            # a resumed epoch skips the steps it already took
            first_step = self.step - epoch * self.steps_per_epoch
            sums: dict[str, float] = {"occ": 0.0, "colour": 0.0}
            n = 0
            t0 = time.perf_counter()
            for s in range(max(0, first_step), self.steps_per_epoch):
                idx = order[s * o.batch_size : (s + 1) * o.batch_size]
                # one generator per step: a resumed run draws exactly what an uninterrupted one would
                gen = torch.Generator().manual_seed(o.seed * 1_000_033 + self.step)
                examples = [self.train_set[i] for i in idx]
                if o.max_views:
                    examples = [_subset_views(e, o.max_views, gen) for e in examples]
                parts = self._losses(collate(examples, self.device), train=True, gen=gen)
                loss = self._loss(parts)
                for g in self.opt.param_groups:
                    g["lr"] = self._lr()
                self.opt.zero_grad(set_to_none=True)
                loss.backward()  # type: ignore[no-untyped-call]
                self.opt.step()
                self.step += 1
                taken += 1
                n += 1
                sums["occ"] += float(parts["occ"].detach())
                sums["colour"] += float(parts.get("colour", torch.tensor(0.0)).detach())
                if progress:
                    progress(
                        {
                            "epoch": epoch,
                            "step": self.step,
                            "total_steps": self.total_steps,
                            "loss": float(loss.detach()),
                            "lr": self._lr(),
                        }
                    )
                if self.step % o.checkpoint_every == 0:
                    self._checkpoint(self.out / LAST)
                if max_steps is not None and taken >= max_steps:
                    self._checkpoint(self.out / LAST)
                    return
            row: dict[str, Any] = {
                "epoch": epoch + 1,
                "step": self.step,
                "train_occ": sums["occ"] / max(n, 1),
                "train_colour": sums["colour"] / max(n, 1),
                "lr": self._lr(),
                "seconds": time.perf_counter() - t0,
            }
            if self.val_set is not None:
                row.update(self.validate())
            self.epoch = epoch + 1
            self.history.append(row)
            self._checkpoint(self.out / LAST, row)
            if self.val_set is not None and row["val_loss"] < self.best_val:
                self.best_val = row["val_loss"]
                self._checkpoint(self.out / BEST, row)
            atomic_write_bytes(self.out / "history.json", json.dumps(self.history, indent=2).encode())
            if self.epoch == o.epochs or time.monotonic() - self._plotted > PLOT_EVERY_S:
                plot_history(self.history, self.out / "curve.png")
                self._plotted = time.monotonic()
            if progress:
                progress({"epoch_done": row})


def _subset_views(example: Any, k: int, gen: torch.Generator) -> Any:
    n = example.views.n_views
    if k >= n:
        return example
    idx = sorted(torch.randperm(n, generator=gen)[:k].tolist())
    return replace(example, views=example.views.select(idx))


def plot_history(history: list[dict[str, Any]], path: Path) -> None:
    """Training and validation curves (occupancy BCE, colour L1, validation IoU) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    axes[0].plot(ep, [h["train_occ"] for h in history], label="train")
    if any("val_occ" in h for h in history):
        axes[0].plot(ep, [h.get("val_occ", np.nan) for h in history], label="validation")
    axes[0].set(title="occupancy BCE", xlabel="epoch", yscale="log")
    axes[1].plot(ep, [h["train_colour"] for h in history], label="train")
    if any("val_colour" in h for h in history):
        axes[1].plot(ep, [h.get("val_colour", np.nan) for h in history], label="validation")
    axes[1].set(title="colour L1", xlabel="epoch")
    if any("val_iou" in h for h in history):
        axes[2].plot(ep, [h.get("val_iou", np.nan) for h in history], color="C2")
    axes[2].set(title="validation occupancy IoU", xlabel="epoch")
    for ax in axes[:2]:
        ax.legend()
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)


def train(
    config: Path,
    out: Path | None = None,
    *,
    resume: bool = True,
    overrides: dict[str, Any] | None = None,
    progress: Callable[[dict[str, Any]], None] | None = None,
    max_steps: int | None = None,
) -> Path:
    """Runs (or resumes) the training run of ``config`` into ``out`` (default runs/pifu/<name>); returns the
    run folder."""
    cfg = load_train_config(config, overrides)
    run_dir = out or Path("runs") / "pifu" / cfg.name
    trainer = Trainer(cfg, run_dir, resume=resume)
    trainer.run(progress, max_steps=max_steps)
    return run_dir
