"""Shared test set-up: a persistent anny cache so the body model is built once per machine, not per test."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("ANNY_CACHE_DIR", str(REPO / ".cache" / "anny"))
