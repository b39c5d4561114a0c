"""The rig page driven in headless Chromium (Debian's chromium, through playwright) against a real daemon.

Run with ``pytest -m browser tests/rig/web``. Screenshots go to the test's tmp dir; the final one is copied to
docs/img/rig-page.png.
"""

from __future__ import annotations

import io
import re
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from PIL import Image

from capture.reader import Take
from tests.rig.daemon.conftest import REPO, DaemonProc

pytestmark = pytest.mark.browser

DOCS_IMG = REPO / "docs" / "img" / "rig-page.png"
TOUCH_PX = 56  # the page's minimum touch-target height (rig.css --touch)


def _chromium() -> str:
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    pytest.fail("chromium is not installed: run scripts/setup.sh (it installs Debian's chromium package)")


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=_chromium(), headless=True)
        try:
            yield b
        finally:
            b.close()


def _until(what: str, predicate: Callable[[], Any], timeout: float = 60.0, every: float = 0.25) -> Any:
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        last = predicate()
        if last:
            return last
        time.sleep(every)
    raise AssertionError(f"{what}: not seen in {timeout} s (last: {last!r})")


def _number(text: str) -> float:
    m = re.search(r"-?\d+(\.\d+)?", text)
    assert m, f"no number in {text!r}"
    return float(m.group(0))


def _login(browser: Any, daemon: DaemonProc, errors: list[str], **context: Any) -> Any:
    ctx = browser.new_context(**context)
    page = ctx.new_page()
    page.on("pageerror", lambda e: errors.append(str(e)))  # an uncaught exception in the page's code
    page.goto(f"{daemon.url}/?token={daemon.token}")
    page.wait_for_url(f"{daemon.url}/")  # the token leaves the address bar
    page.wait_for_selector("#state[data-state=idle]", timeout=30_000)
    return page


def _shot(page: Any, path: Path) -> bytes:
    """A full-page screenshot from the top (a sticky top bar would otherwise land mid-page)."""
    page.evaluate("window.scrollTo(0, 0)")
    png: bytes = page.screenshot(path=str(path), full_page=True)
    return png


def _save_docs_screenshot(png: bytes) -> None:
    img = Image.open(io.BytesIO(png)).convert("RGB")
    img.thumbnail((960, 1600))
    DOCS_IMG.parent.mkdir(parents=True, exist_ok=True)
    img.quantize(colors=192).save(DOCS_IMG, optimize=True)


def _check_live_tile(page: Any, cam: str) -> None:
    tile = f".tile[data-camera={cam}]"
    page.wait_for_selector(f"{tile}[data-status=streaming]", timeout=60_000)

    def previews() -> int:
        return int(page.get_attribute(tile, "data-previews") or 0)

    # a live preview: the image shown in the tile changes (the simulated clip moves)
    _until(f"{cam} first preview", lambda: previews() >= 1)
    img = page.locator(f"{tile} .preview-img")
    # the tile counts a preview when it sets the image's source; decoding follows (a loaded machine: later)
    size = _until(
        f"{cam} first preview decoded",
        lambda: (wh := img.evaluate("i => [i.naturalWidth, i.naturalHeight]"))[0] > 0 and wh,
        timeout=30,
    )
    assert size[0] >= 320 and size[1] >= 200, size  # a real decoded JPEG from the daemon
    first = img.screenshot()
    _until(f"{cam} preview changes", lambda: img.screenshot() != first, timeout=30)
    count = previews()
    _until(f"{cam} keeps polling", lambda: previews() > count)
    _until(f"{cam} fps", lambda: _number(page.inner_text(f"{tile} [data-field=fps]")) > 20, timeout=30)
    assert page.inner_text(f"{tile} [data-field=temperature]").endswith("°C")
    assert page.inner_text(f"{tile} [data-field=drops]") == "0"
    assert page.inner_text(f"{tile} [data-field=restarts]") == "0"
    _until(f"{cam} clock fit", lambda: page.inner_text(f"{tile} [data-field=clock_sigma]").endswith("µs"))


