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
        as_json: Annotated[bool, typer.Option("--json", help="print machine-readable JSON")] = False,
    ) -> None:
        """Metrics of a job's meshes against ground truth (cm): Chamfer, both point-to-surface directions,
        normal consistency, F-score at 0.5/1/2 cm, completeness; written into the job's manifest too."""
        from reconstruct.evaluation import evaluate_job

        try:
            with Progress(
                TextColumn("eval"), BarColumn(), MofNCompleteColumn(), console=err_console, disable=as_json
            ) as bar:
                task = bar.add_task("eval", total=None)
                report = evaluate_job(
                    result_dir,
                    gt,
                    samples,
                    seed,
                    progress=lambda n, total: bar.update(task, completed=n, total=total),
                )
        except _user_errors() as e:
            raise RigError(str(e)) from e
        if as_json:
            print(json.dumps(report, indent=2))
            return
        table = Table(title=f"rig eval {escape(str(result_dir))} (cm)")
        cols = {
            "chamfer_cm": "chamfer",
            "accuracy_cm": "rec->gt",
            "completeness_cm": "gt->rec",
            "fscore@0.5cm": "F@0.5",
            "fscore@1cm": "F@1",
            "fscore@2cm": "F@2",
            "completeness@1cm": "compl@1",
            "normal_consistency": "normals",
        }
        table.add_column("frame")
        for label in cols.values():
            table.add_column(label, justify="right")
        for ti, m in sorted(report["frames"].items(), key=lambda kv: int(kv[0])):
            table.add_row(ti, *(f"{m[c]:.3f}" for c in cols))
        s = report["summary"]
        table.add_row("mean", *(f"{s[c]['mean']:.3f}" for c in cols), style="bold")
        console.print(table)
        console.print(
            "rec->gt = accuracy (reconstruction to truth), gt->rec = completeness (truth to reconstruction), "
            "chamfer = their mean; compl@1 = share of the truth within 1 cm"
        )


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
