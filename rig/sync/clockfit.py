"""Online robust fit of one device's clock to the rig clock (host monotonic): offset, drift and their uncertainty.

Model, over a sliding window of device time (one pipeline session: a reconnect restarts the device clock at 0,
so the fit is reset)::

    rig(d) = d + y_ref + c0 + c1 * (d - d_c)          c1 = d(rig)/d(device) - 1 (about -drift)

Three kinds of measurement pin it, each with its own noise (and a robust per-source scale re-estimated from
the residuals, so a noisier link than configured is weighted down instead of breaking the fit):

- **references** ``(d, rig time of the event the timestamp marks)`` from hardware trigger pulses: the pulse's
  rig time plus the known trigger latency and exposure offset. Microsecond-level; they pin offset *and* drift.
  Their accuracy is that of the pulse times (the trigger box's pairing to the host clock) and of the configured
  trigger latency: a constant error there passes straight into the fit and cannot be seen from here.
- **host sync** ``(d, host_ts)`` from depthai's host-synced timestamps. depthai re-estimates the offset every
  few seconds (~150 us 1-sigma over USB) and converts with the latest estimate, which then ages with the
  device's drift (a sawtooth of up to drift * period). Only the first frame after each change of
  ``host_ts - device_ts`` is used, which samples each estimate fresh and removes the sawtooth bias; if the
  offset changes at every frame (a smoothing implementation), frames are thinned to ``host_min_spacing_s``.
  Unbiased in offset (to the extent depthai's round-trip estimate is), weak in drift.
- **arrivals** ``(d, arrival_host_s)``: arrival = capture + readout + link latency (jitter, rare spikes, queueing
  behind a stall). Only the lower envelope (per-bin minimum of ``arrival - d``) is used, with Huber weights and
  hard rejection of large residuals. The envelope's *slope* gives the drift precisely (~0.2 ppm over a minute),
  but its *level* is ``rig(d) + L`` with an unknown constant latency ``L`` (remaining readout + link floor,
  ~28 ms on an OAK over USB): ``L`` is a free parameter of the fit, so arrivals alone cannot tell the offset.
  With references or host sync present ``L`` is estimated (a useful link diagnostic); with arrivals only, the
  offset comes from a latency prior (``latency_prior_ms``, broad) and is reported as such (``pinned_by``).

What is observable, in short: drift always (arrivals); the absolute offset only from host sync (to ~50 us over a
minute) or trigger pulses (to the pulses' own accuracy); never from arrivals alone.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

logger = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]
B = npt.NDArray[np.bool_]

PinnedBy = Literal["references", "host", "latency_prior"]

_OFFSET_CHANGE_S = 1e-9  # a change of host_ts - device_ts larger than this is a new host sync estimate


class ClockFitConfig(BaseModel):
    """How one device clock is fitted to the rig clock."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    window_s: float = Field(
        default=60.0,
        gt=0.0,
        description="Sliding window of device time the fit uses, seconds: long enough to average host-sync "
        "noise, short enough that the drift is constant over it (wander ~0.3 ppm/hour is negligible).",
    )
    refit_interval_s: float = Field(
        default=1.0,
        gt=0.0,
        description="Refit at most this often, device seconds; sooner while the fit is young: whenever the "
        "data has grown by a tenth of its span (a session's first seconds).",
    )
    arrival_bin_s: float = Field(
        default=1.0,
        gt=0.0,
        description="Arrival lower envelope: one minimum per bin of this many device seconds.",
    )
    reference_sigma_us: float = Field(
        default=5.0,
        gt=0.0,
        description="1-sigma error of a pulse-derived reference time (trigger jitter), us.",
    )
    host_sigma_us: float = Field(
        default=150.0,
        gt=0.0,
        description="1-sigma error of one depthai host-sync estimate, us (USB ~150, PoE ~500).",
    )
    arrival_sigma_us: float = Field(
        default=100.0, gt=0.0, description="1-sigma spread of the per-bin arrival minima about a line, us."
    )
    latency_prior_ms: float = Field(
        default=30.0,
        description="Assumed timestamp-to-arrival latency, ms: used only when neither references nor host sync "
        "pin the offset (the offset is then as good as this guess).",
    )
    latency_prior_sigma_ms: float = Field(
        default=10.0, gt=0.0, description="1-sigma uncertainty of that assumed latency, ms."
    )
    drift_prior_sigma_ppm: float = Field(
        default=100.0,
        gt=0.0,
        description="Prior on the drift (crystal tolerance), ppm: keeps short fits sane.",
    )
    huber_k: float = Field(default=2.5, gt=0.0, description="Huber threshold, in sigmas of each source.")
    reject_k: float = Field(
        default=8.0,
        gt=0.0,
        description="Residuals beyond this many sigmas are rejected outright (spikes, stalls).",
    )
    host_min_spacing_s: float = Field(
        default=0.5, ge=0.0, description="At most one host-sync sample per this many device seconds."
    )
    max_samples: int = Field(
        default=20000, ge=16, description="Hard cap of reference samples kept (bounded memory)."
    )


