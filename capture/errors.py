"""Errors raised by the take format. Messages say what to do next."""

from __future__ import annotations

from pathlib import Path


class TakeFormatError(Exception):
    """Base class: a take on disk cannot be written, read or understood."""

    def __init__(self, message: str, *, path: Path | None = None) -> None:
        super().__init__(message)
        self.path = path


class TakeNameError(TakeFormatError, ValueError):
    """A take id is not a safe folder name."""

    def __init__(self, message: str, *, take_id: str) -> None:
        super().__init__(message)
        self.take_id = take_id


class TakeExistsError(TakeFormatError):
    """A take with this id already exists in the takes folder."""


class TakeVersionError(TakeFormatError):
    """The take was written by a newer, incompatible version of the format."""

    def __init__(self, message: str, *, path: Path | None, found: int, supported: int) -> None:
        super().__init__(message, path=path)
        self.found = found
        self.supported = supported


class TakeCorruptError(TakeFormatError):
    """A file of the take is missing, truncated or not what the manifest says."""


class TakeStateError(TakeFormatError):
    """An operation does not fit the take's state (writing to a closed take, recovering a complete one)."""
