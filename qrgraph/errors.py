"""Errors raised by qrgraph.

Every error the user can cause derives from :class:`QrgraphError`. ``qrgraph.cli.main``
turns one into a single line and exit code 1; anything else keeps its traceback.
A missing input file raises the builtin :class:`FileNotFoundError` (a folder or an unreadable
file, :class:`IsADirectoryError` or :class:`PermissionError`); ``main`` reports those too.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Final

if TYPE_CHECKING:
    from qrgraph.types import Finding

MESSAGE_TEXT_CHARS: Final = 80
"""Longest text from an input (an id, a payload, a name) that a message quotes in full."""


def shorten(text: str, limit: int = MESSAGE_TEXT_CHARS) -> str:
    """``text`` cut to ``limit`` characters, the last an ellipsis, for messages.

    Ids, payloads and names come from recordings and maps, so they may be of any length; a
    message quotes at most the first ``limit`` characters of one.
    """
    if len(text) <= limit:
        return text
    return text[: limit - 1] + "…"


class QrgraphError(Exception):
    """Root of all errors that qrgraph reports to the user.

    ``findings`` are what the run had found when it failed (a damaged recording's warnings),
    which the commands print before the error they may have caused.
    """

    findings: tuple[Finding, ...] = ()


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
