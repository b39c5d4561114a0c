"""A whole simulated rig: the world, one SimDevice per camera with its clock, timing and faults, the trigger.

``SimRig.from_config(rig)`` is what a user rehearsing a rig gets: ``packets(t0, t1)`` renders every camera's
frames offline (as fast as the CPU allows), in exposure order so that hardware-synced cameras share one
snapshot of the world per trigger; ``replay(...)`` streams a pre-rendered clip of every camera in real time
through the same timing model (what the daemon's sim backend uses to run at full rate).
"""

from __future__ import annotations

import logging
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rig.config import RigConfig, SimCameraConfig
from rig.packets import FramePacket
from rig.sim.build import build_world
from rig.sim.device import RenderFn, SimDevice, SimDeviceConfig, encode_jpeg
from rig.sim.replay import Clip, RealtimeReplay
from rig.sim.sensor import U8, U16
from rig.sim.timing import FrameTiming, PeriodicTrigger, TimingConfig, TriggerSource
from rig.sim.world import World

log = logging.getLogger(__name__)


def device_config(cam: SimCameraConfig, rig_seed: int, trigger_rate_hz: float | None) -> SimDeviceConfig:
    """The time side of a simulated camera, from its rig-config entry."""
    fps = trigger_rate_hz if trigger_rate_hz is not None else cam.fps
    timing = TimingConfig(
        fps=fps,
        frame_period_error_ppm=cam.timing.frame_period_error_ppm,
        exposure_us=float(cam.exposure.exposure_us),
        readout_ms=cam.timing.readout_ms,
        shutter=cam.timing.shutter,
        trigger_latency_us=cam.timing.trigger_latency_us,
        trigger_jitter_us=cam.timing.trigger_jitter_us,
        timestamp_offset=cam.timing.timestamp_offset,
    )
    return SimDeviceConfig(
        seed=zlib.crc32(f"{rig_seed}/{cam.id}".encode()),
        stream_start_s=cam.timing.stream_start_s,
        clock=cam.clock,
        link=cam.link,
        timing=timing,
        faults=cam.faults,
        colour_encoding="jpeg" if cam.colour.encoding == "mjpeg" else "raw",
        jpeg_quality=cam.colour.jpeg_quality,
    )


