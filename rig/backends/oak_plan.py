"""What the OAK backend builds for one camera entry, decided before any device is touched.

:func:`plan_pipeline` turns an :class:`~rig.config.OakCameraConfig` into a frozen :class:`PipelinePlan`: every
node, socket, size, rate, encoder setting, stereo option, sync mode and queue the depthai pipeline will have.
``rig.backends.depthai`` builds exactly that plan and nothing else, so a plan can be checked, shown (``describe``)
and saved next to a take without depthai installed or a device attached. Impossible combinations are refused
here with a :class:`PlanError` that says what to change.

Limits come from Luxonis' published figures for RVC2 devices (OAK-D, OAK-D Pro, OAK-D S2; IMX378 colour,
OV9282 mono pair) and are stated where they are used; a device that is faster is under-used, never overrun.

Start order (:func:`start_order`): Luxonis says to start the FSYNC master (``sync_role: output``) before the
devices it drives ("start master first, then slaves"), so subordinates never wait on a line nobody drives yet and
the master's first pulses are not lost. Azure Kinect wants the opposite; that is why the order is a property of
the backend.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal, TypeVar

from rig.config import OakCameraConfig, SyncRole
from rig.errors import DeviceError

Size = tuple[int, int]  # (width, height) in pixels
FrameSyncMode = Literal["INPUT", "OUTPUT", "OFF"]  # dai.CameraControl.FrameSyncMode member names
DeviceSyncRole = Literal["MASTER", "SLAVE"]  # dai.ExternalFrameSyncRole member names
EncoderProfile = Literal["MJPEG", "H265_MAIN"]  # dai.VideoEncoderProperties.Profile member names

#: OV9282 (OAK-D Pro/S2 stereo pair) native modes; the stereo engine gets the smallest that covers the depth size
STEREO_INPUT_SIZES: tuple[Size, ...] = ((640, 400), (1280, 800))
#: RVC2 stereo throughput, fps, by (input height class, mode), from Luxonis' StereoDepth docs (5x5 median on):
#: 1280x720 input: standard 60, LR-check 55, subpixel 45, extended 54, subpixel+LR 34, extended+LR 26;
#: 640x400 input: 110, 105, 105, 105, 96, 62. Subpixel+extended+LR is not published: the smaller of the two.
_STEREO_FPS: dict[tuple[int, str], float] = {
    (400, "standard"): 110, (400, "lr"): 105, (400, "subpixel"): 105, (400, "extended"): 105,
    (400, "subpixel+lr"): 96, (400, "extended+lr"): 62,
    (800, "standard"): 60, (800, "lr"): 55, (800, "subpixel"): 45, (800, "extended"): 54,
    (800, "subpixel+lr"): 34, (800, "extended+lr"): 26,
}  # fmt: skip
#: colour sensor rate by output size, assuming an IMX378 (OAK-D/OAK-D Pro): 1080p modes run 60 fps, 4K 30 fps,
#: the full 12 MP frame 15 fps through the RVC2 ISP
_COLOUR_FPS: tuple[tuple[Size, float], ...] = (
    ((1920, 1200), 60.0),
    ((3840, 2160), 30.0),
    ((4056, 3040), 15.0),
)
#: RVC2 encoder limits (Luxonis VideoEncoder docs): H.26x 248 Mpixel/s, width a multiple of 32, at most 4096 wide;
#: MJPEG measured at 4K 30 fps (~250 Mpixel/s) and shares the same hardware
H26X_PIXEL_RATE = 248e6
MJPEG_PIXEL_RATE = 250e6
H26X_WIDTH_MULTIPLE = 32
H26X_HEIGHT_MULTIPLE = 8  # assumption: macroblock rows; every Luxonis example height is a multiple of 8
H26X_MAX_WIDTH = 4096
#: time the sensor needs between exposures beyond the exposure itself (frame blanking), microseconds
EXPOSURE_MARGIN_US = 500
COLOUR_QUEUE_SIZE = (
    4  # host queues: small and non-blocking, so a slow host drops frames instead of the device
)
DEPTH_QUEUE_SIZE = 4


class PlanError(DeviceError):
    """A camera entry asks for something the OAK cannot do; the message says what to change."""

    def __init__(self, camera_id: str, problem: str, fix: str) -> None:
        super().__init__(f"camera {camera_id}: {problem}: {fix}")
        self.camera_id = camera_id
        self.problem = problem
        self.fix = fix


@dataclass(frozen=True, slots=True)
class SensorPlan:
    """One image sensor (a ``dai.node.Camera`` node) and the output requested from it."""

    role: Literal["colour", "left", "right"]
    socket: str  # dai.CameraBoardSocket member name
    output_size: Size
    fps: float
    frame_sync: FrameSyncMode  # initialControl.setFrameSyncMode
    manual_exposure: (
        tuple[int, int] | None
    )  # (exposure_us, iso) for initialControl.setManualExposure; None: auto


@dataclass(frozen=True, slots=True)
class EncoderPlan:
    """The on-device ``dai.node.VideoEncoder`` fed with the colour output (NV12)."""

    profile: EncoderProfile
    fps: float
    quality: int | None  # MJPEG quality 1-100
    bitrate_kbps: int | None  # H.265 bitrate
    keyframe_frequency: int | None  # H.265: a keyframe every this many frames (one per second)


@dataclass(frozen=True, slots=True)
class StereoPlan:
    """The ``dai.node.StereoDepth`` node, its mono pair, and the alignment of depth to the colour camera."""

    left: SensorPlan
    right: SensorPlan
    preset: str  # dai.node.StereoDepth.PresetMode member name
    subpixel: bool
    subpixel_fraction_bits: int
    lr_check: bool
    extended_disparity: bool
    min_depth_mm: int  # initialConfig.postProcessing.thresholdFilter.minRange
    max_depth_mm: int  # ... .maxRange
    align_socket: str  # depth is reprojected into this camera (setDepthAlign / inputAlignTo)
    output_size: Size  # aligned depth size (setOutputSize), an integer fraction of the colour size
    colour_scale: int  # colour size / output size
    max_fps: float  # stereo throughput for this input size and mode (see _STEREO_FPS)


@dataclass(frozen=True, slots=True)
class QueuePlan:
    """A host output queue."""

    name: str
    max_size: int
    blocking: bool  # always False: the device is never held up by the host


@dataclass(frozen=True, slots=True)
class PipelinePlan:
    """Everything the depthai pipeline of one camera will contain."""

    camera_id: str
    device_id: str  # MXID or IP address
    connection: Literal["auto", "usb", "poe"]
    fps: float
    colour: SensorPlan
    encoder: EncoderPlan
    stereo: StereoPlan | None
    sync_role: SyncRole
    device_sync_role: DeviceSyncRole | None  # Device.setExternalFrameSyncRole (OAK4 / RVC4 only)
    timestamp_reference: str  # what getTimestamp() marks
    queues: tuple[QueuePlan, ...]
    notes: tuple[str, ...]  # assumptions a reader of a saved take should know

    @property
    def frame_period_s(self) -> float:
        return 1.0 / self.fps

    def describe(self) -> dict[str, Any]:
        """The plan as JSON-ready data (saved next to takes, shown by ``rig devices --plan``)."""
        return asdict(self)


def _fail(spec: OakCameraConfig, problem: str, fix: str) -> PlanError:
    return PlanError(spec.id, problem, fix)


def _stereo_mode(subpixel: bool, lr_check: bool, extended: bool) -> tuple[str, ...]:
    if extended and lr_check:
        return ("extended+lr", "subpixel+lr") if subpixel else ("extended+lr",)
    if subpixel and lr_check:
        return ("subpixel+lr",)
    names = [n for n, on in (("subpixel", subpixel), ("lr", lr_check), ("extended", extended)) if on]
    return tuple(names) or ("standard",)


def _colour_max_fps(size: Size) -> float | None:
    w, h = size
    for (mw, mh), fps in _COLOUR_FPS:
        if w <= mw and h <= mh:
            return fps
    return None


def _sync_modes(
    spec: OakCameraConfig,
) -> tuple[FrameSyncMode, FrameSyncMode, FrameSyncMode, DeviceSyncRole | None]:
    """FSYNC modes for (colour, left, right) and the device role.

    input: every sensor follows the FSYNC line (trigger box or a master OAK). output: on RVC2 only the OV9282
    mono sensors can drive FSYNC (the IMX378 colour sensor cannot), so the right mono sensor drives the line and
    the colour and left sensors follow it, as Luxonis wires the OAK-D stereo pair ("the right camera drives the
    left camera"). off: free running, software sync only.
    """
    if spec.sync_role == "input":
        return "INPUT", "INPUT", "INPUT", "SLAVE"
    if spec.sync_role == "output":
        return "INPUT", "INPUT", "OUTPUT", "MASTER"
    return "OFF", "OFF", "OFF", None


def plan_pipeline(spec: OakCameraConfig) -> PipelinePlan:
    """The pipeline for one OAK camera entry. Raises :class:`PlanError` for combinations the device cannot run."""
    notes: list[str] = []
    fps = float(spec.fps)
    colour_size: Size = (spec.colour.resolution.width, spec.colour.resolution.height)
    exposure = spec.exposure

    # --- exposure and sync
    if spec.sync_role != "off" and exposure.mode == "auto":
        raise _fail(
            spec,
            f"sync_role {spec.sync_role} with auto exposure",
            "set exposure.mode: manual (auto exposure skews the timestamps of synced OAKs by ~13 ms, as "
            "timestamps fall mid-exposure), or sync_role: off",
        )
    period_us = 1e6 / fps
    if exposure.mode == "manual" and exposure.exposure_us > period_us - EXPOSURE_MARGIN_US:
        raise _fail(
            spec,
            f"exposure {exposure.exposure_us} us does not fit a {period_us:.0f} us frame at {fps:g} fps",
            f"lower exposure.exposure_us below {int(period_us - EXPOSURE_MARGIN_US)} or lower fps",
        )
    colour_sync, left_sync, right_sync, device_role = _sync_modes(spec)
    if spec.sync_role == "output" and not spec.depth.enabled:
        raise _fail(
            spec,
            "sync_role output without the stereo pair",
            "enable depth (on RVC2 only the OV9282 mono sensor can drive FSYNC, the colour sensor cannot) or "
            "drive FSYNC from a trigger box and set sync_role: input",
        )
    manual = (exposure.exposure_us, exposure.iso) if exposure.mode == "manual" else None

    # --- colour sensor and encoder
    colour_max = _colour_max_fps(colour_size)
    if colour_max is None:
        raise _fail(
            spec,
            f"colour resolution {spec.colour.resolution} is larger than the sensor (4056x3040)",
            "choose a colour resolution of at most 4056x3040",
        )
    if fps > colour_max:
        raise _fail(
            spec,
            f"{fps:g} fps at colour {spec.colour.resolution} exceeds the colour sensor's {colour_max:g} fps "
            "(assuming an IMX378, as on OAK-D Pro)",
            f"lower fps to {colour_max:g} or the colour resolution",
        )
    w, h = colour_size
    if w % 2 or h % 2:
        raise _fail(
            spec, f"colour resolution {spec.colour.resolution} is odd", "use even width and height (NV12)"
        )
    pixel_rate = w * h * fps
    if spec.colour.encoding == "h265":
        if w % H26X_WIDTH_MULTIPLE or h % H26X_HEIGHT_MULTIPLE:
            raise _fail(
                spec,
                f"H.265 needs a width that is a multiple of {H26X_WIDTH_MULTIPLE} and a height that is a multiple "
                f"of {H26X_HEIGHT_MULTIPLE}, got {spec.colour.resolution}",
                f"use e.g. {w - w % H26X_WIDTH_MULTIPLE}x{h - h % H26X_HEIGHT_MULTIPLE}, or encoding: mjpeg",
            )
        if w > H26X_MAX_WIDTH:
            raise _fail(
                spec, f"H.265 frames are at most {H26X_MAX_WIDTH} wide", "lower the colour resolution"
            )
        if pixel_rate > H26X_PIXEL_RATE:
            raise _fail(
                spec,
                f"H.265 at {spec.colour.resolution} and {fps:g} fps is {pixel_rate / 1e6:.0f} Mpixel/s, above "
                f"the encoder's {H26X_PIXEL_RATE / 1e6:.0f}",
                "lower fps or the colour resolution",
            )
        encoder = EncoderPlan("H265_MAIN", fps, None, spec.colour.bitrate_kbps, max(1, round(fps)))
        notes.append(
            "H.265: a keyframe every second; decoding a frame needs the units since the last keyframe"
        )
    else:
        if pixel_rate > MJPEG_PIXEL_RATE:
            raise _fail(
                spec,
                f"MJPEG at {spec.colour.resolution} and {fps:g} fps is {pixel_rate / 1e6:.0f} Mpixel/s, above "
                f"the ~{MJPEG_PIXEL_RATE / 1e6:.0f} Luxonis measured",
                "lower fps or the colour resolution",
            )
        encoder = EncoderPlan("MJPEG", fps, spec.colour.jpeg_quality, None, None)
    colour = SensorPlan("colour", spec.colour_socket, colour_size, fps, colour_sync, manual)

    # --- stereo depth aligned to colour
    stereo: StereoPlan | None = None
    if spec.depth.enabled:
        d = spec.depth
        if spec.colour_socket in ("CAM_B", "CAM_C"):
            raise _fail(
                spec,
                f"colour_socket {spec.colour_socket} is a socket of the stereo pair (CAM_B, CAM_C)",
                "use the colour sensor's socket (CAM_A on OAK-D models) or disable depth",
            )
        dw, dh = d.resolution.width, d.resolution.height
        if w % dw or h % dh or w // dw != h // dh:
            raise _fail(
                spec,
                f"depth {d.resolution} does not divide colour {spec.colour.resolution} evenly (depth is aligned "
                "to colour, so it must be the colour image scaled down by a whole factor)",
                f"use depth {w}x{h}, {w // 2}x{h // 2}, {w // 4}x{h // 4}... or change the colour resolution",
            )
        input_size = next(
            ((iw, ih) for iw, ih in STEREO_INPUT_SIZES if iw >= dw and ih >= dh), STEREO_INPUT_SIZES[-1]
        )
        modes = _stereo_mode(d.subpixel, d.lr_check, d.extended_disparity)
        max_fps = min(_STEREO_FPS[(input_size[1], m)] for m in modes)
        if fps > max_fps:
            raise _fail(
                spec,
                f"stereo at {input_size[0]}x{input_size[1]} with {' and '.join(modes)} runs at most {max_fps:g} fps "
                "on RVC2 (Luxonis' StereoDepth figures)",
                f"lower fps to {max_fps:g}, use depth at most 640x400, or turn off subpixel/extended disparity",
            )
        left = SensorPlan("left", "CAM_B", input_size, fps, left_sync, None)
        right = SensorPlan("right", "CAM_C", input_size, fps, right_sync, None)
        stereo = StereoPlan(
            left=left,
            right=right,
            preset=d.preset.upper(),
            subpixel=d.subpixel,
            subpixel_fraction_bits=d.subpixel_fraction_bits,
            lr_check=d.lr_check,
            extended_disparity=d.extended_disparity,
            min_depth_mm=d.min_depth_mm,
            max_depth_mm=d.max_depth_mm,
            align_socket=spec.colour_socket,
            output_size=(dw, dh),
            colour_scale=w // dw,
            max_fps=max_fps,
        )
        notes.append("mono sensors keep auto exposure (depth quality); only the colour exposure is locked")
    queues = [QueuePlan("colour", COLOUR_QUEUE_SIZE, False)]
    if stereo is not None:
        queues.append(QueuePlan("depth", DEPTH_QUEUE_SIZE, False))
    if device_role is not None:
        notes.append(
            "Device.setExternalFrameSyncRole applies to OAK4 (RVC4) devices; RVC2 uses the sensor modes"
        )
    return PipelinePlan(
        camera_id=spec.id,
        device_id=spec.device_id,
        connection=spec.connection,
        fps=fps,
        colour=colour,
        encoder=encoder,
        stereo=stereo,
        sync_role=spec.sync_role,
        device_sync_role=device_role,
        timestamp_reference="end of exposure / start of readout (depthai's default CameraExposureOffset.END)",
        queues=tuple(queues),
        notes=tuple(notes),
    )


C = TypeVar("C")

_START_RANK: dict[str, int] = {"output": 0, "input": 1, "off": 2}


def start_order(specs: Sequence[C]) -> list[C]:
    """Luxonis' order: the FSYNC master (``sync_role: output``) first, then the devices it drives, then the free
    running ones; the config's order is kept within each group. Works on any entries with a ``sync_role``."""
    return sorted(specs, key=lambda s: _START_RANK[str(getattr(s, "sync_role", "off"))])
