"""The calibration wizard end to end: a real daemon, simulated cameras, an operator carrying an AprilGrid.

The live clip of a rig with a carried board is a time-lapse of the operator's poses (rig/sim/rigsim.py
``clip_plan``), so a session sees dozens of distinct board poses in a minute. Everything goes through the CLI and
the HTTP API; the accepted calibration is compared with the simulator's true cameras.
"""

from __future__ import annotations

import json
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml

from tests.rig.daemon.conftest import (
    REPO,
    RIG_BIN,
    DaemonProc,
    start_daemon,
    stop_daemon,
    wait_for,
    wait_ready,
    warm_clips,
)

WIZARD_RIG = REPO / "configs" / "rigs" / "sim-4cam-wizard.yaml"
FULL_POSES = 80  # operator poses in the 4-camera session's clip
SMALL_POSES = 12


def _rig_config(tmp: Path, *, cameras: int, point_away: str | None = None) -> Path:
    data = yaml.safe_load(WIZARD_RIG.read_text())
    data["cameras"] = data["cameras"][:cameras]
    data["name"] = f"wizard-{cameras}cam-test"
    data["storage"]["takes_dir"] = str(tmp / "takes")
    if point_away is not None:  # this camera looks at the floor outside the volume: it never sees the board
        for c in data["cameras"]:
            if c["id"] == point_away:
                x, y, _z = c["pose"]["position_m"]
                c["pose"]["look_at_m"] = [x * 1.6, y * 1.6, 0.0]
    path = tmp / "rig.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _start(tmp: Path, config: Path, poses: int) -> DaemonProc:
    warm_clips(config, poses)
    state = tmp / "state"
    proc = start_daemon(config, state, tmp / "daemon.out", clip_frames=poses)
    url = wait_ready(proc, state)
    d = DaemonProc(proc, state, url, (state / "token").read_text().strip(), config)
    with d.client() as c:
        c.post("/api/stream/start").raise_for_status()
        wait_for(lambda: all(v["fps"] > 20 for v in c.get("/api/status").json()["cameras"].values()), 90)
    return d


@pytest.fixture
def rig4(tmp_path: Path) -> Iterator[DaemonProc]:
    d = _start(tmp_path, _rig_config(tmp_path, cameras=4), FULL_POSES)
    try:
        yield d
    finally:
        stop_daemon(d.proc)


def _cli_json(d: DaemonProc, *args: str, timeout: float = 400.0, ok: tuple[int, ...] = (0,)) -> dict:
    r = d.cli(*args, "--json", timeout=timeout)
    assert r.returncode in ok, (r.returncode, r.stdout[-3000:], r.stderr[-3000:])
    return json.loads(r.stdout)


def _wizard(d: DaemonProc) -> dict:
    s = _cli_json(d, "calibrate", "wizard", "--accept", "--rate", "5", "--timeout", "300")
    cov, res = s["coverage"], s["result"]
    print("views:", cov["counts"], "solve:", {k: res[k] for k in ("rms_px", "views", "solve_s")})
    print("ground truth:", json.dumps({k: v for k, v in res["ground_truth"].items() if k != "cameras"}))
    for cid, e in res["ground_truth"]["cameras"].items():
        print(f"  {cid}: {e['rotation_error_deg']:.4f} deg, {e['translation_error_mm']:.3f} mm")
    assert cov["enough"], s["instructions"]
    assert s["state"] == "accepted" and s["installed"] == "cal-0001", s["message"]
    # the operator's pauses were found: first frames of a pose are not taken, repeated poses are not kept
    rejected = cov["counts"]["rejected"]
    assert rejected.get("settling", 0) + rejected.get("moving", 0) > 0 and rejected.get("not_new", 0) > 0
    return s


