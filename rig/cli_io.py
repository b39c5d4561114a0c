"""`rig takes import` and `rig takes export` (registered by :mod:`rig.cli`). See docs/import-export.md."""

from __future__ import annotations

import json
import re
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape

from rig.errors import RigError

console = Console()


class ImportFormat(StrEnum):
    folder = "folder"
    tum = "tum"
    open3d = "open3d"
    azure_mkv = "azure-mkv"


class ExportFormat(StrEnum):
    images = "images"
    ply = "ply"
    colmap = "colmap"
    nerfstudio = "nerfstudio"


class CalibSource(StrEnum):
    manifest = "manifest"
    gt = "gt"


def parse_frames(spec: str | None) -> tuple[int, int] | None:
    """``A:B`` -> (A, B): trigger indices A <= i < B (``A:`` to the end, ``:B`` from 0)."""
    if spec is None:
        return None
    m = re.fullmatch(r"\s*(\d*)\s*:\s*(\d*)\s*", spec)
    if not m or (not m.group(1) and not m.group(2)):
        raise RigError(f"--frames {spec!r} is not a range: write A:B (trigger indices A <= i < B), A: or :B")
    a = int(m.group(1)) if m.group(1) else 0
    b = int(m.group(2)) if m.group(2) else 2**62
    if b <= a:
        raise RigError(f"--frames {spec}: the end must be after the start")
    return a, b


def _print(result: dict[str, Any], as_json: bool, line: str) -> None:
    if as_json:
        print(json.dumps(result, indent=2, default=str))
    else:
        console.print(escape(line))


def register(app: typer.Typer) -> None:
    """Adds ``import`` and ``export`` to the ``rig takes`` group."""

    @app.command("import")
    def takes_import(
        src: Annotated[Path, typer.Argument(help="dataset folder, or the .mkv file for --format azure-mkv")],
        fmt: Annotated[
            ImportFormat, typer.Option("--format", "-f", help="what SRC is")
        ] = ImportFormat.folder,
        out: Annotated[Path, typer.Option("--out", help="takes folder to write the take into")] = Path(
            "takes"
        ),
        take: Annotated[
            str | None, typer.Option("--take", help="take name (default: the source's name)")
        ] = None,
        intrinsics: Annotated[
            Path | None, typer.Option(help="intrinsics JSON for tum/open3d (rigcap or Open3D format)")
        ] = None,
        calibration: Annotated[
            Path | None,
            typer.Option(help="azure-mkv: calibration.json to use instead of the MKV's attachment"),
        ] = None,
        fps: Annotated[
            float, typer.Option(min=0.001, help="frame rate where the source has no timestamps")
        ] = 30.0,
        max_dt: Annotated[
            float, typer.Option("--max-dt", min=0.0, help="tum: colour/depth/pose association tolerance, s")
        ] = 0.02,
        as_json: Annotated[bool, typer.Option("--json", help="print machine-readable JSON")] = False,
    ) -> None:
        """Import a dataset as a take: rigcap/TUM/Open3D image folders or an Azure Kinect MKV."""
        from capture.importers import import_azure_kinect_mkv, import_folder
        from capture.importers.folder import Layout

        name = (
            take or re.sub(r"[^A-Za-z0-9._-]", "_", src.resolve().stem or "import").lstrip("._-") or "import"
        )
        if fmt is ImportFormat.azure_mkv:
            manifest = import_azure_kinect_mkv(src, out, name, calibration_json=calibration)
        else:
            layout: Layout = (
                "tum" if fmt is ImportFormat.tum else "open3d" if fmt is ImportFormat.open3d else "folder"
            )
            manifest = import_folder(src, out, name, layout, intrinsics=intrinsics, fps=fps, max_dt_s=max_dt)
        result = {"take": str(out / name), "format": fmt.value, "frames": manifest.frame_counts,
                  "cameras": [c.camera_id for c in manifest.cameras], "status": manifest.status}  # fmt: skip
        _print(result, as_json, f"imported {src} -> {out / name}: {manifest.frame_counts}")

    @app.command("export")
    def takes_export(
        take: Annotated[Path, typer.Argument(help="take folder")],
        fmt: Annotated[
            ExportFormat, typer.Option("--format", "-f", help="what to write")
        ] = ExportFormat.images,
        out: Annotated[Path, typer.Option("--out", help="output folder")] = Path("export"),
        sync_set: Annotated[
            int | None, typer.Option("--sync-set", min=0, help="one sync set (trigger index)")
        ] = None,
        frames: Annotated[str | None, typer.Option("--frames", help="trigger range A:B (A <= i < B)")] = None,
        calib: Annotated[
            CalibSource, typer.Option("--calib", help="poses from the manifest, or gt/ of a simulated take")
        ] = CalibSource.manifest,
        camera_frame: Annotated[
            bool, typer.Option("--camera-frame", help="ply: one cloud per camera in its own frame (no poses)")
        ] = False,
        stride: Annotated[int, typer.Option(min=1, max=64, help="ply: every n-th depth pixel")] = 1,
        as_json: Annotated[bool, typer.Option("--json", help="print machine-readable JSON")] = False,
    ) -> None:
        """Export a take: image sequences, per-frame PLY point clouds, COLMAP or nerfstudio."""
        from capture.export import export_colmap, export_images, export_nerfstudio, export_ply
        from capture.geometry import TakeGeometry
        from capture.reader import Take

        if sync_set is not None and frames is not None:
            raise RigError("pass either --sync-set or --frames, not both")
        rng = parse_frames(frames)
        t = Take.open(take)
        geo = TakeGeometry.from_gt(t) if calib is CalibSource.gt else None
        if fmt is ExportFormat.images:
            if calib is CalibSource.gt:
                raise RigError(
                    "--calib gt applies to ply, colmap and nerfstudio; images carry the manifest's"
                )
            result = export_images(t, out, sync_set=sync_set, frames=rng)
            line = f"exported {result['frames']} frames of {take} -> {out}"
        elif fmt is ExportFormat.ply:
            result = export_ply(t, out, sync_set=sync_set, frames=rng, geometry=geo, camera_frame=camera_frame,
                                stride=stride)  # fmt: skip
            line = f"wrote {len(result['files'])} point clouds ({result['points']} points) -> {out}"
        elif fmt is ExportFormat.colmap:
            result = export_colmap(t, out, sync_set=sync_set, frames=rng, geometry=geo, text=True)
            line = f"wrote a COLMAP model of {result['images']} images -> {result['sparse']}"
        else:
            result = export_nerfstudio(t, out, sync_set=sync_set, frames=rng, geometry=geo)
            line = f"wrote {result['transforms']} ({result['images']} images, {result['depth_images']} depth)"
        _print(result, as_json, line)
