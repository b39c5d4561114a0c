"""``rig daemon``: runs the daemon in the foreground until SIGTERM/SIGINT, then stops every camera cleanly."""

from __future__ import annotations

import logging
import logging.handlers
import os
import signal
import socket
from pathlib import Path

import uvicorn

# pyceres now, on the main thread, before uvicorn installs its signal handlers: imported at the first solve (on
# a solve thread) it would replace the SIGTERM handler, and SIGTERM would kill the daemon without a clean stop
import calibration._ceres  # noqa: F401
from rig.config import RigConfig
from rig.daemon.api import create_app
from rig.daemon.core import Daemon
from rig.daemon.statedir import StateDir
from rig.web import login_link

log = logging.getLogger(__name__)


class JsonLogFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        import json

        entry = {
            "time": self.formatTime(record, "%Y-%m-%dT%H:%M:%S"),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
        }
        if record.exc_info:
            entry["exception"] = self.formatException(record.exc_info)
        return json.dumps(entry)


def _setup_logging(log_dir: Path) -> None:
    handler = logging.handlers.RotatingFileHandler(log_dir / "daemon.log", maxBytes=20_000_000, backupCount=3)
    handler.setFormatter(JsonLogFormatter())
    root = logging.getLogger()
    root.addHandler(handler)
    root.setLevel(logging.INFO)


def run_daemon(
    rig: RigConfig,
    state_dir: Path,
    *,
    host: str | None = None,
    port: int | None = None,
    clip_frames: int = 8,
    base_dir: Path | None = None,
    on_ready: object = None,
) -> None:
    """Runs until SIGTERM/SIGINT. ``port`` 0 picks a free port (written to ``daemon.json``)."""
    state = StateDir(state_dir)
    state.acquire()
    try:
        _setup_logging(state.log_dir)
        token = state.token()
        bind_host = host or rig.daemon.host
        bind_port = rig.daemon.port if port is None else port
        sock = socket.socket(socket.AF_INET6 if ":" in bind_host else socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((bind_host, bind_port))
        except OSError as e:
            from rig.errors import RigError

            raise RigError(
                f"cannot listen on {bind_host}:{bind_port}: {e.strerror}; another program uses the port? "
                "pick another with --port (0 = any free port)"
            ) from e
        actual_port = sock.getsockname()[1]
        daemon = Daemon(rig, state.path, clip_frames=clip_frames, base_dir=base_dir)
        app = create_app(daemon, token)
        url = f"http://{bind_host}:{actual_port}"
        state.write_address(url, os.getpid())
        log.info("rig daemon for %s listening on %s (state %s)", rig.name, url, state.path)
        # the operator's entry point, as Jupyter prints it (the token is in the link: stdout only, never the log)
        print(f"rig daemon listening on {url}; the rig page: {login_link(url, token)}", flush=True)
        # open event streams (the web page, `rig events`) never end by themselves: without a limit, SIGTERM
        # would wait on them until systemd's SIGKILL, and the take being recorded would not be committed
        config = uvicorn.Config(
            app, log_level="warning", access_log=False, lifespan="off", timeout_graceful_shutdown=5
        )
        server = uvicorn.Server(config)
        # uvicorn shuts down on SIGTERM/SIGINT, then re-raises the signal with the handlers it found installed:
        # ours note it, so the clean-up below (stop every camera, release the lock) always runs
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda signum, frame: log.info("signal %d: shutting down", signum))
        try:
            server.run(sockets=[sock])
        finally:
            log.info("rig daemon stopping")
            daemon.shutdown()
            sock.close()
    finally:
        state.release()
