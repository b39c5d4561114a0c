"""The calibration wizard page driven in headless Chromium against a real daemon on a simulated rig whose
operator carries a calibration board (configs/rigs/sim-4cam-wizard.yaml cut to cam0 and cam1).

Run with ``pytest -m browser tests/rig/web/test_wizard_page.py``. Screenshots go to the test's tmp dir; the one of
a solved session is copied to docs/img/wizard-page.png.
"""

from __future__ import annotations

import io
import os
import re
import subprocess
from collections.abc import Iterator
from functools import partial
from pathlib import Path
from typing import Any

import pytest
import yaml
from PIL import Image

from tests.rig.daemon.conftest import REPO, RIG_BIN, DaemonProc, stop_daemon, wait_ready, warm_clips
from tests.rig.web.test_page import _chromium, _login, _shot, _until

pytestmark = pytest.mark.browser

DOCS_IMG = REPO / "docs" / "img" / "wizard-page.png"
CLIP_FRAMES = 10  # operator poses in the live clip (each held 0.7 s: rig.sim.rigsim.SimRig.clip_plan)
TOUCH_PX = 48  # the wizard's smallest allowed touch target (the stylesheet gives 56)


def wizard_config(tmp: Path) -> Path:
    """configs/rigs/sim-4cam-wizard.yaml cut to cam0 and cam1 (90 degrees apart), written to ``tmp/rig.yaml``."""
    data = yaml.safe_load((REPO / "configs" / "rigs" / "sim-4cam-wizard.yaml").read_text())
    data["name"] = "sim-2cam-wizard-test"
    data["cameras"] = [c for c in data["cameras"] if c["id"] in ("cam0", "cam1")]
    path = tmp / "rig.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture(scope="module")
def wizard_clips(tmp_path_factory: pytest.TempPathFactory) -> None:
    warm_clips(wizard_config(tmp_path_factory.mktemp("wizard-warm")), CLIP_FRAMES)


@pytest.fixture
def wizard_daemon(tmp_path: Path, wizard_clips: None) -> Iterator[DaemonProc]:
    config, state = wizard_config(tmp_path), tmp_path / "state"
    env = {**os.environ, "RIGCAP_CACHE": str(REPO / ".cache")}
    cmd = [RIG_BIN, "daemon", "--config", str(config), "--state-dir", str(state), "--port", "0",
           "--sim-clip-frames", str(CLIP_FRAMES)]  # fmt: skip
    with (tmp_path / "daemon.out").open("ab") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)
    try:
        url = wait_ready(proc, state, timeout=120.0)
        yield DaemonProc(proc, state, url, (state / "token").read_text().strip(), config)
    finally:
        stop_daemon(proc)


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=_chromium(), headless=True)
        try:
            yield b
        finally:
            b.close()


def _save_docs_screenshot(png: bytes) -> None:
    img = Image.open(io.BytesIO(png)).convert("RGB")
    img.thumbnail((960, 1600))
    DOCS_IMG.parent.mkdir(parents=True, exist_ok=True)
    img.quantize(colors=192).save(DOCS_IMG, optimize=True)


def _touch_targets(page: Any) -> None:
    for sel in ("button.btn", ".wz-choice", "#wizard-camera"):
        items = page.locator(sel)
        for i in range(items.count()):
            if items.nth(i).is_visible():
                box = items.nth(i).bounding_box()
                assert box is not None and box["height"] >= TOUCH_PX, (sel, i, box)


def _previews(page: Any, tile: str) -> bool:
    return int(page.get_attribute(tile, "data-previews") or 0) >= 1


def _text_not_in(page: Any, selector: str, values: tuple[str, ...]) -> bool:
    return str(page.inner_text(selector)) not in values


def _heat_map_cells(page: Any, cam: str, rows: int, cols: int) -> list[list[int | None]]:
    """The camera's coverage canvas sampled at each cell's centre: 0 where it shows the colour of an unseen
    cell (the page's own cellColour(0)), 1 where it shows another, None where nothing is painted."""
    cells: list[list[int | None]] = page.evaluate(
        """async ([cam, rows, cols]) => {
            const { cellColour } = await import('/static/js/wizard-cameras.js');
            const ref = document.createElement('canvas');
            ref.width = ref.height = 1;
            const rg = ref.getContext('2d');
            rg.fillStyle = cellColour(0);
            rg.fillRect(0, 0, 1, 1);
            const z = rg.getImageData(0, 0, 1, 1).data;
            const c = document.querySelector(`.wz-tile[data-camera=${cam}] canvas.wz-heat`);
            const g = c.getContext('2d');
            const out = [];
            for (let r = 0; r < rows; r++) {
                const row = [];
                for (let k = 0; k < cols; k++) {
                    const x = Math.floor(((k + 0.5) * c.width) / cols), y = Math.floor(((r + 0.5) * c.height) / rows);
                    const d = g.getImageData(x, y, 1, 1).data;
                    const diff = [0, 1, 2, 3].reduce((a, i) => a + Math.abs(d[i] - z[i]), 0);
                    row.push(d[3] === 0 ? null : diff > 6 ? 1 : 0);
                }
                out.push(row);
            }
            return out; }""",
        [cam, rows, cols],
    )
    return cells


