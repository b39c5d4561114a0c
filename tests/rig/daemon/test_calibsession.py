"""A calibration session in process (no cameras): views offered as workers would answer, solve, accept.

Covers what the daemon tests do not drive to the end: an intrinsics-only session (its intrinsics are kept per
camera, merged into the current calibration with a warning, and start later full sessions) and an extrinsics
refresh (the current intrinsics held fixed).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from calibration.calibfile import CalibrationFile, camera_entry, now_iso
from calibration.synthetic import board_trajectory, ring_rig, synthesize
from calibration.target_io import load_target
from rig.daemon.calibsession import CalibrationSession, _Pending
from rig.daemon.calibstore import CalibrationStore
from rig.daemon.events import EventBus
from tests.conftest import REPO

TARGET = load_target(REPO / "configs" / "targets" / "aprilgrid-6x6.yaml")


def _session(
    store: CalibrationStore, mode: Any, cams: list[str], sizes: dict[str, tuple[int, int]]
) -> CalibrationSession:
    return CalibrationSession(
        session_id="t", mode=mode, camera_ids=cams, target=TARGET, rate_hz=5.0, send=lambda c, m: True,
        events=EventBus(), store=store, image_sizes=sizes,
    )  # fmt: skip


def _feed(s: CalibrationSession, session: Any) -> None:
    """Each view offered twice (held still), as the workers' detections would arrive."""
    obs = session.observations
    for view in obs.views:
        for k in range(2):
            key = 2 * view + k
            cams = {
                o.camera_id: o for o in obs.observations if o.view == view and o.camera_id in s.camera_ids
            }
            if not cams:
                continue
            s._pending[key] = _Pending(float(key) * 0.3, set(cams))
            for cid, o in cams.items():
                s.on_detection(
                    cid,
                    key,
                    {"found": True, "corner_ids": o.corner_ids.tolist(), "pixels": o.pixels.tolist()},
                )


def test_intrinsics_session_then_extrinsics_refresh(tmp_path: Path) -> None:
    intr, poses = ring_rig(4)
    boards = board_trajectory(TARGET, poses, 160, seed=0)
    synth = synthesize(TARGET, intr, poses, boards, noise_px=0.3, seed=10)
    sizes = dict(synth.observations.image_sizes)
    store = CalibrationStore(tmp_path / "calibrations")

    # intrinsics of cam0 alone, no calibration yet: kept per camera, nothing installed
    s = _session(store, "intrinsics", ["cam0"], sizes)
    _feed(s, synth)
    print(s.snapshot()["coverage"]["counts"], s.snapshot()["instructions"][:2])
    s.solve(wait=True)
    assert s.state == "solved", s.message
    assert s.accept() == "intrinsics" and store.current_id() is None
    k_est = store.intrinsics()["cam0"].K
    assert np.allclose(k_est[[0, 1], [0, 1]], intr["cam0"].K[[0, 1], [0, 1]], rtol=2e-3)

    # a current calibration (the truth, but cam0's focal length off by 1 %), then cam0's intrinsics again:
    # merged into it, poses kept, a warning to refresh the extrinsics
    off = intr["cam0"].K.copy()
    off[0, 0] *= 1.01
    cams = {c: camera_entry(intr[c], poses[c]) for c in intr}
    cams["cam0"] = cams["cam0"].model_copy(update={"K": off.tolist()})
    base = CalibrationFile(created=now_iso(), cameras=cams, reference_camera="cam0", world_frame="cam0",
                           target=TARGET.model_dump(mode="json"))  # fmt: skip
    assert store.install(base, how="test") == "cal-0001"
    s = _session(store, "intrinsics", ["cam0"], sizes)
    _feed(s, synth)
    s.solve(wait=True)
    assert s.accept() == "cal-0002"
    merged = store.load("cal-0002")
    assert abs(merged.cameras["cam0"].K[0][0] - intr["cam0"].K[0, 0]) < 0.002 * intr["cam0"].K[0, 0]
    assert merged.cameras["cam0"].T_world_cam == base.cameras["cam0"].T_world_cam
    assert merged.cameras["cam1"] == base.cameras["cam1"]
    assert any("refresh the extrinsics" in w for w in merged.quality["warnings"])

    # the extrinsics refresh keeps every camera's intrinsics exactly and solves the poses
    s = _session(store, "extrinsics", list(intr), sizes)
    _feed(s, synth)
    s.solve(wait=True)
    assert s.state == "solved", s.message
    assert s.accept() == "cal-0003"
    refreshed = store.load("cal-0003")
    for c in intr:
        assert refreshed.cameras[c].K == merged.cameras[c].K
    from calibration.quality import pose_errors

    errs = pose_errors({c: refreshed.cameras[c].T_world_cam_array() for c in intr}, poses)
    print(
        {c: (round(e["rotation_error_deg"], 4), round(e["translation_error_mm"], 3)) for c, e in errs.items()}
    )
    assert max(e["rotation_error_deg"] for e in errs.values()) < 0.05
    assert [v["id"] for v in store.listing()] == ["cal-0001", "cal-0002", "cal-0003"]
