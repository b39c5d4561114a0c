"""The daemon's brain, independent of HTTP: state machine, camera supervisor, events, periodic stats."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

from rig import __version__
from rig.config import RigConfig, SimCameraConfig
from rig.daemon.calibcontrol import CalibrationControl
from rig.daemon.events import EventBus
from rig.daemon.state import RigState, StateMachine
from rig.daemon.supervisor import Supervisor
from rig.daemon.sync import SyncPipeline
from rig.daemon.takes import (
    TakeCommitError,
    TakeSession,
    continue_take,
    finish,
    route_assignments,
    route_set_keys,
    start_take,
)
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
        self.sync: SyncPipeline | None = None
        self.box: Any = None  # rig.sync.triggerbox.TriggerBox while streaming with hardware sync
        self.take: TakeSession | None = None  # the take being recorded
        self.last_take: dict[str, Any] | None = None  # what the last finished take wrote
        self._last_pairing = 0.0
        self._command_lock = threading.Lock()  # one operator command at a time: no interleaved transitions
        self._stop = threading.Event()
        self.calibration = CalibrationControl(self)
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
                box_cfg = self.rig.trigger_box
                hardware = box_cfg is not None and box_cfg.enabled
                self.sync = SyncPipeline(
                    self.rig,
                    self.events,
                    hardware,
                    on_fallback=self._fallback_to_software,
                    on_stop=self._policy_stop,
                )
                trigger = self._start_trigger_box() if hardware else None
                self.supervisor = Supervisor(
                    self.rig,
                    self.events,
                    self.epoch,
                    self.state_dir / "logs",
                    self.clip_frames,
                    self.base_dir,
                    on_frames=self.sync.add_frames,
                    trigger=trigger,
                    on_record=self._on_record,
                    on_ready=self._on_camera_ready,
                    on_detection=self.calibration.on_detection,
                )
                self.sync.on_assigned = self._on_assigned
                self.sync.on_sets = self._on_sets
                self.supervisor.start(order)
            except Exception:
                self._stop_trigger_box()
                self.machine.transition(RigState.STOPPING)
                self.machine.transition(RigState.IDLE)
                self.events.publish("state", state=RigState.IDLE.value)
                raise
            self.machine.transition(RigState.STREAMING)
            self.events.publish("state", state=RigState.STREAMING.value, start_order=order)
            return self.status()

    def stop_stream(self) -> dict[str, Any]:
        with self._command_lock:
            if self.machine.state is RigState.RECORDING:
                self._finish_take("stream stopped")
            if self.calibration.session is not None and self.calibration.session.state == "collecting":
                self.calibration.session.cancel()
            self.machine.transition(RigState.STOPPING)
            self.events.publish("state", state=RigState.STOPPING.value)
            try:
                if self.supervisor is not None:
                    self.supervisor.stop()
                    self.supervisor = None
                self._stop_trigger_box()
            finally:
                self.machine.transition(RigState.IDLE)
                self.events.publish("state", state=RigState.IDLE.value)
            return self.status()

    # -- recording --------------------------------------------------------------------------------------
    def takes_dir(self) -> Path:
        d = self.rig.storage.takes_dir
        return d if d.is_absolute() else (self.base_dir or Path.cwd()) / d

    def start_record(self, take_id: str, duration_s: float | None = None, notes: str = "") -> dict[str, Any]:
        """Starts a take on every camera (the rig must be streaming); ``duration_s`` ends it by itself."""
        with self._command_lock:
            state = self.machine.state
            if state is RigState.IDLE:
                raise RigError("the rig is not streaming: `rig stream start` first, then `rig record start`")
            if state is RigState.RECORDING and self.take is not None:
                raise RigError(f"already recording take {self.take.take_id!r}: `rig record stop` first")
            sup, sync = self.supervisor, self.sync
            if sup is None or sync is None or state is not RigState.STREAMING:
                raise RigError(f"the rig is {state.value}: wait until it is streaming")
            box = self.rig.trigger_box
            hardware = box is not None and box.enabled and sync.monitor.snapshot().mode == "hardware"
            self.take = start_take(
                sup,
                self.events,
                takes_dir=self.takes_dir(),
                take_id=take_id,
                notes=notes,
                rig_config=self.rig.model_dump(mode="json"),
                calibration=self.calibration.current_for_take(),
                duration_s=duration_s,
                fps=sync.fps,
                hardware_sync=hardware,
                min_free_bytes=int(self.rig.storage.min_free_gb * 1e9),
                now_rig_s=self.rig_time(),
                pulses=sync.pulse_train() if hardware else None,
                compression=self.rig.storage.compression,
            )
            self.machine.transition(RigState.RECORDING)
            self.events.publish("state", state=RigState.RECORDING.value, take=take_id)
            if duration_s is not None:
                threading.Thread(
                    target=self._stop_after, args=(self.take, duration_s), name="take-timer", daemon=True
                ).start()
            return self.status()

    def stop_record(self, reason: str = "operator") -> dict[str, Any]:
        with self._command_lock:
            if self.machine.state is not RigState.RECORDING or self.take is None:
                raise RigError("no take is recording: `rig record start --take NAME` starts one")
            self._finish_take(reason)
            return self.status()

    def _finish_take(self, reason: str, stop_rig_s: float | None = None) -> None:
        """Ends the take (command lock held) at ``stop_rig_s`` (default: now). The rig goes back to
        streaming. Trigger indices keep flowing to the recorders until they are done. A commit that fails is an
        alarm (``record_commit_failed``) saying what to do, and ``last_take`` says so."""
        take = self.take
        if take is None:
            return
        self.events.publish("state", state="finishing_take", take=take.take_id, reason=reason)
        try:
            sup = self.supervisor
            assert sup is not None
            manifest = finish(
                sup,
                self.events,
                take,
                now_rig_s=self.rig_time() if stop_rig_s is None else stop_rig_s,
                sync_stats=self._take_sync_stats(),
                reason=reason,
                pulses=self.sync.pulse_train() if self.sync is not None and take.hardware_sync else None,
            )
            window = manifest.sync_stats["window_rig_s"]
            self.last_take = {
                "take": manifest.take_id,
                "path": str(take.take_dir),
                "status": manifest.status,
                "reason": reason,
                "frames": manifest.frame_counts,
                "drops": manifest.drops.count,
                "duration_s": round(window[1] - window[0], 3),
                "sync_sets": {
                    k: manifest.sync_stats[k] for k in ("expected_sets", "complete_sets", "incomplete_sets")
                },
                "errors": dict(take.errors),
            }
        except TakeCommitError as e:
            log.error("%s", e)
            self.events.publish("alarm", alarm="record_commit_failed", take=take.take_id, message=str(e))
            self.last_take = {
                "take": take.take_id,
                "path": str(take.take_dir),
                "status": "commit_failed",
                "reason": reason,
                "error": str(e),
                "errors": dict(take.errors),
            }
        finally:
            self.take = None
            self.machine.transition(RigState.STREAMING)
            self.events.publish("state", state=RigState.STREAMING.value)

    def _stop_after(self, take: TakeSession, duration_s: float) -> None:
        end = take.started_rig_s + duration_s
        if self._stop.wait(max(0.0, end - self.rig_time())):
            return
        self._finish_if_current(take, "duration reached", end)

    def _on_assigned(self, batches: list[Any]) -> None:
        take, sup = self.take, self.supervisor
        if take is not None and sup is not None:
            route_assignments(sup, take, batches)

    def _on_camera_ready(self, camera_id: str) -> None:
        self.calibration.on_ready(camera_id)
        take, sup = self.take, self.supervisor
        if take is not None and sup is not None:
            continue_take(sup, self.events, take, camera_id)

    def _on_sets(self, sets: list[Any]) -> None:
        self.calibration.on_sets(sets)
        take, sup = self.take, self.supervisor
        if take is not None and sup is not None:
            route_set_keys(sup, take, sets)

    def _on_record(self, camera_id: str, kind: str, payload: Any) -> None:
        take = self.take
        if kind == "record_drop":
            if take is not None:
                take.drops[camera_id] = take.drops.get(camera_id, 0) + int(payload["count"])
            self.events.publish(
                "record_drop", camera=camera_id, count=payload["count"], reason=payload["reason"]
            )
        elif kind == "record_disk_low":
            self.events.publish(
                "alarm",
                alarm="disk_low",
                camera=camera_id,
                message=f"free space {int(payload) / 1e9:.2f} GB is below storage.min_free_gb: the take stops",
            )
            if take is not None:
                threading.Thread(
                    target=self._finish_if_current, args=(take, "disk free-space guard"), daemon=True
                ).start()
        elif kind == "record_error":  # a write error (ENOSPC, EIO): the take ends at once
            message = str(payload["message"] if isinstance(payload, dict) else payload)
            self.events.publish(
                "alarm",
                alarm="record_error",
                camera=camera_id,
                message=f"{camera_id} could not write take "
                f"{take.take_id if take is not None else '?'}: {message}; the take ends now",
            )
            if take is not None:
                take.errors[camera_id] = message
                threading.Thread(
                    target=self._finish_if_current,
                    args=(take, f"write error on {camera_id}: {message}"),
                    name="take-write-error",
                    daemon=True,
                ).start()

    def _finish_if_current(self, take: TakeSession, reason: str, stop_rig_s: float | None = None) -> None:
        """Ends ``take`` unless an operator ended it first (the timer and the disk guard run on their threads)."""
        with self._command_lock:
            if self.take is take:
                self._finish_take(reason, stop_rig_s)

    def _take_sync_stats(self) -> dict[str, Any]:
        if self.sync is None:
            return {}
        snap = self.sync.snapshot()
        return {k: snap.get(k) for k in ("mode", "complete_sets", "incomplete_sets", "spread_us_p50",
                                         "spread_us_p95", "spread_us_max")}  # fmt: skip

    def rig_time(self) -> float:
        return time.monotonic() - self.epoch

    # -- trigger box ------------------------------------------------------------------------------------
    def _start_trigger_box(self) -> tuple[float, float] | None:
        """Opens and starts the trigger box (before the cameras: FSYNC inputs need pulses). Returns the pulse
        train as (rig time of pulse 0, period) for simulated cameras when the box is the built-in emulator."""
        from rig.sync.triggerbox import TriggerBox, TriggerBoxError

        cfg = self.rig.trigger_box
        assert cfg is not None
        box = TriggerBox.from_config(cfg)
        box.on_pulse = self._on_pulse
        box.on_lost = self._on_box_lost
        try:
            box.open()
            box.set_rate(cfg.rate_hz)
            box.set_pulse_width(cfg.pulse_width_us)
            box.pair_clock(n=12)
            box.start()
        except TriggerBoxError as e:
            box.close()
            raise DeviceError(f"trigger box on {cfg.port}: {e}") from e
        self.box = box
        self._last_pairing = time.monotonic()
        identity = box.identify()
        self.events.publish("trigger_box_started", port=box.port, rate_hz=cfg.rate_hz, box=str(identity))
        if box.emulator is not None and box.emulator.schedule is not None:
            sched = box.emulator.schedule
            t0 = sched.host_time_s(0) - self.epoch
            period = (sched.host_time_s(10_000) - sched.host_time_s(0)) / 10_000
            return (t0, period)
        return None

    def _stop_trigger_box(self) -> None:
        box, self.box = self.box, None
        if box is None:
            return
        from rig.sync.triggerbox import TriggerBoxError

        try:
            if box.connected:
                box.stop()
        except TriggerBoxError as e:
            log.warning("trigger box stop: %s", e)
        finally:
            box.close()

    def _on_pulse(self, pulse: Any) -> None:
        box, sync = self.box, self.sync
        if box is None or sync is None:
            return
        try:
            t_host = box.box_to_host_s(pulse.box_time_us)
        except Exception:  # not paired yet: the line's arrival time is the best estimate
            t_host = pulse.host_time_s
        sync.add_pulse(pulse.index, t_host - self.epoch)

    def _on_box_lost(self, error: Exception) -> None:
        self.events.publish("trigger_box_lost", message=str(error))
        if self.sync is not None:
            self.sync.trigger_box_lost(str(error))

    def _fallback_to_software(self) -> None:
        """Policy fallback_software: cameras free-run, frames are matched by timestamp; an alarm says so."""
        if self.sync is not None:
            self.sync.switch_to_software()
        take = self.take
        if take is not None and take.hardware_sync:
            # a new epoch of the take (under the sync pipeline's lock, as the switch): its frames from now on are
            # keyed by their sync sets, and the cameras record on through their pipelines' reopening
            take.hardware_sync = False
            now = self.rig_time()
            epoch = {"mode": "software", "from_rig_s": round(now, 6), "reason": "trigger box lost"}
            take.epochs.append(epoch)
            self.events.publish("record_epoch", take=take.take_id, mode="software", rig_s=round(now, 3),
                                reason="trigger box lost")  # fmt: skip
        sup = self.supervisor
        if sup is not None:
            # workers restarted from now on start free running too
            cams = [c.model_copy(update={"sync_role": "off"}) for c in sup.rig.cameras]
            sup.rig = sup.rig.model_copy(update={"cameras": cams})
            for cam in self.rig.cameras:
                sup.send(cam.id, ("free_run",))
        self.events.publish("sync_mode", mode="software", reason="trigger box lost")

    def _policy_stop(self) -> None:
        """Policy stop: the rig stops streaming (from another thread: this runs on the box's reader)."""

        def stop() -> None:
            try:
                self.stop_stream()
            except RigError as e:
                log.warning("policy stop: %s", e)

        threading.Thread(target=stop, name="policy-stop", daemon=True).start()

    def _try_reconnect_box(self, box: Any) -> None:
        """A lost box is retried every few seconds; once back, its clock is paired again. The rig stays on
        software sync until the next stream start (frames already matched by timestamp are not re-keyed)."""
        from rig.sync.triggerbox import TriggerBoxError

        try:
            back = box.reconnect(max_wait_s=0.5)
            box.pair_clock(n=8)
        except TriggerBoxError as e:
            log.info("trigger box still away: %s", e)
            return
        self.events.publish(
            "trigger_box_reconnected",
            port=back.port,
            rebooted=back.box_rebooted,
            message="trigger box is back; stop and start the stream to return to hardware sync",
        )

    def trigger_box_fault(self, kind: str) -> dict[str, Any]:
        box = self.box
        if box is None or box.emulator is None:
            raise RigError("no built-in trigger box emulator is running (port: sim, while streaming)")
        if kind == "unplug":
            box.emulator.unplug()
        elif kind == "replug":
            box.emulator.start()
        self.events.publish("fault_injected", fault=f"trigger_box_{kind}")
        return {"trigger_box": kind}

    def _start_order(self) -> list[str]:
        """The backends decide (Luxonis: FSYNC master first); backends start in the order they first appear."""
        from rig.backends.registry import backend_class
        from rig.backends.sim import SimBackend

        order: list[str] = []
        kinds = list(dict.fromkeys(c.kind for c in self.rig.cameras))
        for kind in kinds:
            specs = [c for c in self.rig.cameras if c.kind == kind]
            backend: Any = SimBackend(self.rig) if kind == "sim" else backend_class(kind)()
            order += [c.id for c in backend.start_order(specs)]
        return order

    def camera_ids(self) -> list[str]:
        return [c.id for c in self.rig.cameras]

    def require_camera(self, camera_id: str) -> None:
        if camera_id not in self.camera_ids():
            raise KeyError(f"no camera '{camera_id}'; cameras: {', '.join(self.camera_ids())}")

    def preview(self, camera_id: str) -> bytes:
        self.require_camera(camera_id)
        sup = self.supervisor
        if sup is None or self.machine.state not in (RigState.STREAMING, RigState.RECORDING):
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
            "trigger_box": self._box_status(),
            "recording": None if self.take is None else self.take.info(self.rig_time(), self.supervisor),
            "last_take": self.last_take,
            "takes_dir": str(self.takes_dir()),
            "sync": self.sync.snapshot() if self.sync is not None and self.supervisor is not None else None,
            "calibration": self._calibration_info(),
            "calibration_session": self._session_brief(),
        }

    def _calibration_info(self) -> dict[str, Any] | None:
        try:
            return self.calibration.store.info()
        except (RigError, KeyError, OSError) as e:  # a damaged store must not break the status
            return {"error": str(e)}

    def _session_brief(self) -> dict[str, Any] | None:
        s = self.calibration.session
        if s is None:
            return None
        return {"id": s.session_id, "mode": s.mode, "state": s.state, "message": s.message}

    def _box_status(self) -> dict[str, Any] | None:
        cfg = self.rig.trigger_box
        if cfg is None:
            return None
        box = self.box
        out: dict[str, Any] = {"port": cfg.port, "enabled": cfg.enabled, "connected": False}
        if box is not None:
            fit = box.clock_fit
            stats = box.stats
            out.update(
                connected=box.connected,
                device=box.port,
                running=box.running,
                pulses=stats.pulses,
                missed_reports=stats.missed_reports,
                clock_residual_us=None if fit is None else round(float(fit.residual_us), 1),
                clock_drift_ppm=None if fit is None else round(float(fit.drift_ppm), 2),
            )
        return out

    def _stats_loop(self) -> None:
        while not self._stop.wait(STATS_PERIOD_S):
            sup = self.supervisor
            if sup is None:
                continue
            if self.sync is not None:
                self.sync.poll(time.monotonic() - self.epoch)
            box = self.box
            if box is not None and not box.connected and time.monotonic() - self._last_pairing > 5.0:
                self._last_pairing = time.monotonic()
                self._try_reconnect_box(box)
            elif box is not None and box.connected and time.monotonic() - self._last_pairing > 5.0:
                try:
                    box.pair_clock(n=8)
                except Exception as e:  # a lost box is reported through on_lost
                    log.warning("trigger box re-pairing failed: %s", e)
                self._last_pairing = time.monotonic()
            snap = sup.snapshot()
            sync = self.sync.snapshot() if self.sync is not None else {}
            self.events.publish(
                "stats",
                sync={k: sync.get(k) for k in ("mode", "last_spread_us", "spread_us_p95", "complete_sets")},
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
        if self.take is not None:
            with self._command_lock:
                self._finish_take("daemon shutting down")
        if self.supervisor is not None:
            try:
                self.stop_stream()
            except RigError:
                self.supervisor.stop()
        self.events.publish("daemon_stopped")
        self.events.close()
