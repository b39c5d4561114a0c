"""Errors raised by the calibration package. Messages say what to do next."""

from __future__ import annotations


class CalibrationError(Exception):
    """Base class of every error this package raises."""


class TargetError(CalibrationError):
    """A calibration target definition is impossible or inconsistent."""


class CameraModelError(CalibrationError):
    """A camera model's parameters are invalid (non-positive focal length, wrong distortion length...)."""
