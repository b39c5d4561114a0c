"""The real caliscope 4-webcam session: ChArUco videos + sync table, compared with that project's published result."""

from __future__ import annotations

import tomllib
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from calibration.init import frame_shifts
from calibration.models import Intrinsics
from calibration.observations import ObservationSet, from_folder
from calibration.quality import pose_errors
from calibration.solve import CalibrationResult, SolveOptions, solve
from calibration.target_io import load_target
from calibration.transforms import invert_T, make_T
from tests.conftest import REPO, real_data_dir

DATA = real_data_dir()
SESSION = None if DATA is None else DATA / "caliscope-charuco-4cam"
pytestmark = pytest.mark.skipif(SESSION is None, reason="shared real data not present")
TARGET = REPO / "configs" / "targets" / "caliscope-charuco.yaml"


@cache
def _observations() -> ObservationSet:
    assert SESSION is not None
    return from_folder(SESSION / "calibration" / "extrinsic", load_target(TARGET))


def _published() -> tuple[dict[str, Intrinsics], dict[str, np.ndarray], dict[str, float]]:
    assert SESSION is not None
    cams = tomllib.loads((SESSION / "camera_array.toml").read_text())["cameras"]
    intr = {
        c: Intrinsics.from_K("pinhole-radtan", v["size"][0], v["size"][1], v["matrix"], v["distortions"])
        for c, v in cams.items()
    }
    # caliscope stores world -> camera (x_cam = R X + t)
    T_world_cam = {c: invert_T(make_T(np.array(v["rotation"]), v["translation"])) for c, v in cams.items()}
    return intr, T_world_cam, {c: float(v["error"]) for c, v in cams.items()}


def test_videos_and_sync_table_become_observations() -> None:
    obs = _observations()
    assert obs.camera_ids == ["0", "1", "2", "3"]  # cam_0.mp4 ... named after the table's cam_id
    assert all(size == (1280, 720) for size in obs.image_sizes.values())
    counts = obs.counts()
    assert min(counts.values()) >= 25, counts  # the inverted board is found in many frames of each camera
    assert max(len(o) for o in obs.observations) == 12  # all 12 inner corners of the 4x5 board


def test_extrinsics_agree_with_caliscope_given_its_intrinsics() -> None:
    """With caliscope's intrinsics held (as a device's factory calibration would be), our extrinsics from the same
    frames agree with its published camera poses (after a rigid alignment: its world origin is a board pose)."""
    intr, T_world_cam, _errors = _published()
    result = solve(  # like caliscope: the sync table's sets taken as simultaneous (no clock offsets)
        _observations(),
        load_target(TARGET),
        SolveOptions(fixed_intrinsics=intr, optimise_intrinsics=False),
    )
    errs = _print_comparison("caliscope's intrinsics held, no clock offsets", result)
    rot = [e["rotation_error_deg"] for e in errs.values()]
    trans = [e["translation_error_mm"] for e in errs.values()]
    assert max(rot) < 0.6, errs
    assert max(trans) < 12.0, errs
    assert float(np.median(trans)) < 7.0, errs
    # relative pose cam0 -> cam2 directly (no alignment): baseline length within 1 %
    base = np.linalg.norm(result.T_world_cam["2"][:3, 3] - result.T_world_cam["0"][:3, 3])
    base_ref = np.linalg.norm(T_world_cam["2"][:3, 3] - T_world_cam["0"][:3, 3])
    assert abs(base - base_ref) < 0.01 * base_ref
    for cid, stats in result.reprojection.items():
        assert stats.rms_px < 1.5, (cid, stats)  # caliscope reports 0.33-0.54 px on its own intrinsic session
    assert result.board_distance_mm["all"]["median_abs_mm"] < 1.0


@cache
def _full_solve() -> CalibrationResult:
    intr, _T, _e = _published()
    return solve(
        _observations(),
        load_target(TARGET),
        SolveOptions(factory=intr, time_offsets=True, fix_frame_shifts=True, frame_jitter_ms=5.0),
    )


def _print_comparison(title: str, result: CalibrationResult) -> dict[str, dict[str, float]]:
    _intr, T_world_cam, errors = _published()
    errs = pose_errors(result.T_world_cam, T_world_cam)
    print(f"\n{title}: camera, RMS ours / caliscope's (px), rejected, clock offset (ms), pose vs published")
    for c in result.camera_ids:
        s = result.reprojection[c]
        off = 1000.0 * result.time_offsets_s.get(c, 0.0)
        print(f"  cam {c}: {s.rms_px:.3f} / {errors[c]:.3f}  rejected {s.n_rejected:3d}  offset {off:6.1f}  "
              f"rot {errs[c]['rotation_error_deg']:.2f} deg  trans {errs[c]['translation_error_mm']:.1f} mm")  # fmt: skip
    return errs


