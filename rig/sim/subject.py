"""Simulated capture subjects: dressed anny people in motion, and bring-your-own meshes or scan sequences.

A subject is a world object with ``meshes_at(t_s)`` (the body, and a skirt when it wears one) and
``mesh_at(t_s)`` (all of them merged into one mesh), every frame marked ``is_subject`` so it counts as
ground-truth geometry. Posed meshes are memoised per instant: the world renders 4 to 8 cameras at the same
``t_s``, and only the first pays for posing.

Configs embed in a rig YAML as a list of ``SubjectConfig`` entries, told apart by ``kind``::

    subjects:
      - {kind: anny, name: alice, motion: turn_around, garments: {bottom: {kind: skirt}}}
      - {kind: mesh, name: scan, path: scans/scan_*.ply, fps: 30, up_axis: y, units: mm}

The anny subject lives here; the bring-your-own mesh subject in ``rig.sim.mesh_subject`` (re-exported).
"""

from __future__ import annotations

import hashlib
import logging
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Literal, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, field_validator

from rig.sim.body import (
    AnnyBody,
    BodyPose,
    Phenotype,
    PosedBody,
    random_phenotype,
    random_stature_m,
    with_stature,
)
from rig.sim.garments import (
    LAYER_NAMES,
    BodyLayers,
    BodyRegions,
    GarmentsConfig,
    ShirtConfig,
    SkirtConfig,
    SurfaceNormals,
    TrousersConfig,
    body_layers,
    dress,
)
from rig.sim.mesh_subject import (
    MESH_SUFFIXES,
    InstantCache,
    MeshLoadError,
    MeshSubject,
    MeshSubjectConfig,
    resolve_mesh_files,
    texture_albedo,
)
from rig.sim.motion import (
    ARMS_OFF_SKIRT,
    ClipFit,
    JointAngles,
    MotionClip,
    get_motion,
    joint_rotations,
    motion_names,
)
from rig.sim.scene import F32, I32, AlbedoFn, MeshFrame, interpolate_attribute
from rig.sim.selfcontact import LimbParts, fit_arm_limit, fit_clip
from rig.sim.skirt import SkirtShell
from rig.sim.textures import (
    HAIR_COLOURS,
    IRIS_COLOURS,
    RGB,
    SHOE_COLOURS,
    Eyes,
    Solid,
    SolidTexture,
    TextureConfig,
    build_texture,
    hair_texture,
    pick_colour,
    random_fabric,
    random_skin_tone,
    skin_texture,
)

__all__ = [
    "MESH_SUFFIXES",
    "SUBJECT_CONFIG",
    "AnnySubject",
    "AnnySubjectConfig",
    "LayeredAlbedo",
    "MeshLoadError",
    "MeshSubject",
    "MeshSubjectConfig",
    "Subject",
    "SubjectConfig",
    "build_subject",
    "merge_frames",
    "resolve_mesh_files",
    "solid_albedo",
    "texture_albedo",
]

log = logging.getLogger(__name__)
F64 = npt.NDArray[np.float64]


@runtime_checkable
class Subject(Protocol):
    """A subject of the capture: what it looks like at time ``t_s``, as one or several meshes."""

    name: str

    def mesh_at(self, t_s: float) -> MeshFrame: ...

    def meshes_at(self, t_s: float) -> list[MeshFrame]: ...


# --------------------------------------------------------------------------------------------- configs


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class AnnySubjectConfig(_Frozen):
    """A simulated person: an anny body with a phenotype, clothes, and a motion clip."""

    kind: Literal["anny"] = Field("anny", description="a parametric anny body")
    name: str = Field("subject", min_length=1, description="name of the subject's meshes in the world")
    phenotype: Phenotype | None = Field(
        None, description="body shape; null draws a plausible adult from the seed"
    )
    stature_m: float | None = Field(
        None,
        ge=1.0,
        le=2.3,
        description="standing height in metres (overrides phenotype.height); null: "
        "drawn from the seed for a random phenotype, the phenotype's own for a given one",
    )
    skin_tone: RGB | None = Field(None, description="linear RGB skin colour; null draws one from the seed")
    motion: str = Field("stand", description="motion clip: " + ", ".join(motion_names()))
    motion_duration_s: float | None = Field(
        None, gt=0.0, description="play the clip over this long; null: its own"
    )
    motion_speed: float = Field(
        1.0,
        gt=0.0,
        le=10.0,
        description="play the clip this many times faster (3: a fast-motion case); multiplies world time "
        "before the clip's phase, on top of motion_duration_s",
    )
    loop: bool = Field(True, description="repeat the clip; otherwise hold its last pose")
    time_offset_s: float = Field(
        0.0, description="clip time at world time 0, seconds (clip time = offset + speed x world time)"
    )
    garments: GarmentsConfig = Field(GarmentsConfig(), description="what the subject wears")
    position_m: tuple[float, float] = Field(
        (0.0, 0.0), description="floor point between the feet, world x y metres"
    )
    heading_deg: float = Field(
        0.0, description="turn from facing -y, degrees counter-clockwise seen from above"
    )
    seed: int | None = Field(
        None, ge=0, description="this subject's seed; null derives it from the world's seed"
    )

    @field_validator("motion")
    @classmethod
    def _known_motion(cls, value: str) -> str:
        if value not in motion_names():
            raise ValueError(f"unknown motion {value!r}: choose one of {', '.join(motion_names())}")
        return value


