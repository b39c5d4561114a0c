"""Trigger-box conformance: one suite, run against every box we can reach.

Targets: the Python emulator (always); the reference firmware's protocol core built for this machine with g++
(firmware/trigger-box/host, when a compiler is present); a real box when ``RIGCAP_TRIGGER_PORT`` names its port
(marked ``hardware``). Fault injection (unplug, garbling, dropped reports, slow replies, drift) needs the
emulator. Every wait is a generous deadline on a count; nothing asserts on speed.
"""

from __future__ import annotations

import itertools
import os
import shutil
import subprocess
import threading
import time
import tty
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import serial

from rig.config import TriggerBoxConfig
from rig.sim.timing import TriggerSource
from rig.sync import protocol as p
from rig.sync.emulator import TriggerBoxEmulator
from rig.sync.triggerbox import (
    ClockSample,
    Pulse,
    TriggerBox,
    TriggerBoxCommandError,
    TriggerBoxError,
    TriggerBoxLost,
    TriggerBoxTimeout,
    fit_clock,
    probe,
)

REPO = Path(__file__).resolve().parents[3]
FIRMWARE = REPO / "firmware" / "trigger-box"
HW_PORT = os.environ.get("RIGCAP_TRIGGER_PORT")
DEADLINE_S = 15.0  # generous: the machine may be busy
HOST_OFFSET_US = 7_000_000  # the firmware-core box clock: CLOCK_MONOTONIC + this


# --- targets -----------------------------------------------------------------------------------------------


@dataclass
class Target:
    kind: str  # "emulator" | "firmware-core" | "hardware"
    port: str
    emulator: TriggerBoxEmulator | None = None
    unplug: Callable[[], None] | None = None
    box_to_host_truth: Callable[[int], float] | None = None  # true host monotonic time of a box time
    cleanup: list[Callable[[], None]] = field(default_factory=list)


