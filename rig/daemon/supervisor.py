"""Supervises one worker process per camera: start in the backend's order, watch, restart with backoff.

A worker that exits (crash, killed) or stops heartbeating (hang) is killed if needed and restarted after a
backoff that doubles up to a ceiling and resets once the camera has streamed for a while. A worker recording a take
gets a longer silence limit, and one closing its take (a ``record_stop`` outstanding) a much longer one: under load
its heartbeats come late, and killing it would lose what it is writing (the daemon itself kills a worker that does
not answer ``record_stop`` in time). Every gap is an event. Frame reports from workers feed per-camera statistics and the ``on_frames`` callback (sync assembly).

A starting worker says what it prepares (``preparing`` messages from its heartbeat thread: building the body
model, rendering its clip frame by frame); it is judged by its silence (``startup_silence_s``), never by how long
the work takes, and ``snapshot()`` shows the progress.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any, cast

from rig.config import RigConfig
from rig.daemon.events import EventBus
from rig.daemon.worker import StartupProgress, worker_main

log = logging.getLogger(__name__)

HANG_TIMEOUT_S = 3.0
RECORDING_HANG_TIMEOUT_S = 6.0  # silence limit while the worker records a take
CLOSING_HANG_TIMEOUT_S = 30.0  # ... and while it closes it (longer than rig.daemon.takes.STOP_TIMEOUT_S)
OUTBOX_MAX = 20_000  # messages queued to one worker at most
#: silence limit while a worker starts: it reports its progress (building the world, rendering its clip: minutes
#: on a first start) every heartbeat, so this bounds the silence, not the work; generous for a loaded machine's
#: process start and imports, before the worker's first message
STARTUP_SILENCE_S = 30.0
#: a streaming worker whose main loop (it takes the daemon's commands) has not come round this long is hung, though
#: its heartbeat thread beats: generous, as reopening a camera on a loaded machine takes seconds
LOOP_STALL_S = 20.0
BACKOFF_FIRST_S = 0.5
BACKOFF_MAX_S = 10.0
BACKOFF_RESET_AFTER_S = 30.0


@dataclass
class WorkerState:
    camera_id: str
    process: Any = None  # multiprocessing.Process (spawn context)
    conn: Connection | None = None
    status: str = "stopped"  # starting | streaming | restarting | failed | stopped
    started_at: float = 0.0
    ready_at: float | None = None
    last_heartbeat: float = 0.0
    restarts: int = 0
    backoff_s: float = BACKOFF_FIRST_S
    restart_at: float | None = None
    last_error: str | None = None
    health: dict[str, Any] = field(default_factory=dict)
    frames: int = 0
    arrivals: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=120))
    last_sequence: int | None = None
    last_session: int | None = None
    sequence_gaps: int = 0
    preview: bytes | None = None
    preview_event: threading.Event = field(default_factory=threading.Event)
    gap_started: float | None = None
    stream: dict[str, Any] | None = None  # the camera's CameraStream (manifest entry), from its ready message
    preparing: StartupProgress | None = None  # what a starting worker said it is doing, until it is ready
    preparing_since: float = 0.0  # when that phase began (or the worker was spawned)
    reply: tuple[Any, ...] | None = None  # answer to the last request (record start/stop)
    reply_event: threading.Event = field(default_factory=threading.Event)
    #: messages to the worker, sent by its own thread: no caller ever blocks on a full pipe (which deadlocks
    #: when the worker is itself blocked sending to a daemon thread that is blocked sending to it)
    outbox: queue.Queue[tuple[Any, ...] | None] | None = None
    outbox_dropped: int = 0
    awaiting: str | None = None  # the request whose reply is outstanding (record_start, record_stop)
    recording: bool = False  # its recorder runs (between record_started and record_closed)

    def fps(self, now: float) -> float:
        recent = [t for t in self.arrivals if now - t <= 2.0]
        if len(recent) < 2:
            return 0.0
        span = recent[-1] - recent[0]
        return (len(recent) - 1) / span if span > 0 else 0.0


def _silence_limit_s(w: WorkerState) -> float:
    """How long a streaming worker may stay silent: longer while it records a take, and while it closes one."""
    if w.awaiting == "record_stop":
        return CLOSING_HANG_TIMEOUT_S
    return RECORDING_HANG_TIMEOUT_S if w.recording else HANG_TIMEOUT_S


def _drain_outbox(conn: Connection, outbox: queue.Queue[tuple[Any, ...] | None]) -> None:
    while True:
        msg = outbox.get()
        if msg is None:
            return
        try:
            conn.send(msg)
        except (BrokenPipeError, OSError, ValueError):
            return  # the worker is gone (or its pipe closed): the watcher notices and restarts it


class Supervisor:
    """Owns the camera worker processes."""

    def __init__(
        self,
        rig: RigConfig,
        events: EventBus,
        epoch: float,
        log_dir: Path,
        clip_frames: int,
        base_dir: Path | None = None,
        on_frames: Callable[[str, list[dict[str, Any]]], None] | None = None,
        trigger: tuple[float, float] | None = None,
        on_record: Callable[[str, str, Any], None] | None = None,
        on_ready: Callable[[str], None] | None = None,
        on_detection: Callable[[str, int, dict[str, Any]], None] | None = None,
        startup_silence_s: float = STARTUP_SILENCE_S,
        loop_stall_s: float = LOOP_STALL_S,
    ) -> None:
        self.rig = rig
        # a streaming worker whose main loop does not come round this long is hung
        self.loop_stall_s = loop_stall_s
        self.startup_silence_s = startup_silence_s  # a starting worker that says nothing this long is hung
        self.events = events
        self.epoch = epoch
        self.log_dir = log_dir
        self.clip_frames = clip_frames
        self.base_dir = base_dir
        self.on_frames = on_frames
        #: (camera_id, kind, payload) for record_drop / record_disk_low / record_error
        self.on_record = on_record
        self.on_ready = on_ready  # (camera_id) whenever a worker (re)started and is streaming
        self.on_detection = on_detection  # (camera_id, view, result) from calibration sessions
        self.trigger = trigger  # (rig time of pulse 0, period) of the built-in trigger box, for sim cameras
        self._ctx = mp.get_context("spawn")
        self._lock = threading.RLock()
        self.workers: dict[str, WorkerState] = {c.id: WorkerState(c.id) for c in rig.cameras}
        self._running = False
        self._thread: threading.Thread | None = None

    # -- lifecycle --------------------------------------------------------------------------------------
    def start(self, order: list[str]) -> None:
        with self._lock:
            self._running = True
            for cam_id in order:
                self._spawn(self.workers[cam_id])
        self._thread = threading.Thread(target=self._watch, name="supervisor", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 10.0) -> None:
        with self._lock:
            self._running = False
            workers = list(self.workers.values())
        for w in workers:
            if w.conn is not None:
                with contextlib.suppress(BrokenPipeError, OSError):
                    w.conn.send(("stop",))
        deadline = time.monotonic() + timeout_s
        for w in workers:
            if w.process is not None:
                w.process.join(max(deadline - time.monotonic(), 0.1))
                if w.process.is_alive():
                    log.warning("%s did not stop in time: killing it", w.camera_id)
                    w.process.kill()
                    w.process.join(2.0)
            self._close(w)
            w.status = "stopped"
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    def _spawn(self, w: WorkerState) -> None:
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(
            target=worker_main,
            name=f"rig-worker-{w.camera_id}",
            args=(
                self.rig.model_dump_json(),
                w.camera_id,
                self.epoch,
                self.clip_frames,
                child,
                str(self.log_dir / f"worker-{w.camera_id}.log"),
                str(self.base_dir) if self.base_dir else "",
                self.trigger,
            ),
            daemon=True,
        )
        proc.start()
        child.close()
        w.process, w.conn = proc, parent
        w.outbox = queue.Queue(maxsize=OUTBOX_MAX)
        threading.Thread(
            target=_drain_outbox, args=(parent, w.outbox), name=f"to-{w.camera_id}", daemon=True
        ).start()
        w.status = "starting"
        w.started_at = time.monotonic()
        w.ready_at = None
        w.last_heartbeat = time.monotonic()
        w.preparing, w.preparing_since = None, w.last_heartbeat
        w.health = {}  # the last worker's health (its loop age above all) is not this one's
        w.restart_at = None
        w.awaiting, w.recording = None, False
        self.events.publish("camera_starting", camera=w.camera_id, pid=proc.pid)

    def _close(self, w: WorkerState) -> None:
        if w.outbox is not None:
            with contextlib.suppress(queue.Full):
                w.outbox.put_nowait(None)
            w.outbox = None
        if w.conn is not None:
            with contextlib.suppress(OSError):
                w.conn.close()
        w.conn = None

    # -- watching ---------------------------------------------------------------------------------------
    def _watch(self) -> None:
        while True:
            with self._lock:
                if not self._running:
                    return
                conns = {w.conn: w for w in self.workers.values() if w.conn is not None}
            ready = wait(list(conns), timeout=0.1) if conns else []
            if not conns:
                time.sleep(0.1)
            for item in ready:
                conn = cast(Connection, item)
                w = conns[conn]
                try:
                    while conn.poll():
                        self._handle(w, conn.recv())
                except (EOFError, OSError):
                    pass
            self._check(time.monotonic())

    def _handle(self, w: WorkerState, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        now = time.monotonic()
        if kind in ("ready", "heartbeat", "preparing"):  # the worker's heartbeat thread: it is alive
            w.last_heartbeat = now
        if kind == "preparing":
            progress: StartupProgress = msg[1]
            if w.ready_at is None:  # (a beat sent just before "ready" may arrive after it)
                if w.preparing is None or progress.phase != w.preparing.phase:
                    w.preparing_since = now
                    self.events.publish("camera_preparing", camera=w.camera_id, phase=progress.phase)
                w.preparing = progress
        elif kind == "ready":
            w.ready_at = now
            w.preparing = None
            w.stream = msg[1].get("stream")
            w.status = "streaming"
            gap = None if w.gap_started is None else round(now - w.gap_started, 3)
            self.events.publish("camera_streaming", camera=w.camera_id, pid=msg[1]["pid"], gap_s=gap)
            w.gap_started = None
            if self.on_ready is not None:
                try:
                    self.on_ready(w.camera_id)
                except Exception:
                    log.exception("on_ready failed for %s", w.camera_id)
        elif kind == "frames":
            batch: list[dict[str, Any]] = msg[1]
            for meta in batch:
                w.frames += 1
                w.arrivals.append(meta["arrival_host_s"] + self.epoch)
                if w.last_session is not None and meta["session"] != w.last_session:
                    self.events.publish("camera_reconnected", camera=w.camera_id, session=meta["session"])
                    w.last_sequence = None
                if w.last_sequence is not None and meta["sequence"] > w.last_sequence + 1:
                    w.sequence_gaps += meta["sequence"] - w.last_sequence - 1
                w.last_sequence, w.last_session = meta["sequence"], meta["session"]
            if self.on_frames is not None:
                try:
                    self.on_frames(w.camera_id, batch)
                except Exception:  # a sync bug must not stop supervision
                    log.exception("sync pipeline failed on %s frames", w.camera_id)
        elif kind == "heartbeat":
            w.health = msg[1]
        elif kind == "preview":
            w.preview = msg[1]
            w.preview_event.set()
        elif kind == "error":
            w.last_error = msg[1]
            self.events.publish("camera_error", camera=w.camera_id, message=msg[1])
        elif kind == "fault_ok":
            self.events.publish("fault_injected", camera=w.camera_id, fault=msg[1])
        elif kind in ("record_started", "record_failed", "record_closed"):
            w.recording = kind == "record_started"
            w.reply = msg
            w.reply_event.set()
            w.awaiting = None  # after the event: request_all reads None as "died" only when no reply is set
        elif kind == "detection" and self.on_detection is not None:
            try:
                self.on_detection(w.camera_id, int(msg[1]), msg[2])
            except Exception:
                log.exception("calibration session failed on a detection from %s", w.camera_id)
        elif kind in ("record_drop", "record_disk_low", "record_error") and self.on_record is not None:
            try:
                self.on_record(w.camera_id, kind, msg[1])
            except Exception:
                log.exception("recording callback failed on %s %s", w.camera_id, kind)

    def _loop_stuck_s(self, w: WorkerState, now: float) -> float | None:
        """How long a streaming worker's main loop has not come round, when that is over ``loop_stall_s`` (its
        heartbeat thread beats on: the process lives, but it takes no command)."""
        age = w.health.get("loop_age_s") if w.ready_at is not None else None
        if not isinstance(age, (int, float)):
            return None
        age = float(age) + max(0.0, now - w.last_heartbeat)
        return age if age > self.loop_stall_s else None

    def _check(self, now: float) -> None:
        with self._lock:
            if not self._running:
                return
            for w in self.workers.values():
                if w.process is None:
                    continue
                if w.restart_at is not None:
                    if now >= w.restart_at:
                        w.restarts += 1
                        self._spawn(w)
                    continue
                dead = w.process.exitcode is not None
                limit = _silence_limit_s(w) if w.ready_at is not None else self.startup_silence_s
                hung = not dead and now - w.last_heartbeat > limit
                stuck = self._loop_stuck_s(w, now) if not (dead or hung) else None
                hung = hung or stuck is not None
                if not (dead or hung):
                    if w.ready_at is not None and now - w.ready_at > BACKOFF_RESET_AFTER_S:
                        w.backoff_s = BACKOFF_FIRST_S
                    continue
                if hung:
                    w.process.kill()
                    w.process.join(2.0)
                    reason = f"no heartbeat for {now - w.last_heartbeat:.1f} s"
                    if stuck is not None:
                        reason = f"its main loop has not come round for {stuck:.1f} s (stuck in a call?)"
                    if w.ready_at is None:
                        reason += f" while {self._preparing(w, now)['message']}"
                    self.events.publish("camera_hung", camera=w.camera_id, message=reason)
                else:
                    reason = f"worker exited with code {w.process.exitcode}"
                    self.events.publish("camera_crashed", camera=w.camera_id, message=reason,
                                        exitcode=w.process.exitcode)  # fmt: skip
                w.last_error = w.last_error if w.ready_at is None and w.last_error else reason
                self._close(w)
                w.awaiting, w.recording = None, False  # a request to it will never be answered
                w.status = "restarting"
                w.gap_started = w.gap_started or now
                w.restart_at = now + w.backoff_s
                self.events.publish("camera_restart_scheduled", camera=w.camera_id, in_s=w.backoff_s)
                w.backoff_s = min(w.backoff_s * 2.0, BACKOFF_MAX_S)

    # -- requests ---------------------------------------------------------------------------------------
    def send(self, camera_id: str, msg: tuple[Any, ...]) -> bool:
        """Queues ``msg`` for a streaming worker (never blocks); False when it is not streaming or its
        outbox is full (a wedged worker: the hang detector deals with it)."""
        with self._lock:
            w = self.workers[camera_id]
            if w.conn is None or w.outbox is None or w.status != "streaming":
                return False
            try:
                w.outbox.put_nowait(msg)
                return True
            except queue.Full:
                w.outbox_dropped += 1
                return False

    def request_all(
        self, messages: dict[str, tuple[Any, ...]], timeout_s: float
    ) -> dict[str, tuple[Any, ...] | None]:
        """Sends each camera its message at once, then waits for every reply (None: not streaming, no answer
        in ``timeout_s``, or its worker died meanwhile). While a reply is outstanding the worker's ``awaiting``
        names the request."""
        sent: dict[str, bool] = {}
        for cid, msg in messages.items():
            w = self.workers[cid]
            w.reply_event.clear()
            w.reply = None
            with self._lock:
                w.awaiting = str(msg[0])
            sent[cid] = self.send(cid, msg)
            if not sent[cid]:
                w.awaiting = None
        deadline = time.monotonic() + timeout_s
        out: dict[str, tuple[Any, ...] | None] = {}
        for cid in messages:
            w = self.workers[cid]
            ok = False
            while sent[cid] and not ok and time.monotonic() < deadline:
                ok = w.reply_event.wait(min(0.1, max(0.0, deadline - time.monotonic())))
                if not ok and w.awaiting is None:  # the worker died: no answer will come
                    ok = w.reply_event.is_set()
                    break
            with self._lock:
                if not ok:
                    w.awaiting = None
            out[cid] = w.reply if ok else None
        return out

    def preview(self, camera_id: str, timeout_s: float = 2.0) -> bytes | None:
        w = self.workers[camera_id]
        w.preview_event.clear()
        if not self.send(camera_id, ("preview",)):
            return None
        w.preview_event.wait(timeout_s)
        return w.preview

    def kill(self, camera_id: str) -> int | None:
        """SIGKILLs a camera's worker (tests, and an operator's last resort); it is restarted."""
        w = self.workers[camera_id]
        if w.process is None or w.process.pid is None:
            return None
        os.kill(w.process.pid, signal.SIGKILL)
        return int(w.process.pid)

    @staticmethod
    def _preparing(w: WorkerState, now: float) -> dict[str, Any]:
        """What a starting worker is doing, for the status: phase, counts, seconds in it, and one line."""
        p = w.preparing or StartupProgress("starting the worker process")
        return {
            "phase": p.phase,
            "done": p.done,
            "total": p.total,
            "elapsed_s": round(now - w.preparing_since, 1),
            "message": p.message(),
        }

    def snapshot(self) -> dict[str, Any]:
        now = time.monotonic()
        with self._lock:
            return {
                w.camera_id: {
                    "status": w.status,
                    "pid": w.process.pid if w.process is not None else None,
                    "fps": round(w.fps(now), 2),
                    "frames": w.frames,
                    "sequence_gaps": w.sequence_gaps,
                    "restarts": w.restarts,
                    "last_error": w.last_error,
                    "awaiting": w.awaiting,
                    "health": w.health,
                    "preparing": self._preparing(w, now) if w.status == "starting" else None,
                }
                for w in self.workers.values()
            }
