"""The daemon's side of a take: create it, start every camera's recorder, route trigger indices, finish it.

Each camera worker writes its own MCAP (``rig.daemon.recorder``); the daemon creates the take folder and
manifest, sends each worker its trigger indices as the sync pipeline assigns them, and at the end merges the
workers' summaries into ``index.json`` and the final manifest. A camera whose worker died during the take is
recovered from its file (its unflushed tail is lost, and the rest of the take is recorded as a gap).

Bounded whatever happens: every recorder gets the take's window (its start and, for a take with a duration, its
stop), so nothing past the end is written; a worker restarted while the take finishes does not rejoin it, nor one
that has already rejoined ``MAX_REJOINS`` times (the rest of the take is a gap for it); a worker that does not
answer ``record_stop`` in ``STOP_TIMEOUT_S`` is killed and its file recovered. A write error ends the take at
once; a commit that fails raises :class:`TakeCommitError`, which says what to do. A change of sync mode mid-take
(trigger box lost) is an epoch of the take (``sync_stats.epochs``), and the cameras record on through it.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from capture.errors import TakeFormatError
from capture.index import SyncIndex, add_entry, sync_stats_from_index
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
STOP_TIMEOUT_S = 15.0  # a recorder drains for at most rig.daemon.recorder.STOP_DRAIN_S, then closes its file
MAX_REJOINS = 3  # restarted workers of one camera that rejoin a take; after that it leaves the take (a gap)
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
    stop_rig_s: float | None = None  # the planned end (a take with a duration), rig clock
    epochs: list[dict[str, Any]] = field(default_factory=list)  # sync-mode epochs: {mode, from_rig_s, reason}
    errors: dict[str, str] = field(default_factory=dict)  # camera -> the write error that ended its recording
    left: dict[str, str] = field(default_factory=dict)  # camera -> why it left the take before its end
    finishing_since: float | None = None  # time.monotonic() when the take began to finish
    stage: str = ""  # what finishing does now
    waiting_for: list[str] = field(default_factory=list)  # the cameras that stage waits for

    def info(self, now_rig_s: float, supervisor: Supervisor | None = None) -> dict[str, Any]:
        out: dict[str, Any] = {
            "take": self.take_id,
            "path": str(self.take_dir),
            "elapsed_s": round(now_rig_s - self.started_rig_s, 2),
            "duration_s": self.duration_s,
            "cameras": sorted(self.recording),
            "drops": dict(self.drops),
            "sync_mode": self.epochs[-1]["mode"] if self.epochs else None,
            "errors": dict(self.errors),
            "left": dict(self.left),
            "finishing": None,
        }
        if self.finishing_since is not None:
            waiting = list(self.waiting_for)
            if self.stage == "closing files" and supervisor is not None:
                waiting = sorted(c for c in self.recording if supervisor.workers[c].awaiting == "record_stop")
            out["finishing"] = {
                "since_s": round(time.monotonic() - self.finishing_since, 2),
                "stage": self.stage,
                "waiting_for": waiting,
            }
        return out


class TakeCommitError(RigError):
    """A take's commit failed (its files stay where they are, as they are); the message says what to do."""

    def __init__(self, message: str, *, take_dir: Path) -> None:
        super().__init__(message)
        self.take_dir = take_dir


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
    if duration_s is not None:
        session.stop_rig_s = window_edge(session.started_rig_s + duration_s, pulses)
    session.epochs.append({"mode": "hardware" if hardware_sync else "software",
                           "from_rig_s": round(session.started_rig_s, 6), "reason": "take started"})  # fmt: skip
    msg = _record_start_msg(session, session.started_rig_s, 0)
    replies = supervisor.request_all({c.camera_id: msg for c in streams}, START_TIMEOUT_S)
    failures: dict[str, str] = {}
    for cid, reply in replies.items():
        if reply is not None and reply[0] == "record_started":
            session.recording.add(cid)
        else:
            failures[cid] = "no answer" if reply is None else str(reply[1])
    if failures:
        live, _ = _stop_recorders(supervisor, session, now_rig_s)
        finish_take(take_dir, manifest, list(live.values()), status="complete")
        raise RigError(
            "could not start recording on "
            + "; ".join(f"{c}: {m}" for c, m in failures.items())
            + f" (the partial take was closed at {take_dir}; delete it and try again)"
        )
    events.publish("record_started", take=take_id, path=str(take_dir), duration_s=duration_s)
    return session


def _record_start_msg(session: TakeSession, start_rig_s: float, part: int) -> tuple[Any, ...]:
    """What a camera worker needs to record its share of the take (see rig/daemon/worker.py): the take's window
    (its stop too, once known: a recorder writes nothing past it, whatever happens to the daemon)."""
    return ("record_start", str(session.take_dir), session.fps, session.min_free_bytes, start_rig_s,
            session.compression, part, session.stop_rig_s)  # fmt: skip