def _covered_heat_map(page: Any, cam: str, rows: int, cols: int) -> list[list[int | None]] | None:
    cells = _heat_map_cells(page, cam, rows, cols)
    return cells if any(1 in row for row in cells) else None


def _views_per_camera(api: Any, n: int) -> bool:
    cov = api.get("/api/calibration/session").json()["coverage"]
    return all(c["n_views"] >= n for c in cov["cameras"].values()) and cov["pairs"][0]["shared_views"] >= 1


def _solve(page: Any, api: Any) -> None:
    """Solve, or Solve anyway (which asks first) while coverage is not enough."""
    if api.get("/api/calibration/session").json()["coverage"]["enough"]:
        page.click("#wizard-solve")
        return
    asked: list[str] = []

    def confirm(dialog: Any) -> None:
        asked.append(dialog.message)
        dialog.accept()

    assert page.is_disabled("#wizard-solve")
    page.once("dialog", confirm)
    page.click("#wizard-solve-anyway")
    assert asked and "not enough" in asked[0]


def test_wizard_page_calibrates_the_rig(browser: Any, wizard_daemon: DaemonProc, tmp_path: Path) -> None:
    errors: list[str] = []
    page = _login(browser, wizard_daemon, errors, viewport={"width": 1280, "height": 900})
    with wizard_daemon.client() as api:
        _session(page, api, tmp_path)
    assert errors == [], errors
    page.context.close()


