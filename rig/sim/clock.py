"""Clocks of a simulated OAK-like camera: its own oscillator, the host-sync estimate, and the USB link latency.

Time bases (all in seconds, float64):
- *true* / rig time: the simulation's ground truth. The host clock *is* the rig clock in the simulator, so a
  host timestamp and a true time are on the same axis.
- *device* time: what the camera's own clock reads (``getTimestampDevice()`` on an OAK). It runs at
  ``1 + drift_ppm * 1e-6`` seconds per true second (plus an optional slow random-walk wander of that rate) and
  restarts from 0 when the device reboots (a reconnect).
- *host-synced* time: device time converted to host time with the offset that depthai's time-sync estimates
  (``getTimestamp()``); it is re-estimated every ``sync_period_s`` with ~100-200 us (1 sigma) error over USB, and
  between estimates the device's drift makes it age.

All randomness is *keyed*: a value is a pure function of (seed, stream, ..., index), so any frame can be
computed on its own, in any order, in any chunking, and gives the same numbers.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

_MASK64 = (1 << 64) - 1
_GOLDEN = 0x9E3779B97F4A7C15


class Stream:
    """Stream ids that keep each kind of random draw independent of the others."""

    CLOCK = 1
    WANDER = 2
    SYNC = 3
    LATENCY = 4
    SPIKE = 5
    SPIKE_SIZE = 6
    TRIGGER_JITTER = 7
    DROP = 8


def _mix_int(z: int) -> int:
    """SplitMix64 finaliser on a Python int (no numpy scalar overflow warnings)."""
    z &= _MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
    return z ^ (z >> 31)


def _mix_array(z: npt.NDArray[np.uint64]) -> npt.NDArray[np.uint64]:
    """SplitMix64 finaliser, vectorised (uint64 array arithmetic wraps silently)."""
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def keyed_uniform(key: Sequence[int], index: npt.ArrayLike) -> F64:
    """Uniform [0, 1) numbers, one per ``index``, a pure function of ``key`` (ints) and the index (ints)."""
    h = 0x6A09E667F3BCC908
    for k in key:
        h = _mix_int(h + _GOLDEN + (int(k) & _MASK64))
    idx = np.atleast_1d(np.asarray(index, dtype=np.int64)).view(np.uint64)
    with np.errstate(over="ignore"):
        z = _mix_array((idx + np.uint64(1)) * np.uint64(_GOLDEN) + np.uint64(h))
    return (z >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def keyed_normal(key: Sequence[int], index: npt.ArrayLike) -> F64:
    """Standard normal numbers, one per ``index`` (Box-Muller on two keyed uniforms)."""
    u1 = keyed_uniform((*key, 0), index)
    u2 = keyed_uniform((*key, 1), index)
    out: F64 = np.sqrt(-2.0 * np.log1p(-u1)) * np.cos(2.0 * np.pi * u2)
    return out


class ClockConfig(BaseModel):
    """A simulated device clock and the host's estimate of it."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    offset_s: float | None = Field(
        default=None,
        description="Device clock reading at rig time 0 (how long before it the device booted), seconds. "
        "None: drawn from the device seed, uniform in [10, 3600) s, as devices booted at different times.",
    )
    drift_ppm: float | None = Field(
        default=None,
        description="Rate error of the device oscillator, parts per million (device runs fast when > 0). "
        "None: drawn from the device seed, normal with sigma 10 ppm clipped to +-30 ppm (crystal tolerance).",
    )
    wander_ppm_per_sqrt_s: float = Field(
        default=0.0,
        ge=0.0,
        description="Random-walk wander of the drift rate (temperature), ppm per sqrt(second); 0 disables it. "
        "0.005 gives ~0.3 ppm of wander over an hour.",
    )
    wander_step_s: float = Field(
        default=1.0, gt=0.0, description="Knot spacing of the piecewise-linear wander model, seconds."
    )
    sync_error_us: float = Field(
        default=150.0,
        ge=0.0,
        description="1-sigma error of each host time-sync estimate, microseconds (OAK: < 200 us USB, < 500 us PoE).",
    )
    sync_period_s: float = Field(
        default=5.0,
        gt=0.0,
        description="How often the host re-estimates the device clock offset, seconds (depthai: 5 s).",
    )