def _bump(d: DaemonProc, cal_path: Path, camera: str, out: Path) -> str:
    cal = yaml.safe_load(cal_path.read_text())
    T = np.asarray(cal["cameras"][camera]["T_world_cam"])
    a = np.deg2rad(1.0)
    T[:3, :3] = T[:3, :3] @ np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    cal["cameras"][camera]["T_world_cam"] = T.tolist()
    out.write_text(yaml.safe_dump(cal))
    return str(_cli_json(d, "calibrate", "install", str(out))["id"])


@pytest.mark.slow
def test_wizard_calibrates_four_cameras_to_the_truth_and_the_check_finds_a_bumped_camera(
    rig4: DaemonProc, tmp_path: Path
) -> None:
    s = _wizard(rig4)
    gt = s["result"]["ground_truth"]
    assert gt["median_rotation_error_deg"] <= 0.05, gt  # the calibration engine's goals
    assert gt["median_translation_error_mm"] <= 1.0, gt
    assert s["result"]["rms_px"] < 0.5

    listing = _cli_json(rig4, "calibrate", "list")
    assert listing["current"]["id"] == "cal-0001"
    with rig4.client() as c:
        assert c.get("/api/status").json()["calibration"]["id"] == "cal-0001"

    chk = _cli_json(rig4, "calibrate", "check", "--rate", "5")
    print("check:", chk["check"]["verdict"])
    assert chk["check"]["drifted"] == [], chk["check"]
    # cam2 bumped by 1 degree: the check flags drift and names cam2 (exit code 4)
    assert _bump(rig4, Path(listing["current"]["path"]), "cam2", tmp_path / "bumped.yaml") == "cal-0002"
    chk = _cli_json(rig4, "calibrate", "check", "--rate", "5", ok=(4,))
    print("check after the bump:", chk["check"]["verdict"])
    # with views shared by two cameras only, the bumped camera's partner can be named with it
    assert "cam2" in chk["check"]["drifted"] and len(chk["check"]["drifted"]) <= 2, chk["check"]

    # the quick extrinsics refresh after the bump: intrinsics kept, poses solved again, back to the truth
    r = _cli_json(
        rig4, "calibrate", "wizard", "--mode", "extrinsics", "--accept", "--rate", "5", "--timeout", "300"
    )
    print(
        "extrinsics refresh:",
        r["coverage"]["counts"],
        json.dumps({k: v for k, v in r["result"]["ground_truth"].items() if k != "cameras"}),
    )
    assert (r["state"], r["installed"], r["base_calibration"]) == ("accepted", "cal-0003", "cal-0002"), r[
        "message"
    ]
    assert r["result"]["ground_truth"]["max_rotation_error_deg"] <= 0.1, r["result"]["ground_truth"]
    refreshed = yaml.safe_load(Path(_cli_json(rig4, "calibrate", "list")["current"]["path"]).read_text())
    first = yaml.safe_load(Path(listing["current"]["path"]).read_text())
    assert refreshed["cameras"]["cam2"]["K"] == first["cameras"]["cam2"]["K"]  # the intrinsics were kept
    chk = _cli_json(rig4, "calibrate", "check", "--rate", "5")
    assert chk["check"]["drifted"] == [], chk["check"]
    assert _cli_json(rig4, "calibrate", "restore", "cal-0001")["current"]["id"] == "cal-0001"


def _true_calibration(config: Path, out: Path) -> Path:
    """A calibration file holding the simulated rig's true cameras (as if solved perfectly)."""
    from calibration.calibfile import CalibrationFile, camera_entry, now_iso, save_calibration
    from rig.config import load_rig_config
    from rig.daemon.calibsession import truth_for

    truth = truth_for(load_rig_config(config), config.parent)
    assert truth is not None
    cams = {
        c: camera_entry(truth["intrinsics"][c], T, quality={"rms_px": 0.1})
        for c, T in truth["T_world_cam"].items()
    }
    cal = CalibrationFile(
        created=now_iso(), cameras=cams, reference_camera="cam0", world_frame="stage (simulator truth)",
        target={"kind": "aprilgrid"}, quality={"overall": {"rms_px": 0.1}},
    )  # fmt: skip
    return save_calibration(cal, out)


