"""Sync-set assembly: group the frames of all cameras that show the same instant.

- **Hardware sync**: a set is keyed exactly by trigger index (``TimedFrame.trigger_index``); its reference time
  is the pulse's rig time.
- **Software sync**: a set is a slot of a reference timeline, a grid of period ``1 / fps`` whose rate and phase
  follow the reference camera (default: the first camera): each frame joins the slot nearest to its mid-exposure
  rig time, so members lie within half a period (plus ``slip_hysteresis_ms``) of the slot. A camera keeps its
  slot run (previous slot + sequence step) until its phase leaves that band: then it *slips* one slot, the
  one-frame slip that free-running streams show every ~80 s with a 400 ppm rate difference. A faster camera then
  has one surplus frame (the farther of two for the same slot is dropped), a slower one leaves a slot empty.

Sets are emitted in key order, each when it is complete or has waited ``max_wait_s`` (host time since its first
frame arrived) and every older set is out; missing cameras are listed. Frames for a set already emitted are
*late* and dropped (counted). Memory is bounded by ``max_open_sets``. Per-set spread = max - min of the members'
mapped mid-exposure rig times, microseconds.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from rig.sync.assign import AssignedBatch, TimedFrame

logger = logging.getLogger(__name__)

SyncMode = Literal["hardware", "software"]


class SyncSetConfig(BaseModel):
    """How frames are grouped into sync sets."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    fps: float = Field(
        default=30.0, gt=0.0, description="Nominal frame rate (the trigger rate with hardware sync), Hz."
    )
    max_wait_s: float = Field(
        default=0.5,
        gt=0.0,
        description="How long a set waits for missing cameras after its first frame arrived, host seconds "
        "(cover a reconnected camera's bootstrap: ~8 frames).",
    )
    max_open_sets: int = Field(
        default=64,
        ge=2,
        description="Sets held open at most; beyond, the oldest is emitted (bounded memory).",
    )
    reference_camera: str | None = Field(
        default=None,
        description="Software sync: the camera whose frames the timeline follows; None: the first.",
    )
    slip_hysteresis_ms: float = Field(
        default=1.0,
        ge=0.0,
        description="Software sync: a camera keeps its slot run until its phase is this far beyond half a "
        "period, ms (one clean slip instead of flapping on clock-fit noise).",
    )
    period_smoothing: float = Field(
        default=0.05, gt=0.0, le=1.0, description="Software sync: smoothing factor of the timeline period."
    )


@dataclass(frozen=True, slots=True, eq=False)  # holds mappings: compared by identity
class SyncSet:
    """The frames of one instant: one per camera present, plus which are missing."""

    key: int  # trigger index (hardware sync) or timeline slot (software sync)
    mode: SyncMode
    t_ref_s: float  # rig time: the pulse (hardware) or the slot (software)
    frames: Mapping[str, TimedFrame]  # by camera id
    missing: tuple[str, ...]  # expected cameras without a frame
    spread_us: float  # max - min of the members' mid-exposure rig times
    timed_out: bool  # emitted incomplete, after waiting (or forced out)
    newest_keys: Mapping[str, int] = field(default_factory=dict)  # newest key each camera has delivered

    @property
    def complete(self) -> bool:
        return not self.missing


@dataclass(frozen=True, slots=True)
class AssemblerStats:
    """Counters of the assembler (frames it could not place)."""

    sets: int
    complete: int
    late: Mapping[str, int]  # frames for sets already emitted
    surplus: Mapping[str, int]  # second frames of a camera for one set (software-sync slips)
    unkeyed: Mapping[str, int]  # hardware sync frames without a trigger index
    open_sets: int


@dataclass(slots=True)
class _Open:
    key: int
    t_ref_s: float
    first_arrival_s: float
    frames: dict[str, TimedFrame]


