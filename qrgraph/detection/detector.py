"""The detection front end: images to :class:`~qrgraph.types.Detection` records, with reasons.

:func:`detect_frame` turns one grey image into detections and rejections. Each decoded code
is put into the TL, TR, BR, BL order from its finder patterns (:mod:`qrgraph.detection.corners`),
checked, refined to sub-pixel corners by fitting its border edges, and its payload parsed
(:func:`qrgraph.detection.payload.parse_payload`). Nothing in a frame raises: a code that fails a
check becomes a :class:`Rejection` whose ``reason`` is one of :data:`QUAD_REASONS` or a
payload rejection reason.

:func:`detect_recording` streams a whole recording: image topics are decoded and detected,
recorded AprilTag detection topics are converted as they are, and a :class:`DetectTally`
counts frames, skipped frames with their reasons, codes, rejections and payload conflicts
(one id carried by different payloads). :func:`detect_images` does the same for image files
(``stamp_ns`` is the image's index, ``source`` its path). AprilTag and ArUco markers are
detected too when ``tags`` names their dictionaries (:mod:`qrgraph.detection.tags`).

:func:`run_detect` (``qrgraph detect``) writes ``detections.jsonl``
(:mod:`qrgraph.detection.records`, one JSON object per detection) and its summary beside it.
:func:`detect_cached` and :func:`cached_detections` keep each run in a cache
(:mod:`qrgraph.detection.cache`), so that a re-run with the same inputs and settings reads it
instead of detecting again.

Quality: ``sigma_px`` is the standard deviation of each corner coordinate. For refined
corners it comes from the scatter of the edge points about their fitted lines, and is at least
a floor that grows as the code gets smaller than 3.8 px per module (:func:`_sigma_px`); a
code whose edges could not be fitted keeps the decoder's corners with a sigma of 0.75 module
(at least 1 px), and is counted as ``unrefined``.
"""

from __future__ import annotations

import itertools
import json
import math
import re
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any, Final, NamedTuple, TypeVar

import numpy as np
import numpy.typing as npt

from qrgraph import __version__
from qrgraph.detection.cache import (
    CACHE_DIR_NAME,
    Journal,
    cache_key,
    calibration_json,
    cameras_json,
    files_fingerprint,
    load_entry,
    store_entry,
)
from qrgraph.detection.corners import (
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
    side_lengths_px,
)
from qrgraph.detection.decoders import (
    DECODERS,
    DecoderName,
    RawCode,
    decode_passes,
    disagreements,
    merge_codes,
)
from qrgraph.detection.images import find_images, is_recording, read_gray
from qrgraph.detection.payload import parse_payload
from qrgraph.detection.records import (
    DetectionRow,
    Quality,
    detection_line,
    payload_bytes,
    payload_text,
)
from qrgraph.detection.tags import TAG_DICTIONARIES, detect_tags, tag_warnings
from qrgraph.errors import OutputError, PayloadError, QrgraphError, RecordingError
from qrgraph.io.ros import RecordedFrame, detections_from_apriltag, recorded_frames
from qrgraph.types import Detection

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
    from multiprocessing.pool import Pool

    from qrgraph.io.recording import RawMessage, Recording
    from qrgraph.io.session import SessionLayout
    from qrgraph.types import Camera, CameraCalibration

    RowSource = Callable[["DetectTally", int, Callable[[int], None] | None], Iterable[DetectionRow]]
    """``(tally, start, checkpoint) -> rows``: a detection run from its ``start``-th input on."""

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]

