"""The calibration file (YAML, ``format_version: 1``): what a solve produced, and how it was made.

Every transform names its direction: ``T_world_cam`` maps camera points (OpenCV axes, metres) into the world,
``T_colour_depth`` maps depth-camera points into the colour camera. Per camera: model, image size, K,
distortion (with coefficient names), pose, quality figures (reprojection RMS / median / 95th percentile,
board-distance error), depth check when run; for the session: target, world frame, overall quality, warnings,
ground-truth errors when the input had them, provenance (software, input, options, created time).

``load_calibration`` refuses a newer format version ("upgrade rigcap"), and turns any schema error into one
message naming the field, with a "did you mean" for a misspelt key.
"""

from __future__ import annotations

import difflib
import os
import tempfile
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from calibration.errors import CalibrationError
from calibration.models import DIST_NAMES, CameraModelName, Intrinsics

FORMAT_VERSION = 1


class CalibrationFileError(CalibrationError):
    """A calibration file cannot be read: missing, wrong version, or not matching the schema."""


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _check_matrix(v: list[list[float]], rows: int, cols: int, name: str) -> list[list[float]]:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (rows, cols):
        raise ValueError(f"{name} must be {rows}x{cols}, got shape {a.shape}")
    return v


class CameraEntry(_Frozen):
    """One calibrated camera."""

    model: CameraModelName = Field(
        description="camera model: pinhole-radtan (5), pinhole-radtan8 (8), fisheye (4)"
    )
    width: int = Field(gt=0, description="image width, pixels")
    height: int = Field(gt=0, description="image height, pixels")
    K: list[list[float]] = Field(description="3x3 camera matrix (OpenCV: pixel centres at integers)")
    dist: list[float] = Field(description="distortion coefficients in OpenCV's order (see dist_names)")
    dist_names: list[str] = Field(description="names of the distortion coefficients")
    T_world_cam: list[list[float]] = Field(description="4x4 camera -> world (OpenCV camera axes, metres)")
    T_colour_depth: list[list[float]] | None = Field(None, description="4x4 depth camera -> colour camera")
    intrinsics_source: str = Field(
        "calibrated", description="calibrated, factory, fixed, calibrated-from-factory"
    )
    quality: dict[str, float | int | None] = Field(
        default_factory=dict, description="per-camera quality figures"
    )
    depth_check: dict[str, Any] | None = Field(None, description="depth against the board plane (depthcheck)")

    @field_validator("K")
    @classmethod
    def _k(cls, v: list[list[float]]) -> list[list[float]]:
        return _check_matrix(v, 3, 3, "K")

    @field_validator("T_world_cam", "T_colour_depth")
    @classmethod
    def _t(cls, v: list[list[float]] | None) -> list[list[float]] | None:
        if v is None:
            return v
        _check_matrix(v, 4, 4, "transform")
        R = np.asarray(v)[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-5):
            raise ValueError("transform's rotation is not orthonormal")
        return v

    def intrinsics(self) -> Intrinsics:
        return Intrinsics.from_K(self.model, self.width, self.height, self.K, self.dist)

    def T_world_cam_array(self) -> np.ndarray:
        return np.asarray(self.T_world_cam, dtype=np.float64)


class CalibrationFile(_Frozen):
    """A rig calibration."""

    format_version: int = Field(FORMAT_VERSION, description="file format version")
    created: str = Field(description="UTC ISO 8601 time of the solve")
    cameras: dict[str, CameraEntry] = Field(description="calibrated cameras by id")
    reference_camera: str = Field(description="camera that fixed the gauge during the solve")
    world_frame: str = Field(description="what defines the world frame (a camera, or the floor board)")
    target: dict[str, Any] = Field(description="the calibration target, as in configs/targets")
    quality: dict[str, Any] = Field(default_factory=dict, description="overall quality figures and warnings")
    ground_truth: dict[str, Any] | None = Field(
        None, description="errors against ground truth (simulated input)"
    )
    provenance: dict[str, Any] = Field(default_factory=dict, description="software, input, options, timings")


def now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def camera_entry(
    intr: Intrinsics, T_world_cam: np.ndarray, *, source: str = "calibrated", quality: dict[str, float | int | None] | None = None,
    T_colour_depth: np.ndarray | None = None, depth_check: dict[str, Any] | None = None,
) -> CameraEntry:  # fmt: skip
    return CameraEntry(
        model=intr.model,
        width=intr.width,
        height=intr.height,
        K=intr.K.tolist(),
        dist=[float(d) for d in intr.dist],
        dist_names=list(DIST_NAMES[intr.model]),
        T_world_cam=np.asarray(T_world_cam, dtype=np.float64).tolist(),
        T_colour_depth=None if T_colour_depth is None else np.asarray(T_colour_depth).tolist(),
        intrinsics_source=source,
        quality=quality or {},
        depth_check=depth_check,
    )


