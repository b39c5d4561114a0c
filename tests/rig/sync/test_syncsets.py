"""Sync-set assembly (rig.sync.syncsets) against simulator truth, and its bookkeeping on hand-made frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rig.sim.device import SimDevice
from rig.sim.faults import FaultConfig, FaultWindowConfig
from rig.sim.timing import PeriodicTrigger
from rig.sync.assign import Match, TimedFrame
from rig.sync.syncsets import SyncSetAssembler, SyncSetConfig
from tests.rig.sync.test_clockfit import RATE_HZ, make_devices, run_rig, standard_faults

CAMS = ["cam0", "cam1", "cam2", "cam3"]


def test_hardware_sets_are_keyed_exactly_by_trigger_index() -> None:
    devices = make_devices(4, faults=standard_faults())
    asm = SyncSetAssembler(CAMS, SyncSetConfig(fps=RATE_HZ))
    run = run_rig(devices, 120.0, PeriodicTrigger(RATE_HZ), assembler=asm)
    keys = [s.key for s in run.sets]
    assert keys == sorted(set(keys)), "sets come out once each, in key order"
    placed = 0
    for s in run.sets:
        assert s.mode == "hardware"
        assert abs(s.t_ref_s - s.key / RATE_HZ) < 1e-9
        for cid, f in s.frames.items():
            assert f.camera_id == cid and f.trigger_index == s.key
            gt = run.truth[cid]
            i = np.flatnonzero((gt.session == f.session) & (gt.sequence == f.sequence))
            assert gt.trigger_index[int(i[0])] == s.key
        assert set(s.missing) == set(CAMS) - set(s.frames)
        placed += len(s.frames)
    st = asm.stats()
    total = sum(len(t) for t in run.truth.values())
    assert placed + sum(st.late.values()) == total and not st.surplus and not st.unkeyed
    # late frames: only cam2's stall burst and cam1's bootstrap after the reconnect, if any
    assert set(st.late) <= {"cam1", "cam2"} and st.late.get("cam2", 0) <= 4
    spreads = np.array([s.spread_us for s in run.sets if len(s.frames) >= 2])
    assert np.percentile(spreads, 99) < 50.0  # FSYNC'd sensors: within ~10 us, plus the fits' errors
    complete = np.mean([s.complete for s in run.sets])
    assert complete > 0.9
    # every true index that all four cameras delivered on time forms a complete set
    assert st.sets == len(run.sets) and st.open_sets == 0


def test_sets_time_out_with_missing_cameras_listed_and_memory_is_bounded() -> None:
    faults = {3: FaultConfig(disconnects=(FaultWindowConfig(at_s=10.0, duration_s=15.0),))}
    devices = make_devices(4, faults=faults, drop_rate=0.0)
    asm = SyncSetAssembler(CAMS, SyncSetConfig(fps=RATE_HZ, max_wait_s=0.3, max_open_sets=16))
    run = run_rig(devices, 30.0, PeriodicTrigger(RATE_HZ), assembler=asm, chunk_s=0.05)
    gone = [s for s in run.sets if 10.2 < s.t_ref_s < 24.8]
    assert gone and all(s.missing == ("cam3",) and s.timed_out for s in gone)
    back = [s for s in run.sets if s.t_ref_s > 26.0]
    assert np.mean([s.complete for s in back]) > 0.99
    assert asm.stats().open_sets == 0


def _phase_rig(phases_s: tuple[float, ...], *, drop_rate: float = 0.0) -> list[SimDevice]:
    """Free-running cameras at the same rate, started ``phases_s`` apart (their true phase offsets)."""
    devices = make_devices(len(phases_s), drifts_ppm=(0.0,), drop_rate=drop_rate)
    return [
        SimDevice(d.camera_id, d.config.model_copy(update={"stream_start_s": p}))
        for d, p in zip(devices, phases_s, strict=True)
    ]


@pytest.mark.parametrize("phases_ms", [(0.0, 5.0, 12.0), (0.0, -9.0, 14.0)])
def test_software_sets_spread_matches_the_true_phase_offsets(phases_ms: tuple[float, ...]) -> None:
    devices = _phase_rig(tuple(0.5 + p * 1e-3 for p in phases_ms), drop_rate=0.01)
    asm = SyncSetAssembler([d.camera_id for d in devices], SyncSetConfig(fps=RATE_HZ), mode="software")
    run = run_rig(devices, 90.0, None, assembler=asm)
    assert all(s.mode == "software" for s in run.sets)
    keys = [s.key for s in run.sets]
    assert keys == sorted(set(keys))
    errs = []
    for s in run.sets:
        if len(s.frames) < 2:
            continue
        true_mid = []
        for cid, f in s.frames.items():
            gt = run.truth[cid]
            i = int(np.flatnonzero((gt.session == f.session) & (gt.sequence == f.sequence))[0])
            true_mid.append(gt.t_exposure_mid_s[i])
        true_spread = (max(true_mid) - min(true_mid)) * 1e6
        errs.append(abs(s.spread_us - true_spread))
        assert all(abs(f.t_mid_rig_s - s.t_ref_s) <= 0.5 / RATE_HZ + 1e-3 for f in s.frames.values())
    expected = (max(phases_ms) - min(phases_ms)) * 1e3
    full = [s.spread_us for s in run.sets if s.complete]
    assert abs(np.median(full) - expected) < 300.0  # the true phase offsets, as the cameras really are
    assert np.median(errs) < 150.0 and np.percentile(errs, 99) < 600.0, np.percentile(errs, [50, 99])
    assert np.mean([s.complete for s in run.sets]) > 0.95


# --- bookkeeping on hand-made frames -------------------------------------------------------------------------


def _frame(cam: str, key: int | None, t: float, arrival: float, seq: int = 0, session: int = 0) -> TimedFrame:
    return TimedFrame(
        camera_id=cam,
        session=session,
        sequence=seq,
        trigger_index=key,
        t_trigger_s=None if key is None else key / 30.0,
        t_stamp_rig_s=t,
        t_mid_rig_s=t,
        arrival_host_s=arrival,
        sigma_s=1e-6,
        margin_s=0.016,
        status=Match.FIT if key is not None else Match.NO_PULSE,
    )


def test_late_unkeyed_and_ordered_emission() -> None:
    asm = SyncSetAssembler(["a", "b"], SyncSetConfig(max_wait_s=0.1))
    out = asm.push(_frame("a", 1, 1 / 30, 0.05))
    out += asm.push(_frame("a", 2, 2 / 30, 0.08))
    out += asm.push(_frame("b", 2, 2 / 30, 0.09))  # set 2 complete, but set 1 is older and still waits
    assert out == []
    out = asm.push(_frame("a", None, 3 / 30, 0.16))  # unkeyed, but moves the clock: set 1 times out
    assert [(s.key, s.missing, s.timed_out) for s in out] == [(1, ("b",), True), (2, (), False)]
    assert out[1].spread_us == 0.0
    assert asm.push(_frame("b", 1, 1 / 30, 0.17)) == []  # late
    st = asm.stats()
    assert st.late == {"b": 1} and st.unkeyed == {"a": 1} and st.sets == 2 and st.complete == 1


def test_open_sets_are_bounded() -> None:
    asm = SyncSetAssembler(["a", "b"], SyncSetConfig(max_wait_s=100.0, max_open_sets=8))
    out = []
    for k in range(100):
        out += asm.push(_frame("a", k, k / 30, k / 30))
        assert asm.stats().open_sets <= 8
    assert [s.key for s in out] == list(range(len(out))) and len(out) >= 90
    assert [s.key for s in asm.flush()] == list(range(len(out), 100))


def test_switch_to_software_keeps_keys_increasing() -> None:
    asm = SyncSetAssembler(["a", "b"], SyncSetConfig(max_wait_s=0.1))
    out = []
    for k in range(10):
        out += asm.push(_frame("a", k, k / 30, k / 30 + 0.03, seq=k))
        out += asm.push(_frame("b", k, k / 30, k / 30 + 0.031, seq=k))
    out += asm.set_mode("software")
    for j in range(10, 20):
        out += asm.push(_frame("a", None, j / 30 + 0.002, j / 30 + 0.03, seq=j))
        out += asm.push(_frame("b", None, j / 30 + 0.004, j / 30 + 0.031, seq=j))
    out += asm.flush()
    keys = [s.key for s in out]
    assert keys == sorted(set(keys)) and keys[:10] == list(range(10))
    soft = [s for s in out if s.mode == "software"]
    assert len(soft) == 10 and all(
        s.complete and math.isclose(s.spread_us, 2000.0, abs_tol=1e-3) for s in soft
    )


def test_software_slip_leaves_one_surplus_frame() -> None:
    """Camera b runs 1% fast: it crosses the half-period boundary and one of its frames has no slot."""
    asm = SyncSetAssembler(["a", "b"], SyncSetConfig(max_wait_s=0.2, slip_hysteresis_ms=1.0), mode="software")
    period = 1 / 30
    out = []
    for k in range(200):
        out += asm.push(_frame("a", None, k * period, k * period + 0.03, seq=k))
        tb = 0.010 + k * period * 0.99
        out += asm.push(_frame("b", None, tb, tb + 0.03, seq=k))
    out += asm.flush()
    st = asm.stats()
    lost = st.surplus.get("b", 0) + st.late.get("b", 0)
    b_in = sum("b" in s.frames for s in out)
    assert lost >= 1 and b_in + lost == 200
    assert all(s.spread_us <= 0.5e6 * period + 1000.0 for s in out if len(s.frames) == 2)


def test_unknown_reference_camera_is_refused() -> None:
    with pytest.raises(ValueError, match="reference camera"):
        SyncSetAssembler(["a"], SyncSetConfig(reference_camera="z"))
