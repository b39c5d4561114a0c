"""recover(): make a take readable and self-consistent again after a crash or damage, losing no intact frame.

Each camera file is read front to back with every chunk checked against its CRC (``capture.mcapio.scan``); past
a damaged chunk the scan picks up at the next good one. A file that is not clean (no summary, a torn tail, a
damaged chunk, an index that disagrees) is written again beside it from every complete frame it holds; the
original is then moved, never deleted or overwritten, into ``<take>/originals/`` (until the user removes it or
passes ``discard_originals``). Every lost span becomes a gap with its reason, and the take's sync statistics are
rebuilt from its index.
"""

from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from mcap.records import Channel, Message
from mcap.writer import CompressionType

from capture.errors import TakeCorruptError, TakeFormatError
from capture.index import IndexEntry, SyncIndex, add_entry, sync_stats_from_index, write_index
from capture.manifest import (
    CameraStream,
    DropGap,
    Drops,
    TakeManifest,
    atomic_write_bytes,
    fsync_dir,
    read_manifest,
    validate_take_id,
    write_manifest,
)
from capture.mcapio import (
    ScanResult,
    camera_channels,
    has_summary,
    iter_records_tolerant,
    meta_json,
    scan,
    topic,
)
from capture.reader import frames_from_messages
from capture.records import Frame
from capture.writer import (
    CameraSummary,
    drop_progress,
    open_mcap_writer,
    part_path,
    read_progress,
    register_camera_channels,
    static_messages,
)

log = logging.getLogger(__name__)

OriginalsMode = Literal["keep", "damaged", "discard"]
ORIGINALS_DIR = "originals"  # inside the take: the files recover() replaced, as they were
REASON_DAMAGED = "unreadable in the file (damaged or torn: see recovery)"
REASON_TAIL = "lost at the end of the take (not yet on disk when the recording stopped)"
REASON_NOTHING = "nothing of this camera could be read back (see recovery)"
REASON_HEAD = "missing at the start of the take (the camera began recording late)"


@dataclass(frozen=True, slots=True)
class CameraRecovery:
    camera_id: str
    rewritten: bool  # False: the file was clean and kept as it is
    frames_kept: int
    frames_lost: int  # frames the file had numbered but that could not be read back (damage, torn tail)
    messages_discarded: int  # messages of frames that were not complete (their meta, colour or depth lost)
    trailing_bytes_discarded: int  # unreadable bytes at the end of the original file
    damaged_bytes: int  # unreadable bytes anywhere in the original (the tail included)
    damage: tuple[str, ...] = ()  # each unreadable span and why
    originals: tuple[str, ...] = ()  # where the replaced files are kept (relative to the take)
    error: str | None = None  # the first damage's reason


@dataclass(frozen=True, slots=True)
class RecoverReport:
    take_id: str
    cameras: dict[str, CameraRecovery] = field(default_factory=dict)
    nothing_to_do: bool = False  # a complete take whose files were all clean: left as it was
    gaps_added: int = 0  # frames recorded as lost by this recover (end points, damage)

    @property
    def frames_kept(self) -> int:
        return sum(c.frames_kept for c in self.cameras.values())

    @property
    def frames_lost(self) -> int:
        return sum(c.frames_lost for c in self.cameras.values())


def _static_topics(camera_id: str) -> set[str]:
    """The topics a camera's file writes once, before its first frame (calibration, pose)."""
    return {topic(camera_id, "calibration"), topic(camera_id, "tf")}


