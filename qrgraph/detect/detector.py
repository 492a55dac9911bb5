"""The detection front end: images to :class:`~qrgraph.types.Detection` records, with reasons.

:func:`detect_frame` turns one grey image into detections and rejections. Each decoded code
is put into the TL, TR, BR, BL order from its finder patterns (:mod:`qrgraph.detect.corners`),
checked, refined to sub-pixel corners by fitting its border edges, and its payload parsed
(:func:`qrgraph.detect.payload.parse_payload`). Nothing in a frame raises: a code that fails a
check becomes a :class:`Rejection` whose ``reason`` is one of :data:`QUAD_REASONS` or a
payload rejection reason.

:func:`detect_recording` streams a whole recording: image topics are decoded and detected,
recorded AprilTag detection topics are converted as they are, and a :class:`DetectTally`
counts frames, skipped frames with their reasons, codes, rejections and payload conflicts
(one id carried by different payloads). :func:`run_detect` writes ``detections.csv`` and
``detect_summary.json`` for ``qrgraph detect``.

Quality: ``sigma_px`` is the standard deviation of each corner coordinate. For refined
corners it comes from the scatter of the edge points about their fitted lines; a code whose
edges could not be fitted keeps the decoder's corners with a sigma of 0.75 module (at least
1 px), and is counted as ``unrefined``.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any, Final, NamedTuple

import numpy as np
import numpy.typing as npt

from qrgraph import __version__
from qrgraph.detect.corners import (
    MIN_GRID_SCORE,
    MIN_PX_PER_MODULE,
    OrderedQuad,
    finder_only,
    grid_score,
    interior_angles_deg,
    is_convex,
    order_corners,
    refine_corners,
    resampled,
)
from qrgraph.detect.decoders import (
    DECODERS,
    DecoderName,
    RawCode,
    decode_passes,
    disagreements,
    merge_codes,
)
from qrgraph.detect.payload import parse_payload
from qrgraph.errors import OutputError, PayloadError, QrgraphError, RecordingError
from qrgraph.types import Detection

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator, Mapping, Sequence
    from multiprocessing.pool import Pool

    from qrgraph.io.recording import RawMessage, Recording
    from qrgraph.io.session import SessionLayout
    from qrgraph.types import Camera, CameraCalibration

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]

QR_FAMILY: Final = "qr"
DETECTIONS_CSV: Final = "detections.csv"
SUMMARY_JSON: Final = "detect_summary.json"
CSV_COLUMNS: Final = (
    "stamp_ns",
    "camera",
    "family",
    "landmark_id",
    "corner",
    "u_px",
    "v_px",
    "sigma_px",
    "decoder",
)

BORDER_MARGIN_PX: Final = 1.0
"""A corner closer than this to the image edge means the symbol may be cut off."""
DECODER_OUTLINE_SLACK_PX: Final = 3.0
"""How far outside the image a decoder's (unrefined) outline corner may lie."""
MIN_ANGLE_DEG: Final = 30.0
"""Smallest interior angle of an accepted quad (more oblique views are rejected)."""
MIN_EDGE_PX: Final = 12.0
"""Shortest accepted symbol edge (px)."""
MAX_EDGE_RMS_PX: Final = 0.3
"""An edge whose points scatter more than this (px RMS) about its line is not trusted."""
FIRST_SEARCH_MODULES: Final = 1.0
SECOND_SEARCH_MODULES: Final = 0.5
FALLBACK_SIGMA_MODULES: Final = 0.75
"""Sigma (in modules, at least 1 px) of the decoder's corners when refinement fails."""
MAX_REFINE_SHIFT_MODULES: Final = 1.5
"""Largest accepted move of a corner by refinement, in modules (plus 2 px)."""
MAX_DECODER_DISAGREEMENT_MODULES: Final = 2.0
"""Two decoders placing one symbol's corners further apart than this (modules) disagree."""
MIN_SIGMA_PX: Final = 0.05

NOT_CONVEX: Final = "not convex"
TOO_SMALL: Final = "too small"
TOO_OBLIQUE: Final = "too oblique"
CUT_BY_BORDER: Final = "cut by the image border"
NO_FINDERS: Final = "finder patterns not found"
MIRRORED: Final = "mirrored symbol"
DECODERS_DISAGREE: Final = "decoders disagree"
QUAD_REASONS: Final = (
    NOT_CONVEX,
    TOO_SMALL,
    TOO_OBLIQUE,
    CUT_BY_BORDER,
    NO_FINDERS,
    MIRRORED,
    DECODERS_DISAGREE,
)
"""Every reason a decoded symbol's outline can be rejected for."""


