"""Temporal metrics against analytic cases (flicker of exact, noisy, offset, holed and static reconstructions;
end-point error), the comparison picture, and flicker in a real job's evaluation."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import trimesh

from reconstruct.errors import GroundTruthError, ReconstructError
from reconstruct.evaluation import evaluate_job
from reconstruct.jobspec import read_job_manifest
from reconstruct.meshdata import MeshData, read_mesh, write_mesh
from reconstruct.preview import (
    HEADER_PX,
    LABEL_PX,
    PLOT_PX,
    FlickerSeries,
    comparison_image,
    write_job_comparison,
)
from reconstruct.temporal_metrics import (
    FlickerMeter,
    end_point_error,
    flicker,
    sample_surface_points,
    signed_errors_mm,
)

from .conftest import SimTakes

R = 0.3  # sphere radius, m


def icosphere(radius: float = R, subdivisions: int = 4) -> MeshData:
    """5120 triangles at 4 subdivisions (edges ~2.3 cm on a 0.3 m sphere), wound counter-clockwise outside."""
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return MeshData(np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int32))


def moved(mesh: MeshData, offset_m: np.ndarray) -> MeshData:
    return MeshData(mesh.vertices_m + offset_m, mesh.triangles)


def jittered(mesh: MeshData, sigma_m: float, rng: np.random.Generator) -> MeshData:
    """Each vertex moved along its (radial) normal by an independent N(0, sigma)."""
    normals = mesh.vertices_m / np.linalg.norm(mesh.vertices_m, axis=1, keepdims=True)
    return moved(mesh, sigma_m * rng.standard_normal((mesh.n_vertices, 1)) * normals)


def test_exact_reconstructions_of_a_moving_subject_do_not_flicker() -> None:
    """The truth moves 4 mm per frame; reconstructions equal to it have no error and no flicker, so the true
    positions are taken per frame."""
    truth = [moved(icosphere(), np.array([0.004 * t, 0.0, 0.0])) for t in range(3)]
    r = flicker(truth, truth, n_samples=5000, seed=1)
    assert r.flicker_mm < 1e-3 and r.abs_error_mm < 1e-3
    assert r.pairs == ((0, 1), (1, 2)) and r.pair_flicker_mm.shape == (2,)
    assert r.frame_keys == (0, 1, 2) and r.capped_share == 0.0


def test_a_static_reconstruction_of_a_moving_subject_flickers_by_the_motion_along_the_normal() -> None:
    """A frozen sphere against one moving d = 4 mm along x per frame: e_t - e_t-1 = -d n_x at each point, and
    the mean of |n_x| over a sphere is 1/2, so flicker = 2 mm."""
    truth = [moved(icosphere(), np.array([0.004 * t, 0.0, 0.0])) for t in range(3)]
    r = flicker([truth[0]] * 3, truth, n_samples=20_000)
    assert r.flicker_mm == pytest.approx(2.0, rel=0.03)


def test_independent_noise_along_normals_gives_the_analytic_flicker() -> None:
    """Vertices jittered along their normals by independent N(0, sigma) every frame. At a point with
    barycentric weights b the surface moves by sum(b_i z_i) ~ N(0, sigma^2 |b|^2), so e_t - e_t-1 ~ N(0, 2 sigma^2
    |b|^2) and E|e_t - e_t-1| = 2 sigma / sqrt(pi) * E|b| (E|b| ~ 0.70 for area-uniform points; at the vertices
    |b| = 1, the next test); E|e| = sigma sqrt(2 / pi) E|b|. The closest point may lie on a neighbouring
    triangle a little nearer than the point's own, so the figures come out ~2 % low at sigma / edge ~ 0.04."""
    sigma = 0.001
    rng = np.random.default_rng(7)
    truth = icosphere()
    recon = [jittered(truth, sigma, rng) for _ in range(4)]
    r = flicker(recon, [truth] * 4, n_samples=20_000, seed=3)
    e_b = np.linalg.norm(np.random.default_rng(0).dirichlet([1.0, 1.0, 1.0], 1_000_000), axis=1).mean()
    assert r.flicker_mm == pytest.approx(2.0 * 1000 * sigma / np.sqrt(np.pi) * e_b, rel=0.05)
    assert r.abs_error_mm == pytest.approx(1000 * sigma * np.sqrt(2.0 / np.pi) * e_b, rel=0.05)
    assert np.all(np.abs(r.pair_flicker_mm - r.flicker_mm) < 0.1 * r.flicker_mm)  # every pair alike
    assert abs(float(np.mean(r.frame_signed_error_mm))) < 0.05  # no bias


