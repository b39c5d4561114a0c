"""The live sync monitor (rig.sync.monitor): alarms and statistics, on simulated rigs and hand-made sets."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from rig.sim.device import SimDevice
from rig.sim.faults import FaultConfig, FaultWindowConfig
from rig.sim.timing import FrameTimings, PeriodicTrigger, TimingConfig
from rig.sync.assign import AssignedBatch, FrameBatch, Match, TimedFrame, TriggerAssigner
from rig.sync.monitor import SyncAlarm, SyncMonitor, SyncMonitorConfig
from rig.sync.syncsets import SyncSet, SyncSetAssembler, SyncSetConfig
from tests.rig.sync.test_clockfit import RATE_HZ, make_devices, run_rig

CAMS = ["cam0", "cam1", "cam2", "cam3"]


def _kinds(alarms: list[SyncAlarm]) -> list[tuple[str, str | None]]:
    return [(a.kind, a.camera) for a in alarms]


def test_a_quiet_rig_raises_nothing_and_reports_its_rates() -> None:
    devices = make_devices(4, drop_rate=0.01)
    asm = SyncSetAssembler(CAMS, SyncSetConfig(fps=RATE_HZ))
    run = run_rig(devices, 30.0, PeriodicTrigger(RATE_HZ), assembler=asm)
    events: list[SyncAlarm] = []
    mon = SyncMonitor(CAMS, SyncMonitorConfig(fps=RATE_HZ), on_event=events.append)
    assert mon.observe_many(run.sets) == [] and events == []
    snap = mon.snapshot()
    assert snap.mode == "hardware" and snap.trigger_box_ok and snap.spread_threshold_us == 1000.0
    assert snap.spread_us_p95 < 50.0 and snap.sets == len(run.sets)
    for cid in CAMS:
        cam = snap.cameras[cid]
        assert abs(cam.fps - RATE_HZ * (1 - 0.01)) < 1.0
        dropped = int(np.sum(np.diff(run.truth[cid].sequence) - 1))
        assert cam.lost_frames == dropped and cam.slips == 0 and cam.lag_sets <= 1
    json.dumps(snap.to_dict())  # the status endpoint's payload


def test_spread_alarm_on_a_camera_with_a_different_exposure() -> None:
    """cam3 exposes 20 ms, the others 8 ms: their frame centres are 6 ms apart although FSYNC'd."""
    devices = make_devices(4, drop_rate=0.0)
    long_exp = TimingConfig(fps=RATE_HZ, exposure_us=20000.0)
    devices[3] = SimDevice("cam3", devices[3].config.model_copy(update={"timing": long_exp}))
    asm = SyncSetAssembler(CAMS, SyncSetConfig(fps=RATE_HZ))
    run = run_rig(devices, 20.0, PeriodicTrigger(RATE_HZ), assembler=asm)
    mon = SyncMonitor(CAMS)
    alarms = mon.observe_many(run.sets)
    assert _kinds(alarms) == [("spread", None)]  # once: it stays above and never re-arms
    assert abs(alarms[0].value - 6000.0) < 50.0 and "cam3" in alarms[0].message
    assert all(s.complete for s in run.sets)  # the indices themselves are right


def test_spread_alarm_re_arms_after_quiet_sets() -> None:
    mon = SyncMonitor(["a", "b"], SyncMonitorConfig(spread_threshold_us=500.0, rearm_sets=5))
    spreads = [100.0] * 3 + [900.0] * 3 + [100.0] * 4 + [900.0] + [100.0] * 5 + [900.0]
    alarms = []
    for k, sp in enumerate(spreads):
        alarms += mon.observe(_set(k, {"a": (k, 0.0), "b": (k, sp * 1e-6)}))
    assert [a.key for a in alarms if a.kind == "spread"] == [3, 16]


