"""The calibration wizard's coverage model: which views to keep, what is still missing, and what to tell the operator.

The daemon offers every sync set's detections (``CoverageModel.offer``); a view is accepted when the board is
held still (its corners moved at most ``max_motion_px`` since the same camera's previous offer) and its pose is
new in some camera (other image cells, distance or tilt) or adds a camera pair link that is still needed.
``progress()`` gives per camera and per pair progress toward "enough" with ordered instructions, and
``observations()`` the accepted views for ``calibration.solve.solve``.

Board pose per observation comes from IPPE (``board_pose_candidates``) with the camera's intrinsics, or, before
any calibration, a rough pinhole (f = 0.9 x image width, principal point at the centre), enough for distances
and tilts. Tilt convention (camera frame: x right, y down, z forward; f = the board's face normal, pointing out
of the print toward the camera): ``tilt_h_deg = atan2(f_x, -f_z)`` is positive when the face turns toward the
image's right (its right edge farther away), ``tilt_v_deg = atan2(-f_y, -f_z)`` positive when it turns toward
the image's top (its top edge farther away).

``check_calibration`` (for ``rig calibrate check``) measures an existing calibration against views of a board.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import asdict, dataclass, field, replace
from typing import Literal

import numpy as np
import numpy.typing as npt

from calibration import wizard_text as text
from calibration.errors import CalibrationError
from calibration.graph import CoVisibility
from calibration.init import board_pose_candidates
from calibration.models import Intrinsics
from calibration.observations import Observation, ObservationSet
from calibration.targets import AprilGridTarget, CharucoTarget
from calibration.transforms import apply_T

log = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]
WizardMode = Literal["full", "intrinsics", "extrinsics"]
RejectReason = Literal["no_board", "too_few_corners", "settling", "moving", "not_new", "full"]
TargetT = AprilGridTarget | CharucoTarget
TILTS = ("left", "right", "up", "down")


@dataclass(frozen=True, slots=True)
class CoverageCriteria:
    """What "enough" means, and how views are selected. ``for_mode`` gives the defaults of each mode."""

    mode: WizardMode = "full"
    grid_cols: int = 8
    grid_rows: int = 6
    min_cell_fraction: float = 0.6  # of the grid's cells that must have seen corners
    min_views: int = 20  # accepted views per camera
    near_fill: float = 0.35  # some view's board must span this fraction of the image diagonal (0: none)
    min_distance_ratio: float = 1.5  # farthest / nearest accepted board distance (1: no spread needed)
    min_tilt_deg: float = 15.0  # a view tilted this much each way (left, right, up, down); 0: not needed
    min_pair_views: int = 8  # shared views for a pair to count as linked; the links must span every camera
    prefer_two_links: bool = True  # suggest a second link for cameras linked to one other only
    max_views: int = 300  # accepted views kept at most
    min_corners: int = 8  # fewer corners: the detection is ignored
    max_motion_px: float = 2.0  # median corner motion between a camera's offers above this: moving
    max_gap_s: float = 1.0  # offers further apart than this cannot show that the board is still
    similar_cells: float = 0.7  # Jaccard overlap of touched cells above which two views cover the same cells
    similar_distance: float = 0.12  # relative distance difference below which two views are alike
    similar_tilt_deg: float = 8.0  # tilt difference (each axis) below which two views are alike

    def __post_init__(self) -> None:
        if self.grid_cols < 3 or self.grid_rows < 3:
            raise CalibrationError(
                f"coverage grid must be at least 3x3, got {self.grid_cols}x{self.grid_rows}"
            )
        if not 0.0 < self.min_cell_fraction <= 1.0:
            raise CalibrationError(f"min_cell_fraction must be in (0, 1], got {self.min_cell_fraction}")
        if self.min_views < 1 or self.max_views < self.min_views:
            raise CalibrationError(
                f"need 1 <= min_views <= max_views, got {self.min_views}, {self.max_views}"
            )
        if self.min_distance_ratio < 1.0 or self.min_corners < 4 or self.max_motion_px <= 0:
            raise CalibrationError(
                "min_distance_ratio must be >= 1, min_corners >= 4 and max_motion_px > 0 "
                f"(got {self.min_distance_ratio}, {self.min_corners}, {self.max_motion_px})"
            )

    @classmethod
    def for_mode(cls, mode: WizardMode, **overrides: object) -> CoverageCriteria:
        """Defaults: full rig; one camera's intrinsics (stricter); extrinsics refresh (intrinsics kept)."""
        base = {
            "full": cls(mode="full"),
            "intrinsics": cls(mode="intrinsics", min_cell_fraction=0.7, min_views=20, near_fill=0.4,
                              min_distance_ratio=1.6, min_tilt_deg=20.0, min_pair_views=0, max_views=80),
            "extrinsics": cls(mode="extrinsics", min_cell_fraction=0.25, min_views=5, near_fill=0.0,
                              min_distance_ratio=1.0, min_tilt_deg=0.0, min_pair_views=5, max_views=120),
        }  # fmt: skip
        if mode not in base:
            raise CalibrationError(f"unknown wizard mode {mode!r}: use one of {', '.join(base)}")
        return replace(base[mode], **overrides)  # type: ignore[arg-type]


