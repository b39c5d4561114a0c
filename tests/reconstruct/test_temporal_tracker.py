"""The ED tracker: its normal equations against finite differences of its energy, and tracking a known
non-rigid motion of a synthetic shape seen by four depth cameras (rendered by Open3D's ray caster)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import open3d as o3d
import pytest

from reconstruct.temporal import kernels
from reconstruct.temporal.tracker import (
    DeformationGraph,
    DepthView,
    Matches,
    Surface,
    TargetFrame,
    TrackingError,
    TrackParams,
    _pattern,
    track,
)

F64 = npt.NDArray[np.float64]


def _look_at(pos: F64, target: F64) -> F64:
    z = target - pos
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, pos
    return T


K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])
W, H = 320, 240
CAMS = [
    _look_at(np.array([2.0 * np.cos(a), 2.0 * np.sin(a), 1.0]), np.array([0.0, 0.0, 1.0]))
    for a in np.linspace(0.0, 2.0 * np.pi, 4, endpoint=False)
]


def _blob() -> tuple[F64, npt.NDArray[np.int32]]:
    """A lumpy ellipsoid (no symmetry a surface could slide along), 0.5 x 0.4 x 1.0 m, centred at z = 1 m."""
    m = o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=60)
    u = np.asarray(m.vertices).copy()
    th, ph = np.arccos(np.clip(u[:, 2], -1, 1)), np.arctan2(u[:, 1], u[:, 0])
    r = 0.25 * (1 + 0.12 * np.sin(3 * th) * np.cos(2 * ph) + 0.08 * np.cos(5 * ph) * np.sin(th))
    v = u * r[:, None] * np.array([1.0, 0.8, 2.0])
    v[:, 2] += 1.0
    return v, np.asarray(m.triangles, np.int32)


def _deform(v: F64, twist_deg: float, bend_m: float) -> F64:
    """A twist about z growing with height and a sideways bend: smooth, non-rigid."""
    s = v[:, 2] - 0.5
    a = np.deg2rad(twist_deg) * s
    out = v.copy()
    out[:, 0] = np.cos(a) * v[:, 0] - np.sin(a) * v[:, 1] + bend_m * s**2
    out[:, 1] = np.sin(a) * v[:, 0] + np.cos(a) * v[:, 1]
    return out


def _views(v: F64, f: npt.NDArray[np.int32], noise_m: float, seed: int) -> list[DepthView]:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    u, w = np.meshgrid(np.arange(W), np.arange(H))
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (w - K[1, 2]) / K[1, 1], np.ones((H, W))], axis=-1)
    rng = np.random.default_rng(seed)
    out = []
    for i, T in enumerate(CAMS):
        d = rays_cam @ T[:3, :3].T
        rays = np.concatenate([np.broadcast_to(T[:3, 3], d.shape), d], axis=-1).astype(np.float32)
        z = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()  # along unit-z rays: depth
        z = np.where(np.isfinite(z), z + rng.normal(0.0, noise_m, z.shape), 0.0).astype(np.float32)
        out.append(DepthView(f"cam{i}", K, T, z))
    return out


def test_normal_equations_are_the_gradient_and_gauss_newton_hessian_of_the_energy() -> None:
    """b = J^T r and H = J^T J of every term, checked against central differences of the energy (no robust
    loss: residuals below the Huber threshold) around a perturbed state."""
    rng = np.random.default_rng(3)
    g = rng.normal(0, 0.05, (5, 3))
    R = np.stack([_rot(rng.normal(0, 0.2, 3)) for _ in range(5)])
    t = rng.normal(0, 0.01, (5, 3))
    v = rng.normal(0, 0.05, (12, 3))
    idx = np.stack([rng.choice(5, 3, replace=False) for _ in range(12)]).astype(np.int32)
    w = rng.uniform(0.1, 1.0, (12, 3))
    w /= w.sum(axis=1, keepdims=True)
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [4, 0], [1, 3]], np.int32)
    q = rng.normal(0, 0.05, (12, 3))
    qn = rng.normal(0, 1, (12, 3))
    qn /= np.linalg.norm(qn, axis=1, keepdims=True)
    point = np.arange(12, dtype=np.int32)
    targets = rng.normal(0, 0.05, (12, 3))
    tnormals = rng.normal(0, 1, (12, 3))  # half the matches count only tangentially, half whole
    tnormals /= np.linalg.norm(tnormals, axis=1, keepdims=True)
    tnormals[::2] = 0.0
    row_ptr, cols = _pattern(5, [idx], edges)
    big = 10.0  # Huber threshold far above every residual: plain least squares

    def energy(state: F64) -> float:
        R2, t2 = np.empty_like(R), np.empty_like(t)
        kernels.apply_increment(R, t, state.reshape(5, 6), R2, t2)
        x = np.empty_like(v)
        kernels.warp_points(v, np.zeros((0, 3)), idx, w, g, R2, t2, x, x[:0])
        e = kernels.point_to_plane_energy(point, q, qn, 12, x, 1.0, big)
        e += kernels.point_to_point_energy(x, targets, tnormals, 2.0, big)
        e += kernels.smoothness_energy(edges, g, R2, t2, 3.0)
        return float(e)

    Hb = np.zeros((cols.shape[0], 6, 6))
    b = np.zeros((5, 6))
    x = np.empty_like(v)
    kernels.warp_points(v, np.zeros((0, 3)), idx, w, g, R, t, x, x[:0])
    kernels.assemble_point_to_plane(Hb, b, row_ptr, cols, point, q, qn, 12, x, v, idx, w, g, R, 1.0, big)
    kernels.assemble_point_to_point(Hb, b, row_ptr, cols, x, targets, tnormals, v, idx, w, g, R, 2.0, big)
    kernels.assemble_smoothness(Hb, b, row_ptr, cols, edges, g, R, t, 3.0)
    eps = 1e-6
    grad = np.zeros(30)
    for i in range(30):
        d = np.zeros(30)
        d[i] = eps
        grad[i] = (energy(d) - energy(-d)) / (2 * eps)
    # energy = sum r^2, so its gradient is 2 J^T r
    np.testing.assert_allclose(grad, 2.0 * b.ravel(), rtol=1e-5, atol=1e-8)
    # the Gauss-Newton Hessian times a direction against the change of the gradient along it, for a
    # linearised residual: compare J^T J d with (J^T r(d) - J^T r(-d)) / 2 computed from assembled gradients
    dense = np.zeros((30, 30))
    for i in range(5):
        for blk in range(row_ptr[i], row_ptr[i + 1]):
            j = cols[blk]
            dense[6 * i : 6 * i + 6, 6 * j : 6 * j + 6] = Hb[blk]
    np.testing.assert_allclose(dense, dense.T, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(dense) > -1e-10)
    # second differences of the energy along random directions: 2 d^T H d up to the residuals' curvature
    for _ in range(5):
        d = rng.normal(0, 1, 30)
        d *= 1e-4 / np.linalg.norm(d)
        second = (energy(d) - 2 * energy(np.zeros(30)) + energy(-d)) / 1.0
        assert second == pytest.approx(2.0 * d @ dense @ d, rel=0.05)


def _rot(w: F64) -> F64:
    out = np.empty((1, 3, 3))
    kernels.apply_increment(
        np.eye(3)[None], np.zeros((1, 3)), np.concatenate([w, np.zeros(3)])[None], out, np.zeros((1, 3))
    )
    return out[0]


def test_the_pcg_solves_a_block_system_to_its_direct_solution() -> None:
    rng = np.random.default_rng(1)
    n = 7
    edges = np.array([[i, (i + 1) % n] for i in range(n)] + [[0, 3]], np.int32)
    row_ptr, cols = _pattern(n, [], edges)
    A = rng.normal(0, 1, (6 * n, 6 * n))
    dense = A @ A.T + 6 * n * np.eye(6 * n)
    mask = np.zeros((n, n), bool)
    for i in range(n):
        mask[i, cols[row_ptr[i] : row_ptr[i + 1]]] = True
    dense *= np.kron(mask, np.ones((6, 6)))  # only the pattern's blocks (still SPD: diagonally dominant)
    dense += 12 * n * np.eye(6 * n)
    Hb = np.stack(
        [
            dense[6 * i : 6 * i + 6, 6 * j : 6 * j + 6]
            for i in range(n)
            for j in cols[row_ptr[i] : row_ptr[i + 1]]
        ]
    )
    b = rng.normal(0, 1, (n, 6))
    x, used = kernels.pcg(Hb, row_ptr, cols, b, 200, 1e-12)
    np.testing.assert_allclose(x.ravel(), np.linalg.solve(dense, b.ravel()), rtol=1e-8, atol=1e-10)
    assert 0 < used < 200


@pytest.mark.parametrize("noise_m", [0.0, 0.003])
def test_tracks_a_known_non_rigid_motion_seen_by_four_depth_cameras(noise_m: float) -> None:
    v0, f = _blob()
    v1 = _deform(v0, twist_deg=6.0, bend_m=0.03)
    source = TargetFrame(_views(v0, f, noise_m, 1)).surface(0.015)
    target = TargetFrame(_views(v1, f, noise_m, 2))
    field = track(source, target, TrackParams())
    x, _, conf = field.warp(v0)
    motion = np.linalg.norm(v1 - v0, axis=1)
    error = np.linalg.norm(x - v1, axis=1)
    print(
        f"noise {noise_m * 1e3:.0f} mm: true motion {1e3 * motion.mean():.1f} mm, tracked {1e3 * error.mean():.2f} mm"
    )
    assert motion.mean() > 0.012  # the motion is real ...
    assert error.mean() < 0.35 * motion.mean()  # ... and the tracker follows most of it
    assert np.percentile(error, 95) < 0.5 * np.percentile(motion, 95)
    assert field.stats["residual_mean_m"] < 0.004 + noise_m
    assert field.stats["observed_share"] > 0.95 and conf.mean() > 0.5
    # without the non-rigid part (rigid pre-alignment only) it is clearly worse: the ED solve does the work
    rigid_only = track(source, target, TrackParams(iterations=0))
    xr, _, _ = rigid_only.warp(v0)
    assert np.linalg.norm(xr - v1, axis=1).mean() > 1.5 * error.mean()


def test_sparse_matches_pull_the_surface_along_itself() -> None:
    """A shape sliding along its own surface (a sphere turning about its centre) is invisible to the depth
    term; exact matches make the tracker follow it."""
    m = o3d.geometry.TriangleMesh.create_sphere(0.3, resolution=40)
    v0 = np.asarray(m.vertices) + np.array([0.0, 0.0, 1.0])
    f = np.asarray(m.triangles, np.int32)
    R = _rot(np.array([0.0, 0.0, np.deg2rad(4.0)]))
    v1 = (v0 - [0, 0, 1.0]) @ R.T + [0, 0, 1.0]
    source = TargetFrame(_views(v0, f, 0.0, 1)).surface(0.015)
    target = TargetFrame(_views(v1, f, 0.0, 2))
    motion = np.linalg.norm(v1 - v0, axis=1).mean()
    plain, _, _ = track(source, target, TrackParams()).warp(v0)
    pick = np.random.default_rng(0).choice(v0.shape[0], 300, replace=False)
    matched, _, _ = track(source, target, TrackParams(feature_weight=10.0), Matches(v0[pick], v1[pick])).warp(
        v0
    )
    e_plain = np.linalg.norm(plain - v1, axis=1).mean()
    e_matched = np.linalg.norm(matched - v1, axis=1).mean()
    assert e_plain > 0.6 * motion  # the depth alone does not see the turn
    assert e_matched < 0.2 * motion


def test_bad_input_is_a_tracking_error() -> None:
    v0, f = _blob()
    target = TargetFrame(_views(v0, f, 0.0, 1))
    with pytest.raises(TrackingError, match="too few"):
        track(Surface(np.zeros((3, 3)), np.tile([0.0, 0.0, 1.0], (3, 1))), target)
    with pytest.raises(TrackingError, match="no camera"):
        TargetFrame([])
    with pytest.raises(TrackingError, match="empty"):
        DeformationGraph.sample(Surface(np.zeros((0, 3)), np.zeros((0, 3))), 0.05, 8, 4)


def test_compiled_point_and_normal_maps_equal_the_numpy_ones() -> None:
    from reconstruct.temporal.tracker import point_normal_maps, point_normal_maps_numpy

    v0, f = _blob()
    for view in _views(v0, f, 0.002, 5):
        P1, N1 = point_normal_maps(view)
        P2, N2 = point_normal_maps_numpy(view)
        assert np.any(N1 != 0)
        np.testing.assert_array_equal(np.any(N1 != 0, axis=-1), np.any(N2 != 0, axis=-1))
        np.testing.assert_allclose(P1, P2, atol=1e-5)
        np.testing.assert_allclose(N1, N2, atol=1e-5)
