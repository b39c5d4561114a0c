"""Simulated cameras: packets, faults (drops, disconnects, stalls), determinism, and real-time replay."""

from __future__ import annotations

import queue
import threading
import time

import numpy as np
import pytest

from rig.packets import FramePacket
from rig.sim.clock import ClockConfig, LinkConfig
from rig.sim.device import SimDevice, SimDeviceConfig
from rig.sim.faults import FaultConfig, FaultWindowConfig
from rig.sim.replay import Clip, DropOldestQueue, RealtimeReplay, ReplayError
from rig.sim.timing import PeriodicTrigger, TimingConfig

FPS = 30.0


class FakeRender:
    """A cheap frame source that remembers when it was asked for and writes the time into the pixels."""

    def __init__(self, h: int = 24, w: int = 32) -> None:
        self.h, self.w = h, w
        self.calls: list[float] = []

    def __call__(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        self.calls.append(t_s)
        colour = np.zeros((self.h, self.w, 3), dtype=np.uint8)
        colour[:, :, 0] = int(t_s * 1000) % 256
        colour[:, : int(t_s * 30) % self.w, 1] = 200
        depth = np.full((self.h // 2, self.w // 2), 1000 + int(t_s * 100) % 1000, dtype=np.uint16)
        return colour, depth


def make_device(
    camera_id: str = "cam0",
    *,
    faults: FaultConfig | None = None,
    render: FakeRender | None = None,
    seed: int | None = 1,
    link: LinkConfig | None = None,
    **kw: object,
) -> SimDevice:
    cfg = SimDeviceConfig(
        seed=seed,
        clock=ClockConfig(offset_s=200.0, drift_ppm=-20.0),  # slow: exactly 30 frames per second window
        faults=faults or FaultConfig(),
        link=link or LinkConfig(spike_probability=0.0),
        **kw,
    )
    return SimDevice(camera_id, cfg, render or FakeRender())


# --- offline packets ----------------------------------------------------------------------------------------


def test_offline_frames_render_at_true_mid_exposure() -> None:
    render = FakeRender()
    dev = make_device(render=render)
    packets = list(dev.frames(0.0, 1.0))
    assert len(packets) == 30
    assert [p.sequence for p in packets] == list(range(30))
    assert render.calls == [p.t_exposure_mid_true_s for p in packets]
    p = packets[3]
    assert p.camera_id == "cam0" and p.trigger_index is None
    assert p.colour_bgr is not None and p.colour_bgr.shape == (24, 32, 3) and p.colour_jpeg is None
    assert p.depth_mm.dtype == np.uint16 and p.depth_mm.shape == (12, 16)
    assert p.gt.t_exposure_mid_s == p.t_exposure_mid_true_s
    assert p.exposure_us == 8000.0
    assert p.arrival_host_s > p.gt.t_readout_end_s > p.t_exposure_mid_true_s
    arrivals = [q.arrival_host_s for q in packets]
    assert arrivals == sorted(arrivals)


def test_triggered_packets_carry_the_pulse_index_unless_told_not_to() -> None:
    trig = np.arange(10) / FPS + 0.5
    dev = make_device()
    assert [p.trigger_index for p in dev.frames(0.0, 2.0, trig)] == list(range(10))
    raw = make_device(report_trigger_index=False)
    packets = list(raw.frames(0.0, 2.0, trig))
    assert all(p.trigger_index is None for p in packets)
    assert [p.gt.trigger_index for p in packets] == list(range(10))


def test_jpeg_packets_decode() -> None:
    dev = make_device(colour_encoding="jpeg")
    p = next(iter(dev.frames(0.0, 0.1)))
    assert p.colour_bgr is None and isinstance(p.colour_jpeg, bytes)
    assert p.colour().shape == (24, 32, 3)


def test_a_bad_frame_source_is_reported() -> None:
    dev = SimDevice("bad", SimDeviceConfig(seed=0), lambda t: (np.zeros((4, 4, 3)), np.zeros((2, 2))))  # type: ignore[arg-type, return-value]
    with pytest.raises(TypeError, match="uint8"):
        next(iter(dev.frames(0.0, 1.0)))
    with pytest.raises(ValueError, match="render_fn"):
        next(iter(SimDevice("none").frames(0.0, 1.0)))


def test_same_seed_gives_identical_packets_and_cameras_differ() -> None:
    faults = FaultConfig(drop_rate=0.1)
    link = LinkConfig(spike_probability=0.05)
    a = list(make_device(faults=faults, link=link).frames(0.0, 3.0))
    b = list(make_device(faults=faults, link=link).frames(0.0, 3.0))
    assert len(a) == len(b) > 0
    for pa, pb in zip(a, b, strict=True):
        assert pa.gt == pb.gt
        assert pa.colour_bgr is not None and pb.colour_bgr is not None
        assert np.array_equal(pa.colour_bgr, pb.colour_bgr) and np.array_equal(pa.depth_mm, pb.depth_mm)
    other = list(make_device("cam1", faults=faults, link=link, seed=None).frames(0.0, 3.0))
    assert [p.arrival_host_s for p in other] != [p.arrival_host_s for p in a]


# --- drops --------------------------------------------------------------------------------------------------


def test_explicit_drops_leave_sequence_gaps() -> None:
    dev = make_device(faults=FaultConfig(drop_sequences=(5, 6, 20)))
    seq = [p.sequence for p in dev.frames(0.0, 1.0)]
    assert seq == [s for s in range(30) if s not in (5, 6, 20)]


def test_random_drops_follow_the_rate() -> None:
    dev = make_device(faults=FaultConfig(drop_rate=0.1))
    ft = dev.schedule(0.0, 200.0)
    total = 6000
    assert (total - len(ft)) / total == pytest.approx(0.1, rel=0.15)
    gaps = np.diff(ft.sequence)
    assert gaps.min() >= 1 and gaps.max() > 1


# --- disconnect ---------------------------------------------------------------------------------------------


def test_disconnect_gives_a_gap_then_a_rebooted_device() -> None:
    dev = make_device(faults=FaultConfig(disconnects=(FaultWindowConfig(at_s=2.0, duration_s=1.5),)))
    ft = dev.schedule(0.0, 6.0)
    arrivals = ft.arrival_host_s
    assert not np.any((arrivals >= 2.0) & (arrivals < 3.5))
    before, after = ft.select(ft.session == 0), ft.select(ft.session == 1)
    assert len(before) > 0 and len(after) > 0
    # Frames in flight at the disconnect are lost; nothing is captured during it.
    assert np.all(before.arrival_host_s < 2.0)
    assert after.t_exposure_start_s.min() >= 3.5
    # The pipeline restarted: sequence from 0, device clock from 0 at the reconnect.
    assert after.sequence[0] == 0 and np.array_equal(after.sequence, np.arange(len(after)))
    assert before.device_ts_s[0] > 100.0
    assert after.device_ts_s[0] == pytest.approx(TimingConfig().exposure_s, abs=1e-6)
    # And the host time-sync restarts with it: host timestamps still map to true time.
    sync = dev.session_sync(dev.sessions()[1])
    assert np.max(np.abs(after.host_ts_s - after.t_stamped_s)) <= sync.max_error_s()
    assert len(after) == int(2.5 * FPS)


def test_disconnect_injected_at_runtime() -> None:
    dev = make_device()
    first = dev.schedule(0.0, 4.0)
    dev.inject_disconnect(1.0, 1.0)
    second = dev.schedule(0.0, 4.0)
    assert len(dev.sessions()) == 2
    assert np.array_equal(
        first.select(first.arrival_host_s < 1.0).sequence, second.select(second.session == 0).sequence
    )
    assert second.select(second.session == 1).t_exposure_start_s.min() >= 2.0
    with pytest.raises(ValueError, match="duration"):
        dev.inject_disconnect(3.0, 0.0)


def test_triggered_device_sequence_restarts_after_reconnect() -> None:
    dev = make_device(faults=FaultConfig(disconnects=(FaultWindowConfig(at_s=1.0, duration_s=0.5),)))
    ft = dev.schedule(0.0, 3.0, PeriodicTrigger(FPS))
    after = ft.select(ft.session == 1)
    assert after.sequence[0] == 0
    assert after.trigger_index[0] == 45  # the trigger box kept counting: pulse at 1.5 s
    assert np.array_equal(after.trigger_index - after.sequence, np.full(len(after), 45))


# --- stall --------------------------------------------------------------------------------------------------


def test_stall_delivers_the_newest_frames_in_a_burst_and_loses_the_rest() -> None:
    q = 4
    dev = make_device(
        faults=FaultConfig(stalls=(FaultWindowConfig(at_s=1.0, duration_s=0.5),), device_queue_frames=q)
    )
    clean = make_device().schedule(0.0, 3.0)
    ft = dev.schedule(0.0, 3.0)
    arrivals = ft.arrival_host_s
    assert not np.any((arrivals >= 1.0) & (arrivals < 1.5))
    # Frames that would have arrived during the stall: only the newest q survive, with their true timestamps.
    held = clean.select((clean.arrival_host_s >= 1.0) & (clean.arrival_host_s < 1.5))
    burst = ft.select(ft.burst)
    assert len(burst) == q
    assert np.array_equal(burst.sequence, held.sequence[-q:])
    assert np.array_equal(burst.device_ts_s, held.device_ts_s[-q:])
    assert np.allclose(burst.arrival_host_s, 1.5 + np.arange(q) * 3e-3, atol=1e-12, rtol=0)
    lost = set(held.sequence[:-q].tolist())
    assert lost and not lost & set(ft.sequence.tolist())
    # The sequence shows the loss as a gap; the frames behind the burst queue up after it.
    assert np.all(np.diff(ft.arrival_host_s) > 0)
    assert len(ft) == len(clean) - len(lost)


def test_stall_with_no_device_queue_loses_everything_in_it() -> None:
    dev = make_device(
        faults=FaultConfig(stalls=(FaultWindowConfig(at_s=1.0, duration_s=0.5),), device_queue_frames=0)
    )
    ft = dev.schedule(0.0, 3.0)
    assert not np.any(ft.burst)
    assert not np.any((ft.arrival_host_s >= 1.0) & (ft.arrival_host_s < 1.5))


# --- real-time replay ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def clip() -> Clip:
    return Clip.render(FakeRender(40, 64), n_frames=12, fps=FPS)


def test_clip_loops() -> None:
    c = Clip.render(FakeRender(), n_frames=10, fps=FPS)
    assert len(c) == 10 and c.nbytes > 0
    assert [c.index_at(k / FPS) for k in (0, 9, 10, 23)] == [0, 9, 0, 3]
    assert not c.depth_mm[0].flags.writeable


def test_replay_delivers_packets_in_arrival_order_at_30_fps(clip: Clip) -> None:
    devices = [make_device(f"cam{i}", seed=None) for i in range(4)]
    got: list[tuple[float, FramePacket]] = []
    lock = threading.Lock()

    def sink(p: FramePacket) -> None:
        with lock:
            got.append((time.monotonic(), p))

    replay = RealtimeReplay(devices, clip, sink, triggers=PeriodicTrigger(FPS))
    replay.start()
    expected = {d.camera_id: d.schedule(0.0, 1.0, PeriodicTrigger(FPS)) for d in devices}
    last_arrival = max(float(ft.arrival_host_s[-1]) for ft in expected.values())
    deadline = time.monotonic() + 10.0
    n_expected = sum(len(ft) for ft in expected.values())
    while time.monotonic() < deadline and (replay.now_s() < last_arrival or len(got) < n_expected):
        time.sleep(0.02)
    stats = replay.stop()
    with lock:
        packets = [p for _, p in got]
        delivered_at = [t for t, _ in got]
    arrivals = [p.arrival_host_s for p in packets]
    assert arrivals == sorted(arrivals)
    # Never early: each packet is released at or after its arrival time.
    for t_mono, p in zip(delivered_at, packets, strict=True):
        assert t_mono >= replay.rig_time_to_monotonic(p.arrival_host_s) - 1e-3
    for cam, ft in expected.items():
        mine = [p for p in packets if p.camera_id == cam and p.gt.t_exposure_start_s < 1.0]
        assert [p.sequence for p in mine] == ft.sequence.tolist()  # all 30 of the first second, in order
        assert len(mine) == 30
        assert [p.trigger_index for p in mine] == list(range(30))
        assert all(p.colour_jpeg is not None for p in mine)
        assert stats.delivered[cam] >= 30
    # Hardware sync: the same pulse gives exposure mids within 10 us on every camera.
    by_trigger: dict[int, list[float]] = {}
    for p in packets:
        assert p.trigger_index is not None
        by_trigger.setdefault(p.trigger_index, []).append(p.t_exposure_mid_true_s)
    assert max(max(v) - min(v) for v in by_trigger.values() if len(v) == 4) <= 10e-6 + 1e-9


def test_replay_rate_counted_over_a_second(clip: Clip) -> None:
    devices = [make_device(f"free{i}", seed=None) for i in range(4)]
    out = DropOldestQueue(maxsize=1000)
    with RealtimeReplay(devices, clip, out) as replay:
        t_begin = replay.now_s()
        while replay.now_s() < t_begin + 1.6:  # generous: a shared VM can wake threads late
            time.sleep(0.02)
    packets = out.drain()
    assert out.dropped == 0
    for d in devices:
        in_second = [p for p in packets if p.camera_id == d.camera_id and 0.2 <= p.arrival_host_s < 1.2]
        assert abs(len(in_second) - 30) <= 1
        # The clip loops while the timestamps keep increasing.
        ts = [p.device_ts_s for p in packets if p.camera_id == d.camera_id]
        assert np.all(np.diff(ts) > 0) and len(ts) > len(clip)


def test_replay_runtime_disconnect_and_stall(clip: Clip) -> None:
    devices = [make_device(f"f{i}", seed=None) for i in range(2)]
    out = DropOldestQueue(maxsize=1000)
    with RealtimeReplay(devices, clip, out, triggers=PeriodicTrigger(FPS)) as replay:
        time.sleep(0.3)
        t_fault = replay.now_s()
        replay.inject_disconnect("f0", 0.3)
        replay.inject_stall("f1", 0.3)
        with pytest.raises(KeyError):
            replay.inject_stall("nope", 1.0)
        while replay.now_s() < t_fault + 0.8:
            time.sleep(0.02)
    packets = out.drain()
    f0 = [p for p in packets if p.camera_id == "f0"]
    sessions = [p.gt.session for p in f0]
    assert sessions == sorted(sessions) and sessions[-1] == 1
    first_after = next(p for p in f0 if p.gt.session == 1)
    assert first_after.sequence == 0 and first_after.device_ts_s < 0.1
    f1 = [p for p in packets if p.camera_id == "f1"]
    assert sum(p.gt.burst for p in f1) == 4
    assert [p.arrival_host_s for p in f1] == sorted(p.arrival_host_s for p in f1)


def test_replay_reports_a_failing_sink(clip: Clip) -> None:
    def sink(p: FramePacket) -> None:
        raise RuntimeError("boom")

    replay = RealtimeReplay([make_device()], clip, sink)
    replay.start()
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and replay.now_s() < 0.2:
        time.sleep(0.02)
    with pytest.raises(ReplayError, match="boom"):
        replay.stop()


def test_drop_oldest_queue_never_blocks() -> None:
    dev = make_device()
    packets = list(dev.frames(0.0, 0.2))
    q = DropOldestQueue(maxsize=3)
    for p in packets[:5]:
        q.put(p)
    assert len(q) == 3 and q.dropped == 2
    assert q.get(timeout_s=0.0).sequence == 2
    assert [p.sequence for p in q.drain()] == [3, 4]
    with pytest.raises(queue.Empty):
        q.get(timeout_s=0.01)