class Rejection(NamedTuple):
    """A decoded code that did not become a detection, and why.

    ``kind`` is ``"quad"`` (``reason`` in :data:`QUAD_REASONS`) or ``"payload"`` (``reason``
    one of :data:`qrgraph.detect.payload.REJECTION_REASONS`); ``detail`` says more.
    """

    kind: str
    reason: str
    detail: str
    decoder: str
    payload: bytes


@dataclass(frozen=True, slots=True, kw_only=True)
class FrameResult:
    """What one frame gave: detections, rejected codes and the number of codes decoded."""

    detections: tuple[Detection, ...]
    rejections: tuple[Rejection, ...]
    codes_found: int
    unrefined: int = 0


def _decoded(gray: U8, decoder: DecoderName) -> tuple[list[RawCode], list[Rejection]]:
    """Codes of the chosen decoder's passes, merged; codes the passes disagree on rejected.

    Two passes disagree on a symbol when they read different payloads at one place, or
    place its outline more than :data:`MAX_DECODER_DISAGREEMENT_MODULES` modules apart.
    """
    passes = decode_passes(gray, decoder)
    rejected: list[Rejection] = []
    bad: set[int] = set()
    for i, first in enumerate(passes):
        for second in passes[i + 1 :]:
            for a, b in disagreements(first, second):
                detail = (
                    f"{a.decoder} read {a.payload!r}, {b.decoder} read {b.payload!r} at the"
                    " same place"
                )
                rejected.append(Rejection("quad", DECODERS_DISAGREE, detail, decoder, a.payload))
                bad.update((id(a), id(b)))
            for a in first:
                for b in second:
                    if a.payload != b.payload or not _near(a, b) or id(a) in bad:
                        continue
                    spread = _corner_spread_px(a.polygon_px, b.polygon_px)
                    limit = max(3.0, MAX_DECODER_DISAGREEMENT_MODULES * _code_module_px(a))
                    if spread > limit:
                        detail = (
                            f"{a.decoder} and {b.decoder} outlines differ by {spread:.1f} px"
                            f" (limit {limit:.1f} px)"
                        )
                        rejected.append(
                            Rejection("quad", DECODERS_DISAGREE, detail, decoder, a.payload)
                        )
                        bad.update((id(a), id(b)))
    merged: list[RawCode] = []
    for found in passes:
        merged = merge_codes(merged, [c for c in found if id(c) not in bad])
    # a symbol rejected in one pass must not come back from another
    merged = [c for c in merged if not any(_near(c, r) for r in _by_id(passes, bad))]
    return merged, rejected


def _by_id(passes: list[list[RawCode]], ids: set[int]) -> list[RawCode]:
    return [c for found in passes for c in found if id(c) in ids]


def _near(a: RawCode, b: RawCode) -> bool:
    size = float(np.ptp(a.polygon_px, axis=0).max())
    return bool(np.hypot(*(a.polygon_px.mean(axis=0) - b.polygon_px.mean(axis=0))) < 0.25 * size)


def _code_module_px(code: RawCode) -> float:
    modules = code.modules or 21
    edges = np.linalg.norm(code.polygon_px - np.roll(code.polygon_px, -1, axis=0), axis=1)
    return float(edges.mean() / modules)


def _corner_spread_px(a: F64, b: F64) -> float:
    """Largest distance from a corner of ``a`` to the nearest corner of ``b``."""
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    return float(d.min(axis=1).max())


def _check_outline(polygon_px: F64, shape: tuple[int, int]) -> tuple[str, str] | None:
    quad = polygon_px
    if quad.shape != (4, 2) or not is_convex(quad):
        return NOT_CONVEX, f"outline {np.round(quad, 1).tolist()}"
    shortest = float(np.min(np.linalg.norm(quad - np.roll(quad, -1, axis=0), axis=1)))
    if shortest < MIN_EDGE_PX:
        return TOO_SMALL, f"shortest edge {shortest:.1f} px < {MIN_EDGE_PX} px"
    angles = interior_angles_deg(quad)
    if angles.min() < MIN_ANGLE_DEG:
        return TOO_OBLIQUE, f"interior angle {angles.min():.0f} deg < {MIN_ANGLE_DEG:.0f} deg"
    # decoders' outlines can be a few pixels off: only a clearly cut symbol is rejected here,
    # the refined corners are checked again with the full margin
    return _check_border(quad, shape, margin_px=-DECODER_OUTLINE_SLACK_PX)


