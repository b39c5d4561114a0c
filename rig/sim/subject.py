"""Simulated capture subjects: dressed anny people in motion, and bring-your-own meshes or scan sequences.

A subject is a world object with ``meshes_at(t_s)`` (the body, and a skirt when it wears one) and
``mesh_at(t_s)`` (all of them merged into one mesh), every frame marked ``is_subject`` so it counts as
ground-truth geometry. Posed meshes are memoised per instant: the world renders 4 to 8 cameras at the same
``t_s``, and only the first pays for posing.

Configs embed in a rig YAML as a list of ``SubjectConfig`` entries, told apart by ``kind``::

    subjects:
      - {kind: anny, name: alice, motion: turn_around, garments: {bottom: {kind: skirt}}}
      - {kind: mesh, name: scan, path: scans/scan_*.ply, fps: 30, up_axis: y, units: mm}
"""

from __future__ import annotations

import logging
import re
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, Protocol, TypeVar, runtime_checkable

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, field_validator

from rig.sim.body import (
    AnnyBody,
    Phenotype,
    PosedBody,
    SubjectError,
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
    SkirtShell,
    SurfaceNormals,
    TrousersConfig,
    body_layers,
    dress,
)
from rig.sim.motion import ARMS_OFF_SKIRT, get_motion, motion_names
from rig.sim.scene import F32, I32, AlbedoFn, MeshFrame, constant_albedo, interpolate_attribute, vertex_albedo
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
    srgb_to_linear,
)

log = logging.getLogger(__name__)
F64 = npt.NDArray[np.float64]
T = TypeVar("T")

MESH_SUFFIXES = (".ply", ".obj", ".glb", ".gltf", ".stl", ".off")


class MeshLoadError(SubjectError):
    """A bring-your-own mesh file is missing or cannot be read."""

    def __init__(self, path: str | Path, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"cannot load subject mesh {self.path}: {reason}")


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
    loop: bool = Field(True, description="repeat the clip; otherwise hold its last pose")
    time_offset_s: float = Field(0.0, description="clip time at world time 0, seconds")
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


class MeshSubjectConfig(_Frozen):
    """A subject from mesh files: one static mesh, or a numbered sequence played at ``fps``."""

    kind: Literal["mesh"] = Field("mesh", description="bring-your-own mesh (OBJ, PLY, glTF/GLB, STL, OFF)")
    name: str = Field("scan", min_length=1, description="name of the subject's mesh in the world")
    path: str = Field(
        description="a mesh file, a folder of them, or a glob like 'scans/scan_*.ply' (frames in numeric order); "
        "relative paths are taken from the config file's folder"
    )
    fps: float = Field(30.0, gt=0.0, le=1000.0, description="frame rate of a sequence")
    loop: bool = Field(True, description="repeat a sequence; otherwise hold its last frame")
    time_offset_s: float = Field(0.0, description="sequence time at world time 0, seconds")
    units: Literal["m", "cm", "mm"] = Field("m", description="length unit of the file's coordinates")
    up_axis: Literal["z", "y"] = Field(
        "z", description="the file's up axis: z (ours), or y (glTF, most scanners; +z front becomes -y)"
    )
    place_on_floor: bool = Field(True, description="move the first frame's lowest point to z = 0")
    centre: bool = Field(True, description="move the first frame's bounding-box centre to position_m")
    position_m: tuple[float, float] = Field((0.0, 0.0), description="where it stands, world x y metres")
    heading_deg: float = Field(
        0.0, description="turn about the vertical, degrees counter-clockwise from above"
    )
    colour: RGB = Field((0.5, 0.5, 0.5), description="linear RGB used when the file has no colours")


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


