"""Clock fits and trigger-index assignment against simulator truth (rig.sync.clockfit, rig.sync.assign).

The simulated rig runs minutes of 30 fps frames through ``SimDevice.schedule()`` (timing only, no rendering):
device clocks with offsets of 10-3600 s and drifts up to +-30 ppm, depthai-like host sync (~150 us), USB latency
with jitter and spikes, drops, a reconnect (device clock restarts at 0) and a stall burst. Frames reach the
assigner in one-second chunks of arrival time, with the pulses reported up to the end of each chunk.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import pytest

from rig.packets import FramePacket
from rig.sim.clock import ClockConfig, LinkConfig
from rig.sim.device import SimDevice, SimDeviceConfig
from rig.sim.faults import FaultConfig, FaultWindowConfig
from rig.sim.timing import FrameTimings, PeriodicTrigger, TimingConfig, TriggerSource
from rig.sync.assign import (
    AssignedBatch,
    AssignerConfig,
    FrameBatch,
    Match,
    PulseTimeline,
    TimestampModel,
    TriggerAssigner,
    naive_assign,
)
from rig.sync.clockfit import ClockFit, naive_arrival_fit
from rig.sync.syncsets import SyncSet, SyncSetAssembler

RATE_HZ = 30.0

# --- the harness (also used by test_syncsets and test_monitor) ----------------------------------------------


def make_devices(
    n: int,
    *,
    offsets_s: Sequence[float] = (10.0, 500.0, 2000.0, 3600.0),
    drifts_ppm: Sequence[float] = (-30.0, -10.0, 15.0, 30.0),
    timing: TimingConfig | None = None,
    faults: dict[int, FaultConfig] | None = None,
    drop_rate: float = 0.01,
    seed0: int = 0,
    link: LinkConfig | None = None,
) -> list[SimDevice]:
    """``n`` simulated cameras (raw OAK packets: no trigger index reported)."""
    devices = []
    for i in range(n):
        f = (faults or {}).get(i, FaultConfig())
        f = f.model_copy(update={"drop_rate": drop_rate})
        cfg = SimDeviceConfig(
            seed=seed0 + i,
            report_trigger_index=False,
            clock=ClockConfig(
                offset_s=offsets_s[i % len(offsets_s)], drift_ppm=drifts_ppm[i % len(drifts_ppm)]
            ),
            timing=timing or TimingConfig(fps=RATE_HZ),
            faults=f,
            link=link or LinkConfig(),
        )
        devices.append(SimDevice(f"cam{i}", cfg))
    return devices


def standard_faults() -> dict[int, FaultConfig]:
    """cam1 reconnects at 60 s (3 s away), cam2 stalls at 90 s for 1.5 s (a burst of 4 old frames follows)."""
    return {
        1: FaultConfig(disconnects=(FaultWindowConfig(at_s=60.0, duration_s=3.0),)),
        2: FaultConfig(stalls=(FaultWindowConfig(at_s=90.0, duration_s=1.5),)),
    }


@dataclass
class RigRun:
    truth: dict[str, FrameTimings]
    assigned: dict[str, AssignedBatch]
    sets: list[SyncSet] = field(default_factory=list)
    assigner: TriggerAssigner | None = None

    def aligned(self, cid: str) -> tuple[FrameTimings, AssignedBatch]:
        """Truth and assignment of a camera, frame by frame (both in arrival order)."""
        t, a = self.truth[cid], self.assigned[cid]
        assert len(t) == len(a), f"{cid}: {len(a)} frames assigned of {len(t)}"
        assert np.array_equal(t.sequence, a.frames.sequence) and np.array_equal(t.session, a.frames.session)
        return t, a


def run_rig(
    devices: Sequence[SimDevice],
    t_end_s: float,
    trigger: TriggerSource | None,
    *,
    config: AssignerConfig | None = None,
    hide_host: bool = False,
    pulse_error_s: float = 0.0,
    pulse_report_lag_s: float = 0.0,
    pulses_until_s: float = math.inf,
    drop_pulse_indices: Sequence[int] = (),
    assembler: SyncSetAssembler | None = None,
    chunk_s: float = 1.0,
    schedules: dict[str, FrameTimings] | None = None,
    hardware: bool | None = None,
) -> RigRun:
    """Drive the assigner (and optionally an assembler) with a simulated rig, chunk by chunk of arrival time."""
    truth = schedules or {d.camera_id: d.schedule(0.0, t_end_s, trigger) for d in devices}
    assigner = TriggerAssigner(config, hardware=(trigger is not None) if hardware is None else hardware)
    parts: dict[str, list[AssignedBatch]] = {cid: [] for cid in truth}
    sets: list[SyncSet] = []
    last_arrival = max(float(np.max(t.arrival_host_s)) for t in truth.values() if len(t))
    n_chunks = math.ceil((last_arrival + 1e-9) / chunk_s) + 1
    pulse_lo = -1.0

    def collect(batches: Sequence[AssignedBatch], now: float) -> None:
        for b in batches:
            parts[b.camera_id].append(b)
        if assembler is not None:
            sets.extend(assembler.push_batches(batches))
            sets.extend(assembler.poll(now))

    for c in range(n_chunks):
        t_hi = (c + 1) * chunk_s
        released: list[AssignedBatch] = []
        if trigger is not None:
            p_hi = min(t_hi - pulse_report_lag_s, pulses_until_s)
            if p_hi > pulse_lo:
                idx, t = trigger.pulses(pulse_lo, p_hi)
                keep = ~np.isin(idx, np.asarray(drop_pulse_indices, dtype=np.int64))
                released += assigner.add_pulses(idx[keep], t[keep] + pulse_error_s, now_host_s=c * chunk_s)
                pulse_lo = p_hi
        for cid, ft in truth.items():
            m = (ft.arrival_host_s >= c * chunk_s) & (ft.arrival_host_s < t_hi)
            b = FrameBatch.from_timings(cid, ft.select(m))
            if hide_host:
                b = replace(b, host_ts_s=np.full(len(b), np.nan))
            released.append(assigner.push(b, now_host_s=t_hi))
        released += assigner.poll(t_hi)
        collect([r for r in released if len(r)], t_hi)
    if trigger is not None and min(n_chunks * chunk_s, pulses_until_s) > pulse_lo:  # the last reports
        idx, t = trigger.pulses(pulse_lo, min(n_chunks * chunk_s, pulses_until_s))
        keep = ~np.isin(idx, np.asarray(drop_pulse_indices, dtype=np.int64))
        collect(assigner.add_pulses(idx[keep], t[keep] + pulse_error_s), n_chunks * chunk_s)
    collect(assigner.flush(), math.inf)
    if assembler is not None:
        sets.extend(assembler.flush())
    assigned = {cid: AssignedBatch.concatenate(cid, p) for cid, p in parts.items()}
    return RigRun(truth, assigned, sets, assigner)


def fit_error_us(t: FrameTimings, a: AssignedBatch) -> np.ndarray:
    """|fitted rig time of each device timestamp - true time of the instant it marks|, us."""
    out: np.ndarray = np.abs(a.t_stamp_rig_s - t.t_stamped_s) * 1e6
    return out


# --- clock fit ------------------------------------------------------------------------------------------------


def _feed_fit(ft: FrameTimings, *, host: bool, refs: bool, t_end: float) -> tuple[ClockFit, np.ndarray]:
    """Feed one camera's frames to a fit second by second, mapping each second with the fit before it."""
    fit = ClockFit()
    errs = []
    for c in range(int(t_end) + 1):
        m = (ft.arrival_host_s >= c) & (ft.arrival_host_s < c + 1)
        d = ft.device_ts_s[m]
        est = fit.estimate()
        if est is not None and c >= 5:
            errs.append(np.abs(est.to_rig(d) - ft.t_stamped_s[m]) * 1e6)
        fit.add_arrivals(d, ft.arrival_host_s[m])
        if host:
            fit.add_host_sync(d, ft.host_ts_s[m])
        if refs:
            fit.add_references(d, ft.t_stamped_s[m])
    return fit, np.concatenate(errs)


