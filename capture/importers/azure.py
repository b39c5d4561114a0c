"""Azure Kinect MKV recordings (k4arecorder) into takes, read with PyAV.

Tracks: ``COLOR`` (MJPG; stored as is, JPEG bit for bit), ``DEPTH`` (``b16g``: 16-bit big-endian
millimetres; stored as uint16 mm in its own geometry, NOT aligned to colour), ``IR`` and ``IMU`` (not
imported). Times: each block's timestamp plus the file's ``K4A_START_OFFSET_NS`` is the device timestamp;
colour and depth of one capture are paired by nearest time within half a frame period.

Calibration: the factory ``calibration.json`` (an MKV attachment, or given separately) holds per camera
normalised intrinsics of the full sensor (``cx cy fx fy k1..k6 codx cody p2 p1``, Brown-Conrady with the
rational terms k4..k6) and ``Rt`` (depth camera -> that camera, metres). The mode-specific pixel intrinsics
are computed as the Azure Kinect SDK does (transformation_get_mode_specific_camera_calibration: scale by the
binned calibration resolution, subtract the crop offset, move to OpenCV's pixel centres by -0.5).

The manifest's stream intrinsics hold the radtan (k1 k2 p1 p2 k3) model least-squares fitted to that rational
model over the whole image (K refitted too), because rigcap's camera model and the manifest's ``plumb_bob``
field take five coefficients; the exact model, the fit residuals and the depth -> colour transform are in
``manifest.calibration["cameras"][<camera>]`` (``T_colour_depth``, metres).
"""

from __future__ import annotations

import json
import logging
from functools import partial
from pathlib import Path
from typing import Any

import av
import cv2
import numpy as np
from scipy.optimize import least_squares

from calibration.camera import PinholeRadtan
from capture.errors import TakeFormatError
from capture.importers.common import F64, U16, ImportFrame, associate_nearest, write_take
from capture.manifest import CameraStream, StreamIntrinsics, TakeManifest, validate_take_id

log = logging.getLogger(__name__)

# (calibration image binned resolution, crop offset, output resolution), from the Azure Kinect SDK
DEPTH_MODES: dict[str, tuple[tuple[int, int], tuple[int, int], tuple[int, int]]] = {
    "NFOV_2X2BINNED": ((512, 512), (96, 90), (320, 288)),
    "NFOV_UNBINNED": ((1024, 1024), (192, 180), (640, 576)),
    "WFOV_2X2BINNED": ((512, 512), (0, 0), (512, 512)),
    "WFOV_UNBINNED": ((1024, 1024), (0, 0), (1024, 1024)),
    "PASSIVE_IR": ((1024, 1024), (0, 0), (1024, 1024)),
}
COLOUR_MODES: dict[str, tuple[tuple[int, int], tuple[int, int], tuple[int, int]]] = {
    "720P": ((1280, 960), (0, 120), (1280, 720)),
    "1080P": ((1920, 1440), (0, 180), (1920, 1080)),
    "1440P": ((2560, 1920), (0, 240), (2560, 1440)),
    "1536P": ((2048, 1536), (0, 0), (2048, 1536)),
    "2160P": ((3840, 2880), (0, 360), (3840, 2160)),
    "3072P": ((4096, 3072), (0, 0), (4096, 3072)),
}


def rational_model(
    camera: dict[str, Any], mode: tuple[tuple[int, int], tuple[int, int], tuple[int, int]]
) -> dict[str, Any]:
    """Mode-specific OpenCV rational model (K, dist k1 k2 p1 p2 k3 k4 k5 k6) of one calibration.json camera."""
    try:
        p = [float(v) for v in camera["Intrinsics"]["ModelParameters"][:14]]
        model_type = camera["Intrinsics"]["ModelType"]
    except (KeyError, TypeError, ValueError) as e:
        raise TakeFormatError(f"calibration.json camera has no readable Intrinsics ({e})") from e
    if model_type != "CALIBRATION_LensDistortionModelBrownConrady":
        raise TakeFormatError(
            f"calibration.json intrinsics model {model_type} is not supported (Brown-Conrady only)"
        )
    cx_n, cy_n, fx_n, fy_n, k1, k2, k3, k4, k5, k6, _codx, _cody, p2, p1 = p
    (bw, bh), (ox, oy), (w, h) = mode
    K = [[fx_n * bw, 0.0, cx_n * bw - ox - 0.5], [0.0, fy_n * bh, cy_n * bh - oy - 0.5], [0.0, 0.0, 1.0]]
    return {
        "model": "opencv-rational",
        "width": w,
        "height": h,
        "K": K,
        "dist_k1_k2_p1_p2_k3_k4_k5_k6": [k1, k2, p1, p2, k3, k4, k5, k6],
        "metric_radius": float(camera.get("MetricRadius", 0.0)),
    }


