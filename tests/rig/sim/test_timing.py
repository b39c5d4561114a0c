"""Clocks, exposure/readout timing and host-sync of simulated cameras, against their analytic predictions."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from pydantic import ValidationError

from rig.sim.clock import (
    ClockConfig,
    DeviceClock,
    HostClockSync,
    HostLink,
    LinkConfig,
    keyed_normal,
    keyed_uniform,
)
from rig.sim.device import SimDevice, SimDeviceConfig
from rig.sim.faults import FaultConfig, FaultWindowConfig, fifo_arrivals
from rig.sim.timing import (
    FrameTimings,
    PeriodicTrigger,
    PulseTrain,
    TimingConfig,
    TimingError,
    free_running_starts,
)

FPS = 30.0


def device(
    camera_id: str,
    *,
    offset_s: float = 100.0,
    drift_ppm: float = 0.0,
    stream_start_s: float = 0.0,
    timing: TimingConfig | None = None,
    link: LinkConfig | None = None,
    faults: FaultConfig | None = None,
    sync_error_us: float = 150.0,
) -> SimDevice:
    cfg = SimDeviceConfig(
        seed=None,  # derived from the camera id
        stream_start_s=stream_start_s,
        clock=ClockConfig(offset_s=offset_s, drift_ppm=drift_ppm, sync_error_us=sync_error_us),
        timing=timing or TimingConfig(),
        link=link or LinkConfig(),
        faults=faults or FaultConfig(),
    )
    return SimDevice(camera_id, cfg)


# --- keyed randomness ---------------------------------------------------------------------------------------


def test_keyed_randomness_is_a_pure_function_of_key_and_index() -> None:
    idx = np.arange(20000)
    u = keyed_uniform((7, 1), idx)
    assert np.array_equal(u, keyed_uniform((7, 1), idx))
    assert np.array_equal(u[5000:6000], keyed_uniform((7, 1), idx[5000:6000]))  # random access
    assert not np.array_equal(u, keyed_uniform((7, 2), idx))
    assert u.min() >= 0.0 and u.max() < 1.0
    assert abs(u.mean() - 0.5) < 0.01
    z = keyed_normal((3,), idx)
    assert abs(z.mean()) < 0.03 and abs(z.std() - 1.0) < 0.03


# --- device clock -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("wander", [0.0, 0.05])
def test_clock_round_trip_is_exact_both_ways(wander: float) -> None:
    clock = DeviceClock.from_config(
        ClockConfig(offset_s=1234.5, drift_ppm=37.0, wander_ppm_per_sqrt_s=wander), seed=11
    )
    t = np.linspace(-5.0, 3600.0, 50000)
    d = clock.to_device(t)
    assert np.max(np.abs(clock.to_true(d) - t)) < 1e-9
    d2 = np.linspace(1000.0, 4800.0, 20000).reshape(100, 200)
    back = clock.to_device(clock.to_true(d2))
    assert back.shape == (100, 200)
    assert np.max(np.abs(back - d2)) < 1e-9
    assert np.all(np.diff(d) > 0)  # monotonic
    assert clock.to_device(0.0) == pytest.approx(1234.5)


def test_clock_drift_and_wander() -> None:
    plain = DeviceClock.from_config(ClockConfig(offset_s=0.0, drift_ppm=50.0), seed=1)
    assert plain.to_device(1000.0) == pytest.approx(1000.05, abs=1e-12)
    wander = DeviceClock.from_config(
        ClockConfig(offset_s=0.0, drift_ppm=50.0, wander_ppm_per_sqrt_s=0.01), seed=1
    )
    rates = wander.rate_ppm(np.array([0.0, 3600.0]))
    assert rates[0] == 50.0
    assert 0.0 < abs(rates[1] - 50.0) < 5.0  # sigma 0.6 ppm after an hour
    # The same seed gives the same wander whatever the order of queries.
    again = DeviceClock.from_config(
        ClockConfig(offset_s=0.0, drift_ppm=50.0, wander_ppm_per_sqrt_s=0.01), seed=1
    )
    assert again.to_device(3000.0) == wander.to_device(3000.0)


def test_restarted_clock_reads_zero_at_reboot_and_keeps_the_oscillator() -> None:
    clock = DeviceClock.from_config(ClockConfig(offset_s=500.0, drift_ppm=-20.0), seed=2)
    rebooted = clock.restarted(42.0)
    assert rebooted.to_device(42.0) == pytest.approx(0.0, abs=1e-12)
    assert rebooted.to_device(52.0) == pytest.approx(10.0 * (1 - 20e-6), abs=1e-12)
    assert rebooted.to_true(0.0) == pytest.approx(42.0, abs=1e-12)


def test_unset_offset_and_drift_are_drawn_from_the_seed() -> None:
    a = DeviceClock.from_config(ClockConfig(), seed=1)
    b = DeviceClock.from_config(ClockConfig(), seed=2)
    assert a.to_device(0.0) != b.to_device(0.0)
    assert 10.0 <= float(a.to_device(0.0)) < 3600.0
    assert abs(a.drift_ppm) <= 30.0
    assert DeviceClock.from_config(ClockConfig(), seed=1).to_device(5.0) == a.to_device(5.0)


# --- free running, drift, slip ------------------------------------------------------------------------------


def test_free_running_frames_follow_the_device_clock_and_slip_by_the_drift() -> None:
    """Two free-running cameras 50 ppm apart at 30 fps slip one frame against each other in ~667 s."""
    a = device("a", offset_s=10.0, drift_ppm=0.0)
    b = device("b", offset_s=987.0, drift_ppm=50.0)
    ta = a.schedule(0.0, 700.0)
    tb = b.schedule(0.0, 700.0)
    n = min(len(ta), len(tb))
    assert n >= 20990
    # In each device's own clock, frames are exactly 1/fps apart.
    period = 1.0 / FPS
    sa = a.clock.to_device(ta.t_exposure_start_s)
    sb = b.clock.to_device(tb.t_exposure_start_s)
    assert np.max(np.abs(np.diff(sa) - period)) < 1e-9
    assert np.max(np.abs(np.diff(sb) - period)) < 1e-9
    # In true time, b's frames come 50 ppm faster: the phase between frame k of each grows linearly.
    k = ta.sequence[:n]
    assert np.array_equal(k, tb.sequence[:n])
    lag = ta.t_exposure_start_s[:n] - tb.t_exposure_start_s[:n]
    slope = np.polyfit(k, lag, 1)[0]
    assert slope == pytest.approx(period * (1.0 - 1.0 / (1.0 + 50e-6)), rel=1e-6)
    slip_one_frame_s = period / (period * (1.0 - 1.0 / (1.0 + 50e-6))) * period
    assert slip_one_frame_s == pytest.approx(666.7, rel=1e-3)
    k_slip = int(np.argmax(lag >= period))
    assert ta.t_exposure_start_s[k_slip] == pytest.approx(slip_one_frame_s, abs=0.1)
    # Device timestamps stamp the start of readout on the device clock.
    assert np.allclose(tb.device_ts_s, b.clock.to_device(tb.t_readout_start_s), atol=1e-9, rtol=0)


def test_frame_period_error_reproduces_the_depthai_slip() -> None:
    """~400 ppm frame-period error slips one frame against a true 30 fps stream in about 80 s."""
    timing = TimingConfig(frame_period_error_ppm=417.0)
    clock = DeviceClock.from_config(ClockConfig(offset_s=0.0, drift_ppm=0.0), seed=0)
    _, t = free_running_starts(clock, timing, 0.0, 0.0, 100.0)
    k_80 = int(80.0 * FPS)
    nominal = k_80 / FPS
    assert t[k_80] - nominal == pytest.approx(1.0 / FPS, rel=0.01)


def test_free_running_starts_are_chunk_invariant() -> None:
    clock = DeviceClock.from_config(ClockConfig(offset_s=3.3, drift_ppm=12.0), seed=0)
    timing = TimingConfig()
    whole = free_running_starts(clock, timing, 0.0123, 0.0, 10.0)
    parts = [free_running_starts(clock, timing, 0.0123, 0.1 * i, 0.1 * (i + 1)) for i in range(100)]
    assert np.array_equal(whole[0], np.concatenate([p[0] for p in parts]))
    assert np.array_equal(whole[1], np.concatenate([p[1] for p in parts]))
    assert whole[0][0] == 0 and whole[1][0] == pytest.approx(0.0123)


# --- hardware trigger ---------------------------------------------------------------------------------------


def test_hardware_triggered_devices_expose_together_regardless_of_clocks() -> None:
    devices = [
        device("c0", offset_s=12.0, drift_ppm=-30.0),
        device("c1", offset_s=3000.0, drift_ppm=25.0),
        device("c2", offset_s=77.7, drift_ppm=0.0),
        device("c3", offset_s=1.0, drift_ppm=8.0),
    ]
    trig = PeriodicTrigger(FPS)
    runs = [d.schedule(0.0, 60.0, trig) for d in devices]
    n = len(runs[0])
    assert n == 1800
    assert all(np.array_equal(r.trigger_index, runs[0].trigger_index) for r in runs)
    mids = np.stack([r.t_exposure_mid_s for r in runs])
    assert float(np.max(mids.max(axis=0) - mids.min(axis=0))) <= 10e-6 + 1e-9
    # Exposure starts a trigger latency after the pulse.
    t = TimingConfig()
    delay = runs[0].t_exposure_start_s - runs[0].t_trigger_s
    assert np.all(np.abs(delay - t.trigger_latency_us * 1e-6) <= 2.5 * t.trigger_jitter_us * 1e-6 + 1e-12)
    # Triggered sequence numbers count pulses since the stream started.
    assert np.array_equal(runs[0].sequence, np.arange(n))
    # The same frames stamped on very different device clocks.
    assert abs(runs[1].device_ts_s[0] - runs[0].device_ts_s[0]) > 1000.0


def test_triggers_faster_than_the_sensor_are_refused() -> None:
    d = device("fast", timing=TimingConfig(exposure_us=8000, readout_ms=13.0))
    with pytest.raises(TimingError, match="faster than the sensor"):
        d.schedule(0.0, 1.0, PeriodicTrigger(90.0))


def test_trigger_sources() -> None:
    p = PeriodicTrigger(30.0, t0_s=0.5, count=10)
    idx, t = p.pulses(0.0, 0.6)
    assert idx.tolist() == [0, 1, 2] and t[0] == 0.5
    assert p.first_index_at_or_after(0.5) == 0 and p.first_index_at_or_after(0.5001) == 1
    assert p.pulses(0.0, 100.0)[0].tolist() == list(range(10))
    train = PulseTrain(np.array([0.1, 0.2, 0.35]), first_index=100)
    i2, t2 = train.pulses(0.15, 1.0)
    assert i2.tolist() == [101, 102] and t2.tolist() == [0.2, 0.35]
    with pytest.raises(TimingError):
        PulseTrain(np.array([0.2, 0.1]))


# --- readout, shutter and timestamp offsets -----------------------------------------------------------------


@pytest.mark.parametrize("shutter", ["rolling", "global"])
def test_exposure_readout_geometry(shutter: str) -> None:
    timing = TimingConfig(exposure_us=5000, readout_ms=12.0, shutter=shutter)
    ft = device("g", timing=timing).schedule(0.0, 1.0, PeriodicTrigger(FPS))
    e, r = 5e-3, 12e-3
    assert np.allclose(ft.t_readout_start_s - ft.t_exposure_start_s, e, atol=1e-12, rtol=0)
    assert np.allclose(ft.t_readout_end_s - ft.t_readout_start_s, r, atol=1e-12, rtol=0)
    if shutter == "rolling":
        assert np.allclose(ft.t_exposure_mid_s - ft.t_exposure_start_s, (e + r) / 2, atol=1e-12, rtol=0)
        assert np.allclose(ft.t_exposure_end_s - ft.t_exposure_start_s, e + r, atol=1e-12, rtol=0)
    else:
        assert np.allclose(ft.t_exposure_mid_s - ft.t_exposure_start_s, e / 2, atol=1e-12, rtol=0)
        assert np.allclose(ft.t_exposure_end_s - ft.t_exposure_start_s, e, atol=1e-12, rtol=0)


def test_timestamp_offset_selects_row0_exposure_start_middle_or_end() -> None:
    stamps = {}
    for offset in ("start", "middle", "end"):
        d = device("ts", drift_ppm=20.0, timing=TimingConfig(timestamp_offset=offset))
        stamps[offset] = d.schedule(0.0, 1.0, PeriodicTrigger(FPS))
    e = TimingConfig().exposure_s
    # The same frames: the stamp moves back by e/2 and e on the device clock (rate 1 + 20 ppm).
    end, mid, start = stamps["end"].device_ts_s, stamps["middle"].device_ts_s, stamps["start"].device_ts_s
    assert np.allclose(end - mid, e / 2 * (1 + 20e-6), atol=1e-12, rtol=0)
    assert np.allclose(end - start, e * (1 + 20e-6), atol=1e-12, rtol=0)
    assert np.array_equal(stamps["end"].t_stamped_s, stamps["end"].t_readout_start_s)


# --- host sync ----------------------------------------------------------------------------------------------


def test_device_timestamps_map_back_to_true_time_within_the_modelled_error() -> None:
    d = device("sync", offset_s=321.0, drift_ppm=30.0, sync_error_us=150.0)
    ft = d.schedule(0.0, 600.0)
    session = d.sessions()[0]
    # The device clock is exact: its timestamps map back to the stamped event exactly.
    assert np.max(np.abs(d.session_clock(session).to_true(ft.device_ts_s) - ft.t_stamped_s)) < 1e-9
    # Host-synced timestamps err by the sync estimate (150 us, 1 sigma) plus drift since the last estimate.
    err = ft.host_ts_s - ft.t_stamped_s
    sync = d.session_sync(session)
    assert np.max(np.abs(err)) <= sync.max_error_s()
    drift_part = 30e-6 * ((ft.t_stamped_s - session.start_s) % 5.0)
    residual = err - drift_part  # the estimate errors, one per 5 s
    assert residual.std() == pytest.approx(150e-6, rel=0.25)
    # The estimate changes every 5 s and only then.
    k = sync.estimate_index(ft.t_stamped_s)
    for kk in np.unique(k):
        group = residual[k == kk]
        assert np.ptp(group) < 1e-9
    assert np.unique(k).size == 120


def test_host_sync_estimate_applies_per_period() -> None:
    clock = DeviceClock.from_config(ClockConfig(offset_s=50.0, drift_ppm=0.0), seed=0)
    sync = HostClockSync.from_config(clock, ClockConfig(sync_error_us=0.0), 0.0, seed=0, session=0)
    d = clock.to_device(np.array([0.0, 4.9, 5.0, 100.0]))
    assert np.allclose(sync.to_host(d), [0.0, 4.9, 5.0, 100.0], atol=1e-9, rtol=0)
    assert sync.estimate_index([0.0, 4.99, 5.0, 12.0]).tolist() == [0, 0, 1, 2]


# --- link latency -------------------------------------------------------------------------------------------


def test_link_latency_floor_jitter_and_spikes() -> None:
    link = HostLink(LinkConfig(spike_probability=0.01), seed=5)
    lat = link.latency_s(0, np.arange(100000))
    assert lat.min() >= 15e-3
    assert lat.max() <= link.max_latency_s() + 1e-12
    spikes = lat > (15.0 + 4 * 0.7 + 1e-6) * 1e-3
    assert spikes.mean() == pytest.approx(0.01, rel=0.15)
    normal = lat[~spikes]
    assert (normal.mean() - 15e-3) == pytest.approx(0.7e-3 * np.sqrt(2 / np.pi), rel=0.05)


def test_arrivals_are_in_order_and_spaced_by_the_transfer_time() -> None:
    nominal = np.array([1.0, 1.1, 1.05, 1.2, 1.2001])
    out = fifo_arrivals(nominal, 0.003)
    assert np.allclose(out, [1.0, 1.1, 1.103, 1.2, 1.203], atol=1e-12, rtol=0)
    d = device("order", link=LinkConfig(spike_probability=0.05))
    ft = d.schedule(0.0, 30.0)
    assert np.all(np.diff(ft.arrival_host_s) >= 3e-3 - 1e-12)
    assert np.all(ft.arrival_host_s >= ft.t_readout_end_s + 15e-3 - 1e-12)


def test_schedule_is_chunk_invariant_with_faults() -> None:
    faults = FaultConfig(
        drop_rate=0.05,
        stalls=(FaultWindowConfig(at_s=1.02, duration_s=0.6),),
        disconnects=(FaultWindowConfig(at_s=3.0, duration_s=1.0),),
    )
    d = device("chunks", drift_ppm=17.0, link=LinkConfig(spike_probability=0.05), faults=faults)
    whole = d.schedule(0.0, 6.0)
    parts = FrameTimings.concatenate([d.schedule(0.1 * i, 0.1 * (i + 1)) for i in range(60)])
    assert len(whole) == len(parts)
    for f in dataclasses.fields(whole):
        a, b = getattr(whole, f.name), getattr(parts, f.name)
        if a.dtype.kind == "f":
            assert np.allclose(a, b, atol=1e-12, rtol=0, equal_nan=True), f.name
        else:
            assert np.array_equal(a, b), f.name


# --- configs ------------------------------------------------------------------------------------------------


def test_configs_are_strict_and_frozen() -> None:
    with pytest.raises(ValidationError):
        ClockConfig(offset=1.0)  # type: ignore[call-arg]
    with pytest.raises(ValidationError, match="longer than the frame period"):
        TimingConfig(fps=60.0, exposure_us=20000.0)
    cfg = SimDeviceConfig()
    with pytest.raises(ValidationError):
        cfg.seed = 3  # type: ignore[misc]
    dumped = SimDeviceConfig(faults=FaultConfig(stalls=(FaultWindowConfig(at_s=1.0, duration_s=2.0),)))
    assert SimDeviceConfig.model_validate(dumped.model_dump(mode="json")) == dumped