def test_host_sync_and_arrivals_pin_offset_and_drift_without_pulses() -> None:
    devices = make_devices(4, drop_rate=0.01)
    for dev in devices:
        ft = dev.schedule(0.0, 180.0, None)  # free running
        fit, err = _feed_fit(ft, host=True, refs=False, t_end=180.0)
        est = fit.estimate(force=True)
        assert est is not None and est.pinned_by == "host"
        assert abs(est.drift_ppm - dev.clock.drift_ppm) < 1.0
        assert abs(est.latency_s - float(np.min(ft.arrival_host_s - ft.t_stamped_s))) < 0.5e-3
        assert np.median(err) < 100.0 and np.percentile(err, 95) < 300.0, np.percentile(err, [50, 95])
        # its uncertainty is honest: ~all errors within 3 sigma of the fit at the window's end
        assert float(est.sigma_s(est.device_newest_s)) * 1e6 < 150.0


def test_arrivals_alone_see_the_drift_but_not_the_latency() -> None:
    dev = make_devices(1, drifts_ppm=(25.0,))[0]
    ft = dev.schedule(0.0, 120.0, None)
    fit, err = _feed_fit(ft, host=False, refs=False, t_end=120.0)
    est = fit.estimate(force=True)
    assert est is not None and est.pinned_by == "latency_prior"
    assert abs(est.drift_ppm - 25.0) < 1.0  # the envelope's slope is observable
    true_latency = float(np.min(ft.arrival_host_s - ft.t_stamped_s))  # readout + link floor, ~28 ms
    bias_us = (est.latency_s - true_latency) * 1e6  # the offset is only as good as the latency prior
    assert abs(np.median(err) - abs(bias_us)) < 100.0
    assert float(est.sigma_s(est.device_newest_s)) > 5e-3  # and the fit says so


