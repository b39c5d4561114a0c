"""Recording a take in the camera worker process: a bounded queue from the device path to a writer thread.

The device's thread hands each frame to :meth:`CameraRecorder.offer`, which never blocks: when the queue is
full (the disk cannot keep up) the frame is dropped, counted and reported, never silently lost. The writer
thread holds a frame until the daemon's sync pipeline has given it its trigger index (hardware sync) or sync-set
key (software sync): ``assign_wait_s``, and longer while the queue has room (a loaded daemon answers late), at
most ``ASSIGN_WAIT_MAX_S``; then it writes it through :class:`capture.writer.CameraWriter`, which fsyncs every
0.5 s. A free-space guard stops writing before the disk is full and tells the daemon, which ends the take
cleanly; a write error (ENOSPC, EIO) stops this camera's recording at once, leaves its file cut back to its last
fsync (readable, nothing renamed) and tells the daemon, which ends the take.

Every frame of the take's window that is not written is counted in a drop gap with its reason, at the window's
edges too (frames not delivered before the first frame written, or before the take closed): frames written plus
frames in gaps make the window's frames.
"""

from __future__ import annotations

import collections
import logging
import math
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType

from calibration.camera import PinholeRadtan
from capture.manifest import CameraStream, StreamIntrinsics
from capture.records import FrameRecord
from capture.writer import CameraSummary, CameraWriter, Progress
from rig.config import CameraConfig
from rig.packets import FramePacket

log = logging.getLogger(__name__)

QUEUE_S = 4.0  # frames of queue per camera, in seconds of video
ASSIGN_WAIT_S = 1.0  # a frame waits this long for its trigger index / set key before it may go without one,
ASSIGN_WAIT_MAX_S = 3.5  # and on up to this long while its queue is less than ASSIGN_QUEUE_FILL full
ASSIGN_QUEUE_FILL = 0.8
EDGE_SLACK_S = 0.5  # frames this far outside the window (host time) are not even queued
STOP_DRAIN_S = 8.0  # longest stop() waits for the queue to drain before it closes the file with the rest lost
DISK_CHECK_S = 0.25
PROGRESS_S = 0.1  # the progress file (capture.writer.Progress) is rewritten this often
REPORT_S = 0.5  # drop reports to the daemon are batched this often
COMPRESSION = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD, "none": CompressionType.NONE}
NOMINAL_HFOV_DEG = 69.0  # OAK colour cameras, when a device gives no calibration


def camera_stream(
    spec: CameraConfig,
    colour: PinholeRadtan | None,
    depth: PinholeRadtan | None,
    device_id: str,
    firmware: str,
) -> CameraStream:
    """What the take's manifest says about one camera (intrinsics from the device when it has them)."""
    cw, ch = spec.colour.resolution.width, spec.colour.resolution.height
    dw, dh = spec.depth.resolution.width, spec.depth.resolution.height
    if colour is None:
        colour = PinholeRadtan.from_fov(cw, ch, NOMINAL_HFOV_DEG)
    if depth is None:
        depth = colour.scaled(dw, dh)

    def intr(c: PinholeRadtan) -> StreamIntrinsics:
        return StreamIntrinsics(width=c.width, height=c.height, K=c.K.tolist(), dist=list(c.dist))

    return CameraStream(
        camera_id=spec.id,
        colour_encoding="h265" if spec.colour.encoding == "h265" else "jpeg",
        colour=intr(colour),
        depth=intr(depth) if spec.depth.enabled else None,
        device_id=device_id,
        firmware=firmware,
    )


@dataclass(frozen=True, slots=True)
class _Queued:
    packet: FramePacket
    offered: float  # time.monotonic() when it was offered


