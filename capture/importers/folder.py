"""Image-sequence folders into takes: rigcap's own layout, TUM RGB-D and Open3D's RGBD dataset layout.

Layouts (docs/import-export.md has the full description):

``folder`` (what :func:`capture.export.export_images` writes)::

    <src>/<camera>/intrinsics.json     {"colour": {width, height, K, dist}, "depth": {...} | null,
                                         "T_world_cam": 4x4 | null, "T_colour_depth": 4x4 (default I)}
    <src>/<camera>/colour/*.jpg|*.png  frames (JPEG kept bit for bit; PNG re-encoded to JPEG)
    <src>/<camera>/depth/*.png         16-bit millimetres, same file stems as colour (optional)
    <src>/<camera>/timestamps.csv      frame,timestamp_s[,trigger_index]  (optional)
    <src>/<camera>/poses.json          {frame: 4x4 T_world_cam} per frame (optional, moving cameras)

``tum`` (TUM RGB-D benchmark): ``rgb.txt``, ``depth.txt`` (``timestamp filename``), ``rgb/``, ``depth/``
(16-bit, 5000 units per metre, registered to colour), optional ``groundtruth.txt``
(``timestamp tx ty tz qx qy qz qw``, camera -> world); intrinsics from ``intrinsics=`` or an intrinsics file
in the folder. Colour and depth are associated by nearest timestamp within ``max_dt_s`` (0.02 s).

``open3d`` (Open3D's reconstruction system): ``color/`` (or ``image/``), ``depth/`` (16-bit, ``depth_scale``
units per metre, default 1000), intrinsics from ``intrinsics=``, the config's ``path_intrinsic`` or
``camera_intrinsic.json`` (Open3D's PinholeCameraIntrinsic JSON); frames paired by sorted order.
"""

from __future__ import annotations

import csv
import logging
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any, Literal

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from capture.errors import TakeFormatError
from capture.importers.common import (
    COLOUR_EXTS,
    F64,
    U16,
    ImportFrame,
    associate_nearest,
    list_images,
    parse_intrinsics,
    read_colour_jpeg,
    read_depth_mm,
    read_json,
    write_take,
)
from capture.manifest import CameraStream, StreamIntrinsics, TakeManifest, validate_take_id

log = logging.getLogger(__name__)

Layout = Literal["folder", "tum", "open3d"]
LAYOUTS: tuple[str, ...] = ("folder", "tum", "open3d")
INTRINSICS_NAMES = ("intrinsics.json", "camera_intrinsic.json", "intrinsic.json")
TUM_DEPTH_UNITS_PER_M = 5000.0


def import_folder(
    src: Path | str,
    takes_dir: Path | str,
    take_id: str,
    layout: Layout = "folder",
    *,
    intrinsics: Path | str | None = None,
    fps: float = 30.0,
    max_dt_s: float = 0.02,
    camera_id: str = "cam0",
    notes: str = "",
) -> TakeManifest:
    """Imports an image-sequence folder as take ``takes_dir/take_id``; returns its manifest.

    ``intrinsics``: an intrinsics file for the ``tum`` and ``open3d`` layouts (rigcap or Open3D JSON).
    ``fps``: frame rate used for timestamps where the folder has none. ``max_dt_s``: association tolerance
    (TUM colour <-> depth and ground truth). ``camera_id``: the camera's id for single-camera layouts.
    """
    src = Path(src)
    validate_take_id(take_id)
    if not src.is_dir():
        raise TakeFormatError(f"{src} is not a folder: pass the dataset's folder", path=src)
    if fps <= 0:
        raise TakeFormatError(f"fps must be positive, got {fps}")
    source: dict[str, Any] = {"format": layout, "path": str(src.resolve())}
    if layout == "folder":
        cams, frames, calib = _rigcap_layout(src, fps)
    elif layout == "tum":
        validate_take_id(camera_id)
        cams, frames, calib = _tum_layout(src, intrinsics, max_dt_s, camera_id)
    elif layout == "open3d":
        validate_take_id(camera_id)
        cams, frames, calib = _open3d_layout(src, intrinsics, fps, camera_id)
    else:
        raise TakeFormatError(f"unknown folder layout {layout!r}: use one of {', '.join(LAYOUTS)}")
    return write_take(
        takes_dir, take_id, cams, frames, source=source, calibration=calib,
        notes=notes or f"imported from {src} ({layout} layout)",
    )  # fmt: skip


