"""The operator's command line: ``rig``. Entry points print and exit; libraries raise."""

from __future__ import annotations

import json
import logging
import os
import sys
import time
import traceback
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from rig.errors import RigError

if TYPE_CHECKING:
    from rig.client import DaemonClient

app = typer.Typer(no_args_is_help=True, add_completion=False, help="rigcap: multi-camera RGB-D capture rig.")
sim_app = typer.Typer(no_args_is_help=True, help="The simulated world: preview the stage, render takes.")
config_app = typer.Typer(no_args_is_help=True, help="Check configuration files.")
stream_app = typer.Typer(no_args_is_help=True, help="Start and stop streaming on the daemon.")
record_app = typer.Typer(no_args_is_help=True, help="Record takes on the daemon (the rig must be streaming).")
takes_app = typer.Typer(
    no_args_is_help=True, help="Takes on disk: list, show, verify, recover, import, export."
)
app.add_typer(takes_app, name="takes")
app.add_typer(sim_app, name="sim")
app.add_typer(config_app, name="config")
app.add_typer(stream_app, name="stream")
app.add_typer(record_app, name="record")

console = Console()
err_console = Console(stderr=True, soft_wrap=True)  # error lines unbroken: paths in them stay copyable
log = logging.getLogger("rig")

REPO_CONFIGS = Path(__file__).resolve().parents[1] / "configs"
DEFAULT_RIG = REPO_CONFIGS / "rigs" / "sim-4cam.yaml"

ConfigOpt = Annotated[Path, typer.Option("--config", "-c", help="rig config YAML")]
JsonOpt = Annotated[bool, typer.Option("--json", help="print machine-readable JSON")]
UrlOpt = Annotated[
    str | None, typer.Option("--url", envvar="RIG_URL", help="daemon URL (default: from the state dir)")
]
StateOpt = Annotated[
    Path | None,
    typer.Option("--state-dir", envvar="RIG_STATE_DIR", help="daemon state directory (token, address)"),
]


def log_file() -> Path:
    base = Path(os.environ.get("XDG_STATE_HOME", Path.home() / ".local" / "state")) / "rigcap"
    return base / "rig.log"


