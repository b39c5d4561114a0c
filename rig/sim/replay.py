"""Real-time replay of simulated cameras: pre-rendered clips released at their host arrival times.

Rendering 4 cameras at 30 fps live is far beyond 2 CPU cores, so each camera's frames are rendered once into a
short in-memory ``Clip`` (JPEG colour + raw depth) and then *replayed* through the full timing model (device
clocks, FSYNC or free-running, link latency, faults): one scheduler thread plans every camera a little ahead,
merges their packets in arrival order and sleeps until the next arrival (``threading.Event.wait``, never a busy
wait). The clip loops; timestamps keep increasing. Packets go to a callback or to a bounded ``DropOldestQueue``
that never blocks.

Rig time during a replay is ``t_start_s + (time.monotonic() - monotonic at start)``: the host clock is the rig
clock, as everywhere in the simulator.
"""

from __future__ import annotations

import heapq
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType

import numpy as np
import numpy.typing as npt

from rig.packets import FramePacket
from rig.sim.device import RenderFn, SimDevice, check_frame, encode_jpeg
from rig.sim.timing import FrameTiming, TriggerSource

logger = logging.getLogger(__name__)

U16 = npt.NDArray[np.uint16]

#: Where replayed packets go; called on the scheduler thread, so it must be quick (or hand off to a queue).
PacketSink = Callable[[FramePacket], None]


class ReplayError(RuntimeError):
    """The replay thread failed (e.g. the sink raised); the original exception is the cause."""


@dataclass(frozen=True, slots=True, eq=False)  # holds arrays: compared by identity
class Clip:
    """Pre-rendered frames of one camera at ``fps`` from ``t0_s``: JPEG colour and raw depth, in memory."""

    t0_s: float
    fps: float
    colour_jpeg: tuple[bytes, ...]
    depth_mm: tuple[U16, ...]  # each (h, w) uint16 millimetres, read-only (shared by every packet using it)

    def __post_init__(self) -> None:
        if not self.colour_jpeg or len(self.colour_jpeg) != len(self.depth_mm):
            raise ValueError("a clip needs at least one frame and as many depth maps as colour images")

    @classmethod
    def render(
        cls,
        render_fn: RenderFn,
        *,
        n_frames: int,
        fps: float = 30.0,
        t0_s: float = 0.0,
        jpeg_quality: int = 90,
    ) -> Clip:
        """Renders ``n_frames`` at ``t0_s + i / fps`` (true time) and encodes them."""
        if n_frames < 1:
            raise ValueError(f"a clip needs n_frames >= 1, got {n_frames}")
        jpegs: list[bytes] = []
        depths: list[U16] = []
        for i in range(n_frames):
            colour, depth = render_fn(t0_s + i / fps)
            check_frame(colour, depth)
            jpegs.append(encode_jpeg(colour, jpeg_quality))
            d = np.array(depth, dtype=np.uint16, copy=True)
            d.flags.writeable = False
            depths.append(d)
        return cls(t0_s, fps, tuple(jpegs), tuple(depths))

    def __len__(self) -> int:
        return len(self.colour_jpeg)

    @property
    def nbytes(self) -> int:
        return sum(len(j) for j in self.colour_jpeg) + sum(d.nbytes for d in self.depth_mm)

    def index_at(self, t_true_s: float) -> int:
        """The clip frame nearest to true time ``t_true_s``, looping (content jumps back at each loop)."""
        return round((t_true_s - self.t0_s) * self.fps) % len(self)


class DropOldestQueue:
    """A bounded packet queue that never blocks the producer: when full, the oldest packet is dropped (counted)."""

    def __init__(self, maxsize: int) -> None:
        if maxsize < 1:
            raise ValueError(f"queue size must be >= 1, got {maxsize}")
        self.maxsize = maxsize
        self._items: deque[FramePacket] = deque()
        self._cond = threading.Condition()
        self._dropped = 0

    def put(self, packet: FramePacket) -> None:
        with self._cond:
            if len(self._items) >= self.maxsize:
                self._items.popleft()
                self._dropped += 1
            self._items.append(packet)
            self._cond.notify()

    __call__ = put

    def get(self, timeout_s: float | None = None) -> FramePacket:
        """The oldest packet; waits up to ``timeout_s`` (None: forever), then raises ``queue.Empty``."""
        with self._cond:
            if not self._cond.wait_for(lambda: bool(self._items), timeout=timeout_s):
                raise queue.Empty
            return self._items.popleft()

    def drain(self) -> list[FramePacket]:
        """All queued packets, oldest first, without waiting."""
        with self._cond:
            out = list(self._items)
            self._items.clear()
            return out

    @property
    def dropped(self) -> int:
        with self._cond:
            return self._dropped

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


