"""The camera backend interface: every kind of camera (real OAK, simulated OAK) looks the same to the daemon.

A ``CameraBackend`` discovers devices and opens a ``Camera`` for a camera entry of the rig config. A camera is
configured, started (frames are pushed to a sink callable on the backend's own thread, never blocking it), and
stopped; it reports health and, where the device stores one, its factory calibration.

Backends register by name in ``rig.backends.registry`` with lazy imports, so a missing SDK shows up as
"not installed: pip install depthai" for that backend only.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

from calibration.camera import PinholeRadtan
from rig.config import CameraConfig
from rig.packets import FramePacket

#: receives every frame, on the backend's thread; must return quickly (queue, don't process)
FrameSink = Callable[[FramePacket], None]


@dataclass(frozen=True, slots=True)
class DeviceInfo:
    """A device a backend can see (attached, reachable, or simulated)."""

    backend: str
    device_id: str  # MXID or IP for OAKs, SIM-<id> for simulated ones
    name: str  # product name ("OAK-D-PRO", "sim")
    connection: Literal["usb", "poe", "sim"]
    state: str  # e.g. "available", "booted", "in use", "unreachable"
    details: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class CameraHealth:
    """A camera's condition, polled by the daemon (and shown by ``rig status``)."""

    connected: bool
    streaming: bool
    chip_temperature_c: float | None = None
    usb_speed: str | None = None  # "SUPER", "SUPER_PLUS", "HIGH" (USB 2: a cable or port problem)
    link_mbps: float | None = None
    frames_delivered: int = 0
    frames_dropped_device: int = 0  # sequence gaps the backend saw
    reconnects: int = 0
    last_error: str | None = None


@dataclass(frozen=True, slots=True)
class FactoryCalibration:
    """What the device's EEPROM says about its colour camera, in the project's camera model."""

    colour: PinholeRadtan
    depth_aligned: (
        PinholeRadtan | None
    )  # the colour model at the depth resolution (depth is aligned to colour)
    stereo_baseline_m: float | None
    source: str  # e.g. "eeprom v7, board OAK-D-PRO"


class Camera(Protocol):
    """One open camera."""

    camera_id: str

    def configure(self) -> None:
        """Applies the camera's config (resolution, fps, exposure lock, encoder, depth, sync role)."""

    def start(self, sink: FrameSink) -> None:
        """Starts streaming; ``sink`` gets every frame on the backend's thread."""

    def stop(self) -> None:
        """Stops streaming and releases the device; idempotent."""

    def health(self) -> CameraHealth: ...

    def factory_calibration(self) -> FactoryCalibration | None: ...


class CameraBackend(Protocol):
    """A kind of camera."""

    name: str

    def discover(self) -> list[DeviceInfo]:
        """Devices this backend can see now."""

    def open(self, spec: CameraConfig) -> Camera:
        """Opens the device for one camera entry of the rig config (raises DeviceError if it cannot)."""

    def start_order(self, specs: Sequence[CameraConfig]) -> list[CameraConfig]:
        """The order to start cameras in: a property of the backend, not a guess (Luxonis: FSYNC master first;
        Azure Kinect: subordinates first)."""
