"""Self-contact of a posed body: how much of its surface lies buried inside itself, and how far a limb is from
the rest of it.

Linear blend skinning lets a limb pass through the trunk as if it were not there (an arm swinging through the
chest, thighs merging at the groin). Real flesh does not, and a tracker following the simulated truth would
have to follow surface through solid body, so the clips keep limbs outside the body and ``buried_surface``
measures how well they do.

Buried surface: each triangle is tested at its centre, lifted ``offset_m`` (1 mm) off the surface along its
outward normal so that the triangle's own side does not count. The lifted point is inside the body when the
body's winding number there is at least 1, counted along rays as exits minus entries (triangle normals point
out): unlike the parity of crossings, this stays right where the mesh passes through itself (a point inside
two overlapping parts has winding number 2). Three rays vote (along the normal and two fixed random
directions) so one that grazes an edge cannot decide. The share is by area. A surface within 1 mm of another
part of the body, or touching it, counts as buried: contact means a gap of a few millimetres.

Only the body's skin is measured: anny's mesh also holds its eyeballs and a mouth part, small closed
components partly inside the head (0.8 % of the area), which :func:`skin_triangles` leaves out. A skirt is a
separate shell pushed out of the body every frame (``rig.sim.skirt``), not part of this measure
(``within=`` tests the body against it instead).

Fitting clips to a body (:func:`fit_arm_limit`, :func:`fit_clip`, giving a ``rig.sim.motion.ClipFit``): the
gap between parts (:func:`surface_gap_m`, signed) as a function of one joint angle, solved for a target by
:func:`fit_gap`: how low the arms may hang and stay 2 cm clear, and where the hands touch the hips.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import open3d as o3d
import scipy.sparse
from scipy.sparse.csgraph import connected_components

from rig.sim.body import AnnyBody
from rig.sim.garments import BodyRegions
from rig.sim.motion import (
    STANCE_ARM_ABDUCTION_DEG,
    ClipFit,
    JointAngles,
    MotionClip,
    stance_with_arms_at,
)
from rig.sim.scene import I32

log = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
Bool = npt.NDArray[np.bool_]


def _tensor(array: npt.NDArray[np.generic]) -> o3d.core.Tensor:
    return o3d.core.Tensor(array)  # type: ignore[call-overload,no-any-return]


def _scene(vertices: F64, triangles: I32) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(_tensor(vertices.astype(np.float32)), _tensor(triangles.astype(np.uint32)))
    return scene


def skin_triangles(triangles: I32, n_vertices: int) -> I32:
    """The triangles of the mesh's largest connected piece (anny's skin, without eyeballs and mouth)."""
    edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]]])
    graph = scipy.sparse.coo_matrix(
        (np.ones(edges.shape[0]), (edges[:, 0], edges[:, 1])), shape=(n_vertices, n_vertices)
    )
    _, label = connected_components(graph, directed=False)
    piece = label[triangles[:, 0]]
    return np.asarray(triangles[piece == np.bincount(piece).argmax()], dtype=np.int32)


def _face_geometry(vertices: F64, triangles: I32) -> tuple[F64, F64, F64]:
    """Triangle centres (M, 3), unit outward normals (M, 3) and areas (M,)."""
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    cross = np.cross(b - a, c - a)
    double_area = np.linalg.norm(cross, axis=1)
    normals = cross / np.maximum(double_area, 1e-20)[:, None]
    return (a + b + c) / 3.0, normals, 0.5 * double_area


def _winding(
    scene: o3d.t.geometry.RaycastingScene, origins: F64, directions: F64, normals: F64
) -> tuple[F64, I64]:
    """The mesh's winding number at each origin (M,), counted along one ray each (exits minus entries), and
    the first triangle each ray crosses (-1 for none)."""
    rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
    hits = scene.list_intersections(_tensor(rays))
    ray = hits["ray_ids"].numpy().astype(np.int64)
    face = hits["primitive_ids"].numpy().astype(np.int64)
    crossing = np.sign(np.einsum("ij,ij->i", normals[face], directions[ray]))  # +1 leaving, -1 entering
    first = np.full(origins.shape[0], -1, dtype=np.int64)
    if ray.size:
        order = np.lexsort((hits["t_hit"].numpy(), ray))
        starts = order[np.r_[True, ray[order][1:] != ray[order][:-1]]]
        first[ray[starts]] = face[starts]
    winding = np.bincount(ray, weights=crossing, minlength=origins.shape[0]).astype(np.float64)
    return winding, first


@dataclass(frozen=True, slots=True)
class BuriedSurface:
    """Which triangles of a surface lie buried inside the body, with their areas."""

    buried: Bool  # (M,) the triangle's centre is inside the body (or within offset_m of another part)
    cover: I64  # (M,) for a buried triangle, the first triangle above it along its normal (-1 otherwise)
    area_m2: F64  # (M,) triangle areas

    @property
    def share(self) -> float:
        """Buried area over the whole area."""
        return float(self.area_m2[self.buried].sum() / self.area_m2.sum())

    def share_within(self, mask: Bool) -> float:
        """Buried area of the triangles in ``mask`` over the whole area (so the parts add up to ``share``)."""
        return float(self.area_m2[self.buried & mask].sum() / self.area_m2.sum())


#: Ray directions besides the normal, one fixed random pair per triangle count (deterministic measures).
_DIRECTIONS: dict[int, F64] = {}


def _random_directions(n: int) -> F64:
    if n not in _DIRECTIONS:
        d = np.random.default_rng(0).normal(size=(2, n, 3))
        _DIRECTIONS[n] = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return _DIRECTIONS[n]


def buried_surface(
    vertices_m: F64, triangles: I32, offset_m: float = 1e-3, within: tuple[F64, I32] | None = None
) -> BuriedSurface:
    """Which triangles of a closed surface lie inside the volume it encloses (see the module notes).

    ``triangles`` must form a closed, consistently outward-oriented surface (``skin_triangles`` of anny's
    mesh is, in every pose: posing moves vertices, never the topology). ``within``: test against another
    closed surface (vertices, triangles) instead, e.g. which of the body lies inside a skirt's cloth.
    """
    vertices = np.asarray(vertices_m, dtype=np.float64)
    centres, normals, area = _face_geometry(vertices, triangles)
    lifted = centres + offset_m * normals
    if within is None:
        scene, scene_normals = _scene(vertices, triangles), normals
    else:
        other = np.asarray(within[0], dtype=np.float64)
        scene, scene_normals = _scene(other, within[1]), _face_geometry(other, within[1])[1]
    winding, cover = _winding(scene, lifted, normals, scene_normals)
    votes = (winding > 0.5).astype(np.int64)
    for directions in _random_directions(triangles.shape[0]):
        votes += _winding(scene, lifted, directions, scene_normals)[0] > 0.5
    buried = votes >= 2
    return BuriedSurface(buried, np.where(buried, cover, -1), area)


#: Kinds of buried surface, by the two parts that meet there (see :class:`BodyParts`).
BURIED_KINDS = ("limbs", "joint folds", "within a part")
PARTS = ("trunk", "head", "arm.L", "arm.R", "leg.L", "leg.R", "foot.L", "foot.R")
#: Parts whose own surfaces may fold onto each other without a limb being in the way.
_FOLDING_PARTS = np.array([PARTS.index(p) for p in ("trunk", "head", "foot.L", "foot.R")])
#: Joints whose creases are folds: (bone whose head is the joint, parts it links, reach in metres).
_JOINT_FOLDS = (
    ("upperarm01", ("arm", "trunk"), 0.14),  # armpits
    ("upperleg01", ("leg", "trunk"), 0.18),  # groin, and belly on thigh
    ("lowerarm01", ("arm",), 0.10),  # elbows
    ("lowerleg01", ("leg",), 0.14),  # knees
    ("foot", ("leg", "foot"), 0.08),  # ankles
)


@dataclass(frozen=True, slots=True)
class BodyParts:
    """Which part of the body each triangle belongs to, to tell kinds of buried surface apart.

    Parts (:data:`PARTS`) by the largest skinning weight. A buried triangle is covered by the part its normal
    ray meets first. It is a *joint fold* where it lies within a joint's reach in the rest pose and it and its
    cover belong to the parts that joint links (armpits: arm and trunk, 14 cm from the shoulder joint; groin:
    thigh and trunk, 18 cm from the hip joint; elbows, knees, ankles: 10, 14, 8 cm): skinning creases the
    flesh there, as a real body does. It is *within a part* where both belong to the trunk, the head or the
    same foot (the shoe layer pressing the toes together, hair over the ears). All the rest is *limbs*: a limb
    inside the trunk, the head or another limb, or pressed against it, which the clips must avoid.
    """

    part: I64  # (M,) index into PARTS
    rest_centres_m: F64  # (M, 3) triangle centres in the rest pose
    joints: tuple[tuple[I64, F64, float], ...]  # (parts linked, joint's rest position (3,), reach m)

    @classmethod
    def of(cls, body: AnnyBody, regions: BodyRegions, triangles: I32) -> BodyParts:
        weights = np.stack([regions.torso, regions.head, *regions.arm, *regions.leg, *regions.foot])  # (8, V)
        part = weights[:, triangles].mean(axis=2).argmax(axis=0)
        heads = body.rest_bone_heads_m
        joints = []
        for bone, linked, reach in _JOINT_FOLDS:
            for side in (".L", ".R"):
                ids = np.array([PARTS.index(p if p == "trunk" else p + side) for p in linked])
                joints.append((ids, heads[body.model.bone_index(bone + side)], reach))
        centres = body.rest_vertices_m[triangles].mean(axis=1)
        return cls(part.astype(np.int64), centres, tuple(joints))

    def kinds(self, buried: BuriedSurface) -> dict[str, float]:
        """The buried share by kind (:data:`BURIED_KINDS`; they add up to ``buried.share``)."""
        ids = np.flatnonzero(buried.buried)
        cover = buried.cover[ids]
        known = cover >= 0  # a buried triangle whose normal ray met nothing counts as limbs
        a, b = self.part[ids], self.part[np.where(known, cover, ids)]
        at = self.rest_centres_m[ids]
        fold = np.zeros(ids.size, dtype=bool)
        for linked, centre, reach in self.joints:
            near = np.linalg.norm(at - centre, axis=1) < reach
            fold |= known & near & np.isin(a, linked) & np.isin(b, linked)
        within = known & ~fold & (a == b) & np.isin(a, _FOLDING_PARTS)
        kind = np.where(fold, 1, np.where(within, 2, 0))
        total = buried.area_m2.sum()
        area = buried.area_m2[ids]
        return {name: float(area[kind == k].sum() / total) for k, name in enumerate(BURIED_KINDS)}


#: A point counts as behind a surface when it lies more than this far off the side its normal points to
#: (cosine of the angle between the normal and the way to the point): a point beside an open surface's rim
#: (above a skirt's waistband) is not behind it.
_BEHIND_COS = -0.3


def _signed_gaps(points: F64, vertices: F64, triangles: I32) -> F64:
    scene = _scene(vertices, triangles)
    closest = scene.compute_closest_points(_tensor(points.astype(np.float32)))
    offset = points - closest["points"].numpy().astype(np.float64)
    distance = np.linalg.norm(offset, axis=1)
    normal = closest["primitive_normals"].numpy().astype(np.float64)
    cos = np.einsum("ij,ij->i", offset, normal) / np.maximum(distance, 1e-12)
    return np.asarray(np.where(cos < _BEHIND_COS, -distance, distance), dtype=np.float64)


def surface_gap_m(vertices_m: F64, probe: I64, others: I32, worn: Sequence[tuple[F64, I32]] = ()) -> float:
    """The least signed distance from the ``probe`` vertices to the surface of the ``others`` triangles, or to
    any ``worn`` surface (vertices, triangles: a skirt's outer surface).

    Negative when a probe vertex lies behind a surface (inside the body, or under the skirt), judged by the
    normal of the triangle closest to it; meant for gaps and penetrations of a few centimetres at most.
    """
    vertices = np.asarray(vertices_m, dtype=np.float64)
    points = vertices[probe]
    gaps = [_signed_gaps(points, vertices, others).min()]
    gaps += [_signed_gaps(points, np.asarray(v, dtype=np.float64), t).min() for v, t in worn]
    return float(min(gaps))


def fit_gap(
    gap_at: Callable[[float], float],
    target_m: float,
    lo: float,
    hi: float,
    *,
    tolerance_m: float = 5e-4,
    max_evaluations: int = 10,
) -> float:
    """The amount in [lo, hi] at which ``gap_at`` (growing with the amount) reaches ``target_m``.

    ``lo`` when the gap there is already at least the target, ``hi`` (logged) when even that is short of it;
    otherwise regula falsi (Illinois), to ``tolerance_m`` or ``max_evaluations`` calls of ``gap_at``.
    """
    g_lo = gap_at(lo) - target_m
    if g_lo >= 0.0:
        return lo
    g_hi = gap_at(hi) - target_m
    if g_hi < 0.0:
        log.info(
            "gap %.1f mm short of %.1f mm even at %.3g: fitted to the end", -g_hi * 1e3, target_m * 1e3, hi
        )
        return hi
    best, best_g = hi, g_hi
    side = 0
    for _ in range(max_evaluations - 2):
        x = (lo * g_hi - hi * g_lo) / (g_hi - g_lo)
        g = gap_at(x) - target_m
        if g >= 0.0 and g < best_g:
            best, best_g = x, g
        if abs(g) < tolerance_m:
            return x
        if g < 0.0:
            lo, g_lo = x, g
            if side == -1:
                g_hi *= 0.5
            side = -1
        else:
            hi, g_hi = x, g
            if side == 1:
                g_lo *= 0.5
            side = 1
    return best


# ------------------------------------------------------------------------------------- fitting clips to a body

#: How far the hanging arms stay off the trunk, thighs and skirt: the least distance between the dressed
#: surfaces, from about halfway down the upper arm to the fingertips (the armpit itself folds: see
#: ``BodyParts``). It leaves room for the arm swing of ``walk_in_place``.
ARM_GAP_M = 0.02
#: Where the arm's gap is measured from: this fraction of the way from the shoulder joint to the wrist.
_ARM_FROM = 0.3


@dataclass(frozen=True, slots=True)
class LimbParts:
    """The parts of a body whose gaps a fit measures (vertex ids), and the surface they keep off (triangles)."""

    arms: I64  # both arms from about halfway down the upper arm to the fingertips
    hands: I64  # both hands (wrist, metacarpal and finger bones)
    trunk_and_legs: I32  # triangles with no arm vertex

    @classmethod
    def of(cls, body: AnnyBody, regions: BodyRegions) -> LimbParts:
        arm = np.asarray(regions.arm > 0.5, dtype=bool)  # (2, V)
        arms = np.flatnonzero((arm & (regions.arm_coordinate > _ARM_FROM)).any(axis=0))
        hand_bones = [
            i for i, b in enumerate(body.bone_labels) if b.startswith(("wrist", "metacarpal", "finger"))
        ]
        hands = np.flatnonzero(body.skin_weights_dense()[:, hand_bones].sum(axis=1) > 0.5)
        no_arm: Bool = ~np.any(arm, axis=0)
        trunk_and_legs = body.triangles[no_arm[body.triangles].all(axis=1)]
        return cls(arms.astype(np.int64), hands.astype(np.int64), np.asarray(trunk_and_legs, dtype=np.int32))


#: A dressed body posed by joint angles: its vertices (V, 3) and the surfaces worn over it (vertices,
#: triangles; a skirt's outer surface), in the body frame.
DressedAt = Callable[[JointAngles], tuple[F64, Sequence[tuple[F64, I32]]]]


def fit_arm_limit(parts: LimbParts, dressed_at: DressedAt) -> float:
    """How low the upper arms may hang (abduction, degrees from the A-pose) before the arms come within
    :data:`ARM_GAP_M` of the trunk, the thighs or a skirt; infinite when the stance's straight-down arms are
    clear. A handful of posed evaluations."""

    def arm_gap(raise_deg: float) -> float:
        vertices, worn = dressed_at(stance_with_arms_at(STANCE_ARM_ABDUCTION_DEG - raise_deg))
        return surface_gap_m(vertices, parts.arms, parts.trunk_and_legs, worn)

    raise_deg = fit_gap(arm_gap, ARM_GAP_M, 0.0, STANCE_ARM_ABDUCTION_DEG)
    return STANCE_ARM_ABDUCTION_DEG - raise_deg if raise_deg > 0.0 else math.inf


def fit_clip(
    parts: LimbParts,
    clip: MotionClip,
    dressed_at: DressedAt,
    adjust: JointAngles | None = None,
    arm_limit_deg: float | None = None,
) -> ClipFit:
    """The corrections that fit ``clip`` (with ``adjust`` added) to one dressed body.

    The arm limit (:func:`fit_arm_limit`, unless given), and for a clip that touches, the amount of its
    correction that puts the hands :attr:`Contact.gap_mm` off the trunk and hips (or the skirt over them).
    """
    limit = fit_arm_limit(parts, dressed_at) if arm_limit_deg is None else arm_limit_deg
    fit = ClipFit(limit)
    contact = clip.contact
    if contact is None:
        return fit
    t_s = contact.at * clip.duration_s

    def hand_gap(amount: float) -> float:
        angles, _ = clip.fitted_angles_at(t_s, adjust, dataclasses.replace(fit, contact_amount=amount))
        vertices, worn = dressed_at(angles)
        return surface_gap_m(vertices, parts.hands, parts.trunk_and_legs, worn)

    amount = fit_gap(hand_gap, contact.gap_mm * 1e-3, -_CONTACT_RANGE, _CONTACT_RANGE)
    log.debug("fitted %s: arms down to %.1f deg, contact %.2f", clip.name, limit, amount)
    return dataclasses.replace(fit, contact_amount=amount)


#: The contact correction is sought within this many units either way (degrees, for the hands on the hips).
_CONTACT_RANGE = 20.0
