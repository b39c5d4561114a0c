"""Validates any config file in ``configs/`` by recognising what it is."""

from __future__ import annotations

from pathlib import Path

from rig.configio import read_yaml
from rig.errors import ConfigError


def check_config_file(path: str | Path) -> str:
    """Loads and validates one YAML config; returns its kind ('rig', 'target', 'reconstruct-preset', 'pifu-training', 'pifu-data'); raises ConfigError."""
    p = Path(path)
    data = read_yaml(p)
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping at the top level, got {type(data).__name__}")
    if "cameras" in data:
        from rig.config import load_rig_config

        load_rig_config(p)
        return "rig"
    if data.get("kind") in ("aprilgrid", "charuco") or "target_type" in data:
        from calibration.errors import TargetError
        from calibration.target_io import load_target

        try:
            load_target(p)
        except TargetError as e:
            raise ConfigError(str(e)) from e
        return "target"
    if data.get("kind") == "reconstruct-preset":
        from reconstruct.errors import ReconstructError
        from reconstruct.jobs import load_preset

        try:
            load_preset(p)
        except ReconstructError as e:
            raise ConfigError(str(e)) from e
        return "reconstruct-preset"
    if data.get("kind") == "pifu-training":
        from reconstruct.errors import ReconstructError
        from reconstruct.pifu.train import load_train_config

        try:
            load_train_config(p)
        except ReconstructError as e:
            raise ConfigError(str(e)) from e
        return "pifu-training"
    if data.get("kind") == "pifu-data":
        from rig.pifu_data import load_data_config

        load_data_config(p)
        return "pifu-data"
    raise ConfigError(
        f"{p}: not a known config (a rig has 'cameras', a target has 'kind: aprilgrid|charuco', a "
        "reconstruction preset has 'kind: reconstruct-preset', a PIFu training config 'kind: pifu-training', a PIFu data set 'kind: pifu-data'); "
        "see configs/ for examples"
    )
