"""Takes out to other tools: image sequences, per-frame point clouds (PLY), COLMAP and nerfstudio.

See docs/import-export.md. Every exporter reads the take through :class:`capture.reader.Take` and picks
frames either by sync set (``sync_set=N``: the frames of trigger index N) or by a range of trigger indices
(``frames=(a, b)``: a <= trigger index < b).

Geometry comes from :class:`TakeGeometry`: the manifest's intrinsics and ``T_world_cam`` (plus, where an
importer stored them in ``manifest.calibration``, the depth -> colour transform and per-frame poses of moving
cameras), or the simulator's ground truth (:meth:`TakeGeometry.from_gt`). Colour frames are written as
stored (JPEG bytes, bit for bit); depth as 16-bit PNG in millimetres.
"""

from __future__ import annotations

import csv
import json
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import open3d as o3d

from calibration.errors import CalibrationError
from calibration.interchange import CameraView, nerfstudio_transforms, write_colmap
from capture.errors import TakeFormatError
from capture.geometry import (
    NO_CALIBRATION_HINT,
    RayCache,
    TakeGeometry,
    backproject,
    depth_in_colour,
    transform_points,
)
from capture.manifest import atomic_write_bytes
from capture.reader import Take
from capture.records import Frame

log = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]
FrameRange = tuple[int, int]

INTRINSICS_NAME = "intrinsics.json"
TIMESTAMPS_NAME = "timestamps.csv"
POSES_NAME = "poses.json"


# -- frame selection -------------------------------------------------------------------------------------
def _check_selection(sync_set: int | None, frames: FrameRange | None) -> None:
    if sync_set is not None and frames is not None:
        raise TakeFormatError("pass either a sync set or a frame range, not both")
    if frames is not None and frames[1] <= frames[0]:
        raise TakeFormatError(f"empty frame range {frames[0]}:{frames[1]}: the end must be after the start")


def select_sync_sets(
    take: Take, *, sync_set: int | None = None, frames: FrameRange | None = None, default_first: bool = False
) -> Iterator[dict[str, Frame]]:
    """The chosen sync sets ({camera: frame}) in trigger order: one (``sync_set``), a trigger range
    (``frames``), or all of them (the first only with ``default_first``)."""
    _check_selection(sync_set, frames)
    triggers = take.trigger_indices()
    if not triggers:
        raise TakeFormatError(f"take {take.manifest.take_id} has no sync sets (no frame has a trigger index)")
    if sync_set is None and frames is None and default_first:
        sync_set = triggers[0]
    if sync_set is not None:
        if sync_set not in set(triggers):
            raise TakeFormatError(
                f"sync set {sync_set} is not in take {take.manifest.take_id}: it has "
                f"{len(triggers)} sync sets, trigger indices {triggers[0]}..{triggers[-1]}"
            )
        yield take.sync_set(sync_set)
        return
    if frames is None:
        yield from take.sync_sets()  # every set: one sequential pass over the files
        return
    chosen = [ti for ti in triggers if frames[0] <= ti < frames[1]]
    if not chosen:
        raise TakeFormatError(
            f"no sync set of take {take.manifest.take_id} in trigger range {frames[0]}:{frames[1]}: "
            f"it has trigger indices {triggers[0]}..{triggers[-1]}"
        )
    for ti in chosen:  # random access through the index: only the chosen frames are read
        yield take.sync_set(ti)


def _colour_ext(frame: Frame) -> str:
    if frame.colour_format != "jpeg":
        raise TakeFormatError(
            f"{frame.camera_id}: colour is {frame.colour_format}; exporting needs JPEG colour frames "
            "(H.265 takes cannot be exported yet)"
        )
    return ".jpg"


def _png16(depth_mm: npt.NDArray[np.uint16]) -> bytes:
    ok, buf = cv2.imencode(".png", depth_mm)
    if not ok:
        raise TakeFormatError("OpenCV could not encode a 16-bit PNG")
    return bytes(buf.tobytes())


