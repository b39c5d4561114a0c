"""Target geometry, printed pattern and detection: checked against OpenCV 5 and against real prints."""

from __future__ import annotations

import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.detect import DetectionError, TargetDetection, detect_target
from calibration.errors import CalibrationError, TargetError
from calibration.target_io import dump_target, from_kalibr, load_target, parse_target
from calibration.targets import AprilGridTarget, CharucoTarget
from tests.conftest import real_data_dir

REPO = Path(__file__).resolve().parents[2]
TARGETS = REPO / "configs" / "targets"
REAL = real_data_dir() or REPO.parent / "shared" / "data" / "real"
EUROC = REAL / "aprilgrid-frames" / "EuRoC.png"
CALISCOPE = REAL / "caliscope-charuco-4cam"

# only where the real data is genuinely absent (a checkout without ../shared): never on the project's machines
needs_real = pytest.mark.skipif(not REAL.is_dir(), reason=f"shared real data not found at {REAL}")


def _kalibr_6x6() -> AprilGridTarget:
    t = load_target(TARGETS / "aprilgrid-6x6.yaml")
    assert isinstance(t, AprilGridTarget)
    return t


def _charuco(name: str = "charuco-5x7") -> CharucoTarget:
    t = load_target(TARGETS / f"{name}.yaml")
    assert isinstance(t, CharucoTarget)
    return t


# -- geometry -------------------------------------------------------------------------------------------------
def test_aprilgrid_geometry_follows_kalibr() -> None:
    t = _kalibr_6x6()
    s, g = 0.088, 0.088 * 0.3
    assert t.n_corners == 144
    assert np.array_equal(t.corner_ids, np.arange(144))  # tag_id * 4 + k, unique and dense
    pts = t.corner_points_m
    assert np.all(pts[:, 2] == 0.0)
    # tag 0 sits at the origin, bottom left; corner k as OpenCV reports it: BR, BL, TL, TR (y up)
    np.testing.assert_allclose(pts[:4, :2], [[s, 0], [0, 0], [0, s], [s, s]], atol=1e-12)
    np.testing.assert_allclose(pts[4:8] - pts[0:4], np.tile([s + g, 0, 0], (4, 1)), atol=1e-12)  # tag 1: +x
    np.testing.assert_allclose(pts[24:28] - pts[0:4], np.tile([0, s + g, 0], (4, 1)), atol=1e-12)  # tag 6: +y
    # outline: 6 tags, 7 gaps (5 between tags, 2 outer corner squares), white margin on both sides
    assert t.size_m == pytest.approx((6 * s + 7 * g + 2 * 0.02,) * 2)
    assert t.outline_m[0] == pytest.approx(-g - 0.02)
    np.testing.assert_allclose(t.board_points([5, 0]), pts[[5, 0]])
    with pytest.raises(TargetError, match="corner id 144"):
        t.board_points([144])


@pytest.mark.parametrize(("sx", "sy", "legacy"), [(5, 7, False), (5, 6, False), (5, 6, True), (6, 4, True)])
def test_charuco_geometry_matches_opencv_board(sx: int, sy: int, legacy: bool) -> None:
    t = CharucoTarget(
        squares_x=sx, squares_y=sy, square_size_m=0.04, marker_size_m=0.03, dictionary="DICT_4X4_50",
        legacy_pattern=legacy,
    )  # fmt: skip
    board = t.opencv_board()
    assert t.n_corners == (sx - 1) * (sy - 1)
    assert len(np.unique(t.corner_ids)) == t.n_corners
    np.testing.assert_allclose(t.corner_points_m, board.getChessboardCorners(), atol=1e-7)
    ids, corners = t.marker_corners_m()
    np.testing.assert_array_equal(ids, board.getIds().ravel())
    np.testing.assert_allclose(corners, np.asarray(board.getObjPoints()), atol=1e-7)
    spacing = np.diff(t.corner_points_m[: sx - 1, 0])
    np.testing.assert_allclose(spacing, 0.04)


