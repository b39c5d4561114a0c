"""`rig calibrate wizard|check|list|restore|install|cancel`: the daemon's calibration sessions from a terminal.

The wizard starts a session on the daemon (the rig must be streaming), shows every camera's coverage, the camera
pairs and the instructions live (rich), solves when coverage is enough, shows the key figures and asks whether to
install the calibration. ``--accept`` installs a good solve without asking (scripts), ``--json`` prints the final
session state. Ctrl-C cancels the session: nothing is installed.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console, Group
from rich.live import Live
from rich.markup import escape
from rich.table import Table
from rich.text import Text

from rig.errors import RigError

console = Console()

EXIT_DRIFT = 4  # `rig calibrate check`: a camera moved

UrlOpt = Annotated[
    str | None, typer.Option("--url", envvar="RIG_URL", help="daemon URL (default: from the state dir)")
]
StateOpt = Annotated[
    Path | None,
    typer.Option("--state-dir", envvar="RIG_STATE_DIR", help="daemon state directory (token, address)"),
]
JsonOpt = Annotated[bool, typer.Option("--json", help="print machine-readable JSON")]


def _client(url: str | None, state_dir: Path | None, timeout_s: float = 20.0) -> Any:
    from rig.client import DaemonClient

    return DaemonClient(url, state_dir, timeout_s=timeout_s)


def _target_arg(target: str | None) -> str | dict[str, Any] | None:
    """``--target``: a file is read here and its definition sent (the daemon opens no file a request names); a
    name is sent as it is (one of the daemon's configs/targets/)."""
    if target is None or not Path(target).is_file():
        return target
    from rig.configio import read_yaml

    data = read_yaml(Path(target))
    if not isinstance(data, dict):
        raise RigError(f"{target} does not hold a target definition (a YAML mapping)")
    return data


def _bar(fraction: float, width: int = 20) -> str:
    n = round(max(0.0, min(1.0, fraction)) * width)
    return "█" * n + "·" * (width - n)


def render_session(s: dict[str, Any]) -> Group:
    """The session as rich renderables: state line, per-camera table, pairs, instructions."""
    cov = s.get("coverage") or {}
    head = Text.from_markup(
        f"[bold]calibration {escape(s['id'])}[/] ({s['mode']}) - [bold]{s['state']}[/]"
        f"  views {cov.get('counts', {}).get('accepted', 0)} kept of {cov.get('counts', {}).get('offered', 0)}"
        f"  overall {_bar(float(cov.get('fraction', 0.0)), 12)} {100 * float(cov.get('fraction', 0.0)):.0f}%"
    )
    t = Table(box=None, pad_edge=False)
    for col in ("camera", "progress", "views", "corners now", "missing"):
        t.add_column(col)
    for cid, c in (cov.get("cameras") or {}).items():
        seen = (s.get("last_seen") or {}).get(cid, {})
        t.add_row(
            cid,
            f"{_bar(float(c['fraction']))} {100 * float(c['fraction']):3.0f}%",
            str(c["n_views"]),
            str(seen.get("corners", "-")),
            escape("; ".join(c.get("missing", [])) or "enough"),
        )
    parts: list[Any] = [head, t]
    pairs = [p for p in cov.get("pairs", []) if p.get("required")]
    if pairs:
        parts.append(
            Text(
                "pairs: "
                + "  ".join(f"{p['a']}-{p['b']} {p['shared_views']}/{p['required']}" for p in pairs[:12])
            )
        )
    for line in s.get("instructions", [])[:6]:
        parts.append(Text.from_markup(f"[yellow]>[/] {escape(line)}"))
    if s.get("message"):
        parts.append(Text(str(s["message"])))
    return Group(*parts)


def print_result(s: dict[str, Any]) -> None:
    r = s.get("result") or {}
    if "error" in r:
        console.print(f"[red]solve failed:[/] {escape(str(r['error']))}")
        return
    console.print(
        f"solved from {r.get('views')} views in {r.get('solve_s')} s: RMS {r.get('rms_px', float('nan')):.3f} px, "
        f"board distances median {r.get('board_distance_median_mm', float('nan')):.2f} mm"
    )
    for cid, v in (r.get("per_camera_rms_px") or {}).items():
        console.print(f"  {cid}: RMS {v:.3f} px")
    gt = r.get("ground_truth")
    if gt:
        console.print(
            f"  against the simulator's truth: median rotation {gt['median_rotation_error_deg']:.3f} deg, "
            f"translation {gt['median_translation_error_mm']:.2f} mm"
        )
    for w in r.get("warnings", []):
        console.print(f"  [yellow]warning:[/] {escape(w)}")


def register(cal_app: typer.Typer) -> None:
    """Adds the session commands to ``rig calibrate``."""

    @cal_app.command("wizard")
    def wizard_cmd(
        mode: Annotated[
            str, typer.Option("--mode", help="full | intrinsics (one camera) | extrinsics (intrinsics kept)")
        ] = "full",
        camera: Annotated[
            list[str] | None, typer.Option("--camera", "-c", help="camera(s) to calibrate (default: all)")
        ] = None,
        target: Annotated[
            str | None, typer.Option("--target", help="target name (configs/targets/) or YAML file")
        ] = None,
        rate: Annotated[float, typer.Option("--rate", help="sync sets examined per second")] = 3.0,
        accept: Annotated[
            bool, typer.Option("--accept", help="install a solve without warnings without asking")
        ] = False,
        timeout: Annotated[
            float, typer.Option("--timeout", help="give up (cancel) after this many seconds of collecting")
        ] = 1800.0,
        attach: Annotated[
            bool, typer.Option("--attach", help="follow the session already running (e.g. from the web page)")
        ] = False,
        url: UrlOpt = None,
        state_dir: StateOpt = None,
        as_json: JsonOpt = False,
    ) -> None:
        """Guided calibration: collect views until coverage is enough, solve, install."""
        if mode not in ("full", "intrinsics", "extrinsics"):
            raise RigError(
                f"--mode {mode!r}: use full, intrinsics or extrinsics (`rig calibrate check` checks)"
            )
        client = _client(url, state_dir, timeout_s=60.0)
        if attach:
            s = client.get("/api/calibration/session")
        else:
            body = {"mode": mode, "cameras": camera or None, "target": _target_arg(target), "rate_hz": rate}
            s = client.post("/api/calibration/session", body)
        deadline = time.monotonic() + timeout
        try:
            with Live(render_session(s), console=console, refresh_per_second=4, transient=as_json) as live:
                while s["state"] in ("collecting", "solving"):
                    if s["state"] == "collecting" and (s.get("coverage") or {}).get("enough"):
                        s = client.post("/api/calibration/session/solve")
                    elif time.monotonic() > deadline:
                        if attach:  # someone else's session: stop following it, leave it running
                            raise RigError(f"stopped following session {s['id']} after {timeout:.0f} s")
                        client.post("/api/calibration/session/cancel")
                        raise RigError(
                            f"coverage was not enough after {timeout:.0f} s: session cancelled, nothing "
                            f"installed. Last instructions: {'; '.join(s.get('instructions', [])[:3])}"
                        )
                    time.sleep(0.5)
                    s = client.get("/api/calibration/session")
                    live.update(render_session(s))
        except KeyboardInterrupt:
            client.post("/api/calibration/session/cancel")
            console.print("cancelled: nothing installed")
            raise typer.Exit(130) from None
        if not as_json:
            print_result(s)
        if s["state"] == "solved":
            good = bool((s.get("result") or {}).get("good"))
            if accept and not good:
                console.print("[yellow]not installed:[/] the solve has warnings; review, then accept on the "
                              "web page or run the wizard again")  # fmt: skip
            elif accept or (sys.stdin.isatty() and typer.confirm("install this calibration?", default=good)):
                s = client.post("/api/calibration/session/accept")
                if not as_json:
                    console.print(f"[green]{escape(s.get('message', ''))}[/]")
        if as_json:
            print(json.dumps(s, indent=2))
        if s["state"] in ("failed", "cancelled"):
            if s["state"] == "cancelled" and not as_json:
                console.print("the session was cancelled (here or by another client): nothing installed")
            raise typer.Exit(1)

    @cal_app.command("check")
    def check_cmd(
        target: Annotated[
            str | None, typer.Option("--target", help="target name (configs/targets/) or YAML file")
        ] = None,
        rate: Annotated[float, typer.Option("--rate", help="sync sets examined per second")] = 3.0,
        timeout: Annotated[float, typer.Option("--timeout", help="seconds to wait for enough views")] = 120.0,
        url: UrlOpt = None,
        state_dir: StateOpt = None,
        as_json: JsonOpt = False,
    ) -> None:
        """Measure the current calibration with a board in view; exit code 4 when a camera has drifted."""
        client = _client(url, state_dir, timeout_s=60.0)
        s = client.post(
            "/api/calibration/session", {"mode": "check", "target": _target_arg(target), "rate_hz": rate}
        )
        deadline = time.monotonic() + timeout
        while s["state"] == "collecting":
            if time.monotonic() > deadline:
                client.post("/api/calibration/session/cancel")
                raise RigError(
                    f"only {s.get('check_views', 0)} views seen by two or more cameras in {timeout:.0f} s: hold "
                    "the board where several cameras see it"
                )
            time.sleep(0.5)
            s = client.get("/api/calibration/session")
        chk = s.get("check") or {}
        if as_json:
            print(json.dumps(s, indent=2))
        else:
            console.print(escape(str(chk.get("verdict", s.get("message", "")))))
            for cid, c in (chk.get("cameras") or {}).items():
                flag = "[red]DRIFTED[/]" if c.get("drifted") else "ok"
                console.print(f"  {cid}: RMS {c['rms_px']:.3f} px, p95 {c['p95_px']:.3f} px ({flag})")
        if chk.get("drifted"):
            raise typer.Exit(EXIT_DRIFT)

    @cal_app.command("list")
    def list_cmd(url: UrlOpt = None, state_dir: StateOpt = None, as_json: JsonOpt = False) -> None:
        """The rig's calibrations (the current one marked)."""
        data = _client(url, state_dir).get("/api/calibration")
        if as_json:
            print(json.dumps(data, indent=2))
            return
        if not data["versions"]:
            console.print("the rig has no calibration yet: `rig calibrate wizard`")
        for v in data["versions"]:
            mark = "*" if v.get("current") else " "
            rms = v.get("rms_px")
            console.print(
                f"{mark} {v['id']}  {v.get('created', '?')}  RMS {rms if rms is None else round(rms, 3)} px"
            )

    @cal_app.command("restore")
    def restore_cmd(
        cal_id: Annotated[str, typer.Argument(help="calibration id, e.g. cal-0002")],
        url: UrlOpt = None,
        state_dir: StateOpt = None,
        as_json: JsonOpt = False,
    ) -> None:
        """Make an earlier calibration the rig's current one."""
        data = _client(url, state_dir).post("/api/calibration/restore", {"id": cal_id})
        if as_json:
            print(json.dumps(data, indent=2))
        else:
            console.print(f"current calibration: {escape(data['current']['id'])}")

    @cal_app.command("install")
    def install_cmd(
        path: Annotated[Path, typer.Argument(help="calibration YAML from `rig calibrate solve`")],
        url: UrlOpt = None,
        state_dir: StateOpt = None,
        as_json: JsonOpt = False,
    ) -> None:
        """Install a calibration solved elsewhere as the rig's current one."""
        if not path.is_file():
            raise RigError(f"{path} is not a file: give the YAML written by `rig calibrate solve --out`")
        data = _client(url, state_dir).post(
            "/api/calibration/install", {"yaml": path.read_text(), "source": str(path)}
        )
        if as_json:
            print(json.dumps(data, indent=2))
        else:
            console.print(f"installed as {escape(data['id'])}")

    @cal_app.command("cancel")
    def cancel_cmd(url: UrlOpt = None, state_dir: StateOpt = None) -> None:
        """End the calibration session; nothing is installed."""
        s = _client(url, state_dir).post("/api/calibration/session/cancel")
        console.print(escape(str(s.get("message", "cancelled"))))
