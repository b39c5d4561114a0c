"""A calibration session on the daemon: the wizard's live side.

While the rig streams, the session picks a sync set a few times a second (the same instant on every camera),
asks each camera's worker to find the target in its frame of that set (rig/daemon/detector.py), and offers the
detections to the coverage model (calibration/coverage.py), which keeps the views worth keeping, tracks what each
camera and camera pair still lacks, and words the instructions. When coverage is enough the operator solves
(calibration engine, on a thread); a good solve can be accepted (it becomes the rig's current calibration, see
rig/daemon/calibstore.py) or the operator keeps collecting. ``check`` sessions measure the current calibration
against the board instead.

States: collecting -> solving -> solved | failed -> (accepted | collecting again); cancelled at any time.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from calibration.calibfile import CalibrationFile, from_result
from calibration.coverage import CoverageCriteria, CoverageModel
from calibration.drift import check_calibration
from calibration.errors import CalibrationError
from calibration.models import Intrinsics
from calibration.observations import Observation
from rig.daemon.calibstore import CalibrationStore, summary
from rig.daemon.events import EventBus
from rig.errors import RigError

log = logging.getLogger(__name__)

Mode = Literal["full", "intrinsics", "extrinsics", "check"]
DETECT_TIMEOUT_S = 2.0
STALE_S = 3.0  # a camera without frames this long gets an instruction of its own
CHECK_VIEWS = 8  # views seen by >= 2 cameras before a check gives its verdict (every camera in two of them)
CHECK_MAX_VIEWS = 40  # ... or this many, naming the cameras never checked


@dataclass
class _Pending:
    t_rig_s: float
    asked: set[str]
    replies: dict[str, dict[str, Any]] = field(default_factory=dict)
    sent_mono: float = field(default_factory=time.monotonic)


def truth_for(rig: Any, base_dir: Any) -> dict[str, Any] | None:
    """The simulated rig's true camera poses and intrinsics (None for real cameras)."""
    from rig.config import SimCameraConfig

    if not all(isinstance(c, SimCameraConfig) for c in rig.cameras):
        return None
    from rig.sim.build import build_world

    world = build_world(rig.model_copy(update={"sim": rig.sim.model_copy(update={"subjects": []})}), base_dir)
    out: dict[str, Any] = {"T_world_cam": {}, "intrinsics": {}}
    for head in world.cameras:
        c = head.colour_camera
        out["T_world_cam"][head.camera_id] = np.asarray(head.T_world_cam, dtype=np.float64)
        out["intrinsics"][head.camera_id] = Intrinsics.from_K(
            "pinhole-radtan", c.width, c.height, c.K, c.dist
        )
    return out


