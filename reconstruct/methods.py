"""Reconstruction methods, registered by name with lazy imports (PIFu and temporal fusion plug in here).

A method validates its parameters, prepares shared inputs once in the job's parent process (e.g. a background
model written into the job folder), and builds a per-process :class:`FrameRunner` that turns one trigger index
into output files. The job machinery (:mod:`reconstruct.jobs`) does the rest: frames, executors, manifest.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from pydantic import BaseModel

from reconstruct.errors import JobError


@dataclass(frozen=True, slots=True)
class FrameOutput:
    """What one frame produced: output files (relative to the job folder), timings (s), statistics."""

    outputs: dict[str, str]
    timings_s: dict[str, float]
    stats: dict[str, Any]


class FrameRunner(Protocol):
    def run(self, trigger_index: int) -> FrameOutput: ...


class Method(Protocol):
    """A reconstruction method. ``params`` below are the validated ``params_model`` dumped to JSON."""

    name: str
    params_model: type[BaseModel]

    def prepare(self, job: Any, params: dict[str, Any]) -> dict[str, Any]:
        """Parent side, once per job: returns extra context (JSON) every runner receives."""
        ...

    def runner(self, job: Any, params: dict[str, Any], context: dict[str, Any]) -> FrameRunner:
        """Worker side, once per process and job."""
        ...


@dataclass(frozen=True, slots=True)
class MethodInfo:
    name: str
    module: str  # imported on first use; exposes the method as ``attr``
    description: str
    attr: str = "METHOD"


METHODS: dict[str, MethodInfo] = {
    "tsdf": MethodInfo(
        "tsdf", "reconstruct.tsdf_method", "per-frame multi-view TSDF fusion (Open3D VoxelBlockGrid)"
    ),
    "tsdf-window": MethodInfo(
        "tsdf-window",
        "reconstruct.window_method",
        "sliding-window TSDF fusion: each frame fused with its neighbours' depth, warped into it by a non-rigid "
        "multi-view tracker (Function4D's dynamic sliding fusion)",
    ),
    "function4d": MethodInfo(
        "function4d",
        "reconstruct.function4d_method",
        "Function4D: sliding-window fused depth rendered into every camera as PIFu-RGBD's input",
    ),
    "pifu": MethodInfo(
        "pifu",
        "reconstruct.pifu_method",
        "multi-view PIFu on the colour images (pixel-aligned implicit function)",
        "PIFU",
    ),
    "pifu-rgbd": MethodInfo(
        "pifu-rgbd",
        "reconstruct.pifu_method",
        "multi-view PIFu with depth (depth channel + truncated projective SDF feature, Function4D)",
        "PIFU_RGBD",
    ),
}


def method_names() -> list[str]:
    return sorted(METHODS)


def get_method(name: str) -> Method:
    """The method registered as ``name``; an unknown name's error lists the valid ones."""
    info = METHODS.get(name)
    if info is None:
        raise JobError(f"unknown reconstruction method {name!r}: choose one of {', '.join(method_names())}")
    try:
        module = importlib.import_module(info.module)
    except ImportError as e:
        raise JobError(
            f"method {name!r} is not installed ({e}): reinstall rigcap with its dependencies"
        ) from e
    method: Method = getattr(module, info.attr)
    return method


def validate_params(method: Method, params: dict[str, Any]) -> dict[str, Any]:
    """The method's parameters, validated and completed with defaults (JSON)."""
    from pydantic import ValidationError

    try:
        model = method.params_model.model_validate({"kind": method.name, **params})
    except ValidationError as e:
        fields = "; ".join(f"{'.'.join(str(x) for x in err['loc'])}: {err['msg']}" for err in e.errors())
        raise JobError(f"invalid parameters for method {method.name!r}: {fields}") from e
    dumped: dict[str, Any] = model.model_dump(mode="json")
    return dumped


def sync_set_of(take: Any, trigger_index: int) -> dict[str, Any]:
    """The sync set of ``trigger_index`` in a :class:`capture.reader.Take`, or a JobError naming the take."""
    try:
        sync_set: dict[str, Any] = take.sync_set(trigger_index)
    except KeyError as e:
        raise JobError(f"trigger index {trigger_index} is not in take {take.manifest.take_id}") from e
    return sync_set


def relative_output(job_dir: Path, path: Path) -> str:
    return path.relative_to(job_dir).as_posix()