def _check_border(
    quad: F64, shape: tuple[int, int], margin_px: float = BORDER_MARGIN_PX
) -> tuple[str, str] | None:
    height, width = shape
    u, v = quad[:, 0], quad[:, 1]
    m = margin_px - 0.5
    inside = (u >= m) & (u <= width - 1 - m) & (v >= m) & (v <= height - 1 - m)
    if not inside.all():
        return CUT_BY_BORDER, f"corner {np.round(quad[~inside][0], 1).tolist()} at the edge"
    return None


def _sigma_px(edge_rms_px: float, edge_points: Sequence[int]) -> float:
    """Standard deviation of a refined corner coordinate from its edge fits.

    A line fitted to N points of scatter r has its offset known to about r / sqrt(N) and
    its direction to about r sqrt(12 / N) / L; the corner sits at an end of the line, which
    roughly doubles the offset term. The floor covers the renderer-verified residual bias.
    """
    n = max(4, min(edge_points))
    return max(MIN_SIGMA_PX, 2.0 * edge_rms_px / math.sqrt(n))


def _ordered(gray: U8, code: RawCode) -> OrderedQuad | tuple[str, str]:
    """The checked, ordered outline of a decoded code, or ``(reason, detail)``."""
    problem = _check_outline(code.polygon_px, (gray.shape[0], gray.shape[1]))
    if problem is not None:
        return problem
    quad = order_corners(gray, code.polygon_px, modules_hint=code.modules)
    if quad is None:
        counted = "" if code.modules is None else f" of {code.modules} modules"
        return NO_FINDERS, f"no rotation of the outline shows the finder patterns{counted}"
    if quad.mirrored:
        return MIRRORED, "the symbol reads only transposed: a mirror image of a code"
    if _module_px(quad) < MIN_PX_PER_MODULE:
        return TOO_SMALL, f"{_module_px(quad):.2f} px per module < {MIN_PX_PER_MODULE}"
    return quad


def _module_px(quad: OrderedQuad) -> float:
    edges = np.linalg.norm(quad.corners_px - np.roll(quad.corners_px, -1, axis=0), axis=1)
    return float(edges.min() / quad.modules)


def _measure(
    gray: U8, code: RawCode, calibration: CameraCalibration | None
) -> tuple[F64, float, bool] | tuple[str, str]:
    """``(corners_px, sigma_px, refined)`` of one decoded code, or ``(reason, detail)``."""
    quad = _ordered(gray, code)
    if not isinstance(quad, OrderedQuad):
        return quad
    module_px = _module_px(quad)
    fallback_sigma = max(1.0, FALLBACK_SIGMA_MODULES * module_px)
    # The first pass fits the finder patterns' outer edges only, searching a whole module
    # around the decoder's outline (zxing-cpp's BR can be a module off); the second samples
    # the grid again through the first's corners and fits every dark border module.
    refined = refine_corners(
        gray, finder_only(quad), calibration, search_modules=FIRST_SEARCH_MODULES
    )
    if refined is not None:
        again = refine_corners(
            gray,
            resampled(gray, quad, refined.corners_px),
            calibration,
            search_modules=SECOND_SEARCH_MODULES,
        )
        refined = again if again is not None else refined
    usable = refined is not None and refined.edge_rms_px <= MAX_EDGE_RMS_PX
    if refined is not None and usable:
        shift = float(np.linalg.norm(refined.corners_px - quad.corners_px, axis=1).max())
        usable = (
            shift <= MAX_REFINE_SHIFT_MODULES * module_px + 2.0
            and is_convex(refined.corners_px)
            and grid_score(gray, refined.corners_px, quad) >= MIN_GRID_SCORE
        )
    corners_px = refined.corners_px if refined is not None and usable else quad.corners_px
    border = _check_border(corners_px, (gray.shape[0], gray.shape[1]))
    if border is not None:
        return border
    if refined is None or not usable:
        return quad.corners_px, fallback_sigma, False
    return refined.corners_px, _sigma_px(refined.edge_rms_px, refined.edge_points), True