@dataclass(frozen=True, slots=True)
class ClockEstimate:
    """One fit of a device clock: ``rig(d) = d + y_ref_s + offset_s + rate_error * (d - device_ref_s)``.

    ``offset_s`` is relative to ``y_ref_s`` (a bookkeeping constant, rig - device near the window), so that the
    numbers stay small and exact in float64.
    """

    session: int | None
    device_ref_s: float  # d_c: the device time the offset refers to
    y_ref_s: float
    offset_s: float  # c0
    rate_error: float  # c1 = d(rig)/d(device) - 1
    latency_s: float  # timestamp-to-arrival envelope latency L (meaningful only when pinned by refs/host)
    cov: tuple[tuple[float, float], tuple[float, float]]  # covariance of (c0, c1), s^2
    pinned_by: PinnedBy
    n_references: int
    n_host: int
    n_arrival_bins: int
    span_s: float  # device-time span of the data in the window
    device_newest_s: float
    host_bias_s: float  # mean host-sync residual against the fit (nan unless references pin the fit)
    reference_rms_s: float  # rms of the reference residuals (nan without references)

    @property
    def drift_ppm(self) -> float:
        """The device clock's rate error against the rig clock, ppm (> 0: the device runs fast)."""
        return (1.0 / (1.0 + self.rate_error) - 1.0) * 1e6

    def to_rig(self, device_ts_s: npt.ArrayLike) -> F64:
        """Rig times of device timestamps (any shape)."""
        d = np.asarray(device_ts_s, dtype=np.float64)
        out: F64 = d + self.y_ref_s + (self.offset_s + self.rate_error * (d - self.device_ref_s))
        return out

    def to_device(self, rig_s: npt.ArrayLike) -> F64:
        """Device times of rig times (the inverse map)."""
        t = np.asarray(rig_s, dtype=np.float64)
        # rig - y_ref - c0 + c1 * d_c = d * (1 + c1)
        out: F64 = (t - self.y_ref_s - self.offset_s + self.rate_error * self.device_ref_s) / (
            1.0 + self.rate_error
        )
        return out

    def sigma_s(self, device_ts_s: npt.ArrayLike) -> F64:
        """1-sigma uncertainty of ``to_rig`` at device timestamps (statistical; excludes unobservable biases)."""
        x = np.asarray(device_ts_s, dtype=np.float64) - self.device_ref_s
        (v00, v01), (_, v11) = self.cov
        out: F64 = np.sqrt(np.maximum(v00 + 2.0 * v01 * x + v11 * x * x, 0.0))
        return out


class _Samples:
    """A bounded, time-ordered buffer of (device time, value) pairs."""

    __slots__ = ("d", "v")

    def __init__(self) -> None:
        self.d: F64 = np.zeros(0)
        self.v: F64 = np.zeros(0)

    def __len__(self) -> int:
        return int(self.d.size)

    def add(self, d: F64, v: F64) -> None:
        if d.size:
            self.d = np.concatenate((self.d, d))
            self.v = np.concatenate((self.v, v))

    def trim(self, d_min: float, cap: int) -> None:
        keep = int(np.searchsorted(self.d, d_min, side="left")) if self.d.size else 0
        keep = max(keep, self.d.size - cap)
        if keep > 0:
            self.d, self.v = self.d[keep:], self.v[keep:]


