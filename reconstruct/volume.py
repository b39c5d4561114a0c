"""The capture volume: where a subject can be. Points outside it (backdrop, walls, floor) are cut before fusion.

A vertical cylinder standing on the floor. From the take's rig config snapshot: a ``volume`` mapping if the rig
has one (``{centre_m: [x, y], radius_m, z_min_m, z_max_m}``), otherwise the documented default
(:data:`DEFAULT_VOLUME`: radius 1.0 m about the stage centre, 1.5 cm above the floor up to 2.4 m), shrunk where
needed so that it stays 0.3 m away from every camera.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from reconstruct.errors import CameraSetupError


class CaptureVolume(BaseModel):
    """A vertical cylinder in the world frame (metres, z up, floor at z = 0)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    centre_m: tuple[float, float] = Field(
        (0.0, 0.0), description="cylinder axis position on the floor (x, y)"
    )
    radius_m: float = Field(1.0, gt=0.05, le=20.0, description="cylinder radius")
    z_min_m: float = Field(
        0.015, ge=-1.0, le=5.0, description="floor cut: points below this height are dropped"
    )
    z_max_m: float = Field(2.4, gt=0.1, le=20.0, description="points above this height are dropped")

    def contains(self, points_world: npt.NDArray[np.floating[Any]]) -> npt.NDArray[np.bool_]:
        """(N, 3) world points -> (N,) inside the cylinder."""
        dx = points_world[..., 0] - self.centre_m[0]
        dy = points_world[..., 1] - self.centre_m[1]
        z = points_world[..., 2]
        inside: npt.NDArray[np.bool_] = (
            (dx * dx + dy * dy <= self.radius_m**2) & (z >= self.z_min_m) & (z <= self.z_max_m)
        )
        return inside

    def bounds(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Axis-aligned bounding box (min, max) of the cylinder."""
        cx, cy = self.centre_m
        r = self.radius_m
        return np.array([cx - r, cy - r, self.z_min_m]), np.array([cx + r, cy + r, self.z_max_m])


DEFAULT_VOLUME = CaptureVolume()
CAMERA_CLEARANCE_M = 0.3


def volume_from_rig_config(
    rig_config: dict[str, Any], camera_positions_m: npt.ArrayLike | None = None
) -> CaptureVolume:
    """The capture volume of a take from its rig config snapshot (see the module docstring)."""
    raw = rig_config.get("volume")
    if raw is not None:
        try:
            return CaptureVolume.model_validate(raw)
        except ValidationError as e:
            raise CameraSetupError(f"the rig config's volume is invalid: {e}") from e
    vol = DEFAULT_VOLUME
    if camera_positions_m is not None:
        pos = np.asarray(camera_positions_m, dtype=np.float64).reshape(-1, 3)
        if len(pos):
            d = np.hypot(pos[:, 0] - vol.centre_m[0], pos[:, 1] - vol.centre_m[1])
            limit = float(d.min()) - CAMERA_CLEARANCE_M
            if limit < vol.radius_m:
                if limit <= 0.1:
                    raise CameraSetupError(
                        f"a camera stands {d.min():.2f} m from the stage centre: too close for the default "
                        "capture volume; give the rig config a 'volume'"
                    )
                vol = vol.model_copy(update={"radius_m": limit})
    return vol
