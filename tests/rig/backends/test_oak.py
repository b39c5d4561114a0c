"""The OAK backend: plans, factory calibration through the real SDK's own format, the SDK names the backend uses,
streaming logic over real depthai message queues, and (with ``-m hardware``) real devices."""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from datetime import timedelta
from pathlib import Path
from typing import Any

import cv2
import depthai as dai
import numpy as np
import pytest

import rig.backends.depthai as oak
from calibration.camera import PinholeRadtan
from rig.backends.base import FactoryCalibration
from rig.backends.oak_calibration import (
    FactoryCalibrationError,
    factory_calibration_from_eeprom,
    fit_radtan,
    scale_intrinsics,
    with_stream_intrinsics,
)
from rig.backends.oak_plan import PlanError, plan_pipeline, start_order
from rig.backends.registry import backend_class
from rig.config import OakCameraConfig, load_rig_config
from rig.errors import DeviceError
from rig.packets import FramePacket

REPO = Path(__file__).resolve().parents[3]
OAK_RIG = REPO / "configs" / "rigs" / "oak-4cam.yaml"
S = dai.CameraBoardSocket


def oak_spec(**changes: Any) -> OakCameraConfig:
    base: dict[str, Any] = {"id": "cam0", "device_id": "14442C10D13EABCE00"}
    return OakCameraConfig.model_validate({**base, **changes})


# --- plans ------------------------------------------------------------------------------------------------


def test_every_camera_of_the_oak_rig_plans() -> None:
    rig = load_rig_config(OAK_RIG)
    plans = {c.id: plan_pipeline(c) for c in rig.cameras if isinstance(c, OakCameraConfig)}
    assert sorted(plans) == ["cam0", "cam1", "cam2", "cam3"]
    for plan in plans.values():
        assert plan.colour.socket == "CAM_A" and plan.colour.output_size == (1280, 800) and plan.fps == 30
        assert plan.colour.frame_sync == "INPUT" and plan.device_sync_role == "SLAVE"
        assert plan.colour.manual_exposure == (8000, 400)
        st = plan.stereo
        assert st is not None
        assert (st.left.socket, st.right.socket) == ("CAM_B", "CAM_C")
        assert st.left.frame_sync == st.right.frame_sync == "INPUT"
        assert st.preset == "FAST_ACCURACY" and st.subpixel and st.lr_check and not st.extended_disparity
        assert st.output_size == (640, 400) and st.colour_scale == 2 and st.align_socket == "CAM_A"
        assert st.left.output_size == (
            640,
            400,
        )  # the stereo engine runs at the smallest mode that covers depth
        assert (st.min_depth_mm, st.max_depth_mm) == (350, 8000)
        assert {q.name for q in plan.queues} == {"colour", "depth"}
        assert all(not q.blocking and q.max_size <= 8 for q in plan.queues)
        json.dumps(plan.describe())  # saved next to takes
    assert plans["cam0"].encoder.profile == "MJPEG" and plans["cam0"].encoder.quality == 92
    h265 = plans["cam3"].encoder
    assert h265.profile == "H265_MAIN" and h265.bitrate_kbps == 20000 and h265.keyframe_frequency == 30
    assert plans["cam3"].connection == "poe" and plans["cam3"].device_id == "192.168.1.43"


def test_output_role_drives_fsync_from_the_mono_sensor_and_starts_first() -> None:
    plan = plan_pipeline(oak_spec(sync_role="output"))
    assert plan.device_sync_role == "MASTER"
    assert plan.stereo is not None and plan.stereo.right.frame_sync == "OUTPUT"
    assert plan.colour.frame_sync == "INPUT" and plan.stereo.left.frame_sync == "INPUT"
    off = plan_pipeline(oak_spec(id="cam9", sync_role="off", exposure={"mode": "auto"}))
    assert off.device_sync_role is None and off.colour.manual_exposure is None

    specs = [oak_spec(id="a", sync_role="off"), oak_spec(id="b"), oak_spec(id="m", sync_role="output"),
             oak_spec(id="c")]  # fmt: skip
    assert [s.id for s in start_order(specs)] == ["m", "b", "c", "a"]
    assert [s.id for s in oak.OakBackend().start_order(specs)] == ["m", "b", "c", "a"]


