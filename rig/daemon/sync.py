"""Live sync in the daemon: trigger box pulses and camera frames in, trigger indices, sync sets and alarms out.

Every camera worker reports its frames' timestamps (rig clock: ``time.monotonic() - epoch``); the trigger box
reports every pulse. ``TriggerAssigner`` fits each device clock and gives each frame its pulse index,
``SyncSetAssembler`` forms sync sets (exact by index with hardware sync, nearest timestamp without),
``SyncMonitor`` turns them into statistics and alarms, and applies the trigger-box-loss policy.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import numpy as np

from rig.config import RigConfig
from rig.daemon.events import EventBus
from rig.sync.assign import AssignedBatch, FrameBatch, TriggerAssigner
from rig.sync.monitor import SyncAlarm, SyncMonitor, SyncMonitorConfig
from rig.sync.syncsets import SyncSet, SyncSetAssembler, SyncSetConfig

log = logging.getLogger(__name__)


class SyncPipeline:
    """Thread-safe front of the (single-consumer) sync algorithms."""

    def __init__(
        self,
        rig: RigConfig,
        events: EventBus,
        hardware: bool,
        on_fallback: Callable[[], None] | None = None,
        on_stop: Callable[[], None] | None = None,
    ) -> None:
        #: called (under the pipeline's lock) with every batch of frames that got their trigger index
        self.on_assigned: Callable[[list[AssignedBatch]], None] | None = None
        #: called (under the pipeline's lock) with every batch of sync sets the assembler emits
        self.on_sets: Callable[[list[SyncSet]], None] | None = None
        box = rig.trigger_box
        self.fps = box.rate_hz if box is not None and box.enabled else rig.cameras[0].fps
        ids = [c.id for c in rig.cameras]
        self.events = events
        self._lock = threading.RLock()  # the monitor's policy callbacks re-enter (switch_to_software)
        self.assigner = TriggerAssigner(hardware=hardware)
        self.assembler = SyncSetAssembler(
            ids, SyncSetConfig(fps=self.fps), mode="hardware" if hardware else "software"
        )
        on_loss = box.on_loss if box is not None else "fallback_software"
        self.monitor = SyncMonitor(
            ids,
            SyncMonitorConfig(fps=self.fps, on_loss=on_loss),
            on_event=self._alarm,
            mode="hardware" if hardware else "software",
            on_fallback=on_fallback,
            on_stop=on_stop,
        )
        self.last_set: SyncSet | None = None
        self.pulses = 0
        self._first_pulse: tuple[int, float] | None = None
        self._last_pulse: tuple[int, float] | None = None

    def _alarm(self, alarm: SyncAlarm) -> None:
        self.events.publish(
            "alarm",
            alarm=alarm.kind,
            camera=alarm.camera,
            message=alarm.message,
            value=alarm.value,
            key=alarm.key,
        )

    def _feed(self, batches: list[AssignedBatch]) -> None:
        if self.on_assigned is not None and batches:
            try:
                self.on_assigned(batches)
            except Exception:  # recording must never break sync
                log.exception("on_assigned failed")
        sets = self.assembler.push_batches(batches)
        if sets:
            self._emit(sets)

    def _emit(self, sets: list[SyncSet]) -> None:
        self.last_set = sets[-1]
        if self.on_sets is not None:
            try:
                self.on_sets(sets)
            except Exception:
                log.exception("on_sets failed")
        self.monitor.observe_many(sets)

    def add_pulse(self, index: int, t_rig_s: float) -> None:
        with self._lock:
            self.pulses += 1
            if self._first_pulse is None:
                self._first_pulse = (index, t_rig_s)
            self._last_pulse = (index, t_rig_s)
            self._feed(self.assigner.add_pulses([index], [t_rig_s], now_host_s=t_rig_s))

    def add_frames(self, camera_id: str, metas: list[dict[str, Any]]) -> None:
        if not metas:
            return
        batch = FrameBatch(
            camera_id=camera_id,
            session=np.array([m["session"] for m in metas], dtype=np.int64),
            sequence=np.array([m["sequence"] for m in metas], dtype=np.int64),
            device_ts_s=np.array([m["device_ts_s"] for m in metas], dtype=np.float64),
            host_ts_s=np.array([m["host_ts_s"] for m in metas], dtype=np.float64),
            arrival_host_s=np.array([m["arrival_host_s"] for m in metas], dtype=np.float64),
            exposure_us=np.array([m["exposure_us"] for m in metas], dtype=np.float64),
        )
        with self._lock:
            self._feed([self.assigner.push(batch)])

    def pulse_train(self) -> tuple[float, float] | None:
        """(rig time of pulse 0, period) from the pulses seen so far; None before two pulses."""
        with self._lock:
            a, b = self._first_pulse, self._last_pulse
        if a is None or b is None or b[0] <= a[0]:
            return None
        period = (b[1] - a[1]) / (b[0] - a[0])
        return (b[1] - b[0] * period, period)

    def poll(self, now_rig_s: float) -> None:
        with self._lock:
            self._feed(self.assigner.poll(now_rig_s))
            sets = self.assembler.poll(now_rig_s)
            if sets:
                self._emit(sets)

    def trigger_box_lost(self, reason: str) -> None:
        with self._lock:
            self.monitor.trigger_box_lost(reason)

    def switch_to_software(self) -> None:
        """After the trigger box is lost: cameras free-run; match frames by timestamp from now on."""
        with self._lock:
            self._feed(self.assigner.set_hardware(False))
            sets = self.assembler.set_mode("software")
            if sets:
                self._emit(sets)

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            status = self.monitor.snapshot().to_dict()
            status["pulses_seen"] = self.pulses
            if self.last_set is not None:
                status["last_set"] = {
                    "key": self.last_set.key,
                    "spread_us": self.last_set.spread_us,
                    "missing": list(self.last_set.missing),
                }
            status["clock_fits"] = {
                cid: {k: _plain(v) for k, v in asdict(st).items()}
                for cid, st in self.assigner.stats().items()
            }
            return status


def _plain(v: Any) -> Any:
    """JSON-safe: NaN/inf become None, numpy scalars become Python numbers."""
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not np.isfinite(v):
        return None
    return v
