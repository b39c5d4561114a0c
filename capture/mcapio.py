"""Low-level MCAP helpers: Foxglove protobuf schemas, topics, and a crash-tolerant sequential scan."""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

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


def topic(camera_id: str, kind: str) -> str:
    return f"/{camera_id}/{kind}"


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


@dataclass
class ScanResult:
    """Everything readable from an MCAP file, read front to back without its summary."""

    path: Path
    file_size: int
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[tuple[Channel, Message]] = field(default_factory=list)
    good_bytes: int = 0  # bytes up to the end of the last complete record
    finished: bool = False  # a footer was read
    error: str | None = None  # why reading stopped early

    @property
    def trailing_bytes(self) -> int:
        return self.file_size - self.good_bytes


def iter_records_tolerant(path: Path, result: ScanResult) -> Iterator[tuple[Channel, Message]]:
    """Yield (channel, message) in file order; stop quietly at truncation, noting it in ``result``."""
    with path.open("rb") as fh:
        reader = StreamReader(fh)
        stream = getattr(reader, "_stream", None)
        records = reader.records
        while True:
            try:
                record = next(records)
            except StopIteration:
                result.finished = True
                break
            except (McapError, struct.error, ValueError, EOFError, RuntimeError, KeyError) as e:
                result.error = f"{type(e).__name__}: {e}"
                break
            except Exception as e:  # decompression errors of a torn chunk (zstd/lz4 raise their own types)
                result.error = f"{type(e).__name__}: {e}"
                break
            if stream is not None:
                result.good_bytes = int(stream.count)
            if isinstance(record, Schema):
                result.schemas[record.id] = record
            elif isinstance(record, Channel):
                result.channels[record.id] = record
            elif isinstance(record, Message):
                channel = result.channels.get(record.channel_id)
                if channel is not None:
                    yield channel, record
        if result.finished:
            result.good_bytes = result.file_size


def scan(path: Path) -> ScanResult:
    """Read all readable messages of ``path`` (works on files a crashed writer left without summary)."""
    result = ScanResult(path=path, file_size=path.stat().st_size)
    result.messages = list(iter_records_tolerant(path, result))
    return result


def meta_json(data: bytes) -> dict[str, Any]:
    value = json.loads(data)
    if not isinstance(value, dict):
        raise ValueError("frame meta is not a JSON object")
    return value
