"""Driver for the rigcap trigger box over a serial port: commands, pulse reports, clock pairing, loss and reconnect.

The protocol is in docs/trigger-box.md (and ``rig.sync.protocol``). A reader thread owns the port's input: it
matches sequenced replies to the requests waiting for them, turns ``P`` reports into ``Pulse`` objects (host time
stamped with ``time.monotonic()`` when the line arrives) for the ``on_pulse`` callback, and notices a lost port
(read error, EOF, unplugged device), which it reports once through ``on_lost``.

``pair_clock()`` maps box time to host monotonic time: round-trip ``TIME?`` exchanges, the fastest of them kept
(their midpoint is closest to the box's reading), and a least-squares line (offset + drift) through every kept
sample of the last few minutes; drift is only fitted once the samples span ``min_drift_span_s``.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import TYPE_CHECKING, TypeVar

import numpy as np
import serial

from rig.errors import DeviceError
from rig.sync import protocol as p
from rig.sync.emulator import TriggerBoxEmulator

if TYPE_CHECKING:
    from rig.config import TriggerBoxConfig

log = logging.getLogger(__name__)

DEFAULT_TIMEOUT_S = 0.5
SIM_PORT = "sim"
_READ_POLL_S = 0.05
_HINT = "is the trigger box plugged in and running rigcap firmware? `rig doctor` checks it"

R = TypeVar("R", bound=p.Reply)


# --- errors ------------------------------------------------------------------------------------------------


class TriggerBoxError(DeviceError):
    """The trigger box misbehaved or is unavailable; ``port`` says which one."""

    def __init__(self, message: str, *, port: str | None = None) -> None:
        super().__init__(message)
        self.port = port


class TriggerBoxTimeout(TriggerBoxError):
    """The box did not answer a request in time."""


class TriggerBoxLost(TriggerBoxError):
    """The port went away (unplugged, powered off, read error); ``reconnect()`` may bring it back."""


class TriggerBoxIncompatible(TriggerBoxError):
    """The device is not a rigcap trigger box, or speaks no protocol version this driver speaks."""


class TriggerBoxCommandError(TriggerBoxError):
    """The box answered ``ERR <code> <message>``."""

    def __init__(self, command: str, code: str, box_message: str, *, port: str | None = None) -> None:
        super().__init__(f"trigger box on {port} refused {command!r}: {code} {box_message}", port=port)
        self.command = command
        self.code = code
        self.box_message = box_message


# --- messages ----------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Pulse:
    """Pulse ``index`` (from 0 at START) rose at ``box_time_us``; its report reached the host at ``host_time_s``
    (``time.monotonic()``, so it includes the link latency; ``TriggerBox.pulse_time_host_s`` does not)."""

    index: int
    box_time_us: int
    host_time_s: float


@dataclass(frozen=True, slots=True)
class BoxIdentity:
    model: str
    firmware: str
    serial: str
    protocol: int  # the protocol version in use on this connection


@dataclass(frozen=True, slots=True)
class RunSchedule:
    """A pulse train: pulse ``k`` rises at box time ``start_us + floor(k * period_ns / 1000)``."""

    start_us: int
    period_ns: int
    width_us: int

    @property
    def rate_hz(self) -> float:
        return 1e9 / self.period_ns

    def box_time_us(self, index: int) -> int:
        return p.pulse_box_time_us(self.start_us, self.period_ns, index)


@dataclass(frozen=True, slots=True)
class ClockSample:
    """One ``TIME?`` exchange: host monotonic times around it, and what the box clock read."""

    send_s: float
    recv_s: float
    box_time_us: int

    @property
    def rtt_s(self) -> float:
        return self.recv_s - self.send_s

    @property
    def mid_s(self) -> float:
        return 0.5 * (self.send_s + self.recv_s)


@dataclass(frozen=True, slots=True)
class ClockFit:
    """Box time to host monotonic time: ``host_s = host_ref_s + host_s_per_box_s * (box_us - box_ref_us) * 1e-6``.

    ``drift_ppm`` is how fast the box clock runs against the host's (+ = box fast); ``residual_us`` the RMS
    distance of the kept samples from the line; ``drift_fitted`` False means the samples spanned too little time
    and the drift was held at its previous value (0 at first).
    """

    box_ref_us: int
    host_ref_s: float
    host_s_per_box_s: float
    drift_ppm: float
    residual_us: float
    samples: int
    min_rtt_us: float
    span_s: float
    drift_fitted: bool

    def box_to_host_s(self, box_us: int) -> float:
        return self.host_ref_s + self.host_s_per_box_s * (box_us - self.box_ref_us) * 1e-6

    def host_to_box_us(self, host_s: float) -> int:
        return self.box_ref_us + round((host_s - self.host_ref_s) / self.host_s_per_box_s * 1e6)


@dataclass(frozen=True, slots=True)
class LinkStats:
    """Counters of one TriggerBox's link since it was created."""

    pulses: int  # pulse reports delivered
    missed_reports: int  # pulses whose report never arrived (index gaps, or fewer reports than STOP counted)
    rejected_lines: int  # lines that failed to parse or disagreed with the pulse schedule
    unmatched_replies: int  # replies to no waiting request (late after a timeout, or unsequenced)
    overrun_events: int  # EV OVERRUN reports from the box


