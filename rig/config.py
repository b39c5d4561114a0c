"""The rig configuration: cameras, trigger box, storage, daemon, and (for simulated rigs) the simulated stage.

Pydantic models, frozen, unknown keys refused, every field described. YAML files live in ``configs/rigs/``;
load them with :func:`load_rig_config`, which turns any mistake into one clear :class:`ConfigError`.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from rig.configio import load_model
from rig.sim.board import CalibrationBoardConfig
from rig.sim.clock import ClockConfig, LinkConfig
from rig.sim.faults import FaultConfig
from rig.sim.subject import SubjectConfig

CAMERA_ID = r"^[a-z0-9][a-z0-9_-]{0,31}$"


class Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Resolution(Frozen):
    """An image size in pixels; YAML may also say ``1280x800``."""

    width: int = Field(gt=0, le=8192, description="image width in pixels")
    height: int = Field(gt=0, le=8192, description="image height in pixels")

    @model_validator(mode="before")
    @classmethod
    def _from_text(cls, value: Any) -> Any:
        if isinstance(value, str):
            m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", value)
            if not m:
                raise ValueError(f"resolution must look like '1280x800', got {value!r}")
            return {"width": int(m.group(1)), "height": int(m.group(2))}
        return value

    def __str__(self) -> str:
        return f"{self.width}x{self.height}"


class ExposureConfig(Frozen):
    """Colour exposure. Lock it (manual) on every synced camera: auto-exposure skews mid-exposure timestamps."""

    mode: Literal["manual", "auto"] = Field(
        "manual", description="manual (locked, required while synced) or auto"
    )
    exposure_us: int = Field(8000, ge=20, le=33000, description="exposure time in microseconds (manual mode)")
    iso: int = Field(400, ge=100, le=1600, description="sensor sensitivity (manual mode)")


class ColourConfig(Frozen):
    """The colour stream."""

    resolution: Resolution = Field(Resolution(width=1280, height=800), description="colour image size")
    encoding: Literal["mjpeg", "h265"] = Field(
        "mjpeg",
        description="on-device encoder: mjpeg (every frame a keyframe) or h265 (smaller, needs decoding)",
    )
    jpeg_quality: int = Field(92, ge=1, le=100, description="MJPEG quality (1-100)")
    bitrate_kbps: int = Field(20000, ge=500, le=200000, description="H.265 bitrate in kbit/s")


class DepthConfig(Frozen):
    """The stereo depth stream, aligned to the colour camera (16-bit millimetres)."""

    enabled: bool = Field(True, description="stream depth from the stereo pair")
    resolution: Resolution = Field(
        Resolution(width=640, height=400), description="depth image size (aligned to colour)"
    )
    preset: Literal[
        "default", "fast_accuracy", "fast_density", "accuracy", "density", "high_detail", "robotics", "face"
    ] = Field("fast_accuracy", description="StereoDepth preset mode (depthai PresetMode, lower case)")
    subpixel: bool = Field(True, description="sub-pixel disparity (finer depth steps at range)")
    subpixel_fraction_bits: int = Field(3, ge=3, le=5, description="sub-pixel fractional bits (3, 4 or 5)")
    lr_check: bool = Field(True, description="left-right consistency check (removes occlusion errors)")
    extended_disparity: bool = Field(False, description="extended disparity (closer minimum depth)")
    min_depth_mm: int = Field(350, ge=50, le=20000, description="depth below this is reported as 0 (invalid)")
    max_depth_mm: int = Field(
        8000, ge=100, le=65535, description="depth above this is reported as 0 (invalid)"
    )

    @model_validator(mode="after")
    def _range(self) -> DepthConfig:
        if self.min_depth_mm >= self.max_depth_mm:
            raise ValueError(
                f"min_depth_mm ({self.min_depth_mm}) must be below max_depth_mm ({self.max_depth_mm})"
            )
        return self


SyncRole = Literal["input", "output", "off"]


class CameraBase(Frozen):
    id: str = Field(
        pattern=CAMERA_ID, description="short camera name used everywhere (lower case, e.g. cam0)"
    )
    fps: float = Field(
        30.0, gt=0, le=120, description="frame rate; with hardware sync, the trigger rate rules"
    )
    colour: ColourConfig = Field(ColourConfig(), description="colour stream settings")
    depth: DepthConfig = Field(DepthConfig(), description="depth stream settings")
    exposure: ExposureConfig = Field(ExposureConfig(), description="colour exposure settings")
    sync_role: SyncRole = Field(
        "input",
        description="frame sync: input (FSYNC driven by the trigger box or a master), output (this camera "
        "drives FSYNC), off (free running, software sync only)",
    )


class PoseConfig(Frozen):
    """Where a simulated camera stands: position, the point it looks at, roll about its optical axis."""

    position_m: tuple[float, float, float] = Field(
        description="camera centre in the world frame (metres, z up)"
    )
    look_at_m: tuple[float, float, float] = Field(
        (0.0, 0.0, 1.0), description="point the optical axis goes through"
    )
    roll_deg: float = Field(0.0, ge=-180, le=180, description="roll about the optical axis (90 = portrait)")


class LensConfig(Frozen):
    """The simulated colour lens (depth is aligned to it)."""

    hfov_deg: float = Field(80.0, gt=10, lt=150, description="horizontal field of view in degrees")
    distortion: tuple[float, float, float, float, float] = Field(
        (-0.08, 0.02, 0.0005, -0.0003, 0.0), description="OpenCV radtan coefficients k1 k2 p1 p2 k3"
    )
    principal_offset_px: tuple[float, float] = Field(
        (0.0, 0.0), description="principal point offset from centre"
    )


class DepthErrorConfig(Frozen):
    """A depth calibration error of a simulated camera: measured = scale * true + bias, then shifted."""

    scale: float = Field(
        1.0, gt=0.8, lt=1.25, description="depth scale error, multiplicative (1.01 reads 1 % too far)"
    )
    bias_mm: float = Field(0.0, ge=-200, le=200, description="depth offset added to every reading, mm")
    shift_px: tuple[int, int] = Field(
        (0, 0),
        description="depth map misaligned from colour: its content moved by (du, dv) whole depth pixels "
        "(right, down); uncovered pixels read 0 (invalid)",
    )

    @field_validator("shift_px")
    @classmethod
    def _small_shift(cls, shift: tuple[int, int]) -> tuple[int, int]:
        if max(abs(shift[0]), abs(shift[1])) > 32:
            raise ValueError(f"shift_px must stay within 32 pixels, got {list(shift)}")
        return shift


class StereoNoiseConfig(Frozen):
    """The simulated stereo depth engine's error model."""

    baseline_m: float = Field(0.075, gt=0.01, lt=1.0, description="stereo baseline (OAK-D: 7.5 cm)")
    stereo_hfov_deg: float = Field(72.0, gt=10, lt=150, description="stereo imager horizontal field of view")
    disparity_sigma_px: float = Field(0.06, ge=0.0, le=2.0, description="disparity noise, 1 sigma, pixels")
    edge_hole_prob: float = Field(0.35, ge=0, le=1, description="share of depth-edge pixels lost")
    edge_flying_prob: float = Field(
        0.35, ge=0, le=1, description="share of depth-edge pixels flying between surfaces"
    )
    random_hole_prob: float = Field(0.002, ge=0, le=1, description="share of other pixels lost at random")
    depth_error: DepthErrorConfig = Field(
        DepthErrorConfig(),
        description="depth scale, bias and misalignment errors injected (none by default), recorded in gt/",
    )


