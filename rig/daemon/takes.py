"""The daemon's side of a take: create it, start every camera's recorder, route trigger indices, finish it.

Each camera worker writes its own MCAP (``rig.daemon.recorder``); the daemon creates the take folder and
manifest, sends each worker its trigger indices as the sync pipeline assigns them, and at the end merges the
workers' summaries into ``index.json`` and the final manifest. A camera whose worker died during the take is
recovered from its file (its unflushed tail is lost, and the rest of the take is recorded as a gap).
"""

from __future__ import annotations

import logging
import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from capture.errors import TakeFormatError
from capture.manifest import CameraStream, DropGap, TakeManifest, validate_take_id
from capture.recover import recover_camera
from capture.writer import CameraSummary, create_take, finish_take
from rig.daemon.events import EventBus
from rig.daemon.supervisor import Supervisor
from rig.errors import RigError
from rig.sync.assign import AssignedBatch, Match

log = logging.getLogger(__name__)

START_TIMEOUT_S = 10.0
START_DELAY_S = 0.2  # the take starts this long after the command: every recorder is running by then
STOP_TIMEOUT_S = 20.0
DISK_MARGIN_BYTES = 50 * 1000 * 1000  # a take needs this much above the guard to start at all


@dataclass
class TakeSession:
    """One take being recorded."""

    take_id: str
    take_dir: Path
    manifest: TakeManifest
    started_rig_s: float
    duration_s: float | None
    fps: float
    hardware_sync: bool
    recording: set[str] = field(default_factory=set)  # cameras whose recorder runs
    drops: dict[str, int] = field(default_factory=dict)
    min_free_bytes: int = 0
    compression: str = "lz4"
    parts: dict[str, int] = field(default_factory=dict)  # camera -> its current part (0: no restart yet)

    def info(self, now_rig_s: float) -> dict[str, Any]:
        return {
            "take": self.take_id,
            "path": str(self.take_dir),
            "elapsed_s": round(now_rig_s - self.started_rig_s, 2),
            "duration_s": self.duration_s,
            "cameras": sorted(self.recording),
            "drops": dict(self.drops),
        }


def free_bytes(folder: Path) -> int:
    probe = folder
    while not probe.exists():
        probe = probe.parent
    return shutil.disk_usage(probe).free


def start_take(
    supervisor: Supervisor,
    events: EventBus,
    *,
    takes_dir: Path,
    take_id: str,
    notes: str,
    rig_config: dict[str, Any],
    calibration: dict[str, Any] | None,
    duration_s: float | None,
    fps: float,
    hardware_sync: bool,
    min_free_bytes: int,
    now_rig_s: float,
    pulses: tuple[float, float] | None,
    compression: str = "lz4",
) -> TakeSession:
    """Creates the take and starts every camera's recorder; on any failure nothing is left recording."""
    try:
        validate_take_id(take_id)
    except TakeFormatError as e:
        raise RigError(str(e)) from e
    if (takes_dir / take_id).exists():
        raise RigError(f"take {take_id!r} already exists in {takes_dir}: choose another name")
    free = free_bytes(takes_dir)
    if free < min_free_bytes + DISK_MARGIN_BYTES:
        raise RigError(
            f"only {free / 1e9:.2f} GB free in {takes_dir}; the free-space guard needs "
            f"{min_free_bytes / 1e9:.2f} GB plus a margin: free some space or lower storage.min_free_gb"
        )
    not_ready = [w.camera_id for w in supervisor.workers.values() if w.status != "streaming" or not w.stream]
    if not_ready:
        raise RigError(
            f"cameras not streaming: {', '.join(not_ready)}; wait until `rig status` shows them streaming "
            "(or fix them) and start the take again"
        )
    streams = [CameraStream.model_validate(supervisor.workers[c].stream) for c in supervisor.workers]
    take_dir, manifest = create_take(
        takes_dir,
        take_id,
        rig_config=rig_config,
        cameras=streams,
        notes=notes,
        calibration=calibration,
    )
    session = TakeSession(take_id, take_dir, manifest, now_rig_s, duration_s, fps, hardware_sync,
                          min_free_bytes=min_free_bytes, compression=compression)  # fmt: skip
    session.started_rig_s = window_edge(now_rig_s + START_DELAY_S, pulses)
    msg = _record_start_msg(session, session.started_rig_s, 0)
    replies = supervisor.request_all({c.camera_id: msg for c in streams}, START_TIMEOUT_S)
    failures: dict[str, str] = {}
    for cid, reply in replies.items():
        if reply is not None and reply[0] == "record_started":
            session.recording.add(cid)
        else:
            failures[cid] = "no answer" if reply is None else str(reply[1])
    if failures:
        summaries = _stop_recorders(supervisor, session, now_rig_s)
        finish_take(take_dir, manifest, summaries, status="complete")
        raise RigError(
            "could not start recording on "
            + "; ".join(f"{c}: {m}" for c, m in failures.items())
            + f" (the partial take was closed at {take_dir}; delete it and try again)"
        )
    events.publish("record_started", take=take_id, path=str(take_dir), duration_s=duration_s)
    return session


