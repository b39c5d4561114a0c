"""The daemon's calibration commands: sessions (start, solve, accept, cancel), the calibration store, routing.

Owned by :class:`rig.daemon.core.Daemon`; the HTTP API and the CLI reach it through the daemon. One session at a
time; a session needs the rig streaming and not recording (a take's frames are for the take).
"""

from __future__ import annotations

import logging
import re
import threading
import time
from typing import TYPE_CHECKING, Any

from rig.daemon.calibsession import CalibrationSession, Mode, truth_for
from rig.daemon.calibstore import CalibrationStore
from rig.daemon.state import RigState
from rig.errors import RigError

if TYPE_CHECKING:
    from rig.daemon.core import Daemon

log = logging.getLogger(__name__)

DEFAULT_TARGET = "aprilgrid-6x6"


TARGET_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")


def resolve_target(target: str | dict[str, Any] | None, rig: Any) -> Any:
    """A session's target: a name from configs/targets/, a definition sent with the request, or (None) the rig's
    first simulated board. A request never names a file: whatever it sends, the daemon opens only the targets it
    ships with (a client with a target file sends its content: ``rig calibrate wizard --target FILE`` does)."""
    from calibration.errors import CalibrationError
    from calibration.target_io import parse_target
    from rig.config import TARGETS_DIR
    from rig.configio import read_yaml

    if target is None:
        boards = getattr(rig.sim, "boards", [])
        if boards and all(c.kind == "sim" for c in rig.cameras):
            return boards[0].target
        target = DEFAULT_TARGET
    if isinstance(target, dict):
        try:
            return parse_target(target, source="the request's target")
        except (CalibrationError, ValueError, TypeError) as e:
            raise RigError(f"the request's target definition is not a target: {e}") from e
    known = sorted(p.stem for p in TARGETS_DIR.glob("*.yaml"))
    name = target.removesuffix(".yaml")
    if not TARGET_NAME_RE.fullmatch(name) or name not in known:
        raise RigError(
            f"unknown target {target[:80]!r}: use one of {', '.join(known)}, or send the target's definition "
            "(`rig calibrate wizard --target FILE` reads the file and sends it)"
        )
    return parse_target(read_yaml(TARGETS_DIR / f"{name}.yaml"), source=name)