class _InstantCache:
    """A small thread-safe memo of values per instant; concurrent requests for one instant compute once."""

    def __init__(self, size: int = 8) -> None:
        self._size = size
        self._items: OrderedDict[float, Any] = OrderedDict()
        self._lock = threading.Lock()
        self._compute_lock = threading.Lock()

    def get(self, key: float, compute: Callable[[], T]) -> T:
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]  # type: ignore[no-any-return]
        with self._compute_lock:
            with self._lock:
                if key in self._items:
                    return self._items[key]  # type: ignore[no-any-return]
            value = compute()
            with self._lock:
                self._items[key] = value
                while len(self._items) > self._size:
                    self._items.popitem(last=False)
            return value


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
    """A dressed anny person playing a motion clip at a place on the stage (deterministic for its seed)."""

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
        self._cache = _InstantCache()
        log.debug("built anny subject %s (seed %d, stature %.2f m)", self.name, seed, self.body.stature_m)

    @staticmethod
    def _phenotype(config: AnnySubjectConfig, rng: np.random.Generator) -> Phenotype:
        phenotype = config.phenotype or random_phenotype(rng)
        stature = config.stature_m
        if stature is None and config.phenotype is None:
            stature = random_stature_m(phenotype.gender, rng)
        return phenotype if stature is None else with_stature(phenotype, stature)

    def _compute(self, t_s: float) -> tuple[PosedBody, list[MeshFrame]]:
        pose = self.clip.pose_at(t_s + self.config.time_offset_s, self._adjust)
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

    def posed_body_at(self, t_s: float) -> PosedBody:
        """The posed skeleton and bare body at ``t_s`` (ground truth for joints)."""
        return self._cache.get(float(t_s), lambda: self._compute(t_s))[0]

    def meshes_at(self, t_s: float) -> list[MeshFrame]:
        """The dressed body, then the skirt if it wears one; world frame."""
        return list(self._cache.get(float(t_s), lambda: self._compute(t_s))[1])

    def mesh_at(self, t_s: float) -> MeshFrame:
        """All of :meth:`meshes_at` merged into one mesh named after the subject."""
        return merge_frames(self.name, self.meshes_at(t_s))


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


# ------------------------------------------------------------------------------------------ mesh subject


def _natural_key(path: Path) -> list[object]:
    return [int(tok) if tok.isdigit() else tok for tok in re.split(r"(\d+)", path.name)]


def resolve_mesh_files(pattern: str, base_dir: Path | None = None) -> list[Path]:
    """The mesh files a path, folder or glob names, in numeric order."""
    path = Path(pattern).expanduser()
    if not path.is_absolute() and base_dir is not None:
        path = base_dir / path
    if any(ch in path.name for ch in "*?["):
        files = [p for p in path.parent.glob(path.name) if p.is_file()]
    elif path.is_dir():
        files = [p for p in path.iterdir() if p.suffix.lower() in MESH_SUFFIXES]
    elif path.is_file():
        files = [path]
    else:
        raise MeshLoadError(
            path, "no such file or folder; check the subject's path (relative to the config file)"
        )
    if not files:
        raise MeshLoadError(path, f"no mesh files match (looked for {', '.join(MESH_SUFFIXES)})")
    return sorted(files, key=_natural_key)


def _up_to_z(up_axis: str) -> F64:
    """Rotation from the file's axes to ours: y-up files have x right, y up, +z toward the viewer."""
    if up_axis == "y":
        return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    return np.eye(3)


_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}