def detect_frame(
    gray: U8,
    *,
    stamp_ns: int,
    camera: str,
    decoder: DecoderName = "auto",
    calibration: CameraCalibration | None = None,
) -> FrameResult:
    """Detections and rejections of the QR codes in one grey image (H, W) uint8.

    ``calibration``, when it matches the image size, lets the edge fits undistort. Never
    raises for bad data: every code that is not a detection is a :class:`Rejection`.
    """
    gray = np.ascontiguousarray(gray, dtype=np.uint8)
    if calibration is not None and (calibration.height_px, calibration.width_px) != gray.shape:
        calibration = None
    codes, rejections = _decoded(gray, decoder)
    detections: list[Detection] = []
    unrefined = 0
    for code in codes:
        measured = _measure(gray, code, calibration)
        if isinstance(measured[0], str):
            reason, detail = measured
            rejections.append(
                Rejection("quad", str(reason), str(detail), code.decoder, code.payload)
            )
            continue
        corners_px, sigma_px, refined = measured
        try:
            facts = parse_payload(code.payload)
        except PayloadError as err:
            reason = str(err).partition(": ")[0]
            rejections.append(Rejection("payload", reason, str(err), code.decoder, code.payload))
            continue
        unrefined += not refined
        detections.append(
            Detection(
                stamp_ns=stamp_ns,
                camera=camera,
                family=QR_FAMILY,
                landmark_id=facts.landmark_id,
                corners_px=np.asarray(corners_px, dtype=np.float64),
                payload=code.payload,
                sigma_px=float(sigma_px),
                source=code.decoder,
            )
        )
    return FrameResult(
        detections=tuple(detections),
        rejections=tuple(rejections),
        codes_found=len(codes),
        unrefined=unrefined,
    )


# --------------------------------------------------------------------------- recordings


class PayloadConflict(NamedTuple):
    """One landmark id carried by two different payloads, with where each was first seen."""

    landmark_id: str
    first_payload: bytes
    first_stamp_ns: int
    first_camera: str
    second_payload: bytes
    second_stamp_ns: int
    second_camera: str


@dataclass(frozen=True, slots=True, kw_only=True)
class DetectReport:
    """Counts of a detection run over a recording.

    ``frames_skipped`` maps a reason (the error with its numbers replaced by ``N``) to a
    count, ``skipped_examples`` keeps the first few full messages. ``recorded_detections``
    counts detections taken from recorded AprilTag topics.
    """

    recording: str
    decoder: str
    frames: int
    frames_skipped: Mapping[str, int]
    skipped_examples: tuple[str, ...]
    codes_found: int
    detections: int
    recorded_detections: int
    unrefined: int
    payload_rejections: Mapping[str, int]
    quad_rejections: Mapping[str, int]
    conflicts: tuple[PayloadConflict, ...]
    detections_by_camera: Mapping[str, int]
    landmark_ids: tuple[str, ...]
    elapsed_s: float
    warnings: tuple[str, ...] = ()

    def to_json(self) -> dict[str, Any]:
        """The report as JSON-ready data; payloads as text (undecodable bytes escaped)."""
        return {
            "recording": self.recording,
            "decoder": self.decoder,
            "qrgraph_version": __version__,
            "frames": self.frames,
            "frames_skipped": dict(self.frames_skipped),
            "skipped_examples": list(self.skipped_examples),
            "codes_found": self.codes_found,
            "detections": self.detections,
            "recorded_detections": self.recorded_detections,
            "unrefined": self.unrefined,
            "payload_rejections": dict(self.payload_rejections),
            "quad_rejections": dict(self.quad_rejections),
            "conflicts": [
                {
                    "landmark_id": c.landmark_id,
                    "first": {
                        "payload": _text(c.first_payload),
                        "stamp_ns": c.first_stamp_ns,
                        "camera": c.first_camera,
                    },
                    "second": {
                        "payload": _text(c.second_payload),
                        "stamp_ns": c.second_stamp_ns,
                        "camera": c.second_camera,
                    },
                }
                for c in self.conflicts
            ],
            "detections_by_camera": dict(self.detections_by_camera),
            "landmark_ids": list(self.landmark_ids),
            "elapsed_s": round(self.elapsed_s, 3),
            "warnings": list(self.warnings),
        }

    def summary(self) -> str:
        """A few lines for the terminal."""
        skipped = sum(self.frames_skipped.values())
        lines = [
            (
                f"frames: {self.frames} ({skipped} skipped), codes decoded: {self.codes_found},"
                f" detections: {self.detections} ({self.recorded_detections} recorded,"
                f" {self.unrefined} unrefined), landmarks: {len(self.landmark_ids)}"
            ),
        ]
        for title, counts in (
            ("skipped frames", self.frames_skipped),
            ("payload rejections", self.payload_rejections),
            ("quad rejections", self.quad_rejections),
        ):
            if counts:
                text = ", ".join(f"{reason}: {n}" for reason, n in sorted(counts.items()))
                lines.append(f"{title}: {text}")
        lines.extend(
            f"payload conflict for id {c.landmark_id!r}: {_text(c.first_payload)!r} vs"
            f" {_text(c.second_payload)!r}"
            for c in self.conflicts
        )
        lines.extend(f"warning: {w}" for w in self.warnings)
        return "\n".join(lines)


