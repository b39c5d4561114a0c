"""Observations: which target corners each camera saw in each view (one view = one sync set), and where.

The solver's only input besides the target. Built from decoded images (``detect_views``: any iterable of
``(view, camera_id, image)``, e.g. a take's sync sets converted by the caller), from videos or image folders of
any cameras with a sync table (``from_videos``, ``from_image_folders``: caliscope's ``timestamps.csv`` layout,
``sync_index,cam_id,frame_index[,frame_time]``), or from a saved detection cache (``load``/``save``), so that
users of other systems can calibrate with it.
"""

from __future__ import annotations

import csv
import json
import logging
import re
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from calibration.detect import detect_target
from calibration.errors import CalibrationError
from calibration.targets import AprilGridTarget, CharucoTarget

log = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]
I32 = npt.NDArray[np.int32]
TargetT = AprilGridTarget | CharucoTarget

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov")


class InputError(CalibrationError):
    """Calibration input (folders, videos, sync table) cannot be read as given."""


@dataclass(frozen=True, slots=True)
class Observation:
    """The corners of the target one camera saw in one view."""

    camera_id: str
    view: int  # sync index: views with the same number were taken at the same instant
    corner_ids: I32  # (N,) ascending
    pixels: F64  # (N, 2) distorted pixel coordinates
    time_s: float = float("nan")  # the frame's capture time (s) from the sync table, when it has one

    def __len__(self) -> int:
        return int(self.corner_ids.shape[0])


@dataclass
class ObservationSet:
    """Every observation of one calibration session, with the cameras' image sizes."""

    camera_ids: list[str]
    image_sizes: dict[str, tuple[int, int]]  # camera -> (width, height)
    observations: list[Observation] = field(default_factory=list)

    def by_camera(self, camera_id: str) -> list[Observation]:
        return [o for o in self.observations if o.camera_id == camera_id]

    @property
    def views(self) -> list[int]:
        return sorted({o.view for o in self.observations})

    def counts(self) -> dict[str, int]:
        """Views with the target seen, per camera."""
        out = dict.fromkeys(self.camera_ids, 0)
        for o in self.observations:
            out[o.camera_id] += 1
        return out

    def subset(self, keep: Callable[[Observation], bool]) -> ObservationSet:
        return ObservationSet(
            list(self.camera_ids), dict(self.image_sizes), [o for o in self.observations if keep(o)]
        )

    def with_times(self, times: dict[tuple[str, int], float]) -> ObservationSet:
        """The same observations, each with its frame time from ``times`` ((camera, view) -> s; NaN if absent)."""
        timed = [replace(o, time_s=times.get((o.camera_id, o.view), float("nan"))) for o in self.observations]
        return ObservationSet(list(self.camera_ids), dict(self.image_sizes), timed)

    def to_json(self) -> dict[str, object]:
        return {
            "format_version": 1,
            "camera_ids": self.camera_ids,
            "image_sizes": {k: list(v) for k, v in self.image_sizes.items()},
            "observations": [
                {"camera_id": o.camera_id, "view": o.view, "corner_ids": o.corner_ids.tolist(),
                 "pixels": np.round(o.pixels, 4).tolist()}
                | ({"time_s": o.time_s} if np.isfinite(o.time_s) else {})
                for o in self.observations
            ],
        }  # fmt: skip

    @classmethod
    def from_json(cls, data: dict[str, object]) -> ObservationSet:
        try:
            sizes = {str(k): (int(v[0]), int(v[1])) for k, v in dict(data["image_sizes"]).items()}  # type: ignore[call-overload]
            obs = [
                Observation(
                    str(o["camera_id"]),
                    int(o["view"]),
                    np.asarray(o["corner_ids"], dtype=np.int32),
                    np.asarray(o["pixels"], dtype=np.float64).reshape(-1, 2),
                    float(o.get("time_s", float("nan"))),
                )
                for o in data["observations"]  # type: ignore[attr-defined]
            ]
            return cls([str(c) for c in data["camera_ids"]], sizes, obs)  # type: ignore[attr-defined]
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(
                f"detection cache is not a rigcap observation file ({e}): delete it and re-detect"
            ) from e

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(self.to_json()), encoding="utf-8")

    @classmethod
    def load(cls, path: Path) -> ObservationSet:
        try:
            return cls.from_json(json.loads(path.read_text(encoding="utf-8")))
        except (OSError, json.JSONDecodeError) as e:
            raise InputError(f"cannot read observations from {path}: {e}") from e


