"""A simulated OAK-like RGB-D camera: clock, frame timing, link and faults around a frame source.

``SimDevice.schedule()`` says which frames reach the host and when (a pure, seeded function of the time window:
splitting a window into chunks gives the same frames); ``SimDevice.frames()`` renders them, offline and as fast
as possible, at each frame's true mid-exposure time. Real-time delivery of pre-rendered frames is
``rig.sim.replay``.
"""

from __future__ import annotations

import logging
import zlib
from collections.abc import Callable, Iterator
from typing import Literal

import cv2
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from rig.packets import FramePacket
from rig.sim.clock import ClockConfig, DeviceClock, HostClockSync, HostLink, LinkConfig
from rig.sim.faults import FaultConfig, FaultSchedule, Session
from rig.sim.timing import (
    FrameTiming,
    FrameTimings,
    PulseTrain,
    TimingConfig,
    TriggerSource,
    frame_timings,
    free_running_starts,
    triggered_starts,
)

logger = logging.getLogger(__name__)

U8 = npt.NDArray[np.uint8]
U16 = npt.NDArray[np.uint16]

#: A frame source: true rig time (s) -> (colour (H, W, 3) uint8 BGR, depth (h, w) uint16 millimetres).
RenderFn = Callable[[float], tuple[U8, U16]]


