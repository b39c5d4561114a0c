"""Give every frame its trigger-pulse index (hardware sync) and its rig times, through per-device clock fits.

Pipeline per camera, frames in arrival order (batches of any size, down to one packet):

1. **Bootstrap** (start of every pipeline session: first start and each reconnect, when the device clock restarts
   at 0 and no fit exists). Device timestamps of one session differ exactly as the pulses that triggered them
   (drift is ~30 us per second, a pulse period is 33 ms), so one unknown decides all of a session's indices:
   which pulse the first frames belong to. It is fixed from ``bootstrap_frames`` frames:

   - *by arrival* (always computed): take the least-delayed frame ``i*`` (smallest ``arrival - device_ts``: the
     shift is common to all frames, so this does not depend on the answer). Its pulse is the **latest** pulse
     ``p`` with ``t_p + lead <= arrival_i* - min_latency`` (``lead`` = trigger latency + exposure offset of the
     timestamp): a frame cannot reach the host sooner than ``min_latency`` after the instant it stamps (the rest
     of its readout plus the link). This is right as long as the fastest of the bootstrap frames arrived within
     one pulse period (minus ``bootstrap_guard_ms``) of that floor: for an OAK over USB the stamp-to-host
     latency is ~28-33 ms, so ``min_latency_ms = 15`` leaves room at 30 and 60 fps. Spikes and a stall burst
     only delay frames, which the minimum over the frames ignores. Every candidate must also map *all* the
     bootstrap frames onto known pulses (a check that matters when pulses are irregular or some are missing).
   - *by host sync* (when depthai's host-synced timestamps are present): the nearest pulse to
     ``host_ts - lead``, accepted only if all bootstrap frames agree within ``host_ts_tolerance_ms`` and the
     result is physically possible (no frame arriving before the instant it stamps). depthai's sync is good to
     well under a millisecond, far inside half a period, and it does not depend on a latency assumption, so when
     it is valid it decides; a disagreement with the arrival rule is logged and counted (``disagreements``: it
     means ``min_latency_ms`` does not fit the link, e.g. PoE with encoding can exceed a frame period).

2. **Matching through the clock fit** (``rig.sync.clockfit``): once a session is bootstrapped, each matched frame
   adds a reference ``(device_ts, t_pulse + lead)`` to its device's fit, which is then pinned to the pulses to a
   few microseconds and tracks the drift over a sliding window. A frame maps to ``fit(device_ts) - lead`` and
   takes the nearest known pulse if it lies within ``match_tolerance_ms`` (else it is ``NO_PULSE``: e.g. the
   trigger box was lost and the camera free-runs). The *margin* is the distance to the decision boundary (half
   the pulse gap minus the residual), ~16.6 ms at 30 fps against a fit error of microseconds.

Frames whose pulse has not been reported yet wait (at most ``pulse_wait_s``), so pulses may arrive over the
serial link a little after the frames they triggered. Pulse rig times come from the trigger-box driver (pulse
index -> host time after its clock pairing); any constant error in that pairing or in the configured trigger
latency shifts every camera's fit alike and is invisible here.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from enum import IntEnum
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from rig.sync.clockfit import ClockEstimate, ClockFit, ClockFitConfig

if TYPE_CHECKING:
    from rig.packets import FramePacket

logger = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
I8 = npt.NDArray[np.int8]
B = npt.NDArray[np.bool_]


class Match(IntEnum):
    """How a frame got (or did not get) its trigger index."""

    FIT = 0  # matched to a pulse through its device's clock fit
    BOOTSTRAP = 1  # matched while bootstrapping a pipeline session
    NO_PULSE = 2  # hardware sync, but no known pulse fits (trigger box lost, pulse never reported)
    SOFTWARE = 3  # software sync: frames are not matched to pulses


class TimestampModel(BaseModel):
    """What a device timestamp marks, and the sensor timing around it (as the backend configures the camera)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    timestamp_offset: Literal["start", "middle", "end"] = Field(
        default="end",
        description="What the device timestamp marks on row 0, as depthai's CameraExposureOffset: 'end' of "
        "exposure = start of readout (the OAK default), 'middle' or 'start' of exposure.",
    )
    readout_ms: float = Field(
        default=13.0, ge=0.0, description="Full-frame readout time, ms (rolling shutter: first to last row)."
    )
    shutter: Literal["rolling", "global"] = Field(default="rolling", description="Colour shutter type.")
    trigger_latency_us: float = Field(
        default=50.0, ge=0.0, description="Delay from an FSYNC pulse to the start of exposure, us."
    )

    def stamp_after_start_s(self, exposure_us: npt.ArrayLike) -> F64:
        """From the start of exposure (row 0) to the instant the timestamp marks, seconds."""
        e = np.asarray(exposure_us, dtype=np.float64) * 1e-6
        frac = {"end": 1.0, "middle": 0.5, "start": 0.0}[self.timestamp_offset]
        out: F64 = frac * e
        return out

    def mid_after_start_s(self, exposure_us: npt.ArrayLike) -> F64:
        """From the start of exposure (row 0) to the frame centre (the middle row's mid-exposure), seconds."""
        e = np.asarray(exposure_us, dtype=np.float64) * 1e-6
        out: F64 = 0.5 * (e + self.readout_ms * 1e-3) if self.shutter == "rolling" else 0.5 * e
        return out

    def lead_s(self, exposure_us: npt.ArrayLike) -> F64:
        """From the trigger pulse to the instant the timestamp marks, seconds."""
        out: F64 = self.trigger_latency_us * 1e-6 + self.stamp_after_start_s(exposure_us)
        return out


