"""What many tests share: refine a recording into a folder, as ``qrgraph refine --out`` does."""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, Any

from qrgraph.api.outputs import REFINE_OUTPUTS, check_outputs
from qrgraph.api.records import OutputOptions, RefineOptions
from qrgraph.api.refine import refine
from qrgraph.detection.cache import CACHE_DIR_NAME

if TYPE_CHECKING:
    from pathlib import Path

    from qrgraph.api.refine import DetectionSource, RefineResult
    from qrgraph.api.session import SessionInputs
    from qrgraph.types import LandmarkMap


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