QR_FAMILY: Final = "qr"
BORDER_MARGIN_PX: Final = 1.0
"""A corner closer than this to the image edge means the symbol may be cut off, unless
both edges meeting at it leave that image edge steeply (:data:`MIN_BORDER_EDGE_ANGLE_DEG`)."""
MIN_BORDER_EDGE_ANGLE_DEG: Final = 15.0
"""A corner inside the image but within :data:`BORDER_MARGIN_PX` of its edge is kept when
both symbol edges meeting at it cross that image edge at this angle or more. An edge that
runs along the image edge has the light side of its transition cut off, and its fit moves
inward by up to 0.5 px (at 5 degrees) while its scatter, so ``sigma_px``, stays small; on
rendered views, edges at 10.7 degrees or more kept such corners within 0.11 px
(``docs/accuracy.md``)."""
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
RESAMPLE_MOVE_MODULES: Final = 0.2
"""Corners that moved less than this (modules) keep the grid score sampled before the move."""
MAX_DECODER_DISAGREEMENT_MODULES: Final = 2.0
"""Two decoders placing one symbol's corners further apart than this (modules) disagree."""
MIN_SIGMA_PX: Final = 0.05
"""Smallest ``sigma_px`` of a refined corner (codes of :data:`SIGMA_FLOOR_MODULE_PX` or more)."""
SIGMA_FLOOR_MODULE_PX: Final = 3.8
"""Below this many px per module the floor of ``sigma_px`` grows as
``(SIGMA_FLOOR_MODULE_PX / px_per_module) ** SIGMA_FLOOR_EXPONENT``."""
SIGMA_FLOOR_EXPONENT: Final = 2.5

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
    one of :data:`qrgraph.detection.payload.REJECTION_REASONS`); ``detail`` says more.
    """

    kind: str
    reason: str
    detail: str
    decoder: str
    payload: bytes


@dataclass(frozen=True, slots=True, kw_only=True)
class FrameResult:
    """What one frame gave: detections, rejected codes and the number of codes decoded.

    ``qualities`` holds, in the order of ``detections``, how each was measured (empty when
    the caller made the result without them).
    """

    detections: tuple[Detection, ...]
    rejections: tuple[Rejection, ...]
    codes_found: int
    unrefined: int = 0
    qualities: tuple[Quality, ...] = ()

    def rows(self) -> list[DetectionRow]:
        """Each detection with its quality (``Quality(decoder=source)`` where unknown)."""
        qualities = self.qualities or tuple(Quality(d.source) for d in self.detections)
        return [DetectionRow(d, q) for d, q in zip(self.detections, qualities, strict=True)]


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
    shortest = min(side_lengths_px(quad))
    if shortest < MIN_EDGE_PX:
        return TOO_SMALL, f"shortest edge {shortest:.1f} px < {MIN_EDGE_PX} px"
    angles = interior_angles_deg(quad)
    if angles.min() < MIN_ANGLE_DEG:
        return TOO_OBLIQUE, f"interior angle {angles.min():.0f} deg < {MIN_ANGLE_DEG:.0f} deg"
    # decoders' outlines can be a few pixels off: only a clearly cut symbol is rejected here,
    # the refined corners are checked again with the full margin
    return _check_border(quad, shape, margin_px=-DECODER_OUTLINE_SLACK_PX)


MIN_EDGE_RATIO: Final = 0.25
"""Shortest over longest edge of an accepted view: below it a code is seen nearly edge-on
(more than about 75 degrees off its axis), where its pose is ill-conditioned."""


def check_views(corners_px: F64, shape: tuple[int, int]) -> list[tuple[str, str] | None]:
    """Why each view of a code is degenerate, as ``(reason, detail)``, or None if usable.

    ``corners_px`` (N, 4, 2) are the corners TL, TR, BR, BL of N views in an image of
    ``shape`` (H, W). The reasons are the detector's (:data:`QUAD_REASONS`), checked in its
    order: not convex, too small (an edge under :data:`MIN_EDGE_PX`), too oblique (an interior
    angle under :data:`MIN_ANGLE_DEG`), cut by the image border (a corner outside the image,
    or within :data:`BORDER_MARGIN_PX` of its edge where an edge meeting at the corner runs
    within :data:`MIN_BORDER_EDGE_ANGLE_DEG` of it), and too oblique when seen edge-on
    (shortest over longest edge under :data:`MIN_EDGE_RATIO`). This is the gate between any
    source of detections (recorded, files, the detector) and the graph; it is vectorized
    over the views.
    """
    q = np.asarray(corners_px, dtype=np.float64).reshape(-1, 4, 2)
    d = np.roll(q, -1, axis=1) - q  # edge k runs from corner k to corner k + 1
    e = np.roll(d, -1, axis=1)
    cross = d[..., 0] * e[..., 1] - d[..., 1] * e[..., 0]
    convex = np.all(cross > 0, axis=1) | np.all(cross < 0, axis=1)
    edges = np.linalg.norm(d, axis=2)
    prev = -np.roll(d, 1, axis=1)
    lengths = np.sqrt((prev * prev).sum(axis=2) * (d * d).sum(axis=2))
    cos = (prev * d).sum(axis=2) / (lengths + 1e-12)
    angles = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    inside = _clear_of_border(q, shape)
    shortest, ratio = edges.min(axis=1), edges.min(axis=1) / np.maximum(edges.max(axis=1), 1e-12)
    oblique = angles.min(axis=1) < MIN_ANGLE_DEG
    edge_on = ratio < MIN_EDGE_RATIO
    bad = ~convex | (shortest < MIN_EDGE_PX) | oblique | ~inside.all(axis=1) | edge_on
    out: list[tuple[str, str] | None] = [None] * len(q)
    for n in np.flatnonzero(bad).tolist():
        if not convex[n]:
            out[n] = NOT_CONVEX, f"outline {np.round(q[n], 1).tolist()}"
        elif shortest[n] < MIN_EDGE_PX:
            out[n] = TOO_SMALL, f"shortest edge {shortest[n]:.1f} px < {MIN_EDGE_PX} px"
        elif oblique[n]:
            out[n] = (
                TOO_OBLIQUE,
                f"interior angle {angles[n].min():.0f} deg < {MIN_ANGLE_DEG:.0f} deg",
            )
        elif not inside[n].all():
            corner = np.round(q[n][~inside[n]][0], 1).tolist()
            out[n] = CUT_BY_BORDER, f"corner {corner} at the edge"
        else:
            out[n] = TOO_OBLIQUE, f"edge ratio {ratio[n]:.2f} < {MIN_EDGE_RATIO} (seen edge-on)"
    return out


def _clear_of_border(q: F64, shape: tuple[int, int]) -> npt.NDArray[np.bool_]:
    """Which corners (N, 4) of the quads ``q`` (N, 4, 2) the image border does not cut.

    A corner is clear :data:`BORDER_MARGIN_PX` inside the image; nearer the image edge, but
    inside the image, it is clear when both symbol edges meeting at it cross every image
    edge it is near at :data:`MIN_BORDER_EDGE_ANGLE_DEG` or more.
    """
    height, width = shape
    u, v = q[..., 0], q[..., 1]
    m = BORDER_MARGIN_PX - 0.5
    in_image = (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)
    near_side = (u < m) | (u > width - 1 - m)  # the left or right image edge (vertical)
    near_end = (v < m) | (v > height - 1 - m)  # the top or bottom image edge (horizontal)
    steep = math.sin(math.radians(MIN_BORDER_EDGE_ANGLE_DEG))
    after, before = np.roll(q, -1, axis=1) - q, np.roll(q, 1, axis=1) - q
    norm_after, norm_before = np.linalg.norm(after, axis=2), np.linalg.norm(before, axis=2)

    def crossing(axis: int) -> npt.NDArray[np.bool_]:
        # both edges leave the image edge normal to ``axis`` steeply
        crossed = (np.abs(after[..., axis]) >= steep * norm_after) & (
            np.abs(before[..., axis]) >= steep * norm_before
        )
        return np.asarray(crossed, dtype=np.bool_)

    return np.asarray(
        in_image & (~near_side | crossing(0)) & (~near_end | crossing(1)), dtype=np.bool_
    )


def _check_border(
    quad: F64, shape: tuple[int, int], margin_px: float | None = None
) -> tuple[str, str] | None:
    """Why the corners (4, 2) are cut by the image border, or None.

    ``margin_px`` None is the detector's rule (:func:`_clear_of_border`); a number asks
    every corner to lie that far inside the image (negative: that far outside at most).
    """
    height, width = shape
    m = (BORDER_MARGIN_PX if margin_px is None else margin_px) - 0.5
    corners = np.asarray(quad, dtype=np.float64).reshape(4, 2).tolist()
    # plain Python first: most corners are well inside, and numpy costs more on 4 points
    clear = [m <= u <= width - 1 - m and m <= v <= height - 1 - m for u, v in corners]
    if margin_px is None and not all(clear):
        clear = _clear_of_border(np.asarray([corners]), shape)[0].tolist()
    for (u, v), ok in zip(corners, clear, strict=True):
        if not ok:
            return CUT_BY_BORDER, f"corner {[round(u, 1), round(v, 1)]} at the edge"
    return None


def _sigma_px(edge_rms_px: float, edge_points: Sequence[int], module_px: float) -> float:
    """Standard deviation of a refined corner coordinate from its edge fits and its code's size.

    A line fitted to N points of scatter r has its offset known to about r / sqrt(N) and
    its direction to about r sqrt(12 / N) / L; the corner sits at an end of the line, which
    roughly doubles the offset term. The floor covers what the scatter does not show: the
    renderer-verified residual bias, and the blur and sampling of small modules, which make
    the corner error grow about as ``module_px ** -2.5`` below 3.8 px per module (median
    0.070, 0.037 and 0.020 px at 1.8-2.5, 2.5-3 and 3-4 px per module against 0.017 px from
    3 to 9 on rendered views; docs/accuracy.md), while the scatter stays about the same.
    """
    n = max(4, min(edge_points))
    growth = math.pow(max(1.0, SIGMA_FLOOR_MODULE_PX / module_px), SIGMA_FLOOR_EXPONENT)
    floor = MIN_SIGMA_PX * growth
    return max(floor, 2.0 * edge_rms_px / math.sqrt(n))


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
    module_px = _module_px(quad)
    if module_px < MIN_PX_PER_MODULE:
        return TOO_SMALL, f"{module_px:.2f} px per module < {MIN_PX_PER_MODULE}"
    return quad


def _module_px(quad: OrderedQuad) -> float:
    return min(side_lengths_px(quad.corners_px)) / quad.modules


class _Measured(NamedTuple):
    corners_px: F64
    sigma_px: float
    refined: bool
    edge_rms_px: float | None
    module_px: float


def _measure(
    gray: U8, code: RawCode, calibration: CameraCalibration | None
) -> _Measured | tuple[str, str]:
    """The corners of one decoded code and how well they are known, or ``(reason, detail)``."""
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
    sampled = None
    if refined is not None:
        sampled = resampled(gray, quad, refined.corners_px)
        again = refine_corners(gray, sampled, calibration, search_modules=SECOND_SEARCH_MODULES)
        refined = again if again is not None else refined
    usable = refined is not None and refined.edge_rms_px <= MAX_EDGE_RMS_PX
    if refined is not None and sampled is not None and usable:
        usable = (
            _largest_move_px(refined.corners_px, quad.corners_px)
            <= MAX_REFINE_SHIFT_MODULES * module_px + 2.0
            and is_convex(refined.corners_px)
            and _score_at(gray, quad, sampled, refined.corners_px) >= MIN_GRID_SCORE
        )
    corners_px = refined.corners_px if refined is not None and usable else quad.corners_px
    border = _check_border(corners_px, (gray.shape[0], gray.shape[1]))
    if border is not None:
        return border
    if refined is None or not usable:
        return _Measured(
            quad.corners_px, fallback_sigma, refined=False, edge_rms_px=None, module_px=module_px
        )
    sigma_px = _sigma_px(refined.edge_rms_px, refined.edge_points, module_px)
    return _Measured(
        refined.corners_px,
        sigma_px,
        refined=True,
        edge_rms_px=refined.edge_rms_px,
        module_px=module_px,
    )


def _largest_move_px(a_px: F64, b_px: F64) -> float:
    """Largest distance (px) between corresponding corners of two quads (4, 2)."""
    a, b = np.asarray(a_px, dtype=np.float64).tolist(), np.asarray(b_px, dtype=np.float64).tolist()
    return max(math.hypot(p[0] - q[0], p[1] - q[1]) for p, q in zip(a, b, strict=True))


def _score_at(gray: U8, quad: OrderedQuad, sampled: OrderedQuad, corners_px: F64) -> float:
    """The fixed-pattern score of ``quad``'s grid sampled through ``corners_px``.

    ``sampled`` is the grid already sampled through nearby corners: when no corner moved
    more than :data:`RESAMPLE_MOVE_MODULES` from them, every module centre stays inside its
    module and ``sampled``'s score stands; otherwise the grid is sampled again.
    """
    if _largest_move_px(corners_px, sampled.corners_px) <= RESAMPLE_MOVE_MODULES * _module_px(quad):
        return sampled.grid_score
    return grid_score(gray, corners_px, quad)


def detect_frame(
    gray: U8,
    *,
    stamp_ns: int,
    camera: str,
    decoder: DecoderName = "auto",
    calibration: CameraCalibration | None = None,
    tags: Sequence[str] = (),
) -> FrameResult:
    """Detections and rejections of the QR codes (and ``tags`` markers) in one grey image.

    ``gray`` is (H, W) uint8. ``calibration``, when it matches the image size, lets the edge
    fits undistort. ``tags`` names AprilTag / ArUco dictionaries of
    :data:`qrgraph.detection.tags.TAG_DICTIONARIES` to search as well (none by default). Never
    raises for bad data: every code that is not a detection is a :class:`Rejection`.
    """
    gray = np.ascontiguousarray(gray, dtype=np.uint8)
    if calibration is not None and (calibration.height_px, calibration.width_px) != gray.shape:
        calibration = None
    codes, rejections = _decoded(gray, decoder)
    detections: list[Detection] = []
    qualities: list[Quality] = []
    unrefined = 0
    for code in codes:
        measured = _measure(gray, code, calibration)
        if not isinstance(measured, _Measured):
            reason, detail = measured
            rejections.append(Rejection("quad", reason, detail, code.decoder, code.payload))
            continue
        try:
            facts = parse_payload(code.payload)
        except PayloadError as err:
            reason = str(err).partition(": ")[0]
            rejections.append(Rejection("payload", reason, str(err), code.decoder, code.payload))
            continue
        unrefined += not measured.refined
        detections.append(
            Detection(
                stamp_ns=stamp_ns,
                camera=camera,
                family=QR_FAMILY,
                landmark_id=facts.landmark_id,
                corners_px=np.asarray(measured.corners_px, dtype=np.float64),
                payload=code.payload,
                sigma_px=float(measured.sigma_px),
                source=code.decoder,
            )
        )
        qualities.append(
            Quality(
                decoder=code.decoder,
                refined=measured.refined,
                px_per_module=measured.module_px,
                edge_rms_px=measured.edge_rms_px,
            )
        )
    markers = detect_tags(gray, tags, stamp_ns=stamp_ns, camera=camera) if tags else []
    for found in markers:
        det = found.detection
        border = _check_border(det.corners_px, (gray.shape[0], gray.shape[1]))
        if border is not None:
            rejections.append(Rejection("quad", *border, det.source, b""))
            continue
        detections.append(det)
        qualities.append(
            Quality(decoder=det.source, refined=True, px_per_module=found.px_per_module)
        )
    return FrameResult(
        detections=tuple(detections),
        rejections=tuple(rejections),
        codes_found=len(codes) + len(markers),
        unrefined=unrefined,
        qualities=tuple(qualities),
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
    """Counts of a detection run over a recording or a set of images.

    ``frames_skipped`` maps a reason (the error with its numbers replaced by ``N``) to a
    count, ``skipped_examples`` keeps the first few full messages. ``recorded_detections``
    counts detections taken from recorded AprilTag topics. ``cached`` says the detections
    were read from the cache (:func:`detect_cached`); the counts are then those of the run
    that filled it, and ``elapsed_s`` is this run's.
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
    tags: tuple[str, ...] = ()
    cached: bool = False

    def to_json(self) -> dict[str, Any]:
        """The report as JSON-ready data; payloads as text in a named encoding."""
        return {
            "recording": self.recording,
            "decoder": self.decoder,
            "tags": list(self.tags),
            "qrgraph_version": __version__,
            "cached": self.cached,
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
                    "first": _seen(c.first_payload, c.first_stamp_ns, c.first_camera),
                    "second": _seen(c.second_payload, c.second_stamp_ns, c.second_camera),
                }
                for c in self.conflicts
            ],
            "detections_by_camera": dict(self.detections_by_camera),
            "landmark_ids": list(self.landmark_ids),
            "elapsed_s": round(self.elapsed_s, 3),
            "warnings": list(self.warnings),
        }

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> DetectReport:
        """The report back from :meth:`to_json` (raises KeyError / TypeError if malformed)."""

        def payload(seen: Mapping[str, Any]) -> bytes:
            return payload_bytes(seen["payload"], seen["payload_encoding"], "report")

        return cls(
            recording=str(obj["recording"]),
            decoder=str(obj["decoder"]),
            tags=tuple(obj["tags"]),
            cached=bool(obj["cached"]),
            frames=int(obj["frames"]),
            frames_skipped=dict(obj["frames_skipped"]),
            skipped_examples=tuple(obj["skipped_examples"]),
            codes_found=int(obj["codes_found"]),
            detections=int(obj["detections"]),
            recorded_detections=int(obj["recorded_detections"]),
            unrefined=int(obj["unrefined"]),
            payload_rejections=dict(obj["payload_rejections"]),
            quad_rejections=dict(obj["quad_rejections"]),
            conflicts=tuple(
                PayloadConflict(
                    landmark_id=c["landmark_id"],
                    first_payload=payload(c["first"]),
                    first_stamp_ns=int(c["first"]["stamp_ns"]),
                    first_camera=c["first"]["camera"],
                    second_payload=payload(c["second"]),
                    second_stamp_ns=int(c["second"]["stamp_ns"]),
                    second_camera=c["second"]["camera"],
                )
                for c in obj["conflicts"]
            ),
            detections_by_camera=dict(obj["detections_by_camera"]),
            landmark_ids=tuple(obj["landmark_ids"]),
            elapsed_s=float(obj["elapsed_s"]),
            warnings=tuple(obj["warnings"]),
        )

    def summary(self) -> str:
        """A few lines for the terminal."""
        skipped = sum(self.frames_skipped.values())
        lines = [
            (
                f"frames: {self.frames} ({skipped} skipped), codes decoded: {self.codes_found},"
                f" detections: {self.detections} ({self.recorded_detections} recorded,"
                f" {self.unrefined} unrefined), landmarks: {len(self.landmark_ids)}"
                + (" (from the cache)" if self.cached else "")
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


def _seen(payload: bytes, stamp_ns: int, camera: str) -> dict[str, Any]:
    text, encoding = payload_text(payload)
    return {"payload": text, "payload_encoding": encoding, "stamp_ns": stamp_ns, "camera": camera}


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

    def state(self) -> dict[str, Any]:
        """The counts as JSON data, for a checkpoint (:meth:`from_state` restores them)."""
        state = self.report("", "", 0.0).to_json()
        state["first_payloads"] = {k: _seen(*first) for k, first in self.payloads.items()}
        state["conflict_keys"] = [k for k, _ in self.conflicts]
        return state

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> DetectTally:
        """The counts of :meth:`state` (raises KeyError / TypeError / ValueError if malformed)."""
        report = DetectReport.from_json(state)
        firsts = {
            key: (
                payload_bytes(seen["payload"], seen["payload_encoding"], "checkpoint"),
                int(seen["stamp_ns"]),
                str(seen["camera"]),
            )
            for key, seen in state["first_payloads"].items()
        }
        keys = [str(k) for k in state["conflict_keys"]]
        return cls(
            frames=report.frames,
            frames_skipped=Counter(report.frames_skipped),
            skipped_examples=list(report.skipped_examples),
            codes_found=report.codes_found,
            detections=report.detections,
            recorded_detections=report.recorded_detections,
            unrefined=report.unrefined,
            payload_rejections=Counter(report.payload_rejections),
            quad_rejections=Counter(report.quad_rejections),
            by_camera=Counter(report.detections_by_camera),
            payloads=firsts,
            conflicts={
                (k, c.second_payload): c for k, c in zip(keys, report.conflicts, strict=True)
            },
            warnings=list(report.warnings),
        )

    def report(
        self, recording: str, decoder: str, elapsed_s: float, *, tags: Sequence[str] = ()
    ) -> DetectReport:
        """The frozen counts."""
        ids = sorted({key.partition(":")[2] for key in self.payloads})
        return DetectReport(
            recording=recording,
            decoder=decoder,
            tags=tuple(tags),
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
    workers: int = 1,
    tags: Sequence[str] = (),
) -> Iterator[Detection]:
    """Stream the detections of every camera of ``layout``, in log-time order.

    A camera with an image topic has its images decoded and detected (QR codes, and the
    markers of the ``tags`` dictionaries); a camera with only a recorded detection topic
    (``apriltag_msgs/AprilTagDetectionArray``) has those converted by
    :func:`qrgraph.io.ros.detections_from_apriltag`. Frames that cannot be used (corrupt
    image, bad header) are counted in ``tally`` with their reason and skipped. ``on_frame``
    is called once per message read (for a progress bar). With ``workers`` > 1, images are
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
    workers: int = 1,
    tags: Sequence[str] = (),
    start: int = 0,
    checkpoint: Callable[[int], None] | None = None,
) -> Iterator[DetectionRow]:
    """:func:`detect_recording`, with how each detection was measured.

    ``start`` messages (of the image and detection topics, in log-time order) are skipped;
    ``checkpoint(n)`` is called whenever the rows of the first ``n`` messages after them have
    all been yielded.
    """
    tally = DetectTally() if tally is None else tally
    images, recorded = _topics(layout)
    if not images and not recorded:
        tally.warnings.append(f"{recording.path} has no image or detection topic to read")
        return
    settings = DetectSettings(decoder=decoder, tags=tuple(tags))

    def run(pool: Pool | None, batch: list[RawMessage | RecordedFrame]) -> Iterator[DetectionRow]:
        return _run_batch(pool, batch, images, settings, tally)

    cameras = {topic: camera.name for topic, camera in recorded.items()}
    messages: Iterator[RawMessage | RecordedFrame]
    if images:
        messages = (
            m if m.topic in images else _converted(m, cameras[m.topic])
            for m in recording.messages([*images, *recorded])
        )
    else:  # recorded detections only: read straight from their bytes
        messages = recorded_frames(recording, cameras)
    yield from _batched(itertools.islice(messages, start, None), run, workers, on_frame, checkpoint)


BATCH_PER_WORKER: Final = 16
_T = TypeVar("_T")
_R = TypeVar("_R")


def _batched(
    items: Iterable[_T],
    run: Callable[[Pool | None, list[_T]], Iterator[_R]],
    workers: int,
    on_frame: Callable[[], None] | None,
    checkpoint: Callable[[int], None] | None = None,
) -> Iterator[_R]:
    """``run`` over ``items`` one at a time, or in batches over a pool of ``workers``.

    ``run(pool, batch)`` starts the batch on the pool when called and returns its results
    lazily, so that the next batch is read while this one is detected (two at most at once).
    ``checkpoint(n)`` follows the results of each batch, ``n`` being the items done so far.
    """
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
        decoder=job.settings.decoder,
        calibration=job.calibration,
        tags=job.settings.tags,
    )


def _tallied(result: FrameResult | str, tally: DetectTally) -> list[DetectionRow]:
    if isinstance(result, str):
        tally.skip(RecordingError(result))
        return []
    tally.add_frame(result)
    return result.rows()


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
    workers: int = 1,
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
        tally.warnings.append(
            "no calibration given: corners are measured in the distorted images (not"
            " undistorted); give one with --camera-info FILE"
        )
    elif mismatched:
        tally.warnings.append(
            f"the calibration is {calibration.width_px}x{calibration.height_px} but"
            f" {len(mismatched)} images are not, and their corners were not undistorted;"
            f" first: {mismatched[0]}"
        )


# --------------------------------------------------------------------------- runs and cache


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


class DetectRun(NamedTuple):
    """The rows of a detection run, its report and the text of its detections file."""

    rows: list[DetectionRow]
    report: DetectReport
    jsonl: str


def _resumable(
    journal: Journal | None, tally: DetectTally, rows_of: RowSource
) -> tuple[list[DetectionRow], str, DetectTally]:
    """The rows, detections file text and counts of a run, resumed from ``journal``.

    Each row is written into its line once, as it comes; the journal's checkpoints and the
    detections file take those lines.
    """
    resumed = None if journal is None else journal.resume()
    rows: list[DetectionRow] = []
    lines: list[str] = []
    start = 0
    if resumed is not None:
        try:
            tally = DetectTally.from_state(resumed.state)
        except (KeyError, TypeError, ValueError, QrgraphError):
            resumed = None
            assert journal is not None
            journal.close(remove=True)
            journal.resume()
    if resumed is not None:
        rows, lines, start = resumed.rows, resumed.lines, resumed.done
        note = (
            f"resumed an interrupted run after {start} frames ({len(rows)} detections) from"
            f" the cache's journal"
        )
        if resumed.dropped_bytes:
            note += f"; dropped {resumed.dropped_bytes} bytes written after its last checkpoint"
        tally.warnings.append(note)

    def checkpoint(done: int) -> None:
        assert journal is not None
        journal.checkpoint(start + done, lines, tally.state)

    try:
        for row in rows_of(tally, start, None if journal is None else checkpoint):
            rows.append(row)
            lines.append(detection_line(row))
    finally:
        if journal is not None:
            journal.close(remove=False)
    return rows, "".join(lines), tally


def _through_cache(
    material: Mapping[str, Any],
    cache_dir: Path | None,
    detect: Callable[[Journal | None], DetectRun],
) -> DetectRun:
    started = time.perf_counter()
    key = cache_key(material) if cache_dir is not None else ""
    if cache_dir is not None:
        entry = load_entry(cache_dir, key)
        if entry is not None:
            try:
                report = DetectReport.from_json(entry.report)
            except (KeyError, TypeError, ValueError, QrgraphError):
                pass
            else:
                elapsed = time.perf_counter() - started
                cached = replace(report, cached=True, elapsed_s=elapsed)
                return DetectRun(entry.rows, cached, entry.jsonl)
    journal = None if cache_dir is None else Journal(cache_dir, key)
    run = detect(journal)
    if cache_dir is not None and journal is not None:
        store_entry(cache_dir, key, run.jsonl, run.report.to_json())
        journal.close(remove=True)
    return run


def detect_cached(
    recording: Recording,
    layout: SessionLayout,
    settings: DetectSettings,
    cache_dir: Path | None,
    *,
    workers: int = 1,
    on_frame: Callable[[], None] | None = None,
) -> DetectRun:
    """:func:`detect_recording_rows` over a whole recording, through the cache in ``cache_dir``.

    The cache key (:mod:`qrgraph.detection.cache`) covers the recording's files (path, size,
    modification time), the cameras of ``layout`` (topics, calibrations), ``settings`` and
    the detection code; a hit returns the stored rows and report (``report.cached``).
    ``cache_dir`` None detects without the cache.
    """
    material = {
        "inputs": files_fingerprint(recording.files),
        "cameras": cameras_json(layout.cameras),
        "settings": settings.to_json(),
    }

    def rows_of(
        tally: DetectTally, start: int, checkpoint: Callable[[int], None] | None
    ) -> Iterator[DetectionRow]:
        return detect_recording_rows(
            recording,
            layout,
            decoder=settings.decoder,
            tally=tally,
            on_frame=on_frame,
            workers=workers,
            tags=settings.tags,
            start=start,
            checkpoint=checkpoint,
        )

    def detect(journal: Journal | None) -> DetectRun:
        started = time.perf_counter()
        tally = DetectTally(
            warnings=[*recording.warnings, *layout.warnings, *tag_warnings(settings.tags)]
        )
        rows, jsonl, tally = _resumable(journal, tally, rows_of)
        elapsed = time.perf_counter() - started
        report = tally.report(str(recording.path), settings.decoder, elapsed, tags=settings.tags)
        return DetectRun(rows, report, jsonl)

    return _through_cache(material, cache_dir, detect)


def cached_detections(
    recording: Recording,
    layout: SessionLayout,
    settings: DetectSettings | None = None,
    cache_dir: Path | None = None,
    *,
    workers: int = 1,
) -> list[Detection]:
    """The detections of a recording, from the cache in ``cache_dir`` when it has them.

    The solver's entry point: the same detections as :func:`detect_recording`, detected once
    per recording, cameras and settings (see :func:`detect_cached`).
    """
    settings = DetectSettings() if settings is None else settings
    run = detect_cached(recording, layout, settings, cache_dir, workers=workers)
    return [row.detection for row in run.rows]


def _images_cached(
    label: str,
    paths: Sequence[Path],
    calibration: CameraCalibration | None,
    settings: DetectSettings,
    cache_dir: Path | None,
    *,
    workers: int,
    on_frame: Callable[[], None] | None,
) -> DetectRun:
    material = {
        "inputs": files_fingerprint(paths),
        "cameras": [{"name": IMAGE_CAMERA, "calibration": calibration_json(calibration)}],
        "settings": settings.to_json(),
    }

    def rows_of(
        tally: DetectTally, start: int, checkpoint: Callable[[int], None] | None
    ) -> Iterator[DetectionRow]:
        return detect_images(
            paths,
            settings=settings,
            calibration=calibration,
            tally=tally,
            on_frame=on_frame,
            workers=workers,
            start=start,
            checkpoint=checkpoint,
        )

    def detect(journal: Journal | None) -> DetectRun:
        started = time.perf_counter()
        tally = DetectTally(warnings=tag_warnings(settings.tags))
        rows, jsonl, tally = _resumable(journal, tally, rows_of)
        elapsed = time.perf_counter() - started
        report = tally.report(label, settings.decoder, elapsed, tags=settings.tags)
        return DetectRun(rows, report, jsonl)

    return _through_cache(material, cache_dir, detect)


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
    folder (:func:`detect_outputs`); the detections file and its summary
    (:meth:`DetectReport.to_json`) are written atomically. Raises
    :class:`~qrgraph.errors.OutputError` if they exist and ``force`` is False.
    ``calibrations`` replaces cameras' calibrations (for images, the one given is used).
    With ``cache``, runs are cached in ``.qrgraph-cache/`` beside the outputs (see
    :func:`detect_cached`). ``progress`` is tqdm's ``disable`` inverted: None shows a bar
    only on a terminal. ``workers`` processes detect in parallel.
    """
    from tqdm import tqdm  # noqa: PLC0415

    from qrgraph.io.atomic import atomic_write_text, make_output_dir  # noqa: PLC0415
    from qrgraph.io.recording import open_recording  # noqa: PLC0415
    from qrgraph.io.session import (  # noqa: PLC0415
        discover,
        require_image_sizes,
        require_observations,
    )

    settings = DetectSettings(decoder=decoder, tags=tuple(tags))
    jsonl_path, summary_path = detect_outputs(out)
    existing = [p.name for p in (jsonl_path, summary_path) if p.exists()]
    if existing and not force:
        msg = (
            f"{jsonl_path.parent} already holds {existing}; pass force=True (--force) to"
            " overwrite them"
        )
        raise OutputError(msg)
    paths = [Path(inputs)] if isinstance(inputs, str | Path) else [Path(p) for p in inputs]
    if not paths:
        msg = "nothing to detect in: give one recording, or image files and folders"
        raise QrgraphError(msg)
    cache_dir = jsonl_path.parent / CACHE_DIR_NAME if cache else None
    disable = None if progress is None else not progress
    if len(paths) == 1 and is_recording(paths[0]):
        recording = open_recording(paths[0])
        layout = discover(
            recording,
            image_topics=image_topics,
            info_topics=info_topics,
            detection_topics=detection_topics,
            calibrations=calibrations,
        )
        require_observations(layout, recording)
        require_image_sizes(recording, layout)
        make_output_dir(jsonl_path.parent)
        topics = [c.image_topic or c.detection_topic for c in layout.cameras]
        total = sum(recording.topics[t].message_count for t in topics if t is not None)
        with tqdm(total=total, unit="frame", desc="detect", disable=disable) as bar:
            run = detect_cached(
                recording,
                layout,
                settings,
                cache_dir,
                workers=workers,
                on_frame=lambda: bar.update(1),
            )
    else:
        if any(is_recording(p) for p in paths):
            msg = f"give one recording or only images, not both: {[str(p) for p in paths]}"
            raise QrgraphError(msg)
        images = find_images(paths)
        calibration = _one_calibration(calibrations)
        make_output_dir(jsonl_path.parent)
        with tqdm(total=len(images), unit="image", desc="detect", disable=disable) as bar:
            run = _images_cached(
                ", ".join(str(p) for p in paths),
                images,
                calibration,
                settings,
                cache_dir,
                workers=workers,
                on_frame=lambda: bar.update(1),
            )
    report = run.report
    skipped = sum(report.frames_skipped.values())
    if report.frames == 0 and skipped:
        msg = (
            f"no frame of {report.recording} could be read: all {skipped} were skipped"
            f" ({dict(report.frames_skipped)}), e.g. {report.skipped_examples[0]}"
        )
        raise RecordingError(msg)
    atomic_write_text(jsonl_path, run.jsonl)
    atomic_write_text(summary_path, json.dumps(report.to_json(), indent=2) + "\n")
    return report


def _one_calibration(
    calibrations: Mapping[str, CameraCalibration] | None,
) -> CameraCalibration | None:
    if not calibrations:
        return None
    if len(calibrations) > 1:
        msg = f"images take one calibration (--camera-info FILE), found {sorted(calibrations)}"
        raise QrgraphError(msg)
    return next(iter(calibrations.values()))