def test_rig_page_streams_records_and_shows_the_take(
    browser: Any, daemon: DaemonProc, tmp_path: Path
) -> None:
    errors: list[str] = []
    page = _login(browser, daemon, errors, viewport={"width": 1280, "height": 900})
    assert page.evaluate("document.cookie") == ""  # the session cookie is HttpOnly: scripts never see it
    tiles = page.locator(".tile")
    assert [tiles.nth(i).get_attribute("data-camera") for i in range(tiles.count())] == ["cam0", "cam1"]
    assert page.inner_text("#calibration [data-field=calibration]") == "not calibrated"  # no calibration yet
    assert page.inner_text("#rig-name") == "sim-2cam-test"
    _shot(page, tmp_path / "1-idle.png")

    # streaming from the page's button
    page.click("#stream-start")
    page.wait_for_selector("#state[data-state=streaming]", timeout=90_000)
    for cam in ("cam0", "cam1"):
        _check_live_tile(page, cam)
    assert page.inner_text("[data-field=sync_mode]") == "hardware"
    _until("sync spread", lambda: page.inner_text("[data-field=spread_p95]").endswith("µs"))
    assert _number(page.inner_text("[data-field=spread_p95]")) < 1000  # below the sync alarm threshold
    assert page.inner_text("[data-field=box_connected]").startswith("connected")
    _shot(page, tmp_path / "2-streaming.png")

    # a POST from the page's origin with the cookie but without the CSRF header is refused, and changes nothing
    refused = page.evaluate(
        "fetch('/api/stream/stop', {method: 'POST'}).then(async r => [r.status, await r.json()])"
    )
    assert refused[0] == 403 and "X-Rig-Client" in refused[1]["error"]
    with daemon.client() as api:
        assert api.get("/api/status").json()["state"] == "streaming"

    # touch targets: every button at least 56 px high
    for i in range(page.locator("button.btn").count()):
        box = page.locator("button.btn").nth(i).bounding_box()
        assert box is not None and box["height"] >= TOUCH_PX

    # recording from the page: take name, notes, start; the panel counts frames per camera
    page.fill("#take-name", "web-take")
    page.fill("#take-notes", "recorded from the rig page")
    page.click("#record-start")
    page.wait_for_selector("#state[data-state=recording]", timeout=30_000)
    assert page.inner_text("[data-field=recording_take]") == "web-take"

    def written(cam: str) -> int:
        text = page.inner_text(f"#recording-cameras tr[data-camera={cam}] [data-field=written]")
        return int(text) if text.isdigit() else -1

    _until("frames written", lambda: min(written("cam0"), written("cam1")) >= 30)
    before = written("cam0")
    _until("written count grows", lambda: written("cam0") > before)
    assert _number(page.inner_text("[data-field=elapsed]")) > 0
    _shot(page, tmp_path / "3-recording.png")
    # stopping the stream mid-take asks first; dismissed, the take goes on
    asked: list[str] = []

    def dismiss(dialog: Any) -> None:
        asked.append(dialog.message)
        dialog.dismiss()

    page.once("dialog", dismiss)
    page.click("#stream-stop")
    assert asked and "take" in asked[0]
    with daemon.client() as api:
        assert api.get("/api/status").json()["state"] == "recording"
    page.click("#record-stop")
    page.wait_for_selector("#state[data-state=streaming]", timeout=60_000)
    _until("last take", lambda: page.inner_text("#last-take").find("web-take") >= 0)
    assert page.inner_text("[data-field=last_take]") == "web-take"
    assert page.inner_text("[data-field=last_reason]") == "operator"
    assert page.inner_text("[data-field=last_drops]") == "0"
    assert page.is_hidden("#recording-now")
    assert re.fullmatch(r"take-\d{8}-\d{6}", page.input_value("#take-name"))  # a fresh name for the next take
    for cam in ("cam0", "cam1"):  # the previews are live again (the daemon refuses them during a take)
        page.wait_for_selector(f".tile[data-camera={cam}] .preview-overlay[hidden]", state="attached")
    final = _shot(page, tmp_path / "4-last-take.png")
    _save_docs_screenshot(final)

    # the take on disk says what the page said
    take_path = Path(page.inner_text("[data-field=last_path]"))
    take = Take.open(take_path)
    m = take.manifest
    assert m.status == "complete" and m.notes == "recorded from the rig page"
    assert take.camera_ids == ["cam0", "cam1"]
    shown = page.inner_text("[data-field=last_frames]")
    total = sum(m.frame_counts.values())
    assert shown == f"{total} (cam0 {m.frame_counts['cam0']}, cam1 {m.frame_counts['cam1']})"
    assert m.frame_counts["cam0"] == m.frame_counts["cam1"] >= 30
    assert sum(1 for _ in take.frames("cam0", decode=False)) == m.frame_counts["cam0"]

    # a camera worker crashes: the alarm arrives through the event stream, the tile counts the restart
    with daemon.client() as api:
        assert api.post("/api/cameras/cam1/fault", json={"kind": "crash"}).status_code == 200
    page.wait_for_selector("#alarms li[data-kind=camera_crashed][data-camera=cam1]", timeout=30_000)
    crash = page.inner_text("#alarms li[data-kind=camera_crashed]")
    assert "cam1" in crash and "crashed" in crash
    _until("restart counted", lambda: page.inner_text(".tile[data-camera=cam1] [data-field=restarts]") == "1")
    assert "last error" in page.inner_text(".tile[data-camera=cam1] [data-field=last_error]")
    page.wait_for_selector(".tile[data-camera=cam1][data-status=streaming]", timeout=60_000)
    assert page.inner_text(".tile[data-camera=cam0] [data-field=restarts]") == "0"

    # a tablet held upright: one column, still every control reachable and large
    page.set_viewport_size({"width": 800, "height": 1280})
    _shot(page, tmp_path / "5-tablet.png")
    assert page.evaluate("document.documentElement.scrollWidth") <= 800  # nothing sticks out sideways
    for i in range(page.locator(".tile").count()):
        tile_box = page.locator(".tile").nth(i).bounding_box()
        assert tile_box is not None and tile_box["x"] + tile_box["width"] <= 800
    box = page.locator("#record-start").bounding_box()
    assert box is not None and box["height"] >= TOUCH_PX

    page.click("#stream-stop")
    page.wait_for_selector("#state[data-state=idle]", timeout=60_000)
    page.wait_for_selector(".tile[data-camera=cam0] .preview-overlay:not([hidden])")
    assert errors == [], errors
    page.context.close()


