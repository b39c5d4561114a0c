"""verify(): check a take against its manifest and index."""

from __future__ import annotations

import statistics
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Channel, Message

from capture.errors import TakeFormatError
from capture.index import read_index, sync_stats_from_index
from capture.mcapio import ScanResult, camera_channels, has_summary, iter_records_tolerant, topic
from capture.reader import Take, frames_from_messages
from capture.recover import ORIGINALS_DIR


@dataclass(frozen=True, slots=True)
class CameraCheck:
    camera_id: str
    frames_in_file: int
    frames_in_manifest: int | None
    has_summary: bool
    trailing_bytes: int
    decoded_ok: int  # frames of the decode sample that decoded
    sampled: int
    chunks_checked: int = 0  # chunks read and checked against their CRC
    damaged_bytes: int = 0  # bytes no check could read back


@dataclass(frozen=True, slots=True)
class VerifyReport:
    take_id: str
    status: str
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # worth knowing, not wrong (e.g. recovered after a crash)
    cameras: dict[str, CameraCheck] = field(default_factory=dict)
    drops: int = 0
    sync_sets: int = 0
    complete_sync_sets: int = 0  # sync sets that hold a frame of every camera
    sync_spread_max_s: float | None = None  # max over sync sets of (max - min rig time)
    sync_spread_median_s: float | None = None

    @property
    def ok(self) -> bool:
        return not self.problems


