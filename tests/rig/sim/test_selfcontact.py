"""Self-contact: the buried-surface measure against shapes whose answer is known, and the clips keeping the
default subject's limbs outside its body (contact, not interpenetration, where a clip means touch)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import trimesh

from rig.config import load_rig_config
from rig.sim.motion import STANCE_ARM_ABDUCTION_DEG, ClipFit, motion_names, stance_with_arms_at
from rig.sim.selfcontact import (
    BodyParts,
    LimbParts,
    buried_surface,
    fit_gap,
    skin_triangles,
    surface_gap_m,
)
from rig.sim.subject import AnnySubject, AnnySubjectConfig, build_subject

REPO = Path(__file__).resolve().parents[3]


def _spheres(*spheres: tuple[tuple[float, float, float], float]) -> tuple[np.ndarray, np.ndarray]:
    """Icospheres (centre, radius) as one mesh of separate closed pieces."""
    vertices, triangles, offset = [], [], 0
    for centre, radius in spheres:
        s = trimesh.creation.icosphere(subdivisions=5, radius=radius)
        vertices.append(s.vertices + np.asarray(centre))
        triangles.append(s.faces + offset)
        offset += len(s.vertices)
    return np.concatenate(vertices), np.concatenate(triangles).astype(np.int32)


def test_buried_share_of_overlapping_spheres_is_the_lens() -> None:
    # Two unit spheres one radius apart: each has the cap of height 1/2 (area pi) inside the other. A small
    # sphere inside both (winding number 2, where ray parity would call it outside) is buried all over.
    r = 0.3
    vertices, triangles = _spheres(((0.0, 0.0, 0.0), 1.0), ((1.0, 0.0, 0.0), 1.0), ((0.5, 0.0, 0.0), r))
    buried = buried_surface(vertices, triangles)
    expected = (2.0 * np.pi + 4.0 * np.pi * r**2) / (8.0 * np.pi + 4.0 * np.pi * r**2)
    assert buried.share == pytest.approx(expected, abs=0.005)
    n = len(triangles) // 3
    assert buried.buried[2 * n :].all()
    first = np.arange(3 * n) < n  # its cap inside the second sphere: area pi
    assert buried.share_within(first) == pytest.approx(1.0 / (8.0 + 4.0 * r**2), abs=0.003)
    apart = _spheres(((0.0, 0.0, 0.0), 1.0), ((2.01, 0.0, 0.0), 1.0))
    assert buried_surface(*apart).share == 0.0


def test_surface_gap_is_signed_and_fit_gap_finds_the_target() -> None:
    def gap(distance: float) -> float:
        vertices, triangles = _spheres(((0.0, 0.0, 0.0), 1.0), ((distance, 0.0, 0.0), 1.0))
        first = np.unique(triangles[: len(triangles) // 2])
        return surface_gap_m(vertices, first, triangles[len(triangles) // 2 :])

    assert gap(2.05) == pytest.approx(0.05, abs=1e-3)
    assert gap(1.95) == pytest.approx(-0.05, abs=2e-3)  # 5 cm into the other sphere
    assert fit_gap(gap, 0.003, 1.5, 2.5) == pytest.approx(2.003, abs=5e-4)
    assert fit_gap(gap, 0.003, 2.2, 2.5) == 2.2  # already clear at the low end
    assert fit_gap(gap, 0.003, 1.5, 1.8) == 1.8  # never clear: the high end


@pytest.fixture(scope="module")
def performer() -> AnnySubject:
    """configs/rigs/sim-8cam.yaml's walking subject (whose arms swung through its trunk: 10.4 % buried)."""
    rig = load_rig_config(REPO / "configs" / "rigs" / "sim-8cam.yaml")
    subject = build_subject(rig.sim.subjects[0], seed=rig.sim.seed)
    assert isinstance(subject, AnnySubject)
    return subject


def _kinds(subject: AnnySubject, vertices: np.ndarray) -> dict[str, float]:
    skin = skin_triangles(subject.body.triangles, subject.body.rest_vertices_m.shape[0])
    buried = buried_surface(vertices, skin)
    return {"all": buried.share, **BodyParts.of(subject.body, subject._regions, skin).kinds(buried)}


def test_the_measure_finds_arms_through_the_trunk(performer: AnnySubject) -> None:
    # The stance as written, unfitted: this body's hanging arms pass through its trunk and hips.
    vertices, _ = performer.dressed_at(stance_with_arms_at(STANCE_ARM_ABDUCTION_DEG))
    written = _kinds(performer, vertices)
    assert written["limbs"] > 0.05 and written["limbs"] > 3.0 * written["joint folds"]
    vertices, _ = performer.dressed_at(stance_with_arms_at(STANCE_ARM_ABDUCTION_DEG + 20.0))  # deeper
    assert _kinds(performer, vertices)["limbs"] > written["limbs"] + 0.02
    vertices, _ = performer.dressed_at({})  # the A-pose: arms well out
    assert _kinds(performer, vertices)["limbs"] < 0.001
    assert sum(written[k] for k in ("limbs", "joint folds", "within a part")) == pytest.approx(written["all"])