def _record_start_msg(session: TakeSession, start_rig_s: float, part: int) -> tuple[Any, ...]:
    """What a camera worker needs to record its share of the take (see rig/daemon/worker.py)."""
    return ("record_start", str(session.take_dir), session.fps, session.min_free_bytes, start_rig_s,
            session.compression, part)  # fmt: skip


def continue_take(supervisor: Supervisor, events: EventBus, session: TakeSession, camera_id: str) -> None:
    """A camera's worker came back during the take: it records on, into the camera's next part file (merged
    into ``<cam>.mcap`` when the take is committed)."""
    if camera_id not in session.recording:
        return
    part = session.parts.get(camera_id, 0) + 1
    session.parts[camera_id] = part
    if supervisor.send(camera_id, _record_start_msg(session, float("-inf"), part)):
        events.publish("record_resumed", camera=camera_id, take=session.take_id, part=part)
    else:
        events.publish("alarm", alarm="record_camera_lost", camera=camera_id,
                       message=f"{camera_id} is back but could not resume recording {session.take_id}")  # fmt: skip


def route_assignments(supervisor: Supervisor, session: TakeSession, batches: list[AssignedBatch]) -> None:
    """Sends each recording camera the trigger indices (and fitted rig times) of its frames (hardware sync;
    with software sync the frames' indices are their sync-set keys: :func:`route_set_keys`)."""
    if not session.hardware_sync:
        return
    for b in batches:
        cid = b.camera_id
        if cid not in session.recording or len(b) == 0:
            continue
        matched = (b.status == Match.FIT) | (b.status == Match.BOOTSTRAP)
        index = [int(i) if m else -1 for i, m in zip(b.trigger_index.tolist(), matched.tolist(), strict=True)]
        pairs = list(
            zip(
                b.frames.session.tolist(),
                b.frames.sequence.tolist(),
                index,
                b.t_mid_rig_s.tolist(),
                strict=True,
            )
        )
        supervisor.send(cid, ("assign", pairs))


def window_edge(t_rig_s: float, pulses: tuple[float, float] | None) -> float:
    """A take's start or stop time: midway between two trigger pulses when the pulse train is known, so
    that every camera's frame of a trigger falls on the same side of it."""
    if pulses is None:
        return t_rig_s
    t0, period = pulses
    k = math.floor((t_rig_s - t0) / period + 1e-6)
    return t0 + (k + 0.5) * period