def test_installed_calibrations_are_versioned_restored_and_recorded_in_takes(
    daemon: DaemonProc, tmp_path: Path
) -> None:
    from capture.reader import Take

    first = _true_calibration(daemon.config, tmp_path / "truth.yaml")
    assert _cli_json(daemon, "calibrate", "list")["current"] is None
    assert _cli_json(daemon, "calibrate", "install", str(first))["id"] == "cal-0001"
    assert _bump(daemon, first, "cam1", tmp_path / "bumped.yaml") == "cal-0002"
    listing = _cli_json(daemon, "calibrate", "list")
    assert listing["current"]["id"] == "cal-0002"
    assert [(v["id"], v["current"]) for v in listing["versions"]] == [("cal-0001", False), ("cal-0002", True)]
    assert _cli_json(daemon, "calibrate", "restore", "cal-0001")["current"]["id"] == "cal-0001"
    assert [h["id"] for h in _cli_json(daemon, "calibrate", "list")["history"]] == [
        "cal-0001",
        "cal-0002",
        "cal-0001",
    ]
    with daemon.client() as c:
        c.post("/api/stream/start").raise_for_status()
        wait_for(lambda: all(v["fps"] > 20 for v in c.get("/api/status").json()["cameras"].values()), 90)
        c.post("/api/record/start", json={"take": "with-cal", "duration_s": 1.0}).raise_for_status()
        wait_for(lambda: (c.get("/api/status").json().get("last_take") or {}).get("take") == "with-cal", 60)
        takes = Path(c.get("/api/status").json()["takes_dir"])
        # a calibration file that is not one is refused with its name and what to do; nothing changes
        r = c.post("/api/calibration/install", json={"yaml": "cameras: [1, 2", "source": "broken.yaml"})
        assert r.status_code == 409 and "broken.yaml" in r.json()["error"]
        assert c.get("/api/calibration").json()["current"]["id"] == "cal-0001"
        # with a current calibration: an extrinsics refresh keeps its intrinsics; an intrinsics session takes
        # exactly one camera
        s = c.post("/api/calibration/session", json={"mode": "extrinsics"}).json()
        assert (s["state"], s["coverage"]["mode"], s["base_calibration"]) == (
            "collecting",
            "extrinsics",
            "cal-0001",
        )
        assert c.post("/api/calibration/session/cancel").json()["state"] == "cancelled"
        r = c.post("/api/calibration/session", json={"mode": "intrinsics"})
        assert r.status_code == 409 and "exactly one" in r.json()["error"]
        r = c.post("/api/calibration/session", json={"mode": "intrinsics", "cameras": ["cam7"]})
        assert r.status_code == 404 and "cam7" in r.json()["error"]
        s = c.post("/api/calibration/session", json={"mode": "intrinsics", "cameras": ["cam1"]}).json()
        assert (s["state"], s["cameras"], s["coverage"]["mode"]) == ("collecting", ["cam1"], "intrinsics")
        c.post("/api/calibration/session/cancel").raise_for_status()
        assert c.get("/api/calibration").json()["current"]["id"] == "cal-0001"  # nothing installed by either
    manifest = Take.open(takes / "with-cal").manifest
    assert manifest.calibration is not None and manifest.calibration["id"] == "cal-0001"
    assert set(manifest.calibration["cameras"]) == {"cam0", "cam1"}


@pytest.fixture
def rig2_blind(tmp_path: Path) -> Iterator[DaemonProc]:
    d = _start(tmp_path, _rig_config(tmp_path, cameras=2, point_away="cam1"), SMALL_POSES)
    try:
        yield d
    finally:
        stop_daemon(d.proc)


