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
from tests.rig.daemon.conftest import DaemonProc, wait_for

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


def test_a_session_request_never_names_a_file_the_daemon_opens(daemon: DaemonProc, tmp_path: Path) -> None:
    """issue 20: a calibration session's target is one of the daemon's own targets or a definition sent with the
    request; a path (the daemon's token, /etc/passwd, one that does not exist) is refused alike, without a 500
    and without telling whether the file exists. The CLI reads a target file itself and sends its content."""
    r = daemon.cli("stream", "start")
    assert r.returncode == 0, r.stderr
    secret = daemon.state_dir / "token"
    asked = [
        str(secret),
        "/etc/passwd",
        "/nonexistent/board.yaml",
        "../configs/targets/aprilgrid-6x6",
        "nope",
    ]
    with daemon.client() as c:
        wait_for(
            lambda: all(v["status"] == "streaming" for v in c.get("/api/status").json()["cameras"].values())
        )
        answers = [c.post("/api/calibration/session", json={"mode": "full", "target": t}) for t in asked]
        for t, a in zip(asked, answers, strict=True):
            assert a.status_code == 409, (t, a.status_code, a.text)
            msg = a.json()["error"]
            assert msg.startswith("unknown target") and "send the target's definition" in msg, msg
            assert daemon.token not in msg
        # the same answer whether or not the file exists (the name itself aside)
        shapes = {
            a.json()["error"].replace(repr(t[:80]), "NAME") for t, a in zip(asked, answers, strict=True)
        }
        assert len(shapes) == 1, shapes
        ok = c.post("/api/calibration/session", json={"mode": "full", "target": "aprilgrid-6x6"})
        assert ok.status_code == 200, ok.text
        c.post("/api/calibration/session/cancel").raise_for_status()
        bad = c.post(
            "/api/calibration/session", json={"mode": "full", "target": {"kind": "aprilgrid", "rows": -1}}
        )
        assert bad.status_code == 409 and "not a target" in bad.json()["error"], bad.text
    # a target file given to the CLI travels as its content
    board = tmp_path / "board.yaml"
    board.write_text((REPO / "configs" / "targets" / "aprilgrid-6x6.yaml").read_text())
    r = daemon.cli("calibrate", "wizard", "--target", str(board), "--timeout", "1", "--json", timeout=120)
    with daemon.client() as c:
        s = c.get("/api/calibration/session").json()
    assert s is not None and s.get("target", {}).get("kind") == "aprilgrid", (
        r.stdout[-500:],
        r.stderr[-500:],
        s,
    )
