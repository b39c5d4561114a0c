"""`rig reconstruct` and `rig eval` (registered by :mod:`rig.cli`). See docs/reconstruction.md."""

from __future__ import annotations

import json
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from rig.errors import RigError

console = Console()
err_console = Console(stderr=True, soft_wrap=True)  # error lines unbroken: paths in them stay copyable

PRESETS_DIR = Path(__file__).resolve().parents[1] / "configs" / "reconstruct"


class ExecutorName(StrEnum):
    local = "local"
    ray = "ray"


class MeshFormatName(StrEnum):
    ply = "ply"
    obj = "obj"
    glb = "glb"


def parse_param(text: str) -> tuple[str, Any]:
    """``key=value`` with the value read as YAML (numbers, booleans, lists)."""
    import yaml

    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise RigError(f"--param {text!r}: write key=value, e.g. --param voxel_size_m=0.004")
    try:
        return key.strip(), yaml.safe_load(value)
    except yaml.YAMLError as e:
        raise RigError(f"--param {text!r}: the value is not valid YAML ({e})") from e


def resolve_preset(name: str) -> Path:
    """A preset by file path or by name in configs/reconstruct/."""
    for cand in (Path(name), PRESETS_DIR / name, PRESETS_DIR / f"{name}.yaml"):
        if cand.is_file():
            return cand
    known = ", ".join(
        sorted(p.stem for p in PRESETS_DIR.glob("*.yaml") if "kind: reconstruct-preset" in p.read_text())
    )
    raise RigError(f"preset {name!r} is neither a YAML file nor one of configs/reconstruct/: {known}")


def _user_errors() -> tuple[type[Exception], ...]:
    from reconstruct.errors import ReconstructError

    return (ReconstructError,)