class SimTimingConfig(Frozen):
    """Sensor timing of a simulated camera beyond its fps and exposure (see rig/sim/timing.py)."""

    readout_ms: float = Field(13.0, ge=0, le=100, description="full-frame readout time (rolling shutter), ms")
    shutter: Literal["rolling", "global"] = Field("rolling", description="colour shutter type")
    frame_period_error_ppm: float = Field(
        0.0, ge=-5000, le=5000, description="real frame period error vs 1/fps when free running, ppm"
    )
    trigger_latency_us: float = Field(50.0, ge=0, le=10000, description="FSYNC pulse to exposure start, us")
    trigger_jitter_us: float = Field(2.0, ge=0, le=1000, description="1-sigma jitter of that latency, us")
    timestamp_offset: Literal["start", "middle", "end"] = Field(
        "end", description="what the device timestamp marks on row 0 (end of exposure = start of readout)"
    )
    stream_start_s: float = Field(0.0, ge=0, description="rig time at which this camera starts streaming, s")


class SimCameraConfig(CameraBase):
    """A simulated OAK-like RGB-D camera standing in the simulated world."""

    kind: Literal["sim"] = Field("sim", description="camera backend")
    device_id: str = Field("", description="simulated device id (defaults to SIM-<id>)")
    pose: PoseConfig = Field(description="where the camera stands and looks")
    lens: LensConfig = Field(LensConfig(), description="colour lens model")
    stereo: StereoNoiseConfig = Field(StereoNoiseConfig(), description="depth error model")
    clock: ClockConfig = Field(
        ClockConfig(),
        description="device clock: offset, drift, host-sync error (unset values drawn from the seed)",
    )
    link: LinkConfig = Field(LinkConfig(), description="USB/PoE latency from readout to the host")
    timing: SimTimingConfig = Field(
        SimTimingConfig(), description="readout, shutter, trigger and timestamp timing"
    )
    faults: FaultConfig = Field(FaultConfig(), description="faults on a schedule: drops, disconnects, stalls")