def fit_radtan(model: dict[str, Any], grid: int = 48) -> tuple[PinholeRadtan, dict[str, float]]:
    """The pinhole + radtan camera closest to a rational model: least squares over a grid of pixels (their
    true rays from OpenCV's rational undistortion), K and k1 k2 p1 p2 k3 free. Returns it and the residuals
    in pixels (rms, p95, max)."""
    w, h = int(model["width"]), int(model["height"])
    K = np.asarray(model["K"], dtype=np.float64)
    dist = np.asarray(model["dist_k1_k2_p1_p2_k3_k4_k5_k6"], dtype=np.float64)
    u, v = np.meshgrid(np.linspace(0, w - 1, grid), np.linspace(0, h - 1, grid))
    px = np.stack([u.ravel(), v.ravel()], axis=1)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    xy = cv2.undistortPoints(px.reshape(-1, 1, 2), K, dist, R=None, P=None, criteria=crit).reshape(-1, 2)
    rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    back, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, dist)
    good = np.linalg.norm(back.reshape(-1, 2) - px, axis=1) < 1e-3  # where the rational model inverts cleanly
    rays, px = rays[good], px[good]

    def residual(q: F64) -> F64:
        cam = PinholeRadtan(w, h, q[0], q[1], q[2], q[3], (q[4], q[5], q[6], q[7], q[8]))
        return np.asarray((cam.project(rays) - px).ravel(), dtype=np.float64)

    q0 = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], 0.0, 0.0, 0.0, 0.0, 0.0])
    sol = least_squares(residual, q0, method="lm")
    q = sol.x
    cam = PinholeRadtan(w, h, float(q[0]), float(q[1]), float(q[2]), float(q[3]),
                        (float(q[4]), float(q[5]), float(q[6]), float(q[7]), float(q[8])))  # fmt: skip
    e = np.linalg.norm(sol.fun.reshape(-1, 2), axis=1)
    stats = {
        "rms_px": float(np.sqrt(np.mean(e**2))),
        "p95_px": float(np.percentile(e, 95)),
        "max_px": float(e.max()),
    }
    return cam, stats


def _stream(c: PinholeRadtan) -> StreamIntrinsics:
    return StreamIntrinsics(width=c.width, height=c.height, K=c.K.tolist(), dist=list(c.dist))


def _load_calibration(
    container: Any, mkv: Path, calibration_json: Path | str | None
) -> tuple[dict[str, Any], str]:
    if calibration_json is not None:
        p = Path(calibration_json)
        try:
            return json.loads(p.read_text()), str(p)
        except (OSError, ValueError) as e:
            raise TakeFormatError(f"{p} is not a readable calibration.json ({e})", path=p) from e
    for s in container.streams:
        if s.type == "attachment" and (
            s.name == "calibration.json" or s.metadata.get("K4A_CALIBRATION_FILE")
        ):
            try:
                return json.loads(bytes(s.data)), f"{mkv.name} attachment {s.name}"
            except ValueError as e:
                raise TakeFormatError(
                    f"{mkv}: the calibration.json attachment is not JSON ({e})", path=mkv
                ) from e
    raise TakeFormatError(
        f"{mkv} has no calibration.json attachment: pass the device's calibration.json "
        "(--calibration FILE; k4arecorder stores it in every recording)",
        path=mkv,
    )


def _video_track(container: Any, title: str, mkv: Path) -> Any:
    for s in container.streams:
        if s.type == "video" and (s.metadata.get("title") == title or s.metadata.get(f"K4A_{title}_TRACK")):
            return s
    found = [s.metadata.get("title", f"#{s.index} {s.type}") for s in container.streams]
    raise TakeFormatError(
        f"{mkv} has no {title} track (tracks: {found}): record with k4arecorder with colour and depth enabled",
        path=mkv,
    )