# -- one file -------------------------------------------------------------------------------------------
def _complete_messages(
    res: ScanResult, camera_id: str
) -> tuple[list[tuple[Channel, Message]], list[tuple[Channel, Message]], int]:
    """(static messages, messages of complete frames, messages discarded). A frame is complete when its meta,
    its colour and (if its meta says it has one) its depth were all read; partial frames are discarded."""
    t_colour, t_depth, t_meta = (topic(camera_id, k) for k in ("colour", "depth", "meta"))
    static_topics = _static_topics(camera_id)
    parts: dict[int, set[str]] = {}
    has_depth: dict[int, bool] = {}
    static: list[tuple[Channel, Message]] = []
    for ch, m in res.messages:
        if ch.topic in static_topics:
            static.append((ch, m))
            continue
        parts.setdefault(m.sequence, set()).add(ch.topic)
        if ch.topic == t_meta:
            try:
                has_depth[m.sequence] = bool(meta_json(m.data).get("has_depth", False))
            except ValueError:
                parts[m.sequence].discard(t_meta)  # a meta that does not parse commits nothing
    complete = {
        r
        for r, got in parts.items()
        if t_meta in got and t_colour in got and (t_depth in got or not has_depth.get(r, False))
    }
    frames = [(ch, m) for ch, m in res.messages if ch.topic not in static_topics and m.sequence in complete]
    discarded = len(res.messages) - len(static) - len(frames)
    return static, frames, discarded


def _write_file(
    dst: Path,
    cam: CameraStream,
    static: list[tuple[Channel, Message]],
    frames: Iterable[tuple[Channel, Message, int]],
    *,
    library: str,
) -> None:
    """Writes a clean MCAP of one camera: its static messages (made from the manifest when none survived),
    then ``frames`` as (channel, message, record offset); fsynced. Raises OSError (a full disk) with ``dst``
    removed."""
    cid = cam.camera_id
    try:
        with dst.open("xb") as fh:
            w = open_mcap_writer(fh, CompressionType.ZSTD, library=library)
            ids = register_camera_channels(w, cid)
            kind_of = {topic(cid, k): k for k in ids}
            first: int | None = None
            for ch, m, offset in frames:
                if first is None:
                    first = m.log_time
                    if static:
                        for sch, sm in static:
                            w.add_message(ids[kind_of[sch.topic]], sm.log_time, sm.data, sm.publish_time, 0)
                    else:
                        for kind, data in static_messages(cam, m.log_time):
                            w.add_message(ids[kind], m.log_time, data, m.publish_time, 0)
                w.add_message(ids[kind_of[ch.topic]], m.log_time, m.data, m.publish_time, m.sequence + offset)
            w.finish()  # type: ignore[no-untyped-call]
            fh.flush()
            os.fsync(fh.fileno())
    except BaseException:
        dst.unlink(missing_ok=True)
        raise


def _keep_original(take_dir: Path, path: Path, discard: bool) -> str | None:
    """Moves a replaced file into ``originals/`` (a new name if one is there already), or deletes it when the
    caller asked to discard originals. Returns where it is kept (relative to the take)."""
    if discard:
        path.unlink(missing_ok=True)
        return None
    keep = take_dir / ORIGINALS_DIR
    keep.mkdir(exist_ok=True)
    dst = keep / path.name
    k = 1
    while dst.exists():
        dst = keep / f"{path.stem}.{k}{path.suffix}"
        k += 1
    os.replace(path, dst)
    fsync_dir(keep)
    return str(dst.relative_to(take_dir))


def _tmp_of(path: Path) -> Path:
    return path.with_name(f".{path.name}.recover.tmp")


def _resume_interrupted(take_dir: Path, path: Path) -> None:
    """Finishes what an interrupted recover() left: its finished copy is put in place, or an original that was
    moved (legacy ``.orig`` or ``originals/``) is put back."""
    tmp = _tmp_of(path)
    if path.exists():
        tmp.unlink(missing_ok=True)  # a copy that was never put in place: the file it copies is still there
        return
    if tmp.exists() and has_summary(tmp):
        os.replace(tmp, path)
        fsync_dir(take_dir)
        return
    tmp.unlink(missing_ok=True)
    legacy = path.with_name(path.name + ".orig")
    if legacy.exists():
        os.replace(legacy, path)
        return
    pattern = re.compile(re.escape(path.stem) + r"(\.\d+)?" + re.escape(path.suffix))
    kept = sorted(
        (p for p in (take_dir / ORIGINALS_DIR).glob(f"*{path.suffix}") if pattern.fullmatch(p.name)),
        key=lambda p: p.stat().st_mtime,
    )
    if kept:
        os.replace(kept[-1], path)


