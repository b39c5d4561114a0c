"""The CLI's HTTP client for the daemon API: finds the daemon's address and token, turns failures into errors."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx

from rig.errors import RigError


class ClientError(RigError):
    """A request failed; ``exit_code`` is what the CLI exits with."""

    def __init__(self, message: str, exit_code: int = 1, status: int | None = None) -> None:
        super().__init__(message)
        self.exit_code = exit_code
        self.status = status


EXIT_FAILED, EXIT_USAGE, EXIT_UNREACHABLE, EXIT_AUTH = 1, 2, 3, 4


def default_state_dir() -> Path:
    env = os.environ.get("RIG_STATE_DIR")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_STATE_HOME", Path.home() / ".local" / "state")) / "rigcap" / "daemon"


def wait_for_daemon(proc: subprocess.Popen[bytes], state_dir: Path, timeout_s: float = 60.0) -> str:
    """Waits until the daemon started as ``proc`` answers /healthz at the address in ``state_dir``; its URL.

    Raises ClientError (exit code 3) if the process exits or does not come up in time.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise ClientError(
                f"the daemon exited with code {proc.returncode}: see {state_dir}/logs/daemon.log",
                EXIT_UNREACHABLE,
            )
        try:
            url = str(json.loads((state_dir / "daemon.json").read_text())["url"])
            if httpx.get(f"{url}/healthz", timeout=2.0).status_code == 200:
                return url
        except (OSError, ValueError, KeyError, httpx.HTTPError):
            pass
        time.sleep(0.2)
    raise ClientError(
        f"the daemon did not come up in {timeout_s:.0f} s: see {state_dir}/logs/daemon.log", EXIT_UNREACHABLE
    )


class DaemonClient:
    def __init__(
        self, url: str | None = None, state_dir: Path | None = None, timeout_s: float = 10.0
    ) -> None:
        self.state_dir = state_dir or default_state_dir()
        address: dict[str, Any] = {}
        with contextlib.suppress(OSError, ValueError):
            address = json.loads((self.state_dir / "daemon.json").read_text())
        self.url = (url or os.environ.get("RIG_URL") or address.get("url") or "").rstrip("/")
        if not self.url:
            raise ClientError(
                f"no daemon address: none running on {self.state_dir}? start one with `rig daemon --config ...` "
                "or give --url / RIG_URL",
                EXIT_UNREACHABLE,
            )
        token_file = self.state_dir / "token"
        token = os.environ.get("RIG_TOKEN") or (
            token_file.read_text().strip() if token_file.is_file() else ""
        )
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout_s)

    def close(self) -> None:
        self._http.close()

    def request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        try:
            response = self._http.request(method, path, **kwargs)
        except httpx.TransportError as e:
            raise ClientError(
                f"cannot reach the daemon at {self.url}: {e}; is `rig daemon` running?", EXIT_UNREACHABLE
            ) from e
        if response.status_code == 401:
            raise ClientError(
                f"the daemon at {self.url} refused the token: use the state directory of that daemon (--state-dir)",
                EXIT_AUTH,
                401,
            )
        if response.status_code >= 400:
            try:
                message = response.json().get("error", response.text)
            except ValueError:
                message = response.text
            raise ClientError(f"{message}", EXIT_FAILED, response.status_code)
        return response

    def get(self, path: str) -> Any:
        return self.request("GET", path).json()

    def post(self, path: str, body: dict[str, Any] | None = None) -> Any:
        return self.request("POST", path, json=body).json()

    def events(self, since: int | None = None) -> Iterator[dict[str, Any]]:
        params = {"since": since} if since is not None else {}
        try:
            with self._http.stream("GET", "/api/events", params=params, timeout=None) as response:
                if response.status_code == 401:
                    raise ClientError("the daemon refused the token (--state-dir)", EXIT_AUTH, 401)
                for line in response.iter_lines():
                    if line.startswith("data: "):
                        yield json.loads(line[6:])
        except httpx.TransportError as e:
            raise ClientError(f"event stream from {self.url} ended: {e}", EXIT_UNREACHABLE) from e