def test_charuco_texture_is_opencvs_board_image() -> None:
    """The rasteriser prints exactly what ``CharucoBoard.generateImage`` prints (layouts old and new)."""
    for legacy in (False, True):
        t = CharucoTarget(
            squares_x=5, squares_y=6, square_size_m=0.04, marker_size_m=0.03, dictionary="DICT_4X4_50",
            legacy_pattern=legacy, margin_m=0.0,
        )  # fmt: skip
        ppm = 2000.0  # 80 px squares, 10 px marker bits: every edge on a pixel edge
        mine = t.render_texture(ppm, supersample=2)
        ref = t.opencv_board().generateImage((mine.shape[1], mine.shape[0]), marginSize=0, borderBits=1)
        assert mine.shape == (480, 400)
        assert np.mean(mine == ref) > 0.999


def test_sample_reads_the_printed_pattern() -> None:
    t = _kalibr_6x6()
    s, g = t.tag_size_m, t.gap_m
    pts = np.array(
        [
            [-g / 2, -g / 2],  # corner square below-left of tag 0: black
            [s + g / 2, s / 2],  # gap between tags 0 and 1: white
            [0.05 * s, 0.5 * s],  # tag 0's 2-bit border: black
            [-g - 0.01, 0.3],  # margin: white
            [10.0, 10.0],  # beyond the board: margin colour
        ]
    )
    np.testing.assert_array_equal(t.sample(pts), [0, 1, 0, 1, 1])
    c = _charuco()
    sq = c.square_size_m
    v = c.sample(np.array([[sq / 2, sq / 2], [1.5 * sq, 0.02 * sq], [-0.005, 0.1]]))
    np.testing.assert_array_equal(v, [0, 1, 1])  # black square (0, 0); white rim around marker 0; margin
    inv = c.model_copy(update={"inverted": True})
    pts = np.random.default_rng(0).uniform(-0.01, 0.2, (500, 2))
    np.testing.assert_array_equal(inv.sample(pts), 1.0 - c.sample(pts))
    with pytest.raises(TargetError, match=r"\(K, 2\)"):
        t.sample(np.zeros(3))


# -- render then detect ---------------------------------------------------------------------------------------
def _padded(tex: np.ndarray, pad: int = 30) -> np.ndarray:
    return cv2.copyMakeBorder(tex, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=128)


@pytest.mark.parametrize(
    ("name", "ppm"),
    [
        ("aprilgrid-6x6", 1333.0),
        ("aprilgrid-a3", 2000.0),
        ("charuco-5x7", 2222.0),
        ("caliscope-charuco", 1800.0),
    ],
)
def test_every_target_renders_and_detects_exactly(name: str, ppm: float) -> None:
    """Every corner is found, at its exact position to < 0.3 texture pixels (edges not on pixel edges)."""
    t = load_target(TARGETS / f"{name}.yaml")
    pad = 30
    det = detect_target(t, _padded(t.render_texture(ppm, supersample=4), pad))
    np.testing.assert_array_equal(det.corner_ids, t.corner_ids)
    np.testing.assert_allclose(det.board_points_m, t.corner_points_m)
    expected = t.texture_pixels(t.corner_points_m, ppm) + pad
    err = np.linalg.norm(det.image_points_px - expected, axis=1)
    assert err.max() < 0.3, f"{name}: corner error median {np.median(err):.3f} max {err.max():.3f} px"


def test_aprilgrid_needs_two_border_bits() -> None:
    """The classic trap: OpenCV's default markerBorderBits = 1 does not see Kalibr's tags."""
    t = load_target(TARGETS / "aprilgrid-a3.yaml")
    img = _padded(t.render_texture(1500.0, supersample=2))
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    _c, ids, _r = cv2.aruco.ArucoDetector(dictionary, cv2.aruco.DetectorParameters()).detectMarkers(img)
    assert ids is None or len(ids) <= 1
    assert len(detect_target(t, img).marker_ids) == t.n_tags