SubjectConfig = Annotated[AnnySubjectConfig | MeshSubjectConfig, Field(discriminator="kind")]
SUBJECT_CONFIG: TypeAdapter[AnnySubjectConfig | MeshSubjectConfig] = TypeAdapter(SubjectConfig)


def build_subject(
    config: AnnySubjectConfig | MeshSubjectConfig, seed: int = 0, base_dir: Path | None = None
) -> AnnySubject | MeshSubject:
    """The subject a config describes; ``seed`` (the world's) is used unless the config names its own."""
    if isinstance(config, AnnySubjectConfig):
        return AnnySubject(config, seed if config.seed is None else config.seed)
    return MeshSubject(config, base_dir)


# -------------------------------------------------------------------------------------------- helpers


def merge_frames(name: str, frames: Sequence[MeshFrame]) -> MeshFrame:
    """Several meshes as one (vertices and triangles concatenated, albedo dispatched by triangle range)."""
    if len(frames) == 1:
        f = frames[0]
        return MeshFrame(name, f.vertices_m, f.triangles, f.albedo, f.antialias, f.is_subject)
    offsets = np.cumsum([0] + [f.vertices_m.shape[0] for f in frames])
    tri_starts = np.cumsum([0] + [f.triangles.shape[0] for f in frames])
    vertices = np.concatenate([f.vertices_m for f in frames]).astype(np.float32)
    triangles = np.concatenate([f.triangles + o for f, o in zip(frames, offsets[:-1], strict=True)]).astype(
        np.int32
    )
    albedos = [f.albedo for f in frames]

    def albedo(tri: I32, uv: F32) -> F32:
        out = np.empty((tri.shape[0], 3), dtype=np.float32)
        which = np.searchsorted(tri_starts, tri, side="right") - 1
        for i, fn in enumerate(albedos):
            sel = which == i
            if sel.any():
                out[sel] = fn((tri[sel] - tri_starts[i]).astype(np.int32), uv[sel])
        return out

    return MeshFrame(
        name, vertices, triangles, albedo, any(f.antialias for f in frames), all(f.is_subject for f in frames)
    )


def solid_albedo(triangles: I32, rest_points_m: F32, texture: SolidTexture) -> AlbedoFn:
    """Albedo from a solid texture evaluated at each hit's rest-pose position."""

    def albedo(tri: I32, uv: F32) -> F32:
        return texture(interpolate_attribute(triangles, rest_points_m, tri, uv))

    return albedo


class LayeredAlbedo:
    """A dressed body's colour: at each hit, the topmost layer covering it (see ``LAYER_NAMES``), else skin."""

    def __init__(
        self,
        triangles: I32,
        rest_points_m: F32,
        layer_weights: F32,
        layer_textures: Sequence[SolidTexture | None],
        skin: SolidTexture,
    ) -> None:
        self._triangles = triangles
        self._rest = rest_points_m
        self._weights = layer_weights
        self._textures = list(layer_textures)
        self._skin = skin

    def __call__(self, tri: I32, uv: F32) -> F32:
        points = interpolate_attribute(self._triangles, self._rest, tri, uv)
        weights = interpolate_attribute(self._triangles, self._weights, tri, uv)
        layer = np.full(tri.shape[0], -1, dtype=np.int64)
        for i in reversed(range(len(self._textures))):  # the first layer wins: assign it last
            if self._textures[i] is not None:
                layer[weights[:, i] > 0.5] = i
        out = np.empty((tri.shape[0], 3), dtype=np.float32)
        for i, texture in [(-1, self._skin), *enumerate(self._textures)]:
            sel = layer == i
            if texture is not None and sel.any():
                out[sel] = texture(points[sel])
        return out


