"""Streaming detection over a whole recording or a folder of images, in parallel if asked.

:func:`detect_recording` streams a recording: image topics are decoded and detected
(:func:`qrgraph.detection.frame.detect_frame`), recorded AprilTag detection topics are
converted as they are, and a :class:`~qrgraph.detection.report.DetectTally` counts what was
read. :func:`detect_images` does the same for image files (``stamp_ns`` is the image's index,
``source`` its path). With several workers, frames go to spawned processes in bounded
batches, and the output keeps the input order. :class:`DetectSettings` holds what decides the
detections besides the inputs.
"""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass, replace
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any, Final, NamedTuple, TypeVar

from qrgraph.detection.decoders import DECODERS, DecoderName
from qrgraph.detection.frame import FrameResult, detect_frame
from qrgraph.detection.images import read_gray
from qrgraph.detection.records import DetectionRow, Quality
from qrgraph.detection.report import DetectTally
from qrgraph.detection.tags import TAG_DICTIONARIES
from qrgraph.errors import QrgraphError, RecordingError
from qrgraph.io.ros import RecordedFrame, detections_from_apriltag, recorded_frames
from qrgraph.types import warning

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
    from multiprocessing.pool import Pool

    from qrgraph.io.recording import Recording
    from qrgraph.io.session import SessionLayout
    from qrgraph.io.storage import RawMessage
    from qrgraph.types import Camera, CameraCalibration, Detection


@dataclass(frozen=True, slots=True, kw_only=True)
class DetectSettings:
    """What decides the detections besides the inputs: the QR decoder and tag dictionaries."""

    decoder: DecoderName = "auto"
    tags: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.decoder not in DECODERS:
            msg = f"unknown decoder {self.decoder!r}; expected one of {list(DECODERS)}"
            raise QrgraphError(msg)
        unknown = [t for t in self.tags if t not in TAG_DICTIONARIES]
        if unknown:
            msg = f"unknown tag dictionaries {unknown}; expected some of {list(TAG_DICTIONARIES)}"
            raise QrgraphError(msg)

    def to_json(self) -> dict[str, Any]:
        """The settings as plain data (for the cache key)."""
        return {"decoder": self.decoder, "tags": list(self.tags)}


def detect_recording(
    recording: Recording,
    layout: SessionLayout,
    *,
    decoder: DecoderName = "auto",
    tally: DetectTally | None = None,
    on_frame: Callable[[], None] | None = None,
    workers: int | None = None,
    tags: Sequence[str] = (),
) -> Iterator[Detection]:
    """Stream the detections of every camera of ``layout``, in log-time order.

    A camera with an image topic has its images decoded and detected (QR codes, and the
    markers of the ``tags`` dictionaries); a camera with only a recorded detection topic
    (``apriltag_msgs/AprilTagDetectionArray``) has those converted by
    :func:`qrgraph.io.ros.detections_from_apriltag`. Frames that cannot be used (corrupt
    image, bad header) are counted in ``tally`` with their reason and skipped. ``on_frame``
    is called once per message read (for a progress bar). ``workers`` None (the default)
    is one per core (:func:`default_workers`). With ``workers`` > 1, images are
    decoded and detected by that many processes, :data:`BATCH_PER_WORKER` frames each at a
    time, so memory stays bounded; the output is the same, in the same order. Workers are
    spawned, so a script that asks for them must guard its entry point with
    ``if __name__ == "__main__":`` (the ``qrgraph`` console script does).
    """
    for row in detect_recording_rows(
        recording,
        layout,
        decoder=decoder,
        tally=tally,
        on_frame=on_frame,
        workers=workers,
        tags=tags,
    ):
        yield row.detection