class _SampleTap:
    """Passes a file's messages through, keeping those of the frames a decode sample will look at: the first,
    the middle and the last (the middle known when the file's summary says how many frames it holds)."""

    def __init__(self, messages: Iterator[tuple[Channel, Message]], res: ScanResult, camera_id: str) -> None:
        self.messages, self.res, self.meta = messages, res, topic(camera_id, "meta")
        self.kept: dict[int, list[tuple[Channel, Message]]] = {}

    def __iter__(self) -> Iterator[tuple[Channel, Message]]:
        want: set[int] | None = None
        record, current = -1, []  # the frame being read, and its messages
        tail: tuple[int, list[tuple[Channel, Message]]] | None = None  # the newest frame outside ``want``
        for ch, m in self.messages:
            if want is None:
                counts = self.res.summary_counts
                n = next((v for k, v in counts.items() if (c := self.res.summary_channels.get(k)) is not None
                          and c.topic == self.meta), None)  # fmt: skip
                want = {0} if n is None else {0, n // 2}
            if m.sequence != record:
                record = m.sequence
                if record in want:
                    current = self.kept.setdefault(record, [])
                else:
                    current = []
                    tail = (record, current)
            current.append((ch, m))
            yield ch, m
        if tail is not None:
            self.kept.setdefault(tail[0], tail[1])


def verify(take: Take | Path | str, *, sample: int = 3) -> VerifyReport:
    """Checks every chunk's CRC, the summary and data-section CRCs, counts against the manifest, the index, and
    decodes a sample of frames; never raises for a bad take (reports instead)."""
    try:
        t = take if isinstance(take, Take) else Take.open(take)
    except TakeFormatError as e:
        return VerifyReport(take_id=Path(str(take)).name, status="unreadable", problems=[str(e)])
    m = t.manifest
    problems: list[str] = []
    notes: list[str] = []
    if m.status == "recording":
        problems.append(
            "status is 'recording': the writer never closed the take (a crash?): run `rig takes recover`"
        )
    elif m.status == "recovered":
        rec = {c: r for c, r in (m.recovery or {}).items() if not c.startswith("_")}
        notes.append(
            "recovered; frames kept / lost in the file / partial-frame messages discarded per camera: "
            + ", ".join(
                f"{c} {r.get('frames_kept', '?')}/{r.get('frames_lost_in_file', 0)}/{r.get('messages_discarded', 0)}"
                for c, r in rec.items()
            )
        )
    kept = sorted(p.name for p in (t.path / ORIGINALS_DIR).glob("*.mcap"))
    if kept:
        size = sum((t.path / ORIGINALS_DIR / n).stat().st_size for n in kept)
        notes.append(
            f"{len(kept)} replaced original file(s) kept in {ORIGINALS_DIR}/ ({size / 1e6:.1f} MB): delete the "
            "folder once the recovered take is what you expect"
        )
    checks: dict[str, CameraCheck] = {}
    frames_by_cam: dict[str, dict[int, tuple[int, float, int | None]]] = {}
    total = 0
    for cam in m.cameras:
        cid = cam.camera_id
        path = t.path / f"{cid}.mcap"
        if not path.exists():
            problems.append(f"{cid}: {path.name} is missing")
            continue
        # first pass: every chunk checked, each frame's numbers kept (not its images: a take can be large)
        res = ScanResult(path=path, file_size=path.stat().st_size)
        tap = _SampleTap(iter_records_tolerant(path, res, fallback_channels=camera_channels(cid)), res, cid)
        frames = [
            (f.record, f.log_time_ns, f.rig_ts_s, f.trigger_index, f.sequence)
            for f in frames_from_messages(cid, iter(tap), decode=False)
        ]
        total += len(frames)
        frames_by_cam[cid] = {f[0]: (f[1], f[2], f[3]) for f in frames}
        summary = has_summary(path)
        for d in res.damage:
            if d.end >= res.file_size:
                what = f"is truncated or torn: its last {d.size} bytes are unreadable ({d.reason})"
            else:
                what = f"has {d.size} unreadable bytes at {d.start}-{d.end} ({d.reason})"
            problems.append(f"{cid}: {path.name} {what}: run `rig takes recover`")
        if not summary and not res.damage:
            problems.append(f"{cid}: {path.name} has no summary (unfinished): run `rig takes recover`")
        if res.summary_ok is False:
            problems.append(
                f"{cid}: {path.name}'s summary is damaged (CRC or records): run `rig takes recover`"
            )
        if res.data_crc_ok is False:
            problems.append(
                f"{cid}: {path.name}'s data section CRC does not match (bytes changed): run `rig takes recover`"
            )
        for p in res.index_problems:
            problems.append(f"{cid}: {path.name}: {p}: run `rig takes recover`")
        if res.unknown_channel_messages:
            problems.append(
                f"{cid}: {res.unknown_channel_messages} messages on channels the file never defines"
            )
        expected = m.frame_counts.get(cid)
        if expected is None or expected != len(frames):
            problems.append(f"{cid}: manifest says {expected} frames, file holds {len(frames)}")
        picks = sorted({0, len(frames) // 2, len(frames) - 1}) if frames else []
        picks = picks[:sample]
        ok = 0
        want = {frames[i][0] for i in picks}
        if want <= set(tap.kept):  # kept on the way (the file's summary said how many frames it holds)
            picked: Iterator[tuple[Channel, Message]] = (cm for r in sorted(want) for cm in tap.kept[r])
        else:  # a second pass for the sample (a file without summary)
            again = ScanResult(path=path, file_size=res.file_size)
            picked = (
                (c, x)
                for c, x in iter_records_tolerant(path, again, fallback_channels=camera_channels(cid))
                if x.sequence in want
            )
        full = {f.record: f for f in frames_from_messages(cid, picked)}
        for i in picks:
            f = full.get(frames[i][0])
            good = f is not None and (
                (f.colour_format == "h265" and bool(f.colour_data)) or f.colour_bgr is not None
            )
            if good and f is not None and cam.depth is not None and f.depth_mm is not None:
                good = f.depth_mm.shape == (cam.depth.height, cam.depth.width)
            if good:
                ok += 1
            else:
                problems.append(f"{cid}: frame {frames[i][4]} does not decode to the declared image")
        checks[cid] = CameraCheck(cid, len(frames), expected, summary, res.trailing_bytes, ok, len(picks),
                                  res.chunks, res.damaged_bytes)  # fmt: skip
    if total == 0 and frames_by_cam:
        problems.append("the take is empty: no camera recorded a frame")
    try:
        index = read_index(t.path)
    except TakeFormatError as e:
        index = None
        problems.append(str(e))
    spreads: list[float] = []
    incomplete = 0
    if index is None:
        if not any("index.json" in p for p in problems):
            problems.append("index.json is missing: run `rig takes recover` to rebuild it")
    else:
        seen: set[tuple[str, int]] = set()
        ids = set(t.camera_ids)
        for ti, entries in index.items():
            rig = []
            for cid, entry in entries.items():
                if cid not in ids:
                    problems.append(f"index: trigger {ti} names camera {cid!r}, which the take does not have")
                    continue
                got = frames_by_cam.get(cid, {}).get(entry.record)
                if got is None or got[0] != entry.log_time_ns or got[2] != ti:
                    problems.append(
                        f"index: trigger {ti} camera {cid} frame {entry.record} not found in the MCAP"
                    )
                else:
                    rig.append(got[1])
                    seen.add((cid, entry.record))
            if len(rig) > 1:
                spreads.append(max(rig) - min(rig))
        for cid, fs in frames_by_cam.items():
            lost = [s for s, v in fs.items() if v[2] is not None and (cid, s) not in seen]
            if lost:
                problems.append(
                    f"index: {len(lost)} triggered frames of {cid} are not indexed (first: frame {lost[0]})"
                )
        stats = sync_stats_from_index(index, t.camera_ids)
        incomplete = stats["incomplete_sets"]
        if incomplete:
            missing = {c: n for c, n in stats["missing_per_camera"].items() if n}
            notes.append(
                f"{incomplete} of {len(index)} sync sets are incomplete (missing per camera: "
                + ", ".join(f"{c} {n}" for c, n in sorted(missing.items()))
                + ")"
            )
    untriggered = {c: sum(1 for v in fs.values() if v[2] is None) for c, fs in frames_by_cam.items()}
    if any(untriggered.values()) and any(
        v[2] is not None for fs in frames_by_cam.values() for v in fs.values()
    ):
        notes.append(
            "frames without a trigger index (in no sync set): "
            + ", ".join(f"{c} {n}" for c, n in untriggered.items() if n)
        )
    return VerifyReport(
        take_id=m.take_id,
        status=m.status,
        problems=problems,
        notes=notes,
        cameras=checks,
        drops=m.drops.count,
        sync_sets=0 if index is None else len(index),
        complete_sync_sets=0 if index is None else len(index) - incomplete,
        sync_spread_max_s=max(spreads) if spreads else None,
        sync_spread_median_s=statistics.median(spreads) if spreads else None,
    )
