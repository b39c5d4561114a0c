"""The pure packages import without the device SDK, serial or the web stack (DESIGN.md's layering rule)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

BLOCKED = ["depthai", "serial", "fastapi", "uvicorn", "starlette", "aiohttp", "websockets", "rig"]

SCRIPT = textwrap.dedent(
    """
    import importlib, importlib.abc, pkgutil, sys

    BLOCKED = {blocked!r}

    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ImportError(f"layering violation: {{name}} imported")
            return None

    sys.meta_path.insert(0, Block())
    package = importlib.import_module({package!r})
    for info in pkgutil.walk_packages(package.__path__, prefix={package!r} + "."):
        importlib.import_module(info.name)
    print("ok", sorted(m for m in sys.modules if m.split(".")[0] == {package!r}))
    """
)


@pytest.mark.parametrize("package", ["calibration", "capture", "reconstruct"])
def test_pure_package_imports_without_rig_sdk_serial_or_web(package: str) -> None:
    code = SCRIPT.format(blocked=BLOCKED, package=package)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("ok")


def test_blocker_really_blocks() -> None:
    """The same harness fails on a package that does import a blocked module (so the test above can fail)."""
    code = SCRIPT.format(blocked=BLOCKED, package="rig")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert "layering violation" in proc.stderr
