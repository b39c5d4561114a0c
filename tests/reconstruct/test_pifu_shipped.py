"""The shipped PIFu models on a subject they never saw, against TSDF fusion on the same frames.

The simulated take here (tests/reconstruct/conftest.py: the sim-4cam rig's performer in trousers, seed 7,
standing and turning, default depth noise, two frames) is not in the training data (``rig pifu data`` draws its
subjects from the data config's seed). Goals (issue 8): RGB PIFu Chamfer <= 1.0 cm; RGB-D PIFu Chamfer <= 0.5 cm
and a truth-to-reconstruction distance lower than fusion's (it must fill what the cameras miss). This subject
is an easy one: on the dataset's held-out subjects in varied poses (benchmarks/bench_pifu_heldout.py) the RGB
model does not meet its goal (docs/pifu.md).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from reconstruct.jobs import JobSpec, run_job
from reconstruct.jobspec import read_job_manifest
from reconstruct.pifu.checkpoint import load_checkpoint
from reconstruct.pifu_method import shipped_model
from tests.reconstruct.conftest import SimTakes


def _summary(job: Path) -> dict[str, Any]:
    manifest = read_job_manifest(job)
    assert manifest.status == "complete", {k: r.error for k, r in manifest.frames.items()}
    return {k: v["mean"] for k, v in (manifest.evaluation or {})["summary"].items() if isinstance(v, dict)}


@pytest.fixture(scope="module")
def fusion(job_dir: Path) -> dict[str, Any]:
    return _summary(job_dir)  # tsdf, both frames, background model, evaluated


@pytest.mark.parametrize("variant", ["rgb", "rgbd"])
def test_shipped_model_is_small_and_documented(variant: str) -> None:
    path = shipped_model(variant)  # type: ignore[arg-type]
    assert path.stat().st_size < 5_000_000
    ck = load_checkpoint(path, variant=variant)
    assert ck.optimizer is None and ck.train is not None and ck.history
    assert ck.train["net"] == ck.net.model_dump(mode="json")
    readme = (path.parent / "README.md").read_text()
    assert f"configs/reconstruct/pifu-{variant}.yaml" in readme and path.name in readme


@pytest.mark.parametrize(("method", "chamfer_goal"), [("pifu", 1.0), ("pifu-rgbd", 0.5)])
def test_shipped_model_meets_its_goal_on_an_unseen_subject(
    method: str, chamfer_goal: float, sim_takes: SimTakes, fusion: dict[str, Any], tmp_path: Path
) -> None:
    spec = JobSpec(
        take=sim_takes.subject,
        out=tmp_path / method,
        method=method,
        calib="gt",
        background=sim_takes.empty,
        evaluate=True,
        workers=1,
    )
    run_job(spec)
    got = _summary(tmp_path / method)
    print(f"\n{method}: {got}\ntsdf: {fusion}")
    assert got["chamfer_cm"] <= chamfer_goal, got
    assert got["fscore@1cm"] > 0.7, got
    if method == "pifu-rgbd":
        # fills what the cameras miss: closer to every part of the true surface than fusion, as accurate
        assert got["completeness_cm"] < fusion["completeness_cm"], (got, fusion)
        assert got["chamfer_cm"] < fusion["chamfer_cm"], (got, fusion)
        assert got["normal_consistency"] > fusion["normal_consistency"], (got, fusion)
