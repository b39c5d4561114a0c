"""The calibration wizard's coverage model and the drift check, on synthetic views with exact ground truth."""

from __future__ import annotations

import json
from collections.abc import Iterable
from functools import cache

import numpy as np
import numpy.typing as npt
import pytest

from calibration.coverage import (
    CoverageCriteria,
    CoverageModel,
    ViewDecision,
    board_pose,
)
from calibration.drift import check_calibration
from calibration.errors import CalibrationError
from calibration.models import Intrinsics
from calibration.observations import Observation
from calibration.quality import pose_errors
from calibration.solve import solve
from calibration.synthetic import synthesize
from calibration.target_io import load_target
from calibration.targets import AprilGridTarget, CharucoTarget
from calibration.transforms import apply_T, look_at_T_world_cam, make_T, rotation_about
from tests.conftest import REPO

W, H = 1280, 800
F = 0.5 * W / np.tan(np.deg2rad(40.0))
NOISE_PX = 0.3
F64 = npt.NDArray[np.float64]


@cache
def _target() -> AprilGridTarget | CharucoTarget:
    return load_target(REPO / "configs" / "targets" / "aprilgrid-6x6.yaml")


def _intr(i: int = 0) -> Intrinsics:
    dist = (-0.08, 0.02, 0.0005, -0.0003, 0.0)
    return Intrinsics.from_params("pinhole-radtan", W, H, [F * (1 + 0.01 * i), F * (1 + 0.01 * i),
                                  (W - 1) / 2 + 3 * i, (H - 1) / 2 - 2 * i, *dist])  # fmt: skip


def face_pose(
    intr: Intrinsics, u: float, v: float, dist_m: float, tilt_h: float = 0.0, tilt_v: float = 0.0
) -> F64:
    """T_cam_board: board centre on the ray through pixel (u, v) at ``dist_m``, face turned by the tilts.

    tilt_h > 0 turns the face toward the image's right, tilt_v > 0 toward the image's top (the convention of
    ``calibration.coverage``), built independently of it.
    """
    t = _target()
    ray = np.array([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, 1.0])
    centre = dist_m * ray / np.linalg.norm(ray)
    R_face0 = np.diag([1.0, -1.0, -1.0])  # face x = image right, face y = image up, face z = toward camera
    R_tilt = rotation_about((0, 1, 0), -np.deg2rad(tilt_h)) @ rotation_about((1, 0, 0), -np.deg2rad(tilt_v))
    R_cam_board = R_tilt @ R_face0 @ t.R_board_face.T
    return make_T(R_cam_board, centre - R_cam_board @ t.centre_m)


def project(
    intr: Intrinsics, T_cam_board: F64, cid: str, view: int, rng: np.random.Generator, shift_px: float = 0.0
) -> Observation:
    t = _target()
    px = intr.project(apply_T(T_cam_board, t.corner_points_m))
    inside = (px[:, 0] >= 2) & (px[:, 1] >= 2) & (px[:, 0] <= W - 3) & (px[:, 1] <= H - 3)
    noisy = px[inside] + rng.normal(0.0, NOISE_PX, (int(inside.sum()), 2)) + shift_px
    return Observation(cid, view, t.corner_ids[inside].astype(np.int32), noisy)


class Operator:
    """Offers each pose twice (the board held still for two frames), as the daemon would at a reduced rate."""

    def __init__(self, model: CoverageModel, intr: dict[str, Intrinsics], seed: int = 0) -> None:
        self.model, self.intr = model, intr
        self.rng = np.random.default_rng(seed)
        self.view, self.t = 0, 0.0

    def offer(self, poses: dict[str, F64], shift_px: float = 0.0) -> ViewDecision:
        det = {c: project(self.intr[c], T, c, self.view, self.rng, shift_px) for c, T in poses.items()}
        d = self.model.offer(self.view, det, t_s=self.t)
        self.view += 1
        self.t += 0.25
        return d

    def hold(self, poses: dict[str, F64]) -> ViewDecision:
        first = self.offer(poses)
        assert not first.accepted
        return self.offer(poses)


def _grid_poses(
    intr: Intrinsics,
    us: Iterable[float],
    vs: Iterable[float],
    dists: Iterable[float],
    tilts: list[tuple[float, float]],
) -> list[F64]:
    out = []
    k = 0
    for d in dists:
        for u in us:
            for v in vs:
                th, tv = tilts[k % len(tilts)]
                out.append(face_pose(intr, u * W, v * H, d, th, tv))
                k += 1
    return out