#: Buried shares the clips must stay under, for the performer at every instant measured. Limbs (a limb in the
#: trunk or another limb): 0.3 %, against 10 % before the clips were fitted to the body (the figures of
#: benchmarks/bench_buried.py: under 0.2 % in every clip, the rest is hands brushing the thighs and LBS at the
#: shoulder). Joint folds (armpits, groin, knees): under 1 % (the squat's knees and groin, 0.7 %). Within a
#: part: the shoe layer pressing the toes together and the hair over the ears, 0.9 % in every pose (garments,
#: not motion).
LIMITS = {"limbs": 0.003, "joint folds": 0.01, "within a part": 0.012, "all": 0.02}


def test_clips_keep_the_limbs_outside_the_body(performer: AnnySubject) -> None:
    for name in motion_names():
        subject = AnnySubject(performer.config.model_copy(update={"motion": name}), performer.seed)
        for phase in (0.2, 0.45, 0.8):
            kinds = _kinds(subject, subject.meshes_at(phase * subject.clip.duration_s)[0].vertices_m)
            for kind, limit in LIMITS.items():
                assert kinds[kind] < limit, (name, phase, kind, kinds)


def test_hands_on_hips_touches_the_hips_then_lets_go(performer: AnnySubject) -> None:
    subject = AnnySubject(performer.config.model_copy(update={"motion": "hands_on_hips"}), performer.seed)
    parts = LimbParts.of(subject.body, subject._regions)
    duration = subject.clip.duration_s

    def hand_gap(phase: float) -> float:
        vertices = subject.meshes_at(phase * duration)[0].vertices_m
        return surface_gap_m(vertices, parts.hands, parts.trunk_and_legs)

    # On the hips: the hands' nearest points rest 2 to 4 mm off the hips (in contact, not in them), and a
    # patch of fingers and palm lies within 1 cm of them.
    assert 0.002 < hand_gap(0.35) < 0.004
    vertices = subject.meshes_at(0.35 * duration)[0].vertices_m.astype(np.float64)
    hips = o3d.t.geometry.RaycastingScene()
    hips.add_triangles(
        o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(parts.trunk_and_legs.astype(np.uint32))
    )
    distance = hips.compute_distance(o3d.core.Tensor(vertices[parts.hands].astype(np.float32))).numpy()
    assert (distance < 0.01).sum() >= 30
    assert _kinds(subject, vertices)["limbs"] < 0.001
    # On the way there and back nothing passes through the body; then the arms go out and the hands are far.
    assert min(hand_gap(p) for p in (0.1, 0.15, 0.2, 0.5, 0.55, 0.6)) > 0.002
    assert hand_gap(0.85) > 0.2
    # The fit is what puts them there: the clip as written leaves this body's hands off or in its hips.
    assert abs(subject.fit.contact_amount) > 0.5
    written = AnnySubject(subject.config, subject.seed)
    written.fit = ClipFit(subject.fit.arm_abduction_max_deg)
    gap = surface_gap_m(written.meshes_at(0.35 * duration)[0].vertices_m, parts.hands, parts.trunk_and_legs)
    assert abs(gap - 0.003) > 0.003


def test_hands_on_hips_rests_on_a_skirt_not_through_it() -> None:
    rig = load_rig_config(REPO / "configs" / "rigs" / "sim-4cam.yaml")
    config = rig.sim.subjects[0]
    assert isinstance(config, AnnySubjectConfig)
    subject = AnnySubject(config.model_copy(update={"motion": "hands_on_hips"}), rig.sim.seed)
    body, skirt = subject.meshes_at(0.35 * subject.clip.duration_s)
    skin = skin_triangles(subject.body.triangles, subject.body.rest_vertices_m.shape[0])
    assert buried_surface(body.vertices_m, skin, within=(skirt.vertices_m, skirt.triangles)).share == 0.0
    assert subject.skirt is not None
    outer = skirt.triangles[(skirt.triangles < subject.skirt.rings * subject.skirt.segments).all(axis=1)]
    parts = LimbParts.of(subject.body, subject._regions)
    on_cloth = surface_gap_m(body.vertices_m, parts.hands, parts.trunk_and_legs, [(skirt.vertices_m, outer)])
    assert 0.002 < on_cloth < 0.004  # the hands rest on the cloth ...
    assert surface_gap_m(body.vertices_m, parts.hands, parts.trunk_and_legs) > 0.007  # ... over the hips
