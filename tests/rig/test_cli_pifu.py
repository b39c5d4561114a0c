"""``rig pifu data``: a tiny simulated dataset end to end, the subject plan, config mistakes, calibrated layouts."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from calibration.transforms import look_at_T_world_cam
from rig.cli import app
from rig.configio import dump_model
from rig.errors import ConfigError
from rig.pifu_data import PifuDataConfig, _pose_from_T, load_data_config, plan_subjects
from tests.conftest import sim_4cam_at

REPO = Path(__file__).resolve().parents[2]
runner = CliRunner()


def _tiny_rig(path: Path) -> Path:
    """sim-4cam at 320x200 (colour and depth): fast to render."""
    path.write_text(dump_model(sim_4cam_at(320, 200)))
    return path


def _config(tmp_path: Path, extra: str = "") -> Path:
    _tiny_rig(tmp_path / "rig.yaml")
    cfg = tmp_path / "data.yaml"
    cfg.write_text(
        "kind: pifu-data\nrig: rig.yaml\nseed: 1\ntrain: {subjects: 1, frames: 1}\nval: {subjects: 1, frames: 1}\n"
        "motions: [stand, wave]\nsize: 64\nsamples: {points: 2000, colour: 200}\n" + extra
    )
    return cfg


def test_the_shipped_config_loads() -> None:
    cfg = load_data_config(REPO / "configs" / "reconstruct" / "pifu-data.yaml")
    assert cfg.train.subjects == 60 and cfg.val.subjects == 5 and cfg.size == 256


def test_tiny_dataset_builds_and_resumes(tmp_path: Path) -> None:
    cfg = _config(tmp_path)
    out = tmp_path / "ds"
    res = runner.invoke(app, ["pifu", "data", "--config", str(cfg), "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    printed = json.loads(res.output)
    assert printed["counts"] == {
        "train_subjects": 1,
        "val_subjects": 1,
        "train_examples": 1,
        "val_examples": 1,
    }
    data = json.loads((out / "dataset.json").read_text())
    assert data["config"]["size"] == 64
    train = [s for s in data["subjects"] if s["split"] == "train"]
    val = [s for s in data["subjects"] if s["split"] == "val"]
    assert {s["seed"] for s in train}.isdisjoint(s["seed"] for s in val)
    for s in data["subjects"]:
        assert (
            s["motion"] in ("stand", "wave") and s["phenotype"] is not None and 1.0 <= s["stature_m"] <= 2.3
        )
        assert all((out / e).is_file() for e in s["examples"]) and len(s["examples"]) == 1
    assert sorted(p.name for p in (out / "takes").iterdir()) == ["train-000", "val-000"]
    from reconstruct.pifu.dataset import PifuExample

    ex = PifuExample.load(out / train[0]["examples"][0])
    assert ex.views.size == 64 and ex.points.shape == (2000, 3) and ex.labels.sum() == 1000
    # again, with one more training subject: the first is kept, the second added
    stamp = (out / train[0]["examples"][0]).stat().st_mtime_ns
    res = runner.invoke(
        app, ["pifu", "data", "--config", str(cfg), "--out", str(out), "--subjects", "2", "--json"]
    )
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["counts"]["train_examples"] == 2
    assert (out / train[0]["examples"][0]).stat().st_mtime_ns == stamp
    # a different config into the same folder is refused
    res = runner.invoke(app, ["pifu", "data", "--config", str(cfg), "--out", str(out), "--frames", "3"])
    assert res.exit_code == 2 and "another config" in res.output


def test_config_typo_is_a_clear_error(tmp_path: Path) -> None:
    cfg = _config(tmp_path, "sampels: {points: 10}\n")
    res = runner.invoke(app, ["pifu", "data", "--config", str(cfg), "--out", str(tmp_path / "ds")])
    assert res.exit_code == 2
    assert "sampels" in res.output and "samples" in res.output and str(cfg) in res.output.replace("\n", "")
    bad_motion = _config(tmp_path, "").read_text().replace("[stand, wave]", "[stand, moonwalk]")
    (tmp_path / "bad.yaml").write_text(bad_motion)
    res = runner.invoke(
        app, ["pifu", "data", "--config", str(tmp_path / "bad.yaml"), "--out", str(tmp_path / "x")]
    )
    assert res.exit_code == 2 and "moonwalk" in res.output and "turn_around" in res.output
    odd = tmp_path / "odd.yaml"
    odd.write_text("kind: pifu-data\nsize: 72\n")
    with pytest.raises(ConfigError, match="multiple of 16"):
        load_data_config(odd)


def test_plan_is_deterministic_and_held_out() -> None:
    cfg = PifuDataConfig.model_validate(
        {"train": {"subjects": 20, "frames": 4}, "val": {"subjects": 5, "frames": 2}, "seed": 3}
    )
    a, b = plan_subjects(cfg), plan_subjects(cfg)
    assert a == b
    seeds = [p.seed for p in a]
    assert len(set(seeds)) == 25
    assert [p.take_id for p in a[:2]] == ["train-000", "train-001"] and a[-1].take_id == "val-004"
    # more subjects keep the first ones as they were (so a dataset can grow)
    more = plan_subjects(cfg.model_copy(update={"train": cfg.train.model_copy(update={"subjects": 21})}))
    assert more[:20] == a[:20]
    # subjects differ in body, motion and clothes
    assert len({p.subject.phenotype for p in a}) == 25
    assert len({p.subject.motion for p in a}) > 2
    kinds = {p.subject.garments.bottom.kind if p.subject.garments.bottom else "none" for p in a}
    assert "skirt" in kinds and "trousers" in kinds
    # frames spread over one play of the clip
    from rig.sim.motion import get_motion

    for p in a:
        assert p.rate_hz == pytest.approx(p.frames / get_motion(p.subject.motion).duration_s)


@pytest.mark.parametrize("roll", [0.0, 35.0, -120.0])
def test_calibrated_pose_becomes_a_sim_pose(roll: float) -> None:
    T = look_at_T_world_cam((1.2, -2.0, 1.4), (0.1, 0.2, 0.9), roll_deg=roll)
    pose = _pose_from_T(T)
    back = look_at_T_world_cam(pose["position_m"], pose["look_at_m"], roll_deg=pose["roll_deg"])
    np.testing.assert_allclose(back, T, atol=1e-9)


def test_a_calibration_file_sets_the_camera_layout(tmp_path: Path) -> None:
    """A studio's calibration (poses, lenses) replaces the rig's simulated cameras of the same ids."""
    from calibration.calibfile import CalibrationFile, CameraEntry, save_calibration
    from rig.pifu_data import dataset_rig
    from rig.sim.world import SimCameraHead

    K = [[500.0, 0.0, 330.0], [0.0, 500.0, 195.0], [0.0, 0.0, 1.0]]
    poses = {
        f"cam{i}": look_at_T_world_cam(
            (2.0 * np.cos(a), 2.0 * np.sin(a), 1.1 + 0.1 * i), (0.0, 0.0, 1.0), roll_deg=5.0 * i
        )
        for i, a in enumerate(np.linspace(0.3, 5.0, 4))
    }
    cameras = {
        cid: CameraEntry(
            model="pinhole-radtan",
            width=640,
            height=400,
            K=K,
            dist=[-0.05, 0.01, 0.0, 0.0, 0.0],
            dist_names=["k1", "k2", "p1", "p2", "k3"],
            T_world_cam=T.tolist(),
        )
        for cid, T in poses.items()
    }
    calib = CalibrationFile(
        created="2026-01-01T00:00:00+00:00",
        cameras=cameras,
        reference_camera="cam0",
        world_frame="floor-board",
        target={},
    )
    save_calibration(calib, tmp_path / "calib.yaml")
    cfg = PifuDataConfig.model_validate(
        {"rig": str(REPO / "configs" / "rigs" / "sim-4cam.yaml"), "calibration": str(tmp_path / "calib.yaml")}
    )
    rig = dataset_rig(cfg)
    for i, cam in enumerate(rig.cameras):
        head = SimCameraHead.from_config(cam, i)  # type: ignore[arg-type]
        np.testing.assert_allclose(head.T_world_cam, poses[cam.id], atol=1e-9)
        c = head.colour_camera
        assert (c.width, c.height) == (640, 400)
        np.testing.assert_allclose([c.fx, c.fy, c.cx, c.cy], [500.0, 500.0, 330.0, 195.0], atol=1e-9)
    del cameras["cam3"]
    save_calibration(calib.model_copy(update={"cameras": cameras}), tmp_path / "three.yaml")
    with pytest.raises(ConfigError, match="no camera 'cam3'"):
        dataset_rig(cfg.model_copy(update={"calibration": tmp_path / "three.yaml"}))


def test_train_resume_and_export_through_the_cli(tmp_path: Path) -> None:
    """`rig pifu train` on a tiny config (the analytic sphere of the training tests), resumed with more epochs,
    then `rig pifu export` strips the optimizer; a mistyped --set is one clear line."""
    import yaml

    from reconstruct.pifu.checkpoint import load_checkpoint
    from tests.reconstruct.test_pifu_train import TINY, sphere_example

    data = tmp_path / "data"
    data.mkdir()
    sphere_example().save(data / "sphere_000000.npz")
    cfg = tmp_path / "train.yaml"
    cfg.write_text(
        yaml.safe_dump(
            {
                "kind": "pifu-training",
                "name": "tiny",
                "net": {**TINY, "variant": "rgbd"},
                "train_data": ["data"],
                "val_data": ["data"],
                "optim": {
                    "epochs": 2,
                    "batch_size": 1,
                    "points_per_step": 512,
                    "colour_per_step": 128,
                    "threads": 1,
                },
            }
        )
    )
    run = tmp_path / "run"
    res = runner.invoke(app, ["pifu", "train", "--config", str(cfg), "--out", str(run), "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["last_epoch"]["epoch"] == 2
    res = runner.invoke(
        app, ["pifu", "train", "-c", str(cfg), "-o", str(run), "--set", "optim.epochs=3", "--json"]
    )
    assert res.exit_code == 0, res.output
    assert load_checkpoint(run / "last.pt").epoch == 3 and len(load_checkpoint(run / "last.pt").history) == 3
    model = tmp_path / "model.pt"
    res = runner.invoke(app, ["pifu", "export", str(run / "best.pt"), "--out", str(model)])
    assert res.exit_code == 0, res.output
    ck = load_checkpoint(model, variant="rgbd")
    assert ck.optimizer is None and ck.net.image_size == 64
    assert model.stat().st_size < (run / "last.pt").stat().st_size
    res = runner.invoke(app, ["pifu", "train", "-c", str(cfg), "-o", str(run), "--set", "optim.epochz=4"])
    assert res.exit_code == 2 and "optim.epochz" in " ".join(res.output.split())
    res = runner.invoke(app, ["pifu", "train", "-c", str(cfg), "-o", str(run), "--no-resume"])
    assert res.exit_code == 2 and "already holds a training run" in " ".join(res.output.split())
