"""The solver on synthetic sessions with exact ground truth: accuracy, noise figures, robustness, diagnostics."""

from __future__ import annotations

from dataclasses import replace
from functools import cache

import numpy as np
import pytest

from calibration.graph import DisconnectedGraphError, check_connected
from calibration.init import board_pose_candidates
from calibration.observations import Observation, ObservationSet
from calibration.quality import pose_errors
from calibration.solve import SolveError, SolveOptions, solve
from calibration.synthetic import SyntheticSession, board_trajectory, ring_rig, synthesize
from calibration.target_io import load_target
from calibration.targets import AprilGridTarget, CharucoTarget
from calibration.transforms import apply_T, invert_T, make_T
from calibration.worldframe import WorldFrameSpec
from tests.conftest import REPO

NOISE_PX = 0.3


def _target(name: str = "aprilgrid-6x6") -> AprilGridTarget | CharucoTarget:
    return load_target(REPO / "configs" / "targets" / f"{name}.yaml")


@cache
def _session(n_cams: int, n_views: int, seed: int = 0) -> SyntheticSession:
    target = _target()
    intr, poses = ring_rig(n_cams, heights_m=(1.3,) if n_cams == 4 else (0.9, 1.7))
    boards = board_trajectory(target, poses, n_views, seed=seed)
    return synthesize(target, intr, poses, boards, noise_px=NOISE_PX, seed=seed + 10)


def _medians(errors: dict[str, dict[str, float]]) -> tuple[float, float]:
    return (
        float(np.median([e["rotation_error_deg"] for e in errors.values()])),
        float(np.median([e["translation_error_mm"] for e in errors.values()])),
    )


def _check_accuracy(n_cams: int, n_views: int) -> None:
    s = _session(n_cams, n_views)
    result = solve(s.observations, _target())
    rot, trans = _medians(pose_errors(result.T_world_cam, s.T_world_cam))
    assert rot <= 0.05, rot
    assert trans <= 1.0, trans
    # 2-D Gaussian noise of sigma per axis: the point error's RMS is sigma * sqrt(2)
    expected = NOISE_PX * np.sqrt(2.0)
    for cid, stats in result.reprojection.items():
        assert abs(stats.rms_px - expected) <= 0.15 * expected, (cid, stats)
        assert stats.n_rejected <= 0.002 * stats.n_points  # 5 sigma: almost no true corner is rejected
    assert result.warnings == []
    assert result.board_distance_mm["all"]["rmse_mm"] < 2.0
    for cid, intr in result.intrinsics.items():
        assert abs(intr.fx - s.intrinsics[cid].fx) < 2.0
        assert abs(intr.cx - s.intrinsics[cid].cx) < 2.0


def test_four_cameras_with_0_3px_noise_meet_the_accuracy_claims() -> None:
    _check_accuracy(4, 360)


@pytest.mark.slow
def test_eight_cameras_with_0_3px_noise_meet_the_accuracy_claims() -> None:
    _check_accuracy(8, 240)


def test_gross_outliers_are_rejected_and_do_not_bias_the_solve() -> None:
    s = _session(4, 100)
    rng = np.random.default_rng(5)
    obs = []
    n_bad = 0
    for o in s.observations.observations:
        px = o.pixels.copy()
        if rng.random() < 0.3:  # a misdetected corner in 30 % of the views, 5-40 px off
            k = int(rng.integers(len(px)))
            px[k] += rng.uniform(5, 40, 2) * rng.choice([-1, 1], 2)
            n_bad += 1
        obs.append(replace(o, pixels=px))
    bad = ObservationSet(s.observations.camera_ids, s.observations.image_sizes, obs)
    result = solve(bad, _target())
    clean = solve(s.observations, _target())
    assert result.bundle.rejected >= n_bad
    rot, trans = _medians(pose_errors(result.T_world_cam, s.T_world_cam))
    rot0, trans0 = _medians(pose_errors(clean.T_world_cam, s.T_world_cam))
    assert rot <= rot0 + 0.01 and trans <= trans0 + 0.3
    assert result.overall()["rms_px"] < 1.1 * clean.overall()["rms_px"]


def test_disconnected_graph_is_reported_before_solving_naming_the_groups() -> None:
    s = _session(4, 160)
    # cam0 + cam1 and cam2 + cam3 never see the board in the same view
    half = max(o.view for o in s.observations.observations) // 2
    keep = []
    for o in s.observations.observations:
        first_half = o.view < half
        if first_half == (o.camera_id in ("cam0", "cam1")):
            keep.append(o)
    obs = ObservationSet(s.observations.camera_ids, s.observations.image_sizes, keep)
    with pytest.raises(DisconnectedGraphError) as info:
        check_connected(obs)
    assert info.value.groups == [["cam0", "cam1"], ["cam2", "cam3"]]
    assert "{cam0, cam1}; {cam2, cam3}" in str(info.value)
    assert "Hold the board where" in str(info.value)
    with pytest.raises(DisconnectedGraphError):
        solve(obs, _target())


