"""Importing the calibration engine keeps Python's SIGTERM handler (pyceres installs glog's over it)."""

from __future__ import annotations

import subprocess
import sys

SCRIPT = """
import os, signal, sys, time
got = []
signal.signal(signal.SIGTERM, lambda *a: got.append(1))
import calibration.solve  # imports pyceres
os.kill(os.getpid(), signal.SIGTERM)
time.sleep(0.2)
print("handled" if got else "not handled")
"""


def test_sigterm_still_reaches_python_after_importing_the_solver() -> None:
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, (r.returncode, r.stderr[-2000:])
    assert r.stdout.strip() == "handled"
    assert "SIGTERM" not in r.stderr  # no glog stack trace