def continue_take(supervisor: Supervisor, events: EventBus, session: TakeSession, camera_id: str) -> None:
    """A camera's worker came back during the take: it records on, into the camera's next part file (merged
    into ``<cam>.mcap`` when the take is committed). Not while the take finishes, and not after
    ``MAX_REJOINS`` restarts: the rest of the take is then a gap for that camera."""
    if camera_id not in session.recording or camera_id in session.left or camera_id in session.errors:
        return
    if session.finishing_since is not None:
        log.info("%s is back while take %s finishes: it does not rejoin it", camera_id, session.take_id)
        return
    part = session.parts.get(camera_id, 0) + 1
    if part > MAX_REJOINS:
        why = f"its worker restarted {part} times during the take"
        session.left[camera_id] = why
        events.publish("alarm", alarm="record_camera_lost", camera=camera_id,
                       message=f"{camera_id} left take {session.take_id}: {why}; the rest of the take is a gap "
                       "for it (see its worker log)")  # fmt: skip
        return
    session.parts[camera_id] = part
    if supervisor.send(camera_id, _record_start_msg(session, session.started_rig_s, part)):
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


def _stop_recorders(
    supervisor: Supervisor, session: TakeSession, stop_rig_s: float
) -> tuple[dict[str, CameraSummary], set[str]]:
    """Every recorder's summary (a camera whose recorder failed or never ran answers without one), and the
    cameras whose worker did not answer at all."""
    replies = supervisor.request_all(
        {cid: ("record_stop", stop_rig_s) for cid in sorted(session.recording)}, STOP_TIMEOUT_S
    )
    live = {
        cid: CameraSummary.from_dict(r[1])
        for cid, r in replies.items()
        if r is not None and r[0] == "record_closed" and r[1] is not None
    }
    return live, {cid for cid, r in replies.items() if r is None}


def _kill_silent(supervisor: Supervisor, events: EventBus, session: TakeSession, cameras: set[str]) -> None:
    """Workers that did not close their file in time are killed before the daemon reads it (a worker still
    writing it would race the recovery); the supervisor restarts them, and they do not rejoin."""
    for cid in sorted(cameras):
        w = supervisor.workers[cid]
        proc = w.process
        if proc is None or not proc.is_alive() or not w.recording:  # not recording: restarting, never asked
            continue
        log.warning("%s did not close its file of take %s in %.0f s: killing it", cid, session.take_id,
                    STOP_TIMEOUT_S)  # fmt: skip
        events.publish("alarm", alarm="record_camera_lost", camera=cid,
                       message=f"{cid} did not close its file of take {session.take_id} in {STOP_TIMEOUT_S:.0f} s: "
                       "its worker was killed and its file is recovered (its unflushed tail is lost)")  # fmt: skip
        supervisor.kill(cid)
        proc.join(5.0)


def _frames_between(t0: float, t1: float, fps: float) -> int:
    """Frames of a ``fps`` stream strictly after a frame at ``t0`` and up to a window edge at ``t1``."""
    return max(0, round((t1 - t0) * fps - 0.5))


def _recovered_edges(
    session: TakeSession, cid: str, summary: CameraSummary, stop_rig_s: float, tail_reason: str
) -> list[DropGap]:
    """Gaps at the window's edges of a camera recovered from its files (their recorders' own edge gaps died
    with them): before its first frame, and after its last one to the stop."""
    out = []
    first, last = summary.first_rig_ts_s, summary.last_rig_ts_s
    head = 0 if first is None else _frames_between(session.started_rig_s, first, session.fps)
    if head:
        out.append(DropGap(camera_id=cid, count=head, reason="not delivered before the camera's first frame of "
                           "the take", after_sequence=None, rig_ts_s=session.started_rig_s))  # fmt: skip
    if last is None:
        lost = round((stop_rig_s - session.started_rig_s) * session.fps)
    else:
        lost = _frames_between(last, stop_rig_s, session.fps)
    if lost > 0:  # after the camera's last frame (after_sequence: None, the files keep its sequence)
        out.append(DropGap(camera_id=cid, count=lost, reason=tail_reason, after_sequence=None,
                           rig_ts_s=last if last is not None else session.started_rig_s))  # fmt: skip
    return out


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
    """Stops every recorder and commits the take; cameras that lost their worker (or hit a write error) are
    recovered from disk. A stop before the take's start (within its start delay) waits for it: the take holds
    at least one frame of every camera. Raises :class:`TakeCommitError` when the commit fails."""
    session.finishing_since = time.monotonic()
    session.stage = "closing files"
    # never before the start: the window holds one frame period at least
    stop_rig_s = window_edge(max(now_rig_s, session.started_rig_s + 1.0 / session.fps), pulses)
    if session.stop_rig_s is not None:
        stop_rig_s = min(stop_rig_s, session.stop_rig_s)  # the recorders stopped there by themselves
    live, silent = _stop_recorders(supervisor, session, stop_rig_s)
    _kill_silent(supervisor, events, session, silent)
    try:
        return _commit(supervisor, events, session, live, stop_rig_s, sync_stats, reason)
    except (OSError, TakeFormatError) as e:
        raise TakeCommitError(
            f"take {session.take_id} could not be committed ({type(e).__name__}: {e}); its files stay as they "
            f"are in {session.take_dir}: free space (or fix the cause) then run "
            f"`rig takes recover {session.take_dir}`",
            take_dir=session.take_dir,
        ) from e