TILT_CYCLE = [(0.0, 0.0), (30.0, 0.0), (-30.0, 0.0), (0.0, 30.0), (0.0, -30.0)]


# -- (1) a full session drives progress to enough and solves to the truth -----------------------------------------
def test_held_still_varied_poses_reach_enough_and_solve_to_ground_truth() -> None:
    target = _target()
    intr = {f"cam{i}": _intr(i) for i in range(3)}
    T_wc = {
        c: look_at_T_world_cam((2.4 * np.sin(a), -2.4 * np.cos(a), 1.3), (0.0, 0.0, 1.2))
        for c, a in zip(intr, np.deg2rad([-40.0, 0.0, 40.0]), strict=True)
    }
    boards: dict[int, F64] = {}
    for c in intr:
        for T_cb in _grid_poses(intr[c], (0.15, 0.5, 0.85), (0.15, 0.5, 0.85), (1.0, 1.9), TILT_CYCLE):
            boards[len(boards)] = T_wc[c] @ T_cb
    a = synthesize(target, intr, T_wc, boards, noise_px=NOISE_PX, seed=1)
    b = synthesize(target, intr, T_wc, boards, noise_px=NOISE_PX, seed=2)
    by_view_a = {v: {o.camera_id: o for o in a.observations.observations if o.view == v} for v in boards}
    by_view_b = {v: {o.camera_id: o for o in b.observations.observations if o.view == v} for v in boards}
    model = CoverageModel(list(intr), {c: (W, H) for c in intr}, target, CoverageCriteria.for_mode("full"))
    fractions = []
    for v in boards:
        first = model.offer(2 * v, by_view_a[v], t_s=v * 2.0)
        assert first.reason == "settling"
        second = {c: Observation(c, 2 * v + 1, o.corner_ids, o.pixels) for c, o in by_view_b[v].items()}
        assert model.offer(2 * v + 1, second, t_s=v * 2.0 + 0.25).accepted
        fractions.append(model.progress().fraction)
    p = model.progress()
    assert p.enough, p.instructions
    assert fractions[5] < 0.6 < fractions[-1] == 1.0
    assert all(cc.enough and cc.n_views >= 20 for cc in p.cameras.values())
    assert len(p.groups) == 1
    result = solve(model.observations(), target)
    errors = pose_errors(result.T_world_cam, T_wc)
    assert max(e["rotation_error_deg"] for e in errors.values()) < 0.05, errors
    assert max(e["translation_error_mm"] for e in errors.values()) < 2.0, errors
    for c, est in result.intrinsics.items():
        assert abs(est.fx - intr[c].fx) < 2.0 and abs(est.cx - intr[c].cx) < 2.0


# -- (2) selection: not new, moving, too few corners, settling ------------------------------------------------------
def test_same_pose_is_not_new_and_a_moving_board_is_rejected() -> None:
    intr = {"cam0": _intr()}
    model = CoverageModel(
        ["cam0"], {"cam0": (W, H)}, _target(), CoverageCriteria.for_mode("intrinsics"), intr
    )
    op = Operator(model, intr)
    A = {"cam0": face_pose(intr["cam0"], 500, 400, 1.2, 10, 0)}
    B = {"cam0": face_pose(intr["cam0"], 800, 300, 1.6, -20, 10)}
    assert op.offer(A).reason == "settling"
    assert op.offer(A).accepted
    again = op.offer(A)
    assert (again.accepted, again.reason) == (False, "not_new")
    assert op.offer(B).reason == "moving"  # from A to B between two frames
    assert op.offer(B).accepted  # B held still: a new pose
    moved = op.offer(B, shift_px=5.0)
    assert moved.reason == "moving" and "cam0" in moved.detail
    op.t += 5.0  # a long gap: stillness cannot be judged from a stale frame
    assert op.offer(B).reason == "settling"
    few = Observation("cam0", 999, np.arange(5, dtype=np.int32), np.full((5, 2), 100.0))
    assert model.offer(999, {"cam0": few}, t_s=op.t).reason == "too_few_corners"
    assert model.offer(1000, {}, t_s=op.t).reason == "no_board"
    counts = model.to_json()["counts"]
    assert counts == {
        "offered": 9,
        "accepted": 2,
        "rejected": {"settling": 2, "not_new": 1, "moving": 2, "too_few_corners": 1, "no_board": 1},
    }
    assert len(model.observations().observations) == 2
    with pytest.raises(CalibrationError, match="not in this session"):
        model.offer(2000, {"cam9": few}, t_s=op.t)


