"""QR corner geometry: the TL, TR, BR, BL order from the symbol itself, and sub-pixel corners.

Decoders return a symbol's outline in their own order (ZBar starts at any corner, in either
direction). :func:`order_corners` ignores that order: it samples the module grid through the
outline, finds the three finder patterns (the corner without one is BR, see
``docs/conventions.md``) and the module count, and reads the two copies of the format
information, which tells a mirrored symbol (its grid is transposed) from a true one.

:func:`refine_corners` then fits the symbol's four outer border edges (the outer edges of the
finder patterns and of the dark modules along the border) and intersects them, so that all
four corners, BR included, are sub-pixel. With a calibration the edge points are undistorted
first, so the lines are straight; the corners are distorted back to pixels.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Final, NamedTuple

import cv2
import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from qrgraph.types import CameraCalibration

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]
BoolGrid = npt.NDArray[np.bool_]
BoolMask = npt.NDArray[np.bool_]

MAX_VERSION: Final = 40
MIN_PX_PER_MODULE: Final = 1.2
"""Shortest module edge (px) for which a version is considered."""
MIN_GRID_SCORE: Final = 0.85
"""Fraction of the fixed patterns (finders, separators, timing) that must match."""
MIN_WEAK_GRID_SCORE: Final = 0.7
"""Lowest fixed-pattern match accepted when the format information confirms the grid."""
MAX_FORMAT_DISTANCE: Final = 5
"""Largest Hamming distance of the two format-information reads (30 bits) to a codeword."""
_FORMAT_MASK: Final = 0x5412
_FORMAT_GENERATOR: Final = 0x537


def _format_codewords() -> npt.NDArray[np.int64]:
    words = []
    for data in range(32):
        rem = data << 10
        for bit in range(14, 9, -1):
            if rem & (1 << bit):
                rem ^= _FORMAT_GENERATOR << (bit - 10)
        words.append(((data << 10) | rem) ^ _FORMAT_MASK)
    return np.array(words, dtype=np.int64)


_FORMAT_WORDS: Final = _format_codewords()


class OrderedQuad(NamedTuple):
    """A symbol outline in the conventional order and what its grid says.

    ``corners_px`` (4, 2) TL, TR, BR, BL; ``modules`` the module count n (21 + 4 (version -
    1)); ``grid`` (n, n) dark modules, row 0 the top; ``grid_score`` the fraction of fixed
    patterns matched; ``format_distance`` the Hamming distance of the best format read (None
    if unread); ``mirrored`` whether the symbol reads only transposed (a mirrored view).
    """

    corners_px: F64
    modules: int
    grid: BoolGrid
    grid_score: float
    format_distance: int | None
    mirrored: bool


class RefinedCorners(NamedTuple):
    """Corners (4, 2) TL, TR, BR, BL from intersecting the four fitted border edges.

    ``edge_rms_px`` is the largest per-edge RMS distance of edge points to their line (px);
    ``edge_points`` the number of edge points used per edge (4,).
    """

    corners_px: F64
    edge_rms_px: float
    edge_points: tuple[int, int, int, int]


def signed_area2(quad_px: F64) -> float:
    """Twice the signed area of a polygon (N, 2); positive when clockwise on the screen."""
    u, v = quad_px[:, 0], quad_px[:, 1]
    return float(np.sum(u * np.roll(v, -1) - np.roll(u, -1) * v))


def is_convex(quad_px: F64) -> bool:
    """Whether a quadrilateral (4, 2) is strictly convex (in either direction)."""
    d = np.roll(quad_px, -1, axis=0) - quad_px
    cross = d[:, 0] * np.roll(d[:, 1], -1) - d[:, 1] * np.roll(d[:, 0], -1)
    return bool(np.all(cross > 0) or np.all(cross < 0))


def interior_angles_deg(quad_px: F64) -> F64:
    """Interior angles (4,) in degrees of a convex quadrilateral (4, 2)."""
    prev = np.roll(quad_px, 1, axis=0) - quad_px
    nxt = np.roll(quad_px, -1, axis=0) - quad_px
    cos = np.sum(prev * nxt, axis=1) / (
        np.linalg.norm(prev, axis=1) * np.linalg.norm(nxt, axis=1) + 1e-12
    )
    return np.asarray(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))), dtype=np.float64)


def _homography(corners_px: F64, modules: int) -> F64:
    """H mapping grid coordinates (x right, y down, 0..n) to pixels."""
    n = float(modules)
    src = np.array([[0.0, 0.0], [n, 0.0], [n, n], [0.0, n]], dtype=np.float32)
    H: F64 = np.asarray(
        cv2.getPerspectiveTransform(src, corners_px.astype(np.float32)), dtype=np.float64
    )
    return H


def _apply_h(H: F64, xy: F64) -> F64:
    p = np.column_stack([xy, np.ones(len(xy))]) @ H.T
    return np.asarray(p[:, :2] / p[:, 2:3], dtype=np.float64)


_REMAP_COLUMNS: Final = 1024
"""Points per row handed to ``cv2.remap``, whose maps must stay under 32767 rows."""


def sample_px(gray: U8 | npt.NDArray[np.float32], uv_px: F64) -> F64:
    """Bilinear grey values at pixel points (N, 2); outside the image reads as the edge."""
    n = len(uv_px)
    rows = max(1, -(-n // _REMAP_COLUMNS))
    flat = np.zeros((rows * _REMAP_COLUMNS, 2), dtype=np.float32)
    flat[:n] = uv_px.reshape(-1, 2)
    grid = flat.reshape(rows, _REMAP_COLUMNS, 2)
    out = cv2.remap(
        gray, grid[:, :, 0], grid[:, :, 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    return np.asarray(out, dtype=np.float64).reshape(-1)[:n]


def _sample_grid(gray: U8, corners_px: F64, modules: int) -> tuple[BoolGrid, float]:
    """Dark modules (n, n) sampled at module centres, and the contrast of the samples."""
    n = modules
    centres = (np.arange(n) + 0.5).astype(np.float64)
    xx, yy = np.meshgrid(centres, centres)
    uv = _apply_h(_homography(corners_px, n), np.column_stack([xx.ravel(), yy.ravel()]))
    values = sample_px(gray, uv).reshape(n, n)
    ranked = np.sort(values, axis=None)
    low, high = float(ranked[ranked.size // 10]), float(ranked[(9 * ranked.size) // 10])
    return values < 0.5 * (low + high), high - low


def _fixed_pattern(modules: int) -> tuple[BoolGrid, BoolGrid]:
    """(expected dark, known) of the finders with separators and the timing patterns."""
    n = modules
    dark = np.zeros((n, n), dtype=bool)
    known = np.zeros((n, n), dtype=bool)
    finder = np.ones((7, 7), dtype=bool)
    finder[1:6, 1:6] = False
    finder[2:5, 2:5] = True
    for r0, c0 in ((0, 0), (0, n - 7), (n - 7, 0)):
        dark[r0 : r0 + 7, c0 : c0 + 7] = finder
    known[:8, :8] = True
    known[:8, n - 8 :] = True
    known[n - 8 :, :8] = True
    timing = (np.arange(8, n - 8) % 2) == 0
    dark[6, 8 : n - 8] = timing
    dark[8 : n - 8, 6] = timing
    known[6, 8 : n - 8] = True
    known[8 : n - 8, 6] = True
    return dark, known


_PATTERNS: dict[int, tuple[BoolGrid, BoolGrid]] = {}


def _pattern(modules: int) -> tuple[BoolGrid, BoolGrid]:
    if modules not in _PATTERNS:
        _PATTERNS[modules] = _fixed_pattern(modules)
    return _PATTERNS[modules]


def grid_score(gray: U8, corners_px: F64, quad: OrderedQuad) -> float:
    """Fraction of ``quad``'s fixed patterns matched when sampled through ``corners_px``."""
    return resampled(gray, quad, corners_px).grid_score


