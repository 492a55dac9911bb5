"""``qrgraph detect``: detections of a recording or of image files into ``detections.jsonl``.

A thin layer over :mod:`qrgraph.api.detect`: it checks the outputs before any work, shows
a progress bar, keeps runs in the cache beside the outputs, and writes the files.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from qrgraph.api.detect import detect, open_inputs, writable_outputs
from qrgraph.detection.cache import CACHE_DIR_NAME
from qrgraph.detection.stream import DetectSettings

if TYPE_CHECKING:
    import argparse
    from collections.abc import Mapping, Sequence
    from pathlib import Path

    from qrgraph.detection.decoders import DecoderName
    from qrgraph.detection.report import DetectReport
    from qrgraph.types import CameraCalibration


def run_detect(
    inputs: Path | Sequence[Path],
    out: Path,
    *,
    decoder: DecoderName = "auto",
    tags: Sequence[str] = (),
    image_topics: Sequence[str] | None = None,
    info_topics: Sequence[str] | Mapping[str, str] | None = None,
    detection_topics: Sequence[str] | None = None,
    calibrations: Mapping[str, CameraCalibration] | None = None,
    force: bool = False,
    progress: bool | None = None,
    workers: int = 1,
    cache: bool = True,
) -> DetectReport:
    """Detect every code of a recording, or of image files, into ``out``; ``qrgraph detect``.

    ``inputs`` is one recording (an ``.mcap`` file or a rosbag2 folder) or image files and
    folders (:func:`qrgraph.detection.images.find_images`). ``out`` is a ``.jsonl`` path or a
    folder (:func:`qrgraph.api.detect.detect_outputs`); the detections file and its summary
    are written atomically. Raises :class:`~qrgraph.errors.OutputError` if they exist and
    ``force`` is False. ``calibrations`` replaces cameras' calibrations (for images, the one
    given is used). With ``cache``, runs are cached in ``.qrgraph-cache/`` beside the outputs
    (see :func:`qrgraph.detection.cache.detect_cached`). ``progress`` is tqdm's ``disable``
    inverted: None shows a bar only on a terminal. ``workers`` processes detect in parallel.
    """
    from tqdm import tqdm  # noqa: PLC0415

    from qrgraph.io.atomic import make_output_dir  # noqa: PLC0415

    settings = DetectSettings(decoder=decoder, tags=tuple(tags))
    jsonl_path, _ = writable_outputs(out, force=force)
    opened = open_inputs(
        inputs,
        image_topics=image_topics,
        info_topics=info_topics,
        detection_topics=detection_topics,
        calibrations=calibrations,
    )
    make_output_dir(jsonl_path.parent)
    cache_dir = jsonl_path.parent / CACHE_DIR_NAME if cache else None
    disable = None if progress is None else not progress
    with tqdm(total=opened.frames, unit=opened.unit, desc="detect", disable=disable) as bar:
        result = detect(
            opened,
            settings=settings,
            cache_dir=cache_dir,
            workers=workers,
            on_frame=lambda: bar.update(1),
        )
    result.write(out, force=True)  # the outputs were checked before detecting
    return result.report


def run(args: argparse.Namespace) -> int:
    """Run ``qrgraph detect`` with the parsed ``args``.

    The output folder is guarded (:func:`~qrgraph.commands.common.guarded_out`).
    """
    from qrgraph.api.detect import detect_outputs  # noqa: PLC0415
    from qrgraph.commands.common import guarded_out, run_inputs  # noqa: PLC0415
    from qrgraph.detection.images import is_recording  # noqa: PLC0415

    jsonl, summary = detect_outputs(args.out)
    inputs = run_inputs(args, [p for p in args.inputs if is_recording(p)])
    inputs.extend(("the input", p) for p in args.inputs if p.is_file() and not is_recording(p))
    with guarded_out(args, jsonl.parent, (jsonl.name, summary.name), inputs):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    from qrgraph.api.detect import detect_outputs  # noqa: PLC0415
    from qrgraph.commands.common import calibrations, plain  # noqa: PLC0415
    from qrgraph.detection.tags import parse_tags  # noqa: PLC0415

    report = run_detect(
        args.inputs,
        args.out,
        decoder=args.decoder,
        tags=parse_tags(args.tags),
        image_topics=args.image_topic,
        info_topics=args.camera_info_topic,
        detection_topics=args.detection_topic,
        calibrations=calibrations(args),
        force=args.force,
        workers=args.workers,
        cache=not args.no_cache,
    )
    print(plain(report.summary()))  # noqa: T201
    jsonl, summary = detect_outputs(args.out)
    print(plain(f"wrote {jsonl} and {summary}"))  # noqa: T201
    return 0
