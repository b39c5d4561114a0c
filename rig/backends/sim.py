"""The simulated OAK backend: cameras of the simulated world, streaming in real time.

Rendering 1280x800 frames takes ~0.2 s per camera on 2 cores, so each camera pre-renders a short clip once
(cached on disk, keyed by everything that shapes the images) and replays it through its device model: clock,
exposure and readout timing, host latency, faults, and the trigger (FSYNC pulses at the trigger box's rate
from the rig epoch) when the rig is hardware-synced.

Time: the rig clock is ``time.monotonic() - epoch``; every process of the daemon shares the epoch, so packets
from separate camera workers are on one clock.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from capture.manifest import atomic_write
from rig.backends.base import CameraHealth, DeviceInfo, FactoryCalibration, FrameSink
from rig.config import CameraConfig, RigConfig, SimCameraConfig
from rig.errors import DeviceError
from rig.packets import FramePacket
from rig.sim.body import anny_model
from rig.sim.device import SimDevice
from rig.sim.replay import Clip, RealtimeReplay
from rig.sim.rigsim import SimRig, device_config
from rig.sim.timing import PeriodicTrigger
from rig.sim.world import SimCameraHead

log = logging.getLogger(__name__)

DEFAULT_CLIP_FRAMES = 8
#: test and rehearsal knob: seconds added to every clip frame rendered, as on a loaded machine (a first start
#: that takes minutes, in seconds of CPU)
RENDER_DELAY_ENV = "RIGCAP_SIM_RENDER_DELAY_S"

#: what a camera is preparing: ``(phase, done, total)``, e.g. ("rendering clip", 5, 8); counts are None for a
#: phase without steps ("building the body model")
Progress = Callable[[str, int | None, int | None], None]


def _no_progress(phase: str, done: int | None = None, total: int | None = None) -> None:
    pass


def clip_cache_dir() -> Path:
    base = os.environ.get("RIGCAP_CACHE") or os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "rigcap" / "sim-clips"


def _clip_key(rig: RigConfig, camera_id: str, n_frames: int, fps: float) -> str:
    cam = rig.camera(camera_id)
    payload = {
        "sim": rig.sim.model_dump(mode="json"),
        "camera": cam.model_dump(
            mode="json", include={"colour", "depth", "exposure", "pose", "lens", "stereo"}
        ),
        "n": n_frames,
        "fps": fps,
        "v": 2,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:24]


def clip_path(rig: RigConfig, camera_id: str, n_frames: int, fps: float) -> Path:
    """Where the camera's clip is cached; named by content only, so cameras that see the same thing (a
    benchmark's copies) share one clip."""
    return clip_cache_dir() / f"clip-{_clip_key(rig, camera_id, n_frames, fps)}.npz"


def load_or_render_clip(
    rig: RigConfig,
    make_sim: Callable[[], SimRig],
    camera_id: str,
    n_frames: int,
    fps: float,
    progress: Progress = _no_progress,
) -> Clip:
    """The camera's clip from the on-disk cache, or rendered (and cached atomically) if absent.

    ``make_sim`` builds the world only when a clip must be rendered (loading the body model costs seconds).
    ``progress`` hears each phase and every rendered frame ("rendering clip", done, total). The clip is cached
    the moment its last frame is rendered, before anything else happens, so a worker that dies later (or is
    killed) never renders it again.
    """
    path = clip_path(rig, camera_id, n_frames, fps)
    if path.is_file():
        progress("loading clip", None, None)
        try:
            with np.load(path, allow_pickle=False) as data:
                order = [int(i) for i in data["order"]]
                n_unique = max(order) + 1
                jpegs = [bytes(data[f"jpeg{i}"].tobytes()) for i in range(n_unique)]
                depths = [np.ascontiguousarray(data[f"depth{i}"]) for i in range(n_unique)]
            for d in depths:
                d.flags.writeable = False
            return Clip(0.0, fps, tuple(jpegs[i] for i in order), tuple(depths[i] for i in order))
        except (OSError, KeyError, ValueError) as e:
            log.warning("clip cache %s unreadable (%s): rendering again", path, e)
    sim = make_sim()
    delay_s = float(os.environ.get(RENDER_DELAY_ENV) or 0.0)

    def rendered(done: int, total: int) -> None:
        if done > 0 and delay_s > 0:
            time.sleep(delay_s)
        progress("rendering clip", done, total)

    t0 = time.monotonic()
    clip = sim.render_clips(n_frames, fps=fps, camera_ids=[camera_id], progress=rendered)[camera_id]
    log.info("rendered %d-frame clip for %s in %.1f s", len(clip), camera_id, time.monotonic() - t0)
    progress("caching clip", None, None)
    _save_clip(path, clip)
    return clip