@pytest.mark.parametrize(
    ("changes", "expected"),
    [
        ({"exposure": {"mode": "auto"}}, "set exposure.mode: manual"),
        ({"depth": {"resolution": "500x400"}}, "does not divide colour 1280x800 evenly"),
        ({"depth": {"resolution": "640x200"}}, "does not divide colour 1280x800 evenly"),
        ({"colour": {"resolution": "3840x2160"}, "fps": 60, "depth": {"enabled": False}}, "lower fps to 30"),
        ({"colour": {"resolution": "8000x6000"}, "depth": {"enabled": False}}, "larger than the sensor"),
        ({"depth": {"resolution": "1280x800"}, "fps": 60}, "lower fps to 34"),
        (
            {"colour": {"resolution": "1000x800", "encoding": "h265"}, "depth": {"enabled": False}},
            "multiple of 32",
        ),
        ({"fps": 60, "exposure": {"exposure_us": 20000}}, "does not fit a 16667 us frame"),
        ({"sync_role": "output", "depth": {"enabled": False}}, "only the OV9282 mono sensor can drive FSYNC"),
        ({"colour_socket": "CAM_B"}, "socket of the stereo pair"),
    ],
)
def test_impossible_plans_are_refused_with_what_to_do(changes: dict[str, Any], expected: str) -> None:
    with pytest.raises(PlanError, match=expected) as info:
        plan_pipeline(oak_spec(**changes))
    assert isinstance(info.value, DeviceError)
    assert info.value.camera_id == "cam0" and info.value.fix


def test_plan_and_calibration_modules_import_without_depthai() -> None:
    code = textwrap.dedent(
        """
        import importlib, importlib.abc, sys
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] == "depthai":
                    raise ImportError("depthai imported")
        sys.meta_path.insert(0, Block())
        import rig.backends.oak_plan, rig.backends.oak_calibration
        try:
            import rig.backends.depthai
        except ImportError:
            print("ok")
        """
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().endswith("ok")


# --- factory calibration, in the SDK's own JSON format ----------------------------------------------------

COLOUR_K = [[3075.2, 0.0, 2010.4], [0.0, 3073.9, 1532.6], [0.0, 0.0, 1.0]]  # IMX378 at 4056x3040
COLOUR_DIST = [-0.0815, 0.0212, 0.00041, -0.00027, 0.0046] + [0.0] * 9
LEFT_K = [[798.1, 0.0, 641.3], [0.0, 797.6, 402.2], [0.0, 0.0, 1.0]]  # OV9282 at 1280x800
RIGHT_K = [[800.4, 0.0, 639.7], [0.0, 800.1, 398.5], [0.0, 0.0, 1.0]]
EYE = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]


def sdk_calibration(colour_dist: list[float] = COLOUR_DIST) -> dai.CalibrationHandler:
    """An OAK-D Pro-like EEPROM built with the real SDK's setters."""
    cal = dai.CalibrationHandler()
    cal.setBoardInfo("OAK-D-PRO", "DM9098", "R3M2E3", "", "", "", 0, 0)
    cal.setCameraIntrinsics(S.CAM_A, COLOUR_K, dai.Size2f(4056, 3040))
    cal.setCameraIntrinsics(S.CAM_B, LEFT_K, dai.Size2f(1280, 800))
    cal.setCameraIntrinsics(S.CAM_C, RIGHT_K, dai.Size2f(1280, 800))
    cal.setDistortionCoefficients(S.CAM_A, colour_dist)
    cal.setDistortionCoefficients(S.CAM_B, [-0.2, 0.05] + [0.0] * 12)
    cal.setDistortionCoefficients(S.CAM_C, [-0.21, 0.06] + [0.0] * 12)
    # left -> right: measured 7.48 cm, spec 7.5 cm; right -> colour: 3.75 cm
    cal.setCameraExtrinsics(S.CAM_B, S.CAM_C, EYE, [-7.48, 0.02, 0.01], [-7.5, 0.0, 0.0])
    cal.setCameraExtrinsics(S.CAM_C, S.CAM_A, EYE, [3.74, 0.0, 0.0], [3.75, 0.0, 0.0])
    cal.setStereoLeft(S.CAM_B, EYE)
    cal.setStereoRight(S.CAM_C, EYE)
    return cal