class LinkConfig(BaseModel):
    """Latency of the device-to-host link (USB), from the end of a frame's readout to its arrival on the host.

    Defaults follow Luxonis' published figures: ~25-33 ms from the device timestamp (start of readout) to the
    host for 800p mono / 1080p colour over USB3 with ~0.5-0.8 ms standard deviation; with a ~13 ms readout that
    leaves ~15 ms after the end of readout.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    latency_ms: float = Field(
        default=15.0, ge=0.0, description="Minimum latency after the end of readout, ms."
    )
    jitter_ms: float = Field(
        default=0.7,
        ge=0.0,
        description="Scale of the half-normal latency jitter added on top, ms (capped at 4x).",
    )
    spike_probability: float = Field(
        default=0.002,
        ge=0.0,
        le=1.0,
        description="Chance per frame of a latency spike (host scheduling, USB).",
    )
    spike_min_ms: float = Field(default=20.0, ge=0.0, description="Smallest extra latency of a spike, ms.")
    spike_max_ms: float = Field(default=80.0, ge=0.0, description="Largest extra latency of a spike, ms.")
    transfer_ms: float = Field(
        default=3.0,
        ge=0.0,
        description="Time one frame occupies the link, ms: frames arrive in order at least this far apart, and a "
        "backlog after a stall arrives as a burst at this spacing.",
    )

    def max_latency_s(self) -> float:
        """An upper bound of one frame's latency after the end of its readout, seconds (before queueing)."""
        return (self.latency_ms + 4.0 * self.jitter_ms + max(self.spike_min_ms, self.spike_max_ms)) * 1e-3


class _Oscillator:
    """The device's free-running time base: device ticks as a function of true time, shared across reboots.

    ``ticks(t) = t + E(t)``: with no wander ``E(t) = drift * t``; with wander the rate is piecewise constant on
    knots ``t_j = j * step`` (j >= 0) and follows a random walk, and ``E`` is piecewise linear, so the map is
    monotonic and inverted exactly, segment by segment. Before t = 0 the first segment's rate is extrapolated.
    Knots are generated lazily in blocks (thread-safe) from keyed randomness, so they never depend on the order
    of queries.
    """

    _BLOCK = 4096

    def __init__(self, drift_ppm: float, wander_ppm_per_sqrt_s: float, step_s: float, seed: int) -> None:
        self.drift_ppm = drift_ppm
        self.wander = wander_ppm_per_sqrt_s
        self.step_s = step_s
        self.seed = seed
        self._lock = threading.Lock()
        # Knot j: true time t_j, excess E_j = ticks(t_j) - t_j, rate (ppm) on [t_j, t_{j+1}).
        self._t: F64 = np.zeros(0)
        self._e: F64 = np.zeros(0)
        self._ppm: F64 = np.zeros(0)

    @property
    def linear(self) -> bool:
        return self.wander == 0.0

    def _extend(self, t_max: float, ticks_max: float) -> tuple[F64, F64, F64]:
        if np.isnan(t_max) or np.isnan(ticks_max) or t_max == np.inf or ticks_max == np.inf:
            raise ValueError(
                f"clock queried at a non-finite time ({t_max}, {ticks_max}): pass finite seconds"
            )
        with self._lock:
            while self._t.size == 0 or self._t[-1] < t_max or self._t[-1] + self._e[-1] < ticks_max:
                n0 = self._t.size
                j = np.arange(n0, n0 + self._BLOCK, dtype=np.int64)
                steps = keyed_normal((self.seed, Stream.WANDER), j) * (self.wander * np.sqrt(self.step_s))
                if n0 == 0:
                    steps[0] = 0.0
                    ppm = self.drift_ppm + np.cumsum(steps)
                    e_start = 0.0
                else:
                    ppm = self._ppm[-1] + np.cumsum(steps)
                    e_start = float(self._e[-1] + self._ppm[-1] * 1e-6 * self.step_s)
                e = e_start + np.concatenate(([0.0], np.cumsum(ppm[:-1] * 1e-6 * self.step_s)))
                self._t = np.concatenate((self._t, j.astype(np.float64) * self.step_s))
                self._e = np.concatenate((self._e, e))
                self._ppm = np.concatenate((self._ppm, ppm))
            return self._t, self._e, self._ppm

    def ticks(self, t_true_s: F64) -> F64:
        if self.linear:
            out: F64 = t_true_s + t_true_s * (self.drift_ppm * 1e-6)
            return out
        t_max = float(np.max(t_true_s)) if t_true_s.size else 0.0
        knots_t, knots_e, knots_ppm = self._extend(t_max, -np.inf)
        j = np.clip(np.floor(t_true_s / self.step_s).astype(np.int64), 0, knots_t.size - 1)
        out = t_true_s + knots_e[j] + (t_true_s - knots_t[j]) * (knots_ppm[j] * 1e-6)
        return out

    def true_time(self, ticks_s: F64) -> F64:
        if self.linear:
            out: F64 = ticks_s / (1.0 + self.drift_ppm * 1e-6)
            return out
        d_max = float(np.max(ticks_s)) if ticks_s.size else 0.0
        knots_t, knots_e, knots_ppm = self._extend(-np.inf, d_max)
        j = np.clip(np.searchsorted(knots_t + knots_e, ticks_s, side="right") - 1, 0, knots_t.size - 1)
        out = knots_t[j] + (ticks_s - knots_t[j] - knots_e[j]) / (1.0 + knots_ppm[j] * 1e-6)
        return out

    def rate_ppm(self, t_true_s: F64) -> F64:
        if self.linear:
            return np.full(t_true_s.shape, self.drift_ppm)
        knots_t, _, knots_ppm = self._extend(float(np.max(t_true_s)) if t_true_s.size else 0.0, -np.inf)
        j = np.clip(np.floor(t_true_s / self.step_s).astype(np.int64), 0, knots_t.size - 1)
        out: F64 = knots_ppm[j]
        return out


