"""PIFu training: the network overfits one subject, runs resume exactly, configs and checkpoints are checked.

The subject here is analytic (a sphere seen by four pinhole cameras: masks, depth and colour computed exactly),
so these tests need no renderer and pin the projection conventions: a network that projected points wrongly
could not overfit it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from reconstruct.errors import ReconstructError
from reconstruct.pifu.checkpoint import CheckpointError, load_checkpoint
from reconstruct.pifu.dataset import PifuExample, collate
from reconstruct.pifu.model import MultiViewPifu, PifuNetConfig, ViewBatch
from reconstruct.pifu.train import BEST, LAST, Trainer, load_train_config, train
from reconstruct.pifu.views import FrameViews

CENTRE = np.array([0.05, -0.03, 0.9])
RADIUS = 0.3
TINY = {
    "image_size": 64,
    "stem_channels": 8,
    "hg_channels": 16,
    "hg_depth": 2,
    "feature_channels": 16,
    "view_mlp": [32, 32],
    "fused_mlp": [32, 16],
    "colour_channels": 8,
    "colour_mlp": [32, 16],
}


def _look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    z = (target - position) / np.linalg.norm(target - position)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z])
    T[:3, 3] = -T[:3, :3] @ position
    return T  # world -> camera


def _albedo(p: np.ndarray) -> np.ndarray:
    n = (p - CENTRE) / RADIUS
    return np.clip(0.5 + 0.45 * n, 0.0, 1.0).astype(np.float32)


def sphere_views(size: int = 64, n_views: int = 4) -> FrameViews:
    f = size * 1.4
    K = np.array([[f, 0.0, (size - 1) / 2], [0.0, f, (size - 1) / 2], [0.0, 0.0, 1.0]])
    u, v = np.meshgrid(np.arange(size), np.arange(size))
    rays = np.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, np.ones_like(u, dtype=float)], -1)  # z = 1
    rgb, mask, depth, Ks, Ts = [], [], [], [], []
    for i in range(n_views):
        a = 2 * np.pi * i / n_views
        T = _look_at(CENTRE + 1.6 * np.array([np.cos(a), np.sin(a), 0.1]), CENTRE)
        c = T[:3, :3] @ CENTRE + T[:3, 3]
        dd = (rays * rays).sum(-1)
        dc = rays @ c
        disc = dc**2 - dd * (c @ c - RADIUS**2)
        hit = disc > 0
        t = np.where(hit, (dc - np.sqrt(np.maximum(disc, 0))) / dd, 0.0)
        pc = rays * t[..., None]
        pw = (pc - T[:3, 3]) @ T[:3, :3]  # camera -> world
        rgb.append(np.where(hit[..., None], _albedo(pw), 0).transpose(2, 0, 1))
        mask.append(hit[None].astype(np.float32))
        depth.append(t[None].astype(np.float32))
        Ks.append(K)
        Ts.append(T)
    depth_a = np.stack(depth).astype(np.float32)
    return FrameViews(
        tuple(f"cam{i}" for i in range(n_views)),
        np.stack(rgb).astype(np.float32),
        np.stack(mask),
        depth_a,
        np.stack(Ks).astype(np.float32),
        np.stack(Ts).astype(np.float32),
        np.array([np.median(d[d > 0]) for d in depth_a], np.float32),
    )


def sphere_example(seed: int = 0, size: int = 64) -> PifuExample:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    surf = CENTRE + RADIUS * d
    near = np.concatenate([surf + rng.normal(scale=s, size=surf.shape) for s in (0.05, 0.01)])
    uniform = CENTRE + rng.uniform(-0.5, 0.5, size=(400, 3))
    pts = np.concatenate([near, uniform]).astype(np.float32)
    labels = (np.linalg.norm(pts - CENTRE, axis=1) < RADIUS).astype(np.float32)
    cpts = (surf[:1500] + d[:1500] * rng.normal(scale=0.003, size=(1500, 1))).astype(np.float32)
    return PifuExample(sphere_views(size), pts, labels, cpts, _albedo(surf[:1500]), "sphere", seed)


def _config(tmp_path: Path, net: dict[str, object], **optim: object) -> Path:
    data = tmp_path / "data"
    data.mkdir(exist_ok=True)
    if not any(data.glob("*.npz")):
        sphere_example().save(data / "sphere_000000.npz")
    cfg = {
        "kind": "pifu-training",
        "name": "sphere",
        "net": net,
        "train_data": ["data"],
        "val_data": ["data"],
        "optim": {"batch_size": 1, "points_per_step": 2048, "colour_per_step": 512, "threads": 1,
                  "augment": False, "lr": 3e-3, "lr_final_ratio": 0.3, **optim},
    }  # fmt: skip
    path = tmp_path / "train.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def test_projection_puts_the_sphere_centre_on_the_mask() -> None:
    views = sphere_views()
    model = MultiViewPifu(PifuNetConfig(**TINY))  # type: ignore[arg-type]
    batch = ViewBatch.from_views([views])
    pts = torch.tensor(np.array([CENTRE, CENTRE + np.array([0.0, 0.0, 0.6])]), dtype=torch.float32)[None]
    grid, z, _ = model.project(batch, pts)
    feats = model._point_features(batch, grid, z)
    in_mask = feats[:, 2]  # (V, N)
    assert torch.all(in_mask[:, 0] > 0.99)  # the centre projects inside every silhouette
    assert torch.all(in_mask[:, 1] < 0.01)  # a point 0.6 m above it, outside every one


@pytest.mark.parametrize("variant", ["rgb", "rgbd"])
def test_overfits_one_subject(tmp_path: Path, variant: str) -> None:
    cfg = _config(tmp_path, {**TINY, "variant": variant}, epochs=160)
    run = train(cfg, tmp_path / "run")
    ck = load_checkpoint(run / LAST)
    hist = ck.history
    assert len(hist) == 160 and ck.step == 160
    last = hist[-1]
    assert last["train_occ"] < 0.2 * hist[0]["train_occ"] and last["train_occ"] < 0.1, last
    # half the samples lie within ~1 cm of the surface, under a pixel of these 64 px views (1.8 cm at 1.6 m),
    # and 4 views around the equator leave the poles ambiguous: the exact rule "inside every silhouette and
    # behind every view's depth" labels 94.5 % of these samples right
    assert last["val_accuracy"] > 0.95, last
    assert last["val_iou"] > 0.92, last
    assert hist[-1]["train_colour"] < 0.5 * hist[0]["train_colour"]
    assert (run / "curve.png").stat().st_size > 1000 and (run / BEST).is_file()
    # the model that comes back from the file is the trained one
    model = ck.model()
    ex = sphere_example()
    views, points, labels, _, _ = collate([ex])
    with torch.inference_mode():
        occ = model.occupancy(model.encode(views), points)
    assert float(((occ > 0.5).float() == labels).float().mean()) > 0.95


def test_resumed_run_equals_an_uninterrupted_one(tmp_path: Path) -> None:
    cfg = _config(tmp_path, {**TINY, "variant": "rgbd"}, epochs=4, checkpoint_every=1, augment=True)
    train(cfg, tmp_path / "straight")
    train(cfg, tmp_path / "resumed", max_steps=2)  # a run killed after two steps ...
    assert load_checkpoint(tmp_path / "resumed" / LAST).step == 2
    train(cfg, tmp_path / "resumed")  # ... and resumed
    a = load_checkpoint(tmp_path / "straight" / LAST)
    b = load_checkpoint(tmp_path / "resumed" / LAST)
    assert b.step == a.step == 4
    for k, v in a.state_dict.items():
        torch.testing.assert_close(b.state_dict[k], v, rtol=0, atol=1e-6, msg=k)


def test_checkpoint_of_another_config_is_refused(tmp_path: Path) -> None:
    cfg = _config(tmp_path, {**TINY, "variant": "rgbd"}, epochs=1)
    train(cfg, tmp_path / "run")
    other = _config(tmp_path, {**TINY, "variant": "rgbd", "hg_channels": 24}, epochs=2)
    with pytest.raises(CheckpointError, match=r"hg_channels 16 vs 24.*new output folder"):
        train(other, tmp_path / "run")
    with pytest.raises(CheckpointError, match=r"'rgbd' PIFu model.*needs a 'rgb' one"):
        load_checkpoint(tmp_path / "run" / LAST, variant="rgb")
    with pytest.raises(ReconstructError, match=r"already holds a training run"):
        Trainer(load_train_config(cfg), tmp_path / "run", resume=False)


def test_damaged_and_foreign_checkpoints_are_refused(tmp_path: Path) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable PIFu checkpoint"):
        load_checkpoint(bad)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(CheckpointError, match="not a rigcap PIFu checkpoint"):
        load_checkpoint(foreign)
    with pytest.raises(CheckpointError, match="does not exist: train one"):
        load_checkpoint(tmp_path / "missing.pt")


def test_config_errors_name_the_field(tmp_path: Path) -> None:
    cfg = _config(tmp_path, {**TINY, "hg_chanels": 16})
    with pytest.raises(ReconstructError, match=r"net\.hg_chanels"):
        load_train_config(cfg)
    cfg = _config(tmp_path, {**TINY, "image_size": 128})
    with pytest.raises(ReconstructError, match="hold 64 px views, the network takes 128"):
        Trainer(load_train_config(cfg), tmp_path / "x")
    missing = tmp_path / "m.yaml"
    missing.write_text(yaml.safe_dump({"kind": "pifu-training", "name": "m", "train_data": ["nowhere"]}))
    with pytest.raises(ReconstructError, match="does not exist: build it with `rig pifu data`"):
        Trainer(load_train_config(missing), tmp_path / "y")


def test_warm_start_begins_from_the_given_weights(tmp_path: Path) -> None:
    base_cfg = _config(tmp_path, {**TINY, "variant": "rgb"}, epochs=40)
    train(base_cfg, tmp_path / "base")
    base = load_checkpoint(tmp_path / "base" / BEST)
    raw = yaml.safe_load(base_cfg.read_text())
    raw.update(name="fine-tune", init="base/best.pt")  # relative to the config file, like the data folders
    raw["optim"]["epochs"] = 1
    ft_cfg = tmp_path / "ft.yaml"
    ft_cfg.write_text(yaml.safe_dump(raw))
    trainer = Trainer(load_train_config(ft_cfg), tmp_path / "ft")
    assert trainer.step == 0 and trainer.history == []  # a new run: fresh schedule and history ...
    for k, v in base.state_dict.items():  # ... from the base model's weights
        torch.testing.assert_close(trainer.model.state_dict()[k], v, rtol=0, atol=0, msg=k)
    # it validates exactly as the base model did at its best epoch, far better than a fresh network
    assert trainer.validate()["val_loss"] == pytest.approx(base.metrics["val_loss"], rel=1e-5)
    fresh = Trainer(load_train_config(base_cfg), tmp_path / "fresh")
    assert fresh.validate()["val_occ"] > 2 * base.metrics["val_occ"], (fresh.validate(), base.metrics)
    # a base of another network is refused, naming the difference
    raw["net"] = {**TINY, "variant": "rgb", "hg_channels": 24}
    ft_cfg.write_text(yaml.safe_dump(raw))
    with pytest.raises(
        CheckpointError, match=r"init .*best\.pt holds another network \(hg_channels 16 vs 24 in this config"
    ):
        Trainer(load_train_config(ft_cfg), tmp_path / "ft2")