def _verdict(stage: dict[str, Any]) -> str:
    """A demo stage's verify result in a few words: verified (with its notes, e.g. incomplete sync sets)."""
    if not stage["verified"]:
        return "PROBLEMS: " + "; ".join(stage["problems"])
    notes = stage.get("notes") or []
    return "verified" + (" (" + "; ".join(notes) + ")" if notes else "")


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
    frames: Annotated[int, typer.Option(min=1, max=1000, help="frames of the stage to render")] = 2,
    stream_seconds: Annotated[float, typer.Option(min=1, max=3600, help="how long to stream")] = 5.0,
    take_frames: Annotated[
        int, typer.Option(min=1, max=1000, help="sync sets of the simulated subject take to reconstruct")
    ] = 6,
    calib_frames: Annotated[
        int, typer.Option(min=8, max=2000, help="sync sets of the simulated calibration take")
    ] = 40,
    as_json: JsonOpt = False,
) -> None:
    """The main job on a simulated rig: render the stage, run the daemon, stream hardware-synced, report."""
    from rig.config import load_rig_config
    from rig.demo import run_demo

    rig = load_rig_config(config)
    report = run_demo(
        rig,
        config,
        out,
        frames,
        stream_seconds,
        take_frames=take_frames,
        calib_frames=calib_frames,
        progress=lambda m: err_console.print(f"[dim]demo:[/] {m}"),
    )
    if as_json:
        print(json.dumps(report, indent=2))
        return
    render, stream = report["stages"]["render"], report["stages"]["stream"]
    sync, box = stream["sync"], stream["trigger_box"] or {}
    table = Table(title=f"rig demo: {rig.name}")
    table.add_column("stage")
    table.add_column("result")
    table.add_row("simulated world", ", ".join(render["objects"]))
    table.add_row(
        "render", f"{render['frames']} frame sets x {len(render['cameras'])} cameras in {render['seconds']} s"
    )
    table.add_row("previews + ground truth", f"{out / 'preview'}/sheet_*.png, {render['ground_truth']}/")
    fps = ", ".join(f"{k} {v['fps']:.1f} fps ({v['drops']} drops)" for k, v in stream["cameras"].items())
    table.add_row("daemon stream", fps)
    table.add_row(
        "hardware sync",
        f"{sync['mode']}: {sync['complete_sets']} complete sets, spread p50 {sync['spread_us_p50'] or 0:.1f} us, "
        f"p95 {sync['spread_us_p95'] or 0:.1f} us; trigger box clock residual {box.get('clock_residual_us')} us",
    )
    table.add_row("live preview", stream["live_preview"])
    rec = report["stages"]["record"]
    table.add_row(
        "recorded take (daemon)",
        f"{rec['take']}: {rec['seconds']:.0f} s, frames {rec['frames']}, {rec['drops']} drops, "
        f"{rec['sync_sets']} sync sets ({rec['complete_sync_sets']} complete; spread max "
        f"{rec['sync_spread_max_us']} us), {_verdict(rec)}",
    )
    take = report["stages"]["sim_take"]
    table.add_row(
        "simulated take",
        f"{take['take']}: {sum(take['frames'].values())} frames, {take['sync_sets']} sync sets "
        f"({take['complete_sync_sets']} complete), {_verdict(take)}",
    )
    cal = report["stages"].get("calibrate")
    if cal is not None:
        table.add_row(
            "calibration",
            f"{cal['sync_sets']} sync sets: median camera error {cal['median_rotation_error_deg']} deg, "
            f"{cal['median_translation_error_mm']} mm vs truth; reprojection RMS <= {cal['rms_px_max']} px "
            f"-> {cal['calibration']}",
        )
    from rig.demo import METHOD_NAMES

    for key, rec3d in report["stages"].items():
        if not key.startswith("reconstruct"):
            continue
        table.add_row(
            f"reconstruction: {METHOD_NAMES[rec3d['method']]}",
            f"{rec3d['frames']} frames in {rec3d['seconds']} s ({rec3d['calibration']} calibration): "
            f"Chamfer {rec3d['chamfer_cm']} cm (accuracy {rec3d['accuracy_cm']}, completeness "
            f"{rec3d['completeness_cm']}), F@1cm {rec3d['fscore@1cm']}"
            + (f", flicker {rec3d['flicker_mm']} mm" if rec3d.get("flicker_mm") is not None else "")
            + (
                f" ({rec3d['chamfer_vs_per_frame']}x / {rec3d.get('flicker_vs_per_frame')}x per-frame)"
                if "chamfer_vs_per_frame" in rec3d
                else ""
            )
            + f" -> {rec3d['job']}",
        )
    if report.get("not_yet"):
        table.add_row(" / ".join(report["not_yet"]), "not in the demo yet")
    console.print(table)
    console.print(f"report: {out / 'report.json'}")


@sim_app.command("take")
def sim_take(
    config: ConfigOpt = DEFAULT_RIG,
    scenario: Annotated[
        str, typer.Option(help="subject (the configured people) or calibration (a carried board)")
    ] = ("subject"),
    frames: Annotated[int, typer.Option(min=1, max=100000, help="triggers to render")] = 30,
    out: Annotated[Path, typer.Option(help="takes folder")] = Path("takes"),
    take: Annotated[
        str | None, typer.Option("--take", help="take name (default: sim-<scenario>-<time>)")
    ] = None,
    target: Annotated[
        str | None,
        typer.Option(
            help="calibration scenario: the board's target, a configs/targets/ NAME or a YAML FILE "
            "(default: aprilgrid-6x6)"
        ),
    ] = None,
    as_json: JsonOpt = False,
) -> None:
    """Write a take straight from the simulated world (with ground truth in gt/), faster than real time."""
    from rig.config import load_rig_config
    from rig.sim.simtake import write_sim_take

    if scenario not in ("subject", "calibration"):
        raise typer.BadParameter(f"scenario must be subject or calibration, got {scenario!r}")
    if target is not None and scenario != "calibration":
        raise typer.BadParameter("--target sets the carried board: use it with --scenario calibration")
    rig = load_rig_config(config)
    name = take or f"sim-{scenario}-{time.strftime('%Y%m%d-%H%M%S')}"
    t0 = time.perf_counter()
    manifest = write_sim_take(rig, out, name, scenario, frames, base_dir=config.parent,  # type: ignore[arg-type]
                              target=target or "aprilgrid-6x6")  # fmt: skip
    elapsed = time.perf_counter() - t0
    if as_json:
        print(json.dumps({"take": str(out / name), "seconds": round(elapsed, 2), **manifest.model_dump(mode="json")},
                         indent=2, default=str))  # fmt: skip
    else:
        console.print(f"wrote {out / name}: {sum(manifest.frame_counts.values())} frames from "
                      f"{len(manifest.cameras)} cameras in {elapsed:.1f} s")  # fmt: skip