def detect_recording_rows(
    recording: Recording,
    layout: SessionLayout,
    *,
    decoder: DecoderName = "auto",
    tally: DetectTally | None = None,
    on_frame: Callable[[], None] | None = None,
    workers: int | None = None,
    tags: Sequence[str] = (),
    start: int = 0,
    checkpoint: Callable[[int], None] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> Iterator[DetectionRow]:
    """:func:`detect_recording`, with how each detection was measured.

    ``start`` messages (of the image and detection topics, in log-time order) are skipped;
    ``checkpoint(n)`` is called whenever the rows of the first ``n`` messages after them have
    all been yielded. Only messages of log time in ``[start_ns, end_ns)`` are read (None: no
    bound).
    """
    tally = DetectTally() if tally is None else tally
    images, recorded = _topics(layout)
    if not images and not recorded:
        tally.findings.append(
            warning(
                "no_camera_topics",
                f"{recording.path} has no image or detection topic to read",
                str(recording.path),
            )
        )
        return
    settings = DetectSettings(decoder=decoder, tags=tuple(tags))

    def run(pool: Pool | None, batch: list[RawMessage | RecordedFrame]) -> Iterator[DetectionRow]:
        return _run_batch(pool, batch, images, settings, tally)

    cameras = {topic: camera.name for topic, camera in recorded.items()}
    messages: Iterator[RawMessage | RecordedFrame]
    if images:
        messages = (
            m if m.topic in images else _converted(m, cameras[m.topic])
            for m in recording.messages([*images, *recorded], start_ns=start_ns, end_ns=end_ns)
        )
    else:  # recorded detections only: read straight from their bytes
        messages = recorded_frames(recording, cameras, start_ns=start_ns, end_ns=end_ns)
    yield from _batched(itertools.islice(messages, start, None), run, workers, on_frame, checkpoint)


BATCH_PER_WORKER: Final = 16


def default_workers() -> int:
    """The number of cores this process may run on: the default number of workers.

    The output does not depend on it (the batches keep the input order).
    """
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)  # pragma: no cover - platforms without affinity


_T = TypeVar("_T")
_R = TypeVar("_R")


def _batched(
    items: Iterable[_T],
    run: Callable[[Pool | None, list[_T]], Iterator[_R]],
    workers: int | None,
    on_frame: Callable[[], None] | None,
    checkpoint: Callable[[int], None] | None = None,
) -> Iterator[_R]:
    """``run`` over ``items`` one at a time, or in batches over a pool of ``workers``.

    ``run(pool, batch)`` starts the batch on the pool when called and returns its results
    lazily, so that the next batch is read while this one is detected (two at most at once).
    ``checkpoint(n)`` follows the results of each batch, ``n`` being the items done so far.
    ``workers`` None is :func:`default_workers`.
    """
    workers = default_workers() if workers is None else workers
    if workers <= 1:
        for done, item in enumerate(items, start=1):
            if on_frame is not None:
                on_frame()
            yield from run(None, [item])
            if checkpoint is not None:
                checkpoint(done)
        return
    import multiprocessing  # noqa: PLC0415
    import signal  # noqa: PLC0415
    import threading  # noqa: PLC0415

    # Ctrl-C reaches the whole process group. Workers start with SIGINT ignored (a spawned
    # interpreter keeps it so), so that only this process handles it, ends the pool on the
    # way out, and no worker prints a traceback of its own. (A Ctrl-C in the few
    # milliseconds of starting them is ignored here too.)
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if in_main else None
    try:
        pool = multiprocessing.get_context("spawn").Pool(workers)
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    with pool:
        # one batch runs on the workers while the next is read and the last one's results
        # are handed on, so the workers do not wait for this process
        batch: list[_T] = []
        in_flight: Iterator[_R] = iter(())
        in_flight_size = done = 0
        for item in items:
            if on_frame is not None:
                on_frame()
            batch.append(item)
            if len(batch) >= BATCH_PER_WORKER * workers:
                started = run(pool, batch)
                yield from in_flight
                done += in_flight_size
                if checkpoint is not None and in_flight_size:
                    checkpoint(done)
                in_flight, in_flight_size, batch = started, len(batch), []
        started = run(pool, batch)
        yield from in_flight
        yield from started


def _topics(layout: SessionLayout) -> tuple[dict[str, Camera], dict[str, Camera]]:
    """Cameras by image topic, and by recorded detection topic for cameras without images."""
    images: dict[str, Camera] = {}
    recorded: dict[str, Camera] = {}
    for camera in layout.cameras:
        if camera.image_topic is not None:
            images[camera.image_topic] = camera
        elif camera.detection_topic is not None:
            recorded[camera.detection_topic] = camera
    return images, recorded


class _Job(NamedTuple):
    """One image message, as plain picklable data, and how to detect in it."""

    topic: str
    msg_type: str
    fields: dict[str, Any]
    camera: str
    calibration: CameraCalibration | None
    settings: DetectSettings


_IMAGE_FIELDS: Final = (
    "header",
    "format",
    "data",
    "encoding",
    "height",
    "width",
    "step",
    "is_bigendian",
)


def _plain(value: object) -> object:
    """A decoded message field as picklable data (nested messages as namespaces)."""
    if isinstance(value, bytes | bytearray | memoryview):
        return bytes(value)
    if isinstance(value, str | int | float | bool) or value is None:
        return value
    if isinstance(value, list | tuple):
        return list(value)
    slots = getattr(value, "__slots__", None) or list(getattr(value, "__dict__", {}))
    return SimpleNamespace(**{name: _plain(getattr(value, name)) for name in slots})