class AssignerConfig(BaseModel):
    """Trigger-index assignment and clock fitting for every camera of a rig."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    timestamps: TimestampModel = Field(
        default_factory=TimestampModel, description="What the device timestamps mark (same on every camera)."
    )
    clock: ClockFitConfig = Field(default_factory=ClockFitConfig, description="The per-device clock fit.")
    match_tolerance_ms: float = Field(
        default=3.0,
        gt=0.0,
        description="Largest |mapped pulse time - pulse| for a match, ms (fit error + pulse pairing error).",
    )
    min_latency_ms: float = Field(
        default=15.0,
        ge=0.0,
        description="Bootstrap by arrival: no frame reaches the host sooner than this after the instant its "
        "timestamp marks, ms; and the fastest bootstrap frame arrives within one pulse period of it.",
    )
    bootstrap_guard_ms: float = Field(
        default=1.0, ge=0.0, description="Slack on that floor for pulse-time and jitter errors, ms."
    )
    bootstrap_frames: int = Field(
        default=8, ge=1, le=256, description="Frames of a new session used to bootstrap its indices."
    )
    bootstrap_wait_s: float = Field(
        default=1.0, gt=0.0, description="Bootstrap with fewer frames once the first has waited this long, s."
    )
    bootstrap_search_s: float = Field(
        default=0.5, gt=0.0, description="How far back from the least-delayed frame its pulse is searched, s."
    )
    use_host_ts: bool = Field(
        default=True, description="Use depthai's host-synced timestamps to bootstrap (and in the clock fit)."
    )
    host_ts_tolerance_ms: float = Field(
        default=3.0,
        gt=0.0,
        description="Bootstrap by host sync only if every frame is this close to a pulse, ms.",
    )
    pulse_wait_s: float = Field(
        default=0.5, gt=0.0, description="How long a frame waits for its pulse to be reported, s (host time)."
    )
    pulse_horizon_s: float = Field(
        default=60.0,
        gt=0.0,
        description="Pulses kept, seconds back from the oldest waiting frame's host time (bounds memory; "
        "offline, pushing one camera's whole take after another, make it cover the take).",
    )
    fit_max_sigma_fraction: float = Field(
        default=0.125,
        gt=0.0,
        lt=0.5,
        description="Match through the fit only while its 1-sigma error is below this share of a pulse "
        "period; otherwise the session is bootstrapped again.",
    )


# --- pulses ------------------------------------------------------------------------------------------------


class PulseTimeline:
    """Trigger pulses known so far: (index, rig time), increasing (bounded memory).

    Feed it from the trigger-box driver (``add([p.index], [host_time])``) or from arrays; indices may have
    gaps (lost reports), times must increase with the index. ``trim(now - horizon)`` forgets old pulses (the
    assigner does it with the frames' host time, so pulses may also be loaded ahead, e.g. offline); at most
    ``max_pulses`` are kept in any case.
    """

    def __init__(self, max_pulses: int = 1_000_000) -> None:
        self.max_pulses = max_pulses
        self.index: I64 = np.zeros(0, dtype=np.int64)
        self.times_s: F64 = np.zeros(0)
        self._period_s = math.nan

    def __len__(self) -> int:
        return int(self.index.size)

    @property
    def latest_time_s(self) -> float:
        return float(self.times_s[-1]) if self.times_s.size else -math.inf

    @property
    def latest_index(self) -> int | None:
        return int(self.index[-1]) if self.index.size else None

    @property
    def period_s(self) -> float:
        """Median spacing per index step of the recent pulses (nan with fewer than two)."""
        return self._period_s

    def add(self, indices: npt.ArrayLike, times_s: npt.ArrayLike) -> None:
        idx = np.atleast_1d(np.asarray(indices, dtype=np.int64))
        t = np.atleast_1d(np.asarray(times_s, dtype=np.float64))
        if idx.shape != t.shape:
            raise ValueError(f"pulse indices {idx.shape} and times {t.shape} differ in shape")
        if self.index.size:  # already known pulses (a re-sent report) are ignored
            keep = idx > self.index[-1]
            idx, t = idx[keep], t[keep]
        if idx.size == 0:
            return
        all_i = np.concatenate((self.index[-1:], idx))
        all_t = np.concatenate((self.times_s[-1:], t))
        if np.any(np.diff(all_i) <= 0) or np.any(np.diff(all_t) <= 0) or not np.all(np.isfinite(t)):
            raise ValueError("pulse indices and times must be finite and strictly increasing")
        self.index = np.concatenate((self.index, idx))
        self.times_s = np.concatenate((self.times_s, t))
        if self.index.size > self.max_pulses:
            self.index, self.times_s = self.index[-self.max_pulses :], self.times_s[-self.max_pulses :]
        if self.index.size >= 2:
            di = np.diff(self.index[-65:]).astype(np.float64)
            self._period_s = float(np.median(np.diff(self.times_s[-65:]) / di))

    def trim(self, before_s: float) -> None:
        """Forget pulses older than ``before_s`` (always keeping the newest)."""
        keep_from = min(int(np.searchsorted(self.times_s, before_s, side="left")), self.index.size - 1)
        if keep_from > 0:
            self.index, self.times_s = self.index[keep_from:], self.times_s[keep_from:]

    def nearest(self, t_s: npt.ArrayLike) -> tuple[I64, F64, F64]:
        """For each time, the nearest known pulse: (index, time, margin), -1/nan/nan when none is known.

        ``margin`` is how far the time is from the boundary with the neighbouring pulse on its side (half the
        gap minus the residual; past either end the recent period stands in for the unknown gap).
        """
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        n = self.times_s.size
        if n == 0:
            return np.full(t.shape, -1, np.int64), np.full(t.shape, np.nan), np.full(t.shape, np.nan)
        pos = np.searchsorted(self.times_s, t)
        lo = np.clip(pos - 1, 0, n - 1)
        hi = np.clip(pos, 0, n - 1)
        pick = np.where(np.abs(t - self.times_s[lo]) <= np.abs(self.times_s[hi] - t), lo, hi)
        tp = self.times_s[pick]
        r = t - tp
        nb = np.where(r >= 0.0, pick + 1, pick - 1)
        has_nb = (nb >= 0) & (nb < n)
        period = self._period_s if math.isfinite(self._period_s) else np.inf
        gap = np.where(has_nb, np.abs(self.times_s[np.clip(nb, 0, n - 1)] - tp), period)
        return self.index[pick], tp, 0.5 * gap - np.abs(r)

    def between(self, t_lo_s: float, t_hi_s: float) -> tuple[I64, F64]:
        """Pulses with ``t_lo_s <= t <= t_hi_s``."""
        i0 = int(np.searchsorted(self.times_s, t_lo_s, side="left"))
        i1 = int(np.searchsorted(self.times_s, t_hi_s, side="right"))
        return self.index[i0:i1], self.times_s[i0:i1]


# --- frames in, frames out ---------------------------------------------------------------------------------


class TimingArrays(Protocol):
    """Anything with per-frame timing arrays (``rig.sim.timing.FrameTimings`` is one)."""

    @property
    def session(self) -> I64: ...
    @property
    def sequence(self) -> I64: ...
    @property
    def device_ts_s(self) -> F64: ...
    @property
    def host_ts_s(self) -> F64: ...
    @property
    def arrival_host_s(self) -> F64: ...
    @property
    def exposure_us(self) -> F64: ...


@dataclass(frozen=True, slots=True, eq=False)  # holds arrays: compared by identity
class FrameBatch:
    """Frames of one camera in arrival order, as arrays of shape (N,); ``payloads`` travel alongside."""

    camera_id: str
    session: I64
    sequence: I64
    device_ts_s: F64
    host_ts_s: F64  # NaN where depthai's host-synced timestamp is unavailable (or not to be used)
    arrival_host_s: F64
    exposure_us: F64
    payloads: tuple[Any, ...] | None = None  # e.g. the FramePackets, one per frame

    def __len__(self) -> int:
        return int(self.device_ts_s.shape[0])

    @classmethod
    def empty(cls, camera_id: str) -> FrameBatch:
        i, f = np.zeros(0, np.int64), np.zeros(0)
        return cls(camera_id, i, i, f, f, f, f, None)

    @classmethod
    def from_timings(
        cls, camera_id: str, timings: TimingArrays, payloads: Sequence[Any] | None = None
    ) -> FrameBatch:
        """From timing arrays (simulator ``FrameTimings`` or a recorded take's index)."""
        return cls(
            camera_id=camera_id,
            session=np.asarray(timings.session, dtype=np.int64),
            sequence=np.asarray(timings.sequence, dtype=np.int64),
            device_ts_s=np.asarray(timings.device_ts_s, dtype=np.float64),
            host_ts_s=np.asarray(timings.host_ts_s, dtype=np.float64),
            arrival_host_s=np.asarray(timings.arrival_host_s, dtype=np.float64),
            exposure_us=np.asarray(timings.exposure_us, dtype=np.float64),
            payloads=None if payloads is None else tuple(payloads),
        )

    @classmethod
    def from_packets(cls, packets: Sequence[FramePacket]) -> FrameBatch:
        """From packets of one camera (in arrival order); each packet rides along as its frame's payload."""
        if not packets:
            raise ValueError("from_packets needs at least one packet")
        cams = {p.camera_id for p in packets}
        if len(cams) != 1:
            raise ValueError(f"a FrameBatch holds one camera's frames, got {sorted(cams)}")
        return cls(
            camera_id=packets[0].camera_id,
            session=np.array([p.session for p in packets], dtype=np.int64),
            sequence=np.array([p.sequence for p in packets], dtype=np.int64),
            device_ts_s=np.array([p.device_ts_s for p in packets], dtype=np.float64),
            host_ts_s=np.array([p.host_ts_s for p in packets], dtype=np.float64),
            arrival_host_s=np.array([p.arrival_host_s for p in packets], dtype=np.float64),
            exposure_us=np.array([p.exposure_us for p in packets], dtype=np.float64),
            payloads=tuple(packets),
        )

    def select(self, which: slice | B | npt.NDArray[np.intp]) -> FrameBatch:
        pay = self.payloads
        if pay is not None:
            if isinstance(which, slice):
                pay = pay[which]
            else:
                pick = np.arange(len(self))[which]
                pay = tuple(pay[int(i)] for i in pick)
        return FrameBatch(
            self.camera_id,
            self.session[which],
            self.sequence[which],
            self.device_ts_s[which],
            self.host_ts_s[which],
            self.arrival_host_s[which],
            self.exposure_us[which],
            pay,
        )

    @classmethod
    def concatenate(cls, camera_id: str, parts: Sequence[FrameBatch]) -> FrameBatch:
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty(camera_id)
        if len(parts) == 1:
            return parts[0]
        if all(p.payloads is not None for p in parts):
            pay: tuple[Any, ...] | None = tuple(x for p in parts for x in (p.payloads or ()))
        elif any(p.payloads is not None for p in parts):
            pay = tuple(x for p in parts for x in (p.payloads or (None,) * len(p)))
        else:
            pay = None
        return cls(
            camera_id,
            np.concatenate([p.session for p in parts]),
            np.concatenate([p.sequence for p in parts]),
            np.concatenate([p.device_ts_s for p in parts]),
            np.concatenate([p.host_ts_s for p in parts]),
            np.concatenate([p.arrival_host_s for p in parts]),
            np.concatenate([p.exposure_us for p in parts]),
            pay,
        )


@dataclass(frozen=True, slots=True)
class TimedFrame:
    """One frame with its trigger index and rig times (what sync-set assembly consumes)."""

    camera_id: str
    session: int
    sequence: int
    trigger_index: int | None  # None: not matched to a pulse (software sync, or no pulse fits)
    t_trigger_s: float | None  # rig time of that pulse
    t_stamp_rig_s: float  # fitted rig time of the instant the device timestamp marks
    t_mid_rig_s: float  # fitted rig time of the frame centre (middle row, mid-exposure)
    arrival_host_s: float
    sigma_s: float  # 1-sigma statistical error of the fitted times
    margin_s: float  # distance to the nearest index-decision boundary (nan when unmatched)
    status: Match
    payload: Any = field(default=None, compare=False)


@dataclass(frozen=True, slots=True, eq=False)  # holds arrays: compared by identity
class AssignedBatch:
    """``frames`` with their assignment, arrays of shape (N,) (``trigger_index`` -1 when unmatched)."""

    frames: FrameBatch
    trigger_index: I64
    t_trigger_s: F64
    t_stamp_rig_s: F64
    t_mid_rig_s: F64
    sigma_s: F64
    margin_s: F64
    status: I8  # Match values

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def camera_id(self) -> str:
        return self.frames.camera_id

    @classmethod
    def empty(cls, camera_id: str) -> AssignedBatch:
        i, f = np.zeros(0, np.int64), np.zeros(0)
        return cls(FrameBatch.empty(camera_id), i, f, f, f, f, f, np.zeros(0, np.int8))

    @classmethod
    def concatenate(cls, camera_id: str, parts: Sequence[AssignedBatch]) -> AssignedBatch:
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty(camera_id)
        if len(parts) == 1:
            return parts[0]
        kw = {
            f.name: np.concatenate([getattr(p, f.name) for p in parts])
            for f in fields(cls)
            if f.name != "frames"
        }
        return cls(frames=FrameBatch.concatenate(camera_id, [p.frames for p in parts]), **kw)

    def timed_frames(self) -> list[TimedFrame]:
        """The frames as ``TimedFrame`` records (plain Python numbers)."""
        f = self.frames
        out: list[TimedFrame] = []
        for i in range(len(self)):
            k = int(self.trigger_index[i])
            out.append(
                TimedFrame(
                    camera_id=f.camera_id,
                    session=int(f.session[i]),
                    sequence=int(f.sequence[i]),
                    trigger_index=None if k < 0 else k,
                    t_trigger_s=None if k < 0 else float(self.t_trigger_s[i]),
                    t_stamp_rig_s=float(self.t_stamp_rig_s[i]),
                    t_mid_rig_s=float(self.t_mid_rig_s[i]),
                    arrival_host_s=float(f.arrival_host_s[i]),
                    sigma_s=float(self.sigma_s[i]),
                    margin_s=float(self.margin_s[i]),
                    status=Match(int(self.status[i])),
                    payload=None if f.payloads is None else f.payloads[i],
                )
            )
        return out


@dataclass(frozen=True, slots=True)
class CameraAssignStats:
    """Counters and clock state of one camera's assignment (for the status endpoint)."""

    camera_id: str
    frames: int
    matched: int
    unmatched: int
    pending: int
    sessions: int
    bootstraps_by_host: int
    bootstraps_by_arrival: int
    disagreements: int  # bootstraps where arrival and host sync pointed at different pulses
    causality_violations: int  # frames that arrived before the instant the fit says they were stamped
    drift_ppm: float
    latency_ms: float
    sigma_us: float
    pinned_by: str
    host_bias_us: float


# --- one camera --------------------------------------------------------------------------------------------


class _Camera:
    """Assignment state of one camera: its clock fit, its session, frames waiting."""

    def __init__(self, camera_id: str, config: AssignerConfig, pulses: PulseTimeline) -> None:
        self.camera_id = camera_id
        self.config = config
        self.pulses = pulses
        self.fit = ClockFit(config.clock)
        self.session: int | None = None
        self.last_device_ts = -math.inf
        self.bootstrapped = False
        self.pending = FrameBatch.empty(camera_id)
        self.frames = self.matched = self.unmatched = self.sessions = 0
        self.by_host = self.by_arrival = self.disagreements = self.causality_violations = 0
        self.no_pulse_runs = 0  # bootstrap attempts of this session that found no pulse (warned once)

    # --- helpers

    def _start_session(self, session: int) -> None:
        if self.session is not None:
            logger.info(
                "%s: new pipeline session %d (was %s): clock fit reset", self.camera_id, session, self.session
            )
        self.session = session
        self.fit.reset(session)
        self.bootstrapped = False
        self.last_device_ts = -math.inf
        self.sessions += 1
        self.no_pulse_runs = 0

    def _feed(self, run: FrameBatch) -> None:
        self.fit.add_arrivals(run.device_ts_s, run.arrival_host_s)
        if self.config.use_host_ts:
            self.fit.add_host_sync(run.device_ts_s, run.host_ts_s)

    def _batch(
        self,
        run: FrameBatch,
        est: ClockEstimate | None,
        idx: I64,
        tp: F64,
        margin: F64,
        status: I8,
    ) -> AssignedBatch:
        m = self.config.timestamps
        if est is None:
            t_stamp = np.full(len(run), np.nan)
            sigma = np.full(len(run), np.inf)
        else:
            t_stamp = est.to_rig(run.device_ts_s)
            sigma = est.sigma_s(run.device_ts_s)
        t_mid = t_stamp - m.stamp_after_start_s(run.exposure_us) + m.mid_after_start_s(run.exposure_us)
        matched = status <= Match.BOOTSTRAP
        n_m = int(np.count_nonzero(matched))
        self.frames += len(run)
        self.matched += n_m
        self.unmatched += int(np.count_nonzero(status == Match.NO_PULSE))
        if est is not None:
            late = (run.arrival_host_s - t_stamp) < -self.config.bootstrap_guard_ms * 1e-3
            n_bad = int(np.count_nonzero(late & matched))
            if n_bad:
                if self.causality_violations == 0 or logger.isEnabledFor(logging.DEBUG):
                    logger.error(
                        "%s: %d frame(s) arrived before the instant their fit says they were stamped: the "
                        "bootstrap picked a pulse too late; check min_latency_ms and the pulse times",
                        self.camera_id,
                        n_bad,
                    )
                self.causality_violations += n_bad
        return AssignedBatch(
            frames=run,
            trigger_index=np.where(matched, idx, -1).astype(np.int64),
            t_trigger_s=np.where(matched, tp, np.nan),
            t_stamp_rig_s=t_stamp,
            t_mid_rig_s=t_mid,
            sigma_s=sigma,
            margin_s=np.where(matched, margin, np.nan),
            status=status.astype(np.int8),
        )

    def _unmatched(self, run: FrameBatch, status: Match) -> AssignedBatch:
        self._feed(run)
        est = self.fit.estimate()
        n = len(run)
        return self._batch(
            run,
            est,
            np.full(n, -1, np.int64),
            np.full(n, np.nan),
            np.full(n, np.nan),
            np.full(n, status, np.int8),
        )

    def _fit_usable(self, est: ClockEstimate | None) -> bool:
        if est is None or est.pinned_by == "latency_prior":
            return False
        period = self.pulses.period_s
        if not math.isfinite(period):
            return False
        sigma = float(est.sigma_s(est.device_newest_s))
        return sigma < self.config.fit_max_sigma_fraction * period

    # --- the work

    def drain(self, now_s: float, hardware: bool, force: bool) -> AssignedBatch:
        outs: list[AssignedBatch] = []
        while len(self.pending):
            p = self.pending
            s = int(p.session[0])
            if s != self.session or p.device_ts_s[0] <= self.last_device_ts:
                if s == self.session:
                    logger.warning(
                        "%s: device clock went backwards within session %d: treating it as a reconnect",
                        self.camera_id,
                        s,
                    )
                self._start_session(s)
            brk = np.flatnonzero((p.session != s) | (np.diff(p.device_ts_s, prepend=-np.inf) <= 0.0))
            brk = brk[brk > 0]
            run_end = int(brk[0]) if brk.size else len(p)
            run = p.select(slice(0, run_end))
            out: AssignedBatch | None
            if not hardware:
                n_done, out = len(run), self._unmatched(run, Match.SOFTWARE)
            elif not self.bootstrapped:
                n_done, out = self._bootstrap(run, now_s, force)
            else:
                n_done, out = self._match(run, now_s, force)
            if out is not None and len(out):
                outs.append(out)
            if n_done == 0:  # waiting: for more frames to bootstrap, or for a pulse to be reported
                break
            self.last_device_ts = float(run.device_ts_s[n_done - 1])
            self.pending = p.select(slice(n_done, None))
        return AssignedBatch.concatenate(self.camera_id, outs)

    def _match(self, run: FrameBatch, now_s: float, force: bool) -> tuple[int, AssignedBatch | None]:
        est = self.fit.estimate()
        if not self._fit_usable(est):
            logger.warning(
                "%s: clock fit no longer pins the pulses: bootstrapping session %s again",
                self.camera_id,
                self.session,
            )
            self.bootstrapped = False
            return self._bootstrap(run, now_s, force)
        assert est is not None  # _fit_usable
        c = self.config
        # Extrapolate the fit at most a refit interval past its data, then refit (long offline batches).
        n_fit = int(
            np.searchsorted(run.device_ts_s, est.device_newest_s + c.clock.refit_interval_s, side="right")
        )
        if n_fit < len(run):
            run = run.select(slice(0, max(n_fit, 1)))
        tol = c.match_tolerance_ms * 1e-3
        lead = c.timestamps.lead_s(run.exposure_us)
        t_pe = est.to_rig(run.device_ts_s) - lead
        known = t_pe <= self.pulses.latest_time_s + tol
        waited = (now_s - run.arrival_host_s) >= c.pulse_wait_s
        blocked = np.flatnonzero(~known & ~waited) if not force else np.zeros(0, np.intp)
        n = int(blocked[0]) if blocked.size else len(run)
        if n == 0:
            return 0, None
        run, lead, t_pe, known = run.select(slice(0, n)), lead[:n], t_pe[:n], known[:n]
        idx, tp, margin = self.pulses.nearest(t_pe)
        ok = known & (idx >= 0) & (np.abs(t_pe - tp) <= tol) & (margin > 0.0)
        status = np.where(ok, Match.FIT, Match.NO_PULSE).astype(np.int8)
        out = self._batch(run, est, idx, tp, margin, status)
        self.fit.add_references(run.device_ts_s[ok], tp[ok] + lead[ok])
        self._feed(run)
        return n, out

    def _bootstrap(self, run: FrameBatch, now_s: float, force: bool) -> tuple[int, AssignedBatch | None]:
        c = self.config
        waited = now_s - float(run.arrival_host_s[0])
        if len(run) < c.bootstrap_frames and waited < c.bootstrap_wait_s and not force:
            return 0, None
        if len(self.pulses) == 0:
            if waited >= c.pulse_wait_s or force:
                return len(run), self._unmatched(run, Match.NO_PULSE)
            return 0, None
        n = min(len(run), c.bootstrap_frames)
        f = run.select(slice(0, n))
        d, a, h = f.device_ts_s, f.arrival_host_s, f.host_ts_s
        lead = c.timestamps.lead_s(f.exposure_us)
        floor = (c.min_latency_ms - c.bootstrap_guard_ms) * 1e-3
        tol = c.match_tolerance_ms * 1e-3
        q = a - d
        i_star = int(np.argmin(q))
        # Every frame's pulse is at or before arrival - lead - floor: wait until those pulses are reported.
        if (
            self.pulses.latest_time_s < float(np.max(a - lead)) - floor
            and not force
            and waited < c.pulse_wait_s
        ):
            return 0, None
        q_min = float(q[i_star])
        # Candidate shifts s = rig - device at the stamps: every known pulse each frame could belong to (a pulse
        # whose report was lost still shows up through the other frames), merged within the match tolerance.
        cand: list[F64] = []
        for i in range(n):
            hi = float(a[i] - lead[i])
            _, t_i = self.pulses.between(hi - c.bootstrap_search_s, hi)
            cand.append(t_i + lead[i] - d[i])
        shifts = np.sort(np.concatenate(cand)) if cand else np.zeros(0)
        if shifts.size:
            starts = np.flatnonzero(np.concatenate(([True], np.diff(shifts) > tol)))
            shifts = np.array([np.median(g) for g in np.split(shifts, starts[1:])])
        # Map every frame with each shift onto the known pulses: (J, n).
        t_pe = d[None, :] + shifts[:, None] - lead[None, :]
        k, tp, margin = self.pulses.nearest(t_pe.ravel())
        k, tp, margin = k.reshape(t_pe.shape), tp.reshape(t_pe.shape), margin.reshape(t_pe.shape)
        hit = (k >= 0) & (np.abs(t_pe - tp) <= tol) & (margin > 0.0)
        consistent = np.count_nonzero(hit, axis=1) >= math.ceil(0.75 * n)
        m = q_min - shifts  # envelope latency (stamp to arrival) of the fastest frame under each shift
        j_arr: int | None = None
        ok_arr = np.flatnonzero(consistent & (m >= floor))
        if ok_arr.size:
            j_arr = int(ok_arr[-1])  # the latest pulse that is physically possible
        j_host: int | None = None
        host_margin = math.nan
        hv = np.isfinite(h)
        if c.use_host_ts and np.any(hv) and shifts.size:
            kh, tph, mh = self.pulses.nearest(h[hv] - lead[hv])
            close = (kh >= 0) & (np.abs(h[hv] - lead[hv] - tph) <= c.host_ts_tolerance_ms * 1e-3)
            shift_h = (tph + lead[hv] - d[hv])[close]
            if (
                np.count_nonzero(close) >= math.ceil(0.75 * np.count_nonzero(hv))
                and float(np.ptp(shift_h)) <= tol
            ):
                near = np.abs(shifts - float(np.median(shift_h)))
                j = int(np.argmin(near))
                if near[j] <= tol and consistent[j] and m[j] >= -c.bootstrap_guard_ms * 1e-3:
                    j_host, host_margin = j, float(np.min(mh[close]))
        if j_host is None and j_arr is None:
            if waited >= c.pulse_wait_s or force:
                self.no_pulse_runs += 1
                logger.log(
                    logging.WARNING if self.no_pulse_runs == 1 else logging.DEBUG,
                    "%s: session %s: no pulse fits its first %d frames (trigger box silent or pulses missing); "
                    "leaving them unmatched",
                    self.camera_id,
                    self.session,
                    n,
                )
                return n, self._unmatched(f, Match.NO_PULSE)
            return 0, None
        if j_host is not None and j_arr is not None and j_host != j_arr:
            self.disagreements += 1
            logger.warning(
                "%s: session %s: host sync points at pulse %d, arrival order at pulse %d for the fastest frame: "
                "using host sync; min_latency_ms=%.1f does not fit this link (measured %.1f ms)",
                self.camera_id,
                self.session,
                int(k[j_host, i_star]),
                int(k[j_arr, i_star]),
                c.min_latency_ms,
                float(m[j_host]) * 1e3,
            )
        if j_host is not None:
            j = j_host
            self.by_host += 1
            decision = host_margin
        else:
            assert j_arr is not None
            j = j_arr
            self.by_arrival += 1
            later = shifts[j + 1] - shifts[j] if j + 1 < shifts.size else self.pulses.period_s
            decision = min(float(m[j]) - floor, floor - (float(m[j]) - float(later)))
        logger.info(
            "%s: session %s bootstrapped by %s: pulse %d for frame %d (latency %.2f ms, margin %.2f ms)",
            self.camera_id,
            self.session,
            "host sync" if j == j_host else "arrival order",
            int(k[j, 0]),
            int(f.sequence[0]),
            float(m[j]) * 1e3,
            decision * 1e3,
        )
        ok = hit[j]
        self.fit.add_references(d[ok], tp[j][ok] + lead[ok])
        self._feed(f)
        est = self.fit.estimate(force=True)
        self.bootstrapped = True
        status = np.where(ok, Match.BOOTSTRAP, Match.NO_PULSE).astype(np.int8)
        return n, self._batch(f, est, k[j], tp[j], np.minimum(margin[j], decision), status)

    def stats(self) -> CameraAssignStats:
        est = self.fit.estimate()
        nan = math.nan
        return CameraAssignStats(
            camera_id=self.camera_id,
            frames=self.frames,
            matched=self.matched,
            unmatched=self.unmatched,
            pending=len(self.pending),
            sessions=self.sessions,
            bootstraps_by_host=self.by_host,
            bootstraps_by_arrival=self.by_arrival,
            disagreements=self.disagreements,
            causality_violations=self.causality_violations,
            drift_ppm=est.drift_ppm if est else nan,
            latency_ms=est.latency_s * 1e3 if est else nan,
            sigma_us=float(est.sigma_s(est.device_newest_s)) * 1e6 if est else nan,
            pinned_by=est.pinned_by if est else "none",
            host_bias_us=est.host_bias_s * 1e6 if est else nan,
        )


# --- the rig -----------------------------------------------------------------------------------------------


class TriggerAssigner:
    """Trigger-index assignment and clock fits for every camera of a rig (not thread-safe: one consumer).

    ``add_pulses`` with the trigger box's pulses, ``push``/``push_packet`` with each camera's frames (in
    arrival order); both return the frames released (a frame can wait a little for its pulse or for its
    session's bootstrap). ``hardware=False`` (software sync) only fits clocks and maps times.
    """

    def __init__(self, config: AssignerConfig | None = None, hardware: bool = True) -> None:
        self.config = config if config is not None else AssignerConfig()
        self.hardware = hardware
        self.pulses = PulseTimeline()
        self._cameras: dict[str, _Camera] = {}
        self._now = -math.inf

    def _camera(self, camera_id: str) -> _Camera:
        cam = self._cameras.get(camera_id)
        if cam is None:
            cam = self._cameras[camera_id] = _Camera(camera_id, self.config, self.pulses)
        return cam

    def _tick(self, now_s: float | None) -> float:
        if now_s is not None:
            self._now = max(self._now, now_s)
        return self._now

    def _trim(self) -> None:
        """Forget pulses older than the horizon before the oldest frame still waiting (or now)."""
        oldest = min(
            (float(cam.pending.arrival_host_s[0]) for cam in self._cameras.values() if len(cam.pending)),
            default=self._now,
        )
        self.pulses.trim(min(oldest, self._now) - self.config.pulse_horizon_s)

    def add_pulses(
        self, indices: npt.ArrayLike, times_s: npt.ArrayLike, now_host_s: float | None = None
    ) -> list[AssignedBatch]:
        """Trigger pulses (index, rig time); returns frames that were waiting for them."""
        self.pulses.add(indices, times_s)
        return self.poll(now_host_s)

    def push(self, batch: FrameBatch, now_host_s: float | None = None) -> AssignedBatch:
        """One camera's new frames; returns that camera's frames released now (possibly earlier ones too)."""
        cam = self._camera(batch.camera_id)
        if len(batch):
            self._tick(float(np.max(batch.arrival_host_s)))
            cam.pending = FrameBatch.concatenate(batch.camera_id, [cam.pending, batch])
        out = cam.drain(self._tick(now_host_s), self.hardware, force=False)
        self._trim()
        return out

    def push_packet(self, packet: FramePacket) -> list[TimedFrame]:
        """One packet (live path); returns the frames released, as records carrying their packets."""
        return self.push(FrameBatch.from_packets([packet])).timed_frames()

    def poll(self, now_host_s: float | None = None) -> list[AssignedBatch]:
        """Release frames that waited long enough (call periodically when frames may stop arriving)."""
        now = self._tick(now_host_s)
        outs = [
            cam.drain(now, self.hardware, force=False) for cam in self._cameras.values() if len(cam.pending)
        ]
        self._trim()
        return [o for o in outs if len(o)]

    def flush(self) -> list[AssignedBatch]:
        """Release every waiting frame now (end of a take)."""
        outs = [
            cam.drain(self._now, self.hardware, force=True)
            for cam in self._cameras.values()
            if len(cam.pending)
        ]
        return [o for o in outs if len(o)]

    def set_hardware(self, enabled: bool) -> list[AssignedBatch]:
        """Switch between hardware and software sync (e.g. on trigger-box loss); waiting frames are released
        first, under the old mode. Clock fits carry over."""
        if enabled == self.hardware:
            return []
        out = self.flush()
        self.hardware = enabled
        for cam in self._cameras.values():
            cam.bootstrapped = False
        logger.info("trigger assignment switched to %s sync", "hardware" if enabled else "software")
        return out

    def clock(self, camera_id: str) -> ClockEstimate | None:
        """The current clock fit of a camera (None before its first frame)."""
        cam = self._cameras.get(camera_id)
        return cam.fit.estimate() if cam else None

    def stats(self) -> dict[str, CameraAssignStats]:
        return {cid: cam.stats() for cid, cam in self._cameras.items()}


def naive_assign(host_ts_s: npt.ArrayLike, pulses: PulseTimeline) -> I64:
    """Baseline: the pulse nearest to depthai's host-synced timestamp, as is (no offsets, no fit).

    For benchmarks only: it ignores that the timestamp marks the end of exposure (so a long exposure moves it
    past half a period) and inherits depthai's sync error.
    """
    idx, _, _ = pulses.nearest(host_ts_s)
    return idx
