"""Sync accuracy: trigger-index assignment and clock-fit error against simulator truth, with baselines.

For 4 and 16 simulated cameras over ~5 minutes at 30 fps (device clocks offset 10-3600 s, drifts within
+-30 ppm, depthai-like host sync ~150 us, USB latency with spikes, 1% drops, a reconnect on cam1 and a stall burst
on cam2), frames go through ``rig.sync`` in one-second chunks of arrival time:

- **hardware sync** (FSYNC pulses known in rig time): share of frames given their true trigger index; clock-fit
  error = |fitted rig time of the device timestamp - true time of the instant it marks| (median, p95, max, us);
  sync-set spread. Also with a 20 ms exposure (the end-of-exposure timestamp lands past half a period).
- **software sync** (free running, no pulses): clock-fit error from host sync + arrival envelope; set spread.

Baselines measured in the same run: naive assignment = nearest pulse to depthai's host timestamp as is; naive
clock fit = plain least squares of arrival on device time per session; and depthai's own host timestamp error.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from rig.sim.clock import ClockConfig
from rig.sim.device import SimDevice, SimDeviceConfig
from rig.sim.faults import FaultConfig, FaultWindowConfig
from rig.sim.timing import FrameTimings, PeriodicTrigger, TimingConfig
from rig.sync.assign import AssignedBatch, FrameBatch, PulseTimeline, TriggerAssigner, naive_assign
from rig.sync.clockfit import naive_arrival_fit
from rig.sync.syncsets import SyncSet, SyncSetAssembler, SyncSetConfig

logger = logging.getLogger(__name__)

RATE_HZ = 30.0
DURATION_S = 300.0


def _devices(n: int, exposure_us: float = 8000.0, seed: int = 7) -> list[SimDevice]:
    rng = np.random.default_rng(seed + n)
    out = []
    for i in range(n):
        faults = FaultConfig(
            drop_rate=0.01,
            disconnects=(FaultWindowConfig(at_s=100.0, duration_s=3.0),) if i == 1 else (),
            stalls=(FaultWindowConfig(at_s=150.0, duration_s=1.5),) if i == 2 else (),
        )
        cfg = SimDeviceConfig(
            seed=1000 * seed + i,
            report_trigger_index=False,
            clock=ClockConfig(
                offset_s=float(rng.uniform(10.0, 3600.0)), drift_ppm=float(rng.uniform(-30.0, 30.0))
            ),
            timing=TimingConfig(fps=RATE_HZ, exposure_us=exposure_us),
            faults=faults,
        )
        out.append(SimDevice(f"cam{i}", cfg))
    return out


def _run(
    truth: dict[str, FrameTimings], trigger: PeriodicTrigger | None
) -> tuple[dict[str, AssignedBatch], list[SyncSet], float]:
    assigner = TriggerAssigner(hardware=trigger is not None)
    asm = SyncSetAssembler(
        list(truth), SyncSetConfig(fps=RATE_HZ), mode="hardware" if trigger else "software"
    )
    parts: dict[str, list[AssignedBatch]] = {cid: [] for cid in truth}
    sets: list[SyncSet] = []
    end = max(float(np.max(t.arrival_host_s)) for t in truth.values())
    t0 = time.perf_counter()
    for c in range(math.ceil(end) + 1):
        out: list[AssignedBatch] = []
        if trigger is not None:
            out += assigner.add_pulses(*trigger.pulses(c, c + 1.0), now_host_s=float(c))
        for cid, ft in truth.items():
            m = (ft.arrival_host_s >= c) & (ft.arrival_host_s < c + 1)
            out.append(assigner.push(FrameBatch.from_timings(cid, ft.select(m)), now_host_s=c + 1.0))
        out = [o for o in out + assigner.poll(c + 1.0) if len(o)]
        for o in out:
            parts[o.camera_id].append(o)
        sets += asm.push_batches(out) + asm.poll(c + 1.0)
    for o in assigner.flush():
        parts[o.camera_id].append(o)
        sets += asm.push_batches([o])
    sets += asm.flush()
    wall = time.perf_counter() - t0
    return {cid: AssignedBatch.concatenate(cid, p) for cid, p in parts.items()}, sets, wall


def _stats_us(x: np.ndarray) -> dict[str, float]:
    return {
        "median": round(float(np.median(x)), 2),
        "p95": round(float(np.percentile(x, 95)), 2),
        "max": round(float(np.max(x)), 2),
    }


def _naive_fit_error_us(t: FrameTimings) -> np.ndarray:
    errs = []
    for s in np.unique(t.session):
        ft = t.select(t.session == s)
        a, b = naive_arrival_fit(ft.device_ts_s, ft.arrival_host_s)
        errs.append(np.abs(a + b * ft.device_ts_s - ft.t_stamped_s) * 1e6)
    return np.concatenate(errs)


def _sets_summary(sets: Sequence[SyncSet]) -> dict[str, Any]:
    spreads = np.array([s.spread_us for s in sets if len(s.frames) >= 2])
    return {
        "sets": len(sets),
        "complete_share": round(float(np.mean([s.complete for s in sets])), 4),
        "spread_us": _stats_us(spreads),
    }


def _scenario(n: int, hardware: bool, exposure_us: float = 8000.0) -> dict[str, Any]:
    devices = _devices(n, exposure_us)
    trigger = PeriodicTrigger(RATE_HZ) if hardware else None
    truth = {d.camera_id: d.schedule(0.0, DURATION_S, trigger) for d in devices}
    assigned, sets, wall = _run(truth, trigger)
    frames = sum(len(t) for t in truth.values())
    ours = np.concatenate([np.abs(assigned[c].t_stamp_rig_s - truth[c].t_stamped_s) * 1e6 for c in truth])
    host = np.concatenate([np.abs(t.host_ts_s - t.t_stamped_s) * 1e6 for t in truth.values()])
    naive_fit = np.concatenate([_naive_fit_error_us(t) for t in truth.values()])
    out: dict[str, Any] = {
        "cameras": n,
        "frames": frames,
        "seconds": DURATION_S,
        "exposure_us": exposure_us,
        "clock_fit_error_us": _stats_us(ours),
        "baseline_naive_lsq_arrival_fit_error_us": _stats_us(naive_fit),
        "baseline_depthai_host_ts_error_us": _stats_us(host),
        "sync_sets": _sets_summary(sets),
        "processing_frames_per_s": round(frames / wall),
    }
    if hardware:
        right = sum(int(np.count_nonzero(assigned[c].trigger_index == truth[c].trigger_index)) for c in truth)
        pulses = PulseTimeline()
        pulses.add(*PeriodicTrigger(RATE_HZ).pulses(-1.0, DURATION_S + 1.0))
        naive_right = sum(
            int(np.count_nonzero(naive_assign(t.host_ts_s, pulses) == t.trigger_index))
            for t in truth.values()
        )
        out["assigned_right_share"] = right / frames
        out["baseline_naive_host_ts_rounding_right_share"] = round(naive_right / frames, 6)
        out["min_margin_ms"] = round(min(float(np.nanmin(assigned[c].margin_s)) for c in truth) * 1e3, 3)
    return out


def run() -> dict[str, Any]:
    """All scenarios, for 4 and 16 cameras."""
    logging.getLogger("rig.sync").setLevel(logging.WARNING)
    result: dict[str, Any] = {}
    for n in (4, 16):
        result[f"hardware_{n}cams"] = _scenario(n, hardware=True)
        result[f"hardware_{n}cams_exposure_20ms"] = _scenario(n, hardware=True, exposure_us=20000.0)
        result[f"software_{n}cams"] = _scenario(n, hardware=False)
    return result


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    logger.info("running the sync benchmark")
    print(json.dumps(run(), indent=2))
