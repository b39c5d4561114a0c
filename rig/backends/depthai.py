"""Luxonis OAK devices through depthai v3 (the ``oak`` backend).

The pipeline of a camera is decided by :func:`rig.backends.oak_plan.plan_pipeline` and built here, node for
node, with depthai's v3 API: a ``Camera`` node on the colour socket feeding an on-device ``VideoEncoder`` (MJPEG
or H.265) with its exposure locked and its FSYNC mode set; the ``CAM_B``/``CAM_C`` mono pair feeding
``StereoDepth``, whose depth (uint16 mm) is aligned to the colour camera at the depth size; two small
non-blocking host queues. A reader thread pairs each encoded colour frame with its depth frame by sequence
number and hands a :class:`FramePacket` to the sink: ``device_ts_s`` from ``getTimestampDevice()``,
``host_ts_s`` from ``getTimestamp()`` (depthai maps the device clock onto the host's steady clock, the clock of
``time.monotonic()``), ``arrival_host_s`` from ``time.monotonic()``.

The device is never held up: a slow host loses the oldest frames in the queues, and every loss shows up as a
gap in the delivered sequence numbers (``frames_dropped_device``). When the device goes away the reader closes
the connection and reconnects with backoff; the new pipeline session counts from sequence 0 (``session`` + 1).

``import depthai`` below is absolute, so it is the SDK, not this module (``rig.backends.depthai``).
"""

from __future__ import annotations

import ipaddress
import logging
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from datetime import timedelta
from typing import Any, Generic, Protocol, TypeVar

import depthai as dai
import numpy as np

from rig.backends.base import CameraHealth, DeviceInfo, FactoryCalibration, FrameSink
from rig.backends.oak_calibration import factory_calibration_from_eeprom, with_stream_intrinsics
from rig.backends.oak_plan import PipelinePlan, SensorPlan, plan_pipeline, start_order
from rig.config import CameraConfig, OakCameraConfig
from rig.errors import DeviceError
from rig.packets import FramePacket

log = logging.getLogger(__name__)

SOCKETS: dict[str, dai.CameraBoardSocket] = {
    "CAM_A": dai.CameraBoardSocket.CAM_A, "CAM_B": dai.CameraBoardSocket.CAM_B,
    "CAM_C": dai.CameraBoardSocket.CAM_C, "CAM_D": dai.CameraBoardSocket.CAM_D,
}  # fmt: skip
FRAME_SYNC: dict[str, dai.CameraControl.FrameSyncMode] = {
    "INPUT": dai.CameraControl.FrameSyncMode.INPUT,
    "OUTPUT": dai.CameraControl.FrameSyncMode.OUTPUT,
    "OFF": dai.CameraControl.FrameSyncMode.OFF,
}
DEVICE_SYNC_ROLES: dict[str, dai.ExternalFrameSyncRole] = {
    "MASTER": dai.ExternalFrameSyncRole.MASTER,
    "SLAVE": dai.ExternalFrameSyncRole.SLAVE,
}
_P = dai.node.StereoDepth.PresetMode
PRESETS: dict[str, dai.node.StereoDepth.PresetMode] = {
    "DEFAULT": _P.DEFAULT, "FAST_ACCURACY": _P.FAST_ACCURACY, "FAST_DENSITY": _P.FAST_DENSITY,
    "ACCURACY": _P.ACCURACY, "DENSITY": _P.DENSITY, "HIGH_DETAIL": _P.HIGH_DETAIL, "ROBOTICS": _P.ROBOTICS,
    "FACE": _P.FACE,
}  # fmt: skip
PROFILES: dict[str, dai.VideoEncoderProperties.Profile] = {
    "MJPEG": dai.VideoEncoderProperties.Profile.MJPEG,
    "H265_MAIN": dai.VideoEncoderProperties.Profile.H265_MAIN,
}
_S = dai.XLinkDeviceState
STATES: dict[dai.XLinkDeviceState, str] = {
    _S.X_LINK_UNBOOTED: "available", _S.X_LINK_BOOTLOADER: "available (bootloader)",
    _S.X_LINK_FLASH_BOOTED: "available (flash booted)", _S.X_LINK_BOOTED: "in use",
    _S.X_LINK_BOOTED_NON_EXCLUSIVE: "in use (shared)", _S.X_LINK_GATE: "available (gate)",
    _S.X_LINK_GATE_BOOTED: "in use (gate)", _S.X_LINK_GATE_SETUP: "setup mode",
}  # fmt: skip
POE = dai.XLinkProtocol.X_LINK_TCP_IP
RECONNECT_BACKOFF_S = (0.5, 1.0, 2.0, 4.0, 8.0)  # then every 8 s until stopped
POLL_S = 0.1  # reader wait for a colour frame before checking stop/health
STATS_INTERVAL_S = 1.0
HOT_C = 95.0  # OAK-D-Lite shuts down at 105 C
MAX_PENDING = 8  # unpaired frames kept per stream