def test_extrinsics_mode_needs_intrinsics() -> None:
    with pytest.raises(CalibrationError, match="full calibration"):
        CoverageModel(["cam0"], {"cam0": (W, H)}, _target(), CoverageCriteria.for_mode("extrinsics"))


# -- (3) a camera that never sees the board; (4) camera groups without shared views ------------------------------
def _shared_sequence(intr: Intrinsics, n: int) -> list[F64]:
    return _grid_poses(intr, (0.2, 0.5, 0.8), (0.25, 0.75), (1.0, 1.8), TILT_CYCLE)[:n]


def test_camera_that_never_sees_the_board_is_named_first() -> None:
    intr = {f"cam{i}": _intr(i) for i in range(3)}
    model = CoverageModel(
        list(intr), {c: (W, H) for c in intr}, _target(), CoverageCriteria.for_mode("extrinsics"), intr
    )
    op = Operator(model, intr)
    for T in _shared_sequence(intr["cam0"], 8):
        assert op.hold({"cam0": T, "cam1": T}).accepted
    p = model.progress()
    assert not p.enough
    assert p.cameras["cam0"].enough and p.cameras["cam1"].enough and not p.cameras["cam2"].enough
    assert p.instructions[0] == "cam2 has not seen the board yet: is it covered or pointed away?"
    assert p.groups == [["cam0", "cam1"], ["cam2"]]
    corner = Observation("cam2", 500, np.arange(4, dtype=np.int32), np.full((4, 2), 10.0))
    assert model.offer(500, {"cam2": corner}, t_s=op.t).reason == "too_few_corners"
    assert model.progress().instructions[0] == (
        "cam2 has seen the board only partly (fewer than 8 corners): bring the whole board into its view"
    )


def test_disconnected_groups_get_a_pair_instruction_naming_them() -> None:
    intr = {f"cam{i}": _intr(i) for i in range(4)}
    model = CoverageModel(
        list(intr), {c: (W, H) for c in intr}, _target(), CoverageCriteria.for_mode("extrinsics"), intr
    )
    op = Operator(model, intr)
    for T in _shared_sequence(intr["cam0"], 8):
        assert op.hold({"cam0": T, "cam1": T}).accepted
        assert op.hold({"cam2": T, "cam3": T}).accepted
    p = model.progress()
    assert not p.enough and p.groups == [["cam0", "cam1"], ["cam2", "cam3"]]
    assert all(cc.enough for cc in p.cameras.values())
    assert p.instructions == ["cam1 and cam2 share no views yet: hold the board where both see it"]
    links = _grid_poses(intr["cam1"], (0.3, 0.7), (0.3, 0.7), (1.3,), [(15.0, 15.0)])
    for T in links[:2]:
        assert op.hold({"cam1": T, "cam2": T}).accepted  # adds a needed link (cells alike in both)
    assert "cam1 and cam2 share 2 of 5 views needed" in model.progress().instructions[0]
    for T in _grid_poses(intr["cam1"], (0.2, 0.8), (0.5,), (1.0, 1.6), [(-15.0, 5.0)]):
        assert op.hold({"cam1": T, "cam2": T}).accepted
    p = model.progress()
    assert p.enough and p.fraction == 1.0 and len(p.groups) == 1
    assert model.covisibility()[("cam1", "cam2")] == 6
    assert p.instructions == [
        "coverage is enough: solve now, or keep adding views to improve it",
        "cam0 is linked only to cam1: also hold the board where cam0 and another camera both see it "
        "(a second link makes its pose more reliable)",
        "cam3 is linked only to cam2: also hold the board where cam3 and another camera both see it "
        "(a second link makes its pose more reliable)",
    ]


# -- (5) instructions from what is missing ----------------------------------------------------------------------
def _single(poses: list[F64]) -> tuple[CoverageModel, list[str]]:
    intr = {"cam0": _intr()}
    model = CoverageModel(
        ["cam0"], {"cam0": (W, H)}, _target(), CoverageCriteria.for_mode("intrinsics"), intr
    )
    op = Operator(model, intr)
    for T in poses:
        op.hold({"cam0": T})
    return model, model.progress().instructions


def test_boards_in_the_left_half_ask_for_the_right_side() -> None:
    poses = _grid_poses(_intr(), (0.1, 0.2, 0.3), (0.15, 0.5, 0.85), (2.0, 2.4), TILT_CYCLE)
    model, instr = _single(poses)
    assert np.all(model.coverage_grid("cam0")[:, 4:] == 0.0) and model.coverage_grid("cam0")[:, :3].all()
    assert instr[0].startswith(
        "cam0: move the board toward the right side of its image and bring the board closer"
    )


