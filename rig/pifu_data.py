"""PIFu training datasets rendered by the simulated world (``rig pifu data``).

A dataset config (``configs/reconstruct/pifu-data.yaml``, :class:`PifuDataConfig`) names a rig (its camera
layout; optionally a calibration file whose cameras replace the rig's, so a studio trains for its own layout),
how many train and held-out validation subjects to draw, how many frames of each, and what the subjects may
look like. Each subject is an anny person with a random phenotype and stature, a motion, garments and fabrics,
all drawn from the subject's own seed; it is rendered with :func:`rig.sim.simtake.write_sim_take` into
``<out>/takes/<split>-<k>`` with the trigger rate set so its frames spread over the motion, and turned into
examples (:func:`reconstruct.pifu.dataset.build_examples`) in ``<out>/train/`` or ``<out>/val/``.
``<out>/dataset.json`` records the config, every subject (seed, phenotype, motion, garments, examples) and the
counts. Building again with the same config keeps what is there (resumable) and adds what is missing (more
subjects, say); a different config is refused.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from rig.config import RigConfig, SimCameraConfig, load_rig_config
from rig.configio import load_model
from rig.errors import ConfigError
from rig.sim.body import Phenotype, random_phenotype, random_stature_m
from rig.sim.garments import GarmentsConfig, HairConfig, ShirtConfig, ShoesConfig, SkirtConfig, TrousersConfig
from rig.sim.motion import get_motion, motion_names
from rig.sim.preview import write_json_atomic
from rig.sim.subject import AnnySubjectConfig
from rig.sim.textures import TextureConfig, random_fabric

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parents[1]

Split = Literal["train", "val"]
Bottom = Literal["trousers", "shorts", "skirt", "none"]
Top = Literal["t-shirt", "long-sleeve", "sleeveless", "none"]
TextureKind = Literal["solid", "stripes", "checks", "plaid", "noise"]
DATASET_FILE = "dataset.json"
# progress callback: (stage, done, total); stage is "subjects" (one step per subject) or a take id (its frames)
Progress = Callable[[str, int, int], None]


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SplitConfig(_Frozen):
    """How many subjects a split has and how many frames of each."""

    subjects: int = Field(ge=0, le=10_000, description="number of subjects (each its own seed and take)")
    frames: int = Field(ge=1, le=1000, description="frames per subject, spread evenly over its motion")


class GarmentChoices(_Frozen):
    """Relative weights of what a subject wears (a weight of 0 never draws that choice)."""

    tops: dict[Top, float] = Field(
        {"t-shirt": 3.0, "long-sleeve": 2.0, "sleeveless": 1.0, "none": 0.0},
        description="top: t-shirt, long-sleeve, sleeveless or none (bare torso)",
    )
    bottoms: dict[Bottom, float] = Field(
        {"trousers": 3.0, "shorts": 1.0, "skirt": 2.0, "none": 0.0},
        description="bottom: trousers, shorts, skirt (a separate shell) or none",
    )
    shoes: float = Field(0.9, ge=0.0, le=1.0, description="probability of shoes")
    hair: float = Field(0.8, ge=0.0, le=1.0, description="probability of short hair")

    @field_validator("tops", "bottoms")
    @classmethod
    def _weights(cls, value: dict[str, float]) -> dict[str, float]:
        if any(w < 0 for w in value.values()) or not sum(value.values()) > 0:
            raise ValueError("weights must be >= 0 with at least one above 0")
        return value


class AppearanceConfig(_Frozen):
    """Texture variety of the fabrics."""

    texture_kinds: list[TextureKind] | None = Field(
        None, description="fabric patterns to draw from; null: the simulator's own mix (mostly plain)"
    )
    sleeve_jitter: float = Field(0.1, ge=0.0, le=0.5, description="random change of sleeve/leg lengths")


class PlacementConfig(_Frozen):
    """Where a subject stands and faces (uniform draws)."""

    position_jitter_m: float = Field(0.15, ge=0.0, le=1.0, description="floor offset from the centre, up to")
    heading_deg: tuple[float, float] = Field((0.0, 360.0), description="heading range, degrees")


class SamplesConfig(_Frozen):
    """Point samples stored per example."""

    points: int = Field(20_000, ge=100, le=1_000_000, description="occupancy samples per example")
    colour: int = Field(8_000, ge=10, le=1_000_000, description="colour samples per example")


class PifuDataConfig(_Frozen):
    """A simulated PIFu training dataset (see the module docstring)."""

    kind: Literal["pifu-data"] = Field("pifu-data", description="marks a PIFu dataset config")
    rig: Path = Field(
        Path("configs/rigs/sim-4cam.yaml"),
        description="rig config (camera layout), relative to this file, the current folder or the repository",
    )
    calibration: Path | None = Field(
        None, description="a calibration file (rig calibrate solve): its cameras replace the rig's (same ids)"
    )
    seed: int = Field(0, ge=0, description="dataset seed; every subject's seed derives from it")
    train: SplitConfig = Field(SplitConfig(subjects=12, frames=4), description="training subjects")
    val: SplitConfig = Field(SplitConfig(subjects=3, frames=2), description="held-out validation subjects")
    motions: list[str] = Field(
        ["stand", "turn_around", "walk_in_place", "wave", "squat", "arms_raised"],
        min_length=1,
        description="motion clips to draw from: " + ", ".join(motion_names()),
    )
    garments: GarmentChoices = Field(GarmentChoices(), description="garment choices")
    appearance: AppearanceConfig = Field(AppearanceConfig(), description="texture variety")
    placement: PlacementConfig = Field(PlacementConfig(), description="position and heading")
    size: int = Field(256, ge=32, le=1024, description="view crop size, pixels (multiple of 16)")
    samples: SamplesConfig = Field(SamplesConfig(), description="samples per example")
    background: bool = Field(
        False, description="render an empty-stage take and remove the background with it (as fusion can)"
    )

    @field_validator("motions")
    @classmethod
    def _motions(cls, value: list[str]) -> list[str]:
        bad = [m for m in value if m not in motion_names()]
        if bad:
            raise ValueError(f"unknown motion(s) {bad}: choose from {', '.join(motion_names())}")
        return value

    @model_validator(mode="after")
    def _size(self) -> PifuDataConfig:
        if self.size % 16:
            raise ValueError(f"size {self.size} must be a multiple of 16")
        return self


def load_data_config(path: Path) -> PifuDataConfig:
    """Reads a dataset config; a mistake raises one ConfigError naming the file and field."""
    return load_model(PifuDataConfig, path)


# ------------------------------------------------------------------------------------------- the plan


class SubjectPlan(BaseModel):
    """One drawn subject: everything needed to render it again."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    split: Split
    index: int
    take_id: str
    seed: int
    subject: AnnySubjectConfig
    frames: int
    rate_hz: float  # trigger rate that spreads the frames over the motion


