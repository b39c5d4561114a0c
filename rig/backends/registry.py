"""Backends by name, imported lazily: an unknown name lists the valid ones, a missing SDK says what to install."""

from __future__ import annotations

import importlib
from dataclasses import dataclass

from rig.backends.base import CameraBackend
from rig.errors import DeviceError


@dataclass(frozen=True, slots=True)
class BackendEntry:
    module: str
    attribute: str
    requires: str  # the pip package whose absence makes the backend unavailable
    description: str


BACKENDS: dict[str, BackendEntry] = {
    "sim": BackendEntry("rig.backends.sim", "SimBackend", "open3d", "simulated OAK-like RGB-D cameras"),
    "oak": BackendEntry(
        "rig.backends.depthai", "OakBackend", "depthai", "Luxonis OAK devices through depthai v3"
    ),
}


class BackendUnavailable(DeviceError):
    """The backend's SDK is not installed."""


def backend_class(name: str) -> type[CameraBackend]:
    """The backend class registered as ``name``."""
    entry = BACKENDS.get(name)
    if entry is None:
        raise DeviceError(f"unknown camera backend '{name}'; valid backends: {', '.join(sorted(BACKENDS))}")
    try:
        module = importlib.import_module(entry.module)
    except ModuleNotFoundError as e:
        if e.name is not None and e.name.split(".")[0] == entry.requires.split("-")[0]:
            raise BackendUnavailable(f"backend '{name}' not installed: pip install {entry.requires}") from e
        raise
    cls: type[CameraBackend] = getattr(module, entry.attribute)
    return cls


def availability() -> dict[str, str]:
    """Each backend's status: 'ok' or why it cannot be used."""
    out: dict[str, str] = {}
    for name in BACKENDS:
        try:
            backend_class(name)
            out[name] = "ok"
        except BackendUnavailable as e:
            out[name] = str(e)
    return out