def import_azure_kinect_mkv(
    mkv: Path | str,
    takes_dir: Path | str,
    take_id: str,
    *,
    calibration_json: Path | str | None = None,
    camera_id: str = "k4a",
    notes: str = "",
) -> TakeManifest:
    """Imports an Azure Kinect recording as take ``takes_dir/take_id`` (one camera); returns its manifest."""
    mkv = Path(mkv)
    validate_take_id(take_id)
    validate_take_id(camera_id)
    if not mkv.is_file():
        raise TakeFormatError(f"{mkv} does not exist: pass an Azure Kinect .mkv recording", path=mkv)
    try:
        container = av.open(str(mkv))
    except av.error.FFmpegError as e:
        raise TakeFormatError(f"{mkv} is not a readable MKV ({e})", path=mkv) from e
    with container:
        meta = dict(container.metadata)
        colour_s = _video_track(container, "COLOR", mkv)
        depth_s = _video_track(container, "DEPTH", mkv)
        colour_mode = str(colour_s.metadata.get("K4A_COLOR_MODE", ""))
        depth_mode = str(depth_s.metadata.get("K4A_DEPTH_MODE", "")).upper()
        fmt, _, res = colour_mode.partition("_")
        if colour_s.codec_context.name != "mjpeg" or fmt not in ("MJPG", ""):
            raise TakeFormatError(
                f"{mkv}: colour is {colour_mode or colour_s.codec_context.name}; only MJPG colour is imported "
                "(record with --color-format MJPG)",
                path=mkv,
            )
        if res.upper() not in COLOUR_MODES:
            res = f"{colour_s.codec_context.height}P"
        if res.upper() not in COLOUR_MODES or depth_mode not in DEPTH_MODES:
            raise TakeFormatError(
                f"{mkv}: unknown colour mode {colour_mode!r} or depth mode {depth_mode!r}", path=mkv
            )
        raw, calib_source = _load_calibration(container, mkv, calibration_json)
        offset_s = int(meta.get("K4A_START_OFFSET_NS", "0")) * 1e-9
        # first pass: times only (packets are read again, one at a time, while the take is written)
        times: dict[int, list[float]] = {colour_s.index: [], depth_s.index: []}
        for pk in container.demux(colour_s, depth_s):
            if pk.size and pk.pts is not None and pk.time_base is not None:
                times[pk.stream.index].append(float(pk.pts * pk.time_base) + offset_s)
        indices = (colour_s.index, depth_s.index)
    colour_model, depth_model, T_colour_depth = _geometry(raw, res.upper(), depth_mode, mkv)
    colour_cam, colour_fit = fit_radtan(colour_model)
    depth_cam, depth_fit = fit_radtan(depth_model)
    dw, dh = depth_cam.width, depth_cam.height
    t_c, t_d = np.array(times[indices[0]]), np.array(times[indices[1]])
    if np.any(np.diff(t_c) <= 0) or np.any(np.diff(t_d) < 0):
        raise TakeFormatError(
            f"{mkv}: colour or depth timestamps go backwards: the recording is damaged", path=mkv
        )
    period = float(np.median(np.diff(t_c))) if len(t_c) > 1 else 1.0 / 30.0
    match = associate_nearest(t_c, t_d, period / 2)
    packets = _PacketStream(mkv, *indices)
    frames = [
        ImportFrame(
            sequence=k,
            trigger_index=k,
            t_s=float(t),
            colour=partial(packets.colour, k),
            depth=(partial(packets.depth, int(j), dw, dh) if j >= 0 else _none),
        )
        for k, (t, j) in enumerate(zip(t_c, match, strict=True))
    ]
    depth_only = len(t_d) - int((match >= 0).sum())
    serial = str(meta.get("K4A_DEVICE_SERIAL_NUMBER", ""))
    cam = CameraStream(
        camera_id=camera_id,
        colour_encoding="jpeg",
        colour=_stream(colour_cam),
        depth=_stream(depth_cam),
        device_id=serial,
        firmware=f"colour {meta.get('K4A_COLOR_FIRMWARE_VERSION', '?')}, depth {meta.get('K4A_DEPTH_FIRMWARE_VERSION', '?')}",
    )
    calibration = {
        "source": f"Azure Kinect factory calibration ({calib_source})",
        "cameras": {
            camera_id: {
                "depth_aligned_to_colour": False,
                "T_colour_depth": T_colour_depth.tolist(),
                "colour_model": colour_model,
                "depth_model": depth_model,
                "radtan_fit": {"colour": colour_fit, "depth": depth_fit},
            }
        },
        "azure_kinect": raw,
    }
    source = {
        "format": "azure-mkv",
        "path": str(mkv.resolve()),
        "colour_mode": colour_mode,
        "depth_mode": depth_mode,
        "mkv_metadata": meta,
        "colour_frames": len(t_c),
        "depth_frames": len(t_d),
        "depth_frames_without_colour": depth_only,
    }
    note = (
        f"imported from Azure Kinect recording {mkv.name} ({colour_mode}, {depth_mode}); depth is in the depth "
        "camera's own geometry, NOT aligned to colour (T_colour_depth in calibration); IR and IMU not imported"
    )
    try:
        return write_take(takes_dir, take_id, [cam], {camera_id: frames}, source=source, calibration=calibration,
                          notes=notes or note)  # fmt: skip
    finally:
        packets.close()