def _text(payload: bytes) -> str:
    return payload.decode("utf-8", errors="backslashreplace")


_MAX_EXAMPLES: Final = 20


@dataclass(slots=True)
class DetectTally:
    """Running counts of :func:`detect_recording`; :meth:`report` freezes them."""

    frames: int = 0
    frames_skipped: Counter[str] = field(default_factory=Counter)
    skipped_examples: list[str] = field(default_factory=list)
    codes_found: int = 0
    detections: int = 0
    recorded_detections: int = 0
    unrefined: int = 0
    payload_rejections: Counter[str] = field(default_factory=Counter)
    quad_rejections: Counter[str] = field(default_factory=Counter)
    by_camera: Counter[str] = field(default_factory=Counter)
    payloads: dict[str, tuple[bytes, int, str]] = field(default_factory=dict)
    conflicts: dict[tuple[str, bytes], PayloadConflict] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def skip(self, err: Exception) -> None:
        """Count a frame that could not be used."""
        text = str(err)
        reason = re.sub(r"\d+", "N", text.partition(": ")[2] or text)
        self.frames_skipped[reason] += 1
        if len(self.skipped_examples) < _MAX_EXAMPLES:
            self.skipped_examples.append(text)

    def add_frame(self, result: FrameResult) -> None:
        """Count one detected frame."""
        self.frames += 1
        self.codes_found += result.codes_found
        self.unrefined += result.unrefined
        for rejection in result.rejections:
            is_payload = rejection.kind == "payload"
            target = self.payload_rejections if is_payload else self.quad_rejections
            target[rejection.reason] += 1
        for det in result.detections:
            self.add_detection(det)

    def add_detection(self, det: Detection, *, recorded: bool = False) -> None:
        """Count one detection and check its payload against the id's first payload."""
        self.detections += 1
        self.recorded_detections += recorded
        self.by_camera[det.camera] += 1
        key = f"{det.family}:{det.landmark_id}"
        payload = det.payload if det.payload is not None else b""
        first = self.payloads.setdefault(key, (payload, det.stamp_ns, det.camera))
        if first[0] != payload and (key, payload) not in self.conflicts:
            self.conflicts[(key, payload)] = PayloadConflict(
                landmark_id=det.landmark_id,
                first_payload=first[0],
                first_stamp_ns=first[1],
                first_camera=first[2],
                second_payload=payload,
                second_stamp_ns=det.stamp_ns,
                second_camera=det.camera,
            )

    def report(self, recording: str, decoder: str, elapsed_s: float) -> DetectReport:
        """The frozen counts."""
        ids = sorted({key.partition(":")[2] for key in self.payloads})
        return DetectReport(
            recording=recording,
            decoder=decoder,
            frames=self.frames,
            frames_skipped=dict(self.frames_skipped),
            skipped_examples=tuple(self.skipped_examples),
            codes_found=self.codes_found,
            detections=self.detections,
            recorded_detections=self.recorded_detections,
            unrefined=self.unrefined,
            payload_rejections=dict(self.payload_rejections),
            quad_rejections=dict(self.quad_rejections),
            conflicts=tuple(self.conflicts.values()),
            detections_by_camera=dict(self.by_camera),
            landmark_ids=tuple(ids),
            elapsed_s=elapsed_s,
            warnings=tuple(self.warnings),
        )


