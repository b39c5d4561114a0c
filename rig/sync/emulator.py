"""A trigger box in software that speaks the protocol on a real pseudo-terminal, with faults to inject.

``TriggerBoxEmulator().start()`` returns a slave path (``/dev/pts/N``) that the driver opens with pyserial as it
would ``/dev/ttyACM0``. The emulated box keeps its own clock (an offset and a drift in ppm against host
``time.monotonic()``), emits pulses exactly on the box-time schedule that docs/trigger-box.md defines, and writes
each pulse report when the pulse is due. It is the daemon's built-in box when a rig config says ``port: sim``, and
``schedule`` gives the simulator the same pulses in host time (a ``rig.sim.timing.TriggerSource``).

Faults for tests: ``unplug()`` (the pty goes away, the box loses power unless told otherwise), ``start()`` again
(it comes back on a new pty), ``garble_next(n)``, ``drop_reports(n)``, ``delay_replies_s``.
"""

from __future__ import annotations

import heapq
import logging
import math
import os
import random
import select
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType

import numpy as np
import numpy.typing as npt

from rig.errors import DeviceError
from rig.sync import protocol as p

log = logging.getLogger(__name__)

I64 = npt.NDArray[np.int64]
F64 = npt.NDArray[np.float64]

EMULATOR_FIRMWARE = "1.0.0-emulator"
_POLL_S = 0.05


@dataclass(frozen=True, slots=True)
class BoxClock:
    """Box time against host monotonic time: ``box_us = boot_box_us + (host_s - boot_host_s) * 1e6 * (1 + drift)``."""

    boot_host_s: float
    boot_box_us: int
    drift_ppm: float

    @property
    def us_per_s(self) -> float:
        return 1e6 * (1.0 + self.drift_ppm * 1e-6)

    def box_us(self, host_s: float) -> int:
        return self.boot_box_us + math.floor((host_s - self.boot_host_s) * self.us_per_s)

    def host_s(self, box_us: int) -> float:
        return self.boot_host_s + (box_us - self.boot_box_us) / self.us_per_s


