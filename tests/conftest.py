"""Shared test set-up: a persistent anny cache so the body model is built once per machine, not per test."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rig.config import RigConfig

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("ANNY_CACHE_DIR", str(REPO / ".cache" / "anny"))


def pytest_collection_modifyitems(items: list[Any]) -> None:
    """The longest tests first, so parallel workers (scripts/test.sh runs pytest -n) do not end on one of them."""
    first = ("tests/test_demo.py", "tests/reconstruct/test_pifu_train.py", "tests/rig/web/test_page.py")
    items.sort(
        key=lambda item: next((i for i, f in enumerate(first) if item.nodeid.startswith(f)), len(first))
    )


def real_data_dir() -> Path | None:
    """The shared real data (../shared/data/real beside the checkout, or $RIGCAP_REAL_DATA, or /work/shared)."""
    candidates = [
        os.environ.get("RIGCAP_REAL_DATA"),
        REPO.parent / "shared" / "data" / "real",
        "/work/shared/data/real",
    ]
    for c in candidates:
        if c and Path(c).is_dir():
            return Path(c)
    return None


def sim_4cam_at(width: int, height: int) -> RigConfig:
    """configs/rigs/sim-4cam.yaml with every camera's colour and depth at ``width`` x ``height`` (fast renders)."""
    from rig.config import Resolution, load_rig_config

    rig = load_rig_config(REPO / "configs" / "rigs" / "sim-4cam.yaml")
    res = Resolution(width=width, height=height)
    cams = [
        c.model_copy(
            update={
                "colour": c.colour.model_copy(update={"resolution": res}),
                "depth": c.depth.model_copy(update={"resolution": res}),
            }
        )
        for c in rig.cameras
    ]
    return rig.model_copy(update={"cameras": cams})


def two_camera_config(tmp: Path) -> Path:
    """configs/rigs/sim-4cam.yaml cut to its first two cameras, written to ``tmp/rig.yaml``."""
    import yaml

    data = yaml.safe_load((REPO / "configs" / "rigs" / "sim-4cam.yaml").read_text())
    data["name"] = "sim-2cam-test"
    data["cameras"] = data["cameras"][:2]
    path = tmp / "rig.yaml"
    path.write_text(yaml.safe_dump(data))
    return path