def resampled(gray: U8, quad: OrderedQuad, corners_px: F64) -> OrderedQuad:
    """``quad`` with new corners, its grid and score sampled again through them."""
    dark, known = _pattern(quad.modules)
    grid, _ = _sample_grid(gray, corners_px, quad.modules)
    if quad.mirrored:
        grid = grid.T.copy()
    score = float(np.mean(grid[known] == dark[known]))
    return quad._replace(corners_px=np.asarray(corners_px, dtype=np.float64), grid=grid,
                         grid_score=score)


def finder_only(quad: OrderedQuad) -> OrderedQuad:
    """``quad`` with a grid holding only the finder patterns (dark wherever they are).

    Its border modules are known without sampling, so a first refinement from a poor
    outline cannot be misled by a misread data module.
    """
    dark, _ = _pattern(quad.modules)
    return quad._replace(grid=dark.copy())


def _format_distance(grid: BoolGrid) -> int:
    """Hamming distance of both format-information copies together to one codeword.

    The two copies (around the TL finder, and split between the TR and BL finders) must
    agree; reading a mirrored symbol untransposed reverses the first copy, which can come
    close to another codeword, but not both copies to the same one.
    """
    n = grid.shape[0]
    first = [(8, c) for c in range(6)] + [(8, 7), (8, 8), (7, 8)]
    first += [(r, 8) for r in range(5, -1, -1)]
    second = [(n - 1 - i, 8) for i in range(7)] + [(8, n - 8 + i) for i in range(8)]
    words = []
    for cells in (first, second):
        word = 0
        for r, c in cells:
            word = (word << 1) | int(grid[r, c])
        words.append(word)
    return min((int(w) ^ words[0]).bit_count() + (int(w) ^ words[1]).bit_count()
               for w in _FORMAT_WORDS)


