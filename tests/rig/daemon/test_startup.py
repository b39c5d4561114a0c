"""Camera start-up: a worker reports what it prepares (the body model, the world, every clip frame) and is judged
by its silence, not by how long the work takes; the status, the CLI and the rig page show the progress.

The slow first start is real but cheap: ``RIGCAP_SIM_RENDER_DELAY_S`` adds seconds to every rendered clip frame
(as a loaded machine would), the clip cache is the test's own (so the clip is rendered), and the supervisor runs
with a start-up silence limit shorter than the preparation.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from rig.backends.sim import RENDER_DELAY_ENV, clip_path
from rig.config import RigConfig
from rig.daemon.events import EventBus
from rig.daemon.supervisor import Supervisor
from tests.conftest import REPO, sim_4cam_at, two_camera_config
from tests.rig.daemon.conftest import (
    CLIP_FRAMES,
    RIG_BIN,
    DaemonProc,
    start_daemon,
    stop_daemon,
    wait_for,
    wait_ready,
)

#: the start-up silence limit the in-process supervisors run with: above a loaded machine's process start and
#: imports (the worker's first message), below the preparation below
SILENCE_S = 15.0
#: frames of the clip, and seconds added to each: preparing takes more than FRAMES * DELAY_S > SILENCE_S
FRAMES = 3
DELAY_S = 6.0


def _one_camera_rig() -> RigConfig:
    """configs/rigs/sim-4cam.yaml's cam0 at a small resolution: its clip renders in moments (plus the delay)."""
    rig = sim_4cam_at(160, 100)
    return rig.model_copy(update={"cameras": rig.cameras[:1]})


