"""Errors raised by the reconstruction package. Messages say what to do next."""

from __future__ import annotations

from pathlib import Path


class ReconstructError(Exception):
    """Base class of every error this package raises for a user to act on."""


class CameraSetupError(ReconstructError):
    """The cameras of a take cannot be set up for reconstruction (no pose, unknown calibration source...)."""


class JobError(ReconstructError):
    """A job spec or job folder is inconsistent (unknown method, bad frame range, another take's outputs...)."""


class JobFolderInUse(JobError):
    """Another run holds the job folder (the lock on its ``.job.lock``); ``pid`` and ``host`` name that run
    (None when it had not yet written who it is)."""

    def __init__(self, message: str, *, folder: Path, pid: int | None, host: str | None) -> None:
        super().__init__(message)
        self.folder = folder
        self.pid = pid
        self.host = host


class GroundTruthError(ReconstructError):
    """A take has no ground truth for what was asked (not simulated, frame missing)."""
