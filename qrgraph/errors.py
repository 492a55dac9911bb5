"""Errors raised by qrgraph.

Every error the user can cause derives from :class:`QrgraphError`. ``qrgraph.cli.main``
turns one into a single line and exit code 1; anything else keeps its traceback.
A missing input file raises the builtin :class:`FileNotFoundError` (a folder or an unreadable
file, :class:`IsADirectoryError` or :class:`PermissionError`); ``main`` reports those too.
"""

from __future__ import annotations

import math


class QrgraphError(Exception):
    """Root of all errors that qrgraph reports to the user."""


class RecordingError(QrgraphError):
    """A recording cannot be read, or lacks what the requested job needs."""


class PayloadError(QrgraphError):
    """A QR payload cannot be parsed into landmark facts."""


class MapError(QrgraphError):
    """A landmark map file is malformed."""


class CalibrationError(QrgraphError):
    """A camera calibration is missing, malformed or unsupported."""


class OutputError(QrgraphError):
    """An output cannot be written (for example it exists and ``--force`` was not given)."""


class SimulationError(QrgraphError):
    """A simulation scenario is unknown or inconsistent."""


class GraphError(QrgraphError):
    """The factor graph is under-constrained, disconnected or otherwise unsolvable."""


def require_positive(
    what: str, value: float, error: type[QrgraphError] = QrgraphError, *, unit: str = ""
) -> None:
    """Raise ``error`` unless ``value`` is a finite number above zero; ``what`` names it."""
    if not (math.isfinite(value) and value > 0):
        msg = f"{what} must be a positive number{unit}, found {value}"
        raise error(msg)