class SimDeviceConfig(BaseModel):
    """Everything about one simulated camera except its identity and pose (embedded in a rig's camera entry)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    seed: int | None = Field(
        default=None, description="Seed of all the device's randomness; None: derived from the camera id."
    )
    stream_start_s: float = Field(
        default=0.0, description="Rig time at which the device's pipeline starts streaming, seconds."
    )
    clock: ClockConfig = Field(
        default_factory=ClockConfig, description="The device clock and host time-sync."
    )
    link: LinkConfig = Field(default_factory=LinkConfig, description="Device-to-host latency.")
    timing: TimingConfig = Field(
        default_factory=TimingConfig, description="Exposure, readout and timestamps."
    )
    faults: FaultConfig = Field(default_factory=FaultConfig, description="Drops, disconnects and stalls.")
    colour_encoding: Literal["raw", "jpeg"] = Field(
        default="raw",
        description="Offline packets carry raw BGR colour or JPEG bytes (replay always uses JPEG).",
    )
    jpeg_quality: int = Field(default=90, ge=1, le=100, description="JPEG quality when colour is encoded.")
    report_trigger_index: bool = Field(
        default=True,
        description="Packets carry the true FSYNC pulse index, as a backend that has matched frames to pulses; "
        "False leaves it None, as raw OAK frames, for testing the rig's own matching (gt keeps the truth).",
    )


def encode_jpeg(colour_bgr: U8, quality: int = 90) -> bytes:
    """JPEG bytes of a (H, W, 3) uint8 BGR image."""
    ok, buf = cv2.imencode(".jpg", colour_bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"JPEG encoding failed for an image of shape {colour_bgr.shape}")
    return bytes(buf.tobytes())


def check_frame(colour_bgr: npt.NDArray[np.generic], depth_mm: npt.NDArray[np.generic]) -> None:
    """Raises ``TypeError`` unless a frame source returned (H, W, 3) uint8 colour and (h, w) uint16 depth."""
    if colour_bgr.dtype != np.uint8 or colour_bgr.ndim != 3 or colour_bgr.shape[2] != 3:
        raise TypeError(
            f"render_fn colour must be (H, W, 3) uint8, got {colour_bgr.shape} {colour_bgr.dtype}"
        )
    if depth_mm.dtype != np.uint16 or depth_mm.ndim != 2:
        raise TypeError(f"render_fn depth must be (h, w) uint16 mm, got {depth_mm.shape} {depth_mm.dtype}")


def as_trigger_source(triggers: TriggerSource | npt.ArrayLike | None) -> TriggerSource | None:
    """None (free-running), a trigger source, or an array of pulse times (pulse i has index i)."""
    if triggers is None or isinstance(triggers, TriggerSource):
        return triggers
    return PulseTrain(np.asarray(triggers, dtype=np.float64))


class SimDevice:
    """A simulated OAK-like RGB-D camera.

    ``render_fn`` is only needed by ``frames()``; ``schedule()`` and the real-time replay work without it.
    """

    def __init__(
        self, camera_id: str, config: SimDeviceConfig | None = None, render_fn: RenderFn | None = None
    ):
        self.camera_id = camera_id
        self.config = config if config is not None else SimDeviceConfig()
        self.render_fn = render_fn
        self.seed = self.config.seed if self.config.seed is not None else zlib.crc32(camera_id.encode())
        self.clock = DeviceClock.from_config(self.config.clock, self.seed)
        self.link = HostLink(self.config.link, self.seed)
        self.faults = FaultSchedule(self.config.faults)

    def __repr__(self) -> str:
        return f"SimDevice({self.camera_id!r}, seed={self.seed})"

    # --- clocks -------------------------------------------------------------------------------------------

    def sessions(self) -> tuple[Session, ...]:
        """The device's pipeline sessions under the current faults (a new one after each disconnect)."""
        return self.faults.plan().sessions(self.config.stream_start_s)

    def session_clock(self, session: Session) -> DeviceClock:
        """The device clock during a session: the boot clock in session 0, restarted from 0 after a reconnect."""
        return self.clock if session.index == 0 else self.clock.restarted(session.start_s)

    def session_sync(self, session: Session) -> HostClockSync:
        """The host's time-sync of a session, started at the session's start."""
        return HostClockSync.from_config(
            self.session_clock(session), self.config.clock, session.start_s, self.seed, session.index
        )

    # --- faults -------------------------------------------------------------------------------------------

    def inject_disconnect(self, at_s: float, duration_s: float) -> None:
        """Disconnect at rig time ``at_s`` for ``duration_s`` (frames not yet on the host are lost)."""
        logger.info("%s: disconnect at %.3f s for %.3f s", self.camera_id, at_s, duration_s)
        self.faults.inject_disconnect(at_s, duration_s)

    def inject_stall(self, at_s: float, duration_s: float) -> None:
        """Stall the link at rig time ``at_s`` for ``duration_s``."""
        logger.info("%s: stall at %.3f s for %.3f s", self.camera_id, at_s, duration_s)
        self.faults.inject_stall(at_s, duration_s)

    # --- timing -------------------------------------------------------------------------------------------

    def lookback_s(self) -> float:
        """How far before a window frames can still influence it (latency, queueing, a stall's burst)."""
        t = self.config.timing
        trig = (t.trigger_latency_us + 2.5 * t.trigger_jitter_us) * 1e-6
        burst = (self.config.faults.device_queue_frames + 1) * self.link.transfer_s
        return trig + t.capture_span_s + self.link.max_latency_s() + burst + 2.0 / t.fps + 0.05

    def schedule(
        self, t_start_s: float, t_end_s: float, triggers: TriggerSource | npt.ArrayLike | None = None
    ) -> FrameTimings:
        """Timing of the frames whose exposure starts in ``[t_start_s, t_end_s)`` and that reach the host.

        ``triggers``: None for free-running, a ``TriggerSource`` or pulse times (true seconds) for FSYNC. Frames
        come in arrival order (which is capture order for one device), with faults applied.
        """
        trig = as_trigger_source(triggers)
        plan = self.faults.plan()
        margin = self.lookback_s()
        lo, hi = t_start_s - margin, t_end_s
        changed = True
        while changed:  # a stall near the window pulls its whole window (and its lookback) in
            changed = False
            for w in plan.stalls:
                if w.start_s - margin < hi and w.end_s + margin > lo:
                    new_lo, new_hi = min(lo, w.start_s - margin), max(hi, w.end_s)
                    if (new_lo, new_hi) != (lo, hi):
                        lo, hi, changed = new_lo, new_hi, True
        parts: list[FrameTimings] = []
        for session in plan.sessions(self.config.stream_start_s):
            s_lo, s_hi = max(lo, session.start_s), min(hi, session.end_s)
            if s_hi <= s_lo:
                continue
            ft = self._session_timings(session, s_lo, s_hi, trig)
            if len(ft) == 0:
                continue
            ft = ft.select(~plan.dropped(self.seed, session.index, ft.sequence))
            arrival, kept, burst = plan.deliver(ft.arrival_host_s, session, self.link.transfer_s)
            ft = ft.with_arrival(arrival, burst)
            in_window = (ft.t_exposure_start_s >= t_start_s) & (ft.t_exposure_start_s < t_end_s)
            parts.append(ft.select(kept & in_window))
        return FrameTimings.concatenate(parts)

    def _session_timings(
        self, session: Session, lo: float, hi: float, trig: TriggerSource | None
    ) -> FrameTimings:
        timing = self.config.timing
        clock = self.session_clock(session)
        if trig is None:
            seq, t0 = free_running_starts(clock, timing, session.start_s, lo, hi)
            idx: npt.NDArray[np.int64] | None = None
            t_trig: npt.NDArray[np.float64] | None = None
        else:
            lead = (timing.trigger_latency_us + 2.5 * timing.trigger_jitter_us) * 1e-6
            idx, t_trig = trig.pulses(max(lo - lead, session.start_s), hi)
            t0 = triggered_starts(idx, t_trig, timing, self.seed)
            keep = (t0 >= lo) & (t0 < hi)
            idx, t_trig, t0 = idx[keep], t_trig[keep], t0[keep]
            seq = idx - trig.first_index_at_or_after(session.start_s)
        return frame_timings(
            session=session.index,
            sequence=seq,
            t_exposure_start_s=t0,
            trigger_index=idx,
            t_trigger_s=t_trig,
            config=timing,
            clock=clock,
            sync=self.session_sync(session),
            latency_s=self.link.latency_s(session.index, seq),
        )

    # --- packets ------------------------------------------------------------------------------------------

    def make_packet(
        self,
        timing: FrameTiming,
        depth_mm: U16,
        colour_bgr: U8 | None = None,
        colour_jpeg: bytes | None = None,
    ) -> FramePacket:
        """A packet for a frame with the given timing and pixels (exactly one of the colour forms)."""
        if (colour_bgr is None) == (colour_jpeg is None):
            raise ValueError("give exactly one of colour_bgr and colour_jpeg")
        return FramePacket(
            camera_id=self.camera_id,
            sequence=timing.sequence,
            trigger_index=timing.trigger_index if self.config.report_trigger_index else None,
            device_ts_s=timing.device_ts_s,
            host_ts_s=timing.host_ts_s,
            arrival_host_s=timing.arrival_host_s,
            t_exposure_mid_true_s=timing.t_exposure_mid_s,
            exposure_us=timing.exposure_us,
            depth_mm=depth_mm,
            colour_bgr=colour_bgr,
            colour_jpeg=colour_jpeg,
            gt=timing,
            session=timing.session,
        )

    def frames(
        self, t_start_s: float, t_end_s: float, trigger_times: TriggerSource | npt.ArrayLike | None = None
    ) -> Iterator[FramePacket]:
        """Offline: render and yield, as fast as possible, the packets of frames exposed in the window.

        Each frame is rendered at its true mid-exposure time; packets come in arrival order. Deterministic.
        """
        if self.render_fn is None:
            raise ValueError(f"{self.camera_id}: frames() needs a render_fn; pass one to SimDevice(...)")
        timings = self.schedule(t_start_s, t_end_s, trigger_times)
        logger.debug("%s: %d frames in [%.3f, %.3f) s", self.camera_id, len(timings), t_start_s, t_end_s)
        for i in range(len(timings)):
            rec = timings.record(i)
            colour, depth = self.render_fn(rec.t_exposure_mid_s)
            check_frame(colour, depth)
            if self.config.colour_encoding == "jpeg":
                yield self.make_packet(rec, depth, colour_jpeg=encode_jpeg(colour, self.config.jpeg_quality))
            else:
                yield self.make_packet(rec, depth, colour_bgr=colour)
