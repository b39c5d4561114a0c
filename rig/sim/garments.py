"""Procedural clothing for anny bodies: close-fitting layers on the body mesh, and the garment configs.

Close-fitting layers (shirt, trousers, shoes, hair) move the body's own vertices outward along the posed
normals by a few millimetres with low-frequency wrinkle noise; each layer's coverage is a smooth weight per
vertex built from the skinning weights (which bones move the vertex) and the rest pose (how far along the arm
or leg, how high), so a garment's edge fades over a centimetre or two. The topology is untouched: the dressed
body stays exactly as watertight as anny's mesh.

The skirt is a separate closed shell, built in ``rig.sim.skirt`` from the ``SkirtConfig`` defined here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
import numpy.typing as npt
import scipy.sparse
from pydantic import BaseModel, ConfigDict, Field

from rig.sim.body import AnnyBody, PosedBody
from rig.sim.scene import I32
from rig.sim.textures import TextureConfig, WaveNoise

F64 = npt.NDArray[np.float64]


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ShirtConfig(_Frozen):
    """A fitted top covering the torso and the upper arms."""

    kind: Literal["shirt"] = Field("shirt", description="a shirt or T-shirt")
    sleeve_length: float = Field(
        0.35,
        ge=0.0,
        le=1.05,
        description="fraction of the arm covered, shoulder to wrist: 0 sleeveless, 1 long",
    )
    hem_above_hips_m: float = Field(
        0.02, ge=-0.2, le=0.3, description="height of the hem above the hip joints, metres (negative: below)"
    )
    thickness_mm: float = Field(3.0, ge=0.5, le=20.0, description="how far the cloth stands off the skin")
    wrinkle_mm: float = Field(2.0, ge=0.0, le=15.0, description="amplitude of the wrinkle relief")
    texture: TextureConfig | None = Field(None, description="fabric; null draws one from the seed")


class TrousersConfig(_Frozen):
    """Trousers (or shorts) covering the hips and the legs."""

    kind: Literal["trousers"] = Field("trousers", description="trousers or shorts")
    leg_length: float = Field(
        1.0,
        ge=0.0,
        le=1.05,
        description="fraction of the leg covered, hip to ankle: 0.3 shorts, 1 full length",
    )
    waist_above_hips_m: float = Field(
        0.1, ge=0.0, le=0.3, description="waistband height above the hip joints, metres"
    )
    thickness_mm: float = Field(3.5, ge=0.5, le=20.0, description="how far the cloth stands off the skin")
    wrinkle_mm: float = Field(2.5, ge=0.0, le=15.0, description="amplitude of the wrinkle relief")
    texture: TextureConfig | None = Field(None, description="fabric; null draws one from the seed")


class SkirtConfig(_Frozen):
    """A loose skirt: a separate closed shell hanging from the waist."""

    kind: Literal["skirt"] = Field("skirt", description="a skirt (separate mesh that leaves the body)")
    length_m: float = Field(0.45, ge=0.15, le=1.0, description="waistband to hem, measured down the body")
    flare_deg: float = Field(14.0, ge=0.0, le=45.0, description="angle between the skirt and the vertical")
    waist_above_hips_m: float = Field(
        0.1, ge=0.0, le=0.3, description="waistband height above the hip joints, metres"
    )
    thickness_mm: float = Field(
        4.0, ge=1.0, le=20.0, description="distance between the outer and inner surfaces"
    )
    clearance_mm: float = Field(
        3.0, ge=0.5, le=30.0, description="least gap kept between the shell and the body"
    )
    rings: int = Field(24, ge=4, le=200, description="vertex rings from waist to hem")
    segments: int = Field(96, ge=12, le=512, description="vertices around each ring")
    texture: TextureConfig | None = Field(None, description="fabric; null draws one from the seed")


class ShoesConfig(_Frozen):
    """Shoes: the feet up to just above the ankle."""

    height_above_ankle_m: float = Field(
        0.02, ge=-0.05, le=0.3, description="top of the shoe above the ankle joint"
    )
    thickness_mm: float = Field(5.0, ge=0.5, le=20.0, description="how far the shoe stands off the skin")
    colour: tuple[float, float, float] | None = Field(
        None, description="linear RGB; null draws one from the seed"
    )


class HairConfig(_Frozen):
    """Short hair on the scalp."""

    thickness_mm: float = Field(7.0, ge=0.0, le=30.0, description="volume of the hair above the scalp")
    colour: tuple[float, float, float] | None = Field(
        None, description="linear RGB; null draws one from the seed"
    )


BottomConfig = Annotated[TrousersConfig | SkirtConfig, Field(discriminator="kind")]


class GarmentsConfig(_Frozen):
    """What a simulated subject wears; every part can be switched off with null."""

    top: ShirtConfig | None = Field(ShirtConfig(), description="the top (shirt), or null for bare skin")
    bottom: BottomConfig | None = Field(TrousersConfig(), description="trousers or a skirt, or null")
    shoes: ShoesConfig | None = Field(ShoesConfig(), description="shoes, or null for bare feet")
    hair: HairConfig | None = Field(HairConfig(), description="short hair, or null for a bald head")


# ----------------------------------------------------------------------------------------- body regions


def smoothstep(edge0: float | F64, edge1: float | F64, x: F64) -> F64:
    """Vectorised C1 step: 0 below edge0, 1 above edge1."""
    u = np.clip((x - edge0) / (np.asarray(edge1) - edge0), 0.0, 1.0)
    out: F64 = u * u * (3.0 - 2.0 * u)
    return out


def _group(body: AnnyBody, weights: F64, prefixes: tuple[str, ...], side: str = "") -> F64:
    """Summed skinning weight (V,) of the bones whose labels start with any prefix (and end with ``side``)."""
    cols = [i for i, b in enumerate(body.bone_labels) if b.startswith(prefixes) and b.endswith(side)]
    return np.asarray(weights[:, cols].sum(axis=1), dtype=np.float64)


def _limb_coordinate(points: F64, joints: F64, w_upper: F64, w_lower: F64) -> F64:
    """How far along a two-segment limb each point lies: 0 at its root joint, 1 at its end (by length)."""
    a, e, w = joints
    lengths = np.array([np.linalg.norm(e - a), np.linalg.norm(w - e)])
    f_upper = lengths[0] / lengths.sum()
    s_upper = np.clip((points - a) @ (e - a) / lengths[0] ** 2, -0.5, 1.0)
    s_lower = np.clip((points - e) @ (w - e) / lengths[1] ** 2, 0.0, 1.6)
    total = np.maximum(w_upper + w_lower, 1e-9)
    s = (w_upper * s_upper * f_upper + w_lower * (f_upper + s_lower * (1.0 - f_upper))) / total
    return np.asarray(s, dtype=np.float64)


@dataclass(frozen=True, slots=True)
class BodyRegions:
    """Smooth per-vertex descriptors of an anny body's rest pose, from which garment layers are cut."""

    torso: F64  # (V,) skinning weight of the trunk (spine, pelvis, clavicles, root)
    head: F64  # neck and head
    scalp: F64  # the head bone alone
    eyes: F64
    arm: F64  # (2, V) left, right: shoulder to fingertips
    leg: F64  # (2, V) thigh and shank
    foot: F64  # (2, V) foot and toes
    arm_coordinate: F64  # (2, V) 0 at the shoulder joint .. 1 at the wrist
    leg_coordinate: F64  # (2, V) 0 at the hip joint .. 1 at the ankle
    hips_z_m: float  # rest height of the hip joints
    ankle_z_m: float
    eye_centre_m: F64  # (3,) between the eyes
    eye_centres_m: F64  # (2, 3) each eyeball's centre

    @classmethod
    def of(cls, body: AnnyBody) -> BodyRegions:
        W = body.skin_weights_dense()
        p = body.rest_vertices_m
        heads = body.rest_bone_heads_m
        idx = body.model.bone_index
        arm, leg, foot, arm_s, leg_s = [], [], [], [], []
        for side in (".L", ".R"):
            upper = _group(body, W, ("shoulder01", "upperarm"), side)
            lower = _group(body, W, ("lowerarm", "wrist", "finger", "metacarpal"), side)
            arm.append(upper + lower)
            joints = heads[[idx("upperarm01" + side), idx("lowerarm01" + side), idx("wrist" + side)]]
            arm_s.append(_limb_coordinate(p, joints, upper, lower))
            thigh = _group(body, W, ("upperleg",), side)
            shank = _group(body, W, ("lowerleg",), side)
            leg.append(thigh + shank)
            joints = heads[[idx("upperleg01" + side), idx("lowerleg01" + side), idx("foot" + side)]]
            leg_s.append(_limb_coordinate(p, joints, thigh, shank))
            foot.append(_group(body, W, ("foot", "toe"), side))
        eyes = heads[[idx("eye.L"), idx("eye.R")]]
        return cls(
            torso=_group(body, W, ("root", "spine", "pelvis", "clavicle")),
            head=_group(body, W, ("neck", "head", "eye")),
            scalp=W[:, idx("head")],
            eyes=_group(body, W, ("eye",)),
            arm=np.stack(arm),
            leg=np.stack(leg),
            foot=np.stack(foot),
            arm_coordinate=np.stack(arm_s),
            leg_coordinate=np.stack(leg_s),
            hips_z_m=float(heads[[idx("upperleg01.L"), idx("upperleg01.R")], 2].mean()),
            ankle_z_m=float(heads[[idx("foot.L"), idx("foot.R")], 2].mean()),
            eye_centre_m=eyes.mean(axis=0),
            eye_centres_m=eyes,
        )


