"""What every importer shares: reading images, intrinsics files, timestamp association, writing the take."""

from __future__ import annotations

import heapq
import json
import logging
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from capture.errors import TakeFormatError
from capture.manifest import CameraStream, StreamIntrinsics, TakeManifest, validate_take_id
from capture.records import FrameRecord
from capture.writer import TakeWriter

log = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]
U16 = npt.NDArray[np.uint16]
JPEG_QUALITY = 95  # PNG colour is re-encoded to JPEG at this quality (takes hold JPEG or H.265 colour)
COLOUR_EXTS = (".jpg", ".jpeg", ".png")


@dataclass(frozen=True, slots=True)
class ImportFrame:
    """One frame to write: where its colour and depth come from (loaded lazily, one frame at a time)."""

    sequence: int
    trigger_index: int | None
    t_s: float  # becomes the frame's rig (and device) time
    colour: Callable[[], bytes]  # encoded JPEG
    depth: Callable[[], U16 | None]  # (H, W) uint16 millimetres
    session: int = 0
    device_ts_s: float | None = None  # the source's device time, where it has one (else t_s)


def read_colour_jpeg(path: Path, size: tuple[int, int] | None = None) -> bytes:
    """A colour image as JPEG bytes: JPEG files as they are (bit for bit), others re-encoded.

    ``size`` (width, height) is checked against the decoded image."""
    data = path.read_bytes()
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise TakeFormatError(f"{path} is not a readable image: replace or remove it", path=path)
    if size is not None and (img.shape[1], img.shape[0]) != size:
        raise TakeFormatError(
            f"{path} is {img.shape[1]}x{img.shape[0]} but the intrinsics say {size[0]}x{size[1]}: "
            "fix the intrinsics file or the images",
            path=path,
        )
    if data[:2] == b"\xff\xd8":
        return data
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise TakeFormatError(f"{path}: OpenCV could not encode it as JPEG", path=path)
    return bytes(buf.tobytes())


def read_depth_mm(path: Path, mm_per_unit: float, size: tuple[int, int] | None = None) -> U16:
    """A 16-bit depth PNG converted to millimetres (``mm_per_unit`` = 1 for mm, 0.2 for TUM's 1/5000 m)."""
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None:
        raise TakeFormatError(f"{path} is not a readable image: replace or remove it", path=path)
    if d.dtype != np.uint16 or d.ndim != 2:
        raise TakeFormatError(
            f"{path} is {d.dtype} with shape {d.shape}: depth must be a single-channel 16-bit PNG", path=path
        )
    if size is not None and (d.shape[1], d.shape[0]) != size:
        raise TakeFormatError(
            f"{path} is {d.shape[1]}x{d.shape[0]} but the depth intrinsics say {size[0]}x{size[1]}: "
            "fix the intrinsics file or the images",
            path=path,
        )
    if mm_per_unit == 1.0:
        return np.asarray(d, dtype=np.uint16)
    mm = np.rint(d.astype(np.float64) * mm_per_unit)
    return np.clip(mm, 0, 65535).astype(np.uint16)


def list_images(folder: Path, exts: tuple[str, ...]) -> list[Path]:
    """Image files of a folder in natural order (numeric stems by value)."""
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in exts]

    def key(p: Path) -> tuple[int, int, str]:
        return (0, int(p.stem), p.stem) if p.stem.isdigit() else (1, 0, p.stem)

    return sorted(files, key=key)