def test_pulse_references_pin_the_fit_to_microseconds_and_spikes_do_not_pull_it() -> None:
    link = LinkConfig(spike_probability=0.02)  # ten times the default spike rate
    dev = make_devices(1, drifts_ppm=(-30.0,), link=link)[0]
    ft = dev.schedule(0.0, 120.0, PeriodicTrigger(RATE_HZ))
    fit, err = _feed_fit(ft, host=True, refs=True, t_end=120.0)
    est = fit.estimate(force=True)
    assert est is not None and est.pinned_by == "references"
    assert np.median(err) < 1.0 and np.max(err) < 5.0
    assert abs(est.drift_ppm + 30.0) < 0.05
    assert abs(est.host_bias_s) < 100e-6  # host sync agrees with the pulses (a trigger-following camera)
    # baseline: plain least squares of arrival on device time carries the whole latency and the spikes
    a, b = naive_arrival_fit(ft.device_ts_s, ft.arrival_host_s)
    naive = np.abs(a + b * ft.device_ts_s - ft.t_stamped_s) * 1e6
    assert np.median(naive) > 25_000.0


def test_fit_resets_per_session_and_stays_bounded() -> None:
    dev = make_devices(
        1, faults={0: FaultConfig(disconnects=(FaultWindowConfig(at_s=40.0, duration_s=2.0),))}
    )[0]
    ft = dev.schedule(0.0, 200.0, None)
    fit = ClockFit()
    for c in range(200):
        m = (ft.arrival_host_s >= c) & (ft.arrival_host_s < c + 1)
        for s in np.unique(ft.session[m]):
            mm = m & (ft.session == s)
            if fit.session != int(s):
                fit.reset(int(s))
            fit.add_arrivals(ft.device_ts_s[mm], ft.arrival_host_s[mm])
            fit.add_host_sync(ft.device_ts_s[mm], ft.host_ts_s[mm])
            fit.add_references(ft.device_ts_s[mm], ft.t_stamped_s[mm])
        fit.estimate()
    est = fit.estimate(force=True)
    assert est is not None and est.session == 1
    assert est.n_references <= 61 * RATE_HZ + 1 and est.n_arrival_bins <= 62 and est.n_host <= 14
    last = ft.select(ft.session == 1)
    assert np.max(np.abs(est.to_rig(last.device_ts_s[-300:]) - last.t_stamped_s[-300:])) < 2e-6
    assert np.allclose(est.to_device(est.to_rig(last.device_ts_s)), last.device_ts_s, rtol=0, atol=1e-9)


