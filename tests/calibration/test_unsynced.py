"""Free-running cameras that stamp frames on arrival: clock offsets and frame-time jitter, with exact truth.

A board moves continuously past a ring of 4 cameras (``calibration.synthetic.unsynced_session``); each camera
exposes at its own phase within the view's sync set and stamps the frame 0-45 ms later plus 4 ms of random
jitter, like the webcams of the caliscope session (tests/calibration/test_caliscope.py).
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from calibration.quality import pose_errors
from calibration.solve import CalibrationResult, SolveOptions, solve
from calibration.synthetic import UnsyncedSession, ring_rig, unsynced_session
from calibration.target_io import load_target
from calibration.targets import AprilGridTarget, CharucoTarget
from tests.conftest import REPO

LATENCY = {"cam0": 0.0, "cam1": 0.030, "cam2": 0.018, "cam3": 0.045}
PHASE = {"cam0": 0.0, "cam1": 0.021, "cam2": -0.034, "cam3": 0.012}
JITTER_S = 0.004
NOISE_PX = 0.3


def _target() -> AprilGridTarget | CharucoTarget:
    return load_target(REPO / "configs" / "targets" / "aprilgrid-6x6.yaml")


@cache
def _session() -> UnsyncedSession:
    intr, poses = ring_rig(4)
    return unsynced_session(
        _target(), intr, poses, n_views=120, key_every_s=1.0, phase_s=PHASE, latency_s=LATENCY,
        jitter_sigma_s=JITTER_S, noise_px=NOISE_PX,
    )  # fmt: skip


@cache
def _solve(offsets: bool, jitter_ms: float | None) -> CalibrationResult:
    opts = SolveOptions(time_offsets=offsets, frame_jitter_ms=jitter_ms)
    return solve(_session().session.observations, _target(), opts)


def _medians(result: CalibrationResult) -> tuple[float, float]:
    return _medians_of(result, _session())


def _medians_of(result: CalibrationResult, session: UnsyncedSession) -> tuple[float, float]:
    errs = pose_errors(result.T_world_cam, session.session.T_world_cam)
    return (
        float(np.median([e["rotation_error_deg"] for e in errs.values()])),
        float(np.median([e["translation_error_mm"] for e in errs.values()])),
    )


def test_the_session_is_what_it_says() -> None:
    s = _session()
    obs = s.session.observations.observations
    assert len({o.view for o in obs}) > 100 and all(np.isfinite(o.time_s) for o in obs)
    shared = [v for v in {o.view for o in obs} if sum(o.view == v for o in obs) >= 2]
    assert len(shared) >= 20  # views two cameras see: what ties the cameras (and their clocks) together
    j = np.array(list(s.jitter_s.values()))
    assert abs(float(np.std(j)) - JITTER_S) < 0.001
    # a stamp is the exposure (the view's instant + phase) + latency + jitter
    o = obs[0]
    t_view = 1.0 + o.view / 10.0
    expected = t_view + PHASE[o.camera_id] + LATENCY[o.camera_id] + s.jitter_s[(o.camera_id, o.view)]
    assert abs(o.time_s - expected) < 1e-9


def test_clock_offsets_and_frame_jitter_are_recovered() -> None:
    """The frame times say when each camera exposed up to its latency (one offset per camera, against the
    reference camera) and its jitter (one correction per frame, a Gaussian prior of the jitter's size)."""
    result = _solve(True, 1000.0 * JITTER_S)
    for c, lat in LATENCY.items():  # the model's offset moves a frame's time back by the camera's latency
        assert abs(result.time_offsets_s[c] + lat) < 0.003, (c, result.time_offsets_s)
    expected = NOISE_PX * np.sqrt(2.0)  # nothing left but the pixel noise
    for c, stats in result.reprojection.items():
        assert abs(stats.rms_px - expected) <= 0.08 * expected, (c, stats)
    rot, trans = _medians(result)
    print(f"\noffsets + jitter: median rotation {rot:.3f} deg, translation {trans:.2f} mm")
    assert rot < 0.15 and trans < 4.0, (rot, trans)
    # in views two cameras share, the difference of their corrections follows the true jitter difference
    est, true = [], []
    by_view: dict[int, list[str]] = {}
    for c, v in result.bundle.frame_jitter_s:
        by_view.setdefault(v, []).append(c)
    s = _session()
    for v, cams in by_view.items():
        if len(cams) == 2:
            a, b = cams
            est.append(result.bundle.frame_jitter_s[(a, v)] - result.bundle.frame_jitter_s[(b, v)])
            true.append(s.jitter_s[(a, v)] - s.jitter_s[(b, v)])
    assert len(est) >= 20
    corr = float(np.corrcoef(est, true)[0, 1])
    assert corr < -0.8, corr  # a correction undoes the stamp's jitter: opposite sign


def test_the_jitter_model_recovers_what_free_running_cost() -> None:
    """The same session with clock offsets only: poses several times worse. And the same board path exposed
    simultaneously by every camera (no timing error, no time model): the geometry's own limit, which the
    frame-time model comes back to (this short session has 30 views two cameras share: its limit is not the
    0.05 deg / 1 mm a few hundred views give)."""
    with_jitter = _medians(_solve(True, 1000.0 * JITTER_S))
    offsets_only = _medians(_solve(True, None))
    intr, poses = ring_rig(4)
    synced = unsynced_session(_target(), intr, poses, n_views=120, key_every_s=1.0, jitter_sigma_s=0.0,
                              noise_px=NOISE_PX)  # fmt: skip
    limit = _medians_of(solve(synced.session.observations, _target()), synced)
    print(f"\noffsets only: {offsets_only[0]:.3f} deg, {offsets_only[1]:.2f} mm; with jitter: {with_jitter[0]:.3f} "
          f"deg, {with_jitter[1]:.2f} mm; simultaneous exposures: {limit[0]:.3f} deg, {limit[1]:.2f} mm")  # fmt: skip
    assert offsets_only[1] > 3.0 * with_jitter[1], (offsets_only, with_jitter)  # measured 12.0 vs 2.0 mm
    assert offsets_only[0] > 1.3 * with_jitter[0], (offsets_only, with_jitter)  # measured 0.18 vs 0.12 deg
    assert with_jitter[1] < 1.5 * limit[1] and with_jitter[0] < 1.5 * limit[0], (with_jitter, limit)


def test_time_options_without_frame_times_say_what_to_do() -> None:

    from calibration.errors import CalibrationError
    from calibration.synthetic import synthesize

    intr, poses = ring_rig(4)
    boards = {v: _session().session.T_world_board[v] for v in range(10)}
    plain = synthesize(_target(), intr, poses, boards).observations  # no frame times
    with pytest.raises(CalibrationError, match=r"need a time for every frame.*frame_time column"):
        solve(plain, _target(), SolveOptions(time_offsets=True))
    with pytest.raises(CalibrationError, match="needs their clock offsets"):
        solve(plain, _target(), SolveOptions(frame_jitter_ms=5.0))
