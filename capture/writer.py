"""TakeWriter: writes a take folder (manifest, one MCAP per camera, sync index)."""

from __future__ import annotations

import io
import json
import logging
import os
import sys
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import IO, Any, cast

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.writer import CompressionType, Writer

from capture.errors import TakeExistsError, TakeFormatError, TakeStateError
from capture.index import IndexEntry, SyncIndex, add_entry, write_index
from capture.manifest import (
    GT_DIR_NAME,
    CameraStream,
    DropGap,
    Drops,
    StreamIntrinsics,
    TakeManifest,
    TakeStatus,
    fsync_dir,
    validate_take_id,
    write_manifest,
)
from capture.mcapio import (
    CHANNEL_KINDS,
    META_SCHEMA,
    META_SCHEMA_NAME,
    PROTO_TYPES,
    file_descriptor_set,
    topic,
)
from capture.records import FrameRecord

log = logging.getLogger(__name__)

CHUNK_SIZE = 4 * 1024 * 1024  # bytes of uncompressed messages per chunk at most
FLUSH_INTERVAL_S = 0.5  # a chunk is closed and flushed once it holds this much rig time or host time
PROFILE = "rigcap"


def software_versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0]}
    for dist in (
        "rigcap",
        "mcap",
        "foxglove-schemas-protobuf",
        "protobuf",
        "numpy",
        "opencv-contrib-python-headless",
    ):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return out


def ns(t_s: float) -> int:
    return max(0, round(t_s * 1e9))


def _calibration_msg(s: StreamIntrinsics, frame_id: str, t_ns: int) -> CameraCalibration:
    msg = CameraCalibration(width=s.width, height=s.height, distortion_model="plumb_bob", frame_id=frame_id)
    msg.timestamp.FromNanoseconds(t_ns)
    k = [float(v) for row in s.K for v in row]
    msg.K.extend(k)
    msg.D.extend([float(v) for v in s.dist])
    msg.R.extend([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])
    msg.P.extend([k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0])
    return msg


def _tf_msg(T_world_cam: list[list[float]], camera_id: str, t_ns: int) -> FrameTransform:
    T = np.asarray(T_world_cam, dtype=np.float64)
    R = T[:3, :3]
    # rotation matrix -> quaternion (x, y, z, w)
    w = np.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2.0
    x = np.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2.0
    y = np.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2.0
    z = np.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2.0
    x = float(np.copysign(x, R[2, 1] - R[1, 2]))
    y = float(np.copysign(y, R[0, 2] - R[2, 0]))
    z = float(np.copysign(z, R[1, 0] - R[0, 1]))
    msg = FrameTransform(parent_frame_id="world", child_frame_id=camera_id)
    msg.timestamp.FromNanoseconds(t_ns)
    msg.translation.x, msg.translation.y, msg.translation.z = (float(v) for v in T[:3, 3])
    msg.rotation.x, msg.rotation.y, msg.rotation.z, msg.rotation.w = x, y, z, float(w)
    return msg


def static_messages(cam: CameraStream, log_ns: int) -> list[tuple[str, bytes]]:
    """(channel kind, message) of what a camera's file holds once, before its first frame: the colour (and depth)
    calibration, and the camera's pose when it has one."""
    cid = cam.camera_id
    out = [("calibration", _calibration_msg(cam.colour, f"{cid}/colour", log_ns).SerializeToString())]
    if cam.depth is not None:
        out.append(("calibration", _calibration_msg(cam.depth, f"{cid}/depth", log_ns).SerializeToString()))
    if cam.T_world_cam is not None:
        out.append(("tf", _tf_msg(cam.T_world_cam, cid, log_ns).SerializeToString()))
    return out


def open_mcap_writer(fh: IO[bytes], compression: CompressionType, *, library: str) -> Writer:
    """An MCAP writer as every rigcap file is written: chunked, chunk and data-section CRCs on."""
    w = Writer(fh, chunk_size=CHUNK_SIZE, compression=compression, enable_crcs=True, enable_data_crcs=True)
    w.start(profile=PROFILE, library=library)
    return w