class _PacketStream:
    """The MKV's colour and depth packets, read forward once while the take is written: frame k asks for
    colour packet k and depth packet j (numbered per track in file order, as in the first pass); packets read
    past on the way wait in a small buffer until asked for, so memory holds a few frames, not the recording."""

    def __init__(self, mkv: Path, colour_index: int, depth_index: int) -> None:
        self._mkv = mkv
        self._container = av.open(str(mkv))
        streams = {s.index: s for s in self._container.streams}
        self._it = self._container.demux(streams[colour_index], streams[depth_index])
        self._index = {colour_index: "colour", depth_index: "depth"}
        self._buf: dict[tuple[str, int], bytes] = {}
        self._count = {"colour": 0, "depth": 0}

    def _get(self, kind: str, n: int) -> bytes:
        while (kind, n) not in self._buf:
            pk = next(self._it, None)
            if pk is None:
                raise TakeFormatError(
                    f"{self._mkv}: {kind} packet {n} vanished between two reads", path=self._mkv
                )
            if pk.size and pk.pts is not None and pk.time_base is not None:
                k = self._index[pk.stream.index]
                self._buf[(k, self._count[k])] = bytes(pk)
                self._count[k] += 1
        for stale in [key for key in self._buf if key[0] == kind and key[1] < n]:
            del self._buf[stale]  # depth frames no colour frame pairs with: asked for in increasing order
        return self._buf.pop((kind, n))

    def colour(self, k: int) -> bytes:
        data = self._get("colour", k)
        if data[:2] != b"\xff\xd8":
            raise TakeFormatError(f"{self._mkv}: colour frame {k} is not a JPEG image (MJPG track damaged?)")
        return data

    def depth(self, j: int, w: int, h: int) -> U16:
        data = self._get("depth", j)
        if len(data) != 2 * w * h:
            raise TakeFormatError(
                f"{self._mkv}: depth frame {j} has {len(data)} bytes, expected {2 * w * h} ({w}x{h})"
            )
        return np.frombuffer(data, dtype=">u2").reshape(h, w).astype(np.uint16)

    def close(self) -> None:
        self._container.close()


def _geometry(
    raw: dict[str, Any], res: str, depth_mode: str, mkv: Path
) -> tuple[dict[str, Any], dict[str, Any], F64]:
    try:
        cams = {c["Location"]: c for c in raw["CalibrationInformation"]["Cameras"]}
        depth_raw = cams["CALIBRATION_CameraLocationD0"]
        colour_raw = cams["CALIBRATION_CameraLocationPV0"]
        R = np.asarray(colour_raw["Rt"]["Rotation"], dtype=np.float64).reshape(3, 3)
        t = np.asarray(colour_raw["Rt"]["Translation"], dtype=np.float64).reshape(3)
    except (KeyError, TypeError, ValueError) as e:
        raise TakeFormatError(
            f"{mkv}: calibration.json lacks the depth (D0) or colour (PV0) camera ({e}): use the device's own file",
            path=mkv,
        ) from e
    sw, sh = int(colour_raw.get("SensorWidth", 4096)), int(colour_raw.get("SensorHeight", 3072))
    if sw * 3 != sh * 4:
        raise TakeFormatError(
            f"{mkv}: colour calibration is {sw}x{sh}; only 4:3 factory calibrations are supported"
        )
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t  # depth camera -> colour camera, metres
    return (
        rational_model(colour_raw, COLOUR_MODES[res]),
        rational_model(depth_raw, DEPTH_MODES[depth_mode]),
        T,
    )


def _none() -> U16 | None:
    return None