class _Timeline:
    """Software sync: slots of period ``period_s`` whose rate (and phase) follow a reference camera."""

    def __init__(self, anchor_s: float, anchor_key: int, period_s: float, smoothing: float) -> None:
        self.anchor_s = anchor_s
        self.anchor_key = anchor_key
        self.period_s = period_s
        self.smoothing = smoothing
        self.lock_s = 0.0  # the reference camera's phase against the grid when it locked on
        self.ref_session: int | None = None
        self.ref_last: tuple[int, float] | None = None

    def slot(self, t_s: float) -> int:
        return self.anchor_key + round((t_s - self.anchor_s) / self.period_s)

    def time(self, key: int) -> float:
        return self.anchor_s + (key - self.anchor_key) * self.period_s

    def follow(self, t_s: float, key: int, session: int) -> None:
        """A reference-camera frame in slot ``key``: follow its rate; a new session locks on without a jump."""
        if session != self.ref_session:
            self.ref_session = session
            self.lock_s = t_s - self.time(key)
            self.ref_last = None
        if self.ref_last is not None and key > self.ref_last[0]:
            p = (t_s - self.ref_last[1]) / (key - self.ref_last[0])
            if abs(p / self.period_s - 1.0) < 0.01:
                self.period_s += self.smoothing * (p - self.period_s)
        self.anchor_s, self.anchor_key = t_s - self.lock_s, key
        self.ref_last = (key, t_s)


