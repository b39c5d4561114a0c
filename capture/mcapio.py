"""Low-level MCAP helpers: Foxglove protobuf schemas, topics, and a crash-tolerant sequential scan."""

from __future__ import annotations

import io
import json
import logging
import mmap
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.records import Channel, ChunkIndex, Message, Schema, Statistics

log = logging.getLogger(__name__)

MCAP_MAGIC = struct.pack("<8B", 137, 77, 67, 65, 80, 48, 13, 10)

META_SCHEMA_NAME = "rigcap.FrameMeta"
META_SCHEMA: dict[str, Any] = {
    "title": META_SCHEMA_NAME,
    "type": "object",
    "properties": {
        "sequence": {"type": "integer"},
        "session": {"type": "integer"},
        "trigger_index": {"type": ["integer", "null"]},
        "device_ts_s": {"type": "number"},
        "host_ts_s": {"type": "number"},
        "rig_ts_s": {"type": "number"},
        "exposure_us": {"type": ["number", "null"]},
        "iso": {"type": ["integer", "null"]},
        "temperature_c": {"type": ["number", "null"]},
        "colour_format": {"type": "string", "enum": ["jpeg", "h265"]},
        "has_depth": {"type": "boolean"},
    },
    "required": ["sequence", "session", "rig_ts_s"],
}

PROTO_TYPES: dict[str, Any] = {
    "colour": CompressedImage,
    "depth": RawImage,
    "calibration": CameraCalibration,
    "tf": FrameTransform,
}


CHANNEL_KINDS = (*PROTO_TYPES, "meta")  # the order every rigcap writer registers a camera's channels in


def topic(camera_id: str, kind: str) -> str:
    return f"/{camera_id}/{kind}"


def camera_channels(camera_id: str) -> dict[int, Channel]:
    """The channels every rigcap writer gives a camera (``capture.writer.register_camera_channels``), by id:
    what a file whose own channel records were lost is read with."""
    return {
        i: Channel(
            id=i,
            topic=topic(camera_id, kind),
            message_encoding="json" if kind == "meta" else "protobuf",
            metadata={},
            schema_id=i,
        )
        for i, kind in enumerate(CHANNEL_KINDS, start=1)
    }


def file_descriptor_set(message_class: Any) -> bytes:
    fds = FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: Any) -> None:
        for dep in fd.dependencies:
            if dep.name not in seen:
                seen.add(dep.name)
                add(dep)
        fd.CopyToProto(fds.file.add())

    add(message_class.DESCRIPTOR.file)
    data: bytes = fds.SerializeToString()
    return data


def has_summary(path: Path) -> bool:
    """True when the file ends with the MCAP footer magic (the writer finished it)."""
    try:
        with path.open("rb") as fh:
            fh.seek(0, 2)
            if fh.tell() < 2 * len(MCAP_MAGIC):
                return False
            fh.seek(-len(MCAP_MAGIC), 2)
            return fh.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError:
        return False


@dataclass(frozen=True, slots=True)
class Damage:
    """A run of bytes that could not be read (a torn tail, a chunk whose CRC fails, garbage), and where reading
    picked up again."""

    start: int  # byte offset where the unreadable bytes begin
    end: int  # byte offset where reading resumed (the file size when nothing after it was readable)
    reason: str

    @property
    def size(self) -> int:
        return self.end - self.start


