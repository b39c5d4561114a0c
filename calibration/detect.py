"""Finding a calibration target's corners in an image, with OpenCV 5's aruco module.

``detect_target(target, image)`` returns a ``TargetDetection``: corner ids, their sub-pixel image positions and
the matching board-frame points, ready for ``cv2.calibrateCamera`` / ``solvePnP``. The board traps are handled
here, from the target definition: Kalibr's 2-bit tag border (``markerBorderBits = 2``), inverted ChArUco prints
(the image is inverted before detection) and OpenCV's pre-4.6 ChArUco layout (``setLegacyPattern``).

A frame in which the board is not seen gives an empty detection, not an error: that is normal while a board is
carried around a rig. Errors are for images that cannot be searched at all.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt
from scipy import ndimage

from calibration.errors import CalibrationError
from calibration.targets import AprilGridTarget, CharucoTarget, aruco_dictionary

log = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]
I32 = npt.NDArray[np.int32]

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 1e-3)


class DetectionError(CalibrationError):
    """An image cannot be searched for a target (wrong type, shape or depth)."""


@dataclass(frozen=True, slots=True)
class TargetDetection:
    """The corners of one target found in one image, sorted by id."""

    corner_ids: I32  # (N,) int32, ids as in the target's ``corner_ids``
    image_points_px: F64  # (N, 2) float64, distorted pixel coordinates (OpenCV: pixel centres at integers)
    board_points_m: F64  # (N, 3) float64, board frame, z = 0
    marker_ids: I32  # (M,) int32, the tags / aruco markers decoded (diagnostics: markers but no corners)

    def __len__(self) -> int:
        return int(self.corner_ids.shape[0])

    @property
    def empty(self) -> bool:
        return len(self) == 0

    @classmethod
    def none(cls, marker_ids: npt.ArrayLike = ()) -> TargetDetection:
        return cls(
            np.zeros(0, np.int32),
            np.zeros((0, 2)),
            np.zeros((0, 3)),
            np.asarray(marker_ids, dtype=np.int32).ravel(),
        )


def to_grey_u8(image: npt.ArrayLike) -> npt.NDArray[np.uint8]:
    """An 8-bit grey image (H, W) from grey, BGR or BGRA uint8; DetectionError for anything else."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise DetectionError(
            f"target detection needs an 8-bit image, got dtype {img.dtype}: "
            "convert first (e.g. np.clip(img * 255, 0, 255).astype(np.uint8) for linear float images)"
        )
    if img.ndim == 2:
        grey = img
    elif img.ndim == 3 and img.shape[2] == 3:
        grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    elif img.ndim == 3 and img.shape[2] == 4:
        grey = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)
    elif img.ndim == 3 and img.shape[2] == 1:
        grey = img[:, :, 0]
    else:
        raise DetectionError(f"target detection needs an (H, W) or (H, W, 3) image, got shape {img.shape}")
    if min(grey.shape) < 16:
        raise DetectionError(f"image of {grey.shape[1]}x{grey.shape[0]} pixels is too small to hold a target")
    return np.ascontiguousarray(grey)