# --- trigger-index assignment ---------------------------------------------------------------------------------


@pytest.mark.parametrize("hide_host", [False, True], ids=["host-sync", "arrival-only"])
def test_every_frame_gets_its_true_trigger_index(hide_host: bool) -> None:
    """4 cameras, 3 minutes, offsets 10-3600 s, drifts -30..+30 ppm, 1% drops, a reconnect and a stall burst."""
    devices = make_devices(4, faults=standard_faults())
    run = run_rig(devices, 180.0, PeriodicTrigger(RATE_HZ), hide_host=hide_host)
    assert run.assigner is not None
    for dev in devices:
        t, a = run.aligned(dev.camera_id)
        assert np.all(a.status <= Match.BOOTSTRAP), np.bincount(a.status)
        wrong = np.flatnonzero(a.trigger_index != t.trigger_index)
        assert wrong.size == 0, f"{dev.camera_id}: {wrong.size} frames misassigned, first at {wrong[:5]}"
        assert np.min(a.margin_s) > 10e-3  # the nearest wrong answer is always > 10 ms away
        err = fit_error_us(t, a)
        assert np.median(err) < 20.0 and np.max(err) < 50.0, np.percentile(err, [50, 95, 100])
        st = run.assigner.stats()[dev.camera_id]
        assert st.causality_violations == 0 and st.disagreements == 0
        assert st.sessions == (2 if dev.camera_id == "cam1" else 1)
        assert (st.bootstraps_by_arrival if hide_host else st.bootstraps_by_host) == st.sessions
    # the reconnected camera was bootstrapped again on its new clock
    t1, a1 = run.aligned("cam1")
    assert set(np.unique(a1.status[t1.session == 1][:8])) == {Match.BOOTSTRAP}
    assert np.count_nonzero(run.truth["cam2"].burst) == 4


@pytest.mark.parametrize("seed", range(6))
def test_bootstrap_by_arrival_is_exact_on_random_rigs(seed: int) -> None:
    """Random clocks and reconnect times; no host sync: the arrival rule alone decides every session."""
    rng = np.random.default_rng(seed)
    offsets = tuple(rng.uniform(10.0, 3600.0, 3))
    drifts = tuple(rng.uniform(-30.0, 30.0, 3))
    faults = {
        0: FaultConfig(disconnects=(FaultWindowConfig(at_s=float(rng.uniform(5, 30)), duration_s=2.0),)),
        1: FaultConfig(
            disconnects=(
                FaultWindowConfig(at_s=float(rng.uniform(5, 30)), duration_s=float(rng.uniform(1, 4))),
            ),
            stalls=(FaultWindowConfig(at_s=float(rng.uniform(35, 45)), duration_s=0.7),),
        ),
    }
    devices = make_devices(
        3, offsets_s=offsets, drifts_ppm=drifts, faults=faults, seed0=100 * seed, drop_rate=0.03
    )
    trigger = PeriodicTrigger(RATE_HZ, t0_s=float(rng.uniform(0.0, 0.05)))
    run = run_rig(devices, 50.0, trigger, hide_host=True)
    for dev in devices:
        t, a = run.aligned(dev.camera_id)
        assert np.array_equal(a.trigger_index, t.trigger_index)


