"""The operator's command line: ``rig``. Entry points print and exit; libraries raise."""

from __future__ import annotations

import json
import logging
import os
import sys
import time
import traceback
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from rig.errors import RigError

app = typer.Typer(no_args_is_help=True, add_completion=False, help="rigcap: multi-camera RGB-D capture rig.")
sim_app = typer.Typer(no_args_is_help=True, help="The simulated world: preview the stage, render takes.")
config_app = typer.Typer(no_args_is_help=True, help="Check configuration files.")
app.add_typer(sim_app, name="sim")
app.add_typer(config_app, name="config")

console = Console()
err_console = Console(stderr=True)
log = logging.getLogger("rig")

REPO_CONFIGS = Path(__file__).resolve().parents[1] / "configs"
DEFAULT_RIG = REPO_CONFIGS / "rigs" / "sim-4cam.yaml"

ConfigOpt = Annotated[Path, typer.Option("--config", "-c", help="rig config YAML")]
JsonOpt = Annotated[bool, typer.Option("--json", help="print machine-readable JSON")]


def log_file() -> Path:
    base = Path(os.environ.get("XDG_STATE_HOME", Path.home() / ".local" / "state")) / "rigcap"
    return base / "rig.log"


def _setup_logging(verbose: bool) -> None:
    path = log_file()
    handlers: list[logging.Handler] = []
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        handlers.append(logging.FileHandler(path))
    except OSError:
        pass
    stream = logging.StreamHandler(sys.stderr)
    stream.setLevel(logging.DEBUG if verbose else logging.WARNING)
    handlers.append(stream)
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        handlers=handlers,
        force=True,
    )


@app.callback()
def _main(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="debug logging on stderr")] = False,
) -> None:
    _setup_logging(verbose)


@config_app.command("check")
def config_check(files: Annotated[list[Path], typer.Argument(help="YAML files to validate")]) -> None:
    """Validate config files (rigs, targets); print one clear message per mistake."""
    from rig.configcheck import check_config_file

    bad = 0
    for f in files:
        try:
            kind = check_config_file(f)
            console.print(f"[green]ok[/] {f} ({kind})")
        except RigError as e:
            bad += 1
            err_console.print(f"[red]error[/] {escape(str(e))}")
    raise typer.Exit(1 if bad else 0)


@sim_app.command("preview")
def sim_preview(
    config: ConfigOpt = DEFAULT_RIG,
    frames: Annotated[int, typer.Option(min=1, max=100000, help="number of instants to render")] = 3,
    out: Annotated[Path, typer.Option(help="output folder")] = Path("out/preview"),
    start: Annotated[float, typer.Option(help="start time in seconds")] = 0.0,
    as_json: JsonOpt = False,
) -> None:
    """Render the simulated stage from every camera: a contact sheet PNG per frame plus ground truth."""
    from rig.config import load_rig_config
    from rig.sim.build import build_world
    from rig.sim.preview import write_preview

    rig = load_rig_config(config)
    world = build_world(rig, base_dir=config.parent)
    fps = rig.trigger_box.rate_hz if rig.trigger_box else rig.cameras[0].fps
    t0 = time.perf_counter()
    sheets = write_preview(world, out, frames, fps, start_s=start)
    elapsed = time.perf_counter() - t0
    result = {
        "rig": rig.name,
        "cameras": [c.camera_id for c in world.cameras],
        "frames": frames,
        "out": str(out),
        "sheets": [str(s) for s in sheets],
        "ground_truth": str(out / "gt"),
        "seconds_per_frame_set": elapsed / frames,
    }
    if as_json:
        print(json.dumps(result, indent=2))
    else:
        console.print(
            f"rendered {frames} frame set(s) of {len(world.cameras)} cameras in {elapsed:.1f} s "
            f"({elapsed / frames:.2f} s each) -> {out}/sheet_*.png, ground truth in {out}/gt/"
        )


@app.command()
def demo(
    config: ConfigOpt = DEFAULT_RIG,
    out: Annotated[Path, typer.Option(help="output folder")] = Path("out/demo"),
    frames: Annotated[int, typer.Option(min=1, max=1000, help="frames to render")] = 4,
    as_json: JsonOpt = False,
) -> None:
    """The main job on a simulated rig. Today: render the stage, write previews and ground truth, report."""
    from rig.config import load_rig_config
    from rig.sim.build import build_world
    from rig.sim.preview import write_preview

    rig = load_rig_config(config)
    world = build_world(rig, base_dir=config.parent)
    fps = rig.trigger_box.rate_hz if rig.trigger_box else rig.cameras[0].fps
    t0 = time.perf_counter()
    sheets = write_preview(world, out / "preview", frames, fps, start_s=0.0)
    elapsed = time.perf_counter() - t0
    report = {
        "rig": rig.name,
        "stages": {
            "render": {"frames": frames, "seconds": round(elapsed, 2), "sheets": [str(s) for s in sheets]}
        },
        "not_yet": ["calibrate", "record", "reconstruct"],
        "objects": [o.name for o in world.objects],
    }
    (out / "report.json").write_text(json.dumps(report, indent=2))
    if as_json:
        print(json.dumps(report, indent=2))
        return
    table = Table(title=f"rig demo: {rig.name}")
    table.add_column("stage")
    table.add_column("result")
    table.add_row("simulated world", ", ".join(o.name for o in world.objects))
    table.add_row("render", f"{frames} frame sets x {len(world.cameras)} cameras in {elapsed:.1f} s")
    table.add_row("previews", f"{out / 'preview'}/sheet_*.png")
    table.add_row("ground truth", f"{out / 'preview' / 'gt'}/")
    table.add_row("calibrate / record / reconstruct", "not built yet (issues 3-8)")
    console.print(table)
    console.print(f"report: {out / 'report.json'}")


def main() -> None:
    """Console entry point: user errors are one red line and exit 2; bugs keep their traceback and a log path."""
    from calibration.errors import CalibrationError

    try:
        code = app(standalone_mode=False)
    except (RigError, CalibrationError) as e:
        err_console.print(f"[red]error:[/] {escape(str(e))}")
        sys.exit(2)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except (typer.Abort, KeyboardInterrupt):
        err_console.print("aborted")
        sys.exit(130)
    except typer.TyperException as e:  # usage errors (bad option values...): click's own message
        show = getattr(e, "show", None)
        if callable(show):
            show()
        else:
            err_console.print(f"[red]error:[/] {escape(str(e))}")
        sys.exit(int(getattr(e, "exit_code", 2)))
    except Exception:  # a bug: keep the traceback, and say where the log is
        log.exception("unhandled error")
        traceback.print_exc()
        err_console.print(f"[red]internal error[/] (a bug): details in {log_file()}")
        sys.exit(70)
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