def _stem(frame: Frame) -> str:
    """File name stem: the frame's number in its camera's MCAP (unique even when a device reconnected and
    restarted its sequence numbers); the device's sequence and session go to timestamps.csv."""
    return f"{frame.record if frame.record >= 0 else frame.sequence:06d}"


# -- images ----------------------------------------------------------------------------------------------
def export_images(
    take: Take | Path | str,
    out: Path | str,
    *,
    sync_set: int | None = None,
    frames: FrameRange | None = None,
    cameras: list[str] | None = None,
) -> dict[str, Any]:
    """Writes the rigcap folder layout that :func:`capture.importers.import_folder` reads back::

        <out>/<camera>/intrinsics.json   colour and depth intrinsics, T_world_cam, T_colour_depth
        <out>/<camera>/colour/<frame>.jpg   as stored in the take (bit for bit); frame = number in the MCAP
        <out>/<camera>/depth/<frame>.png    16-bit PNG, millimetres, 0 = no depth
        <out>/<camera>/timestamps.csv    frame, timestamp_s (rig time), trigger_index, device_ts_s, sequence,
                                         session, has_depth
        <out>/<camera>/poses.json        per-frame T_world_cam (moving cameras only)

    Without a selection every frame is written (also frames without a trigger index). Returns a summary.
    """
    t = take if isinstance(take, Take) else Take.open(take)
    _check_selection(sync_set, frames)
    geo = TakeGeometry.from_take(t)
    out = Path(out)
    chosen = cameras or t.camera_ids
    unknown = sorted(set(chosen) - set(t.camera_ids))
    if unknown:
        raise TakeFormatError(f"no cameras {unknown} in take {t.manifest.take_id} (cameras: {t.camera_ids})")
    streams = {c.camera_id: c for c in t.cameras}
    rows: dict[str, list[list[Any]]] = {cid: [] for cid in chosen}
    poses: dict[str, dict[str, list[list[float]]]] = {cid: {} for cid in chosen}
    for cid in chosen:
        (out / cid / "colour").mkdir(parents=True, exist_ok=True)
    if sync_set is None and frames is None:  # everything, also frames without a trigger index
        source: Iterator[Frame] = (fr for cid in chosen for fr in t.frames(cid))
    else:
        sets = select_sync_sets(t, sync_set=sync_set, frames=frames)
        source = (s[cid] for s in sets for cid in chosen if cid in s)
    for fr in source:
        cid, cam_dir, stem = fr.camera_id, out / fr.camera_id, _stem(fr)
        (cam_dir / "colour" / f"{stem}{_colour_ext(fr)}").write_bytes(fr.colour_data)  # as stored
        if fr.depth_mm is not None:
            (cam_dir / "depth").mkdir(exist_ok=True)
            (cam_dir / "depth" / f"{stem}.png").write_bytes(_png16(fr.depth_mm))
        ti = fr.trigger_index
        rows[cid].append(
            [
                stem,
                repr(fr.rig_ts_s),
                "" if ti is None else ti,
                repr(fr.device_ts_s),
                fr.sequence,
                fr.session,
                int(fr.depth_mm is not None),
            ]
        )
        if cid in geo.trajectories and fr.record in geo.trajectories[cid]:
            poses[cid][stem] = geo.trajectories[cid][fr.record].tolist()
    counts: dict[str, int] = {}
    for cid in chosen:
        cam_dir = out / cid
        s = streams[cid]
        g = geo.cameras[cid]
        intr = {
            "camera_id": cid,
            "colour": s.colour.model_dump(mode="json"),
            "depth": None if s.depth is None else s.depth.model_dump(mode="json"),
            "T_world_cam": s.T_world_cam,
            "T_colour_depth": g.T_colour_depth.tolist(),
            "depth_unit": "mm",
            "device_id": s.device_id,
            "firmware": s.firmware,
        }
        atomic_write_bytes(cam_dir / INTRINSICS_NAME, json.dumps(intr, indent=2).encode() + b"\n")
        header = ["frame", "timestamp_s", "trigger_index", "device_ts_s", "sequence", "session", "has_depth"]
        _write_csv(cam_dir / TIMESTAMPS_NAME, header, rows[cid])
        if poses[cid]:
            atomic_write_bytes(cam_dir / POSES_NAME, json.dumps(poses[cid]).encode() + b"\n")
        counts[cid] = len(rows[cid])
    if not any(counts.values()):
        raise TakeFormatError(f"no frames of take {t.manifest.take_id} match the selection: nothing exported")
    log.info("exported %s frames of %s to %s", counts, t.manifest.take_id, out)
    return {"take": t.manifest.take_id, "out": str(out), "frames": counts}