def order_corners(
    gray: U8, polygon_px: F64, *, modules_hint: int | None = None
) -> OrderedQuad | None:
    """The outline (4, 2) of a decoded symbol in the order TL, TR, BR, BL, or None.

    The outline may start at any corner and run either way. Every module count the outline's
    size allows (or ``modules_hint``, the decoder's) is tried at each of the four rotations;
    the best match of finder patterns, separators and timing patterns wins. None if it
    matches less than :data:`MIN_GRID_SCORE` of them, unless it matches at least
    :data:`MIN_WEAK_GRID_SCORE`, clearly beats every other candidate and its two copies of
    the format information read as one codeword.
    """
    quad = np.asarray(polygon_px, dtype=np.float64).reshape(-1, 2)
    if quad.shape != (4, 2) or not np.all(np.isfinite(quad)) or not is_convex(quad):
        return None
    if signed_area2(quad) < 0:
        quad = quad[::-1].copy()
    shortest = float(np.min(np.linalg.norm(quad - np.roll(quad, -1, axis=0), axis=1)))
    if modules_hint is not None:
        counts = [modules_hint]
    else:
        top = min(MAX_VERSION, int((shortest / MIN_PX_PER_MODULE - 17) // 4))
        counts = [17 + 4 * v for v in range(1, top + 1)]
    scored: list[tuple[float, int, int, BoolGrid]] = []
    for n in counts:
        dark, known = _pattern(n)
        base, _ = _sample_grid(gray, quad, n)
        for k in range(4):
            # starting the outline k corners later turns the sampled grid by k quarter turns
            grid = np.rot90(base, k)
            scored.append((float(np.mean(grid[known] == dark[known])), n, k, grid))
    if not scored:
        return None
    scored.sort(key=lambda item: -item[0])
    score, n, k, grid = scored[0]
    grid = np.ascontiguousarray(grid)
    runner_up = scored[1][0] if len(scored) > 1 else 0.0
    corners = np.roll(quad, -k, axis=0)
    straight = _format_distance(grid)
    transposed = _format_distance(grid.T)
    distance = min(straight, transposed)
    # A poor outline of a small symbol (under about 2.5 px per module) misplaces the samples
    # enough to lose some matches; a clear winner whose format information reads is kept.
    clear = score >= MIN_WEAK_GRID_SCORE and score - runner_up >= 0.04
    if score < MIN_GRID_SCORE and not (clear and distance <= MAX_FORMAT_DISTANCE):
        return None
    # a transposed read wins only by a clear margin: noise in small grids flips a few bits
    mirrored = transposed <= MAX_FORMAT_DISTANCE and straight >= transposed + 3
    if mirrored:
        grid = grid.T.copy()
    return OrderedQuad(
        corners_px=corners,
        modules=n,
        grid=grid,
        grid_score=score,
        format_distance=distance if distance <= MAX_FORMAT_DISTANCE else None,
        mirrored=mirrored,
    )


# --------------------------------------------------------------------------- refinement

_PROFILE_STEP_PX: Final = 0.2
_MIN_SLOPE: Final = 0.08
"""Weakest accepted edge: its steepest slope per px over the profile's contrast."""
DEFAULT_SEARCH_MODULES: Final = 0.6
"""How far (modules) from the initial outline an edge point may lie, by default."""


_NORMALS: Final = np.array([[0.0, 1.0], [-1.0, 0.0], [0.0, -1.0], [1.0, 0.0]])
"""Inward normal (grid x, y) of edges TL-TR, TR-BR, BR-BL, BL-TL."""


def _border_samples(grid: BoolGrid) -> tuple[F64, F64, npt.NDArray[np.intp]]:
    """Points on the outer edge of every dark border module (M, 2), grid coordinates.

    Three points per module, at a quarter, half and three quarters of its edge; with their
    inward normals (M, 2) and edge index (M,) 0..3 for TL-TR, TR-BR, BR-BL, BL-TL.
    """
    n = grid.shape[0]
    offsets = np.array([0.25, 0.5, 0.75])
    borders = (grid[0, :], grid[:, n - 1], grid[n - 1, :], grid[:, 0])
    pts, edges = [], []
    for k, border in enumerate(borders):
        along = (np.flatnonzero(border)[:, None] + offsets[None, :]).ravel()
        fixed = np.full_like(along, 0.0 if k in {0, 3} else float(n))
        pts.append(np.column_stack([along, fixed] if k in {0, 2} else [fixed, along]))
        edges.append(np.full(along.size, k, dtype=np.intp))
    edge = np.concatenate(edges)
    return np.concatenate(pts).astype(np.float64), _NORMALS[edge], edge


def _edge_points(
    gray_f: npt.NDArray[np.float32], H: F64, pts: F64, normal: F64, search: float
) -> tuple[F64, npt.NDArray[np.bool_]]:
    """Sub-pixel light-to-dark edge points (M, 2) along the normals, and which were found.

    Only transitions within ``search`` modules of the outline count; the profile reaches a
    further 0.6 module outwards (quiet zone) and 0.1 module inwards.
    """
    profile_from, profile_to = -search - 0.6, search + 0.1
    a = _apply_h(H, pts + profile_from * normal)
    b = _apply_h(H, pts + profile_to * normal)
    length = float(np.mean(np.linalg.norm(b - a, axis=1)))
    steps = max(8, math.ceil(length / _PROFILE_STEP_PX))
    t = np.linspace(0.0, 1.0, steps + 1)
    uv = a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]
    values = sample_px(gray_f, uv.reshape(-1, 2)).reshape(len(pts), steps + 1)
    grad = values[:, :-2] - values[:, 2:]  # light outside, dark inside: positive at the edge
    tc = t[1:-1]
    span = profile_to - profile_from
    inside = np.flatnonzero(np.abs(profile_from + tc * span) <= search)
    j0, j1 = int(inside[0]), int(inside[-1]) + 1
    rows = np.arange(len(pts))
    i = j0 + np.argmax(grad[:, j0:j1], axis=1)
    peak = grad[rows, i]
    contrast = values.max(axis=1) - values.min(axis=1)
    step_px = 2.0 * length / steps
    ok = peak > _MIN_SLOPE * step_px * contrast
    # The centroid of the gradient lobe, not its argmax: a motion-blurred edge has a flat
    # gradient plateau whose argmax wanders, while its centroid stays on the edge.
    half = max(2, round(0.5 * steps / span))
    idx = np.clip(i[:, None] + np.arange(-half, half + 1)[None, :], 0, grad.shape[1] - 1)
    weight = np.maximum(grad[rows[:, None], idx] - 0.2 * peak[:, None], 0.0)
    total = weight.sum(axis=1)
    ok &= total > 0
    centre = (weight * tc[idx]).sum(axis=1) / np.where(ok, total, 1.0)
    found = a + centre[:, None] * (b - a)
    return np.asarray(found, dtype=np.float64), ok


def _to_normalized(cal: CameraCalibration | None, uv_px: F64) -> F64:
    if cal is None or not np.any(cal.D):
        return uv_px
    pts = uv_px.reshape(-1, 1, 2).astype(np.float64)
    if cal.distortion_model == "equidistant":
        out = cv2.fisheye.undistortPoints(pts, cal.K, cal.D[:4], P=cal.K)
    else:
        out = cv2.undistortPoints(pts, cal.K, cal.D, P=cal.K)
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def _to_pixels(cal: CameraCalibration | None, xy: F64) -> F64:
    if cal is None or not np.any(cal.D):
        return xy
    norm = (xy - cal.K[:2, 2]) / np.array([cal.fx, cal.fy])
    obj = np.column_stack([norm, np.ones(len(norm))]).reshape(-1, 1, 3)
    zero = np.zeros(3)
    if cal.distortion_model == "equidistant":
        uv, _ = cv2.fisheye.projectPoints(obj, zero, zero, cal.K, cal.D[:4])
    else:
        uv, _ = cv2.projectPoints(obj, zero, zero, cal.K, cal.D)
    return np.asarray(uv, dtype=np.float64).reshape(-1, 2)


def _fit_lines(points: F64, edge: npt.NDArray[np.intp]) -> tuple[F64, F64, F64, BoolMask] | None:
    """Total-least-squares lines through the points (M, 2) of each edge 0..3 at once.

    Returns centres (4, 2), unit directions (4, 2), each point's signed distance to its
    edge's line (M,) and which points were kept (M,); None if an edge keeps fewer than four.
    Two rounds drop points further than three robust standard deviations (at least
    0.15 px) from their line.
    """
    x, y = points[:, 0], points[:, 1]
    keep = np.ones(len(points), dtype=bool)
    centres = directions = np.zeros((4, 2))
    residual = np.zeros(len(points))
    for _ in range(3):
        w = keep.astype(np.float64)
        count = np.bincount(edge, w, minlength=4)
        if count.min() < 4:
            return None
        mx, my = np.bincount(edge, w * x, 4) / count, np.bincount(edge, w * y, 4) / count
        dx, dy = x - mx[edge], y - my[edge]
        sxx = np.bincount(edge, w * dx * dx, 4)
        syy = np.bincount(edge, w * dy * dy, 4)
        sxy = np.bincount(edge, w * dx * dy, 4)
        angle = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
        cos, sin = np.cos(angle), np.sin(angle)
        residual = dy * cos[edge] - dx * sin[edge]
        spread = 1.4826 * 1.25 * np.bincount(edge, w * np.abs(residual), 4) / count + 1e-3
        keep = np.abs(residual) < np.maximum(3.0 * spread, 0.15)[edge]
        centres, directions = np.column_stack([mx, my]), np.column_stack([cos, sin])
    if np.bincount(edge, keep.astype(np.float64), 4).min() < 4:
        return None
    return centres, directions, residual, keep


def _intersections(centres: F64, directions: F64) -> F64 | None:
    """Corner k (4, 2) where edge k - 1 meets edge k; None if two adjacent edges are parallel."""
    p, d = np.roll(centres, 1, axis=0), np.roll(directions, 1, axis=0)
    q, e = centres, directions
    det = d[:, 1] * e[:, 0] - d[:, 0] * e[:, 1]
    if np.abs(det).min() < 1e-6:
        return None
    r = q - p
    s = (r[:, 1] * e[:, 0] - r[:, 0] * e[:, 1]) / det
    return np.asarray(p + s[:, None] * d, dtype=np.float64)


def refine_corners(
    gray: U8,
    quad: OrderedQuad,
    calibration: CameraCalibration | None = None,
    *,
    search_modules: float = DEFAULT_SEARCH_MODULES,
) -> RefinedCorners | None:
    """Sub-pixel corners from the four fitted border edges, or None where an edge fails.

    Edge points are the light-to-dark transitions across the outer edge of every dark border
    module (three points per module), found as the centroid of the gradient lobe along the
    edge normal, within ``search_modules`` of the initial outline. With a calibration the
    points are undistorted before the line fits and the intersections are distorted back,
    so lens distortion does not bend the edges.
    """
    H = _homography(quad.corners_px, quad.modules)
    pts, normals, edge = _border_samples(quad.grid)
    # work on a float copy of the symbol's neighbourhood only
    edge_px = float(np.max(np.linalg.norm(np.diff(quad.corners_px, axis=0), axis=1)))
    pad = (search_modules + 1.0) * edge_px / quad.modules + 3.0
    lo = np.maximum(np.floor(quad.corners_px.min(axis=0) - pad), 0).astype(int)
    hi = np.minimum(np.ceil(quad.corners_px.max(axis=0) + pad), gray.shape[::-1]).astype(int)
    roi = gray[lo[1] : hi[1], lo[0] : hi[0]].astype(np.float32)
    shift = np.eye(3)
    shift[:2, 2] = -lo
    found, ok = _edge_points(roi, shift @ H, pts, normals, search_modules)
    found = found + lo
    found_xy = _to_normalized(calibration, found[ok])
    edge = edge[ok]
    fit = _fit_lines(found_xy, edge)
    if fit is None:
        return None
    centres, directions, residual, keep = fit
    corners = _intersections(centres, directions)
    if corners is None:
        return None
    corners_px = _to_pixels(calibration, corners)
    squares = np.bincount(edge[keep], residual[keep] ** 2, 4)
    counts = np.bincount(edge[keep], minlength=4)
    rms = float(np.sqrt(np.max(squares / counts)))
    return RefinedCorners(
        corners_px=corners_px,
        edge_rms_px=rms,
        edge_points=(int(counts[0]), int(counts[1]), int(counts[2]), int(counts[3])),
    )