def detect_views(
    target: TargetT,
    frames: Iterable[tuple[int, str, npt.NDArray[np.uint8]]],
    *,
    camera_ids: list[str] | None = None,
    min_corners: int = 6,
    progress: Callable[[int], None] | None = None,
    on_detection: Callable[[int, str, int], None] | None = None,
) -> ObservationSet:
    """Detects ``target`` in every ``(view, camera_id, image)`` and keeps detections of >= ``min_corners``.

    Fewer corners than that cannot give a reliable board pose (a single tag has two planar poses that fit
    almost equally, see ANCHORS.md). ``on_detection(view, camera_id, n_corners)`` is called after each image,
    before the next one is taken from ``frames`` (e.g. to keep the depth map of views where the board was seen).
    """
    sizes: dict[str, tuple[int, int]] = {}
    seen: list[str] = list(camera_ids or [])
    obs: list[Observation] = []
    for n, (view, cid, image) in enumerate(frames, start=1):
        if cid not in sizes:
            sizes[cid] = (int(image.shape[1]), int(image.shape[0]))
            if cid not in seen:
                seen.append(cid)
        det = detect_target(target, image)
        if progress is not None:
            progress(n)
        if on_detection is not None:
            on_detection(int(view), cid, len(det))
        if len(det) >= min_corners:
            obs.append(Observation(cid, int(view), det.corner_ids, det.image_points_px))
        log.debug("view %d %s: %d corners", view, cid, len(det))
    missing = [c for c in seen if c not in sizes]
    if missing:
        raise InputError(f"no images at all for camera(s) {', '.join(missing)}: check the input folders")
    return ObservationSet(seen, sizes, obs)


# -- sync tables and files ----------------------------------------------------------------------------------
def read_sync_table(path: Path) -> dict[str, dict[int, int]]:
    """``sync_index,cam_id,frame_index[,...]`` CSV -> {camera id: {frame index: sync index}}."""
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            need = {"sync_index", "cam_id", "frame_index"}
            if reader.fieldnames is None or not need <= set(reader.fieldnames):
                raise InputError(
                    f"sync table {path} needs columns {sorted(need)}, has {reader.fieldnames}: "
                    "write one row per camera frame (sync_index,cam_id,frame_index)"
                )
            table: dict[str, dict[int, int]] = {}
            for i, row in enumerate(reader, start=2):
                try:
                    table.setdefault(str(row["cam_id"]).strip(), {})[int(row["frame_index"])] = int(
                        row["sync_index"]
                    )
                except ValueError as e:
                    raise InputError(
                        f"{path} line {i}: sync_index and frame_index must be integers ({e})"
                    ) from e
    except OSError as e:
        raise InputError(f"cannot read sync table {path}: {e}") from e
    if not table:
        raise InputError(f"sync table {path} has no rows")
    return table


def read_frame_times(path: Path) -> dict[tuple[str, int], float]:
    """The ``frame_time`` column of a sync table (s): {(camera id, sync index): time}; empty without one."""
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            if reader.fieldnames is None or "frame_time" not in reader.fieldnames:
                return {}
            out: dict[tuple[str, int], float] = {}
            for i, row in enumerate(reader, start=2):
                try:
                    out[(str(row["cam_id"]).strip(), int(row["sync_index"]))] = float(row["frame_time"])
                except ValueError as e:
                    raise InputError(f"{path} line {i}: frame_time must be a number of seconds ({e})") from e
    except OSError as e:
        raise InputError(f"cannot read sync table {path}: {e}") from e
    return out


