"""The world frame: metres, z up, from a board lying on the floor (or a chosen tag on it).

The printed face of a board lying face up looks at the ceiling, so its viewer-facing frame (x right, y up
the print, z out of the print: ``target.R_board_face``) becomes the world: x and y along the board's edges on
the floor, z up. The origin is the board frame's origin, the board's centre, or one corner (e.g. a chosen
tag's bottom-left corner: AprilGrid corner id ``tag * 4 + 1``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from calibration.errors import CalibrationError
from calibration.targets import AprilGridTarget, CharucoTarget
from calibration.transforms import invert_T, make_T

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class WorldFrameSpec:
    """How to place the world: from the board pose of ``view`` (the board lying on the floor)."""

    view: int
    origin: Literal["board", "centre", "corner"] = "board"
    corner_id: int | None = None  # with origin="corner"


def T_board_world(target: AprilGridTarget | CharucoTarget, spec: WorldFrameSpec) -> F64:
    """World frame expressed in the board frame (world -> board)."""
    R = target.R_board_face  # face frame -> board frame
    if spec.origin == "board":
        o = np.zeros(3)
    elif spec.origin == "centre":
        o = target.centre_m
    else:
        if spec.corner_id is None:
            raise CalibrationError(
                "origin 'corner' needs a corner id (AprilGrid: tag * 4 + 1 for a tag's corner)"
            )
        o = target.board_points([spec.corner_id])[0]
    return make_T(R, o)


def world_from_floor_board(
    T_ref_board: F64, target: AprilGridTarget | CharucoTarget, spec: WorldFrameSpec, cam_centres_ref: F64
) -> F64:
    """T_world_ref for a board lying face up on the floor; raises if the cameras end up under the floor."""
    T_ref_world = T_ref_board @ T_board_world(target, spec)
    T_world_ref = invert_T(T_ref_world)
    z = cam_centres_ref @ T_world_ref[:3, :3].T + T_world_ref[:3, 3]
    if np.mean(z[:, 2]) < 0:
        raise CalibrationError(
            f"with view {spec.view} as the floor board the cameras are below the floor (mean height "
            f"{np.mean(z[:, 2]):.2f} m): pick a view where the board lies face up on the floor"
        )
    return T_world_ref


def up_direction(T_world_ref: F64) -> F64:
    """The world's up direction (z) in the reference frame."""
    return np.asarray(T_world_ref[2, :3], dtype=np.float64)
