"""Take: read a take folder back (complete, or left by a crashed writer)."""

from __future__ import annotations

import bisect
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import make_reader
from mcap.records import Channel, Message

from capture.errors import TakeCorruptError, TakeFormatError
from capture.index import IndexEntry, SyncIndex, add_entry, read_index
from capture.manifest import CameraStream, TakeManifest, read_manifest
from capture.mcapio import ScanResult, camera_channels, has_summary, iter_records_tolerant, meta_json, topic
from capture.records import ColourFormat, Frame

log = logging.getLogger(__name__)


@dataclass
class _Pending:
    colour: bytes | None = None
    colour_format: str = "jpeg"
    depth: RawImage | None = None


def decode_depth(raw: RawImage) -> np.ndarray[Any, np.dtype[np.uint16]]:
    if raw.encoding != "16UC1":
        raise TakeCorruptError(f"depth encoding {raw.encoding!r}, expected 16UC1")
    arr = np.frombuffer(raw.data, dtype="<u2")
    return arr.reshape(raw.height, raw.step // 2)[:, : raw.width].astype(np.uint16)


def frames_from_messages(
    camera_id: str, messages: Iterator[tuple[Channel, Message]], *, decode: bool = True
) -> Iterator[Frame]:
    """Assemble frames from one camera's messages in file order; a frame is complete at its meta message."""
    pending: dict[int, _Pending] = {}
    t_colour, t_depth, t_meta = (
        topic(camera_id, "colour"),
        topic(camera_id, "depth"),
        topic(camera_id, "meta"),
    )
    for channel, msg in messages:
        if channel.topic == t_colour:
            img = CompressedImage()
            img.ParseFromString(msg.data)
            p = pending.setdefault(msg.sequence, _Pending())
            p.colour, p.colour_format = img.data, img.format
        elif channel.topic == t_depth:
            raw = RawImage()
            raw.ParseFromString(msg.data)
            pending.setdefault(msg.sequence, _Pending()).depth = raw
        elif channel.topic == t_meta:
            p = pending.pop(msg.sequence, _Pending())
            m = meta_json(msg.data)
            fmt: ColourFormat = "h265" if p.colour_format == "h265" else "jpeg"
            bgr: npt.NDArray[np.uint8] | None = None
            if decode and fmt == "jpeg" and p.colour is not None:
                decoded = cv2.imdecode(np.frombuffer(p.colour, np.uint8), cv2.IMREAD_COLOR)
                bgr = None if decoded is None else decoded.astype(np.uint8, copy=False)
            depth = decode_depth(p.depth) if (decode and p.depth is not None) else None
            ti = m.get("trigger_index")
            yield Frame(
                camera_id=camera_id,
                sequence=int(m["sequence"]),
                session=int(m["session"]),
                trigger_index=None if ti is None else int(ti),
                device_ts_s=float(m.get("device_ts_s", 0.0)),
                host_ts_s=float(m.get("host_ts_s", 0.0)),
                rig_ts_s=float(m["rig_ts_s"]),
                exposure_us=m.get("exposure_us"),
                iso=m.get("iso"),
                temperature_c=m.get("temperature_c"),
                log_time_ns=msg.log_time,
                colour_format=fmt,
                colour_data=p.colour or b"",
                colour_bgr=bgr,
                depth_mm=depth,
                record=msg.sequence,
            )


class Take:
    """A take folder opened for reading. Works on complete, recovered and crashed (``recording``) takes."""

    def __init__(self, path: Path, manifest: TakeManifest) -> None:
        self.path = path
        self.manifest = manifest
        self._index: SyncIndex | None = None
        self._index_loaded = False

    @classmethod
    def open(cls, path: Path | str) -> Take:
        path = Path(path)
        if not path.is_dir():
            raise TakeFormatError(
                f"{path} is not a folder: pass the take folder (<takes>/<take_id>)", path=path
            )
        return cls(path, read_manifest(path))

    @property
    def cameras(self) -> list[CameraStream]:
        return list(self.manifest.cameras)

    @property
    def camera_ids(self) -> list[str]:
        return [c.camera_id for c in self.manifest.cameras]

    @property
    def calibration(self) -> dict[str, Any] | None:
        return self.manifest.calibration

    @property
    def gt_path(self) -> Path | None:
        return None if self.manifest.gt is None else self.path / self.manifest.gt

    def mcap_path(self, camera_id: str) -> Path:
        if camera_id not in self.camera_ids:
            raise TakeFormatError(
                f"no camera {camera_id!r} in take {self.manifest.take_id} (cameras: {self.camera_ids})"
            )
        return self.path / f"{camera_id}.mcap"

    def frames(self, camera_id: str, *, decode: bool = True) -> Iterator[Frame]:
        """Frames of one camera in file order; stops quietly at a truncated tail (see verify())."""
        path = self.mcap_path(camera_id)
        if not path.exists():
            raise TakeCorruptError(f"{path} is missing: restore it or run recover()", path=path)
        result = ScanResult(path=path, file_size=path.stat().st_size)
        messages = iter_records_tolerant(path, result, fallback_channels=camera_channels(camera_id))
        yield from frames_from_messages(camera_id, messages, decode=decode)
        if result.damage:
            log.warning("%s: %d unreadable spans skipped (%d bytes; first: %s): run `rig takes verify`",
                        path, len(result.damage), result.damaged_bytes, result.error)  # fmt: skip

    def index(self) -> SyncIndex:
        """The sync index: from ``index.json``, or rebuilt by scanning the MCAPs when it is missing."""
        if not self._index_loaded:
            self._index = read_index(self.path)
            self._index_loaded = True
        if self._index is None:
            self._index = self.rebuild_index()
        return self._index

    def rebuild_index(self) -> SyncIndex:
        index: SyncIndex = {}
        for cid in self.camera_ids:
            for fr in self.frames(cid, decode=False):
                if fr.trigger_index is not None:
                    add_entry(index, fr.trigger_index, cid, IndexEntry(fr.record, fr.log_time_ns))
        return index

    def sync_sets(self) -> Iterator[dict[str, Frame]]:
        """Yield {camera_id: frame} per trigger index in increasing order (cameras that missed it are absent)."""
        iters = {cid: self.frames(cid) for cid in self.camera_ids}
        heads: dict[str, Frame | None] = {cid: self._next_triggered(it) for cid, it in iters.items()}
        while True:
            live = [f.trigger_index for f in heads.values() if f is not None and f.trigger_index is not None]
            if not live:
                return
            t = min(live)
            out: dict[str, Frame] = {}
            for cid, f in heads.items():
                if f is not None and f.trigger_index == t:
                    out[cid] = f
                    heads[cid] = self._next_triggered(iters[cid])
            yield out

    @staticmethod
    def _next_triggered(it: Iterator[Frame]) -> Frame | None:
        for f in it:
            if f.trigger_index is not None:
                return f
        return None

    def trigger_indices(self) -> list[int]:
        return sorted(self.index())

    def sync_set(self, trigger_index: int) -> dict[str, Frame]:
        """The frames of one trigger index (random access through the index)."""
        entries = self.index().get(trigger_index)
        if entries is None:
            raise KeyError(f"trigger index {trigger_index} not in take {self.manifest.take_id}")
        out: dict[str, Frame] = {}
        for cid, e in entries.items():
            fr = self._frame_at(cid, e)
            if fr is not None:
                out[cid] = fr
        return out

    def at_time(self, t_s: float) -> dict[str, Frame]:
        """The sync set whose rig time (first camera's log time) is nearest to ``t_s`` seconds."""
        idx = self.index()
        if not idx:
            raise KeyError(f"take {self.manifest.take_id} has no triggered frames")
        keys = sorted(idx)
        times = [min(e.log_time_ns for e in idx[k].values()) for k in keys]
        t_ns = round(t_s * 1e9)
        i = bisect.bisect_left(times, t_ns)
        cands = [j for j in (i - 1, i) if 0 <= j < len(keys)]
        best = min(cands, key=lambda j: abs(times[j] - t_ns))
        return self.sync_set(keys[best])

    def _frame_at(self, camera_id: str, entry: IndexEntry) -> Frame | None:
        path = self.mcap_path(camera_id)
        if has_summary(path):
            try:
                return self._frame_at_indexed(path, camera_id, entry)
            except Exception as e:  # a damaged summary or chunk (CRC, zstd/lz4 and record errors alike)
                log.warning("%s: indexed read failed (%s); scanning the file", path, e)
        for fr in self.frames(camera_id):  # no summary (crashed take), or a damaged one: scan
            if fr.record == entry.record:
                return fr
        return None

    @staticmethod
    def _frame_at_indexed(path: Path, camera_id: str, entry: IndexEntry) -> Frame | None:
        """One frame through the file's summary (seeking), every chunk read checked against its CRC."""
        with path.open("rb") as fh:
            reader = make_reader(fh, validate_crcs=True)
            msgs = (
                (ch, m)
                for _, ch, m in reader.iter_messages(
                    topics=[topic(camera_id, k) for k in ("colour", "depth", "meta")],
                    starting_at=entry.log_time_ns,
                    ending_at=entry.log_time_ns,
                    log_time_order=False,
                )
                if m.sequence == entry.record
            )
            for fr in frames_from_messages(camera_id, msgs):
                return fr
        return None
