"""An OAK's factory calibration (the EEPROM JSON of ``CalibrationHandler.eepromToJson()``) in the project's model.

Pure: reads the JSON data only, so it runs (and is tested) without a device. The format is depthai's own:
``cameraData`` is a list of ``[socket, camera]`` pairs, each camera with ``width``/``height`` (the calibration
resolution), ``intrinsicMatrix``, ``distortionCoeff`` (OpenCV's 14: k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4 tx ty),
``cameraType`` (0 = perspective) and ``extrinsics`` to another socket (translation in ``lengthUnit``,
centimetres by default); ``stereoRectificationData`` names the left and right sockets.

Intrinsics at another size follow ``CalibrationHandler.getCameraIntrinsics(socket, w, h)`` (keepAspectRatio):
scale by the larger of w/W and h/H, then crop the centre. Like depthai, the scaling is linear in pixel
coordinates (no half-pixel shift), so the result agrees with what the device itself uses to align depth; it can
differ from :meth:`PinholeRadtan.scaled` (pixel-centre convention) by ``(s - 1) / 2`` pixels in cx and cy.

Distortion: radtan keeps k1 k2 p1 p2 k3. The rest (k4..k6 of the rational model, the thin-prism s1..s4 and the
sensor tilt tx ty) are dropped when they move no pixel of the calibrated image by more than
``DROP_TOLERANCE_PX``; otherwise k1 k2 p1 p2 k3 are refitted (linear least squares over the image) to the full
model, and the calibration is refused when even the best radtan is more than ``tolerance_px`` off anywhere in
the image, since dropping them silently would corrupt every reprojection.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from calibration.camera import PinholeRadtan
from calibration.errors import CameraModelError
from rig.backends.base import FactoryCalibration
from rig.errors import DeviceError

log = logging.getLogger(__name__)

SOCKETS = {"CAM_A": 0, "CAM_B": 1, "CAM_C": 2, "CAM_D": 3, "CAM_E": 4, "CAM_F": 5, "CAM_G": 6, "CAM_H": 7}
#: metres per dai.LengthUnit value (METER, CENTIMETER, MILLIMETER, INCH, FOOT); EEPROMs before v7 carry no unit: cm
LENGTH_UNIT_M = {0: 1.0, 1: 0.01, 2: 0.001, 3: 0.0254, 4: 0.3048}
PERSPECTIVE = 0  # dai.CameraModel.Perspective
DROP_TOLERANCE_PX = 0.05
DEFAULT_TOLERANCE_PX = 0.5
F64 = npt.NDArray[np.float64]
Dist5 = tuple[float, float, float, float, float]


class FactoryCalibrationError(DeviceError):
    """The device's factory calibration is missing, malformed, or not representable in the project's model."""


@dataclass(frozen=True, slots=True)
class DistortionFit:
    """How the 14 depthai coefficients became the five of radtan."""

    dist: Dist5
    method: str  # "exact" (nothing beyond k3), "dropped" (negligible extras), "refitted"
    max_error_px: (
        float  # worst pixel displacement of radtan against the full model, over the calibrated image
    )


@dataclass(frozen=True, slots=True)
class EepromCamera:
    """One camera of the EEPROM JSON, at its calibration resolution."""

    socket: int
    width: int
    height: int
    K: tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
    dist14: tuple[float, ...]
    camera_type: int
    extrinsics: Mapping[str, Any]


def load_eeprom_json(data: Mapping[str, Any] | str | bytes) -> Mapping[str, Any]:
    """The EEPROM JSON as a mapping (accepts ``eepromToJson()``'s dict, or its text)."""
    if isinstance(data, str | bytes):
        try:
            loaded = json.loads(data)
        except json.JSONDecodeError as e:
            raise FactoryCalibrationError(f"calibration JSON does not parse: {e}") from e
        if not isinstance(loaded, Mapping):
            raise FactoryCalibrationError("calibration JSON is not an object: expected eepromToJson() output")
        return loaded
    return data


def eeprom_cameras(eeprom: Mapping[str, Any]) -> dict[int, EepromCamera]:
    """Every camera the EEPROM describes, by socket number."""
    out: dict[int, EepromCamera] = {}
    try:
        for socket, cam in eeprom["cameraData"]:
            K = cam["intrinsicMatrix"]
            k = tuple(tuple(float(v) for v in row) for row in K)
            if len(k) != 3 or any(len(row) != 3 for row in k):
                raise FactoryCalibrationError(f"socket {socket}: intrinsicMatrix is not 3x3")
            out[int(socket)] = EepromCamera(
                socket=int(socket),
                width=int(cam["width"]),
                height=int(cam["height"]),
                K=(k[0], k[1], k[2]),  # type: ignore[arg-type]
                dist14=tuple(float(v) for v in cam.get("distortionCoeff", [])),
                camera_type=int(cam.get("cameraType", PERSPECTIVE)),
                extrinsics=cam.get("extrinsics", {}),
            )
    except (KeyError, TypeError, ValueError) as e:
        raise FactoryCalibrationError(
            f"calibration JSON lacks or garbles {e}: expected CalibrationHandler.eepromToJson() output"
        ) from e
    return out


def scale_intrinsics(
    K: Sequence[Sequence[float]], calib_size: tuple[int, int], size: tuple[int, int]
) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) at ``size``, as ``getCameraIntrinsics(socket, w, h)`` computes them (scale, centre crop)."""
    W, H = calib_size
    w, h = size
    s = max(w / W, h / H)
    return (
        float(K[0][0]) * s,
        float(K[1][1]) * s,
        float(K[0][2]) * s - (W * s - w) / 2.0,
        float(K[1][2]) * s - (H * s - h) / 2.0,
    )


def _radtan_design(xy: F64) -> tuple[F64, F64]:
    """Distorted minus undistorted normalized coordinates = A @ (k1, k2, k3, p1, p2); returns (A, xy) stacked."""
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    ax = np.stack([x * r2, x * r2**2, x * r2**3, 2 * x * y, r2 + 2 * x * x], axis=1)
    ay = np.stack([y * r2, y * r2**2, y * r2**3, r2 + 2 * y * y, 2 * x * y], axis=1)
    return np.concatenate([ax, ay]), np.concatenate([x, y])


def fit_radtan(
    K: Sequence[Sequence[float]], dist14: Sequence[float], size: tuple[int, int], tolerance_px: float
) -> DistortionFit:
    """The five radtan coefficients for depthai's (up to) 14, and how well they reproduce the full model."""
    d = [float(v) for v in dist14] + [0.0] * (14 - len(dist14))
    d = d[:14]
    first5: Dist5 = (d[0], d[1], d[2], d[3], d[4])
    if not any(d[5:]):
        return DistortionFit(first5, "exact", 0.0)
    fx, fy, cx, cy = float(K[0][0]), float(K[1][1]), float(K[0][2]), float(K[1][2])
    w, h = size
    # undistorted normalized points over (a margin beyond) the pinhole view; keep those the full model images
    gx = np.linspace((-0.15 * w - cx) / fx, (1.15 * w - cx) / fx, 61)
    gy = np.linspace((-0.15 * h - cy) / fy, (1.15 * h - cy) / fy, 41)
    X, Y = np.meshgrid(gx, gy)
    xy = np.stack([X.ravel(), Y.ravel()], axis=1)
    Kmat = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    pts = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
    full, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), Kmat, np.asarray(d, dtype=np.float64))
    full = full.reshape(-1, 2)
    inside = (full[:, 0] >= 0) & (full[:, 0] <= w - 1) & (full[:, 1] >= 0) & (full[:, 1] <= h - 1)
    if inside.sum() < 100:
        raise FactoryCalibrationError(
            "the factory distortion maps almost nothing into the image: the calibration looks corrupt; "
            "calibrate the camera with the calibration package instead"
        )
    xy, full = xy[inside], full[inside]
    target = np.concatenate([(full[:, 0] - cx) / fx, (full[:, 1] - cy) / fy])
    A, base = _radtan_design(xy)
    scale = np.concatenate([np.full(len(xy), fx), np.full(len(xy), fy)])

    def max_error(params: F64) -> float:
        err = (A @ params + base - target) * scale
        n = len(xy)
        return float(np.max(np.hypot(err[:n], err[n:])))

    dropped = np.array([d[0], d[1], d[4], d[2], d[3]])  # (k1, k2, k3, p1, p2)
    drop_err = max_error(dropped)
    if drop_err <= DROP_TOLERANCE_PX:
        return DistortionFit(first5, "dropped", drop_err)
    params, *_ = np.linalg.lstsq(A * scale[:, None], (target - base) * scale, rcond=None)
    fit_err = max_error(params)
    if fit_err > tolerance_px:
        raise FactoryCalibrationError(
            f"the factory distortion uses terms radtan cannot hold (k4..k6 = {d[5]:.4g} {d[6]:.4g} {d[7]:.4g}, "
            f"s1..s4/tilt {'non-zero' if any(d[8:]) else 'zero'}): the best k1 k2 p1 p2 k3 is {fit_err:.2f} px "
            f"off in the image (tolerance {tolerance_px} px); calibrate the camera with the calibration package "
            "instead of using its factory calibration"
        )
    k1, k2, k3, p1, p2 = (float(v) for v in params)
    return DistortionFit((k1, k2, p1, p2, k3), "refitted", fit_err)


