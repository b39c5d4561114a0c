"""Depth errors injected by the simulator (``stereo.depth_error``) are recovered by the depth check.

The loop: a rig config with per-camera depth scale, bias and depth-to-colour shift -> ``write_sim_take`` (the
sensor model applies them, ``gt/cameras.json`` records them) -> the take read back through ``capture.reader``
-> ``calibration.depthcheck.depth_check`` with the true colour poses and depth intrinsics from ``gt/``.
Also ``rig sim take --target`` (the carried board's target).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calibration.depthcheck import DepthCheck, DepthView, depth_check
from calibration.models import Intrinsics
from calibration.target_io import load_target
from calibration.targets import AprilGridTarget, CharucoTarget
from calibration.transforms import invert_T
from capture.reader import Take
from rig.config import DepthErrorConfig, RigConfig
from rig.configio import read_yaml
from rig.errors import ConfigError
from rig.sim.sensor import StereoDepthModel
from rig.sim.simtake import scenario_rig, write_sim_take
from tests.conftest import REPO

RIG = str(Path(sys.executable).parent / "rig")
TARGET = load_target(REPO / "configs" / "targets" / "aprilgrid-6x6.yaml")
INJECTED = {
    "cam0": DepthErrorConfig(scale=1.012, bias_mm=6.0),
    "cam1": DepthErrorConfig(scale=0.992, bias_mm=-4.0),
    "cam2": DepthErrorConfig(shift_px=(3, -2)),
}  # cam3: none
FRAMES = 16  # spread over the carried board's 90 s path: 3-6 views of its printed face per camera
MAX_TILT_DEG = 70.0  # a detector finds the board only seen from the front, and not edge-on


def sim_rig(cameras: int = 4) -> RigConfig:
    """configs/rigs/sim-4cam.yaml with the errors above and a small colour image (the check reads depth)."""
    data = read_yaml(REPO / "configs" / "rigs" / "sim-4cam.yaml")
    data["trigger_box"]["rate_hz"] = FRAMES / 90.0
    data["cameras"] = data["cameras"][:cameras]
    for cam in data["cameras"]:
        cam["colour"] = {"resolution": "320x200"}
        if cam["id"] in INJECTED:
            cam["stereo"] = {"depth_error": INJECTED[cam["id"]].model_dump(mode="json")}
    return RigConfig.model_validate(data)


@pytest.fixture(scope="module")
def take_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("takes")
    write_sim_take(sim_rig(), out, "calib", "calibration", FRAMES)
    return out / "calib"


def depth_checks_from_truth(take_dir: Path) -> dict[str, DepthCheck]:
    """The depth check of every camera over the take's frames, with the true poses and intrinsics from gt/."""
    cams = {c["id"]: c for c in json.loads((take_dir / "gt" / "cameras.json").read_text())["cameras"]}
    out_of_print = TARGET.R_board_face[:, 2]
    views: dict[str, list[DepthView]] = {cid: [] for cid in cams}
    for sync in Take.open(take_dir).sync_sets():
        for cid, frame in sync.items():
            assert frame.depth_mm is not None and frame.trigger_index is not None
            truth = json.loads((take_dir / "gt" / f"frame_{frame.trigger_index:04d}.json").read_text())
            T_world_board = np.asarray(truth["targets"]["calibration-board"]["T_world_board"])
            T_cam_board = invert_T(np.asarray(cams[cid]["T_world_cam"])) @ T_world_board
            normal = T_cam_board[:3, :3] @ out_of_print
            to_camera = -T_cam_board[:3, 3] / np.linalg.norm(T_cam_board[:3, 3])
            if normal @ to_camera > np.cos(np.deg2rad(MAX_TILT_DEG)):  # the printed face, as detection gates
                views[cid].append(DepthView(frame.depth_mm, T_cam_board))
    out = {}
    for cid, cam in cams.items():
        d = cam["depth"]
        intr = Intrinsics.from_K("pinhole-radtan", d["width"], d["height"], d["K"], d["dist_k1_k2_p1_p2_k3"])
        out[cid] = depth_check(TARGET, intr, views[cid])
    return out


def test_ground_truth_records_the_injected_depth_errors(take_dir: Path) -> None:
    cams = json.loads((take_dir / "gt" / "cameras.json").read_text())["cameras"]
    recorded = {c["id"]: c["depth_error"] for c in cams}
    expected = {
        c: INJECTED.get(c, DepthErrorConfig()).model_dump(mode="json")
        for c in ("cam0", "cam1", "cam2", "cam3")
    }
    assert recorded == expected
    snapshot = json.loads((take_dir / "take.json").read_text())["rig_config"]
    assert snapshot["cameras"][0]["stereo"]["depth_error"]["scale"] == 1.012