@dataclass
class _FileState:
    path: Path
    frames: list[Frame]  # complete frames, in file order (records as written)
    recovery: CameraRecovery
    expected_frames: int | None  # frames the file's own summary says it holds (a finished file)


def _only_unfinished(res: ScanResult) -> bool:
    """The file is as a writer stopped mid-take leaves it and nothing else: complete chunks, at most a torn tail
    (the chunk being written, unreadable anyway), no summary; no damage inside, nothing that disagrees."""
    return (
        all(d.end >= res.file_size for d in res.damage)
        and not res.index_problems
        and res.summary_ok is not False
        and res.data_crc_ok is not False
        and not res.unknown_channel_messages
    )


def _repair_file(take_dir: Path, cam: CameraStream, path: Path, originals_mode: OriginalsMode) -> _FileState:
    cid = cam.camera_id
    res = scan(path, fallback_channels=camera_channels(cid))
    static, kept, discarded = _complete_messages(res, cid)
    meta_channel = next(
        (ch.id for ch in res.summary_channels.values() if ch.topic == topic(cid, "meta")), None
    )
    expected = res.summary_counts.get(meta_channel) if meta_channel is not None else None
    frames = list(frames_from_messages(cid, iter(kept), decode=False))
    numbered = max((f.record for f in frames), default=-1) + 1
    if expected is not None:
        numbered = max(numbered, expected)
    damage = tuple(f"bytes {d.start}-{d.end}: {d.reason}" for d in res.damage)
    damage += tuple(res.index_problems)
    if res.summary_ok is False:
        damage += ("the summary's CRC or records are wrong",)
    if res.data_crc_ok is False:
        damage += ("the data section's CRC does not match (a record outside the chunks changed)",)
    originals: tuple[str, ...] = ()
    if not res.clean:
        tmp = _tmp_of(path)
        tmp.unlink(missing_ok=True)
        try:
            _write_file(tmp, cam, static, ((ch, m, 0) for ch, m in kept), library="rigcap-recover")
        except OSError as e:
            raise TakeCorruptError(
                f"{cid}: cannot write the recovered copy of {path.name} beside it ({e}); the original is "
                "untouched: free some space and run recover again",
                path=path,
            ) from e
        discard = originals_mode == "discard" or (originals_mode == "damaged" and _only_unfinished(res))
        kept_at = _keep_original(take_dir, path, discard)
        os.replace(tmp, path)
        fsync_dir(take_dir)
        originals = () if kept_at is None else (kept_at,)
    rec = CameraRecovery(
        camera_id=cid,
        rewritten=not res.clean,
        frames_kept=len(frames),
        frames_lost=numbered - len(frames),
        messages_discarded=discarded,
        trailing_bytes_discarded=res.trailing_bytes,
        damaged_bytes=res.damaged_bytes,
        damage=damage,
        originals=originals,
        error=res.error,
    )
    return _FileState(path, frames, rec, expected)


# -- continuation parts ---------------------------------------------------------------------------------
PART_RE = r"\.part(\d+)\.mcap"


def continuation_parts(take_dir: Path, camera_id: str) -> list[Path]:
    """The continuation files ``<cam>.part<k>.mcap`` (k >= 1) of a camera, in order."""
    found = []
    for p in take_dir.glob(f"{camera_id}.part*.mcap"):
        m = re.fullmatch(re.escape(camera_id) + PART_RE, p.name)
        if m:
            found.append((int(m.group(1)), p))
    return [p for _, p in sorted(found)]