@dataclass(frozen=True, slots=True)
class BoardPose:
    """Where the board was for one camera: distance (m) to its centre, tilts (deg), size in the image."""

    distance_m: float
    tilt_h_deg: float  # + : face turned toward the image's right (right edge farther)
    tilt_v_deg: float  # + : face turned toward the image's top (top edge farther)
    fill: float  # board diagonal / image diagonal, as projected
    ambiguous: bool  # IPPE's two poses fit alike: the tilt's sign is unreliable


def rough_intrinsics(width: int, height: int) -> Intrinsics:
    """A pinhole guess for an uncalibrated camera: f = 0.9 x width, principal point at the centre."""
    f = 0.9 * width
    return Intrinsics("pinhole-radtan", width, height, f, f, (width - 1) / 2, (height - 1) / 2, (0.0,) * 5)


def board_pose(intr: Intrinsics, obs: Observation, target: TargetT) -> BoardPose | None:
    """The board's distance and tilt in one observation; None when no pose fits."""
    cands = board_pose_candidates(intr, obs, target)
    if not cands.T_cam_board:
        return None
    T = cands.T_cam_board[0]
    centre = apply_T(T, target.centre_m[None])[0]
    face = T[:3, :3] @ target.R_board_face[:, 2]  # out of the print
    if face[2] > 0:  # seen from behind (cannot be detected): report the face that is seen
        face = -face
    d = float(np.linalg.norm(centre))
    diag = float(np.hypot(*target.size_m))
    fill = intr.fx * diag / max(d, 1e-6) / float(np.hypot(intr.width, intr.height))
    return BoardPose(
        d,
        float(np.degrees(np.arctan2(face[0], -face[2]))),
        float(np.degrees(np.arctan2(-face[1], -face[2]))),
        fill,
        cands.ambiguous,
    )


@dataclass(frozen=True, slots=True)
class ViewDecision:
    view: int
    accepted: bool
    reason: RejectReason | None  # None when accepted
    detail: str  # why, in words (also for accepted views: what was new)
    cameras: tuple[str, ...]  # cameras whose detections were used


@dataclass(frozen=True, slots=True)
class CameraCoverage:
    """One camera's coverage: cells hit, accepted views' distances and tilts, progress and what is missing."""

    camera_id: str
    cell_views: npt.NDArray[np.int64]  # (rows, cols) accepted views whose corners touched each cell
    distances_m: tuple[float, ...]
    tilts_deg: tuple[tuple[float, float], ...]  # (tilt_h, tilt_v) per accepted view
    fills: tuple[float, ...]
    fraction: float  # 0..1 toward enough
    components: dict[str, float]  # per criterion, 0..1
    reasons: tuple[str, ...]
    phrases: tuple[str, ...]  # instruction phrases, most important first
    times_seen: int  # offers in which it detected the board (any number of corners)

    @property
    def n_views(self) -> int:
        return len(self.distances_m)

    @property
    def enough(self) -> bool:
        return all(v >= 1.0 for v in self.components.values())

    def missing(self) -> list[str]:
        return list(self.reasons)


