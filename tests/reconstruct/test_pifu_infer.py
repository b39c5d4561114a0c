"""PIFu inference: coarse-to-fine surface extraction (analytic occupancy and a real random-weights network) and
the ``pifu`` / ``pifu-rgbd`` methods on the job machinery."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from torch import Tensor

from reconstruct.errors import ReconstructError
from reconstruct.jobs import JobSpec, read_job_manifest, run_job
from reconstruct.meshdata import read_mesh
from reconstruct.pifu.checkpoint import Checkpoint, CheckpointError, save_checkpoint
from reconstruct.pifu.infer import extract_surface, hull_bounds
from reconstruct.pifu.model import MultiViewPifu, PifuNetConfig, ViewBatch
from reconstruct.pifu.views import FrameViews
from reconstruct.volume import CaptureVolume

from .conftest import SimTakes

torch.set_num_threads(2)

CENTRE = np.array([0.05, -0.02, 1.0])
RADIUS = 0.3


def tiny_net(variant: str = "rgbd", colour: bool = True) -> PifuNetConfig:
    return PifuNetConfig(
        variant=variant,  # type: ignore[arg-type]
        image_size=64,
        stem_channels=8,
        hg_channels=16,
        hg_depth=2,
        feature_channels=16,
        view_mlp=(32, 32),
        fused_mlp=(32, 16),
        colour=colour,
        colour_channels=8,
        colour_mlp=(32, 16),
    )


class SphereModel:
    """An analytic 'network': occupancy of a sphere (a steep sigmoid of the signed distance), colour from the
    normal. Counts the points it is asked about."""

    def __init__(self, centre: np.ndarray, radius: float, width_m: float = 0.004) -> None:
        self.cfg = tiny_net()
        self.centre = torch.tensor(centre, dtype=torch.float32)
        self.radius = radius
        self.width = width_m
        self.queried = 0
        self.encoded = 0

    def encode(self, views: ViewBatch) -> Any:
        self.encoded += 1
        return views

    def occupancy(self, enc: Any, points: Tensor) -> Tensor:
        self.queried += points.shape[1]
        return torch.sigmoid((self.radius - (points - self.centre).norm(dim=-1)) / self.width)

    def query_colour(self, enc: Any, points: Tensor) -> Tensor:
        return ((points - self.centre) / self.radius * 0.5 + 0.5).clamp(0.0, 1.0)


def ring_views(n: int = 4, size: int = 64, centre: np.ndarray = CENTRE, radius: float = RADIUS) -> FrameViews:
    """``n`` cameras on a ring 2.5 m around ``centre`` looking at it, with the sphere's exact silhouettes."""
    f = size * 1.6
    K = np.array([[f, 0.0, (size - 1) / 2.0], [0.0, f, (size - 1) / 2.0], [0.0, 0.0, 1.0]], np.float32)
    Ts, masks = [], []
    vv, uu = np.mgrid[0:size, 0:size].astype(np.float64)
    for i in range(n):
        a = 2.0 * np.pi * i / n
        pos = centre + 2.5 * np.array([np.cos(a), np.sin(a), 0.0])
        zc = (centre - pos) / np.linalg.norm(centre - pos)
        xc = np.cross(zc, [0.0, 0.0, 1.0])
        xc /= np.linalg.norm(xc)
        yc = np.cross(zc, xc)
        R_wc = np.stack([xc, yc, zc], axis=1)
        T = np.eye(4)
        T[:3, :3] = R_wc.T
        T[:3, 3] = -R_wc.T @ pos
        Ts.append(T)
        # silhouette of the sphere: pixels whose ray passes within the radius of the centre
        rays = np.stack([(uu - K[0, 2]) / f, (vv - K[1, 2]) / f, np.ones_like(uu)], axis=-1)
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        c_cam = T[:3, :3] @ centre + T[:3, 3]
        along = rays @ c_cam
        dist2 = c_cam @ c_cam - along**2
        masks.append((dist2 <= radius**2)[None].astype(np.float32))
    mask = np.stack(masks)
    return FrameViews(
        tuple(f"cam{i}" for i in range(n)),
        np.repeat(mask, 3, axis=1) * 0.5,
        mask,
        mask * 2.5,
        np.stack([K] * n),
        np.stack(Ts).astype(np.float32),
        np.full(n, 2.5, np.float32),
    )


BOUNDS = (CENTRE - 0.4, CENTRE + 0.4)  # 0.8 m: a whole number of 4 cm cells, so both grids are the same


def test_sphere_radius_matches_within_a_voxel_and_faces_point_outwards() -> None:
    model = SphereModel(CENTRE, RADIUS)
    mesh, stats = extract_surface(
        model, ring_views(), bounds_min=BOUNDS[0], bounds_max=BOUNDS[1], voxel_m=0.01, coarse_voxel_m=0.04
    )
    r = np.linalg.norm(mesh.vertices_m - CENTRE, axis=1)
    assert np.abs(r - RADIUS).max() < 0.01
    v, t = mesh.vertices_m, mesh.triangles
    signed_volume = np.einsum(
        "ij,ij->i", v[t[:, 0]] - CENTRE, np.cross(v[t[:, 1]] - CENTRE, v[t[:, 2]] - CENTRE)
    )
    assert signed_volume.sum() / 6.0 == pytest.approx(4.0 / 3.0 * np.pi * RADIUS**3, rel=0.02)
    assert model.encoded == 1 and stats["levels"] == 3
    assert mesh.colours_rgb is not None
    expected = np.clip(np.round(((v - CENTRE) / RADIUS * 0.5 + 0.5) * 255.0), 0, 255)
    assert np.abs(mesh.colours_rgb.astype(float) - expected).max() <= 1.0


