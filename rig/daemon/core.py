"""The daemon's brain, independent of HTTP: state machine, camera supervisor, events, periodic stats."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

from rig import __version__
from rig.config import RigConfig, SimCameraConfig
from rig.daemon.events import EventBus
from rig.daemon.state import RigState, StateMachine
from rig.daemon.supervisor import Supervisor
from rig.errors import DeviceError, RigError

log = logging.getLogger(__name__)

STATS_PERIOD_S = 1.0


class Daemon:
    """Owns the rig while the process lives; every operator command goes through here."""

    def __init__(
        self, rig: RigConfig, state_dir: Path, *, clip_frames: int = 8, base_dir: Path | None = None
    ) -> None:
        self.rig = rig
        self.state_dir = state_dir
        self.base_dir = base_dir
        self.epoch = time.monotonic()  # rig time = time.monotonic() - epoch, in every process
        self.started_wall = time.time()
        self.events = EventBus(state_dir / "logs" / "events.jsonl")
        self.machine = StateMachine()
        self.clip_frames = clip_frames
        self.supervisor: Supervisor | None = None
        self._command_lock = threading.Lock()  # one operator command at a time: no interleaved transitions
        self._stop = threading.Event()
        self._stats_thread = threading.Thread(target=self._stats_loop, name="stats", daemon=True)
        self._stats_thread.start()
        self.events.publish("daemon_started", rig=rig.name, version=__version__)

    # -- commands ---------------------------------------------------------------------------------------
    def start_stream(self) -> dict[str, Any]:
        with self._command_lock:
            self.machine.transition(RigState.STARTING)
            self.events.publish("state", state=RigState.STARTING.value)
            try:
                order = self._start_order()
                self.supervisor = Supervisor(
                    self.rig,
                    self.events,
                    self.epoch,
                    self.state_dir / "logs",
                    self.clip_frames,
                    self.base_dir,
                )
                self.supervisor.start(order)
            except Exception:
                self.machine.transition(RigState.STOPPING)
                self.machine.transition(RigState.IDLE)
                self.events.publish("state", state=RigState.IDLE.value)
                raise
            self.machine.transition(RigState.STREAMING)
            self.events.publish("state", state=RigState.STREAMING.value, start_order=order)
            return self.status()

    def stop_stream(self) -> dict[str, Any]:
        with self._command_lock:
            self.machine.transition(RigState.STOPPING)
            self.events.publish("state", state=RigState.STOPPING.value)
            try:
                if self.supervisor is not None:
                    self.supervisor.stop()
                    self.supervisor = None
            finally:
                self.machine.transition(RigState.IDLE)
                self.events.publish("state", state=RigState.IDLE.value)
            return self.status()

    def _start_order(self) -> list[str]:
        # the backend decides (Luxonis: FSYNC master first); cameras of different backends keep config order
        masters = [c.id for c in self.rig.cameras if c.sync_role == "output"]
        return masters + [c.id for c in self.rig.cameras if c.id not in masters]

    def camera_ids(self) -> list[str]:
        return [c.id for c in self.rig.cameras]

    def require_camera(self, camera_id: str) -> None:
        if camera_id not in self.camera_ids():
            raise KeyError(f"no camera '{camera_id}'; cameras: {', '.join(self.camera_ids())}")

    def preview(self, camera_id: str) -> bytes:
        self.require_camera(camera_id)
        sup = self.supervisor
        if sup is None or self.machine.state is not RigState.STREAMING:
            raise RigError("the rig is not streaming: `rig stream start` first")
        jpeg = sup.preview(camera_id)
        if jpeg is None:
            raise DeviceError(f"{camera_id} has no frame to show (status {sup.workers[camera_id].status})")
        return jpeg

    def inject_fault(self, camera_id: str, kind: str, duration_s: float) -> dict[str, Any]:
        self.require_camera(camera_id)
        if not isinstance(self.rig.camera(camera_id), SimCameraConfig) and kind not in ("kill",):
            raise RigError(f"{camera_id} is a real camera: only simulated cameras take injected faults")
        sup = self.supervisor
        if sup is None:
            raise RigError("the rig is not streaming: `rig stream start` first")
        if kind == "kill":
            pid = sup.kill(camera_id)
            self.events.publish("fault_injected", camera=camera_id, fault="kill", pid=pid)
            return {"camera": camera_id, "fault": kind, "pid": pid}
        if not sup.send(camera_id, ("fault", kind, duration_s)):
            raise DeviceError(f"{camera_id} is not streaming now (status {sup.workers[camera_id].status})")
        return {"camera": camera_id, "fault": kind, "duration_s": duration_s}

    # -- state ------------------------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        cams = self.supervisor.snapshot() if self.supervisor is not None else {}
        return {
            "rig": self.rig.name,
            "version": __version__,
            "state": self.machine.state.value,
            "uptime_s": round(time.time() - self.started_wall, 1),
            "rig_time_s": round(time.monotonic() - self.epoch, 3),
            "cameras": {
                c.id: {"kind": c.kind, **cams.get(c.id, {"status": "stopped", "fps": 0.0})}
                for c in self.rig.cameras
            },
            "trigger_box": None if self.rig.trigger_box is None else {"port": self.rig.trigger_box.port},
        }

    def _stats_loop(self) -> None:
        while not self._stop.wait(STATS_PERIOD_S):
            sup = self.supervisor
            if sup is None:
                continue
            snap = sup.snapshot()
            self.events.publish(
                "stats",
                cameras={
                    k: {
                        "fps": v["fps"],
                        "frames": v["frames"],
                        "drops": v["sequence_gaps"],
                        "status": v["status"],
                    }
                    for k, v in snap.items()
                },
            )

    def shutdown(self) -> None:
        self._stop.set()
        if self.supervisor is not None:
            try:
                self.stop_stream()
            except RigError:
                self.supervisor.stop()
        self.events.publish("daemon_stopped")
        self.events.close()
