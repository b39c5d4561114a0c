"""The live sync monitor: watches sync sets, keeps the rig's sync statistics, and raises alarms.

It consumes the sets of ``rig.sync.syncsets`` in emission order and tracks, per set, the spread (max - min of
the members' mid-exposure rig times) and the missing cameras; per camera, frames, lost frames (sequence gaps:
device drops plus frames the assembler could not place), slips (a change of ``key - sequence`` within a
pipeline session: a missed trigger with hardware sync, a one-frame slip against the timeline without), how far
its newest set lags the newest of any camera, and its frame rate.

Alarms (``SyncAlarm``, to the ``on_event`` callback and the log):

- ``spread``: a set's spread exceeds the threshold (default 1 ms with hardware sync, half a frame period
  without); raised once, then re-armed after ``rearm_sets`` sets below it.
- ``missing`` when a camera has missed ``missing_alarm_sets`` sets in a row; ``recovered`` when it is back.
- ``behind`` when a camera's newest delivered set lags the newest by more than ``behind_sets``.
- ``slip`` as above.
- ``trigger_box_lost`` (reported by the trigger-box driver via ``trigger_box_lost()``), then the configured
  policy: ``fallback_software`` switches to software sync (``on_fallback`` is called, and a
  ``fallback_software`` alarm says so) or ``stop`` requests a stop (``on_stop``, ``stop_requested`` alarm).

``snapshot()`` gives the current statistics for the daemon's status endpoint (``SyncStatus.to_dict()``).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from rig.sync.syncsets import SyncMode, SyncSet

logger = logging.getLogger(__name__)

AlarmKind = Literal[
    "spread",
    "missing",
    "recovered",
    "behind",
    "slip",
    "trigger_box_lost",
    "fallback_software",
    "stop_requested",
]
LossPolicy = Literal["fallback_software", "stop"]


class SyncMonitorConfig(BaseModel):
    """Thresholds and policy of the live sync monitor."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    fps: float = Field(default=30.0, gt=0.0, description="Nominal frame rate (the trigger rate), Hz.")
    spread_threshold_us: float | None = Field(
        default=None,
        gt=0.0,
        description="Alarm when a set's spread exceeds this, us; None: 1000 us with hardware sync, half a frame "
        "period without.",
    )
    missing_alarm_sets: int = Field(
        default=3, ge=1, description="Alarm when a camera has missed this many sets in a row."
    )
    behind_sets: int = Field(
        default=5, ge=1, description="Alarm when a camera's newest set lags the newest of any camera by more."
    )
    rearm_sets: int = Field(
        default=30, ge=1, description="A spread alarm fires again only after this many sets below threshold."
    )
    fps_window_s: float = Field(default=5.0, gt=0.0, description="Window of the per-camera frame rate, s.")
    history_sets: int = Field(
        default=1000, ge=10, description="Recent sets whose spreads the status percentiles cover."
    )
    recent_alarms: int = Field(default=50, ge=1, description="Alarms kept for the status endpoint.")
    on_loss: LossPolicy = Field(
        default="fallback_software",
        description="On trigger-box loss: fall back to software sync (with an alarm) or request a stop.",
    )


@dataclass(frozen=True, slots=True)
class SyncAlarm:
    """One alarm of the sync monitor."""

    kind: AlarmKind
    camera: str | None  # None: the whole rig
    message: str
    value: float  # what crossed the line (spread us, sets missed, lag in sets, slip in frames, ...)
    key: int | None = None  # the set at which it was raised


@dataclass(frozen=True, slots=True)
class CameraSyncStatus:
    camera_id: str
    frames: int
    missing_sets: int
    consecutive_missing: int
    lost_frames: int  # sequence gaps within sessions
    slips: int
    sessions: int
    lag_sets: int
    fps: float
    last_key: int | None


