"""`rig` commands for reconstruct (registered by :mod:`rig.cli`)."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Adds this module's commands to ``app``."""
