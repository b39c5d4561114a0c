"""Calibration-target detection inside a camera worker, for the daemon's calibration sessions.

The daemon picks the sync sets to look at (the same instant on every camera) and asks each worker for its frame
of that set by ``(session, sequence)``; the worker keeps the last few seconds of its JPEG frames, decodes the
requested one, finds the target and replies with the corners and a small preview with the corners drawn on it.
Full frames never cross the process boundary; detection runs on the worker's own thread so the camera and the
heartbeat never wait for it.

Protocol (see rig/daemon/worker.py): supervisor -> worker ``("detect_target", target_json | None)`` (None ends
detection) and ``("detect", view, session, sequence)``; worker -> supervisor ``("detection", view, result)``
with ``result`` a dict: ``found``, ``corner_ids``, ``pixels``, ``image_size``, ``preview`` (JPEG bytes) or
``error``.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from rig.packets import FramePacket

log = logging.getLogger(__name__)

KEEP_FRAMES = 120  # 4 s at 30 fps: the daemon asks within a second of a set completing
PREVIEW_WIDTH = 480


def _load_target(target_json: dict[str, Any]) -> Any:
    from calibration.target_io import parse_target

    return parse_target(target_json, source="calibration session")


def annotate(
    bgr: np.ndarray, corner_ids: np.ndarray, pixels: np.ndarray, width: int = PREVIEW_WIDTH
) -> bytes:
    """A small JPEG of the frame with the detected corners drawn (green dots; the first corner in red)."""
    h, w = bgr.shape[:2]
    scale = width / float(w)
    small = cv2.resize(bgr, (width, round(h * scale)), interpolation=cv2.INTER_AREA)
    if len(corner_ids):
        pts = np.round(pixels * scale).astype(np.int32)
        for x, y in pts:
            cv2.circle(small, (int(x), int(y)), 3, (60, 220, 60), -1, cv2.LINE_AA)
        cv2.circle(small, (int(pts[0, 0]), int(pts[0, 1])), 5, (40, 40, 230), -1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 80])
    return bytes(buf.tobytes()) if ok else b""


class WorkerDetector:
    """Keeps recent frames and answers the daemon's detection requests on its own thread."""

    def __init__(self, send: Callable[[tuple[Any, ...]], None]) -> None:
        self._send = send
        self._frames: OrderedDict[tuple[int, int], bytes] = OrderedDict()
        self._lock = threading.Lock()
        self._target: Any = None
        self._requests: queue.Queue[tuple[int, int, int] | None] = queue.Queue(maxsize=16)
        self._thread: threading.Thread | None = None

    @property
    def active(self) -> bool:
        return self._target is not None

    def offer(self, packet: FramePacket) -> None:
        """Called for every frame (camera thread): remembers its JPEG while a session is on."""
        if self._target is None or packet.colour_jpeg is None:
            return
        with self._lock:
            self._frames[(packet.session, packet.sequence)] = packet.colour_jpeg
            while len(self._frames) > KEEP_FRAMES:
                self._frames.popitem(last=False)

    def set_target(self, target_json: dict[str, Any] | None) -> None:
        if target_json is None:
            self._target = None
            with self._lock:
                self._frames.clear()
            return
        try:
            self._target = _load_target(target_json)
        except Exception as e:  # a bad target is the daemon's bug; say so instead of dying
            log.exception("bad calibration target")
            self._send(("detection", -1, {"found": False, "error": f"bad target: {e}"}))
            return
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="detector", daemon=True)
            self._thread.start()

    def request(self, view: int, session: int, sequence: int) -> None:
        try:
            self._requests.put_nowait((view, session, sequence))
        except queue.Full:  # the daemon asks faster than detection runs: it hears nothing for this view
            log.warning("detection requests pile up; view %d skipped", view)

    def close(self) -> None:
        self._target = None
        self._requests.put(None)

    def _run(self) -> None:
        while True:
            item = self._requests.get()
            if item is None:
                return
            view, session, sequence = item
            try:
                self._send(("detection", view, self._detect(session, sequence)))
            except (BrokenPipeError, OSError):
                return
            except Exception as e:
                log.exception("detection failed")
                self._send(("detection", view, {"found": False, "error": f"{type(e).__name__}: {e}"}))

    def _detect(self, session: int, sequence: int) -> dict[str, Any]:
        from calibration.detect import detect_target

        target = self._target
        with self._lock:
            jpeg = self._frames.get((session, sequence))
        if target is None:
            return {"found": False, "error": "no calibration session"}
        if jpeg is None:
            return {"found": False, "error": f"frame {session}:{sequence} is no longer kept"}
        bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            return {"found": False, "error": "frame does not decode"}
        det = detect_target(target, bgr)
        h, w = bgr.shape[:2]
        return {
            "found": not det.empty,
            "corner_ids": det.corner_ids.tolist(),
            "pixels": det.image_points_px.tolist(),
            "markers": len(det.marker_ids),
            "image_size": [int(w), int(h)],
            "preview": annotate(bgr, det.corner_ids, det.image_points_px),
        }