def close_K(model: PinholeRadtan, K: list[list[float]], tol: float = 1e-3) -> bool:
    return bool(np.allclose(model.K, np.asarray(K), atol=tol))


def test_calibration_json_parses_like_the_sdk_reads_it() -> None:
    cal = sdk_calibration()
    eeprom = cal.eepromToJson()
    fc = factory_calibration_from_eeprom(eeprom, "CAM_A", (1280, 800), (640, 400))
    assert (fc.colour.width, fc.colour.height) == (1280, 800)
    assert close_K(fc.colour, cal.getCameraIntrinsics(S.CAM_A, 1280, 800))
    assert fc.depth_aligned is not None and close_K(
        fc.depth_aligned, cal.getCameraIntrinsics(S.CAM_A, 640, 400)
    )
    assert np.allclose(fc.colour.dist, COLOUR_DIST[:5], atol=1e-7)  # float32 in the EEPROM
    expected_cm = cal.getBaselineDistance(S.CAM_C, S.CAM_B, useSpecTranslation=False)
    assert fc.stereo_baseline_m == pytest.approx(expected_cm / 100.0, rel=1e-6)
    assert fc.stereo_baseline_m == pytest.approx(np.linalg.norm([7.48, 0.02, 0.01]) / 100.0, rel=1e-6)
    assert fc.source == "eeprom v7, product OAK-D-PRO, board DM9098, rev R3M2E3"
    # the same through the JSON text, and after a round trip through the SDK's own parser
    again = factory_calibration_from_eeprom(json.dumps(eeprom), "CAM_A", (1280, 800), (640, 400))
    reparsed = dai.CalibrationHandler.fromJson(eeprom).eepromToJson()
    third = factory_calibration_from_eeprom(reparsed, "CAM_A", (1280, 800), (640, 400))
    assert again.colour == fc.colour == third.colour


@pytest.mark.parametrize(
    "size", [(1920, 1080), (4056, 3040), (640, 480), (2000, 1500), (1280, 720), (320, 200)]
)
def test_scaling_to_other_sizes_matches_the_sdk(size: tuple[int, int]) -> None:
    cal = sdk_calibration()
    fx, fy, cx, cy = scale_intrinsics(COLOUR_K, (4056, 3040), size)
    K = cal.getCameraIntrinsics(S.CAM_A, size[0], size[1])
    assert np.allclose([fx, fy, cx, cy], [K[0][0], K[1][1], K[0][2], K[1][2]], atol=1e-3)


def test_negligible_rational_terms_are_dropped_and_real_ones_refitted_or_refused() -> None:
    tiny = COLOUR_DIST[:5] + [1e-7, 0.0, 0.0] + [0.0] * 6
    fc = factory_calibration_from_eeprom(sdk_calibration(tiny).eepromToJson(), "CAM_A", (1280, 800), None)
    assert np.allclose(fc.colour.dist, COLOUR_DIST[:5], atol=1e-7) and "dropped" in fc.source

    rational = [-0.1, 0.02, 0.001, -0.0005, 0.003, 0.3, 0.05, 0.0] + [0.0] * 6
    fit = fit_radtan(COLOUR_K, rational, (4056, 3040), 0.5)
    assert fit.method == "refitted" and fit.max_error_px < 0.5
    # independently: the refitted radtan against OpenCV's full 14-coefficient projection over the image
    model = PinholeRadtan(4056, 3040, 3075.2, 3073.9, 2010.4, 1532.6, fit.dist)
    u, v = np.meshgrid(np.linspace(-0.6, 0.6, 25), np.linspace(-0.45, 0.45, 19))
    rays = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
    full, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), np.asarray(COLOUR_K), np.asarray(rational))
    full = full.reshape(-1, 2)
    inside = (full[:, 0] >= 0) & (full[:, 0] < 4056) & (full[:, 1] >= 0) & (full[:, 1] < 3040)
    assert inside.sum() > 300
    assert np.max(np.linalg.norm(model.project(rays[inside]) - full[inside], axis=1)) < 0.5

    wide = [2.0, 0.5, 0.0, 0.0, 0.01, 2.3, 0.9, 0.05] + [0.0] * 6
    with pytest.raises(FactoryCalibrationError, match="calibrate the camera with the calibration package"):
        factory_calibration_from_eeprom(sdk_calibration(wide).eepromToJson(), "CAM_A", (1280, 800), None)