@dataclass(frozen=True, slots=True)
class Reconnected:
    port: str
    identity: BoxIdentity
    status: p.StatusReply
    box_rebooted: bool  # box clock restarted (or a different box): clock fit and schedule were dropped
    attempts: int


# --- clock fitting -----------------------------------------------------------------------------------------


def fastest(samples: Sequence[ClockSample], keep_fraction: float) -> list[ClockSample]:
    """The ``keep_fraction`` of the samples with the shortest round trips (at least one), in time order."""
    n = max(1, math.ceil(len(samples) * keep_fraction))
    kept = sorted(samples, key=lambda s: s.rtt_s)[:n]
    return sorted(kept, key=lambda s: s.send_s)


def fit_clock(
    samples: Sequence[ClockSample], *, min_drift_span_s: float = 1.0, prior_drift_ppm: float = 0.0
) -> ClockFit:
    """Least-squares line host_mid = a + b * box through the samples (drift held at ``prior_drift_ppm`` when
    they span less than ``min_drift_span_s`` of box time, or number fewer than 3)."""
    if not samples:
        raise ValueError("fit_clock needs at least one sample")
    box_ref = samples[0].box_time_us
    host_ref = samples[0].mid_s
    x = np.array([(s.box_time_us - box_ref) * 1e-6 for s in samples])
    y = np.array([s.mid_s - host_ref for s in samples])
    span = float(x.max() - x.min())
    fitted = len(samples) >= 3 and span >= min_drift_span_s
    if fitted:
        design = np.stack([np.ones_like(x), x], axis=1)
        (a, b), *_ = np.linalg.lstsq(design, y, rcond=None)
        a, b = float(a), float(b)
    else:
        b = 1.0 / (1.0 + prior_drift_ppm * 1e-6)
        a = float(np.mean(y - b * x))
    resid = y - (a + b * x)
    return ClockFit(
        box_ref_us=box_ref,
        host_ref_s=host_ref + a,
        host_s_per_box_s=b,
        drift_ppm=(1.0 / b - 1.0) * 1e6,
        residual_us=float(np.sqrt(np.mean(resid**2))) * 1e6,
        samples=len(samples),
        min_rtt_us=min(s.rtt_s for s in samples) * 1e6,
        span_s=span,
        drift_fitted=fitted,
    )


# --- the driver --------------------------------------------------------------------------------------------


class _Pending:
    """A request waiting for its reply (filled in by the reader thread)."""

    __slots__ = ("command", "done", "error", "recv_s", "reply")

    def __init__(self, command: p.Command) -> None:
        self.command = command
        self.done = threading.Event()
        self.reply: p.Reply | None = None
        self.recv_s = 0.0
        self.error: TriggerBoxError | None = None