class SyncSetAssembler:
    """Assemble sync sets from timed frames of every camera (pushed in arrival order, across cameras)."""

    def __init__(
        self, camera_ids: Sequence[str], config: SyncSetConfig | None = None, mode: SyncMode = "hardware"
    ) -> None:
        if not camera_ids:
            raise ValueError("a sync-set assembler needs at least one camera id")
        self.config = config if config is not None else SyncSetConfig()
        self.expected: tuple[str, ...] = tuple(camera_ids)
        self.mode: SyncMode = mode
        ref = self.config.reference_camera
        if ref is not None and ref not in self.expected:
            raise ValueError(f"reference camera {ref!r} is not one of {list(self.expected)}")
        self.reference = ref if ref is not None else self.expected[0]
        self._open: dict[int, _Open] = {}
        self._last_key: int | None = None
        self._now = -math.inf
        self._newest: dict[str, int] = {}
        self._timeline: _Timeline | None = None
        self._waiting: list[TimedFrame] = []  # software sync, before the timeline exists
        self._track: dict[str, tuple[int, int, int]] = {}  # camera -> (session, sequence, slot)
        self._sets = self._complete = 0
        self._late: dict[str, int] = {}
        self._surplus: dict[str, int] = {}
        self._unkeyed: dict[str, int] = {}

    @property
    def period_s(self) -> float:
        return self._timeline.period_s if self._timeline is not None else 1.0 / self.config.fps

    # --- input --------------------------------------------------------------------------------------------

    def push(self, frame: TimedFrame) -> list[SyncSet]:
        """One frame; returns the sets that became ready."""
        self._now = max(self._now, frame.arrival_host_s)
        if self.mode == "hardware":
            if frame.trigger_index is None:
                self._unkeyed[frame.camera_id] = self._unkeyed.get(frame.camera_id, 0) + 1
            else:
                t_ref = frame.t_trigger_s if frame.t_trigger_s is not None else frame.t_mid_rig_s
                self._place(frame, frame.trigger_index, t_ref)
        else:
            self._push_software(frame)
        return self._emit_ready()

    def push_many(self, frames: Iterable[TimedFrame]) -> list[SyncSet]:
        out: list[SyncSet] = []
        for f in frames:
            out.extend(self.push(f))
        return out

    def push_batches(self, batches: Iterable[AssignedBatch]) -> list[SyncSet]:
        """Assigned batches of several cameras: their frames are merged in arrival order first."""
        frames = [f for b in batches for f in b.timed_frames()]
        frames.sort(key=lambda f: f.arrival_host_s)
        return self.push_many(frames)

    def poll(self, now_host_s: float) -> list[SyncSet]:
        """Emit sets that timed out by host time ``now_host_s`` (call when frames may have stopped)."""
        self._now = max(self._now, now_host_s)
        return self._emit_ready()

    def flush(self) -> list[SyncSet]:
        """Emit every open set now (end of a take, or a change of mode)."""
        if self._waiting:
            self._start_timeline(force=True)
        out: list[SyncSet] = []
        while self._open:
            out.append(self._emit(min(self._open), timed_out=True))
        return out

    def set_mode(self, mode: SyncMode) -> list[SyncSet]:
        """Switch hardware/software sync (e.g. trigger box lost); open sets are flushed first. Keys keep
        increasing across the switch."""
        if mode == self.mode:
            return []
        out = self.flush()
        self.mode = mode
        self._timeline = None
        self._track.clear()
        logger.info("sync sets now assembled by %s sync", mode)
        return out

    def set_expected(self, camera_ids: Sequence[str]) -> None:
        """Change the cameras a set waits for (e.g. drop a camera that is known to be gone)."""
        self.expected = tuple(camera_ids)

    # --- software sync ------------------------------------------------------------------------------------

    def _push_software(self, frame: TimedFrame) -> None:
        if self._timeline is None:
            self._waiting.append(frame)
            self._start_timeline(force=False)
            return
        self._place_software(frame)

    def _start_timeline(self, force: bool) -> None:
        refs = [f for f in self._waiting if f.camera_id == self.reference]
        waited = self._now - self._waiting[0].arrival_host_s >= self.config.max_wait_s
        if not refs and not waited and not force:
            return
        anchor = refs[0] if refs else min(self._waiting, key=lambda f: f.t_mid_rig_s)
        key0 = 0 if self._last_key is None else self._last_key + 1
        ahead = [f for f in self._waiting if f.t_mid_rig_s < anchor.t_mid_rig_s]
        if ahead:  # keep keys above those already emitted
            period = 1.0 / self.config.fps
            key0 += max(round((anchor.t_mid_rig_s - f.t_mid_rig_s) / period) for f in ahead)
        self._timeline = _Timeline(
            anchor.t_mid_rig_s, key0, 1.0 / self.config.fps, self.config.period_smoothing
        )
        logger.debug("software-sync timeline anchored on %s at %.6f s", anchor.camera_id, anchor.t_mid_rig_s)
        waiting, self._waiting = self._waiting, []
        for f in sorted(waiting, key=lambda f: f.arrival_host_s):
            self._place_software(f)

    def _place_software(self, frame: TimedFrame) -> None:
        tl = self._timeline
        assert tl is not None
        t = frame.t_mid_rig_s
        key = tl.slot(t)
        prev = self._track.get(frame.camera_id)
        if prev is not None and prev[0] == frame.session and frame.sequence > prev[1]:
            pred = prev[2] + (frame.sequence - prev[1])
            if abs(t - tl.time(pred)) <= 0.5 * tl.period_s + self.config.slip_hysteresis_ms * 1e-3:
                key = pred
        self._track[frame.camera_id] = (frame.session, frame.sequence, key)
        if frame.camera_id == self.reference:
            tl.follow(t, key, frame.session)
        self._place(frame, key, tl.time(key))

    # --- sets ---------------------------------------------------------------------------------------------

    def _place(self, frame: TimedFrame, key: int, t_ref_s: float) -> None:
        cam = frame.camera_id
        if self._last_key is not None and key <= self._last_key:
            self._late[cam] = self._late.get(cam, 0) + 1
            logger.debug("%s: frame for set %d arrived after the set was emitted", cam, key)
            return
        self._newest[cam] = max(self._newest.get(cam, key), key)
        o = self._open.get(key)
        if o is None:
            o = self._open[key] = _Open(key, t_ref_s, frame.arrival_host_s, {})
        old = o.frames.get(cam)
        if old is not None:
            self._surplus[cam] = self._surplus.get(cam, 0) + 1
            if abs(old.t_mid_rig_s - o.t_ref_s) <= abs(frame.t_mid_rig_s - o.t_ref_s):
                return
        o.frames[cam] = frame

    def _emit_ready(self) -> list[SyncSet]:
        if self._timeline is None and self._waiting:
            self._start_timeline(force=False)
        out: list[SyncSet] = []
        while self._open:
            key = min(self._open)
            o = self._open[key]
            complete = all(c in o.frames for c in self.expected)
            waited = self._now - o.first_arrival_s >= self.config.max_wait_s
            if complete or waited or len(self._open) > self.config.max_open_sets:
                out.append(self._emit(key, timed_out=not complete))
            else:
                break
        return out

    def _emit(self, key: int, timed_out: bool) -> SyncSet:
        o = self._open.pop(key)
        self._last_key = key
        mids = [f.t_mid_rig_s for f in o.frames.values()]
        spread = (max(mids) - min(mids)) * 1e6 if mids else math.nan
        missing = tuple(c for c in self.expected if c not in o.frames)
        self._sets += 1
        self._complete += not missing
        return SyncSet(
            key=key,
            mode=self.mode,
            t_ref_s=o.t_ref_s,
            frames=dict(sorted(o.frames.items())),
            missing=missing,
            spread_us=spread,
            timed_out=timed_out and bool(missing),
            newest_keys=dict(self._newest),
        )

    def stats(self) -> AssemblerStats:
        return AssemblerStats(
            sets=self._sets,
            complete=self._complete,
            late=dict(self._late),
            surplus=dict(self._surplus),
            unkeyed=dict(self._unkeyed),
            open_sets=len(self._open),
        )