def test_uncalibrated_socket_and_fisheye_models_are_refused() -> None:
    eeprom = sdk_calibration().eepromToJson()
    with pytest.raises(
        FactoryCalibrationError, match=r"no calibration for CAM_D \(calibrated sockets: CAM_A"
    ):
        factory_calibration_from_eeprom(eeprom, "CAM_D", (1280, 800), None)
    cal = sdk_calibration()
    cal.setCameraType(S.CAM_A, dai.CameraModel.Fisheye)
    with pytest.raises(FactoryCalibrationError, match="not perspective"):
        factory_calibration_from_eeprom(cal.eepromToJson(), "CAM_A", (1280, 800), None)
    with pytest.raises(FactoryCalibrationError, match="eepromToJson"):
        factory_calibration_from_eeprom({"cameraData": [[0, {"width": 4}]]}, "CAM_A", (1280, 800), None)


def intrinsic_matrix(t: dai.ImgTransformation) -> list[list[float]]:
    matrix: list[list[float]] = t.getIntrinsicMatrix()  # type: ignore[no-untyped-call]  # untyped in the stub
    return matrix


def test_stream_intrinsics_from_a_real_img_transformation_override_the_centre_crop_model() -> None:
    fc = factory_calibration_from_eeprom(sdk_calibration().eepromToJson(), "CAM_A", (1280, 800), (640, 400))
    same = dai.ImgTransformation(1280, 800, fc.colour.K.tolist())
    assert with_stream_intrinsics(fc, intrinsic_matrix(same), same.getSize()) is fc
    K = fc.colour.K.copy()
    K[1, 2] += 20.0  # a sensor mode that crops differently
    moved = dai.ImgTransformation(1280, 800, K.tolist())
    out = with_stream_intrinsics(fc, intrinsic_matrix(moved), moved.getSize())
    assert out.colour.cy == pytest.approx(fc.colour.cy + 20.0) and out.colour.dist == fc.colour.dist
    assert out.depth_aligned is not None and out.depth_aligned.cy == pytest.approx(out.colour.cy / 2)
    assert "from the stream" in out.source


# --- the SDK names the backend uses -----------------------------------------------------------------------


def _dai_chain(node: ast.AST) -> list[str] | None:
    parts: list[str] = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name) and node.id == "dai":
        return parts[::-1]
    return None


def _resolve(chain: list[str]) -> Any:
    obj: Any = dai
    for name in chain:
        obj = getattr(obj, name)
    return obj


def _annotation_class(ann: ast.AST | None) -> Any:
    if isinstance(ann, ast.BinOp):  # X | None
        return _annotation_class(ann.left)
    chain = _dai_chain(ann) if ann is not None else None
    return _resolve(chain) if chain else None


def _created_class(value: ast.AST) -> Any:
    """``pipeline.create(dai.node.X)`` or ``pipeline.create(dai.node.X).build(...)``: X."""
    if isinstance(value, ast.Call) and isinstance(value.func, ast.Attribute):
        if value.func.attr == "create" and value.args:
            chain = _dai_chain(value.args[0])
            return _resolve(chain) if chain else None
        if value.func.attr == "build":
            return _created_class(value.func.value)
    return None


def test_every_depthai_name_the_backend_uses_exists_in_the_installed_sdk() -> None:
    tree = ast.parse(Path(oak.__file__).read_text())
    chains = {tuple(c) for n in ast.walk(tree) if (c := _dai_chain(n))}
    assert len(chains) > 40
    missing = [".".join(c) for c in sorted(chains) if not _has_chain(list(c))]
    assert not missing, f"not in depthai {dai.__version__}: {missing}"

    # attributes used on values whose SDK class is known (annotated, or made by pipeline.create)
    checked, unknown = 0, []
    for func in (n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)):
        types: dict[str, Any] = {}
        for a in func.args.args + func.args.kwonlyargs:
            if (cls := _annotation_class(a.annotation)) is not None:
                types[a.arg] = cls
        for n in ast.walk(func):
            if isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name):
                if (cls := _annotation_class(n.annotation)) is not None:
                    types[n.target.id] = cls
            elif (
                isinstance(n, ast.Assign)
                and len(n.targets) == 1
                and isinstance(n.targets[0], ast.Name)
                and (cls := _created_class(n.value)) is not None
            ):
                types[n.targets[0].id] = cls
        for n in ast.walk(func):
            if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id in types:
                checked += 1
                if not hasattr(types[n.value.id], n.attr):
                    unknown.append(f"{func.name}: {n.value.id}.{n.attr} ({types[n.value.id].__name__})")
    assert checked > 40
    assert not unknown, unknown