def register_camera_channels(writer: Writer, camera_id: str) -> dict[str, int]:
    """Registers one camera's schemas and channels, always in :data:`CHANNEL_KINDS` order, so that schema and
    channel ids 1..5 mean the same in every rigcap file (a recover can read a file whose channel records were
    lost: :func:`capture.mcapio.camera_channels`)."""
    out: dict[str, int] = {}
    for kind in CHANNEL_KINDS:
        if kind == "meta":
            name, encoding, data = META_SCHEMA_NAME, "jsonschema", json.dumps(META_SCHEMA).encode()
        else:
            cls = PROTO_TYPES[kind]
            name, encoding, data = cls.DESCRIPTOR.full_name, "protobuf", file_descriptor_set(cls)
        sid = writer.register_schema(name=name, encoding=encoding, data=data)
        out[kind] = writer.register_channel(
            topic=topic(camera_id, kind),
            message_encoding="json" if kind == "meta" else "protobuf",
            schema_id=sid,
        )
    return out


def progress_path(take_dir: Path, camera_id: str) -> Path:
    """``<take>/.<cam>.progress.json``: the newest frame a camera's recorder has taken (see :class:`Progress`)."""
    return take_dir / f".{validate_take_id(camera_id)}.progress.json"


class Progress:
    """The newest frame (rig time) a camera's recorder has taken for a take, rewritten in place a few times a
    second while it records. Not fsynced: it outlives a killed process (the kernel has it), not a power cut. After
    a crash, ``recover()`` counts the frames between the last one on disk and this one as the camera's lost tail;
    the take's commit deletes it."""

    SIZE = 160  # one fixed-size record at offset 0: a rewrite never leaves old bytes behind

    def __init__(self, take_dir: Path, camera_id: str) -> None:
        self.path = progress_path(take_dir, camera_id)
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT, 0o644)

    def update(self, newest_rig_s: float, taken: int) -> None:
        if self._fd is None or not np.isfinite(newest_rig_s):
            return
        data = json.dumps({"newest_rig_s": round(newest_rig_s, 6), "taken": taken}).encode()
        try:
            os.pwrite(self._fd, data.ljust(self.SIZE), 0)
        except OSError as e:  # a full disk: the take's own error path speaks for it
            log.debug("%s: %s", self.path.name, e)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def read_progress(take_dir: Path, camera_id: str) -> float | None:
    """The newest rig time a camera's recorder took for the take, or None (no file, or not readable)."""
    try:
        value = json.loads(progress_path(take_dir, camera_id).read_bytes())
        t = float(value["newest_rig_s"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return t if np.isfinite(t) else None


def drop_progress(take_dir: Path, camera_ids: list[str]) -> None:
    """Deletes the cameras' progress files once the take's manifest counts every frame (a commit)."""
    for cid in camera_ids:
        progress_path(take_dir, cid).unlink(missing_ok=True)


def part_path(take_dir: Path, camera_id: str, part: int) -> Path:
    """File of one camera's part: ``<cam>.mcap`` for part 0, ``<cam>.part<k>.mcap`` after a worker restart."""
    return take_dir / (f"{camera_id}.mcap" if part == 0 else f"{camera_id}.part{part}.mcap")


@dataclass(frozen=True, slots=True)
class CameraSummary:
    """What one camera's writer wrote, for the take's manifest and sync index."""

    camera_id: str
    count: int
    first_rig_ts_s: float | None
    last_rig_ts_s: float | None
    gaps: tuple[DropGap, ...]
    index: tuple[tuple[int, IndexEntry], ...]  # (trigger_index, entry) per triggered frame

    def to_dict(self) -> dict[str, Any]:
        return {
            "camera_id": self.camera_id,
            "count": self.count,
            "first_rig_ts_s": self.first_rig_ts_s,
            "last_rig_ts_s": self.last_rig_ts_s,
            "gaps": [g.model_dump(mode="json") for g in self.gaps],
            "index": [[t, e.record, e.log_time_ns] for t, e in self.index],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CameraSummary:
        return cls(
            camera_id=str(d["camera_id"]),
            count=int(d["count"]),
            first_rig_ts_s=d["first_rig_ts_s"],
            last_rig_ts_s=d["last_rig_ts_s"],
            gaps=tuple(DropGap.model_validate(g) for g in d["gaps"]),
            index=tuple((int(t), IndexEntry(int(s), int(n))) for t, s, n in d["index"]),
        )


class _TakeFile(io.BufferedIOBase):
    """The MCAP's file: passes every write through. :meth:`fail_with` (the ``disk_full`` / ``io_error`` fault
    route of simulated cameras) makes the next write fail as a filling disk does: part of the data lands, then
    ``OSError(errno)``; every later write fails without writing anything."""

    def __init__(self, fh: IO[bytes]) -> None:
        super().__init__()
        self._fh = fh
        self._fail: int | None = None
        self._failed_once = False

    def fail_with(self, err: int) -> None:
        self._fail = err

    def write(self, data: Any) -> int:
        if self._fail is not None:
            if not self._failed_once:
                self._failed_once = True
                view = memoryview(data)
                self._fh.write(view[: len(view) // 2])
                self._fh.flush()
            raise OSError(self._fail, f"{os.strerror(self._fail)} (injected fault)")
        return self._fh.write(data)

    def tell(self) -> int:
        return self._fh.tell()

    def flush(self) -> None:
        if not self._fh.closed:
            self._fh.flush()

    def fileno(self) -> int:
        return self._fh.fileno()

    def writable(self) -> bool:
        return True

    def close(self) -> None:
        self._fh.close()
        super().close()


@dataclass(frozen=True, slots=True)
class _Durable:
    """What the file held at its last fsync: the state a write error rolls the writer back to."""

    offset: int
    count: int
    last_key: tuple[int, int] | None
    first_rig_ts_s: float | None
    last_rig_ts_s: float | None
    n_gaps: int
    n_index: int


class CameraWriter:
    """Writes one camera's MCAP of a take. Not thread-safe: call from one writer thread.

    :class:`TakeWriter` holds one per camera; the daemon runs one in each camera's worker process, next to
    the device, so frames never cross a process boundary. The MCAP message ``sequence`` is the frame's
    number in the file (0, 1, 2, ... in write order); the device's own sequence and session are in the
    frame's meta message. Frames must come in increasing (session, sequence) order; a jump in sequence
    within a session is recorded as a drop gap.

    Flush policy: the MCAP closes its chunk, flushes and fsyncs once the open chunk holds
    ``FLUSH_INTERVAL_S`` of rig time or has been open that long in host time (checked on each write, and
    by :meth:`tick`), or once it passes ``CHUNK_SIZE`` bytes; a crash loses at most that unflushed tail.
    """

    def __init__(self, path: Path, cam: CameraStream, compression: CompressionType) -> None:
        self.path = path
        self.cam = cam
        self.fh = _TakeFile(path.open("xb"))
        self.writer = open_mcap_writer(cast(IO[bytes], self.fh), compression, library="rigcap")
        self.channels = register_camera_channels(self.writer, cam.camera_id)
        self.count = 0
        self.last_key: tuple[int, int] | None = None  # (session, sequence) of the last frame written
        self.last_rig_ts_s: float | None = None
        self.first_rig_ts_s: float | None = None
        self.unflushed_since_rig: float | None = None
        self.unflushed_since_host = time.monotonic()
        self.static_written = False
        self.gaps: list[DropGap] = []
        self.index: list[tuple[int, IndexEntry]] = []
        self.bytes_written = 0
        self.closed = False
        self._explained = 0  # frames of the next sequence gap already recorded with their reason
        self._durable = _Durable(self.fh.tell(), 0, None, None, None, 0, 0)

    @classmethod
    def open(
        cls,
        take_dir: Path | str,
        cam: CameraStream,
        compression: CompressionType = CompressionType.ZSTD,
        part: int = 0,
    ) -> CameraWriter:
        """Creates ``<take_dir>/<camera_id>.mcap`` (it must not exist yet), or with ``part`` k >= 1 the
        continuation ``<camera_id>.part<k>.mcap`` a restarted worker writes (merged when the take closes)."""
        validate_take_id(cam.camera_id)
        path = part_path(Path(take_dir), cam.camera_id, part)
        try:
            w = cls(path, cam, compression)
        except FileExistsError as e:
            raise TakeExistsError(
                f"{path} already exists: a camera is written once per take", path=path
            ) from e
        fsync_dir(path.parent)
        return w

    @property
    def camera_id(self) -> str:
        return self.cam.camera_id

    def _add(self, kind: str, seq: int, log_ns: int, pub_ns: int, data: bytes) -> None:
        self.writer.add_message(
            self.channels[kind], log_time=log_ns, data=data, publish_time=pub_ns, sequence=seq
        )
        self.bytes_written += len(data)

    def write(self, frame: FrameRecord) -> IndexEntry:
        """Appends one frame (colour, depth, meta); returns where it lives."""
        if self.closed:
            raise TakeStateError(f"{self.path.name} is closed: create a new take to record more")
        if frame.camera_id != self.camera_id:
            raise TakeFormatError(
                f"frame of camera {frame.camera_id!r} given to the writer of {self.camera_id!r}"
            )
        if frame.colour_format != self.cam.colour_encoding:
            raise TakeFormatError(
                f"{frame.camera_id}: frame colour is {frame.colour_format} but the take declares "
                f"{self.cam.colour_encoding}: fix CameraStream.colour_encoding"
            )
        key = (frame.session, frame.sequence)
        if self.last_key is not None and key <= self.last_key:
            raise TakeFormatError(
                f"{frame.camera_id}: frame (session {frame.session}, sequence {frame.sequence}) after "
                f"(session {self.last_key[0]}, sequence {self.last_key[1]}): frames must come in order"
            )
        if self.last_key is not None and frame.session == self.last_key[0]:
            self.record_drop(frame.sequence - self.last_key[1] - 1 - self._explained, "sequence gap")
        self._explained = 0
        log_ns, pub_ns, seq = ns(frame.rig_ts_s), ns(frame.host_ts_s), self.count
        if not self.static_written:
            self._write_static(log_ns, pub_ns, seq)
        img = CompressedImage(
            format=frame.colour_format, frame_id=f"{frame.camera_id}/colour", data=frame.colour_data
        )
        img.timestamp.FromNanoseconds(log_ns)
        self._add("colour", seq, log_ns, pub_ns, img.SerializeToString())
        if frame.depth_mm is not None:
            d = np.ascontiguousarray(frame.depth_mm)
            if d.dtype != np.uint16 or d.ndim != 2:
                raise TakeFormatError(
                    f"{frame.camera_id}: depth_mm must be (H, W) uint16, got {d.dtype} {d.shape}"
                )
            raw = RawImage(
                width=d.shape[1],
                height=d.shape[0],
                encoding="16UC1",
                step=d.shape[1] * 2,
                frame_id=f"{frame.camera_id}/depth",
                data=d.astype("<u2", copy=False).tobytes(),
            )
            raw.timestamp.FromNanoseconds(log_ns)
            self._add("depth", seq, log_ns, pub_ns, raw.SerializeToString())
        meta = {
            "sequence": frame.sequence,
            "session": frame.session,
            "trigger_index": frame.trigger_index,
            "device_ts_s": frame.device_ts_s,
            "host_ts_s": frame.host_ts_s,
            "rig_ts_s": frame.rig_ts_s,
            "exposure_us": frame.exposure_us,
            "iso": frame.iso,
            "temperature_c": frame.temperature_c,
            "colour_format": frame.colour_format,
            "has_depth": frame.depth_mm is not None,
        }
        # meta is written last: it commits the frame (a reader keeps only frames whose meta it saw)
        self._add("meta", seq, log_ns, pub_ns, json.dumps(meta).encode())
        entry = IndexEntry(seq, log_ns)
        self.count += 1
        self.last_key = key
        self.last_rig_ts_s = frame.rig_ts_s
        if self.first_rig_ts_s is None:
            self.first_rig_ts_s = frame.rig_ts_s
        if frame.trigger_index is not None:
            self.index.append((frame.trigger_index, entry))
        if self.unflushed_since_rig is None:
            self.unflushed_since_rig = frame.rig_ts_s
        if frame.rig_ts_s - self.unflushed_since_rig >= FLUSH_INTERVAL_S:
            self.flush()
        else:
            self.tick()
        return entry

    def tick(self) -> None:
        """Flushes if the open chunk has waited ``FLUSH_INTERVAL_S`` of host time (call when idle too)."""
        if not self.closed and time.monotonic() - self.unflushed_since_host >= FLUSH_INTERVAL_S:
            self.flush()

    def _write_static(self, log_ns: int, pub_ns: int, seq: int) -> None:
        for kind, data in static_messages(self.cam, log_ns):
            self._add(kind, seq, log_ns, pub_ns, data)
        self.static_written = True

    def record_drop(
        self, count: int, reason: str, rig_ts_s: float | None = None, *, in_sequence_gap: bool = False
    ) -> None:
        """Notes that ``count`` frames were lost after the last written frame.

        ``in_sequence_gap``: these frames will show as a gap in the next frame's sequence (the caller dropped
        them on purpose); the automatic "sequence gap" record then counts only the rest.
        """
        if count <= 0:
            return
        if in_sequence_gap:
            self._explained += count
        last_seq = None if self.last_key is None else self.last_key[1]
        self.gaps.append(
            DropGap(
                camera_id=self.camera_id,
                count=count,
                reason=reason,
                after_sequence=last_seq,
                rig_ts_s=self.last_rig_ts_s if rig_ts_s is None else rig_ts_s,
            )
        )
        log.debug("%s dropped %d frames (%s)", self.camera_id, count, reason)

    @property
    def dropped(self) -> int:
        return sum(g.count for g in self.gaps)

    def flush(self) -> None:
        """Closes the open chunk and fsyncs."""
        self.writer.flush()  # type: ignore[no-untyped-call]
        os.fsync(self.fh.fileno())
        self.unflushed_since_rig = None
        self.unflushed_since_host = time.monotonic()
        self._durable = _Durable(self.fh.tell(), self.count, self.last_key, self.first_rig_ts_s,
                                 self.last_rig_ts_s, len(self.gaps), len(self.index))  # fmt: skip

    def abandon(self) -> CameraSummary:
        """After a write error (full disk, I/O error): the file is cut back to what its last fsync made durable
        (complete chunks: readable front to back, without a summary: ``rig takes recover`` finishes it) and
        closed; nothing more is written to it, nothing is renamed. Returns what the file holds."""
        if not self.closed:
            self.closed = True
            d = self._durable
            try:
                self.fh.close()
            except (
                OSError
            ) as e:  # its buffer cannot be written either: the bytes past the cut are lost anyway
                log.warning("%s: closing %s after a write error: %s", self.camera_id, self.path.name, e)
            try:  # after the close: nothing buffered can land past the cut
                os.truncate(self.path, d.offset)  # frees the torn chunk's bytes; needs no space
            except OSError as e:
                log.warning("%s: cannot cut the torn tail of %s: %s", self.camera_id, self.path.name, e)
            self.count, self.last_key = d.count, d.last_key
            self.first_rig_ts_s, self.last_rig_ts_s = d.first_rig_ts_s, d.last_rig_ts_s
            del self.gaps[d.n_gaps :], self.index[d.n_index :]
        return self.summary()

    def close(self) -> CameraSummary:
        """Finishes the MCAP (summary, indexes) and returns what it holds."""
        if not self.closed:
            self.writer.finish()  # type: ignore[no-untyped-call]
            self.fh.flush()
            os.fsync(self.fh.fileno())
            self.fh.close()
            self.closed = True  # only now: a close that failed (full disk) leaves the file to abandon()
        return self.summary()

    def summary(self) -> CameraSummary:
        return CameraSummary(
            camera_id=self.camera_id,
            count=self.count,
            first_rig_ts_s=self.first_rig_ts_s,
            last_rig_ts_s=self.last_rig_ts_s,
            gaps=tuple(self.gaps),
            index=tuple(self.index),
        )


def create_take(
    takes_dir: Path | str,
    take_id: str,
    *,
    rig_config: dict[str, Any],
    cameras: list[CameraStream],
    notes: str = "",
    calibration: dict[str, Any] | None = None,
    gt: bool = False,
) -> tuple[Path, TakeManifest]:
    """Creates ``takes_dir/take_id`` with its manifest (status ``recording``); camera files come next."""
    validate_take_id(take_id)
    if not cameras:
        raise TakeFormatError("a take needs at least one camera: pass cameras=[CameraStream(...), ...]")
    ids = [c.camera_id for c in cameras]
    if len(set(ids)) != len(ids):
        raise TakeFormatError(f"camera ids must be unique, got {ids}: rename the duplicates")
    for cid in ids:
        validate_take_id(cid)
    takes_dir = Path(takes_dir)
    takes_dir.mkdir(parents=True, exist_ok=True)
    take_dir = takes_dir / take_id
    try:
        take_dir.mkdir()
    except FileExistsError as e:
        raise TakeExistsError(
            f"take {take_id!r} already exists in {takes_dir}: choose another take id", path=take_dir
        ) from e
    if gt:
        (take_dir / GT_DIR_NAME).mkdir()
    manifest = TakeManifest(
        take_id=take_id,
        created=datetime.now(UTC),
        notes=notes,
        status="recording",
        rig_config=rig_config,
        calibration=calibration,
        cameras=list(cameras),
        frame_counts={c: 0 for c in ids},
        software=software_versions(),
        gt=GT_DIR_NAME if gt else None,
    )
    write_manifest(take_dir, manifest)
    fsync_dir(takes_dir)
    return take_dir, manifest


def finish_take(
    take_dir: Path,
    manifest: TakeManifest,
    summaries: list[CameraSummary],
    *,
    status: TakeStatus = "complete",
    sync_stats: dict[str, Any] | None = None,
    extra_gaps: list[DropGap] | None = None,
) -> TakeManifest:
    """Writes ``index.json`` and the final manifest from every camera's summary (the commit of a take)."""
    index: SyncIndex = {}
    for s in summaries:
        for t, e in s.index:
            add_entry(index, t, s.camera_id, e)
    ids = [c.camera_id for c in manifest.cameras]
    write_index(take_dir, index, ids)
    by_id = {s.camera_id: s for s in summaries}
    gaps = [g for s in summaries for g in s.gaps] + list(extra_gaps or [])
    starts = [s.first_rig_ts_s for s in summaries if s.first_rig_ts_s is not None]
    stops = [s.last_rig_ts_s for s in summaries if s.last_rig_ts_s is not None]
    manifest = manifest.model_copy(
        update={
            "status": status,
            "start_rig_ts_s": min(starts) if starts else None,
            "stop_rig_ts_s": max(stops) if stops else None,
            "frame_counts": {c: by_id[c].count if c in by_id else 0 for c in ids},
            "drops": Drops(count=sum(g.count for g in gaps), gaps=gaps),
            "sync_stats": dict(sync_stats or {}),
        }
    )
    write_manifest(take_dir, manifest)
    drop_progress(take_dir, ids)
    log.info("take %s closed (%s): %s", manifest.take_id, status, manifest.frame_counts)
    return manifest


class TakeWriter:
    """Writes one whole take from one thread (simulated takes, imports): one :class:`CameraWriter` per
    camera, then :func:`finish_take`."""

    def __init__(self, take_dir: Path, manifest: TakeManifest, files: dict[str, CameraWriter]) -> None:
        self.take_dir = take_dir
        self._manifest = manifest
        self._files = files
        self._closed = False

    @classmethod
    def create(
        cls,
        takes_dir: Path | str,
        take_id: str,
        *,
        rig_config: dict[str, Any],
        cameras: list[CameraStream],
        notes: str = "",
        calibration: dict[str, Any] | None = None,
        gt: bool = False,
        compression: CompressionType = CompressionType.ZSTD,
    ) -> TakeWriter:
        take_dir, manifest = create_take(
            takes_dir,
            take_id,
            rig_config=rig_config,
            cameras=cameras,
            notes=notes,
            calibration=calibration,
            gt=gt,
        )
        files = {c.camera_id: CameraWriter.open(take_dir, c, compression) for c in cameras}
        log.info("take %s: recording %d cameras to %s", take_id, len(files), take_dir)
        return cls(take_dir, manifest, files)

    @property
    def manifest(self) -> TakeManifest:
        return self._manifest

    def _file(self, camera_id: str) -> CameraWriter:
        f = self._files.get(camera_id)
        if f is None:
            raise TakeFormatError(
                f"camera {camera_id!r} is not part of this take (cameras: {sorted(self._files)}): "
                "add it to cameras= at create()"
            )
        return f

    def write(self, frame: FrameRecord) -> None:
        """Append one frame (colour, depth, meta) to its camera's MCAP."""
        if self._closed:
            raise TakeStateError(f"take {self._manifest.take_id} is closed: create a new take to record more")
        self._file(frame.camera_id).write(frame)

    def record_drop(self, camera_id: str, count: int, reason: str) -> None:
        """Note that ``camera_id`` lost ``count`` frames after its last written frame."""
        self._file(camera_id).record_drop(count, reason)

    def flush(self) -> None:
        """Close the open chunk of every camera and fsync (the writer also does this every 0.5 s)."""
        for f in self._files.values():
            f.flush()

    def close(
        self, status: TakeStatus = "complete", sync_stats: dict[str, Any] | None = None
    ) -> TakeManifest:
        """Finish every MCAP (summary, indexes), write ``index.json`` and the final manifest."""
        if self._closed:
            raise TakeStateError(f"take {self._manifest.take_id} is already closed")
        self._closed = True
        summaries = [f.close() for f in self._files.values()]
        self._manifest = finish_take(
            self.take_dir, self._manifest, summaries, status=status, sync_stats=sync_stats
        )
        return self._manifest

    def __enter__(self) -> TakeWriter:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if not self._closed:
            self.close(status="complete" if exc_type is None else "recording")
