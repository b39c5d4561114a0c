"""Exposure, readout and timestamps of a simulated OAK-like sensor, vectorised over a run of frames.

A frame starts its exposure either a fixed trigger latency (plus a few us of jitter) after an external FSYNC
pulse (hardware sync), or free-running at the sensor's own rate *counted on the device clock*, so the drift of
each device's oscillator makes free-running cameras slip against each other and against the rig clock.

Geometry of one frame (``e`` = exposure, ``r`` = full-frame readout duration, ``t0`` = exposure start of row 0):

- rolling shutter: row ``i`` of ``n`` exposes ``[t0 + i r / n, t0 + e + i r / n]`` and is read out at its end;
  the frame spans ``[t0, t0 + e + r]`` and its centre (the middle row's mid-exposure) is ``t0 + (e + r) / 2``.
- global shutter: all rows expose ``[t0, t0 + e]``, then readout takes ``[t0 + e, t0 + e + r]``.

The device timestamp marks the end of row 0's exposure, i.e. the start of readout, by default; like depthai's
``CameraExposureOffset`` the "start" and "middle" options move it back by ``e`` or ``e / 2`` (row 0, *not*
the frame centre: with a rolling shutter the centre is ``r / 2`` later). The simulator converts the true event
time with the device clock, so a device timestamp maps back to its true event exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Literal, Protocol, Self, runtime_checkable

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator

from rig.sim.clock import DeviceClock, HostClockSync, Stream, keyed_normal

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
B = npt.NDArray[np.bool_]

ExposureOffset = Literal["start", "middle", "end"]
Shutter = Literal["rolling", "global"]


class TimingError(ValueError):
    """Timing that the simulated sensor cannot produce (e.g. triggers faster than its frame time)."""


class TimingConfig(BaseModel):
    """Frame timing of a simulated sensor."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    fps: float = Field(
        default=30.0, gt=0.0, description="Nominal free-running frame rate, on the device clock."
    )
    frame_period_error_ppm: float = Field(
        default=0.0,
        description="The sensor's real frame period differs from 1/fps by this much (PLL/line-length "
        "quantisation), ppm. ~400 ppm reproduces the one-frame slip per ~80 s seen on free-running depthai streams.",
    )
    exposure_us: float = Field(
        default=8000.0,
        gt=0.0,
        description="Exposure time, microseconds (locked: no auto-exposure while recording).",
    )
    readout_ms: float = Field(
        default=13.0,
        ge=0.0,
        description="Full-frame readout time, ms (rolling shutter: time from the first to the last row; "
        "~10-16 ms for 800 rows).",
    )
    shutter: Shutter = Field(default="rolling", description="'rolling' or 'global' shutter.")
    trigger_latency_us: float = Field(
        default=50.0, ge=0.0, description="Delay from an FSYNC pulse to the start of exposure, microseconds."
    )
    trigger_jitter_us: float = Field(
        default=2.0,
        ge=0.0,
        description="1-sigma jitter of that delay, microseconds, clipped at 2.5 sigma (2 us keeps any two "
        "FSYNC'd sensors within 10 us, as OAKs are).",
    )
    timestamp_offset: ExposureOffset = Field(
        default="end",
        description="What the device timestamp marks, as depthai's CameraExposureOffset on row 0: 'end' of "
        "exposure = start of readout (the OAK default), 'middle' or 'start' of exposure.",
    )

    @model_validator(mode="after")
    def _fits_in_frame(self) -> Self:
        period_s = 1.0 / self.fps
        if self.exposure_us * 1e-6 > period_s or self.readout_ms * 1e-3 > period_s:
            raise ValueError(
                f"exposure {self.exposure_us} us or readout {self.readout_ms} ms is longer than the frame period "
                f"{period_s * 1e3:.2f} ms at {self.fps} fps: shorten them or lower fps"
            )
        return self

    @property
    def exposure_s(self) -> float:
        return self.exposure_us * 1e-6

    @property
    def readout_s(self) -> float:
        return self.readout_ms * 1e-3

    @property
    def frame_period_device_s(self) -> float:
        """The free-running frame period on the device clock, seconds."""
        return (1.0 / self.fps) * (1.0 + self.frame_period_error_ppm * 1e-6)

    @property
    def min_trigger_interval_s(self) -> float:
        """The shortest pulse spacing the sensor follows: it cannot expose or read out two frames at once."""
        return max(self.exposure_s, self.readout_s)

    @property
    def capture_span_s(self) -> float:
        """From exposure start (row 0) to the end of readout (last row), seconds."""
        return self.exposure_s + self.readout_s