@pytest.mark.slow
def test_backend_type_checks_against_the_installed_sdk_stubs() -> None:
    """depthai ships typed stubs: mypy --strict checks every call's name, arity and argument types against them."""
    files = [str(REPO / "rig" / "backends" / f) for f in ("depthai.py", "oak_plan.py", "oak_calibration.py")]
    cmd = [sys.executable, "-m", "mypy", "--strict", "--cache-dir", str(REPO / ".cache" / "mypy-oak"), *files]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=REPO)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def _has_chain(chain: list[str]) -> bool:
    try:
        _resolve(chain)
    except AttributeError:
        return False
    return True


def test_sdk_objects_behave_as_the_backend_configures_them() -> None:
    """Calls the backend makes on device-side objects, made on host-side instances of the same classes."""
    control = dai.CameraControl()
    control.setFrameSyncMode(oak.FRAME_SYNC["INPUT"])
    control.setManualExposure(8000, 400)
    assert control.getExposureTime() == timedelta(microseconds=8000) and control.getSensitivity() == 400
    config = dai.StereoDepthConfig()
    config.setDepthUnit(dai.LengthUnit.MILLIMETER)
    config.postProcessing.thresholdFilter.minRange = 350
    config.postProcessing.thresholdFilter.maxRange = 8000
    assert (
        config.postProcessing.thresholdFilter.minRange,
        config.postProcessing.thresholdFilter.maxRange,
    ) == (
        350,
        8000,
    )
    assert set(oak.PRESETS) == {p.upper() for p in ("default", "fast_accuracy", "fast_density", "accuracy",
                                                     "density", "high_detail", "robotics", "face")}  # fmt: skip
    for name in ("Camera", "StereoDepth", "VideoEncoder", "ImageAlign"):
        assert hasattr(dai.node, name)
    for attr in ("initialControl", "requestOutput", "build"):
        assert hasattr(dai.node.Camera, attr)
    for attr in ("left", "right", "depth", "inputAlignTo", "initialConfig"):
        assert hasattr(dai.node.StereoDepth, attr)
    for attr in ("input", "inputAlignTo", "outputAligned"):
        assert hasattr(dai.node.ImageAlign, attr)
    for attr in ("input", "out"):
        assert hasattr(dai.node.VideoEncoder, attr)
    assert hasattr(dai.Node.Output, "link") and hasattr(dai.Node.Output, "createOutputQueue")
    for attr in ("stop", "close", "start", "isRunning"):
        assert hasattr(dai.Pipeline if attr in ("stop", "start", "isRunning") else dai.Device, attr)
    assert hasattr(dai.ChipTemperature, "average") and hasattr(dai.ProfilingData, "numBytesRead")


def test_backend_module_is_the_sdk_user_not_the_sdk() -> None:
    assert vars(oak)["dai"] is dai and Path(dai.__file__).parent.name == "site-packages"
    assert backend_class("oak") is oak.OakBackend


def test_device_info_conversion_and_discovery_without_devices() -> None:
    info = dai.DeviceInfo("14442C10D13EABCE00")
    info.state = dai.XLinkDeviceState.X_LINK_UNBOOTED
    info.protocol = dai.XLinkProtocol.X_LINK_USB_VSC
    info.name = "1.3"
    d = oak._device_info(info)
    assert (d.backend, d.device_id, d.connection, d.state) == (
        "oak",
        "14442C10D13EABCE00",
        "usb",
        "available",
    )
    poe = dai.DeviceInfo("192.168.1.43")
    poe.state = dai.XLinkDeviceState.X_LINK_BOOTED
    p = oak._device_info(poe)
    assert (p.connection, p.state, p.details["address"]) == ("poe", "in use", "192.168.1.43")

    found = oak.OakBackend().discover()
    assert isinstance(found, list) and all(x.backend == "oak" for x in found)