def test_depth_check_recovers_injected_scale_bias_and_shift(take_dir: Path) -> None:
    """Tolerances: the check's own test allows scale 0.002 and bias 2 mm on 5 views; here 3-6 views of the
    board at 0.7-3.3 m give errors below 0.0003 and 0.5 mm (printed). A shift is found to within a pixel (the
    full-rig slow test's bound on an unshifted camera: the silhouette method reads ~0.5 px on untouched ones)."""
    checks = depth_checks_from_truth(take_dir)
    for cid, res in checks.items():
        inj = INJECTED.get(cid, DepthErrorConfig())
        print(f"{cid}: injected {inj!r} -> scale {res.scale:.5f}, bias {res.bias_mm:+.2f} mm, "
              f"alignment ({res.alignment_px[0]:+.2f}, {res.alignment_px[1]:+.2f}) px, {res.n_views} views, "
              f"z {res.z_range_m[0]:.2f}-{res.z_range_m[1]:.2f} m")  # fmt: skip
        assert res.n_views >= 3, (cid, res)
        du, dv = inj.shift_px
        assert res.alignment_px[0] == pytest.approx(du, abs=1.0), (cid, res)
        assert res.alignment_px[1] == pytest.approx(dv, abs=1.0), (cid, res)
        if (du, dv) != (0, 0):
            continue  # a shifted map moves the plane under the pixels: its scale and bias are not meaningful
        scale, bias = inj.scale, inj.bias_mm
        assert res.scale == pytest.approx(scale, abs=0.002), (cid, res)
        assert res.bias_mm == pytest.approx(bias, abs=2.0), (cid, res)
        assert res.error_at_1m_mm == pytest.approx((scale - 1.0) * 1000.0 + bias, abs=2.0), (cid, res)
        assert res.error_at_2m_mm == pytest.approx((scale - 1.0) * 2000.0 + bias, abs=2.0), (cid, res)


def test_sensor_applies_scale_and_bias_to_the_measured_depth_then_the_shift() -> None:
    z = np.full((40, 60), 1.5, dtype=np.float32)
    z[10, 20] = 1.0  # a marker pixel
    visible = np.ones(z.shape, dtype=bool)
    rng = np.random.default_rng(0)
    clean = StereoDepthModel(enabled_noise=False).measure(z, visible, rng)
    err = {"depth_scale": 1.012, "depth_bias_m": 0.006, "depth_shift_px": (3, -2)}
    mm = StereoDepthModel(enabled_noise=False, **err).measure(z, visible, rng)  # type: ignore[arg-type]
    assert clean[10, 20] == 1000 and clean[0, 0] == 1500
    assert mm[8, 23] == round(1.012 * 1000 + 6)  # the marker, moved by (3, -2)
    assert mm[0, 5] == round(1.012 * 1500 + 6)
    assert (mm[:, :3] == 0).all() and (mm[-2:, :] == 0).all()  # uncovered by the shift: invalid
    assert (mm[:-2, 3:] > 0).all()
    # noise on: the mean over a plane moves by the injected error (in mm), nothing else changes
    noisy = StereoDepthModel(random_hole_prob=0.0, depth_scale=0.992, depth_bias_m=-0.004)
    base = StereoDepthModel(random_hole_prob=0.0)
    flat = np.full((200, 300), 2.0, dtype=np.float32)
    a = base.measure(flat, np.ones(flat.shape, bool), np.random.default_rng(1)).astype(np.float64)
    b = noisy.measure(flat, np.ones(flat.shape, bool), np.random.default_rng(1)).astype(np.float64)
    assert np.mean(b - a) == pytest.approx((0.992 - 1.0) * 2000.0 - 4.0, abs=0.5)


def test_depth_error_config_refuses_implausible_values() -> None:
    from pydantic import ValidationError

    assert DepthErrorConfig() == DepthErrorConfig(scale=1.0, bias_mm=0.0, shift_px=(0, 0))
    for bad in ({"scale": 2.0}, {"bias_mm": 500.0}, {"shift_px": [40, 0]}, {"offset": 1}):
        with pytest.raises(ValidationError):
            DepthErrorConfig.model_validate(bad)


def test_calibration_scenario_takes_a_target_by_name_or_file(tmp_path: Path) -> None:
    rig = sim_rig(cameras=2)
    board = scenario_rig(rig, "calibration").sim.boards[0]
    assert isinstance(board.target, AprilGridTarget) and board.target.tag_cols == 6  # the default
    board = scenario_rig(rig, "calibration", "charuco-5x7").sim.boards[0]
    assert isinstance(board.target, CharucoTarget)
    kalibr = tmp_path / "my-grid.yaml"
    kalibr.write_text("target_type: aprilgrid\ntagCols: 4\ntagRows: 3\ntagSize: 0.05\ntagSpacing: 0.3\n")
    board = scenario_rig(rig, "calibration", kalibr).sim.boards[0]
    assert isinstance(board.target, AprilGridTarget)
    assert (board.target.tag_cols, board.target.tag_rows) == (4, 3)
    with pytest.raises(ConfigError, match="charuco-5x7"):  # the message lists the known names
        scenario_rig(rig, "calibration", "no-such-board")


def test_sim_take_target_option(tmp_path: Path) -> None:
    config = tmp_path / "rig.yaml"
    config.write_text(json.dumps(sim_rig(cameras=2).model_dump(mode="json")))
    base = [RIG, "sim", "take", "--config", str(config), "--frames", "1", "--out", str(tmp_path / "takes")]
    r = subprocess.run([*base, "--scenario", "calibration", "--target", "charuco-5x7", "--take", "ch"],
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    snapshot = json.loads((tmp_path / "takes" / "ch" / "take.json").read_text())["rig_config"]
    assert snapshot["sim"]["boards"][0]["target"]["kind"] == "charuco"
    r = subprocess.run([*base, "--scenario", "calibration", "--target", "nope"], capture_output=True, text=True,
                       timeout=300)  # fmt: skip
    assert r.returncode == 2 and "Traceback" not in r.stderr and "aprilgrid-6x6" in r.stderr
    r = subprocess.run([*base, "--target", "charuco-5x7"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "--scenario calibration" in " ".join(r.stderr.split())  # rich wraps lines