class CalibrationControl:
    def __init__(self, daemon: Daemon) -> None:
        self.daemon = daemon
        self.store = CalibrationStore(daemon.state_dir / "calibrations")
        self.session: CalibrationSession | None = None
        self._counter = 0
        self._lock = threading.Lock()

    # -- commands ---------------------------------------------------------------------------------------
    def start(
        self, mode: Mode, cameras: list[str] | None, target: str | dict[str, Any] | None, rate_hz: float
    ) -> dict[str, Any]:
        d = self.daemon
        with self._lock:
            if d.machine.state is RigState.RECORDING:
                raise RigError("the rig is recording: `rig record stop` first, then calibrate")
            if d.machine.state is not RigState.STREAMING or d.supervisor is None:
                raise RigError("the rig is not streaming: `rig stream start` first, then start the wizard")
            if self.session is not None and self.session.state in ("collecting", "solving", "solved"):
                raise RigError(
                    f"calibration session {self.session.session_id} is {self.session.state}: "
                    "accept or cancel it first (`rig calibrate cancel`)"
                )
            ids = cameras or d.camera_ids()
            unknown = [c for c in ids if c not in d.camera_ids()]
            if unknown:
                raise KeyError(
                    f"unknown camera(s) {', '.join(unknown)}; the rig has {', '.join(d.camera_ids())}"
                )
            if mode == "intrinsics" and len(ids) != 1:
                raise RigError("an intrinsics session calibrates one camera: give exactly one with --camera")
            tgt = resolve_target(target, d.rig)
            sizes = {}
            for c in ids:
                spec = d.rig.camera(c)
                sizes[c] = (int(spec.colour.resolution.width), int(spec.colour.resolution.height))
            self._counter += 1
            sid = time.strftime("%Y%m%d-%H%M%S") + f"-{self._counter}"
            rig, base = d.rig, d.base_dir
            self.session = CalibrationSession(
                session_id=sid,
                mode=mode,
                camera_ids=ids,
                target=tgt,
                rate_hz=rate_hz,
                send=self._send,
                events=d.events,
                store=self.store,
                image_sizes=sizes,
                truth=lambda: truth_for(rig, base),
            )
            self._arm(ids)
            d.events.publish("calibration_session", session=sid, mode=mode, cameras=ids, state="collecting")
            return self.session.snapshot(self._camera_status())

    def _send(self, camera_id: str, msg: tuple[Any, ...]) -> bool:
        sup = self.daemon.supervisor
        return sup is not None and sup.send(camera_id, msg)

    def _arm(self, ids: list[str]) -> None:
        s = self.session
        if s is None:
            return
        target_json = s.target.model_dump(mode="json")
        for c in ids:
            self._send(c, ("detect_target", target_json))

    def _disarm(self) -> None:
        s = self.session
        if s is not None:
            for c in s.camera_ids:
                self._send(c, ("detect_target", None))

    def require(self) -> CalibrationSession:
        if self.session is None:
            raise RigError(
                "no calibration session: `rig calibrate wizard` (or the web page's wizard) starts one"
            )
        return self.session

    def solve(self) -> dict[str, Any]:
        s = self.require()
        s.solve()
        return s.snapshot(self._camera_status())

    def accept(self) -> dict[str, Any]:
        s = self.require()
        s.accept()
        self._disarm()
        return s.snapshot(self._camera_status())

    def resume(self) -> dict[str, Any]:
        """Keep collecting after a solve (the operator wants more views)."""
        s = self.require()
        s.resume()
        return s.snapshot(self._camera_status())

    def cancel(self) -> dict[str, Any]:
        s = self.require()
        s.cancel()
        self._disarm()
        return s.snapshot(self._camera_status())

    def snapshot(self) -> dict[str, Any] | None:
        s = self.session
        return None if s is None else s.snapshot(self._camera_status())

    def restore(self, cal_id: str) -> dict[str, Any]:
        self.store.restore(cal_id)
        self.daemon.events.publish("calibration_installed", id=cal_id, how="restored")
        return {"current": self.store.info(), "versions": self.store.listing()}

    def install_text(self, text: str, source: str) -> dict[str, Any]:
        import yaml

        from calibration.calibfile import CalibrationFileError, parse_calibration

        try:
            cal = parse_calibration(yaml.safe_load(text), source=source)
        except yaml.YAMLError as e:
            raise RigError(f"{source} is not YAML ({e}): send a file written by `rig calibrate solve`") from e
        except CalibrationFileError as e:
            raise RigError(str(e)) from e
        missing = [c for c in self.daemon.camera_ids() if c not in cal.cameras]
        if missing:
            raise RigError(
                f"{source} does not calibrate {', '.join(missing)}: solve with every camera of the rig"
            )
        cal_id = self.store.install(cal, how=f"installed from {source}")
        self.daemon.events.publish("calibration_installed", id=cal_id, how="file")
        return {"id": cal_id, "current": self.store.info()}

    def current_for_take(self) -> dict[str, Any] | None:
        """What a take's manifest records: the current calibration's id and content (takes stay self-contained)."""
        cur = self.store.current()
        if cur is None:
            return None
        cal_id, _path, cal = cur
        return {"id": cal_id, **cal.model_dump(mode="json")}

    # -- routing from the daemon --------------------------------------------------------------------------
    def on_sets(self, sets: list[Any]) -> None:
        s = self.session
        if s is not None and s.state in ("collecting",) and self.daemon.machine.state is RigState.STREAMING:
            s.on_sets(sets)

    def on_detection(self, camera_id: str, view: int, result: dict[str, Any]) -> None:
        s = self.session
        if s is not None:
            s.on_detection(camera_id, view, result)

    def on_ready(self, camera_id: str) -> None:
        s = self.session
        if s is not None and camera_id in s.camera_ids and s.state in ("collecting", "solving", "solved"):
            self._arm([camera_id])

    def _camera_status(self) -> dict[str, str]:
        sup = self.daemon.supervisor
        if sup is None:
            return {}
        return {c: str(v["status"]) for c, v in sup.snapshot().items()}