def warm_clips(
    rig: RigConfig,
    n_frames: int = DEFAULT_CLIP_FRAMES,
    base_dir: Path | None = None,
    progress: Progress = _no_progress,
) -> list[str]:
    """Renders and caches the clip of every simulated camera of ``rig`` not cached yet, as its daemon's
    workers would on a first start (``scripts/setup.sh`` does it once), but building the world once and
    posing each instant once for all cameras. Returns the cameras rendered: none (and no world built) when
    every clip is cached already."""
    backend = SimBackend(rig, clip_frames=n_frames, base_dir=base_dir, progress=progress)
    by_rate: dict[float, list[str]] = {}
    for spec in rig.cameras:
        if isinstance(spec, SimCameraConfig):
            rate = backend.open(spec).rate_hz
            if not clip_path(rig, spec.id, n_frames, rate).is_file():
                by_rate.setdefault(rate, []).append(spec.id)
    for rate, ids in by_rate.items():
        clips = backend.sim.render_clips(
            n_frames, fps=rate, camera_ids=ids, progress=lambda d, t: progress("rendering clips", d, t)
        )
        for cam_id in ids:
            _save_clip(clip_path(rig, cam_id, n_frames, rate), clips[cam_id])
    return [c for ids in by_rate.values() for c in ids]


def _save_clip(path: Path, clip: Clip) -> None:
    """Writes a clip atomically (temp file, fsync, rename): a reader sees the whole clip or none."""
    path.parent.mkdir(parents=True, exist_ok=True)
    # repeated frames (a time-lapse clip's holds) are the same objects: store each once, plus the order
    unique: dict[int, int] = {}
    order = [unique.setdefault(id(j), len(unique)) for j in clip.colour_jpeg]
    arrays: dict[str, np.ndarray] = {"order": np.asarray(order, dtype=np.int32)}
    for i, (j, d) in enumerate(zip(clip.colour_jpeg, clip.depth_mm, strict=True)):
        arrays.setdefault(f"jpeg{order[i]}", np.frombuffer(j, dtype=np.uint8))
        arrays.setdefault(f"depth{order[i]}", d)
    atomic_write(path, lambda fh: np.savez(fh, **arrays))  # type: ignore[arg-type]


