"""The whole simulated rig against its ground truth: depth on the true surface, determinism, bring-your-own."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import trimesh
from scipy import ndimage

from calibration.transforms import apply_T
from rig.config import RigConfig, load_rig_config
from rig.sim.build import build_world
from rig.sim.render import camera_rays

CONFIGS = Path(__file__).resolve().parents[3] / "configs"


@pytest.fixture(scope="module")
def rig4() -> RigConfig:
    return load_rig_config(CONFIGS / "rigs" / "sim-4cam.yaml")


def _subject_scene(meshes: list) -> o3d.t.geometry.RaycastingScene:  # type: ignore[type-arg]
    scene = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        scene.add_triangles(o3d.core.Tensor(m.vertices_m), o3d.core.Tensor(m.triangles.astype(np.uint32)))
    return scene


def test_depth_lies_on_the_true_subject_surface_within_the_noise_model(rig4: RigConfig) -> None:
    world = build_world(rig4)
    frames, truth = world.render(0.5)
    assert truth.subject_meshes, "the 4-camera rig has a subject"
    scene = _subject_scene(list(truth.subject_meshes))
    for head in world.cameras:
        f = frames[head.camera_id]
        assert f.depth_mm is not None and f.z_true_m is not None and head.depth_sensor is not None
        rays = camera_rays(head.depth_camera)
        finite = np.isfinite(f.z_true_m)
        p_true = apply_T(head.T_world_cam, rays[finite] * f.z_true_m[finite][:, None]).astype(np.float32)
        dist_true = np.full(f.z_true_m.shape, np.inf)
        dist_true[finite] = scene.compute_distance(o3d.core.Tensor(p_true)).numpy()
        # the noise-free render of the subject lies on the ground-truth mesh (float32 precision), and the
        # subject fills thousands of depth pixels in every camera
        on_subject = dist_true < 1e-3
        assert on_subject.sum() > 2000, head.camera_id
        assert np.percentile(dist_true[on_subject], 90) < 1e-5, head.camera_id
        # away from depth edges (flying pixels and holes live there), the measured depth follows the noise model
        z = np.where(finite, f.z_true_m, 1e3)
        flat = (ndimage.maximum_filter(z, 5) - ndimage.minimum_filter(z, 5)) < 0.03 * z
        sel = on_subject & flat & (f.depth_mm > 0)
        assert sel.sum() > 1000, head.camera_id
        err = f.depth_mm[sel] / 1000.0 - f.z_true_m[sel]
        sigma = np.sqrt(head.depth_sensor.sigma_z_m(f.z_true_m[sel]) ** 2 * 1.36 + 0.001**2 / 12)
        ratio = (
            err / sigma
        )  # 1.36: sub-pixel quantisation (1/8 px) adds (0.125^2/12) / 0.06^2 to the variance
        assert 0.85 < np.std(ratio) < 1.15, head.camera_id
        assert abs(np.mean(ratio)) < 0.15, head.camera_id
        # holes on the subject come only from the modelled causes (edges, stereo shadows, random drop-outs)
        assert np.mean(f.depth_mm[on_subject & flat] > 0) > 0.9, head.camera_id


def test_same_seed_same_frames_and_seed_changes_them(rig4: RigConfig) -> None:
    a, _ = build_world(rig4).render(0.2, ["cam0"])
    b, _ = build_world(rig4).render(0.2, ["cam0"])
    assert np.array_equal(a["cam0"].colour_bgr, b["cam0"].colour_bgr)
    assert a["cam0"].depth_mm is not None and b["cam0"].depth_mm is not None
    assert np.array_equal(a["cam0"].depth_mm, b["cam0"].depth_mm)
    other = rig4.model_copy(update={"sim": rig4.sim.model_copy(update={"seed": rig4.sim.seed + 1})})
    c, _ = build_world(other).render(0.2, ["cam0"])
    assert not np.array_equal(a["cam0"].colour_bgr, c["cam0"].colour_bgr)


def test_render_order_does_not_change_a_camera(rig4: RigConfig) -> None:
    world = build_world(rig4)
    alone, _ = world.render(0.3, ["cam2"])
    together, _ = build_world(rig4).render(0.3)
    assert np.array_equal(alone["cam2"].colour_bgr, together["cam2"].colour_bgr)


def test_bring_your_own_mesh_renders(tmp_path: Path) -> None:
    scan = trimesh.creation.capsule(height=1.2, radius=0.25)
    scan.visual.vertex_colors = np.tile([200, 60, 40, 255], (len(scan.vertices), 1)).astype(np.uint8)
    scan.export(tmp_path / "scan.ply")
    rig = RigConfig.model_validate(
        {
            "name": "byo",
            "cameras": [
                {
                    "id": "cam0",
                    "kind": "sim",
                    "pose": {"position_m": [0, -2.4, 1.0], "look_at_m": [0, 0, 0.8]},
                }
            ],
            "sim": {"subjects": [{"kind": "mesh", "path": "scan.ply"}]},
        }
    )
    world = build_world(rig, base_dir=tmp_path)
    frames, truth = world.render(0.0)
    f = frames["cam0"]
    assert f.subject_mask.mean() > 0.01
    # the scan's red shows where the subject is
    seen = f.colour_bgr[f.subject_mask].astype(float).mean(axis=0)
    assert seen[2] > seen[0] + 40
    assert len(truth.subject_meshes) == 1


def test_sim_preview_cli_writes_sheets_and_ground_truth(tmp_path: Path) -> None:
    rig = Path(sys.executable).parent / "rig"
    out = tmp_path / "pv"
    proc = subprocess.run(
        [str(rig), "sim", "preview", "--config", str(CONFIGS / "rigs" / "sim-4cam.yaml"), "--frames", "1",
         "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert Path(result["sheets"][0]).is_file()
    cams = json.loads((out / "gt" / "cameras.json").read_text())["cameras"]
    assert [c["id"] for c in cams] == ["cam0", "cam1", "cam2", "cam3"]
    frame = json.loads((out / "gt" / "frame_0000.json").read_text())
    assert frame["targets"]["floor-board"]["corners_world_m"]
    mesh = o3d.io.read_triangle_mesh(str(out / "gt" / frame["subject_mesh_file"]))
    assert len(mesh.triangles) > 20000 and mesh.has_vertex_colors()


class _MovingBall:
    """A ball crossing the view at 4 m/s."""

    name = "ball"

    def __init__(self) -> None:
        s = o3d.geometry.TriangleMesh.create_sphere(0.2, 60)
        self._v = np.asarray(s.vertices, np.float32)
        self._f = np.asarray(s.triangles, np.int32)

    def mesh_at(self, t_s: float):  # type: ignore[no-untyped-def]
        from rig.sim.scene import MeshFrame, constant_albedo

        v = self._v + np.array([4.0 * t_s, 0.0, 1.0], np.float32)
        return MeshFrame("ball", v, self._f, constant_albedo((0.9, 0.9, 0.9)), is_subject=True)


def test_motion_blur_smears_a_moving_edge(rig4: RigConfig) -> None:
    one = rig4.model_copy(update={"cameras": [rig4.cameras[0]]})
    sharp = build_world(one)
    sharp.objects = [o for o in sharp.objects if o.name in ("floor", "backdrop")] + [_MovingBall()]
    blurred = build_world(one)
    blurred.objects = list(sharp.objects)
    blurred.motion_blur_samples = 6
    a = sharp.render(0.0)[0]["cam0"].colour_bgr.astype(np.float64).mean(axis=2)
    b = blurred.render(0.0)[0]["cam0"].colour_bgr.astype(np.float64).mean(axis=2)
    row = 400 + int(np.argmax(np.abs(np.diff(a[400:420], axis=1)).max(axis=1)))
    # the sharpest horizontal step across the ball's edge falls by more than half with 8 ms of blur at 4 m/s
    assert np.abs(np.diff(b[row])).max() < 0.5 * np.abs(np.diff(a[row])).max()


def test_stereo_shadows_leave_holes_beside_the_subject(rig4: RigConfig) -> None:
    world = build_world(rig4)
    frames, _ = world.render(0.4, ["cam0"])
    f = frames["cam0"]
    assert f.depth_mm is not None and f.z_true_m is not None
    head = world.camera("cam0")
    subject_z = f.subject_mask[::2, ::2]  # colour is twice the depth resolution
    assert subject_z.shape == f.depth_mm.shape and subject_z.any()
    near = ndimage.binary_dilation(subject_z, iterations=6) & ~ndimage.binary_dilation(
        subject_z, iterations=1
    )
    far = ~ndimage.binary_dilation(subject_z, iterations=40) & np.isfinite(f.z_true_m)
    hole_near = np.mean(f.depth_mm[near] == 0)
    hole_far = np.mean(f.depth_mm[far] == 0)
    assert head.depth_sensor is not None
    assert hole_near > 10 * max(hole_far, head.depth_sensor.random_hole_prob)