# ------------------------------------------------------------------------------------------ anny subject


class AnnySubject:
    """A dressed anny person playing a motion clip at a place on the stage (deterministic for its seed).

    The clip is fitted to the body when the subject is built (``fit``, see ``rig.sim.selfcontact``): its arms
    hang clear of its trunk, and a clip that touches puts the hands on this body's hips.
    """

    def __init__(self, config: AnnySubjectConfig, seed: int) -> None:
        self.config = config
        self.name = config.name
        self.seed = seed
        streams = [np.random.default_rng([seed, k]) for k in range(4)]
        shape_rng, look_rng = streams[0], streams[1]
        self.phenotype = self._phenotype(config, shape_rng)
        self.body = AnnyBody(self.phenotype)
        self.clip = get_motion(config.motion, config.motion_duration_s, config.loop)
        garments = config.garments
        self._regions = BodyRegions.of(self.body)
        self.layers: BodyLayers = body_layers(
            self.body, self._regions, garments, seed=int(streams[2].integers(2**31))
        )
        self._normals = SurfaceNormals(self.body.triangles, self.body.rest_vertices_m.shape[0])
        self._adjust = ARMS_OFF_SKIRT if isinstance(garments.bottom, SkirtConfig) else None
        self._heading = float(np.deg2rad(config.heading_deg))

        # Appearance, each drawn in a fixed order so adding a garment does not reshuffle the others.
        tex_seed = int(look_rng.integers(2**31))
        drawn_tone = random_skin_tone(look_rng)
        self.skin_tone = config.skin_tone or drawn_tone
        top_cfg = _fabric(garments.top, look_rng)
        bottom_cfg = _fabric(garments.bottom, look_rng)
        shoe_colour = pick_colour(SHOE_COLOURS, look_rng)
        hair_colour = pick_colour(HAIR_COLOURS, look_rng)
        iris = pick_colour(IRIS_COLOURS, look_rng)
        if garments.shoes is not None and garments.shoes.colour is not None:
            shoe_colour = garments.shoes.colour
        if garments.hair is not None and garments.hair.colour is not None:
            hair_colour = garments.hair.colour
        textures: dict[str, SolidTexture | None] = dict.fromkeys(LAYER_NAMES)
        textures["eyes"] = Eyes(self._regions.eye_centres_m, np.asarray(iris))
        if garments.top is not None and top_cfg is not None:
            textures["shirt"] = build_texture(top_cfg, tex_seed + 1)
        if isinstance(garments.bottom, TrousersConfig) and bottom_cfg is not None:
            textures["trousers"] = build_texture(bottom_cfg, tex_seed + 2)
        if garments.shoes is not None:
            textures["shoes"] = Solid(np.asarray(shoe_colour))
        if garments.hair is not None:
            textures["hair"] = hair_texture(hair_colour, tex_seed + 3)
        self.textures = textures
        rest32 = self.body.rest_vertices_m.astype(np.float32)
        self.body_albedo = LayeredAlbedo(
            self.body.triangles,
            rest32,
            self.layers.weights.astype(np.float32),
            [textures[n] for n in LAYER_NAMES],
            skin_texture(self.skin_tone, tex_seed),
        )

        self.skirt: SkirtShell | None = None
        self.skirt_albedo: AlbedoFn | None = None
        if isinstance(garments.bottom, SkirtConfig) and bottom_cfg is not None:
            rest = PosedBody(
                self.body.rest_vertices_m,
                _identity_transforms(len(self.body.bone_labels)),
                self.body.rest_bone_heads_m,
                np.array([0.0, -1.0, 0.0]),
            )
            dressed_rest, _ = dress(rest, self.layers, self._normals)
            self.skirt = SkirtShell(self.body, self._regions, dressed_rest, garments.bottom)
            self.skirt_albedo = solid_albedo(
                self.skirt.triangles,
                self.skirt.rest_vertices_m.astype(np.float32),
                build_texture(bottom_cfg, tex_seed + 4),
            )
        #: The clip fitted to this body (see ``rig.sim.selfcontact``): arms clear of it, hands on its hips.
        self.fit = _fitted(self, self.clip)
        self._cache = InstantCache()
        log.debug("built anny subject %s (seed %d, stature %.2f m)", self.name, seed, self.body.stature_m)

    @staticmethod
    def _phenotype(config: AnnySubjectConfig, rng: np.random.Generator) -> Phenotype:
        phenotype = config.phenotype or random_phenotype(rng)
        stature = config.stature_m
        if stature is None and config.phenotype is None:
            stature = random_stature_m(phenotype.gender, rng)
        return phenotype if stature is None else with_stature(phenotype, stature)

    def _compute(self, t_s: float) -> tuple[PosedBody, list[MeshFrame]]:
        clip_t_s = self.config.time_offset_s + self.config.motion_speed * t_s
        pose = self.clip.pose_at(clip_t_s, self._adjust, self.fit)
        posed = self.body.pose(pose, self.config.position_m, self._heading)
        dressed, lift = dress(posed, self.layers, self._normals)
        tri = self.body.triangles
        frames = [
            MeshFrame(f"{self.name}/body", dressed.astype(np.float32), tri, self.body_albedo, is_subject=True)
        ]
        if self.skirt is not None and self.skirt_albedo is not None:
            shell = self.skirt.at(posed, dressed, lift, tri)
            frames.append(
                MeshFrame(
                    f"{self.name}/skirt",
                    shell.astype(np.float32),
                    self.skirt.triangles,
                    self.skirt_albedo,
                    is_subject=True,
                )
            )
        return posed, frames

    def dressed_at(self, angles: JointAngles) -> tuple[F64, list[tuple[F64, I32]]]:
        """The dressed body in joint angles (body frame, as written: no clip fit) and the outer surface of the
        skirt over it (vertices, triangles), if it wears one."""
        posed = self.body.pose(BodyPose(joint_rotations(angles)))
        dressed, lift = dress(posed, self.layers, self._normals)
        if self.skirt is None:
            return dressed, []
        shell = self.skirt.at(posed, dressed, lift, self.body.triangles)
        outer = self.skirt.triangles[
            (self.skirt.triangles < self.skirt.rings * self.skirt.segments).all(axis=1)
        ]
        return dressed, [(shell, outer)]

    def posed_body_at(self, t_s: float) -> PosedBody:
        """The posed skeleton and bare body at ``t_s`` (ground truth for joints)."""
        return self._cache.get(float(t_s), lambda: self._compute(t_s))[0]

    def meshes_at(self, t_s: float) -> list[MeshFrame]:
        """The dressed body, then the skirt if it wears one; world frame."""
        return list(self._cache.get(float(t_s), lambda: self._compute(t_s))[1])

    def mesh_at(self, t_s: float) -> MeshFrame:
        """All of :meth:`meshes_at` merged into one mesh named after the subject."""
        return merge_frames(self.name, self.meshes_at(t_s))


