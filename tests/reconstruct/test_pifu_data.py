"""PIFu training data: point samples on analytic solids and a simulated subject, examples on disk, the dataset."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from reconstruct.errors import GroundTruthError, ReconstructError
from reconstruct.evaluation import gt_mesh_path
from reconstruct.meshdata import MeshData, read_mesh
from reconstruct.pifu.dataset import ExampleDataset, PifuExample, build_examples, collate, jitter_colour
from reconstruct.pifu.model import ViewBatch
from reconstruct.pifu.samples import OccupancyOracle, colour_samples, occupancy_samples, sample_surface_bary
from reconstruct.pifu.views import FrameViews

REPO = Path(__file__).resolve().parents[2]

torch.set_num_threads(2)


def _mesh(tm: trimesh.Trimesh, colours: np.ndarray | None = None) -> MeshData:
    return MeshData(np.asarray(tm.vertices, np.float64), np.asarray(tm.faces, np.int32), colours)


def _sphere(r: float = 0.3, centre: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> MeshData:
    tm = trimesh.creation.icosphere(subdivisions=5, radius=r)
    tm.apply_translation(centre)
    return _mesh(tm)


# ------------------------------------------------------------------------------------------- samples


def test_sphere_labels_balance_and_ratio() -> None:
    r = 0.1
    mesh = _sphere(r)
    n = 17_000  # 16000 near the surface + 1000 uniform
    pts, lab = occupancy_samples(mesh, n, np.random.default_rng(0), bounds=((-1, -1, -1), (1, 1, 1)))
    assert pts.shape == (n, 3) and pts.dtype == np.float32 and lab.dtype == np.float32
    d = np.linalg.norm(pts, axis=1)
    clear = np.abs(d - r) > 1e-3  # the tessellation is within 0.2 mm of the sphere
    assert np.array_equal(lab[clear] > 0.5, d[clear] < r)
    assert lab.sum() == n // 2  # balanced exactly
    # near-surface offsets (sigma <= 5 cm) never reach 0.35 m; uniform points do 98 % of the time
    far = int((d > 0.35).sum())
    assert 930 <= far <= 1000
    assert np.all(np.abs(pts) <= 1.0)


def test_box_labels_and_sigma_split() -> None:
    ext = np.array([0.4, 0.3, 0.8])
    mesh = _mesh(trimesh.creation.box(extents=ext))
    pts, lab = occupancy_samples(mesh, 8000, np.random.default_rng(1), sigmas_m=(0.05, 0.005))
    margin = np.min(ext / 2 - np.abs(pts), axis=1)  # > 0 inside, signed distance to the nearest face plane
    clear = np.abs(margin) > 1e-4
    assert np.array_equal(lab[clear] > 0.5, margin[clear] > 0)
    # the small sigma keeps about half the near points within 1 cm of the surface
    dist = np.abs(margin)
    assert 0.35 < float((dist < 0.01).mean()) < 0.75
    # default bounds: the bounding box padded by 10 cm (only near-surface offsets leave it, by a few sigma)
    beyond = np.max(np.abs(pts) - (ext / 2 + 0.1), axis=1)
    assert float((beyond > 0).mean()) < 0.05 and beyond.max() < 0.3


def test_samples_deterministic_for_a_seed() -> None:
    mesh = _sphere()
    a = occupancy_samples(mesh, 2000, np.random.default_rng(5))
    b = occupancy_samples(mesh, 2000, np.random.default_rng(5))
    c = occupancy_samples(mesh, 2000, np.random.default_rng(6))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])


def test_overlapping_parts_are_a_union() -> None:
    """Two overlapping closed parts (an eyeball in a head): their common volume is inside, not a parity hole."""
    a, b = _sphere(0.2), _sphere(0.2, (0.15, 0.0, 0.0))
    merged = MeshData(
        np.concatenate([a.vertices_m, b.vertices_m]),
        np.concatenate([a.triangles, b.triangles + a.n_vertices]).astype(np.int32),
    )
    oracle = OccupancyOracle(merged)
    assert oracle.n_components == 2
    probe = np.array([[0.075, 0.0, 0.0], [-0.1, 0.0, 0.0], [0.25, 0.0, 0.0], [0.0, 0.5, 0.0]])
    assert oracle.inside(probe).tolist() == [True, True, True, False]


def test_tiny_solid_falls_back_to_what_there_is() -> None:
    mesh = _sphere(0.02)  # about 2 % of points offset by 5 cm fall inside a 2 cm ball
    pts, lab = occupancy_samples(mesh, 1000, np.random.default_rng(0), sigmas_m=(0.05,))
    assert pts.shape == (1000, 3)
    assert 0 < lab.sum() < 500


def test_colour_samples_interpolate_vertex_colours() -> None:
    tm = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
    v = np.asarray(tm.vertices)
    colours = np.round((v + 0.25) / 0.5 * 255).astype(np.uint8)  # colour linear in position at the corners
    mesh = _mesh(tm, colours)
    pts, rgb = colour_samples(mesh, 3000, np.random.default_rng(0), sigma_m=0.0)
    assert pts.dtype == np.float32 and rgb.dtype == np.float32
    np.testing.assert_allclose(rgb, (pts + 0.25) / 0.5, atol=1e-5)
    # with an offset the points leave the surface along the normal, the colour stays that of the surface
    pts2, rgb2 = colour_samples(mesh, 3000, np.random.default_rng(0), sigma_m=0.01)
    off = np.abs(np.abs(pts2).max(axis=1) - 0.25)
    assert 0.004 < float(np.median(off)) < 0.01
    assert np.all((rgb2 >= 0) & (rgb2 <= 1))
    with pytest.raises(ReconstructError, match="vertex colours"):
        colour_samples(_sphere(), 10, np.random.default_rng(0))


def test_surface_samples_lie_on_their_triangles() -> None:
    mesh = _sphere()
    s = sample_surface_bary(mesh, 500, np.random.default_rng(0))
    tri = mesh.vertices_m[mesh.triangles[s.faces]]
    np.testing.assert_allclose(np.einsum("nk,nkj->nj", s.barycentric, tri), s.points, atol=1e-12)
    assert np.all(s.barycentric >= 0) and np.allclose(s.barycentric.sum(axis=1), 1.0)


# --------------------------------------------------------------------------------- a simulated subject


@pytest.fixture(scope="module")
def tiny_take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 1-frame take of the sim-4cam subject (a skirt) at a small resolution."""
    from rig.sim.simtake import write_sim_take
    from tests.conftest import sim_4cam_at

    rig = sim_4cam_at(480, 300)
    root = tmp_path_factory.mktemp("pifu-takes")
    write_sim_take(rig, root, "tiny", "subject", 1)
    return root / "tiny"


