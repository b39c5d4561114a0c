"""verify(): check a take against its manifest and index."""

from __future__ import annotations

import statistics
from dataclasses import dataclass, field
from pathlib import Path

from capture.errors import TakeFormatError
from capture.index import read_index
from capture.mcapio import has_summary, scan
from capture.reader import Take, frames_from_messages


@dataclass(frozen=True, slots=True)
class CameraCheck:
    camera_id: str
    frames_in_file: int
    frames_in_manifest: int | None
    has_summary: bool
    trailing_bytes: int
    decoded_ok: int  # frames of the decode sample that decoded
    sampled: int


@dataclass(frozen=True, slots=True)
class VerifyReport:
    take_id: str
    status: str
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # worth knowing, not wrong (e.g. recovered after a crash)
    cameras: dict[str, CameraCheck] = field(default_factory=dict)
    drops: int = 0
    sync_sets: int = 0
    sync_spread_max_s: float | None = None  # max over sync sets of (max - min rig time)
    sync_spread_median_s: float | None = None

    @property
    def ok(self) -> bool:
        return not self.problems


def verify(take: Take | Path | str, *, sample: int = 3) -> VerifyReport:
    """Check counts, truncation, index and decodability; never raises for a bad take (reports instead)."""
    try:
        t = take if isinstance(take, Take) else Take.open(take)
    except TakeFormatError as e:
        return VerifyReport(take_id=Path(str(take)).name, status="unreadable", problems=[str(e)])
    m = t.manifest
    problems: list[str] = []
    notes: list[str] = []
    if m.status == "recording":
        problems.append("status is 'recording': the writer never closed the take (a crash?): run recover()")
    elif m.status == "recovered":
        lost = {c: r.get("messages_discarded", 0) for c, r in (m.recovery or {}).items()}
        notes.append(
            "recovered after a crash; messages of uncommitted frames discarded per camera: "
            + ", ".join(f"{c} {n}" for c, n in lost.items())
        )
    checks: dict[str, CameraCheck] = {}
    frames_by_cam: dict[str, dict[int, tuple[int, float, int | None]]] = {}
    for cam in m.cameras:
        cid = cam.camera_id
        path = t.path / f"{cid}.mcap"
        if not path.exists():
            problems.append(f"{cid}: {path.name} is missing")
            continue
        res = scan(path)
        frames = list(frames_from_messages(cid, iter(res.messages), decode=False))
        frames_by_cam[cid] = {f.record: (f.log_time_ns, f.rig_ts_s, f.trigger_index) for f in frames}
        summary = has_summary(path)
        if not summary or res.error is not None:
            problems.append(
                f"{cid}: {path.name} is truncated or unfinished ({res.trailing_bytes} trailing bytes unreadable"
                f"{'; ' + res.error if res.error else ''}): run recover()"
            )
        expected = m.frame_counts.get(cid)
        if expected is None or expected != len(frames):
            problems.append(f"{cid}: manifest says {expected} frames, file holds {len(frames)}")
        picks = sorted({0, len(frames) // 2, len(frames) - 1}) if frames else []
        picks = picks[:sample]
        ok = 0
        full = {f.record: f for f in frames_from_messages(cid, iter(res.messages))} if picks else {}
        for i in picks:
            f = full.get(frames[i].record)
            good = f is not None and (
                (f.colour_format == "h265" and bool(f.colour_data)) or f.colour_bgr is not None
            )
            if good and f is not None and cam.depth is not None and f.depth_mm is not None:
                good = f.depth_mm.shape == (cam.depth.height, cam.depth.width)
            if good:
                ok += 1
            else:
                problems.append(f"{cid}: frame {frames[i].sequence} does not decode to the declared image")
        checks[cid] = CameraCheck(cid, len(frames), expected, summary, res.trailing_bytes, ok, len(picks))
    index = read_index(t.path)
    spreads: list[float] = []
    if index is None:
        problems.append("index.json is missing: run recover() to rebuild it")
    else:
        seen: set[tuple[str, int]] = set()
        for ti, entries in index.items():
            rig = []
            for cid, entry in entries.items():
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
            missing = [s for s, v in fs.items() if v[2] is not None and (cid, s) not in seen]
            if missing:
                problems.append(
                    f"index: {len(missing)} triggered frames of {cid} are not indexed (first: frame {missing[0]})"
                )
    return VerifyReport(
        take_id=m.take_id,
        status=m.status,
        problems=problems,
        notes=notes,
        cameras=checks,
        drops=m.drops.count,
        sync_sets=0 if index is None else len(index),
        sync_spread_max_s=max(spreads) if spreads else None,
        sync_spread_median_s=statistics.median(spreads) if spreads else None,
    )