def _session(page: Any, api: Any, tmp_path: Path) -> None:
    page.click("a.nav-link[href='#/wizard']")
    page.wait_for_selector("#wizard-start")
    page.wait_for_selector("[data-field=current_calibration]:text('not calibrated')")
    assert page.is_hidden("#wizard-session")  # no session since the daemon started

    # not streaming: Start shows the daemon's own refusal
    refusal = api.post("/api/calibration/session", json={"mode": "full"})
    assert refusal.status_code == 409
    page.click("#wizard-start")
    page.wait_for_selector("#wizard-start-error:not([hidden])")
    assert page.inner_text("#wizard-start-error") == refusal.json()["error"]
    assert "not streaming" in page.inner_text("#wizard-start-error")
    assert page.is_hidden("#wizard-session")

    # stream from the wizard page's own button, then start a full session
    page.click("#stream-start")
    page.wait_for_selector("#state[data-state=streaming]", timeout=90_000)
    page.check("#wizard-mode-full")
    page.click("#wizard-start")
    page.wait_for_selector("#wizard-session-head[data-state=collecting]")
    assert page.is_hidden("#wizard-start-panel") and page.is_hidden("#wizard-start-error")
    snap = api.get("/api/calibration/session").json()
    assert snap["mode"] == "full" and snap["cameras"] == ["cam0", "cam1"] and snap["state"] == "collecting"

    # live: instructions (the first the largest), detection previews with corners, coverage and counts grow
    page.wait_for_selector("#wizard-instructions li.wz-first")
    sizes = page.eval_on_selector_all(
        "#wizard-instructions li", "els => els.map(e => parseFloat(getComputedStyle(e).fontSize))"
    )
    assert len(sizes) >= 2 and sizes[0] > sizes[1], sizes
    for cam in ("cam0", "cam1"):
        tile = f".wz-tile[data-camera={cam}]"
        _until(f"{cam} detection preview", partial(_previews, page, tile))
        # the tile counts a preview when it sets the image's source; decoding follows (a loaded machine: later)
        width = _until(
            f"{cam} detection preview decoded",
            lambda tile=tile: page.eval_on_selector(f"{tile} .wz-preview-img", "i => i.naturalWidth"),
            timeout=30,
        )
        assert width == 480  # the daemon's detection preview (corners drawn on it), decoded
    _until("views kept", lambda: int(page.inner_text("[data-field=accepted]")) > 0, timeout=60)
    _until(
        "overall progress",
        lambda: float(page.get_attribute("[data-field=overall_progress]", "data-value")) > 0,
    )
    for cam in ("cam0", "cam1"):
        tile = f".wz-tile[data-camera={cam}]"
        _until(f"{cam} corners seen", partial(_text_not_in, page, f"{tile} [data-field=corners]", ("–", "0")))
        _until(
            f"{cam} coverage",
            partial(_text_not_in, page, f"{tile} [data-field=camera_fraction]", ("–", "0%")),
        )
        # the heat map: every cell painted, those the board has covered in another colour than unseen ones
        rows, cols = (
            len(snap["coverage"]["cameras"][cam]["grid"]),
            len(snap["coverage"]["cameras"][cam]["grid"][0]),
        )
        shown = _until(f"{cam} heat map shows coverage", partial(_covered_heat_map, page, cam, rows, cols))
        grid = api.get("/api/calibration/session").json()["coverage"]["cameras"][cam]["grid"]  # only grows
        assert all(v is not None for row in shown for v in row), shown
        assert all(grid[r][k] > 0 for r in range(rows) for k in range(cols) if shown[r][k] == 1), (
            shown,
            grid,
        )
        assert page.locator(f"{tile} [data-field=missing] li").count() >= 1
    offered = int(page.inner_text("[data-field=offered]"))
    assert offered >= int(page.inner_text("[data-field=accepted]"))
    assert page.locator("[data-field=rejected] li[data-reason]").count() >= 1  # rejections, by reason
    # the co-visibility graph: a node per camera and the pair's edge, dashed until linked (8 shared views)
    assert page.locator("#wizard-graph .wz-node").count() == 2
    edge = "#wizard-graph line[data-pair=cam0-cam1]"
    _until("a view both cameras saw", lambda: api.get("/api/calibration/session").json()["coverage"]["pairs"][0]
           ["shared_views"] >= 1, timeout=60)  # fmt: skip
    _until("edge drawn", lambda: page.locator(edge).count() == 1)
    pair = api.get("/api/calibration/session").json()["coverage"]["pairs"][0]
    if not pair["linked"]:
        assert page.get_attribute(edge, "data-state") == "needed"
        assert page.get_attribute(edge, "stroke-dasharray")  # dashed: still needed
    _touch_targets(page)
    _shot(page, tmp_path / "1-collecting.png")

    # solve (anyway, with a confirm, while coverage is not enough: a 10-pose clip cannot give 20 views), once
    # every camera has the engine's minimum of 4 views; a solve that still fails shows the engine's reason, and
    # Keep collecting goes back to collecting for another try
    for attempt in range(2):
        _until("4 views per camera", partial(_views_per_camera, api, 4 + attempt), timeout=60)
        _solve(page, api)
        page.wait_for_selector(
            "#wizard-session-head[data-state=solved], #wizard-session-head[data-state=failed]", timeout=60_000
        )
        snap = api.get("/api/calibration/session").json()
        if snap["state"] == "solved":
            break
        assert page.inner_text("[data-field=result_error]") == snap["result"]["error"]
        assert page.is_visible("#wizard-resume") and page.is_hidden("#wizard-accept")
        page.click("#wizard-resume")
        page.wait_for_selector("#wizard-session-head[data-state=collecting]")
    assert snap["state"] == "solved", snap["message"]
    page.wait_for_selector("#wizard-result [data-field=result_rms]")
    result = api.get("/api/calibration/session").json()["result"]
    assert page.inner_text("[data-field=result_rms]") == f"{result['rms_px']:.3f} px"
    assert page.inner_text("[data-field=result_board_mm]") == f"{result['board_distance_median_mm']:.2f} mm"
    for cam in ("cam0", "cam1"):
        row = f"#wizard-result-cameras tr[data-camera={cam}]"
        assert page.inner_text(f"{row} [data-field=rms]") == f"{result['per_camera_rms_px'][cam]:.3f} px"
    gt = result["ground_truth"]  # a simulated rig: the solve is compared with the true poses
    assert gt is not None
    assert page.inner_text("[data-field=gt_rotation_median]") == f"{gt['median_rotation_error_deg']:.3f}°"
    assert page.locator("#wizard-warnings li").count() == len(result["warnings"])
    assert page.is_visible("#wizard-accept") and page.is_visible("#wizard-resume")
    assert page.is_hidden("#wizard-solve")
    _touch_targets(page)
    _save_docs_screenshot(_shot(page, tmp_path / "2-solved.png"))

    # accept: installed, the rig's current calibration (API, calibrations list, the rig page's panel)
    page.click("#wizard-accept")
    page.wait_for_selector("#wizard-session-head[data-state=accepted]")
    installed = page.inner_text("[data-field=installed]")
    m = re.fullmatch(r"installed as (cal-\d{4})", installed)
    assert m, installed
    cal_id = m.group(1)
    current = api.get("/api/calibration").json()["current"]
    assert current is not None and current["id"] == cal_id
    assert current["rms_px"] == pytest.approx(result["rms_px"])
    page.wait_for_selector(f"#calibration-versions tr[data-id={cal_id}][data-current=true]")
    # a second version (the same file installed again through the API): Restore brings the first one back
    text = Path(current["path"]).read_text()
    second = api.post("/api/calibration/install", json={"yaml": text, "source": "test"}).json()["id"]
    assert second != cal_id
    page.wait_for_selector(f"#calibration-versions tr[data-id={second}][data-current=true]")
    assert page.locator(f"#calibration-versions tr[data-id={second}] button.wz-restore").count() == 0
    page.once("dialog", lambda d: d.accept())
    page.click(f"#calibration-versions tr[data-id={cal_id}] button.wz-restore")
    page.wait_for_selector(f"#calibration-versions tr[data-id={cal_id}][data-current=true]")
    assert api.get("/api/calibration").json()["current"]["id"] == cal_id
    assert page.is_visible("#wizard-start-panel")  # ready for another session
    _shot(page, tmp_path / "3-accepted.png")
    page.set_viewport_size({"width": 800, "height": 1280})  # a tablet held upright
    assert page.evaluate("document.documentElement.scrollWidth") <= 800
    _touch_targets(page)
    _shot(page, tmp_path / "4-tablet.png")
    page.click("a.nav-link[href='#/rig']")
    page.wait_for_selector(f"#calibration [data-field=calibration_id]:text('{cal_id}')")
    assert page.inner_text("#calibration [data-field=calibration_rms]") == f"{current['rms_px']:.2f} px"
    _check_and_failure_rendering(page)