def _write_csv(path: Path, header: list[str], rows: list[list[Any]]) -> None:
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    atomic_write_bytes(path, buf.getvalue().encode())


# -- point clouds ----------------------------------------------------------------------------------------


def _write_ply(path: Path, points: F64, rgb: npt.NDArray[np.uint8]) -> None:
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(points)
    pcd.colors = o3d.utility.Vector3dVector(rgb.astype(np.float64) / 255.0)
    if not o3d.io.write_point_cloud(path, pcd, write_ascii=False):
        raise TakeFormatError(f"Open3D could not write {path}: check the folder is writable", path=path)


def export_ply(
    take: Take | Path | str,
    out: Path | str,
    *,
    sync_set: int | None = None,
    frames: FrameRange | None = None,
    geometry: TakeGeometry | None = None,
    camera_frame: bool = False,
    stride: int = 1,
) -> dict[str, Any]:
    """One coloured point cloud per sync set, ``<out>/frame_<trigger>.ply``, all cameras merged in the world
    frame (binary PLY through Open3D, metres). With ``camera_frame=True`` it writes one cloud per camera and
    sync set, ``<out>/<camera>_<trigger>.ply``, in that camera's colour frame (no calibration needed).
    ``geometry`` defaults to the take's own (:meth:`TakeGeometry.from_take`). Returns a summary."""
    t = take if isinstance(take, Take) else Take.open(take)
    geo = geometry or TakeGeometry.from_take(t)
    if not camera_frame:
        geo.require_poses(t.camera_ids)
    no_depth = [c for c in t.camera_ids if geo.cameras[c].depth is None]
    if len(no_depth) == len(t.camera_ids):
        raise TakeFormatError(f"take {t.manifest.take_id} has no depth streams: no point cloud to export")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cache = RayCache()
    written: list[str] = []
    points_total = 0
    for sset in select_sync_sets(t, sync_set=sync_set, frames=frames):
        parts: list[tuple[F64, npt.NDArray[np.uint8]]] = []
        ti = next(iter(sset.values())).trigger_index
        for cid, fr in sorted(sset.items()):
            g = geo.cameras[cid]
            if g.depth is None or fr.depth_mm is None:
                continue
            pts, rgb = backproject(fr.depth_mm, g, fr.colour_bgr, rays=cache.rays(g.depth), stride=stride)
            if camera_frame:
                path = out / f"{cid}_{ti:06d}.ply"
                _write_ply(path, pts, rgb)
                written.append(str(path))
                points_total += len(pts)
                continue
            T = geo.T_world_cam(cid, fr.record)
            if T is None:
                raise TakeFormatError(f"{cid} frame {fr.sequence} has no pose: {NO_CALIBRATION_HINT}")
            parts.append((transform_points(T, pts), rgb))
        if not camera_frame and parts:
            path = out / f"frame_{ti:06d}.ply"
            pts_all = np.concatenate([p for p, _ in parts])
            _write_ply(path, pts_all, np.concatenate([c for _, c in parts]))
            written.append(str(path))
            points_total += len(pts_all)
    return {"take": t.manifest.take_id, "out": str(out), "files": written, "points": points_total,
            "geometry": geo.source}  # fmt: skip


# -- COLMAP and nerfstudio -------------------------------------------------------------------------------