def register(app: typer.Typer) -> None:
    """Adds this module's commands to ``app``."""

    @app.command("reconstruct")
    def reconstruct(
        takes: Annotated[
            list[Path] | None, typer.Argument(help="take folder(s); several takes get one job folder each")
        ] = None,
        out: Annotated[
            Path | None, typer.Option("--out", "-o", help="job folder (or root for several takes)")
        ] = None,
        method: Annotated[str | None, typer.Option(help="reconstruction method (default tsdf)")] = None,
        frames: Annotated[
            str | None, typer.Option(help="trigger indices A:B (A <= i < B), A:, :B or N; default all")
        ] = None,
        executor: Annotated[
            ExecutorName, typer.Option(help="local (process pool) or ray")
        ] = ExecutorName.local,
        ray_address: Annotated[
            str | None,
            typer.Option("--ray-address", help="Ray cluster address HOST:PORT (implies --executor ray)"),
        ] = None,
        workers: Annotated[
            int, typer.Option(min=0, max=256, help="local worker processes (0 = one per CPU)")
        ] = 0,
        calib: Annotated[
            str,
            typer.Option(
                help="camera calibration: take (manifest), gt (simulated takes) or a calibration file"
            ),
        ] = "take",
        background: Annotated[
            Path | None, typer.Option(help="empty-stage take (or background .npz) for background removal")
        ] = None,
        preset: Annotated[
            str | None, typer.Option(help="preset name in configs/reconstruct/ or a preset YAML file")
        ] = None,
        param: Annotated[
            list[str] | None, typer.Option("--param", "-p", help="method parameter key=value (repeatable)")
        ] = None,
        mesh_format: Annotated[MeshFormatName | None, typer.Option(help="mesh format: ply, obj, glb")] = None,
        evaluate: Annotated[
            bool, typer.Option("--eval", help="metrics against the take's ground truth")
        ] = False,
        spec: Annotated[
            Path | None, typer.Option(help="job spec YAML (takes, out, method, ...); flags override")
        ] = None,
        as_json: Annotated[bool, typer.Option("--json", help="print machine-readable JSON")] = False,
    ) -> None:
        """Reconstruct every frame (sync set) of a take into meshes: resumable, locally or on a Ray cluster."""
        from reconstruct.jobs import BatchSpec, load_preset, load_yaml_model, run_job

        try:
            base: dict[str, Any] = {}
            if spec is not None:
                base = load_yaml_model(BatchSpec, spec).model_dump(exclude_unset=True)
            params: dict[str, Any] = dict(base.get("params", {}))
            if preset is not None:
                pre = load_preset(resolve_preset(preset))
                base.setdefault("method", pre.method)
                base.setdefault("mesh_format", pre.mesh_format)
                params = {**pre.params, **params}
            for p in param or []:
                k, v = parse_param(p)
                params[k] = v
            overrides: dict[str, Any] = {
                "takes": takes or None,
                "out": out,
                "method": method,
                "frames": frames,
                "calib": calib if calib != "take" or "calib" not in base else None,
                "background": background,
                "mesh_format": None if mesh_format is None else mesh_format.value,
                "workers": workers or None,
                "ray_address": ray_address,
            }
            merged = {**base, **{k: v for k, v in overrides.items() if v is not None}, "params": params}
            if executor is ExecutorName.ray or ray_address is not None:
                merged["executor"] = "ray"
            if evaluate:
                merged["evaluate"] = True
            if not merged.get("takes"):
                raise RigError(
                    "no take given: pass a take folder (rig reconstruct TAKE --out DIR) or --spec FILE"
                )
            if merged.get("out") is None:
                raise RigError("no output folder: pass --out DIR (or 'out' in the spec file)")
            batch = BatchSpec.model_validate(merged)
            results = []
            for job in batch.jobs():
                results.append(_run_one(job, as_json, run_job))
        except _user_errors() as e:
            raise RigError(str(e)) from e
        except ValueError as e:  # pydantic validation of flags
            raise RigError(f"invalid job: {e}") from e
        if as_json:
            print(json.dumps(results if len(results) > 1 else results[0], indent=2, default=str))
        if any(r["summary"].get("failed") for r in results):
            raise typer.Exit(1)

    @app.command("eval")
    def eval_cmd(
        result_dir: Annotated[Path, typer.Argument(help="job folder written by 'rig reconstruct'")],
        gt: Annotated[Path, typer.Option("--gt", help="the simulated take holding the ground truth (gt/)")],
        samples: Annotated[
            int, typer.Option(min=1000, max=10_000_000, help="surface samples per mesh")
        ] = 100_000,
        seed: Annotated[int, typer.Option(min=0, help="sampling seed")] = 0,
        compare: Annotated[
            Path | None,
            typer.Option(
                "--compare",
                help="a second job folder of the same take (e.g. window fusion against per-frame): evaluated "
                "too, and set beside the first",
            ),
        ] = None,
        picture: Annotated[
            Path | None,
            typer.Option(
                "--picture",
                help="write a PNG: the same frames of the truth and of each job side by side, and their "
                "flicker over time",
            ),
        ] = None,
        picture_frames: Annotated[
            str | None,
            typer.Option(
                "--picture-frames",
                help="trigger indices A:B for --picture (default: the first 6 frames every job has done)",
            ),
        ] = None,
        as_json: Annotated[bool, typer.Option("--json", help="print machine-readable JSON")] = False,
    ) -> None:
        """Metrics of a job's meshes against ground truth (cm): Chamfer, both point-to-surface directions,
        normal consistency, F-score at 0.5/1/2 cm, completeness; over consecutive frames, flicker (mm). Written
        into the job's manifest too."""
        from reconstruct.evaluation import evaluate_job
        from reconstruct.jobspec import parse_frames
        from reconstruct.preview import write_job_comparison

        jobs = [result_dir] if compare is None else [result_dir, compare]
        try:
            frames = None
            if picture is not None and picture_frames is not None:  # checked before the long part
                frames = parse_frames(picture_frames, _common_done_frames(jobs))
            reports = []
            with Progress(
                TextColumn("eval {task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                console=err_console,
                disable=as_json,
            ) as bar:
                for job_dir in jobs:
                    task = bar.add_task(escape(job_dir.name), total=None)
                    reports.append(
                        evaluate_job(job_dir, gt, samples, seed, progress=_bar_progress(bar, task))
                    )
            drawn = None
            if picture is not None:
                drawn = write_job_comparison(jobs, picture, gt_take=gt, frames=frames)
        except _user_errors() as e:
            raise RigError(str(e)) from e
        if as_json:
            out: dict[str, Any] = dict(reports[0])
            if compare is not None:
                out["compare"] = {"job": str(compare), **reports[1]}
            if drawn is not None:
                out["picture"] = drawn
            print(json.dumps(out, indent=2))
            return
        for job_dir, report in zip(jobs, reports, strict=True):
            _print_eval_table(job_dir, report)
        console.print(
            "rec->gt = accuracy (reconstruction to truth), gt->rec = completeness (truth to reconstruction), "
            "chamfer = their mean; compl@1 = share of the truth within 1 cm; flicker = mean |e_t - e_t-1| "
            "over fixed true surface points (frame t against t-1; e = signed distance to the reconstruction, capped "
            "at 30 mm), |e| = its mean size"
        )
        if compare is not None:
            _print_comparison(jobs, reports)
        if drawn is not None:
            console.print(
                f"picture: {escape(str(drawn['path']))} ({drawn['width_px']}x{drawn['height_px']} px, "
                f"frames {', '.join(map(str, drawn['frames']))})"
            )


def _common_done_frames(jobs: list[Path]) -> list[int]:
    """The trigger indices every job folder has a mesh of."""
    from reconstruct.jobspec import read_job_manifest

    done = [
        {
            r.trigger_index
            for r in read_job_manifest(j).frames.values()
            if r.status == "done" and "mesh" in r.outputs
        }
        for j in jobs
    ]
    return sorted(set.intersection(*done))


def _bar_progress(bar: Progress, task: Any) -> Any:
    """A progress callback (done, total) that moves one task of ``bar``."""

    def update(n: int, total: int) -> None:
        bar.update(task, completed=n, total=total)

    return update


EVAL_COLUMNS = {
    "chamfer_cm": "chamfer",
    "accuracy_cm": "rec->gt",
    "completeness_cm": "gt->rec",
    "fscore@0.5cm": "F@0.5",
    "fscore@1cm": "F@1",
    "fscore@2cm": "F@2",
    "completeness@1cm": "compl@1",
    "normal_consistency": "normals",
    "flicker_mm": "flicker mm",
    "fixed_point_abs_error_mm": "|e| mm",
}


def _cell(value: Any) -> str:
    return "-" if value is None else f"{value:.3f}"


def _print_eval_table(job_dir: Path, report: dict[str, Any]) -> None:
    table = Table(title=f"rig eval {escape(str(job_dir))} (cm; flicker and |e| in mm)")
    table.add_column("frame")
    for label in EVAL_COLUMNS.values():
        table.add_column(label, justify="right")
    for ti, m in sorted(report["frames"].items(), key=lambda kv: int(kv[0])):
        table.add_row(ti, *(_cell(m.get(c)) for c in EVAL_COLUMNS))
    s = report["summary"]
    table.add_row("mean", *(_cell(s.get(c, {}).get("mean")) for c in EVAL_COLUMNS), style="bold")
    console.print(table)
    temporal = report.get("temporal") or {}
    if temporal.get("flicker_mm") is not None:
        console.print(
            f"flicker {temporal['flicker_mm']:.3f} mm over {len(temporal['pairs'])} frame pairs, "
            f"|e| {temporal['abs_error_mm']:.3f} mm ({temporal['samples']} fixed true surface points)"
        )
    elif temporal.get("skipped"):
        console.print(f"no flicker: {escape(temporal['skipped'])}")


def _print_comparison(jobs: list[Path], reports: list[dict[str, Any]]) -> None:
    """The summary means of two jobs side by side, with their ratio (second / first)."""
    a, b = (r["summary"] for r in reports)
    table = Table(title="comparison (mean over frames)")
    table.add_column("figure")
    for job_dir in jobs:
        table.add_column(escape(job_dir.name), justify="right")
    table.add_column("second / first", justify="right")
    for key, label in EVAL_COLUMNS.items():
        va, vb = a.get(key, {}).get("mean"), b.get(key, {}).get("mean")
        ratio = vb / va if va and vb is not None else None
        table.add_row(label, _cell(va), _cell(vb), _cell(ratio))
    console.print(table)


def _run_one(job: Any, as_json: bool, run_job: Any) -> dict[str, Any]:
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[failed]} failed"),
        TimeRemainingColumn(),
    )
    with Progress(*columns, console=err_console, disable=as_json) as bar:
        task = bar.add_task(str(job.take.name), total=None, failed=0)

        def progress(rec: Any, manifest: Any) -> None:
            recs = [manifest.frames[k] for k in manifest.frames]
            done = sum(r.status != "pending" for r in recs)
            failed = sum(r.status == "failed" for r in recs)
            bar.update(task, completed=done, total=len(recs), failed=failed)
            if rec.status == "failed":
                err_console.print(f"[red]frame {rec.trigger_index} failed:[/] {escape(rec.error or '')}")

        manifest = run_job(job, progress=progress)
    result = {
        "take": str(job.take),
        "out": str(job.out),
        "status": manifest.status,
        "summary": manifest.summary,
        "evaluation": manifest.evaluation,
        "frames": {
            k: {"status": r.status, "outputs": r.outputs, "error": r.error}
            for k, r in manifest.frames.items()
        },
    }
    if not as_json:
        s = manifest.summary
        fps = s.get("frames_per_s")
        console.print(
            f"{escape(str(job.take))} -> {escape(str(job.out))}: {manifest.status}, {s['done']}/{s['frames']} frames done, "
            f"{s['failed']} failed"
            + (f", {fps:.2f} frames/s" if fps else " (nothing to do: all frames done)")
        )
        ev = (manifest.evaluation or {}).get("summary")
        if ev:
            console.print(
                f"  chamfer {ev['chamfer_cm']['mean']:.3f} cm, F@1cm {ev['fscore@1cm']['mean']:.3f}, "
                f"completeness@1cm {ev['completeness@1cm']['mean']:.3f} (mean over {ev['frames']} frames)"
            )
    return result