def test_opening_an_absent_device_says_what_is_attached() -> None:
    if oak.OakBackend().discover():
        pytest.skip("an OAK is attached here: the absent-device message is tested on machines without one")
    with pytest.raises(
        DeviceError, match=r"no OAK with id 14442C10D13EABCE00 is attached \(attached: none\)"
    ):
        oak.OakBackend().open(oak_spec())
    with pytest.raises(DeviceError, match="set connection: poe"):
        oak.OakBackend().open(oak_spec(device_id="10.0.0.9", connection="usb"))


# --- streaming, over real depthai message queues fed by the test ------------------------------------------


class HostLink:
    """A Link whose queues are real ``dai.MessageQueue``s: the test plays the device."""

    def __init__(self, with_depth: bool = True, eeprom: Any = None) -> None:
        self.colour_queue: dai.MessageQueue | None = dai.MessageQueue("colour", 64, False)
        self.depth_queue: dai.MessageQueue | None = (
            dai.MessageQueue("depth", 64, False) if with_depth else None
        )
        self._eeprom = eeprom
        self.calls: list[str] = []

    def connect(self) -> None:
        self.calls.append("connect")

    def build(self) -> None:
        self.calls.append("build")

    def start(self) -> None:
        self.calls.append("start")

    def alive(self) -> bool:
        return "close" not in self.calls

    def stats(self) -> oak.LinkStats:
        return oak.LinkStats(47.5, "SUPER", 1000 * len(self.calls))

    def eeprom(self) -> Any:
        return self._eeprom

    def close(self) -> None:
        self.calls.append("close")

    def lose(self) -> None:
        assert self.colour_queue is not None
        self.colour_queue.close()
        if self.depth_queue is not None:
            self.depth_queue.close()


JPEG = bytes(cv2.imencode(".jpg", np.full((80, 128, 3), 90, np.uint8))[1].tobytes())


def send(link: HostLink, seq: int, colour: bool = True, depth: bool = True, t: float = 100.0) -> None:
    if colour:
        e = dai.EncodedFrame()
        e.setData(JPEG)
        e.setProfile(dai.EncodedFrame.Profile.JPEG)
        e.setSequenceNum(seq)
        e.setTimestamp(timedelta(seconds=t + seq / 30))
        e.setTimestampDevice(timedelta(seconds=t - 90 + seq / 30))
        assert link.colour_queue is not None
        link.colour_queue.send(e)
    if depth and link.depth_queue is not None:
        f = dai.ImgFrame()
        f.setType(dai.ImgFrame.Type.RAW16)
        f.setWidth(64)
        f.setHeight(40)
        f.setFrame(np.full((40, 64), 1000 + seq, np.uint16))
        f.setSequenceNum(seq)
        f.setTimestamp(timedelta(seconds=t + seq / 30))
        link.depth_queue.send(f)


class Collector:
    def __init__(self) -> None:
        self.packets: list[FramePacket] = []
        self._cv = threading.Condition()

    def __call__(self, p: FramePacket) -> None:
        with self._cv:
            self.packets.append(p)
            self._cv.notify_all()

    def wait_for(self, n: int, timeout: float = 10.0) -> list[FramePacket]:
        with self._cv:
            self._cv.wait_for(lambda: len(self.packets) >= n, timeout)
            assert len(self.packets) >= n, f"got {len(self.packets)} of {n} packets"
            return list(self.packets)


@pytest.fixture
def streaming() -> Iterator[Callable[..., tuple[oak.OakCamera, list[HostLink], Collector]]]:
    cameras: list[oak.OakCamera] = []

    def make(spec: OakCameraConfig | None = None, links: int = 1, **link_kw: Any):  # type: ignore[no-untyped-def]
        made = [HostLink(**link_kw) for _ in range(links)]
        pending = list(made)
        cam = oak.OakCamera(spec or oak_spec(), link_factory=lambda plan: pending.pop(0), backoff_s=(0.01,))
        sink = Collector()
        cam.start(sink)
        cameras.append(cam)
        return cam, made, sink

    yield make
    for cam in cameras:
        cam.stop()


