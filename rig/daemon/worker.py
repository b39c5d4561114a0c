"""One camera's worker process: opens the camera, streams, reports frames and health to the supervisor.

Runs in its own process so that a crash, hang or disconnect of one camera never stops the others. Messages to
the supervisor go through a bounded queue and a sender thread: the camera's thread never blocks on the pipe;
when the supervisor falls behind, frame reports are dropped and counted, never silently.

Protocol over the pipe (tuples; first item the message kind):
  worker -> supervisor: ("ready", info), ("frames", [meta, ...]), ("heartbeat", health), ("preview", jpeg|None),
                        ("error", message), ("fault_ok", kind),
                        ("record_started", take_dir) | ("record_failed", message), ("record_closed", summary),
                        ("detection", view, result) (calibration sessions: rig/daemon/detector.py),
                        ("record_drop", {count, reason}), ("record_disk_low", free_bytes), ("record_error", message)
  supervisor -> worker: ("stop",), ("preview",), ("fault", kind, duration_s), ("free_run",),
                        ("record_start", take_dir, fps, min_free_bytes, start_rig_s, compression,
                         part),
                        ("record_stop", stop_rig_s),
                        ("assign", [(session, sequence, trigger_index, t_rig_s), ...]),
                        ("detect_target", target_json | None), ("detect", view, session, sequence)

While a take records, the camera's frames go to a :class:`rig.daemon.recorder.CameraRecorder` in this process
(they never cross the pipe); only their timestamps go to the daemon, which sends trigger indices back.
"""

from __future__ import annotations

import logging
import os
import queue
import signal
import threading
import time
from dataclasses import asdict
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
) -> Any:
    spec = rig.camera(camera_id)
    if spec.kind == "sim":
        from rig.backends.sim import SimBackend

        return SimBackend(rig, epoch, clip_frames, base_dir, trigger=trigger).open(spec)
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

    try:
        rig = RigConfig.model_validate_json(rig_json)
        camera = open_camera(
            rig, camera_id, epoch, clip_frames, Path(base_dir) if base_dir else None, trigger
        )
        camera.configure()
    except Exception as e:  # reported to the supervisor, which restarts with backoff
        log.exception("camera %s failed to open", camera_id)
        send(("error", f"{type(e).__name__}: {e}"))
        return

    outbox: queue.Queue[dict[str, Any]] = queue.Queue(maxsize=600)
    dropped = 0
    latest_jpeg: list[bytes | None] = [None]
    recorder: CameraRecorder | None = None
    stream = _stream_info(rig, camera_id, camera)
    detector = WorkerDetector(send)

    def sink(packet: FramePacket) -> None:
        nonlocal dropped
        latest_jpeg[0] = packet.colour_jpeg
        detector.offer(packet)
        rec = recorder
        if rec is not None:
            rec.offer(packet)
        try:
            outbox.put_nowait(frame_meta(packet))
        except queue.Full:
            dropped += 1

    stop = threading.Event()

    def finish_take(rec: CameraRecorder, stop_rig_s: float | None) -> None:
        nonlocal recorder
        summary = rec.stop(stop_rig_s).to_dict()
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
    last_beat = 0.0
    try:
        while not stop.is_set():
            if conn.poll(HEARTBEAT_S / 2):
                msg = conn.recv()
                kind = msg[0]
                if kind == "stop":
                    break
                if kind == "preview":
                    send(("preview", latest_jpeg[0]))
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
                    camera.start(sink)
            now = time.monotonic()
            if now - last_beat >= HEARTBEAT_S:
                health = asdict(camera.health())
                health["reports_dropped"] = dropped
                if recorder is not None:
                    health["recording"] = recorder.stats()
                send(("heartbeat", health))
                last_beat = now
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


def _inject(camera: Any, kind: str, duration_s: float, send: Any) -> None:
    """Test and rehearsal faults (simulated cameras)."""
    if kind == "crash":
        os._exit(17)
    if kind == "hang":
        # freeze every thread of the process, as a wedged driver call would: the supervisor must notice the
        # missing heartbeats and kill it
        os.kill(os.getpid(), signal.SIGSTOP)
    if kind == "disconnect":
        camera.inject_disconnect(duration_s)
    elif kind == "stall":
        camera.inject_stall(duration_s)
    send(("fault_ok", kind))