def stereo_baseline_m(eeprom: Mapping[str, Any], cameras: Mapping[int, EepromCamera]) -> float | None:
    """Distance between the stereo pair's optical centres (from the calibrated, not the spec, translation)."""
    rect = eeprom.get("stereoRectificationData") or {}
    left, right = int(rect.get("leftCameraSocket", -1)), int(rect.get("rightCameraSocket", -1))
    for a, b in ((left, right), (right, left)):
        cam = cameras.get(a)
        if cam is None or int(cam.extrinsics.get("toCameraSocket", -1)) != b:
            continue
        t = cam.extrinsics.get("translation") or {}
        unit = LENGTH_UNIT_M.get(int(cam.extrinsics.get("lengthUnit", 1)))
        if unit is None:
            log.warning(
                "stereo extrinsics in an unknown length unit %s: no baseline",
                cam.extrinsics.get("lengthUnit"),
            )
            return None
        return float(np.linalg.norm([float(t.get(k, 0.0)) for k in ("x", "y", "z")])) * unit
    return None


def factory_calibration_from_eeprom(
    eeprom: Mapping[str, Any] | str | bytes,
    colour_socket: str,
    colour_size: tuple[int, int],
    depth_size: tuple[int, int] | None,
    tolerance_px: float = DEFAULT_TOLERANCE_PX,
) -> FactoryCalibration:
    """The colour camera at the colour size, the same lens at the (aligned) depth size, and the stereo baseline.

    Raises :class:`FactoryCalibrationError` when the colour socket is not calibrated, is not a perspective
    camera, or has distortion radtan cannot represent within ``tolerance_px``.
    """
    data = load_eeprom_json(eeprom)
    cameras = eeprom_cameras(data)
    socket = SOCKETS.get(colour_socket)
    if socket is None:
        raise FactoryCalibrationError(
            f"unknown socket {colour_socket}: valid sockets are {', '.join(SOCKETS)}"
        )
    cam = cameras.get(socket)
    if cam is None:
        calibrated = ", ".join(n for n, s in SOCKETS.items() if s in cameras) or "none"
        raise FactoryCalibrationError(
            f"the EEPROM has no calibration for {colour_socket} (calibrated sockets: {calibrated}): check "
            "colour_socket, or calibrate the camera with the calibration package"
        )
    if cam.camera_type != PERSPECTIVE:
        raise FactoryCalibrationError(
            f"{colour_socket} is calibrated with camera model {cam.camera_type} (not perspective): the radtan "
            "model cannot hold it; calibrate the camera with the calibration package"
        )
    fit = fit_radtan(cam.K, cam.dist14, (cam.width, cam.height), tolerance_px)
    if fit.method == "refitted":
        log.info(
            "%s factory distortion refitted to radtan (max %.2f px over the image)",
            colour_socket,
            fit.max_error_px,
        )

    def model(size: tuple[int, int]) -> PinholeRadtan:
        fx, fy, cx, cy = scale_intrinsics(cam.K, (cam.width, cam.height), size)
        try:
            return PinholeRadtan(size[0], size[1], fx, fy, cx, cy, fit.dist)
        except CameraModelError as e:
            raise FactoryCalibrationError(f"{colour_socket} factory intrinsics are invalid: {e}") from e

    parts = [f"eeprom v{data.get('version', '?')}"]
    for key, label in (
        ("productName", "product"),
        ("boardName", "board"),
        ("boardRev", "rev"),
        ("deviceName", "device"),
    ):
        if data.get(key):
            parts.append(f"{label} {data[key]}")
    source = ", ".join(parts)
    if fit.method != "exact":
        source += f", distortion {fit.method} to radtan (max {fit.max_error_px:.2f} px)"
    return FactoryCalibration(
        colour=model(colour_size),
        depth_aligned=model(depth_size) if depth_size is not None else None,
        stereo_baseline_m=stereo_baseline_m(data, cameras),
        source=source,
    )


