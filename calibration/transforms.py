"""Rigid transforms as 4x4 float64 matrices, named by direction: ``T_a_b`` maps frame-b points into frame a."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]


def make_T(R: npt.ArrayLike, t: npt.ArrayLike) -> F64:
    """Builds a 4x4 transform from a 3x3 rotation and a translation."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_T(T: npt.ArrayLike) -> F64:
    """Inverse of a rigid transform, without a general matrix inverse."""
    T = np.asarray(T, dtype=np.float64)
    R = T[:3, :3]
    return make_T(R.T, -R.T @ T[:3, 3])


def apply_T(T: npt.ArrayLike, points: npt.ArrayLike) -> F64:
    """Applies a transform to points (N, 3)."""
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    return np.asarray(p @ T[:3, :3].T + T[:3, 3], dtype=np.float64)


def rotation_about(axis: npt.ArrayLike, angle_rad: float) -> F64:
    """Rotation matrix about a unit axis (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.asarray(
        np.eye(3) + np.sin(angle_rad) * K + (1.0 - np.cos(angle_rad)) * (K @ K), dtype=np.float64
    )


def look_at_T_world_cam(
    position_m: npt.ArrayLike,
    target_m: npt.ArrayLike,
    up: npt.ArrayLike = (0.0, 0.0, 1.0),
    roll_deg: float = 0.0,
) -> F64:
    """Pose of an OpenCV camera (x right, y down, z forward) at ``position_m`` looking at ``target_m``.

    ``roll_deg`` turns the camera about its optical axis (90 gives a portrait image).
    """
    c = np.asarray(position_m, dtype=np.float64)
    z = np.asarray(target_m, dtype=np.float64) - c
    norm = np.linalg.norm(z)
    if norm < 1e-9:
        raise ValueError("camera position and look-at target coincide: move one of them")
    z /= norm
    up_v = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up_v)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("camera looks along its up vector: choose another up vector or target")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    if roll_deg:
        R = R @ rotation_about((0.0, 0.0, 1.0), np.deg2rad(roll_deg))
    return make_T(R, c)
