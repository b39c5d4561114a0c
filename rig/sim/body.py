"""A simulated person's body: the anny parametric model at one phenotype, posed and placed in the world.

Conventions (checked against the model, see ``tests/rig/sim/test_subjects.py``):

- anny's native frame is metres, z up, the body centred near the origin (pelvis near z = 0, feet near
  z = -0.87 for a 1.63 m body), facing -y: the nose and toes have the most negative y. The subject's left is
  +x: bones named ``*.L`` lie at +x.
- Pose parameterization ``local-ref``: each bone's delta rotation turns the bone about its head in axes that
  are world-aligned when its parents are at their reference pose (the pose with every delta the identity, an
  A-pose with elbows a little bent). So ``upperarm01.L`` about +y lowers the left arm to the side, about -x
  raises it forward; ``upperleg01.L`` about -x flexes the hip (thigh forward); ``lowerleg01.L`` about +x bends
  the knee; ``spine05`` about +x bends the trunk forward; +z turns to the subject's left. A right-side bone
  mirrors its left twin through x = 0: the axis ``(ax, ay, az)`` becomes ``(ax, -ay, -az)``, same angle.
- Our body frame is the reference pose shifted so the lowest vertex is at z = 0 and the point between the
  ankles at x = y = 0. A posed body is lifted so its lowest vertex touches the floor and slid so its planted
  foot stays where it was, then turned by its heading (radians, counter-clockwise seen from above, so
  positive turns to the subject's left; facing ``(sin h, -cos h, 0)``) and moved to its position.

The model is built once per process (a lazy, thread-safe cache); building it takes about 2 s with a warm anny
cache (``ANNY_CACHE_DIR``) and about a minute without.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import threading
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from rig.errors import SimulationError

log = logging.getLogger(__name__)

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
I32 = npt.NDArray[np.int32]
I64 = npt.NDArray[np.int64]

PHENOTYPE_LABELS = ("gender", "age", "muscle", "weight", "height", "proportions")
#: Standing heights drawn for random subjects: mean for gender 0 (male) and 1 (female), and spread (metres).
_STATURE_MEAN_M = (1.77, 1.64)
_STATURE_SD_M = 0.07
_STATURE_RANGE_M = (1.50, 2.00)


class SubjectError(SimulationError):
    """A simulated subject cannot be built or posed as configured."""


class BodyModelError(SubjectError):
    """The anny body model could not be loaded."""


class Phenotype(BaseModel):
    """anny's body-shape parameters, each in [0, 1] (0.5 is the model's average)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    gender: float = Field(0.5, ge=0.0, le=1.0, description="0 male, 1 female, in between blends the two")
    age: float = Field(
        0.7, ge=0.0, le=1.0, description="0 baby, 0.33 child, 0.5 teenager, 0.67 young adult, 1 old"
    )
    muscle: float = Field(0.5, ge=0.0, le=1.0, description="muscle tone, 0 minimal to 1 maximal")
    weight: float = Field(0.5, ge=0.0, le=1.0, description="body weight, 0 thin to 1 heavy")
    height: float = Field(
        0.3,
        ge=0.0,
        le=1.0,
        description="height parameter (about 1.1 m per unit: 0.3 is about 1.72 m for an adult man); "
        "a subject's stature_m overrides it",
    )
    proportions: float = Field(0.5, ge=0.0, le=1.0, description="body proportions, 0 idealised to 1 uncommon")

    def as_kwargs(self) -> dict[str, float]:
        """The ``phenotype_kwargs`` anny's forward takes."""
        return {label: float(getattr(self, label)) for label in PHENOTYPE_LABELS}


def random_phenotype(rng: np.random.Generator) -> Phenotype:
    """A plausible adult, drawn from ``rng``; its height parameter still needs :func:`with_stature`."""
    return Phenotype(
        gender=float(rng.uniform(0.0, 1.0)),
        age=float(rng.uniform(0.6, 0.95)),
        muscle=float(rng.uniform(0.25, 0.75)),
        weight=float(rng.uniform(0.2, 0.8)),
        height=0.5,
        proportions=float(rng.uniform(0.0, 0.6)),
    )