def subject_seed(dataset_seed: int, split: Split, index: int) -> int:
    """A subject's seed; train and val draw from separate streams (and never coincide, see plan_subjects)."""
    stream = 0 if split == "train" else 1
    return int(np.random.default_rng([dataset_seed, stream, index]).integers(2**31 - 1))


def _pick(weights: dict[str, float], rng: np.random.Generator) -> str:
    names = sorted(weights)
    w = np.array([weights[n] for n in names], dtype=np.float64)
    return names[int(rng.choice(len(names), p=w / w.sum()))]


def _fabric(kinds: list[TextureKind] | None, rng: np.random.Generator) -> TextureConfig:
    """A fabric from the simulator's mix, redrawn until it is of an allowed kind."""
    for _ in range(200):
        fabric = random_fabric(rng)
        if kinds is None or fabric.kind in kinds:
            return fabric
    raise ConfigError(
        f"could not draw a fabric of kinds {kinds}"
    )  # pragma: no cover - kinds are all drawable


def draw_subject(cfg: PifuDataConfig, split: Split, index: int, seed: int) -> SubjectPlan:
    """The subject of one seed: phenotype, stature, motion, garments, fabrics, placement (deterministic)."""
    rng = np.random.default_rng([seed, 17])
    phenotype: Phenotype = random_phenotype(rng)
    stature = random_stature_m(phenotype.gender, rng)
    motion = cfg.motions[int(rng.integers(len(cfg.motions)))]
    g, a = cfg.garments, cfg.appearance
    jit = a.sleeve_jitter

    def length(base: float) -> float:
        return float(np.clip(base + rng.uniform(-jit, jit), 0.0, 1.05))

    top_kind = _pick({str(k): w for k, w in g.tops.items()}, rng)
    top_fabric = _fabric(a.texture_kinds, rng)
    top = None
    if top_kind != "none":
        sleeve = {"t-shirt": 0.35, "long-sleeve": 1.0, "sleeveless": 0.0}[top_kind]
        top = ShirtConfig(sleeve_length=length(sleeve) if sleeve > 0 else 0.0, texture=top_fabric)
    bottom_kind = _pick({str(k): w for k, w in g.bottoms.items()}, rng)
    bottom_fabric = _fabric(a.texture_kinds, rng)
    bottom: TrousersConfig | SkirtConfig | None = None
    if bottom_kind in ("trousers", "shorts"):
        leg = 1.0 if bottom_kind == "trousers" else 0.3
        bottom = TrousersConfig(leg_length=length(leg), texture=bottom_fabric)
    elif bottom_kind == "skirt":
        bottom = SkirtConfig(
            length_m=float(rng.uniform(0.35, 0.6)),
            flare_deg=float(rng.uniform(6.0, 22.0)),
            texture=bottom_fabric,
        )
    shoes = ShoesConfig() if rng.random() < g.shoes else None
    hair = HairConfig() if rng.random() < g.hair else None
    clip = get_motion(motion)
    r = float(cfg.placement.position_jitter_m * np.sqrt(rng.random()))
    ang = float(rng.uniform(0.0, 2.0 * np.pi))
    lo, hi = cfg.placement.heading_deg
    heading = float(rng.uniform(lo, hi))
    frames = cfg.train.frames if split == "train" else cfg.val.frames
    # frames spread evenly over one play of the clip, starting at a random phase
    rate_hz = frames / clip.duration_s
    offset = float(rng.uniform(0.0, clip.duration_s / frames))
    subject = AnnySubjectConfig(
        name="performer",
        phenotype=phenotype,
        stature_m=stature,
        motion=motion,
        time_offset_s=offset,
        garments=GarmentsConfig(top=top, bottom=bottom, shoes=shoes, hair=hair),
        position_m=(r * float(np.cos(ang)), r * float(np.sin(ang))),
        heading_deg=heading,
        seed=seed,
    )
    return SubjectPlan(
        split=split,
        index=index,
        take_id=f"{split}-{index:03d}",
        seed=seed,
        subject=subject,
        frames=frames,
        rate_hz=rate_hz,
    )


