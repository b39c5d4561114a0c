"""Target files: our own yaml (``configs/targets/*.yaml``, ``kind: aprilgrid|charuco``) and Kalibr's.

``load_target`` reads either format and raises ``TargetError`` naming the file and the offending field;
``dump_target`` writes our format back so that it loads to an equal target.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from calibration.errors import TargetError
from calibration.targets import TARGET_ADAPTER, AprilGridTarget, CharucoTarget

_KALIBR_APRILGRID_KEYS = {
    "tagCols": "tag_cols",
    "tagRows": "tag_rows",
    "tagSize": "tag_size_m",
    "tagSpacing": "tag_spacing",
    "codeOffset": "code_offset",
}


def from_kalibr(data: dict[str, Any]) -> AprilGridTarget:
    """A target from the content of a Kalibr target yaml (``target_type: aprilgrid``, tagCols, ...)."""
    kind = data.get("target_type")
    if kind != "aprilgrid":
        raise TargetError(
            f"Kalibr target_type '{kind}' is not supported: only 'aprilgrid' (use a ChArUco config for checkerboards)"
        )
    unknown = sorted(set(data) - set(_KALIBR_APRILGRID_KEYS) - {"target_type"})
    if unknown:
        raise TargetError(
            f"unknown Kalibr aprilgrid keys {unknown}; expected {sorted(_KALIBR_APRILGRID_KEYS)}"
        )
    fields = {_KALIBR_APRILGRID_KEYS[k]: v for k, v in data.items() if k in _KALIBR_APRILGRID_KEYS}
    try:
        return AprilGridTarget.model_validate({"kind": "aprilgrid", **fields})
    except ValidationError as e:
        inverse = {v: k for k, v in _KALIBR_APRILGRID_KEYS.items()}
        raise TargetError(_format_validation("Kalibr aprilgrid", e, inverse)) from e


def _format_validation(source: str, e: ValidationError, rename: dict[str, str] | None = None) -> str:
    rename = rename or {}
    lines = []
    for err in e.errors():
        loc = [str(p) for p in err["loc"] if str(p) not in ("aprilgrid", "charuco")]
        field = ".".join(rename.get(p, p) for p in loc) or "(top level)"
        lines.append(f"  field '{field}': {err['msg']}")
    return f"invalid target in {source}:\n" + "\n".join(lines)


def parse_target(data: Any, source: str = "<data>") -> AprilGridTarget | CharucoTarget:
    """A target from a mapping: our own format (``kind: ...``) or Kalibr's (``target_type: aprilgrid``)."""
    if not isinstance(data, dict):
        raise TargetError(
            f"{source}: a target must be a mapping with a 'kind' field, got {type(data).__name__}"
        )
    if "target_type" in data:
        try:
            return from_kalibr(data)
        except TargetError as e:
            raise TargetError(f"{source}: {e}") from e
    if "kind" not in data:
        raise TargetError(f"{source}: missing field 'kind' (one of: aprilgrid, charuco)")
    try:
        return TARGET_ADAPTER.validate_python(data)
    except ValidationError as e:
        raise TargetError(_format_validation(source, e)) from e


def load_target(path: str | Path) -> AprilGridTarget | CharucoTarget:
    """Loads a target yaml (``configs/targets/*.yaml`` or a Kalibr target file); TargetError names file and field."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise TargetError(f"cannot read target file {p}: {e.strerror or e}") from e
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise TargetError(f"target file {p} is not valid YAML: {e}") from e
    return parse_target(data, source=str(p))


def dump_target(target: AprilGridTarget | CharucoTarget) -> str:
    """The yaml text ``load_target`` reads back to an equal target."""
    return yaml.safe_dump(target.model_dump(mode="json"), sort_keys=False)
