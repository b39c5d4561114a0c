"""The calibration report: Markdown with PNG figures (matplotlib, Agg backend).

``write_report(result, out_dir)`` writes ``report.md`` and:
``coverage.png`` (where each camera saw corners: a heat map over its image), ``covisibility.png`` (cameras
seen from above with an edge per pair that shared views, labelled with the count, and the count matrix),
``residuals.png`` (per camera histogram of point errors with RMS / median / 95th percentile marked, and the
error vectors), ``depth.png`` (depth error at 1 m and 2 m and the depth-to-colour shift per camera, when the
depth check ran).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from calibration.calibfile import now_iso, timing_quality


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _grid(n: int) -> tuple[int, int]:
    cols = min(4, n)
    return (n + cols - 1) // cols, cols


def coverage_figure(result: Any, path: Path) -> Path:
    plt = _plt()
    cams = result.camera_ids
    rows, cols = _grid(len(cams))
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 2.8 * rows), squeeze=False)
    for ax, cid in zip(axes.ravel(), cams, strict=False):
        w, h = result.observations.image_sizes[cid]
        pts = [o.pixels for o in result.observations.by_camera(cid)]
        p = np.concatenate(pts) if pts else np.zeros((0, 2))
        nx = 16
        ny = max(2, round(nx * h / w))
        hist, _xe, _ye = np.histogram2d(p[:, 0], p[:, 1], bins=(nx, ny), range=((0, w), (0, h)))
        ax.imshow(hist.T, extent=(0, w, h, 0), cmap="viridis", interpolation="nearest")
        covered = float((hist > 0).mean() * 100)
        ax.set_title(f"{cid}: {len(pts)} views, {covered:.0f} % of cells", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in axes.ravel()[len(cams) :]:
        ax.set_axis_off()
    fig.suptitle("corner coverage (corners per cell)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def covisibility_figure(result: Any, path: Path) -> Path:
    plt = _plt()
    cov = result.covisibility
    cams = cov.camera_ids
    fig, (ax, axm) = plt.subplots(1, 2, figsize=(10, 4.5))
    # the plane of the camera centres (PCA): "from above" for a ring of cameras, whatever the world frame
    centres = np.stack([result.T_world_cam[c][:3, 3] for c in cams])
    mean = centres.mean(axis=0)
    _u, _s, vt = np.linalg.svd(centres - mean)
    axes2 = vt[:2] if len(cams) > 2 else np.eye(3)[:2]
    if "floor" in result.world_from:
        axes2 = np.eye(3)[:2]  # a floor-board world has z up: look down it
    pos = {c: axes2 @ (result.T_world_cam[c][:3, 3] - mean) for c in cams}
    top = max([n for _a, _b, n in cov.edges()] or [1])
    for a, b, n in cov.edges():
        pa, pb = pos[a], pos[b]
        ax.plot([pa[0], pb[0]], [pa[1], pb[1]], color="tab:blue", linewidth=0.5 + 4.0 * n / top, alpha=0.7)
        ax.text((pa[0] + pb[0]) / 2, (pa[1] + pb[1]) / 2, str(n), fontsize=8, color="tab:blue")
    for c in cams:
        p = pos[c]
        z = axes2 @ result.T_world_cam[c][:3, 2]
        ax.plot(p[0], p[1], "o", color="black")
        ax.arrow(p[0], p[1], 0.3 * z[0], 0.3 * z[1], head_width=0.05, color="gray")
        ax.text(p[0], p[1], f" {c}", fontsize=9)
    ax.set_aspect("equal")
    ax.set_title("cameras seen from above (m), shared views per pair", fontsize=9)
    m = cov.shared_views
    axm.imshow(m, cmap="Blues")
    for i in range(len(cams)):
        for j in range(len(cams)):
            axm.text(j, i, str(int(m[i, j])), ha="center", va="center", fontsize=8)
    axm.set_xticks(range(len(cams)), cams, rotation=45, fontsize=8)
    axm.set_yticks(range(len(cams)), cams, fontsize=8)
    axm.set_title("views shared (diagonal: own views)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def residuals_figure(result: Any, path: Path) -> Path:
    plt = _plt()
    cams = result.camera_ids
    fig, axes = plt.subplots(2, len(cams), figsize=(3.2 * len(cams), 6), squeeze=False)
    for k, cid in enumerate(cams):
        keys = [key for key in result.bundle.errors if key[0] == cid]
        e = (
            np.concatenate([result.bundle.errors[key][result.bundle.inlier[key]] for key in keys])
            if keys
            else np.zeros((0, 2))
        )
        n = np.linalg.norm(e, axis=1)
        s = result.reprojection[cid]
        ax = axes[0, k]
        ax.hist(n, bins=40, color="tab:gray")
        for v, lab, col in (
            (s.rms_px, "RMS", "tab:red"),
            (s.median_px, "median", "tab:blue"),
            (s.p95_px, "p95", "tab:orange"),
        ):
            ax.axvline(v, color=col, label=f"{lab} {v:.3f}")
        ax.set_title(cid, fontsize=9)
        ax.set_xlabel("point error (px)", fontsize=8)
        ax.legend(fontsize=7)
        ax2 = axes[1, k]
        ax2.plot(e[:, 0], e[:, 1], ".", markersize=1, alpha=0.4)
        lim = max(float(np.percentile(n, 99.5)) if n.size else 1.0, 0.1)
        ax2.set_xlim(-lim, lim)
        ax2.set_ylim(-lim, lim)
        ax2.set_aspect("equal")
        ax2.set_xlabel("du (px)", fontsize=8)
        ax2.set_ylabel("dv (px)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def depth_figure(depth_checks: dict[str, dict[str, Any]], path: Path) -> Path:
    plt = _plt()
    cams = [c for c, d in depth_checks.items() if "scale" in d]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.5))
    x = np.arange(len(cams))
    a.bar(x - 0.2, [depth_checks[c]["error_at_1m_mm"] for c in cams], 0.4, label="at 1 m")
    a.bar(x + 0.2, [depth_checks[c]["error_at_2m_mm"] for c in cams], 0.4, label="at 2 m")
    a.set_xticks(x, cams)
    a.set_ylabel("depth error (mm)")
    a.axhline(0, color="black", linewidth=0.5)
    a.legend()
    a.set_title("depth against the board plane")
    b.bar(x, [depth_checks[c]["alignment_mm"] for c in cams])
    b.set_xticks(x, cams)
    b.set_ylabel("mm at the board")
    b.set_title("depth-to-colour alignment error")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _f(v: Any, digits: int = 3) -> str:
    try:
        return f"{float(v):.{digits}f}"
    except (TypeError, ValueError):
        return "-"


def write_report(
    result: Any,
    out_dir: Path,
    *,
    ground_truth: dict[str, Any] | None = None,
    depth_checks: dict[str, dict[str, Any]] | None = None,
) -> Path:
    """Writes ``out_dir/report.md`` and its figures; returns the Markdown file's path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    coverage_figure(result, out_dir / "coverage.png")
    covisibility_figure(result, out_dir / "covisibility.png")
    residuals_figure(result, out_dir / "residuals.png")
    overall = result.overall()
    lines = [
        "# Calibration report",
        "",
        f"Created {now_iso()}; {len(result.camera_ids)} cameras, model `{result.model}`, "
        f"{len(result.observations.views)} views, {overall['n_points']} corners used "
        f"({overall['n_rejected']} rejected as outliers). World frame: {result.world_from}. "
        f"Solve time {result.timings_s['total']:.1f} s.",
        "",
        f"Overall reprojection error: RMS {overall['rms_px']:.3f} px, median {overall['median_px']:.3f} px, "
        f"95th percentile {overall['p95_px']:.3f} px. Board-distance error (triangulated corner pairs vs the "
        f"board): RMSE {_f(result.board_distance_mm['all']['rmse_mm'], 2)} mm, "
        f"95th percentile {_f(result.board_distance_mm['all']['p95_abs_mm'], 2)} mm.",
        "",
        "| camera | source | views | points | RMS px | median px | p95 px | rejected | board dist RMSE mm |"
        + (" rot err deg | trans err mm |" if ground_truth else ""),
        "|---|---|---|---|---|---|---|---|---|" + ("---|---|" if ground_truth else ""),
    ]
    for cid in result.camera_ids:
        s = result.reprojection[cid]
        row = (f"| {cid} | {result.intrinsics_init[cid].source} | {s.n_views} | {s.n_points} | {s.rms_px:.3f} | "
               f"{s.median_px:.3f} | {s.p95_px:.3f} | {s.n_rejected} | {_f(result.board_distance_mm[cid]['rmse_mm'], 2)} |")  # fmt: skip
        if ground_truth:
            g = ground_truth["cameras"].get(cid, {})
            row += f" {_f(g.get('rotation_error_deg'), 4)} | {_f(g.get('translation_error_mm'), 2)} |"
        lines.append(row)
    if ground_truth:
        lines += ["", f"Against ground truth ({ground_truth['alignment']}): median rotation error "
                  f"{ground_truth['median_rotation_error_deg']:.4f} deg, median translation error "
                  f"{ground_truth['median_translation_error_mm']:.2f} mm."]  # fmt: skip
    lines += [
        "",
        "## Intrinsics",
        "",
        "| camera | fx | fy | cx | cy | distortion |",
        "|---|---|---|---|---|---|",
    ]
    for cid in result.camera_ids:
        i = result.intrinsics[cid]
        lines.append(f"| {cid} | {i.fx:.2f} | {i.fy:.2f} | {i.cx:.2f} | {i.cy:.2f} | "
                     f"{', '.join(f'{d:.5f}' for d in i.dist)} |")  # fmt: skip
    if result.time_offsets_s:
        lines += ["", "## Frame times", "", "Clock offset: added to a camera's frame times to give its exposure "
                  "in the reference camera's clock. Frame jitter: RMS of the per-frame corrections, over views "
                  "another camera shares (when estimated).", "", "| camera | clock offset ms | frame jitter ms |",
                  "|---|---|---|"]  # fmt: skip
        for cid in result.camera_ids:
            t = timing_quality(result, cid)
            lines.append(
                f"| {cid} | {_f(t.get('clock_offset_ms'), 1)} | {_f(t.get('frame_jitter_ms_rms'), 1)} |"
            )
    if result.warnings:
        lines += ["", "## Warnings", ""] + [f"- {w}" for w in result.warnings]
    lines += ["", "## Coverage", "", "![coverage](coverage.png)", "", "## Co-visibility", "",
              "![co-visibility](covisibility.png)", "", "## Residuals", "", "![residuals](residuals.png)"]  # fmt: skip
    if depth_checks:
        good = {c: d for c, d in depth_checks.items() if "scale" in d}
        if good:
            depth_figure(good, out_dir / "depth.png")
        lines += ["", "## Depth check", "", "| camera | scale | bias mm | error at 1 m mm | error at 2 m mm | "
                  "residual RMS mm | alignment px | alignment mm |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for cid, d in depth_checks.items():
            if "scale" not in d:
                lines.append(f"| {cid} | {d.get('error', 'not run')} | | | | | | |")
                continue
            lines.append(f"| {cid} | {d['scale']:.5f} | {d['bias_mm']:.2f} | {d['error_at_1m_mm']:.2f} | "
                         f"{d['error_at_2m_mm']:.2f} | {d['residual_rms_mm']:.2f} | "
                         f"{d['alignment_px'][0]:.2f}, {d['alignment_px'][1]:.2f} | {d['alignment_mm']:.2f} |")  # fmt: skip
        if good:
            lines += ["", "![depth](depth.png)"]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
