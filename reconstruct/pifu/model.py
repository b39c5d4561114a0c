"""The multi-view pixel-aligned implicit function (PIFu) and its RGB-D variant, in torch.

Per view: a stacked-hourglass image encoder turns the crop (RGB + mask, and for ``rgbd`` a depth channel) into a
feature map; a 3D point is projected into every view through the project's camera model (the views' pinhole
``K`` and ``T_cam_world``, see :mod:`reconstruct.pifu.views`) and its feature is sampled bilinearly there. The
per-view point feature is [image feature, depth along the ray relative to the view's reference depth, inside the
image, inside the mask] and, for ``rgbd``, Function4D's truncated projective SDF
``psi = clamp(D(pi(p)) - z(p), -tau, tau) / tau`` with its validity. A per-view MLP runs up to the fusion layer;
its activations are mean-pooled over the views and the rest of the MLP runs once, giving occupancy logits
(inside = 1, decision level 0.5). A colour head (Tex-PIFu) has its own small encoder and takes the frozen
(detached) shape features of the fusion layer plus the colour sampled at the projection; trained with L1.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor, nn

from reconstruct.pifu.views import FrameViews

Variant = Literal["rgb", "rgbd"]


class PifuNetConfig(BaseModel):
    """The network's architecture (stored in every checkpoint; a checkpoint only loads into the same one)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    variant: Variant = Field(
        "rgbd", description="rgb: colour images only; rgbd: depth channel + TPSDF feature"
    )
    image_size: int = Field(256, ge=64, le=1024, description="square view crop, pixels (multiple of 16)")
    stem_channels: int = Field(32, ge=8, le=256, description="channels of the stem convolutions")
    hg_stacks: int = Field(1, ge=1, le=4, description="stacked hourglass modules")
    hg_depth: int = Field(3, ge=1, le=5, description="down-samplings inside each hourglass")
    hg_channels: int = Field(64, ge=16, le=256, description="channels inside the hourglass")
    feature_channels: int = Field(64, ge=8, le=256, description="channels of the image feature map")
    view_mlp: tuple[int, ...] = Field((128, 128), description="per-view MLP widths up to the fusion layer")
    fused_mlp: tuple[int, ...] = Field((128, 64), description="MLP widths after mean-pooling over views")
    tpsdf_trunc_m: float = Field(0.03, gt=0.001, le=0.5, description="TPSDF truncation tau, metres")
    z_scale_m: float = Field(0.5, gt=0.01, description="depth-along-ray feature: (z - z_ref) / z_scale")
    depth_scale_m: float = Field(0.5, gt=0.01, description="depth input channel: (D - z_ref) / depth_scale")
    colour: bool = Field(True, description="train and run the colour head")
    colour_channels: int = Field(32, ge=8, le=128, description="channels of the colour encoder")
    colour_mlp: tuple[int, ...] = Field((128, 64), description="colour head widths (per view, then fused)")


@dataclass(frozen=True, slots=True)
class ViewBatch:
    """B frames of V views as tensors (see :class:`FrameViews`)."""

    rgb: Tensor  # (B, V, 3, S, S)
    mask: Tensor  # (B, V, 1, S, S)
    depth_m: Tensor  # (B, V, 1, S, S)
    K: Tensor  # (B, V, 3, 3)
    T_cam_world: Tensor  # (B, V, 4, 4)
    z_ref_m: Tensor  # (B, V)

    @classmethod
    def from_views(cls, frames: list[FrameViews], device: torch.device | str = "cpu") -> ViewBatch:
        n = {f.n_views for f in frames}
        if len(n) != 1:
            raise ValueError(f"frames of one batch need the same number of views, got {sorted(n)}")

        def st(name: str) -> Tensor:
            return torch.from_numpy(np.stack([getattr(f, name) for f in frames])).to(device)

        return cls(st("rgb"), st("mask"), st("depth_m"), st("K"), st("T_cam_world"), st("z_ref_m"))

    @property
    def shape(self) -> tuple[int, int, int]:
        b, v, _, s, _ = self.rgb.shape
        return b, v, s