# -- rigcap layout ---------------------------------------------------------------------------------------
def _rigcap_layout(
    src: Path, fps: float
) -> tuple[list[CameraStream], dict[str, list[ImportFrame]], dict[str, Any] | None]:
    if (src / "colour").is_dir():
        cam_dirs = [src]
    else:
        cam_dirs = sorted(p for p in src.iterdir() if p.is_dir() and (p / "colour").is_dir())
    if not cam_dirs:
        raise TakeFormatError(
            f"{src} has no camera folders: expected <camera>/colour/*.jpg|png (and depth/, intrinsics.json) "
            "- for TUM or Open3D datasets pass --format tum or --format open3d",
            path=src,
        )
    cams: list[CameraStream] = []
    frames: dict[str, list[ImportFrame]] = {}
    extra: dict[str, Any] = {}
    trajectories: dict[str, Any] = {}
    stamps: dict[str, F64 | None] = {}
    explicit_triggers: dict[str, list[int | None] | None] = {}
    for d in cam_dirs:
        cid = "cam0" if d == src else d.name
        validate_take_id(cid)
        ipath = d / "intrinsics.json"
        if not ipath.exists():
            raise TakeFormatError(
                f"{ipath} is missing: every camera folder needs intrinsics.json "
                '({"colour": {"width": W, "height": H, "K": [[...]], "dist": [...]}, "depth": ...})',
                path=ipath,
            )
        colour, depth, body = parse_intrinsics(read_json(ipath), ipath)
        colour_files = list_images(d / "colour", COLOUR_EXTS)
        if not colour_files:
            raise TakeFormatError(f"{d / 'colour'} holds no .jpg or .png images", path=d / "colour")
        stems = [p.stem for p in colour_files]
        table = _read_timestamps(d / "timestamps.csv", stems)
        depth_of: dict[str, Path] = {}
        if (d / "depth").is_dir():
            depth_files = list_images(d / "depth", (".png",))
            no_depth = {s for s, h in zip(stems, table.has_depth or [], strict=False) if not h}
            _check_pairs(d, colour_files, depth_files, no_depth)
            depth_of = {p.stem: p for p in depth_files}
            if depth is None:
                depth = colour
        else:
            depth = None
        T_world_cam = body.get("T_world_cam")
        cams.append(
            CameraStream(
                camera_id=cid,
                colour_encoding="jpeg",
                colour=colour,
                depth=depth,
                T_world_cam=None if T_world_cam is None else _matrix(T_world_cam, f"{ipath}: T_world_cam"),
                device_id=str(body.get("device_id", "")),
                firmware=str(body.get("firmware", "")),
            )
        )
        if body.get("T_colour_depth") is not None:
            T_cd = _matrix(body["T_colour_depth"], f"{ipath}: T_colour_depth")
            if not np.allclose(T_cd, np.eye(4)):
                extra[cid] = {"T_colour_depth": T_cd}
        if table.sequence is not None:
            seqs = table.sequence
        elif all(s.isdigit() for s in stems):
            seqs = [int(s) for s in stems]
        else:
            seqs = list(range(len(stems)))
        sessions = table.session or [0] * len(stems)
        stamps[cid] = table.t
        explicit_triggers[cid] = table.trigger
        if (d / "poses.json").exists():
            poses = read_json(d / "poses.json")
            record = {s: i for i, s in enumerate(stems)}  # frames are written in file order
            bad = sorted(set(poses) - set(record))
            if bad:
                raise TakeFormatError(f"{d / 'poses.json'} names frames {bad[:5]} that have no colour image")
            pose_items = sorted((record[s], _matrix(T, f"poses.json frame {s}")) for s, T in poses.items())
            trajectories[cid] = {
                "record": [r for r, _ in pose_items],
                "T_world_cam": [T for _, T in pose_items],
            }
        size = (colour.width, colour.height)
        dsize = None if depth is None else (depth.width, depth.height)
        t = table.t
        frames[cid] = [
            ImportFrame(
                sequence=seqs[i],
                trigger_index=None,
                t_s=(float(t[i]) if t is not None else i / fps),
                colour=partial(read_colour_jpeg, cf, size),
                depth=(
                    partial(read_depth_mm, depth_of[cf.stem], 1.0, dsize)
                    if cf.stem in depth_of
                    else _no_depth
                ),
                session=sessions[i],
                device_ts_s=None if table.device_ts is None else float(table.device_ts[i]),
            )
            for i, cf in enumerate(colour_files)
        ]
    _assign_triggers(frames, stamps, explicit_triggers, fps)
    calib: dict[str, Any] = {}
    if extra:
        calib["cameras"] = extra
    if trajectories:
        calib["trajectories"] = trajectories
    return cams, frames, calib or None


