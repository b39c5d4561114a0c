"""TakeWriter: writes a take folder (manifest, one MCAP per camera, sync index)."""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import IO, Any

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
from capture.mcapio import META_SCHEMA, META_SCHEMA_NAME, PROTO_TYPES, file_descriptor_set, topic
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


class _CameraFile:
    """One camera's MCAP writer with its channels and flush bookkeeping."""

    def __init__(self, path: Path, cam: CameraStream, compression: CompressionType) -> None:
        self.path = path
        self.cam = cam
        self.fh: IO[bytes] = path.open("xb")
        self.writer = Writer(self.fh, chunk_size=CHUNK_SIZE, compression=compression)
        self.writer.start(profile=PROFILE, library="rigcap")
        self.channels: dict[str, int] = {}
        for kind, cls in PROTO_TYPES.items():
            sid = self.writer.register_schema(
                name=cls.DESCRIPTOR.full_name, encoding="protobuf", data=file_descriptor_set(cls)
            )
            self.channels[kind] = self.writer.register_channel(
                topic=topic(cam.camera_id, kind), message_encoding="protobuf", schema_id=sid
            )
        sid = self.writer.register_schema(
            name=META_SCHEMA_NAME, encoding="jsonschema", data=json.dumps(META_SCHEMA).encode()
        )
        self.channels["meta"] = self.writer.register_channel(
            topic=topic(cam.camera_id, "meta"), message_encoding="json", schema_id=sid
        )
        self.count = 0
        self.last_sequence: int | None = None
        self.last_rig_ts_s: float | None = None
        self.first_rig_ts_s: float | None = None
        self.unflushed_since_rig: float | None = None
        self.unflushed_since_host = time.monotonic()
        self.static_written = False

    def add(self, kind: str, seq: int, log_ns: int, pub_ns: int, data: bytes) -> None:
        self.writer.add_message(
            self.channels[kind], log_time=log_ns, data=data, publish_time=pub_ns, sequence=seq
        )

    def flush(self) -> None:
        self.writer.flush()  # type: ignore[no-untyped-call]
        os.fsync(self.fh.fileno())
        self.unflushed_since_rig = None
        self.unflushed_since_host = time.monotonic()


