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

The loops over samples (grid and edge profiles, bilinear, and the robust line fits) are
compiled by numba and cached on disk beside this module (``__pycache__``): on the few
hundred points of one symbol, numpy's per-call overhead cost more than the arithmetic.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Final, NamedTuple, TypeVar, cast

import cv2
import numba
import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from collections.abc import Callable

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
    pts = np.asarray(quad_px, dtype=np.float64).tolist()
    return float(sum(u * v_next - u_next * v for (u, v), (u_next, v_next) in _sides(pts)))


def _sides(pts: list[list[float]]) -> list[tuple[list[float], list[float]]]:
    """Each vertex of a polygon with the next one, the last with the first."""
    return list(zip(pts, pts[1:] + pts[:1], strict=True))


# The tests on 4-point quads below run in plain Python: on arrays this small, numpy's
# per-call overhead costs more than the arithmetic.


def is_convex(quad_px: F64) -> bool:
    """Whether a quadrilateral (4, 2) is strictly convex (in either direction)."""
    pts = np.asarray(quad_px, dtype=np.float64).tolist()
    d = [(q[0] - p[0], q[1] - p[1]) for p, q in _sides(pts)]
    cross = [a[0] * b[1] - a[1] * b[0] for a, b in zip(d, d[1:] + d[:1], strict=True)]
    return all(c > 0 for c in cross) or all(c < 0 for c in cross)


def interior_angles_deg(quad_px: F64) -> F64:
    """Interior angles (4,) in degrees of a convex quadrilateral (4, 2)."""
    pts = np.asarray(quad_px, dtype=np.float64).tolist()
    angles = []
    for k, (u, v) in enumerate(pts):
        (pu, pv), (nu, nv) = pts[k - 1], pts[(k + 1) % len(pts)]
        a_u, a_v, b_u, b_v = pu - u, pv - v, nu - u, nv - v
        cos = (a_u * b_u + a_v * b_v) / (math.hypot(a_u, a_v) * math.hypot(b_u, b_v) + 1e-12)
        angles.append(math.degrees(math.acos(min(max(cos, -1.0), 1.0))))
    return np.array(angles)


def side_lengths_px(quad_px: F64) -> list[float]:
    """Length (px) of each side of a polygon (N, 2), from vertex k to vertex k + 1."""
    pts = np.asarray(quad_px, dtype=np.float64).tolist()
    return [math.hypot(q[0] - p[0], q[1] - p[1]) for p, q in _sides(pts)]


def _homography(corners_px: F64, modules: int) -> F64:
    """H mapping grid coordinates (x right, y down, 0..n) to pixels."""
    n = float(modules)
    src = np.array([[0.0, 0.0], [n, 0.0], [n, n], [0.0, n]], dtype=np.float32)
    H: F64 = np.asarray(
        cv2.getPerspectiveTransform(src, corners_px.astype(np.float32)), dtype=np.float64
    )
    return H


_F = TypeVar("_F", bound="Callable[..., object]")


def _compiled(function: _F) -> _F:
    """``function`` compiled by numba (nopython), cached on disk beside this module."""
    return cast("_F", numba.njit(cache=True, nogil=True, error_model="numpy")(function))


@_compiled
def _bilinear(gray: U8, u: float, v: float) -> float:
    """Grey value at pixel (u, v), bilinear; outside the image reads as the nearest edge."""
    height, width = gray.shape
    u = min(max(u, 0.0), width - 1.0)
    v = min(max(v, 0.0), height - 1.0)
    return _bilinear_inside(gray, u, v, min(int(u), width - 2), min(int(v), height - 2))


@_compiled
def _bilinear_inside(gray: U8, u: float, v: float, u0: int, v0: int) -> float:
    """Grey value at pixel (u, v), bilinear from pixels u0, u0 + 1 and v0, v0 + 1."""
    fu, fv = u - u0, v - v0
    top = (1.0 - fu) * gray[v0, u0] + fu * gray[v0, u0 + 1]
    bottom = (1.0 - fu) * gray[v0 + 1, u0] + fu * gray[v0 + 1, u0 + 1]
    return float((1.0 - fv) * top + fv * bottom)


