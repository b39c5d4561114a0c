"""Camera models: pinhole with OpenCV's radial-tangential distortion (k1, k2, p1, p2, k3)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from calibration.errors import CameraModelError

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class PinholeRadtan:
    """A pinhole camera with radial-tangential distortion, in OpenCV's conventions.

    Pixel centres are at integer coordinates (OpenCV): pixel (0, 0) covers [-0.5, 0.5]^2.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise CameraModelError(f"image size must be positive, got {self.width}x{self.height}")
        if self.fx <= 0 or self.fy <= 0:
            raise CameraModelError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if len(self.dist) != 5:
            raise CameraModelError(
                f"radtan distortion needs 5 coefficients (k1 k2 p1 p2 k3), got {len(self.dist)}"
            )

    @classmethod
    def from_fov(
        cls,
        width: int,
        height: int,
        hfov_deg: float,
        dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0),
    ) -> PinholeRadtan:
        """Square pixels, principal point at the image centre, focal length from the horizontal field of view."""
        if not 1.0 < hfov_deg < 179.0:
            raise CameraModelError(f"horizontal field of view must be in (1, 179) degrees, got {hfov_deg}")
        f = 0.5 * width / np.tan(np.deg2rad(hfov_deg) / 2.0)
        return cls(width, height, float(f), float(f), (width - 1) / 2.0, (height - 1) / 2.0, dist)

    @property
    def K(self) -> F64:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_array(self) -> F64:
        return np.asarray(self.dist, dtype=np.float64)

    def scaled(self, width: int, height: int) -> PinholeRadtan:
        """The same lens seen at another resolution (e.g. depth aligned to colour at half size)."""
        sx, sy = width / self.width, height / self.height
        return PinholeRadtan(
            width,
            height,
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            self.dist,
        )

    def distort_normalized(self, xy: npt.ArrayLike) -> F64:
        """Applies the distortion to normalized image coordinates (N, 2)."""
        p = np.asarray(xy, dtype=np.float64)
        k1, k2, p1, p2, k3 = self.dist
        x, y = p[:, 0], p[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.stack([xd, yd], axis=1)

    def project(self, points_cam: npt.ArrayLike) -> F64:
        """Projects camera-frame points (N, 3) to distorted pixel coordinates (N, 2). Points need z > 0."""
        p = np.asarray(points_cam, dtype=np.float64)
        xy = p[:, :2] / p[:, 2:3]
        d = self.distort_normalized(xy)
        return np.stack([self.fx * d[:, 0] + self.cx, self.fy * d[:, 1] + self.cy], axis=1)

    def _distortion_jacobian(self, xy: F64) -> F64:
        """d(distorted)/d(undistorted) for normalized coordinates (N, 2), as (N, 2, 2)."""
        k1, k2, p1, p2, k3 = self.dist
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        d_radial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
        J = np.empty((xy.shape[0], 2, 2))
        J[:, 0, 0] = radial + 2.0 * x * x * d_radial + 2.0 * p1 * y + 6.0 * p2 * x
        J[:, 0, 1] = 2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
        J[:, 1, 0] = 2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
        J[:, 1, 1] = radial + 2.0 * y * y * d_radial + 6.0 * p1 * y + 2.0 * p2 * x
        return J

    def undistort_to_normalized(self, pixels: npt.ArrayLike, iterations: int = 12) -> F64:
        """Inverts projection: distorted pixels (N, 2) to undistorted normalized coordinates (N, 2).

        Newton's method on the distortion polynomial, vectorized; converges to ~1e-12 within the image for
        any lens whose distortion is monotonic over it.
        """
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        target = (px - [self.cx, self.cy]) / [self.fx, self.fy]
        if not any(self.dist):
            return np.asarray(target, dtype=np.float64)
        xy = target.copy()
        for _ in range(iterations):
            residual = self.distort_normalized(xy) - target
            step = np.linalg.solve(self._distortion_jacobian(xy), residual[:, :, None])[:, :, 0]
            xy -= step
            if np.max(np.abs(step)) < 1e-13:
                break
        return np.asarray(xy, dtype=np.float64)

    def pixel_rays(self) -> F64:
        """Unit-z ray directions (H, W, 3) in the camera frame through every (distorted) pixel centre."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        xy = self.undistort_to_normalized(np.stack([u.ravel(), v.ravel()], axis=1))
        rays = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        return rays.reshape(self.height, self.width, 3)

    def to_dict(self) -> dict[str, object]:
        return {
            "model": "pinhole-radtan",
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "dist_k1_k2_p1_p2_k3": list(self.dist),
        }
