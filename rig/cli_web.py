"""`rig web` (registered by :mod:`rig.cli`): prints the rig page's login link, as Jupyter does. See docs/web.md."""

from __future__ import annotations

import json
import os
import webbrowser
from pathlib import Path
from typing import Annotated

import httpx
import typer
from rich.console import Console
from rich.markup import escape

console = Console()


def register(app: typer.Typer) -> None:
    """Adds ``rig web`` to the top-level app."""

    @app.command("web")
    def web(
        open_browser: Annotated[
            bool, typer.Option("--open", help="also open the link in this machine's web browser")
        ] = False,
        host: Annotated[
            str | None,
            typer.Option(
                "--host", help="address a tablet reaches this machine by (default: the daemon's own)"
            ),
        ] = None,
        url: Annotated[
            str | None,
            typer.Option("--url", envvar="RIG_URL", help="daemon URL (default: from the state dir)"),
        ] = None,
        state_dir: Annotated[
            Path | None,
            typer.Option(
                "--state-dir", envvar="RIG_STATE_DIR", help="daemon state directory (token, address)"
            ),
        ] = None,
        as_json: Annotated[bool, typer.Option("--json", help="print machine-readable JSON")] = False,
    ) -> None:
        """Print the login link of the daemon's rig page (http://HOST:PORT/?token=...)."""
        from rig.client import EXIT_AUTH, EXIT_UNREACHABLE, ClientError, default_state_dir
        from rig.daemon.statedir import TOKEN_FILE, read_address
        from rig.web import login_link

        folder = (state_dir or default_state_dir()).expanduser()
        daemon_url = (url or str(read_address(folder).get("url") or "")).rstrip("/")
        if not daemon_url:
            raise ClientError(
                f"no daemon running on {folder}: start one with `rig daemon --config ...`, or give --state-dir "
                "/ --url",
                EXIT_UNREACHABLE,
            )
        token = os.environ.get("RIG_TOKEN", "").strip()
        if not token:
            try:
                token = (folder / TOKEN_FILE).read_text(encoding="utf-8").strip()
            except OSError as e:
                raise ClientError(
                    f"cannot read the daemon's token {folder / TOKEN_FILE}: {e.strerror}; run this as the "
                    "daemon's user, or give the right --state-dir",
                    EXIT_AUTH,
                ) from e
        try:
            alive = httpx.get(f"{daemon_url}/healthz", timeout=3.0).status_code == 200
        except httpx.HTTPError:
            alive = False
        if not alive:
            raise ClientError(
                f"the daemon at {daemon_url} does not answer: is `rig daemon` running (state {folder})?",
                EXIT_UNREACHABLE,
            )
        link = login_link(daemon_url, token, host)
        opened = webbrowser.open(link) if open_browser else False
        if as_json:
            print(json.dumps({"url": link, "daemon": daemon_url, "state_dir": str(folder), "opened": opened}))
            return
        console.print(
            f"the rig page (keep this link private: it carries the token):\n  {escape(link)}", soft_wrap=True
        )
        if open_browser and not opened:
            console.print("[yellow]no web browser found here: open the link on the tablet[/]")
