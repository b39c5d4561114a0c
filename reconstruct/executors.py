"""Where frames run: a local process pool (spawn) or a Ray cluster; the per-frame task both use."""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import traceback
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from capture.errors import TakeFormatError
from reconstruct.errors import JobError, ReconstructError
from reconstruct.jobspec import ResolvedJob
from reconstruct.methods import get_method

log = logging.getLogger(__name__)

# ---------------------------------------------------------------- worker side


_RUNNERS: dict[str, Any] = {}


def run_frame_task(job: dict[str, Any], trigger_index: int) -> dict[str, Any]:
    """Runs one frame in a worker process (local pool or Ray); never raises: failures become a record."""
    rj = ResolvedJob.model_validate(job)
    worker = f"{socket.gethostname()}:{os.getpid()}"
    t0 = time.perf_counter()
    rec: dict[str, Any] = {"trigger_index": trigger_index, "worker": worker}
    try:
        key = rj.model_dump_json()
        runner = _RUNNERS.get(key)
        if runner is None:
            method = get_method(rj.method)
            runner = method.runner(rj, rj.params, rj.context)
            _RUNNERS.clear()  # one job at a time per worker process
            _RUNNERS[key] = runner
        out = runner.run(trigger_index)
        rec.update(status="done", outputs=out.outputs, timings_s=dict(out.timings_s), stats=out.stats)
        if rj.evaluate:
            from reconstruct.evaluation import evaluate_frame

            t1 = time.perf_counter()
            rec["metrics"] = evaluate_frame(Path(rj.out), out.outputs["mesh"], Path(rj.take), trigger_index)
            rec["timings_s"]["evaluate"] = time.perf_counter() - t1
    except (ReconstructError, TakeFormatError) as e:
        rec.update(status="failed", error=str(e))
        log.warning("frame %d failed: %s", trigger_index, e)
    except Exception as e:  # a bug: keep the traceback in the manifest, do not stop the job
        rec.update(status="failed", error=f"{type(e).__name__}: {e}", traceback=traceback.format_exc())
        log.exception("frame %d failed", trigger_index)
    rec.setdefault("timings_s", {})["total"] = time.perf_counter() - t0
    return rec


# ---------------------------------------------------------------- executors


def _init_worker(threads: int) -> None:
    """Each local worker gets its share of the CPUs for OpenMP (Open3D) and OpenCV, so workers do not contend."""
    os.environ["OMP_NUM_THREADS"] = str(threads)
    import cv2

    cv2.setNumThreads(threads)


class LocalExecutor:
    def __init__(self, workers: int) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        n = workers or cpus
        self.workers = n
        self.pool = ProcessPoolExecutor(
            max_workers=n,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(max(1, cpus // n),),
        )

    def run(
        self, job: dict[str, Any], indices: list[int], cancel: threading.Event
    ) -> Iterator[dict[str, Any]]:
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        futures = {self.pool.submit(run_frame_task, job, i): i for i in indices}
        pending = set(futures)
        while pending:
            done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
            for f in done:
                try:
                    yield f.result()
                except BrokenProcessPool as e:
                    yield {
                        "trigger_index": futures[f],
                        "status": "failed",
                        "error": f"worker process died: {e}",
                    }
            if cancel.is_set():
                for f in pending:
                    f.cancel()
                return

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Fails fast on a wrong address (``ray.init`` would retry for minutes)."""
    import socket as _socket

    text = address.removeprefix("ray://")
    host, _, port = text.rpartition(":")
    try:
        with _socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout_s):
            pass
    except (OSError, ValueError) as e:
        raise JobError(
            f"no Ray cluster answers at {address} ({e}): start one with 'ray start --head --port PORT' and pass "
            "--ray-address HOST:PORT"
        ) from e


class RayExecutor:
    def __init__(self, address: str | None) -> None:
        try:
            import ray
        except ImportError as e:
            raise JobError("executor ray needs ray: pip install 'ray[default]'") from e
        self.ray = ray
        if address and address != "auto":
            _check_reachable(address)
        try:
            ray.init(
                address=address or "auto",
                log_to_driver=False,
                ignore_reinit_error=True,
                logging_level=logging.WARNING,
            )
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise JobError(
                f"cannot connect to the Ray cluster at {address or 'auto'} ({e}): start it with 'ray start "
                "--head' and pass its address with --ray-address HOST:PORT"
            ) from e
        self.remote = ray.remote(num_cpus=1, max_retries=0)(run_frame_task)

    def run(
        self, job: dict[str, Any], indices: list[int], cancel: threading.Event
    ) -> Iterator[dict[str, Any]]:
        ray = self.ray
        job_ref = ray.put(job)
        refs = {self.remote.remote(job_ref, i): i for i in indices}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1, timeout=0.5)
            for r in done:
                try:
                    yield ray.get(r)
                except ray.exceptions.RayError as e:
                    yield {"trigger_index": refs[r], "status": "failed", "error": f"ray task failed: {e}"}
            if cancel.is_set():
                for r in pending:
                    ray.cancel(r)
                return

    def close(self) -> None:
        self.ray.shutdown()
