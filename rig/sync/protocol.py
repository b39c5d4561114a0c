"""The rigcap trigger-box line protocol (version 1): messages as frozen dataclasses, pure parse/format functions.

No I/O here: the driver (``rig.sync.triggerbox``), the emulator (``rig.sync.emulator``) and the firmware's
documentation (``docs/trigger-box.md``, the normative text) share these definitions. In short:

- ASCII lines ending in LF (a CR before it is ignored), 115200 8N1 by default.
- Host to box: ``[#<seq> ]<COMMAND> [args]``; the box answers a sequenced request with one line starting with the
  same ``#<seq>``. Async lines (``P <index> <box_time_us>`` pulse reports, ``EV <NAME> ...`` events) never start
  with ``#``, so a host that always sends a sequence number tells replies from reports by the first character.
- Box time: unsigned microseconds on the box's free-running clock; pulse ``k`` of a run started at ``start_us``
  with period ``period_ns`` rises at ``start_us + floor(k * period_ns / 1000)``, exactly.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import StrEnum
from typing import ClassVar

PROTOCOL_VERSION = 1
HOST_PROTOCOLS = (1, 1)  # (min, max) protocol versions this host library speaks
BOX_MODEL = "rigcap-trigger-box"
DEFAULT_BAUD = 115200

MAX_REQUEST_CHARS = 80  # a longer request line is answered with ERR LINE_TOO_LONG
MAX_BOX_LINE_CHARS = 200  # the box never writes a longer line
MAX_SEQ = 65535

MIN_RATE_UHZ = 100_000  # 0.1 Hz
MAX_RATE_UHZ = 500_000_000  # 500 Hz
MIN_WIDTH_US = 10
MAX_WIDTH_US = 10_000
DEFAULT_RATE_UHZ = 30_000_000
DEFAULT_WIDTH_US = 1000
START_LEAD_US = 2000  # a plain START puts pulse 0 this long after the command is handled
MIN_START_AHEAD_US = 1000  # START AT must be at least this far in the future ...
MAX_START_AHEAD_US = 60_000_000  # ... and at most this far

_UINT = re.compile(r"[0-9]{1,20}")
_RATE = re.compile(r"([0-9]{1,4})(?:\.([0-9]{0,6}))?")
_SEQ = re.compile(r"#([0-9]{1,5})")


class ErrorCode(StrEnum):
    """The code word of an ``ERR <code> <message>`` reply."""

    UNKNOWN_COMMAND = "UNKNOWN_COMMAND"  # the command word is not one the box knows
    BAD_ARGUMENT = "BAD_ARGUMENT"  # wrong number of arguments, or one that is not a well-formed number
    OUT_OF_RANGE = "OUT_OF_RANGE"  # a well-formed value outside the box's limits
    NOT_RUNNING = "NOT_RUNNING"  # STOP while no pulse train is running
    BUSY = "BUSY"  # START, RATE, WIDTH or PROTO while a pulse train is running
    UNSUPPORTED_VERSION = "UNSUPPORTED_VERSION"  # PROTO <n> for a version the box does not speak
    LINE_TOO_LONG = "LINE_TOO_LONG"  # request line longer than MAX_REQUEST_CHARS
    BAD_LINE = "BAD_LINE"  # non-ASCII or control bytes, or a malformed #<seq>
    INTERNAL = "INTERNAL"  # the box hit a fault of its own


class ProtocolError(ValueError):
    """A line that does not follow the protocol. ``code`` is what a box answers; ``seq`` the request's, if read."""

    def __init__(self, code: ErrorCode, message: str, seq: int | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.seq = seq


# --- numbers -----------------------------------------------------------------------------------------------


def parse_uint(text: str, what: str = "value") -> int:
    """A decimal unsigned integer below 2**64 (digits only: no sign, no spaces)."""
    if not _UINT.fullmatch(text) or int(text) >= 1 << 64:
        raise ProtocolError(ErrorCode.BAD_ARGUMENT, f"{what} must be an unsigned integer, got {text!r}")
    return int(text)


def parse_rate_uhz(text: str) -> int:
    """A rate in Hz written as decimal digits with at most 6 fractional digits, as integer micro-hertz."""
    m = _RATE.fullmatch(text)
    if m is None:
        raise ProtocolError(
            ErrorCode.BAD_ARGUMENT, f"rate must be decimal Hz with at most 6 decimals, got {text!r}"
        )
    frac = (m.group(2) or "").ljust(6, "0")
    return int(m.group(1)) * 1_000_000 + int(frac)


def rate_uhz(hz: float) -> int:
    """Hz as integer micro-hertz (what a RATE command carries)."""
    return round(hz * 1_000_000)


def format_rate(uhz: int) -> str:
    return f"{uhz // 1_000_000}.{uhz % 1_000_000:06d}"


def period_ns_for_rate(uhz: int) -> int:
    """The pulse period the box uses for a rate: 1e15 / rate_uHz nanoseconds, rounded half up."""
    return (10**15 + uhz // 2) // uhz


def rate_uhz_for_period(period_ns: int) -> int:
    """The effective rate of a period, micro-hertz rounded half up (what RATE and STATUS report)."""
    return (10**15 + period_ns // 2) // period_ns


def pulse_box_time_us(start_us: int, period_ns: int, index: int) -> int:
    """Box time of pulse ``index`` of a run: ``start_us + floor(index * period_ns / 1000)``."""
    return start_us + (index * period_ns) // 1000


# --- host to box: requests ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class IdQuery:
    keyword: ClassVar[str] = "ID?"

    def text(self) -> str:
        return self.keyword


@dataclass(frozen=True, slots=True)
class ProtoQuery:
    keyword: ClassVar[str] = "PROTO?"

    def text(self) -> str:
        return self.keyword


@dataclass(frozen=True, slots=True)
class ProtoSet:
    keyword: ClassVar[str] = "PROTO"
    version: int

    def text(self) -> str:
        return f"PROTO {self.version}"


@dataclass(frozen=True, slots=True)
class RateSet:
    keyword: ClassVar[str] = "RATE"
    rate_uhz: int

    def text(self) -> str:
        return f"RATE {format_rate(self.rate_uhz)}"


@dataclass(frozen=True, slots=True)
class WidthSet:
    keyword: ClassVar[str] = "WIDTH"
    width_us: int

    def text(self) -> str:
        return f"WIDTH {self.width_us}"


@dataclass(frozen=True, slots=True)
class Start:
    keyword: ClassVar[str] = "START"
    at_us: int | None = None  # box time of pulse 0; None: START_LEAD_US from now

    def text(self) -> str:
        return "START" if self.at_us is None else f"START AT {self.at_us}"


@dataclass(frozen=True, slots=True)
class Stop:
    keyword: ClassVar[str] = "STOP"

    def text(self) -> str:
        return self.keyword


@dataclass(frozen=True, slots=True)
class StatusQuery:
    keyword: ClassVar[str] = "STATUS?"

    def text(self) -> str:
        return self.keyword


@dataclass(frozen=True, slots=True)
class TimeQuery:
    keyword: ClassVar[str] = "TIME?"

    def text(self) -> str:
        return self.keyword


Command = IdQuery | ProtoQuery | ProtoSet | RateSet | WidthSet | Start | Stop | StatusQuery | TimeQuery


@dataclass(frozen=True, slots=True)
class Request:
    """One parsed request line: its sequence number (None if the sender gave none) and command."""

    seq: int | None
    command: Command


def encode_request(command: Command, seq: int | None) -> bytes:
    """The bytes of a request line, LF-terminated."""
    if seq is not None and not 0 <= seq <= MAX_SEQ:
        raise ValueError(f"sequence number {seq} outside 0..{MAX_SEQ}")
    prefix = "" if seq is None else f"#{seq} "
    return f"{prefix}{command.text()}\n".encode("ascii")


def _printable(line: str) -> bool:
    return all(" " <= c <= "~" or c == "\t" for c in line)


def parse_request(line: str) -> Request | None:
    """A request line as the box reads it (without its LF); None for a blank line, which the box ignores.

    Command words are case-insensitive and tokens may be separated by runs of spaces or tabs (people type at
    boxes). Raises ProtocolError with the code the box answers and, when it could be read, the request's seq.
    """
    line = line.removesuffix("\r")
    if len(line) > MAX_REQUEST_CHARS:
        raise ProtocolError(ErrorCode.LINE_TOO_LONG, f"request longer than {MAX_REQUEST_CHARS} characters")
    if not _printable(line):
        raise ProtocolError(ErrorCode.BAD_LINE, "request has non-ASCII or control characters")
    tokens = line.split()
    if not tokens:
        return None
    seq: int | None = None
    if tokens[0].startswith("#"):
        m = _SEQ.fullmatch(tokens[0])
        if m is None or int(m.group(1)) > MAX_SEQ:
            raise ProtocolError(ErrorCode.BAD_LINE, f"sequence must be #0..#{MAX_SEQ}, got {tokens[0]!r}")
        seq = int(m.group(1))
        tokens = tokens[1:]
        if not tokens:
            raise ProtocolError(ErrorCode.BAD_LINE, "sequence number without a command", seq)
    word, args = tokens[0].upper(), tokens[1:]
    try:
        return Request(seq, _parse_command(word, args))
    except ProtocolError as e:
        raise ProtocolError(e.code, e.message, seq) from None


def _nargs(word: str, args: list[str], n: int) -> None:
    if len(args) != n:
        raise ProtocolError(ErrorCode.BAD_ARGUMENT, f"{word} takes {n} argument(s), got {len(args)}")


def _parse_command(word: str, args: list[str]) -> Command:
    simple: dict[str, Command] = {
        "ID?": IdQuery(),
        "PROTO?": ProtoQuery(),
        "STOP": Stop(),
        "STATUS?": StatusQuery(),
        "TIME?": TimeQuery(),
    }
    if word in simple:
        _nargs(word, args, 0)
        return simple[word]
    if word == "PROTO":
        _nargs(word, args, 1)
        return ProtoSet(parse_uint(args[0], "protocol version"))
    if word == "RATE":
        _nargs(word, args, 1)
        return RateSet(parse_rate_uhz(args[0]))
    if word == "WIDTH":
        _nargs(word, args, 1)
        return WidthSet(parse_uint(args[0], "pulse width"))
    if word == "START":
        if not args:
            return Start()
        if len(args) == 2 and args[0].upper() == "AT":
            return Start(parse_uint(args[1], "start time"))
        raise ProtocolError(ErrorCode.BAD_ARGUMENT, "START takes no argument or AT <box_time_us>")
    raise ProtocolError(ErrorCode.UNKNOWN_COMMAND, f"unknown command {word[:16]!r}")


# --- box to host: replies and async reports -----------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class IdReply:
    """``ID <model> <firmware> <serial>``: what the box is."""

    model: str
    firmware: str
    serial: str

    def text(self) -> str:
        return f"ID {self.model} {self.firmware} {self.serial}"


@dataclass(frozen=True, slots=True)
class ProtoReply:
    """``PROTO <active> <min> <max>``: the version in use and the range the box speaks."""

    active: int
    min_version: int
    max_version: int

    def text(self) -> str:
        return f"PROTO {self.active} {self.min_version} {self.max_version}"


@dataclass(frozen=True, slots=True)
class RateReply:
    """``RATE <effective_hz> <period_ns>``: the rate as realised (period in whole nanoseconds)."""

    rate_uhz: int
    period_ns: int

    @property
    def rate_hz(self) -> float:
        return self.rate_uhz / 1e6

    def text(self) -> str:
        return f"RATE {format_rate(self.rate_uhz)} {self.period_ns}"


@dataclass(frozen=True, slots=True)
class WidthReply:
    """``WIDTH <us>``."""

    width_us: int

    def text(self) -> str:
        return f"WIDTH {self.width_us}"


@dataclass(frozen=True, slots=True)
class StartReply:
    """``START <start_us> <period_ns> <width_us>``: the schedule of the run just started (pulse 0 at start_us)."""

    start_us: int
    period_ns: int
    width_us: int

    def text(self) -> str:
        return f"START {self.start_us} {self.period_ns} {self.width_us}"


@dataclass(frozen=True, slots=True)
class StopReply:
    """``STOP <pulses> <box_time_us>``: pulses emitted in the run, box time when it stopped."""

    pulses: int
    time_us: int

    def text(self) -> str:
        return f"STOP {self.pulses} {self.time_us}"


@dataclass(frozen=True, slots=True)
class StatusReply:
    """``STATUS running=<0|1> rate=<hz> period_ns=<n> width_us=<n> pulses=<n> start_us=<n> time_us=<n> ...``.

    Then ``overruns=<n> late=<n>`` (optional: 0 when absent).

    ``pulses`` and ``start_us`` describe the current run, or the last one once stopped (0 before any).
    Unknown ``key=value`` fields from a newer box are kept in ``extra``.
    """

    running: bool
    rate_uhz: int
    period_ns: int
    width_us: int
    pulses: int
    start_us: int
    time_us: int
    overruns: int = 0  # pulse reports the box could not send (its queue was full)
    late: int = 0  # edges of this run the box could not place on schedule (reference firmware counts them)
    extra: tuple[tuple[str, str], ...] = ()

    @property
    def rate_hz(self) -> float:
        return self.rate_uhz / 1e6

    def text(self) -> str:
        fields = [
            f"running={int(self.running)}",
            f"rate={format_rate(self.rate_uhz)}",
            f"period_ns={self.period_ns}",
            f"width_us={self.width_us}",
            f"pulses={self.pulses}",
            f"start_us={self.start_us}",
            f"time_us={self.time_us}",
            f"overruns={self.overruns}",
            f"late={self.late}",
            *(f"{k}={v}" for k, v in self.extra),
        ]
        return "STATUS " + " ".join(fields)


@dataclass(frozen=True, slots=True)
class TimeReply:
    """``T <box_time_us>``: the box clock, read just before the reply was written."""

    time_us: int

    def text(self) -> str:
        return f"T {self.time_us}"


@dataclass(frozen=True, slots=True)
class ErrorReply:
    """``ERR <code> <message>``; ``code`` is kept as text, since a newer box may send codes unknown here."""

    code: str
    message: str

    def text(self) -> str:
        return f"ERR {self.code} {self.message}".rstrip()


Reply = (
    IdReply
    | ProtoReply
    | RateReply
    | WidthReply
    | StartReply
    | StopReply
    | StatusReply
    | TimeReply
    | ErrorReply
)


@dataclass(frozen=True, slots=True)
class ReplyLine:
    """A reply, with the sequence number of the request it answers (None for an unsequenced request)."""

    seq: int | None
    reply: Reply


@dataclass(frozen=True, slots=True)
class PulseReport:
    """``P <index> <box_time_us>``: pulse ``index`` (from 0 at START) rose at ``box_time_us``."""

    index: int
    box_time_us: int

    def text(self) -> str:
        return f"P {self.index} {self.box_time_us}"


@dataclass(frozen=True, slots=True)
class EventReport:
    """``EV <NAME> [args]``: an async event. v1 defines ``EV OVERRUN <lost>``; hosts ignore unknown names."""

    name: str
    args: tuple[str, ...] = ()

    def text(self) -> str:
        return " ".join(("EV", self.name, *self.args))


BoxMessage = ReplyLine | PulseReport | EventReport

_TOKEN = re.compile(r"[!-~]+")


def format_reply(reply: Reply, seq: int | None) -> bytes:
    """The bytes of a reply line, LF-terminated."""
    prefix = "" if seq is None else f"#{seq} "
    return f"{prefix}{reply.text()}\n".encode("ascii")


def format_report(report: PulseReport | EventReport) -> bytes:
    return f"{report.text()}\n".encode("ascii")


def parse_box_line(raw: bytes | str) -> BoxMessage:
    """One line from a box (with or without its CR/LF), strictly: anything malformed raises ProtocolError."""
    if isinstance(raw, bytes):
        try:
            line = raw.decode("ascii")
        except UnicodeDecodeError:
            raise ProtocolError(ErrorCode.BAD_LINE, f"non-ASCII bytes in {raw[:60]!r}") from None
    else:
        line = raw
    line = line.removesuffix("\n").removesuffix("\r")
    if len(line) > MAX_BOX_LINE_CHARS or not all(" " <= c <= "~" for c in line):
        raise ProtocolError(ErrorCode.BAD_LINE, f"over-long line or control characters in {line[:60]!r}")
    if line.startswith("#"):
        head, _, body = line.partition(" ")
        m = _SEQ.fullmatch(head)
        if m is None or int(m.group(1)) > MAX_SEQ or not body:
            raise ProtocolError(ErrorCode.BAD_LINE, f"malformed sequenced reply {line[:60]!r}")
        return ReplyLine(int(m.group(1)), parse_reply(body))
    if line.startswith("P "):
        tokens = _tokens(line, 3)
        return PulseReport(parse_uint(tokens[1], "pulse index"), parse_uint(tokens[2], "pulse time"))
    if line.startswith("EV "):
        tokens = line.split(" ")
        if len(tokens) < 2 or not all(_TOKEN.fullmatch(t) for t in tokens[1:]):
            raise ProtocolError(ErrorCode.BAD_LINE, f"malformed event {line[:60]!r}")
        return EventReport(tokens[1], tuple(tokens[2:]))
    return ReplyLine(None, parse_reply(line))


def _tokens(line: str, n: int) -> list[str]:
    tokens = line.split(" ")
    if len(tokens) != n or not all(_TOKEN.fullmatch(t) for t in tokens):
        raise ProtocolError(ErrorCode.BAD_LINE, f"expected {n} space-separated tokens in {line[:60]!r}")
    return tokens


def parse_reply(body: str) -> Reply:
    """The body of a reply line (after any ``#<seq> ``)."""
    word = body.split(" ", 1)[0]
    if word == "ERR":
        parts = body.split(" ", 2)
        if len(parts) < 2 or not _TOKEN.fullmatch(parts[1]):
            raise ProtocolError(ErrorCode.BAD_LINE, f"malformed error reply {body[:60]!r}")
        return ErrorReply(parts[1], parts[2] if len(parts) == 3 else "")
    if word == "ID":
        t = _tokens(body, 4)
        return IdReply(t[1], t[2], t[3])
    if word == "PROTO":
        t = _tokens(body, 4)
        return ProtoReply(parse_uint(t[1]), parse_uint(t[2]), parse_uint(t[3]))
    if word == "RATE":
        t = _tokens(body, 3)
        return RateReply(parse_rate_uhz(t[1]), _positive(t[2], "period"))
    if word == "WIDTH":
        return WidthReply(parse_uint(_tokens(body, 2)[1], "width"))
    if word == "START":
        t = _tokens(body, 4)
        return StartReply(parse_uint(t[1], "start"), _positive(t[2], "period"), parse_uint(t[3], "width"))
    if word == "STOP":
        t = _tokens(body, 3)
        return StopReply(parse_uint(t[1], "pulses"), parse_uint(t[2], "time"))
    if word == "T":
        return TimeReply(parse_uint(_tokens(body, 2)[1], "box time"))
    if word == "STATUS":
        return _parse_status(body)
    raise ProtocolError(ErrorCode.BAD_LINE, f"unknown reply {body[:60]!r}")


def _positive(text: str, what: str) -> int:
    value = parse_uint(text, what)
    if value == 0:
        raise ProtocolError(ErrorCode.BAD_LINE, f"{what} must be positive")
    return value


_STATUS_REQUIRED = ("running", "rate", "period_ns", "width_us", "pulses", "start_us", "time_us")


def _parse_status(body: str) -> StatusReply:
    tokens = body.split(" ")[1:]
    fields: dict[str, str] = {}
    for tok in tokens:
        key, eq, value = tok.partition("=")
        if not eq or not key or not _TOKEN.fullmatch(tok) or key in fields:
            raise ProtocolError(ErrorCode.BAD_LINE, f"malformed STATUS field {tok[:40]!r}")
        fields[key] = value
    missing = [k for k in _STATUS_REQUIRED if k not in fields]
    if missing:
        raise ProtocolError(ErrorCode.BAD_LINE, f"STATUS lacks {', '.join(missing)}")
    if fields["running"] not in ("0", "1"):
        raise ProtocolError(ErrorCode.BAD_LINE, f"STATUS running must be 0 or 1, got {fields['running']!r}")
    known = {*_STATUS_REQUIRED, "overruns", "late"}
    return StatusReply(
        running=fields["running"] == "1",
        rate_uhz=parse_rate_uhz(fields["rate"]),
        period_ns=_positive(fields["period_ns"], "period_ns"),
        width_us=parse_uint(fields["width_us"], "width_us"),
        pulses=parse_uint(fields["pulses"], "pulses"),
        start_us=parse_uint(fields["start_us"], "start_us"),
        time_us=parse_uint(fields["time_us"], "time_us"),
        overruns=parse_uint(fields.get("overruns", "0"), "overruns"),
        late=parse_uint(fields.get("late", "0"), "late"),
        extra=tuple((k, v) for k, v in fields.items() if k not in known),
    )