def plan_subjects(cfg: PifuDataConfig) -> list[SubjectPlan]:
    """Every subject of the dataset, train first; no validation subject shares a seed with a train one."""
    train_seeds = [subject_seed(cfg.seed, "train", k) for k in range(cfg.train.subjects)]
    used = set(train_seeds)
    val_seeds = []
    for k in range(cfg.val.subjects):
        s = subject_seed(cfg.seed, "val", k)
        while s in used:  # astronomically rare, but held-out must stay held out
            s = (s + 1) % (2**31 - 1)
        used.add(s)
        val_seeds.append(s)
    plans = [draw_subject(cfg, "train", k, s) for k, s in enumerate(train_seeds)]
    plans += [draw_subject(cfg, "val", k, s) for k, s in enumerate(val_seeds)]
    return plans


# ----------------------------------------------------------------------------------------- the rig


def resolve_path(path: Path, base_dir: Path | None) -> Path:
    """``path`` as given if absolute, else the first that exists of: beside the config, cwd, the repository."""
    if path.is_absolute():
        return path
    for root in ([base_dir] if base_dir is not None else []) + [Path.cwd(), REPO_ROOT]:
        cand = root / path
        if cand.exists():
            return cand
    return path


def _pose_from_T(T: Any) -> dict[str, Any]:
    """A sim camera pose (position, look-at, roll) reproducing the rotation of ``T_world_cam``."""
    from calibration.transforms import look_at_T_world_cam

    T = np.asarray(T, dtype=np.float64)
    c, z = T[:3, 3], T[:3, 2]
    target = c + z
    base = look_at_T_world_cam(c, target)[:3, :3]
    x = T[:3, 0]
    # roll about the optical axis turning the look-at camera's x axis into the calibrated one
    roll = float(np.degrees(np.arctan2(np.dot(np.cross(base[:, 0], x), z), np.dot(base[:, 0], x))))
    return {"position_m": c.tolist(), "look_at_m": target.tolist(), "roll_deg": roll}