class _Throttle:
    """At most one log message per ``period_s`` per key (per-pulse problems must not flood the log)."""

    def __init__(self, period_s: float = 5.0) -> None:
        self.period_s = period_s
        self._last: dict[str, float] = {}
        self._lock = threading.Lock()

    def __call__(self, key: str) -> bool:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(key, -math.inf) < self.period_s:
                return False
            self._last[key] = now
            return True


class TriggerBox:
    """A rigcap trigger box on a serial port. Use as a context manager, or ``open()`` / ``close()``.

    Callbacks run on the reader thread: keep them short (hand work to a queue). ``on_pulse`` gets every pulse
    report; ``on_lost`` gets the TriggerBoxLost once when the port goes away; ``on_event`` gets ``EV`` reports.
    """

    def __init__(
        self,
        port: str,
        baud: int = p.DEFAULT_BAUD,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        *,
        on_pulse: Callable[[Pulse], None] | None = None,
        on_lost: Callable[[TriggerBoxLost], None] | None = None,
        on_event: Callable[[p.EventReport], None] | None = None,
        schedule_tolerance_us: int = 100,
        clock_window_s: float = 300.0,
        min_drift_span_s: float = 1.0,
    ) -> None:
        if port == SIM_PORT:
            raise TriggerBoxError("port 'sim' names the built-in emulator: use TriggerBox.from_config()")
        self.port = port
        self.baud = baud
        self.timeout_s = timeout_s
        self.on_pulse = on_pulse
        self.on_lost = on_lost
        self.on_event = on_event
        self.schedule_tolerance_us = schedule_tolerance_us
        self.clock_window_s = clock_window_s
        self.min_drift_span_s = min_drift_span_s
        self.emulator: TriggerBoxEmulator | None = None  # set when this box *is* the built-in emulator
        self._lock = threading.Lock()  # everything below that the reader thread touches
        self._write_lock = threading.Lock()
        self._ser: serial.Serial | None = None
        self._reader: threading.Thread | None = None
        self._reader_stop = threading.Event()
        self._connected = False
        self._lost: TriggerBoxLost | None = None
        self._seq = 0
        self._pending: dict[int, _Pending] = {}
        self._identity: BoxIdentity | None = None
        self._schedule: RunSchedule | None = None
        self._running = False
        self._next_index = 0
        self._last_box_us = -1
        self._samples: deque[ClockSample] = deque(maxlen=4096)
        self._fit: ClockFit | None = None
        self._last_rtts_us: tuple[float, ...] = ()
        self._stats = {"pulses": 0, "missed": 0, "rejected": 0, "unmatched": 0, "overruns": 0}
        self._throttle = _Throttle()

    @classmethod
    def from_config(cls, config: TriggerBoxConfig, *, timeout_s: float = DEFAULT_TIMEOUT_S) -> TriggerBox:
        """A (not yet opened) TriggerBox for a rig config; ``port: sim`` starts a built-in emulator it owns."""
        if config.port != SIM_PORT:
            return cls(config.port, config.baud, timeout_s)
        emulator = TriggerBoxEmulator()
        box = cls(emulator.start(), config.baud, timeout_s)
        box.emulator = emulator
        return box

    # --- lifecycle -------------------------------------------------------------------------------------------

    def open(self) -> TriggerBox:
        """Open the port, negotiate the protocol version, identify the box and read its status."""
        if self._ser is not None:
            return self
        self._open_port()
        try:
            self._handshake()
        except BaseException:
            self._close_port()
            raise
        return self

    def close(self) -> None:
        """Stop the reader, close the port (and an owned emulator); idempotent, callable from callbacks."""
        self._close_port()
        if self.emulator is not None:
            self.emulator.close()
            self.emulator = None

    def __enter__(self) -> TriggerBox:
        return self.open()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    @property
    def connected(self) -> bool:
        """True while the port is open and has not been lost."""
        return self._connected

    @property
    def identity(self) -> BoxIdentity | None:
        return self._identity

    @property
    def schedule(self) -> RunSchedule | None:
        """The current (or last) run's pulse schedule, as the box reported it."""
        with self._lock:
            return self._schedule

    @property
    def running(self) -> bool:
        with self._lock:
            return self._running

    @property
    def clock_fit(self) -> ClockFit | None:
        return self._fit

    @property
    def last_round_trips_us(self) -> tuple[float, ...]:
        """Round trips of the last ``pair_clock`` burst, microseconds."""
        return self._last_rtts_us

    @property
    def stats(self) -> LinkStats:
        with self._lock:
            s = dict(self._stats)
        return LinkStats(s["pulses"], s["missed"], s["rejected"], s["unmatched"], s["overruns"])

    # --- commands --------------------------------------------------------------------------------------------

    def identify(self) -> BoxIdentity:
        reply = self._ask(p.IdQuery(), p.IdReply)
        protocol = self._identity.protocol if self._identity else p.PROTOCOL_VERSION
        self._identity = BoxIdentity(reply.model, reply.firmware, reply.serial, protocol)
        return self._identity

    def set_rate(self, hz: float) -> float:
        """Set the pulse rate (while stopped); returns the effective rate (the period is whole nanoseconds)."""
        if not (math.isfinite(hz) and hz > 0):
            raise TriggerBoxError(f"trigger rate must be a positive number of Hz, got {hz}", port=self.port)
        return self._ask(p.RateSet(p.rate_uhz(hz)), p.RateReply).rate_hz

    def set_pulse_width(self, width_us: int) -> int:
        return self._ask(p.WidthSet(int(width_us)), p.WidthReply).width_us

    def start(self, at_box_us: int | None = None) -> RunSchedule:
        """Start the pulse train (pulse 0 a few ms from now, or at box time ``at_box_us``); returns its schedule."""
        reply = self._ask(p.Start(at_box_us), p.StartReply)
        return RunSchedule(reply.start_us, reply.period_ns, reply.width_us)

    def stop(self) -> p.StopReply:
        """Stop the pulse train; every report of the run has arrived when this returns."""
        return self._ask(p.Stop(), p.StopReply)

    def status(self) -> p.StatusReply:
        return self._ask(p.StatusQuery(), p.StatusReply)

    def box_time_us(self) -> int:
        return self._ask(p.TimeQuery(), p.TimeReply).time_us

    # --- clock pairing ---------------------------------------------------------------------------------------

    def pair_clock(self, n: int = 20, *, spacing_s: float = 0.0, keep_fraction: float = 0.5) -> ClockFit:
        """``n`` TIME? round trips (``spacing_s`` apart); the fastest ``keep_fraction`` join the history of the
        last ``clock_window_s`` seconds, and the box-to-host line is refitted through all of it."""
        if n < 1:
            raise ValueError("pair_clock needs n >= 1")
        burst: list[ClockSample] = []
        for i in range(n):
            reply, send_s, recv_s = self._exchange(p.TimeQuery(), p.TimeReply)
            burst.append(ClockSample(send_s, recv_s, reply.time_us))
            if spacing_s > 0 and i + 1 < n:
                time.sleep(spacing_s)
        self._last_rtts_us = tuple(s.rtt_s * 1e6 for s in burst)
        with self._lock:
            self._samples.extend(fastest(burst, keep_fraction))
            newest = self._samples[-1].mid_s
            while self._samples and self._samples[0].mid_s < newest - self.clock_window_s:
                self._samples.popleft()
            samples = list(self._samples)
        prior = self._fit.drift_ppm if self._fit is not None else 0.0
        self._fit = fit_clock(samples, min_drift_span_s=self.min_drift_span_s, prior_drift_ppm=prior)
        log.debug(
            "clock fit on %s: drift %.1f ppm, residual %.0f us over %d samples",
            self.port, self._fit.drift_ppm, self._fit.residual_us, self._fit.samples,
        )  # fmt: skip
        return self._fit

    def box_to_host_s(self, box_us: int) -> float:
        """Host monotonic time of a box time, through the clock fit."""
        if self._fit is None:
            raise TriggerBoxError("trigger-box clock not paired yet: call pair_clock() first", port=self.port)
        return self._fit.box_to_host_s(box_us)

    def pulse_time_host_s(self, index: int) -> float:
        """Host monotonic time at which pulse ``index`` of the current run rose (also for future pulses)."""
        schedule = self.schedule
        if schedule is None:
            raise TriggerBoxError(
                "no pulse train started on the trigger box: call start() first", port=self.port
            )
        return self.box_to_host_s(schedule.box_time_us(index))

    # --- loss and reconnect -----------------------------------------------------------------------------------

    def reconnect(
        self,
        port: str | None = None,
        *,
        max_wait_s: float = 10.0,
        backoff_s: float = 0.1,
        max_backoff_s: float = 2.0,
    ) -> Reconnected:
        """Reopen the box (on ``port`` if given: a box may come back under another name), retrying with
        exponential backoff for up to ``max_wait_s``. A rebooted or different box drops clock fit and schedule."""
        if port is not None:
            self.port = port
        self._close_port()
        deadline = time.monotonic() + max_wait_s
        delay, attempts = backoff_s, 0
        while True:
            attempts += 1
            if port is None and self.emulator is not None and self.emulator.path is not None:
                self.port = self.emulator.path  # the built-in box comes back on a new pty
            try:
                self._open_port()
                identity, status, rebooted = self._handshake()
                log.info("trigger box back on %s after %d attempt(s)", self.port, attempts)
                return Reconnected(self.port, identity, status, rebooted, attempts)
            except TriggerBoxError as e:
                self._close_port()
                if time.monotonic() + delay > deadline:
                    self._lost = TriggerBoxLost(
                        f"trigger box did not come back on {self.port} within {max_wait_s:g} s "
                        f"({attempts} attempts; last: {e}); {_HINT}",
                        port=self.port,
                    )
                    raise self._lost from e
                log.debug("reconnect attempt %d on %s failed: %s", attempts, self.port, e)
                time.sleep(delay)
                delay = min(2 * delay, max_backoff_s)

    # --- internals: port -------------------------------------------------------------------------------------

    def _open_port(self) -> None:
        try:
            ser = serial.Serial(
                self.port, self.baud, timeout=_READ_POLL_S, write_timeout=self.timeout_s, exclusive=True
            )
        except (serial.SerialException, OSError, ValueError) as e:
            text = str(e)
            hint = (
                "add your user to the 'dialout' group (then log in again)"
                if "Permission denied" in text or "Errno 13" in text
                else "check the cable and the port name (`ls /dev/serial/by-id/`); `rig doctor` checks it"
            )
            raise TriggerBoxError(
                f"cannot open trigger box port {self.port}: {text}; {hint}", port=self.port
            ) from e
        ser.reset_input_buffer()
        stop = threading.Event()
        with self._lock:
            self._ser, self._reader_stop = ser, stop
            self._connected, self._lost = True, None
        self._reader = threading.Thread(
            target=self._read_loop, args=(ser, stop), name=f"trigger-box-reader {self.port}", daemon=True
        )
        self._reader.start()

    def _close_port(self) -> None:
        with self._lock:
            ser, reader, stop = self._ser, self._reader, self._reader_stop
            self._ser, self._reader, self._connected = None, None, False
            pending = list(self._pending.values())
            self._pending.clear()
        stop.set()
        if ser is not None:
            with contextlib.suppress(serial.SerialException, OSError):
                ser.cancel_read()
        if reader is not None and reader is not threading.current_thread():
            reader.join(timeout=2.0)
            if reader.is_alive():
                log.error("trigger-box reader thread on %s did not stop", self.port)
        if ser is not None:
            with contextlib.suppress(serial.SerialException, OSError):
                ser.close()
        closed = TriggerBoxError(f"trigger box on {self.port} was closed", port=self.port)
        for pend in pending:
            pend.error = closed
            pend.done.set()

    def _handshake(self) -> tuple[BoxIdentity, p.StatusReply, bool]:
        previous, last_box_us = self._identity, self._last_box_us
        with (
            self._write_lock
        ):  # a lone LF ends any half line the box holds from before; it ignores blank lines
            self._write(b"\n")
        ident = self._ask(p.IdQuery(), p.IdReply)
        if ident.model != p.BOX_MODEL:
            raise TriggerBoxIncompatible(
                f"the device on {self.port} is not a rigcap trigger box (it says {ident.text()!r}): "
                "check the port, or flash firmware/trigger-box",
                port=self.port,
            )
        proto = self._ask(p.ProtoQuery(), p.ProtoReply)
        version = min(p.HOST_PROTOCOLS[1], proto.max_version)
        if version < max(p.HOST_PROTOCOLS[0], proto.min_version):
            raise TriggerBoxIncompatible(
                f"trigger box on {self.port} speaks protocol {proto.min_version}..{proto.max_version}, this "
                f"rigcap speaks {p.HOST_PROTOCOLS[0]}..{p.HOST_PROTOCOLS[1]}: update the "
                f"{'box firmware' if proto.max_version < p.HOST_PROTOCOLS[0] else 'rigcap software'}",
                port=self.port,
            )
        if proto.active != version:
            self._ask(p.ProtoSet(version), p.ProtoReply)
        self._identity = BoxIdentity(ident.model, ident.firmware, ident.serial, version)
        status, sent_s, recv_s = self._exchange(p.StatusQuery(), p.StatusReply)
        rebooted = previous is not None and (
            previous.serial != ident.serial
            or status.time_us < last_box_us
            or self._off_the_fit(status.time_us, 0.5 * (sent_s + recv_s))
        )
        if rebooted:
            log.warning("trigger box on %s restarted (or was swapped): clock pairing starts over", self.port)
            with self._lock:
                self._samples.clear()
                self._fit = None
                self._last_box_us = status.time_us
                if not status.running:
                    self._schedule = None
                    self._running = False
        return self._identity, status, rebooted

    def _off_the_fit(self, box_us: int, host_s: float) -> bool:
        """A box time far from what the clock fit predicts: the box restarted its clock while we were away
        (caught even when its new uptime already exceeds the old one)."""
        fit = self._fit
        if fit is None:
            return False
        elapsed_s = abs(host_s - fit.host_ref_s)
        allowed_us = 20_000 + 1e-3 * elapsed_s * 1e6  # link delay, plus 1000 ppm of unmodelled drift
        return abs(box_us - fit.host_to_box_us(host_s)) > allowed_us

    # --- internals: requests ---------------------------------------------------------------------------------

    def _check_usable(self) -> None:
        if self._lost is not None:
            raise self._lost
        if self._ser is None:
            raise TriggerBoxError(
                f"trigger box on {self.port} is not open: call open() first", port=self.port
            )

    def _write(self, data: bytes) -> None:
        ser = self._ser
        if ser is None:
            raise TriggerBoxError(f"trigger box on {self.port} is not open", port=self.port)
        try:
            ser.write(data)
        except serial.SerialTimeoutException as e:
            raise TriggerBoxTimeout(
                f"writing to the trigger box on {self.port} timed out after {self.timeout_s:g} s; {_HINT}",
                port=self.port,
            ) from e
        except (serial.SerialException, OSError) as e:
            raise self._mark_lost(e) from e

    def _exchange(self, command: p.Command, kind: type[R]) -> tuple[R, float, float]:
        """Send one request, wait for its reply: (reply, host time sent, host time the reply arrived)."""
        self._check_usable()
        pend = _Pending(command)
        with self._lock:
            self._seq = self._seq % p.MAX_SEQ + 1
            seq = self._seq
            self._pending[seq] = pend
        data = p.encode_request(command, seq)
        with self._write_lock:
            send_s = time.monotonic()
            try:
                self._write(data)
            except TriggerBoxError:
                with self._lock:
                    self._pending.pop(seq, None)
                raise
        if not pend.done.wait(self.timeout_s):
            with self._lock:
                self._pending.pop(seq, None)
            raise TriggerBoxTimeout(
                f"no reply from {self.port} in {self.timeout_s:g} s to {command.text()!r}: {_HINT}",
                port=self.port,
            )
        if pend.error is not None:
            raise pend.error
        reply = pend.reply
        if isinstance(reply, p.ErrorReply):
            raise TriggerBoxCommandError(command.text(), reply.code, reply.message, port=self.port)
        if not isinstance(reply, kind):
            raise TriggerBoxError(
                f"trigger box on {self.port} answered {command.text()!r} with {reply!r}: "
                "firmware and rigcap disagree on the protocol; update the firmware",
                port=self.port,
            )
        return reply, send_s, pend.recv_s

    def _ask(self, command: p.Command, kind: type[R]) -> R:
        return self._exchange(command, kind)[0]

    # --- internals: the reader thread ------------------------------------------------------------------------

    def _read_loop(self, ser: serial.Serial, stop: threading.Event) -> None:
        buf = bytearray()
        while not stop.is_set():
            try:
                chunk = ser.read(max(1, ser.in_waiting))
            except (serial.SerialException, OSError, TypeError) as e:  # TypeError: fd closed under pyserial
                if not stop.is_set():
                    self._mark_lost(e)
                return
            if not chunk:
                continue
            now = time.monotonic()
            buf += chunk
            while (nl := buf.find(b"\n")) >= 0:
                line = bytes(buf[:nl])
                del buf[: nl + 1]
                self._on_line(line, now)
            if len(buf) > 2 * p.MAX_BOX_LINE_CHARS:
                self._reject(bytes(buf[:60]), "line too long")
                buf.clear()

    def _mark_lost(self, exc: BaseException) -> TriggerBoxLost:
        """Record the loss (once), fail the waiting requests, tell ``on_lost``; returns the loss error."""
        with self._lock:
            if self._lost is not None:
                return self._lost
            lost = TriggerBoxLost(
                f"lost the trigger box on {self.port} ({exc}): check its USB cable and power, "
                "then reconnect (the daemon retries on its own)",
                port=self.port,
            )
            self._lost, self._connected = lost, False
            pending = list(self._pending.values())
            self._pending.clear()
        log.warning("%s", lost)
        for pend in pending:
            pend.error = lost
            pend.done.set()
        if self.on_lost is not None:
            try:
                self.on_lost(lost)
            except Exception:
                log.exception("trigger-box on_lost callback failed")
        return lost

    def _reject(self, raw: bytes, why: str) -> None:
        with self._lock:
            self._stats["rejected"] += 1
        if self._throttle("reject"):
            log.warning("trigger box on %s: rejected line %r (%s)", self.port, raw[:60], why)

    def _on_line(self, raw: bytes, now: float) -> None:
        try:
            msg = p.parse_box_line(raw)
        except p.ProtocolError as e:
            self._reject(raw, e.message)
            return
        if isinstance(msg, p.PulseReport):
            self._on_pulse_report(msg, now)
        elif isinstance(msg, p.EventReport):
            self._on_event(msg)
        else:
            self._on_reply(msg, now)

    def _on_reply(self, msg: p.ReplyLine, now: float) -> None:
        with self._lock:
            pend = self._pending.pop(msg.seq, None) if msg.seq is not None else None
            if pend is None:
                self._stats["unmatched"] += 1
            else:
                self._apply(msg.reply)
        if pend is None:
            log.debug("trigger box on %s: reply to no waiting request: %s", self.port, msg)
            return
        pend.reply, pend.recv_s = msg.reply, now
        pend.done.set()

    def _apply(self, reply: p.Reply) -> None:
        """State changes a reply implies, made on the reader thread before any later line is read (so the
        first pulse report of a run always meets its schedule). Called with ``_lock`` held."""
        if isinstance(reply, p.StartReply):
            self._schedule = RunSchedule(reply.start_us, reply.period_ns, reply.width_us)
            self._running, self._next_index = True, 0
        elif isinstance(reply, p.StopReply):
            self._running = False
            if reply.pulses > self._next_index:
                self._stats["missed"] += reply.pulses - self._next_index
                self._next_index = reply.pulses
        elif isinstance(reply, p.StatusReply):
            self._last_box_us = max(self._last_box_us, reply.time_us)
            self._running = reply.running
            s = self._schedule
            if reply.running and (
                s is None or (s.start_us, s.period_ns) != (reply.start_us, reply.period_ns)
            ):
                self._schedule = RunSchedule(reply.start_us, reply.period_ns, reply.width_us)
                self._next_index = reply.pulses  # reports from here on; earlier ones were never ours
        elif isinstance(reply, p.TimeReply):
            self._last_box_us = max(self._last_box_us, reply.time_us)

    def _on_pulse_report(self, rep: p.PulseReport, now: float) -> None:
        with self._lock:
            s = self._schedule
            if s is not None and abs(rep.box_time_us - s.box_time_us(rep.index)) > self.schedule_tolerance_us:
                why = f"pulse {rep.index} at {rep.box_time_us} us is off its schedule ({s.box_time_us(rep.index)} us)"
                pulse = None
            elif rep.index < self._next_index:
                why = f"pulse {rep.index} repeats or goes back (expected {self._next_index})"
                pulse = None
            else:
                gap = rep.index - self._next_index
                self._stats["missed"] += gap
                self._stats["pulses"] += 1
                self._next_index = rep.index + 1
                self._last_box_us = max(self._last_box_us, rep.box_time_us)
                pulse = Pulse(rep.index, rep.box_time_us, now)
                why = f"{gap} pulse report(s) missing before pulse {rep.index}" if gap else ""
        if pulse is None:
            self._reject(rep.text().encode(), why)
            return
        if why and self._throttle("gap"):
            log.warning("trigger box on %s: %s", self.port, why)
        if self.on_pulse is not None:
            try:
                self.on_pulse(pulse)
            except Exception:
                log.exception("trigger-box on_pulse callback failed")

    def _on_event(self, ev: p.EventReport) -> None:
        if ev.name == "OVERRUN":
            with self._lock:
                self._stats["overruns"] += 1
            if self._throttle("overrun"):
                log.warning(
                    "trigger box on %s could not send %s pulse report(s)", self.port, " ".join(ev.args)
                )
        else:
            log.debug("trigger box on %s: event %s", self.port, ev.text())
        if self.on_event is not None:
            try:
                self.on_event(ev)
            except Exception:
                log.exception("trigger-box on_event callback failed")