class _Residual(nn.Module):
    """Pre-activation bottleneck residual block (PIFu's ConvBlock, with group norm)."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        mid = max(cout // 2, 8)
        self.body = nn.Sequential(
            nn.GroupNorm(_groups(cin), cin),
            nn.ReLU(inplace=True),
            nn.Conv2d(cin, mid, 1, bias=False),
            nn.GroupNorm(_groups(mid), mid),
            nn.ReLU(inplace=True),
            nn.Conv2d(mid, mid, 3, padding=1, bias=False),
            nn.GroupNorm(_groups(mid), mid),
            nn.ReLU(inplace=True),
            nn.Conv2d(mid, cout, 1, bias=False),
        )
        self.skip = nn.Identity() if cin == cout else nn.Conv2d(cin, cout, 1, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        out: Tensor = self.body(x) + self.skip(x)
        return out


def _groups(c: int) -> int:
    for g in (8, 4, 2):
        if c % g == 0:
            return g
    return 1


class _Hourglass(nn.Module):
    def __init__(self, depth: int, c: int) -> None:
        super().__init__()
        self.up = _Residual(c, c)
        self.down = _Residual(c, c)
        self.inner: nn.Module = _Hourglass(depth - 1, c) if depth > 1 else _Residual(c, c)
        self.after = _Residual(c, c)

    def forward(self, x: Tensor) -> Tensor:
        up = self.up(x)
        low = self.down(F.avg_pool2d(x, 2))
        low = self.after(self.inner(low))
        out: Tensor = up + F.interpolate(low, scale_factor=2.0, mode="nearest")
        return out


class HourglassEncoder(nn.Module):
    """Stem (7x7 stride 2, residual, pool) to 1/4 resolution, then stacked hourglasses with intermediate
    outputs (each stack's feature map; the last one is used at inference, all of them supervised in training)."""

    def __init__(self, cin: int, cfg_stem: int, stacks: int, depth: int, c: int, cout: int) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(cin, cfg_stem, 7, stride=2, padding=3),
            _Residual(cfg_stem, cfg_stem),
            nn.AvgPool2d(2),
            _Residual(cfg_stem, c),
        )
        self.stacks = nn.ModuleList([_Hourglass(depth, c) for _ in range(stacks)])
        self.heads = nn.ModuleList(
            [
                nn.Sequential(_Residual(c, c), nn.GroupNorm(_groups(c), c), nn.ReLU(True))
                for _ in range(stacks)
            ]
        )
        self.outs = nn.ModuleList([nn.Conv2d(c, cout, 1) for _ in range(stacks)])
        self.merges = nn.ModuleList([nn.Conv2d(cout, c, 1) for _ in range(stacks - 1)])

    def forward(self, x: Tensor) -> list[Tensor]:
        x = self.stem(x)
        outs = []
        for i, hg in enumerate(self.stacks):
            h = self.heads[i](hg(x))
            o = self.outs[i](h)
            outs.append(o)
            if i < len(self.stacks) - 1:
                x = x + h + self.merges[i](o)
        return outs


def _mlp(widths: list[int], last_act: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(widths) - 1):
        layers.append(nn.Conv1d(widths[i], widths[i + 1], 1))
        if i < len(widths) - 2 or last_act:
            layers.append(nn.LeakyReLU(0.1, inplace=True))
    return nn.Sequential(*layers)


@dataclass(frozen=True, slots=True)
class Encoded:
    """A view batch with its feature maps (computed once per frame, queried many times)."""

    views: ViewBatch
    shape_maps: list[Tensor]  # per stack (B*V, C, S/4, S/4)
    colour_map: Tensor | None  # (B*V, Cc, S/4, S/4)