@dataclass(frozen=True, slots=True)
class FrameTiming:
    """When one frame happened (true rig seconds unless named ``device_``/``host_``) and what it was stamped."""

    session: int  # pipeline session: 0 until the first reconnect, then 1, ...
    sequence: int  # frame number within the session (restarts at 0 on reconnect); dropped frames leave gaps
    trigger_index: int | None  # index of the FSYNC pulse that started it; None when free-running
    t_trigger_s: float | None
    t_exposure_start_s: float  # row 0
    t_exposure_mid_s: float  # frame centre: the middle row's mid-exposure (the instant it is rendered at)
    t_exposure_end_s: float  # last row
    t_readout_start_s: float  # row 0
    t_readout_end_s: float  # last row
    t_stamped_s: float  # the true time of the event the device timestamp marks
    device_ts_s: float  # getTimestampDevice(): device clock
    host_ts_s: float  # getTimestamp(): device clock mapped to host time with the current sync estimate
    arrival_host_s: float  # when the host receives it
    exposure_us: float
    burst: bool  # held back by a stall and delivered in the burst after it


@dataclass(frozen=True, slots=True, eq=False)  # holds arrays: compared by identity
class FrameTimings:
    """Timing of a run of frames, one entry per frame, arrays of shape (N,) (fields as in ``FrameTiming``).

    ``trigger_index`` is -1 and ``t_trigger_s`` NaN for free-running frames.
    """

    session: I64
    sequence: I64
    trigger_index: I64
    t_trigger_s: F64
    t_exposure_start_s: F64
    t_exposure_mid_s: F64
    t_exposure_end_s: F64
    t_readout_start_s: F64
    t_readout_end_s: F64
    t_stamped_s: F64
    device_ts_s: F64
    host_ts_s: F64
    arrival_host_s: F64
    exposure_us: F64
    burst: B

    def __len__(self) -> int:
        return int(self.sequence.shape[0])

    @classmethod
    def empty(cls) -> FrameTimings:
        ints = {"session", "sequence", "trigger_index"}
        kw: dict[str, np.ndarray] = {}
        for f in fields(cls):
            dtype = np.int64 if f.name in ints else (np.bool_ if f.name == "burst" else np.float64)
            kw[f.name] = np.zeros(0, dtype=dtype)
        return cls(**kw)

    @classmethod
    def concatenate(cls, parts: list[FrameTimings]) -> FrameTimings:
        if not parts:
            return cls.empty()
        if len(parts) == 1:
            return parts[0]
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)})

    def select(
        self, which: npt.NDArray[np.bool_] | npt.NDArray[np.intp] | npt.NDArray[np.int64]
    ) -> FrameTimings:
        """The frames picked by a boolean mask or an index array."""
        return FrameTimings(**{f.name: getattr(self, f.name)[which] for f in fields(self)})

    def with_arrival(self, arrival_host_s: F64, burst: B) -> FrameTimings:
        return replace(self, arrival_host_s=arrival_host_s, burst=burst)

    def record(self, i: int) -> FrameTiming:
        """Frame ``i`` as a record (plain Python numbers)."""
        trig = int(self.trigger_index[i])
        return FrameTiming(
            session=int(self.session[i]),
            sequence=int(self.sequence[i]),
            trigger_index=None if trig < 0 else trig,
            t_trigger_s=None if trig < 0 else float(self.t_trigger_s[i]),
            t_exposure_start_s=float(self.t_exposure_start_s[i]),
            t_exposure_mid_s=float(self.t_exposure_mid_s[i]),
            t_exposure_end_s=float(self.t_exposure_end_s[i]),
            t_readout_start_s=float(self.t_readout_start_s[i]),
            t_readout_end_s=float(self.t_readout_end_s[i]),
            t_stamped_s=float(self.t_stamped_s[i]),
            device_ts_s=float(self.device_ts_s[i]),
            host_ts_s=float(self.host_ts_s[i]),
            arrival_host_s=float(self.arrival_host_s[i]),
            exposure_us=float(self.exposure_us[i]),
            burst=bool(self.burst[i]),
        )

    def records(self) -> list[FrameTiming]:
        return [self.record(i) for i in range(len(self))]


