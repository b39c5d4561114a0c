"""Simulated takes shared by the reconstruction tests (rendered once per session)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from reconstruct.jobs import JobSpec, run_job

REPO = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class SimTakes:
    subject: Path  # 4 cameras, clothed subject (shirt and trousers), default depth noise, 2 triggers
    empty: Path  # the same rig with an empty stage, 3 triggers


def make_sim_takes(root: Path, subject_frames: int = 2, empty_frames: int = 3) -> SimTakes:
    from rig.config import load_rig_config
    from rig.sim.garments import TrousersConfig
    from rig.sim.simtake import write_sim_take
    from rig.sim.subject import AnnySubjectConfig

    rig = load_rig_config(REPO / "configs" / "rigs" / "sim-4cam.yaml")
    subject = rig.sim.subjects[0]
    assert isinstance(subject, AnnySubjectConfig)
    subject = subject.model_copy(
        update={"garments": subject.garments.model_copy(update={"bottom": TrousersConfig()})}
    )
    clothed = rig.model_copy(update={"sim": rig.sim.model_copy(update={"subjects": [subject]})})
    empty = rig.model_copy(update={"sim": rig.sim.model_copy(update={"subjects": []})})
    write_sim_take(clothed, root, "subject", "subject", subject_frames)
    write_sim_take(empty, root, "empty", "subject", empty_frames)
    return SimTakes(root / "subject", root / "empty")


def shared_sim_takes(factory: pytest.TempPathFactory) -> SimTakes:
    """The session's simulated takes, rendered once for every test module that asks (read-only for them)."""
    root = factory.getbasetemp() / "shared-sim-takes"
    takes = SimTakes(root / "subject", root / "empty")
    if (takes.subject / "take.json").is_file() and (takes.empty / "take.json").is_file():
        return takes
    root.mkdir(parents=True, exist_ok=True)
    return make_sim_takes(root)


@pytest.fixture(scope="session")
def sim_takes(tmp_path_factory: pytest.TempPathFactory) -> SimTakes:
    return shared_sim_takes(tmp_path_factory)


@pytest.fixture(scope="session")
def job_dir(sim_takes: SimTakes, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("job")
    spec = JobSpec(
        take=sim_takes.subject, out=out, calib="gt", background=sim_takes.empty, evaluate=True, workers=2
    )
    seen: list[int] = []
    manifest = run_job(spec, progress=lambda rec, m: seen.append(rec.trigger_index))
    assert sorted(seen) == [0, 1]
    assert manifest.status == "complete"
    return out