@pytest.fixture(scope="session")
def host_box_exe(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cxx = shutil.which("g++") or shutil.which("c++")
    if cxx is None:
        pytest.skip("no C++ compiler: the firmware core cannot be built for this machine")
    exe = tmp_path_factory.mktemp("firmware") / "host_box"
    cmd = [cxx, "-std=c++11", "-O2", "-Wall", "-Wextra", "-Werror", "-o", str(exe), "host/host_box.cpp"]
    proc = subprocess.run(cmd, cwd=FIRMWARE, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return exe


def _firmware_core_target(exe: Path) -> Target:
    master, slave = os.openpty()
    tty.setraw(slave)
    proc = subprocess.Popen([str(exe), str(HOST_OFFSET_US)], stdin=master, stdout=master)
    fds = {"master": master, "slave": slave}

    def unplug() -> None:
        proc.terminate()
        proc.wait(timeout=10)
        for name in list(fds):
            os.close(fds.pop(name))

    def cleanup() -> None:
        if proc.poll() is None:
            proc.terminate()
        proc.wait(timeout=10)
        for name in list(fds):
            os.close(fds.pop(name))

    return Target(
        "firmware-core",
        os.ttyname(slave),
        unplug=unplug,
        box_to_host_truth=lambda box_us: (box_us - HOST_OFFSET_US) * 1e-6,
        cleanup=[cleanup],
    )


@pytest.fixture(
    params=["emulator", "firmware-core", pytest.param("hardware", marks=pytest.mark.hardware)],
)
def target(request: pytest.FixtureRequest) -> Iterator[Target]:
    kind = request.param
    if kind == "emulator":
        emu = TriggerBoxEmulator(drift_ppm=50.0, offset_us=123_456_789)
        path = emu.start()
        clock = emu.clock
        t = Target(kind, path, emulator=emu, unplug=emu.unplug, box_to_host_truth=clock.host_s)
        t.cleanup.append(emu.close)
    elif kind == "firmware-core":
        t = _firmware_core_target(request.getfixturevalue("host_box_exe"))
    else:
        if not HW_PORT:
            pytest.skip("set RIGCAP_TRIGGER_PORT to the port of a real trigger box")
        t = Target(kind, HW_PORT)
    yield t
    for fn in reversed(t.cleanup):
        fn()


@pytest.fixture
def emu_target() -> Iterator[Target]:
    """The emulator alone, for the tests that inject faults or know its clock."""
    emu = TriggerBoxEmulator(drift_ppm=50.0, offset_us=123_456_789)
    path = emu.start()
    yield Target("emulator", path, emulator=emu, unplug=emu.unplug, box_to_host_truth=emu.clock.host_s)
    emu.close()


class Pulses:
    """Collects pulses from the reader thread; waits for counts."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.items: list[Pulse] = []

    def __call__(self, pulse: Pulse) -> None:
        with self._cond:
            self.items.append(pulse)
            self._cond.notify_all()

    def wait_for(self, n: int, timeout_s: float = DEADLINE_S) -> list[Pulse]:
        with self._cond:
            ok = self._cond.wait_for(lambda: len(self.items) >= n, timeout_s)
            assert ok, f"only {len(self.items)} of {n} pulses arrived in {timeout_s} s"
            return list(self.items)

    def snapshot(self) -> list[Pulse]:
        with self._cond:
            return list(self.items)

    def clear(self) -> None:
        with self._cond:
            self.items.clear()


@dataclass
class Opened:
    box: TriggerBox
    pulses: Pulses
    lost: threading.Event
    target: Target


def _open(target: Target) -> Iterator[Opened]:
    pulses, lost = Pulses(), threading.Event()
    box = TriggerBox(target.port, timeout_s=2.0, on_pulse=pulses, on_lost=lambda _e: lost.set())
    box.open()
    if box.running:  # a real box may be left running by an earlier session
        box.stop()
        pulses.clear()
    yield Opened(box, pulses, lost, target)
    if box.connected and box.running:
        box.stop()
    box.close()


@pytest.fixture
def opened(target: Target) -> Iterator[Opened]:
    yield from _open(target)


@pytest.fixture
def opened_emu(emu_target: Target) -> Iterator[Opened]:
    yield from _open(emu_target)


def _emulator(target: Target) -> TriggerBoxEmulator:
    if target.emulator is None:
        raise AssertionError("emulator target without its emulator")
    return target.emulator


def _unpluggable(target: Target) -> Callable[[], None]:
    if target.unplug is None:
        pytest.skip("cannot unplug a real box from a test")
    return target.unplug


# --- the conformance suite ---------------------------------------------------------------------------------


def test_identify_and_protocol_version(opened: Opened) -> None:
    ident = opened.box.identify()
    assert ident.model == p.BOX_MODEL
    assert ident.protocol == p.PROTOCOL_VERSION
    assert ident.firmware and ident.serial and " " not in ident.serial
    assert opened.box.identity == ident


def test_pulses_at_rate_with_consecutive_indices_from_zero(opened: Opened) -> None:
    box = opened.box
    assert box.set_rate(100.0) == pytest.approx(100.0)
    schedule = box.start()
    assert schedule.period_ns == 10_000_000
    got = opened.pulses.wait_for(30)
    stop = box.stop()
    final = opened.pulses.snapshot()
    assert [q.index for q in final] == list(range(len(final)))  # consecutive from 0, none lost
    assert stop.pulses == len(final)  # every report of the run precedes the STOP reply
    assert got[0].box_time_us == schedule.start_us
    for q in final:
        assert q.box_time_us == schedule.start_us + q.index * 10_000  # exact: 100 Hz is 10 000 us
    hosts = [q.host_time_s for q in final]
    assert hosts == sorted(hosts)
    assert box.stats.missed_reports == 0 and box.stats.rejected_lines == 0


def test_box_time_follows_a_fractional_period_exactly(opened: Opened) -> None:
    box = opened.box
    assert box.set_rate(29.97) == pytest.approx(29.97, abs=1e-6)
    schedule = box.start()
    assert schedule.period_ns == p.period_ns_for_rate(29_970_000) == 33_366_700
    pulses = opened.pulses.wait_for(8)
    box.stop()
    for q in pulses:
        assert q.box_time_us == schedule.start_us + (q.index * 33_366_700) // 1000
    steps = {b.box_time_us - a.box_time_us for a, b in itertools.pairwise(pulses)}
    assert steps <= {33_366, 33_367}


def test_stop_stops_and_status_tells(opened: Opened) -> None:
    box = opened.box
    box.set_rate(50.0)
    assert box.set_pulse_width(2000) == 2000
    before = box.status()
    assert not before.running and before.rate_uhz == 50_000_000 and before.width_us == 2000
    assert before.period_ns == 20_000_000
    schedule = box.start(at_box_us=box.box_time_us() + 20_000)
    opened.pulses.wait_for(5)
    during = box.status()
    assert during.running and during.start_us == schedule.start_us and during.pulses >= 5
    assert during.time_us > before.time_us
    stop = box.stop()
    assert opened.pulses.snapshot()[-1].index == stop.pulses - 1
    time.sleep(0.2)  # ten periods: nothing more may come
    assert len(opened.pulses.snapshot()) == stop.pulses
    after = box.status()
    assert not after.running and after.pulses == stop.pulses and after.start_us == schedule.start_us
    assert not box.running
    with pytest.raises(TriggerBoxCommandError) as e:
        box.stop()
    assert e.value.code == p.ErrorCode.NOT_RUNNING


def test_driver_raises_box_errors(opened: Opened) -> None:
    box = opened.box
    cases: list[tuple[Callable[[], object], str]] = [
        (lambda: box.set_rate(1000.0), p.ErrorCode.OUT_OF_RANGE),
        (lambda: box.set_rate(0.01), p.ErrorCode.OUT_OF_RANGE),
        (lambda: box.set_pulse_width(5), p.ErrorCode.OUT_OF_RANGE),
        (lambda: box.start(at_box_us=1), p.ErrorCode.OUT_OF_RANGE),
        (box.stop, p.ErrorCode.NOT_RUNNING),
    ]
    for call, code in cases:
        with pytest.raises(TriggerBoxCommandError) as e:
            call()
        assert e.value.code == code and opened.target.port in str(e.value)
    box.set_rate(10.0)
    box.start()
    for call in (box.start, lambda: box.set_rate(20.0), lambda: box.set_pulse_width(500)):
        with pytest.raises(TriggerBoxCommandError) as e:
            call()
        assert e.value.code == p.ErrorCode.BUSY
    box.stop()
    with pytest.raises(TriggerBoxError, match="positive"):
        box.set_rate(float("nan"))
    assert box.status().rate_uhz == 10_000_000  # refusals changed nothing


RAW_CASES = [
    (b"#1 FOO", 1, "UNKNOWN_COMMAND"),
    (b"#2 RATE abc", 2, "BAD_ARGUMENT"),
    (b"#3 RATE 30.1234567", 3, "BAD_ARGUMENT"),
    (b"#4 RATE 0", 4, "OUT_OF_RANGE"),
    (b"#5 WIDTH 5", 5, "OUT_OF_RANGE"),
    (b"#6 ID? extra", 6, "BAD_ARGUMENT"),
    (b"#7 PROTO 99", 7, "UNSUPPORTED_VERSION"),
    (b"#8 STOP", 8, "NOT_RUNNING"),
    (b"#9 START AT 5", 9, "OUT_OF_RANGE"),
    (b"#10 START NOW", 10, "BAD_ARGUMENT"),
    (b"#70000 ID?", None, "BAD_LINE"),
    (b"#11 ID?\x01", None, "BAD_LINE"),
    (b"#12", 12, "BAD_LINE"),
    (b"#13 " + b"X" * 100, None, "LINE_TOO_LONG"),
    (b"#14 ID? " + b"\xc3\xa9", None, "BAD_LINE"),
]


def test_raw_protocol_errors_and_reply_matching(target: Target) -> None:
    """Byte-level: every error code, seq echo, blank lines ignored, case-insensitive, unsequenced replies."""
    with serial.Serial(target.port, p.DEFAULT_BAUD, timeout=0.1) as ser:
        ser.reset_input_buffer()
        ser.write(b"\n")
        lines = [c[0] for c in RAW_CASES] + [b"", b"  \t ", b"#15 time?", b"TIME?", b"#16 proto?"]
        for line in lines:
            ser.write(line + b"\n")
        replies = _read_replies(ser, len(RAW_CASES) + 3)
    for (sent, seq, code), got in zip(RAW_CASES, replies, strict=False):
        assert isinstance(got.reply, p.ErrorReply), (sent, got)
        assert (got.seq, got.reply.code) == (seq, code), sent
    t_seq, t_bare, proto = replies[len(RAW_CASES) :]
    assert t_seq.seq == 15 and isinstance(t_seq.reply, p.TimeReply)
    assert t_bare.seq is None and isinstance(t_bare.reply, p.TimeReply)
    assert proto == p.ReplyLine(16, p.ProtoReply(1, 1, 1))


def _read_replies(ser: serial.Serial, n: int) -> list[p.ReplyLine]:
    out: list[p.ReplyLine] = []
    buf = b""
    deadline = time.monotonic() + DEADLINE_S
    while len(out) < n and time.monotonic() < deadline:
        buf += ser.read(max(1, ser.in_waiting))
        while b"\n" in buf:
            raw, buf = buf.split(b"\n", 1)
            msg = p.parse_box_line(raw)
            if isinstance(msg, p.ReplyLine):
                out.append(msg)
    assert len(out) == n, f"{len(out)} of {n} replies: {out}"
    return out


def test_clock_pairing_residual_and_mapping(opened: Opened) -> None:
    box, target = opened.box, opened.target
    fit = box.pair_clock(n=20)
    limit_us = 200.0 if target.kind != "hardware" else 1000.0
    assert fit.residual_us < limit_us
    assert fit.samples == 10 and len(box.last_round_trips_us) == 20
    assert fit.min_rtt_us == pytest.approx(min(box.last_round_trips_us))
    box.set_rate(100.0)
    box.start()
    opened.pulses.wait_for(3)
    box.stop()
    mapped = box.pulse_time_host_s(2)
    first = opened.pulses.snapshot()[2]
    assert mapped <= first.host_time_s + 1e-3  # a pulse rises before its report arrives
    assert first.host_time_s - mapped < 1.0
    if target.box_to_host_truth is not None:
        truth = target.box_to_host_truth(first.box_time_us)
        assert abs(mapped - truth) < 1e-3  # sub-millisecond against the box's true clock


def test_fitted_drift_matches_the_emulator(emu_target: Target) -> None:
    target = emu_target
    emu = _emulator(target)
    assert emu.drift_ppm == 50.0
    box = TriggerBox(target.port, timeout_s=2.0)
    with box:
        first = box.pair_clock(n=12)
        assert not first.drift_fitted  # 12 quick round trips span too little time to see 50 ppm
        time.sleep(3.0)
        fit = box.pair_clock(n=12)
        assert fit.drift_fitted and fit.span_s > 2.5
        assert fit.drift_ppm == pytest.approx(50.0, abs=30.0)
        assert fit.residual_us < 200.0
        now = time.monotonic()
        assert abs(fit.box_to_host_s(emu.clock.box_us(now)) - now) < 1e-3


def test_unplug_reports_loss_and_operations_say_so(opened: Opened) -> None:
    unplug = _unpluggable(opened.target)
    box = opened.box
    box.set_rate(100.0)
    box.start()
    opened.pulses.wait_for(3)
    unplug()
    assert opened.lost.wait(DEADLINE_S), "driver did not notice the port going away"
    assert not box.connected
    with pytest.raises(TriggerBoxLost) as e:
        box.status()
    assert opened.target.port in str(e.value) and "reconnect" in str(e.value)


def test_unplug_fails_a_waiting_request_at_once(emu_target: Target) -> None:
    target = emu_target
    emu = _emulator(target)
    with TriggerBox(target.port, timeout_s=60.0) as box:
        emu.delay_replies_s = 30.0
        timer = threading.Timer(0.3, emu.unplug)
        timer.start()
        with pytest.raises(TriggerBoxLost):
            box.status()  # waits for a reply that will never come; the loss must end the wait
        timer.join()


def test_reconnect_after_the_box_comes_back_on_a_new_pty(opened_emu: Opened) -> None:
    opened = opened_emu
    emu = _emulator(opened.target)
    box = opened.box
    box.pair_clock(n=6)
    box.set_rate(100.0)
    box.start()
    opened.pulses.wait_for(3)
    emu.unplug(power_loss=True)
    assert opened.lost.wait(DEADLINE_S)
    new_path = emu.start()
    back = box.reconnect(new_path, max_wait_s=DEADLINE_S)
    assert back.port == new_path and back.box_rebooted and not back.status.running
    assert box.connected and box.clock_fit is None and box.schedule is None
    assert box.status().rate_uhz == p.DEFAULT_RATE_UHZ  # the box lost its settings with its power
    box.set_rate(100.0)
    opened.pulses.clear()
    box.start()
    assert [q.index for q in opened.pulses.wait_for(3)][:3] == [0, 1, 2]


def test_reconnect_sees_a_reboot_even_after_a_longer_new_uptime() -> None:
    with TriggerBoxEmulator(offset_us=0) as emu, TriggerBox(emu.path or "", timeout_s=2.0) as box:
        time.sleep(0.3)  # the box has been up 0.3 s ...
        box.pair_clock(n=4)
        seen_us = box.box_time_us()
        emu.unplug(power_loss=True)
        path = emu.start()  # ... its clock restarts at 0 ...
        time.sleep(0.6)
        assert emu.box_time_us() > seen_us  # ... and has run past everything the driver saw before
        back = box.reconnect(path, max_wait_s=DEADLINE_S)
        assert back.box_rebooted and box.clock_fit is None


def test_reconnect_to_a_box_that_kept_running(opened_emu: Opened) -> None:
    opened = opened_emu
    emu = _emulator(opened.target)
    box = opened.box
    box.set_rate(100.0)
    schedule = box.start()
    opened.pulses.wait_for(3)
    emu.unplug(power_loss=False)  # USB link lost, box powered on its own: it keeps pulsing
    assert opened.lost.wait(DEADLINE_S)
    seen = len(opened.pulses.snapshot())
    time.sleep(0.1)
    emu.start()
    back = box.reconnect(emu.path, max_wait_s=DEADLINE_S)
    assert not back.box_rebooted and back.status.running and box.schedule == schedule
    later = opened.pulses.wait_for(seen + 3)[seen:]
    assert later[0].index > seen  # the pulses while unplugged happened; their reports are gone
    assert box.stats.missed_reports >= later[0].index - seen


def test_reconnect_with_backoff_to_the_builtin_box() -> None:
    box = TriggerBox.from_config(TriggerBoxConfig(port="sim"), timeout_s=2.0)
    with box:
        emu = box.emulator
        assert emu is not None
        emu.unplug()
        timer = threading.Timer(0.5, emu.start)
        timer.start()
        back = box.reconnect(max_wait_s=DEADLINE_S, backoff_s=0.05)
        timer.join()
        assert back.attempts >= 2 and box.connected
    assert box.emulator is None  # the box closed the emulator it owned


def test_reconnect_gives_up_with_a_clear_error(emu_target: Target) -> None:
    target = emu_target
    emu = _emulator(target)
    with TriggerBox(target.port, timeout_s=2.0) as box:
        emu.unplug()
        with pytest.raises(TriggerBoxLost, match="did not come back"):
            box.reconnect(max_wait_s=0.3, backoff_s=0.05)
        with pytest.raises(TriggerBoxLost):
            box.status()


def test_garbled_lines_are_rejected_and_the_reader_lives(opened_emu: Opened) -> None:
    opened = opened_emu
    emu = _emulator(opened.target)
    box = opened.box
    emu.garble_next(1)
    with pytest.raises(TriggerBoxTimeout):
        box.status()  # its reply was garbled: rejected, so nothing answers the request
    assert box.stats.rejected_lines == 1
    box.set_rate(100.0)
    box.start()
    opened.pulses.wait_for(3)
    emu.garble_next(3)
    opened.pulses.wait_for(10)
    box.stop()
    got = [q.index for q in opened.pulses.snapshot()]
    assert len(got) == len(set(got)) and got == sorted(got)
    assert box.stats.rejected_lines == 4 and box.stats.missed_reports == 3
    assert box.connected and box.status().pulses == got[-1] + 1


def test_dropped_reports_are_counted_as_missed(opened_emu: Opened) -> None:
    opened = opened_emu
    emu = _emulator(opened.target)
    box = opened.box
    box.set_rate(100.0)
    box.start()
    opened.pulses.wait_for(2)
    emu.drop_reports(2)
    opened.pulses.wait_for(8)
    box.stop()
    got = [q.index for q in opened.pulses.snapshot()]
    assert len(set(range(got[-1] + 1)) - set(got)) == 2
    assert box.stats.missed_reports == 2 and box.stats.rejected_lines == 0


def test_timeout_when_the_box_does_not_answer(emu_target: Target) -> None:
    target = emu_target
    emu = _emulator(target)
    with TriggerBox(target.port, timeout_s=0.3) as box:
        emu.delay_replies_s = 1.0
        with pytest.raises(TriggerBoxTimeout) as e:
            box.status()
        assert f"no reply from {target.port} in 0.3 s" in str(e.value) and "rig doctor" in str(e.value)
        emu.delay_replies_s = 0.0
        deadline = time.monotonic() + DEADLINE_S
        while box.stats.unmatched_replies < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert box.stats.unmatched_replies == 1  # the late reply was matched to nothing
        assert not box.status().running


# --- not box-specific ----------------------------------------------------------------------------------------


def test_a_silent_device_times_out_with_advice() -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        box = TriggerBox(os.ttyname(slave), timeout_s=0.3)
        with pytest.raises(TriggerBoxTimeout, match="rigcap firmware"):
            box.open()
        assert not box.connected
    finally:
        os.close(master)
        os.close(slave)


def test_a_missing_port_says_what_to_check() -> None:
    with pytest.raises(TriggerBoxError, match="cannot open trigger box port /dev/nonexistent-box"):
        TriggerBox("/dev/nonexistent-box").open()
    result = probe("/dev/nonexistent-box")
    assert result["reachable"] is False and "cannot open" in str(result["error"])


def test_probe_the_builtin_box() -> None:
    """The probe reports identity, round trips and the clock fit's residual. The residual cannot exceed half the
    round trip of the samples it keeps (the fastest half, none slower than the median; + 1 us ticks): a bound
    that holds however busy the machine is, where a fixed one (200 us) failed a loaded CI run at 561 us."""
    result = probe("sim")
    assert result["reachable"] is True and result["error"] is None
    assert result["model"] == p.BOX_MODEL and result["protocol"] == 1
    assert isinstance(result["round_trip_ms"], float) and result["round_trip_ms"] > 0.0
    assert isinstance(result["round_trip_median_ms"], float)
    residual = result["clock_residual_us"]
    assert isinstance(residual, float) and 0.0 <= residual <= 0.5 * 1e3 * result["round_trip_median_ms"] + 2.0


def test_emulator_schedule_triggers_the_simulator() -> None:
    with TriggerBoxEmulator(drift_ppm=-80.0) as emu:
        pulses = Pulses()
        with TriggerBox(emu.path or "", timeout_s=2.0, on_pulse=pulses) as box:
            box.set_rate(50.0)
            box.start()
            got = pulses.wait_for(5)
            box.stop()
        schedule = emu.schedule
        assert schedule is not None and schedule.count == len(pulses.snapshot())
        assert isinstance(schedule, TriggerSource)
        t0, t1 = schedule.host_time_s(0), schedule.host_time_s(4)
        idx, times = schedule.pulses(t0, t1 + 1e-9)
        assert idx.tolist() == [0, 1, 2, 3, 4]
        assert [schedule.box_time_us(int(k)) for k in idx] == [q.box_time_us for q in got[:5]]
        assert times[1] - times[0] == pytest.approx(0.02 / (1 - 80e-6), rel=1e-9)
        assert schedule.first_index_at_or_after(t0 + 1e-6) == 1
        assert schedule.first_index_at_or_after(t0 + 1e6) == schedule.count  # the run is over


def test_protocol_round_trips() -> None:
    replies: list[p.Reply] = [
        p.IdReply(p.BOX_MODEL, "1.0.0", "E6614C311B4A2F21"),
        p.ProtoReply(1, 1, 2),
        p.RateReply(29_970_000, 33_366_700),
        p.WidthReply(1000),
        p.StartReply(123, 33_333_333, 1000),
        p.StopReply(42, 456),
        p.StatusReply(True, 30_000_000, 33_333_333, 1000, 5, 100, 200, 1, 2, (("temp_c", "31.5"),)),
        p.TimeReply(2**64 - 1),
        p.ErrorReply("BAD_ARGUMENT", "rate must be  decimal"),
    ]
    for reply in replies:
        for seq in (None, 0, p.MAX_SEQ):
            assert p.parse_box_line(p.format_reply(reply, seq)) == p.ReplyLine(seq, reply)
    for report in (p.PulseReport(7, 99), p.EventReport("OVERRUN", ("3",))):
        assert p.parse_box_line(p.format_report(report)) == report
    for cmd in (
        p.IdQuery(),
        p.ProtoSet(1),
        p.RateSet(29_970_000),
        p.WidthSet(10),
        p.Start(),
        p.Start(5),
        p.Stop(),
    ):
        assert p.parse_request(p.encode_request(cmd, 9).decode().rstrip("\n")) == p.Request(9, cmd)
    bad = [b"P 1", b"P 1 2 3", b"P -1 2", b"P 1 2\x00", b"#1", b"#123456 T 1", b"T 1e3", b"STATUS running=2",
           b"ID a b", b"\xff", b"WHAT 1", b"P  1 2", b"#1 RATE 30 0"]  # fmt: skip
    for raw in bad:
        with pytest.raises(p.ProtocolError):
            p.parse_box_line(raw)


def test_fit_recovers_offset_and_drift_from_noisy_samples() -> None:
    import numpy as np

    rng = np.random.default_rng(3)
    drift = 120e-6
    samples = []
    for i in range(200):
        host = 100.0 + i * 0.05
        box = round(5e6 + (host - 100.0) * 1e6 * (1 + drift))
        up, down = rng.exponential(100e-6), rng.exponential(100e-6)
        samples.append(ClockSample(host - 50e-6 - up, host + 50e-6 + down, box))
    fit = fit_clock(samples)
    assert fit.drift_fitted and fit.drift_ppm == pytest.approx(120.0, abs=5.0)
    assert abs(fit.box_to_host_s(5_000_000) - 100.0) < 50e-6
    assert fit.host_to_box_us(fit.box_to_host_s(6_000_000)) == 6_000_000
