"""The shipped PIFu models and TSDF fusion on held-out subjects: every take of a PIFu dataset's ``val`` split.

``rig pifu data`` renders its held-out validation subjects as takes with ground truth (``<data>/takes/val-*``:
seeds disjoint from the training subjects', varied motions, garments incl. skirts). Each take is reconstructed
with ``tsdf``, ``pifu`` and ``pifu-rgbd`` (one local worker, every frame, calibration ``gt``, no background take:
the capture-volume and floor cut only, as the training data) and measured against its truth (accuracy =
reconstruction -> truth, completeness = truth -> reconstruction, Chamfer their mean; cm). Prints per take and
the mean over takes.

    .venv/bin/python -m benchmarks.bench_pifu_heldout --data runs/pifu-data [--json]
        [--methods tsdf,pifu] [--model pifu=runs/pifu/pifu-rgb/best.pt]

``--model METHOD=PATH`` measures another checkpoint or model file than the shipped one (a new training run).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.bench_pifu import METRICS, _figures
from reconstruct.jobs import JobSpec, run_job

METHODS = ("tsdf", "pifu", "pifu-rgbd")


def run(
    data: Path, methods: tuple[str, ...] = METHODS, models: dict[str, Path] | None = None
) -> dict[str, Any]:
    takes = sorted(p for p in (data / "takes").glob("val-*") if (p / "take.json").is_file())
    if not takes:
        raise SystemExit(f"no held-out takes in {data / 'takes'} (val-*): build them with `rig pifu data`")
    result: dict[str, Any] = {
        "data": str(data),
        "methods": list(methods),
        "models": {m: str(p) for m, p in (models or {}).items()},
        "takes": {},
    }
    with tempfile.TemporaryDirectory(prefix="bench-pifu-heldout-") as tmp:
        for take in takes:
            row = {}
            for m in methods:
                params = {"model": str(models[m])} if models and m in models else {}
                spec = JobSpec(take=take, out=Path(tmp) / f"{take.name}-{m}", method=m, calib="gt",
                               evaluate=True, workers=1, params=params)  # fmt: skip
                row[m] = _figures(run_job(spec), m)
            result["takes"][take.name] = row
    result["mean"] = {
        m: {
            k: round(float(np.mean([r[m]["metrics"][k] for r in result["takes"].values()])), 4)
            for k in METRICS
        }
        | {"frame_s": round(float(np.mean([r[m]["frame_s"] for r in result["takes"].values()])), 3)}
        for m in methods
    }
    return result


def table(result: dict[str, Any]) -> str:
    lines = [f"{'take':<10}{'method':<12}" + "".join(f"{c:>20}" for c in (*METRICS, "frame_s"))]
    for name, row in [*result["takes"].items(), ("mean", None)]:
        for m in result["methods"]:
            v = result["mean"][m] if row is None else {**row[m]["metrics"], "frame_s": row[m]["frame_s"]}
            lines.append(f"{name:<10}{m:<12}" + "".join(f"{v[c]!s:>20}" for c in (*METRICS, "frame_s")))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("runs/pifu-data"), help="a PIFu dataset folder")
    ap.add_argument("--json", action="store_true", help="print JSON instead of the table")
    ap.add_argument("--methods", default=",".join(METHODS), help="comma-separated methods to run")
    ap.add_argument(
        "--model", action="append", default=[], metavar="METHOD=PATH", help="another model for a PIFu method"
    )
    args = ap.parse_args(argv)
    methods = tuple(m for m in args.methods.split(",") if m)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        ap.error(f"unknown method(s) {unknown}: choose from {', '.join(METHODS)}")
    models: dict[str, Path] = {}
    for item in args.model:
        method, sep, path = item.partition("=")
        if not sep or method not in ("pifu", "pifu-rgbd") or not Path(path).is_file():
            ap.error(f"--model {item!r}: write pifu=PATH or pifu-rgbd=PATH with an existing file")
        models[method] = Path(path)
    result = run(args.data, methods, models)
    print(json.dumps(result, indent=2) if args.json else table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
