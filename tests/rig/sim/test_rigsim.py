"""The whole simulated rig: world + devices + trigger, offline and in real time."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from rig.config import RigConfig, load_rig_config
from rig.packets import FramePacket
from rig.sim.rigsim import SimRig

CONFIGS = Path(__file__).resolve().parents[3] / "configs"


@pytest.fixture(scope="module")
def rig4() -> RigConfig:
    return load_rig_config(CONFIGS / "rigs" / "sim-4cam.yaml")


def test_hardware_synced_rig_renders_every_trigger_on_every_camera(rig4: RigConfig) -> None:
    sim = SimRig.from_config(rig4)
    packets = list(sim.packets(0.0, 0.1))  # 3 triggers at 30 Hz
    by_cam: dict[str, list[FramePacket]] = {}
    for p in packets:
        by_cam.setdefault(p.camera_id, []).append(p)
    assert sorted(by_cam) == ["cam0", "cam1", "cam2", "cam3"]
    triggers = {c: [p.trigger_index for p in ps] for c, ps in by_cam.items()}
    assert all(t == [0, 1, 2] for t in triggers.values()), triggers
    for k in range(3):
        mids = [by_cam[c][k].t_exposure_mid_true_s for c in by_cam]
        assert max(mids) - min(mids) < 10e-6  # FSYNC: exposures within 10 us
        device_ts = [by_cam[c][k].device_ts_s for c in by_cam]
        assert max(device_ts) - min(device_ts) > 1.0  # each device has its own clock
    # the images come from the world: the colour decodes at the configured size and depth sees the subject
    p = by_cam["cam0"][0]
    assert p.colour_jpeg is not None
    img = cv2.imdecode(np.frombuffer(p.colour_jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (800, 1280, 3)
    assert p.depth_mm.shape == (400, 640)
    assert np.any((p.depth_mm > 1500) & (p.depth_mm < 3000))


def test_configured_faults_reach_the_packets(rig4: RigConfig) -> None:
    cams = list(rig4.cameras)
    cams[1] = cams[1].model_copy(
        update={"faults": cams[1].faults.model_copy(update={"drop_sequences": (1,)})}
    )
    rig = rig4.model_copy(update={"cameras": cams})
    sim = SimRig.from_config(rig)
    seqs = sorted(dev_seq for dev_seq in (p.sequence for p in sim.packets(0.0, 0.1) if p.camera_id == "cam1"))
    assert seqs == [0, 2]


def test_free_running_rig_has_no_trigger_index(rig4: RigConfig) -> None:
    rig = rig4.model_copy(update={"trigger_box": None})
    rig = rig.model_copy(update={"cameras": [c.model_copy(update={"sync_role": "off"}) for c in rig.cameras]})
    sim = SimRig.from_config(rig)
    timings = sim.devices["cam0"].schedule(0.0, 0.2, sim.triggers_for("cam0"))
    assert len(timings) >= 5
    assert sim.triggers_for("cam0") is None


def test_real_time_replay_of_the_rig_delivers_every_camera(rig4: RigConfig) -> None:
    sim = SimRig.from_config(rig4)
    clips = sim.render_clips(n_frames=3)
    got: list[FramePacket] = []
    lock = threading.Lock()

    def sink(p: FramePacket) -> None:
        with lock:
            got.append(p)

    replay = sim.replay(clips, sink)
    replay.start()
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        with lock:
            if {p.camera_id for p in got} == set(sim.devices) and len(got) >= 16:
                break
        time.sleep(0.05)
    replay.stop()
    with lock:
        cams = {p.camera_id for p in got}
        n = len(got)
    assert cams == set(sim.devices)
    assert n >= 16
