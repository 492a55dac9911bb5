"""Detection as a library call: a recording or image files in, detections and their report out.

:func:`detect` works in memory and writes nothing; the :class:`DetectResult` it returns
writes the files of ``qrgraph detect --out`` when asked (:meth:`DetectResult.write`): the
detections file (:mod:`qrgraph.detection.records`, one JSON object per detection) and its
summary (:meth:`~qrgraph.detection.report.DetectReport.to_json`). :func:`open_inputs` opens
and checks the inputs alone, for a caller that has work to do between opening and detecting.
The detection cache (:mod:`qrgraph.detection.cache`) is used only when given a folder.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, TypeAlias

from qrgraph.detection.cache import detect_cached, detect_images_cached
from qrgraph.detection.images import find_images, is_recording
from qrgraph.detection.stream import DetectSettings
from qrgraph.errors import OutputError, QrgraphError, RecordingError

if TYPE_CHECKING:
    from collections.abc import Callable, Mapping, Sequence

    from qrgraph.detection.records import DetectionRow
    from qrgraph.detection.report import DetectReport
    from qrgraph.io.recording import Recording
    from qrgraph.io.session import SessionLayout
    from qrgraph.types import CameraCalibration, Detection

DETECTIONS_JSONL: Final = "detections.jsonl"
SUMMARY_SUFFIX: Final = ".summary.json"


def detect_outputs(out: Path) -> tuple[Path, Path]:
    """The detections file and its summary for ``--out``.

    A path ending in ``.jsonl`` is the detections file, and its summary is beside it
    (``detections.jsonl`` -> ``detections.summary.json``). A folder, or a path without a
    suffix, holds ``detections.jsonl`` and ``detections.summary.json``.
    """
    out = Path(out)
    if out.suffix == ".jsonl":
        return out, out.with_name(out.stem + SUMMARY_SUFFIX)
    if out.is_dir() or not out.suffix:
        jsonl = out / DETECTIONS_JSONL
        return jsonl, jsonl.with_name(jsonl.stem + SUMMARY_SUFFIX)
    msg = f"--out {out} must be a .jsonl file or a folder, found suffix {out.suffix!r}"
    raise OutputError(msg)


def writable_outputs(out: Path, *, force: bool) -> tuple[Path, Path]:
    """:func:`detect_outputs`, raising :class:`~qrgraph.errors.OutputError` if they exist.

    Existing outputs are left to be overwritten when ``force`` is True.
    """
    jsonl_path, summary_path = detect_outputs(out)
    existing = [p.name for p in (jsonl_path, summary_path) if p.exists()]
    if existing and not force:
        msg = (
            f"{jsonl_path.parent} already holds {existing}; pass force=True (--force) to"
            " overwrite them"
        )
        raise OutputError(msg)
    return jsonl_path, summary_path


@dataclass(frozen=True, slots=True, kw_only=True)
class RecordingInputs:
    """One opened recording and the cameras to read in it, checked for detection."""

    recording: Recording
    layout: SessionLayout

    @property
    def frames(self) -> int:
        """How many messages a run reads (image and detection topics)."""
        topics = [c.image_topic or c.detection_topic for c in self.layout.cameras]
        return sum(self.recording.topics[t].message_count for t in topics if t is not None)

    @property
    def unit(self) -> str:
        """What one of :attr:`frames` is called."""
        return "frame"


@dataclass(frozen=True, slots=True, kw_only=True)
class ImageInputs:
    """Image files to detect in, with the one calibration they share (if any).

    ``label`` names the inputs as given, for the report.
    """

    label: str
    images: tuple[Path, ...]
    calibration: CameraCalibration | None = None

    @property
    def frames(self) -> int:
        """How many images a run reads."""
        return len(self.images)

    @property
    def unit(self) -> str:
        """What one of :attr:`frames` is called."""
        return "image"


DetectInputs: TypeAlias = RecordingInputs | ImageInputs
"""What :func:`detect` reads, as :func:`open_inputs` opens it."""


def open_inputs(
    recording_or_images: Path | str | Sequence[Path | str],
    *,
    image_topics: Sequence[str] | None = None,
    info_topics: Sequence[str] | Mapping[str, str] | None = None,
    detection_topics: Sequence[str] | None = None,
    calibrations: Mapping[str, CameraCalibration] | None = None,
) -> DetectInputs:
    """Open one recording (an ``.mcap`` file or a rosbag2 folder), or find image files.

    A recording's cameras are discovered (:func:`qrgraph.io.session.discover`, with the
    topics and ``calibrations`` given) and checked to have something to detect. Otherwise
    the paths are image files and folders (:func:`qrgraph.detection.images.find_images`),
    which take at most one calibration. Raises :class:`~qrgraph.errors.QrgraphError` for
    inputs that cannot be detected in.
    """
    from qrgraph.io.recording import open_recording  # noqa: PLC0415
    from qrgraph.io.session import (  # noqa: PLC0415
        TopicChoice,
        discover,
        require_image_sizes,
        require_observations,
    )

    inputs = recording_or_images
    paths = [Path(inputs)] if isinstance(inputs, str | Path) else [Path(p) for p in inputs]
    if not paths:
        msg = "nothing to detect in: give one recording, or image files and folders"
        raise QrgraphError(msg)
    if len(paths) == 1 and is_recording(paths[0]):
        recording = open_recording(paths[0])
        choice = TopicChoice(
            image_topics=image_topics,
            info_topics=info_topics,
            detection_topics=detection_topics,
            calibrations=calibrations,
        )
        layout = discover(recording, choice)
        require_observations(layout, recording)
        require_image_sizes(recording, layout)
        return RecordingInputs(recording=recording, layout=layout)
    if any(is_recording(p) for p in paths):
        msg = f"give one recording or only images, not both: {[str(p) for p in paths]}"
        raise QrgraphError(msg)
    images = find_images(paths)
    calibration = _one_calibration(calibrations)
    label = ", ".join(str(p) for p in paths)
    return ImageInputs(label=label, images=tuple(images), calibration=calibration)


def _one_calibration(
    calibrations: Mapping[str, CameraCalibration] | None,
) -> CameraCalibration | None:
    if not calibrations:
        return None
    if len(calibrations) > 1:
        msg = f"images take one calibration (--camera-info FILE), found {sorted(calibrations)}"
        raise QrgraphError(msg)
    return next(iter(calibrations.values()))


@dataclass(frozen=True, slots=True, kw_only=True)
class DetectResult:
    """The detections of a run and its report, in memory until :meth:`write`.

    ``rows`` are the detections in input order, each with how it was measured; ``jsonl`` is
    the text of their detections file, one line per row.
    """

    rows: tuple[DetectionRow, ...]
    report: DetectReport
    jsonl: str = field(repr=False)

    @property
    def detections(self) -> list[Detection]:
        """The detections of :attr:`rows`, without their quality."""
        return [row.detection for row in self.rows]

    def to_json(self) -> dict[str, Any]:
        """The summary document written beside the detections file."""
        return self.report.to_json()

    def write(self, out_path: Path, *, force: bool = False) -> tuple[Path, Path]:
        """Write the detections file and its summary for ``out_path``; returns their paths.

        ``out_path`` is a ``.jsonl`` path or a folder (:func:`detect_outputs`). Each file is
        written atomically. Raises :class:`~qrgraph.errors.OutputError` if they exist and
        ``force`` is False, or if the folder cannot be written.
        """
        from qrgraph.io.atomic import atomic_write_text, make_output_dir  # noqa: PLC0415

        jsonl_path, summary_path = writable_outputs(out_path, force=force)
        make_output_dir(jsonl_path.parent)
        atomic_write_text(jsonl_path, self.jsonl)
        atomic_write_text(summary_path, json.dumps(self.to_json(), indent=2) + "\n")
        return jsonl_path, summary_path


def detect(
    recording_or_images: Path | str | Sequence[Path | str] | DetectInputs,
    *,
    settings: DetectSettings | None = None,
    image_topics: Sequence[str] | None = None,
    info_topics: Sequence[str] | Mapping[str, str] | None = None,
    detection_topics: Sequence[str] | None = None,
    calibrations: Mapping[str, CameraCalibration] | None = None,
    cache_dir: Path | None = None,
    workers: int = 1,
    on_frame: Callable[[], None] | None = None,
) -> DetectResult:
    """Detect every code of a recording, or of image files; nothing is written.

    ``recording_or_images`` is opened by :func:`open_inputs` with the topics and
    ``calibrations`` given, or was opened by it already (then give none of them).
    ``settings`` default to :class:`~qrgraph.detection.stream.DetectSettings`'s. With
    ``cache_dir``, the run goes through the detection cache in that folder, and an
    interrupted run resumes from it. ``workers`` processes detect in parallel; ``on_frame``
    is called once per frame read (for a progress bar). Raises
    :class:`~qrgraph.errors.RecordingError` when frames were read but none could be used.
    """
    settings = DetectSettings() if settings is None else settings
    if isinstance(recording_or_images, RecordingInputs | ImageInputs):
        options = (image_topics, info_topics, detection_topics, calibrations)
        if any(option is not None for option in options):
            msg = "opened inputs take no topics or calibrations: give them to open_inputs"
            raise TypeError(msg)
        inputs = recording_or_images
    else:
        inputs = open_inputs(
            recording_or_images,
            image_topics=image_topics,
            info_topics=info_topics,
            detection_topics=detection_topics,
            calibrations=calibrations,
        )
    if isinstance(inputs, RecordingInputs):
        run = detect_cached(
            inputs.recording,
            inputs.layout,
            settings,
            cache_dir,
            workers=workers,
            on_frame=on_frame,
        )
    else:
        run = detect_images_cached(
            inputs.label,
            inputs.images,
            inputs.calibration,
            settings,
            cache_dir,
            workers=workers,
            on_frame=on_frame,
        )
    report = run.report
    skipped = sum(report.frames_skipped.values())
    if report.frames == 0 and skipped:
        msg = (
            f"no frame of {report.recording} could be read: all {skipped} were skipped"
            f" ({dict(report.frames_skipped)}), e.g. {report.skipped_examples[0]}"
        )
        raise RecordingError(msg)
    return DetectResult(rows=tuple(run.rows), report=report, jsonl=run.jsonl)
