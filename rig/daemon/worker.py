"""One camera's worker process: opens the camera, streams, reports frames and health to the supervisor.

Runs in its own process so that a crash, hang or disconnect of one camera never stops the others. Messages to
the supervisor go through a bounded queue and a sender thread: the camera's thread never blocks on the pipe;
when the supervisor falls behind, frame reports are dropped and counted, never silently.

Protocol over the pipe (tuples; first item the message kind):
  worker -> supervisor: ("preparing", StartupProgress) every HEARTBEAT_S until the camera streams, then
                        ("heartbeat", health) every HEARTBEAT_S (both from the heartbeat thread),
                        ("ready", info), ("frames", [meta, ...]), ("preview", jpeg|None),
                        ("error", message), ("fault_ok", kind),
                        ("record_started", take_dir) | ("record_failed", message), ("record_closed", summary),
                        ("detection", view, result) (calibration sessions: rig/daemon/detector.py),
                        ("record_drop", {count, reason}), ("record_disk_low", free_bytes), ("record_error", message)
  supervisor -> worker: ("stop",), ("preview",), ("fault", kind, duration_s), ("free_run",),
                        ("record_start", take_dir, fps, min_free_bytes, start_rig_s, compression,
                         part, stop_rig_s | None),
                        ("record_stop", stop_rig_s),
                        ("assign", [(session, sequence, trigger_index, t_rig_s), ...]),
                        ("detect_target", target_json | None), ("detect", view, session, sequence)
  (a "fault" of kind disk_full / io_error makes the recorder's next write fail with ENOSPC / EIO)

While a take records, the camera's frames go to a :class:`rig.daemon.recorder.CameraRecorder` in this process
(they never cross the pipe); only their timestamps go to the daemon, which sends trigger indices back.

Heartbeats come from a thread of their own, started before the camera is opened: preparing a camera (building
the simulated world, rendering its clip: minutes on a first start) is progress, reported as it goes, and no
amount of work in the main loop delays a beat. A frozen process (SIGSTOP, the "hang" fault) or a camera whose
health query blocks sends nothing, and the supervisor kills it. Each heartbeat says how long ago the main loop
(which takes the daemon's commands) last came round (``loop_age_s``): a loop stuck in a call while the process
lives (the "block" fault) is a hang too.

Sessions: the worker numbers its camera's pipeline sessions on from the last one it saw whenever it reopens the
camera (``free_run``, when the trigger box is lost): a reopened pipeline restarts its own sessions and sequences
at 0, and frames must keep increasing (session, sequence) through the sync pipeline and the take's writer.
"""

from __future__ import annotations

import dataclasses
import errno
import logging
import os
import queue
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from capture.manifest import CameraStream
from rig import __version__
from rig.config import RigConfig
from rig.daemon.detector import WorkerDetector
from rig.daemon.recorder import CameraRecorder, camera_stream
from rig.packets import FramePacket

log = logging.getLogger(__name__)

HEARTBEAT_S = 0.25
BATCH_S = 0.05


@dataclass(frozen=True, slots=True)
class StartupProgress:
    """What a starting worker is doing: a phase, with counts where it has steps ("rendering clip", 5, 8)."""

    phase: str
    done: int | None = None
    total: int | None = None

    def message(self) -> str:
        return f"{self.phase} {self.done}/{self.total}" if self.total else self.phase