def test_detection_input_errors_and_empty_frames() -> None:
    t = _kalibr_6x6()
    with pytest.raises(DetectionError, match="8-bit"):
        detect_target(t, np.zeros((100, 100), np.float32))
    with pytest.raises(DetectionError, match="shape"):
        detect_target(t, np.zeros((100, 100, 2), np.uint8))
    assert isinstance(DetectionError("x"), CalibrationError)
    empty = detect_target(t, np.full((200, 300, 3), 90, np.uint8))
    assert empty.empty and empty.image_points_px.shape == (0, 2) and empty.board_points_m.shape == (0, 3)


# -- real prints ----------------------------------------------------------------------------------------------
@needs_real
def test_euroc_aprilgrid_all_tags_with_two_border_bits() -> None:
    grey = cv2.imread(str(EUROC), cv2.IMREAD_GRAYSCALE)
    t = _kalibr_6x6()
    det = detect_target(t, grey)
    assert sorted(det.marker_ids.tolist()) == list(range(36))
    assert len(det) == 144
    plain = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11))
    _c, ids, _r = plain.detectMarkers(grey)
    assert ids is None or len(ids) <= 1  # default markerBorderBits = 1


@needs_real
@pytest.mark.parametrize(
    ("image", "cols", "offsets", "tags"),
    [
        ("EuRoC.png", 6, (0,), 36),
        ("TUM_VI.png", 6, (0,), 36),  # fisheye, 1024 x 1024
        ("right.png", 6, (0,), 36),  # fisheye, the board at the image's edge: aruco alone finds 20
        ("r45.png", 6, (0,), 36),
        ("top.png", 6, (0,), 36),  # aruco alone: 19, the top row touches the image border
        ("top_right.png", 6, (0,), 36),  # aruco alone: 14
        ("iphone.png", 11, (0,), 66),  # an 11 x 6 grid on a monitor, 1920 x 1080
        ("two_boards.png", 6, (0, 36), 72),  # two grids, tags 0-35 and 36-71
    ],
)
def test_real_aprilgrid_frames_every_tag_found(
    image: str, cols: int, offsets: tuple[int, ...], tags: int
) -> None:
    """The counts of ../shared/data/real/README.md: every tag of every grid, each corner on its own tag."""
    grey = cv2.imread(str(REAL / "aprilgrid-frames" / image), cv2.IMREAD_GRAYSCALE)
    found = 0
    for off in offsets:
        t = AprilGridTarget(tag_cols=cols, tag_rows=6, tag_size_m=0.088, tag_spacing=0.3, code_offset=off)
        det = detect_target(t, grey)
        ids = det.marker_ids.tolist()
        assert sorted(ids) == list(range(off, off + t.n_tags)), (image, sorted(set(t.tag_ids) - set(ids)))
        found += len(ids)
        assert len(det) >= 4 * t.n_tags - 4  # a corner or so may sit outside the image
        # each tag read through the homography of its 4 corners shows the printed bits (measured: all cells but
        # one, of one tag of top.png)
        agree = _pattern_agreement(t, det, grey)
        assert min(agree.values()) >= 0.97, (image, {k: v for k, v in agree.items() if v < 0.97})
    assert found == tags