def test_a_camera_that_never_saw_the_board_is_named() -> None:
    s = _session(4, 160)
    obs = s.observations.subset(lambda o: o.camera_id != "cam2")
    with pytest.raises(DisconnectedGraphError, match=r"cam2 \(0 views\).*drop it from the rig"):
        solve(obs, _target())


def test_unsynchronised_camera_makes_the_solve_say_which_camera() -> None:
    s = _session(4, 160)
    views = sorted({o.view for o in s.observations.observations})
    shift = {v: views[(i + 3) % len(views)] for i, v in enumerate(views)}
    # cam3's frames belong to other instants than their sync index says
    obs = [
        replace(o, view=shift[o.view]) if o.camera_id == "cam3" else o for o in s.observations.observations
    ]
    bad = ObservationSet(s.observations.camera_ids, s.observations.image_sizes, obs)
    with pytest.raises(SolveError, match=r"^cam3's corners disagree with the other cameras") as info:
        solve(bad, _target())
    assert "not from the same instants" in str(info.value)


def test_both_planar_pose_candidates_are_kept() -> None:
    target = _target()
    intr, _poses = ring_rig(1)
    # a small patch of the board far away, seen almost frontally: the two IPPE poses fit nearly equally
    T_cam_board = make_T(np.eye(3), [-0.05, -0.05, 6.0])
    ids = target.corner_ids[:8]
    px = intr["cam0"].project(apply_T(T_cam_board, target.board_points(ids)))
    px += np.random.default_rng(0).normal(0, 0.3, px.shape)
    cands = board_pose_candidates(intr["cam0"], Observation("cam0", 0, ids, px), target)
    assert len(cands.T_cam_board) == 2
    assert cands.ambiguous


def test_world_frame_from_a_board_lying_on_the_floor() -> None:
    s = _session(4, 160)
    target = _target()
    # add a view of the board lying face up on the floor, centred near the stage centre, rotated 30 degrees
    a = np.deg2rad(30.0)
    R_world_face = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    R_world_board = R_world_face @ target.R_board_face.T
    T_world_floor = make_T(R_world_board, [0.1, -0.2, 0.0] - R_world_board @ target.centre_m)
    floor = synthesize(target, s.intrinsics, s.T_world_cam, {9999: T_world_floor}, noise_px=NOISE_PX, seed=3)
    assert len({o.camera_id for o in floor.observations.observations}) >= 2
    obs = ObservationSet(
        s.observations.camera_ids,
        s.observations.image_sizes,
        s.observations.observations + floor.observations.observations,
    )
    result = solve(obs, target, SolveOptions(world=WorldFrameSpec(9999, origin="board")))
    assert "floor board" in result.world_from
    # expected: the world is the floor board's own frame (x, y on the floor, z up), origin at its corner
    T_floor_world = invert_T(T_world_floor @ make_T(target.R_board_face, np.zeros(3)))
    for cid, T in result.T_world_cam.items():
        expected = T_floor_world @ s.T_world_cam[cid]
        assert np.linalg.norm(T[:3, 3] - expected[:3, 3]) < 0.01
        assert np.rad2deg(np.arccos(np.clip((np.trace(T[:3, :3].T @ expected[:3, :3]) - 1) / 2, -1, 1))) < 0.2
        assert T[2, 3] > 0.5  # cameras above the floor, z up


@pytest.mark.parametrize(("model", "dist"), [("pinhole-radtan8", (-0.08, 0.02, 0.0005, -0.0003, 0.0, 0.01, 0.0, 0.0)),
                                             ("fisheye", (0.02, -0.01, 0.003, -0.001))])  # fmt: skip
def test_other_lens_models_solve(model: str, dist: tuple[float, ...]) -> None:
    target = _target()
    intr, poses = ring_rig(3, dist=dist, model=model, hfov_deg=90.0)
    boards = board_trajectory(target, poses, 90, seed=4)
    s = synthesize(target, intr, poses, boards, noise_px=NOISE_PX, seed=5)
    result = solve(s.observations, target, SolveOptions(model=model))  # type: ignore[arg-type]
    rot, trans = _medians(pose_errors(result.T_world_cam, s.T_world_cam))
    assert rot < 0.1 and trans < 3.0
    assert result.overall()["rms_px"] < 1.15 * NOISE_PX * np.sqrt(2)


def test_factory_intrinsics_start_and_fix_k3() -> None:
    s = _session(4, 160)
    factory = {c: replace(i, fx=i.fx * 1.02, fy=i.fy * 1.02) for c, i in s.intrinsics.items()}  # 2 % off
    result = solve(s.observations, _target(), SolveOptions(factory=factory, fix_k3=True))
    for cid, intr in result.intrinsics.items():
        assert intr.dist[4] == 0.0
        assert abs(intr.fx - s.intrinsics[cid].fx) < 2.0
        assert result.intrinsics_init[cid].source == "calibrated-from-factory"
    rot, trans = _medians(pose_errors(result.T_world_cam, s.T_world_cam))
    assert rot < 0.06 and trans < 2.0
