"""Undistortion of aligned depth and colour into an ideal pinhole image.

The pinhole image keeps the lens's focal lengths and grows its canvas to hold the whole field of view (with
barrel distortion the periphery of the sensor lands outside an image of the original size: up to a third of
an Azure Kinect depth image would be lost). The map is computed once per camera
(``cv2.initUndistortRectifyMap``); depth is remapped nearest-neighbour (never interpolated across depth
edges), colour bilinearly.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from calibration.camera import PinholeRadtan

U8 = npt.NDArray[np.uint8]
U16 = npt.NDArray[np.uint16]
F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

MAX_GROWTH = 2.0  # the canvas grows at most this much per axis (very wide lenses keep their centre)


def _canvas(camera: PinholeRadtan) -> tuple[F64, int, int]:
    """K and size of the undistorted image that holds every pixel of ``camera`` at its focal lengths."""
    w, h = camera.width, camera.height
    if not any(camera.dist):
        return camera.K, w, h
    n = 64
    us, vs = np.linspace(-0.5, w - 0.5, n), np.linspace(-0.5, h - 0.5, n)
    border = np.concatenate(
        [
            np.column_stack([us, np.full(n, -0.5)]),
            np.column_stack([us, np.full(n, h - 0.5)]),
            np.column_stack([np.full(n, -0.5), vs]),
            np.column_stack([np.full(n, w - 0.5), vs]),
        ]
    )
    xy = camera.undistort_to_normalized(border)
    px = xy[:, 0] * camera.fx
    py = xy[:, 1] * camera.fy
    lo_x = max(float(px.min()), -camera.cx - 0.5 - (MAX_GROWTH - 1) * w / 2)
    hi_x = min(float(px.max()), w - 0.5 - camera.cx + (MAX_GROWTH - 1) * w / 2)
    lo_y = max(float(py.min()), -camera.cy - 0.5 - (MAX_GROWTH - 1) * h / 2)
    hi_y = min(float(py.max()), h - 0.5 - camera.cy + (MAX_GROWTH - 1) * h / 2)
    lo_x, lo_y = min(lo_x, -camera.cx - 0.5), min(lo_y, -camera.cy - 0.5)  # never smaller than the sensor
    hi_x, hi_y = max(hi_x, w - 0.5 - camera.cx), max(hi_y, h - 0.5 - camera.cy)
    new_w, new_h = math.ceil(hi_x - lo_x), math.ceil(hi_y - lo_y)
    K = np.array([[camera.fx, 0.0, -lo_x - 0.5], [0.0, camera.fy, -lo_y - 0.5], [0.0, 0.0, 1.0]])
    return K, new_w, new_h


class DepthUndistorter:
    """Remaps images of one camera's (distorted) depth stream to the undistorted pinhole ``K``, ``size``."""

    def __init__(self, camera: PinholeRadtan) -> None:
        self.camera = camera
        self.identity = not any(camera.dist)
        self.K, self.width, self.height = _canvas(camera)
        self._map1, self._map2 = cv2.initUndistortRectifyMap(
            camera.K, camera.dist_array, None, self.K, (self.width, self.height), cv2.CV_16SC2
        )
        # unit-z rays of the undistorted pinhole image (h, w): x/z, y/z
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float32), np.arange(self.height, dtype=np.float32))
        self.ray_x: F32 = ((u - self.K[0, 2]) / self.K[0, 0]).astype(np.float32)
        self.ray_y: F32 = ((v - self.K[1, 2]) / self.K[1, 1]).astype(np.float32)

    def depth(self, depth_mm: U16) -> U16:
        """Distorted depth (h, w) uint16 mm -> undistorted, nearest neighbour, 0 where nothing maps."""
        if self.identity:
            return depth_mm
        out = cv2.remap(depth_mm, self._map1, self._map2, cv2.INTER_NEAREST, borderValue=0)
        return np.asarray(out, dtype=np.uint16)

    def colour(self, colour_bgr: U8) -> U8:
        """Colour at any resolution of the same lens -> undistorted like the depth (RGB)."""
        h, w = self.camera.height, self.camera.width
        img: npt.NDArray[Any] = colour_bgr
        if img.shape[:2] != (h, w):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        if not self.identity:
            img = cv2.remap(img, self._map1, self._map2, cv2.INTER_LINEAR, borderValue=(0, 0, 0))
        return np.asarray(cv2.cvtColor(np.asarray(img, np.uint8), cv2.COLOR_BGR2RGB), np.uint8)
