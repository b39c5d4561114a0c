"""Simulated subjects: anny bodies pose plausibly, clothes stay closed and clear of the body, seeds repeat,
and bring-your-own meshes (PLY, OBJ, sequences) load as subject frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import trimesh
from PIL import Image
from pydantic import ValidationError

from rig.sim.body import AnnyBody, Phenotype
from rig.sim.garments import GarmentsConfig, ShirtConfig, SkirtConfig, TrousersConfig
from rig.sim.motion import ClipFit, UnknownMotionError, get_motion, motion_names
from rig.sim.preview import merged_mesh
from rig.sim.scene import MeshFrame, SceneObject
from rig.sim.subject import (
    SUBJECT_CONFIG,
    AnnySubject,
    AnnySubjectConfig,
    MeshLoadError,
    MeshSubject,
    MeshSubjectConfig,
    build_subject,
)
from rig.sim.world import World

PHENOTYPE = Phenotype(gender=0.3, age=0.7, muscle=0.5, weight=0.5, height=0.35, proportions=0.3)


def _signed_distance(surface: MeshFrame, points: np.ndarray) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(surface.vertices_m), o3d.core.Tensor(surface.triangles.astype(np.uint32))
    )
    return scene.compute_signed_distance(o3d.core.Tensor(points.astype(np.float32)), nsamples=5).numpy()


def _watertight(frame: MeshFrame) -> bool:
    mesh = trimesh.Trimesh(frame.vertices_m, frame.triangles, process=False)
    return bool(mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0)


def _random_hits(frame: MeshFrame, n: int = 500, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    tri = rng.integers(0, frame.triangles.shape[0], n).astype(np.int32)
    uv = rng.uniform(0.0, 0.5, (n, 2)).astype(np.float32)
    return tri, uv


@pytest.fixture(scope="module")
def subject() -> AnnySubject:
    return AnnySubject(AnnySubjectConfig(phenotype=PHENOTYPE, motion="stand"), seed=3)


@pytest.fixture(scope="module")
def skirted() -> AnnySubject:
    garments = GarmentsConfig(top=ShirtConfig(sleeve_length=1.0), bottom=SkirtConfig())
    return AnnySubject(
        AnnySubjectConfig(phenotype=PHENOTYPE, motion="walk_in_place", garments=garments), seed=4
    )


def _retimed(subject: AnnySubject, motion: str) -> AnnySubject:
    return AnnySubject(subject.config.model_copy(update={"motion": motion}), subject.seed)


# ---------------------------------------------------------------------------------------------- body


def test_anny_frame_faces_minus_y_with_left_at_plus_x() -> None:
    body = AnnyBody(PHENOTYPE)
    v, heads, labels = body.rest_vertices_m, body.rest_bone_heads_m, body.bone_labels
    head = heads[labels.index("head")]
    near_head = v[np.linalg.norm(v - head, axis=1) < 0.15]
    nose = near_head[np.argmin(near_head[:, 1])]
    assert nose[1] < head[1] - 0.08 and abs(nose[0]) < 0.01  # the face points to -y
    toe, ankle = heads[labels.index("toe1-1.L")], heads[labels.index("foot.L")]
    assert toe[1] < ankle[1] - 0.08  # so do the toes
    assert heads[labels.index("upperarm01.L"), 0] > 0.1 and heads[labels.index("upperarm01.R"), 0] < -0.1
    assert v[:, 2].min() == pytest.approx(0.0, abs=1e-9)
    assert 1.5 < body.stature_m < 2.0


def test_stature_sets_the_height() -> None:
    subject = AnnySubject(AnnySubjectConfig(phenotype=PHENOTYPE, stature_m=1.62), seed=0)
    assert subject.body.stature_m == pytest.approx(1.62, abs=0.02)


def test_clothed_body_and_skirt_are_watertight_in_several_poses(
    subject: AnnySubject, skirted: AnnySubject
) -> None:
    for motion, t in (("stand", 0.7), ("squat", 2.0), ("arms_raised", 2.0)):
        body = _retimed(subject, motion).meshes_at(t)[0]
        assert _watertight(body), motion
    for t in (0.0, 0.3, 0.9):
        frames = skirted.meshes_at(t)
        assert [f.name for f in frames] == ["subject/body", "subject/skirt"]
        assert all(_watertight(f) and f.is_subject for f in frames)


def test_skirt_stays_clear_of_the_body(skirted: AnnySubject) -> None:
    turning = _retimed(skirted, "turn_around")
    for s, t in ((skirted, 0.3), (skirted, 0.9), (turning, 2.0), (turning, 5.5)):
        body, skirt = s.meshes_at(t)
        assert _signed_distance(body, skirt.vertices_m).min() > -1e-3
        # the skirt leaves the body: its hem hangs away from the legs
        assert s.skirt is not None
        rings, segments = s.skirt.rings, s.skirt.segments
        hem = skirt.vertices_m[(rings - 1) * segments : rings * segments]
        assert _signed_distance(body, hem).max() > 0.03


def test_same_seed_repeats_and_other_seeds_differ() -> None:
    config = AnnySubjectConfig(garments=GarmentsConfig(bottom=SkirtConfig()))
    a, b, c = AnnySubject(config, 11), AnnySubject(config, 11), AnnySubject(config, 12)
    assert a.phenotype == b.phenotype and a.phenotype != c.phenotype
    assert a.skin_tone == b.skin_tone and a.skin_tone != c.skin_tone
    for fa, fb, fc in zip(a.meshes_at(0.4), b.meshes_at(0.4), c.meshes_at(0.4), strict=True):
        np.testing.assert_array_equal(fa.vertices_m, fb.vertices_m)
        tri, uv = _random_hits(fa)
        rgb = fa.albedo(tri, uv)
        assert rgb.dtype == np.float32 and rgb.shape == (tri.size, 3)
        assert rgb.min() >= 0.0 and rgb.max() <= 1.0
        np.testing.assert_array_equal(rgb, fb.albedo(tri, uv))
        if fa.vertices_m.shape == fc.vertices_m.shape:
            assert not np.allclose(fa.vertices_m, fc.vertices_m)
        assert not np.allclose(rgb, fc.albedo(*_random_hits(fc)))


def test_layers_follow_sleeve_and_leg_lengths() -> None:
    long = AnnySubject(
        AnnySubjectConfig(
            phenotype=PHENOTYPE,
            garments=GarmentsConfig(top=ShirtConfig(sleeve_length=1.0), bottom=TrousersConfig()),
        ),
        0,
    )
    short = AnnySubject(
        AnnySubjectConfig(
            phenotype=PHENOTYPE,
            garments=GarmentsConfig(
                top=ShirtConfig(sleeve_length=0.0), bottom=TrousersConfig(leg_length=0.3)
            ),
        ),
        0,
    )
    regions = long._regions
    forearm = (regions.arm[0] > 0.9) & (regions.arm_coordinate[0] > 0.6) & (regions.arm_coordinate[0] < 0.9)
    shin = (regions.leg[0] > 0.9) & (regions.leg_coordinate[0] > 0.6) & (regions.leg_coordinate[0] < 0.9)
    shirt, trousers = 2, 3  # LAYER_NAMES order: eyes, shoes, shirt, trousers, hair
    assert (
        long.layers.weights[forearm, shirt].min() > 0.9 and short.layers.weights[forearm, shirt].max() < 0.1
    )
    assert (
        long.layers.weights[shin, trousers].min() > 0.9 and short.layers.weights[shin, trousers].max() < 0.1
    )
    # clothes stand off the skin by millimetres, bare skin not at all
    assert 0.001 < long.layers.offsets_m[forearm].mean() < 0.01
    assert short.layers.offsets_m[forearm].max() < 1e-4


# -------------------------------------------------------------------------------------------- motion


def _wrist_and_head(s: AnnySubject, t: float) -> tuple[float, float]:
    """The lower wrist's height and the top of the head's, posed."""
    posed = s.posed_body_at(t)
    labels = s.body.bone_labels
    wrists = posed.bone_heads_m[[labels.index("wrist.L"), labels.index("wrist.R")], 2]
    head_bone = s.body.rest_bone_heads_m[labels.index("head")]
    skull = np.linalg.norm(s.body.rest_vertices_m - head_bone, axis=1) < 0.2
    skull &= s.body.rest_vertices_m[:, 2] > head_bone[2]
    return float(wrists.min()), float(posed.vertices_m[skull, 2].max())


def test_each_clip_gives_a_plausible_pose(subject: AnnySubject) -> None:
    stature = subject.body.stature_m
    for name in motion_names():
        s = _retimed(subject, name)
        for t in np.linspace(0.0, s.clip.duration_s, 5):
            v = s.meshes_at(float(t))[0].vertices_m
            assert v[:, 2].min() == pytest.approx(0.0, abs=1e-6), name  # feet (shoes) on the floor
            assert 0.6 * stature < v[:, 2].max() < 1.35 * stature, name
            assert np.abs(v[:, :2]).max() < 1.0, name  # stays on its spot
    squat = _retimed(subject, "squat")
    assert (
        squat.meshes_at(2.0)[0].vertices_m[:, 2].max() < squat.meshes_at(0.0)[0].vertices_m[:, 2].max() - 0.2
    )
    raised = _retimed(subject, "arms_raised")
    wrist, head = _wrist_and_head(raised, 2.0)
    assert wrist > head + 0.05
    wrist, head = _wrist_and_head(raised, 0.0)
    assert wrist < 0.6 * head  # arms down at the sides before and after
    wave = _retimed(subject, "wave")
    labels = wave.body.bone_labels
    heads = wave.posed_body_at(2.0).bone_heads_m
    assert heads[labels.index("wrist.R"), 2] > heads[labels.index("head"), 2]  # the right hand waves
    assert heads[labels.index("wrist.L"), 2] < heads[labels.index("spine05"), 2] + 0.1


def test_turn_around_turns_a_full_circle(subject: AnnySubject) -> None:
    s = _retimed(subject, "turn_around")
    times = np.linspace(0.0, s.clip.duration_s, 33)
    facing = np.array([s.posed_body_at(float(t)).facing for t in times])
    assert facing[0] @ np.array([0.0, -1.0, 0.0]) > 0.99
    angle = np.unwrap(np.arctan2(facing[:, 1], facing[:, 0]))
    assert abs(angle[-1] - angle[0]) == pytest.approx(2.0 * np.pi, abs=0.2)
    assert np.all(np.diff(angle) > -0.05)  # one way round


def test_walk_in_place_alternates_feet(subject: AnnySubject) -> None:
    s = _retimed(subject, "walk_in_place")
    labels = s.body.bone_labels
    feet = [labels.index("foot.L"), labels.index("foot.R")]
    cycle = s.clip.duration_s / 4.0
    left_up = s.posed_body_at(cycle / 4).bone_heads_m[feet, 2]
    right_up = s.posed_body_at(3 * cycle / 4).bone_heads_m[feet, 2]
    assert left_up[0] > left_up[1] + 0.1 and right_up[1] > right_up[0] + 0.1


def test_clips_are_smooth_and_loop() -> None:
    h = 0.002
    for name in motion_names():
        clip = get_motion(name)
        times = np.arange(-0.2, clip.duration_s + 0.2, h)
        samples = []
        for t in times:
            angles, heading = clip.angles_at(float(t))
            samples.append([heading, *(a for joint in sorted(angles) for a in angles[joint])])
        lengths = {len(s) for s in samples}
        width = max(lengths)
        values = np.array([s + [0.0] * (width - len(s)) for s in samples])
        values[:, 0] = np.rad2deg(np.unwrap(values[:, 0], period=2.0 * np.pi))
        velocity = np.diff(values, axis=0) / h  # degrees per second
        assert np.abs(velocity).max() < 1000.0, name  # no jumps, across the loop too
        assert np.abs(np.diff(velocity, axis=0)).max() < 15.0, name  # no kinks: velocity is continuous


def test_fitted_clips_stay_smooth() -> None:
    # The arm limit and the contact correction keep the curves C1: no jump or kink where the limit takes over.
    h = 0.002
    fit = ClipFit(arm_abduction_max_deg=25.0, contact_amount=5.0)
    for name in ("stand", "walk_in_place", "hands_on_hips", "arms_raised"):
        clip = get_motion(name)
        times = np.arange(-0.2, clip.duration_s + 0.2, h)
        values = []
        for t in times:
            angles, _ = clip.fitted_angles_at(float(t), None, fit)
            values.append([a for joint in sorted(angles) for a in angles[joint]])
        velocity = np.diff(np.array(values), axis=0) / h
        assert np.abs(velocity).max() < 1000.0, name
        assert np.abs(np.diff(velocity, axis=0)).max() < 15.0, name
    angles, _ = get_motion("stand").fitted_angles_at(0.0, None, fit)
    assert angles["upperarm01.L"][1] <= 25.0 and angles["upperarm01.R"][1] <= 25.0  # arms held off the body


def test_motion_speed_plays_the_clip_faster(subject: AnnySubject) -> None:
    walk = _retimed(subject, "walk_in_place")
    fast = AnnySubject(walk.config.model_copy(update={"motion_speed": 3.0, "time_offset_s": 0.5}), walk.seed)
    for t in (0.0, 0.1, 0.37):
        np.testing.assert_array_equal(
            fast.meshes_at(t)[0].vertices_m, walk.meshes_at(0.5 + 3.0 * t)[0].vertices_m
        )
    for bad in (0.0, -1.0, 11.0):
        with pytest.raises(ValidationError, match="motion_speed"):
            AnnySubjectConfig(motion_speed=bad)


def test_true_mesh_keeps_its_vertices_from_frame_to_frame(skirted: AnnySubject, tmp_path: Path) -> None:
    # Every true vertex is a correspondence: same count and triangles in every frame (skirt included), each
    # vertex moved as the body moves, and the gt/ PLY keeps that order when read back.
    t0, t1 = 0.3, 0.3 + 1.0 / 30.0
    a, b = skirted.mesh_at(t0), skirted.mesh_at(t1)
    assert (
        a.vertices_m.shape == b.vertices_m.shape == (skirted.body.rest_vertices_m.shape[0] + 2 * 24 * 96, 3)
    )
    np.testing.assert_array_equal(a.triangles, b.triangles)
    step = np.linalg.norm(b.vertices_m - a.vertices_m, axis=1)
    assert np.median(step) > 0.0 and step.max() < 0.1  # under 3 m/s, marching (the hands swing fastest)
    edges = np.concatenate([a.triangles[:, [0, 1]], a.triangles[:, [1, 2]], a.triangles[:, [2, 0]]])
    stretch = np.linalg.norm(np.diff(b.vertices_m[edges], axis=1), axis=-1) / np.maximum(
        np.linalg.norm(np.diff(a.vertices_m[edges], axis=1), axis=-1), 1e-9
    )
    assert stretch.min() > 0.8 and stretch.max() < 1.25  # neighbours stay neighbours: nothing reordered
    world = World([], [skirted])
    for i, t in enumerate((t0, t1)):
        truth = world.truth_at(t)
        o3d.io.write_triangle_mesh(tmp_path / f"subject_{i:04d}.ply", merged_mesh(truth.subject_meshes))
        for read in (
            o3d.io.read_triangle_mesh(str(tmp_path / f"subject_{i:04d}.ply")),
            trimesh.load(tmp_path / f"subject_{i:04d}.ply", process=False),
        ):
            vertices = np.asarray(read.vertices)
            triangles = np.asarray(
                read.triangles if isinstance(read, o3d.geometry.TriangleMesh) else read.faces
            )
            np.testing.assert_array_equal(vertices, skirted.mesh_at(t).vertices_m.astype(np.float64))
            np.testing.assert_array_equal(triangles, a.triangles)


def test_unknown_motion_lists_the_valid_ones() -> None:
    with pytest.raises(UnknownMotionError, match="turn_around"):
        get_motion("moonwalk")
    with pytest.raises(ValidationError, match="walk_in_place"):
        AnnySubjectConfig(motion="moonwalk")


# ------------------------------------------------------------------------------------ world interface


def test_subjects_are_scene_objects_and_memoise_instants(skirted: AnnySubject) -> None:
    assert isinstance(skirted, SceneObject)
    first = skirted.meshes_at(1.25)
    again = skirted.meshes_at(1.25)
    assert all(a is b for a, b in zip(first, again, strict=True))
    merged = skirted.mesh_at(1.25)
    assert merged.name == "subject" and merged.is_subject
    assert merged.triangles.shape[0] == sum(f.triangles.shape[0] for f in first)
    n_body = first[0].triangles.shape[0]
    tri = np.array([5, n_body + 7], np.int32)
    uv = np.full((2, 2), 0.25, np.float32)
    expected = np.concatenate([first[0].albedo(tri[:1], uv[:1]), first[1].albedo(tri[1:] - n_body, uv[1:])])
    np.testing.assert_array_equal(merged.albedo(tri, uv), expected)


def test_configs_validate_and_build(tmp_path: Path) -> None:
    trimesh.creation.icosphere(subdivisions=2, radius=0.3).export(tmp_path / "ball.ply")
    anny_cfg = SUBJECT_CONFIG.validate_python(
        {
            "kind": "anny",
            "name": "alice",
            "motion": "wave",
            "position_m": [0.5, 0.0],
            "heading_deg": 90,
            "garments": {"bottom": {"kind": "skirt", "length_m": 0.5}},
            "seed": 2,
        }
    )
    mesh_cfg = SUBJECT_CONFIG.validate_python({"kind": "mesh", "path": "ball.ply", "units": "m"})
    assert isinstance(anny_cfg, AnnySubjectConfig) and isinstance(mesh_cfg, MeshSubjectConfig)
    assert SUBJECT_CONFIG.validate_python(SUBJECT_CONFIG.dump_python(anny_cfg, mode="json")) == anny_cfg
    with pytest.raises(ValidationError):
        SUBJECT_CONFIG.validate_python({"kind": "anny", "colour": "red"})
    with pytest.raises(ValidationError):
        SUBJECT_CONFIG.validate_python({"kind": "robot"})
    alice = build_subject(anny_cfg, seed=99)
    assert isinstance(alice, AnnySubject) and alice.seed == 2
    v = alice.meshes_at(0.0)[0].vertices_m
    assert v[:, 0].mean() == pytest.approx(0.5, abs=0.1)
    assert alice.posed_body_at(0.0).facing @ np.array([1.0, 0.0, 0.0]) > 0.99  # heading 90: faces +x
    ball = build_subject(mesh_cfg, base_dir=tmp_path)
    assert isinstance(ball, MeshSubject) and ball.mesh_at(0.0).vertices_m[:, 2].min() == pytest.approx(0.0)


# --------------------------------------------------------------------------------------- your meshes


def test_ply_with_vertex_colours(tmp_path: Path) -> None:
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.25)
    sphere.visual.vertex_colors = np.tile([255, 0, 0, 255], (len(sphere.vertices), 1)).astype(np.uint8)
    sphere.export(tmp_path / "ball.ply")
    s = MeshSubject(MeshSubjectConfig(path=str(tmp_path / "ball.ply"), position_m=(1.0, 2.0)))
    frame = s.mesh_at(0.0)
    assert frame.is_subject and frame.name == "scan"
    assert frame.vertices_m[:, 2].min() == pytest.approx(0.0, abs=1e-6)
    assert frame.vertices_m[:, :2].mean(axis=0) == pytest.approx((1.0, 2.0), abs=1e-3)
    rgb = frame.albedo(*_random_hits(frame, 50))
    np.testing.assert_allclose(rgb, np.tile([1.0, 0.0, 0.0], (50, 1)), atol=1e-5)


def test_obj_grey_fallback_units_and_up_axis(tmp_path: Path) -> None:
    box = trimesh.creation.box(
        extents=(400.0, 200.0, 1800.0)
    )  # millimetres, y up: its 1.8 m z turns into our -y
    box.apply_translation((0.0, 0.0, 5000.0))
    box.export(tmp_path / "box.obj")
    s = MeshSubject(MeshSubjectConfig(path=str(tmp_path / "box.obj"), units="mm", up_axis="y"))
    v = s.mesh_at(0.0).vertices_m
    extent = v.max(axis=0) - v.min(axis=0)
    np.testing.assert_allclose(extent, (0.4, 1.8, 0.2), atol=1e-4)  # file z -> our -y, file y -> our z
    assert v[:, 2].min() == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(s.mesh_at(0.0).albedo(*_random_hits(s.mesh_at(0.0), 10)), 0.5)


def test_textured_obj_samples_its_image(tmp_path: Path) -> None:
    quad = trimesh.Trimesh(
        vertices=[[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1]], faces=[[0, 1, 2], [0, 2, 3]], process=False
    )
    image = Image.new("RGB", (8, 8), (0, 0, 255))
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)
    quad.visual = trimesh.visual.TextureVisuals(uv=uv, image=image)
    quad.export(tmp_path / "quad.obj")
    frame = MeshSubject(MeshSubjectConfig(path=str(tmp_path / "quad.obj"))).mesh_at(0.0)
    rgb = frame.albedo(np.array([0, 1], np.int32), np.full((2, 2), 0.3, np.float32))
    np.testing.assert_allclose(rgb, [[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]], atol=1e-4)


def test_numbered_sequence_plays_at_its_fps(tmp_path: Path) -> None:
    for i, radius in enumerate((0.2, 0.3, 0.4), start=1):
        trimesh.creation.icosphere(subdivisions=1, radius=radius).export(tmp_path / f"scan_{i:04d}.ply")
    (tmp_path / "notes.txt").write_text("not a mesh")
    s = MeshSubject(
        MeshSubjectConfig(path=str(tmp_path / "scan_*.ply"), fps=10.0, centre=False, place_on_floor=False)
    )
    assert s.frame_count == 3
    radii = [float(np.abs(s.mesh_at(t).vertices_m).max()) for t in (0.0, 0.15, 0.25, 0.31)]
    np.testing.assert_allclose(radii, (0.2, 0.3, 0.4, 0.2), atol=1e-3)  # loops after the last frame
    held = MeshSubject(MeshSubjectConfig(path=str(tmp_path), fps=10.0, loop=False))
    assert held.frame_count == 3 and held.frame_index(5.0) == 2
    with pytest.raises(MeshLoadError, match="no such file"):
        MeshSubject(MeshSubjectConfig(path=str(tmp_path / "missing.ply")))