# --- trigger sources ---------------------------------------------------------------------------------------


@runtime_checkable
class TriggerSource(Protocol):
    """FSYNC pulses in true rig time, each with a running index (the trigger box's pulse count)."""

    def pulses(self, t_start_s: float, t_end_s: float) -> tuple[I64, F64]:
        """(indices, times) of the pulses with ``t_start_s <= t < t_end_s``, in order."""
        ...

    def first_index_at_or_after(self, t_s: float) -> int:
        """Index of the first pulse at or after ``t_s`` (one past the last pulse if there is none)."""
        ...


@dataclass(frozen=True, slots=True)
class PeriodicTrigger:
    """A trigger box (or software timer) pulsing at ``rate_hz`` from ``t0_s``; ``count`` pulses, or forever."""

    rate_hz: float
    t0_s: float = 0.0
    count: int | None = None

    def __post_init__(self) -> None:
        if not self.rate_hz > 0.0:
            raise TimingError(f"trigger rate must be > 0 Hz, got {self.rate_hz}")

    def _ceil_index(self, t_s: float) -> int:
        k = max(math.ceil((t_s - self.t0_s) * self.rate_hz), 0)
        while k > 0 and self.t0_s + (k - 1) / self.rate_hz >= t_s:
            k -= 1
        while self.t0_s + k / self.rate_hz < t_s:
            k += 1
        return k if self.count is None else min(k, self.count)

    def pulses(self, t_start_s: float, t_end_s: float) -> tuple[I64, F64]:
        k0, k1 = self._ceil_index(t_start_s), self._ceil_index(t_end_s)
        k = np.arange(k0, max(k1, k0), dtype=np.int64)
        return k, self.t0_s + k / self.rate_hz

    def first_index_at_or_after(self, t_s: float) -> int:
        return self._ceil_index(t_s)


@dataclass(frozen=True, slots=True, eq=False)  # holds arrays: compared by identity
class PulseTrain:
    """Explicit pulse times (true seconds, increasing); pulse ``i`` has index ``first_index + i``."""

    times_s: F64
    first_index: int = 0

    def __post_init__(self) -> None:
        t = np.asarray(self.times_s, dtype=np.float64)
        if t.ndim != 1 or (t.size > 1 and not np.all(np.diff(t) > 0)):
            raise TimingError("trigger times must be a 1-D array of strictly increasing seconds")
        object.__setattr__(self, "times_s", t)

    def pulses(self, t_start_s: float, t_end_s: float) -> tuple[I64, F64]:
        i0, i1 = np.searchsorted(self.times_s, [t_start_s, t_end_s], side="left")
        return np.arange(i0, i1, dtype=np.int64) + self.first_index, self.times_s[i0:i1]

    def first_index_at_or_after(self, t_s: float) -> int:
        return int(np.searchsorted(self.times_s, t_s, side="left")) + self.first_index


# --- exposure starts ----------------------------------------------------------------------------------------