def test_coarse_to_fine_equals_dense_with_far_fewer_points() -> None:
    views = ring_views()
    dense_model, c2f_model = SphereModel(CENTRE, RADIUS), SphereModel(CENTRE, RADIUS)
    kw: dict[str, Any] = {
        "bounds_min": BOUNDS[0],
        "bounds_max": BOUNDS[1],
        "voxel_m": 0.01,
        "hull_prefilter": False,
    }
    dense, ds = extract_surface(dense_model, views, coarse_voxel_m=0.01, **kw)
    c2f, cs = extract_surface(c2f_model, views, coarse_voxel_m=0.04, **kw)
    assert ds["grid"] == cs["grid"] and ds["points_evaluated"] == ds["points_dense"] == dense_model.queried
    assert cs["points_evaluated"] == c2f_model.queried
    assert cs["points_evaluated"] < 0.2 * ds["points_evaluated"]
    assert dense.n_vertices == c2f.n_vertices and dense.n_triangles == c2f.n_triangles
    a, b = dense.canonical(), c2f.canonical()
    assert np.abs(a.vertices_m - b.vertices_m).max() < 1e-4
    assert np.array_equal(a.triangles, b.triangles)


def test_hull_prefilter_skips_points_without_changing_the_surface() -> None:
    views = ring_views()
    kw: dict[str, Any] = {
        "bounds_min": BOUNDS[0],
        "bounds_max": BOUNDS[1],
        "voxel_m": 0.01,
        "coarse_voxel_m": 0.04,
    }
    plain, ps = extract_surface(SphereModel(CENTRE, RADIUS), views, hull_prefilter=False, **kw)
    hulled, hs = extract_surface(SphereModel(CENTRE, RADIUS), views, hull_prefilter=True, **kw)
    assert hs["hull_skipped"] > 0 and ps["hull_skipped"] == 0
    assert hs["points_evaluated"] + hs["hull_skipped"] == ps["points_evaluated"]
    r = np.linalg.norm(hulled.vertices_m - CENTRE, axis=1)
    assert np.abs(r - RADIUS).max() < 0.01
    assert abs(hulled.n_vertices - plain.n_vertices) < 0.02 * plain.n_vertices


def test_hull_bounds_enclose_the_sphere_tightly() -> None:
    volume = CaptureVolume(centre_m=(0.0, 0.0), radius_m=1.2, z_min_m=0.0, z_max_m=2.2)
    bounds = hull_bounds(ring_views(), volume, margin_m=0.04)
    assert bounds is not None
    lo, hi = bounds
    assert np.all(lo <= CENTRE - RADIUS) and np.all(hi >= CENTRE + RADIUS)
    # margin + one grid step of padding per side, and up to one grid step of quantisation per side
    assert np.all(hi - lo <= 2 * RADIUS + 2 * (0.04 + 0.03) + 2 * 0.03 + 1e-6)
    empty = ring_views()
    nobody = FrameViews(*(getattr(empty, f) for f in ("camera_ids", "rgb")), np.zeros_like(empty.mask),
                        empty.depth_m, empty.K, empty.T_cam_world, empty.z_ref_m)  # fmt: skip
    assert hull_bounds(nobody, volume) is None


@pytest.mark.parametrize("variant", ["rgb", "rgbd"])
def test_a_random_weights_network_runs_end_to_end(variant: str) -> None:
    torch.manual_seed(0)
    model = MultiViewPifu(tiny_net(variant)).eval()
    with torch.no_grad():  # bias the output so that the random field has a surface inside the box
        model.fused_mlp[-1].bias.fill_(0.0)
    mesh, stats = extract_surface(
        model, ring_views(), bounds_min=BOUNDS[0], bounds_max=BOUNDS[1], voxel_m=0.02, coarse_voxel_m=0.08
    )
    assert stats["points_evaluated"] > 0 and set(stats["timings_s"]) == {"encode", "grid", "mesh", "colour"}
    assert stats["points_evaluated"] <= stats["points_dense"]
    if mesh.n_vertices:
        assert mesh.colours_rgb is not None and mesh.colours_rgb.shape == (mesh.n_vertices, 3)
        assert np.all(mesh.vertices_m >= BOUNDS[0] - 0.021) and np.all(mesh.vertices_m <= BOUNDS[1] + 0.021)


def test_coarse_voxel_finer_than_the_voxel_is_refused() -> None:
    with pytest.raises(ReconstructError, match="coarse_voxel_m"):
        extract_surface(SphereModel(CENTRE, RADIUS), ring_views(), bounds_min=BOUNDS[0], bounds_max=BOUNDS[1],
                        voxel_m=0.02, coarse_voxel_m=0.01)  # fmt: skip