def _camera_key(name: str, table: dict[str, dict[int, int]] | None) -> str:
    """A file/folder name to the camera id of the sync table (``cam_0`` -> ``0`` when the table says ``0``)."""
    if table is None or name in table:
        return name
    m = re.search(r"(\d+)$", name)
    if m and m.group(1) in table:
        return m.group(1)
    return name


def _check_table(cams: list[str], table: dict[str, dict[int, int]] | None, where: Path) -> None:
    if table is None:
        return
    unknown = [c for c in cams if c not in table]
    if unknown:
        raise InputError(
            f"camera(s) {', '.join(unknown)} in {where} are not in the sync table (cameras there: "
            f"{', '.join(sorted(table))}): name files cam_<id> after the table's cam_id"
        )


def iter_video_frames(
    folder: Path, table: dict[str, dict[int, int]] | None, *, every: int = 1
) -> Iterator[tuple[int, str, npt.NDArray[np.uint8]]]:
    """Frames of ``folder/*.mp4`` (one video per camera) as ``(sync index, camera, image)``.

    Without a table the frame index is the sync index (videos started together, no drops).
    """
    videos = sorted(p for p in folder.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES)
    if not videos:
        raise InputError(f"no videos ({', '.join(VIDEO_SUFFIXES)}) in {folder}")
    cams = [_camera_key(v.stem, table) for v in videos]
    _check_table(cams, table, folder)
    for video, cid in zip(videos, cams, strict=True):
        cap = cv2.VideoCapture(str(video))
        if not cap.isOpened():
            raise InputError(f"cannot open video {video}: is it a valid {video.suffix} file?")
        try:
            index = 0
            while True:
                ok, image = cap.read()
                if not ok:
                    break
                sync = index if table is None else table[cid].get(index)
                if sync is not None and sync % every == 0:
                    yield sync, cid, np.asarray(image, dtype=np.uint8)
                index += 1
        finally:
            cap.release()


def iter_image_folder_frames(
    folder: Path, table: dict[str, dict[int, int]] | None, *, every: int = 1
) -> Iterator[tuple[int, str, npt.NDArray[np.uint8]]]:
    """Images of ``folder/<camera>/*.png|jpg`` as ``(sync index, camera, image)``; frame index = sorted order."""
    subdirs = sorted(p for p in folder.iterdir() if p.is_dir())
    if not subdirs:
        raise InputError(f"{folder} has no camera subfolders: put each camera's images in <folder>/<camera>/")
    cams = [_camera_key(d.name, table) for d in subdirs]
    _check_table(cams, table, folder)
    for d, cid in zip(subdirs, cams, strict=True):
        images = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        for index, p in enumerate(images):
            sync = index if table is None else table[cid].get(index)
            if sync is None or sync % every:
                continue
            image = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if image is None:
                raise InputError(f"cannot read image {p}")
            yield sync, cid, np.asarray(image, dtype=np.uint8)


def find_sync_table(folder: Path) -> Path | None:
    for name in ("timestamps.csv", "sync.csv", "frame_time_history.csv"):
        if (folder / name).is_file():
            return folder / name
    return None


def from_folder(
    folder: Path,
    target: TargetT,
    *,
    sync_table: Path | None = None,
    every: int = 1,
    min_corners: int = 6,
) -> ObservationSet:
    """Observations from a folder of videos (one per camera) or of per-camera image subfolders."""
    if not folder.is_dir():
        raise InputError(
            f"{folder} is not a folder: pass a take, or a folder of videos or camera image folders"
        )
    table_path = sync_table or find_sync_table(folder)
    table = read_sync_table(table_path) if table_path is not None else None
    has_videos = any(p.suffix.lower() in VIDEO_SUFFIXES for p in folder.iterdir())
    frames = (
        iter_video_frames(folder, table, every=every)
        if has_videos
        else iter_image_folder_frames(folder, table, every=every)
    )
    obs = detect_views(target, frames, min_corners=min_corners)
    times = read_frame_times(table_path) if table_path is not None else {}
    return obs.with_times(times) if times else obs