#: Body layers in colour precedence: where several cover a point, the first listed is seen.
LAYER_NAMES = ("eyes", "shoes", "shirt", "trousers", "hair")


@dataclass(frozen=True, slots=True)
class BodyLayers:
    """Coverage of each close-fitting layer per vertex, and how far the dressed surface stands off the skin."""

    weights: F64  # (V, len(LAYER_NAMES)) coverage in [0, 1]; a layer shows where its weight > 0.5
    offsets_m: F64  # (V,) outward displacement along the posed normal


def body_layers(body: AnnyBody, regions: BodyRegions, garments: GarmentsConfig, seed: int) -> BodyLayers:
    """Cuts the configured close-fitting garments out of the body regions (deterministic for a seed)."""
    p = body.rest_vertices_m
    z = p[:, 2]
    rng = np.random.default_rng(seed)
    n = p.shape[0]
    weights = np.zeros((n, len(LAYER_NAMES)))
    offsets = np.zeros(n)
    edge = 0.012  # half-width of a garment's edge, metres (or limb fraction x 0.03)

    weights[:, LAYER_NAMES.index("eyes")] = regions.eyes
    trousers_w = np.zeros(n)
    bottom = garments.bottom
    if isinstance(bottom, TrousersConfig):
        waist = regions.hips_z_m + bottom.waist_above_hips_m
        cut = bottom.leg_length
        legs = (regions.leg * (1.0 - smoothstep(cut - 0.03, cut + 0.03, regions.leg_coordinate))).sum(axis=0)
        trousers_w = np.clip(
            regions.torso * (1.0 - smoothstep(waist - edge, waist + edge, z)) + legs, 0.0, 1.0
        )
        noise = WaveNoise.create(rng, 0.09, octaves=2, anisotropy=2.0)(p)
        offsets = np.maximum(offsets, trousers_w * (bottom.thickness_mm + bottom.wrinkle_mm * noise) * 1e-3)
        weights[:, LAYER_NAMES.index("trousers")] = trousers_w
    top = garments.top
    if top is not None:
        hem = regions.hips_z_m + top.hem_above_hips_m
        cut = top.sleeve_length
        sleeves = (regions.arm * (1.0 - smoothstep(cut - 0.03, cut + 0.03, regions.arm_coordinate))).sum(
            axis=0
        )
        shirt_w = np.clip(regions.torso * smoothstep(hem - edge, hem + edge, z) + sleeves, 0.0, 1.0)
        noise = WaveNoise.create(rng, 0.08, octaves=2, anisotropy=2.0)(p)
        over_trousers = trousers_w * (bottom.thickness_mm if isinstance(bottom, TrousersConfig) else 0.0)
        shirt_mm = top.thickness_mm + top.wrinkle_mm * noise + over_trousers
        offsets = np.maximum(offsets, shirt_w * shirt_mm * 1e-3)
        weights[:, LAYER_NAMES.index("shirt")] = shirt_w
    if garments.shoes is not None:
        top_z = regions.ankle_z_m + garments.shoes.height_above_ankle_m
        feet = regions.foot.sum(axis=0) + regions.leg.sum(axis=0)
        shoes_w = np.clip(feet * (1.0 - smoothstep(top_z - 0.008, top_z + 0.008, z)), 0.0, 1.0)
        offsets = np.maximum(offsets, shoes_w * garments.shoes.thickness_mm * 1e-3)
        weights[:, LAYER_NAMES.index("shoes")] = shoes_w
    if garments.hair is not None:
        e = regions.eye_centre_m
        y = p[:, 1]
        crown = smoothstep(e[2] + 0.03, e[2] + 0.05, z)
        back = smoothstep(e[1] + 0.07, e[1] + 0.1, y) * smoothstep(e[2] - 0.08, e[2] - 0.06, z)
        sides = smoothstep(e[1] + 0.03, e[1] + 0.05, y) * smoothstep(e[2] - 0.01, e[2] + 0.01, z)
        hair_w = regions.scalp * np.maximum(crown, np.maximum(back, sides))
        noise = WaveNoise.create(rng, 0.05, octaves=2)(p)
        offsets = np.maximum(offsets, hair_w * garments.hair.thickness_mm * (1.0 + 0.25 * noise) * 1e-3)
        weights[:, LAYER_NAMES.index("hair")] = hair_w
    return BodyLayers(weights, np.maximum(offsets, 0.0))


class SurfaceNormals:
    """Area-weighted vertex normals of a fixed triangulation (one sparse product per frame)."""

    def __init__(self, triangles: I32, n_vertices: int) -> None:
        self.triangles = triangles
        m = triangles.shape[0]
        rows = triangles.reshape(-1)
        cols = np.repeat(np.arange(m), 3)
        self._incidence = scipy.sparse.csr_matrix((np.ones(3 * m), (rows, cols)), shape=(n_vertices, m))

    def __call__(self, vertices: F64) -> F64:
        v0, v1, v2 = (vertices[self.triangles[:, i]] for i in range(3))
        face = np.cross(v1 - v0, v2 - v0)
        normals = np.asarray(self._incidence @ face)
        return np.asarray(
            normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12), dtype=np.float64
        )


def dress(posed: PosedBody, layers: BodyLayers, normals: SurfaceNormals) -> tuple[F64, float]:
    """The dressed surface (V, 3), the posed body moved out along its normals by the layers' offsets, and how
    far it was then lifted (metres) so the shoe soles stand on the floor rather than in it."""
    v = posed.vertices_m + normals(posed.vertices_m) * layers.offsets_m[:, None]
    lift = -float(v[:, 2].min())
    v[:, 2] += lift
    return v, lift