def test_camera_1_is_one_sync_set_late_in_the_table() -> None:
    """Board poses of camera 1 agree with the others' far better when its frame of sync set v is put in v - 1."""
    intr, _T, _e = _published()
    scores = frame_shifts(_observations(), intr, load_target(TARGET))
    print("\nrotation disagreement (deg) per camera at shifts -1, 0, +1:", scores)
    assert min(scores["1"], key=lambda s: scores["1"][s][0]) == -1
    assert scores["1"][-1][0] * 2.0 < scores["1"][0][0], scores["1"]
    for c in ("0", "2", "3"):
        assert min(scores[c], key=lambda s: scores[c][s][0]) == 0, (c, scores[c])


def test_full_solve_from_factory_intrinsics_with_clock_offsets() -> None:
    """Intrinsics optimised from caliscope's as a prior (a device's factory calibration), camera 1 moved to the
    sync sets it belongs to, each camera's clock offset estimated from the frame times and each frame's own time
    correction (5 ms prior: the webcams stamp frames on arrival). caliscope's published errors are its
    single-camera intrinsic-stage RMS (cv2.calibrateCamera, a free board pose per frame, on another recording);
    the issue's bound is published + 0.1 px per camera (docs/calibration.md, Real data)."""
    result = _full_solve()
    errs = _print_comparison("full solve", result)
    _intr, _T, published = _published()
    rms = {c: s.rms_px for c, s in result.reprojection.items()}
    print("warnings:", result.warnings)
    assert len(result.warnings) == 1 and result.warnings[0].startswith("1: its frames are 1 sync set(s) late")
    for c in rms:  # measured 0.366 / 0.406 / 0.442 / 0.407 px (goals 0.641 / 0.501 / 0.466 / 0.429)
        assert rms[c] <= published[c] + 0.1, (c, rms, published)
    assert max(e["rotation_error_deg"] for e in errs.values()) < 1.5, errs
    assert max(e["translation_error_mm"] for e in errs.values()) < 12.0, errs
    assert result.board_distance_mm["all"]["median_abs_mm"] < 0.25
    for c in ("1", "2", "3"):  # webcams stamp frames on arrival: tens of ms of latency between them
        assert 0.015 < result.time_offsets_s[c] < 0.05, result.time_offsets_s
    # the per-frame corrections are a few ms (they would be ~0 on hardware-triggered cameras)
    jitter = np.array(list(result.bundle.frame_jitter_s.values()))
    assert 0.001 < float(np.std(jitter)) < 0.008, np.std(jitter)


def test_sync_table_errors_say_what_to_do(tmp_path: Path) -> None:
    from calibration.observations import InputError, read_sync_table

    bad = tmp_path / "timestamps.csv"
    bad.write_text("index,cam,frame\n1,0,1\n")
    with pytest.raises(InputError, match="needs columns"):
        read_sync_table(bad)
    bad.write_text("sync_index,cam_id,frame_index\nx,0,1\n")
    with pytest.raises(InputError, match="line 2"):
        read_sync_table(bad)


def test_image_folders_with_the_same_sync_table_give_the_same_observations(tmp_path: Path) -> None:
    """Per-camera image folders (frame index = sorted order) read through the same sync table as the videos."""
    import cv2

    assert SESSION is not None
    videos = SESSION / "calibration" / "extrinsic"
    for cam in range(4):
        folder = tmp_path / f"cam_{cam}"
        folder.mkdir()
        cap = cv2.VideoCapture(str(videos / f"cam_{cam}.mp4"))
        for i in range(76):  # the board appears from sync set 64 on
            ok, image = cap.read()
            assert ok
            name = folder / f"{i:04d}.png"
            if i % 4 == 0:
                cv2.imwrite(str(name), image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
            else:  # never opened with every=4: only its place in the sorted order counts
                name.write_bytes(b"")
        cap.release()
    obs = from_folder(tmp_path, load_target(TARGET), sync_table=videos / "timestamps.csv", every=4)
    ref = {(o.camera_id, o.view): o for o in _observations().observations}
    assert len(obs.observations) >= 6
    for o in obs.observations:
        r = ref[(o.camera_id, o.view)]
        np.testing.assert_array_equal(o.corner_ids, r.corner_ids)
        np.testing.assert_allclose(o.pixels, r.pixels, atol=1e-6)
