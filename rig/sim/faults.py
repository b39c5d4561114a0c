"""Faults of a simulated OAK-like camera, seeded and scheduled: dropped frames, disconnects, stalls.

What each fault does (modelled on how an OAK behaves through depthai):

- **Dropped frame**: the device loses a frame (pool full, encoder busy, USB error). It never reaches the host
  and its sequence number is skipped, so drops show as gaps in ``sequence``. Random (a rate, keyed by session
  and sequence) or explicit sequence numbers (applied in every pipeline session).
- **Disconnect** at ``at_s`` for ``duration_s``: frames not yet on the host at ``at_s`` are lost and none are
  captured until ``at_s + duration_s``. A real OAK that comes back has rebooted: its pipeline restarts, so the
  sequence restarts at 0, and its device clock restarts from 0 (a new *session*; the host time-sync starts over
  too). The simulator starts the new session exactly at ``at_s + duration_s``: on hardware, re-enumeration,
  firmware boot and pipeline start take a few seconds, so include them in ``duration_s``.
- **Stall** at ``at_s`` for ``duration_s``: the device keeps capturing but nothing reaches the host (a USB hiccup,
  a host that stops reading). OAK output queues are bounded and non-blocking, so only the newest
  ``device_queue_frames`` frames survive; they arrive in a burst at the end of the stall, ``transfer_ms`` apart,
  with their true (old) timestamps, and the frames behind them queue up after the burst. Older ones are lost
  without a sequence gap being visible until the burst arrives.

Disconnect windows that overlap are merged; one that ends before the stream starts is ignored.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from rig.sim.clock import Stream, keyed_uniform

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
B = npt.NDArray[np.bool_]


class FaultWindowConfig(BaseModel):
    """A fault from ``at_s`` (true rig seconds) lasting ``duration_s``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    at_s: float = Field(description="Start of the fault, rig seconds.")
    duration_s: float = Field(gt=0.0, description="How long it lasts, seconds.")


class FaultConfig(BaseModel):
    """Faults a simulated camera suffers; everything random is drawn from the device seed."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    drop_rate: float = Field(
        default=0.0,
        ge=0.0,
        lt=1.0,
        description="Chance that any one frame is dropped on the device (0: none).",
    )
    drop_sequences: tuple[int, ...] = Field(
        default=(), description="Sequence numbers that are always dropped (in every pipeline session)."
    )
    disconnects: tuple[FaultWindowConfig, ...] = Field(
        default=(),
        description="Disconnects: no frames during the window; the device comes back rebooted (sequence and "
        "device clock restart from 0).",
    )
    stalls: tuple[FaultWindowConfig, ...] = Field(
        default=(),
        description="Stalls: no frames arrive during the window; then the newest device_queue_frames captured "
        "during it arrive in a burst and the older ones are lost.",
    )
    device_queue_frames: int = Field(
        default=4,
        ge=0,
        description="Frames the device's bounded, non-blocking output queue holds during a stall.",
    )


@dataclass(frozen=True, slots=True)
class Window:
    """A time window ``[start_s, end_s)``, true rig seconds."""

    start_s: float
    end_s: float


@dataclass(frozen=True, slots=True)
class Session:
    """One pipeline session of a device: from (re)start to the next disconnect (``end_s`` may be inf)."""

    index: int
    start_s: float
    end_s: float


def fifo_arrivals(nominal_s: F64, transfer_s: float) -> F64:
    """Arrival times on an in-order link: each frame arrives no earlier than its nominal time and at least
    ``transfer_s`` after the frame before it (frames in capture order)."""
    n = nominal_s.size
    if n == 0:
        return nominal_s.copy()
    k = np.arange(n, dtype=np.int64)
    v = nominal_s - k * transfer_s
    # Frames not held up by any earlier one (within 1 ns, so that rounding never picks a different leader).
    leader = v >= np.maximum.accumulate(v) - 1e-9
    j = np.maximum.accumulate(np.where(leader, k, 0))  # the frame each one queues behind (itself if none)
    # Relative to the leader, so that the result does not depend on where the run of frames starts.
    out: F64 = nominal_s[j] + (k - j) * transfer_s
    return out


def _merge(windows: list[Window]) -> tuple[Window, ...]:
    merged: list[Window] = []
    for w in sorted(windows, key=lambda w: w.start_s):
        if merged and w.start_s <= merged[-1].end_s:
            merged[-1] = Window(merged[-1].start_s, max(merged[-1].end_s, w.end_s))
        else:
            merged.append(w)
    return tuple(merged)


@dataclass(frozen=True, slots=True)
class FaultPlan:
    """A snapshot of a device's faults (what ``FaultSchedule.plan()`` returns): pure functions of frames."""

    drop_rate: float
    drop_sequences: tuple[int, ...]
    disconnects: tuple[Window, ...]  # merged, sorted
    stalls: tuple[Window, ...]  # sorted
    queue_frames: int

    def sessions(self, stream_start_s: float) -> tuple[Session, ...]:
        """The pipeline sessions of a stream started at ``stream_start_s``: split by the disconnects."""
        out: list[Session] = []
        start = stream_start_s
        for w in self.disconnects:
            if w.end_s <= stream_start_s:
                continue
            out.append(Session(len(out), start, w.start_s))
            start = w.end_s
        out.append(Session(len(out), start, math.inf))
        return tuple(out)

    def dropped(self, seed: int, session: int, sequence: I64) -> B:
        """Which frames the device drops (random by rate, or listed)."""
        out = np.zeros(sequence.shape, dtype=np.bool_)
        if self.drop_rate > 0.0:
            out |= keyed_uniform((seed, Stream.DROP, session), sequence) < self.drop_rate
        if self.drop_sequences:
            out |= np.isin(sequence, np.asarray(self.drop_sequences, dtype=np.int64))
        return out

    def deliver(self, nominal_arrival_s: F64, session: Session, transfer_s: float) -> tuple[F64, B, B]:
        """Arrival of one session's frames (capture order, drops removed) through the link and its faults.

        Returns (arrival_s, kept, burst): frames are queued in order, stalls hold back the newest
        ``queue_frames`` and lose the rest, and anything not on the host when the session ends is lost.
        """
        arrival = fifo_arrivals(nominal_arrival_s, transfer_s)
        kept = np.ones(arrival.shape, dtype=np.bool_)
        burst = np.zeros(arrival.shape, dtype=np.bool_)
        for w in self.stalls:
            if w.end_s <= session.start_s or w.start_s >= session.end_s:
                continue
            held = np.flatnonzero(kept & (arrival >= w.start_s) & (arrival < w.end_s))
            if held.size == 0:
                continue
            n_keep = min(self.queue_frames, held.size)
            kept[held[: held.size - n_keep]] = False
            survivors = held[held.size - n_keep :]
            arrival[survivors] = w.end_s + np.arange(n_keep, dtype=np.float64) * transfer_s
            burst[survivors] = True
            arrival[kept] = fifo_arrivals(arrival[kept], transfer_s)
        kept &= arrival < session.end_s
        return arrival, kept, burst