def test_colour_and_depth_pair_by_sequence_into_packets(streaming: Any) -> None:
    cam, (link,), sink = streaming()
    assert link.calls == ["connect", "build", "start"]
    before = time.monotonic()
    send(link, 0)
    send(link, 1, depth=False)  # depth 1 lost: colour 1 can never pair
    send(link, 2, colour=False)  # depth before colour
    send(link, 2, depth=False)
    send(link, 3)
    packets = sink.wait_for(3)
    assert [p.sequence for p in packets] == [0, 2, 3]
    p = packets[0]
    assert p.camera_id == "cam0" and p.session == 0 and p.trigger_index is None
    assert p.host_ts_s == pytest.approx(100.0) and p.device_ts_s == pytest.approx(10.0)
    assert before <= p.arrival_host_s <= time.monotonic()
    assert p.colour_jpeg == JPEG and p.colour_h265 is None and p.colour().shape == (80, 128, 3)
    assert p.depth_mm.dtype == np.uint16 and p.depth_mm.shape == (40, 64) and int(p.depth_mm[0, 0]) == 1000
    assert int(packets[2].depth_mm[5, 5]) == 1003
    h = cam.health()
    assert h.connected and h.streaming and h.frames_delivered == 3 and h.frames_dropped_device == 1
    assert h.chip_temperature_c == 47.5 and h.usb_speed == "SUPER"


def test_h265_without_depth_and_a_failing_sink() -> None:
    spec = oak_spec(colour={"encoding": "h265"}, depth={"enabled": False})
    link = HostLink(with_depth=False)
    sink = Collector()

    def flaky(p: FramePacket) -> None:
        if p.sequence == 0:
            raise ValueError("sink bug")  # logged with its traceback; streaming goes on
        sink(p)

    cam = oak.OakCamera(spec, link_factory=lambda plan: link)
    cam.start(flaky)
    try:
        for seq in range(3):
            send(link, seq)
        packets = sink.wait_for(2)
    finally:
        cam.stop()
    assert [p.sequence for p in packets] == [1, 2]
    assert packets[0].colour_h265 == JPEG and packets[0].colour_jpeg is None
    assert packets[0].depth_mm.shape == (0, 0)


def test_a_lost_device_reconnects_as_a_new_session(streaming: Any) -> None:
    cam, (first, second), sink = streaming(links=2)
    send(first, 0)
    send(first, 1)
    sink.wait_for(2)
    first.lose()
    deadline = time.monotonic() + 10
    while "start" not in second.calls and time.monotonic() < deadline:
        time.sleep(0.01)
    assert first.calls[-1] == "close" and second.calls == ["connect", "build", "start"]
    send(second, 0)
    send(second, 1)
    packets = sink.wait_for(4)
    assert [(p.session, p.sequence) for p in packets] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    h = cam.health()
    assert h.reconnects == 1 and h.connected and h.frames_dropped_device == 0
    cam.stop()
    cam.stop()  # idempotent
    assert not cam.health().streaming and second.calls[-1] == "close"


def test_factory_calibration_comes_from_the_link_and_the_stream(streaming: Any) -> None:
    eeprom = sdk_calibration().eepromToJson()
    cam, (link,), sink = streaming(eeprom=eeprom)
    fc = cam.factory_calibration()
    assert isinstance(fc, FactoryCalibration) and fc.depth_aligned is not None
    assert (fc.colour.width, fc.depth_aligned.width) == (1280, 640)
    e = dai.EncodedFrame()
    e.setData(JPEG)
    e.setSequenceNum(0)
    K = fc.colour.K.copy()
    K[0, 2] += 12.0
    e.setTransformation(dai.ImgTransformation(1280, 800, K.tolist()))
    assert link.colour_queue is not None
    link.colour_queue.send(e)
    send(link, 0, colour=False)
    sink.wait_for(1)
    moved = cam.factory_calibration()
    assert moved is not None and moved.colour.cx == pytest.approx(fc.colour.cx + 12.0)
    cam.stop()
    assert cam.factory_calibration() is not None  # kept after stop, without reconnecting


def test_stop_then_start_is_a_new_session() -> None:
    first, second = HostLink(), HostLink()
    links = [first, second]
    cam = oak.OakCamera(oak_spec(), link_factory=lambda plan: links.pop(0))
    sink = Collector()
    try:
        cam.start(sink)
        send(first, 0)
        sink.wait_for(1)
        cam.stop()
        cam.start(sink)
        send(second, 0)
        packets = sink.wait_for(2)
    finally:
        cam.stop()
    assert [(p.session, p.sequence) for p in packets] == [(0, 0), (1, 0)]
    assert cam.health().frames_dropped_device == 0