def free_running_starts(
    clock: DeviceClock, config: TimingConfig, stream_start_true_s: float, t_start_s: float, t_end_s: float
) -> tuple[I64, F64]:
    """(sequence, exposure start) of free-running frames starting in ``[t_start_s, t_end_s)``.

    Frame ``k >= 0`` of a stream started at ``stream_start_true_s`` begins exposing when the device clock reads
    ``clock(stream_start) + k * period``: the period is counted on the device's oscillator.
    """
    lo, hi = max(t_start_s, stream_start_true_s), t_end_s
    if hi <= lo:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    period = config.frame_period_device_s
    d0, d_lo, d_hi = clock.to_device(np.array([stream_start_true_s, lo, hi]))
    k0 = max(math.floor((d_lo - d0) / period) - 1, 0)
    k1 = math.ceil((d_hi - d0) / period) + 1
    k = np.arange(k0, k1, dtype=np.int64)
    t = clock.to_true(d0 + k * period)
    t[k == 0] = stream_start_true_s  # exactly, not up to the clock's round-trip rounding
    keep = (t >= lo) & (t < hi)
    return k[keep], t[keep]


def triggered_starts(trigger_index: I64, t_trigger_s: F64, config: TimingConfig, seed: int) -> F64:
    """Exposure starts of frames triggered by FSYNC pulses: fixed latency plus Gaussian jitter clipped at 2.5 sigma."""
    if t_trigger_s.size > 1 and float(np.min(np.diff(t_trigger_s))) < config.min_trigger_interval_s:
        raise TimingError(
            f"trigger pulses {float(np.min(np.diff(t_trigger_s))) * 1e3:.2f} ms apart are faster than the sensor's "
            f"{config.min_trigger_interval_s * 1e3:.2f} ms frame time: lower the trigger rate or shorten "
            "exposure/readout"
        )
    jitter = np.clip(keyed_normal((seed, Stream.TRIGGER_JITTER), trigger_index), -2.5, 2.5)
    out: F64 = t_trigger_s + (config.trigger_latency_us + config.trigger_jitter_us * jitter) * 1e-6
    return out


def frame_timings(
    *,
    session: int,
    sequence: I64,
    t_exposure_start_s: F64,
    trigger_index: I64 | None,
    t_trigger_s: F64 | None,
    config: TimingConfig,
    clock: DeviceClock,
    sync: HostClockSync,
    latency_s: F64,
) -> FrameTimings:
    """Full timing of frames from their exposure starts; arrival = end of readout + ``latency_s`` (no faults)."""
    n = sequence.shape[0]
    e, r = config.exposure_s, config.readout_s
    t0 = t_exposure_start_s
    if config.shutter == "rolling":
        t_mid, t_end = t0 + 0.5 * (e + r), t0 + e + r
    else:
        t_mid, t_end = t0 + 0.5 * e, t0 + e
    t_ro0, t_ro1 = t0 + e, t0 + e + r
    stamped = {"end": t_ro0, "middle": t0 + 0.5 * e, "start": t0}[config.timestamp_offset]
    device_ts = clock.to_device(stamped)
    return FrameTimings(
        session=np.full(n, session, dtype=np.int64),
        sequence=sequence.astype(np.int64, copy=False),
        trigger_index=np.full(n, -1, dtype=np.int64)
        if trigger_index is None
        else trigger_index.astype(np.int64),
        t_trigger_s=np.full(n, np.nan) if t_trigger_s is None else t_trigger_s.astype(np.float64),
        t_exposure_start_s=t0,
        t_exposure_mid_s=t_mid,
        t_exposure_end_s=t_end,
        t_readout_start_s=t_ro0,
        t_readout_end_s=t_ro1,
        t_stamped_s=stamped,
        device_ts_s=device_ts,
        host_ts_s=sync.to_host(device_ts),
        arrival_host_s=t_ro1 + latency_s,
        exposure_us=np.full(n, config.exposure_us),
        burst=np.zeros(n, dtype=np.bool_),
    )