def _job(message: RawMessage, camera: Camera, settings: DetectSettings) -> _Job:
    fields = {
        name: _plain(getattr(message.message, name))
        for name in _IMAGE_FIELDS
        if hasattr(message.message, name)
    }
    data = fields.get("data")
    if isinstance(data, list):
        fields["data"] = bytes(data)
    return _Job(
        topic=message.topic,
        msg_type=message.msg_type,
        fields=fields,
        camera=camera.name,
        calibration=camera.calibration,
        settings=settings,
    )


FAR_LARGER_PIXELS: Final = 4
"""A frame with more than this many times its CameraInfo's pixels is not decoded."""


class OtherSize(str):
    """Why a frame was skipped: its size is not its CameraInfo's (a warning finding too)."""

    __slots__ = ()


def _run_job(job: _Job) -> FrameResult | str:
    """Detections of one image message, or the reason it cannot be used.

    The image's size is read from its header first: a frame of another size than its
    CameraInfo is not detected (its corners would be judged against the wrong image size),
    and one of more than :data:`FAR_LARGER_PIXELS` times the CameraInfo's pixels (or
    :data:`qrgraph.io.ros.MAX_IMAGE_PIXELS` without one) is not even decoded.
    """
    from qrgraph.io.ros import MAX_IMAGE_PIXELS, decode_image, header_of, image_size  # noqa: PLC0415

    message = SimpleNamespace(**job.fields)
    cal = job.calibration
    expected = None if cal is None else (cal.width_px, cal.height_px)
    limit = MAX_IMAGE_PIXELS if expected is None else FAR_LARGER_PIXELS * expected[0] * expected[1]
    try:
        stamp_ns, _ = header_of(message, job.topic)
        size = image_size(message, job.msg_type, job.topic)
        if size is not None and expected is not None and size != expected:
            return _other_size(job.topic, size, expected)
        gray = decode_image(message, job.msg_type, job.topic, max_pixels=limit)
    except RecordingError as err:
        return str(err)
    if expected is not None and (gray.shape[1], gray.shape[0]) != expected:
        return _other_size(job.topic, (gray.shape[1], gray.shape[0]), expected)
    return detect_frame(
        gray,
        stamp_ns=stamp_ns,
        camera=job.camera,
        decoder=job.settings.decoder,
        calibration=job.calibration,
        tags=job.settings.tags,
    )


def _other_size(topic: str, size: tuple[int, int], expected: tuple[int, int]) -> OtherSize:
    far = size[0] * size[1] > FAR_LARGER_PIXELS * expected[0] * expected[1]
    what = "far larger than" if far else "not the size of"
    return OtherSize(
        f"{topic}: the image is {size[0]}x{size[1]}, {what} its CameraInfo's"
        f" {expected[0]}x{expected[1]}; not detected"
    )


OTHER_SIZE_KIND: Final = "frames_of_another_size"


def _tallied(result: FrameResult | str, tally: DetectTally) -> list[DetectionRow]:
    if isinstance(result, str):
        tally.skip(RecordingError(result))
        if isinstance(result, OtherSize):
            _count_other_size(tally, result)
        return []
    tally.add_frame(result)
    return result.rows()


def _count_other_size(tally: DetectTally, reason: str) -> None:
    """One warning for all the frames of another size than their CameraInfo, with a count."""
    at = next((k for k, f in enumerate(tally.findings) if f.kind == OTHER_SIZE_KIND), None)
    data = {} if at is None else tally.findings[at].data
    frames = int(str(data.get("frames", 0))) + 1
    first = str(data.get("first", reason))
    found = warning(
        OTHER_SIZE_KIND,
        f"{frames} frames are not the size of their CameraInfo and were not detected (their"
        f" corners would be judged against the wrong image size); first: {first}",
        frames=frames,
        first=first,
    )
    if at is None:
        tally.findings.append(found)
    else:
        tally.findings[at] = found


def _run_batch(
    pool: Pool | None,
    batch: list[RawMessage | RecordedFrame],
    images: Mapping[str, Camera],
    settings: DetectSettings,
    tally: DetectTally,
) -> Iterator[DetectionRow]:
    jobs = [_job(m, images[m.topic], settings) for m in batch if not isinstance(m, RecordedFrame)]
    return _batch_rows(batch, _started(pool, _run_job, jobs), tally)


def _batch_rows(
    batch: list[RawMessage | RecordedFrame],
    results: Callable[[], list[FrameResult | str]],
    tally: DetectTally,
) -> Iterator[DetectionRow]:
    detected = iter(results())
    for message in batch:
        if isinstance(message, RecordedFrame):
            yield from _recorded(message, tally)
        else:
            yield from _tallied(next(detected), tally)