class FaultSchedule:
    """A device's faults: those configured plus those injected at runtime (thread-safe).

    ``plan()`` returns an immutable snapshot; the snapshot changes only when a fault is injected, and
    ``version`` counts injections so that a scheduler knows when to re-plan.
    """

    def __init__(self, config: FaultConfig) -> None:
        self._config = config
        self._lock = threading.Lock()
        self._disconnects = [Window(w.at_s, w.at_s + w.duration_s) for w in config.disconnects]
        self._stalls = [Window(w.at_s, w.at_s + w.duration_s) for w in config.stalls]
        self._version = 0
        self._plan: FaultPlan | None = None

    @property
    def version(self) -> int:
        return self._version

    def inject_disconnect(self, at_s: float, duration_s: float) -> None:
        """Disconnect the device at rig time ``at_s`` for ``duration_s`` (it comes back rebooted)."""
        self._inject(self._disconnects, at_s, duration_s)

    def inject_stall(self, at_s: float, duration_s: float) -> None:
        """Stall the device's link at rig time ``at_s`` for ``duration_s``."""
        self._inject(self._stalls, at_s, duration_s)

    def _inject(self, windows: list[Window], at_s: float, duration_s: float) -> None:
        if not duration_s > 0.0 or not math.isfinite(at_s) or not math.isfinite(duration_s):
            raise ValueError(
                f"a fault needs a finite start and a duration > 0 s, got at {at_s}, for {duration_s}"
            )
        with self._lock:
            windows.append(Window(float(at_s), float(at_s + duration_s)))
            self._plan = None
            self._version += 1

    def plan(self) -> FaultPlan:
        with self._lock:
            if self._plan is None:
                self._plan = FaultPlan(
                    drop_rate=self._config.drop_rate,
                    drop_sequences=tuple(sorted(set(self._config.drop_sequences))),
                    disconnects=_merge(self._disconnects),
                    stalls=tuple(sorted(self._stalls, key=lambda w: w.start_s)),
                    queue_frames=self._config.device_queue_frames,
                )
            return self._plan