def route_set_keys(supervisor: Supervisor, session: TakeSession, sets: list[Any]) -> None:
    """Software sync (no trigger box): the sync-set key of each frame is its index in the take."""
    if session.hardware_sync:
        return
    pairs: dict[str, list[tuple[int, int, int, float]]] = {}
    for st in sets:
        for cid, f in st.frames.items():
            if cid in session.recording:
                pairs.setdefault(cid, []).append((f.session, f.sequence, int(st.key), float(f.t_mid_rig_s)))
    for cid, p in pairs.items():
        supervisor.send(cid, ("assign", p))


def _stop_recorders(supervisor: Supervisor, session: TakeSession, stop_rig_s: float) -> list[CameraSummary]:
    replies = supervisor.request_all(
        {cid: ("record_stop", stop_rig_s) for cid in sorted(session.recording)}, STOP_TIMEOUT_S
    )
    return [
        CameraSummary.from_dict(r[1])
        for r in replies.values()
        if r is not None and r[0] == "record_closed" and r[1] is not None
    ]


def finish(
    supervisor: Supervisor,
    events: EventBus,
    session: TakeSession,
    *,
    now_rig_s: float,
    sync_stats: dict[str, Any],
    reason: str,
    pulses: tuple[float, float] | None,
) -> TakeManifest:
    """Stops every recorder and commits the take; cameras that lost their worker are recovered from disk."""
    stop_rig_s = window_edge(now_rig_s, pulses)
    live = {s.camera_id: s for s in _stop_recorders(supervisor, session, stop_rig_s)}
    now_rig_s = stop_rig_s
    summaries: dict[str, CameraSummary] = {}
    extra: list[DropGap] = []
    for cam in session.manifest.cameras:
        cid = cam.camera_id
        if cid in live and session.parts.get(cid, 0) == 0:
            summaries[cid] = live[cid]
            continue
        # the worker died mid-take (or never answered), or it restarted and recorded on in part files: keep
        # what the files hold (merged into one), and record what is missing
        path = session.take_dir / f"{cid}.mcap"
        if not path.exists():
            summaries[cid] = CameraSummary(cid, 0, None, None, (), ())
        else:
            _, summaries[cid] = recover_camera(session.take_dir, cid)
        if cid in live:
            continue  # its last part ran to the end of the take
        summary = summaries[cid]
        lost_from = summary.last_rig_ts_s if summary.last_rig_ts_s is not None else session.started_rig_s
        lost = max(0, round((now_rig_s - lost_from) * session.fps) - 1)
        if lost:
            extra.append(
                DropGap(
                    camera_id=cid,
                    count=lost,
                    reason="camera worker stopped during the take (crash or restart); not recorded after",
                    after_sequence=None,
                    rig_ts_s=lost_from,
                )
            )
        events.publish("alarm", alarm="record_camera_lost", camera=cid,
                       message=f"{cid} stopped recording during take {session.take_id}: {lost} frames lost")  # fmt: skip
    ordered = [summaries[c.camera_id] for c in session.manifest.cameras]
    manifest = finish_take(
        session.take_dir,
        session.manifest,
        ordered,
        status="complete",
        sync_stats={**take_sync_stats(ordered), "stream": sync_stats},
        extra_gaps=extra,
    )
    events.publish(
        "record_stopped",
        take=session.take_id,
        path=str(session.take_dir),
        reason=reason,
        frames=manifest.frame_counts,
        drops=manifest.drops.count,
        duration_s=round(now_rig_s - session.started_rig_s, 2),
    )
    return manifest


def take_sync_stats(summaries: list[CameraSummary]) -> dict[str, Any]:
    """Sync sets of the take and their spread (max - min of the cameras' rig times), from the index."""
    times: dict[int, list[int]] = {}
    for s in summaries:
        for t, e in s.index:
            times.setdefault(t, []).append(e.log_time_ns)
    n_cams = len(summaries)
    spreads = np.array([max(v) - min(v) for v in times.values() if len(v) > 1], dtype=np.float64) / 1e3
    out: dict[str, Any] = {
        "sync_sets": len(times),
        "complete_sets": sum(1 for v in times.values() if len(v) == n_cams),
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