class _Heartbeat:
    """The heartbeat thread's message: the start-up progress until the camera streams, then its health."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._progress = StartupProgress("starting the worker process")
        self._health: Callable[[], dict[str, Any]] | None = None
        self.changed = threading.Event()  # new progress: beat now, not at the next period

    def progress(self, phase: str, done: int | None = None, total: int | None = None) -> None:
        with self._lock:
            self._progress = StartupProgress(phase, done, total)
        self.changed.set()
        log.debug("preparing: %s", self._progress.message())

    def streaming(self, health: Callable[[], dict[str, Any]]) -> None:
        with self._lock:
            self._health = health

    def message(self) -> tuple[Any, ...]:
        with self._lock:
            health, progress = self._health, self._progress
        return ("heartbeat", health()) if health is not None else ("preparing", progress)


def _beat(heartbeat: _Heartbeat, send: Callable[[tuple[Any, ...]], None], stop: threading.Event) -> None:
    while not stop.is_set():
        heartbeat.changed.clear()
        try:
            send(heartbeat.message())
        except (BrokenPipeError, EOFError, OSError):
            stop.set()  # the supervisor went away: the main loop notices too
            return
        except Exception:  # a health query that fails: no more beats, the supervisor restarts the worker
            log.exception("heartbeat failed")
            return
        heartbeat.changed.wait(HEARTBEAT_S)


def frame_meta(p: FramePacket) -> dict[str, Any]:
    return {
        "sequence": p.sequence,
        "session": p.session,
        "trigger_index": p.trigger_index,
        "device_ts_s": p.device_ts_s,
        "host_ts_s": p.host_ts_s,
        "arrival_host_s": p.arrival_host_s,
        "exposure_us": p.exposure_us,
        "t_true_s": p.t_exposure_mid_true_s,
    }


def open_camera(
    rig: RigConfig,
    camera_id: str,
    epoch: float,
    clip_frames: int,
    base_dir: Path | None,
    trigger: tuple[float, float] | None = None,
    progress: Callable[[str, int | None, int | None], None] | None = None,
) -> Any:
    spec = rig.camera(camera_id)
    if spec.kind == "sim":
        from rig.backends.sim import SimBackend

        sim = SimBackend(rig, epoch, clip_frames, base_dir, trigger=trigger)
        if progress is not None:
            sim.progress = progress
        return sim.open(spec)
    from rig.backends.registry import backend_class

    backend: Any = backend_class(spec.kind)
    return backend().open(spec)


def worker_main(
    rig_json: str,
    camera_id: str,
    epoch: float,
    clip_frames: int,
    conn: Connection,
    log_path: str,
    base_dir: str,
    trigger: tuple[float, float] | None = None,
) -> None:
    """Entry point of a camera worker process."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the daemon decides when workers stop
    logging.basicConfig(
        filename=log_path,
        level=logging.INFO,
        format=f"%(asctime)s %(levelname)s {camera_id} %(name)s: %(message)s",
    )
    send_lock = threading.Lock()

    def send(msg: tuple[Any, ...]) -> None:
        with send_lock:
            conn.send(msg)

    # first thing: beats while the camera is prepared (a first start renders for minutes), whatever it does
    stop = threading.Event()
    heartbeat = _Heartbeat()
    threading.Thread(target=_beat, args=(heartbeat, send, stop), name="heartbeat", daemon=True).start()
    dropped = 0
    recorder: CameraRecorder | None = None
    try:
        rig = RigConfig.model_validate_json(rig_json)
        heartbeat.progress("opening the camera")
        camera = open_camera(
            rig,
            camera_id,
            epoch,
            clip_frames,
            Path(base_dir) if base_dir else None,
            trigger,
            progress=heartbeat.progress,
        )
        heartbeat.progress("configuring the camera")
        camera.configure()
    except Exception as e:  # reported to the supervisor, which restarts with backoff
        log.exception("camera %s failed to open", camera_id)
        stop.set()
        send(("error", f"{type(e).__name__}: {e}"))
        return

    outbox: queue.Queue[dict[str, Any]] = queue.Queue(maxsize=600)
    latest_jpeg: list[bytes | None] = [None]
    heartbeat.progress("starting the stream")
    stream = _stream_info(rig, camera_id, camera)
    detector = WorkerDetector(send)

    session_base = 0  # added to the camera's sessions: a reopened pipeline counts its own from 0 again
    newest_session = -1

    def sink(packet: FramePacket) -> None:
        nonlocal dropped, newest_session
        if session_base:
            packet = dataclasses.replace(packet, session=packet.session + session_base)
        newest_session = max(newest_session, packet.session)
        latest_jpeg[0] = packet.colour_jpeg
        detector.offer(packet)
        rec = recorder
        if rec is not None:
            rec.offer(packet)
        try:
            outbox.put_nowait(frame_meta(packet))
        except queue.Full:
            dropped += 1

    loop_ran = [time.monotonic()]  # when the main loop last came round (it takes the daemon's commands)

    def health() -> dict[str, Any]:
        h = asdict(camera.health())
        h["reports_dropped"] = dropped
        h["loop_age_s"] = round(time.monotonic() - loop_ran[0], 3)
        rec = recorder
        if rec is not None:
            h["recording"] = rec.stats()
        return h

    def finish_take(rec: CameraRecorder, stop_rig_s: float | None) -> None:
        nonlocal recorder
        summary: dict[str, Any] | None = None
        try:
            closed = rec.stop(stop_rig_s)
            # after a write error the file lacks its summary: None tells the daemon to recover it from disk
            summary = None if rec.error is not None else closed.to_dict()
        except Exception:  # a bug: the daemon still gets its answer (and recovers the file from disk)
            log.exception("%s: closing the take failed", camera_id)
        if recorder is rec:
            recorder = None
        send(("record_closed", summary))

    def sender() -> None:
        while not stop.is_set():
            batch: list[dict[str, Any]] = []
            deadline = time.monotonic() + BATCH_S
            while time.monotonic() < deadline:
                try:
                    batch.append(outbox.get(timeout=max(deadline - time.monotonic(), 0.001)))
                except queue.Empty:
                    break
            if batch:
                try:
                    send(("frames", batch))
                except (BrokenPipeError, OSError):
                    stop.set()

    calibration = camera.factory_calibration()
    send(
        (
            "ready",
            {
                "pid": os.getpid(),
                "calibration": calibration.source if calibration else None,
                "stream": stream.model_dump(mode="json"),
            },
        )
    )
    camera.start(sink)
    threading.Thread(target=sender, name="sender", daemon=True).start()
    heartbeat.streaming(health)
    try:
        while not stop.is_set():
            loop_ran[0] = time.monotonic()
            if conn.poll(HEARTBEAT_S / 2):
                msg = conn.recv()
                kind = msg[0]
                if kind == "stop":
                    break
                if kind == "preview":
                    send(("preview", latest_jpeg[0]))
                elif kind == "fault" and msg[1] in WRITE_FAULTS:
                    if recorder is None:
                        send(("error", f"fault {msg[1]} needs a take recording: start one first"))
                    else:
                        recorder.inject_write_error(WRITE_FAULTS[msg[1]])
                        send(("fault_ok", msg[1]))
                elif kind == "fault":
                    _inject(camera, msg[1], float(msg[2]), send)
                elif kind == "detect_target":
                    detector.set_target(msg[1])
                elif kind == "detect":
                    detector.request(int(msg[1]), int(msg[2]), int(msg[3]))
                elif kind == "assign":
                    if recorder is not None:
                        recorder.assign(msg[1])
                elif kind == "record_start":
                    if recorder is not None:
                        send(("record_failed", f"{camera_id} is already recording {recorder.take_dir.name}"))
                    else:
                        try:
                            recorder = CameraRecorder(
                                Path(msg[1]),
                                stream,
                                fps=float(msg[2]),
                                min_free_bytes=int(msg[3]),
                                send=send,
                                start_rig_s=float(msg[4]),
                                compression=str(msg[5]),
                                part=int(msg[6]),
                                stop_rig_s=float("inf") if len(msg) < 8 or msg[7] is None else float(msg[7]),
                            )
                            send(("record_started", msg[1]))
                        except Exception as e:  # e.g. the file exists, the disk is gone
                            log.exception("%s: cannot start recording", camera_id)
                            send(("record_failed", f"{type(e).__name__}: {e}"))
                elif kind == "record_stop":
                    # drained on a thread: this loop must keep taking trigger indices and beating meanwhile
                    if recorder is None:
                        send(("record_closed", None))
                    else:
                        threading.Thread(
                            target=finish_take, args=(recorder, msg[1]), name="finish-take", daemon=True
                        ).start()
                elif kind == "free_run":
                    # the trigger box is gone: reopen the camera with FSYNC off (free running), for any backend
                    camera.stop()
                    cams = [
                        c.model_copy(update={"sync_role": "off"}) if c.id == camera_id else c
                        for c in rig.cameras
                    ]
                    rig = rig.model_copy(update={"cameras": cams})
                    camera = open_camera(
                        rig, camera_id, epoch, clip_frames, Path(base_dir) if base_dir else None
                    )
                    camera.configure()
                    # the new pipeline's sessions follow the old ones: a new epoch, not frames out of order
                    session_base = newest_session + 1
                    if recorder is not None:
                        recorder.new_epoch(session_base, "sync mode changed to software (trigger box lost): "
                                           "the camera's pipeline restarted free-running")  # fmt: skip
                    camera.start(sink)
    except (EOFError, BrokenPipeError, OSError):
        log.warning("supervisor went away; %s stops", camera_id)
    finally:
        stop.set()
        detector.close()
        camera.stop()
        if recorder is not None and not recorder.stopped:  # the daemon is gone: finish the file properly
            recorder.stop()