class SimCamera:
    """One simulated camera streaming in real time (implements ``rig.backends.base.Camera``)."""

    def __init__(self, backend: SimBackend, spec: SimCameraConfig) -> None:
        self.camera_id = spec.id
        self.spec = spec
        self._backend = backend
        self._rig = backend.rig
        self._epoch = backend.epoch
        self._clip_frames = backend.clip_frames
        self._replay: RealtimeReplay | None = None
        self._lock = threading.Lock()
        self._delivered = 0
        self._last_seq: int | None = None
        self._gaps = 0
        self._reconnects = 0
        self._session = -1
        self._clip: Clip | None = None

    @property
    def rate_hz(self) -> float:
        box = self._rig.trigger_box
        return box.rate_hz if box is not None and box.enabled else self.spec.fps

    def configure(self) -> None:
        self._clip = load_or_render_clip(
            self._rig,
            lambda: self._backend.sim,
            self.camera_id,
            self._clip_frames,
            self.rate_hz,
            self._backend.progress,
        )

    def start(self, sink: FrameSink) -> None:
        if self._clip is None:
            self.configure()
        assert self._clip is not None
        now_rig = time.monotonic() - self._epoch
        box = self._rig.trigger_box
        synced = box is not None and box.enabled and self.spec.sync_role == "input"
        cfg = device_config(self.spec, self._rig.sim.seed, box.rate_hz if synced and box else None)
        # a (re)started pipeline: sequence numbers and the device clock session start now
        cfg = cfg.model_copy(update={"stream_start_s": now_rig})
        device = SimDevice(self.camera_id, cfg)
        trigger = None
        if synced and box is not None:
            t0, period = self._backend.trigger or (0.0, 1.0 / box.rate_hz)
            trigger = PeriodicTrigger(1.0 / period, t0_s=t0)

        def counted(packet: FramePacket) -> None:
            with self._lock:
                self._delivered += 1
                if packet.session != self._session:
                    if self._session >= 0:
                        self._reconnects += 1
                    self._session = packet.session
                    self._last_seq = None
                if self._last_seq is not None and packet.sequence > self._last_seq + 1:
                    self._gaps += packet.sequence - self._last_seq - 1
                self._last_seq = packet.sequence
            sink(packet)

        self._replay = RealtimeReplay(
            [device], {self.camera_id: self._clip}, counted, triggers=trigger, t_start_s=now_rig
        )
        self._replay.start()

    def stop(self) -> None:
        replay, self._replay = self._replay, None
        if replay is not None:
            replay.stop()

    def inject_disconnect(self, duration_s: float) -> None:
        if self._replay is None:
            raise DeviceError(f"{self.camera_id} is not streaming: start the stream before injecting faults")
        self._replay.inject_disconnect(self.camera_id, duration_s)

    def inject_stall(self, duration_s: float) -> None:
        if self._replay is None:
            raise DeviceError(f"{self.camera_id} is not streaming: start the stream before injecting faults")
        self._replay.inject_stall(self.camera_id, duration_s)

    def health(self) -> CameraHealth:
        with self._lock:
            return CameraHealth(
                connected=True,
                streaming=self._replay is not None,
                chip_temperature_c=42.0,
                usb_speed="SUPER",
                frames_delivered=self._delivered,
                frames_dropped_device=self._gaps,
                reconnects=self._reconnects,
            )

    def factory_calibration(self) -> FactoryCalibration | None:
        head = SimCameraHead.from_config(self.spec, 0)
        return FactoryCalibration(head.colour_camera, head.depth_camera, head.baseline_m, "simulated (exact)")


class SimBackend:
    """Simulated OAK-like cameras of ``rig.sim`` (implements ``rig.backends.base.CameraBackend``)."""

    name = "sim"

    def __init__(
        self,
        rig: RigConfig,
        epoch_monotonic: float | None = None,
        clip_frames: int = DEFAULT_CLIP_FRAMES,
        base_dir: Path | None = None,
        trigger: tuple[float, float] | None = None,
        progress: Progress = _no_progress,
    ) -> None:
        self.rig = rig
        #: the trigger box's pulse train (rig time of pulse 0, period), when the daemon runs the emulator
        self.trigger = trigger
        #: hears what a camera is preparing (building the body model and the world, rendering its clip)
        self.progress = progress
        self.epoch = time.monotonic() if epoch_monotonic is None else epoch_monotonic
        self.clip_frames = clip_frames
        self._sim: SimRig | None = None
        self._base_dir = base_dir

    @property
    def sim(self) -> SimRig:
        if self._sim is None:
            if any(s.kind == "anny" for s in self.rig.sim.subjects):
                # the slow part of a first start (minutes while anny builds its cache): a phase of its own
                anny_model(lambda phase: self.progress(phase, None, None))
            self.progress("building the simulated world", None, None)
            self._sim = SimRig.from_config(self.rig, self._base_dir)
        return self._sim

    def discover(self) -> list[DeviceInfo]:
        return [
            DeviceInfo("sim", c.device_id or f"SIM-{c.id}", "sim", "sim", "available", {"camera": c.id})
            for c in self.rig.cameras
            if isinstance(c, SimCameraConfig)
        ]

    def open(self, spec: CameraConfig) -> SimCamera:
        if not isinstance(spec, SimCameraConfig):
            raise DeviceError(f"{spec.id} is a '{spec.kind}' camera, not a simulated one")
        return SimCamera(self, spec)

    def start_order(self, specs: Sequence[CameraConfig]) -> list[CameraConfig]:
        # simulated FSYNC has no electrical start-up order; follow the OAK rule (master first) anyway
        return sorted(specs, key=lambda c: 0 if c.sync_role == "output" else 1)