class ClockFit:
    """Online robust fit of one device clock to the rig clock over a sliding window (see the module doc).

    Feed it in capture order; call ``reset(session)`` when the device reconnects (its clock restarts).
    ``estimate()`` refits when due and returns the latest ``ClockEstimate`` (None before any sample).
    """

    def __init__(self, config: ClockFitConfig | None = None, session: int | None = None) -> None:
        self.config = config if config is not None else ClockFitConfig()
        self._clear(session)

    def _clear(self, session: int | None) -> None:
        self.session = session
        self._refs = _Samples()
        self._host = _Samples()
        self._env = _Samples()  # closed arrival bins: (device time of the minimum, arrival - d)
        self._open_bin: int | None = None
        self._open_d = math.nan
        self._open_v = math.inf
        self._d_first = math.nan  # bin origin of the session
        self._d_newest = -math.inf
        self._last_host_offset = math.nan
        self._last_host_d = -math.inf
        self._estimate: ClockEstimate | None = None
        self._dirty = False
        self._fit_d = -math.inf

    # --- feeding ------------------------------------------------------------------------------------------

    def reset(self, session: int | None = None) -> None:
        """Forget everything: a new pipeline session (the device clock restarted)."""
        logger.debug("clock fit reset (session %s -> %s)", self.session, session)
        self._clear(session)

    def _advance(self, d: F64) -> None:
        if d.size == 0:
            return
        if math.isnan(self._d_first):
            self._d_first = float(d[0])
        self._d_newest = max(self._d_newest, float(np.max(d)))
        self._dirty = True

    def add_references(self, device_ts_s: npt.ArrayLike, rig_ts_s: npt.ArrayLike) -> None:
        """Pulse-derived references: the rig time of the very event each device timestamp marks."""
        d = np.atleast_1d(np.asarray(device_ts_s, dtype=np.float64))
        t = np.atleast_1d(np.asarray(rig_ts_s, dtype=np.float64))
        ok = np.isfinite(d) & np.isfinite(t)
        d, t = d[ok], t[ok]
        self._advance(d)
        self._refs.add(d, t - d)

    def add_host_sync(self, device_ts_s: npt.ArrayLike, host_ts_s: npt.ArrayLike) -> None:
        """depthai host-synced timestamps of the same frames (NaN where unavailable)."""
        d = np.atleast_1d(np.asarray(device_ts_s, dtype=np.float64))
        h = np.atleast_1d(np.asarray(host_ts_s, dtype=np.float64))
        ok = np.isfinite(d) & np.isfinite(h)
        d, h = d[ok], h[ok]
        if d.size == 0:
            return
        off = h - d
        prev = np.concatenate(([self._last_host_offset], off[:-1]))
        changed = ~(np.abs(off - prev) <= _OFFSET_CHANGE_S)  # NaN previous counts as a change
        picked: list[int] = []
        last_d = self._last_host_d
        for i in np.flatnonzero(changed):
            if d[i] - last_d >= self.config.host_min_spacing_s:
                picked.append(int(i))
                last_d = float(d[i])
        self._last_host_offset = float(off[-1])
        self._last_host_d = last_d
        self._advance(d)
        if picked:
            idx = np.asarray(picked, dtype=np.intp)
            self._host.add(d[idx], off[idx])

    def add_arrivals(self, device_ts_s: npt.ArrayLike, arrival_host_s: npt.ArrayLike) -> None:
        """Host arrival times of the same frames (only their lower envelope is used)."""
        d = np.atleast_1d(np.asarray(device_ts_s, dtype=np.float64))
        a = np.atleast_1d(np.asarray(arrival_host_s, dtype=np.float64))
        ok = np.isfinite(d) & np.isfinite(a)
        d, a = d[ok], a[ok]
        if d.size == 0:
            return
        self._advance(d)
        v = a - d
        bins = np.floor((d - self._d_first) / self.config.arrival_bin_s).astype(np.int64)
        order = np.lexsort((v, bins))  # by bin, then value: the first of each bin is its minimum
        b_sorted = bins[order]
        first = np.flatnonzero(np.concatenate(([True], b_sorted[1:] != b_sorted[:-1])))
        for j in first:
            i = int(order[j])
            self._bin_sample(int(bins[i]), float(d[i]), float(v[i]))

    def _bin_sample(self, b: int, d: float, v: float) -> None:
        if self._open_bin is None or b > self._open_bin:
            if self._open_bin is not None:
                self._env.add(np.array([self._open_d]), np.array([self._open_v]))
            self._open_bin, self._open_d, self._open_v = b, d, v
        elif b == self._open_bin and v < self._open_v:
            self._open_d, self._open_v = d, v
        # (an older bin cannot occur: frames of one session come in capture order)

    # --- fitting ------------------------------------------------------------------------------------------

    def estimate(self, force: bool = False) -> ClockEstimate | None:
        """The current fit, refitted first when new data arrived and a refit is due (or ``force``)."""
        if self._dirty:
            est = self._estimate
            since = self._d_newest - self._fit_d
            due = since >= min(self.config.refit_interval_s, 0.1 * est.span_s) if est is not None else True
            if force or due:
                self._refit()
        return self._estimate

    def _trim(self) -> None:
        d_min = self._d_newest - self.config.window_s
        cap = self.config.max_samples
        self._refs.trim(d_min, cap)
        self._host.trim(d_min, cap)
        self._env.trim(d_min, cap)

    def _refit(self) -> None:
        self._trim()
        self._dirty = False
        self._fit_d = self._d_newest
        c = self.config
        env_d, env_v = self._env.d, self._env.v
        if self._open_bin is not None:
            env_d = np.concatenate((env_d, [self._open_d]))
            env_v = np.concatenate((env_v, [self._open_v]))
        n_r, n_h, n_a = len(self._refs), len(self._host), int(env_d.size)
        if n_r + n_h + n_a == 0:
            self._estimate = None
            return
        d_all = np.concatenate((self._refs.d, self._host.d, env_d))
        v_all = np.concatenate((self._refs.v, self._host.v, env_v))
        src = np.concatenate((np.zeros(n_r, np.int8), np.ones(n_h, np.int8), np.full(n_a, 2, np.int8)))
        d_lo, d_hi = float(np.min(d_all)), float(np.max(d_all))
        d_c = 0.5 * (d_lo + d_hi)
        if n_r:
            y_ref = float(np.median(self._refs.v))
        elif n_h:
            y_ref = float(np.median(self._host.v))
        else:
            y_ref = float(np.min(env_v)) - c.latency_prior_ms * 1e-3
        x = d_all - d_c
        z = v_all - y_ref
        is_env = (src == 2).astype(np.float64)
        X = np.column_stack((np.ones_like(x), x, is_env))
        sigma0 = np.array([c.reference_sigma_us, c.host_sigma_us, c.arrival_sigma_us])[src] * 1e-6
        # Priors: drift about 0, latency about the prior (only decisive when nothing else pins the offset).
        P = np.diag(
            [0.0, 1.0 / (c.drift_prior_sigma_ppm * 1e-6) ** 2, 1.0 / (c.latency_prior_sigma_ms * 1e-3) ** 2]
        )
        mu = np.array([0.0, 0.0, c.latency_prior_ms * 1e-3])
        scale = np.ones(3)
        hub = np.ones_like(z)
        theta = np.zeros(3)
        cov = np.eye(3)
        for it in range(5):
            sigma = sigma0 * scale[src]
            w = hub / sigma**2
            A = (X * w[:, None]).T @ X + P
            rhs = (X * w[:, None]).T @ z + P @ mu
            try:
                cov = np.linalg.inv(A)
            except np.linalg.LinAlgError:
                cov = np.linalg.pinv(A)
            theta = cov @ rhs
            r = (z - X @ theta) / sigma
            u = np.abs(r)
            hub = np.where(u <= c.huber_k, 1.0, c.huber_k / np.maximum(u, 1e-300))
            if it >= 1:
                hub[u > c.reject_k] = 0.0
            if it == 0:  # robust per-source noise scale (never below the configured sigma)
                for s in range(3):
                    rs = r[src == s] * scale[s]
                    if rs.size >= 5:
                        mad = 1.4826 * float(np.median(np.abs(rs - np.median(rs))))
                        scale[s] = max(1.0, mad)
        res = z - X @ theta
        refs_res = res[src == 0]
        host_res = res[src == 1]
        pinned: PinnedBy = "references" if n_r else ("host" if n_h else "latency_prior")
        self._estimate = ClockEstimate(
            session=self.session,
            device_ref_s=d_c,
            y_ref_s=y_ref,
            offset_s=float(theta[0]),
            rate_error=float(theta[1]),
            latency_s=float(theta[2]),
            cov=((float(cov[0, 0]), float(cov[0, 1])), (float(cov[1, 0]), float(cov[1, 1]))),
            pinned_by=pinned,
            n_references=n_r,
            n_host=n_h,
            n_arrival_bins=n_a,
            span_s=d_hi - d_lo,
            device_newest_s=self._d_newest,
            host_bias_s=float(np.mean(host_res)) if (n_r and n_h) else math.nan,
            reference_rms_s=float(np.sqrt(np.mean(refs_res**2))) if n_r else math.nan,
        )
        logger.debug(
            "clock fit (session %s): %s-pinned, drift %.3f ppm, latency %.3f ms, sigma %.1f us, %d/%d/%d samples",
            self.session,
            pinned,
            self._estimate.drift_ppm,
            self._estimate.latency_s * 1e3,
            float(self._estimate.sigma_s(self._d_newest)) * 1e6,
            n_r,
            n_h,
            n_a,
        )


def naive_arrival_fit(device_ts_s: F64, arrival_host_s: F64) -> tuple[float, float]:
    """Baseline: plain least squares of arrival on device time, ``rig ~ a + b * d`` (returns a, b).

    What a first attempt does; biased by the whole link latency and pulled by spikes. For benchmarks only.
    """
    d0 = float(device_ts_s[0])
    x = device_ts_s - d0
    b, a = np.polyfit(x, arrival_host_s - device_ts_s, 1)
    return float(a) - d0 * float(b), 1.0 + float(b)