#: Fits by body: subjects rebuilt with the same body (camera workers, a test retiming a clip, every clip of a
#: benchmark) skip the posed evaluations a fit takes. Keys: the body (phenotype, garment offsets, bottom),
#: then the clip for a clip's contact.
_ARM_LIMITS: dict[tuple[str, str, str], float] = {}
_FITS: dict[tuple[str, str, str, str], ClipFit] = {}
_FITS_LOCK = threading.Lock()


def _fitted(subject: AnnySubject, clip: MotionClip) -> ClipFit:
    """The subject's fit of ``clip`` (see ``rig.sim.selfcontact.fit_clip``), memoised per body and motion."""
    bottom = subject.config.garments.bottom
    body = (
        subject.phenotype.model_dump_json(),
        hashlib.sha1(subject.layers.offsets_m.tobytes()).hexdigest(),
        bottom.model_dump_json() if bottom else "",
    )
    with _FITS_LOCK:
        limit = _ARM_LIMITS.get(body)
        fit = _FITS.get((*body, clip.name))
    if fit is not None:
        return fit
    parts = LimbParts.of(subject.body, subject._regions)
    if limit is None:
        limit = fit_arm_limit(parts, subject.dressed_at)
    fit = fit_clip(parts, clip, subject.dressed_at, subject._adjust, limit)
    with _FITS_LOCK:
        _ARM_LIMITS[body] = limit
        _FITS[(*body, clip.name)] = fit
    return fit


def _fabric(
    garment: ShirtConfig | TrousersConfig | SkirtConfig | None, rng: np.random.Generator
) -> TextureConfig | None:
    """The garment's fabric config, drawn from ``rng`` when not given (always drawn, to keep streams stable)."""
    drawn = random_fabric(rng)
    if garment is None:
        return None
    return garment.texture if garment.texture is not None else drawn


def _identity_transforms(n: int) -> F64:
    return np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