def test_missing_camera_alarm_then_recovered() -> None:
    faults = {2: FaultConfig(disconnects=(FaultWindowConfig(at_s=10.0, duration_s=3.0),))}
    devices = make_devices(4, faults=faults, drop_rate=0.0)
    asm = SyncSetAssembler(CAMS, SyncSetConfig(fps=RATE_HZ))
    run = run_rig(devices, 25.0, PeriodicTrigger(RATE_HZ), assembler=asm)
    mon = SyncMonitor(CAMS)
    alarms = [a for a in mon.observe_many(run.sets) if a.camera == "cam2"]
    kinds = [a.kind for a in alarms]
    assert kinds.count("missing") == 1 and kinds.count("recovered") == 1
    assert kinds.index("missing") < kinds.index("recovered")
    missing = next(a for a in alarms if a.kind == "missing")
    assert abs(missing.key / RATE_HZ - 10.0) < 0.3
    assert "behind" in kinds  # its newest set stood still while the others went on
    snap = mon.snapshot().cameras["cam2"]
    assert (
        snap.sessions == 2 and snap.consecutive_missing == 0 and abs(snap.missing_sets - 3.0 * RATE_HZ) < 30
    )


def test_behind_alarm_for_a_camera_whose_frames_come_late() -> None:
    mon = SyncMonitor(["a", "b"], SyncMonitorConfig(behind_sets=5))
    alarms = []
    for k in range(30):
        lag = 0 if k < 10 else min(k - 10, 8) if k < 25 else 0
        alarms += mon.observe(_set(k, {"a": (k, 0.0), "b": (k, 0.0)}, newest={"a": k + 8, "b": k + 8 - lag}))
    assert _kinds(alarms) == [("behind", "b")] and alarms[0].value == 6.0
    assert mon.snapshot().cameras["b"].lag_sets == 0


@pytest.mark.parametrize("policy", ["fallback_software", "stop"])
def test_trigger_box_loss_applies_the_policy(policy: str) -> None:
    calls: list[str] = []
    events: list[SyncAlarm] = []
    mon = SyncMonitor(
        ["a", "b"],
        SyncMonitorConfig(on_loss=policy),  # type: ignore[arg-type]
        on_event=events.append,
        on_fallback=lambda: calls.append("fallback"),
        on_stop=lambda: calls.append("stop"),
    )
    alarms = mon.trigger_box_lost("serial port vanished")
    assert mon.trigger_box_lost("again") == []  # once
    assert events == alarms and "serial port vanished" in alarms[0].message
    if policy == "fallback_software":
        assert _kinds(alarms) == [("trigger_box_lost", None), ("fallback_software", None)]
        assert calls == ["fallback"] and mon.mode == "software" and not mon.stop_requested
        assert math.isclose(mon.spread_threshold_us, 0.5e6 / 30.0)
        assert "software sync" in alarms[1].message
    else:
        assert _kinds(alarms) == [("trigger_box_lost", None), ("stop_requested", None)]
        assert calls == ["stop"] and mon.stop_requested and mon.mode == "hardware"
    snap = mon.snapshot()
    assert not snap.trigger_box_ok and snap.alarms == 2 and snap.recent_alarms == tuple(alarms)


def test_trigger_box_loss_end_to_end_falls_back_to_software_sync() -> None:
    """Pulses stop at 20 s; the driver reports the loss; the cameras are restarted free-running at 20.5 s."""
    devices = make_devices(3, drop_rate=0.01)
    ids = [d.camera_id for d in devices]
    trig = PeriodicTrigger(RATE_HZ)
    truth: dict[str, FrameTimings] = {
        d.camera_id: FrameTimings.concatenate([d.schedule(0.0, 20.0, trig), d.schedule(20.5, 40.0, None)])
        for d in devices
    }
    assigner = TriggerAssigner()
    asm = SyncSetAssembler(ids, SyncSetConfig(fps=RATE_HZ))
    sets: list[SyncSet] = []

    def fall_back() -> None:
        released = assigner.set_hardware(False)
        for b in released:
            parts[b.camera_id].append(b)
        sets.extend(asm.push_batches(released) + asm.set_mode("software"))

    parts: dict[str, list[AssignedBatch]] = {cid: [] for cid in ids}
    mon = SyncMonitor(ids, on_fallback=fall_back)
    alarms: list[SyncAlarm] = []
    step = 0.1
    for c in range(410):
        t_hi = (c + 1) * step
        if c < 200:
            assigner.add_pulses(*trig.pulses(c * step, t_hi if c < 199 else 20.0))
        if c == 202:
            alarms += mon.trigger_box_lost("no pulse report for 300 ms")
        batches = []
        for cid, ft in truth.items():
            m = (ft.arrival_host_s >= t_hi - step) & (ft.arrival_host_s < t_hi)
            batches.append(assigner.push(FrameBatch.from_timings(cid, ft.select(m)), now_host_s=t_hi))
        batches += assigner.poll(t_hi)
        for b in batches:
            parts[b.camera_id].append(b)
        new = asm.push_batches(batches) + asm.poll(t_hi)
        alarms += mon.observe_many(new)  # live, as the daemon does
        sets.extend(new)
    sets.extend(asm.flush())
    assert _kinds(alarms) == [("trigger_box_lost", None), ("fallback_software", None)]
    for cid in ids:
        a = AssignedBatch.concatenate(cid, parts[cid])
        t = truth[cid]
        hw = t.trigger_index >= 0
        assert np.array_equal(a.trigger_index[hw], t.trigger_index[hw])  # before the loss: exact
        assert np.all(a.status[~hw] == Match.SOFTWARE)
    soft = [s for s in sets if s.mode == "software"]
    assert soft and np.mean([s.complete for s in soft]) > 0.95
    assert max(s.spread_us for s in soft) < 2000.0  # restarted together: only their drift apart
    assert [s.key for s in sets] == sorted({s.key for s in sets})