class OakCameraConfig(CameraBase):
    """A Luxonis OAK device (USB or PoE) driven through depthai."""

    kind: Literal["oak"] = Field("oak", description="camera backend")
    device_id: str = Field(
        min_length=1,
        description="device MXID (USB) or IP address (PoE); `rig devices` lists what is attached",
    )
    connection: Literal["auto", "usb", "poe"] = Field("auto", description="how the device is reached")
    colour_socket: Literal["CAM_A", "CAM_B", "CAM_C", "CAM_D"] = Field(
        "CAM_A", description="colour sensor socket"
    )


CameraConfig = Annotated[SimCameraConfig | OakCameraConfig, Field(discriminator="kind")]


class TriggerBoxConfig(Frozen):
    """The hardware trigger box driving every camera's FSYNC input."""

    enabled: bool = Field(True, description="use the trigger box; false runs free with software sync")
    port: str = Field(description="serial port (e.g. /dev/ttyACM0), or 'sim' for the built-in emulator")
    baud: int = Field(115200, description="serial baud rate")
    rate_hz: float = Field(30.0, gt=0, le=120, description="trigger pulse rate")
    pulse_width_us: int = Field(1000, ge=10, le=10000, description="pulse width")
    on_loss: Literal["fallback_software", "stop"] = Field(
        "fallback_software",
        description="when the box is lost: fall back to software sync (with an alarm) or stop",
    )


class StorageConfig(Frozen):
    takes_dir: Path = Field(
        Path("takes"), description="folder for takes (relative to the rig config file's folder)"
    )
    min_free_gb: float = Field(
        5.0, ge=0, description="stop a take cleanly before free space falls below this"
    )
    compression: Literal["lz4", "zstd", "none"] = Field(
        "lz4",
        description="MCAP chunk compression of recorded takes: lz4 costs the least CPU per camera (depth "
        "compresses to ~55%); zstd writes ~20% less at ~1.5x the CPU; none for the fastest disks",
    )


class DaemonConfig(Frozen):
    host: str = Field("127.0.0.1", description="address the API listens on (loopback by default)")
    port: int = Field(8765, ge=1, le=65535, description="TCP port of the API")


class StageConfig(Frozen):
    """The simulated studio: floor and backdrop."""

    floor_size_m: float = Field(
        10.0, gt=1, le=60, description="side of the square floor (cover the backdrop)"
    )
    backdrop_radius_m: float = Field(
        4.5, gt=1, le=50, description="radius of the cylindrical backdrop (0 = none)"
    )
    backdrop_height_m: float = Field(3.0, gt=0.5, le=20, description="backdrop height")
    lighting_ambient: float = Field(0.35, ge=0, le=2, description="ambient light level")


TARGETS_DIR = Path(__file__).resolve().parents[1] / "configs" / "targets"