def _started(
    pool: Pool | None, function: Callable[[_T], _R], jobs: list[_T]
) -> Callable[[], list[_R]]:
    """Start ``function`` over ``jobs`` on ``pool`` now; call the result to wait for them.

    Without a pool, the jobs run in this process when the result is called.
    """
    if pool is None:
        return lambda: [function(job) for job in jobs]
    return pool.map_async(function, jobs, chunksize=max(1, len(jobs) // 8)).get


def _converted(message: RawMessage, camera: str) -> RecordedFrame:
    """A decoded recorded detection message as a :class:`RecordedFrame`."""
    try:
        return RecordedFrame(
            message.topic, detections_from_apriltag(message.message, message.topic, camera)
        )
    except RecordingError as err:
        return RecordedFrame(message.topic, err)


def _recorded(frame: RecordedFrame, tally: DetectTally) -> list[DetectionRow]:
    if isinstance(frame.detections, RecordingError):
        tally.skip(frame.detections)
        return []
    tally.frames += 1
    for det in frame.detections:
        tally.add_detection(det, recorded=True)
    return [DetectionRow(det, Quality(decoder=det.source)) for det in frame.detections]


# --------------------------------------------------------------------------- image files


IMAGE_CAMERA: Final = "image"
"""Camera name of detections made on image files."""


class _ImageJob(NamedTuple):
    stamp_ns: int
    path: str
    calibration: CameraCalibration | None
    settings: DetectSettings


def _run_image_job(job: _ImageJob) -> tuple[FrameResult | str, tuple[int, int] | None]:
    """Detections of one image file (and its size), or the reason it cannot be used."""
    try:
        gray = read_gray(Path(job.path))
    except QrgraphError as err:
        return str(err), None
    result = detect_frame(
        gray,
        stamp_ns=job.stamp_ns,
        camera=IMAGE_CAMERA,
        decoder=job.settings.decoder,
        calibration=job.calibration,
        tags=job.settings.tags,
    )
    rows = result.rows()
    return FrameResult(
        detections=tuple(replace(r.detection, source=job.path) for r in rows),
        rejections=result.rejections,
        codes_found=result.codes_found,
        unrefined=result.unrefined,
        qualities=tuple(r.quality for r in rows),
    ), (gray.shape[0], gray.shape[1])


def detect_images(
    paths: Sequence[Path],
    *,
    settings: DetectSettings | None = None,
    calibration: CameraCalibration | None = None,
    tally: DetectTally | None = None,
    on_frame: Callable[[], None] | None = None,
    workers: int | None = None,
    start: int = 0,
    checkpoint: Callable[[int], None] | None = None,
) -> Iterator[DetectionRow]:
    """Detections of image files, in order (``start`` and ``checkpoint`` as for recordings).

    ``stamp_ns`` is the image's index in ``paths``, ``camera`` is :data:`IMAGE_CAMERA` and
    ``source`` the image's path (the decoder is in the row's quality).

    Without ``calibration`` (or for an image of another size) the corners are measured in
    the distorted image: the edge fits assume straight edges, and ``tally`` says so in a
    warning. An image that cannot be read is a skipped frame.
    """
    settings = DetectSettings() if settings is None else settings
    tally = DetectTally() if tally is None else tally
    mismatched: list[str] = []

    def run(pool: Pool | None, batch: list[_ImageJob]) -> Iterator[DetectionRow]:
        return rows(batch, _started(pool, _run_image_job, batch))

    def rows(
        batch: list[_ImageJob],
        results: Callable[[], list[tuple[FrameResult | str, tuple[int, int] | None]]],
    ) -> Iterator[DetectionRow]:
        for job, (result, shape) in zip(batch, results(), strict=True):
            size = None if calibration is None else (calibration.height_px, calibration.width_px)
            if shape is not None and size is not None and shape != size:
                mismatched.append(f"{job.path} ({shape[1]}x{shape[0]})")
            yield from _tallied(result, tally)

    jobs = (_ImageJob(i, str(p), calibration, settings) for i, p in enumerate(paths))
    yield from _batched(itertools.islice(jobs, start, None), run, workers, on_frame, checkpoint)
    if calibration is None:
        tally.findings.append(
            warning(
                "images_without_calibration",
                "no calibration given: corners are measured in the distorted images (not"
                " undistorted); give one with --camera-info FILE",
            )
        )
    elif mismatched:
        tally.findings.append(
            warning(
                "images_of_another_size",
                f"the calibration is {calibration.width_px}x{calibration.height_px} but"
                f" {len(mismatched)} images are not, and their corners were not undistorted;"
                f" first: {mismatched[0]}",
                images=len(mismatched),
            )
        )