def detect_recording(
    recording: Recording,
    layout: SessionLayout,
    *,
    decoder: DecoderName = "auto",
    tally: DetectTally | None = None,
    on_frame: Callable[[], None] | None = None,
    workers: int = 1,
) -> Iterator[Detection]:
    """Stream the detections of every camera of ``layout``, in log-time order.

    A camera with an image topic has its images decoded and detected; a camera with only a
    recorded detection topic (``apriltag_msgs/AprilTagDetectionArray``) has those converted
    by :func:`qrgraph.io.ros.detections_from_apriltag`. Frames that cannot be used (corrupt
    image, bad header) are counted in ``tally`` with their reason and skipped. ``on_frame``
    is called once per message read (for a progress bar). With ``workers`` > 1, images are
    decoded and detected by that many processes, :data:`BATCH_PER_WORKER` frames each at a
    time, so memory stays bounded; the output is the same, in the same order. Workers are
    spawned, so a script that asks for them must guard its entry point with
    ``if __name__ == "__main__":`` (the ``qrgraph`` console script does).
    """
    tally = DetectTally() if tally is None else tally
    images, recorded = _topics(layout)
    if not images and not recorded:
        tally.warnings.append(f"{recording.path} has no image or detection topic to read")
        return
    messages = recording.messages([*images, *recorded])
    if workers <= 1:
        for message in messages:
            if on_frame is not None:
                on_frame()
            yield from _run_batch(None, [message], images, recorded, decoder, tally)
        return
    import multiprocessing  # noqa: PLC0415

    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        batch: list[RawMessage] = []
        for message in messages:
            if on_frame is not None:
                on_frame()
            batch.append(message)
            if len(batch) >= BATCH_PER_WORKER * workers:
                yield from _run_batch(pool, batch, images, recorded, decoder, tally)
                batch = []
        yield from _run_batch(pool, batch, images, recorded, decoder, tally)


BATCH_PER_WORKER: Final = 16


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
    decoder: DecoderName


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


def _job(message: RawMessage, camera: Camera, decoder: DecoderName) -> _Job:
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
        decoder=decoder,
    )


def _run_job(job: _Job) -> FrameResult | str:
    """Detections of one image message, or the reason it cannot be used."""
    from qrgraph.io.ros import decode_image, header_of  # noqa: PLC0415

    message = SimpleNamespace(**job.fields)
    try:
        stamp_ns, _ = header_of(message, job.topic)
        gray = decode_image(message, job.msg_type, job.topic)
    except RecordingError as err:
        return str(err)
    return detect_frame(
        gray,
        stamp_ns=stamp_ns,
        camera=job.camera,
        decoder=job.decoder,
        calibration=job.calibration,
    )


def _tallied(result: FrameResult | str, tally: DetectTally) -> tuple[Detection, ...]:
    if isinstance(result, str):
        tally.skip(RecordingError(result))
        return ()
    tally.add_frame(result)
    return result.detections