def _no_depth() -> U16 | None:
    return None


def _matrix(value: Any, what: str) -> list[list[float]]:
    T = np.asarray(value, dtype=np.float64)
    if T.shape != (4, 4):
        raise TakeFormatError(f"{what} must be a 4x4 matrix, got shape {T.shape}")
    return T.tolist()  # type: ignore[no-any-return]


def _check_pairs(d: Path, colour: list[Path], depth: list[Path], no_depth: set[str]) -> None:
    """Colour and depth pair by file name; only frames that timestamps.csv marks ``has_depth`` 0 may lack
    depth (export_images writes that for frames recorded without depth)."""
    cs, ds = [p.stem for p in colour], [p.stem for p in depth]
    only_c, only_d = sorted(set(cs) - set(ds) - no_depth), sorted(set(ds) - set(cs))
    if not only_c and not only_d:
        return
    raise TakeFormatError(
        f"{d}: {len(cs)} colour images but {len(ds)} depth images, and they must pair by file name "
        f"(colour without depth: {only_c[:5]}; depth without colour: {only_d[:5]}): add or remove frames "
        "so colour/ and depth/ hold the same names",
        path=d,
    )


@dataclass(frozen=True, slots=True)
class _Timestamps:
    """Columns of a camera's timestamps.csv, in frame order (None: column or file absent)."""

    t: F64 | None = None
    trigger: list[int | None] | None = None
    device_ts: F64 | None = None
    sequence: list[int] | None = None
    session: list[int] | None = None
    has_depth: list[bool] | None = None


def _read_timestamps(path: Path, stems: list[str]) -> _Timestamps:
    """``frame,timestamp_s[,trigger_index][,device_ts_s][,sequence][,session][,has_depth]`` (what
    export_images writes; any order)."""
    if not path.exists():
        return _Timestamps()
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows or "frame" not in rows[0] or "timestamp_s" not in rows[0]:
        raise TakeFormatError(
            f"{path} needs a header with columns frame,timestamp_s[,trigger_index,device_ts_s,sequence,session]",
            path=path,
        )
    by_stem = {r["frame"]: r for r in rows}
    missing = [s for s in stems if s not in by_stem]
    if missing:
        raise TakeFormatError(f"{path} has no row for frames {missing[:5]}: add them", path=path)
    cols = set(rows[0])
    try:
        t = np.array([float(by_stem[s]["timestamp_s"]) for s in stems])
        out = _Timestamps(
            t=t,
            trigger=[_opt_int(by_stem[s]["trigger_index"]) for s in stems]
            if "trigger_index" in cols
            else None,
            device_ts=np.array([float(by_stem[s]["device_ts_s"]) for s in stems])
            if "device_ts_s" in cols
            else None,
            sequence=[int(by_stem[s]["sequence"]) for s in stems] if "sequence" in cols else None,
            session=[int(by_stem[s]["session"]) for s in stems] if "session" in cols else None,
            has_depth=[by_stem[s]["has_depth"] not in ("0", "false", "False") for s in stems]
            if "has_depth" in cols
            else None,
        )
    except (ValueError, TypeError) as e:
        raise TakeFormatError(f"{path}: {e}", path=path) from e
    if np.any(np.diff(t) < 0):
        raise TakeFormatError(f"{path}: timestamps must not decrease with the frame order", path=path)
    return out


def _opt_int(v: str | None) -> int | None:
    return None if v in ("", None) else int(v)


