"""Errors raised by the live system. Messages say what to do next; CLI entry points print them."""

from __future__ import annotations


class RigError(Exception):
    """Base class of every error the ``rig`` package raises for a user to act on."""


class ConfigError(RigError):
    """A configuration file is missing, unreadable, or does not validate."""


class DeviceError(RigError):
    """A camera or trigger box misbehaved or is unavailable."""


class SimulationError(RigError):
    """The simulated world cannot be built as configured (missing mesh file, impossible layout...)."""