def test_only_far_boards_ask_to_come_closer() -> None:
    steps = np.linspace(0.1, 0.9, 5)
    model, instr = _single(_grid_poses(_intr(), steps, steps, (3.2,), TILT_CYCLE))
    cc = model.progress().cameras["cam0"]
    assert cc.components["cells"] == 1.0 and cc.components["tilt"] == 1.0 and cc.n_views >= 20
    assert instr == ["cam0: bring the board closer"]
    assert any("no near view" in r for r in cc.missing())


@pytest.mark.parametrize(
    ("tilts", "lacking", "index", "sign"),
    [
        ([(30.0, 30.0), (30.0, -30.0)], "left", 0, 1.0),
        ([(-30.0, 30.0), (-30.0, -30.0)], "right", 0, -1.0),
        ([(30.0, 30.0), (-30.0, 30.0)], "down", 1, 1.0),
        ([(30.0, -30.0), (-30.0, -30.0)], "up", 1, -1.0),
    ],
)
def test_tilt_instruction_signs(
    tilts: list[tuple[float, float]], lacking: str, index: int, sign: float
) -> None:
    poses = _grid_poses(_intr(), (0.2, 0.5, 0.8), (0.2, 0.5, 0.8), (0.9, 1.3, 1.7), tilts)
    model, instr = _single(poses)
    cc = model.progress().cameras["cam0"]
    measured = np.array(cc.tilts_deg)[:, index] * sign
    # face_pose turns about x, then y: tilt_h is 30 deg, tilt_v (the normal's angle in the y-z plane) is
    # atan(tan 30 / cos 30) = 33.7 deg
    assert np.all(np.abs(measured - (30.0 if index == 0 else 33.7)) < 1.0), measured
    assert instr == [
        f"cam0: tilt it {lacking} (its {_edge(lacking)} edge, as the camera sees it, farther away)"
    ]


def _edge(direction: str) -> str:
    return {"left": "left", "right": "right", "up": "top", "down": "bottom"}[direction]


@pytest.mark.parametrize(("tilt_h", "tilt_v"), [(30.0, 0.0), (-30.0, 0.0), (0.0, 30.0), (0.0, -30.0)])
def test_tilt_convention_matches_the_board_geometry(tilt_h: float, tilt_v: float) -> None:
    """tilt_h > 0: the right edge (larger u) is farther; tilt_v > 0: the top edge (smaller v) is farther."""
    intr, target = _intr(), _target()
    T = face_pose(intr, 640, 400, 1.5, tilt_h, tilt_v)
    pc = apply_T(T, target.corner_points_m)
    px = intr.project(pc)
    along = px[:, 0] * np.sign(tilt_h) if tilt_h else -px[:, 1] * np.sign(tilt_v)
    assert np.corrcoef(along, pc[:, 2])[0, 1] > 0.95
    obs = project(intr, T, "cam0", 0, np.random.default_rng(0))
    pose = board_pose(intr, obs, target)
    assert pose is not None and not pose.ambiguous
    assert abs(pose.tilt_h_deg - tilt_h) < 2.0 and abs(pose.tilt_v_deg - tilt_v) < 2.0
    assert abs(pose.distance_m - 1.5) < 0.02


# -- (6) drift check -----------------------------------------------------------------------------------------------
@cache
def _check_views() -> tuple[dict[str, Intrinsics], dict[str, F64], list[dict[str, Observation]]]:
    target = _target()
    intr = {f"cam{i}": _intr(i) for i in range(4)}
    T_wc = {
        c: look_at_T_world_cam((2.4 * np.sin(a), -2.4 * np.cos(a), 1.4), (0.0, 0.0, 1.2))
        for c, a in zip(intr, np.deg2rad([-45.0, -15.0, 15.0, 45.0]), strict=True)
    }
    rng = np.random.default_rng(3)
    boards = {}
    for v in range(8):
        centre = np.array([0.0, 0.0, 1.2]) + rng.uniform(-0.25, 0.25, 3)
        normal = np.array([0.0, -1.0, 0.0])  # toward the cameras' arc
        axis = np.cross(normal, rng.normal(size=3))
        normal = rotation_about(axis, np.deg2rad(rng.uniform(0, 20))) @ normal
        x = np.cross((0.0, 0.0, 1.0), normal)
        x /= np.linalg.norm(x)
        R_world_board = np.stack([x, np.cross(normal, x), normal], axis=1) @ target.R_board_face.T
        boards[v] = make_T(R_world_board, centre - R_world_board @ target.centre_m)
    s = synthesize(target, intr, T_wc, boards, noise_px=NOISE_PX, seed=4)
    views = [{o.camera_id: o for o in s.observations.observations if o.view == v} for v in boards]
    assert all(len(v) == 4 for v in views)
    return intr, T_wc, views