def test_bootstrap_at_60_fps_and_global_shutter_middle_timestamps() -> None:
    timing = TimingConfig(
        fps=60.0, exposure_us=4000.0, readout_ms=10.0, shutter="global", timestamp_offset="middle"
    )
    model = TimestampModel(readout_ms=10.0, shutter="global", timestamp_offset="middle")
    devices = make_devices(2, timing=timing, faults=standard_faults(), drop_rate=0.02)
    run = run_rig(
        devices, 100.0, PeriodicTrigger(60.0), config=AssignerConfig(timestamps=model), hide_host=True
    )
    for dev in devices:
        t, a = run.aligned(dev.camera_id)
        assert np.array_equal(a.trigger_index, t.trigger_index)
        assert np.median(np.abs(a.t_mid_rig_s - t.t_exposure_mid_s)) * 1e6 < 20.0


def test_pulses_reported_late_make_frames_wait_not_misassign() -> None:
    devices = make_devices(2, faults=standard_faults())
    run = run_rig(devices, 60.0, PeriodicTrigger(RATE_HZ), pulse_report_lag_s=0.3, chunk_s=0.1)
    for dev in devices:
        t, a = run.aligned(dev.camera_id)
        assert np.array_equal(a.trigger_index, t.trigger_index)


def test_box_pairing_error_shifts_the_fit_but_not_the_indices() -> None:
    """A constant error in the pulses' host times (box-to-host pairing) is unobservable: it moves every fit."""
    devices = make_devices(2)
    run = run_rig(devices, 40.0, PeriodicTrigger(RATE_HZ), pulse_error_s=400e-6)
    for dev in devices:
        t, a = run.aligned(dev.camera_id)
        assert np.array_equal(a.trigger_index, t.trigger_index)
        err = (a.t_stamp_rig_s - t.t_stamped_s) * 1e6
        assert abs(np.median(err) - 400.0) < 5.0
        est = run.assigner.clock(dev.camera_id) if run.assigner else None
        assert est is not None and abs(est.host_bias_s + 400e-6) < 100e-6  # host sync sees the disagreement


def test_missing_pulse_reports_and_a_silent_box_leave_frames_unmatched_not_misassigned() -> None:
    devices = make_devices(2, drop_rate=0.0)
    lost = [300, 301, 950]
    run = run_rig(devices, 60.0, PeriodicTrigger(RATE_HZ), drop_pulse_indices=lost, pulses_until_s=45.0)
    for dev in devices:
        t, a = run.aligned(dev.camera_id)
        matched = a.status <= Match.BOOTSTRAP
        assert np.array_equal(a.trigger_index[matched], t.trigger_index[matched])
        unmatched_truth = t.trigger_index[~matched]
        assert set(lost) <= set(unmatched_truth.tolist())
        assert np.all(np.isin(unmatched_truth, lost) | (t.t_trigger_s[~matched] > 45.0 - 0.05))
        assert np.all(a.status[~matched] == Match.NO_PULSE)


@pytest.mark.parametrize("lost", [0, 1, 2, 3, 4, 5, 6, 7])
def test_a_lost_pulse_report_during_the_bootstrap_costs_one_frame_only(lost: int) -> None:
    """Whichever of the first pulses is never reported (the fastest frame's included), no frame is misassigned."""
    faults = {1: FaultConfig(disconnects=(FaultWindowConfig(at_s=5.0, duration_s=1.0),))}
    devices = make_devices(2, faults=faults, drop_rate=0.0)
    first_after = 6 * 30  # the reconnected camera's first pulse
    run = run_rig(
        devices, 10.0, PeriodicTrigger(RATE_HZ), hide_host=True, drop_pulse_indices=[lost, first_after + lost]
    )
    for dev in devices:
        t, a = run.aligned(dev.camera_id)
        matched = a.status <= Match.BOOTSTRAP
        assert np.array_equal(a.trigger_index[matched], t.trigger_index[matched])
        assert set(t.trigger_index[~matched].tolist()) <= {lost, first_after + lost}


