"""Shared test configuration: hypothesis runs are derandomized, so every run is the same."""

from __future__ import annotations

import base64
import re
from typing import TYPE_CHECKING

import pytest
from hypothesis import settings

if TYPE_CHECKING:
    from collections.abc import Callable

settings.register_profile("qrgraph", derandomize=True, deadline=None)
settings.load_profile("qrgraph")

_PLOT = re.compile(r'<img id="plot-([a-z-]+)"[^>]*src="data:image/png;base64,([^"]+)"')


def _plot_names(html: str) -> list[str]:
    assert not re.search(r'(?:src|href)="(?!data:)', html)  # nothing to fetch
    plots = _PLOT.findall(html)
    for _, data in plots:
        assert base64.b64decode(data).startswith(b"\x89PNG\r\n\x1a\n")
    return [name for name, _ in plots]


@pytest.fixture
def report_plots() -> Callable[[str], list[str]]:
    """Names of an HTML report's plots in page order, each checked to be an inline PNG.

    It fails when the page refers to anything it would have to fetch.
    """
    return _plot_names