def _check_and_failure_rendering(page: Any) -> None:
    """A check's verdict with a drifted camera, and a failed solve, through the wizard's result renderer (a check
    session needs 8 views seen by 2 cameras: too slow for this test's budget on a live rig)."""
    shown = page.evaluate(
        """async () => {
            const { Result, Actions } = await import('/static/js/wizard.js');
            const r = new Result();
            r.update({ state: 'checked', mode: 'check', result: null, installed: null, check: {
                verdict: 'drift: cam1 moved (1.90 px)', drifted: ['cam1'],
                cameras: { cam0: { rms_px: 0.17, p95_px: 0.29, rotation_deg: 0.01, translation_mm: 0.08,
                                   drifted: false },
                           cam1: { rms_px: 1.9, p95_px: 3.1, rotation_deg: 0.6, translation_mm: 12.5,
                                   drifted: true } } } });
            const rows = [...r.el.querySelectorAll('#wizard-check-cameras tbody tr')];
            const failed = new Result();
            failed.update({ state: 'failed', mode: 'full', result: { error: 'cam1 shares no views' },
                            check: null, installed: null });
            const a = new Actions({ api: null, notify: () => {} }, () => {});
            a.update({ state: 'failed', mode: 'full', coverage: { enough: false } });
            const visible = ['solve', 'anyway', 'accept', 'resume', 'cancel'].filter((k) => !a[k].hidden);
            return {
                verdict: r.el.querySelector('[data-field=check_verdict]').textContent,
                level: r.el.querySelector('[data-field=check_verdict]').dataset.level,
                drifted: rows.map((tr) => [tr.dataset.camera, tr.dataset.drifted, tr.lastChild.textContent]),
                colour: (() => { document.body.append(r.el); const c = getComputedStyle(
                    r.el.querySelector('tr[data-drifted=true] td')).color; r.el.remove(); return c; })(),
                error: failed.el.querySelector('[data-field=result_error]').textContent,
                visible,
            };
        }"""
    )
    assert shown["verdict"] == "drift: cam1 moved (1.90 px)" and shown["level"] == "bad"
    assert shown["drifted"] == [["cam0", "false", "ok"], ["cam1", "true", "DRIFTED"]]
    assert shown["colour"] == "rgb(255, 92, 108)"  # --bad: the drifted camera's row stands out
    assert shown["error"] == "cam1 shares no views"
    assert shown["visible"] == ["resume", "cancel"]  # a failed solve: keep collecting or cancel
