"""The web tests run against the same real daemon process as tests/rig/daemon (2 simulated cameras)."""

from __future__ import annotations

from tests.rig.daemon.conftest import daemon, warm_clip_cache  # noqa: F401  (fixtures, re-exported)
