"""Runs the benchmarks, prints their figures, and writes them as JSON to benchmarks/results/.

    .venv/bin/python benchmarks/run.py            # all
    .venv/bin/python benchmarks/run.py render     # those whose name contains 'render'

Every benchmark measures its baseline in the same run: compare ratios, not absolute times.
"""

from __future__ import annotations

import importlib
import json
import platform
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

BENCHMARKS = [
    "bench_render",
    "bench_realtime",
    "bench_sync",
    "bench_daemon",
    "bench_io",
    "bench_record",
    "bench_take_damage",
    "bench_calibration",
    "bench_fusion",
    "bench_fusion_limits",
    "bench_fusion_params",
    "bench_pifu",
    "bench_jobs",
    "bench_temporal",
    "bench_buried",
]


def main(argv: list[str]) -> int:
    wanted = [b for b in BENCHMARKS if not argv or any(a in b for a in argv)]
    if not wanted:
        print(f"no benchmark matches {argv}; available: {', '.join(BENCHMARKS)}", file=sys.stderr)
        return 2
    out_dir = HERE / "results"
    out_dir.mkdir(exist_ok=True)
    machine = {"python": platform.python_version(), "machine": platform.machine(), "cpus": _cpus()}
    for name in wanted:
        module = importlib.import_module(f"benchmarks.{name}")
        t0 = time.perf_counter()
        result = module.run()
        result["_wall_s"] = round(time.perf_counter() - t0, 2)
        result["_machine"] = machine
        print(f"== {name}")
        print(json.dumps(result, indent=2))
        (out_dir / f"{name}.json").write_text(json.dumps(result, indent=2))
    return 0


def _cpus() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