@dataclass
class ScanResult:
    """Everything readable from an MCAP file, read front to back without trusting its summary: each chunk is
    checked against its CRC, and past a damaged chunk the scan picks up at the next good one."""

    path: Path
    file_size: int
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[tuple[Channel, Message]] = field(default_factory=list)
    finished: bool = False  # the footer was reached by the scan
    error: str | None = None  # the first damage's reason
    damage: list[Damage] = field(default_factory=list)
    chunks: int = 0  # chunks read and checked
    summary_ok: bool | None = None  # None: no summary; False: its CRC or records are wrong
    data_crc_ok: bool | None = None  # None: the writer kept no data-section CRC
    index_problems: list[str] = field(default_factory=list)  # message index records that disagree
    summary_chunks: list[ChunkIndex] = field(default_factory=list)  # the summary's chunk index (when good)
    summary_channels: dict[int, Channel] = field(default_factory=dict)
    summary_counts: dict[int, int] = field(default_factory=dict)  # messages per channel (statistics)
    unknown_channel_messages: int = 0  # messages whose channel no readable record defines

    @property
    def trailing_bytes(self) -> int:
        """Unreadable bytes at the end of the file (a torn tail)."""
        if self.damage and self.damage[-1].end >= self.file_size:
            return self.damage[-1].size
        return 0

    @property
    def damaged_bytes(self) -> int:
        return sum(d.size for d in self.damage)

    @property
    def clean(self) -> bool:
        """Finished, nothing damaged, every CRC and index as written."""
        return (
            self.finished
            and not self.damage
            and self.summary_ok is not False
            and self.data_crc_ok is not False
            and not self.index_problems
            and not self.unknown_channel_messages
        )


_U64 = struct.Struct("<Q")
_CHUNK_HEAD = struct.Struct("<QQQI")  # message start, message end, uncompressed size, uncompressed CRC
_OPCODES_DATA = {1, 3, 4, 5, 6, 7, 9, 12, 15}  # records a data section may hold
_COMPRESSIONS = {"", "zstd", "lz4"}
_DATA_END = b"\x0f" + struct.pack("<Q", 4)  # a data-end record's opcode and length
_RECORD_LIMIT = 1 << 34  # no sane record is this long: a length beyond it is damage


def _crc(mm: Any, start: int, end: int, block: int = 1 << 24) -> int:
    """CRC32 of ``mm[start:end]``, read in blocks (a take's file may be larger than memory)."""
    crc = 0
    for a in range(start, end, block):
        crc = zlib.crc32(mm[a : min(end, a + block)], crc)
    return crc


def _decompress(compression: str, data: bytes | memoryview, size: int) -> bytes:
    if compression == "zstd":
        import zstandard

        return bytes(zstandard.decompress(data, size))
    if compression == "lz4":
        import lz4.frame

        return bytes(lz4.frame.decompress(data))
    return bytes(data)


