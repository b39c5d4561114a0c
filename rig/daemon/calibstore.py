"""The rig's calibrations, versioned, in the daemon's state directory.

``calibrations/cal-0001.yaml``, ``cal-0002.yaml`` ... are never changed once written (each is a complete
calibration file, see calibration/calibfile.py); ``calibrations/current.json`` names the current one and keeps
the history of installs and restores. Installing or restoring only rewrites ``current.json`` (atomically), so
every earlier calibration stays available. Intrinsics measured on their own (an intrinsics-only wizard session)
are kept per camera in ``calibrations/intrinsics/<camera>.yaml``: later full sessions start from them.
"""

from __future__ import annotations

import json
import re
import threading
import time
from pathlib import Path
from typing import Any

from calibration.calibfile import CalibrationFile, load_calibration, save_calibration
from calibration.models import Intrinsics
from rig.daemon.statedir import write_atomic
from rig.errors import RigError

_NAME = re.compile(r"^cal-(\d{4,})\.yaml$")


def summary(cal: CalibrationFile) -> dict[str, Any]:
    """Key figures of a calibration: overall and per-camera RMS, board distance error, warnings."""
    q = cal.quality or {}
    overall = q.get("overall", {})
    return {
        "created": cal.created,
        "cameras": sorted(cal.cameras),
        "rms_px": overall.get("rms_px"),
        "per_camera_rms_px": {c: (e.quality or {}).get("rms_px") for c, e in sorted(cal.cameras.items())},
        "board_distance_median_mm": (q.get("board_distance_mm") or {}).get("median_abs_mm"),
        "warnings": list(q.get("warnings", [])),
        "world_frame": cal.world_frame,
    }


class CalibrationStore:
    """Versioned calibrations of one rig (thread-safe)."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / "intrinsics").mkdir(exist_ok=True)
        self._lock = threading.Lock()

    # -- reading ----------------------------------------------------------------------------------------
    def _state(self) -> dict[str, Any]:
        path = self.root / "current.json"
        if not path.exists():
            return {"current": None, "history": []}
        try:
            data: dict[str, Any] = json.loads(path.read_text())
            return data
        except (OSError, json.JSONDecodeError) as e:
            raise RigError(
                f"{path} is unreadable ({e}): the calibrations are intact next to it; "
                "`rig calibrate restore ID` writes it again"
            ) from e

    def versions(self) -> list[str]:
        return sorted(p.name[:-5] for p in self.root.glob("cal-*.yaml") if _NAME.match(p.name))

    def path(self, cal_id: str) -> Path:
        if not re.fullmatch(r"cal-\d{4,}", cal_id):
            raise KeyError(
                f"'{cal_id}' is not a calibration id (they look like cal-0001): `rig calibrate list`"
            )
        p = self.root / f"{cal_id}.yaml"
        if not p.exists():
            raise KeyError(f"no calibration {cal_id}: `rig calibrate list` shows the rig's calibrations")
        return p

    def load(self, cal_id: str) -> CalibrationFile:
        return load_calibration(self.path(cal_id))

    def current_id(self) -> str | None:
        cur = self._state().get("current")
        return str(cur["id"]) if cur else None

    def current(self) -> tuple[str, Path, CalibrationFile] | None:
        cal_id = self.current_id()
        if cal_id is None:
            return None
        path = self.path(cal_id)
        return cal_id, path, load_calibration(path)

    def info(self) -> dict[str, Any] | None:
        """What the rig page and status show: id, path, age, RMS (None when the rig is not calibrated)."""
        state = self._state()
        cur = state.get("current")
        if not cur:
            return None
        cal = self.load(cur["id"])
        out = {"id": cur["id"], "path": str(self.path(cur["id"])), "installed": cur.get("installed_wall")}
        out.update(summary(cal))
        out["age_s"] = round(time.time() - float(cur.get("installed_wall", time.time())), 1)
        return out

    def listing(self) -> list[dict[str, Any]]:
        current = self.current_id()
        out = []
        for cal_id in self.versions():
            entry = {"id": cal_id, "current": cal_id == current}
            try:
                entry.update(summary(self.load(cal_id)))
            except Exception as e:  # one damaged file must not hide the others
                entry["error"] = str(e)
            out.append(entry)
        return out

    def history(self) -> list[dict[str, Any]]:
        return list(self._state().get("history", []))

    # -- writing ----------------------------------------------------------------------------------------
    def install(self, cal: CalibrationFile, *, how: str) -> str:
        """Saves ``cal`` as the next version and makes it current; returns its id."""
        with self._lock:
            numbers = [int(m.group(1)) for v in self.versions() if (m := _NAME.match(v + ".yaml"))]
            cal_id = f"cal-{max(numbers, default=0) + 1:04d}"
            save_calibration(cal, self.root / f"{cal_id}.yaml")
            self._set_current(cal_id, how)
            return cal_id

    def restore(self, cal_id: str) -> str:
        with self._lock:
            self.load(cal_id)  # must exist and parse before it becomes current
            self._set_current(cal_id, "restored")
            return cal_id

    def _set_current(self, cal_id: str, how: str) -> None:
        state = self._state()
        now = time.time()
        state["current"] = {"id": cal_id, "installed_wall": now, "how": how}
        state.setdefault("history", []).append({"id": cal_id, "wall": now, "how": how})
        write_atomic(self.root / "current.json", json.dumps(state, indent=2))

    # -- per-camera intrinsics --------------------------------------------------------------------------
    def save_intrinsics(self, camera_id: str, cal: CalibrationFile) -> Path:
        return save_calibration(cal, self.root / "intrinsics" / f"{camera_id}.yaml")

    def intrinsics(self) -> dict[str, Intrinsics]:
        """Intrinsics measured by intrinsics-only sessions, per camera (start values for full sessions)."""
        out: dict[str, Intrinsics] = {}
        for p in sorted((self.root / "intrinsics").glob("*.yaml")):
            cal = load_calibration(p)
            if p.stem in cal.cameras:
                out[p.stem] = cal.cameras[p.stem].intrinsics()
        return out