def test_subject_labels_body_inside_air_under_the_skirt_outside(tiny_take: Path) -> None:
    mesh = read_mesh(gt_mesh_path(tiny_take, 0))
    oracle = OccupancyOracle(mesh)
    assert oracle.n_components >= 2  # body (+ eyes, teeth) and the skirt
    s = sample_surface_bary(mesh, 4000, np.random.default_rng(0))
    inward = oracle.inside(s.points - 0.002 * s.normals)
    outward = oracle.inside(s.points + 0.002 * s.normals)
    assert inward.mean() > 0.97 and outward.mean() < 0.03
    # between the thighs, under the skirt: air
    v = mesh.vertices_m
    body_x, body_y = np.median(v[:, 0]), np.median(v[:, 1])
    hips = v[(v[:, 2] > 0.55) & (v[:, 2] < 0.65)]
    gap = np.array([[body_x, body_y, 0.6]])
    assert hips.size and not oracle.inside(gap)[0]
    # the waist and the head are solid
    assert oracle.inside(np.array([[body_x, body_y, 1.0], [body_x, body_y, 1.5]])).all()


def test_build_examples_views_and_samples(tiny_take: Path, tmp_path: Path) -> None:
    paths = build_examples(tiny_take, tmp_path / "ex", size=64, n_points=3000, n_colour=500, seed=3)
    assert [p.name for p in paths] == ["tiny_000000.npz"]
    ex = PifuExample.load(paths[0])
    v = ex.views
    assert v.n_views == 4 and v.rgb.shape == (4, 3, 64, 64) and v.mask.shape == (4, 1, 64, 64)
    assert ex.points.shape == (3000, 3) and ex.labels.sum() == 1500
    assert ex.colour_points.shape == (500, 3) and ex.take_id == "tiny" and ex.trigger_index == 0
    # the subject fills a good part of each crop, and nothing shows outside the mask
    assert np.all(v.mask.mean(axis=(1, 2, 3)) > 0.04)
    assert np.all(v.rgb * (1 - v.mask) == 0) and np.all(v.depth_m[v.mask == 0] == 0)
    # the true surface projects into the masks through K and T_cam_world
    verts = read_mesh(gt_mesh_path(tiny_take, 0)).vertices_m
    for i in range(v.n_views):
        pc = verts @ v.T_cam_world[i, :3, :3].T.astype(np.float64) + v.T_cam_world[i, :3, 3]
        uv = pc @ v.K[i].T.astype(np.float64)
        u, w = np.round(uv[:, 0] / uv[:, 2]).astype(int), np.round(uv[:, 1] / uv[:, 2]).astype(int)
        ok = (u >= 0) & (u < 64) & (w >= 0) & (w < 64)
        assert ok.mean() > 0.99
        # a vertex on the silhouette may round to the pixel next to it: the mask grown by one pixel
        m = np.pad(v.mask[i, 0], 1)
        grown = np.max(
            [m[1 + dy : 65 + dy, 1 + dx : 65 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)], axis=0
        )
        assert grown[w[ok], u[ok]].mean() > 0.95
    # deterministic for a seed, resumable (an existing example is kept as it is)
    again = build_examples(tiny_take, tmp_path / "ex2", size=64, n_points=3000, n_colour=500, seed=3)
    ex2 = PifuExample.load(again[0])
    assert np.array_equal(ex.points, ex2.points) and np.array_equal(ex.views.rgb, ex2.views.rgb)
    stamp = paths[0].stat().st_mtime_ns
    calls: list[tuple[int, int]] = []
    build_examples(
        tiny_take,
        tmp_path / "ex",
        size=64,
        n_points=10,
        n_colour=10,
        progress=lambda d, t: calls.append((d, t)),
    )
    assert paths[0].stat().st_mtime_ns == stamp and calls == [(1, 1)]
    with pytest.raises(ReconstructError, match="no trigger indices"):
        build_examples(tiny_take, tmp_path / "ex3", frames=[7])


