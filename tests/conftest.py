"""Shared test configuration: hypothesis runs are derandomized, so every run is the same."""

from __future__ import annotations

import base64
import re
from typing import TYPE_CHECKING

import pytest
from hypothesis import settings
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer

if TYPE_CHECKING:
    from collections.abc import Callable
    from pathlib import Path
    from typing import Any

settings.register_profile("qrgraph", derandomize=True, deadline=None)
settings.load_profile("qrgraph")

_PLOT = re.compile(r'<img id="plot-([a-z-]+)"[^>]*src="data:image/png;base64,([^"]+)"')


def _plot_names(html: str) -> list[str]:
    assert not re.search(r'(?:src|href)="(?!data:)', html)  # nothing to fetch
    plots = _PLOT.findall(html)
    for _, data in plots:
        assert base64.b64decode(data).startswith(b"\x89PNG\r\n\x1a\n")
    return [name for name, _ in plots]


@pytest.fixture(scope="session")
def survey_sessions(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """The survey tests' two rendered sessions (:func:`tests.helpers.render_survey_sessions`),
    rendered once per run."""
    from tests.helpers import render_survey_sessions  # noqa: PLC0415

    return render_survey_sessions(tmp_path_factory.mktemp("survey"))


@pytest.fixture
def report_plots() -> Callable[[str], list[str]]:
    """Names of an HTML report's plots in page order, each checked to be an inline PNG.

    It fails when the page refers to anything it would have to fetch.
    """
    return _plot_names


def _rewrite(source: Path, out: Path, edit: Callable[[str, Any], None]) -> None:
    """Copy the MCAP ``source`` to ``out``, each message decoded, passed to ``edit(topic,
    message)`` (which changes it in place) and encoded again by mcap_ros2."""
    with source.open("rb") as stream, out.open("wb") as copy:
        writer = Writer(copy)
        schemas: dict[int, Any] = {}
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_msgdef(schema.name, schema.data.decode())
            edit(channel.topic, decoded)
            writer.write_message(
                channel.topic, schemas[schema.id], decoded, log_time=message.log_time
            )
        writer.finish()


@pytest.fixture
def rewrite_recording() -> Callable[[Path, Path, Callable[[str, Any], None]], None]:
    """``rewrite(source, out, edit)``: a copy of a recording with its messages edited."""
    return _rewrite
