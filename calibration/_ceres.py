"""pyceres, imported without losing Python's SIGTERM handler.

pyceres installs glog's failure signal handler on import, SIGTERM included, over Python's: a process that imported
it would die on SIGTERM with a stack trace instead of shutting down cleanly. Python's handler is put back, which is
only possible on the main thread: long-running processes import this module there first (rig/daemon/main.py).
"""

from __future__ import annotations

import signal
import threading

_sigterm = signal.getsignal(signal.SIGTERM)
import pyceres  # noqa: E402

if threading.current_thread() is threading.main_thread() and _sigterm is not None:
    signal.signal(signal.SIGTERM, _sigterm)

__all__ = ["pyceres"]