@_compiled
def _map_h(H: F64, x: float, y: float) -> tuple[float, float]:
    """The point (x, y) mapped through the homography H."""
    w = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    return (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / w, (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / w


@_compiled
def _grid_values(gray: U8, H: F64, modules: int) -> F64:
    """Grey values (n, n) at the module centres, row by row, through H (grid to pixels)."""
    values = np.empty((modules, modules))
    for row in range(modules):
        for col in range(modules):
            u, v = _map_h(H, col + 0.5, row + 0.5)
            values[row, col] = _bilinear(gray, u, v)
    return values


def _sample_grid(gray: U8, corners_px: F64, modules: int) -> BoolGrid:
    """Dark modules (n, n) sampled at module centres through the outline ``corners_px``.

    A module is dark below halfway between the 10th and the 90th percentile of the samples.
    """
    values = _grid_values(gray, _homography(corners_px, modules), modules)
    ranked = np.sort(values.reshape(-1))  # faster than np.partition at two ranks
    k_low, k_high = ranked.size // 10, (9 * ranked.size) // 10
    dark: BoolGrid = values < 0.5 * (ranked[k_low] + ranked[k_high])
    return dark


@_compiled
def _pattern_scores(grid: BoolGrid, cells: npt.NDArray[np.intp], expected: BoolGrid) -> F64:
    """Per row of ``cells`` (R, K), the fraction of ``grid`` matching ``expected`` (R, K).

    ``cells`` are flat indices into ``grid``.
    """
    flat = grid.ravel()
    scores = np.zeros(cells.shape[0])
    for r in range(cells.shape[0]):
        hits = 0
        for j in range(cells.shape[1]):
            hits += flat[cells[r, j]] == expected[r, j]
        scores[r] = hits / cells.shape[1]
    return scores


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


_ROTATED: dict[int, tuple[npt.NDArray[np.intp], BoolGrid]] = {}


def _rotated_pattern(modules: int) -> tuple[npt.NDArray[np.intp], BoolGrid]:
    """Where the fixed patterns lie in a grid turned by k quarter turns, k = 0..3.

    Flat indices (4, K) into the unturned grid of the known cells of ``np.rot90(grid, k)``,
    and their expected darkness (4, K).
    """
    if modules not in _ROTATED:
        dark, known = _pattern(modules)
        index = np.arange(modules * modules).reshape(modules, modules)
        cells = np.stack([np.rot90(index, k)[known] for k in range(4)])
        expected = np.stack([dark[known]] * 4)
        _ROTATED[modules] = (cells, expected)
    return _ROTATED[modules]


def grid_score(gray: U8, corners_px: F64, quad: OrderedQuad) -> float:
    """Fraction of ``quad``'s fixed patterns matched when sampled through ``corners_px``."""
    return resampled(gray, quad, corners_px).grid_score


def resampled(gray: U8, quad: OrderedQuad, corners_px: F64) -> OrderedQuad:
    """``quad`` with new corners, its grid and score sampled again through them."""
    cells, expected = _rotated_pattern(quad.modules)
    grid = _sample_grid(gray, corners_px, quad.modules)
    if quad.mirrored:
        grid = grid.T.copy()
    score = float(_pattern_scores(grid, cells[:1], expected[:1])[0])  # unturned
    return quad._replace(
        corners_px=np.asarray(corners_px, dtype=np.float64), grid=grid, grid_score=score
    )


def finder_only(quad: OrderedQuad) -> OrderedQuad:
    """``quad`` with a grid holding only the finder patterns (dark wherever they are).

    Its border modules are known without sampling, so a first refinement from a poor
    outline cannot be misled by a misread data module.
    """
    dark, _ = _pattern(quad.modules)
    return quad._replace(grid=dark.copy())


_FORMAT_CELLS: dict[int, tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]] = {}


def _format_cells(n: int) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """Rows and columns (2, 15) of both format-information copies, most significant first."""
    if n not in _FORMAT_CELLS:
        first = [(8, c) for c in range(6)] + [(8, 7), (8, 8), (7, 8)]
        first += [(r, 8) for r in range(5, -1, -1)]
        second = [(n - 1 - i, 8) for i in range(7)] + [(8, n - 8 + i) for i in range(8)]
        cells = np.array([first, second], dtype=np.intp)
        _FORMAT_CELLS[n] = (cells[:, :, 0].copy(), cells[:, :, 1].copy())
    return _FORMAT_CELLS[n]


@_compiled
def _format_hamming(
    grid: BoolGrid,
    rows: npt.NDArray[np.intp],
    cols: npt.NDArray[np.intp],
    words: npt.NDArray[np.int64],
) -> int:
    """Smallest Hamming distance of the two reads ``grid[rows[i], cols[i]]`` to one of ``words``."""
    first = second = 0
    for i in range(rows.shape[1]):
        first = (first << 1) | int(grid[rows[0, i], cols[0, i]])
        second = (second << 1) | int(grid[rows[1, i], cols[1, i]])
    best = 2 * rows.shape[1]
    for word in words:
        distance = 0
        for read in (first, second):
            bits = word ^ read
            while bits:
                bits &= bits - 1
                distance += 1
        best = min(best, distance)
    return int(best)


def _format_distance(grid: BoolGrid, *, transposed: bool = False) -> int:
    """Hamming distance of both format-information copies together to one codeword.

    The two copies (around the TL finder, and split between the TR and BL finders) must
    agree; reading a mirrored symbol untransposed reverses the first copy, which can come
    close to another codeword, but not both copies to the same one. ``transposed`` reads
    them from ``grid.T``.
    """
    rows, cols = _format_cells(grid.shape[0])
    if transposed:
        rows, cols = cols, rows
    return int(_format_hamming(grid, rows, cols, _FORMAT_WORDS))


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
    shortest = min(side_lengths_px(quad))
    if modules_hint is not None:
        counts = [modules_hint]
    else:
        top = min(MAX_VERSION, int((shortest / MIN_PX_PER_MODULE - 17) // 4))
        counts = [17 + 4 * v for v in range(1, top + 1)]
    scored: list[tuple[float, int, int]] = []
    bases: dict[int, BoolGrid] = {}
    for n in counts:
        cells, expected = _rotated_pattern(n)
        base = _sample_grid(gray, quad, n)
        bases[n] = base
        # starting the outline k corners later turns the sampled grid by k quarter turns
        scores = _pattern_scores(base, cells, expected).tolist()
        scored.extend((scores[k], n, k) for k in range(4))
    if not scored:
        return None
    scored.sort(key=lambda item: -item[0])
    score, n, k = scored[0]
    grid = np.ascontiguousarray(np.rot90(bases[n], k))
    runner_up = scored[1][0] if len(scored) > 1 else 0.0
    corners = quad[(np.arange(4) + k) % 4]
    straight = _format_distance(grid)
    transposed = _format_distance(grid, transposed=True)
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


_BORDER: dict[int, tuple[F64, F64, npt.NDArray[np.intp], npt.NDArray[np.intp]]] = {}
_BORDER_OFFSETS: Final = np.array([0.25, 0.5, 0.75])


def _border_candidates(n: int) -> tuple[F64, F64, npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """Every candidate edge point of an n-module border, with normals, edges and modules.

    Points (4 n 3, 2) in grid coordinates, edge by edge (TL-TR, TR-BR, BR-BL, BL-TL), module
    by module along each edge (grid row 0, column n - 1, row n - 1, column 0, each in
    increasing order); ``module`` (4 n 3,) is the index of the point's module in those
    concatenated border cells.
    """
    if n not in _BORDER:
        along = (np.arange(n)[:, None] + _BORDER_OFFSETS[None, :]).ravel()
        zero, full = np.zeros_like(along), np.full_like(along, float(n))
        pts = np.concatenate(
            [
                np.column_stack([along, zero]),
                np.column_stack([full, along]),
                np.column_stack([along, full]),
                np.column_stack([zero, along]),
            ]
        )
        edge = np.repeat(np.arange(4, dtype=np.intp), along.size)
        module = np.repeat(np.arange(4 * n, dtype=np.intp), _BORDER_OFFSETS.size)
        _BORDER[n] = (pts, _NORMALS[edge], edge, module)
    return _BORDER[n]


@_compiled
def _sample_profile(gray: U8, start: F64, step: F64, values: F64) -> float:
    """Grey values along ``start + t step``, t = 0..1 in ``len(values)`` samples; their range."""
    height, width = gray.shape
    steps = len(values) - 1
    u_end, v_end = start[0] + step[0], start[1] + step[1]
    # a profile inside the image (most are) needs no clamping, since it is a segment
    inside = (
        min(start[0], u_end) >= 0.0
        and max(start[0], u_end) < width - 1.0
        and min(start[1], v_end) >= 0.0
        and max(start[1], v_end) < height - 1.0
    )
    lo, hi = np.inf, -np.inf
    for j in range(steps + 1):
        t = j / steps
        u, v = start[0] + step[0] * t, start[1] + step[1] * t
        value = _bilinear_inside(gray, u, v, int(u), int(v)) if inside else _bilinear(gray, u, v)
        values[j] = value
        lo, hi = min(lo, value), max(hi, value)
    return hi - lo


@_compiled
def _lobe(grad: F64, first: int, last: int, half: int) -> tuple[float, float]:
    """The gradient peak between samples ``first`` and ``last`` (exclusive), and its centroid.

    The centroid (in samples) is that of the gradient above a fifth of the peak within
    ``half`` samples of it; NaN if there is none.
    """
    i = first
    for g in range(first + 1, last):
        if grad[g] > grad[i]:
            i = g
    peak = grad[i]
    total = weighted = 0.0
    for g in range(i - half, i + half + 1):
        gc = min(max(g, 0), len(grad) - 1)
        w = max(grad[gc] - 0.2 * peak, 0.0)
        total += w
        weighted += w * gc
    return peak, weighted / total if total > 0.0 else np.nan


@_compiled
def _edge_points(gray: U8, H: F64, pts: F64, normal: F64, search: float) -> tuple[F64, BoolMask]:
    """Sub-pixel light-to-dark edge points (M, 2) along the normals, and which were found.

    ``pts`` (M, 2) and their inward ``normal`` (M, 2) are in grid coordinates, mapped to
    pixels by H. Each profile runs from 0.6 module outside (the quiet zone) to 0.1 module
    inside the search range and is sampled every 0.2 px (bilinear); the light-to-dark
    gradient is its central difference. Only a gradient peak within ``search`` modules of
    the outline counts, and only one steeper than :data:`_MIN_SLOPE` per px of the
    profile's grey range. The edge is the centroid of the gradient lobe, not its argmax: a
    motion-blurred edge has a flat gradient plateau whose argmax wanders, while its
    centroid stays on the edge.
    """
    m = pts.shape[0]
    profile_from, profile_to = -search - 0.6, search + 0.1
    span = profile_to - profile_from
    a, ab = np.empty((m, 2)), np.empty((m, 2))
    length = 0.0
    for k in range(m):
        x, y, nx, ny = pts[k, 0], pts[k, 1], normal[k, 0], normal[k, 1]
        a[k, 0], a[k, 1] = _map_h(H, x + profile_from * nx, y + profile_from * ny)
        u_to, v_to = _map_h(H, x + profile_to * nx, y + profile_to * ny)
        ab[k, 0], ab[k, 1] = u_to - a[k, 0], v_to - a[k, 1]
        length += math.sqrt(ab[k, 0] ** 2 + ab[k, 1] ** 2) / m
    steps = max(8, math.ceil(length / _PROFILE_STEP_PX))
    # gradient sample g lies at t = (g + 1) / steps along the profile
    first, last = -1, 0
    for g in range(steps - 1):
        if abs(profile_from + (g + 1) / steps * span) <= search:
            first = g if first < 0 else first
            last = g + 1
    half = max(2, math.floor(0.5 * steps / span + 0.5))
    min_peak_per_range = _MIN_SLOPE * 2.0 * length / steps
    found = np.zeros((m, 2))
    ok = np.zeros(m, dtype=np.bool_)
    values = np.empty(steps + 1)
    grad = np.empty(steps - 1)
    for k in range(m):
        grey_range = _sample_profile(gray, a[k], ab[k], values)
        for g in range(steps - 1):  # light outside, dark inside: positive at the edge
            grad[g] = values[g] - values[g + 2]
        peak, centre = _lobe(grad, first, last, half)
        if peak > min_peak_per_range * grey_range and not np.isnan(centre):
            ok[k] = True
            t = (centre + 1) / steps
            found[k, 0], found[k, 1] = a[k, 0] + t * ab[k, 0], a[k, 1] + t * ab[k, 1]
    return found, ok


_NO_LENS: Final = 0
_RADIAL_TANGENTIAL: Final = 1
_EQUIDISTANT: Final = 2
_UNDISTORT_ITERATIONS: Final = 5
"""Fixed-point rounds for plumb_bob and rational_polynomial (OpenCV's ``undistortPoints``)."""
_FISHEYE_ITERATIONS: Final = 10
_FISHEYE_EPS: Final = 1e-8
"""Newton rounds and step tolerance for equidistant (OpenCV's ``fisheye.undistortPoints``)."""


def _lens(calibration: CameraCalibration | None) -> tuple[int, F64]:
    """The lens model (``_NO_LENS``, ...) and its numbers for the compiled code.

    The numbers (13,) are fx, fy, cx, cy, the skew K[0, 1], then the distortion coefficients
    in ROS order (k1 k2 p1 p2 k3 k4 k5 k6, or k1 k2 k3 k4 for equidistant), zero-padded.
    """
    params = np.zeros(13)
    if calibration is None or not np.any(calibration.D):
        return _NO_LENS, params
    K = calibration.K
    params[:5] = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    fisheye = calibration.distortion_model == "equidistant"
    coefficients = np.asarray(calibration.D, dtype=np.float64)[: 4 if fisheye else 8]
    params[5 : 5 + coefficients.size] = coefficients
    return (_EQUIDISTANT if fisheye else _RADIAL_TANGENTIAL), params


@_compiled
def _undistorted(lens: int, params: F64, u: float, v: float) -> tuple[float, float]:
    """Pixel (u, v) with the lens distortion removed, in the pixels of the same K.

    The same iterations as OpenCV's ``undistortPoints`` (5 fixed-point rounds) and
    ``fisheye.undistortPoints`` (Newton on the angle, at most 10 rounds, 1e-8 tolerance;
    an unconverged or flipped point goes to -1e6 px as there), with ``P = K``.
    """
    fx, fy, cx, cy, skew = params[0], params[1], params[2], params[3], params[4]
    k = params[5:]
    if lens == _NO_LENS:
        return u, v
    if lens == _RADIAL_TANGENTIAL:
        x0 = x = (u - cx) * (1.0 / fx)
        y0 = y = (v - cy) * (1.0 / fy)
        for _ in range(_UNDISTORT_ITERATIONS):
            r2 = x * x + y * y
            icdist = (1 + ((k[7] * r2 + k[6]) * r2 + k[5]) * r2) / (
                1 + ((k[4] * r2 + k[1]) * r2 + k[0]) * r2
            )
            if icdist < 0:
                x, y = x0, y0
                break
            delta_x = 2 * k[2] * x * y + k[3] * (r2 + 2 * x * x)
            delta_y = k[2] * (r2 + 2 * y * y) + 2 * k[3] * x * y
            x, y = (x0 - delta_x) * icdist, (y0 - delta_y) * icdist
        return fx * x + skew * y + cx, fy * y + cy
    wx, wy = (u - cx) / fx, (v - cy) / fy
    theta_d = min(max(-0.5 * math.pi, math.sqrt(wx * wx + wy * wy)), 0.5 * math.pi)
    theta, scale, converged = theta_d, 0.0, False
    if abs(theta_d) > _FISHEYE_EPS:
        for _ in range(_FISHEYE_ITERATIONS):
            t2 = theta * theta
            t4 = t2 * t2
            t6, t8 = t4 * t2, t4 * t4
            a2, a4, a6, a8 = k[0] * t2, k[1] * t4, k[2] * t6, k[3] * t8
            fix = (theta * (1 + a2 + a4 + a6 + a8) - theta_d) / (
                1 + 3 * a2 + 5 * a4 + 7 * a6 + 9 * a8
            )
            theta -= fix
            if abs(fix) < _FISHEYE_EPS:
                converged = True
                break
        scale = math.tan(theta) / theta_d
    else:
        converged = True
    if not converged or (theta_d < 0 < theta) or (theta < 0 < theta_d):
        return -1e6, -1e6
    x, y = wx * scale, wy * scale
    return fx * x + skew * y + cx, fy * y + cy


@_compiled
def _distorted(lens: int, params: F64, u: float, v: float) -> tuple[float, float]:
    """An undistorted pixel (u, v) of :func:`_undistorted` back through the lens.

    As OpenCV's ``projectPoints`` and ``fisheye.projectPoints`` (which ignore the skew) of
    the ray ``((u - cx) / fx, (v - cy) / fy, 1)``.
    """
    fx, fy, cx, cy = params[0], params[1], params[2], params[3]
    k = params[5:]
    if lens == _NO_LENS:
        return u, v
    x, y = (u - cx) / fx, (v - cy) / fy
    r2 = x * x + y * y
    if lens == _RADIAL_TANGENTIAL:
        r4 = r2 * r2
        r6 = r4 * r2
        cdist = 1 + k[0] * r2 + k[1] * r4 + k[4] * r6
        icdist2 = 1.0 / (1 + k[5] * r2 + k[6] * r4 + k[7] * r6)
        xd = x * cdist * icdist2 + k[2] * 2 * x * y + k[3] * (r2 + 2 * x * x)
        yd = y * cdist * icdist2 + k[2] * (r2 + 2 * y * y) + k[3] * 2 * x * y
        return xd * fx + cx, yd * fy + cy
    r = math.sqrt(r2)
    theta = math.atan(r)
    t2 = theta * theta
    t3 = t2 * theta
    t5, t7, t9 = t3 * t2, t3 * t2 * t2, t3 * t3 * t3
    theta_d = theta + k[0] * t3 + k[1] * t5 + k[2] * t7 + k[3] * t9
    cdist = theta_d / r if r > 1e-8 else 1.0
    return x * cdist * fx + cx, y * cdist * fy + cy


@_compiled
def _fit_round(points: F64, edge: npt.NDArray[np.intp], keep: BoolMask, line: F64) -> F64:
    """Fit each edge's line (centre x, y, direction x, y in ``line`` (4, 4)) to its kept points.

    Returns each point's signed distance to its edge's line (M,).
    """
    m = points.shape[0]
    count, sx, sy = np.zeros(4), np.zeros(4), np.zeros(4)
    for p in range(m):
        if keep[p]:
            count[edge[p]] += 1.0
            sx[edge[p]] += points[p, 0]
            sy[edge[p]] += points[p, 1]
    mx, my = sx / count, sy / count
    sxx, syy, sxy = np.zeros(4), np.zeros(4), np.zeros(4)
    dx, dy = points[:, 0] - mx[edge], points[:, 1] - my[edge]
    for p in range(m):
        if keep[p]:
            sxx[edge[p]] += dx[p] * dx[p]
            syy[edge[p]] += dy[p] * dy[p]
            sxy[edge[p]] += dx[p] * dy[p]
    angle = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    line[:, 0], line[:, 1], line[:, 2], line[:, 3] = mx, my, np.cos(angle), np.sin(angle)
    residual: F64 = dy * line[edge, 2] - dx * line[edge, 3]
    return residual


@_compiled
def _kept_per_edge(edge: npt.NDArray[np.intp], keep: BoolMask) -> F64:
    count = np.zeros(4)
    for p in range(len(edge)):
        count[edge[p]] += keep[p]
    return count


@_compiled
def _fit_quad(points: F64, edge: npt.NDArray[np.intp]) -> tuple[F64, F64, BoolMask, bool]:
    """Total-least-squares lines through the points (M, 2) of edges 0..3, and their corners.

    Returns the corners (4, 2), corner k where edge k - 1 meets edge k; each point's signed
    distance to its edge's line (M,); which points were kept (M,); and whether the fit
    holds: every edge keeps four points and no two adjacent edges are parallel. Up to two
    rounds drop points further than three robust standard deviations (at least 0.15 px)
    from their line; the rounds stop early once the kept points stop changing. Compiled
    with numba, like :func:`_edge_points`.
    """
    keep = np.ones(points.shape[0], dtype=np.bool_)
    residual = np.zeros(points.shape[0])
    corners = np.zeros((4, 2))
    line = np.zeros((4, 4))  # centre x, centre y, direction x, direction y
    for _ in range(3):
        count = _kept_per_edge(edge, keep)
        if count.min() < 4:
            return corners, residual, keep, False
        residual = _fit_round(points, edge, keep, line)
        spread = np.zeros(4)
        for p in range(len(edge)):
            spread[edge[p]] += abs(residual[p]) if keep[p] else 0.0
        limit = np.maximum(3.0 * (1.4826 * 1.25 * spread / count + 1e-3), 0.15)
        kept = np.abs(residual) < limit[edge]
        if np.array_equal(kept, keep):
            break  # the same points again: another round would fit the same lines
        keep = kept
    if _kept_per_edge(edge, keep).min() < 4:
        return corners, residual, keep, False
    for k in range(4):
        a, d = line[(k + 3) % 4, :2], line[(k + 3) % 4, 2:]
        b, e = line[k, :2], line[k, 2:]
        det = d[1] * e[0] - d[0] * e[1]
        if abs(det) < 1e-6:
            return corners, residual, keep, False
        corners[k] = a + ((b[1] - a[1]) * e[0] - (b[0] - a[0]) * e[1]) / det * d
    return corners, residual, keep, True


@_compiled
def _refine_pass(  # noqa: PLR0917 - the arrays of one compiled call
    gray: U8,
    H: F64,
    grid: BoolGrid,
    candidates: F64,
    normals: F64,
    edges: npt.NDArray[np.intp],
    modules: npt.NDArray[np.intp],
    search: float,
    lens: int,
    params: F64,
) -> tuple[F64, float, npt.NDArray[np.int64], bool]:
    """One refinement pass: edge points, undistorted, fitted, corners distorted back.

    ``candidates``, ``normals``, ``edges`` and ``modules`` are :func:`_border_candidates`;
    those on the outer edge of a dark border module of ``grid`` are used. Returns the corners
    (4, 2) px, the largest per-edge RMS of the kept points about their line, the kept points
    per edge (4,) and whether the fit holds (:func:`_fit_quad`).
    """
    n = grid.shape[0]
    dark = np.empty(4 * n, dtype=np.bool_)
    for i in range(n):
        dark[i], dark[n + i] = grid[0, i], grid[i, n - 1]
        dark[2 * n + i], dark[3 * n + i] = grid[n - 1, i], grid[i, 0]
    use = np.empty(len(modules), dtype=np.bool_)
    for p in range(len(modules)):
        use[p] = dark[modules[p]]
    found, ok = _edge_points(gray, H, candidates[use], normals[use], search)
    edge_of = edges[use][ok]
    points = np.empty((len(edge_of), 2))
    j = 0
    for k in range(len(ok)):
        if ok[k]:
            points[j, 0], points[j, 1] = _undistorted(lens, params, found[k, 0], found[k, 1])
            j += 1
    corners, residual, keep, fitted = _fit_quad(points, edge_of)
    counts = np.zeros(4, dtype=np.int64)
    if not fitted:
        return corners, 0.0, counts, False
    squares = np.zeros(4)
    for p in range(len(edge_of)):
        if keep[p]:
            counts[edge_of[p]] += 1
            squares[edge_of[p]] += residual[p] ** 2
    rms = math.sqrt(np.max(squares / counts))
    for k in range(4):
        corners[k, 0], corners[k, 1] = _distorted(lens, params, corners[k, 0], corners[k, 1])
    return corners, rms, counts, True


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
    so lens distortion does not bend the edges. The whole pass is one compiled call.
    """
    H = _homography(quad.corners_px, quad.modules)
    candidates, normals, edges, modules = _border_candidates(quad.modules)
    lens, params = _lens(calibration)
    corners_px, rms, counts, fitted = _refine_pass(
        gray, H, quad.grid, candidates, normals, edges, modules, search_modules, lens, params
    )
    if not fitted:
        return None
    kept = counts.tolist()
    return RefinedCorners(
        corners_px=corners_px,
        edge_rms_px=float(rms),
        edge_points=(kept[0], kept[1], kept[2], kept[3]),
    )
