"""Camera models the solver estimates, with analytic Jacobians for the bundle adjustment.

Three models, all in OpenCV's conventions (pixel centres at integers, the same coefficient order as
``cv2.projectPoints`` / ``cv2.fisheye.projectPoints``, so results compare and export directly):

- ``pinhole-radtan``: k1 k2 p1 p2 k3 (OpenCV's 5 coefficients, ROS ``plumb_bob``),
- ``pinhole-radtan8``: k1 k2 p1 p2 k3 k4 k5 k6 (OpenCV's rational model, ``CALIB_RATIONAL_MODEL``),
- ``fisheye``: equidistant k1 k2 k3 k4 (``cv2.fisheye``, Kalibr ``equidistant``).

``Intrinsics.project_with_jacobians`` returns pixels and the derivatives with respect to the camera-frame
point and to the parameter vector ``[fx, fy, cx, cy, *dist]``, vectorized over points.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, cast

import cv2
import numpy as np
import numpy.typing as npt

from calibration.camera import PinholeRadtan
from calibration.errors import CameraModelError

F64 = npt.NDArray[np.float64]

CameraModelName = Literal["pinhole-radtan", "pinhole-radtan8", "fisheye"]
N_DIST: dict[str, int] = {"pinhole-radtan": 5, "pinhole-radtan8": 8, "fisheye": 4}
DIST_NAMES: dict[str, tuple[str, ...]] = {
    "pinhole-radtan": ("k1", "k2", "p1", "p2", "k3"),
    "pinhole-radtan8": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
    "fisheye": ("k1", "k2", "k3", "k4"),
}


def check_model(model: str) -> CameraModelName:
    if model not in N_DIST:
        raise CameraModelError(f"unknown camera model '{model}': use one of {', '.join(N_DIST)}")
    return cast(CameraModelName, model)


@dataclass(frozen=True, slots=True)
class Intrinsics:
    """A camera's intrinsics: model, image size, focal lengths, principal point and distortion."""

    model: CameraModelName
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...]

    def __post_init__(self) -> None:
        check_model(self.model)
        if self.width <= 0 or self.height <= 0:
            raise CameraModelError(f"image size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise CameraModelError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if len(self.dist) != N_DIST[self.model]:
            raise CameraModelError(
                f"model {self.model} needs {N_DIST[self.model]} distortion coefficients "
                f"({' '.join(DIST_NAMES[self.model])}), got {len(self.dist)}"
            )

    # -- construction and conversion ------------------------------------------------------------------------
    @classmethod
    def from_params(cls, model: str, width: int, height: int, params: npt.ArrayLike) -> Intrinsics:
        p = np.asarray(params, dtype=np.float64).ravel()
        fx, fy, cx, cy = (float(v) for v in p[:4])
        return cls(check_model(model), width, height, fx, fy, cx, cy, tuple(float(v) for v in p[4:]))

    @classmethod
    def from_K(cls, model: str, width: int, height: int, K: npt.ArrayLike, dist: npt.ArrayLike) -> Intrinsics:
        k = np.asarray(K, dtype=np.float64).reshape(3, 3)
        d = np.asarray(dist, dtype=np.float64).ravel()
        n = N_DIST[check_model(model)]
        d = np.concatenate([d, np.zeros(max(0, n - d.size))])[:n]
        return cls.from_params(model, width, height, [k[0, 0], k[1, 1], k[0, 2], k[1, 2], *d])

    @classmethod
    def from_pinhole(cls, cam: PinholeRadtan, model: str = "pinhole-radtan") -> Intrinsics:
        """From the simulator's / take's ``PinholeRadtan`` (extra coefficients of ``radtan8`` start at 0)."""
        return cls.from_K(model, cam.width, cam.height, cam.K, cam.dist_array)

    @property
    def params(self) -> F64:
        return np.array([self.fx, self.fy, self.cx, self.cy, *self.dist], dtype=np.float64)

    @property
    def n_params(self) -> int:
        return 4 + len(self.dist)

    @property
    def K(self) -> F64:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_array(self) -> F64:
        return np.asarray(self.dist, dtype=np.float64)

    @property
    def is_fisheye(self) -> bool:
        return self.model == "fisheye"

    def to_dict(self) -> dict[str, object]:
        return {
            "model": self.model,
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "dist": list(self.dist),
            "dist_names": list(DIST_NAMES[self.model]),
        }

    @classmethod
    def from_dict(cls, data: dict[str, object]) -> Intrinsics:
        try:
            return cls.from_K(
                str(data["model"]),
                int(cast(int, data["width"])),
                int(cast(int, data["height"])),
                cast(list[list[float]], data["K"]),
                cast(list[float], data["dist"]),
            )
        except KeyError as e:
            raise CameraModelError(f"camera intrinsics need field {e.args[0]!r}") from e

    # -- projection -----------------------------------------------------------------------------------------
    def project(self, points_cam: npt.ArrayLike) -> F64:
        """Camera-frame points (N, 3), z > 0, to distorted pixels (N, 2)."""
        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        xy = p[:, :2] / p[:, 2:3]
        d, _jd, _jk = _distort(self.model, self.dist_array, xy, want_jac=False)
        return np.stack([self.fx * d[:, 0] + self.cx, self.fy * d[:, 1] + self.cy], axis=1)

    def project_with_jacobians(self, points_cam: F64) -> tuple[F64, F64, F64]:
        """Pixels (N, 2), d pixel / d point (N, 2, 3), d pixel / d params (N, 2, 4 + n_dist)."""
        uv, jp, jk = project_params(self.model, self.params, points_cam, want_jac=True)
        assert jp is not None and jk is not None
        return uv, jp, jk

    def undistort_points(self, pixels: npt.ArrayLike) -> F64:
        """Distorted pixels (N, 2) to undistorted normalized coordinates (N, 2), by OpenCV."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        if self.is_fisheye:
            out = cv2.fisheye.undistortPoints(px, self.K, self.dist_array)
        else:
            out = cv2.undistortPoints(
                px,
                self.K,
                self.dist_array,
                criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12),
            )
        return np.asarray(out, dtype=np.float64).reshape(-1, 2)

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same lens at another resolution (e.g. depth aligned to colour at half size)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.model, width, height, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                          (self.cy + 0.5) * sy - 0.5, self.dist)  # fmt: skip

    def with_model(self, model: str) -> Intrinsics:
        """The same K in another model family's coefficient layout (extra coefficients 0, as a start)."""
        model = check_model(model)
        if model == self.model:
            return self
        if (model == "fisheye") != self.is_fisheye:
            return Intrinsics.from_K(model, self.width, self.height, self.K, np.zeros(N_DIST[model]))
        return Intrinsics.from_K(model, self.width, self.height, self.K, self.dist_array)


def project_params(
    model: str, params: F64, points_cam: F64, *, want_jac: bool
) -> tuple[F64, F64 | None, F64 | None]:
    """Projection from a raw parameter vector ``[fx, fy, cx, cy, *dist]`` (no object: the solver's hot path).

    Returns pixels (N, 2) and, with ``want_jac``, d pixel / d point (N, 2, 3) and d pixel / d params (N, 2, P).
    """
    inv_z = 1.0 / points_cam[:, 2]
    xy = points_cam[:, :2] * inv_z[:, None]
    d, jd, jk = _distort(model, params[4:], xy, want_jac=want_jac)
    f = params[0:2]
    uv = d * f + params[2:4]
    if not want_jac or jd is None or jk is None:
        return uv, None, None
    n = points_cam.shape[0]
    jxy = np.zeros((n, 2, 3))  # d xy / d point
    jxy[:, 0, 0] = inv_z
    jxy[:, 1, 1] = inv_z
    jxy[:, 0, 2] = -xy[:, 0] * inv_z
    jxy[:, 1, 2] = -xy[:, 1] * inv_z
    j_point = f[None, :, None] * np.matmul(jd, jxy)
    j_par = np.zeros((n, 2, params.size))
    j_par[:, 0, 0] = d[:, 0]
    j_par[:, 1, 1] = d[:, 1]
    j_par[:, 0, 2] = 1.0
    j_par[:, 1, 3] = 1.0
    j_par[:, :, 4:] = f[None, :, None] * jk
    return uv, j_point, j_par


def _distort(model: str, k: F64, xy: F64, *, want_jac: bool) -> tuple[F64, F64 | None, F64 | None]:
    """Distorted normalized coordinates (N, 2); with ``want_jac`` also d/d xy (N, 2, 2) and d/d k (N, 2, nk)."""
    if model == "fisheye":
        return _distort_fisheye(k, xy, want_jac)
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    r4, r6 = r2 * r2, r2 * r2 * r2
    k1, k2, p1, p2, k3 = k[:5]
    a = 1.0 + k1 * r2 + k2 * r4 + k3 * r6
    da = k1 + 2.0 * k2 * r2 + 3.0 * k3 * r4
    if model == "pinhole-radtan8":
        k4, k5, k6 = k[5:8]
        b = 1.0 + k4 * r2 + k5 * r4 + k6 * r6
        db = k4 + 2.0 * k5 * r2 + 3.0 * k6 * r4
    else:
        b, db = np.ones_like(r2), np.zeros_like(r2)
    radial = a / b
    d_radial = (da * b - a * db) / (b * b)  # d radial / d r2
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    d = np.stack([xd, yd], axis=1)
    if not want_jac:
        return d, None, None
    n = xy.shape[0]
    jd = np.empty((n, 2, 2))
    jd[:, 0, 0] = radial + 2.0 * x * x * d_radial + 2.0 * p1 * y + 6.0 * p2 * x
    jd[:, 0, 1] = 2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
    jd[:, 1, 0] = jd[:, 0, 1]
    jd[:, 1, 1] = radial + 2.0 * y * y * d_radial + 6.0 * p1 * y + 2.0 * p2 * x
    jk = np.zeros((n, 2, k.size))
    for i, rp in ((0, r2), (1, r4), (4, r6)):  # k1, k2, k3
        jk[:, 0, i] = x * rp / b
        jk[:, 1, i] = y * rp / b
    jk[:, 0, 2], jk[:, 1, 2] = 2.0 * x * y, r2 + 2.0 * y * y  # p1
    jk[:, 0, 3], jk[:, 1, 3] = r2 + 2.0 * x * x, 2.0 * x * y  # p2
    if model == "pinhole-radtan8":
        for i, rp in ((5, r2), (6, r4), (7, r6)):  # k4, k5, k6
            jk[:, 0, i] = -x * a * rp / (b * b)
            jk[:, 1, i] = -y * a * rp / (b * b)
    return d, jd, jk


def _distort_fisheye(k: F64, xy: F64, want_jac: bool) -> tuple[F64, F64 | None, F64 | None]:
    r = np.sqrt((xy * xy).sum(axis=1))
    th = np.arctan(r)
    t2 = th * th
    poly = 1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))
    thd = th * poly
    small = r < 1e-9
    r_safe = np.where(small, 1.0, r)
    s = np.where(small, 1.0, thd / r_safe)  # distorted radius / radius
    d = xy * s[:, None]
    if not want_jac:
        return d, None, None
    dthd_dth = 1.0 + t2 * (3.0 * k[0] + t2 * (5.0 * k[1] + t2 * (7.0 * k[2] + t2 * 9.0 * k[3])))
    ds_dr = np.where(small, 0.0, (dthd_dth / (1.0 + r * r) * r - thd) / (r_safe * r_safe))
    unit = xy / r_safe[:, None]
    n = xy.shape[0]
    jd = s[:, None, None] * np.eye(2)[None] + (xy * ds_dr[:, None])[:, :, None] * unit[:, None, :]
    jk = np.empty((n, 2, 4))
    th_over_r = np.where(small, 1.0, th / r_safe)
    for i in range(4):
        jk[:, :, i] = xy * (th_over_r * th ** (2 * i + 2))[:, None]
    return d, jd, jk