def _views_for(
    take: Take, out: Path, geo: TakeGeometry, sync_set: int | None, frames: FrameRange | None, *, depth: bool
) -> tuple[list[CameraView], int]:
    """Writes the chosen sync sets' images under ``out/images`` (and depth under ``out/depth``) and returns
    one view per image; the second value counts depth images re-rendered into the colour camera because the
    take's depth is not aligned to colour."""
    geo.require_poses(take.camera_ids)
    views: list[CameraView] = []
    reprojected = 0
    for sset in select_sync_sets(take, sync_set=sync_set, frames=frames, default_first=True):
        for cid, fr in sorted(sset.items()):
            g = geo.cameras[cid]
            T = geo.T_world_cam(cid, fr.record)
            if T is None:
                raise TakeFormatError(f"{cid} frame {fr.sequence} has no pose: {NO_CALIBRATION_HINT}")
            ti = fr.trigger_index if fr.trigger_index is not None else fr.sequence
            name = f"{cid}/{ti:06d}{_colour_ext(fr)}"
            (out / "images" / cid).mkdir(parents=True, exist_ok=True)
            (out / "images" / name).write_bytes(fr.colour_data)
            depth_name = None
            if depth and fr.depth_mm is not None and g.depth is not None:
                depth_name = f"depth/{cid}/{ti:06d}.png"
                (out / "depth" / cid).mkdir(parents=True, exist_ok=True)
                if g.depth_aligned:
                    (out / depth_name).write_bytes(_png16(fr.depth_mm))
                else:
                    (out / depth_name).write_bytes(_png16(depth_in_colour(fr.depth_mm, g)))
                    reprojected += 1
            views.append(CameraView(name, g.colour, T, cid, depth_name))
    return views, reprojected


def export_colmap(
    take: Take | Path | str,
    out: Path | str,
    *,
    sync_set: int | None = None,
    frames: FrameRange | None = None,
    geometry: TakeGeometry | None = None,
    text: bool = False,
) -> dict[str, Any]:
    """A COLMAP project for the chosen sync sets (default: the first): ``<out>/images/<camera>/<trigger>.jpg``
    and the sparse model ``<out>/sparse/0/`` (cameras, images with known poses, no points) through
    :func:`calibration.interchange.write_colmap` (OPENCV camera model, one camera per rig camera)."""
    t = take if isinstance(take, Take) else Take.open(take)
    geo = geometry or TakeGeometry.from_take(t)
    out = Path(out)
    views, _ = _views_for(t, out, geo, sync_set, frames, depth=False)
    try:
        sparse = write_colmap(views, out / "sparse" / "0", text=text)
    except CalibrationError as e:
        raise TakeFormatError(f"cannot write the COLMAP model: {e}") from e
    return {"take": t.manifest.take_id, "out": str(out), "sparse": str(sparse), "images": len(views),
            "geometry": geo.source}  # fmt: skip


def export_nerfstudio(
    take: Take | Path | str,
    out: Path | str,
    *,
    sync_set: int | None = None,
    frames: FrameRange | None = None,
    geometry: TakeGeometry | None = None,
) -> dict[str, Any]:
    """A nerfstudio dataset for the chosen sync sets (default: the first): ``<out>/transforms.json`` (per-frame
    OPENCV intrinsics, camera -> world in OpenGL axes), ``<out>/images/...`` and ``<out>/depth/...`` (16-bit PNG,
    z-depth in millimetres, as ``depth_file_path``). Depth that is not aligned to colour (e.g. an Azure Kinect
    import) is re-rendered into the colour camera first (:func:`depth_in_colour`), and counted in the summary."""
    t = take if isinstance(take, Take) else Take.open(take)
    geo = geometry or TakeGeometry.from_take(t)
    out = Path(out)
    views, reprojected = _views_for(t, out, geo, sync_set, frames, depth=True)
    try:
        body = nerfstudio_transforms(views)
    except CalibrationError as e:
        raise TakeFormatError(f"cannot write transforms.json: {e}") from e
    atomic_write_bytes(out / "transforms.json", json.dumps(body, indent=2).encode() + b"\n")
    if reprojected:
        log.info("%d depth images re-rendered into their colour cameras (depth not aligned)", reprojected)
    return {"take": t.manifest.take_id, "out": str(out), "transforms": str(out / "transforms.json"),
            "images": len(views), "depth_images": sum(v.depth_name is not None for v in views),
            "depth_reprojected_to_colour": reprojected, "geometry": geo.source}  # fmt: skip
