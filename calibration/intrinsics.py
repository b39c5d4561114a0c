"""Per-camera intrinsics as the bundle adjustment's start: OpenCV's calibrateCamera or fisheye.calibrate.

With a factory calibration (the device's own, e.g. an OAK's EEPROM) the solve starts from it
(``CALIB_USE_INTRINSIC_GUESS``), and a camera with too few views keeps it instead of failing.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from calibration.errors import CalibrationError
from calibration.models import CameraModelName, Intrinsics
from calibration.observations import Observation
from calibration.targets import AprilGridTarget, CharucoTarget

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class IntrinsicsResult:
    camera_id: str
    intrinsics: Intrinsics
    rms_px: float  # OpenCV's RMS over the views used (sqrt of mean squared point error)
    views_used: int
    source: str  # "calibrated", "factory", "calibrated-from-factory"


def select_views(obs: list[Observation], max_views: int) -> list[Observation]:
    """At most ``max_views`` views spread over the session, preferring those with many corners."""
    if len(obs) <= max_views:
        return list(obs)
    order = np.argsort([o.view for o in obs])
    chunks = np.array_split(order, max_views)
    return [obs[int(max(c, key=lambda i: len(obs[int(i)])))] for c in chunks if len(c)]


def calibrate_camera(
    camera_id: str,
    obs: list[Observation],
    target: AprilGridTarget | CharucoTarget,
    size: tuple[int, int],
    model: CameraModelName = "pinhole-radtan",
    *,
    factory: Intrinsics | None = None,
    max_views: int = 40,
    min_views: int = 4,
    fix_k3: bool = False,
) -> IntrinsicsResult:
    """Intrinsics of one camera from its own views of the target."""
    use = [o for o in select_views([o for o in obs if len(o) >= 6], max_views)]
    if len(use) < min_views:
        if factory is not None:
            log.info("%s: %d usable views, keeping the factory intrinsics", camera_id, len(use))
            return IntrinsicsResult(camera_id, factory.with_model(model), float("nan"), len(use), "factory")
        raise CalibrationError(
            f"{camera_id}: only {len(use)} views with >= 6 target corners (need {min_views}) to find its "
            "intrinsics: show it the board at more distances and tilts, or give its factory calibration"
        )
    obj = [target.board_points(o.corner_ids).astype(np.float32) for o in use]
    img = [o.pixels.astype(np.float32) for o in use]
    w, h = size
    try:
        if model == "fisheye":
            return _fisheye(camera_id, obj, img, size, factory, len(use))
        flags = cv2.CALIB_RATIONAL_MODEL if model == "pinhole-radtan8" else 0
        if fix_k3 and model == "pinhole-radtan":
            flags |= cv2.CALIB_FIX_K3
        K0 = None if factory is None else factory.K
        d0 = None if factory is None else factory.with_model(model).dist_array.copy()
        if d0 is not None and fix_k3 and model == "pinhole-radtan":
            d0[4] = 0.0
        if factory is not None:
            flags |= cv2.CALIB_USE_INTRINSIC_GUESS
        rms, K, dist, _r, _t = cv2.calibrateCamera(
            obj, img, (w, h), K0, d0, flags=flags,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10),
        )  # fmt: skip
    except cv2.error as e:
        raise CalibrationError(
            f"{camera_id}: OpenCV could not calibrate its intrinsics ({str(e).strip().splitlines()[-1]}): "
            "check that the target file matches the printed board"
        ) from e
    intr = Intrinsics.from_K(model, w, h, K, np.ravel(dist))
    source = "calibrated-from-factory" if factory is not None else "calibrated"
    return IntrinsicsResult(camera_id, intr, float(rms), len(use), source)


def _fisheye(
    camera_id: str,
    obj: list[np.ndarray],
    img: list[np.ndarray],
    size: tuple[int, int],
    factory: Intrinsics | None,
    n: int,
) -> IntrinsicsResult:
    w, h = size
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    if factory is not None:
        K0, d0 = factory.K.copy(), factory.with_model("fisheye").dist_array.reshape(4, 1).copy()
        flags |= cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
    else:
        f = 0.5 * w / np.tan(np.deg2rad(60.0))
        K0 = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
        d0 = np.zeros((4, 1))
        flags |= cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
    rms, K, dist, _r, _t = cv2.fisheye.calibrate(
        [o.reshape(-1, 1, 3).astype(np.float64) for o in obj],
        [i.reshape(-1, 1, 2).astype(np.float64) for i in img],
        (w, h), K0, d0, flags=flags,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10),
    )  # fmt: skip
    intr = Intrinsics.from_K("fisheye", w, h, K, np.ravel(dist))
    return IntrinsicsResult(camera_id, intr, float(rms), n, "calibrated")
