"""Builds the simulated world a rig config describes: stage, subjects, calibration targets, cameras."""

from __future__ import annotations

from pathlib import Path

from rig.config import RigConfig
from rig.sim.board import CalibrationBoard
from rig.sim.subject import build_subject
from rig.sim.world import World, WorldObject


def build_world(rig: RigConfig, base_dir: Path | None = None) -> World:
    """The world of ``rig.sim``: studio, the subjects and targets it lists, and every sim camera.

    ``base_dir`` resolves relative mesh paths of bring-your-own subjects (the rig file's folder).
    """
    world = World.from_config(rig)
    positions = [h.T_world_cam[:3, 3].copy() for h in world.cameras]
    objects: list[WorldObject] = [
        build_subject(s, seed=rig.sim.seed + i, base_dir=base_dir) for i, s in enumerate(rig.sim.subjects)
    ]
    objects += [CalibrationBoard.from_config(b, positions) for b in rig.sim.boards]
    world.objects.extend(objects)
    world.motion_blur_samples = rig.sim.motion_blur_samples
    return world