def test_host_sync_wrong_by_a_period_is_overruled_by_causality() -> None:
    """A host-synced timestamp one period late would put frames on the host before they were captured."""
    devices = make_devices(2)
    truth = {d.camera_id: d.schedule(0.0, 30.0, PeriodicTrigger(RATE_HZ)) for d in devices}
    bad = {cid: replace(ft, host_ts_s=ft.host_ts_s + 1.0 / RATE_HZ) for cid, ft in truth.items()}
    run = run_rig(devices, 30.0, PeriodicTrigger(RATE_HZ), schedules=bad)
    assert run.assigner is not None
    for cid in truth:
        t, a = run.aligned(cid)
        assert np.array_equal(a.trigger_index, t.trigger_index)
        assert run.assigner.stats()[cid].bootstraps_by_arrival == 1


def test_long_exposure_defeats_naive_rounding_of_host_timestamps() -> None:
    timing = TimingConfig(fps=RATE_HZ, exposure_us=20000.0)
    devices = make_devices(2, timing=timing)
    run = run_rig(devices, 30.0, PeriodicTrigger(RATE_HZ))
    pulses = PulseTimeline()
    idx, t = PeriodicTrigger(RATE_HZ).pulses(-1.0, 31.0)
    pulses.add(idx, t)
    for dev in devices:
        t_, a = run.aligned(dev.camera_id)
        assert np.array_equal(a.trigger_index, t_.trigger_index)
        naive = naive_assign(t_.host_ts_s, pulses)
        assert np.mean(naive == t_.trigger_index) < 0.01  # the end-of-exposure stamp is 20 ms after the pulse


def test_software_mode_maps_times_without_indices() -> None:
    devices = make_devices(2, faults=standard_faults())
    run = run_rig(devices, 120.0, None)
    for dev in devices:
        t, a = run.aligned(dev.camera_id)
        assert np.all(a.status == Match.SOFTWARE) and np.all(a.trigger_index == -1)
        err = fit_error_us(t, a)
        assert np.median(err) < 300.0, np.percentile(err, [50, 95, 100])


def test_packets_carry_through_the_live_path() -> None:
    dev = make_devices(1, faults=standard_faults(), drop_rate=0.0)[0]
    trigger = PeriodicTrigger(RATE_HZ)
    ft = dev.schedule(0.0, 5.0, trigger)
    depth = np.zeros((2, 2), np.uint16)
    packets: list[FramePacket] = [
        dev.make_packet(rec, depth, colour_bgr=np.zeros((2, 2, 3), np.uint8)) for rec in ft.records()
    ]
    assert all(p.trigger_index is None for p in packets)
    assigner = TriggerAssigner()
    out = []
    for p in packets:
        idx, times = trigger.pulses(-1.0, p.arrival_host_s)
        for b in assigner.add_pulses(idx, times, now_host_s=p.arrival_host_s):
            out.extend(b.timed_frames())
        out.extend(assigner.push_packet(p))
    for b in assigner.flush():
        out.extend(b.timed_frames())
    assert [f.payload for f in out] == packets
    assert [f.trigger_index for f in out] == [p.gt.trigger_index for p in packets]
    assert all(f.sigma_s < 50e-6 for f in out)


def test_pulses_loaded_ahead_for_a_whole_take_offline() -> None:
    """Offline re-assignment of a recorded take: all pulses first, then every camera's frames in one batch."""
    devices = make_devices(2, faults=standard_faults())
    trigger = PeriodicTrigger(RATE_HZ)
    assigner = TriggerAssigner(AssignerConfig(pulse_horizon_s=200.0))  # covers the take
    assigner.add_pulses(*trigger.pulses(-1.0, 121.0))
    for dev in devices:
        ft = dev.schedule(0.0, 120.0, trigger)
        out = AssignedBatch.concatenate(
            dev.camera_id, [assigner.push(FrameBatch.from_timings(dev.camera_id, ft)), *assigner.flush()]
        )
        assert np.array_equal(out.trigger_index, ft.trigger_index)