def _run_batch(  # noqa: PLR0917 - internal helper of detect_recording
    pool: Pool | None,
    batch: list[RawMessage],
    images: Mapping[str, Camera],
    recorded: Mapping[str, Camera],
    decoder: DecoderName,
    tally: DetectTally,
) -> Iterator[Detection]:
    jobs = [_job(m, images[m.topic], decoder) for m in batch if m.topic not in recorded]
    if pool is None:
        results = iter([_run_job(job) for job in jobs])
    else:
        results = iter(pool.map(_run_job, jobs, chunksize=max(1, len(jobs) // 8)))
    for message in batch:
        if message.topic in recorded:
            yield from _recorded(message, recorded[message.topic], tally)
        else:
            yield from _tallied(next(results), tally)


def _recorded(message: RawMessage, camera: Camera, tally: DetectTally) -> list[Detection]:
    from qrgraph.io.ros import detections_from_apriltag  # noqa: PLC0415

    try:
        found = detections_from_apriltag(message.message, message.topic, camera.name)
    except RecordingError as err:
        tally.skip(err)
        return []
    tally.frames += 1
    for det in found:
        tally.add_detection(det, recorded=True)
    return found


def detections_csv(detections: Sequence[Detection]) -> str:
    """CSV text of detections: one row per corner, columns :data:`CSV_COLUMNS`."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for det in detections:
        for corner, (u, v) in enumerate(det.corners_px):
            writer.writerow(
                [
                    det.stamp_ns,
                    det.camera,
                    det.family,
                    det.landmark_id,
                    corner,
                    f"{u:.4f}",
                    f"{v:.4f}",
                    f"{det.sigma_px:.4f}",
                    det.source,
                ]
            )
    return buffer.getvalue()


def read_detections_csv(path: Path) -> list[Detection]:
    """Detections back from a ``detections.csv`` written by :func:`run_detect`.

    Payloads are not stored in the CSV, so ``payload`` is None.
    """
    path = Path(path)
    with path.open(newline="", encoding="utf-8") as stream:
        rows = list(csv.reader(stream))
    if not rows or tuple(rows[0]) != CSV_COLUMNS:
        msg = f"{path}: header is {rows[0] if rows else []}, expected {list(CSV_COLUMNS)}"
        raise OutputError(msg)
    out: list[Detection] = []
    body = rows[1:]
    if len(body) % 4:
        msg = f"{path}: {len(body)} corner rows, expected a multiple of 4"
        raise OutputError(msg)
    for i in range(0, len(body), 4):
        group = body[i : i + 4]
        first = group[0]
        if [int(r[4]) for r in group] != [0, 1, 2, 3] or any(r[:4] != first[:4] for r in group):
            msg = f"{path}: rows {i + 2} to {i + 5} are not corners 0..3 of one detection"
            raise OutputError(msg)
        out.append(
            Detection(
                stamp_ns=int(first[0]),
                camera=first[1],
                family=first[2],
                landmark_id=first[3],
                corners_px=np.array([[float(r[5]), float(r[6])] for r in group]),
                sigma_px=float(first[7]),
                source=first[8],
            )
        )
    return out


def run_detect(
    recording_path: Path,
    out_dir: Path,
    *,
    decoder: DecoderName = "auto",
    image_topics: Sequence[str] | None = None,
    info_topics: Sequence[str] | Mapping[str, str] | None = None,
    detection_topics: Sequence[str] | None = None,
    force: bool = False,
    progress: bool | None = None,
    workers: int = 1,
) -> DetectReport:
    """Detect every code of a recording into ``out_dir``; the library side of ``qrgraph detect``.

    Writes ``out_dir/detections.csv`` (:func:`detections_csv`) and
    ``out_dir/detect_summary.json`` (:meth:`DetectReport.to_json`) atomically. Raises
    :class:`~qrgraph.errors.OutputError` if they exist and ``force`` is False. ``progress``
    is tqdm's ``disable`` inverted: None shows a bar only on a terminal. ``workers``
    processes detect in parallel (see :func:`detect_recording`).
    """
    from tqdm import tqdm  # noqa: PLC0415

    from qrgraph.io.atomic import atomic_write_text  # noqa: PLC0415
    from qrgraph.io.recording import open_recording  # noqa: PLC0415
    from qrgraph.io.session import discover  # noqa: PLC0415

    if decoder not in DECODERS:
        msg = f"unknown decoder {decoder!r}; expected one of {list(DECODERS)}"
        raise QrgraphError(msg)
    out_dir = Path(out_dir)
    outputs = [out_dir / DETECTIONS_CSV, out_dir / SUMMARY_JSON]
    existing = [p.name for p in outputs if p.exists()]
    if existing and not force:
        msg = f"{out_dir} already holds {existing}; pass force=True (--force) to overwrite them"
        raise OutputError(msg)
    started = time.perf_counter()
    recording = open_recording(Path(recording_path))
    layout = discover(
        recording,
        image_topics=image_topics,
        info_topics=info_topics,
        detection_topics=detection_topics,
    )
    topics = [c.image_topic or c.detection_topic for c in layout.cameras]
    total = sum(recording.topics[t].message_count for t in topics if t is not None)
    tally = DetectTally(warnings=[*recording.warnings, *layout.warnings])
    with tqdm(
        total=total, unit="frame", desc="detect", disable=None if progress is None else not progress
    ) as bar:
        detections = list(
            detect_recording(
                recording,
                layout,
                decoder=decoder,
                tally=tally,
                on_frame=lambda: bar.update(1),
                workers=workers,
            )
        )
    report = tally.report(str(recording.path), decoder, time.perf_counter() - started)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / DETECTIONS_CSV, detections_csv(detections))
    atomic_write_text(out_dir / SUMMARY_JSON, json.dumps(report.to_json(), indent=2) + "\n")
    return report