def _edge_line_corners(
    grey: npt.NDArray[np.uint8] | npt.NDArray[np.float32],
    quads: F64,
    depth_fraction: float,
    samples: int = 16,
) -> F64:
    """Tag corners (T, 4, 2) as intersections of lines fitted to each tag's four outer edges.

    On a Kalibr grid each tag corner touches a corner square, so the thresholded tag merges with its corner
    squares and aruco's corners land 1-3 px off. The middle half of every edge is clean (black border inside,
    white gap outside): the edge is located there on profiles across it (the first falling step, moving
    inwards) and a line is fitted robustly.
    ``depth_fraction`` of the shortest tag edge bounds the profiles, to stay within the border and the gap.
    """
    n_tags = quads.shape[0]
    p0, p1 = quads, np.roll(quads, -1, axis=1)  # edge k runs from corner k to corner k + 1
    length = np.linalg.norm(p1 - p0, axis=2)  # (T, 4)
    tangent = (p1 - p0) / np.maximum(length, 1e-9)[..., None]
    normal = np.stack([-tangent[..., 1], tangent[..., 0]], axis=-1)
    reach = np.clip(depth_fraction * length.min(axis=1), 2.0, 30.0)  # (T,) half-length of a profile, px
    k = 33
    s = np.linspace(-1.0, 1.0, k)[None, None, None, :] * reach[:, None, None, None]  # (T, 1, 1, K)
    f = np.linspace(0.25, 0.75, samples)
    base = p0[:, :, None, :] + f[None, None, :, None] * (p1 - p0)[:, :, None, :]  # (T, 4, M, 2)
    pts = base[..., None, :] + s[..., None] * normal[:, :, None, None, :]  # (T, 4, M, K, 2)
    flat = pts.reshape(-1, 2)
    profile = ndimage.map_coordinates(  # a float32 image is used as it is (no copy)
        grey.astype(np.float32, copy=False), [flat[:, 1], flat[:, 0]], order=1, mode="nearest"
    )
    # Moving inwards (the normal points into the tag), the paper-to-ink step is the first strong falling edge:
    # the neighbour tag across the gap rises, and the tag's own data bits only fall deeper inside.
    fall = np.maximum(-np.diff(profile.reshape(n_tags, 4, samples, k), axis=-1), 0.0)  # (T, 4, M, K - 1)
    mid = np.broadcast_to(0.5 * (s[..., 1:] + s[..., :-1]), fall.shape)
    strong = fall >= 0.5 * fall.max(axis=-1, keepdims=True)
    first = np.take_along_axis(mid, strong.argmax(axis=-1)[..., None], axis=-1)
    rising_side = (mid >= first - 0.01) & (mid <= first + 1.5)
    peak = np.take_along_axis(mid, np.where(rising_side, fall, -1.0).argmax(axis=-1)[..., None], axis=-1)
    weight = np.where(np.abs(mid - peak) <= 1.5, fall, 0.0) ** 2
    offset = (weight * mid).sum(axis=-1) / np.maximum(weight.sum(axis=-1), 1e-9)  # (T, 4, M)
    edge_pts = base + offset[..., None] * normal[:, :, None, :]  # (T, 4, M, 2)
    # robust line fit: fit, drop points off the line (a stray bit, a glint), fit again
    inlier = np.ones(edge_pts.shape[:3], dtype=bool)
    for _ in range(2):
        w = inlier[..., None].astype(np.float64)
        centre = (edge_pts * w).sum(axis=2) / np.maximum(w.sum(axis=2), 1.0)  # (T, 4, 2)
        spread = (edge_pts - centre[:, :, None, :]) * w
        _ev, v = np.linalg.eigh(np.einsum("temi,temj->teij", spread, spread))
        direction = v[..., :, 1]  # principal direction of each edge
        perp = np.stack([-direction[..., 1], direction[..., 0]], axis=-1)
        resid = np.abs(np.einsum("temi,tei->tem", edge_pts - centre[:, :, None, :], perp))
        scale = np.nanmedian(np.where(inlier, resid, np.nan), axis=2, keepdims=True)  # >= half are inliers
        inlier = resid <= np.maximum(0.3, 3.0 * scale)
    # corner k is where edge k - 1 meets edge k
    c1, d1 = np.roll(centre, 1, axis=1), np.roll(direction, 1, axis=1)
    cross_d = d1[..., 0] * direction[..., 1] - d1[..., 1] * direction[..., 0]
    diff = centre - c1
    a = (diff[..., 0] * direction[..., 1] - diff[..., 1] * direction[..., 0]) / np.where(
        np.abs(cross_d) > 1e-6, cross_d, np.nan
    )
    out = c1 + a[..., None] * d1
    bad = ~np.isfinite(out).all(axis=-1) | (
        np.linalg.norm(out - quads, axis=-1) > 0.25 * length.min(axis=1)[:, None]
    )
    out[bad] = quads[bad]
    return np.asarray(out, dtype=np.float64)


