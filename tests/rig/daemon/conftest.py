"""A real daemon process on a free loopback port, on a 2-camera simulated rig."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from rig.client import wait_for_daemon
from tests.conftest import two_camera_config

REPO = Path(__file__).resolve().parents[3]
RIG_BIN = str(Path(sys.executable).parent / "rig")
CLIP_FRAMES = 4  # frames pre-rendered per simulated camera in daemon tests


@dataclass
class DaemonProc:
    proc: subprocess.Popen[bytes]
    state_dir: Path
    url: str
    token: str
    config: Path

    def client(self, token: str | None = None) -> httpx.Client:
        t = self.token if token is None else token
        return httpx.Client(base_url=self.url, headers={"Authorization": f"Bearer {t}"}, timeout=30.0)

    def cli(self, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
        env = {**os.environ, "RIG_STATE_DIR": str(self.state_dir)}
        return subprocess.run([RIG_BIN, *args], capture_output=True, text=True, timeout=timeout, env=env)


def start_daemon(
    config: Path,
    state_dir: Path,
    log: Path,
    *,
    clip_frames: int = CLIP_FRAMES,
    env: dict[str, str] | None = None,
    preexec_fn: Callable[[], None] | None = None,
) -> subprocess.Popen[bytes]:
    """``rig daemon`` on a free loopback port; ``env`` adds to the environment (the checkout's clip cache unless
    it names another), ``preexec_fn`` runs in the child before it starts (pinning, priority)."""
    full_env = {**os.environ, "RIGCAP_CACHE": str(REPO / ".cache"), **(env or {})}
    with log.open("ab") as fh:
        return subprocess.Popen(
            [RIG_BIN, "daemon", "--config", str(config), "--state-dir", str(state_dir), "--port", "0",
             "--sim-clip-frames", str(clip_frames)],
            stdout=fh, stderr=subprocess.STDOUT, env=full_env, preexec_fn=preexec_fn,
        )  # fmt: skip


def wait_ready(proc: subprocess.Popen[bytes], state_dir: Path, timeout: float = 60.0) -> str:
    return wait_for_daemon(proc, state_dir, timeout)


def stop_daemon(proc: subprocess.Popen[bytes]) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait(10)
    return proc.returncode


def wait_for(predicate, timeout: float = 120.0, every: float = 0.25):  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        last = predicate()
        if last:
            return last
        time.sleep(every)
    raise AssertionError(f"condition not met in {timeout} s (last: {last!r})")


def warm_clips(config: Path, n_frames: int) -> None:
    """Renders a rig's camera clips once, in this process, before any daemon starts: on a fresh machine each
    camera worker would otherwise build the world and render its clip at the same time (and could miss the
    start timeout on a loaded machine)."""
    os.environ["RIGCAP_CACHE"] = str(REPO / ".cache")
    from rig.backends.sim import load_or_render_clip
    from rig.config import load_rig_config
    from rig.sim.rigsim import SimRig

    rig = load_rig_config(config)
    sim: list[SimRig] = []

    def make() -> SimRig:
        if not sim:
            sim.append(SimRig.from_config(rig, config.parent))
        return sim[0]

    rate = rig.trigger_box.rate_hz if rig.trigger_box else rig.cameras[0].fps
    for cam in rig.cameras:
        load_or_render_clip(rig, make, cam.id, n_frames, rate)


@pytest.fixture(scope="session", autouse=True)
def warm_clip_cache(tmp_path_factory: pytest.TempPathFactory) -> None:
    warm_clips(two_camera_config(tmp_path_factory.mktemp("warm")), CLIP_FRAMES)


@pytest.fixture
def daemon(tmp_path: Path) -> Iterator[DaemonProc]:
    config = two_camera_config(tmp_path)
    state = tmp_path / "state"
    proc = start_daemon(config, state, tmp_path / "daemon.out")
    try:
        url = wait_ready(proc, state)
        token = (state / "token").read_text().strip()
        yield DaemonProc(proc, state, url, token, config)
    finally:
        stop_daemon(proc)