@takes_app.command("list")
def takes_list(
    folder: Annotated[Path, typer.Argument(help="takes folder")] = Path("takes"), as_json: JsonOpt = False
) -> None:
    """The takes in a folder, with status and frame counts."""
    from capture.errors import TakeFormatError
    from capture.manifest import read_manifest

    rows = []
    for d in sorted(p for p in folder.iterdir() if p.is_dir()) if folder.is_dir() else []:
        try:
            m = read_manifest(d)
            rows.append({"take": d.name, "status": m.status, "cameras": len(m.cameras),
                         "frames": sum(m.frame_counts.values()), "drops": m.drops.count, "created": str(m.created)})  # fmt: skip
        except TakeFormatError as e:
            rows.append({"take": d.name, "status": f"unreadable: {e}"})
    if as_json:
        print(json.dumps(rows, indent=2))
        return
    table = Table(title=f"takes in {folder}")
    for col in ("take", "status", "cameras", "frames", "drops", "created"):
        table.add_column(col)
    for r in rows:
        table.add_row(
            *(escape(str(r.get(c, ""))) for c in ("take", "status", "cameras", "frames", "drops", "created"))
        )
    console.print(table)


@takes_app.command("show")
def takes_show(take: Annotated[Path, typer.Argument(help="take folder")], as_json: JsonOpt = False) -> None:
    """A take's manifest."""
    from capture.manifest import read_manifest

    m = read_manifest(take)
    data = m.model_dump(mode="json")
    data.pop("rig_config", None)
    print(json.dumps(data, indent=2)) if as_json else console.print_json(json.dumps(data))


@takes_app.command("verify")
def takes_verify(take: Annotated[Path, typer.Argument(help="take folder")], as_json: JsonOpt = False) -> None:
    """Check a take: index, counts against the manifest, drops, sync spread, decodability."""
    from dataclasses import asdict

    from capture.verify import verify

    report = verify(take)
    if as_json:
        print(json.dumps(asdict(report), indent=2, default=str))
    else:
        colour = "green" if report.ok else "red"
        console.print(f"[{colour}]{'ok' if report.ok else 'problems'}[/] {take}: {report.sync_sets} sync sets, "
                      f"{report.drops} drops")  # fmt: skip
        for p in report.problems:
            console.print(f"  - {escape(p)}")
        for n in report.notes:
            console.print(f"  [dim]note: {escape(n)}[/]")
    raise typer.Exit(0 if report.ok else 1)