class TakeWriter:
    """Writes one take. Not thread-safe: call from one writer thread.

    Flush policy: each camera's MCAP closes its chunk, flushes and fsyncs once the open chunk holds
    ``FLUSH_INTERVAL_S`` of rig time or has been open that long in host time (checked on each write),
    or once it passes ``CHUNK_SIZE`` bytes; a crash loses at most that unflushed tail.
    """

    def __init__(self, take_dir: Path, manifest: TakeManifest, files: dict[str, _CameraFile]) -> None:
        self.take_dir = take_dir
        self._manifest = manifest
        self._files = files
        self._gaps: list[DropGap] = []
        self._index: SyncIndex = {}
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
        files = {c.camera_id: _CameraFile(take_dir / f"{c.camera_id}.mcap", c, compression) for c in cameras}
        fsync_dir(take_dir)
        log.info("take %s: recording %d cameras to %s", take_id, len(files), take_dir)
        return cls(take_dir, manifest, files)

    @property
    def manifest(self) -> TakeManifest:
        return self._manifest

    def write(self, frame: FrameRecord) -> None:
        """Append one frame (colour, depth, meta) to its camera's MCAP."""
        if self._closed:
            raise TakeStateError(f"take {self._manifest.take_id} is closed: create a new take to record more")
        f = self._files.get(frame.camera_id)
        if f is None:
            raise TakeFormatError(
                f"camera {frame.camera_id!r} is not part of this take (cameras: {sorted(self._files)}): "
                "add it to cameras= at create()"
            )
        if frame.colour_format != f.cam.colour_encoding:
            raise TakeFormatError(
                f"{frame.camera_id}: frame colour is {frame.colour_format} but the take declares "
                f"{f.cam.colour_encoding}: fix CameraStream.colour_encoding"
            )
        if f.last_sequence is not None and frame.sequence <= f.last_sequence:
            raise TakeFormatError(
                f"{frame.camera_id}: sequence {frame.sequence} after {f.last_sequence}: sequences must increase"
            )
        if f.last_sequence is not None and frame.sequence > f.last_sequence + 1:
            self.record_drop(frame.camera_id, frame.sequence - f.last_sequence - 1, "sequence gap")
        log_ns, pub_ns, seq = ns(frame.rig_ts_s), ns(frame.host_ts_s), frame.sequence
        if not f.static_written:
            self._write_static(f, log_ns, pub_ns, seq)
        img = CompressedImage(
            format=frame.colour_format, frame_id=f"{frame.camera_id}/colour", data=frame.colour_data
        )
        img.timestamp.FromNanoseconds(log_ns)
        f.add("colour", seq, log_ns, pub_ns, img.SerializeToString())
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
            f.add("depth", seq, log_ns, pub_ns, raw.SerializeToString())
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
        f.add("meta", seq, log_ns, pub_ns, json.dumps(meta).encode())
        f.count += 1
        f.last_sequence = frame.sequence
        f.last_rig_ts_s = frame.rig_ts_s
        if f.first_rig_ts_s is None:
            f.first_rig_ts_s = frame.rig_ts_s
        if frame.trigger_index is not None:
            add_entry(self._index, frame.trigger_index, frame.camera_id, IndexEntry(seq, log_ns))
        if f.unflushed_since_rig is None:
            f.unflushed_since_rig = frame.rig_ts_s
        if (
            frame.rig_ts_s - f.unflushed_since_rig >= FLUSH_INTERVAL_S
            or time.monotonic() - f.unflushed_since_host >= FLUSH_INTERVAL_S
        ):
            f.flush()

    def _write_static(self, f: _CameraFile, log_ns: int, pub_ns: int, seq: int) -> None:
        cid = f.cam.camera_id
        f.add(
            "calibration",
            seq,
            log_ns,
            pub_ns,
            _calibration_msg(f.cam.colour, f"{cid}/colour", log_ns).SerializeToString(),
        )
        if f.cam.depth is not None:
            f.add(
                "calibration",
                seq,
                log_ns,
                pub_ns,
                _calibration_msg(f.cam.depth, f"{cid}/depth", log_ns).SerializeToString(),
            )
        if f.cam.T_world_cam is not None:
            f.add("tf", seq, log_ns, pub_ns, _tf_msg(f.cam.T_world_cam, cid, log_ns).SerializeToString())
        f.static_written = True

    def record_drop(self, camera_id: str, count: int, reason: str) -> None:
        """Note that ``camera_id`` lost ``count`` frames after its last written frame."""
        f = self._files.get(camera_id)
        if f is None:
            raise TakeFormatError(
                f"camera {camera_id!r} is not part of this take (cameras: {sorted(self._files)})"
            )
        self._gaps.append(
            DropGap(
                camera_id=camera_id,
                count=count,
                reason=reason,
                after_sequence=f.last_sequence,
                rig_ts_s=f.last_rig_ts_s,
            )
        )
        log.debug("take %s: %s dropped %d frames (%s)", self._manifest.take_id, camera_id, count, reason)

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
        for f in self._files.values():
            f.writer.finish()  # type: ignore[no-untyped-call]
            f.fh.flush()
            os.fsync(f.fh.fileno())
            f.fh.close()
        write_index(self.take_dir, self._index, list(self._files))
        starts = [f.first_rig_ts_s for f in self._files.values() if f.first_rig_ts_s is not None]
        stops = [f.last_rig_ts_s for f in self._files.values() if f.last_rig_ts_s is not None]
        self._manifest = self._manifest.model_copy(
            update={
                "status": status,
                "start_rig_ts_s": min(starts) if starts else None,
                "stop_rig_ts_s": max(stops) if stops else None,
                "frame_counts": {c: f.count for c, f in self._files.items()},
                "drops": Drops(count=sum(g.count for g in self._gaps), gaps=list(self._gaps)),
                "sync_stats": dict(sync_stats or {}),
            }
        )
        write_manifest(self.take_dir, self._manifest)
        log.info("take %s closed (%s): %s", self._manifest.take_id, status, self._manifest.frame_counts)
        return self._manifest

    def __enter__(self) -> TakeWriter:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if not self._closed:
            self.close(status="complete" if exc_type is None else "recording")