@dataclass(frozen=True, slots=True)
class SyncStatus:
    """What the daemon's status endpoint shows about sync."""

    mode: SyncMode
    trigger_box_ok: bool
    stop_requested: bool
    sets: int
    complete_sets: int
    skipped_keys: int  # keys between emitted sets that no camera delivered
    spread_threshold_us: float
    spread_us_p50: float
    spread_us_p95: float
    spread_us_max: float
    last_spread_us: float
    alarms: int
    recent_alarms: tuple[SyncAlarm, ...]
    cameras: Mapping[str, CameraSyncStatus] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready data (NaN becomes None)."""

        def clean(v: Any) -> Any:
            if isinstance(v, float) and not math.isfinite(v):
                return None
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            if isinstance(v, list | tuple):
                return [clean(x) for x in v]
            return v

        out: dict[str, Any] = clean(asdict(self))
        return out


class _Camera:
    __slots__ = (
        "alarmed_behind",
        "alarmed_missing",
        "consecutive_missing",
        "frames",
        "lag",
        "last",
        "last_key",
        "lost",
        "missing",
        "offset",
        "sessions",
        "slips",
        "times",
    )

    def __init__(self, maxlen: int) -> None:
        self.frames = self.missing = self.consecutive_missing = self.lost = self.slips = self.sessions = 0
        self.alarmed_missing = self.alarmed_behind = False
        self.last: tuple[int, int] | None = None  # (session, sequence)
        self.offset: int | None = None  # key - sequence in the current session
        self.last_key: int | None = None
        self.lag = 0
        self.times: deque[float] = deque(maxlen=maxlen)


class SyncMonitor:
    """Live sync statistics and alarms over a stream of sync sets (see the module doc)."""

    def __init__(
        self,
        camera_ids: Sequence[str],
        config: SyncMonitorConfig | None = None,
        on_event: Callable[[SyncAlarm], None] | None = None,
        *,
        mode: SyncMode = "hardware",
        on_fallback: Callable[[], None] | None = None,
        on_stop: Callable[[], None] | None = None,
    ) -> None:
        self.config = config if config is not None else SyncMonitorConfig()
        self.on_event = on_event
        self.on_fallback = on_fallback
        self.on_stop = on_stop
        self.mode: SyncMode = mode
        self.trigger_box_ok = mode == "hardware"
        self.stop_requested = False
        c = self.config
        maxlen = max(4, math.ceil(c.fps_window_s * c.fps * 2))
        self._cams = {cid: _Camera(maxlen) for cid in camera_ids}
        self._spreads: deque[float] = deque(maxlen=c.history_sets)
        self._sets = self._complete = self._skipped = self._alarms = 0
        self._last_key: int | None = None
        self._last_mode: SyncMode = mode
        self._spread_armed = True
        self._below = 0
        self._recent: deque[SyncAlarm] = deque(maxlen=c.recent_alarms)

    @property
    def spread_threshold_us(self) -> float:
        if self.config.spread_threshold_us is not None:
            return self.config.spread_threshold_us
        return 1000.0 if self.mode == "hardware" else 0.5e6 / self.config.fps

    # --- events -------------------------------------------------------------------------------------------

    def _raise(self, out: list[SyncAlarm], alarm: SyncAlarm) -> None:
        self._alarms += 1
        self._recent.append(alarm)
        out.append(alarm)
        logger.warning(
            "sync alarm [%s]%s: %s", alarm.kind, f" {alarm.camera}" if alarm.camera else "", alarm.message
        )
        if self.on_event is not None:
            self.on_event(alarm)

    def trigger_box_lost(self, reason: str = "") -> list[SyncAlarm]:
        """The trigger-box driver lost the box: alarm, then apply the configured policy (once)."""
        out: list[SyncAlarm] = []
        if not self.trigger_box_ok:
            return out
        self.trigger_box_ok = False
        why = f": {reason}" if reason else ""
        self._raise(out, SyncAlarm("trigger_box_lost", None, f"trigger box lost{why}", 1.0, self._last_key))
        if self.config.on_loss == "fallback_software":
            self.mode = "software"
            self._spread_armed, self._below = True, 0
            self._raise(
                out,
                SyncAlarm(
                    "fallback_software",
                    None,
                    "falling back to software sync: sets now by nearest timestamp, expect spreads up to half a "
                    f"frame period ({self.spread_threshold_us:.0f} us); reconnect the trigger box and restart "
                    "the take for hardware sync",
                    self.spread_threshold_us,
                    self._last_key,
                ),
            )
            if self.on_fallback is not None:
                self.on_fallback()
        else:
            self.stop_requested = True
            self._raise(
                out,
                SyncAlarm(
                    "stop_requested",
                    None,
                    "stopping the take (trigger_box.on_loss: stop): reconnect the trigger box and start again",
                    1.0,
                    self._last_key,
                ),
            )
            if self.on_stop is not None:
                self.on_stop()
        return out

    # --- sets ---------------------------------------------------------------------------------------------

    def observe_many(self, sets: Iterable[SyncSet]) -> list[SyncAlarm]:
        out: list[SyncAlarm] = []
        for s in sets:
            out.extend(self.observe(s))
        return out

    def observe(self, s: SyncSet) -> list[SyncAlarm]:
        """One emitted set; returns the alarms it raised."""
        out: list[SyncAlarm] = []
        c = self.config
        self._sets += 1
        self._complete += s.complete
        if self._last_key is not None and s.key > self._last_key + 1 and s.mode == self._last_mode:
            self._skipped += s.key - self._last_key - 1
        if s.mode != self._last_mode:  # keys of the other mode: key - sequence starts over
            for cam in self._cams.values():
                cam.offset = None
        self._last_key, self._last_mode = s.key, s.mode
        for cid in s.frames:
            if cid not in self._cams:
                self._cams[cid] = _Camera(max(4, math.ceil(c.fps_window_s * c.fps * 2)))
        # spread
        if len(s.frames) >= 2 and math.isfinite(s.spread_us):
            self._spreads.append(s.spread_us)
            thr = self.spread_threshold_us
            if s.spread_us > thr:
                self._below = 0
                if self._spread_armed:
                    self._spread_armed = False
                    early = min(s.frames.values(), key=lambda f: f.t_mid_rig_s).camera_id
                    late = max(s.frames.values(), key=lambda f: f.t_mid_rig_s).camera_id
                    self._raise(
                        out,
                        SyncAlarm(
                            "spread",
                            None,
                            f"set {s.key}: cameras {s.spread_us:.0f} us apart (threshold {thr:.0f} us; earliest "
                            f"{early}, latest {late}): check exposure lock and the sync cabling",
                            s.spread_us,
                            s.key,
                        ),
                    )
            else:
                self._below += 1
                if self._below >= c.rearm_sets:
                    self._spread_armed = True
        newest = max(s.newest_keys.values()) if s.newest_keys else s.key
        for cid, cam in self._cams.items():
            f = s.frames.get(cid)
            if f is None:
                cam.missing += 1
                cam.consecutive_missing += 1
                if cam.consecutive_missing >= c.missing_alarm_sets and not cam.alarmed_missing:
                    cam.alarmed_missing = True
                    self._raise(
                        out,
                        SyncAlarm(
                            "missing",
                            cid,
                            f"{cid} missing from the last {cam.consecutive_missing} sets: check its cable and "
                            "power (the monitor keeps counting)",
                            float(cam.consecutive_missing),
                            s.key,
                        ),
                    )
            else:
                if cam.alarmed_missing:
                    self._raise(
                        out,
                        SyncAlarm(
                            "recovered",
                            cid,
                            f"{cid} is back after missing {cam.consecutive_missing} sets",
                            float(cam.consecutive_missing),
                            s.key,
                        ),
                    )
                cam.alarmed_missing = False
                cam.consecutive_missing = 0
                cam.frames += 1
                cam.last_key = s.key
                cam.times.append(f.t_mid_rig_s)
                self._track_sequence(out, cid, cam, s, f.session, f.sequence)
            # behind
            k = s.newest_keys.get(cid)
            lag = newest - k if k is not None else 0
            cam.lag = lag
            if lag > c.behind_sets and not cam.alarmed_behind:
                cam.alarmed_behind = True
                self._raise(
                    out,
                    SyncAlarm(
                        "behind",
                        cid,
                        f"{cid} is {lag} sets behind the other cameras: its link or host queue is not keeping up",
                        float(lag),
                        s.key,
                    ),
                )
            elif lag <= c.behind_sets:
                cam.alarmed_behind = False
        return out

    def _track_sequence(
        self, out: list[SyncAlarm], cid: str, cam: _Camera, s: SyncSet, session: int, sequence: int
    ) -> None:
        offset = s.key - sequence
        if cam.last is None or cam.last[0] != session:
            cam.sessions += 1
            cam.offset = offset
        else:
            gap = sequence - cam.last[1] - 1
            if gap > 0:
                cam.lost += gap
            if cam.offset is not None and offset != cam.offset and gap >= 0:
                cam.slips += 1
                delta = offset - cam.offset
                what = (
                    f"missed {delta} trigger pulse(s)"
                    if (s.mode == "hardware" and delta > 0)
                    else f"slipped {delta:+d} frame(s) against the timeline"
                )
                self._raise(
                    out,
                    SyncAlarm(
                        "slip",
                        cid,
                        f"{cid} {what} at set {s.key}"
                        + (
                            ": free-running cameras drift; use the trigger box"
                            if s.mode == "software"
                            else ""
                        ),
                        float(delta),
                        s.key,
                    ),
                )
            cam.offset = offset
        cam.last = (session, sequence)

    # --- status -------------------------------------------------------------------------------------------

    def snapshot(self) -> SyncStatus:
        sp = np.asarray(self._spreads, dtype=np.float64)
        has = sp.size > 0
        cams: dict[str, CameraSyncStatus] = {}
        for cid, cam in self._cams.items():
            t = cam.times
            fps = math.nan
            if len(t) >= 2:
                t_last = t[-1]
                recent = [x for x in t if x >= t_last - self.config.fps_window_s]
                if len(recent) >= 2 and recent[-1] > recent[0]:
                    fps = (len(recent) - 1) / (recent[-1] - recent[0])
            cams[cid] = CameraSyncStatus(
                camera_id=cid,
                frames=cam.frames,
                missing_sets=cam.missing,
                consecutive_missing=cam.consecutive_missing,
                lost_frames=cam.lost,
                slips=cam.slips,
                sessions=cam.sessions,
                lag_sets=cam.lag,
                fps=fps,
                last_key=cam.last_key,
            )
        return SyncStatus(
            mode=self.mode,
            trigger_box_ok=self.trigger_box_ok,
            stop_requested=self.stop_requested,
            sets=self._sets,
            complete_sets=self._complete,
            skipped_keys=self._skipped,
            spread_threshold_us=self.spread_threshold_us,
            spread_us_p50=float(np.percentile(sp, 50)) if has else math.nan,
            spread_us_p95=float(np.percentile(sp, 95)) if has else math.nan,
            spread_us_max=float(np.max(sp)) if has else math.nan,
            last_spread_us=float(sp[-1]) if has else math.nan,
            alarms=self._alarms,
            recent_alarms=tuple(self._recent),
            cameras=cams,
        )
