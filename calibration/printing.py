"""Printable targets at exact physical size, with a ruler to check the printer's scale, and a self-test.

``write_printable(target, path)`` writes PDF, SVG or PNG (from the suffix): the page is the board (outline
with its margin) plus a strip below it holding a 100 mm ruler with millimetre ticks and the target's
description. Print at 100 % ("actual size", no "fit to page"), then measure the ruler: if it is not 100 mm the
printer scaled the board, and the calibration's scale would be off by the same factor.

``self_test(target)`` renders the target's printed pattern (``render_texture``), views it through a
perspective homography as a camera would, detects it back and compares every corner with where the target's
geometry says it must be. A swapped row/column count, a rotated tag, a wrong layout or legacy flag gives
missing ids or errors of whole squares instead of a fraction of a pixel.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from calibration.detect import detect_target
from calibration.errors import CalibrationError
from calibration.targets import AprilGridTarget, CharucoTarget

F64 = npt.NDArray[np.float64]
MM_PER_INCH = 25.4
RULER_STRIP_M = 0.03


def describe(target: AprilGridTarget | CharucoTarget) -> str:
    if isinstance(target, AprilGridTarget):
        return (f"AprilGrid {target.tag_cols}x{target.tag_rows} {target.tag_family}, tag {target.tag_size_m * 1000:g} mm, "
                f"spacing {target.tag_spacing:g}, first id {target.code_offset}")  # fmt: skip
    inv = ", inverted" if target.inverted else ""
    return (f"ChArUco {target.squares_x}x{target.squares_y} {target.dictionary}, square {target.square_size_m * 1000:g} mm, "
            f"marker {target.marker_size_m * 1000:g} mm{inv}")  # fmt: skip


def write_printable(target: AprilGridTarget | CharucoTarget, path: Path, *, dpi: float = 300.0) -> Path:
    """The board at exact size with a ruler strip, as PDF, SVG or PNG (by suffix)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    suffix = path.suffix.lower()
    if suffix not in (".pdf", ".svg", ".png"):
        raise CalibrationError(f"unknown print format {suffix!r} for {path}: use .pdf, .svg or .png")
    if not 72 <= dpi <= 1200:
        raise CalibrationError(f"dpi {dpi} out of range: use 72..1200 (300 prints sharp)")
    w_m, h_m = target.size_m
    ppm = dpi / MM_PER_INCH * 1000.0
    texture = target.render_texture(ppm, supersample=1)
    page_h = h_m + RULER_STRIP_M
    fig = plt.figure(figsize=(w_m / 0.0254, page_h / 0.0254), dpi=dpi)
    ax = fig.add_axes((0.0, RULER_STRIP_M / page_h, 1.0, h_m / page_h))
    ax.imshow(texture, cmap="gray", vmin=0, vmax=255, interpolation="none", extent=(0.0, w_m, 0.0, h_m))
    ax.set_axis_off()
    # ruler strip: an axes in metres spanning the page width
    rax = fig.add_axes((0.0, 0.0, 1.0, RULER_STRIP_M / page_h))
    rax.set_xlim(0.0, w_m)
    rax.set_ylim(0.0, RULER_STRIP_M)
    rax.set_axis_off()
    length = min(0.1, w_m - 0.02)
    x0, y0 = 0.01, 0.008
    rax.plot([x0, x0 + length], [y0, y0], color="black", linewidth=0.6)
    for mm in range(round(length * 1000) + 1):
        tick = 0.006 if mm % 10 == 0 else (0.004 if mm % 5 == 0 else 0.0025)
        rax.plot([x0 + mm / 1000.0] * 2, [y0, y0 + tick], color="black", linewidth=0.4)
    label = f"{length * 1000:.0f} mm: measure this ruler; print at 100 % (actual size). {describe(target)}"
    rax.text(x0 + length + 0.005, y0, label, fontsize=6, va="bottom", ha="left")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


@dataclass(frozen=True, slots=True)
class SelfTestResult:
    expected: int
    found: int
    missing_ids: list[int]
    median_error_px: float
    max_error_px: float

    @property
    def ok(self) -> bool:
        return self.found == self.expected and self.max_error_px < 1.0


def self_test(
    target: AprilGridTarget | CharucoTarget,
    *,
    printed: AprilGridTarget | CharucoTarget | None = None,
    image_width: int = 1600,
    tilt_deg: float = 25.0,
) -> SelfTestResult:
    """Render -> perspective view -> detect -> compare with the geometry (see the module docstring).

    ``printed`` is the board actually rendered (default: ``target`` itself); passing another definition shows
    what a mismatch between a file and a print looks like.
    """
    shown = printed or target
    w_m, h_m = shown.size_m
    ppm = 0.8 * image_width / max(w_m, h_m)
    ppm = max(ppm, 10.0 / shown.smallest_feature_m)  # at least 10 px per tag bit in the texture
    tex = shown.render_texture(ppm, supersample=3)
    th, tw = tex.shape
    scale = 0.8 * image_width / max(tw, th)
    out_w, out_h = image_width, int(image_width * 0.8)
    src = np.array([[0, 0], [tw, 0], [tw, th], [0, th]], dtype=np.float64) - 0.5
    a = np.deg2rad(tilt_deg)
    sw, sh = tw * scale, th * scale
    cx, cy = out_w / 2, out_h / 2
    # a board turned about its vertical axis and rolled a little: the far edge shorter
    k = np.sin(a) * 0.35
    dst = np.array([
        [cx - sw / 2, cy - sh / 2 * (1 - k)], [cx + sw / 2 * np.cos(a), cy - sh / 2 * (1 + k)],
        [cx + sw / 2 * np.cos(a), cy + sh / 2 * (1 + k)], [cx - sw / 2, cy + sh / 2 * (1 - k)],
    ])  # fmt: skip
    roll = cv2.getRotationMatrix2D((cx, cy), 12.0, 1.0)
    dst = dst @ roll[:, :2].T + roll[:, 2]
    lo, hi = dst.min(axis=0), dst.max(axis=0)  # fit the view inside the image with a 6 % border
    fit = min(0.88 * out_w / (hi[0] - lo[0]), 0.88 * out_h / (hi[1] - lo[1]))
    dst = (dst - (lo + hi) / 2) * fit + [out_w / 2, out_h / 2]
    H = cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))
    img = cv2.warpPerspective(tex, H, (out_w, out_h), flags=cv2.INTER_AREA, borderValue=255)
    expected_px = cv2.perspectiveTransform(
        shown.texture_pixels(target.corner_points_m, ppm).reshape(-1, 1, 2), H
    ).reshape(-1, 2)
    det = detect_target(target, img)
    found = np.isin(target.corner_ids, det.corner_ids)
    if det.empty:
        return SelfTestResult(target.n_corners, 0, target.corner_ids.tolist(), float("inf"), float("inf"))
    rows = np.searchsorted(target.corner_ids, det.corner_ids)
    err = np.linalg.norm(det.image_points_px - expected_px[rows], axis=1)
    return SelfTestResult(
        target.n_corners,
        int(found.sum()),
        target.corner_ids[~found].tolist(),
        float(np.median(err)),
        float(err.max()),
    )