def test_at_the_vertices_independent_noise_flickers_by_two_sigma_over_root_pi() -> None:
    """At the jittered vertices themselves e_t = -z_t (z ~ N(0, sigma) along the outward normal), so
    E|e_t - e_t-1| = 2 sigma / sqrt(pi) (sigma small against the 1.1 cm edges, so that a neighbouring triangle
    is seldom nearer than the vertex's own)."""
    sigma = 0.0005
    rng = np.random.default_rng(11)
    truth = icosphere(subdivisions=5)
    e = [signed_errors_mm(jittered(truth, sigma, rng), truth.vertices_m) for _ in range(2)]
    assert float(np.abs(e[1] - e[0]).mean()) == pytest.approx(2.0 * 1000 * sigma / np.sqrt(np.pi), rel=0.05)


@pytest.mark.parametrize(("scale", "signed_mm"), [(1.01, -3.0), (0.99, 3.0)])
def test_a_constant_offset_has_error_but_no_flicker(scale: float, signed_mm: float) -> None:
    """A reconstruction 3 mm outside (inside) the truth in every frame: |e| = 3 mm, no flicker; the sign is
    negative where the reconstruction bulges out, positive where it lies inside."""
    truth = icosphere()
    recon = MeshData(truth.vertices_m * scale, truth.triangles)
    r = flicker([recon] * 3, [truth] * 3, n_samples=10_000)
    assert r.flicker_mm < 1e-3
    assert r.abs_error_mm == pytest.approx(3.0, abs=0.1)
    np.testing.assert_allclose(r.frame_signed_error_mm, signed_mm, atol=0.1)


def test_a_hole_in_one_frame_is_capped() -> None:
    """The top cap (8.3 % of the area) is missing from frame 1 only: there the points' errors reach the cap,
    so each pair's flicker is at most cap x 8.3 %, not the distance across the hole."""
    truth = icosphere()
    z = truth.vertices_m[truth.triangles].mean(axis=1)[:, 2]
    holed = truth.select_triangles(z < 0.25)  # area share (0.3 - 0.25) / 0.6
    cap = 10.0
    r = flicker([truth, holed, truth], [truth] * 3, n_samples=20_000, cap_mm=cap)
    share = (R - 0.25) / (2 * R)
    assert r.capped_share > 0.01
    assert np.all(r.pair_flicker_mm <= cap * share * 1.05)
    assert np.all(r.pair_flicker_mm > 0.3 * cap * share)
    assert r.frame_abs_error_mm[1] <= cap * share * 1.05 and r.frame_abs_error_mm[0] < 1e-3
    loose = flicker([truth, holed], [truth] * 2, n_samples=20_000, cap_mm=200.0)
    assert loose.flicker_mm > 2.0 * r.pair_flicker_mm[0]  # uncapped, the hole dominates


def test_only_consecutive_trigger_indices_pair_up() -> None:
    truth = icosphere(subdivisions=3)
    rng = np.random.default_rng(2)
    recon = [jittered(truth, 0.001, rng) for _ in range(4)]
    r = flicker(recon, [truth] * 4, n_samples=2000, keys=[3, 4, 7, 8])
    assert r.pairs == ((3, 4), (7, 8)) and r.frame_keys == (3, 4, 7, 8)
    assert r.pair_points == (2000, 2000)
    with pytest.raises(ReconstructError, match="consecutive"):
        flicker(recon[:2], [truth] * 2, n_samples=2000, keys=[0, 2])
    with pytest.raises(ReconstructError, match="increasing"):
        flicker(recon[:2], [truth] * 2, n_samples=2000, keys=[1, 0])
    with pytest.raises(ReconstructError, match="one truth per frame"):
        flicker(recon[:2], [truth], n_samples=2000)
    meter = FlickerMeter(2000)
    meter.add(0, recon[0], truth)
    other = icosphere(subdivisions=2)
    with pytest.raises(GroundTruthError, match="topology"):
        meter.add(1, recon[1], other)


def _merged(*meshes: MeshData) -> MeshData:
    offsets = np.cumsum([0] + [m.n_vertices for m in meshes])
    return MeshData(
        np.concatenate([m.vertices_m for m in meshes]),
        np.concatenate([m.triangles + o for m, o in zip(meshes, offsets[:-1], strict=True)]).astype(np.int32),
    )


