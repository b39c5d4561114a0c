"""Devices every configured backend can see (``rig devices``)."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from rig.config import RigConfig
from rig.errors import DeviceError


def discover_all(rig: RigConfig) -> dict[str, Any]:
    """{backend: {"devices": [...]} or {"error": "..."}} for the sim backend and every real one."""
    from rig.backends.registry import BACKENDS, backend_class
    from rig.backends.sim import SimBackend

    out: dict[str, Any] = {"sim": {"devices": [asdict(d) for d in SimBackend(rig).discover()]}}
    for name in BACKENDS:
        if name == "sim":
            continue
        try:
            backend: Any = backend_class(name)()
            out[name] = {"devices": [asdict(d) for d in backend.discover()]}
        except (DeviceError, RuntimeError, OSError) as e:
            out[name] = {"error": str(e)}
    return out