@dataclass(frozen=True, slots=True)
class DeviceClock:
    """One boot of a device's clock: ``device = ticks(t) - ticks(epoch_true_s) + reading_at_epoch_s``.

    Vectorised both ways and exactly invertible (up to float64 rounding, ~1e-13 s at an hour).
    """

    oscillator: _Oscillator = field(repr=False)
    epoch_true_s: float
    reading_at_epoch_s: float

    @classmethod
    def from_config(cls, config: ClockConfig, seed: int) -> DeviceClock:
        """The clock of a device that booted before rig time 0; unset offset/drift are drawn from ``seed``."""
        offset = config.offset_s
        if offset is None:
            offset = 10.0 + 3590.0 * float(keyed_uniform((seed, Stream.CLOCK), [0])[0])
        drift = config.drift_ppm
        if drift is None:
            drift = float(np.clip(10.0 * keyed_normal((seed, Stream.CLOCK), [1])[0], -30.0, 30.0))
        osc = _Oscillator(drift, config.wander_ppm_per_sqrt_s, config.wander_step_s, seed)
        return cls(osc, 0.0, offset)

    @property
    def drift_ppm(self) -> float:
        """The oscillator's rate error at t = 0, ppm."""
        return self.oscillator.drift_ppm

    def _tick0(self) -> float:
        return float(self.oscillator.ticks(np.array([self.epoch_true_s]))[0])

    def to_device(self, t_true_s: npt.ArrayLike) -> F64:
        """Device clock readings at true times (any shape)."""
        t = np.asarray(t_true_s, dtype=np.float64)
        out: F64 = (self.oscillator.ticks(t.ravel()) - self._tick0() + self.reading_at_epoch_s).reshape(
            t.shape
        )
        return out

    def to_true(self, t_device_s: npt.ArrayLike) -> F64:
        """True times at which the device clock reads ``t_device_s`` (any shape)."""
        d = np.asarray(t_device_s, dtype=np.float64)
        ticks = d.ravel() - self.reading_at_epoch_s + self._tick0()
        out: F64 = self.oscillator.true_time(ticks).reshape(d.shape)
        return out

    def rate_ppm(self, t_true_s: npt.ArrayLike) -> F64:
        """The oscillator's rate error at true times, ppm (drift plus wander)."""
        t = np.asarray(t_true_s, dtype=np.float64)
        out: F64 = self.oscillator.rate_ppm(t.ravel()).reshape(t.shape)
        return out

    def restarted(self, at_true_s: float) -> DeviceClock:
        """The same oscillator after a reboot at ``at_true_s``: the clock reads 0 there."""
        return DeviceClock(self.oscillator, float(at_true_s), 0.0)


