"""Metrics against analytic cases: identical surfaces, concentric spheres, a surface with a hole."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from reconstruct.errors import ReconstructError
from reconstruct.meshdata import MeshData
from reconstruct.metrics import SurfaceQuery, evaluate, sample_surface


def sphere(radius: float, resolution: int = 60) -> MeshData:
    return MeshData.from_o3d(o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=resolution))


def test_identical_meshes_score_perfectly() -> None:
    s = sphere(0.5)
    m = evaluate(s, s, n_samples=20_000)
    assert m["chamfer_cm"] < 1e-3
    assert m["fscore@0.5cm"] == pytest.approx(1.0)
    assert m["completeness@1cm"] == pytest.approx(1.0)
    assert m["normal_consistency"] > 0.999


def test_concentric_spheres_measure_the_gap_in_both_directions() -> None:
    """A sphere of 0.5 m against one of 0.507 m: every distance is ~7 mm (chord error of the tessellation is
    ~0.4 mm at this resolution), so accuracy = completeness = chamfer ~ 0.7 cm and F-score flips between 0.5
    and 1 cm."""
    inner, outer = sphere(0.5, 120), sphere(0.507, 120)
    m = evaluate(inner, outer, n_samples=20_000)
    assert m["accuracy_cm"] == pytest.approx(0.7, abs=0.06)
    assert m["completeness_cm"] == pytest.approx(0.7, abs=0.06)
    assert m["fscore@0.5cm"] < 0.05
    assert m["fscore@1cm"] > 0.99
    assert m["normal_consistency"] > 0.99


def test_a_hole_costs_completeness_not_accuracy() -> None:
    """Cutting the top cap off the reconstruction: reconstruction -> truth stays ~0, truth -> reconstruction
    grows, recall drops by about the cap's share of the area."""
    truth = sphere(0.5, 80)
    z = truth.vertices_m[truth.triangles].mean(axis=1)[:, 2]
    holed = truth.select_triangles(z < 0.4)  # cap above 0.4 m: area share (0.5 - 0.4) / 1.0 = 10 %
    m = evaluate(holed, truth, n_samples=40_000)
    assert m["accuracy_cm"] < 0.01
    assert m["completeness_cm"] > 0.5
    assert m["completeness@1cm"] == pytest.approx(0.9, abs=0.02)
    assert m["precision@1cm"] == pytest.approx(1.0)