def _device_info(info: dai.DeviceInfo) -> DeviceInfo:
    poe = info.protocol == POE
    device_id = info.getDeviceId() or info.name
    details = {"protocol": info.protocol.name, "platform": info.platform.name}
    if poe or info.name:
        details["address" if poe else "usb_path"] = info.name
    state = STATES.get(info.state, info.state.name.removeprefix("X_LINK_").lower())
    return DeviceInfo("oak", device_id, "OAK", "poe" if poe else "usb", state, details)


def discover_devices() -> list[DeviceInfo]:
    """Every OAK visible over USB and PoE now (an empty list when none is; never raises for "none found")."""
    try:
        return [_device_info(i) for i in dai.Device.getAllAvailableDevices()]
    except RuntimeError as e:
        raise DeviceError(
            f"depthai could not search for devices ({e}): check USB permissions (docs/oak.md)"
        ) from e


def _is_ip(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


@dataclass(frozen=True, slots=True)
class LinkStats:
    temperature_c: float | None
    usb_speed: str | None
    bytes_read: int | None


class Link(Protocol):
    """One connection to a device: connected, then built from the plan, then started, then closed."""

    colour_queue: dai.MessageQueue | None
    depth_queue: dai.MessageQueue | None

    def connect(self) -> None: ...
    def build(self) -> None: ...
    def start(self) -> None: ...
    def alive(self) -> bool: ...
    def stats(self) -> LinkStats: ...
    def eeprom(self) -> Mapping[str, Any] | None: ...
    def close(self) -> None: ...


class DeviceLink:
    """The real SDK connection: ``dai.Device`` + ``dai.Pipeline`` built exactly as the plan says."""

    def __init__(self, plan: PipelinePlan) -> None:
        self.plan = plan
        self.colour_queue: dai.MessageQueue | None = None
        self.depth_queue: dai.MessageQueue | None = None
        self._device: dai.Device | None = None
        self._pipeline: dai.Pipeline | None = None
        self._eeprom: Mapping[str, Any] | None = None

    def _resolve(self) -> dai.DeviceInfo:
        p = self.plan
        if _is_ip(p.device_id):
            if p.connection == "usb":
                raise DeviceError(
                    f"camera {p.camera_id}: {p.device_id} is an IP address: set connection: poe"
                )
            return dai.DeviceInfo(p.device_id)
        found, info = dai.Device.getDeviceById(p.device_id)
        if not found:
            seen = (
                ", ".join(f"{d.device_id} ({d.connection}, {d.state})" for d in discover_devices()) or "none"
            )
            raise DeviceError(
                f"camera {p.camera_id}: no OAK with id {p.device_id} is attached (attached: {seen}): check its "
                "cable or power and the device_id in the rig config (`rig devices` lists what is attached)"
            )
        actual = "poe" if info.protocol == POE else "usb"
        if p.connection != "auto" and p.connection != actual:
            raise DeviceError(
                f"camera {p.camera_id}: {p.device_id} answers over {actual}, configured connection: {p.connection}:"
                f" set connection: {actual} (or auto)"
            )
        return info

    def connect(self) -> None:
        info = self._resolve()
        try:
            device = dai.Device(info)
        except RuntimeError as e:
            where = (
                "check its power (PoE) and that this host reaches that address"
                if _is_ip(self.plan.device_id)
                else "close any other program using it (`rig devices` shows 'in use'), re-plug it"
            )
            raise DeviceError(
                f"camera {self.plan.camera_id}: cannot connect to {self.plan.device_id} ({e}): {where}, or "
                "power-cycle it"
            ) from e
        device.setMaxReconnectionAttempts(0)  # reconnection is handled once, by OakCamera, with a new session
        self._device = device
        if device.getDeviceInfo().protocol != POE:
            speed = device.getUsbSpeed()
            if speed in (dai.UsbSpeed.HIGH, dai.UsbSpeed.FULL, dai.UsbSpeed.LOW):
                log.warning(
                    "%s: %s runs at USB %s (USB 2): use a USB 3 cable and port, or frames will drop",
                    self.plan.camera_id, self.plan.device_id, speed.name,
                )  # fmt: skip
        try:
            cal = device.readCalibration()
            socket = SOCKETS[self.plan.colour.socket]
            self._eeprom = cal.eepromToJson() if cal.hasCameraCalibration(socket) else None
        except RuntimeError as e:
            log.warning("%s: no factory calibration readable (%s)", self.plan.camera_id, e)
        log.info(
            "%s: connected to %s (%s, %s)",
            self.plan.camera_id, device.getDeviceId(), device.getPlatformAsString(), device.getProductName(),
        )  # fmt: skip

    def _camera(self, pipeline: dai.Pipeline, s: SensorPlan, platform: dai.Platform) -> dai.node.Camera:
        # an RVC4 FSYNC slave follows the master's rate; everything else runs at the planned rate
        follower = platform == dai.Platform.RVC4 and s.frame_sync == "INPUT"
        cam = pipeline.create(dai.node.Camera).build(SOCKETS[s.socket], sensorFps=None if follower else s.fps)
        control: dai.CameraControl = cam.initialControl
        if s.frame_sync != "OFF":
            control.setFrameSyncMode(FRAME_SYNC[s.frame_sync])
        if s.manual_exposure is not None:
            control.setManualExposure(s.manual_exposure[0], s.manual_exposure[1])
        return cam

    def build(self) -> None:
        device, p = self._device, self.plan
        if device is None:
            raise DeviceError(f"camera {p.camera_id}: build before connect (a bug)")
        platform = device.getPlatform()
        if p.device_sync_role is not None and platform == dai.Platform.RVC4:
            ok, why = device.setExternalFrameSyncRole(DEVICE_SYNC_ROLES[p.device_sync_role])
            if not ok:
                raise DeviceError(f"camera {p.camera_id}: FSYNC role {p.device_sync_role} refused ({why})")
        pipeline = dai.Pipeline(device)
        colour = self._camera(pipeline, p.colour, platform)
        colour_out = colour.requestOutput(
            p.colour.output_size,
            type=dai.ImgFrame.Type.NV12,
            resizeMode=dai.ImgResizeMode.CROP,
            fps=p.colour.fps,
        )
        enc = pipeline.create(dai.node.VideoEncoder)
        enc.setDefaultProfilePreset(p.encoder.fps, PROFILES[p.encoder.profile])
        if p.encoder.quality is not None:
            enc.setQuality(p.encoder.quality)
        if p.encoder.bitrate_kbps is not None:
            enc.setBitrateKbps(p.encoder.bitrate_kbps)
        if p.encoder.keyframe_frequency is not None:
            enc.setKeyframeFrequency(p.encoder.keyframe_frequency)
        colour_out.link(enc.input)
        sizes = {q.name: q.max_size for q in p.queues}
        self.colour_queue = enc.out.createOutputQueue(maxSize=sizes["colour"], blocking=False)
        if p.stereo is not None:
            st = p.stereo
            left = self._camera(pipeline, st.left, platform).requestOutput(
                st.left.output_size, fps=st.left.fps
            )
            right = self._camera(pipeline, st.right, platform).requestOutput(
                st.right.output_size, fps=st.right.fps
            )
            stereo = pipeline.create(dai.node.StereoDepth)
            stereo.setDefaultProfilePreset(PRESETS[st.preset])  # first: the options below override the preset
            left.link(stereo.left)
            right.link(stereo.right)
            stereo.setLeftRightCheck(st.lr_check)
            stereo.setSubpixel(st.subpixel)
            if st.subpixel:
                stereo.setSubpixelFractionalBits(st.subpixel_fraction_bits)
            stereo.setExtendedDisparity(st.extended_disparity)
            config: dai.StereoDepthConfig = stereo.initialConfig
            config.setDepthUnit(dai.LengthUnit.MILLIMETER)
            config.postProcessing.thresholdFilter.minRange = st.min_depth_mm
            config.postProcessing.thresholdFilter.maxRange = st.max_depth_mm
            # the colour camera's view at the depth size: depth is reprojected into exactly that frame
            align_to = colour.requestOutput(
                st.output_size,
                type=dai.ImgFrame.Type.NV12,
                resizeMode=dai.ImgResizeMode.CROP,
                fps=p.colour.fps,
            )
            if platform == dai.Platform.RVC4:  # RVC4 aligns in a separate node
                align = pipeline.create(dai.node.ImageAlign)
                stereo.depth.link(align.input)
                align_to.link(align.inputAlignTo)
                depth_out = align.outputAligned
            else:
                stereo.setDepthAlign(SOCKETS[st.align_socket])
                stereo.setOutputSize(st.output_size[0], st.output_size[1])
                align_to.link(stereo.inputAlignTo)
                depth_out = stereo.depth
            self.depth_queue = depth_out.createOutputQueue(maxSize=sizes["depth"], blocking=False)
        self._pipeline = pipeline

    def start(self) -> None:
        if self._pipeline is None:
            raise DeviceError(f"camera {self.plan.camera_id}: start before build (a bug)")
        self._pipeline.start()

    def alive(self) -> bool:
        d, p = self._device, self._pipeline
        return d is not None and p is not None and not d.isClosed() and p.isRunning()

    def stats(self) -> LinkStats:
        d = self._device
        if d is None:
            return LinkStats(None, None, None)
        usb = None if d.getDeviceInfo().protocol == POE else d.getUsbSpeed().name
        return LinkStats(d.getChipTemperature().average, usb, d.getProfilingData().numBytesRead)

    def eeprom(self) -> Mapping[str, Any] | None:
        return self._eeprom

    def close(self) -> None:
        """Stops the pipeline and releases the device; idempotent, and quiet about a device already gone."""
        pipeline, device, self._pipeline, self._device = self._pipeline, self._device, None, None
        try:
            if pipeline is not None:
                pipeline.stop()
        except RuntimeError as e:  # a lost device fails to stop; it is gone either way
            log.debug("%s: stopping the pipeline: %s", self.plan.camera_id, e)
        try:
            if device is not None:
                device.close()
        except RuntimeError as e:
            log.debug("%s: closing the device: %s", self.plan.camera_id, e)


C = TypeVar("C")
D = TypeVar("D")


class SequencePairer(Generic[C, D]):
    """Pairs colour and depth frames of one pipeline session by sequence number.

    Both streams arrive in sequence order, so once one stream has passed sequence ``n`` an unmatched frame of
    the other stream with a lower number will never find its partner and is discarded (the delivered sequence
    then shows the gap). Without depth every colour frame is delivered alone.
    """

    def __init__(self, with_depth: bool) -> None:
        self.with_depth = with_depth
        self._colour: dict[int, C] = {}
        self._depth: dict[int, D] = {}
        self.discarded = 0

    def _prune(self, pending: dict[int, Any], below: int) -> None:
        for seq in [s for s in pending if s < below] + sorted(pending)[:-MAX_PENDING]:
            if pending.pop(seq, None) is not None:
                self.discarded += 1

    def colour(self, seq: int, frame: C) -> list[tuple[int, C, D | None]]:
        if not self.with_depth:
            return [(seq, frame, None)]
        depth = self._depth.pop(seq, None)
        self._prune(self._depth, seq)
        if depth is not None:
            return [(seq, frame, depth)]
        self._colour[seq] = frame
        self._prune(self._colour, -1)
        return []

    def depth(self, seq: int, frame: D) -> list[tuple[int, C, D | None]]:
        colour = self._colour.pop(seq, None)
        self._prune(self._colour, seq)
        if colour is not None:
            return [(seq, colour, frame)]
        self._depth[seq] = frame
        self._prune(self._depth, -1)
        return []


class _Every:
    """Rate limit for per-frame log messages: ``ready()`` is true at most once per interval."""

    def __init__(self, interval_s: float) -> None:
        self.interval_s = interval_s
        self._next = 0.0

    def ready(self) -> bool:
        now = time.monotonic()
        if now < self._next:
            return False
        self._next = now + self.interval_s
        return True


def _seconds(t: timedelta) -> float:
    return t.total_seconds()


def packet_from_frames(
    camera_id: str,
    colour: dai.EncodedFrame,
    depth: dai.ImgFrame | None,
    *,
    h265: bool,
    session: int,
    arrival_host_s: float,
    temperature_c: float | None,
) -> FramePacket:
    """One FramePacket from an encoded colour frame and its aligned depth frame (copied out of the SDK's buffers)."""
    data = bytes(colour.getData().tobytes())
    if depth is not None:
        depth_mm = np.array(depth.getFrame(), dtype=np.uint16, copy=True)
        if depth_mm.ndim != 2:
            raise DeviceError(f"{camera_id}: depth frame has shape {depth_mm.shape}, expected (h, w) uint16")
    else:
        depth_mm = np.zeros((0, 0), dtype=np.uint16)  # depth disabled
    return FramePacket(
        camera_id=camera_id,
        sequence=colour.getSequenceNum(),
        trigger_index=None,
        device_ts_s=_seconds(colour.getTimestampDevice()),
        host_ts_s=_seconds(colour.getTimestamp()),
        arrival_host_s=arrival_host_s,
        exposure_us=_seconds(colour.getExposureTime()) * 1e6,
        depth_mm=depth_mm,
        colour_jpeg=None if h265 else data,
        colour_h265=data if h265 else None,
        iso=colour.getSensitivity(),
        temperature_c=temperature_c,
        session=session,
    )


class OakCamera:
    """One OAK streaming colour + aligned depth (implements ``rig.backends.base.Camera``)."""

    def __init__(
        self,
        spec: OakCameraConfig,
        plan: PipelinePlan | None = None,
        link_factory: Callable[[PipelinePlan], Link] = DeviceLink,
        backoff_s: Sequence[float] = RECONNECT_BACKOFF_S,
    ) -> None:
        self.camera_id = spec.id
        self.spec = spec
        self.plan = plan or plan_pipeline(spec)
        self._factory = link_factory
        self._backoff = tuple(backoff_s)
        self._link: Link | None = None
        self._built = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._session = 0
        self._delivered = self._gaps = self._reconnects = 0
        self._last_seq: int | None = None
        self._stats = LinkStats(None, None, None)
        self._link_mbps: float | None = None
        self._connected = False
        self._last_error: str | None = None
        self._stream_K: tuple[list[list[float]], tuple[int, int]] | None = None
        self._eeprom: Mapping[str, Any] | None = None
        self._started_once = False
        self._sink_gate, self._warn_gate = _Every(5.0), _Every(5.0)

    def connect(self) -> None:
        """Connects to the device (raises DeviceError naming what is attached when it is absent)."""
        if self._link is None:
            link = self._factory(self.plan)
            link.connect()
            self._link, self._connected = link, True
            self._eeprom = link.eeprom()

    def configure(self) -> None:
        self.connect()
        if not self._built:
            assert self._link is not None
            self._link.build()
            self._built = True

    def start(self, sink: FrameSink) -> None:
        if self._thread is not None:
            raise DeviceError(f"camera {self.camera_id} is already streaming: stop it first")
        self.configure()
        assert self._link is not None
        self._link.start()
        if self._started_once:  # a new pipeline counts from sequence 0 again
            with self._lock:
                self._session, self._last_seq, self._stream_K = self._session + 1, None, None
        self._started_once = True
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._run, args=(sink,), name=f"oak-{self.camera_id}", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=30.0)
        link, self._link, self._built = self._link, None, False
        if link is not None:
            link.close()
        self._connected = False

    def health(self) -> CameraHealth:
        with self._lock:
            return CameraHealth(
                connected=self._connected,
                streaming=self._thread is not None and self._connected,
                chip_temperature_c=self._stats.temperature_c,
                usb_speed=self._stats.usb_speed,
                link_mbps=self._link_mbps,
                frames_delivered=self._delivered,
                frames_dropped_device=self._gaps,
                reconnects=self._reconnects,
                last_error=self._last_error,
            )

    def factory_calibration(self) -> FactoryCalibration | None:
        if self._link is None and self._eeprom is None:
            self.connect()  # read once on connecting; kept after stop()
        eeprom = self._eeprom
        if eeprom is None:
            return None
        depth = self.plan.stereo.output_size if self.plan.stereo is not None else None
        cal = factory_calibration_from_eeprom(
            eeprom, self.plan.colour.socket, self.plan.colour.output_size, depth
        )
        stream = self._stream_K
        return with_stream_intrinsics(cal, stream[0], stream[1]) if stream is not None else cal

    # --- the reader thread
    def _run(self, sink: FrameSink) -> None:
        link = self._link
        while link is not None and not self._stop.is_set():
            why = self._stream(link, sink)
            if self._stop.is_set():
                return
            log.warning("%s: device lost (%s): reconnecting", self.camera_id, why)
            with self._lock:
                self._connected, self._last_error = False, f"device lost: {why}"
            link.close()
            link = self._reconnect()

    def _reconnect(self) -> Link | None:
        attempt = 0
        while not self._stop.wait(self._backoff[min(attempt, len(self._backoff) - 1)]):
            attempt += 1
            link = self._factory(self.plan)
            try:
                link.connect()
                link.build()
                link.start()
            except (DeviceError, RuntimeError) as e:
                log.info("%s: reconnect attempt %d failed: %s", self.camera_id, attempt, e)
                with self._lock:
                    self._last_error = f"reconnecting (attempt {attempt}): {e}"
                link.close()
                continue
            with self._lock:
                self._session += 1
                self._reconnects += 1
                self._connected, self._last_seq, self._stream_K = True, None, None
            self._link = link
            log.info("%s: reconnected (session %d)", self.camera_id, self._session)
            return link
        return None

    def _poll_stats(self, link: Link, last: tuple[float, int | None]) -> tuple[float, int | None]:
        now = time.monotonic()
        try:
            stats = link.stats()
        except RuntimeError as e:
            log.debug("%s: stats: %s", self.camera_id, e)
            return now, last[1]
        mbps = None
        if stats.bytes_read is not None and last[1] is not None and now > last[0]:
            mbps = (stats.bytes_read - last[1]) * 8e-6 / (now - last[0])
        if stats.temperature_c is not None and stats.temperature_c >= HOT_C:
            log.warning("%s: chip at %.0f C (OAKs shut down near 105 C): improve cooling", self.camera_id,
                        stats.temperature_c)  # fmt: skip
        with self._lock:
            self._stats, self._link_mbps = stats, mbps if mbps is not None else self._link_mbps
        return now, stats.bytes_read

    def _stream(self, link: Link, sink: FrameSink) -> str:
        """Delivers packets until stopped (returns "") or the device is lost (returns why)."""
        colour_q, depth_q = link.colour_queue, link.depth_queue
        if colour_q is None:
            return "no colour queue"
        pairer: SequencePairer[dai.EncodedFrame, dai.ImgFrame] = SequencePairer(depth_q is not None)
        h265 = self.plan.encoder.profile == "H265_MAIN"
        stats_at: tuple[float, int | None] = (0.0, None)
        wait = timedelta(seconds=POLL_S)
        queues = [colour_q] if depth_q is None else [colour_q, depth_q]
        while not self._stop.is_set():
            if time.monotonic() - stats_at[0] >= STATS_INTERVAL_S:
                stats_at = self._poll_stats(link, stats_at)
                if not link.alive():
                    return "device closed"
            ready: list[tuple[int, dai.EncodedFrame, dai.ImgFrame | None]] = []
            try:
                dai.MessageQueue.waitAny(queues, wait)  # wakes on a message; a closed queue raises below
                for c in colour_q.tryGetAll():
                    if isinstance(c, dai.EncodedFrame):
                        ready += pairer.colour(c.getSequenceNum(), c)
                for d in depth_q.tryGetAll() if depth_q is not None else ():
                    if isinstance(d, dai.ImgFrame):
                        ready += pairer.depth(d.getSequenceNum(), d)
            except (dai.MessageQueue.QueueException, RuntimeError) as e:
                return str(e) or type(e).__name__
            arrival = time.monotonic()
            for seq, colour, depth in ready:
                if self._stream_K is None:
                    self._note_stream_intrinsics(colour)
                try:
                    packet = packet_from_frames(
                        self.camera_id, colour, depth, h265=h265, session=self._session, arrival_host_s=arrival,
                        temperature_c=self._stats.temperature_c,
                    )  # fmt: skip
                except DeviceError as e:
                    if self._warn_gate.ready():
                        log.warning("%s: frame #%d skipped: %s", self.camera_id, seq, e)
                    continue
                with self._lock:
                    if self._last_seq is not None and seq > self._last_seq + 1:
                        self._gaps += seq - self._last_seq - 1
                    self._last_seq = seq
                    self._delivered += 1
                try:
                    sink(packet)
                except Exception:  # a sink bug must not kill the device path; it is logged with its traceback
                    if self._sink_gate.ready():
                        log.exception("%s: frame sink failed on #%d", self.camera_id, seq)
        return ""

    def _note_stream_intrinsics(self, frame: dai.EncodedFrame) -> None:
        try:
            t = frame.getTransformation()
            matrix: Any = t.getIntrinsicMatrix()  # type: ignore[no-untyped-call]  # untyped in the stub
            K = [[float(v) for v in row] for row in matrix]
            w, h = t.getSize()
        except (RuntimeError, TypeError, ValueError) as e:
            log.debug("%s: no stream intrinsics: %s", self.camera_id, e)
            K, w, h = [[0.0] * 3] * 3, 0, 0
        self._stream_K = (K, (int(w), int(h)))


class OakBackend:
    """Luxonis OAK devices over USB and PoE (implements ``rig.backends.base.CameraBackend``)."""

    name = "oak"

    def discover(self) -> list[DeviceInfo]:
        return discover_devices()

    def open(self, spec: CameraConfig) -> OakCamera:
        if not isinstance(spec, OakCameraConfig):
            raise DeviceError(
                f"{spec.id} is a '{spec.kind}' camera, not an OAK: use the '{spec.kind}' backend"
            )
        camera = OakCamera(spec)
        camera.connect()
        return camera

    def start_order(self, specs: Sequence[CameraConfig]) -> list[CameraConfig]:
        """FSYNC master first (Luxonis: "start master first, then slaves"), see ``oak_plan.start_order``."""
        return start_order(specs)