@dataclass(frozen=True, slots=True)
class HostClockSync:
    """The host's estimate of one device boot's clock, as depthai's time-sync keeps it.

    At ``start_true_s + k * period_s`` (k >= 0) the host measures the device-to-host offset with a Gaussian error;
    a device timestamp is converted with the latest estimate made at or before the event it stamps, so the
    host-synced time errs by that estimate's error plus the drift accumulated since (50 ppm * 5 s = 250 us).
    """

    clock: DeviceClock
    start_true_s: float
    period_s: float
    error_s: float
    key: tuple[int, ...]

    @classmethod
    def from_config(
        cls, clock: DeviceClock, config: ClockConfig, start_true_s: float, seed: int, session: int
    ) -> HostClockSync:
        return cls(
            clock,
            start_true_s,
            config.sync_period_s,
            config.sync_error_us * 1e-6,
            (seed, Stream.SYNC, session),
        )

    def estimate_index(self, t_true_s: npt.ArrayLike) -> I64:
        """Index of the sync estimate in force at true times (0 before the first re-estimate)."""
        t = np.asarray(t_true_s, dtype=np.float64)
        k: I64 = np.maximum(np.floor((t - self.start_true_s) / self.period_s), 0).astype(np.int64)
        return k

    def offset_estimate_s(self, k: npt.ArrayLike) -> F64:
        """The host's estimate of ``host - device`` made at sync ``k``."""
        kk = np.asarray(k, dtype=np.int64)
        s_k = self.start_true_s + kk * self.period_s
        err = keyed_normal(self.key, kk.ravel()).reshape(kk.shape) * self.error_s
        out: F64 = s_k - self.clock.to_device(s_k) + err
        return out

    def to_host(self, device_ts_s: npt.ArrayLike) -> F64:
        """Host-synced timestamps (``getTimestamp()``) of device timestamps (``getTimestampDevice()``)."""
        d = np.asarray(device_ts_s, dtype=np.float64)
        k = self.estimate_index(self.clock.to_true(d))
        out: F64 = d + self.offset_estimate_s(k)
        return out

    def max_error_s(self, n_sigma: float = 4.0) -> float:
        """A bound of ``|host-synced - true|``: n sigma of the estimate plus drift over one period (at t = 0 rate)."""
        return n_sigma * self.error_s + (abs(self.clock.drift_ppm) + 1.0) * 1e-6 * self.period_s


@dataclass(frozen=True, slots=True)
class HostLink:
    """Latency of frames over the device-to-host link: floor + half-normal jitter + rare uniform spikes."""

    config: LinkConfig
    seed: int

    def latency_s(self, session: int, sequence: npt.ArrayLike) -> F64:
        """Latency after end of readout of frames ``sequence`` of pipeline session ``session``, seconds."""
        c = self.config
        seq = np.asarray(sequence, dtype=np.int64)
        jitter = (
            np.minimum(np.abs(keyed_normal((self.seed, Stream.LATENCY, session), seq)), 4.0) * c.jitter_ms
        )
        spike = keyed_uniform((self.seed, Stream.SPIKE, session), seq) < c.spike_probability
        size = c.spike_min_ms + (c.spike_max_ms - c.spike_min_ms) * keyed_uniform(
            (self.seed, Stream.SPIKE_SIZE, session), seq
        )
        out: F64 = (c.latency_ms + jitter + np.where(spike, size, 0.0)) * 1e-3
        return out.reshape(seq.shape)

    @property
    def transfer_s(self) -> float:
        return self.config.transfer_ms * 1e-3

    def max_latency_s(self) -> float:
        return self.config.max_latency_s()