class CameraRecorder:
    """One camera's share of a take, inside its worker process."""

    def __init__(
        self,
        take_dir: Path,
        stream: CameraStream,
        *,
        fps: float,
        min_free_bytes: int,
        send: Callable[[tuple[Any, ...]], None],
        start_rig_s: float = float("-inf"),
        compression: str = "lz4",
        part: int = 0,
        queue_s: float = QUEUE_S,
        assign_wait_s: float = ASSIGN_WAIT_S,
        stop_rig_s: float = float("inf"),
    ) -> None:
        self.stream = stream
        self.fps = fps
        self.min_free_bytes = min_free_bytes
        self.assign_wait_s = assign_wait_s
        self.assign_wait_max_s = max(assign_wait_s, ASSIGN_WAIT_MAX_S)
        self.part = part  # 0: from the take's start; k >= 1: a restarted worker's continuation
        self._send = send
        self.capacity = max(4, round(queue_s * fps))
        self.writer = CameraWriter.open(take_dir, stream, COMPRESSION[compression], part=part)
        self.progress = Progress(
            take_dir, stream.camera_id
        )  # what a crash's recover counts the lost tail from
        self._progress_at = 0.0
        self.take_dir = take_dir
        self._queue: collections.deque[_Queued] = collections.deque()
        self._assigned: dict[tuple[int, int], tuple[int, float]] = {}
        self._cond = threading.Condition()
        self._stopping = False
        self._accepting = True
        # the take's window on the rig clock (every camera gets the same one: identical sync sets at the edges);
        # a take with a duration gives its stop at the start: nothing past it is written, whatever happens
        self.start_rig_s = start_rig_s
        self.stop_rig_s = stop_rig_s
        self._stop_deadline = float("inf")  # time.monotonic() by which stop() finishes even without frames
        self._newest_offered_s = float("-inf")  # host (rig) time of the newest frame offered
        self._disk_low = False
        self.overflow_drops = 0  # frames the queue had no room for
        self.guard_drops = 0  # frames refused after the free-space guard tripped
        self.unassigned = 0  # frames written without a trigger index (hardware sync only)
        self._pending_report: dict[str, int] = {}
        self._last_report = time.monotonic()
        self._last_disk_check = 0.0
        self._last_written: tuple[int, float] | None = None  # (session, rig ts) of the last frame written
        self.error: str | None = None  # the write error that ended this camera's recording
        self.error_errno: int | None = None
        # (first session, why) of each reopened pipeline (a sync-mode change): its gap says so
        self._epochs: list[tuple[int, str]] = []
        self._close_lock = threading.Lock()
        self._overflow_keys: set[tuple[int, int]] = set()  # dropped for lack of room, not by the device
        self._thread = threading.Thread(target=self._run, name=f"recorder-{stream.camera_id}", daemon=True)
        self._thread.start()

    # -- device thread ----------------------------------------------------------------------------------
    def offer(self, packet: FramePacket) -> None:
        """Queues one frame; never blocks. A full queue or a tripped disk guard drops it (counted)."""
        with self._cond:
            if not self._accepting:
                if self._disk_low:  # the take is ending: not a drop, but counted for the operator
                    self.guard_drops += 1
                return
            self._newest_offered_s = max(self._newest_offered_s, packet.host_ts_s)
            t = packet.host_ts_s
            if t < self.start_rig_s - EDGE_SLACK_S or t > self.stop_rig_s + EDGE_SLACK_S:
                return  # outside the take's window (a camera running late at the start): never part of it
            if len(self._queue) >= self.capacity:
                self.overflow_drops += 1
                self._note_drop("writer queue full (disk too slow)")
                self._overflow_keys.add((packet.session, packet.sequence))
                return
            self._queue.append(_Queued(packet, time.monotonic()))
            self._cond.notify()

    def _note_drop(self, reason: str) -> None:
        self._pending_report[reason] = self._pending_report.get(reason, 0) + 1

    # -- daemon -----------------------------------------------------------------------------------------
    def assign(self, pairs: list[tuple[int, int, int, float]]) -> None:
        """Trigger indices from the sync pipeline: (session, sequence, trigger_index or -1, rig time)."""
        with self._cond:
            for session, sequence, index, t_rig in pairs:
                self._assigned[(session, sequence)] = (index, t_rig)
            self._cond.notify()

    def new_epoch(self, first_session: int, reason: str) -> None:
        """The camera's pipeline was reopened (a change of sync mode): its frames from ``first_session`` on are a
        new epoch; the time between the epochs is a gap with ``reason``, not a reconnect."""
        with self._cond:
            self._epochs.append((first_session, reason))

    def inject_write_error(self, err: int) -> None:
        """Test and rehearsal fault (``disk_full``, ``io_error``): the file's next write fails with ``err``."""
        self.writer.fh.fail_with(err)

    def stop(self, stop_rig_s: float | None = None, timeout_s: float = STOP_DRAIN_S) -> CameraSummary:
        """Ends the take at ``stop_rig_s`` (rig time; frames up to it are still taken and written) or, with
        None, now: what is queued is written (waiting for trigger indices as usual). Finishes the MCAP. After a
        write error the file is left as its last fsync made it (see :attr:`error`) and its summary returned."""
        with self._cond:
            self._stopping = True
            if stop_rig_s is None:
                self._accepting = False
            else:
                self.stop_rig_s = min(self.stop_rig_s, stop_rig_s)
            # late frames of the window and late trigger indices are waited for as while recording, then 1 s more
            self._stop_deadline = time.monotonic() + self.assign_wait_max_s + 1.0
            self._cond.notify()
        self._thread.join(timeout_s)
        left = 0
        if self._thread.is_alive():
            log.error("%s: writer did not drain in %.0f s; closing with frames still queued", self.camera_id,
                      timeout_s)  # fmt: skip
            with self._cond:
                self._accepting = False
                left = sum(1 for q in self._queue if q.packet.host_ts_s <= self.stop_rig_s)
                self._queue.clear()
            self._thread.join(1.0)  # the frame being written
        self._flush_reports(force=True)
        self.progress.close()
        with self._close_lock:
            if self.error is None:
                self._record_tail(left, stop_rig_s is not None)
                try:
                    return self.writer.close()
                except Exception as e:  # the summary could not be written (the disk filled as it closed)
                    self._failed(e)
            return self.writer.abandon()

    def _record_tail(self, undrained: int, windowed: bool) -> None:
        """The frames of the window after the last one written (late, stalled, dropped at the end, not drained)
        as gaps: written + gaps = the window's frames."""
        w = self.writer
        if not windowed or not math.isfinite(self.stop_rig_s):
            return
        if w.last_rig_ts_s is not None:
            lost = round((self.stop_rig_s - w.last_rig_ts_s) * self.fps - 0.5)
        elif self.part == 0 and math.isfinite(self.start_rig_s):
            lost = round((self.stop_rig_s - self.start_rig_s) * self.fps)
        else:
            return
        if lost <= 0:
            return
        last = w.last_key
        overflow = min(lost, sum(1 for k in self._overflow_keys if last is None or k > last))
        w.record_drop(overflow, "writer queue full (disk too slow)")
        undrained = min(lost - overflow, undrained)
        w.record_drop(undrained, "writer did not drain at stop")
        rest = ("refused after the free-space guard tripped" if self._disk_low
                else "not delivered before the take closed (camera late or stalled)")  # fmt: skip
        w.record_drop(lost - overflow - undrained, rest)

    @property
    def stopped(self) -> bool:
        return self.writer.closed

    @property
    def camera_id(self) -> str:
        return self.stream.camera_id

    def stats(self) -> dict[str, Any]:
        with self._cond:
            queued = len(self._queue)
        return {
            "take": self.take_dir.name,
            "written": self.writer.count,
            "queued": queued,
            "queue_capacity": self.capacity,
            "dropped": self.writer.dropped + len(self._overflow_keys),
            "overflow_drops": self.overflow_drops,
            "guard_drops": self.guard_drops,
            "unassigned": self.unassigned,
            "bytes": self.writer.bytes_written,
            "disk_low": self._disk_low,
            "error": self.error,
        }

    def _failed(self, e: BaseException) -> None:
        """A write error: this camera records nothing more, its file is cut back to its last fsync, and the
        daemon is told (it ends the take). Called with the close lock held."""
        log.error("%s: recording failed: %s: %s", self.camera_id, type(e).__name__, e)
        self.error = f"{type(e).__name__}: {e}"
        self.error_errno = e.errno if isinstance(e, OSError) else None
        with self._cond:
            self._accepting = False
            self._queue.clear()
        kept = self.writer.abandon()  # cut back to the last fsync: the file is readable where it is
        self._safe_send(("record_error", {"message": self.error, "errno": self.error_errno,
                                          "last_rig_ts_s": kept.last_rig_ts_s}))  # fmt: skip

    # -- writer thread ----------------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            self._loop()
        except Exception as e:  # a write error (disk full or gone, I/O error): stop this camera's recording
            log.debug("%s: write error", self.camera_id, exc_info=True)
            with self._close_lock:
                self._failed(e)

    def _loop(self) -> None:
        while True:
            with self._cond:
                if self._finished():
                    self._accepting = False
                    self._queue.clear()
                    return
                item = self._next_ready()
                if item is None:
                    self._cond.wait(0.02)
                    item = self._next_ready()
            if item is not None:
                q, trigger = item
                t = trigger[1] if trigger is not None and trigger[0] >= 0 else q.packet.host_ts_s
                if t > self.stop_rig_s:  # past the end of the take: nothing after it is written
                    with self._cond:
                        self._accepting = False
                        self._queue.clear()
                    return
                if t >= self.start_rig_s:
                    self._write(q.packet, trigger)
            else:
                self.writer.tick()
            self._check_disk()
            self._flush_reports()
            self._note_progress()

    def _note_progress(self) -> None:
        """Every PROGRESS_S: the newest frame of the window taken so far (offered, queued or written)."""
        now = time.monotonic()
        if now - self._progress_at < PROGRESS_S:
            return
        self._progress_at = now
        with self._cond:
            newest = min(self._newest_offered_s, self.stop_rig_s)
        if newest >= self.start_rig_s:
            self.progress.update(newest, self.writer.count)

    def _finished(self) -> bool:
        """Stopping, and nothing more can come (with the lock held)."""
        if not self._stopping:
            return False
        if not self._accepting and not self._queue:
            return True
        if not self._queue and self._newest_offered_s > self.stop_rig_s + 0.1:
            return True  # frames past the end arrived and were all handled
        return not self._queue and time.monotonic() > self._stop_deadline

    def _next_ready(self) -> tuple[_Queued, tuple[int, float] | None] | None:
        """The head of the queue once it may be written (with the lock held)."""
        if not self._queue:
            return None
        head = self._queue[0]
        key = (head.packet.session, head.packet.sequence)
        got = self._assigned.pop(key, None)
        if got is None:  # its trigger index (hardware sync) or sync-set key (software sync) is on its way
            now = time.monotonic()
            waited = now - head.offered
            if waited < self.assign_wait_s:
                return None
            room = len(self._queue) < ASSIGN_QUEUE_FILL * self.capacity
            late = self._stopping and now > self._stop_deadline
            if room and waited < self.assign_wait_max_s and not late:
                return None  # a loaded daemon answers late: wait on while the queue has room
            self.unassigned += 1
            if self.unassigned == 1:
                log.warning("%s: frame %s written without trigger index after %.2f s (the daemon's sync "
                            "pipeline is late; counted as unassigned)", self.camera_id, key, waited)  # fmt: skip
            else:
                log.debug("%s: frame %s written without index after %.2f s", self.camera_id, key, waited)
        self._queue.popleft()
        return head, got

    def _write(self, p: FramePacket, trigger: tuple[int, float] | None) -> None:
        w = self.writer
        trigger_index = None if trigger is None or trigger[0] < 0 else int(trigger[0])
        rig_ts = trigger[1] if trigger is not None and trigger[0] >= 0 else p.host_ts_s
        if w.last_key is None and self.part == 0 and math.isfinite(self.start_rig_s):
            # the take's first frames never came (a camera late at the start): a gap before the first frame
            w.record_drop(round((rig_ts - self.start_rig_s) * self.fps - 0.5),
                          "not delivered before the camera's first frame of the take", rig_ts_s=self.start_rig_s)  # fmt: skip
        if w.last_key is not None:
            last_session, last_seq = w.last_key
            if p.session != last_session:
                # a reconnect or a reopened pipeline: sequences restart; the frames lost are the time gap in frames
                assert self._last_written is not None
                lost = max(0, round((rig_ts - self._last_written[1]) * self.fps) - 1)
                reason = "camera disconnected (reconnected as a new session)"
                with self._cond:
                    epoch = next((e for e in self._epochs if last_session < e[0] <= p.session), None)
                if epoch is not None:
                    reason = epoch[1]
                w.record_drop(lost, reason)
            else:  # frames the queue had no room for leave a sequence gap: say why, not "device drop"
                skipped = sorted(
                    k for k in self._overflow_keys if k[0] == p.session and last_seq < k[1] < p.sequence
                )
                if skipped:
                    w.record_drop(len(skipped), "writer queue full (disk too slow)", in_sequence_gap=True)
                    self._overflow_keys.difference_update(skipped)
        colour, fmt = (p.colour_h265, "h265") if p.colour_h265 is not None else (p.colour_jpeg, "jpeg")
        if colour is None:
            from rig.sim.device import encode_jpeg

            colour, fmt = encode_jpeg(p.colour(), 92), "jpeg"
        w.write(
            FrameRecord(
                camera_id=self.camera_id,
                sequence=p.sequence,
                session=p.session,
                trigger_index=trigger_index,
                device_ts_s=p.device_ts_s,
                host_ts_s=p.host_ts_s,
                rig_ts_s=rig_ts,
                exposure_us=p.exposure_us,
                colour_format="h265" if fmt == "h265" else "jpeg",
                colour_data=colour,
                depth_mm=p.depth_mm if self.stream.depth is not None else None,
                iso=p.iso,
                temperature_c=p.temperature_c,
            )
        )
        self._last_written = (p.session, rig_ts)

    def _check_disk(self) -> None:
        now = time.monotonic()
        if now - self._last_disk_check < DISK_CHECK_S or self._disk_low:
            return
        self._last_disk_check = now
        free = shutil.disk_usage(self.take_dir).free
        if free < self.min_free_bytes:
            with self._cond:
                self._disk_low = True
                self._accepting = False
            log.warning("%s: free space %.0f MB below the guard: recording stops", self.camera_id, free / 1e6)
            self._safe_send(("record_disk_low", int(free)))

    def _flush_reports(self, force: bool = False) -> None:
        now = time.monotonic()
        if not self._pending_report or (not force and now - self._last_report < REPORT_S):
            return
        with self._cond:
            report, self._pending_report = self._pending_report, {}
        self._last_report = now
        for reason, count in report.items():
            self._safe_send(("record_drop", {"count": count, "reason": reason}))

    def _safe_send(self, msg: tuple[Any, ...]) -> None:
        try:
            self._send(msg)
        except (BrokenPipeError, OSError):
            log.warning("%s: daemon unreachable; keeps recording until stopped", self.camera_id)