# ---------------------------------------------------------------- the methods on the job machinery


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("pifu-models")
    out = {}
    for variant in ("rgb", "rgbd"):
        torch.manual_seed(1)
        cfg = tiny_net(variant)
        path = root / f"{variant}.pt"
        save_checkpoint(Checkpoint(cfg, MultiViewPifu(cfg).state_dict()), path)
        out[variant] = path
    return out


def test_pifu_rgbd_job_writes_meshes_and_a_manifest(
    sim_takes: SimTakes, checkpoints: dict[str, Path], tmp_path: Path
) -> None:
    out = tmp_path / "job"
    spec = JobSpec(
        take=sim_takes.subject,
        out=out,
        method="pifu-rgbd",
        calib="gt",
        background=sim_takes.empty,
        frames="0",
        workers=1,
        params={
            "model": str(checkpoints["rgbd"]),
            "voxel_m": 0.02,
            "coarse_voxel_m": 0.08,
            "refine_band": 0.5,
        },
    )
    m = run_job(spec)
    rec = m.record(0)
    assert m.status == "complete", rec.error
    assert rec.status == "done" and (out / rec.outputs["mesh"]).is_file()
    read_mesh(out / rec.outputs["mesh"])  # a readable file (a random network may give any surface)
    for stage in ("views", "encode", "grid", "mesh", "colour"):
        assert rec.timings_s[stage] >= 0
    assert rec.stats["points_evaluated"] > 0 and rec.stats["cameras"] == 4
    lo, hi = np.array(rec.stats["bounds_m"])
    assert np.all(hi - lo > 0.2) and np.all(hi - lo[:] < 2.5)  # the hull of one person, not the whole volume
    manifest = read_job_manifest(out)
    assert manifest.context["model_path"] == str(checkpoints["rgbd"].resolve())
    assert manifest.context["model_info"]["net"]["variant"] == "rgbd"
    assert (out / "background.npz").is_file()


def test_wrong_variant_checkpoint_is_refused(
    sim_takes: SimTakes, checkpoints: dict[str, Path], tmp_path: Path
) -> None:
    spec = JobSpec(take=sim_takes.subject, out=tmp_path / "job", method="pifu", calib="gt", frames="0",
                   params={"model": str(checkpoints["rgbd"])})  # fmt: skip
    with pytest.raises(CheckpointError, match="'rgbd' PIFu model, method pifu needs a 'rgb' one"):
        run_job(spec)


def test_missing_model_file_is_a_clear_error(sim_takes: SimTakes, tmp_path: Path) -> None:
    spec = JobSpec(take=sim_takes.subject, out=tmp_path / "job", method="pifu-rgbd", calib="gt", frames="0",
                   params={"model": str(tmp_path / "nope.pt")})  # fmt: skip
    with pytest.raises(CheckpointError, match="does not exist: train one"):
        run_job(spec)


def test_view_size_must_match_the_model(
    sim_takes: SimTakes, checkpoints: dict[str, Path], tmp_path: Path
) -> None:
    spec = JobSpec(take=sim_takes.subject, out=tmp_path / "job", method="pifu", calib="gt", frames="0",
                   params={"model": str(checkpoints["rgb"]), "view_size": 128})  # fmt: skip
    with pytest.raises(ReconstructError, match="view_size 128 does not match the model's image_size 64"):
        run_job(spec)


def test_a_speck_seen_by_two_views_does_not_widen_the_bounds() -> None:
    """Stray mask pixels of two views whose rays meet above the sphere make a small blob of 'hull' there."""
    views = ring_views(n=4)
    two = views.select([0, 1])
    speck = CENTRE + np.array([0.0, 0.0, 0.55])
    mask = two.mask.copy()
    for i in range(2):
        pc = two.T_cam_world[i, :3, :3] @ speck + two.T_cam_world[i, :3, 3]
        u, v = (two.K[i] @ (pc / pc[2]))[:2]
        mask[i, 0, round(float(v)), round(float(u))] = 1.0
    stray = FrameViews(two.camera_ids, two.rgb, mask, two.depth_m, two.K, two.T_cam_world, two.z_ref_m)
    volume = CaptureVolume(centre_m=(0.0, 0.0), radius_m=1.2, z_min_m=0.0, z_max_m=2.2)
    clean, specked = hull_bounds(two, volume), hull_bounds(stray, volume)
    assert clean is not None and specked is not None
    assert specked[1][2] == pytest.approx(clean[1][2]) and specked[1][2] < speck[2] - 0.1


def test_missing_shipped_model_says_how_to_get_one(
    sim_takes: SimTakes, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import reconstruct.pifu_method as pm

    monkeypatch.setattr(pm, "MODELS_DIR", tmp_path / "models")
    spec = JobSpec(take=sim_takes.subject, out=tmp_path / "job", method="pifu", calib="gt", frames="0")
    with pytest.raises(CheckpointError, match=r"shipped pifu model .*pifu-rgb\.pt is not there: train one"):
        run_job(spec)
