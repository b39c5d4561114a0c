"""``take.json``: the take manifest (pydantic, versioned) and its atomic read/write."""

from __future__ import annotations

import json
import os
import re
import tempfile
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import IO, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from capture.errors import TakeCorruptError, TakeFormatError, TakeNameError, TakeVersionError

FORMAT_VERSION = 1
MANIFEST_NAME = "take.json"
INDEX_NAME = "index.json"
GT_DIR_NAME = "gt"
TAKE_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")

TakeStatus = Literal["recording", "complete", "recovered"]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class StreamIntrinsics(_Model):
    """Pinhole intrinsics of one stream (colour or depth) of a camera."""

    width: int = Field(description="image width in pixels")
    height: int = Field(description="image height in pixels")
    K: list[list[float]] = Field(description="3x3 camera matrix, row-major, pixels")
    dist: list[float] = Field(default_factory=list, description="plumb_bob distortion (k1, k2, p1, p2, k3)")


def _safe_name(value: str, what: str) -> str:
    if not TAKE_ID_RE.fullmatch(value) or value in {".", ".."}:
        raise ValueError(
            f"{what} {value!r} is not a safe file name: use 1-100 letters, digits, '.', '_' or '-', starting "
            "with a letter or digit (it becomes a path inside the take)"
        )
    return value


class CameraStream(_Model):
    """What the writer needs to know about one camera; stored in the manifest as is."""

    camera_id: str = Field(description="camera id; also the MCAP file name and topic prefix")

    @field_validator("camera_id")
    @classmethod
    def _camera_id_is_a_name(cls, v: str) -> str:
        return _safe_name(v, "camera id")

    colour_encoding: Literal["jpeg", "h265"] = Field(description="how colour frames are encoded")
    colour: StreamIntrinsics = Field(description="colour stream size and intrinsics")
    depth: StreamIntrinsics | None = Field(
        default=None, description="depth stream size and intrinsics; None without depth"
    )
    T_world_cam: list[list[float]] | None = Field(
        default=None,
        description="4x4 pose of the camera in the world frame (maps camera points to world), if calibrated",
    )
    device_id: str = Field(default="", description="device serial / MxID")
    firmware: str = Field(default="", description="device firmware or bootloader version")


class DropGap(_Model):
    """A run of frames a camera lost."""

    camera_id: str = Field(description="camera that lost the frames")
    count: int = Field(description="number of frames lost")
    reason: str = Field(description="why: 'sequence gap', 'queue overflow', ...")
    after_sequence: int | None = Field(
        description="last sequence written before the gap (None: before the first)"
    )
    rig_ts_s: float | None = Field(description="rig time of that last frame, seconds")


class Drops(_Model):
    """All frame drops of the take."""

    count: int = Field(default=0, description="total frames lost over all cameras")
    gaps: list[DropGap] = Field(default_factory=list, description="each run of lost frames")


class TakeManifest(_Model):
    """Contents of ``take.json``; see docs/take-format.md."""

    format_version: int = Field(default=FORMAT_VERSION, description="major version of the take format")
    take_id: str = Field(description="take id, equal to the folder name")
    created: datetime = Field(description="creation time (UTC, ISO 8601)")
    notes: str = Field(default="", description="free-form notes from the operator")
    status: TakeStatus = Field(description="recording (writer open or crashed), complete, or recovered")
    rig_config: dict[str, Any] = Field(description="snapshot of the validated rig config used for the take")
    calibration: dict[str, Any] | None = Field(default=None, description="calibration in use, or None")
    cameras: list[CameraStream] = Field(description="the cameras, one MCAP file each")
    start_rig_ts_s: float | None = Field(default=None, description="rig time of the first frame, seconds")
    stop_rig_ts_s: float | None = Field(default=None, description="rig time of the last frame, seconds")
    frame_counts: dict[str, int] = Field(default_factory=dict, description="frames written per camera")
    drops: Drops = Field(default_factory=Drops, description="frames lost, per gap")
    sync_stats: dict[str, Any] = Field(default_factory=dict, description="sync statistics from the caller")
    software: dict[str, str] = Field(
        default_factory=dict, description="software versions that wrote the take"
    )
    gt: str | None = Field(
        default=None, description="folder (relative to the take) holding simulator ground truth"
    )
    recovery: dict[str, Any] | None = Field(
        default=None, description="what recover() found and lost, if it ran"
    )

    @field_validator("take_id")
    @classmethod
    def _take_id_is_a_name(cls, v: str) -> str:
        return _safe_name(v, "take id")

    @field_validator("gt")
    @classmethod
    def _gt_is_a_name(cls, v: str | None) -> str | None:
        return None if v is None else _safe_name(v, "ground-truth folder")


def validate_take_id(take_id: str) -> str:
    """Return ``take_id`` if it is a safe folder name, else raise :class:`TakeNameError`."""
    if not isinstance(take_id, str) or not TAKE_ID_RE.fullmatch(take_id) or take_id in {".", ".."}:
        raise TakeNameError(
            f"invalid take id {take_id!r}: use 1-100 characters of letters, digits, '.', '_' or '-', "
            "starting with a letter or digit (no slashes, spaces or '..')",
            take_id=str(take_id),
        )
    return take_id


def atomic_write(path: Path, write: Callable[[IO[bytes]], object]) -> None:
    """Writes ``path`` through ``write(fh)`` on a temp file in the same folder, fsync, ``os.replace``: a reader
    sees the whole file or none."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temp file in the same folder, fsync, ``os.replace``."""
    atomic_write(path, lambda fh: fh.write(data))


def fsync_dir(folder: Path) -> None:
    try:
        dfd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)


def write_manifest(take_dir: Path, manifest: TakeManifest) -> None:
    data = json.dumps(manifest.model_dump(mode="json"), indent=2).encode() + b"\n"
    atomic_write_bytes(take_dir / MANIFEST_NAME, data)


def read_manifest(take_dir: Path) -> TakeManifest:
    """Load and validate ``take.json``; refuses newer major versions with :class:`TakeVersionError`."""
    path = take_dir / MANIFEST_NAME
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError as e:
        raise TakeFormatError(f"{path} not found: is {take_dir} a take folder?", path=path) from e
    except (OSError, ValueError) as e:
        raise TakeCorruptError(
            f"{path} is not readable JSON ({e}): restore it from a backup", path=path
        ) from e
    if not isinstance(raw, dict):
        raise TakeCorruptError(f"{path} does not hold a JSON object", path=path)
    version = raw.get("format_version")
    if not isinstance(version, int):
        raise TakeCorruptError(f"{path} has no integer format_version", path=path)
    if version > FORMAT_VERSION:
        raise TakeVersionError(
            f"{path} uses take format version {version}, this software reads up to {FORMAT_VERSION}: "
            "upgrade rigcap to read this take",
            path=path,
            found=version,
            supported=FORMAT_VERSION,
        )
    try:
        return TakeManifest.model_validate(raw)
    except ValidationError as e:
        details = "; ".join(f"{'.'.join(str(x) for x in err['loc'])}: {err['msg']}" for err in e.errors())
        raise TakeCorruptError(
            f"{path} does not match the take format ({details}): fix it or restore it from a backup",
            path=path,
        ) from e