def test_truth_points_buried_inside_the_solid_are_not_measured() -> None:
    """Two overlapping closed spheres as the truth (a limb sunk into the body): a reconstruction of their
    union's boundary has no error at the outer points; counting the buried ones it would."""
    a = icosphere(0.3, 5)
    b = moved(icosphere(0.2, 4), np.array([0.25, 0.0, 0.0]))
    truth = _merged(a, b)
    ca, cb = a.vertices_m[a.triangles].mean(axis=1), b.vertices_m[b.triangles].mean(axis=1)
    outer = _merged(
        a.select_triangles(np.linalg.norm(ca - [0.25, 0.0, 0.0], axis=1) > 0.2),
        b.select_triangles(np.linalg.norm(cb, axis=1) > 0.3),
    )
    r = flicker([outer] * 2, [truth] * 2, n_samples=10_000)
    assert r.abs_error_mm < 0.3
    every = flicker([outer] * 2, [truth] * 2, n_samples=10_000, outer_truth=False)
    assert every.abs_error_mm > 3.0


def test_surface_points_are_fixed_on_the_surface() -> None:
    truth = icosphere()
    p = sample_surface_points(truth, 1000, seed=5)
    q = sample_surface_points(truth, 1000, seed=5)
    np.testing.assert_array_equal(p.triangle, q.triangle)
    np.testing.assert_allclose(p.barycentric.sum(axis=1), 1.0)
    assert np.all(p.barycentric >= 0)
    shifted = moved(truth, np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(p.positions_m(shifted) - p.positions_m(truth), [[0.0, 0.0, 1.0]] * 1000)


def test_end_point_error_over_all_and_visible_points() -> None:
    """Errors of 1, 2, ..., 100 mm in random directions: mean = median = 50.5, p95 = 95.05 (linear
    interpolation); the first 10 visible: mean 5.5."""
    rng = np.random.default_rng(0)
    true = rng.standard_normal((100, 3))
    direction = rng.standard_normal((100, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    predicted = true + direction * (np.arange(1, 101) / 1000.0)[:, None]
    visible = np.zeros(100, dtype=bool)
    visible[:10] = True
    m = end_point_error(predicted, true, visible)
    assert m["mean_mm"] == pytest.approx(50.5) and m["median_mm"] == pytest.approx(50.5)
    assert m["p95_mm"] == pytest.approx(95.05) and m["points"] == 100
    assert m["visible_mean_mm"] == pytest.approx(5.5) and m["visible_points"] == 10
    assert m["visible_p95_mm"] == pytest.approx(np.percentile(np.arange(1, 11), 95))
    assert "visible_mean_mm" not in end_point_error(predicted, true)
    none = end_point_error(predicted, true, np.zeros(100, dtype=bool))
    assert none["visible_mean_mm"] is None and none["visible_points"] == 0
    with pytest.raises(ReconstructError, match=r"\(N, 3\)"):
        end_point_error(predicted[:5], true)
    with pytest.raises(ReconstructError, match="boolean"):
        end_point_error(predicted, true, visible.astype(int))
    bad = predicted.copy()
    bad[3] = np.nan
    with pytest.raises(ReconstructError, match="non-finite"):
        end_point_error(bad, true)


def test_the_comparison_picture_shows_each_row_and_the_flicker_plot() -> None:
    truth = icosphere()
    bumpy = jittered(truth, 0.01, np.random.default_rng(4))
    tile = (64, 96)
    rows = [("smooth", [truth, truth, truth]), ("bumpy", [bumpy, truth, None])]
    series = [FlickerSeries("smooth", (1, 2), (0.0, 0.0)), FlickerSeries("bumpy", (), (), "not evaluated")]
    img = comparison_image(rows, ["t = 0", "t = 1", "t = 2"], series, tile_px=tile)
    assert (
        img.shape == (HEADER_PX + 2 * tile[1] + PLOT_PX, LABEL_PX + 3 * tile[0], 3) and img.dtype == np.uint8
    )

    def tile_at(r: int, c: int) -> np.ndarray:
        y, x = HEADER_PX + r * tile[1], LABEL_PX + c * tile[0]
        return img[y : y + tile[1], x : x + tile[0]].astype(int)

    for r in range(2):
        assert tile_at(r, 0).std() > 10  # shaded sphere on a plain background
    assert np.abs(tile_at(0, 0) - tile_at(1, 0)).mean() > 2  # bumpy differs from smooth
    np.testing.assert_array_equal(tile_at(0, 1), tile_at(1, 1))  # the same mesh draws the same
    centre = tile_at(0, 0)[tile[1] // 2, tile[0] // 2]
    assert tuple(centre) != (245, 245, 245) and tuple(tile_at(0, 0)[3, 3]) == (245, 245, 245)
    assert img[HEADER_PX + 2 * tile[1] :].std() > 5  # the plot has content


@pytest.fixture(scope="module")
def evaluated_jobs(
    job_dir: Path, sim_takes: SimTakes, tmp_path_factory: pytest.TempPathFactory
) -> list[Path]:
    """Two copies of the shared 2-frame job (frames 0 and 1), the second with frame 1's mesh moved 4 mm outwards,
    both evaluated."""
    root = tmp_path_factory.mktemp("temporal-jobs")
    a, b = root / "per-frame", root / "pushed"
    shutil.copytree(job_dir, a)
    shutil.copytree(job_dir, b)
    rel = read_job_manifest(b).frames["1"].outputs["mesh"]
    mesh = read_mesh(b / rel)
    # frame 1 pushed 4 mm outwards along its vertex normals: every fixed point's error changes by ~4 mm
    # between the frames (independent per-vertex jitter would partly vanish in the closest-point distance)
    o3 = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(mesh.vertices_m), o3d.utility.Vector3iVector(mesh.triangles)
    )
    o3.compute_vertex_normals()
    normals = np.asarray(o3.vertex_normals)
    write_mesh(MeshData(mesh.vertices_m + 0.004 * normals, mesh.triangles), b / rel)
    for job in (a, b):
        evaluate_job(job, sim_takes.subject, n_samples=5000)
    return [a, b]


def test_evaluate_job_records_flicker_of_consecutive_frames(evaluated_jobs: list[Path]) -> None:
    a, b = evaluated_jobs
    manifest = json.loads((a / "job.json").read_text())
    frames = manifest["frames"]
    assert "flicker_mm" not in frames["0"]["metrics"] and 0.3 < frames["1"]["metrics"]["flicker_mm"] < 10.0
    assert frames["0"]["metrics"]["fixed_point_abs_error_mm"] > 0
    ev = manifest["evaluation"]
    assert ev["summary"]["flicker_mm"]["mean"] == frames["1"]["metrics"]["flicker_mm"]
    assert ev["summary"]["chamfer_cm"]["mean"] > 0  # the per-frame figures stay
    t = ev["temporal"]
    assert t["pairs"] == [[0, 1]] and t["pair_flicker_mm"] == [t["flicker_mm"]] and t["samples"] == 5000
    assert t["cap_mm"] == 30.0
    other = read_job_manifest(b).evaluation
    assert other is not None and other["temporal"]["flicker_mm"] > t["flicker_mm"] + 1.0


def test_job_comparison_picture(evaluated_jobs: list[Path], sim_takes: SimTakes, tmp_path: Path) -> None:
    import cv2

    out = tmp_path / "cmp.png"
    info = write_job_comparison(evaluated_jobs, out, gt_take=sim_takes.subject, tile_px=(80, 120))
    assert info["frames"] == [0, 1] and info["rows"] == ["truth", "per-frame", "pushed"]
    img = cv2.imread(str(out))
    assert img.shape == (HEADER_PX + 3 * 120 + PLOT_PX, LABEL_PX + 2 * 80, 3)
    assert (info["height_px"], info["width_px"]) == img.shape[:2]

    def tile_at(r: int, c: int) -> np.ndarray:
        y, x = HEADER_PX + r * 120, LABEL_PX + c * 80
        return img[y : y + 120, x : x + 80].astype(int)

    assert all(tile_at(r, c).std() > 10 for r in range(3) for c in range(2))
    np.testing.assert_array_equal(tile_at(1, 0), tile_at(2, 0))  # frame 0 is the same mesh in both jobs
    assert np.abs(tile_at(1, 1) - tile_at(2, 1)).mean() > 1  # frame 1 is jittered in the second
    assert np.abs(tile_at(0, 0) - tile_at(1, 0)).mean() > 1  # the truth is not the reconstruction
