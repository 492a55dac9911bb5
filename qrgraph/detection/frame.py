"""Per-frame detection: one grey image to :class:`~qrgraph.types.Detection` records, with reasons.

:func:`detect_frame` turns one grey image into detections and rejections. Each decoded code
is put into the TL, TR, BR, BL order from its finder patterns (:mod:`qrgraph.detection.corners`),
checked, refined to sub-pixel corners by fitting its border edges, and its payload parsed
(:func:`qrgraph.detection.payload.parse_payload`). Nothing in a frame raises: a code that fails a
check becomes a :class:`Rejection` whose ``reason`` is one of :data:`QUAD_REASONS` or a
payload rejection reason; a code cut by the image border is kept for its payload only,
with corners that :func:`check_views` rejects and a large sigma (:func:`_cut`). AprilTag and
ArUco markers are detected too when ``tags`` names
their dictionaries (:mod:`qrgraph.detection.tags`). :func:`check_views` is the same gate on
corners from any source.

Quality: ``sigma_px`` is the standard deviation of each corner coordinate. For refined
corners it comes from the scatter of the edge points about their fitted lines, and is at least
a floor that grows as the code gets smaller than 3.8 px per module (:func:`_sigma_px`); a
code whose edges could not be fitted keeps the decoder's corners with a sigma of 0.75 module
(at least 1 px), and is counted as ``unrefined``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Final, NamedTuple

import numpy as np
import numpy.typing as npt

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
    DecoderName,
    RawCode,
    decode_passes,
    disagreements,
    merge_codes,
)
from qrgraph.detection.payload import parse_payload
from qrgraph.detection.records import DetectionRow, Quality
from qrgraph.detection.tags import detect_tags
from qrgraph.errors import PayloadError
from qrgraph.types import Detection

if TYPE_CHECKING:
    from collections.abc import Sequence

    from qrgraph.types import CameraCalibration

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
inward while its scatter, so ``sigma_px``, stays small; steeper edges keep such corners
accurate (``docs/accuracy.md``, "The detector")."""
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


def _check_outline(
    polygon_px: F64, shape: tuple[int, int], *, border: bool = True
) -> tuple[str, str] | None:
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
    return _check_border(quad, shape, margin_px=-DECODER_OUTLINE_SLACK_PX) if border else None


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
    edge fit's residual bias, and the blur and sampling of small modules, which make the corner
    error grow about as ``module_px ** -2.5`` below :data:`SIGMA_FLOOR_MODULE_PX` px per module
    while the scatter stays about the same (``docs/accuracy.md``, "Corner error on rendered
    frames").
    """
    n = max(4, min(edge_points))
    growth = math.pow(max(1.0, SIGMA_FLOOR_MODULE_PX / module_px), SIGMA_FLOOR_EXPONENT)
    floor = MIN_SIGMA_PX * growth
    return max(floor, 2.0 * edge_rms_px / math.sqrt(n))


def _ordered(gray: U8, code: RawCode, *, cut: bool = False) -> OrderedQuad | tuple[str, str]:
    """The checked, ordered outline of a decoded code, or ``(reason, detail)``.

    ``cut`` skips the image border check of the decoder's outline (for a code already
    known to be cut, kept for its payload).
    """
    shape = (gray.shape[0], gray.shape[1])
    problem = _check_outline(code.polygon_px, shape, border=not cut)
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


CUT_SIGMA_MODULES: Final = 4.0
"""Sigma (in modules, at least the unrefined one) of a code cut by the image border: it is
kept for its payload, and its view fails :func:`check_views`, so it is no measurement."""


def _cut(code: RawCode, quad: OrderedQuad | None, corners_px: F64 | None) -> _Measured:
    """A code cut by the image border, kept for its payload (see :data:`CUT_SIGMA_MODULES`).

    Its corners are the refined ones where the edges could be fitted, else the ordered or,
    failing that, the decoder's outline (zxing-cpp's is in symbol order); at least one of
    them is outside the image or unreliably near its edge, so the graph's gate drops it.
    """
    if quad is not None:
        module_px = _module_px(quad)
        corners = quad.corners_px if corners_px is None else corners_px
    else:
        corners = np.asarray(code.polygon_px, dtype=np.float64)
        module_px = min(side_lengths_px(corners)) / (code.modules or 21)
    sigma_px = max(1.0, FALLBACK_SIGMA_MODULES * module_px, CUT_SIGMA_MODULES * module_px)
    return _Measured(corners, sigma_px, refined=False, edge_rms_px=None, module_px=module_px)


def _measure(
    gray: U8, code: RawCode, calibration: CameraCalibration | None
) -> _Measured | tuple[str, str]:
    """The corners of one decoded code and how well they are known, or ``(reason, detail)``.

    A code read light on dark (``code.inverted``) is measured in the inverted image, where
    its finder patterns and border modules are dark as the ordering and the edge fits expect.
    """
    if code.inverted:
        gray = np.bitwise_not(gray)
    quad = _ordered(gray, code)
    if not isinstance(quad, OrderedQuad) and quad[0] == CUT_BY_BORDER:
        quad = _ordered(gray, code, cut=True)
        if not isinstance(quad, OrderedQuad):
            # not orderable with a finder pattern cut off: the decoder's outline
            return _cut(code, None, None) if code.polygon_px.shape == (4, 2) else quad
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
    if _check_border(corners_px, (gray.shape[0], gray.shape[1])) is not None:
        return _cut(code, quad, corners_px)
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