def parse_intrinsics(
    body: Any, where: Path
) -> tuple[StreamIntrinsics, StreamIntrinsics | None, dict[str, Any]]:
    """Colour and depth intrinsics from an intrinsics file, and the file's other fields.

    Accepted: rigcap's ``{"colour": {width, height, K, dist}, "depth": {...} | null, ...}``, a single stream
    ``{width, height, K, dist}``, and Open3D's ``PinholeCameraIntrinsic`` JSON
    ``{width, height, intrinsic_matrix}`` (column-major 3x3). A single stream is used for colour and depth.
    """
    if not isinstance(body, dict):
        raise TakeFormatError(f"{where} does not hold a JSON object with intrinsics", path=where)
    try:
        if "colour" in body:
            colour = StreamIntrinsics.model_validate(body["colour"])
            depth = None if body.get("depth") is None else StreamIntrinsics.model_validate(body["depth"])
            return colour, depth, body
        if "intrinsic_matrix" in body:
            m = np.asarray(body["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T  # column-major
            s = StreamIntrinsics(width=int(body["width"]), height=int(body["height"]), K=m.tolist(), dist=[])
            return s, s, body
        s = StreamIntrinsics.model_validate(
            {k: body[k] for k in ("width", "height", "K", "dist") if k in body}
        )
        return s, s, body
    except (ValueError, KeyError, TypeError) as e:
        raise TakeFormatError(
            f"{where} is not an intrinsics file I can read ({e}): write "
            '{"colour": {"width": W, "height": H, "K": [[fx,0,cx],[0,fy,cy],[0,0,1]], "dist": [k1,k2,p1,p2,k3]}} '
            "or Open3D's PinholeCameraIntrinsic JSON",
            path=where,
        ) from e


def read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise TakeFormatError(f"{path} is not readable JSON ({e})", path=path) from e


def associate_nearest(t_ref: F64, t_other: F64, max_dt: float) -> npt.NDArray[np.int64]:
    """For each reference time, the index of the nearest other time within ``max_dt`` (-1: none), each
    other time used at most once (the closer pair wins; like TUM's associate.py). Both inputs sorted."""
    ref = np.asarray(t_ref, dtype=np.float64)
    oth = np.asarray(t_other, dtype=np.float64)
    out = np.full(ref.shape[0], -1, dtype=np.int64)
    if ref.size == 0 or oth.size == 0:
        return out
    j = np.clip(np.searchsorted(oth, ref), 1, oth.size - 1) if oth.size > 1 else np.zeros(ref.size, np.int64)
    if oth.size > 1:
        left_closer = np.abs(ref - oth[j - 1]) <= np.abs(ref - oth[j])
        j = np.where(left_closer, j - 1, j)
    dt = np.abs(ref - oth[j])
    ok = dt <= max_dt
    # uniqueness: keep, for each other index, only the reference with the smallest dt
    order = np.lexsort((dt, j))
    first = np.ones(order.size, dtype=bool)
    first[1:] = j[order][1:] != j[order][:-1]
    winners = order[first]
    keep = np.zeros(ref.size, dtype=bool)
    keep[winners] = True
    out[ok & keep] = j[ok & keep]
    return out


def write_take(
    takes_dir: Path | str,
    take_id: str,
    cameras: list[CameraStream],
    frames: dict[str, list[ImportFrame]],
    *,
    source: dict[str, Any],
    calibration: dict[str, Any] | None,
    notes: str,
) -> TakeManifest:
    """Writes the frames through :class:`TakeWriter` in time order; removes the half-written take on error."""
    validate_take_id(take_id)
    if not any(frames.values()):
        raise TakeFormatError(f"nothing to import from {source.get('path')}: no frames found")
    takes_dir = Path(takes_dir)
    writer = TakeWriter.create(
        takes_dir, take_id, rig_config={"imported_from": source}, cameras=cameras, notes=notes,
        calibration=calibration,
    )  # fmt: skip
    # time order across cameras, each camera's own order kept as given (it is the frames' record order)
    merged = heapq.merge(*([(f.t_s, n, cid, f) for f in fs] for n, (cid, fs) in enumerate(frames.items())),
                         key=lambda x: (x[0], x[1]))  # fmt: skip
    try:
        for _, _, cid, f in merged:
            writer.write(
                FrameRecord(
                    camera_id=cid,
                    sequence=f.sequence,
                    session=f.session,
                    trigger_index=f.trigger_index,
                    device_ts_s=f.t_s if f.device_ts_s is None else f.device_ts_s,
                    host_ts_s=f.t_s,
                    rig_ts_s=f.t_s,
                    exposure_us=None,
                    colour_format="jpeg",
                    colour_data=f.colour(),
                    depth_mm=f.depth(),
                )
            )
        manifest = writer.close(status="complete", sync_stats={"source": source.get("format", "import")})
    except BaseException:
        try:
            writer.close(status="recording")
        except Exception:  # the original error is the one to report
            log.debug("closing the failed import %s", take_id, exc_info=True)
        shutil.rmtree(takes_dir / take_id, ignore_errors=True)
        raise
    log.info("imported %s into %s: %s", source.get("path"), takes_dir / take_id, manifest.frame_counts)
    return manifest