@dataclass
class SimRig:
    """The simulated world plus its devices and trigger, built from one rig config."""

    config: RigConfig
    world: World
    devices: dict[str, SimDevice]
    trigger: TriggerSource | None  # None: free running, software sync only

    @classmethod
    def from_config(cls, rig: RigConfig, base_dir: Path | None = None) -> SimRig:
        world = build_world(rig, base_dir)
        box = rig.trigger_box if rig.trigger_box is not None and rig.trigger_box.enabled else None
        trigger = PeriodicTrigger(box.rate_hz) if box is not None else None
        devices: dict[str, SimDevice] = {}
        for cam in rig.cameras:
            if not isinstance(cam, SimCameraConfig):
                continue
            synced = box is not None and cam.sync_role == "input"
            cfg = device_config(cam, rig.sim.seed, box.rate_hz if synced and box is not None else None)
            devices[cam.id] = SimDevice(cam.id, cfg, render_fn=cls._render_fn(world, cam.id))
        return cls(rig, world, devices, trigger)

    @staticmethod
    def _render_fn(world: World, camera_id: str) -> RenderFn:
        def render(t_s: float) -> tuple[U8, U16]:
            frame = world.render_camera(camera_id, t_s)
            depth = frame.depth_mm
            if depth is None:  # depth disabled: deliver an all-invalid map of the configured size
                h, w = world.camera(camera_id).depth_camera.height, world.camera(camera_id).depth_camera.width
                depth = np.zeros((h, w), dtype=np.uint16)
            return frame.colour_bgr, depth

        return render

    def triggers_for(self, camera_id: str) -> TriggerSource | None:
        cam = self.config.camera(camera_id)
        return self.trigger if self.trigger is not None and cam.sync_role == "input" else None

    def packets(self, t_start_s: float, t_end_s: float) -> Iterator[FramePacket]:
        """Every camera's packets for frames exposed in ``[t_start_s, t_end_s)``, rendered offline.

        Yields in true exposure order across cameras (frames of one trigger together), faults applied.
        """
        plan: list[tuple[float, str, FrameTiming]] = []
        for cam_id, dev in self.devices.items():
            timings = dev.schedule(t_start_s, t_end_s, self.triggers_for(cam_id))
            plan.extend(
                (float(timings.t_exposure_mid_s[i]), cam_id, timings.record(i)) for i in range(len(timings))
            )
        plan.sort(key=lambda item: (item[0], item[1]))
        for t_mid, cam_id, rec in plan:
            dev = self.devices[cam_id]
            assert dev.render_fn is not None
            colour, depth = dev.render_fn(t_mid)
            if dev.config.colour_encoding == "jpeg":
                yield dev.make_packet(rec, depth, colour_jpeg=encode_jpeg(colour, dev.config.jpeg_quality))
            else:
                yield dev.make_packet(rec, depth, colour_bgr=colour)

    def clip_plan(self, n_frames: int, fps: float) -> tuple[list[float], list[int]]:
        """What a live clip shows: the world times to render and, per replayed frame, which render.

        Normally ``n_frames`` consecutive instants. With a carried calibration board the clip is a time-lapse
        of the operator instead (a live clip of a few seconds would show a handful of poses): each of the first
        ``n_frames`` poses the operator reaches is held for 0.7 s, then the board jumps to the next, so the rig
        sees as many distinct board poses as a real session would (the first frames after a jump differ from
        the last ones before it: to a detector, the board moved).
        """
        from rig.sim.board import CalibrationBoard, CarriedBoardMotion

        boards = [
            o
            for o in self.world.objects
            if isinstance(o, CalibrationBoard) and isinstance(o.motion, CarriedBoardMotion)
        ]
        if not boards:
            return [i / fps for i in range(n_frames)], list(range(n_frames))
        traj = boards[0].trajectory
        moved = np.ones(len(traj.times_s), dtype=bool)  # a hold repeats its keyframe: keep the pose once
        moved[1:] = np.linalg.norm(np.diff(traj.positions_m, axis=0), axis=1) > 1e-9
        keys = np.asarray(traj.times_s, dtype=np.float64)[moved][:n_frames]
        hold = max(1, round(0.7 * fps))
        return [float(t) for t in keys], [k for k in range(len(keys)) for _ in range(hold)]

    def render_clips(
        self,
        n_frames: int,
        fps: float | None = None,
        jpeg_quality: int = 90,
        camera_ids: list[str] | None = None,
        progress: Callable[[int, int], None] | None = None,
    ) -> dict[str, Clip]:
        """Pre-renders every camera's live clip (see ``clip_plan``; the clip loops).

        All cameras are rendered instant by instant, so each instant's world is posed and traced once.
        ``progress(done, total)`` hears 0 before the first instant, then every instant rendered.
        """
        rate = fps or (
            self.config.trigger_box.rate_hz if self.config.trigger_box else self.config.cameras[0].fps
        )
        ids = list(self.devices) if camera_ids is None else camera_ids
        times, order = self.clip_plan(n_frames, rate)
        jpegs: dict[str, list[bytes]] = {c: [] for c in ids}
        depths: dict[str, list[U16]] = {c: [] for c in ids}
        if progress is not None:
            progress(0, len(times))
        for done, t in enumerate(times, start=1):
            frames, _ = self.world.render(t, ids)
            for cam_id, f in frames.items():
                jpegs[cam_id].append(encode_jpeg(f.colour_bgr, jpeg_quality))
                depth = np.array(
                    f.depth_mm if f.depth_mm is not None else np.zeros((1, 1), np.uint16), copy=True
                )
                depth.flags.writeable = False
                depths[cam_id].append(depth)
            if progress is not None:
                progress(done, len(times))
        return {
            c: Clip(0.0, rate, tuple(jpegs[c][i] for i in order), tuple(depths[c][i] for i in order))
            for c in ids
        }

    def replay(self, clips: dict[str, Clip], sink: Callable[[FramePacket], None]) -> RealtimeReplay:
        """A real-time replay of pre-rendered clips through every device's timing model (call .start())."""
        return RealtimeReplay(list(self.devices.values()), clips, sink, triggers=self.trigger)