def test_sequence_pairer_keeps_bounded_state() -> None:
    pairer: oak.SequencePairer[str, str] = oak.SequencePairer(True)
    for seq in range(100):  # depth never arrives
        assert pairer.colour(seq, f"c{seq}") == []
    assert len(pairer._colour) <= oak.MAX_PENDING
    assert pairer.depth(99, "d99") == [(99, "c99", "d99")]
    assert pairer.discarded >= 100 - oak.MAX_PENDING


# --- real devices (pytest -m hardware) --------------------------------------------------------------------


def _attached() -> list[Any]:
    devices = [d for d in oak.OakBackend().discover() if d.state.startswith("available")]
    if not devices:
        pytest.skip(
            "no available OAK attached (`rig devices` lists none): attach one to run the hardware tests"
        )
    return devices


def _stream(spec: OakCameraConfig, n: int) -> tuple[oak.OakCamera, list[FramePacket]]:
    cam = oak.OakBackend().open(spec)
    sink = Collector()
    cam.start(sink)
    try:
        packets = sink.wait_for(n, timeout=30.0)
    finally:
        cam.stop()
    return cam, packets[:n]


@pytest.mark.hardware
def test_hardware_first_device_streams_30_paired_frames() -> None:
    dev = _attached()[0]
    spec = oak_spec(id="hw0", device_id=dev.device_id, connection=dev.connection, sync_role="off")
    cam, packets = _stream(spec, 30)
    seqs = [p.sequence for p in packets]
    assert seqs == sorted(seqs) and len(set(seqs)) == 30
    dev_ts = np.array([p.device_ts_s for p in packets])
    assert np.all(np.diff(dev_ts) > 0)
    assert np.median(np.diff(dev_ts)) == pytest.approx(1 / 30, rel=0.1)
    for p in packets:
        assert p.depth_mm.shape == (400, 640) and p.depth_mm.dtype == np.uint16
        assert (
            0 <= p.arrival_host_s - p.host_ts_s < 0.5
        )  # host-synced timestamps are on time.monotonic()'s clock
        assert p.exposure_us == pytest.approx(8000, rel=0.05) and p.iso is not None
    assert packets[0].colour().shape == (800, 1280, 3)
    assert np.count_nonzero(packets[-1].depth_mm) > 0.2 * 640 * 400
    fc = cam.factory_calibration()
    assert fc is not None and fc.colour.fx > 0 and fc.stereo_baseline_m is not None
    assert 0.03 < fc.stereo_baseline_m < 0.2
    h = cam.health()
    assert h.frames_delivered >= 30 and h.chip_temperature_c is not None


@pytest.mark.hardware
def test_hardware_two_fsync_wired_devices_expose_together() -> None:
    devices = _attached()
    if len(devices) < 2:
        pytest.skip("needs two attached OAKs")
    if os.environ.get("RIGCAP_FSYNC_WIRED") != "1":
        pytest.skip("set RIGCAP_FSYNC_WIRED=1 once the two OAKs' FSYNC lines are wired together")
    master = oak_spec(id="hwm", device_id=devices[0].device_id, sync_role="output")
    follower = oak_spec(id="hws", device_id=devices[1].device_id, sync_role="input")
    results: dict[str, list[FramePacket]] = {}
    threads = []
    for spec in oak.OakBackend().start_order([follower, master]):
        assert isinstance(spec, OakCameraConfig)
        t = threading.Thread(target=lambda s=spec: results.__setitem__(s.id, _stream(s, 60)[1]))
        t.start()
        threads.append(t)
        time.sleep(1.0)  # the master runs before the follower starts
    for t in threads:
        t.join(60)
    a = np.array([p.host_ts_s for p in results["hwm"]])
    b = np.array([p.host_ts_s for p in results["hws"]])
    spread = np.array([np.min(np.abs(a - t)) for t in b[len(b) // 2 :]])
    assert np.median(spread) < 1e-3  # FSYNC: sensors within 10 us; host clock sync adds < 200 us per device