@dataclass(frozen=True, slots=True)
class PairCoverage:
    a: str
    b: str
    shared_views: int
    required: int

    @property
    def linked(self) -> bool:
        return self.shared_views >= self.required


@dataclass(frozen=True, slots=True)
class WizardProgress:
    cameras: dict[str, CameraCoverage]
    pairs: list[PairCoverage]  # every pair of cameras
    groups: list[list[str]]  # cameras connected by linked pairs
    pairs_fraction: float  # 0..1: how far the linked pairs are from spanning every camera
    fraction: float
    enough: bool
    instructions: list[str]


@dataclass
class _CamViews:
    views: list[int] = field(default_factory=list)
    cells: list[npt.NDArray[np.bool_]] = field(default_factory=list)  # (rows * cols,) per view
    poses: list[BoardPose | None] = field(default_factory=list)


class CoverageModel:
    """Coverage of one wizard session; offer it every sync set's detections, read ``progress()``."""

    def __init__(
        self,
        camera_ids: list[str],
        image_sizes: dict[str, tuple[int, int]],
        target: TargetT,
        criteria: CoverageCriteria | None = None,
        intrinsics: dict[str, Intrinsics] | None = None,
    ) -> None:
        if not camera_ids:
            raise CalibrationError("a wizard session needs at least one camera")
        missing = [c for c in camera_ids if c not in image_sizes]
        if missing:
            raise CalibrationError(
                f"no image size for {', '.join(missing)}: pass (width, height) for each camera"
            )
        self.criteria = criteria or CoverageCriteria()
        intrinsics = dict(intrinsics or {})
        if self.criteria.mode == "extrinsics" and any(c not in intrinsics for c in camera_ids):
            lack = ", ".join(c for c in camera_ids if c not in intrinsics)
            raise CalibrationError(
                f"an extrinsics refresh keeps the current intrinsics, but there are none for {lack}: "
                "run a full calibration (mode 'full') first"
            )
        self.camera_ids = list(camera_ids)
        self.image_sizes = {c: (int(image_sizes[c][0]), int(image_sizes[c][1])) for c in camera_ids}
        self.target = target
        self._intr = {c: rough_intrinsics(*self.image_sizes[c]) for c in camera_ids}
        for c in camera_ids:
            if c in intrinsics:  # the detection images may be at another resolution than the calibration
                self._intr[c] = intrinsics[c].scaled(*self.image_sizes[c])
        self._index = {c: i for i, c in enumerate(camera_ids)}
        self._accepted: dict[int, dict[str, Observation]] = {}
        self._cams: dict[str, _CamViews] = {c: _CamViews() for c in camera_ids}
        self._last: dict[str, tuple[float, Observation]] = {}
        self._seen: Counter[str] = Counter()
        self._together: Counter[tuple[str, str]] = Counter()
        self._offered = 0
        self._rejected: Counter[str] = Counter()

    # -- selection -------------------------------------------------------------------------------------------
    def offer(self, view: int, detections: dict[str, Observation], *, t_s: float) -> ViewDecision:
        """Accepts or rejects one sync set's detections (cameras that saw the board) taken at ``t_s``."""
        c = self.criteria
        unknown = [k for k in detections if k not in self._index]
        if unknown:
            raise CalibrationError(
                f"detections from camera(s) {', '.join(unknown)} not in this session "
                f"({', '.join(self.camera_ids)}): start the session with every camera"
            )
        if view in self._accepted:
            raise CalibrationError(f"view {view} was offered twice: give each sync set its own view number")
        self._offered += 1
        for k, o in detections.items():
            if len(o):
                self._seen[k] += 1
        usable = {
            k: o if (o.camera_id, o.view) == (k, view) else Observation(k, view, o.corner_ids, o.pixels)
            for k, o in detections.items()
            if len(o) >= c.min_corners
        }
        cams = tuple(k for k in self.camera_ids if k in usable)
        for a in cams:
            for b in cams:
                if self._index[a] < self._index[b]:
                    self._together[(a, b)] += 1
        motion: dict[str, float] = {}
        for k, o in usable.items():
            prev = self._last.get(k)
            if prev is not None and 0.0 < t_s - prev[0] <= c.max_gap_s:
                m = _median_motion(prev[1], o)
                if m is not None:
                    motion[k] = m
            self._last[k] = (t_s, o)
        if not any(len(o) for o in detections.values()):
            return self._reject(view, "no_board", "no camera saw the board", ())
        if not usable:
            return self._reject(view, "too_few_corners", f"every detection has < {c.min_corners} corners", ())
        moving = {k: m for k, m in motion.items() if m > c.max_motion_px}
        if moving:
            k, m = max(moving.items(), key=lambda kv: kv[1])
            return self._reject(view, "moving", f"board moving: {m:.1f} px in {k} since its last frame", cams)
        if not motion:
            return self._reject(view, "settling", "first frame of this pose: waiting for a second one", cams)
        if len(self._accepted) >= c.max_views:
            return self._reject(view, "full", f"{c.max_views} views kept already", cams)
        cells = {k: self._cells(k, usable[k]) for k in cams}
        poses = {k: board_pose(self._intr[k], usable[k], self.target) for k in cams}
        similar = {k: self._similar_views(k, cells[k], poses[k]) for k in cams}
        new_in = [k for k in cams if not similar[k]]
        new_pairs = [
            (a, b)
            for i, a in enumerate(cams)
            for b in cams[i + 1 :]
            if self._shared(a, b) < c.min_pair_views and not (similar[a] & similar[b])
        ]
        if not new_in and not new_pairs:
            return self._reject(view, "not_new", "pose too similar to accepted views in every camera", cams)
        self._accepted[view] = {k: usable[k] for k in cams}
        for k in cams:
            cv = self._cams[k]
            cv.views.append(view)
            cv.cells.append(cells[k])
            cv.poses.append(poses[k])
        what = [f"new pose for {', '.join(new_in)}"] if new_in else []
        what += [f"links {a}-{b}" for a, b in new_pairs]
        log.debug("view %d accepted: %s", view, "; ".join(what))
        return ViewDecision(view, True, None, "; ".join(what), cams)

    def _reject(self, view: int, reason: RejectReason, detail: str, cams: tuple[str, ...]) -> ViewDecision:
        self._rejected[reason] += 1
        log.debug("view %d rejected (%s): %s", view, reason, detail)
        return ViewDecision(view, False, reason, detail, cams)

    def _cells(self, cid: str, obs: Observation) -> npt.NDArray[np.bool_]:
        w, h = self.image_sizes[cid]
        cols, rows = self.criteria.grid_cols, self.criteria.grid_rows
        ci = np.clip((obs.pixels[:, 0] / w * cols).astype(np.int64), 0, cols - 1)
        ri = np.clip((obs.pixels[:, 1] / h * rows).astype(np.int64), 0, rows - 1)
        out = np.zeros(rows * cols, dtype=bool)
        out[ri * cols + ci] = True
        return out

    def _similar_views(self, cid: str, cells: npt.NDArray[np.bool_], pose: BoardPose | None) -> set[int]:
        """Accepted views of ``cid`` that cover the same cells at about the same distance and tilt."""
        cv = self._cams[cid]
        if not cv.views:
            return set()
        c = self.criteria
        stack = np.stack(cv.cells)
        inter = (stack & cells).sum(axis=1)
        union = np.maximum((stack | cells).sum(axis=1), 1)
        out = set()
        for i in np.flatnonzero(inter / union >= c.similar_cells):
            other = cv.poses[int(i)]
            if pose is None or other is None:
                out.add(cv.views[int(i)])
                continue
            near = abs(pose.distance_m - other.distance_m) <= c.similar_distance * other.distance_m
            tilt = max(abs(pose.tilt_h_deg - other.tilt_h_deg), abs(pose.tilt_v_deg - other.tilt_v_deg))
            if near and tilt <= c.similar_tilt_deg:
                out.add(cv.views[int(i)])
        return out

    def _shared(self, a: str, b: str) -> int:
        return len(set(self._cams[a].views) & set(self._cams[b].views))

    # -- progress --------------------------------------------------------------------------------------------
    def covisibility(self) -> dict[tuple[str, str], int]:
        """Shared accepted views of every pair of cameras (a before b in ``camera_ids``)."""
        cams = self.camera_ids
        return {(a, b): self._shared(a, b) for i, a in enumerate(cams) for b in cams[i + 1 :]}

    def coverage_grid(self, camera_id: str) -> F64:
        """(rows, cols) in [0, 1] for a heat map: 1 where three or more accepted views put corners."""
        return np.minimum(self._cell_views(camera_id) / 3.0, 1.0)

    def _cell_views(self, cid: str) -> npt.NDArray[np.int64]:
        if cid not in self._cams:
            raise CalibrationError(f"unknown camera {cid!r}: cameras are {', '.join(self.camera_ids)}")
        c = self.criteria
        cv = self._cams[cid]
        if not cv.cells:
            return np.zeros((c.grid_rows, c.grid_cols), dtype=np.int64)
        counts: npt.NDArray[np.int64] = np.stack(cv.cells).sum(axis=0, dtype=np.int64)
        return counts.reshape(c.grid_rows, c.grid_cols)

    def camera_coverage(self, cid: str) -> CameraCoverage:
        c = self.criteria
        counts = self._cell_views(cid)
        poses = [p for p in self._cams[cid].poses if p is not None]
        dists = [p.distance_m for p in poses]
        fills = [p.fill for p in poses]
        n = len(self._cams[cid].views)
        comp: dict[str, float] = {"views": min(1.0, n / c.min_views)}
        reasons: list[str] = []
        phrases: list[str] = []
        covered = counts > 0
        frac = float(covered.mean())
        comp["cells"] = min(1.0, frac / c.min_cell_fraction)
        if comp["cells"] < 1.0:
            region = text.uncovered_region(covered)
            reasons.append(
                f"image cells covered {100 * frac:.0f} % of {100 * c.min_cell_fraction:.0f} % needed"
            )
            if region is not None:
                phrases.append(text.region_phrase(region))
        dist_parts: list[float] = []
        if c.near_fill > 0:
            best = max(fills, default=0.0)
            dist_parts.append(min(1.0, best / c.near_fill))
            if best < c.near_fill:
                reasons.append(f"no near view (largest board {100 * best:.0f} % of the image diagonal)")
                phrases.append(text.distance_phrase(closer=True))
        if c.min_distance_ratio > 1.0:
            ratio = max(dists) / min(dists) if dists else 1.0
            dist_parts.append(min(1.0, (ratio - 1.0) / (c.min_distance_ratio - 1.0)))
            if ratio < c.min_distance_ratio and (c.near_fill <= 0 or max(fills, default=0) >= c.near_fill):
                reasons.append(f"distances span {ratio:.2f}x of {c.min_distance_ratio:.2f}x needed")
                phrases.append(text.distance_phrase(closer=False))
        if dist_parts:
            comp["distance"] = float(np.mean(dist_parts))
        if c.min_tilt_deg > 0:
            tilts = np.array([(p.tilt_h_deg, p.tilt_v_deg) for p in poses if not p.ambiguous]).reshape(-1, 2)
            reached = {
                "right": bool((tilts[:, 0] >= c.min_tilt_deg).any()),
                "left": bool((tilts[:, 0] <= -c.min_tilt_deg).any()),
                "up": bool((tilts[:, 1] >= c.min_tilt_deg).any()),
                "down": bool((tilts[:, 1] <= -c.min_tilt_deg).any()),
            }
            comp["tilt"] = sum(reached.values()) / 4.0
            lacking = [d for d in TILTS if not reached[d]]
            if lacking:
                reasons.append(f"no view tilted {'/'.join(lacking)} by {c.min_tilt_deg:.0f} deg or more")
                phrases.append(text.tilt_phrase(lacking[0]))
        if n < c.min_views:
            reasons.insert(0, f"{n} of {c.min_views} views")
            phrases.append(text.views_phrase(c.min_views - n))
        return CameraCoverage(
            cid, counts, tuple(dists), tuple((p.tilt_h_deg, p.tilt_v_deg) for p in poses), tuple(fills),
            float(np.mean(list(comp.values()))), comp, tuple(reasons), tuple(phrases), self._seen[cid],
        )  # fmt: skip

    def progress(self) -> WizardProgress:
        c = self.criteria
        cams = {k: self.camera_coverage(k) for k in self.camera_ids}
        shared = self.covisibility()
        need = c.min_pair_views if len(self.camera_ids) > 1 else 0
        pairs = [PairCoverage(a, b, s, need) for (a, b), s in shared.items()]
        groups, pairs_frac = self._groups(shared, need)
        cam_frac = float(np.mean([cc.fraction for cc in cams.values()]))
        enough = all(cc.enough for cc in cams.values()) and len(groups) == 1
        fraction = 0.75 * cam_frac + 0.25 * pairs_frac if need else cam_frac
        instr = text.instructions(
            cams, groups, shared, self._together, self.camera_ids,
            need=need, min_corners=c.min_corners, with_corners=set(self._last), enough=enough,
            prefer_two_links=c.prefer_two_links,
        )  # fmt: skip
        return WizardProgress(
            cams, pairs, groups, pairs_frac, 1.0 if enough else min(fraction, 0.99), enough, instr
        )

    def _groups(self, shared: dict[tuple[str, str], int], need: int) -> tuple[list[list[str]], float]:
        n = len(self.camera_ids)
        if n == 1 or need == 0:
            return [list(self.camera_ids)], 1.0
        m = np.zeros((n, n), dtype=np.int64)
        for (a, b), s in shared.items():
            m[self._index[a], self._index[b]] = m[self._index[b], self._index[a]] = s
        linked = CoVisibility(self.camera_ids, np.where(m >= need, m, 0))
        capped = CoVisibility(self.camera_ids, np.minimum(m, need))
        tree = capped.spanning_tree()
        frac = float(sum(min(m[i, j], need) for i, j in tree)) / (need * (n - 1))
        return linked.components(), frac

    # -- outputs ---------------------------------------------------------------------------------------------
    def observations(self) -> ObservationSet:
        """The accepted views, for ``calibration.solve.solve``."""
        obs = [o for v in sorted(self._accepted) for o in self._accepted[v].values()]
        return ObservationSet(list(self.camera_ids), dict(self.image_sizes), obs)

    @property
    def accepted_views(self) -> list[int]:
        return sorted(self._accepted)

    def to_json(self) -> dict[str, object]:
        """A JSON-serialisable snapshot for the web page and the CLI (no NaN, plain lists)."""
        p = self.progress()
        cams: dict[str, object] = {}
        for k, cc in p.cameras.items():
            cams[k] = {
                "fraction": round(cc.fraction, 4),
                "enough": cc.enough,
                "n_views": cc.n_views,
                "times_seen": cc.times_seen,
                "components": {n: round(v, 4) for n, v in cc.components.items()},
                "missing": cc.missing(),
                "grid": np.round(self.coverage_grid(k), 3).tolist(),
                "cell_views": cc.cell_views.tolist(),
                "distances_m": [round(d, 4) for d in cc.distances_m],
                "tilts_deg": [[round(h, 2), round(v, 2)] for h, v in cc.tilts_deg],
            }
        return {
            "mode": self.criteria.mode,
            "criteria": asdict(self.criteria),
            "enough": p.enough,
            "fraction": round(p.fraction, 4),
            "instructions": p.instructions,
            "cameras": cams,
            "pairs": [
                {
                    "a": q.a,
                    "b": q.b,
                    "shared_views": q.shared_views,
                    "required": q.required,
                    "linked": q.linked,
                }
                for q in p.pairs
            ],
            "groups": p.groups,
            "pairs_fraction": round(p.pairs_fraction, 4),
            "counts": {
                "offered": self._offered,
                "accepted": len(self._accepted),
                "rejected": dict(self._rejected),
            },
        }


def _median_motion(prev: Observation, cur: Observation) -> float | None:
    """Median pixel motion of the corners both observations share; None when they share fewer than 4."""
    common, ia, ib = np.intersect1d(prev.corner_ids, cur.corner_ids, assume_unique=True, return_indices=True)
    if common.size < 4:
        return None
    return float(np.median(np.linalg.norm(cur.pixels[ib] - prev.pixels[ia], axis=1)))