def _merge(take_dir: Path, cam: CameraStream, files: list[Path], offsets: list[int]) -> None:
    """Writes ``files`` (clean MCAPs of one camera, in time order) as one ``<cam>.mcap``, renumbering each
    file's records by its offset. Every frame of every part is carried over (the parts were made clean
    first), so the parts are deleted once the merged file is in place. Crash-safe: the new file is complete
    before a journal names the parts, and an interrupted merge is finished by the next recover()."""
    cid = cam.camera_id
    main = part_path(take_dir, cid, 0)
    tmp = main.with_name(f".{main.name}.merge.tmp")
    journal = main.with_name(f".{main.name}.merge.json")
    static_topics = _static_topics(cid)
    static: list[tuple[Channel, Message]] = []  # the first part's, written before its first frame
    head = ScanResult(path=files[0], file_size=files[0].stat().st_size)
    for ch, m in iter_records_tolerant(files[0], head, fallback_channels=camera_channels(cid)):
        if ch.topic not in static_topics:
            break
        static.append((ch, m))

    def frames() -> Iterable[tuple[Channel, Message, int]]:
        for path, offset in zip(files, offsets, strict=True):
            res = ScanResult(path=path, file_size=path.stat().st_size)
            for ch, m in iter_records_tolerant(path, res, fallback_channels=camera_channels(cid)):
                if ch.topic not in static_topics:
                    yield ch, m, offset

    tmp.unlink(missing_ok=True)
    _write_file(tmp, cam, static, frames(), library="rigcap-merge")
    atomic_write_bytes(journal, json.dumps({"parts": [p.name for p in files[1:]]}).encode())
    _finish_merge(take_dir, cid)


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
        validate_take_id(Path(name).stem.split(".")[0])  # a journal never names a file outside the take
        (take_dir / Path(name).name).unlink(missing_ok=True)
    fsync_dir(take_dir)
    journal.unlink()


# -- one camera -----------------------------------------------------------------------------------------
def _median_period(frames: list[Frame]) -> float | None:
    if len(frames) < 3:
        return None
    dt = np.diff(np.array([f.rig_ts_s for f in frames]))
    dt = dt[dt > 0]
    return float(np.median(dt)) if dt.size else None


def _frames_between(a: Frame, b: Frame, period: float | None) -> int:
    if period is None or period <= 0:
        return 0
    return max(0, round((b.rig_ts_s - a.rig_ts_s) / period) - 1)


@dataclass(frozen=True, slots=True)
class CameraResult:
    recovery: CameraRecovery
    summary: CameraSummary
    period_s: float | None
    first_trigger: int | None
    last_trigger: int | None
    lead_lost: int = 0  # frames before the first readable one already counted as lost in the file
    tail_lost: int = 0  # frames after the last readable one already counted (from the file's own summary)