def random_stature_m(gender: float, rng: np.random.Generator) -> float:
    """A standing height in metres for a person of ``gender`` (0 male .. 1 female)."""
    mean = (1.0 - gender) * _STATURE_MEAN_M[0] + gender * _STATURE_MEAN_M[1]
    return float(np.clip(rng.normal(mean, _STATURE_SD_M), *_STATURE_RANGE_M))


# --------------------------------------------------------------------------------------------- the model


@dataclass(frozen=True, slots=True)
class AnnyModel:
    """The loaded anny model and its fixed topology, shared by every body in the process."""

    module: Any  # anny.Anny (untyped torch module)
    bone_labels: tuple[str, ...]
    bone_parents: I64  # (J,) parent index, -1 for the root
    triangles: I32  # (M, 3)
    skin_bone_indices: I64  # (V, 9) bones influencing each vertex
    skin_bone_weights: F64  # (V, 9) their weights (rows sum to 1)

    def bone_index(self, label: str) -> int:
        try:
            return self.bone_labels.index(label)
        except ValueError as e:
            raise SubjectError(f"anny has no bone {label!r}; bones include 'root', 'spine01', 'head'") from e


_MODEL: AnnyModel | None = None
_MODEL_LOCK = threading.Lock()
#: Forward calls share the model's buffers; one at a time.
_FORWARD_LOCK = threading.Lock()


def anny_model(progress: Callable[[str], None] | None = None) -> AnnyModel:
    """The process-wide anny model, loaded on first use (thread-safe).

    ``progress`` hears what a first call does: "building the body model" (anny builds its cache: a minute or
    more), "loading the body model" (seconds), "waiting for another process to build the body model".
    """
    global _MODEL
    if _MODEL is not None:
        return _MODEL
    with _MODEL_LOCK:
        if _MODEL is None:
            _MODEL = _load_model(progress or (lambda _phase: None))
    return _MODEL


@contextlib.contextmanager
def _cache_lock(cache_dir: Path, exclusive: bool, progress: Callable[[str], None]) -> Iterator[None]:
    """Serialises building anny's cache across processes (camera workers start together): anny writes its
    cache file in place, so a process starting meanwhile would read half a file, and N processes building it
    at once take N times the CPU and memory. Readers of a built cache share the lock."""
    try:
        cache_dir.mkdir(parents=True, exist_ok=True)
        fh = (cache_dir / ".rigcap-build.lock").open("a+b")
    except OSError as e:
        log.warning("cannot lock the anny cache %s (%s): loading without the lock", cache_dir, e)
        yield
        return
    with fh:
        mode = fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH
        try:
            fcntl.flock(fh, mode | fcntl.LOCK_NB)
        except BlockingIOError:
            progress("waiting for another process to build the body model")
            fcntl.flock(fh, mode)
        yield  # the lock goes with the file


def _load_model(progress: Callable[[str], None]) -> AnnyModel:
    progress("loading the body model")  # importing torch and anny alone takes seconds
    try:
        import anny
        import torch
        from anny.paths import get_anny_cache_path
    except ImportError as e:
        raise BodyModelError(f"the anny body model is not installed: pip install anny ({e})") from e
    cache_dir = Path(get_anny_cache_path())
    built = any(cache_dir.glob("v*/*.safetensors"))
    log.info("loading the anny body model (cache %s, %s)", cache_dir, "built" if built else "to be built")
    try:
        with _cache_lock(cache_dir, exclusive=not built, progress=progress):
            built = any(cache_dir.glob("v*/*.safetensors"))  # again: another process may have built it
            progress("loading the body model" if built else "building the body model")
            # Dense LBS in torch: no warp kernels to compile, and it bulges less than dual quaternions at the shoulder.
            module = anny.Anny(skinning_method="lbs")
    except Exception as e:  # anny raises many kinds while building or downloading its data
        raise BodyModelError(
            f"could not build the anny model: {e}; check that {cache_dir} (ANNY_CACHE_DIR) is writable, or "
            "delete it to build the model again"
        ) from e
    module.eval()
    with torch.no_grad():
        triangles = module.get_triangular_faces().cpu().numpy().astype(np.int32)
        indices = module.vertex_bone_indices.cpu().numpy().astype(np.int64)
        weights = module.vertex_bone_weights.cpu().numpy().astype(np.float64)
    return AnnyModel(
        module=module,
        bone_labels=tuple(module.bone_labels),
        bone_parents=np.asarray(module.bone_parents, dtype=np.int64),
        triangles=triangles,
        skin_bone_indices=indices,
        skin_bone_weights=weights,
    )