def test_one_frame_slip_of_a_free_running_camera_is_detected() -> None:
    """cam1's real frame period is 400 ppm long: it slips one frame against cam0 every ~83 s."""
    devices = make_devices(2, drifts_ppm=(0.0,), drop_rate=0.0)
    slow = TimingConfig(fps=RATE_HZ, frame_period_error_ppm=400.0)
    devices[1] = SimDevice("cam1", devices[1].config.model_copy(update={"timing": slow}))
    asm = SyncSetAssembler(["cam0", "cam1"], SyncSetConfig(fps=RATE_HZ), mode="software")
    run = run_rig(devices, 200.0, None, assembler=asm)
    mon = SyncMonitor(["cam0", "cam1"], mode="software")
    slips = [a for a in mon.observe_many(run.sets) if a.kind == "slip"]
    # truth: the cam0 frame nearest in true time to each cam1 frame, against cam1's sequence
    t0, t1 = run.truth["cam0"], run.truth["cam1"]
    pos = np.clip(np.searchsorted(t0.t_exposure_mid_s, t1.t_exposure_mid_s), 1, len(t0) - 1)
    nearer = np.where(
        np.abs(t0.t_exposure_mid_s[pos - 1] - t1.t_exposure_mid_s)
        < np.abs(t0.t_exposure_mid_s[pos] - t1.t_exposure_mid_s),
        pos - 1,
        pos,
    )
    offset = t0.sequence[nearer] - t1.sequence
    true_slip_at = t1.t_exposure_mid_s[np.flatnonzero(np.diff(offset)) + 1]
    assert len(true_slip_at) == 2 and len(slips) == 2
    for alarm, t_true in zip(slips, true_slip_at, strict=True):
        assert alarm.camera == "cam1" and alarm.value == 1.0
        t_alarm = next(s.t_ref_s for s in run.sets if s.key == alarm.key)
        assert 0.0 <= t_alarm - t_true < 4.0  # within the hysteresis (1 ms at 13 us per frame ~ 2.5 s)
    assert mon.snapshot().cameras["cam1"].slips == 2


# --- helpers ---------------------------------------------------------------------------------------------------


def _set(
    key: int,
    members: dict[str, tuple[int, float]],
    newest: dict[str, int] | None = None,
    mode: str = "hardware",
) -> SyncSet:
    """A set from ``{camera: (sequence, mid-exposure offset s)}``."""
    frames = {
        cid: TimedFrame(
            camera_id=cid,
            session=0,
            sequence=seq,
            trigger_index=key,
            t_trigger_s=key / 30.0,
            t_stamp_rig_s=key / 30.0 + dt,
            t_mid_rig_s=key / 30.0 + dt,
            arrival_host_s=key / 30.0 + 0.03,
            sigma_s=1e-6,
            margin_s=0.016,
            status=Match.FIT,
        )
        for cid, (seq, dt) in members.items()
    }
    mids = [f.t_mid_rig_s for f in frames.values()]
    return SyncSet(
        key=key,
        mode=mode,  # type: ignore[arg-type]
        t_ref_s=key / 30.0,
        frames=frames,
        missing=(),
        spread_us=(max(mids) - min(mids)) * 1e6,
        timed_out=False,
        newest_keys=newest or dict.fromkeys(members, key),
    )
