"""``index.json``: the sync-set index (trigger index -> per camera frame record number and log time)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from capture.errors import TakeCorruptError
from capture.manifest import FORMAT_VERSION, INDEX_NAME, atomic_write_bytes


@dataclass(frozen=True, slots=True)
class IndexEntry:
    """Where one camera's frame of a sync set lives in its MCAP."""

    record: int  # the frame's number in its camera's MCAP (the MCAP message sequence)
    log_time_ns: int


SyncIndex = dict[int, dict[str, IndexEntry]]  # trigger_index -> camera_id -> entry


def add_entry(index: SyncIndex, trigger_index: int, camera_id: str, entry: IndexEntry) -> None:
    index.setdefault(trigger_index, {})[camera_id] = entry


def write_index(take_dir: Path, index: SyncIndex, cameras: list[str]) -> None:
    body = {
        "format_version": FORMAT_VERSION,
        "cameras": cameras,
        "sets": [
            {
                "trigger_index": t,
                "frames": {
                    c: {"record": e.record, "log_time_ns": e.log_time_ns} for c, e in sorted(index[t].items())
                },
            }
            for t in sorted(index)
        ],
    }
    atomic_write_bytes(take_dir / INDEX_NAME, json.dumps(body, indent=1).encode() + b"\n")


def sync_stats_from_index(index: SyncIndex, cameras: list[str]) -> dict[str, Any]:
    """Sync sets of a take, how many hold every camera, how many each camera misses, and their spread (max -
    min of the cameras' log times, microseconds)."""
    incomplete = sum(1 for s in index.values() if any(c not in s for c in cameras))
    spreads = np.array(
        [max(e.log_time_ns for e in s.values()) - min(e.log_time_ns for e in s.values()) for s in index.values()
         if len(s) > 1],
        dtype=np.float64,
    ) / 1e3  # fmt: skip
    out: dict[str, Any] = {
        "sync_sets": len(index),
        "complete_sets": len(index) - incomplete,
        "incomplete_sets": incomplete,
        "missing_per_camera": {c: sum(1 for s in index.values() if c not in s) for c in cameras},
        "spread_us_p50": None,
        "spread_us_p95": None,
        "spread_us_max": None,
    }
    if spreads.size:
        out.update(
            spread_us_p50=round(float(np.percentile(spreads, 50)), 2),
            spread_us_p95=round(float(np.percentile(spreads, 95)), 2),
            spread_us_max=round(float(spreads.max()), 2),
        )
    return out


def read_index(take_dir: Path) -> SyncIndex | None:
    """Return the index, or None when ``index.json`` is missing (a take that was not closed)."""
    path = take_dir / INDEX_NAME
    if not path.exists():
        return None
    try:
        body = json.loads(path.read_text())
        index: SyncIndex = {}
        for s in body["sets"]:
            index[int(s["trigger_index"])] = {
                c: IndexEntry(int(e["record"]), int(e["log_time_ns"])) for c, e in s["frames"].items()
            }
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise TakeCorruptError(
            f"{path} is unreadable ({e}): delete it and run recover() to rebuild it from the MCAP files",
            path=path,
        ) from e
    return index