def test_login_page_and_refusals(browser: Any, daemon: DaemonProc, tmp_path: Path) -> None:
    ctx = browser.new_context(viewport={"width": 1024, "height": 768})
    page = ctx.new_page()
    page.goto(f"{daemon.url}/")
    assert "Not logged in." in page.inner_text("#login")
    assert "rig web" in page.inner_text("#login")
    assert page.evaluate("fetch('/api/status').then(r => r.status)") == 401
    page.goto(f"{daemon.url}/?token=not-the-token")
    assert "not this daemon's" in page.inner_text("#login-problem")
    assert page.evaluate("fetch('/api/status').then(r => r.status)") == 401
    assert ctx.cookies() == []
    page.screenshot(path=str(tmp_path / "login.png"))
    # the link opened from a page of another site (say, a web chat): still logged in, token not in the history
    other = daemon.url.replace("127.0.0.1", "localhost")  # another site for the browser: its own cookies
    page.goto(f"{other}/")
    page.evaluate(
        "link => { const a = document.createElement('a'); a.id = 'go'; a.href = link; a.textContent = 'rig';"
        " document.body.append(a); }",
        f"{daemon.url}/?token={daemon.token}",
    )
    page.click("#go")
    page.wait_for_url(f"{daemon.url}/")
    page.wait_for_selector("#state[data-state=idle]", timeout=30_000)  # the app, not the login page
    page.go_back()
    assert page.url == f"{other}/"  # back skips the login URL: it was replaced
    assert not [c for c in ctx.cookies() if c["domain"] == "localhost"]
    page.go_forward()
    page.wait_for_selector("#state[data-state=idle]", timeout=30_000)
    # the calibration panel renders a calibration once the daemon reports one (its renderer, given one)
    shown = page.evaluate(
        """async () => {
            const { renderCalibration } = await import('/static/js/panels.js');
            const el = document.createElement('div');
            renderCalibration(el, { calibration: { age_s: 7200, rms_px: 0.314, id: 'calib-1' } });
            const none = document.createElement('div');
            renderCalibration(none, { calibration: null });
            return [el.innerText || el.textContent, el.dataset.calibrated, none.textContent];
        }"""
    )
    assert "2.0 h" in shown[0] and "0.31 px" in shown[0] and "calib-1" in shown[0] and shown[1] == "true"
    assert shown[2].startswith("not calibrated")
    ctx.close()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def test_page_rides_through_a_daemon_restart(browser: Any, tmp_path: Path) -> None:
    """systemd restarts a failed daemon: the open page shows the break, then goes on with the new daemon's
    status and events (whose numbering starts again at 1) without a reload."""
    import os
    import subprocess

    from tests.conftest import two_camera_config
    from tests.rig.daemon.conftest import CLIP_FRAMES, RIG_BIN, stop_daemon, wait_ready

    config, state, port = two_camera_config(tmp_path), tmp_path / "state", _free_port()
    cmd = [RIG_BIN, "daemon", "--config", str(config), "--state-dir", str(state), "--port", str(port),
           "--sim-clip-frames", str(CLIP_FRAMES)]  # fmt: skip
    env = {**os.environ, "RIGCAP_CACHE": str(REPO / ".cache")}

    def start() -> subprocess.Popen[bytes]:
        with (tmp_path / "daemon.out").open("ab") as out:
            return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)

    proc = start()
    try:
        url = wait_ready(proc, state)
        token = (state / "token").read_text().strip()
        errors: list[str] = []
        ctx = browser.new_context()
        page = ctx.new_page()
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(f"{url}/?token={token}")
        page.wait_for_selector("#state[data-state=idle]", timeout=30_000)
        page.wait_for_selector("#link[data-ok=true]")
        # streaming a while numbers many events (1 Hz stats too): more than the new daemon will have made by
        # the time its crash event comes, so an event seen by its number alone would be taken as old
        page.click("#stream-start")
        page.wait_for_selector(".tile[data-camera=cam1][data-status=streaming]", timeout=90_000)
        time.sleep(10)
        # SIGTERM with the page's event stream open: a clean exit (0), not the SIGKILL after 30 s of waiting
        assert stop_daemon(proc) == 0
        page.wait_for_selector("#link[data-ok=false]", timeout=30_000)
        assert page.inner_text("#state") == "NO DAEMON"  # shown upper-case by the stylesheet
        proc = start()
        assert wait_ready(proc, state) == url
        page.wait_for_selector("#link[data-ok=true]", timeout=30_000)  # the same cookie: same token file
        page.click("#stream-start")
        page.wait_for_selector(".tile[data-camera=cam1][data-status=streaming]", timeout=90_000)
        with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=30) as api:
            assert api.post("/api/cameras/cam1/fault", json={"kind": "crash"}).status_code == 200
        # an event of the new daemon (a low seq number) arrives through the resumed stream
        page.wait_for_selector("#alarms li[data-kind=camera_crashed][data-camera=cam1]", timeout=30_000)
        assert errors == [], errors
        ctx.close()
    finally:
        stop_daemon(proc)