def _clean(obj: Any) -> Any:
    """Plain YAML-safe values (floats rounded sensibly, NaN -> None)."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return None if not np.isfinite(f) else f
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    return obj


def dumps_calibration(cal: CalibrationFile) -> str:
    return yaml.safe_dump(
        _clean(cal.model_dump(mode="json")), sort_keys=False, default_flow_style=None, width=120
    )


def save_calibration(cal: CalibrationFile, path: Path) -> Path:
    """Writes atomically (temp file, fsync, os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = dumps_calibration(cal)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _suggest(loc: tuple[Any, ...], model: type[BaseModel]) -> str:
    """A 'did you mean' for a misspelt key at ``loc``."""
    key = str(loc[-1])
    fields: list[str] = list(model.model_fields)
    if len(loc) >= 3 and loc[0] == "cameras":
        fields = list(CameraEntry.model_fields)
    close = difflib.get_close_matches(key, fields, n=1)
    return f" (did you mean '{close[0]}'?)" if close else ""


def parse_calibration(data: Any, source: str = "<data>") -> CalibrationFile:
    if not isinstance(data, dict):
        raise CalibrationFileError(
            f"{source}: a calibration file is a mapping with format_version, cameras, ..."
        )
    version = data.get("format_version")
    if not isinstance(version, int):
        raise CalibrationFileError(
            f"{source}: missing or non-integer format_version: is this a rigcap calibration?"
        )
    if version > FORMAT_VERSION:
        raise CalibrationFileError(
            f"{source}: format_version {version} is newer than this rigcap reads ({FORMAT_VERSION}): upgrade rigcap"
        )
    if version < 1:
        raise CalibrationFileError(f"{source}: format_version {version} is not valid (versions start at 1)")
    try:
        return CalibrationFile.model_validate(data)
    except ValidationError as e:
        lines = []
        for err in e.errors():
            loc = err["loc"]
            field = ".".join(str(p) for p in loc)
            hint = _suggest(loc, CalibrationFile) if err["type"] == "extra_forbidden" else ""
            lines.append(f"field '{field}': {err['msg']}{hint}")
        raise CalibrationFileError(f"{source}: invalid calibration file: " + "; ".join(lines)) from e


def load_calibration(path: Path | str) -> CalibrationFile:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise CalibrationFileError(f"cannot read calibration file {p}: {e.strerror or e}") from e
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise CalibrationFileError(f"{p} is not valid YAML: {e}") from e
    return parse_calibration(data, str(p))


def software_versions() -> dict[str, str]:
    from importlib import metadata

    import cv2

    out = {"opencv": str(cv2.__version__), "numpy": np.__version__}
    for pkg in ("rigcap", "pyceres", "pycolmap"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "unknown"
    return out


def timing_quality(result: Any, cid: str) -> dict[str, float]:
    """Clock offset and frame-time jitter figures of one camera, when the solve estimated them (ms)."""
    out: dict[str, float] = {}
    if cid in result.time_offsets_s:
        out["clock_offset_ms"] = 1000.0 * result.time_offsets_s[cid]
    jitter = result.bundle.frame_jitter_s
    if jitter:
        seen: dict[int, int] = {}
        for _c, v in jitter:
            seen[v] = seen.get(v, 0) + 1
        own = [j for (c, v), j in jitter.items() if c == cid and seen[v] > 1]  # shared views: observable
        if own:
            out["frame_jitter_ms_rms"] = 1000.0 * float(np.sqrt(np.mean(np.square(own))))
    return out


def from_result(
    result: Any,
    *,
    provenance: dict[str, Any] | None = None,
    ground_truth: dict[str, Any] | None = None,
    T_colour_depth: dict[str, np.ndarray] | None = None,
    depth_checks: dict[str, dict[str, Any]] | None = None,
) -> CalibrationFile:
    """The calibration file of a ``solve.CalibrationResult``."""
    cams: dict[str, CameraEntry] = {}
    for cid in result.camera_ids:
        q = dict(result.reprojection[cid].to_dict())
        q.update({f"board_distance_{k}": v for k, v in result.board_distance_mm[cid].items()})
        q.update(timing_quality(result, cid))
        cams[cid] = camera_entry(
            result.intrinsics[cid], result.T_world_cam[cid], source=result.intrinsics_init[cid].source,
            quality=_clean(q), T_colour_depth=(T_colour_depth or {}).get(cid),
            depth_check=(depth_checks or {}).get(cid),
        )  # fmt: skip
    quality = {
        "overall": result.overall(),
        "board_distance_mm": result.board_distance_mm["all"],
        "warnings": list(result.warnings),
        "covisibility": [{"cameras": [a, b], "shared_views": n} for a, b, n in result.covisibility.edges()],
        "bundle": {"rounds": result.bundle.rounds, "iterations": result.bundle.iterations,
                   "converged": result.bundle.converged, "message": result.bundle.message.strip()},
    }  # fmt: skip
    prov = {"software": software_versions(), "views": len(result.observations.views),
            "observations": len(result.observations.observations), "timings_s": result.timings_s}  # fmt: skip
    prov.update(provenance or {})
    return CalibrationFile(
        format_version=FORMAT_VERSION,
        created=now_iso(),
        cameras=cams,
        reference_camera=result.reference,
        world_frame=result.world_from,
        target=result.target.model_dump(mode="json"),
        quality=_clean(quality),
        ground_truth=_clean(ground_truth) if ground_truth else None,
        provenance=_clean(prov),
    )
