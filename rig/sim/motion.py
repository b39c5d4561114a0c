"""Motion clips on anny's skeleton: smooth functions of time giving per-bone rotations and a body heading.

A clip is a function of its phase ``s`` in [0, 1] (time over duration) returning joint angles in degrees on a
small set of anatomical joints (see ``JOINTS``); the angles become ``local-ref`` delta rotations (see
``rig.sim.body`` for the axis conventions, found by turning each bone and watching where its child vertices
went). Every clip starts and ends in the same pose with zero velocity or is periodic, so looping is smooth
(C1); all angle curves are sinusoids, smoothsteps and squared half-sines, which are C1 everywhere.

Left-side joints are written once and mirrored: a right-side angle has the same anatomical meaning as its
left twin (``upperarm01.R`` abduction +40 lowers the right arm just as ``upperarm01.L`` +40 lowers the left).

Clips are written for no body in particular; :class:`ClipFit` fits them to one (``rig.sim.selfcontact``): the
upper arms hang no closer to the trunk than that body's shape allows (a heavy body holds them further out), and
where a clip means touch (:class:`Contact`: the hands on the hips) the pose is corrected so the hands rest a few
millimetres off that body's surface instead of sinking into it or floating.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from rig.sim.body import BodyPose, SubjectError

F64 = npt.NDArray[np.float64]

#: Left-arm axes in the reference pose (anny's A-pose): the elbow's hinge (flexion is positive), the forearm
#: and the upper arm directions. Measured from the reference skeleton; they vary by < 2 degrees with phenotype.
_ELBOW_HINGE_L = (-0.763, -0.089, -0.640)
_FOREARM_L = (0.514, -0.684, -0.518)
_UPPER_ARM_L = (0.644, -0.023, -0.765)
_AXES: dict[str, tuple[float, float, float]] = {
    "x": (1.0, 0.0, 0.0),
    "y": (0.0, 1.0, 0.0),
    "z": (0.0, 0.0, 1.0),
    "elbow": _ELBOW_HINGE_L,
    "forearm": _FOREARM_L,
    "upper_arm": _UPPER_ARM_L,
}

#: Joints a clip may drive, each a sequence of rotation axes applied in order (world-aligned, left side).
#: Arms: upper arm twist (negative turns the elbow crease up), abduction about y (positive lowers the arm from
#: the A-pose towards the side), flexion about x (negative raises it forward). Legs: hip flexion about x
#: (negative lifts the thigh forward), then adduction about y (positive brings the leg in); knee flexion
#: (positive); ankle adduction then flexion. Trunk and head: x bends forward, y leans to the subject's right
#: (the head side goes to -x), z turns to the left.
JOINTS: dict[str, tuple[str, ...]] = {
    "root": ("x", "y", "z"),
    "spine05": ("x", "y", "z"),
    "spine03": ("x", "y", "z"),
    "spine01": ("x", "y", "z"),
    "neck01": ("x", "y", "z"),
    "head": ("x", "y", "z"),
    "clavicle.L": ("y",),
    "shoulder01.L": ("y",),
    "upperarm01.L": ("upper_arm", "y", "x"),
    "lowerarm01.L": ("elbow",),
    "lowerarm02.L": ("forearm",),
    "wrist.L": ("elbow",),
    "upperleg01.L": ("x", "y"),
    "lowerleg01.L": ("x",),
    "foot.L": ("y", "x"),
}

JointAngles = dict[str, tuple[float, ...]]  # joint (".L" / ".R" / centre bone) -> angles in degrees


def _joint_axes(joint: str) -> list[F64]:
    """The rotation axes (unit) of a joint, mirrored through x = 0 for right-side bones."""
    left = joint[:-2] + ".L" if joint.endswith(".R") else joint
    if left not in JOINTS:
        raise SubjectError(f"motion joint {joint!r} is not one of {sorted(JOINTS)} (or their .R twins)")
    axes = []
    for name in JOINTS[left]:
        a = np.asarray(_AXES[name], dtype=np.float64)
        if joint.endswith(".R"):
            a = a * np.array([1.0, -1.0, -1.0])
        axes.append(a / np.linalg.norm(a))
    return axes


def _rodrigues(axes: F64, angles_rad: F64) -> F64:
    """Rotation matrices (N, 3, 3) about unit axes (N, 3) by angles (N,)."""
    x, y, z = axes[:, 0], axes[:, 1], axes[:, 2]
    c, s = np.cos(angles_rad), np.sin(angles_rad)
    C = 1.0 - c
    return np.stack(
        [
            np.stack([c + x * x * C, x * y * C - z * s, x * z * C + y * s], -1),
            np.stack([y * x * C + z * s, c + y * y * C, y * z * C - x * s], -1),
            np.stack([z * x * C - y * s, z * y * C + x * s, c + z * z * C], -1),
        ],
        -2,
    )


def joint_rotations(angles: Mapping[str, tuple[float, ...]]) -> dict[str, F64]:
    """Per-bone delta rotations (3, 3) for joint angles in degrees (axes applied in ``JOINTS`` order)."""
    bones, axes, values = [], [], []
    for joint, joint_angles in angles.items():
        joint_axes = _joint_axes(joint)
        if len(joint_angles) != len(joint_axes):
            raise SubjectError(f"joint {joint!r} takes {len(joint_axes)} angles, got {len(joint_angles)}")
        for axis, value in zip(joint_axes, joint_angles, strict=True):
            bones.append(joint)
            axes.append(axis)
            values.append(value)
    if not bones:
        return {}
    mats = _rodrigues(np.asarray(axes), np.deg2rad(np.asarray(values, dtype=np.float64)))
    out: dict[str, F64] = {}
    for bone, mat in zip(bones, mats, strict=True):
        out[bone] = mat @ out[bone] if bone in out else mat
    return out


# ------------------------------------------------------------------------------------------ curve helpers


def smoothstep(edge0: float, edge1: float, x: float) -> float:
    """0 below edge0, 1 above edge1, a C1 cubic between."""
    u = min(max((x - edge0) / (edge1 - edge0), 0.0), 1.0)
    return u * u * (3.0 - 2.0 * u)


def _hold(s: float, rise: float, fall: float, ramp: float) -> float:
    """Envelope: 0 at the ends, rising over ``ramp`` from ``rise``, falling to 0 over ``ramp`` until ``fall``."""
    return smoothstep(rise, rise + ramp, s) * (1.0 - smoothstep(fall - ramp, fall, s))


def _lift(phase_rad: float) -> float:
    """A squared half-sine: the swing of one step, 0 during the other half-cycle (C1)."""
    return max(0.0, float(np.sin(phase_rad))) ** 2


def _blend(a: JointAngles, b: JointAngles, w: float) -> JointAngles:
    """Joint angles ``a`` moved a fraction ``w`` toward ``b`` (joints missing from one count as 0)."""
    out: JointAngles = {}
    for joint in dict.fromkeys([*a, *b]):
        n = len(_joint_axes(joint))
        va = np.asarray(a.get(joint, (0.0,) * n))
        vb = np.asarray(b.get(joint, (0.0,) * n))
        out[joint] = tuple(float(v) for v in va + w * (vb - va))
    return out


def _add(a: JointAngles, b: JointAngles) -> JointAngles:
    """Joint angles ``b`` added on top of ``a``."""
    out = dict(a)
    for joint, extra in b.items():
        base = a.get(joint, (0.0,) * len(extra))
        out[joint] = tuple(x + y for x, y in zip(base, extra, strict=True))
    return out


def _both(left: JointAngles) -> JointAngles:
    """Left-side angles copied to the right side (mirror-symmetric pose)."""
    out = dict(left)
    for joint, value in left.items():
        if joint.endswith(".L"):
            out[joint[:-2] + ".R"] = value
    return out


def _right(left: JointAngles) -> JointAngles:
    """Angles written for the left side, applied to the right side instead."""
    return {j[:-2] + ".R": v for j, v in left.items()}


def _scaled(angles: JointAngles, w: float) -> JointAngles:
    """Joint angles times ``w``."""
    return {joint: tuple(w * a for a in value) for joint, value in angles.items()}


def _soft_min(x: float, limit: float, width: float) -> float:
    """``x`` below ``limit - width``, ``limit`` above ``limit + width``, a C1 quadratic between."""
    u = x - (limit - width)
    if u <= 0.0:
        return x
    return limit if u >= 2.0 * width else x - u * u / (4.0 * width)


#: Standing relaxed: arms down at the sides with elbows slightly bent and palms toward the thighs, feet
#: a little closer than anny's A-pose.
STANCE: JointAngles = _both(
    {
        "upperarm01.L": (0.0, 40.0, 0.0),
        "lowerarm01.L": (-28.0,),
        "lowerarm02.L": (40.0,),
        "upperleg01.L": (0.0, 3.0),
        "foot.L": (-3.0, 0.0),
    }
)

#: Upper-arm abduction of the stance (degrees from the A-pose): the arms hang straight down.
STANCE_ARM_ABDUCTION_DEG = STANCE["upperarm01.L"][1]

#: Added to every clip for subjects in a skirt: arms held a little out so the hands clear the cloth.
ARMS_OFF_SKIRT: JointAngles = _both({"upperarm01.L": (0.0, -16.0, 0.0)})


def stance_with_arms_at(abduction_deg: float) -> JointAngles:
    """The stance with both upper arms abducted ``abduction_deg`` from the A-pose (40: hanging straight down)."""
    extra = abduction_deg - STANCE_ARM_ABDUCTION_DEG
    return _add(STANCE, _both({"upperarm01.L": (0.0, extra, 0.0)}))


_ARM_RAISED_L: JointAngles = {
    "clavicle.L": (-20.0,),
    "shoulder01.L": (-20.0,),
    "upperarm01.L": (0.0, -70.0, -10.0),
    "lowerarm01.L": (-35.0,),
    "lowerarm02.L": (0.0,),
}
_WAVE_ARM_L: JointAngles = {
    "clavicle.L": (-8.0,),
    "upperarm01.L": (-80.0, -40.0, 0.0),
    "lowerarm01.L": (40.0,),
    "lowerarm02.L": (0.0,),
}
#: A half squat, knees apart, arms forward for balance. Deeper flexion folds anny's linear-blend-skinned
#: thighs into the belly and calves into thighs (self-intersection: at 60 degrees of hip and 95 of knee flexion
#: 2 to 3 % of the surface is buried in these folds, at 50 and 80 under 1 %; ``benchmarks/bench_buried.py``),
#: and leaves no room for a skirt in the crease.
_SQUAT: JointAngles = {
    **_both(
        {
            "upperleg01.L": (-50.0, -22.0),
            "lowerleg01.L": (80.0,),
            "foot.L": (22.0, -30.0),
            "upperarm01.L": (0.0, 40.0, -70.0),
            "lowerarm01.L": (-20.0,),
            "lowerarm02.L": (20.0,),
        }
    ),
    "spine05": (5.0, 0.0, 0.0),
    "spine03": (5.0, 0.0, 0.0),
    "neck01": (-8.0, 0.0, 0.0),
}

#: Hands on the hips, elbows out to the sides: the palms and fingers over the front of the iliac crest (for the
#: average body; :class:`Contact` moves them onto each body's own hips).
_HANDS_ON_HIPS_L: JointAngles = {
    "upperarm01.L": (23.0, 9.0, 40.0),
    "lowerarm01.L": (44.0,),
    "lowerarm02.L": (-20.0,),
    "wrist.L": (11.0,),
}
#: Arms held out to the sides, well clear of the body.
_ARMS_OUT_L: JointAngles = {
    "upperarm01.L": (0.0, -25.0, 0.0),
    "lowerarm01.L": (-20.0,),
    "lowerarm02.L": (20.0,),
}


def _stand(s: float) -> tuple[JointAngles, float]:
    tau = 2.0 * np.pi
    breath = float(np.sin(tau * 2.0 * s))  # 2 breaths per clip (4 s each at the default 8 s)
    sway = float(np.sin(tau * s))
    extra: JointAngles = {
        "root": (0.3 * float(np.sin(tau * 2.0 * s + 1.0)), 0.6 * sway, 0.0),
        "spine01": (-0.8 * breath, 0.0, 0.0),
        "head": (1.5 * float(np.sin(tau * 2.0 * s + 0.4)), 0.0, 5.0 * float(np.sin(tau * s + 0.5))),
        **_both({"clavicle.L": (-0.6 * (1.0 + breath),), "upperarm01.L": (0.0, 0.0, 1.0 * breath)}),
    }
    return _add(STANCE, extra), 0.0


def _turn_around(s: float) -> tuple[JointAngles, float]:
    tau = 2.0 * np.pi
    heading = tau * (s - float(np.sin(tau * s)) / tau)  # eased: still at the start and the end
    speed = 0.5 * (1.0 - float(np.cos(tau * s)))  # how fast it turns, 0..1
    steps = 4.0  # steps per leg over the turn
    legs: JointAngles = {}
    for side, offset in (("L", 0.0), ("R", np.pi)):
        lift = speed * _lift(tau * steps * s + offset)
        legs |= {
            f"upperleg01.{side}": (-14.0 * lift, 0.0),
            f"lowerleg01.{side}": (28.0 * lift,),
            f"foot.{side}": (0.0, -14.0 * lift),
        }
    pose, _ = _stand(s)
    return _add(pose, legs), heading


def _walk_in_place(s: float) -> tuple[JointAngles, float]:
    tau = 2.0 * np.pi
    phase = tau * 4.0 * s  # 4 gait cycles per clip
    extra: JointAngles = {"spine03": (0.0, 0.0, 3.0 * float(np.sin(phase)))}
    for side, offset, arm_sign in (("L", 0.0, 1.0), ("R", np.pi, -1.0)):
        lift = _lift(phase + offset)
        extra |= {
            f"upperleg01.{side}": (-35.0 * lift, 0.0),
            f"lowerleg01.{side}": (65.0 * lift,),
            f"foot.{side}": (0.0, -30.0 * lift),
            # Arms swing against the legs: the left arm goes back as the left knee comes up.
            f"upperarm01.{side}": (0.0, 0.0, 18.0 * arm_sign * float(np.sin(phase))),
            f"lowerarm01.{side}": (-8.0 * arm_sign * float(np.sin(phase)),),
        }
    return _add(STANCE, extra), 0.0


def _wave(s: float) -> tuple[JointAngles, float]:
    up = _hold(s, 0.0, 1.0, 0.2)
    waving = _hold(s, 0.15, 0.85, 0.15)
    raised = _blend(STANCE, {**STANCE, **_right(_WAVE_ARM_L)}, up)
    flick: JointAngles = {"lowerarm01.R": (25.0 * waving * float(np.sin(2.0 * np.pi * 6.0 * s)),)}
    head: JointAngles = {"head": (0.0, 0.0, -8.0 * up)}  # looks a little toward the waving hand
    return _add(_add(raised, flick), head), 0.0


def _arms_raised(s: float) -> tuple[JointAngles, float]:
    return _blend(STANCE, {**STANCE, **_both(_ARM_RAISED_L)}, _hold(s, 0.0, 1.0, 0.3)), 0.0


def _squat(s: float) -> tuple[JointAngles, float]:
    return _blend(STANCE, _SQUAT, _hold(s, 0.05, 0.95, 0.35)), 0.0


def _on_hips(s: float) -> float:
    """How far the hands are on the hips in ``hands_on_hips``: there from 0.25 to 0.45 of the clip."""
    return _hold(s, 0.05, 0.65, 0.2)


def _hands_on_hips(s: float) -> tuple[JointAngles, float]:
    pose = _blend(STANCE, {**STANCE, **_both(_HANDS_ON_HIPS_L)}, _on_hips(s))
    out = _hold(s, 0.7, 1.0, 0.14)  # then from the sides out and back
    return _blend(pose, {**STANCE, **_both(_ARMS_OUT_L)}, out), 0.0


def _a_pose(s: float) -> tuple[JointAngles, float]:
    return {}, 0.0


AngleCurve = Callable[[float], tuple[JointAngles, float]]  # phase in [0, 1] -> (joint angles, heading rad)


@dataclass(frozen=True, slots=True)
class Contact:
    """Where a clip means touch: at phase ``at`` the hands rest ``gap_mm`` off the trunk and hips.

    Where a body's hips are depends on its shape, so the pose is corrected per body: a fitted amount (see
    :class:`ClipFit`) times ``direction`` (joint angles per unit; more opens the gap), weighted over the clip by
    ``weight`` (1 while touching, 0 away from it).
    """

    at: float
    gap_mm: float
    direction: JointAngles
    weight: Callable[[float], float]


@dataclass(frozen=True, slots=True)
class ClipFit:
    """The corrections that fit clips to one body (found by ``rig.sim.selfcontact.fit_clip``).

    ``arm_abduction_max_deg``: the upper arms hang no lower than this abduction (degrees from the A-pose; the
    stance's 40 is straight down), approached smoothly over the last few degrees, so they stay clear of the
    trunk and thighs. ``contact_amount``: units of the clip's :attr:`Contact.direction` added while touching.
    """

    arm_abduction_max_deg: float = math.inf
    contact_amount: float = 0.0


#: Over how many degrees the arm limit of a :class:`ClipFit` is approached (C1).
_ARM_LIMIT_WIDTH_DEG = 6.0


@dataclass(frozen=True, slots=True)
class MotionClip:
    """A named motion: joint angles and a heading as smooth functions of the clip's phase."""

    name: str
    duration_s: float
    loop: bool
    description: str
    curve: AngleCurve
    contact: Contact | None = None

    def phase(self, t_s: float) -> float:
        """Where ``t_s`` falls in the clip, in [0, 1]: wrapped when looping, held at the ends otherwise."""
        s = t_s / self.duration_s
        return float(s - np.floor(s)) if self.loop else float(min(max(s, 0.0), 1.0))

    def angles_at(self, t_s: float) -> tuple[JointAngles, float]:
        return self.curve(self.phase(t_s))

    def fitted_angles_at(
        self, t_s: float, adjust: Mapping[str, tuple[float, ...]] | None = None, fit: ClipFit | None = None
    ) -> tuple[JointAngles, float]:
        """Joint angles and heading at ``t_s``, with ``adjust`` added and then fitted to a body by ``fit``."""
        angles, heading = self.angles_at(t_s)
        if adjust:
            angles = _add(angles, dict(adjust))
        if fit is None:
            return angles, heading
        if math.isfinite(fit.arm_abduction_max_deg):
            angles = dict(angles)
            for joint in ("upperarm01.L", "upperarm01.R"):
                if joint in angles:
                    twist, abduction, flexion = angles[joint]
                    lowest = _soft_min(abduction, fit.arm_abduction_max_deg, _ARM_LIMIT_WIDTH_DEG)
                    angles[joint] = (twist, lowest, flexion)
        if self.contact is not None and fit.contact_amount:
            weight = self.contact.weight(self.phase(t_s)) * fit.contact_amount
            angles = _add(angles, _scaled(self.contact.direction, weight))
        return angles, heading

    def pose_at(
        self, t_s: float, adjust: Mapping[str, tuple[float, ...]] | None = None, fit: ClipFit | None = None
    ) -> BodyPose:
        """The pose at ``t_s``; ``adjust`` adds joint angles on top (e.g. :data:`ARMS_OFF_SKIRT`), ``fit``
        fits the result to a body."""
        angles, heading = self.fitted_angles_at(t_s, adjust, fit)
        return BodyPose(joint_rotations(angles), heading_rad=heading)

    def with_timing(self, duration_s: float | None = None, loop: bool | None = None) -> MotionClip:
        """The same motion played over another duration or with other looping."""
        if duration_s is not None and duration_s <= 0:
            raise SubjectError(f"motion {self.name!r}: duration must be positive, got {duration_s} s")
        return dataclasses.replace(
            self,
            duration_s=self.duration_s if duration_s is None else float(duration_s),
            loop=self.loop if loop is None else loop,
        )


_CLIPS: dict[str, MotionClip] = {
    clip.name: clip
    for clip in (
        MotionClip(
            "stand", 8.0, True, "standing relaxed, breathing, with a slight sway and a glance around", _stand
        ),
        MotionClip("turn_around", 8.0, True, "turns a full circle on the spot in small steps", _turn_around),
        MotionClip(
            "walk_in_place",
            4.8,
            True,
            "marches on the spot, arms swinging (1.2 s gait cycle)",
            _walk_in_place,
        ),
        MotionClip("wave", 4.0, True, "raises the right hand, waves, and lowers it", _wave),
        MotionClip("squat", 4.0, True, "half squat: bends the knees, holds, and stands up", _squat),
        MotionClip(
            "arms_raised", 4.0, True, "raises both arms overhead, holds, and lowers them", _arms_raised
        ),
        MotionClip(
            "hands_on_hips",
            6.0,
            True,
            "puts the hands on the hips, holds, lowers the arms to the sides, then out and back (contact)",
            _hands_on_hips,
            Contact(
                at=0.35,
                gap_mm=3.0,
                direction=_both({"upperarm01.L": (0.0, -1.0, 0.0)}),  # raises the elbows: hands off the hips
                weight=_on_hips,
            ),
        ),
        MotionClip("a_pose", 1.0, True, "anny's reference A-pose, still", _a_pose),
    )
}


class UnknownMotionError(SubjectError):
    """A motion name that is not registered."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.valid = motion_names()
        super().__init__(f"unknown motion {name!r}: choose one of {', '.join(self.valid)}")


def motion_names() -> tuple[str, ...]:
    """The registered motion clips, by name."""
    return tuple(_CLIPS)


def get_motion(name: str, duration_s: float | None = None, loop: bool | None = None) -> MotionClip:
    """The motion clip called ``name``, optionally retimed; unknown names list the valid ones."""
    try:
        clip = _CLIPS[name]
    except KeyError as e:
        raise UnknownMotionError(name) from e
    return clip.with_timing(duration_s, loop)
