"""Builds the simulated world a rig config describes: stage, subjects, calibration targets, cameras."""

from __future__ import annotations

from rig.config import RigConfig
from rig.sim.world import World, WorldObject


def build_world(rig: RigConfig) -> World:
    """The world of ``rig.sim``: studio, the subjects and targets it lists, and every sim camera."""
    objects: list[WorldObject] = []
    return World.from_config(rig, objects)