def _pattern_agreement(t: AprilGridTarget, det: TargetDetection, grey: np.ndarray) -> dict[int, float]:
    """Per tag, the share of its 10 x 10 cells (bits and border) whose grey level matches the print."""
    n = 10  # 6 data bits + 2 x 2 border bits
    cells = (np.arange(n) + 0.5) / n * t.tag_size_m
    gx, gy = np.meshgrid(cells, cells)
    out = {}
    for tag in det.marker_ids.tolist():
        sel = det.corner_ids // 4 == tag
        if sel.sum() < 4:
            continue
        H, _ = cv2.findHomography(det.board_points_m[sel, :2], det.image_points_px[sel])
        idx = tag - t.code_offset
        origin = np.array([idx % t.tag_cols, idx // t.tag_cols]) * t.pitch_m
        board_xy = np.stack([gx.ravel(), gy.ravel()], axis=1) + origin
        px = cv2.perspectiveTransform(board_xy[None], H)[0].astype(np.float32)
        seen = cv2.remap(grey, px[:, :1].T.copy(), px[:, 1:].T.copy(), cv2.INTER_LINEAR).ravel().astype(float)
        bits = seen > 0.5 * (seen.min() + seen.max())
        out[tag] = float(np.mean(bits == (t.sample(board_xy) > 0.5)))
    return out


@needs_real
def test_euroc_print_matches_our_pattern_and_corner_order() -> None:
    """Each real tag, read through the homography of its 4 corners, has exactly the bits ``sample`` prints."""
    grey = cv2.imread(str(EUROC), cv2.IMREAD_GRAYSCALE)
    t = _kalibr_6x6()
    det = detect_target(t, grey)
    n = 10  # 6 data bits + 2 x 2 border bits
    cells = (np.arange(n) + 0.5) / n * t.tag_size_m
    gx, gy = np.meshgrid(cells, cells)
    agree = []
    for tag in det.marker_ids:
        sel = det.corner_ids // 4 == tag
        H, _ = cv2.findHomography(det.board_points_m[sel, :2], det.image_points_px[sel])
        origin = np.array([tag % 6, tag // 6]) * t.pitch_m
        board_xy = np.stack([gx.ravel(), gy.ravel()], axis=1) + origin
        px = cv2.perspectiveTransform(board_xy[None], H)[0].astype(np.float32)
        seen = cv2.remap(grey, px[:, :1].T.copy(), px[:, 1:].T.copy(), cv2.INTER_LINEAR).ravel().astype(float)
        bits = seen > 0.5 * (seen.min() + seen.max())
        agree.append(np.mean(bits == (t.sample(board_xy) > 0.5)))
    assert min(agree) == 1.0
    # and the corner ids run along the grid: tag + 1 is along +x, tag + 6 along +y, as on the board
    c = {int(k): det.image_points_px[det.corner_ids // 4 == k].mean(axis=0) for k in det.marker_ids}
    ex, ey = c[1] - c[0], c[6] - c[0]
    corners0 = det.image_points_px[:4] - c[0]
    local = np.linalg.solve(np.stack([ex, ey], axis=1), corners0.T).T
    np.testing.assert_array_equal(np.sign(local), [[1, -1], [-1, -1], [-1, 1], [1, 1]])


def _caliscope_frame(cam: int, index: int) -> np.ndarray:
    cap = cv2.VideoCapture(str(CALISCOPE / "calibration" / "extrinsic" / f"cam_{cam}.mp4"))
    cap.set(cv2.CAP_PROP_POS_FRAMES, index)
    ok, frame = cap.read()
    cap.release()
    assert ok, f"cannot read frame {index} of cam_{cam}.mp4"
    return np.asarray(frame)


@needs_real
def test_caliscope_inverted_charuco_real_frames() -> None:
    t = _charuco("caliscope-charuco")
    frame = _caliscope_frame(0, 90)
    det = detect_target(t, frame)
    assert len(det) == 12 and len(det.marker_ids) == 10
    # the geometry is right: through the published intrinsics the corners are a homography of the board
    cam = tomllib.loads((CALISCOPE / "camera_array.toml").read_text())["cameras"]["0"]
    K, dist = np.asarray(cam["matrix"]), np.asarray(cam["distortions"])
    und = cv2.undistortPoints(det.image_points_px.reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
    H, _ = cv2.findHomography(det.board_points_m[:, :2], und)
    resid = np.linalg.norm(cv2.perspectiveTransform(det.board_points_m[None, :, :2], H)[0] - und, axis=1)
    assert np.median(resid) < 0.3
    # the traps: rows and columns swapped, or the inversion forgotten, find nothing
    assert detect_target(t.model_copy(update={"squares_x": 5, "squares_y": 4}), frame).empty
    assert detect_target(t.model_copy(update={"inverted": False}), frame).empty


# -- files ----------------------------------------------------------------------------------------------------
def test_every_target_config_loads_and_round_trips(tmp_path: Path) -> None:
    files = sorted(TARGETS.glob("*.yaml"))
    assert {f.stem for f in files} >= {"aprilgrid-6x6", "aprilgrid-a3", "charuco-5x7", "caliscope-charuco"}
    for f in files:
        t = load_target(f)
        out = tmp_path / f.name
        out.write_text(dump_target(t))
        assert load_target(out) == t
    cal = _charuco("caliscope-charuco")
    assert (cal.squares_x, cal.squares_y, cal.dictionary, cal.inverted) == (4, 5, "DICT_4X4_1000", True)
    assert cal.marker_size_m == pytest.approx(0.75 * cal.square_size_m)


def test_kalibr_yaml_is_accepted(tmp_path: Path) -> None:
    p = tmp_path / "april_6x6.yaml"
    p.write_text(
        "target_type: 'aprilgrid' #gridtype\ntagCols: 6\ntagRows: 6\ntagSize: 0.088\ntagSpacing: 0.3\ncodeOffset: 0\n"
    )
    t = load_target(p)
    assert t == _kalibr_6x6()
    assert from_kalibr(_kalibr_6x6().to_kalibr()) == t
    with pytest.raises(TargetError, match="checkerboard"):
        parse_target({"target_type": "checkerboard", "targetRows": 7})
    with pytest.raises(TargetError, match="tagSize"):
        parse_target(
            {"target_type": "aprilgrid", "tagCols": 6, "tagRows": 6, "tagSize": -1, "tagSpacing": 0.3}
        )


@pytest.mark.parametrize(
    ("text", "field", "hint"),
    [
        ("kind: aprilgrid\ntag_cols: 6\ntag_rows: 6\ntag_size_m: 0.088\n", "tag_spacing", "Field required"),
        (
            "kind: aprilgrid\ntag_cols: 6\ntag_rows: 6\ntag_size: 0.088\ntag_spacing: 0.3\n",
            "tag_size",
            "Extra",
        ),
        (
            "kind: charuco\nsquares_x: 5\nsquares_y: 7\nsquare_size_m: 0.04\nmarker_size_m: 0.03\ndictionary: DICT_4x4_50\n",
            "dictionary",
            "DICT_4X4_50",
        ),
        (
            "kind: charuco\nsquares_x: 5\nsquares_y: 7\nsquare_size_m: 0.04\nmarker_size_m: 0.05\ndictionary: DICT_4X4_50\n",
            "top level",
            "smaller than square_size_m",
        ),
        (
            "kind: charuco\nsquares_x: 20\nsquares_y: 20\nsquare_size_m: 0.04\nmarker_size_m: 0.03\ndictionary: DICT_4X4_50\n",
            "top level",
            "larger dictionary",
        ),
        ("kind: chessboard\nrows: 5\n", "kind", "aprilgrid"),
        ("tag_cols: 6\n", "kind", "missing"),
        ("kind: aprilgrid\ntag_cols: [6\n", "YAML", "YAML"),
    ],
)
def test_bad_target_file_names_file_and_field(tmp_path: Path, text: str, field: str, hint: str) -> None:
    p = tmp_path / "broken-target.yaml"
    p.write_text(text)
    with pytest.raises(TargetError) as info:
        load_target(p)
    msg = str(info.value)
    assert "broken-target.yaml" in msg and field in msg and hint in msg, msg


def test_targets_compare_by_value_after_use() -> None:
    a, b = _kalibr_6x6(), _kalibr_6x6()
    assert a.corner_points_m is not None and b.sample(np.zeros((1, 2))) is not None
    assert a == b and hash(a) == hash(b)
    assert a != a.model_copy(update={"margin_m": 0.03})


def test_missing_target_file() -> None:
    with pytest.raises(TargetError, match=r"no-such-target\.yaml"):
        load_target(TARGETS / "no-such-target.yaml")
