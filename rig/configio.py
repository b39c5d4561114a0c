"""Loading YAML configs into pydantic models with one clear message per mistake, never a traceback.

A message names the file, the field (``cameras[2].colour.encoding``), what was given and what is allowed,
and for an unknown key the nearest valid one ("did you mean 'fps'?").
"""

from __future__ import annotations

import difflib
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from rig.errors import ConfigError

M = TypeVar("M", bound=BaseModel)


def _walk_loc(data: Any, loc: tuple[int | str, ...]) -> tuple[str, Any, Any]:
    """Turns a pydantic error location into ``a.b[2].c``, skipping discriminator tags; also returns the parent
    container and the offending value (or None)."""
    parts: list[str] = []
    node: Any = data
    parent: Any = None
    for key in loc:
        if isinstance(key, int) and isinstance(node, list):
            parts.append(f"[{key}]")
            parent, node = node, node[key] if 0 <= key < len(node) else None
        elif isinstance(node, dict) and key in node:
            parts.append(("." if parts else "") + str(key))
            parent, node = node, node[key]
        elif isinstance(node, dict) and node.get("kind") == key:
            continue  # the union member pydantic tried: not part of the user's path
        elif isinstance(node, dict):
            parts.append(("." if parts else "") + str(key))
            parent, node = node, None
        else:
            # inside a scalar or a type pydantic expanded (e.g. tuple items)
            parts.append(f"[{key}]" if isinstance(key, int) else ("." if parts else "") + str(key))
            parent, node = node, None
    return "".join(parts) or "(top level)", parent, node


def _allowed_fields(model: type[BaseModel], loc: tuple[int | str, ...], data: Any) -> list[str]:
    """Field names valid at the parent of ``loc`` (best effort, for 'did you mean')."""
    current: Any = model
    node: Any = data
    for key in loc[:-1]:
        if isinstance(key, int):
            node = node[key] if isinstance(node, list) and 0 <= key < len(node) else None
            continue
        if isinstance(node, dict) and key not in node and node.get("kind") == key:
            continue
        fields = getattr(current, "model_fields", None)
        if not fields or key not in fields:
            return []
        node = node.get(key) if isinstance(node, dict) else None
        annotation = fields[key].annotation
        current = _model_in(annotation, node)
        if current is None:
            return []
    fields = getattr(current, "model_fields", None)
    return sorted(fields) if fields else []


def _model_in(annotation: Any, node: Any) -> Any:
    """Finds the BaseModel type inside an annotation (list[X], X | None, discriminated unions by ``kind``)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    candidates = [a for a in getattr(annotation, "__args__", ()) if a is not type(None)]
    models = []
    for a in candidates:
        m = _model_in(a, node)
        if m is not None:
            models.append(m)
    if isinstance(node, dict) and "kind" in node:
        for m in models:
            kind = m.model_fields.get("kind")
            if kind is not None and kind.default == node["kind"]:
                return m
    return models[0] if models else None


def format_validation_error(err: ValidationError, data: Any, model: type[BaseModel], source: str) -> str:
    lines = [f"{source}: {err.error_count()} problem{'s' if err.error_count() != 1 else ''}:"]
    for e in err.errors():
        loc = tuple(e["loc"])
        path, _parent, value = _walk_loc(data, loc)
        if e["type"] == "extra_forbidden":
            allowed = _allowed_fields(model, loc, data)
            name = str(loc[-1])
            hint = difflib.get_close_matches(name, allowed, n=1)
            msg = f"unknown field '{name}'"
            if hint:
                msg += f" (did you mean '{hint[0]}'?)"
            if allowed:
                msg += f"; allowed here: {', '.join(allowed)}"
        elif e["type"] == "missing":
            msg = "required field is missing"
        else:
            msg = e["msg"]
            if value is not None and not isinstance(value, dict | list):
                msg += f" (got {value!r})"
        lines.append(f"  {path}: {msg}")
    return "\n".join(lines)


def read_yaml(path: Path) -> Any:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as e:
        raise ConfigError(f"{path}: no such file; check the path (configs live in configs/)") from e
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror}") from e
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e)
        raise ConfigError(f"{path}:{where}: not valid YAML: {problem}") from e


def load_model(model: type[M], path: str | Path) -> M:
    """Reads a YAML file and validates it as ``model``; any mistake raises one ConfigError."""
    p = Path(path)
    data = read_yaml(p)
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping of fields at the top level, got {type(data).__name__}")
    return validate_data(model, data, str(p))


def validate_data(model: type[M], data: Any, source: str) -> M:
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, data, model, source)) from e


def dump_model(config: BaseModel) -> str:
    """YAML text of a validated config (plain data, no class paths), for saving beside artefacts."""
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
