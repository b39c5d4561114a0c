"""Every file in configs/ loads and validates; mistakes give one clear message naming file and field."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from rig.config import RigConfig, load_rig_config
from rig.configcheck import check_config_file
from rig.configio import dump_model
from rig.errors import ConfigError

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
ALL = sorted(CONFIGS.rglob("*.yaml"))


def test_there_are_configs() -> None:
    names = {p.relative_to(CONFIGS).as_posix() for p in ALL}
    assert {"rigs/sim-4cam.yaml", "rigs/sim-8cam.yaml", "rigs/oak-4cam.yaml"} <= names


@pytest.mark.parametrize("path", ALL, ids=[p.relative_to(CONFIGS).as_posix() for p in ALL])
def test_every_config_validates(path: Path) -> None:
    check_config_file(path)


@pytest.mark.parametrize("name", ["sim-4cam", "sim-8cam", "oak-4cam"])
def test_rig_round_trips_through_yaml(name: str, tmp_path: Path) -> None:
    rig = load_rig_config(CONFIGS / "rigs" / f"{name}.yaml")
    saved = tmp_path / "saved.yaml"
    saved.write_text(dump_model(rig))
    assert load_rig_config(saved) == rig


def test_rigs_have_the_documented_layout() -> None:
    four = load_rig_config(CONFIGS / "rigs" / "sim-4cam.yaml")
    eight = load_rig_config(CONFIGS / "rigs" / "sim-8cam.yaml")
    oak = load_rig_config(CONFIGS / "rigs" / "oak-4cam.yaml")
    assert len(four.cameras) == 4 and all(c.kind == "sim" for c in four.cameras)
    assert len(eight.cameras) == 8
    assert len(oak.cameras) == 4 and all(c.kind == "oak" for c in oak.cameras)


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "rig.yaml"
    p.write_text(text)
    return p


def _error(path: Path) -> str:
    with pytest.raises(ConfigError) as info:
        load_rig_config(path)
    return str(info.value)


def test_typo_in_field_names_file_field_and_suggestion(tmp_path: Path) -> None:
    p = _write(
        tmp_path, "name: x\ncameras:\n  - {id: cam0, kind: sim, fsp: 30, pose: {position_m: [0, -2, 1]}}\n"
    )
    msg = _error(p)
    assert str(p) in msg
    assert "cameras[0].fsp" in msg
    assert "did you mean 'fps'" in msg


def test_bad_enum_value_lists_allowed(tmp_path: Path) -> None:
    p = _write(
        tmp_path,
        "name: x\ncameras:\n  - {id: cam0, kind: sim, pose: {position_m: [0, -2, 1]}, colour: {encoding: jpeg}}\n",
    )
    msg = _error(p)
    assert "cameras[0].colour.encoding" in msg
    assert "'mjpeg'" in msg and "'h265'" in msg and "'jpeg'" in msg


def test_unknown_backend_kind(tmp_path: Path) -> None:
    p = _write(tmp_path, "name: x\ncameras:\n  - {id: cam0, kind: webcam}\n")
    msg = _error(p)
    assert "cameras[0]" in msg and "'sim'" in msg and "'oak'" in msg


def test_duplicate_camera_ids(tmp_path: Path) -> None:
    cam = "{id: cam0, kind: sim, pose: {position_m: [0, -2, 1]}}"
    msg = _error(_write(tmp_path, f"name: x\ncameras:\n  - {cam}\n  - {cam}\n"))
    assert "cam0" in msg and "twice" in msg


def test_auto_exposure_refused_when_synced(tmp_path: Path) -> None:
    p = _write(
        tmp_path,
        "name: x\ncameras:\n  - {id: cam0, kind: sim, pose: {position_m: [0, -2, 1]}, exposure: {mode: auto}}\n",
    )
    assert "manual" in _error(p)


def test_broken_yaml_reports_line(tmp_path: Path) -> None:
    msg = _error(_write(tmp_path, "name: x\ncameras: [\n"))
    assert "line" in msg and "not valid YAML" in msg


def test_missing_file(tmp_path: Path) -> None:
    assert "no such file" in _error(tmp_path / "absent.yaml")


def test_resolution_text_form() -> None:
    rig = RigConfig.model_validate(
        {
            "name": "x",
            "cameras": [
                {
                    "id": "c",
                    "kind": "sim",
                    "pose": {"position_m": [0, -2, 1]},
                    "colour": {"resolution": "640x480"},
                }
            ],
        }
    )
    assert rig.cameras[0].colour.resolution.width == 640


def test_cli_reports_error_without_traceback(tmp_path: Path) -> None:
    p = _write(
        tmp_path, "name: x\ncameras:\n  - {id: cam0, kind: sim, fsp: 30, pose: {position_m: [0, -2, 1]}}\n"
    )
    rig = Path(sys.executable).parent / "rig"
    proc = subprocess.run(
        [str(rig), "sim", "preview", "--config", str(p)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 2
    assert "did you mean 'fps'" in proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout


def test_configuration_reference_is_current() -> None:
    script = Path(__file__).resolve().parents[1] / "scripts" / "gen_config_docs.py"
    proc = subprocess.run(
        [sys.executable, str(script), "--check"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
