"""Writes docs/configuration.md from the config models' own field descriptions (a test keeps it current).

.venv/bin/python scripts/gen_config_docs.py          # rewrite docs/configuration.md
.venv/bin/python scripts/gen_config_docs.py --check  # exit 1 if it is out of date
"""

from __future__ import annotations

import sys
import types
import typing
from pathlib import Path
from typing import Any

from pydantic import BaseModel
from pydantic_core import PydanticUndefined

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
OUT = REPO / "docs" / "configuration.md"

HEADER = """# Configuration reference

Generated from the pydantic models by `scripts/gen_config_docs.py` (a test fails when this file is stale).
Every model is frozen and refuses unknown keys; `rig config check FILE` validates a file and names the field
of every mistake. Units are in the field names (`_m`, `_s`, `_us`, `_mm`, `_deg`, `_hz`, `_ppm`).

Examples: `configs/rigs/sim-4cam.yaml`, `configs/rigs/sim-8cam.yaml` (simulated), `configs/rigs/oak-4cam.yaml`
(real OAK-D hardware), `configs/targets/*.yaml` (calibration targets).
"""


def _models_in(annotation: Any) -> list[type[BaseModel]]:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    out: list[type[BaseModel]] = []
    for arg in typing.get_args(annotation):
        out.extend(_models_in(arg))
    return out


def _type_name(annotation: Any) -> str:
    if isinstance(annotation, type):
        return annotation.__name__
    origin = typing.get_origin(annotation)
    if origin is typing.Literal:
        return " \\| ".join(repr(a) for a in typing.get_args(annotation))
    if origin is typing.Annotated:
        return _type_name(typing.get_args(annotation)[0])
    if origin in (typing.Union, types.UnionType):
        return " \\| ".join(_type_name(a) for a in typing.get_args(annotation))
    if origin is not None:
        args = ", ".join(_type_name(a) for a in typing.get_args(annotation))
        return f"{getattr(origin, '__name__', str(origin))}[{args}]"
    return str(annotation).replace("typing.", "")


def _default(field: Any) -> str:
    if field.default is PydanticUndefined:
        if field.default_factory is not None:
            value = field.default_factory()
            return "(see below)" if isinstance(value, BaseModel) else repr(value)
        return "**required**"
    if isinstance(field.default, BaseModel):
        return "(see below)"
    return f"`{field.default!r}`" if field.default is not None else "`None`"


def render(root: type[BaseModel], title: str) -> list[str]:
    lines: list[str] = []
    seen: set[type[BaseModel]] = set()
    queue = [root]
    while queue:
        model = queue.pop(0)
        if model in seen:
            continue
        seen.add(model)
        doc = (model.__doc__ or "").strip().splitlines()[0] if model.__doc__ else ""
        lines += [
            f"### {model.__name__}",
            "",
            doc,
            "",
            "| field | type | default | description |",
            "|---|---|---|---|",
        ]
        for name, field in model.model_fields.items():
            desc = (field.description or "").replace("|", "\\|")
            lines.append(f"| `{name}` | {_type_name(field.annotation)} | {_default(field)} | {desc} |")
            queue.extend(m for m in _models_in(field.annotation) if m not in seen)
        lines.append("")
    return [f"## {title}", "", *lines]


def generate() -> str:
    from calibration.targets import AprilGridTarget, CharucoTarget
    from rig.config import RigConfig

    parts = [HEADER]
    parts += render(RigConfig, "Rig (`configs/rigs/*.yaml`)")
    parts += render(AprilGridTarget, "AprilGrid target (`configs/targets/*.yaml`, `kind: aprilgrid`)")
    parts += render(CharucoTarget, "ChArUco target (`kind: charuco`)")
    return "\n".join(parts).rstrip() + "\n"


def main(argv: list[str]) -> int:
    text = generate()
    if "--check" in argv:
        if not OUT.exists() or OUT.read_text() != text:
            print(f"{OUT} is out of date: run .venv/bin/python scripts/gen_config_docs.py", file=sys.stderr)
            return 1
        return 0
    OUT.write_text(text)
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