@dataclass(frozen=True, slots=True)
class PulseSchedule:
    """One run's pulses, in box time (exact) and host monotonic time (through the box clock).

    Satisfies ``rig.sim.timing.TriggerSource`` structurally, so simulated cameras can be triggered by the very
    pulses the emulated box reports. ``count`` is None while the run goes on, the number of pulses once stopped.
    """

    start_us: int
    period_ns: int
    width_us: int
    clock: BoxClock
    count: int | None = None

    def box_time_us(self, index: int) -> int:
        return p.pulse_box_time_us(self.start_us, self.period_ns, index)

    def host_time_s(self, index: int) -> float:
        return self.clock.host_s(self.box_time_us(index))

    def first_index_at_or_after(self, t_s: float) -> int:
        """Index of the first pulse at or after host time ``t_s`` (one past the last if the run is over)."""
        box = self.clock.box_us(t_s)
        k = max(((box - self.start_us) * 1000) // self.period_ns, 0)
        while k > 0 and self.host_time_s(k - 1) >= t_s:
            k -= 1
        while self.host_time_s(k) < t_s:
            k += 1
        return k if self.count is None else min(k, self.count)

    def pulses(self, t_start_s: float, t_end_s: float) -> tuple[I64, F64]:
        """(indices, host times) of the pulses with ``t_start_s <= t < t_end_s``, in order."""
        k0, k1 = self.first_index_at_or_after(t_start_s), self.first_index_at_or_after(t_end_s)
        k = np.arange(k0, max(k0, k1), dtype=np.int64)
        box = self.start_us + (k * self.period_ns) // 1000
        host: F64 = self.clock.boot_host_s + (box - self.clock.boot_box_us) / self.clock.us_per_s
        return k, host


class _BoxCore:
    """The box's command semantics (what the reference firmware does), without clock or I/O."""

    def __init__(self, identity: p.IdReply, protocols: tuple[int, int]) -> None:
        self.identity = identity
        self.protocols = protocols
        self.protocol = protocols[0]
        self.rate_uhz = p.DEFAULT_RATE_UHZ
        self.period_ns = p.period_ns_for_rate(self.rate_uhz)
        self.width_us = p.DEFAULT_WIDTH_US
        self.running = False
        self.start_us = 0
        self.emitted = 0  # pulses of the current (or last) run that have risen
        self.overruns = 0  # reports lost because the host did not read fast enough

    def next_pulse_us(self) -> int | None:
        return p.pulse_box_time_us(self.start_us, self.period_ns, self.emitted) if self.running else None

    def take_due(self, now_us: int) -> list[p.PulseReport]:
        """Reports of the pulses that have risen by box time ``now_us`` and were not yet taken."""
        out: list[p.PulseReport] = []
        while self.running:
            t = p.pulse_box_time_us(self.start_us, self.period_ns, self.emitted)
            if t > now_us:
                break
            out.append(p.PulseReport(self.emitted, t))
            self.emitted += 1
        return out

    def handle(self, cmd: p.Command, now_us: int) -> p.Reply:
        err = p.ErrorReply
        match cmd:
            case p.IdQuery():
                return self.identity
            case p.ProtoQuery():
                return p.ProtoReply(self.protocol, *self.protocols)
            case p.ProtoSet(version=v):
                if self.running:
                    return err(p.ErrorCode.BUSY, "stop the pulse train before changing protocol")
                if not self.protocols[0] <= v <= self.protocols[1]:
                    lo, hi = self.protocols
                    return err(
                        p.ErrorCode.UNSUPPORTED_VERSION,
                        f"protocol {v} not spoken; this box speaks {lo}..{hi}",
                    )
                self.protocol = v
                return p.ProtoReply(self.protocol, *self.protocols)
            case p.RateSet(rate_uhz=uhz):
                if self.running:
                    return err(p.ErrorCode.BUSY, "stop the pulse train before changing the rate")
                if not p.MIN_RATE_UHZ <= uhz <= p.MAX_RATE_UHZ:
                    low, high = p.format_rate(p.MIN_RATE_UHZ), p.format_rate(p.MAX_RATE_UHZ)
                    return err(
                        p.ErrorCode.OUT_OF_RANGE, f"rate {p.format_rate(uhz)} Hz outside {low}..{high} Hz"
                    )
                period = p.period_ns_for_rate(uhz)
                if 2 * self.width_us * 1000 > period:
                    return err(p.ErrorCode.OUT_OF_RANGE, f"width {self.width_us} us exceeds half the period")
                self.rate_uhz, self.period_ns = p.rate_uhz_for_period(period), period
                return p.RateReply(self.rate_uhz, self.period_ns)
            case p.WidthSet(width_us=w):
                if self.running:
                    return err(p.ErrorCode.BUSY, "stop the pulse train before changing the width")
                if not p.MIN_WIDTH_US <= w <= p.MAX_WIDTH_US or 2 * w * 1000 > self.period_ns:
                    return err(
                        p.ErrorCode.OUT_OF_RANGE,
                        f"width {w} us outside {p.MIN_WIDTH_US}..{p.MAX_WIDTH_US} us or above half the period",
                    )
                self.width_us = w
                return p.WidthReply(w)
            case p.Start(at_us=at):
                if self.running:
                    return err(p.ErrorCode.BUSY, "already running; STOP first")
                if at is None:
                    at = now_us + p.START_LEAD_US
                elif not now_us + p.MIN_START_AHEAD_US <= at <= now_us + p.MAX_START_AHEAD_US:
                    return err(
                        p.ErrorCode.OUT_OF_RANGE, f"start time {at} not 1 ms..60 s ahead of box time {now_us}"
                    )
                self.running, self.start_us, self.emitted = True, at, 0
                return p.StartReply(at, self.period_ns, self.width_us)
            case p.Stop():
                if not self.running:
                    return err(p.ErrorCode.NOT_RUNNING, "no pulse train to stop")
                self.running = False
                return p.StopReply(self.emitted, now_us)
            case p.StatusQuery():
                return p.StatusReply(
                    self.running, self.rate_uhz, self.period_ns, self.width_us,
                    self.emitted, self.start_us, now_us, self.overruns,
                )  # fmt: skip
            case p.TimeQuery():
                return p.TimeReply(now_us)
        return err(p.ErrorCode.INTERNAL, "unhandled command")  # pragma: no cover - the match is exhaustive


class EmulatorError(DeviceError):
    """The emulator was used out of order (started after close, ...)."""


class TriggerBoxEmulator:
    """A rigcap trigger box on a pseudo-terminal (see the module docstring)."""

    def __init__(
        self,
        *,
        drift_ppm: float = 0.0,
        offset_us: int = 5_000_000,
        serial: str = "EMU0000000000001",
        protocols: tuple[int, int] = (p.PROTOCOL_VERSION, p.PROTOCOL_VERSION),
        clock: Callable[[], float] = time.monotonic,
        seed: int = 0,
    ) -> None:
        self._now = clock
        self._drift_ppm = drift_ppm
        self._clock = BoxClock(clock(), offset_us, drift_ppm)
        self._identity = p.IdReply(p.BOX_MODEL, EMULATOR_FIRMWARE, serial)
        self._protocols = protocols
        self._core = _BoxCore(self._identity, protocols)
        self._rng = random.Random(seed)
        self._state = threading.Lock()  # core, faults, schedule
        self._master: int | None = None
        self._slave: int | None = None
        self._path: str | None = None
        self._wake_r, self._wake_w = os.pipe()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._pending_power_loss = False
        self._unplug_waiters: list[threading.Event] = []  # unplug() calls the box thread has yet to carry out
        self._later: list[tuple[float, int, bytes]] = []  # delayed replies: (host due, order, line)
        self._order = 0
        self._garble = 0
        self._drop = 0
        self._lost_reports = 0  # since the last EV OVERRUN
        self._schedule: PulseSchedule | None = None
        self.delay_replies_s = 0.0
        self.lines_received = 0

    # --- lifecycle -------------------------------------------------------------------------------------------

    def start(self) -> str:
        """Plug the box in: a new pty (after ``unplug``, a new path). Returns the slave device path."""
        if self._closed:
            raise EmulatorError("the trigger-box emulator was closed; create a new one")
        with self._state:
            if self._path is None:
                if self._pending_power_loss:
                    self._power_cycle_locked()
                master, slave = os.openpty()
                tty.setraw(slave)  # no echo, no CR/LF mangling before the driver configures the port
                os.set_blocking(master, False)
                self._master, self._slave, self._path = master, slave, os.ttyname(slave)
                log.info("trigger-box emulator on %s", self._path)
            path = self._path
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="trigger-box-emulator", daemon=True)
            self._thread.start()
        return path

    def unplug(self, *, power_loss: bool = True) -> None:
        """The pty goes away (the driver sees its port lost). With ``power_loss`` the box reboots on replug:
        pulse train stopped, settings back to defaults, box clock restarted from 0."""
        done = threading.Event()
        with self._state:
            self._pending_power_loss = self._pending_power_loss or power_loss
            if self._thread is None:  # never started, or already closed: nothing else uses the fds
                self._close_pty_locked()
                return
            self._unplug_waiters.append(done)
        os.write(self._wake_w, b"u")
        if not done.wait(timeout=5.0):
            raise EmulatorError("trigger-box emulator thread did not unplug within 5 s")

    def close(self) -> None:
        """Unplug and stop the box thread; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        os.write(self._wake_w, b"q")
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            if self._thread.is_alive():
                log.error("trigger-box emulator thread did not stop within 5 s")
            self._thread = None
        with self._state:
            self._close_pty_locked()
        os.close(self._wake_r)
        os.close(self._wake_w)

    def __enter__(self) -> TriggerBoxEmulator:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def _close_pty_locked(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        if self._path is not None:
            log.info("trigger-box emulator unplugged from %s", self._path)
        self._master = self._slave = None
        self._path = None
        self._later.clear()

    def _power_cycle_locked(self) -> None:
        self._core = _BoxCore(self._identity, self._protocols)
        self._clock = BoxClock(self._now(), 0, self._drift_ppm)
        self._schedule = None
        self._lost_reports = 0
        self._pending_power_loss = False

    # --- what tests and the simulator read --------------------------------------------------------------------

    @property
    def path(self) -> str | None:
        """The slave device path while plugged in."""
        return self._path

    @property
    def identity(self) -> p.IdReply:
        return self._identity

    @property
    def clock(self) -> BoxClock:
        with self._state:
            return self._clock

    @property
    def drift_ppm(self) -> float:
        return self._drift_ppm

    def box_time_us(self) -> int:
        with self._state:
            return self._clock.box_us(self._now())

    @property
    def running(self) -> bool:
        with self._state:
            return self._core.running

    @property
    def schedule(self) -> PulseSchedule | None:
        """The current run's pulses (``count`` None), or the last run's once stopped; None before any START."""
        with self._state:
            return self._schedule

    # --- faults ---------------------------------------------------------------------------------------------

    def garble_next(self, n: int = 1) -> None:
        """Corrupt the next ``n`` lines the box writes (replies or reports) so that no parser accepts them."""
        with self._state:
            self._garble += n

    def drop_reports(self, n: int = 1) -> None:
        """Silently leave out the reports of the next ``n`` pulses (the pulses still happen)."""
        with self._state:
            self._drop += n

    # --- the box thread -------------------------------------------------------------------------------------

    def _run(self) -> None:
        """The box: only this thread touches the pty fds once it runs (unplug and close ask it to)."""
        buf = bytearray()
        overlong = False
        while True:
            with self._state:
                if self._unplug_waiters or self._stop.is_set():
                    self._close_pty_locked()
                    for done in self._unplug_waiters:
                        done.set()
                    self._unplug_waiters.clear()
                    buf.clear()
                master = self._master
            if self._stop.is_set():
                return
            fds = [self._wake_r] if master is None else [self._wake_r, master]
            readable, _, _ = select.select(fds, [], [], self._timeout())
            if self._wake_r in readable:
                os.read(self._wake_r, 64)
            if master is None:
                self._discard_due()
                continue
            self._flush_due(master)
            if master not in readable:
                continue
            try:
                data = os.read(master, 4096)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:  # EIO: nobody has the slave open; keep waiting
                continue
            buf += data
            while (nl := buf.find(b"\n")) >= 0:
                line, buf = bytes(buf[:nl]), buf[nl + 1 :]
                if overlong:
                    overlong = False
                    self._answer(
                        master, None, p.ErrorReply(p.ErrorCode.LINE_TOO_LONG, "request line too long")
                    )
                else:
                    self._on_line(master, line)
            if len(buf) > 4 * p.MAX_REQUEST_CHARS:
                buf.clear()
                overlong = True

    def _timeout(self) -> float:
        now = self._now()
        with self._state:
            due = [now + _POLL_S]
            nxt = self._core.next_pulse_us()
            if nxt is not None:  # a hair late, so that the pulse's box time has surely come
                due.append(self._clock.host_s(nxt) + 2e-6)
            if self._later:
                due.append(self._later[0][0])
        return max(0.0, min(due) - now)

    def _discard_due(self) -> None:
        """Pulses keep rising while unplugged; their reports go nowhere."""
        with self._state:
            self._core.take_due(self._clock.box_us(self._now()))

    def _flush_due(self, master: int) -> None:
        now = self._now()
        with self._state:
            reports = self._core.take_due(self._clock.box_us(now))
            later: list[bytes] = []
            while self._later and self._later[0][0] <= now:
                later.append(heapq.heappop(self._later)[2])
        for r in reports:
            with self._state:
                if self._drop > 0:
                    self._drop -= 1
                    continue
            self._write(master, p.format_report(r), report=True)
        for line in later:
            self._write(master, line)

    def _on_line(self, master: int, raw: bytes) -> None:
        self.lines_received += 1
        self._flush_due(master)  # every report of a pulse that has risen goes out before any reply
        try:
            req = p.parse_request(raw.decode("ascii"))
        except UnicodeDecodeError:
            self._answer(master, None, p.ErrorReply(p.ErrorCode.BAD_LINE, "non-ASCII bytes in request"))
            return
        except p.ProtocolError as e:
            self._answer(master, e.seq, p.ErrorReply(e.code, e.message))
            return
        if req is None:
            return
        with self._state:
            now_us = self._clock.box_us(self._now())
            reply = self._core.handle(req.command, now_us)
            self._update_schedule(reply)
        self._answer(master, req.seq, reply)

    def _update_schedule(self, reply: p.Reply) -> None:
        if isinstance(reply, p.StartReply):
            self._schedule = PulseSchedule(reply.start_us, reply.period_ns, reply.width_us, self._clock)
        elif isinstance(reply, p.StopReply) and self._schedule is not None:
            s = self._schedule
            self._schedule = PulseSchedule(s.start_us, s.period_ns, s.width_us, s.clock, reply.pulses)

    def _answer(self, master: int, seq: int | None, reply: p.Reply) -> None:
        line = p.format_reply(reply, seq)
        delay = self.delay_replies_s
        if delay > 0:
            with self._state:
                self._order += 1
                heapq.heappush(self._later, (self._now() + delay, self._order, line))
            return
        self._write(master, line)

    def _write(self, master: int, line: bytes, *, report: bool = False) -> None:
        with self._state:
            if self._garble > 0:
                self._garble -= 1
                line = self._corrupt(line)
            lost = self._lost_reports
        if report and lost:
            try:
                os.write(master, p.format_report(p.EventReport("OVERRUN", (str(lost),))))
                with self._state:
                    self._lost_reports = 0
            except OSError:
                pass
        try:
            os.write(master, line)
        except BlockingIOError:  # the host is not reading: the pty buffer is full
            if report:
                with self._state:
                    self._core.overruns += 1
                    self._lost_reports += 1
        except OSError as e:
            log.debug("emulator write failed: %s", e)

    def _corrupt(self, line: bytes) -> bytes:
        """A line no strict parser accepts: a non-ASCII byte inside, sometimes cut short as well."""
        body = bytearray(line.rstrip(b"\n"))
        body.insert(self._rng.randrange(len(body) + 1), 0xFF)
        if self._rng.random() < 0.5 and len(body) > 3:
            body = body[: self._rng.randrange(2, len(body))] + b"\xfe?"
        return bytes(body) + b"\n"