def _string(buf: bytes | memoryview, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    if n > len(buf) - pos - 4:
        raise ValueError("string runs past its record")
    return bytes(buf[pos + 4 : pos + 4 + n]).decode("utf-8"), pos + 4 + n


def _parse_schema(c: bytes | memoryview) -> Schema:
    (sid,) = struct.unpack_from("<H", c, 0)
    name, p = _string(c, 2)
    encoding, p = _string(c, p)
    (n,) = struct.unpack_from("<I", c, p)
    if p + 4 + n != len(c):
        raise ValueError("schema record length mismatch")
    return Schema(id=sid, name=name, encoding=encoding, data=bytes(c[p + 4 : p + 4 + n]))


def _parse_channel(c: bytes | memoryview) -> Channel:
    cid, sid = struct.unpack_from("<HH", c, 0)
    topic_, p = _string(c, 4)
    encoding, p = _string(c, p)
    (n,) = struct.unpack_from("<I", c, p)
    p += 4
    end = p + n
    if end != len(c):
        raise ValueError("channel record length mismatch")
    meta: dict[str, str] = {}
    while p < end:
        k, p = _string(c, p)
        v, p = _string(c, p)
        meta[k] = v
    return Channel(id=cid, schema_id=sid, topic=topic_, message_encoding=encoding, metadata=meta)


def _parse_message(c: bytes | memoryview) -> Message:
    if len(c) < 22:
        raise ValueError("message record too short")
    chan, seq, log_t, pub_t = struct.unpack_from("<HIQQ", c, 0)
    return Message(channel_id=chan, sequence=seq, log_time=log_t, publish_time=pub_t, data=bytes(c[22:]))


def _parse_chunk(content: bytes) -> tuple[int, int, list[tuple[int, int, bytes | memoryview]]]:
    """A chunk's (start ns, end ns, [(opcode, offset in the uncompressed records, content)]); raises ValueError
    for anything that is not exactly as written (CRC, sizes, record framing)."""
    start_ns, end_ns, size, crc = _CHUNK_HEAD.unpack_from(content, 0)
    compression, p = _string(content, _CHUNK_HEAD.size)
    if compression not in _COMPRESSIONS:
        raise ValueError(f"unknown chunk compression {compression!r}")
    (n,) = _U64.unpack_from(content, p)
    p += 8
    if p + n != len(content):
        raise ValueError("chunk record length mismatch")
    try:
        data = _decompress(compression, content[p:], size)
    except Exception as e:  # zstd/lz4 raise their own error types on torn data
        raise ValueError(f"chunk does not decompress ({type(e).__name__}: {e})") from e
    if len(data) != size:
        raise ValueError(f"chunk decompresses to {len(data)} bytes, its header says {size}")
    if crc != 0 and zlib.crc32(data) != crc:
        raise ValueError("chunk CRC mismatch (its bytes changed after it was written)")
    out: list[tuple[int, int, bytes | memoryview]] = []
    view = memoryview(data)
    q = 0
    while q < len(data):
        if len(data) - q < 9:
            raise ValueError("chunk records end mid-record")
        op = data[q]
        (length,) = _U64.unpack_from(data, q + 1)
        if q + 9 + length > len(data):
            raise ValueError("chunk record runs past its chunk")
        out.append((op, q, view[q + 9 : q + 9 + length]))
        q += 9 + length
    return start_ns, end_ns, out


def _looks_like_chunk(mm: Any, pos: int, size: int) -> bool:
    """A cheap structural test of a chunk record at ``pos`` (used to pick up after damage)."""
    if size - pos < 9 + _CHUNK_HEAD.size + 4 + 8:
        return False
    (length,) = _U64.unpack_from(mm, pos + 1)
    if pos + 9 + length > size:
        return False
    c = pos + 9
    (n,) = struct.unpack_from("<I", mm, c + _CHUNK_HEAD.size)
    if n > 4:
        return False
    comp = bytes(mm[c + _CHUNK_HEAD.size + 4 : c + _CHUNK_HEAD.size + 4 + n]).decode("latin-1")
    if comp not in _COMPRESSIONS:
        return False
    (records,) = _U64.unpack_from(mm, c + _CHUNK_HEAD.size + 4 + n)
    return bool(_CHUNK_HEAD.size + 4 + n + 8 + records == length)


def _read_summary(mm: Any, size: int, result: ScanResult) -> int | None:
    """Checks the footer and the summary it points to (CRC); fills ``result.summary_*``. Returns where the
    summary starts (the data section ends before it), or None without a usable summary."""
    foot = size - len(MCAP_MAGIC) - 9 - 20
    if foot < len(MCAP_MAGIC) or bytes(mm[size - len(MCAP_MAGIC) :]) != MCAP_MAGIC or mm[foot] != 0x02:
        return None
    summary_start, _, crc = struct.unpack_from("<QQI", mm, foot + 9)
    if summary_start == 0:
        return None
    if not len(MCAP_MAGIC) <= summary_start <= foot:
        result.summary_ok = False
        return None
    if crc != 0 and _crc(mm, summary_start, foot + 9 + 16) != crc:
        result.summary_ok = False
        return None
    try:
        p = summary_start
        while p < foot:
            op = mm[p]
            (length,) = _U64.unpack_from(mm, p + 1)
            c = mm[p + 9 : p + 9 + length]
            if p + 9 + length > foot:
                raise ValueError("summary record runs past the footer")
            if op == 0x04:
                ch = _parse_channel(c)
                result.summary_channels[ch.id] = ch
            elif op == 0x08:
                result.summary_chunks.append(ChunkIndex.read(ReadDataStream(io.BytesIO(bytes(c)))))
            elif op == 0x0B:
                st = Statistics.read(ReadDataStream(io.BytesIO(bytes(c))))
                result.summary_counts = dict(st.channel_message_counts)
            p += 9 + length
    except (ValueError, struct.error, EndOfFile, UnicodeDecodeError) as e:
        result.summary_ok = False
        log.debug("%s: summary unreadable: %s", result.path, e)
        return None
    result.summary_ok = True
    return int(summary_start)


def _check_message_index(
    c: bytes, offsets: dict[int, list[tuple[int, int]]], start_ns: int, end_ns: int
) -> str | None:
    """A message index record against the chunk before it: the same messages, times and offsets."""
    try:
        chan, n = struct.unpack_from("<HI", c, 0)
        if 6 + n != len(c) or n % 16:
            return "message index record length mismatch"
        entries = [struct.unpack_from("<QQ", c, 6 + 16 * i) for i in range(n // 16)]
    except struct.error:
        return "message index record unreadable"
    want = offsets.get(chan)
    if want is None:
        return f"message index names channel {chan}, which the chunk before it does not hold"
    if sorted(entries) != sorted(want):
        return f"message index of channel {chan} disagrees with the chunk before it"
    if any(not start_ns <= t <= end_ns for t, _ in entries):
        return f"message index of channel {chan} has times outside its chunk"
    return None


def iter_records_tolerant(
    path: Path, result: ScanResult, *, fallback_channels: dict[int, Channel] | None = None
) -> Iterator[tuple[Channel, Message]]:
    """Yield (channel, message) in file order from every readable chunk; damage (a torn tail, a chunk whose CRC
    fails, garbage) is skipped and noted in ``result.damage``, and reading picks up at the next good chunk.

    Channels are taken from the file's own records; where those were lost, from its summary (when its CRC
    holds), else from ``fallback_channels`` (a writer's known layout).
    """
    size = result.file_size
    if size == 0:
        result.damage.append(Damage(0, 0, "empty file"))
        result.error = "empty file"
        return
    with path.open("rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mm:
        data_end = _read_summary(mm, size, result) or size
        summary_offsets = sorted(ci.chunk_start_offset for ci in result.summary_chunks)

        def resolve(chan_id: int) -> Channel | None:
            ch = result.channels.get(chan_id) or result.summary_channels.get(chan_id)
            if ch is None and fallback_channels is not None:
                ch = fallback_channels.get(chan_id)
            return ch

        bad_from: int | None = None  # start of the damage being skipped
        bad_reason = ""

        def note_damage(end: int) -> None:
            nonlocal bad_from
            if bad_from is None:
                return
            d = Damage(bad_from, end, bad_reason)
            result.damage.append(d)
            if result.error is None:
                result.error = bad_reason
            log.debug("%s: bytes %d-%d unreadable: %s", path, d.start, d.end, d.reason)
            bad_from = None

        def damaged(at: int, reason: str) -> int:
            """Starts (or extends) a damaged run at ``at``; returns where the next good chunk may start."""
            nonlocal bad_from, bad_reason
            if bad_from is None:
                bad_from, bad_reason = at, reason
            nxt = next((o for o in summary_offsets if o > at), None)
            if nxt is not None:
                return nxt
            # past the last chunk a finished file has its data-end record right before the summary
            last = (
                data_end - 13
                if data_end < size and mm[data_end - 13 : data_end - 4] == _DATA_END
                else data_end
            )
            p = at + 1
            while True:
                p = mm.find(b"\x06", p, last)
                if p < 0:
                    return max(last, at + 1)
                if _looks_like_chunk(mm, p, data_end):
                    return p
                p += 1

        magic_ok = bytes(mm[:8]) == MCAP_MAGIC
        pos = 8 if magic_ok else damaged(0, "the file does not start with the MCAP magic")
        last_chunk: tuple[int, int, dict[int, list[tuple[int, int]]]] | None = None
        saw_data_end = False
        has_footer = size >= 16 and bytes(mm[size - len(MCAP_MAGIC) :]) == MCAP_MAGIC
        while pos < data_end:
            if data_end - pos < 9:
                pos = damaged(pos, "torn record at the end of the file (the writer stopped mid-record)")
                continue
            op = mm[pos]
            (length,) = _U64.unpack_from(mm, pos + 1)
            end = pos + 9 + length
            if op not in _OPCODES_DATA or length > _RECORD_LIMIT:
                pos = damaged(pos, f"unreadable record at byte {pos} (opcode {op:#x})")
                continue
            if end > data_end:
                reason = "torn record at the end of the file (the writer stopped mid-record)"
                if data_end < size:
                    reason = f"record at byte {pos} runs into the summary"
                pos = damaged(pos, reason)
                continue
            content = mm[pos + 9 : end]
            if op == 0x06:  # chunk
                try:
                    start_ns, end_ns, records = _parse_chunk(content)
                except (ValueError, struct.error, UnicodeDecodeError) as e:
                    pos = damaged(pos, f"chunk at byte {pos}: {e}")
                    continue
                note_damage(pos)
                result.chunks += 1
                offsets: dict[int, list[tuple[int, int]]] = {}
                pending: list[tuple[Channel, Message]] = []
                try:
                    for rop, off, rc in records:
                        if rop == 0x03:
                            sc = _parse_schema(rc)
                            result.schemas[sc.id] = sc
                        elif rop == 0x04:
                            ch = _parse_channel(rc)
                            result.channels[ch.id] = ch
                        elif rop == 0x05:
                            m = _parse_message(rc)
                            offsets.setdefault(m.channel_id, []).append((m.log_time, off))
                            chan = resolve(m.channel_id)
                            if chan is None:
                                result.unknown_channel_messages += 1
                            else:
                                pending.append((chan, m))
                except (ValueError, struct.error, UnicodeDecodeError) as e:
                    # the CRC held, so the writer wrote it this way: keep what parsed, say so
                    result.index_problems.append(f"chunk at byte {pos} holds a malformed record ({e})")
                last_chunk = (start_ns, end_ns, offsets)
                yield from pending
            else:
                note_damage(pos)
                if op == 0x01:
                    try:
                        _string(content, 0)  # the profile
                    except (ValueError, struct.error, UnicodeDecodeError):
                        result.index_problems.append("the header record is unreadable")
                elif op == 0x03:
                    result.schemas[(sc := _parse_schema(content)).id] = sc
                elif op == 0x04:
                    result.channels[(ch := _parse_channel(content)).id] = ch
                elif op == 0x05:
                    m = _parse_message(content)
                    chan = resolve(m.channel_id)
                    if chan is None:
                        result.unknown_channel_messages += 1
                    else:
                        yield chan, m
                elif op == 0x07 and last_chunk is not None:
                    problem = _check_message_index(content, last_chunk[2], last_chunk[0], last_chunk[1])
                    if problem is not None:
                        result.index_problems.append(f"byte {pos}: {problem}")
                elif op == 0x0F:  # data end: the summary (checked above) follows
                    (crc,) = struct.unpack_from("<I", content, 0) if length >= 4 else (0,)
                    if crc != 0:
                        result.data_crc_ok = _crc(mm, 0, pos) == crc
                    saw_data_end = True
                if saw_data_end:
                    pos = end
                    break
            pos = end
        note_damage(pos if saw_data_end else data_end)
        if saw_data_end and has_footer:
            result.finished = True
        elif saw_data_end and not has_footer:
            result.damage.append(
                Damage(pos, size, "the summary or footer is torn (the writer stopped closing)")
            )
            result.error = result.error or result.damage[-1].reason


def scan(path: Path, *, fallback_channels: dict[int, Channel] | None = None) -> ScanResult:
    """Read all readable messages of ``path`` (works on files a crashed writer left, and past damaged chunks)."""
    result = ScanResult(path=path, file_size=path.stat().st_size)
    result.messages = list(iter_records_tolerant(path, result, fallback_channels=fallback_channels))
    return result


def meta_json(data: bytes) -> dict[str, Any]:
    value = json.loads(data)
    if not isinstance(value, dict):
        raise ValueError("frame meta is not a JSON object")
    return value