def _assign_triggers(
    frames: dict[str, list[ImportFrame]],
    stamps: dict[str, F64 | None],
    explicit: dict[str, list[int | None] | None],
    fps: float,
) -> None:
    """Sync sets: explicit trigger indices; else timestamps matched to the first camera's (nearest within half
    its frame period); else frame order."""
    cids = list(frames)
    ref = cids[0]
    t_ref = stamps[ref]
    period = float(np.median(np.diff(t_ref))) if t_ref is not None and len(t_ref) > 1 else 1.0 / fps
    for cid in cids:
        trig = explicit[cid]
        if trig is None:
            t = stamps[cid]
            if t is None or t_ref is None:
                trig = list(range(len(frames[cid])))
            else:
                match = associate_nearest(t, t_ref, period / 2)
                trig = [None if m < 0 else int(m) for m in match]
        frames[cid] = [replace(f, trigger_index=ti) for f, ti in zip(frames[cid], trig, strict=True)]


# -- TUM RGB-D -------------------------------------------------------------------------------------------
def _read_tum_list(path: Path, columns: int) -> list[list[str]]:
    if not path.exists():
        raise TakeFormatError(
            f"{path} is missing: a TUM RGB-D folder has rgb.txt, depth.txt, rgb/ and depth/", path=path
        )
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) < columns:
            raise TakeFormatError(f"{path}:{n}: expected {columns} columns, got {line!r}", path=path)
        rows.append(parts[:columns])
    return rows


def _find_intrinsics(src: Path, given: Path | str | None, extra_names: tuple[str, ...] = ()) -> Path:
    if given is not None:
        p = Path(given)
        if not p.exists():
            raise TakeFormatError(f"intrinsics file {p} does not exist", path=p)
        return p
    for name in (*extra_names, *INTRINSICS_NAMES):
        if (src / name).exists():
            return src / name
    raise TakeFormatError(
        f"{src} has no intrinsics ({', '.join(INTRINSICS_NAMES)}): pass --intrinsics FILE (rigcap "
        '{"colour": {"width", "height", "K", "dist"}} or Open3D PinholeCameraIntrinsic JSON)',
        path=src,
    )


def _tum_layout(
    src: Path, intrinsics: Path | str | None, max_dt_s: float, cid: str
) -> tuple[list[CameraStream], dict[str, list[ImportFrame]], dict[str, Any] | None]:
    rgb = _read_tum_list(src / "rgb.txt", 2)
    dep = _read_tum_list(src / "depth.txt", 2)
    ipath = _find_intrinsics(src, intrinsics)
    colour, _, _ = parse_intrinsics(read_json(ipath), ipath)
    depth = colour  # TUM's depth images are registered to the colour camera
    t_rgb = np.array([float(r[0]) for r in rgb])
    t_dep = np.array([float(r[0]) for r in dep])
    if np.any(np.diff(t_rgb) <= 0) or np.any(np.diff(t_dep) <= 0):
        raise TakeFormatError(f"{src}: rgb.txt and depth.txt must list increasing timestamps", path=src)
    match = associate_nearest(t_rgb, t_dep, max_dt_s)
    pairs = [(i, int(j)) for i, j in enumerate(match) if j >= 0]
    if not pairs:
        raise TakeFormatError(
            f"{src}: no colour frame has a depth frame within {max_dt_s} s: check the timestamps or raise "
            "--max-dt",
            path=src,
        )
    for i, j in pairs[:1] + pairs[-1:]:
        for rel in (rgb[i][1], dep[j][1]):
            if not (src / rel).exists():
                raise TakeFormatError(f"{src / rel} is listed but missing", path=src / rel)
    t0 = t_rgb[pairs[0][0]]
    size = (colour.width, colour.height)
    frames = [
        ImportFrame(
            sequence=k,
            trigger_index=k,
            t_s=float(t_rgb[i] - t0),
            colour=partial(read_colour_jpeg, src / rgb[i][1], size),
            depth=partial(read_depth_mm, src / dep[j][1], 1000.0 / TUM_DEPTH_UNITS_PER_M, size),
        )
        for k, (i, j) in enumerate(pairs)
    ]
    calib: dict[str, Any] = {"tum": {"t0_s": float(t0), "colour_depth_max_dt_s": max_dt_s}}
    gt_path = src / "groundtruth.txt"
    if gt_path.exists():
        traj = _tum_trajectory(gt_path, np.array([t_rgb[i] for i, _ in pairs]), max_dt_s)
        if traj is not None:
            calib["trajectories"] = {cid: traj}
    log.info("TUM %s: %d colour, %d depth, %d pairs", src, len(rgb), len(dep), len(pairs))
    cam = CameraStream(camera_id=cid, colour_encoding="jpeg", colour=colour, depth=depth)
    return [cam], {cid: frames}, calib