@pytest.fixture
def fresh_clips(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A clip cache of this test's own (spawned workers inherit the environment): clips are rendered."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("RIGCAP_CACHE", str(cache))
    return cache


@pytest.fixture
def supervisor(tmp_path: Path, fresh_clips: Path) -> Iterator[Supervisor]:
    logs = tmp_path / "logs"
    logs.mkdir()
    sup = Supervisor(
        _one_camera_rig(),
        EventBus(),
        time.monotonic(),
        logs,
        FRAMES,
        REPO / "configs" / "rigs",
        startup_silence_s=SILENCE_S,
    )
    try:
        yield sup
    finally:
        sup.stop()


def _events(sup: Supervisor, kind: str, since: int = 0) -> list[dict[str, Any]]:
    return [e for e in sup.events.history(since) if e["kind"] == kind]


def _watch_start(sup: Supervisor, camera: str, timeout: float = 180.0) -> list[dict[str, Any]]:
    """Every distinct 'preparing' the snapshot showed until the camera streamed."""
    seen: list[dict[str, Any]] = []

    def streaming() -> bool:
        cam = sup.snapshot()[camera]
        prep = cam["preparing"]
        if prep is not None and (not seen or seen[-1]["message"] != prep["message"]):
            seen.append(prep)
        return bool(cam["status"] == "streaming")

    wait_for(streaming, timeout=timeout, every=0.1)
    return seen


def test_slow_preparation_reporting_progress_is_not_killed_and_its_clip_is_kept(
    supervisor: Supervisor, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(RENDER_DELAY_ENV, str(DELAY_S))
    supervisor.start(["cam0"])
    seen = _watch_start(supervisor, "cam0")
    cam = supervisor.snapshot()["cam0"]
    # preparing took longer than the silence limit, and the worker was never taken for hung
    assert cam["restarts"] == 0, cam["last_error"]
    assert not _events(supervisor, "camera_hung") and not _events(supervisor, "camera_crashed")
    assert cam["preparing"] is None
    # every phase was shown, in order, and each rendered frame counted
    phases = [e["phase"] for e in _events(supervisor, "camera_preparing")]
    expected = ["loading the body model", "building the simulated world", "rendering clip"]
    assert [p for p in phases if p in expected] == expected, phases
    rendering = [p for p in seen if p["phase"] == "rendering clip"]
    assert {p["total"] for p in rendering} == {FRAMES}
    assert {1, 2} <= {p["done"] for p in rendering}, seen
    assert any(p["message"] == f"rendering clip 1/{FRAMES}" for p in rendering)

    # the clip was cached once complete: a restarted worker loads it instead of rendering it again
    rig = supervisor.rig
    assert clip_path(rig, "cam0", FRAMES, rig.trigger_box.rate_hz if rig.trigger_box else 30.0).is_file()
    since = supervisor.events.history()[-1]["seq"]
    supervisor.kill("cam0")
    wait_for(lambda: supervisor.snapshot()["cam0"]["restarts"] == 1, timeout=60)
    _watch_start(supervisor, "cam0")
    phases = [e["phase"] for e in _events(supervisor, "camera_preparing", since)]
    assert "loading clip" in phases and "rendering clip" not in phases, phases


def test_frozen_worker_is_declared_hung_while_it_prepares(
    supervisor: Supervisor, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(RENDER_DELAY_ENV, str(DELAY_S))
    supervisor.start(["cam0"])

    def rendering() -> bool:
        prep = supervisor.snapshot()["cam0"]["preparing"]
        return prep is not None and prep["phase"] == "rendering clip"

    wait_for(rendering, timeout=120, every=0.1)
    pid = supervisor.snapshot()["cam0"]["pid"]
    os.kill(pid, signal.SIGSTOP)  # a frozen process sends nothing, heartbeat thread included
    hung = wait_for(lambda: _events(supervisor, "camera_hung"), timeout=SILENCE_S + 60)
    assert hung[0]["camera"] == "cam0"
    assert "while rendering clip" in hung[0]["message"]
    wait_for(lambda: supervisor.snapshot()["cam0"]["pid"] != pid, timeout=60)
    with pytest.raises(ProcessLookupError):  # SIGKILLed, and reaped
        os.kill(pid, 0)
    supervisor.stop(timeout_s=1.0)  # its successor is rendering (slowly): no need to wait for it


def test_worker_waiting_for_the_body_model_says_so(
    supervisor: Supervisor, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Camera workers starting together build anny's cache once: the others wait for it, and say so."""
    from anny.paths import get_anny_cache_path

    real = Path(get_anny_cache_path())
    if not any(real.glob("v*/*.safetensors")):
        from rig.sim.body import anny_model

        anny_model()  # builds the shared cache once (a fresh machine)
    anny = tmp_path / "anny"  # the built cache, behind a lock of this test's own
    anny.mkdir()
    for version in real.glob("v*"):
        (anny / version.name).symlink_to(version, target_is_directory=True)
    monkeypatch.setenv("ANNY_CACHE_DIR", str(anny))
    with (anny / ".rigcap-build.lock").open("a+b") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # "another process" builds the body model
        supervisor.start(["cam0"])

        def waiting() -> bool:
            prep = supervisor.snapshot()["cam0"]["preparing"]
            return prep is not None and prep["phase"] == "waiting for another process to build the body model"

        wait_for(waiting, timeout=120, every=0.1)
    _watch_start(supervisor, "cam0")  # the lock released: it loads the model and streams
    assert supervisor.snapshot()["cam0"]["restarts"] == 0


# -- through the daemon: the status, the CLI, the page ---------------------------------------------------------


@pytest.fixture
def slow_daemon(tmp_path: Path) -> Iterator[DaemonProc]:
    """A real daemon (2 cameras) whose cameras render their clips on start, slowly."""
    config = two_camera_config(tmp_path)
    state = tmp_path / "state"
    env = {"RIGCAP_CACHE": str(tmp_path / "cache"), RENDER_DELAY_ENV: "3"}
    proc = start_daemon(config, state, tmp_path / "daemon.out", env=env)
    try:
        url = wait_ready(proc, state)
        yield DaemonProc(proc, state, url, (state / "token").read_text().strip(), config)
    finally:
        stop_daemon(proc)


def _cameras(d: DaemonProc) -> dict[str, Any]:
    with d.client() as c:
        return dict(c.get("/api/status").json()["cameras"])


def test_status_and_cli_show_what_a_starting_camera_prepares(slow_daemon: DaemonProc) -> None:
    assert slow_daemon.cli("stream", "start").returncode == 0

    def rendering() -> bool:
        return any(
            (c["preparing"] or {}).get("phase") == "rendering clip" for c in _cameras(slow_daemon).values()
        )

    wait_for(rendering, timeout=120, every=0.1)
    env_wide = {"COLUMNS": "200"}  # one line per camera
    r = subprocess.run([RIG_BIN, "status"], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "RIG_STATE_DIR": str(slow_daemon.state_dir), **env_wide})  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert re.search(rf"starting: rendering clip \d/{CLIP_FRAMES} \(\d+ s\)", r.stdout), r.stdout
    status = json.loads(slow_daemon.cli("status", "--json").stdout)
    preparing = [c["preparing"] for c in status["cameras"].values() if c["status"] == "starting"]
    assert preparing and all({"phase", "done", "total", "elapsed_s", "message"} <= set(p) for p in preparing)

    wait_for(lambda: all(c["status"] == "streaming" for c in _cameras(slow_daemon).values()), timeout=180)
    cams = _cameras(slow_daemon)
    assert all(c["preparing"] is None and c["restarts"] == 0 for c in cams.values()), cams
    r = slow_daemon.cli("status")
    assert "rendering clip" not in r.stdout and "streaming" in r.stdout
    with slow_daemon.client() as c:
        events = c.get("/api/events/history").json()
    assert {
        e["camera"] for e in events if e["kind"] == "camera_preparing" and e["phase"] == "rendering clip"
    } == {
        "cam0",
        "cam1",
    }


@pytest.mark.browser
def test_rig_page_shows_what_a_starting_camera_prepares(browser: Any, slow_daemon: DaemonProc) -> None:
    errors: list[str] = []
    page = _login(browser, slow_daemon, errors)
    tile = ".tile[data-camera=cam0]"
    assert page.is_hidden(f"{tile} .tile-preparing")
    page.click("#stream-start")
    page.wait_for_selector(f'{tile}[data-preparing="rendering clip"]', timeout=120_000)
    text = page.inner_text(f"{tile} [data-field=preparing]")
    assert re.fullmatch(rf"rendering clip \d/{CLIP_FRAMES} \(\d+ s\)", text), text
    assert page.is_visible(f"{tile} [data-field=preparing_progress]")
    assert page.inner_text(f"{tile} .preview-overlay").startswith("starting: rendering clip")
    page.wait_for_selector(f"{tile}[data-status=streaming]", timeout=180_000)
    assert page.is_hidden(f"{tile} .tile-preparing")
    assert errors == [], errors
    page.context.close()


def _login(browser: Any, daemon: DaemonProc, errors: list[str]) -> Any:
    page = browser.new_context().new_page()
    page.on("pageerror", lambda e: errors.append(str(e)))  # an uncaught exception in the page's code
    page.goto(f"{daemon.url}/?token={daemon.token}")
    page.wait_for_selector("#state[data-state=idle]", timeout=30_000)
    return page


@pytest.fixture
def browser() -> Iterator[Any]:
    """Debian's headless chromium through playwright, as in tests/rig/web."""
    from playwright.sync_api import sync_playwright

    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        pytest.fail("chromium is not installed: run scripts/setup.sh (it installs Debian's chromium package)")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=path, headless=True)
        try:
            yield b
        finally:
            b.close()


def test_a_main_loop_stuck_in_a_call_is_a_hang_though_the_heartbeats_go_on(tmp_path: Path) -> None:
    """The heartbeat thread beats whatever the main loop does; a loop that does not come round (the "block" fault:
    stuck in a call for longer than the supervisor's loop limit) is found by its heartbeats' loop age, and the
    worker is restarted."""
    logs = tmp_path / "logs"
    logs.mkdir()
    sup = Supervisor(_one_camera_rig(), EventBus(), time.monotonic(), logs, FRAMES, REPO / "configs" / "rigs",
                     loop_stall_s=4.0)  # fmt: skip
    try:
        sup.start(["cam0"])
        wait_for(lambda: sup.snapshot()["cam0"]["status"] == "streaming", timeout=180)
        assert sup.send("cam0", ("fault", "block", 60.0))
        hung = wait_for(lambda: _events(sup, "camera_hung"), timeout=60)
        assert "main loop has not come round" in hung[0]["message"], hung
        wait_for(lambda: sup.snapshot()["cam0"]["status"] == "streaming" and sup.snapshot()["cam0"]["restarts"] == 1,
                 timeout=180)  # fmt: skip
        # a healthy loop is never taken for stuck: the restarted worker streams on past the limit
        time.sleep(6.0)
        assert len(_events(sup, "camera_hung")) == 1
    finally:
        sup.stop()
