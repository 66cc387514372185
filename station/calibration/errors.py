"""Typed calibration errors whose messages tell the technician what to do next.

A routine that raises one of these has stored nothing: the previous calibration stays
the latest one.
"""

from __future__ import annotations


class CalibrationError(Exception):
    """Base class: the calibration did not produce a result."""


class BoardNotFound(CalibrationError):
    """No chessboard of the configured size in the image(s)."""


class NotEnoughPoses(CalibrationError):
    """Too few usable board poses (or too little coverage) to solve."""


class CalibrationRejected(CalibrationError):
    """A solution was found but lies outside physical bounds (focal, axis, residual)."""


class CameraMoved(CalibrationRejected):
    """The images are not consistent with one static camera."""