class MultiViewPifu(nn.Module):
    """See the module docstring. ``query`` returns occupancy logits; ``occupancy`` probabilities."""

    def __init__(self, cfg: PifuNetConfig) -> None:
        super().__init__()
        if cfg.image_size % 16:
            raise ValueError(f"image_size {cfg.image_size} must be a multiple of 16")
        self.cfg = cfg
        cin = 5 if cfg.variant == "rgbd" else 4  # rgb, mask (, depth)
        self.encoder = HourglassEncoder(
            cin, cfg.stem_channels, cfg.hg_stacks, cfg.hg_depth, cfg.hg_channels, cfg.feature_channels
        )
        self.n_point_features = 3 + (2 if cfg.variant == "rgbd" else 0)  # z, in image, in mask (, psi, valid)
        view_in = cfg.feature_channels + self.n_point_features
        self.view_mlp = _mlp([view_in, *cfg.view_mlp], last_act=True)
        self.fused_mlp = _mlp([cfg.view_mlp[-1], *cfg.fused_mlp, 1], last_act=False)
        if cfg.colour:
            self.colour_encoder = nn.Sequential(
                nn.Conv2d(cin, cfg.colour_channels, 7, stride=2, padding=3),
                _Residual(cfg.colour_channels, cfg.colour_channels),
                nn.AvgPool2d(2),
                _Hourglass(2, cfg.colour_channels),
            )
            cv_in = cfg.colour_channels + cfg.view_mlp[-1] + 3 + self.n_point_features
            self.colour_view = _mlp([cv_in, cfg.colour_mlp[0]], last_act=True)
            self.colour_fused = _mlp([*cfg.colour_mlp, 3], last_act=False)

    # ---- inputs
    def _image_input(self, v: ViewBatch) -> Tensor:
        b, n, s = v.shape
        parts = [v.rgb * 2.0 - 1.0, v.mask]
        if self.cfg.variant == "rgbd":
            zr = v.z_ref_m.view(b, n, 1, 1, 1)
            parts.append(torch.where(v.mask > 0, (v.depth_m - zr) / self.cfg.depth_scale_m, 0.0))
        return torch.cat(parts, dim=2).view(b * n, -1, s, s)

    def encode(self, views: ViewBatch) -> Encoded:
        x = self._image_input(views)
        maps = self.encoder(x)
        cmap = self.colour_encoder(x) if self.cfg.colour else None
        return Encoded(views, maps, cmap)

    # ---- projection
    def project(self, views: ViewBatch, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """World points (B, N, 3) -> per view: grid coordinates in [-1, 1] (B*V, N, 2), camera z (B*V, N),
        per-point features (B*V, n_point_features, N) and (for the colour head) the sampling grid."""
        b, n_v, s = views.shape
        R = views.T_cam_world[..., :3, :3]  # (B, V, 3, 3)
        t = views.T_cam_world[..., :3, 3]  # (B, V, 3)
        pc = torch.einsum("bvij,bnj->bvni", R, points) + t[:, :, None, :]  # (B, V, N, 3)
        z = pc[..., 2]
        zs = z.clamp(min=1e-3)
        K = views.K
        u = K[..., 0, 0, None] * pc[..., 0] / zs + K[..., 0, 2, None]
        v = K[..., 1, 1, None] * pc[..., 1] / zs + K[..., 1, 2, None]
        grid = torch.stack(
            [(2.0 * u + 1.0) / s - 1.0, (2.0 * v + 1.0) / s - 1.0], dim=-1
        )  # align_corners=False
        grid = grid.view(b * n_v, -1, 1, 2)
        z = z.reshape(b * n_v, -1)
        return grid, z, pc

    def _point_features(self, views: ViewBatch, grid: Tensor, z: Tensor) -> Tensor:
        b, n_v, s = views.shape
        inside = ((grid.abs() <= 1.0).all(dim=-1).squeeze(-1) & (z > 1e-3)).float()  # (BV, N)
        mask = F.grid_sample(views.mask.view(b * n_v, 1, s, s), grid, mode="bilinear", align_corners=False)
        zr = views.z_ref_m.reshape(b * n_v, 1)
        feats = [((z - zr) / self.cfg.z_scale_m)[:, None], inside[:, None], mask[:, :, :, 0]]
        if self.cfg.variant == "rgbd":
            d = F.grid_sample(
                views.depth_m.view(b * n_v, 1, s, s), grid, mode="nearest", align_corners=False
            )[:, 0, :, 0]
            valid = (d > 0).float()
            tau = self.cfg.tpsdf_trunc_m
            psi = ((d - z) / tau).clamp(-1.0, 1.0) * valid
            feats += [psi[:, None], valid[:, None]]
        return torch.cat(feats, dim=1)  # (BV, k, N)

    # ---- queries
    def _shape_hidden(self, enc: Encoded, points: Tensor, stack: int = -1) -> tuple[Tensor, Tensor, Tensor]:
        views = enc.views
        grid, z, _ = self.project(views, points)
        pf = self._point_features(views, grid, z)
        img = F.grid_sample(enc.shape_maps[stack], grid, mode="bilinear", align_corners=False)[..., 0]
        h = self.view_mlp(torch.cat([img, pf], dim=1))  # (BV, C, N)
        return h, grid, pf

    def _fuse(self, h: Tensor, b: int, n_v: int) -> Tensor:
        c, n = h.shape[1], h.shape[2]
        return h.view(b, n_v, c, n).mean(dim=1)  # (B, C, N)

    def query(self, enc: Encoded, points: Tensor, stack: int = -1) -> Tensor:
        """Occupancy logits (B, N) of world points (B, N, 3)."""
        b, n_v, _ = enc.views.shape
        h, _, _ = self._shape_hidden(enc, points, stack)
        logits: Tensor = self.fused_mlp(self._fuse(h, b, n_v))[:, 0]
        return logits

    def query_all_stacks(self, enc: Encoded, points: Tensor) -> list[Tensor]:
        """Logits from every stack's feature map (intermediate supervision in training)."""
        return [self.query(enc, points, i) for i in range(len(enc.shape_maps))]

    def occupancy(self, enc: Encoded, points: Tensor) -> Tensor:
        return torch.sigmoid(self.query(enc, points))

    def query_colour(self, enc: Encoded, points: Tensor) -> Tensor:
        """RGB in [0, 1] (B, N, 3) at world points (B, N, 3) near the surface."""
        if not self.cfg.colour or enc.colour_map is None:
            raise ValueError("this model has no colour head (colour: false in its config)")
        views = enc.views
        b, n_v, s = views.shape
        h, grid, pf = self._shape_hidden(enc, points)
        cfeat = F.grid_sample(enc.colour_map, grid, mode="bilinear", align_corners=False)[..., 0]
        rgb = F.grid_sample(views.rgb.view(b * n_v, 3, s, s), grid, mode="bilinear", align_corners=False)[
            ..., 0
        ]
        hv = self.colour_view(torch.cat([cfeat, h.detach(), rgb, pf], dim=1))
        out: Tensor = torch.sigmoid(self.colour_fused(self._fuse(hv, b, n_v)))
        return out.transpose(1, 2)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