class AprilGridDetector:
    """Detects a Kalibr AprilGrid: aruco tag36h11 with the grid's border bits, then corner refinement.

    Refinement: edge lines fitted to every tag (see ``_edge_line_corners``) give corners to a few tenths of a
    pixel; each is then an X junction with one of Kalibr's corner squares, which ``cornerSubPix`` polishes in
    a window sized per tag to stay inside the tag's black border and the white gap.
    """

    def __init__(self, target: AprilGridTarget) -> None:
        self.target = target
        params = cv2.aruco.DetectorParameters()
        params.markerBorderBits = target.border_bits
        # 8 samples per bit (default 4) decodes small, blurred tags more reliably (EuRoC: 36/36 instead of 35).
        params.perspectiveRemovePixelPerCell = 8
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
        self._detector = cv2.aruco.ArucoDetector(aruco_dictionary(target.dictionary), params)
        n_bits = int(aruco_dictionary(target.dictionary).markerSize) + 2 * target.border_bits
        # 60 % of the border depth or of the gap, as a fraction of the tag edge
        self._clear_fraction = 0.6 * min(target.border_bits / n_bits, target.tag_spacing)
        # edge profiles reach as deep as the border and as far as the gap: aruco's corners can be that far off
        self._reach_fraction = min(target.border_bits / n_bits, target.tag_spacing)

    def detect(self, image: npt.ArrayLike, *, refine: bool = True) -> TargetDetection:
        grey = to_grey_u8(image)
        corners, ids, _rejected = self._detector.detectMarkers(grey)
        if ids is None or len(ids) == 0:
            return TargetDetection.none()
        tag_ids = ids.ravel().astype(np.int64)
        quads = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
        first, n = self.target.code_offset, self.target.n_tags
        on_board = (tag_ids >= first) & (tag_ids < first + n)
        unique, counts = np.unique(tag_ids, return_counts=True)
        duplicated = np.isin(tag_ids, unique[counts > 1])
        if duplicated.any():
            log.debug("dropping tags seen twice in one image: %s", sorted(set(tag_ids[duplicated].tolist())))
        keep = on_board & ~duplicated
        tag_ids, quads = tag_ids[keep], quads[keep]
        if tag_ids.size == 0:
            return TargetDetection.none(ids.ravel())
        if refine and 2 <= tag_ids.size < n:
            tag_ids, quads = self._complete_grid(grey, tag_ids, quads)
        inside = np.ones(quads.shape[:2], dtype=bool)
        if refine:
            quads, inside = self._refine(grey, quads)
        corner_ids = (tag_ids[:, None] * 4 + np.arange(4)[None, :])[inside]
        pts = quads[inside]
        order = np.argsort(corner_ids, kind="stable")
        corner_ids = corner_ids[order].astype(np.int32)
        return TargetDetection(
            corner_ids, pts[order], self.target.board_points(corner_ids), tag_ids.astype(np.int32)
        )

    def _complete_grid(
        self, grey: npt.NDArray[np.uint8], tag_ids: npt.NDArray[np.int64], quads: F64
    ) -> tuple[npt.NDArray[np.int64], F64]:
        """Adds the tags aruco missed, looked for where the found ones say they are.

        aruco finds a tag from its thresholded outline; on a fisheye's bent edges, or where blur merges a small
        tag with its corner squares, the outline is lost although the tag is legible. A missing tag next to
        found ones gets its corners from a homography of its neighbours' (edge-line refined) corners (board ->
        image: local enough for a fisheye), then its own edge lines, and is kept only if its bits then read as
        exactly that tag, upright. Rounds repeat while tags are added (each round's tags are the next one's
        neighbours).
        """
        t = self.target
        first, cols = t.code_offset, t.tag_cols
        grey_f = grey.astype(np.float32)  # once: every candidate samples it
        refined = _edge_line_corners(grey_f, quads, self._reach_fraction)
        found = {int(i): q for i, q in zip(tag_ids.tolist(), refined, strict=True)}
        h, w = grey.shape
        for _round in range(8):
            added = 0
            for m in range(first, first + t.n_tags):
                if m in found:
                    continue
                r, c = divmod(m - first, cols)
                near = sorted(
                    (max(abs((j - first) // cols - r), abs((j - first) % cols - c)), j) for j in found
                )
                nbrs = [j for d, j in near if d <= 1] or [j for d, j in near if d <= 2]
                if len(nbrs) < 2:
                    continue
                src = t.board_points(np.array([j * 4 + k for j in nbrs for k in range(4)]))[:, :2]
                H, _ = cv2.findHomography(src, np.concatenate([found[j] for j in nbrs]), 0)
                if H is None:
                    continue
                board = t.board_points(m * 4 + np.arange(4))[:, :2]
                guess = np.asarray(
                    cv2.perspectiveTransform(board[None].astype(np.float64), H), dtype=np.float64
                )
                edge = float(np.linalg.norm(guess[0] - np.roll(guess[0], -1, axis=0), axis=1).min())
                x, y = guess[0, :, 0], guess[0, :, 1]
                if edge < 8 or min(x.min(), y.min()) < 1.0 or x.max() > w - 2 or y.max() > h - 2:
                    continue  # too small to read, or (partly) outside the image
                quad = _edge_line_corners(grey_f, guess, self._reach_fraction)[0]
                if self._decodes_as(grey_f, quad, m):
                    found[m] = quad
                    added += 1
            if added == 0:
                break
        ids = np.array(sorted(found), dtype=np.int64)
        return ids, np.stack([found[int(i)] for i in ids])

    def _decodes_as(self, grey_f: npt.NDArray[np.float32], quad: F64, tag_id: int) -> bool:
        """Whether the tag whose corners (aruco's order) are ``quad`` reads as ``tag_id``, upright."""
        d = aruco_dictionary(self.target.dictionary)
        b = self.target.border_bits
        n = int(d.markerSize) + 2 * b
        canon = np.array([[0, 0], [n, 0], [n, n], [0, n]], dtype=np.float32)
        H = cv2.getPerspectiveTransform(canon, quad.astype(np.float32))
        sub = (np.arange(3) + 1.0) / 4.0  # 3 x 3 samples in the middle of each cell
        g = (np.arange(n)[:, None] + sub[None, :]).ravel()
        xx, yy = np.meshgrid(g, g)
        at = cv2.perspectiveTransform(np.stack([xx, yy], axis=-1).reshape(1, -1, 2).astype(np.float64), H)[0]
        vals = ndimage.map_coordinates(grey_f, [at[:, 1], at[:, 0]], order=1, mode="nearest")
        cells = vals.reshape(n, 3, n, 3).mean(axis=(1, 3))
        lo, hi = np.percentile(cells, [5, 95])
        if hi - lo < 20:  # no contrast: no tag
            return False
        bits = cells > 0.5 * (lo + hi)
        ring = np.ones((n, n), dtype=bool)
        ring[b:-b, b:-b] = False
        if bits[ring].mean() > 0.05:  # the black border must be there
            return False
        ok, idx, rotation = d.identify(bits[b:-b, b:-b].astype(np.uint8), 0.6)
        return bool(ok) and int(idx) == tag_id and int(rotation) == 0

    def _refine(self, grey: npt.NDArray[np.uint8], quads: F64) -> tuple[F64, npt.NDArray[np.bool_]]:
        """Refined corners (T, 4, 2) and which of them lie inside the image (T, 4) (the others are dropped)."""
        start = _edge_line_corners(grey, quads, self._reach_fraction)
        h, w_img = grey.shape
        edges = np.linalg.norm(quads - np.roll(quads, -1, axis=1), axis=2)  # (T, 4)
        half = np.clip(np.round(self._clear_fraction * edges.min(axis=1)), 2, 25).astype(np.int64)
        half_c = np.broadcast_to(half[:, None], start.shape[:2])
        x, y = start[..., 0], start[..., 1]
        inside = (x >= 0) & (y >= 0) & (x <= w_img - 1) & (y <= h - 1)
        room = (x >= half_c) & (y >= half_c) & (x <= w_img - 1 - half_c) & (y <= h - 1 - half_c)
        out = start.copy()
        for w in np.unique(half):
            sel = room & (half_c == w)
            if not sel.any():
                continue
            pts = start[sel].reshape(-1, 1, 2).astype(np.float32)
            refined = cv2.cornerSubPix(grey, pts, (int(w), int(w)), (-1, -1), _SUBPIX_CRITERIA)
            refined = refined.reshape(-1, 2).astype(np.float64)
            # a corner that wandered off (occlusion, glare) keeps its edge-line estimate
            moved = np.linalg.norm(refined - start[sel], axis=1) > 0.5 * w + 0.5
            refined[moved] = start[sel][moved]
            out[sel] = refined
        return out, inside


class CharucoDetector:
    """Detects an OpenCV ChArUco board (legacy layout and inverted prints as the target says)."""

    def __init__(self, target: CharucoTarget) -> None:
        self.target = target
        self._board = target.opencv_board()
        params = cv2.aruco.DetectorParameters()
        params.markerBorderBits = 1
        self._detector = cv2.aruco.CharucoDetector(self._board, cv2.aruco.CharucoParameters(), params)

    def detect(self, image: npt.ArrayLike, *, refine: bool = True) -> TargetDetection:
        grey = to_grey_u8(image)
        if self.target.inverted:
            grey = 255 - grey
        ch_corners, ch_ids, _m_corners, m_ids = self._detector.detectBoard(grey)
        marker_ids = np.zeros(0, np.int32) if m_ids is None else m_ids.ravel().astype(np.int32)
        if ch_ids is None or len(ch_ids) == 0:
            if marker_ids.size >= 4:
                log.debug(
                    "%d ChArUco markers but no corners: check squares_x/squares_y and legacy_pattern",
                    marker_ids.size,
                )
            return TargetDetection.none(marker_ids)
        ids = ch_ids.ravel().astype(np.int32)
        pts = np.asarray(ch_corners, dtype=np.float64).reshape(-1, 2)
        order = np.argsort(ids, kind="stable")
        ids, pts = ids[order], pts[order]
        return TargetDetection(ids, pts, self.target.board_points(ids), marker_ids)


TargetDetector = AprilGridDetector | CharucoDetector

_DETECTORS: dict[str, type[AprilGridDetector] | type[CharucoDetector]] = {
    "aprilgrid": AprilGridDetector,
    "charuco": CharucoDetector,
}


@functools.lru_cache(maxsize=16)
def make_detector(target: AprilGridTarget | CharucoTarget) -> TargetDetector:
    """The detector for a target (cached: targets are frozen and hashable)."""
    cls = _DETECTORS[target.kind]
    return cls(target)  # type: ignore[arg-type]


def detect_target(
    target: AprilGridTarget | CharucoTarget, image: npt.ArrayLike, *, refine: bool = True
) -> TargetDetection:
    """Finds ``target`` in an 8-bit grey or BGR image; an empty detection when it is not seen.

    ``refine=False`` keeps aruco's raw tag corners (AprilGrid only, 1-3 px off on Kalibr grids: for debugging);
    ChArUco corners are always refined, by OpenCV.
    """
    return make_detector(target).detect(image, refine=refine)