@dataclass(frozen=True, slots=True)
class ReplayStats:
    """Counters of a replay so far."""

    wall_s: float  # since start()
    delivered: Mapping[str, int]  # packets handed to the sink, per camera
    late: Mapping[str, int]  # of which delivered more than late_after_s after their arrival time
    max_lateness_s: float
    queue_dropped: int  # dropped by a DropOldestQueue sink (0 for a callback)
    cpu_s: float  # process CPU time since start() (all threads of the process)


@dataclass(slots=True)
class _Lane:
    """The scheduler's state for one camera."""

    device: SimDevice
    clip: Clip
    planned_until_s: float
    last_key: tuple[int, int] = (-1, -1)  # (session, sequence) last delivered
    delivered: int = 0
    late: int = 0
    version: int = 0


class RealtimeReplay:
    """Replays cameras in real time on one scheduler thread.

    ``clips`` maps camera id to its clip (or one clip for all). ``triggers``: a ``TriggerSource`` (a software
    timer standing in for the trigger box, e.g. ``PeriodicTrigger(30.0)``) shared by all cameras, or None for
    free-running. A packet counts as late when it is handed over more than ``late_after_s`` after its arrival
    time.
    """

    def __init__(
        self,
        devices: Sequence[SimDevice],
        clips: Mapping[str, Clip] | Clip,
        sink: PacketSink | DropOldestQueue,
        *,
        triggers: TriggerSource | None = None,
        t_start_s: float = 0.0,
        late_after_s: float = 0.005,
        plan_window_s: float = 0.25,
        plan_lead_s: float = 0.2,
    ) -> None:
        if not devices:
            raise ValueError("nothing to replay: give at least one SimDevice")
        ids = [d.camera_id for d in devices]
        if len(set(ids)) != len(ids):
            raise ValueError(f"camera ids must be unique, got {ids}")
        if not isinstance(clips, Clip):
            missing = [i for i in ids if i not in clips]
            if missing:
                raise ValueError(f"no clip for cameras {missing}: render one per camera with Clip.render")
        self._lanes = [
            _Lane(
                d,
                clips if isinstance(clips, Clip) else clips[d.camera_id],
                t_start_s,
                version=d.faults.version,
            )
            for d in devices
        ]
        self._index = {d.camera_id: i for i, d in enumerate(devices)}
        self._sink: PacketSink = sink.put if isinstance(sink, DropOldestQueue) else sink
        self._queue = sink if isinstance(sink, DropOldestQueue) else None
        self._triggers = triggers
        self.t_start_s = t_start_s
        self.late_after_s = late_after_s
        self.plan_window_s = plan_window_s
        self.plan_lead_s = plan_lead_s
        self._heap: list[tuple[float, int, int, FrameTiming]] = []
        self._counter = 0
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._requests: deque[tuple[int, str, float]] = deque()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._mono0 = 0.0
        self._cpu0 = 0.0
        self._max_late = 0.0
        self._error: BaseException | None = None

    # --- control ------------------------------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("replay already started")
        self._mono0 = time.monotonic()
        self._cpu0 = time.process_time()
        self._thread = threading.Thread(target=self._run, name="sim-replay", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> ReplayStats:
        """Stops the thread and returns the final counters; raises ``ReplayError`` if the thread failed."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        stats = self.stats()
        if self._error is not None:
            raise ReplayError(f"replay thread failed: {self._error!r}") from self._error
        return stats

    def __enter__(self) -> RealtimeReplay:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    def now_s(self) -> float:
        """Current rig time of the replay, seconds."""
        return self.t_start_s + (time.monotonic() - self._mono0)

    def rig_time_to_monotonic(self, t_s: float) -> float:
        """The ``time.monotonic()`` reading at rig time ``t_s``."""
        return self._mono0 + (t_s - self.t_start_s)

    def inject_disconnect(self, camera_id: str, duration_s: float) -> None:
        """Disconnects a camera now for ``duration_s`` (it comes back rebooted)."""
        self._request(camera_id, "disconnect", duration_s)

    def inject_stall(self, camera_id: str, duration_s: float) -> None:
        """Stalls a camera's link now for ``duration_s``."""
        self._request(camera_id, "stall", duration_s)

    def _request(self, camera_id: str, kind: str, duration_s: float) -> None:
        if camera_id not in self._index:
            raise KeyError(f"unknown camera {camera_id!r}; replaying {sorted(self._index)}")
        if not duration_s > 0.0:
            raise ValueError(f"fault duration must be > 0 s, got {duration_s}")
        self._requests.append((self._index[camera_id], kind, duration_s))
        self._wake.set()

    def stats(self) -> ReplayStats:
        with self._lock:
            return ReplayStats(
                wall_s=time.monotonic() - self._mono0,
                delivered={ln.device.camera_id: ln.delivered for ln in self._lanes},
                late={ln.device.camera_id: ln.late for ln in self._lanes},
                max_lateness_s=self._max_late,
                queue_dropped=self._queue.dropped if self._queue is not None else 0,
                cpu_s=time.process_time() - self._cpu0,
            )

    # --- scheduler thread ---------------------------------------------------------------------------------

    def _push(self, lane_i: int, timings_from_s: float, timings_to_s: float) -> None:
        lane = self._lanes[lane_i]
        ft = lane.device.schedule(timings_from_s, timings_to_s, self._triggers)
        for i in range(len(ft)):
            key = (int(ft.session[i]), int(ft.sequence[i]))
            if key <= lane.last_key:
                continue
            heapq.heappush(self._heap, (float(ft.arrival_host_s[i]), self._counter, lane_i, ft.record(i)))
            self._counter += 1

    def _replan(self, lane_i: int) -> None:
        """After a fault was injected: forget the camera's pending packets and plan them again."""
        lane = self._lanes[lane_i]
        mine = [e for e in self._heap if e[2] == lane_i]
        start = min((e[3].t_exposure_start_s for e in mine), default=lane.planned_until_s)
        self._heap = [e for e in self._heap if e[2] != lane_i]
        heapq.heapify(self._heap)
        lane.version = lane.device.faults.version
        self._push(lane_i, start, lane.planned_until_s)

    def _deliver(self, lane_i: int, timing: FrameTiming) -> None:
        lane = self._lanes[lane_i]
        clip = lane.clip
        k = clip.index_at(timing.t_exposure_mid_s)
        packet = lane.device.make_packet(timing, clip.depth_mm[k], colour_jpeg=clip.colour_jpeg[k])
        self._sink(packet)
        lateness = self.now_s() - timing.arrival_host_s
        with self._lock:
            lane.delivered += 1
            lane.last_key = (timing.session, timing.sequence)
            if lateness > self.late_after_s:
                lane.late += 1
                logger.debug("%s#%d late by %.1f ms", lane.device.camera_id, timing.sequence, lateness * 1e3)
            self._max_late = max(self._max_late, lateness)

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as e:  # handed to stop(), which raises it in the caller's thread
            logger.exception("replay thread failed")
            self._error = e

    def _loop(self) -> None:
        while not self._stop.is_set():
            while self._requests:
                lane_i, kind, duration = self._requests.popleft()
                device = self._lanes[lane_i].device
                now = self.now_s()
                if kind == "disconnect":
                    device.inject_disconnect(now, duration)
                else:
                    device.inject_stall(now, duration)
            for i, lane in enumerate(self._lanes):
                if lane.device.faults.version != lane.version:
                    self._replan(i)
            # Plan at most one window of the most urgent camera per pass, so that deliveries interleave with
            # planning instead of waiting behind every camera's planning at once.
            urgent = min(range(len(self._lanes)), key=lambda i: self._lanes[i].planned_until_s)
            lane = self._lanes[urgent]
            planned = lane.planned_until_s < self.now_s() + self.plan_lead_s
            if planned:
                nxt = lane.planned_until_s + self.plan_window_s
                self._push(urgent, lane.planned_until_s, nxt)
                lane.planned_until_s = nxt
            # Everything arriving before every camera's planning horizon is known, so it can go out in order.
            safe = min(ln.planned_until_s for ln in self._lanes)
            while self._heap and self._heap[0][0] <= min(self.now_s(), safe):
                _, _, lane_i, timing = heapq.heappop(self._heap)
                self._deliver(lane_i, timing)
                if self._stop.is_set():
                    return
            if planned:
                continue
            next_plan = safe - self.plan_lead_s
            wake_at = min(self._heap[0][0], next_plan) if self._heap else next_plan
            timeout = wake_at - self.now_s()
            if timeout > 0.0:
                self._wake.wait(timeout)
            self._wake.clear()