class MeshSubject:
    """A subject from mesh files: static, or a sequence of frames (one file per frame) at ``fps``."""

    def __init__(self, config: MeshSubjectConfig, base_dir: Path | None = None) -> None:
        self.config = config
        self.name = config.name
        self.files = resolve_mesh_files(config.path, base_dir)
        self._axes = _up_to_z(config.up_axis) * _UNITS[config.units]
        self._cache: _InstantCache = _InstantCache(size=8)
        first = self._load_vertices_triangles(self.files[0])[0] @ self._axes.T
        offset = np.zeros(3)
        if config.centre:
            lo, hi = first.min(axis=0), first.max(axis=0)
            offset[:2] = -(lo[:2] + hi[:2]) / 2.0
        if config.place_on_floor:
            offset[2] = -first[:, 2].min()
        c, s = np.cos(np.deg2rad(config.heading_deg)), np.sin(np.deg2rad(config.heading_deg))
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        self._R = R @ self._axes
        self._t = R @ offset + np.array([config.position_m[0], config.position_m[1], 0.0])
        log.debug("mesh subject %s: %d frame(s) from %s", self.name, len(self.files), self.files[0])

    @property
    def frame_count(self) -> int:
        return len(self.files)

    def frame_index(self, t_s: float) -> int:
        """Which file shows at ``t_s``."""
        n = len(self.files)
        i = int(np.floor((t_s + self.config.time_offset_s) * self.config.fps + 1e-9))
        return i % n if self.config.loop else min(max(i, 0), n - 1)

    def _load_vertices_triangles(self, path: Path) -> tuple[F64, I32, Any]:
        import trimesh

        try:
            mesh = trimesh.load(str(path), force="mesh", process=False)
        except Exception as e:  # trimesh raises many kinds for unreadable files
            raise MeshLoadError(path, f"{type(e).__name__}: {e}") from e
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise MeshLoadError(path, "the file holds no triangles (a point cloud?); give a mesh")
        return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int32), mesh

    def _load(self, index: int) -> MeshFrame:
        path = self.files[index]
        vertices, triangles, mesh = self._load_vertices_triangles(path)
        world = (vertices @ self._R.T + self._t).astype(np.float32)
        return MeshFrame(self.name, world, triangles, self._albedo(mesh, triangles), is_subject=True)

    def _albedo(self, mesh: Any, triangles: I32) -> AlbedoFn:
        visual = getattr(mesh, "visual", None)
        kind = getattr(visual, "kind", None)
        if kind == "texture":
            uv = getattr(visual, "uv", None)
            material = getattr(visual, "material", None)
            image = getattr(material, "image", None) or getattr(material, "baseColorTexture", None)
            if uv is not None and image is not None and len(uv) == len(mesh.vertices):
                return texture_albedo(
                    triangles, np.asarray(uv, dtype=np.float32), np.asarray(image.convert("RGB"))
                )
        if kind == "vertex" and visual is not None:
            rgb = srgb_to_linear(np.asarray(visual.vertex_colors)[:, :3] / 255.0)
            return vertex_albedo(triangles, rgb)
        if kind == "face" and visual is not None:
            face_rgb = srgb_to_linear(np.asarray(visual.face_colors)[:, :3] / 255.0)
            return lambda tri, uv: face_rgb[tri]
        return constant_albedo(self.config.colour)

    def mesh_at(self, t_s: float) -> MeshFrame:
        index = self.frame_index(t_s)
        return self._cache.get(float(index), lambda: self._load(index))

    def meshes_at(self, t_s: float) -> list[MeshFrame]:
        return [self.mesh_at(t_s)]


def texture_albedo(triangles: I32, uv: F32, image_srgb8: npt.NDArray[np.uint8]) -> AlbedoFn:
    """Albedo from a texture image (H, W, 3) sRGB uint8 sampled bilinearly at each hit's interpolated UV."""
    linear = srgb_to_linear(image_srgb8.astype(np.float32) / 255.0)
    h, w = linear.shape[:2]

    def albedo(tri: I32, bary: F32) -> F32:
        st = interpolate_attribute(triangles, uv, tri, bary)
        x = (st[:, 0] - np.floor(st[:, 0])) * w - 0.5
        y = (1.0 - (st[:, 1] - np.floor(st[:, 1]))) * h - 0.5  # v runs up the image
        x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
        fx, fy = (x - x0)[:, None], (y - y0)[:, None]
        x0, x1 = np.clip(x0, 0, w - 1), np.clip(x0 + 1, 0, w - 1)
        y0, y1 = np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)
        top = linear[y0, x0] * (1 - fx) + linear[y0, x1] * fx
        bottom = linear[y1, x0] * (1 - fx) + linear[y1, x1] * fx
        return np.asarray(top * (1 - fy) + bottom * fy, dtype=np.float32)

    return albedo
