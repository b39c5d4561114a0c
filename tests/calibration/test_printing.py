"""Printable targets at exact size, and the render -> detect self-test of every target definition."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from PIL import Image

from calibration.errors import CalibrationError
from calibration.printing import RULER_STRIP_M, self_test, write_printable
from calibration.target_io import load_target
from calibration.targets import AprilGridTarget, CharucoTarget
from tests.conftest import REPO

TARGETS = sorted((REPO / "configs" / "targets").glob("*.yaml"))


@pytest.mark.parametrize("path", TARGETS, ids=lambda p: p.stem)
def test_every_target_definition_detects_back(path: Path) -> None:
    result = self_test(load_target(path))
    assert result.ok, result
    assert result.median_error_px < 0.25


def test_self_test_catches_a_definition_that_does_not_match_the_print() -> None:
    good = CharucoTarget(
        squares_x=5, squares_y=7, square_size_m=0.04, marker_size_m=0.03, dictionary="DICT_4X4_50"
    )
    swapped = good.model_copy(update={"squares_x": 7, "squares_y": 5})
    assert not self_test(swapped, printed=good, image_width=900).ok
    legacy = good.model_copy(update={"squares_y": 6, "legacy_pattern": True})
    assert not self_test(
        legacy.model_copy(update={"legacy_pattern": False}), printed=legacy, image_width=900
    ).ok
    grid = AprilGridTarget(tag_cols=4, tag_rows=3, tag_size_m=0.05, tag_spacing=0.3)
    assert not self_test(
        grid.model_copy(update={"tag_cols": 3, "tag_rows": 4}), printed=grid, image_width=900
    ).ok
    assert self_test(grid, image_width=900).ok


def test_png_is_exact_size_with_dpi(tmp_path: Path) -> None:
    target = load_target(REPO / "configs" / "targets" / "charuco-5x7.yaml")
    path = write_printable(target, tmp_path / "board.png", dpi=100)
    with Image.open(path) as im:
        w_px, h_px = im.size
        dpi = im.info["dpi"]
    w_m, h_m = target.size_m
    assert abs(w_px - w_m / 0.0254 * 100) <= 1
    assert abs(h_px - (h_m + RULER_STRIP_M) / 0.0254 * 100) <= 1
    assert round(dpi[0]) == 100


def test_pdf_and_svg_have_the_physical_page_size(tmp_path: Path) -> None:
    target = load_target(REPO / "configs" / "targets" / "caliscope-charuco.yaml")
    w_pt = target.size_m[0] / 0.0254 * 72
    h_pt = (target.size_m[1] + RULER_STRIP_M) / 0.0254 * 72
    pdf = write_printable(target, tmp_path / "board.pdf", dpi=100).read_bytes()
    box = re.search(rb"/MediaBox \[ *0 +0 +([0-9.]+) +([0-9.]+) *\]", pdf)
    assert box is not None
    assert float(box.group(1)) == pytest.approx(w_pt, abs=0.01)
    assert float(box.group(2)) == pytest.approx(h_pt, abs=0.01)
    svg = write_printable(target, tmp_path / "board.svg", dpi=100).read_text()
    size = re.search(r'<svg[^>]*width="([0-9.]+)pt" height="([0-9.]+)pt"', svg)
    assert size is not None
    assert float(size.group(1)) == pytest.approx(w_pt, abs=0.01)
    assert float(size.group(2)) == pytest.approx(h_pt, abs=0.01)
    assert "measure this ruler" in svg
    with pytest.raises(CalibrationError, match="unknown print format"):
        write_printable(target, tmp_path / "board.jpg")