@takes_app.command("recover")
def takes_recover(
    take: Annotated[Path, typer.Argument(help="take folder")],
    discard_originals: Annotated[
        bool,
        typer.Option(help="delete the files recover replaces instead of keeping them in <take>/originals/"),
    ] = False,
    as_json: JsonOpt = False,
) -> None:
    """Rebuild what a crash or damage left (summaries, index, manifest), keep every intact frame, and report
    exactly what was lost. Replaced files are kept in <take>/originals/ unless --discard-originals."""
    from dataclasses import asdict

    from capture.recover import recover

    report = recover(take, discard_originals=discard_originals)
    if as_json:
        print(json.dumps(asdict(report), indent=2, default=str))
        return
    if report.nothing_to_do:
        console.print(f"[green]nothing to recover[/] {take}: the take is complete and every file is intact")
        return
    console.print(
        f"recovered {take}: {report.frames_kept} frames kept, {report.frames_lost} unreadable in the files, "
        f"{report.gaps_added} frames recorded as lost (gaps)"
    )
    for cam, r in report.cameras.items():
        line = f"  {cam}: {r.frames_kept} kept, {r.frames_lost} lost in the file"
        if r.messages_discarded:
            line += f", {r.messages_discarded} messages of partial frames discarded"
        if r.damaged_bytes:
            line += f", {r.damaged_bytes} bytes unreadable"
        console.print(escape(line))
        for d in r.damage:
            console.print(f"    [dim]{escape(d)}[/]")
    kept = [o for r in report.cameras.values() for o in r.originals]
    if kept:
        console.print(
            f"  the replaced originals are kept in {escape(str(Path(take) / 'originals'))}/ ({len(kept)} files): "
            "delete the folder once `rig takes verify` and the take look right"
        )


# -- the daemon and its clients ------------------------------------------------------------------------------
@app.command("daemon")
def daemon_cmd(
    config: ConfigOpt = DEFAULT_RIG,
    state_dir: StateOpt = None,
    host: Annotated[
        str | None, typer.Option(help="listen address (default: the config's, 127.0.0.1)")
    ] = None,
    port: Annotated[
        int | None, typer.Option(help="TCP port (0 = any free port; default: the config's)")
    ] = None,
    sim_clip_frames: Annotated[
        int, typer.Option(min=1, max=600, help="frames pre-rendered per simulated camera")
    ] = 8,
    takes_dir: Annotated[
        Path | None,
        typer.Option("--takes-dir", help="where takes go (default: the config's storage.takes_dir)"),
    ] = None,
) -> None:
    """Run the rig daemon in the foreground (SIGTERM or Ctrl-C stops it cleanly)."""
    from rig.client import default_state_dir
    from rig.config import load_rig_config
    from rig.daemon.main import run_daemon

    rig = load_rig_config(config)
    if takes_dir is not None:
        rig = rig.model_copy(
            update={"storage": rig.storage.model_copy(update={"takes_dir": takes_dir.resolve()})}
        )
    run_daemon(
        rig,
        state_dir or default_state_dir(),
        host=host,
        port=port,
        clip_frames=sim_clip_frames,
        base_dir=config.parent,
    )


def _client(url: str | None, state_dir: Path | None, timeout_s: float = 10.0) -> DaemonClient:
    from rig.client import DaemonClient

    return DaemonClient(url, state_dir, timeout_s=timeout_s)


def _print_status(status: dict[str, object]) -> None:
    cams = status.get("cameras", {})
    table = Table(title=f"{status.get('rig')}: {status.get('state')}")
    for col in ("camera", "kind", "status", "fps", "frames", "drops", "restarts", "last error"):
        table.add_column(col)
    assert isinstance(cams, dict)
    for cam_id, c in cams.items():
        state = str(c.get("status", ""))
        preparing = c.get("preparing")
        if isinstance(preparing, dict):  # a starting camera: what it is doing (a first start takes minutes)
            state += f": {preparing.get('message')} ({preparing.get('elapsed_s', 0):.0f} s)"
        table.add_row(
            cam_id,
            str(c.get("kind", "")),
            escape(state),
            f"{c.get('fps', 0):.1f}",
            str(c.get("frames", 0)),
            str(c.get("sequence_gaps", 0)),
            str(c.get("restarts", 0)),
            escape(str(c.get("last_error") or "")),
        )
    console.print(table)
    rec = status.get("recording")
    if isinstance(rec, dict):
        console.print(
            f"recording [bold]{escape(str(rec['take']))}[/] for {rec['elapsed_s']:.1f} s"
            + (f" of {rec['duration_s']:.0f} s" if rec.get("duration_s") else "")
            + f" -> {escape(str(rec['path']))}"
        )