# --- rig doctor --------------------------------------------------------------------------------------------


def probe(
    port: str, *, baud: int = p.DEFAULT_BAUD, timeout_s: float = DEFAULT_TIMEOUT_S, pairs: int = 10
) -> dict[str, object]:
    """What ``rig doctor`` shows about a trigger box; never raises for a device problem (see ``error``)."""
    result: dict[str, object] = {
        "port": port,
        "reachable": False,
        "id": None,
        "model": None,
        "firmware": None,
        "serial": None,
        "protocol": None,
        "running": None,
        "round_trip_ms": None,
        "round_trip_median_ms": None,
        "clock_residual_us": None,
        "error": None,
    }
    try:
        if port == SIM_PORT:
            from rig.config import TriggerBoxConfig

            box = TriggerBox.from_config(TriggerBoxConfig(port=SIM_PORT, baud=baud), timeout_s=timeout_s)
        else:
            box = TriggerBox(port, baud, timeout_s)
        with box:
            ident = box.identify()
            result.update(reachable=True, model=ident.model, firmware=ident.firmware, serial=ident.serial)
            result["id"] = f"{ident.model} {ident.firmware} {ident.serial}"
            result.update(protocol=ident.protocol, running=box.running)
            fit = box.pair_clock(n=pairs)
            rtts = sorted(box.last_round_trips_us)
            result.update(
                round_trip_ms=rtts[0] / 1e3,
                round_trip_median_ms=rtts[len(rtts) // 2] / 1e3,
                clock_residual_us=fit.residual_us,
            )
    except TriggerBoxError as e:
        result["error"] = str(e)
    return result