def rig_with_calibration(rig: RigConfig, path: Path) -> RigConfig:
    """The rig with each simulated camera's pose and lens taken from a calibration file (pinhole-radtan)."""
    from calibration.calibfile import load_calibration
    from calibration.errors import CalibrationError

    try:
        calib = load_calibration(path)
    except CalibrationError as e:
        raise ConfigError(f"{path}: {e}") from e
    cams = []
    for cam in rig.cameras:
        entry = calib.cameras.get(cam.id)
        if entry is None:
            raise ConfigError(
                f"calibration {path} has no camera {cam.id!r} (it has {sorted(calib.cameras)}): "
                "calibrate every camera of the rig, or use a rig config with the calibrated cameras only"
            )
        if entry.model != "pinhole-radtan":
            raise ConfigError(
                f"calibration {path}: camera {cam.id} uses {entry.model}; the simulator takes pinhole-radtan"
            )
        if not isinstance(cam, SimCameraConfig):
            raise ConfigError(
                f"rig camera {cam.id} is kind {cam.kind!r}: datasets render simulated cameras; use a sim rig "
                "config (configs/rigs/sim-*.yaml) with the same camera ids and this calibration"
            )
        K = np.asarray(entry.K, dtype=np.float64)
        w, h = entry.width, entry.height
        hfov = float(np.degrees(2.0 * np.arctan(0.5 * w / K[0, 0])))
        d = [float(x) for x in entry.dist] + [0.0] * (5 - len(entry.dist))
        lens = cam.lens.model_copy(
            update={
                "hfov_deg": hfov,
                "distortion": tuple(d[:5]),
                "principal_offset_px": (float(K[0, 2] - (w - 1) / 2.0), float(K[1, 2] - (h - 1) / 2.0)),
            }
        )
        colour = cam.colour.model_copy(
            update={"resolution": cam.colour.resolution.model_copy(update={"width": w, "height": h})}
        )
        pose = cam.pose.model_validate(_pose_from_T(entry.T_world_cam))
        cams.append(cam.model_copy(update={"lens": lens, "colour": colour, "pose": pose}))
    return RigConfig.model_validate(
        {**rig.model_dump(mode="json"), "cameras": [c.model_dump(mode="json") for c in cams]}
    )


def dataset_rig(cfg: PifuDataConfig, base_dir: Path | None = None) -> RigConfig:
    """The rig the dataset renders with (its calibration applied), no subjects of its own."""
    rig = load_rig_config(resolve_path(cfg.rig, base_dir))
    if cfg.calibration is not None:
        rig = rig_with_calibration(rig, resolve_path(cfg.calibration, base_dir))
    return rig


