"""The operator's web app, served by the daemon: static files (HTML, CSS, plain JavaScript modules, no build
step) plus the login route and the cookie rules (see docs/web.md). The page is a client of the daemon's JSON
API like the CLI, nothing more."""

from __future__ import annotations

from pathlib import Path
from urllib.parse import quote, urlsplit, urlunsplit

STATIC_DIR = Path(__file__).resolve().parent / "static"

_ANY_ADDRESS = {"0.0.0.0", "::", ""}


def login_link(daemon_url: str, token: str, host: str | None = None) -> str:
    """The link that logs a browser in (``http://HOST:PORT/?token=...``), like Jupyter's.

    ``host`` replaces the daemon's host (the address a tablet reaches this machine by); a daemon listening on
    every interface (0.0.0.0, ::) is linked as 127.0.0.1 unless ``host`` says otherwise.
    """
    parts = urlsplit(daemon_url.rstrip("/"))
    name = host or parts.hostname or "127.0.0.1"
    if name in _ANY_ADDRESS:
        name = "127.0.0.1"
    if ":" in name and not name.startswith("["):
        name = f"[{name}]"
    netloc = f"{name}:{parts.port}" if parts.port else name
    return urlunsplit((parts.scheme or "http", netloc, "/", f"token={quote(token, safe='')}", ""))
