"""The ray caster puts geometry where the camera model says it is, distortion included."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from calibration.camera import PinholeRadtan
from calibration.transforms import apply_T, invert_T, look_at_T_world_cam
from rig.sim.render import SceneSnapshot, render
from rig.sim.scene import MeshFrame, constant_albedo

CAM = PinholeRadtan.from_fov(640, 400, 80.0, (-0.1, 0.02, 0.001, -0.0005, 0.0))


def _plane(z_world: float = 0.0, half: float = 5.0) -> MeshFrame:
    v = np.array(
        [[-half, -half, z_world], [half, -half, z_world], [half, half, z_world], [-half, half, z_world]]
    )
    return MeshFrame(
        "plane", v.astype(np.float32), np.array([[0, 1, 2], [0, 2, 3]], np.int32), constant_albedo((0.5,) * 3)
    )


def _sphere(radius: float, centre: tuple[float, float, float]) -> MeshFrame:
    s = o3d.geometry.TriangleMesh.create_sphere(radius, 200)
    s.translate(centre)
    return MeshFrame(
        "sphere",
        np.asarray(s.vertices, np.float32),
        np.asarray(s.triangles, np.int32),
        constant_albedo((0.8, 0.4, 0.2)),
        is_subject=True,
    )


def test_depth_of_a_plane_is_exact() -> None:
    # camera 2 m above the floor looking straight down
    T = look_at_T_world_cam((0, 0, 2.0), (0, 0, 0), up=(0, 1, 0))
    view = render([_plane()], CAM, T)
    assert np.all(np.isfinite(view.z_m))
    np.testing.assert_allclose(view.z_m, 2.0, atol=1e-5)


def test_sphere_depth_matches_analytic_surface() -> None:
    T = look_at_T_world_cam((0, -3.0, 1.0), (0, 0, 1.0))
    view = render([_sphere(0.5, (0, 0, 1.0))], CAM, T)
    hit = np.isfinite(view.z_m)
    assert 0.02 < hit.mean() < 0.5
    rays = CAM.pixel_rays()[hit]
    p_cam = rays * view.z_m[hit][:, None]
    p_world = apply_T(T, p_cam)
    r = np.linalg.norm(p_world - [0, 0, 1.0], axis=1)
    # a 200-segment tessellation sits inside the true sphere by at most ~0.1 mm
    assert np.max(np.abs(r - 0.5)) < 3e-4


def test_distorted_projection_lands_on_the_rendered_point() -> None:
    """A small bright patch rendered through a distorted lens appears where PinholeRadtan.project puts it."""
    T = look_at_T_world_cam((0, -3.0, 1.0), (0, 0, 1.0))
    centre = np.array([0.9, 0.0, 1.6])  # off-axis, where distortion is strong
    blob = _sphere(0.03, tuple(centre))
    view = render([blob], CAM, T, supersample=1)
    ys, xs = np.nonzero(np.isfinite(view.z_m))
    assert xs.size > 10
    seen = np.array([xs.mean(), ys.mean()])
    predicted = CAM.project(apply_T(invert_T(T), centre[None]))[0]
    assert np.linalg.norm(seen - predicted) < 0.5


def test_snapshot_renders_many_cameras_and_names_objects() -> None:
    snap = SceneSnapshot([_plane(), _sphere(0.4, (0, 0, 1.0))])
    for angle in np.linspace(0, 2 * np.pi, 4, endpoint=False):
        pos = (2.5 * np.cos(angle), 2.5 * np.sin(angle), 1.2)
        view = snap.render(CAM, look_at_T_world_cam(pos, (0, 0, 1.0)))
        centre = view.object_index[200, 320]
        assert view.names[centre] == "sphere"
        assert (view.object_index == view.names.index("plane")).any()
        assert view.rgb.shape == (400, 640, 3) and view.rgb.dtype == np.float32