def test_a_camera_that_never_sees_the_board_gets_guidance_and_nothing_is_installed(
    rig2_blind: DaemonProc,
) -> None:
    with rig2_blind.client() as c:
        r = c.post("/api/calibration/session/accept")
        assert r.status_code == 409 and "no calibration session" in r.json()["error"]
        s = c.post("/api/calibration/session", json={"mode": "full", "rate_hz": 4}).json()
        assert s["state"] == "collecting"
        # a second session is refused while one collects
        r = c.post("/api/calibration/session", json={"mode": "full"})
        assert r.status_code == 409 and "cancel" in r.json()["error"]
        s = wait_for(
            lambda: (
                (x := c.get("/api/calibration/session").json())["coverage"]["counts"]["accepted"] >= 2 and x
            ),
            90,
        )
        print("instructions:", s["instructions"])
        assert any("cam1 has not seen the board" in i for i in s["instructions"]), s["instructions"]
        assert not s["coverage"]["enough"]
        # the annotated detection preview of the camera that sees the board
        img = c.get("/api/calibration/session/preview/cam0.jpg")
        assert img.status_code == 200 and img.content[:2] == b"\xff\xd8"

        # cam0 is disconnected: the instructions say so first
        c.post("/api/cameras/cam0/fault", json={"kind": "disconnect", "duration_s": 8}).raise_for_status()
        s = wait_for(
            lambda: (
                (x := c.get("/api/calibration/session").json())["instructions"][0].startswith(
                    "cam0 has sent no"
                )
                and x
            ),
            20,
        )
        print("after the disconnect:", s["instructions"][:2])

        # solving now fails (cam1 has no views): the reason is given and nothing is installed
        c.post("/api/calibration/session/solve").raise_for_status()
        s = wait_for(lambda: (x := c.get("/api/calibration/session").json())["state"] != "solving" and x, 120)
        print("solve:", s["message"])
        assert s["state"] == "failed"
        assert "cam1" in s["message"], s["message"]
        r = c.post("/api/calibration/session/accept")
        assert r.status_code == 409
        assert c.get("/api/calibration").json()["current"] is None
        assert c.get("/api/status").json()["calibration"] is None
        c.post("/api/calibration/session/cancel").raise_for_status()
        assert c.get("/api/calibration/session").json()["state"] == "cancelled"
        # extrinsics and check sessions need a calibration first
        r = c.post("/api/calibration/session", json={"mode": "check"})
        assert r.status_code == 409 and "full session first" in r.json()["error"]
    # after a solve (pyceres loaded in the daemon) SIGTERM still stops the daemon cleanly
    assert stop_daemon(rig2_blind.proc) == 0


def test_wizard_needs_a_streaming_rig(tmp_path: Path) -> None:
    config = _rig_config(tmp_path, cameras=2)
    state = tmp_path / "state"
    with (tmp_path / "daemon.out").open("ab") as fh:
        proc = subprocess.Popen(
            [RIG_BIN, "daemon", "--config", str(config), "--state-dir", str(state), "--port", "0"],
            stdout=fh, stderr=subprocess.STDOUT,
        )  # fmt: skip
    try:
        url = wait_ready(proc, state)
        d = DaemonProc(proc, state, url, (state / "token").read_text().strip(), config)
        r = d.cli("calibrate", "wizard")
        assert r.returncode != 0
        assert "not streaming" in (r.stdout + r.stderr) and "rig stream start" in (r.stdout + r.stderr)
        r = d.cli("calibrate", "restore", "cal-0009")
        assert r.returncode != 0 and "rig calibrate list" in (r.stdout + r.stderr)
        bad = tmp_path / "bad.yaml"
        bad.write_text("cameras: {cam0: {K: 3}}\n")
        r = d.cli("calibrate", "install", str(bad))
        assert r.returncode != 0 and "bad.yaml" in (r.stdout + r.stderr)
    finally:
        stop_daemon(proc)