def _with_live_gaps(recovered: CameraSummary, live: CameraSummary) -> CameraSummary:
    """A restarted camera's summary from its merged files, with the gaps of its last part as that part's recorder
    recorded them (their reasons: a sync-mode epoch, a full queue; the files only show a new session or a
    sequence gap) in place of those the files suggest."""
    if live.first_rig_ts_s is None:
        return recovered
    start = live.first_rig_ts_s
    before = [g for g in recovered.gaps if g.rig_ts_s is None or g.rig_ts_s < start]
    return dataclasses.replace(recovered, gaps=(*before, *live.gaps))


def _commit(
    supervisor: Supervisor,
    events: EventBus,
    session: TakeSession,
    live: dict[str, CameraSummary],
    stop_rig_s: float,
    sync_stats: dict[str, Any],
    reason: str,
) -> TakeManifest:
    summaries: dict[str, CameraSummary] = {}
    extra: list[DropGap] = []
    for cam in session.manifest.cameras:
        cid = cam.camera_id
        if cid in live and session.parts.get(cid, 0) == 0:
            summaries[cid] = live[cid]
            continue
        # the worker died mid-take (or never answered, or its file failed), or it restarted and recorded on in
        # part files: keep what the files hold (merged into one), and record what is missing
        session.stage, session.waiting_for = f"recovering {cid}", [cid]
        path = session.take_dir / f"{cid}.mcap"
        if not path.exists():
            summaries[cid] = CameraSummary(cid, 0, None, None, (), ())
        else:
            _, summaries[cid] = recover_camera(session.take_dir, cid)
            if cid in live:
                summaries[cid] = _with_live_gaps(summaries[cid], live[cid])
        if cid in live:  # its last part ran to the end of the take
            tail = "not delivered before the take closed (camera late or stalled)"
        elif cid in session.errors:
            tail = f"write error ({session.errors[cid]}): not recorded after"
        elif cid in session.left:
            tail = f"left the take ({session.left[cid]}): not recorded after"
        else:
            tail = "camera worker stopped during the take (crash or restart); not recorded after"
        gaps = _recovered_edges(session, cid, summaries[cid], stop_rig_s, tail)
        extra += gaps
        lost = gaps[-1].count if gaps and gaps[-1].reason == tail else 0
        if cid not in live:
            what = "hit a write error" if cid in session.errors else "stopped recording"
            events.publish("alarm", alarm="record_camera_lost", camera=cid,
                           message=f"{cid} {what} during take {session.take_id}: {lost} frames lost")  # fmt: skip
    session.stage, session.waiting_for = "committing", []
    ordered = [summaries[c.camera_id] for c in session.manifest.cameras]
    stats = take_sync_stats(ordered, session.started_rig_s, stop_rig_s, session.fps)
    stats["window_rig_s"] = [round(session.started_rig_s, 6), round(stop_rig_s, 6)]
    stats["epochs"] = list(session.epochs)
    manifest = finish_take(
        session.take_dir,
        session.manifest,
        ordered,
        status="complete",
        sync_stats={**stats, "stream": sync_stats},
        extra_gaps=extra,
    )
    events.publish(
        "record_stopped",
        take=session.take_id,
        path=str(session.take_dir),
        reason=reason,
        frames=manifest.frame_counts,
        drops=manifest.drops.count,
        duration_s=round(stop_rig_s - session.started_rig_s, 3),
    )
    return manifest


def take_sync_stats(
    summaries: list[CameraSummary],
    start_rig_s: float | None = None,
    stop_rig_s: float | None = None,
    fps: float | None = None,
) -> dict[str, Any]:
    """Sync sets of the take and their spread (max - min of the cameras' rig times), from the index; sets short
    of a camera; frames written without a trigger index (or sync-set key) per camera, which no set holds; and,
    with the window, the sets the window should hold (one per trigger period)."""
    index: SyncIndex = {}
    for s in summaries:
        for t, e in s.index:
            add_entry(index, t, s.camera_id, e)
    out = sync_stats_from_index(index, [s.camera_id for s in summaries])
    out["expected_sets"] = None
    if start_rig_s is not None and stop_rig_s is not None and fps:
        out["expected_sets"] = max(0, round((stop_rig_s - start_rig_s) * fps))
    out["frames_without_trigger_index"] = {s.camera_id: s.count - len(s.index) for s in summaries}
    return out