def recover_camera_files(
    take_dir: Path, cam: CameraStream, *, originals: OriginalsMode = "keep"
) -> CameraResult:
    """Makes one camera's MCAP clean (rewritten from its complete frames when it is not), merges the
    continuation parts a worker restart left (``<cam>.part<k>.mcap``) into it, and summarises what it holds:
    frames, the index, and every gap (frames lost in the file, device sequence gaps, reconnects and restarts
    counted from the time they span). ``originals``: what becomes of a file that is written again: ``keep`` (in
    ``originals/``), ``discard``, or ``damaged`` (kept only when it held more than a writer stopped mid-take
    leaves: damage inside, a wrong summary or index)."""
    cid = validate_take_id(cam.camera_id)
    _finish_merge(take_dir, cid)
    mcap_path = part_path(take_dir, cid, 0)
    _resume_interrupted(take_dir, mcap_path)
    if not mcap_path.exists():
        raise TakeCorruptError(f"{mcap_path} is missing: nothing to recover for {cid}", path=mcap_path)
    files = [mcap_path, *continuation_parts(take_dir, cid)]
    states = [_repair_file(take_dir, cam, f, originals) for f in files]
    per_file = [s.frames for s in states]
    offsets = [
        int(o)
        for o in np.cumsum([0] + [max((fr.record for fr in fs), default=-1) + 1 for fs in per_file[:-1]])
    ]
    flat = [fr for fs in per_file for fr in fs]
    period = _median_period(flat)
    gaps: list[DropGap] = []
    index: list[tuple[int, IndexEntry]] = []
    prev: Frame | None = None
    lead_lost = tail_lost = 0
    for k, (st, offset) in enumerate(zip(states, offsets, strict=True)):
        for i, fr in enumerate(st.frames):
            if prev is not None:
                in_file = fr.record - prev.record - 1 if not (k > 0 and i == 0) else 0
                if in_file > 0:
                    gaps.append(DropGap(camera_id=cid, count=in_file, reason=REASON_DAMAGED,
                                        after_sequence=prev.sequence, rig_ts_s=prev.rig_ts_s))  # fmt: skip
                if k > 0 and i == 0:
                    reason = "camera worker restarted (continued in a new part)"
                    lost = _frames_between(prev, fr, period)
                elif fr.session != prev.session:
                    reason = "camera disconnected or its pipeline reopened (a new session)"
                    lost = _frames_between(prev, fr, period) - max(0, in_file)
                else:
                    reason, lost = "sequence gap", fr.sequence - prev.sequence - 1 - max(0, in_file)
                if lost > 0:
                    gaps.append(DropGap(camera_id=cid, count=lost, reason=reason,
                                        after_sequence=prev.sequence, rig_ts_s=prev.rig_ts_s))  # fmt: skip
            elif fr.record > 0 and k == 0:  # the file's first frames were unreadable
                lead_lost = fr.record
                gaps.append(DropGap(camera_id=cid, count=fr.record, reason=REASON_DAMAGED,
                                    after_sequence=None, rig_ts_s=None))  # fmt: skip
            prev = fr
            if fr.trigger_index is not None:
                index.append((fr.trigger_index, IndexEntry(fr.record + offset, fr.log_time_ns)))
        # frames the file's own summary counts beyond its last readable one (a damaged last chunk)
        if st.expected_frames is not None and st.frames:
            tail = st.expected_frames - 1 - st.frames[-1].record
            if tail > 0:
                tail_lost = tail if k == len(states) - 1 else 0
                last = st.frames[-1]
                gaps.append(DropGap(camera_id=cid, count=tail, reason=REASON_DAMAGED,
                                    after_sequence=last.sequence, rig_ts_s=last.rig_ts_s))  # fmt: skip
    if len(files) > 1:
        _merge(take_dir, cam, files, offsets)
    recs = [s.recovery for s in states]
    merged = CameraRecovery(
        camera_id=cid,
        rewritten=any(r.rewritten for r in recs) or len(files) > 1,
        frames_kept=len(flat),
        frames_lost=sum(r.frames_lost for r in recs),
        messages_discarded=sum(r.messages_discarded for r in recs),
        trailing_bytes_discarded=sum(r.trailing_bytes_discarded for r in recs),
        damaged_bytes=sum(r.damaged_bytes for r in recs),
        damage=tuple(f"{s.path.name}: {d}" for s in states for d in s.recovery.damage),
        originals=tuple(o for r in recs for o in r.originals),
        error=next((r.error for r in recs if r.error), None),
    )
    triggers = [fr.trigger_index for fr in flat if fr.trigger_index is not None]
    summary = CameraSummary(
        cid,
        len(flat),
        flat[0].rig_ts_s if flat else None,
        flat[-1].rig_ts_s if flat else None,
        tuple(gaps),
        tuple(index),
    )
    return CameraResult(merged, summary, period, min(triggers, default=None), max(triggers, default=None),
                        lead_lost, tail_lost)  # fmt: skip


def recover_camera(take_dir: Path, camera_id: str) -> tuple[CameraRecovery, CameraSummary]:
    """:func:`recover_camera_files` for a camera of the take's manifest, as the daemon's commit uses it: the file a
    worker stopped mid-take left (killed, restarted, a write error) is replaced by its clean copy, and kept in
    ``originals/`` only if it held damage (a take is not doubled on disk by every worker restart)."""
    m = read_manifest(take_dir)
    cam = next((c for c in m.cameras if c.camera_id == camera_id), None)
    if cam is None:
        raise TakeFormatError(f"no camera {camera_id!r} in take {m.take_id}")
    r = recover_camera_files(take_dir, cam, originals="damaged")
    return r.recovery, r.summary