def with_stream_intrinsics(
    cal: FactoryCalibration, K: Sequence[Sequence[float]], size: tuple[int, int], tolerance_px: float = 0.5
) -> FactoryCalibration:
    """The calibration with the colour intrinsics the stream reports (``ImgFrame.getTransformation()``).

    The EEPROM-derived intrinsics assume the output is a centre crop of the calibrated frame; a sensor mode that
    crops differently (e.g. a 16:9 binned mode behind a 16:10 output) shifts them, and the stream's transformation
    knows. When both agree within ``tolerance_px`` the calibration is returned unchanged.
    """
    c = cal.colour
    if size != (c.width, c.height) or float(K[0][0]) <= 0 or float(K[1][1]) <= 0:
        return cal
    fx, fy, cx, cy = float(K[0][0]), float(K[1][1]), float(K[0][2]), float(K[1][2])
    if max(abs(fx - c.fx), abs(fy - c.fy), abs(cx - c.cx), abs(cy - c.cy)) <= tolerance_px:
        return cal
    log.info(
        "stream intrinsics differ from the EEPROM's centre-crop model (fx %.1f vs %.1f, cx %.1f vs %.1f): "
        "using the stream's",
        fx, c.fx, cx, c.cx,
    )  # fmt: skip
    colour = PinholeRadtan(c.width, c.height, fx, fy, cx, cy, c.dist)
    depth = None
    if cal.depth_aligned is not None:
        s = cal.depth_aligned.width / c.width
        depth = PinholeRadtan(
            cal.depth_aligned.width, cal.depth_aligned.height, fx * s, fy * s, cx * s, cy * s, c.dist
        )
    return replace(
        cal, colour=colour, depth_aligned=depth, source=cal.source + ", intrinsics from the stream"
    )
