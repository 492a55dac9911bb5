"""What many tests share: refine a recording into a folder, as ``qrgraph refine --out`` does."""

from __future__ import annotations

import html
import json
import re
import shutil
import subprocess
from dataclasses import replace
from typing import TYPE_CHECKING, Any

from qrgraph.api.outputs import REFINE_OUTPUTS, check_outputs
from qrgraph.api.records import OutputOptions, RefineOptions
from qrgraph.api.refine import refine
from qrgraph.detection.cache import CACHE_DIR_NAME

if TYPE_CHECKING:
    from collections.abc import Mapping
    from pathlib import Path

    from qrgraph.api.refine import DetectionSource, RefineResult
    from qrgraph.api.session import SessionInputs
    from qrgraph.types import CameraCalibration, LandmarkMap


def refine_into(
    recording: Path | SessionInputs,
    out: Path,
    *,
    map: Path | LandmarkMap | None = None,  # noqa: A002 - the API's word for it
    options: RefineOptions | None = None,
    outputs: OutputOptions | None = None,
    detections: DetectionSource | None = None,
    **fields: Any,
) -> RefineResult:
    """:func:`qrgraph.api.refine.refine`, then its files written into ``out``.

    As the command does: the outputs are checked first, the detections are cached in
    ``out``. ``fields`` are :class:`RefineOptions` fields (over ``options``); ``outputs``
    defaults to ``OutputOptions(force=True)``.
    """
    outputs = outputs or OutputOptions(force=True)
    options = replace(options or RefineOptions(), **fields)
    check_outputs(out, REFINE_OUTPUTS, force=outputs.force)
    result = refine(
        recording, map=map, options=options, detections=detections, cache_dir=out / CACHE_DIR_NAME
    )
    result.write(out, outputs)
    return result


SURVEY_MOVED = "LM-4"
"""The label moved between the two survey sessions: a text label on the north wall, whose
views alone place it."""
SURVEY_MOVE_M = (0.30, 0.0, 0.0)


def render_survey_sessions(root: Path) -> list[Path]:
    """Two rendered sessions of the demo room, ``root/a`` and ``root/b``.

    Seeds 1 and 2; the second slower, an hour later, with :data:`SURVEY_MOVED` moved by
    :data:`SURVEY_MOVE_M`.
    """
    from qrgraph.cli import main  # noqa: PLC0415

    assert main(["simulate", "--out", str(root / "a"), "--seed", "1"]) == 0
    second = ["simulate", "--out", str(root / "b"), "--seed", "2", "--speed-m-s", "0.4"]
    second += ["--start-s", "3600", "--move-label", SURVEY_MOVED, *map(str, SURVEY_MOVE_M)]
    assert main(second) == 0
    return [root / "a" / "session.mcap", root / "b" / "session.mcap"]


def rechunked(source: Path, out: Path, chunk_size: int, *, indexed: bool = True) -> Path:
    """A copy of the MCAP file ``source`` at ``out``, its messages in chunks of about
    ``chunk_size`` bytes (as a recorder with that chunk size writes), in file order, their
    bytes and log times unchanged; written with the ``mcap`` library, not with qrgraph.
    Without ``indexed``, the file has no chunk or message indexes."""
    from mcap.reader import make_reader  # noqa: PLC0415
    from mcap.writer import IndexType, Writer  # noqa: PLC0415

    with source.open("rb") as stream, out.open("wb") as copy:
        index_types = IndexType.ALL if indexed else IndexType.NONE
        writer = Writer(copy, chunk_size=chunk_size, index_types=index_types)
        writer.start()
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in make_reader(stream).iter_messages(log_time_order=False):
            assert schema is not None
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(
                    schema.name, schema.encoding, schema.data
                )
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id], channel.metadata
                )
            writer.add_message(
                channels[channel.id],
                message.log_time,
                message.data,
                message.publish_time,
                message.sequence,
            )
        writer.finish()
    return out


CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
"""The headless browser the report tests render pages in (skipped where it is missing)."""


def run_chromium(args: list[str], profile: Path) -> subprocess.CompletedProcess[str]:
    """Headless Chromium with ``args``, a fresh ``profile`` folder, its log on stderr."""
    return subprocess.run(
        [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            "--enable-logging=stderr",
            "--v=0",
            f"--user-data-dir={profile}",
            *args,
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def chromium_selftest(page: Path, width: int, profile: Path) -> dict[str, Any]:
    """What a report's ``#selftest`` found when ``page`` ran in Chromium at ``width`` px.

    The report hovers its first flagged landmark and writes what it saw (the first section,
    the landmark, its fill, whether the tip showed and its text) into ``#selftest-out``; the
    page logs nothing to the console.
    """
    dom = run_chromium(
        [
            f"--window-size={width},900",
            "--virtual-time-budget=5000",
            "--dump-dom",
            page.as_uri() + "#selftest",
        ],
        profile,
    )
    assert dom.returncode == 0, dom.stderr[-2000:]
    assert not console_lines(dom)  # no console message, no uncaught error
    found = re.search(r'<pre id="selftest-out">(.*?)</pre>', dom.stdout)
    assert found, dom.stdout[-2000:]
    seen = json.loads(html.unescape(found.group(1)))
    assert isinstance(seen, dict)
    return seen


def console_lines(run: subprocess.CompletedProcess[str]) -> list[str]:
    """The page's console messages and uncaught errors in a Chromium run's log."""
    return [line for line in run.stderr.splitlines() if "CONSOLE" in line or "Uncaught" in line]


def refine_on_truth(
    session: Path,
    options: RefineOptions,
    *,
    calibrations: Mapping[str, CameraCalibration] | None = None,
) -> RefineResult:
    """Refine a rendered ``session`` on its true corners plus 0.5 px, with the truth map."""
    from qrgraph.api.session import SessionInputs as Inputs  # noqa: PLC0415
    from qrgraph.sim.truth import load_truth  # noqa: PLC0415

    dets = load_truth(session).detections(sigma_px=0.5, seed=0)
    return refine(
        Inputs(recording_path=session / "session.mcap", calibrations=calibrations),
        map=session / "truth" / "landmarks.json",
        options=options,
        detections=lambda _rec, _layout: dets,
    )


def truth_ate_m(session: Path, result: RefineResult) -> float:
    """RMS position error against the truth interpolated at the estimate's stamps."""
    import numpy as np  # noqa: PLC0415

    from qrgraph.sim.truth import load_truth  # noqa: PLC0415

    errors = load_truth(session).position_errors_m(result.trajectory.to_trajectory())
    return float(np.sqrt(np.mean(errors**2)))