def test_a_take_without_ground_truth_is_refused(tiny_take: Path, tmp_path: Path) -> None:
    bare = tmp_path / "bare"
    shutil.copytree(tiny_take, bare, ignore=shutil.ignore_patterns("gt"))
    with pytest.raises(GroundTruthError, match="no ground truth"):
        build_examples(bare, tmp_path / "ex")


# ----------------------------------------------------------------------------------------- the dataset


def _fake_example(rng: np.random.Generator, name: str, n: int = 400) -> PifuExample:
    v, s = 3, 32
    mask = (rng.random((v, 1, s, s)) > 0.5).astype(np.float32)
    views = FrameViews(
        ("cam0", "cam1", "cam2"),
        (np.round(rng.random((v, 3, s, s)) * 255) / 255).astype(np.float32) * mask,
        mask,
        (np.round(rng.uniform(1.0, 3.0, (v, 1, s, s)) * 1000) / 1000).astype(np.float32) * mask,
        rng.random((v, 3, 3)).astype(np.float32),
        rng.random((v, 4, 4)).astype(np.float32),
        rng.random(v).astype(np.float32),
    )
    labels = (np.arange(n) % 4 == 0).astype(np.float32)  # a quarter inside
    return PifuExample(
        views,
        rng.random((n, 3)).astype(np.float32),
        labels,
        rng.random((n // 2, 3)).astype(np.float32),
        rng.random((n // 2, 3)).astype(np.float32),
        name,
        7,
    )


def test_example_round_trip(tmp_path: Path) -> None:
    ex = _fake_example(np.random.default_rng(0), "take-a")
    path = tmp_path / ex.name
    ex.save(path)
    back = PifuExample.load(path)
    assert back.take_id == "take-a" and back.trigger_index == 7 and back.name == "take-a_000007.npz"
    assert back.views.camera_ids == ex.views.camera_ids
    for f in ("rgb", "mask", "depth_m", "K", "T_cam_world", "z_ref_m"):
        np.testing.assert_allclose(getattr(back.views, f), getattr(ex.views, f), atol=1e-6)
    for f in ("points", "labels", "colour_points", "colour_rgb"):
        assert np.array_equal(getattr(back, f), getattr(ex, f))
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ReconstructError, match="build it again"):
        PifuExample.load(tmp_path / "junk.npz")


def test_dataset_subsets_epochs_and_collate(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    for k in range(3):
        _fake_example(rng, f"t{k}").save(tmp_path / f"t{k}_000007.npz")
    ds = ExampleDataset(tmp_path, points_per_step=100, colour_per_step=30, seed=4)
    assert len(ds) == 3
    a = ds[1]
    assert a.points.shape == (100, 3) and a.labels.sum() == 50  # balanced although a quarter is inside
    assert a.colour_points.shape == (30, 3)
    assert np.array_equal(ds[1].points, a.points)  # same (seed, epoch, index): same subset
    ds.set_epoch(1)
    assert not np.array_equal(ds[1].points, a.points)
    full = ds.full(1)
    rows = {tuple(p) for p in full.points.tolist()}
    assert all(tuple(p) in rows for p in a.points.tolist())
    views, pts, lab, cpts, crgb = collate([ds[0], ds[2]])
    assert isinstance(views, ViewBatch) and views.shape == (2, 3, 32)
    assert (
        pts.shape == (2, 100, 3)
        and lab.shape == (2, 100)
        and cpts.shape == (2, 30, 3)
        and crgb.shape == (2, 30, 3)
    )
    assert pts.dtype == torch.float32
    with pytest.raises(ReconstructError, match="does not exist"):
        ExampleDataset(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ReconstructError, match="no PIFu examples"):
        ExampleDataset(tmp_path / "empty")


def test_colour_jitter_is_off_by_default_and_stays_in_the_mask(tmp_path: Path) -> None:
    ex = _fake_example(np.random.default_rng(2), "t")
    ex.save(tmp_path / ex.name)
    plain = ExampleDataset(tmp_path)[0]
    assert np.array_equal(plain.views.rgb, PifuExample.load(tmp_path / ex.name).views.rgb)
    jittered = ExampleDataset(tmp_path, augment=True)[0]
    assert not np.array_equal(jittered.views.rgb, plain.views.rgb)
    assert np.all(jittered.views.rgb * (1 - jittered.views.mask) == 0)
    assert jittered.views.rgb.min() >= 0 and jittered.views.rgb.max() <= 1
    j = jitter_colour(plain.views, np.random.default_rng(0), strength=0.0)
    np.testing.assert_allclose(j.rgb, plain.views.rgb, atol=1e-6)