def resolve_target_reference(value: Any) -> Any:
    """A board's ``target`` may name a file: ``aprilgrid-6x6`` (in configs/targets/) or a path to a YAML file;
    it is replaced by the file's content, so saved configs are self-contained."""
    if not isinstance(value, str):
        return value
    from rig.configio import read_yaml

    candidates = [Path(value), TARGETS_DIR / value, TARGETS_DIR / f"{value}.yaml"]
    for path in candidates:
        if path.is_file():
            return read_yaml(path)
    known = ", ".join(sorted(p.stem for p in TARGETS_DIR.glob("*.yaml")))
    raise ValueError(f"target '{value}' is neither a YAML file nor one of configs/targets/: {known}")


class SimWorldConfig(Frozen):
    """The simulated world a sim rig looks at."""

    seed: int = Field(0, ge=0, description="seed for everything random in the world (same seed, same frames)")
    stage: StageConfig = Field(StageConfig(), description="studio floor and backdrop")
    subjects: list[SubjectConfig] = Field(
        default_factory=list,
        description="people (anny bodies in procedural clothes) or your own meshes/scans",
    )
    boards: list[CalibrationBoardConfig] = Field(
        default_factory=list,
        description="calibration boards (static on the floor, or carried through the volume)",
    )
    motion_blur_samples: int = Field(
        1, ge=1, le=16, description="colour sub-frames averaged over the exposure (1 = no motion blur)"
    )

    @field_validator("boards", mode="before")
    @classmethod
    def _resolve_targets(cls, boards: Any) -> Any:
        if isinstance(boards, list):
            return [
                {**b, "target": resolve_target_reference(b["target"])}
                if isinstance(b, dict) and "target" in b
                else b
                for b in boards
            ]
        return boards


class RigConfig(Frozen):
    """A capture rig: its cameras, their sync, where takes go, and how the daemon is reached."""

    name: str = Field(min_length=1, description="rig name shown to the operator")
    description: str = Field("", description="free text")
    cameras: list[CameraConfig] = Field(
        min_length=1, max_length=32, description="the cameras (2 to 16 typical)"
    )
    trigger_box: TriggerBoxConfig | None = Field(
        None, description="hardware trigger box; omit for software sync"
    )
    storage: StorageConfig = Field(StorageConfig(), description="take storage")
    daemon: DaemonConfig = Field(DaemonConfig(), description="daemon API address")
    sim: SimWorldConfig = Field(SimWorldConfig(), description="the simulated world (used by sim cameras)")

    @field_validator("cameras")
    @classmethod
    def _unique_ids(cls, cameras: list[CameraConfig]) -> list[CameraConfig]:
        seen: set[str] = set()
        for cam in cameras:
            if cam.id in seen:
                raise ValueError(f"camera id '{cam.id}' is used twice: give every camera its own id")
            seen.add(cam.id)
        return cameras

    @model_validator(mode="after")
    def _sync_consistent(self) -> RigConfig:
        outputs = [c.id for c in self.cameras if c.sync_role == "output"]
        if len(outputs) > 1:
            raise ValueError(f"only one camera can drive FSYNC (sync_role: output), got {', '.join(outputs)}")
        if self.trigger_box is not None and self.trigger_box.enabled and outputs:
            raise ValueError(
                f"camera {outputs[0]} drives FSYNC while a trigger box is enabled: set its sync_role to input"
            )
        synced = [c for c in self.cameras if c.sync_role != "off"]
        for cam in synced:
            if cam.exposure.mode == "auto":
                raise ValueError(
                    f"camera {cam.id} is hardware-synced with auto exposure: set exposure.mode: manual "
                    "(auto exposure skews timestamps by ~13 ms between synced OAKs)"
                )
        return self

    def camera(self, camera_id: str) -> CameraConfig:
        for cam in self.cameras:
            if cam.id == camera_id:
                return cam
        raise KeyError(
            f"no camera '{camera_id}' in rig {self.name}; cameras: {', '.join(c.id for c in self.cameras)}"
        )


def load_rig_config(path: str | Path) -> RigConfig:
    """Loads and validates a rig YAML file. Raises ConfigError naming the file and field on any mistake."""
    return load_model(RigConfig, path)
