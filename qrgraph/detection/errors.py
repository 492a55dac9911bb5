"""Errors of the detection front end."""

from __future__ import annotations

from qrgraph.errors import QrgraphError


class DetectionsFileError(QrgraphError):
    """A detections file (``detections.jsonl``) is malformed."""
