"""Buried surface of the simulated subjects: the share of the true body surface that lies inside the body itself.

Linear blend skinning lets limbs pass through the trunk; a tracker following the simulated truth would then
have to follow surface through solid flesh. For each subject and clip (its own duration and speed, sampled at
``instants`` evenly spaced times), ``rig.sim.selfcontact.buried_surface`` measures the dressed body's skin
(the true surface of ``gt/subject_NNNN.ply`` less the skirt, eyeballs and mouth), as a share of its area:

- ``buried_pct``: mean and max over the instants;
- ``limbs_pct``, ``folds_pct``, ``within_pct``: the max of each kind (``BodyParts``): a limb in the trunk, the
  head or another limb (what the clips must avoid); creases at the shoulders, hips, elbows, knees and ankles;
  surface folded within one part (the shoe layer pressing the toes together, hair over the ears);
- ``in_skirt_pct_max``: the share of the body's skin inside the skirt's cloth (a hand through the skirt),
  for subjects in a skirt (the skirt itself is not part of the buried share: it is a separate shell kept clear
  of the body every frame);
- ``baseline_*``: the same clips as written, not fitted to the body (no arm limit, no contact correction),
  measured in the same run;
- ``arm_limit_deg`` (how low this body's arms may hang, degrees of abduction from the A-pose; none: straight
  down) and ``contact`` (the contact correction, for clips that touch).

Subjects: the performers of configs/rigs/sim-4cam.yaml (skirt) and sim-8cam.yaml (trousers), and a heavy and
a slim body in sim-8cam's clothes.

    .venv/bin/python benchmarks/run.py buried
    .venv/bin/python benchmarks/bench_buried.py --instants 6 --clips walk_in_place,hands_on_hips
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from rig.config import load_rig_config  # noqa: E402
from rig.sim.body import Phenotype  # noqa: E402
from rig.sim.motion import ClipFit, motion_names  # noqa: E402
from rig.sim.selfcontact import BodyParts, buried_surface, skin_triangles  # noqa: E402
from rig.sim.subject import AnnySubject, AnnySubjectConfig  # noqa: E402

RIGS = REPO / "configs" / "rigs"
HEAVY = Phenotype(gender=0.3, age=0.8, muscle=0.5, weight=1.0, proportions=0.5)
SLIM = Phenotype(gender=0.9, age=0.7, muscle=0.3, weight=0.0, proportions=0.3)


def subjects() -> dict[str, tuple[AnnySubjectConfig, int]]:
    """The measured subjects: name -> (config, seed)."""
    out: dict[str, tuple[AnnySubjectConfig, int]] = {}
    for rig_name in ("sim-4cam", "sim-8cam"):
        rig = load_rig_config(RIGS / f"{rig_name}.yaml")
        config = rig.sim.subjects[0]
        assert isinstance(config, AnnySubjectConfig)
        out[rig_name] = (config, rig.sim.seed)  # the world gives its first subject the world's seed
    base = out["sim-8cam"][0]
    out["heavy"] = (base.model_copy(update={"phenotype": HEAVY, "stature_m": 1.78}), 1)
    out["slim"] = (base.model_copy(update={"phenotype": SLIM, "stature_m": 1.62}), 1)
    return out


def _measure(subject: AnnySubject, parts: BodyParts, skin: np.ndarray, t_s: float) -> tuple[float, ...]:
    body, *skirt = subject.meshes_at(t_s)
    buried = buried_surface(body.vertices_m, skin)
    kinds = parts.kinds(buried)
    in_cloth = 0.0
    if skirt:
        in_cloth = buried_surface(
            body.vertices_m, skin, within=(skirt[0].vertices_m, skirt[0].triangles)
        ).share
    return buried.share, kinds["limbs"], kinds["joint folds"], kinds["within a part"], in_cloth


def _figures(rows: list[tuple[float, ...]], prefix: str = "") -> dict[str, float]:
    a = np.asarray(rows) * 100.0
    return {
        f"{prefix}buried_pct_mean": round(float(a[:, 0].mean()), 3),
        f"{prefix}buried_pct_max": round(float(a[:, 0].max()), 3),
        f"{prefix}limbs_pct_max": round(float(a[:, 1].max()), 3),
        f"{prefix}folds_pct_max": round(float(a[:, 2].max()), 3),
        f"{prefix}within_pct_max": round(float(a[:, 3].max()), 3),
        f"{prefix}in_skirt_pct_max": round(float(a[:, 4].max()), 3),
    }


def run(instants: int = 12, clips: tuple[str, ...] | None = None) -> dict[str, Any]:
    result: dict[str, Any] = {"instants_per_clip": instants}
    for name, (config, seed) in subjects().items():
        per_clip: dict[str, Any] = {}
        for clip in clips or motion_names():
            cfg = config.model_copy(update={"motion": clip, "motion_duration_s": None, "motion_speed": 1.0})
            subject = AnnySubject(cfg, seed)
            baseline = AnnySubject(cfg, seed)
            baseline.fit = ClipFit()  # the clip as written (nothing posed yet: its cache is empty)
            skin = skin_triangles(subject.body.triangles, subject.body.rest_vertices_m.shape[0])
            parts = BodyParts.of(subject.body, subject._regions, skin)
            times = (np.arange(instants) + 0.5) / instants * subject.clip.duration_s
            fitted = [_measure(subject, parts, skin, float(t)) for t in times]
            written = [_measure(baseline, parts, skin, float(t)) for t in times]
            limit = subject.fit.arm_abduction_max_deg
            per_clip[clip] = {
                **_figures(fitted),
                **_figures(written, "baseline_"),
                "arm_limit_deg": round(limit, 1) if math.isfinite(limit) else None,
                "contact": round(subject.fit.contact_amount, 2) if subject.clip.contact else None,
            }
        result[name] = {"phenotype": subject.phenotype.model_dump(), "clips": per_clip}
    return result


def table(result: dict[str, Any]) -> str:
    cols = ("buried_pct_mean", "buried_pct_max", "limbs_pct_max", "folds_pct_max", "within_pct_max")
    cols += ("in_skirt_pct_max",)
    head = f"{'subject':<10}{'clip':<15}" + "".join(
        f"{c.removesuffix('_max').removesuffix('_pct'):>16}" for c in cols
    )
    lines = [head + f"{'baseline mean/max':>20}"]
    for name, v in result.items():
        if not isinstance(v, dict) or "clips" not in v:
            continue
        for clip, f in v["clips"].items():
            vals = "".join(f"{f[c]:>16.2f}" for c in cols)
            base = f"{f['baseline_buried_pct_mean']:.2f} / {f['baseline_buried_pct_max']:.2f}"
            lines.append(f"{name:<10}{clip:<15}{vals}{base:>20}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--instants", type=int, default=12, help="instants measured per clip")
    ap.add_argument("--clips", help="comma-separated clips (default: all)")
    ap.add_argument("--json", action="store_true", help="print JSON instead of the table")
    a = ap.parse_args(argv)
    result = run(a.instants, tuple(a.clips.split(",")) if a.clips else None)
    print(json.dumps(result, indent=2) if a.json else table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
