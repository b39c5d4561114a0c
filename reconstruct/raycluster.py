"""A single-node Ray cluster started and stopped by this process (tests, benchmarks, a one-machine batch).

``ray start --head`` on 127.0.0.1 with its own ``--temp-dir``; :meth:`LocalRayCluster.stop` ends exactly the
processes of that cluster (found by their temp dir, plus their children) by pid, never ``ray stop`` (which
stops every Ray process on the machine).
"""

from __future__ import annotations

import contextlib
import logging
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import TracebackType

from reconstruct.errors import ReconstructError

log = logging.getLogger(__name__)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _parent(pid: int) -> int:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return int(stat.rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return -1


def _cluster_pids(marker: str) -> list[int]:
    """Processes whose command line names ``marker`` (the temp dir), and all their descendants."""
    pids = [int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit()]
    roots = {p for p in pids if p != os.getpid() and marker in _cmdline(p)}
    parents = {p: _parent(p) for p in pids}
    found = set(roots)
    grew = True
    while grew:
        grew = False
        for p, pp in parents.items():
            if pp in found and p not in found and p != os.getpid():
                found.add(p)
                grew = True
    return sorted(found)


_TOKEN: list[str] = []


def _process_token() -> str:
    """One auth token for every cluster this process starts: Ray reads the token once per process, so a second
    cluster with another token could not be joined from here ("InvalidAuthToken")."""
    if not _TOKEN:
        _TOKEN.append(secrets.token_hex(32))
    return _TOKEN[0]


class LocalRayCluster:
    """``with LocalRayCluster(num_cpus=2) as address: ...`` runs a head node on 127.0.0.1.

    Ray's token authentication (on by default for ``ray start --head`` since Ray 2.5x) gets a token in the
    cluster's temp dir (this process's one token: :func:`_process_token`); ``start()`` also puts
    ``RAY_AUTH_MODE``/``RAY_AUTH_TOKEN_PATH`` into this process's environment (``stop()`` takes them out) so
    that jobs started from here can connect.
    """

    def __init__(self, num_cpus: int = 2, temp_dir: Path | None = None) -> None:
        self.num_cpus = num_cpus
        self._own_temp = temp_dir is None
        # short path: Ray's unix sockets live below it (107-byte limit)
        self.temp_dir = Path(temp_dir or tempfile.mkdtemp(prefix="rayc-", dir="/tmp"))
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"

    def start(self, timeout_s: float = 180.0) -> str:
        ray_bin = Path(sys.executable).parent / "ray"
        if not ray_bin.exists():
            raise ReconstructError(f"{ray_bin} not found: install ray[default] in this environment")
        cmd = [
            str(ray_bin),
            "start",
            "--head",
            "--port",
            str(self.port),
            "--node-ip-address",
            "127.0.0.1",
            "--num-cpus",
            str(self.num_cpus),
            "--include-dashboard=false",
            "--dashboard-port",
            str(free_port()),
            "--ray-client-server-port",
            str(free_port()),
            "--temp-dir",
            str(self.temp_dir),
            "--disable-usage-stats",
        ]
        token = self.temp_dir / "auth_token"
        token.write_text(_process_token())
        token.chmod(0o600)
        self.auth_env = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(token)}
        self._saved_env = {k: os.environ.get(k) for k in self.auth_env}
        os.environ.update(self.auth_env)
        env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env)
        if proc.returncode != 0:
            self.stop()
            raise ReconstructError(f"ray start failed ({proc.returncode}): {proc.stderr[-2000:]}")
        log.info("ray head at %s (temp dir %s)", self.address, self.temp_dir)
        return self.address

    def stop(self, grace_s: float = 3.0) -> None:
        marker = str(self.temp_dir)
        pids = _cluster_pids(marker)
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        while time.monotonic() < deadline and any(_alive(p) for p in pids):
            time.sleep(0.1)
        for pid in pids:
            if _alive(pid):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
        for k, v in getattr(self, "_saved_env", {}).items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        if self._own_temp:
            shutil.rmtree(self.temp_dir, ignore_errors=True)

    def __enter__(self) -> str:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"
