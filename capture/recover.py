"""recover(): make a take left by a crashed writer readable and self-consistent again."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

from mcap.writer import CompressionType, Writer

from capture.errors import TakeCorruptError, TakeStateError
from capture.index import IndexEntry, SyncIndex, add_entry, write_index
from capture.manifest import DropGap, fsync_dir, read_manifest, write_manifest
from capture.mcapio import has_summary, scan, topic
from capture.reader import frames_from_messages
from capture.writer import CHUNK_SIZE, PROFILE, CameraSummary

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


def recover_camera(take_dir: Path, camera_id: str) -> tuple[CameraRecovery, CameraSummary]:
    """Makes one camera's MCAP readable (rewritten when it lacks a summary) and summarises what it holds."""
    mcap_path = take_dir / f"{camera_id}.mcap"
    if not mcap_path.exists():
        orig = mcap_path.with_name(mcap_path.name + ".orig")
        if orig.exists():  # an earlier recover() was interrupted: start again from the original
            os.replace(orig, mcap_path)
        else:
            raise TakeCorruptError(
                f"{mcap_path} is missing: nothing to recover for {camera_id}", path=mcap_path
            )
    if has_summary(mcap_path):
        res = scan(mcap_path)
        result = CameraRecovery(camera_id, False, 0, 0, res.trailing_bytes, res.error)
    else:
        result = _rewrite(mcap_path, camera_id)
    n = 0
    first: float | None = None
    last: float | None = None
    gaps: list[DropGap] = []
    index: list[tuple[int, IndexEntry]] = []
    prev: tuple[int, int] | None = None
    for fr in frames_from_messages(camera_id, iter(scan(mcap_path).messages), decode=False):
        n += 1
        first = fr.rig_ts_s if first is None else first
        if prev is not None and fr.session == prev[0] and fr.sequence > prev[1] + 1:
            gaps.append(DropGap(camera_id=camera_id, count=fr.sequence - prev[1] - 1, reason="sequence gap",
                                after_sequence=prev[1], rig_ts_s=last))  # fmt: skip
        prev, last = (fr.session, fr.sequence), fr.rig_ts_s
        if fr.trigger_index is not None:
            index.append((fr.trigger_index, IndexEntry(fr.record, fr.log_time_ns)))
    if not result.rewritten:
        result = CameraRecovery(camera_id, False, n, 0, result.trailing_bytes_discarded, result.error)
    return result, CameraSummary(camera_id, n, first, last, tuple(gaps), tuple(index))


def recover(path: Path | str) -> RecoverReport:
    """Rebuild MCAP summaries, ``index.json`` and manifest counts of a take whose writer never closed.

    Each MCAP without a summary is rewritten from what is readable (original kept as ``.orig`` until
    the new manifest is written). Status becomes ``recovered``; the report says what was lost.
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
    origs: list[Path] = []
    for cam in m.cameras:
        cid = cam.camera_id
        results[cid], summary = recover_camera(take_dir, cid)
        if results[cid].rewritten:
            origs.append(take_dir / f"{cid}.mcap.orig")
        counts[cid] = summary.count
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
        }
    )
    write_manifest(take_dir, m)
    for o in origs:
        o.unlink(missing_ok=True)
    log.info("take %s recovered: %s", m.take_id, recovery)
    return RecoverReport(take_id=m.take_id, cameras=results)