def test_check_calibration_true_calibration_shows_the_noise() -> None:
    intr, T_wc, views = _check_views()
    r = check_calibration(intr, T_wc, _target(), views)
    assert r.drifted == [] and r.unchecked == [] and r.n_views == 8
    for c in r.cameras.values():
        assert abs(c.rms_px - NOISE_PX * np.sqrt(2.0)) < 0.1, c
        assert c.rotation_deg < 0.3 and not c.drifted
    assert r.verdict.startswith("ok: 4 cameras")


def test_check_calibration_flags_the_camera_that_moved() -> None:
    intr, T_wc, views = _check_views()
    bumped = dict(T_wc)
    bumped["cam2"] = T_wc["cam2"] @ make_T(rotation_about((0.0, 1.0, 0.0), np.deg2rad(1.0)), np.zeros(3))
    r = check_calibration(intr, bumped, _target(), views)
    assert r.drifted == ["cam2"], r.verdict
    assert r.cameras["cam2"].rms_px > 5.0
    assert 0.8 < r.cameras["cam2"].rotation_deg < 1.2
    assert all(r.cameras[c].rms_px < 0.6 for c in ("cam0", "cam1", "cam3"))
    assert "cam2" in r.verdict and r.verdict.startswith("drift")
    # thresholds: twice the calibration's own RMS (at least 0.5 px), or the one given
    own = check_calibration(intr, T_wc, _target(), views, calibration_rms_px={"cam1": 0.4, "cam2": 0.1})
    assert [own.cameras[c].threshold_px for c in intr] == [1.0, 0.8, 0.5, 1.0] and own.drifted == []
    strict = check_calibration(intr, T_wc, _target(), views, threshold_px=0.3)
    assert strict.drifted == list(intr)  # the injected noise alone (0.42 px RMS) is above 0.3 px
    assert json.loads(json.dumps(r.to_json(), allow_nan=False)) == r.to_json()


# -- (7) the JSON snapshot ------------------------------------------------------------------------------------------
def test_to_json_round_trips() -> None:
    intr = {f"cam{i}": _intr(i) for i in range(2)}
    model = CoverageModel(list(intr), {c: (W, H) for c in intr}, _target())  # no intrinsics: rough pinhole
    op = Operator(model, intr)
    for T in _shared_sequence(intr["cam0"], 4):
        op.hold({"cam0": T, "cam1": T})
    op.offer({"cam0": face_pose(intr["cam0"], 300, 300, 1.0)})
    snap = model.to_json()
    assert json.loads(json.dumps(snap, allow_nan=False)) == snap
    cams = snap["cameras"]
    assert isinstance(cams, dict) and len(cams["cam0"]["grid"]) == 6 and len(cams["cam0"]["grid"][0]) == 8
    assert snap["pairs"] == [{"a": "cam0", "b": "cam1", "shared_views": 4, "required": 8, "linked": False}]
    assert snap["enough"] is False and 0.0 < float(snap["fraction"]) < 1.0  # type: ignore[arg-type]


def test_check_calibration_names_the_moved_camera_when_views_are_shared_by_pairs_only() -> None:
    """A ring: each view seen by two neighbours. The moved camera's error shows in its partners too; they are
    cleared by their other, consistent partner. Two cameras that only saw the board together stay ambiguous."""
    intr, T_wc, views = _check_views()
    pairs = [("cam0", "cam1"), ("cam1", "cam2"), ("cam2", "cam3"), ("cam3", "cam0")]
    ring = [{c: v[c] for c in pairs[i // 2]} for i, v in enumerate(views)]
    bumped = dict(T_wc)
    bumped["cam2"] = T_wc["cam2"] @ make_T(rotation_about((0.0, 1.0, 0.0), np.deg2rad(1.0)), np.zeros(3))
    r = check_calibration(intr, bumped, _target(), ring)
    print(r.verdict)
    assert r.drifted == ["cam2"], r.verdict
    assert r.cameras["cam1"].exonerated and r.cameras["cam3"].exonerated  # above threshold next to cam2 only
    assert not r.cameras["cam0"].exonerated and not r.cameras["cam0"].drifted
    assert check_calibration(intr, T_wc, _target(), ring).drifted == []
    only = [{c: v[c] for c in ("cam2", "cam3")} for v in views]
    assert check_calibration(intr, bumped, _target(), only).drifted == ["cam2", "cam3"]