def _forward(model: AnnyModel, delta_rotations: F64 | None, phenotype: Phenotype) -> tuple[F64, F64]:
    """Posed vertices (V, 3) and bone poses (J, 4, 4) in anny's frame for per-bone delta rotations (J, 3, 3)."""
    import torch

    pose = None
    if delta_rotations is not None:
        deltas = np.broadcast_to(np.eye(4), (len(model.bone_labels), 4, 4)).copy()
        deltas[:, :3, :3] = delta_rotations
        pose = torch.from_numpy(deltas[None])
    with _FORWARD_LOCK, torch.no_grad():
        out = model.module(pose_parameters=pose, phenotype_kwargs=phenotype.as_kwargs())
        vertices = out["vertices"][0].cpu().numpy().astype(np.float64)
        bone_poses = out["bone_poses"][0].cpu().numpy().astype(np.float64)
    return vertices, bone_poses


def with_stature(phenotype: Phenotype, stature_m: float) -> Phenotype:
    """The phenotype with its height parameter set so the body stands ``stature_m`` tall (reference pose).

    Stature is close to linear in anny's height parameter, so two evaluations give it; the result is clamped
    to the parameter's range (about 1.2 m to 2.4 m for an adult, depending on gender and age).
    """
    model = anny_model()
    lo, hi = (
        float(np.ptp(_forward(model, None, phenotype.model_copy(update={"height": h}))[0][:, 2]))
        for h in (0.0, 1.0)
    )
    height = float(np.clip((stature_m - lo) / (hi - lo), 0.0, 1.0))
    return phenotype.model_copy(update={"height": height})


# ---------------------------------------------------------------------------------------------- posing


@dataclass(frozen=True, slots=True)
class BodyPose:
    """A pose of anny's skeleton: per-bone delta rotations (``local-ref``) plus a motion of the whole body.

    Bones not named keep their reference orientation. ``heading_rad`` turns the body about the vertical through
    its feet (added to the subject's own heading); ``offset_m`` moves it, in the body frame (x to the subject's
    left at heading 0, y backward, z up) before the heading is applied.
    """

    rotations: Mapping[str, F64]  # bone label -> (3, 3) delta rotation
    heading_rad: float = 0.0
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class PosedBody:
    """A body at one instant, in world coordinates."""

    vertices_m: F64  # (V, 3) world
    bone_transforms: F64  # (J, 4, 4) maps body-frame reference-pose points of each bone to the world
    bone_heads_m: F64  # (J, 3) world
    facing: F64  # (3,) unit, horizontal direction the pelvis faces


