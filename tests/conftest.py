"""Shared test configuration: hypothesis runs are derandomized, so every run is the same."""

from __future__ import annotations

from hypothesis import settings

settings.register_profile("qrgraph", derandomize=True, deadline=None)
settings.load_profile("qrgraph")