# -- the take -------------------------------------------------------------------------------------------
def _end_point_gaps(
    results: dict[str, CameraResult],
    fps_hint: float | None,
    t_start: float | None,
    t_end: float | None,
    newest: dict[str, float | None],
) -> list[DropGap]:
    """Each camera's loss at the take's ends: frames missing before its first frame and after its last one,
    counted in trigger indices when the take has them (exact), else in frame periods; or, when more, the frames
    up to the newest one any camera's recorder had taken (``newest``: their progress files), which the crash kept
    from reaching the disk."""
    firsts = [r.first_trigger for r in results.values() if r.first_trigger is not None]
    lasts = [r.last_trigger for r in results.values() if r.last_trigger is not None]
    # the latest evidence that the take was running: the newest frame any recorder had taken
    latest = max((t for t in newest.values() if t is not None), default=None)
    gaps: list[DropGap] = []
    for cid, r in results.items():
        s = r.summary
        period = r.period_s or (1.0 / fps_hint if fps_hint else None)
        if s.first_rig_ts_s is None or s.last_rig_ts_s is None:  # nothing readable: the whole take is lost
            if firsts:
                whole = max(lasts) - min(firsts) + 1
            elif period and t_start is not None and t_end is not None:
                whole = round((t_end - t_start) / period) + 1
            else:
                continue
            whole -= r.lead_lost
            if whole > 0:
                gaps.append(DropGap(camera_id=cid, count=whole, reason=REASON_NOTHING, after_sequence=None,
                                    rig_ts_s=None))  # fmt: skip
            continue
        if r.first_trigger is not None and firsts:
            head = r.first_trigger - min(firsts)
            tail = max(lasts) - (r.last_trigger if r.last_trigger is not None else max(lasts))
        elif period:
            head = 0 if t_start is None else max(0, round((s.first_rig_ts_s - t_start) / period))
            tail = 0 if t_end is None else max(0, round((t_end - s.last_rig_ts_s) / period))
        else:
            continue
        if latest is not None and period:  # the take ran until then: the camera's unflushed tail, or more
            tail = max(tail, round((latest - s.last_rig_ts_s) / period))
        head, tail = head - r.lead_lost, tail - r.tail_lost  # those are gaps already, with their reason
        if head > 0:
            gaps.append(
                DropGap(camera_id=cid, count=head, reason=REASON_HEAD, after_sequence=None, rig_ts_s=None)
            )
        if tail > 0:
            gaps.append(DropGap(camera_id=cid, count=tail, reason=REASON_TAIL, after_sequence=None,
                                rig_ts_s=s.last_rig_ts_s))  # fmt: skip
    return gaps


def _rate_hz(m: TakeManifest) -> float | None:
    """The take's frame rate from its rig config (the trigger box's rate, else the first camera's)."""
    cfg = m.rig_config
    box = cfg.get("trigger_box")
    if isinstance(box, dict) and box.get("enabled", True) and isinstance(box.get("rate_hz"), (int, float)):
        return float(box["rate_hz"])
    cams = cfg.get("cameras")
    if (
        isinstance(cams, list)
        and cams
        and isinstance(cams[0], dict)
        and isinstance(cams[0].get("fps"), (int, float))
    ):
        return float(cams[0]["fps"])
    return None


def _needs_repair(take_dir: Path, m: TakeManifest) -> bool:
    for cam in m.cameras:
        p = part_path(take_dir, cam.camera_id, 0)
        if not p.exists() or continuation_parts(take_dir, cam.camera_id):
            return True
        res = ScanResult(path=p, file_size=p.stat().st_size)
        for _ in iter_records_tolerant(p, res, fallback_channels=camera_channels(cam.camera_id)):
            pass
        if not res.clean:
            return True
    return False