def rotation_z(angle_rad: float) -> F64:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class AnnyBody:
    """One person's body: anny at a fixed phenotype, its reference ("rest") geometry and skinning.

    ``rest_vertices_m`` is the reference pose in the body frame (feet on z = 0, between the ankles at the
    origin, facing -y); solid textures and garment regions are defined on it.
    """

    def __init__(self, phenotype: Phenotype) -> None:
        self.phenotype = phenotype
        self.model = anny_model()
        ref_vertices, ref_bone_poses = _forward(self.model, None, phenotype)
        self._foot_ids = np.array([self.model.bone_index("foot.L"), self.model.bone_index("foot.R")])
        ankles_xy = ref_bone_poses[self._foot_ids, :2, 3].mean(axis=0)
        self._shift_anny_to_body = np.array([-ankles_xy[0], -ankles_xy[1], -ref_vertices[:, 2].min()])
        self.rest_vertices_m: F64 = ref_vertices + self._shift_anny_to_body
        self.rest_bone_heads_m: F64 = ref_bone_poses[:, :3, 3] + self._shift_anny_to_body
        self._ref_pose_inv = _invert_rigid(ref_bone_poses)  # (J, 4, 4) anny reference pose, inverted
        self._rest_feet_xy = self.rest_bone_heads_m[self._foot_ids, :2]
        self.stature_m = float(self.rest_vertices_m[:, 2].max())

    @property
    def triangles(self) -> I32:
        return self.model.triangles

    @property
    def bone_labels(self) -> tuple[str, ...]:
        return self.model.bone_labels

    def skin_weights_dense(self) -> F64:
        """(V, J) skinning weights."""
        n_vertices, n_bones = self.rest_vertices_m.shape[0], len(self.model.bone_labels)
        dense = np.zeros((n_vertices, n_bones))
        rows = np.broadcast_to(np.arange(n_vertices)[:, None], self.model.skin_bone_indices.shape)
        np.add.at(dense, (rows, self.model.skin_bone_indices), self.model.skin_bone_weights)
        return dense

    def pose(
        self,
        body_pose: BodyPose,
        position_xy_m: tuple[float, float] = (0.0, 0.0),
        heading_rad: float = 0.0,
    ) -> PosedBody:
        """The body in ``body_pose``, feet on the floor, turned by ``heading_rad`` and moved to the position."""
        n_bones = len(self.model.bone_labels)
        deltas = np.broadcast_to(np.eye(3), (n_bones, 3, 3)).copy()
        for label, rotation in body_pose.rotations.items():
            deltas[self.model.bone_index(label)] = rotation
        vertices, bone_poses = _forward(self.model, deltas, self.phenotype)

        # Body frame: floor contact and the planted foot kept where it stands in the reference pose.
        vertices += self._shift_anny_to_body
        heads = bone_poses[:, :3, 3] + self._shift_anny_to_body
        feet = heads[self._foot_ids]
        planted = np.exp(-(feet[:, 2] - feet[:, 2].min()) / 0.02)
        planted /= planted.sum()
        slide_xy = planted @ (self._rest_feet_xy - feet[:, :2])
        shift = np.array([slide_xy[0], slide_xy[1], -vertices[:, 2].min()]) + np.asarray(body_pose.offset_m)

        R = rotation_z(heading_rad + body_pose.heading_rad)
        t = np.array([position_xy_m[0], position_xy_m[1], 0.0])
        world_vertices = (vertices + shift) @ R.T + t
        world_heads = (heads + shift) @ R.T + t

        # Bone transforms from body-frame reference points: world <- shift <- W_c W0_c^-1 <- (body -> anny).
        T_world_body = np.eye(4)
        T_world_body[:3, :3] = R
        T_world_body[:3, 3] = shift @ R.T + t
        T_anny_body = np.eye(4)
        T_anny_body[:3, 3] = -self._shift_anny_to_body
        T_body_anny = np.eye(4)
        T_body_anny[:3, 3] = self._shift_anny_to_body
        transforms = T_world_body @ T_body_anny @ bone_poses @ self._ref_pose_inv @ T_anny_body

        left = (
            world_heads[self.model.bone_index("upperleg01.L")]
            - world_heads[self.model.bone_index("upperleg01.R")]
        )
        facing = np.cross(left, [0.0, 0.0, 1.0])
        facing[2] = 0.0
        facing /= max(float(np.linalg.norm(facing)), 1e-9)
        return PosedBody(world_vertices, transforms, world_heads, facing)


def _invert_rigid(T: F64) -> F64:
    """Inverts rigid transforms (..., 4, 4)."""
    out = np.broadcast_to(np.eye(4), T.shape).copy()
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    return out
