"""PIFu checkpoints: the network's config, its weights, and what training knew (epoch, metrics).

A checkpoint is a torch file holding a plain dict (``weights_only`` loading; no pickled classes):
``format`` ("rigcap-pifu"), ``version``, ``net`` (:class:`PifuNetConfig` as JSON), ``state_dict``, and
optionally ``train`` (the training config), ``epoch``, ``step``, ``optimizer``, ``history``, ``metrics``.
Loading checks the format and the architecture: weights from another config are refused with both configs'
differences named, never half-loaded.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from capture.manifest import atomic_write_bytes
from reconstruct.errors import ReconstructError
from reconstruct.pifu.model import MultiViewPifu, PifuNetConfig

FORMAT = "rigcap-pifu"
VERSION = 1


class CheckpointError(ReconstructError):
    """A checkpoint that cannot be used: not ours, corrupted, or from another network config."""


@dataclass(slots=True)
class Checkpoint:
    net: PifuNetConfig
    state_dict: dict[str, Any]
    train: dict[str, Any] | None = None
    epoch: int = 0
    step: int = 0
    optimizer: dict[str, Any] | None = None
    history: list[dict[str, Any]] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)

    def model(self) -> MultiViewPifu:
        m = MultiViewPifu(self.net)
        m.load_state_dict(self.state_dict)
        m.eval()
        return m


def save_checkpoint(ck: Checkpoint, path: Path) -> None:
    """Written atomically (temp file, fsync, rename): a killed training run never leaves half a file."""
    data = {
        "format": FORMAT,
        "version": VERSION,
        "net": ck.net.model_dump(mode="json"),
        "state_dict": ck.state_dict,
        "train": ck.train,
        "epoch": ck.epoch,
        "step": ck.step,
        "optimizer": ck.optimizer,
        "history": ck.history,
        "metrics": ck.metrics,
    }
    buf = io.BytesIO()
    torch.save(data, buf)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())


def net_differences(a: PifuNetConfig, b: PifuNetConfig) -> str:
    da, db = a.model_dump(mode="json"), b.model_dump(mode="json")
    return ", ".join(f"{k} {da[k]!r} vs {db[k]!r}" for k in da if da[k] != db.get(k))


def load_checkpoint(
    path: Path, expect: PifuNetConfig | None = None, variant: str | None = None
) -> Checkpoint:
    """Loads ``path``; with ``expect`` the checkpoint's network config must equal it, with ``variant`` its
    variant must be that one (``rgb`` or ``rgbd``)."""
    if not path.is_file():
        raise CheckpointError(
            f"PIFu model {path} does not exist: train one (rig pifu train) or pass --param model=FILE"
        )
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many kinds for a damaged file
        raise CheckpointError(f"{path} is not a readable PIFu checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a rigcap PIFu checkpoint (no '{FORMAT}' format tag)")
    if data.get("version") != VERSION:
        raise CheckpointError(
            f"{path} is checkpoint version {data.get('version')}, this rigcap reads version {VERSION}: "
            "retrain it with this version"
        )
    try:
        net = PifuNetConfig.model_validate(data["net"])
    except Exception as e:
        raise CheckpointError(f"{path}: its network config is not valid here ({e})") from e
    if variant is not None and net.variant != variant:
        raise CheckpointError(
            f"{path} is a '{net.variant}' PIFu model, method pifu{'-rgbd' if variant == 'rgbd' else ''} needs a "
            f"'{variant}' one: pick the method that matches the model, or another model"
        )
    if expect is not None and net != expect:
        raise CheckpointError(
            f"{path} was trained with another network config ({net_differences(net, expect)}): resume it with "
            "the config it was trained with, or train into a new output folder"
        )
    ck = Checkpoint(
        net,
        data["state_dict"],
        data.get("train"),
        int(data.get("epoch", 0)),
        int(data.get("step", 0)),
        data.get("optimizer"),
        list(data.get("history") or []),
        dict(data.get("metrics") or {}),
    )
    try:
        MultiViewPifu(net).load_state_dict(ck.state_dict)
    except RuntimeError as e:
        raise CheckpointError(f"{path}: its weights do not fit its own network config ({e})") from e
    return ck