def recover(path: Path | str, *, discard_originals: bool = False) -> RecoverReport:
    """Rebuilds a take after a crash, or repairs a finished take with damaged files.

    Every camera file that is not clean is written again beside itself from every complete frame it holds (the
    original moved to ``originals/``, or deleted with ``discard_originals``); continuation parts are merged in.
    ``index.json``, the frame counts, the gaps (damage, restarts, each camera's loss at the take's ends) and the
    sync statistics are rebuilt; status becomes ``recovered``; the report says what was kept and lost. A
    finished take whose files are all clean is left as it is (``nothing_to_do``).
    """
    take_dir = Path(path)
    m = read_manifest(take_dir)
    if m.status != "recording" and not _needs_repair(take_dir, m):
        log.info("take %s: every file is clean, nothing to recover", m.take_id)
        return RecoverReport(take_id=m.take_id, nothing_to_do=True)
    mode: OriginalsMode = "discard" if discard_originals else "keep"
    results = {cam.camera_id: recover_camera_files(take_dir, cam, originals=mode) for cam in m.cameras}
    index: SyncIndex = {}
    for cid, r in results.items():
        for t, e in r.summary.index:
            add_entry(index, t, cid, e)
    ids = [c.camera_id for c in m.cameras]
    write_index(take_dir, index, ids)
    starts = [r.summary.first_rig_ts_s for r in results.values() if r.summary.first_rig_ts_s is not None]
    stops = [r.summary.last_rig_ts_s for r in results.values() if r.summary.last_rig_ts_s is not None]
    t_start = m.start_rig_ts_s if m.start_rig_ts_s is not None else min(starts, default=None)
    t_end = m.stop_rig_ts_s if m.stop_rig_ts_s is not None else max(stops, default=None)
    file_gaps = [g for r in results.values() for g in r.summary.gaps]
    if m.status == "recording":  # after a crash: everything is rebuilt from the files
        newest = {cid: read_progress(take_dir, cid) for cid in ids}
        gaps = file_gaps + _end_point_gaps(results, _rate_hz(m), t_start, t_end, newest)
        added = sum(g.count for g in gaps)
    else:  # a finished take: its gaps stand (queue overflows, restarts); add what the damage lost
        gaps = list(m.drops.gaps)
        new = [g for g in file_gaps if g.reason == REASON_DAMAGED and g not in gaps]
        gaps += new
        added = sum(g.count for g in new)
    recovery: dict[str, dict[str, Any]] = {
        cid: {
            "frames_kept": r.recovery.frames_kept,
            "frames_in_manifest_before": m.frame_counts.get(cid),
            "frames_lost_in_file": r.recovery.frames_lost,
            "messages_discarded": r.recovery.messages_discarded,
            "trailing_bytes_discarded": r.recovery.trailing_bytes_discarded,
            "damaged_bytes": r.recovery.damaged_bytes,
            "damage": list(r.recovery.damage),
            "originals": list(r.recovery.originals),
            "rewritten": r.recovery.rewritten,
        }
        for cid, r in results.items()
    }
    recovery["_take"] = {"status_before": m.status}
    sync_stats = {**m.sync_stats, **sync_stats_from_index(index, ids)}
    m = m.model_copy(
        update={
            "status": "recovered",
            "frame_counts": {cid: r.summary.count for cid, r in results.items()},
            "start_rig_ts_s": t_start,
            "stop_rig_ts_s": t_end,
            "recovery": recovery,
            "drops": Drops(count=sum(g.count for g in gaps), gaps=gaps),
            "sync_stats": sync_stats,
        }
    )
    write_manifest(take_dir, m)
    drop_progress(take_dir, ids)
    log.info("take %s recovered: %s", m.take_id, recovery)
    return RecoverReport(
        take_id=m.take_id, cameras={cid: r.recovery for cid, r in results.items()}, gaps_added=added
    )