@record_app.command("start")
def record_start(
    take: Annotated[str, typer.Option("--take", "-t", help="take name (letters, digits, . _ -)")],
    duration: Annotated[
        float | None, typer.Option("--duration", "-d", help="seconds; the take stops by itself")
    ] = None,
    notes: Annotated[str, typer.Option("--notes", help="free-form notes stored in the take")] = "",
    wait: Annotated[
        bool, typer.Option("--wait", help="with --duration: wait until the take is committed, then show it")
    ] = False,
    url: UrlOpt = None,
    state_dir: StateOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Start recording a take on every camera."""
    if wait and duration is None:
        raise RigError("--wait needs --duration (otherwise the take runs until `rig record stop`)")
    client = _client(url, state_dir, timeout_s=60.0)
    body: dict[str, object] = {"take": take, "notes": notes}
    if duration is not None:
        body["duration_s"] = duration
    result = client.post("/api/record/start", body)
    if wait:
        while result.get("state") == "recording" or (result.get("recording") or {}).get("take") == take:
            time.sleep(0.5)
            result = client.get("/api/status")
        _show_last_take(result.get("last_take") or {}, as_json)
        return
    if as_json:
        print(json.dumps(result.get("recording"), indent=2))
    else:
        rec = result.get("recording") or {}
        console.print(f"recording [bold]{escape(take)}[/] -> {escape(str(rec.get('path')))}")


@record_app.command("stop")
def record_stop(url: UrlOpt = None, state_dir: StateOpt = None, as_json: JsonOpt = False) -> None:
    """Stop the take: every camera drains, the files and the manifest are committed."""
    result = _client(url, state_dir, timeout_s=120.0).post("/api/record/stop")
    _show_last_take(result.get("last_take") or {}, as_json)


def _show_last_take(last: dict[str, Any], as_json: bool) -> None:
    """What the last take committed; a commit that failed says so and what to do, and exits 1."""
    failed = last.get("status") == "commit_failed"
    if as_json:
        print(json.dumps(last, indent=2))
    elif failed:
        err_console.print(f"[red]take {escape(str(last.get('take')))} was NOT committed[/]: "
                          f"{escape(str(last.get('error')))}")  # fmt: skip
    else:
        sets = last.get("sync_sets") or {}
        console.print(f"take {escape(str(last.get('take')))} committed ({last.get('reason')}): "
                      f"frames {last.get('frames')}, drops {last.get('drops')}, sync sets "
                      f"{sets.get('complete_sets')}/{sets.get('expected_sets')} complete "
                      f"-> {escape(str(last.get('path')))}")  # fmt: skip
        for cam, err in (last.get("errors") or {}).items():
            console.print(f"  [red]{escape(str(cam))}: {escape(str(err))}[/]")
    if failed:
        raise typer.Exit(1)


@app.command()
def status(url: UrlOpt = None, state_dir: StateOpt = None, as_json: JsonOpt = False) -> None:
    """The daemon's state and every camera's condition."""
    result = _client(url, state_dir).get("/api/status")
    if as_json:
        print(json.dumps(result, indent=2))
    else:
        _print_status(result)


@app.command()
def devices(url: UrlOpt = None, state_dir: StateOpt = None, as_json: JsonOpt = False) -> None:
    """Devices every backend can see (OAKs over USB and PoE, simulated cameras)."""
    result = _client(url, state_dir).get("/api/devices")
    if as_json:
        print(json.dumps(result, indent=2))
        return
    table = Table(title="devices")
    for col in ("backend", "device id", "name", "connection", "state"):
        table.add_column(col)
    for backend, info in result.items():
        if "error" in info:
            table.add_row(backend, "-", escape(info["error"]), "", "unavailable")
        for d in info.get("devices", []):
            table.add_row(backend, d["device_id"], d["name"], d["connection"], d["state"])
    console.print(table)


@stream_app.command("start")
def stream_start(url: UrlOpt = None, state_dir: StateOpt = None, as_json: JsonOpt = False) -> None:
    """Start streaming every camera."""
    result = _client(url, state_dir).post("/api/stream/start")
    print(json.dumps(result, indent=2)) if as_json else console.print(f"state: {result['state']}")


@stream_app.command("stop")
def stream_stop(url: UrlOpt = None, state_dir: StateOpt = None, as_json: JsonOpt = False) -> None:
    """Stop streaming."""
    result = _client(url, state_dir).post("/api/stream/stop")
    print(json.dumps(result, indent=2)) if as_json else console.print(f"state: {result['state']}")


@app.command()
def preview(
    camera: Annotated[str, typer.Argument(help="camera id, e.g. cam0")],
    out: Annotated[Path, typer.Option("--out", "-o", help="JPEG file to write")] = Path("preview.jpg"),
    url: UrlOpt = None,
    state_dir: StateOpt = None,
) -> None:
    """Save the latest colour frame of one camera as JPEG."""
    response = _client(url, state_dir).request("GET", f"/api/cameras/{camera}/preview.jpg")
    out.write_bytes(response.content)
    console.print(f"{camera} -> {out} ({len(response.content)} bytes)")


@app.command()
def events(
    url: UrlOpt = None,
    state_dir: StateOpt = None,
    as_json: JsonOpt = False,
    count: Annotated[int, typer.Option(help="stop after this many events (0 = follow forever)")] = 0,
    stats: Annotated[bool, typer.Option(help="include the periodic per-camera stats events")] = False,
    history: Annotated[bool, typer.Option(help="start with the events the daemon still remembers")] = False,
) -> None:
    """Follow the daemon's event stream: state changes, alarms, camera stats."""
    seen = 0
    for event in _client(url, state_dir).events(since=0 if history else None):
        if event["kind"] == "stats" and not stats:
            continue
        if as_json:
            print(json.dumps(event), flush=True)
        else:
            rest = {k: v for k, v in event.items() if k not in ("seq", "time", "kind")}
            stamp = time.strftime("%H:%M:%S", time.localtime(event["time"]))
            style = "red" if event["kind"] in ("alarm", "camera_crashed", "camera_hung") else "cyan"
            console.print(f"{stamp} [{style}]{event['kind']}[/] {escape(json.dumps(rest))}")
        seen += 1
        if count and seen >= count:
            return


@app.command()
def doctor(
    config: ConfigOpt = DEFAULT_RIG,
    takes_dir: Annotated[Path | None, typer.Option(help="where takes go (default: the config's)")] = None,
    as_json: JsonOpt = False,
) -> None:
    """Check this machine for capture: USB permissions and udev rules, libusb, disk space and speed, trigger box,
    clock sync, depthai."""
    from rig.config import load_rig_config
    from rig.doctor import run_checks

    rig = load_rig_config(config)
    checks = run_checks(rig, takes_dir)
    failed = [c for c in checks if c["status"] == "fail"]
    if as_json:
        print(json.dumps(checks, indent=2))
    else:
        table = Table(title="rig doctor")
        for col in ("check", "status", "detail"):
            table.add_column(col)
        colours = {"ok": "green", "warn": "yellow", "fail": "red", "skip": "dim"}
        for c in checks:
            table.add_row(c["name"], f"[{colours[c['status']]}]{c['status']}[/]", escape(c["detail"]))
        console.print(table)
    raise typer.Exit(1 if failed else 0)


def main() -> None:
    """Console entry point: user errors are one red line and exit 2; bugs keep their traceback and a log path."""
    from calibration.errors import CalibrationError
    from capture.errors import TakeFormatError
    from reconstruct.errors import ReconstructError

    try:
        code = app(standalone_mode=False)
    except RigError as e:
        err_console.print(f"[red]error:[/] {escape(str(e))}")
        sys.exit(int(getattr(e, "exit_code", 2)))
    except (CalibrationError, TakeFormatError, ReconstructError) as e:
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


def _register_command_groups() -> None:
    """Command groups that live in their own modules (each adds its commands to ``app`` or a sub-app)."""
    from rig import cli_calibrate, cli_io, cli_pifu, cli_reconstruct, cli_web

    cli_io.register(takes_app)
    cli_calibrate.register(app)
    cli_reconstruct.register(app)
    cli_web.register(app)
    app.add_typer(cli_pifu.pifu_app, name="pifu")


_register_command_groups()


if __name__ == "__main__":
    main()
