"""The daemon's state directory: single-instance lock, API token (0600), address file, logs.

The lock is an ``flock`` on ``daemon.lock``: the kernel releases it when the process dies, even by SIGKILL,
so a restart after a crash needs no clean-up; a stale ``daemon.json`` from a killed daemon is detected by the
lock being free and is replaced.
"""

from __future__ import annotations

import fcntl
import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from capture.manifest import atomic_write_bytes
from rig.errors import RigError

TOKEN_FILE = "token"
ADDRESS_FILE = "daemon.json"
LOCK_FILE = "daemon.lock"


class DaemonRunningError(RigError):
    """Another daemon holds the state directory."""


def write_atomic(path: Path, text: str) -> None:
    """Atomic (temp file, fsync, rename); the file is created 0600, so a token is never readable by others."""
    atomic_write_bytes(path, text.encode("utf-8"))


@dataclass
class StateDir:
    path: Path
    _lock: IO[str] | None = None

    def __post_init__(self) -> None:
        self.path = self.path.expanduser().resolve()

    @property
    def log_dir(self) -> Path:
        return self.path / "logs"

    def acquire(self) -> None:
        """Creates the folder (0700), takes the single-instance lock, or says who holds it."""
        self.path.mkdir(parents=True, exist_ok=True, mode=0o700)
        self.log_dir.mkdir(exist_ok=True)
        fh = (self.path / LOCK_FILE).open("a+", encoding="utf-8")
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as e:
            fh.close()
            who = read_address(self.path)
            where = f" (pid {who.get('pid')}, {who.get('url')})" if who else ""
            raise DaemonRunningError(
                f"another rig daemon is running on {self.path}{where}: stop it (`kill {who.get('pid', '<pid>')}`) "
                "or use another --state-dir"
            ) from e
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        self._lock = fh

    def release(self) -> None:
        (self.path / ADDRESS_FILE).unlink(missing_ok=True)
        if self._lock is not None:
            fcntl.flock(self._lock.fileno(), fcntl.LOCK_UN)
            self._lock.close()
            self._lock = None

    def token(self) -> str:
        """The API token, created on first use with mode 0600 (and re-tightened if someone loosened it)."""
        path = self.path / TOKEN_FILE
        if path.is_file():
            if path.stat().st_mode & 0o077:
                os.chmod(path, 0o600)
            text = path.read_text(encoding="utf-8").strip()
            if text:
                return text
        token = secrets.token_urlsafe(32)
        write_atomic(path, token + "\n")
        return token

    def write_address(self, url: str, pid: int) -> None:
        write_atomic(self.path / ADDRESS_FILE, json.dumps({"url": url, "pid": pid}) + "\n")


def read_address(state_dir: Path) -> dict[str, Any]:
    try:
        data = json.loads((state_dir / ADDRESS_FILE).read_text(encoding="utf-8"))
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}
