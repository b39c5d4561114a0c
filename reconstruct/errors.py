"""Errors raised by the reconstruction package. Messages say what to do next."""

from __future__ import annotations


class ReconstructError(Exception):
    """Base class of every error this package raises for a user to act on."""


class CameraSetupError(ReconstructError):
    """The cameras of a take cannot be set up for reconstruction (no pose, unknown calibration source...)."""


class JobError(ReconstructError):
    """A job spec or job folder is inconsistent (unknown method, bad frame range, another take's outputs...)."""


class GroundTruthError(ReconstructError):
    """A take has no ground truth for what was asked (not simulated, frame missing)."""