def subject_rig(rig: RigConfig, plan: SubjectPlan) -> RigConfig:
    """The rig with only this subject on stage and the trigger rate that spreads its frames."""
    if rig.trigger_box is None:
        raise ConfigError(
            f"rig {rig.name} has no trigger box: datasets need hardware-synced triggers (add trigger_box: "
            "{port: sim})"
        )
    sim = rig.sim.model_copy(update={"subjects": [plan.subject], "boards": [], "seed": plan.seed})
    box = rig.trigger_box.model_copy(update={"rate_hz": plan.rate_hz})
    return rig.model_copy(update={"sim": sim, "trigger_box": box})


# ---------------------------------------------------------------------------------------- building


def _take_complete(path: Path) -> bool:
    from capture.errors import TakeFormatError
    from capture.manifest import read_manifest

    try:
        return read_manifest(path).status == "complete"
    except (TakeFormatError, OSError, ValueError):
        return False


def _render(rig: RigConfig, takes: Path, take_id: str, frames: int, progress: Progress | None) -> Path:
    from rig.sim.simtake import write_sim_take

    path = takes / take_id
    if _take_complete(path):
        return path
    if path.exists():
        log.info("re-rendering incomplete take %s", path)
        shutil.rmtree(path)
    cb = None if progress is None else (lambda done, total: progress(take_id, done, total))
    write_sim_take(
        rig, takes, take_id, "subject", frames, notes=f"PIFu dataset subject {take_id}", progress=cb
    )
    return path


def _check_same_config(out: Path, cfg: PifuDataConfig) -> None:
    path = out / DATASET_FILE
    if not path.is_file():
        return
    old = json.loads(path.read_text()).get("config", {})
    new = cfg.model_dump(mode="json")
    for d in (old, new):
        for split in ("train", "val"):
            d.get(split, {}).pop("subjects", None)
    if old != new:
        raise ConfigError(
            f"{out} holds a dataset built with another config (only subject counts may change): "
            "use a new --out folder or delete this one"
        )


def build_dataset(
    cfg: PifuDataConfig,
    out: Path,
    *,
    base_dir: Path | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Renders and samples every subject of ``cfg`` into ``out`` (resumable); returns dataset.json's content."""
    from reconstruct.pifu.dataset import build_examples

    out = Path(out)
    _check_same_config(out, cfg)
    rig = dataset_rig(cfg, base_dir)
    plans = plan_subjects(cfg)
    takes = out / "takes"
    takes.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    background = None
    if cfg.background:
        empty = rig.model_copy(update={"sim": rig.sim.model_copy(update={"subjects": [], "boards": []})})
        background = _render(empty, takes, "empty", 3, progress)
    records = []
    counts = {"train": 0, "val": 0}
    for n, plan in enumerate(plans):
        if progress is not None:
            progress("subjects", n, len(plans))
        take = _render(subject_rig(rig, plan), takes, plan.take_id, plan.frames, progress)
        paths = build_examples(
            take,
            out / plan.split,
            size=cfg.size,
            n_points=cfg.samples.points,
            n_colour=cfg.samples.colour,
            seed=cfg.seed,
            calib="gt",
            background=background,
        )
        counts[plan.split] += len(paths)
        records.append(
            {
                **plan.model_dump(mode="json", exclude={"subject"}),
                "phenotype": plan.subject.phenotype.model_dump(mode="json")
                if plan.subject.phenotype
                else None,
                "stature_m": plan.subject.stature_m,
                "motion": plan.subject.motion,
                "garments": plan.subject.garments.model_dump(mode="json"),
                "subject": plan.subject.model_dump(mode="json"),
                "take": f"takes/{plan.take_id}",
                "examples": [f"{plan.split}/{p.name}" for p in paths],
            }
        )
    if progress is not None:
        progress("subjects", len(plans), len(plans))
    data = {
        "kind": "pifu-dataset",
        "config": cfg.model_dump(mode="json"),
        "rig": rig.model_dump(mode="json"),
        "counts": {
            "train_subjects": cfg.train.subjects,
            "val_subjects": cfg.val.subjects,
            "train_examples": counts["train"],
            "val_examples": counts["val"],
        },
        "subjects": records,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    write_json_atomic(out / DATASET_FILE, data)
    return data