def test_samples_are_seeded_and_on_the_surface() -> None:
    s = sphere(0.5)
    a, na = sample_surface(s, 5000, seed=3)
    b, _ = sample_surface(s, 5000, seed=3)
    c, _ = sample_surface(s, 5000, seed=4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    d, _ = SurfaceQuery(s).closest(a)
    assert d.max() < 1e-5
    # outward face normals on a sphere point away from the centre
    assert np.mean(np.sum(na * a, axis=1) > 0) > 0.99


def test_empty_reconstruction_is_a_clear_error() -> None:
    empty = MeshData(np.zeros((0, 3)), np.zeros((0, 3), np.int32))
    with pytest.raises(ReconstructError, match="empty"):
        evaluate(empty, sphere(0.5))


def test_figures_do_not_depend_on_vertex_or_triangle_order() -> None:
    """Marching cubes' output order changes with its threads: the same geometry in another order (vertices
    permuted, triangles shuffled and their vertices rotated) must give exactly the same figures."""
    truth = sphere(0.5, 80)
    bumpy = sphere(0.5, 50)
    rng = np.random.default_rng(3)
    v = bumpy.vertices_m * (1.0 + 0.01 * np.sin(7.0 * bumpy.vertices_m[:, :1]))
    recon = MeshData(v, bumpy.triangles)
    perm = rng.permutation(recon.n_vertices)
    inverse = np.empty_like(perm)
    inverse[perm] = np.arange(perm.size)
    t = inverse[recon.triangles][rng.permutation(recon.n_triangles)]
    t = np.roll(t, 1, axis=1)
    shuffled = MeshData(v[perm], t.astype(np.int32))
    a, b = evaluate(recon, truth, n_samples=20_000), evaluate(shuffled, truth, n_samples=20_000)
    assert a["chamfer_cm"] > 0.05  # not a trivial comparison
    assert a == b


def _merged(*meshes: MeshData) -> MeshData:
    offsets = np.cumsum([0] + [m.n_vertices for m in meshes])
    return MeshData(
        np.concatenate([m.vertices_m for m in meshes]),
        np.concatenate([m.triangles + o for m, o in zip(meshes, offsets[:-1], strict=True)]).astype(np.int32),
    )


def test_truth_surface_buried_inside_the_solid_is_not_measured() -> None:
    """Two overlapping closed spheres as the truth (a limb sunk into the body, an eyeball in the head): the
    subject's surface is the union's boundary. The cap of A inside B and the half of B inside A (analytically
    (2 pi R h + 2 pi r^2) / (4 pi (R^2 + r^2)) = 20.6 % of the area) are dropped from the truth; the union's
    boundary then scores as the exact surface does, and measured against every triangle it would not."""
    a = sphere(0.5, 120)
    b = sphere(0.3, 90)
    b = MeshData(b.vertices_m + np.array([0.4, 0.0, 0.0]), b.triangles)
    truth = _merged(a, b)
    ca = a.vertices_m[a.triangles].mean(axis=1)
    cb = b.vertices_m[b.triangles].mean(axis=1)
    outer = _merged(
        a.select_triangles(np.linalg.norm(ca - [0.4, 0.0, 0.0], axis=1) > 0.3),
        b.select_triangles(np.linalg.norm(cb, axis=1) > 0.5),
    )
    m = evaluate(outer, truth, n_samples=40_000)
    expected = (2 * np.pi * 0.5 * 0.1 + 2 * np.pi * 0.3**2) / (4 * np.pi * (0.5**2 + 0.3**2))
    assert m["truth_buried_share"] == pytest.approx(expected, abs=0.01)
    assert m["completeness_cm"] < 0.05 and m["accuracy_cm"] < 0.01
    assert m["completeness@1cm"] > 0.99
    every = evaluate(outer, truth, n_samples=40_000, outer_truth=False)
    assert every["truth_buried_share"] == 0.0
    assert every["completeness_cm"] > 1.0  # the buried parts lie up to 10 cm inside
    assert every["completeness@1cm"] < 0.85
    # an inside-out part is oriented by its volume first: the same parts are buried
    flipped = _merged(a, MeshData(b.vertices_m, b.triangles[:, ::-1].copy()))
    assert evaluate(outer, flipped, n_samples=40_000)["truth_buried_share"] == pytest.approx(
        m["truth_buried_share"], abs=1e-9
    )


def test_an_open_truth_surface_has_nothing_buried() -> None:
    """Without a closed part there is no solid to be inside: every triangle is measured."""
    truth = sphere(0.5, 80)
    z = truth.vertices_m[truth.triangles].mean(axis=1)[:, 2]
    open_truth = truth.select_triangles(z < 0.4)
    inner = sphere(0.3, 80)
    m = evaluate(open_truth, _merged(open_truth, inner), n_samples=20_000)
    assert m["truth_buried_share"] == 0.0  # the inner sphere is closed but inside nothing closed
    assert evaluate(truth, open_truth, n_samples=20_000)["truth_buried_share"] == 0.0


def test_a_remembered_outer_surface_is_never_served_for_another_truth() -> None:
    """evaluate() remembers the buried triangles of its last truths: scoring against the same truth again gives the
    same figures, a truth moved by 5 cm is not served the remembered one, and with the memory cleared the figures
    are the same."""
    from reconstruct import metrics

    a = sphere(0.5, 60)
    b = MeshData(sphere(0.3, 50).vertices_m + np.array([0.4, 0.0, 0.0]), sphere(0.3, 50).triangles)
    truth = _merged(a, b)
    moved = MeshData(truth.vertices_m + np.array([0.05, 0.0, 0.0]), truth.triangles)
    first = evaluate(a, truth, n_samples=5_000)
    assert evaluate(a, truth, n_samples=5_000) == first
    other = evaluate(a, moved, n_samples=5_000)
    assert other["accuracy_cm"] > first["accuracy_cm"] + 1.0
    metrics._BURIED_CACHE.clear()
    assert evaluate(a, moved, n_samples=5_000) == other
    assert evaluate(a, truth, n_samples=5_000) == first