def _tum_trajectory(path: Path, t: F64, max_dt_s: float) -> dict[str, Any] | None:
    """Ground-truth poses at the frame times: linear in position, slerp in rotation, between ground-truth
    samples no more than ``max_dt_s`` from the frame; frames without such samples get no pose."""
    rows = _read_tum_list(path, 8)
    gt = np.array([[float(v) for v in r] for r in rows])
    gt = gt[np.argsort(gt[:, 0])]
    ts, xyz, quat = gt[:, 0], gt[:, 1:4], gt[:, 4:8]  # quaternion x y z w, camera -> world
    if len(ts) < 2:
        return None
    inside = (t >= ts[0]) & (t <= ts[-1])
    j = np.clip(np.searchsorted(ts, t), 1, len(ts) - 1)
    near = np.minimum(np.abs(t - ts[j - 1]), np.abs(t - ts[j])) <= max_dt_s
    ok = inside & near
    if not ok.any():
        log.warning("%s: no ground-truth pose within %s s of any frame", path, max_dt_s)
        return None
    rot = Slerp(ts, Rotation.from_quat(quat))(t[ok])
    pos = np.stack([np.interp(t[ok], ts, xyz[:, k]) for k in range(3)], axis=1)
    T = np.tile(np.eye(4), (int(ok.sum()), 1, 1))
    T[:, :3, :3] = rot.as_matrix()
    T[:, :3, 3] = pos
    return {"record": np.flatnonzero(ok).tolist(), "T_world_cam": T.tolist()}


# -- Open3D ----------------------------------------------------------------------------------------------
def _open3d_layout(
    src: Path, intrinsics: Path | str | None, fps: float, cid: str
) -> tuple[list[CameraStream], dict[str, list[ImportFrame]], dict[str, Any] | None]:
    config: dict[str, Any] = {}
    for name in ("config.json", "redwood.json"):
        if (src / name).exists():
            body = read_json(src / name)
            if isinstance(body, dict):
                config = body
            break
    colour_dir = next((src / n for n in ("color", "image", "rgb") if (src / n).is_dir()), None)
    if colour_dir is None or not (src / "depth").is_dir():
        raise TakeFormatError(
            f"{src} is not an Open3D RGBD dataset: expected color/ (or image/) and depth/ folders", path=src
        )
    given = intrinsics
    if given is None and config.get("path_intrinsic"):
        p = Path(config["path_intrinsic"])
        given = p if p.is_absolute() else src / p
    ipath = _find_intrinsics(src, given)
    colour, depth_i, _ = parse_intrinsics(read_json(ipath), ipath)
    depth: StreamIntrinsics = depth_i or colour
    scale = float(config.get("depth_scale", 1000.0))
    if scale <= 0:
        raise TakeFormatError(f"depth_scale must be positive, got {scale}")
    colour_files = list_images(colour_dir, COLOUR_EXTS)
    depth_files = list_images(src / "depth", (".png",))
    if len(colour_files) != len(depth_files) or not colour_files:
        raise TakeFormatError(
            f"{src}: {len(colour_files)} colour images in {colour_dir.name}/ but {len(depth_files)} depth images "
            "in depth/: Open3D pairs them by sorted order, so the counts must match",
            path=src,
        )
    size, dsize = (colour.width, colour.height), (depth.width, depth.height)
    frames = [
        ImportFrame(
            sequence=k,
            trigger_index=k,
            t_s=k / fps,
            colour=partial(read_colour_jpeg, cf, size),
            depth=partial(read_depth_mm, df, 1000.0 / scale, dsize),
        )
        for k, (cf, df) in enumerate(zip(colour_files, depth_files, strict=True))
    ]
    cam = CameraStream(camera_id=cid, colour_encoding="jpeg", colour=colour, depth=depth)
    return [cam], {cid: frames}, {"open3d": {"depth_scale": scale, "fps_assumed": fps}}
