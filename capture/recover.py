"""recover(): make a take left by a crashed writer readable and self-consistent again."""

from __future__ import annotations

import json
import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from capture.errors import TakeCorruptError, TakeStateError
from capture.index import IndexEntry, SyncIndex, add_entry, write_index
from capture.manifest import DropGap, Drops, atomic_write_bytes, fsync_dir, read_manifest, write_manifest
from capture.mcapio import ScanResult, has_summary, iter_records_tolerant, scan, topic
from capture.reader import frames_from_messages
from capture.records import Frame
from capture.writer import CHUNK_SIZE, PROFILE, CameraSummary, part_path

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class CameraRecovery:
    camera_id: str
    rewritten: bool  # False: the file was already finished and was kept as is
    frames_kept: int
    messages_discarded: int  # messages of frames whose meta (commit) record was lost
    trailing_bytes_discarded: int  # unreadable bytes at the end of the original file
    error: str | None  # why reading the original stopped


@dataclass(frozen=True, slots=True)
class RecoverReport:
    take_id: str
    cameras: dict[str, CameraRecovery] = field(default_factory=dict)

    @property
    def frames_kept(self) -> int:
        return sum(c.frames_kept for c in self.cameras.values())


def _rewrite(path: Path, camera_id: str) -> CameraRecovery:
    res = scan(path)
    committed = {m.sequence for ch, m in res.messages if ch.topic == topic(camera_id, "meta")}
    static = {topic(camera_id, "calibration"), topic(camera_id, "tf")}
    keep = [(ch, m) for ch, m in res.messages if m.sequence in committed or ch.topic in static]
    orig = path.with_name(path.name + ".orig")
    tmp = path.with_name(f".{path.name}.recover.tmp")
    os.replace(path, orig)
    with tmp.open("wb") as fh:
        w = Writer(fh, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        w.start(profile=PROFILE, library="rigcap-recover")
        schema_ids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in res.schemas.items()}
        channel_ids = {
            cid: w.register_channel(c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), c.metadata)
            for cid, c in res.channels.items()
        }
        for ch, m in keep:
            w.add_message(channel_ids[ch.id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()  # type: ignore[no-untyped-call]
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)
    return CameraRecovery(
        camera_id=camera_id,
        rewritten=True,
        frames_kept=len(committed),
        messages_discarded=len(res.messages) - len(keep),
        trailing_bytes_discarded=res.trailing_bytes,
        error=res.error,
    )


PART_RE = r"\.part(\d+)\.mcap"


def continuation_parts(take_dir: Path, camera_id: str) -> list[Path]:
    """The continuation files ``<cam>.part<k>.mcap`` (k >= 1) of a camera, in order."""
    found = []
    for p in take_dir.glob(f"{camera_id}.part*.mcap"):
        m = re.fullmatch(re.escape(camera_id) + PART_RE, p.name)
        if m:
            found.append((int(m.group(1)), p))
    return [p for _, p in sorted(found)]


def _frames_of(path: Path, camera_id: str) -> list[Frame]:
    res = ScanResult(path=path, file_size=path.stat().st_size)
    return list(frames_from_messages(camera_id, iter_records_tolerant(path, res), decode=False))


def _merge(take_dir: Path, camera_id: str, files: list[Path], offsets: list[int]) -> None:
    """Writes ``files`` (finished MCAPs of one camera, in time order) as one ``<cam>.mcap``, renumbering each
    file's records by its offset. Crash-safe: the new file is complete before a journal names the parts, and
    an interrupted merge is finished by the next recover()."""
    main = part_path(take_dir, camera_id, 0)
    tmp = main.with_name(f".{main.name}.merge.tmp")
    journal = main.with_name(f".{main.name}.merge.json")
    static = {topic(camera_id, "calibration"), topic(camera_id, "tf")}
    with tmp.open("wb") as fh:
        w = Writer(fh, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        w.start(profile=PROFILE, library="rigcap-merge")
        channel_ids: dict[str, int] = {}
        for k, (path, offset) in enumerate(zip(files, offsets, strict=True)):
            res = ScanResult(path=path, file_size=path.stat().st_size)
            committed = {
                m.sequence
                for ch, m in iter_records_tolerant(path, res)
                if ch.topic == topic(camera_id, "meta")
            }
            res = ScanResult(path=path, file_size=path.stat().st_size)
            schema_ids: dict[int, int] = {}
            for ch, m in iter_records_tolerant(path, res):
                if ch.topic not in channel_ids:
                    schema = res.schemas.get(ch.schema_id)
                    if schema is not None and ch.schema_id not in schema_ids:
                        schema_ids[ch.schema_id] = w.register_schema(
                            schema.name, schema.encoding, schema.data
                        )
                    channel_ids[ch.topic] = w.register_channel(
                        ch.topic, ch.message_encoding, schema_ids.get(ch.schema_id, 0), ch.metadata
                    )
                if ch.topic in static:
                    if k > 0:
                        continue  # the first part's calibration and pose stand for the camera
                elif m.sequence not in committed:
                    continue
                w.add_message(channel_ids[ch.topic], m.log_time, m.data, m.publish_time, m.sequence + offset)
        w.finish()  # type: ignore[no-untyped-call]
        fh.flush()
        os.fsync(fh.fileno())
    atomic_write_bytes(journal, json.dumps({"parts": [p.name for p in files[1:]]}).encode())
    _finish_merge(take_dir, camera_id)


def _finish_merge(take_dir: Path, camera_id: str) -> None:
    """Completes a merge whose journal exists (replace the main file, delete the parts, drop the journal)."""
    main = part_path(take_dir, camera_id, 0)
    tmp = main.with_name(f".{main.name}.merge.tmp")
    journal = main.with_name(f".{main.name}.merge.json")
    if not journal.exists():
        tmp.unlink(missing_ok=True)  # a merge that never reached its journal: the parts are intact
        return
    if tmp.exists():
        os.replace(tmp, main)
        fsync_dir(take_dir)
    for name in json.loads(journal.read_text())["parts"]:
        (take_dir / name).unlink(missing_ok=True)
    fsync_dir(take_dir)
    journal.unlink()


def _median_period(frames: list[Frame]) -> float | None:
    if len(frames) < 3:
        return None
    dt = np.diff(np.array([f.rig_ts_s for f in frames]))
    dt = dt[dt > 0]
    return float(np.median(dt)) if dt.size else None


def recover_camera(take_dir: Path, camera_id: str) -> tuple[CameraRecovery, CameraSummary]:
    """Makes one camera's MCAP readable (rewritten when it lacks a summary), merges the continuation parts a
    worker restart left (``<cam>.part<k>.mcap``) into it, and summarises what it holds: frames, the index,
    and every gap (sequence gaps, reconnects and restarts counted from the time they span)."""
    _finish_merge(take_dir, camera_id)
    mcap_path = part_path(take_dir, camera_id, 0)
    if not mcap_path.exists():
        orig = mcap_path.with_name(mcap_path.name + ".orig")
        if orig.exists():  # an earlier recover() was interrupted: start again from the original
            os.replace(orig, mcap_path)
        else:
            raise TakeCorruptError(
                f"{mcap_path} is missing: nothing to recover for {camera_id}", path=mcap_path
            )
    files = [mcap_path, *continuation_parts(take_dir, camera_id)]
    rewritten = False
    discarded = trailing = 0
    error: str | None = None
    for f in files:
        orig = f.with_name(f.name + ".orig")
        if not f.exists() and orig.exists():
            os.replace(orig, f)
        if has_summary(f):
            res = scan(f)
            trailing += res.trailing_bytes
            error = error or res.error
        else:
            r = _rewrite(f, camera_id)
            rewritten = True
            discarded += r.messages_discarded
            trailing += r.trailing_bytes_discarded
            error = error or r.error
            f.with_name(f.name + ".orig").unlink(missing_ok=True)  # the rewrite is complete and fsynced
    per_file = [_frames_of(f, camera_id) for f in files]
    offsets = list(np.cumsum([0] + [max((fr.record for fr in fs), default=-1) + 1 for fs in per_file[:-1]]))
    offsets = [int(o) for o in offsets]
    period = _median_period([fr for fs in per_file for fr in fs])
    gaps: list[DropGap] = []
    index: list[tuple[int, IndexEntry]] = []
    prev: Frame | None = None
    n = 0
    for k, (fs, offset) in enumerate(zip(per_file, offsets, strict=True)):
        for i, fr in enumerate(fs):
            n += 1
            if prev is not None:
                if k > 0 and i == 0:
                    reason = "camera worker restarted (continued in a new part)"
                    lost = _frames_between(prev, fr, period)
                elif fr.session != prev.session:
                    reason = "camera disconnected (reconnected as a new session)"
                    lost = _frames_between(prev, fr, period)
                else:
                    reason, lost = "sequence gap", fr.sequence - prev.sequence - 1
                if lost > 0:
                    gaps.append(DropGap(camera_id=camera_id, count=lost, reason=reason,
                                        after_sequence=prev.sequence, rig_ts_s=prev.rig_ts_s))  # fmt: skip
            prev = fr
            if fr.trigger_index is not None:
                index.append((fr.trigger_index, IndexEntry(fr.record + offset, fr.log_time_ns)))
    if len(files) > 1:
        _merge(take_dir, camera_id, files, offsets)
    flat = [fr for fs in per_file for fr in fs]
    result = CameraRecovery(camera_id, rewritten or len(files) > 1, n, discarded, trailing, error)
    first = flat[0].rig_ts_s if flat else None
    last = flat[-1].rig_ts_s if flat else None
    return result, CameraSummary(camera_id, n, first, last, tuple(gaps), tuple(index))


def _frames_between(a: Frame, b: Frame, period: float | None) -> int:
    if period is None or period <= 0:
        return 0
    return max(0, round((b.rig_ts_s - a.rig_ts_s) / period) - 1)


def recover(path: Path | str) -> RecoverReport:
    """Rebuild MCAP summaries, ``index.json`` and manifest counts of a take whose writer never closed.

    Each MCAP without a summary is rewritten from what is readable (the original is kept as ``.orig`` until
    the rewrite is fsynced); continuation parts are merged in. Status becomes ``recovered``; the drops are
    rebuilt from the files; the report says what was lost.
    """
    take_dir = Path(path)
    m = read_manifest(take_dir)
    if m.status == "complete":
        raise TakeStateError(
            f"take {m.take_id} is complete: there is nothing to recover (run verify() instead)"
        )
    results: dict[str, CameraRecovery] = {}
    index: SyncIndex = {}
    counts: dict[str, int] = {}
    starts: list[float] = []
    stops: list[float] = []
    gaps: list[DropGap] = []
    for cam in m.cameras:
        cid = cam.camera_id
        results[cid], summary = recover_camera(take_dir, cid)
        counts[cid] = summary.count
        gaps += summary.gaps
        if summary.first_rig_ts_s is not None and summary.last_rig_ts_s is not None:
            starts.append(summary.first_rig_ts_s)
            stops.append(summary.last_rig_ts_s)
        for t, e in summary.index:
            add_entry(index, t, cid, e)
    write_index(take_dir, index, [c.camera_id for c in m.cameras])
    recovery = {
        cid: {
            "frames_kept": r.frames_kept,
            "frames_in_manifest_before": m.frame_counts.get(cid),
            "messages_discarded": r.messages_discarded,
            "trailing_bytes_discarded": r.trailing_bytes_discarded,
            "rewritten": r.rewritten,
        }
        for cid, r in results.items()
    }
    m = m.model_copy(
        update={
            "status": "recovered",
            "frame_counts": counts,
            "start_rig_ts_s": min(starts) if starts else None,
            "stop_rig_ts_s": max(stops) if stops else None,
            "recovery": recovery,
            "drops": Drops(count=sum(g.count for g in gaps), gaps=gaps),
        }
    )
    write_manifest(take_dir, m)
    log.info("take %s recovered: %s", m.take_id, recovery)
    return RecoverReport(take_id=m.take_id, cameras=results)
