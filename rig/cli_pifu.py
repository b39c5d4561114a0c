"""``rig pifu``: PIFu training data (and training). Registered by :mod:`rig.cli` as a typer group."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn, TimeElapsedColumn

from rig.errors import RigError

console = Console()
err_console = Console(stderr=True, soft_wrap=True)  # error lines unbroken: paths in them stay copyable

pifu_app = typer.Typer(no_args_is_help=True, help="PIFu: training data, training, model export.")

DEFAULT_DATA_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "reconstruct" / "pifu-data.yaml"


def _user_errors() -> tuple[type[Exception], ...]:
    from capture.errors import TakeFormatError
    from reconstruct.errors import ReconstructError

    return (RigError, ReconstructError, TakeFormatError)


# ---------------------------------------------------------------------------------------- rig pifu data


@pifu_app.command("data")
def data(
    config: Annotated[
        Path, typer.Option("--config", "-c", help="dataset config YAML (configs/reconstruct/pifu-data.yaml)")
    ] = DEFAULT_DATA_CONFIG,
    out: Annotated[
        Path, typer.Option("--out", "-o", help="dataset folder (takes/, train/, val/, dataset.json)")
    ] = Path("pifu-data"),
    subjects: Annotated[
        int | None, typer.Option(min=0, help="training subjects (overrides the config)")
    ] = None,
    val_subjects: Annotated[
        int | None, typer.Option("--val-subjects", min=0, help="held-out validation subjects")
    ] = None,
    frames: Annotated[int | None, typer.Option(min=1, help="frames per training subject")] = None,
    val_frames: Annotated[
        int | None, typer.Option("--val-frames", min=1, help="frames per validation subject")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print machine-readable JSON")] = False,
) -> None:
    """Render simulated subjects and turn their frames into PIFu training examples (resumable)."""
    from rig.pifu_data import build_dataset, load_data_config

    try:
        cfg = load_data_config(config)
        update: dict[str, Any] = {}
        for split, n, f in (("train", subjects, frames), ("val", val_subjects, val_frames)):
            part: dict[str, Any] = {}
            if n is not None:
                part["subjects"] = n
            if f is not None:
                part["frames"] = f
            if part:
                update[split] = getattr(cfg, split).model_copy(update=part)
        if update:
            cfg = cfg.model_copy(update=update)
        t0 = time.perf_counter()
        if as_json:
            result = build_dataset(cfg, out, base_dir=config.parent)
        else:
            with Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                console=err_console,
                transient=False,
            ) as bar:
                subjects_task = bar.add_task("subjects", total=cfg.train.subjects + cfg.val.subjects)
                take_task: list[TaskID] = []

                def progress(stage: str, done: int, total: int) -> None:
                    if stage == "subjects":
                        bar.update(subjects_task, completed=done)
                        return
                    if not take_task:
                        take_task.append(bar.add_task(stage, total=total))
                    bar.update(take_task[0], description=f"  render {stage}", completed=done, total=total)

                result = build_dataset(cfg, out, base_dir=config.parent, progress=progress)
        elapsed = time.perf_counter() - t0
    except _user_errors() as e:
        err_console.print(f"[red]error:[/] {escape(str(e))}")
        raise typer.Exit(2) from e
    counts = result["counts"]
    if as_json:
        print(json.dumps({"out": str(out), "counts": counts, "seconds": round(elapsed, 1)}, indent=2))
        return
    console.print(
        f"wrote {out}: {counts['train_examples']} train examples ({counts['train_subjects']} subjects), "
        f"{counts['val_examples']} val examples ({counts['val_subjects']} held-out subjects) in {elapsed:.0f} s"
    )


# ---------------------------------------------------------------------------------------- rig pifu train


def _overrides(values: list[str]) -> dict[str, Any]:
    import yaml

    out: dict[str, Any] = {}
    for item in values:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise RigError(f"--set {item!r}: expected KEY=VALUE, e.g. --set optim.epochs=10")
        out[key.strip()] = yaml.safe_load(value)
    return out


@pifu_app.command("train")
def train_cmd(
    config: Annotated[
        Path, typer.Option("--config", "-c", help="training config (configs/reconstruct/pifu-*.yaml)")
    ],
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="run folder (default runs/pifu/<name>)")
    ] = None,
    resume: Annotated[
        bool, typer.Option("--resume/--no-resume", help="continue the run in --out (default), or refuse one")
    ] = True,
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="override a config field: optim.epochs=10 (repeatable)")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the final epoch's figures as JSON")] = False,
) -> None:
    """Train (or resume) a PIFu network: checkpoints, history.json and curve.png in the run folder."""
    from reconstruct.pifu.train import load_train_config, train

    try:
        overrides = _overrides(set_ or [])
        cfg = load_train_config(config, overrides)
        run_dir = out or Path("runs") / "pifu" / cfg.name
        last: dict[str, Any] = {}
        with Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[info]}"),
            TimeElapsedColumn(),
            console=err_console,
            disable=as_json,
        ) as bar:
            task = bar.add_task(f"train {cfg.name}", total=None, info="")

            def progress(d: dict[str, Any]) -> None:
                if "epoch_done" in d:
                    row = d["epoch_done"]
                    last.update(row)
                    val = f", val IoU {row['val_iou']:.3f}" if "val_iou" in row else ""
                    err_console.print(
                        f"epoch {row['epoch']}: occupancy {row['train_occ']:.4f}, colour {row['train_colour']:.4f}"
                        f"{val} ({row['seconds']:.0f} s)"
                    )
                    return
                bar.update(task, completed=d["step"], total=d["total_steps"], info=f"loss {d['loss']:.4f}")

            train(config, run_dir, resume=resume, overrides=overrides, progress=progress)
    except _user_errors() as e:
        err_console.print(f"[red]error:[/] {escape(str(e))}")
        raise typer.Exit(2) from e
    if as_json:
        print(json.dumps({"run": str(run_dir), "last_epoch": last}, indent=2))
    else:
        console.print(f"run {run_dir}: last.pt, best.pt, history.json, curve.png")


@pifu_app.command("export")
def export_cmd(
    checkpoint: Annotated[Path, typer.Argument(help="a run's checkpoint (best.pt or last.pt)")],
    out: Annotated[Path, typer.Option("--out", "-o", help="the model file to write")],
    metrics: Annotated[
        Path | None,
        typer.Option(help="JSON of measured metrics to store with the model (e.g. a benchmark's)"),
    ] = None,
) -> None:
    """Write a model file for inference: weights, network and training config, history; no optimizer state."""
    from reconstruct.pifu.checkpoint import load_checkpoint, save_checkpoint

    try:
        ck = load_checkpoint(checkpoint)
        ck.optimizer = None
        if metrics is not None:
            try:
                ck.metrics = {**ck.metrics, **json.loads(metrics.read_text())}
            except (OSError, ValueError) as e:
                raise RigError(f"--metrics {metrics}: not a readable JSON file ({e})") from e
        save_checkpoint(ck, out)
    except _user_errors() as e:
        err_console.print(f"[red]error:[/] {escape(str(e))}")
        raise typer.Exit(2) from e
    console.print(
        f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB): {ck.net.variant} PIFu, epoch {ck.epoch}, step {ck.step}"
    )