def _stream_info(rig: RigConfig, camera_id: str, camera: Any) -> CameraStream:
    spec = rig.camera(camera_id)
    calib = camera.factory_calibration()
    device_id = getattr(spec, "device_id", "") or (f"SIM-{camera_id}" if spec.kind == "sim" else "")
    firmware = f"rigcap-sim {__version__}" if spec.kind == "sim" else str(getattr(camera, "firmware", ""))
    return camera_stream(
        spec,
        calib.colour if calib is not None else None,
        calib.depth_aligned if calib is not None else None,
        device_id,
        firmware,
    )


WRITE_FAULTS = {"disk_full": errno.ENOSPC, "io_error": errno.EIO}


def _inject(camera: Any, kind: str, duration_s: float, send: Any) -> None:
    """Test and rehearsal faults (simulated cameras)."""
    if kind == "crash":
        os._exit(17)
    if kind == "hang":
        # freeze every thread of the process, as a wedged driver call would: the supervisor must notice the
        # missing heartbeats and kill it
        os.kill(os.getpid(), signal.SIGSTOP)
    if kind == "block":
        # the main loop is stuck in a call (a wedged driver call) while the process lives and its heartbeat thread
        # beats: the supervisor must notice that the loop does not come round and restart the worker
        send(("fault_ok", kind))
        time.sleep(duration_s)
        return
    if kind == "disconnect":
        camera.inject_disconnect(duration_s)
    elif kind == "stall":
        camera.inject_stall(duration_s)
    send(("fault_ok", kind))
