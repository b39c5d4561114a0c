"""One camera's worker process: opens the camera, streams, reports frames and health to the supervisor.

Runs in its own process so that a crash, hang or disconnect of one camera never stops the others. Messages to
the supervisor go through a bounded queue and a sender thread: the camera's thread never blocks on the pipe;
when the supervisor falls behind, frame reports are dropped and counted, never silently.

Protocol over the pipe (tuples; first item the message kind):
  worker -> supervisor: ("ready", info), ("frames", [meta, ...]), ("heartbeat", health), ("preview", jpeg|None),
                        ("error", message), ("fault_ok", kind)
  supervisor -> worker: ("stop",), ("preview",), ("fault", kind, duration_s), ("free_run",)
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

from rig.config import RigConfig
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

    def sink(packet: FramePacket) -> None:
        nonlocal dropped
        latest_jpeg[0] = packet.colour_jpeg
        try:
            outbox.put_nowait(frame_meta(packet))
        except queue.Full:
            dropped += 1

    stop = threading.Event()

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
    send(("ready", {"pid": os.getpid(), "calibration": calibration.source if calibration else None}))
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
                send(("heartbeat", health))
                last_beat = now
    except (EOFError, BrokenPipeError, OSError):
        log.warning("supervisor went away; %s stops", camera_id)
    finally:
        stop.set()
        camera.stop()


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
