"""Method ``tsdf-window``: sliding-window fusion as a job method (see :mod:`reconstruct.temporal.window`).

Each frame reads its neighbours (trigger indices t-r .. t+r that the take has) from the take itself, so frames
stay independent: the job resumes per frame and runs on the local pool or Ray like per-frame fusion. A worker
keeps the last few frames it prepared (consecutive frames share neighbours). What the window did is in each
frame's stats (``window``: neighbours used, each one's tracking, and the fallback to per-frame fusion with its
reason when no neighbour could be used).
"""

from __future__ import annotations

import time
from collections import OrderedDict
from pathlib import Path
from typing import Any

from reconstruct.fusion import FusionResult
from reconstruct.meshdata import write_frame_mesh
from reconstruct.methods import FrameOutput, sync_set_of
from reconstruct.temporal.window import Neighbour, WindowFusion, WindowParams, WindowReport
from reconstruct.tsdf_method import TSDFMethod, job_fusion


class _Runner:
    def __init__(self, job: Any, params: dict[str, Any], context: dict[str, Any]) -> None:
        self.job = job
        p = WindowParams.model_validate(params)
        self.take, fusion = job_fusion(job, p, context)
        self.window = WindowFusion(fusion, p)
        self.params = p
        self.triggers = set(self.take.trigger_indices())
        self._prepared: OrderedDict[int, tuple[dict[str, Any], Neighbour]] = OrderedDict()

    def _frame(self, trigger_index: int) -> tuple[dict[str, Any], Neighbour]:
        hit = self._prepared.get(trigger_index)
        if hit is not None:
            self._prepared.move_to_end(trigger_index)
            return hit
        sync_set = sync_set_of(self.take, trigger_index)
        entry = (sync_set, self.window.prepare(sync_set))
        self._prepared[trigger_index] = entry
        while len(self._prepared) > 2 * self.params.radius + 2:
            self._prepared.popitem(last=False)
        return entry

    def fuse(self, trigger_index: int) -> tuple[FusionResult, WindowReport, dict[str, float]]:
        """Frame ``trigger_index`` fused with its window: the result, what the window did, timings (s)."""
        r = self.params.radius
        t0 = time.perf_counter()
        sync_set, centre = self._frame(trigger_index)
        neighbours = []
        for offset in [o for k in range(1, r + 1) for o in (-k, k)]:
            if trigger_index + offset in self.triggers:
                _, nb = self._frame(trigger_index + offset)
                neighbours.append(Neighbour(offset, nb.views, nb.frame))
        t1 = time.perf_counter()
        result, report = self.window.fuse(sync_set, centre, neighbours)
        t2 = time.perf_counter()
        return result, report, {"read": t1 - t0, **report.timings_s, **result.timings_s, "window": t2 - t1}

    def run(self, trigger_index: int) -> FrameOutput:
        result, report, timings = self.fuse(trigger_index)
        t2 = time.perf_counter()
        outputs = {
            "mesh": write_frame_mesh(Path(self.job.out), trigger_index, result.mesh, self.job.mesh_format)
        }
        timings["write"] = time.perf_counter() - t2
        return FrameOutput(outputs, timings, {**result.stats, **report.as_stats()})


class WindowMethod(TSDFMethod):
    """Background preparation as for ``tsdf``; frames fused with their warped neighbours."""

    name = "tsdf-window"
    params_model = WindowParams

    def runner(self, job: Any, params: dict[str, Any], context: dict[str, Any]) -> _Runner:  # type: ignore[override]
        return _Runner(job, params, context)


METHOD = WindowMethod()
