"""``rig sim take``: a take written straight from the simulated world, faster than real time, with ground truth.

Scenarios: ``subject`` (the rig's subjects as configured, boards removed) and ``calibration`` (no subjects; a
board carried through the volume, aprilgrid-6x6 unless another target is named). Frames go through each
camera's device model (clock, timing, faults, trigger) and are written through ``capture``'s writer, exactly
like a recorded take; ``gt/`` holds the truth: camera intrinsics, poses and injected depth errors
(``stereo.depth_error``), and per trigger the subject mesh (PLY), board pose and corners, true times.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import open3d as o3d

from calibration.target_io import load_target
from calibration.targets import AprilGridTarget, CharucoTarget
from capture.manifest import CameraStream, StreamIntrinsics, TakeManifest
from capture.records import FrameRecord
from capture.writer import TakeWriter
from rig import __version__
from rig.config import TARGETS_DIR, RigConfig
from rig.errors import ConfigError
from rig.sim.board import CalibrationBoardConfig, CarriedBoardMotion
from rig.sim.preview import merged_mesh, truth_dict, write_json_atomic
from rig.sim.rigsim import SimRig

log = logging.getLogger(__name__)

Scenario = Literal["subject", "calibration"]
DEFAULT_TARGET = "aprilgrid-6x6"


def load_board_target(target: str | Path) -> AprilGridTarget | CharucoTarget:
    """A target by name (``configs/targets/<name>.yaml``) or file (ours or Kalibr's format)."""
    path = Path(target)
    if not path.is_file():
        path = TARGETS_DIR / f"{target}.yaml"
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in TARGETS_DIR.glob("*.yaml")))
        raise ConfigError(
            f"target '{target}' is neither a target YAML file nor one of configs/targets/: {known}"
        )
    return load_target(path)


def scenario_rig(rig: RigConfig, scenario: Scenario, target: str | Path = DEFAULT_TARGET) -> RigConfig:
    """The rig config with its simulated world set up for the scenario (``target``: the carried board's)."""
    if scenario == "subject":
        sim = rig.sim.model_copy(update={"boards": []})
    else:
        board = CalibrationBoardConfig.model_validate(
            {
                "name": "calibration-board",
                "target": load_board_target(target),
                "motion": CarriedBoardMotion(seed=rig.sim.seed),
            }
        )
        sim = rig.sim.model_copy(update={"subjects": [], "boards": [board]})
    return rig.model_copy(update={"sim": sim})


def write_sim_take(
    rig: RigConfig,
    takes_dir: Path,
    take_id: str,
    scenario: Scenario,
    frames: int,
    *,
    base_dir: Path | None = None,
    notes: str = "",
    progress: Callable[[int, int], None] | None = None,
    target: str | Path = DEFAULT_TARGET,
) -> TakeManifest:
    """Renders ``frames`` triggers of every simulated camera into ``takes_dir/take_id``.

    ``target`` (calibration scenario): the carried board's target, a configs/targets/ name or a YAML file.
    """
    rig = scenario_rig(rig, scenario, target)
    sim = SimRig.from_config(rig, base_dir)
    fps = rig.trigger_box.rate_hz if rig.trigger_box else rig.cameras[0].fps
    cams = []
    for head in sim.world.cameras:
        c, d = head.colour_camera, head.depth_camera
        enc: Literal["jpeg", "h265"] = "jpeg"
        cams.append(
            CameraStream(
                camera_id=head.camera_id,
                colour_encoding=enc,
                colour=StreamIntrinsics(width=c.width, height=c.height, K=c.K.tolist(), dist=list(c.dist)),
                depth=StreamIntrinsics(width=d.width, height=d.height, K=d.K.tolist(), dist=list(d.dist)),
                device_id=f"SIM-{head.camera_id}",
                firmware=f"rigcap-sim {__version__}",
            )
        )
    writer = TakeWriter.create(
        takes_dir,
        take_id,
        rig_config=rig.model_dump(mode="json"),
        cameras=cams,
        notes=notes or f"simulated {scenario} take",
        gt=True,
    )
    gt_dir = takes_dir / take_id / "gt"
    gt_dir.mkdir(exist_ok=True)
    write_json_atomic(gt_dir / "cameras.json", {"cameras": [h.gt_dict() for h in sim.world.cameras]})
    duration = frames / fps
    written = 0
    truth_done: set[int] = set()
    total = frames * len(sim.devices)
    with writer:
        for packet in sim.packets(0.0, duration):
            colour = packet.colour_jpeg
            if colour is None:
                from rig.sim.device import encode_jpeg

                colour = encode_jpeg(packet.colour(), 92)
            writer.write(
                FrameRecord(
                    camera_id=packet.camera_id,
                    sequence=packet.sequence,
                    session=packet.session,
                    trigger_index=packet.trigger_index,
                    device_ts_s=packet.device_ts_s,
                    host_ts_s=packet.host_ts_s,
                    rig_ts_s=packet.host_ts_s,
                    exposure_us=packet.exposure_us,
                    colour_format="jpeg",
                    colour_data=colour,
                    depth_mm=packet.depth_mm,
                )
            )
            key = packet.trigger_index if packet.trigger_index is not None else packet.sequence
            if key not in truth_done and packet.t_exposure_mid_true_s is not None:
                truth_done.add(key)
                _write_truth(sim, gt_dir, key, packet.t_exposure_mid_true_s)
            written += 1
            if progress is not None:
                progress(written, total)
        manifest = writer.close(status="complete", sync_stats={"source": "simulated", "fps": fps})
    return manifest


def _write_truth(sim: SimRig, gt_dir: Path, key: int, t_s: float) -> None:
    truth = sim.world.truth_at(t_s)
    data: dict[str, Any] = truth_dict(truth, key)
    if truth.subject_meshes:
        o3d.io.write_triangle_mesh(gt_dir / f"subject_{key:04d}.ply", merged_mesh(truth.subject_meshes))
    write_json_atomic(gt_dir / f"frame_{key:04d}.json", data)