class CalibrationSession:
    """One wizard session (created by the daemon while streaming; thread-safe)."""

    def __init__(
        self,
        *,
        session_id: str,
        mode: Mode,
        camera_ids: list[str],
        target: Any,
        rate_hz: float,
        send: Any,  # (camera_id, msg) -> bool, the supervisor's non-blocking send
        events: EventBus,
        store: CalibrationStore,
        image_sizes: dict[str, tuple[int, int]],
        truth: Any = None,  # () -> truth dict | None, called on the solve thread
    ) -> None:
        self.session_id = session_id
        self.mode = mode
        self.camera_ids = camera_ids
        self.target = target
        self.rate_hz = rate_hz
        self._send = send
        self.events = events
        self.store = store
        self._truth_fn = truth
        self.state = "collecting"
        self.message = ""
        self.started_wall = time.time()
        self._lock = threading.RLock()
        self._pending: dict[int, _Pending] = {}
        self._next_view = 0
        self._last_ask = 0.0
        self._last_frame: dict[str, float] = {}  # monotonic time of each camera's newest frame in a sync set
        self._started_mono = time.monotonic()
        self.previews: dict[str, bytes] = {}
        self.last_seen: dict[str, dict[str, Any]] = {}
        self.errors: dict[str, str] = {}
        self.result: dict[str, Any] | None = None
        self.calibration: CalibrationFile | None = None
        self.installed: str | None = None
        current = store.current()
        self.base_calibration = current[2] if current is not None else None
        self.base_id = current[0] if current is not None else None
        if mode in ("extrinsics", "check") and self.base_calibration is None:
            raise RigError(
                f"a {mode} session needs a current calibration and the rig has none: run a full session first "
                "(`rig calibrate wizard`)"
            )
        intr = self._known_intrinsics()
        crit_mode = "full" if mode == "check" else mode
        self.coverage = CoverageModel(
            camera_ids, image_sizes, target, CoverageCriteria.for_mode(crit_mode), intrinsics=intr or None
        )
        self.check_views: list[dict[str, Observation]] = []
        self.check_result: dict[str, Any] | None = None

    def _known_intrinsics(self) -> dict[str, Intrinsics]:
        out = dict(self.store.intrinsics())
        if self.base_calibration is not None:
            for cid, entry in self.base_calibration.cameras.items():
                out.setdefault(cid, entry.intrinsics())
        return {c: v for c, v in out.items() if c in self.camera_ids}

    # -- feeding ----------------------------------------------------------------------------------------
    def on_sets(self, sets: list[Any]) -> None:
        """Sync sets from the pipeline: ask for a detection of the newest usable one, at the session's rate."""
        now = time.monotonic()
        with self._lock:
            for st in sets:
                for c in st.frames:
                    self._last_frame[c] = now
            self._expire(now)
            if self.state != "collecting" or now - self._last_ask < 1.0 / self.rate_hz or self._pending:
                return
            for st in reversed(sets):
                cams = [c for c in self.camera_ids if c in st.frames]
                if not cams:
                    continue
                view = self._next_view
                self._next_view += 1
                asked = {
                    c
                    for c in cams
                    if self._send(c, ("detect", view, st.frames[c].session, st.frames[c].sequence))
                }
                if asked:
                    self._pending[view] = _Pending(float(st.t_ref_s), asked)
                    self._last_ask = now
                return

    def on_detection(self, camera_id: str, view: int, result: dict[str, Any]) -> None:
        with self._lock:
            if result.get("error"):
                self.errors[camera_id] = str(result["error"])
            else:
                self.errors.pop(camera_id, None)
            if result.get("preview"):
                self.previews[camera_id] = bytes(result["preview"])
            p = self._pending.get(view)
            if p is None:
                return
            p.replies[camera_id] = result
            if set(p.replies) >= p.asked:
                self._finish_view(view)

    def _expire(self, now: float) -> None:
        for view, p in list(self._pending.items()):
            if now - p.sent_mono > DETECT_TIMEOUT_S:
                for c in p.asked - set(p.replies):
                    self.errors[c] = "no detection reply in time (camera busy or restarting)"
                self._finish_view(view)

    def _finish_view(self, view: int) -> None:
        p = self._pending.pop(view)
        dets: dict[str, Observation] = {}
        for cid, r in p.replies.items():
            ids = np.asarray(r.get("corner_ids", []), dtype=np.int32)
            self.last_seen[cid] = {"corners": int(ids.size), "t_rig_s": p.t_rig_s}
            if r.get("found") and ids.size:
                pix = np.asarray(r["pixels"], dtype=np.float64).reshape(-1, 2)
                dets[cid] = Observation(cid, view, ids, pix)
        if self.mode == "check":
            if sum(1 for o in dets.values() if len(o) >= 4) >= 2:
                self.check_views.append(dets)
                seen = {c: sum(1 for v in self.check_views if c in v) for c in self.camera_ids}
                every_camera = all(n >= 2 for n in seen.values())  # else keep looking, up to CHECK_MAX_VIEWS
                n = len(self.check_views)
                if self.check_result is None and n >= CHECK_VIEWS and (every_camera or n >= CHECK_MAX_VIEWS):
                    self._run_check()
            return
        if self.state != "collecting":  # a late reply after Solve: the solve has its views already
            return
        decision = self.coverage.offer(view, dets, t_s=p.t_rig_s)
        if getattr(decision, "accepted", False):
            self.events.publish("calibration_view", session=self.session_id, view=view, cameras=sorted(dets))

    # -- solving ----------------------------------------------------------------------------------------
    def solve(self, *, wait: bool = False) -> None:
        with self._lock:
            if self.mode == "check":
                raise RigError("a check session does not solve: it measures the current calibration")
            if self.state == "solving":
                raise RigError("already solving: wait for the result")
            if self.state not in ("collecting", "solved", "failed"):
                raise RigError(f"the session is {self.state}: start a new one")
            self.state, self.message = "solving", ""
        t = threading.Thread(target=self._solve, name="calibration-solve", daemon=True)
        t.start()
        if wait:
            t.join()

    def _options(self) -> Any:
        from calibration.solve import SolveOptions

        if self.mode == "extrinsics":
            assert self.base_calibration is not None
            fixed = {
                c: e.intrinsics() for c, e in self.base_calibration.cameras.items() if c in self.camera_ids
            }
            return SolveOptions(fixed_intrinsics=fixed, optimise_intrinsics=False)
        return SolveOptions(factory=self.store.intrinsics())

    def _solve(self) -> None:
        from calibration.quality import ground_truth_errors
        from calibration.solve import solve

        t0 = time.monotonic()
        try:
            with self._lock:
                obs = self.coverage.observations()
            result = solve(obs, self.target, self._options())
            truth = self._truth_fn() if self._truth_fn is not None else None
            gt = ground_truth_errors(result, truth) if truth else None
            cal = from_result(
                result,
                provenance={"input": f"daemon calibration session {self.session_id} ({self.mode})"},
                ground_truth=gt,
            )
            out = summary(cal)
            out.update(
                views=len(obs.views),
                solve_s=round(time.monotonic() - t0, 2),
                ground_truth=gt,
                good=not cal.quality.get("warnings"),
            )
            with self._lock:
                self.calibration, self.result = cal, out
                self.state, self.message = "solved", "solved: accept it, or keep collecting"
            self.events.publish("calibration_solved", session=self.session_id, rms_px=out["rms_px"])
        except CalibrationError as e:
            with self._lock:
                self.state, self.message = "failed", f"the solve failed: {e}"
                self.result = {"error": str(e)}
            self.events.publish("calibration_failed", session=self.session_id, message=str(e))
        except Exception as e:  # a bug in the engine must not take the daemon down
            log.exception("calibration solve crashed")
            with self._lock:
                self.state, self.message = "failed", f"the solve crashed (a bug): {type(e).__name__}: {e}"
                self.result = {"error": self.message}

    def accept(self) -> str:
        """Installs the solved calibration (the rig's current one from now on); returns its id."""
        with self._lock:
            if self.state != "solved" or self.calibration is None:
                raise RigError(f"nothing to accept: the session is {self.state} (solve first)")
            cal = self.calibration
            if self.mode == "intrinsics":
                for cid in cal.cameras:
                    self.store.save_intrinsics(cid, cal)
                merged = self._merge_intrinsics(cal)
                if merged is None:
                    self.state, self.installed = "accepted", "intrinsics"
                    self.message = "intrinsics saved: a full session will start from them"
                    return "intrinsics"
                cal = merged
            cal_id = self.store.install(cal, how=f"wizard {self.mode} session {self.session_id}")
            self.state, self.installed = "accepted", cal_id
            self.message = f"installed as {cal_id}: the rig's current calibration"
        self.events.publish("calibration_installed", id=cal_id, session=self.session_id)
        return cal_id

    def _merge_intrinsics(self, cal: CalibrationFile) -> CalibrationFile | None:
        """The current calibration with this session's camera intrinsics replaced (None without one)."""
        base = self.base_calibration
        if base is None:
            return None
        cams = dict(base.cameras)
        for cid, entry in cal.cameras.items():
            if cid in cams:
                new = entry.model_copy(update={"T_world_cam": cams[cid].T_world_cam})
                cams[cid] = new
        warnings = [
            *base.quality.get("warnings", []),
            f"intrinsics of {', '.join(sorted(cal.cameras))} replaced by session {self.session_id}: "
            "refresh the extrinsics (`rig calibrate wizard --mode extrinsics`)",
        ]
        quality = dict(base.quality)
        quality["warnings"] = warnings
        return base.model_copy(update={"cameras": cams, "quality": quality, "created": cal.created})

    def resume(self) -> None:
        """Keep collecting after a solve (the operator wants more views)."""
        with self._lock:
            if self.state not in ("solved", "failed"):
                raise RigError(f"the session is {self.state}: nothing to resume")
            self.state, self.message = "collecting", "collecting more views"

    def cancel(self) -> None:
        with self._lock:
            if self.state != "accepted":
                self.state, self.message = "cancelled", "cancelled: nothing installed"

    # -- check ------------------------------------------------------------------------------------------
    def _run_check(self) -> None:
        base = self.base_calibration
        assert base is not None
        intr = {c: e.intrinsics() for c, e in base.cameras.items()}
        T = {c: e.T_world_cam_array() for c, e in base.cameras.items()}
        own = {
            c: float(v) for c, e in base.cameras.items() if (v := (e.quality or {}).get("rms_px")) is not None
        }
        res = check_calibration(intr, T, self.target, self.check_views, calibration_rms_px=own)
        self.check_result = dict(res.to_json())
        self.state = "checked"
        drifted = res.drifted
        self.message = res.verdict
        self.events.publish("calibration_checked", session=self.session_id, drifted=drifted)

    # -- reporting --------------------------------------------------------------------------------------
    def snapshot(self, camera_status: dict[str, str] | None = None) -> dict[str, Any]:
        with self._lock:
            cov: dict[str, Any] = dict(self.coverage.to_json())
            instructions = [str(x) for x in cov.get("instructions", [])]
            now = time.monotonic()
            for cid in reversed(self.camera_ids):
                st = (camera_status or {}).get(cid, "streaming")
                quiet = now - self._last_frame.get(cid, self._started_mono)
                if st != "streaming":
                    instructions.insert(
                        0, f"{cid} is {st}: wait for it to come back or check its cable and power"
                    )
                elif self.state == "collecting" and quiet > STALE_S:
                    instructions.insert(
                        0,
                        f"{cid} has sent no frames for {quiet:.0f} s: check its cable and power "
                        "(it reconnects by itself when it can)",
                    )
            return {
                "id": self.session_id,
                "mode": self.mode,
                "state": self.state,
                "message": self.message,
                "cameras": self.camera_ids,
                "target": self.target.model_dump(mode="json"),
                "rate_hz": self.rate_hz,
                "started_wall": self.started_wall,
                "coverage": cov,
                "instructions": instructions,
                "last_seen": dict(self.last_seen),
                "errors": dict(self.errors),
                "result": self.result,
                "check": self.check_result,
                "check_views": len(self.check_views),
                "installed": self.installed,
                "base_calibration": self.base_id,
            }
