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
    u_next, v_next = np.concatenate([u[1:], u[:1]]), np.concatenate([v[1:], v[:1]])
    return float(np.dot(u, v_next) - np.dot(u_next, v))


def is_convex(quad_px: F64) -> bool:
    """Whether a quadrilateral (4, 2) is strictly convex (in either direction)."""
    q = np.asarray(quad_px, dtype=np.float64)
    d = q[[1, 2, 3, 0]] - q
    e = d[[1, 2, 3, 0]]
    cross = d[:, 0] * e[:, 1] - d[:, 1] * e[:, 0]
    return bool((cross > 0).all() or (cross < 0).all())


def interior_angles_deg(quad_px: F64) -> F64:
    """Interior angles (4,) in degrees of a convex quadrilateral (4, 2)."""
    q = np.asarray(quad_px, dtype=np.float64)
    prev = q[[3, 0, 1, 2]] - q
    nxt = q[[1, 2, 3, 0]] - q
    cos = (prev * nxt).sum(axis=1) / (
        np.sqrt((prev * prev).sum(axis=1) * (nxt * nxt).sum(axis=1)) + 1e-12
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
    """Points (..., 2) mapped through the homography H (one OpenCV call)."""
    shape = xy.shape
    out = cv2.perspectiveTransform(np.ascontiguousarray(xy, np.float64).reshape(-1, 1, 2), H)
    return np.asarray(out, dtype=np.float64).reshape(shape)


_REMAP_COLUMNS: Final = 1024
"""Points per row handed to ``cv2.remap``, whose maps must stay under 32767 rows."""


def _remap(gray: U8 | npt.NDArray[np.float32], uv_px: npt.NDArray[np.float32]) -> F64:
    """Bilinear grey values at a (rows, cols, 2) float32 map (each side under 32767)."""
    out = cv2.remap(gray, uv_px, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(out, dtype=np.float64)


def sample_px(gray: U8 | npt.NDArray[np.float32], uv_px: F64) -> F64:
    """Bilinear grey values at pixel points (N, 2); outside the image reads as the edge."""
    flat = np.asarray(uv_px, dtype=np.float32).reshape(-1, 2)
    n = len(flat)
    if 0 < n < _REMAP_COLUMNS:
        return _remap(gray, flat.reshape(1, n, 2)).reshape(-1)
    rows = max(1, -(-n // _REMAP_COLUMNS))
    padded = np.zeros((rows * _REMAP_COLUMNS, 2), dtype=np.float32)
    padded[:n] = flat
    return _remap(gray, padded.reshape(rows, _REMAP_COLUMNS, 2)).reshape(-1)[:n]


_CENTRES: dict[int, F64] = {}


def _module_centres(modules: int) -> F64:
    """Grid coordinates (n, n, 2) of the module centres, row by row."""
    if modules not in _CENTRES:
        c = np.arange(modules) + 0.5
        xx, yy = np.meshgrid(c, c)
        _CENTRES[modules] = np.stack([xx, yy], axis=-1)
    return _CENTRES[modules]


def _sample_grid(gray: U8, corners_px: F64, modules: int) -> tuple[BoolGrid, float]:
    """Dark modules (n, n) sampled at module centres, and the contrast of the samples."""
    n = modules
    uv = _apply_h(_homography(corners_px, n), _module_centres(n)).astype(np.float32)
    values = _remap(gray, uv)
    flat = values.reshape(-1)
    k_low, k_high = flat.size // 10, (9 * flat.size) // 10
    ranked = np.partition(flat, (k_low, k_high))
    low, high = float(ranked[k_low]), float(ranked[k_high])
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
    dark, known = _pattern(quad.modules)
    grid, _ = _sample_grid(gray, corners_px, quad.modules)
    if quad.mirrored:
        grid = grid.T.copy()
    score = float(np.mean(grid[known] == dark[known]))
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
_FORMAT_BITS: Final = (1 << np.arange(14, -1, -1)).astype(np.int64)


def _format_cells(n: int) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """Rows and columns (2, 15) of both format-information copies, most significant first."""
    if n not in _FORMAT_CELLS:
        first = [(8, c) for c in range(6)] + [(8, 7), (8, 8), (7, 8)]
        first += [(r, 8) for r in range(5, -1, -1)]
        second = [(n - 1 - i, 8) for i in range(7)] + [(8, n - 8 + i) for i in range(8)]
        cells = np.array([first, second], dtype=np.intp)
        _FORMAT_CELLS[n] = (cells[:, :, 0], cells[:, :, 1])
    return _FORMAT_CELLS[n]


def _format_distance(grid: BoolGrid) -> int:
    """Hamming distance of both format-information copies together to one codeword.

    The two copies (around the TL finder, and split between the TR and BL finders) must
    agree; reading a mirrored symbol untransposed reverses the first copy, which can come
    close to another codeword, but not both copies to the same one.
    """
    rows, cols = _format_cells(grid.shape[0])
    words = grid[rows, cols].astype(np.int64) @ _FORMAT_BITS
    distance = np.bitwise_count(_FORMAT_WORDS ^ words[0]) + np.bitwise_count(
        _FORMAT_WORDS ^ words[1]
    )
    return int(distance.min())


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
    sides = quad[[1, 2, 3, 0]] - quad
    shortest = float(np.sqrt((sides * sides).sum(axis=1).min()))
    if modules_hint is not None:
        counts = [modules_hint]
    else:
        top = min(MAX_VERSION, int((shortest / MIN_PX_PER_MODULE - 17) // 4))
        counts = [17 + 4 * v for v in range(1, top + 1)]
    scored: list[tuple[float, int, int]] = []
    bases: dict[int, BoolGrid] = {}
    for n in counts:
        cells, expected = _rotated_pattern(n)
        base, _ = _sample_grid(gray, quad, n)
        bases[n] = base
        # starting the outline k corners later turns the sampled grid by k quarter turns
        scores = (base.reshape(-1)[cells] == expected).mean(axis=1)
        scored.extend((float(scores[k]), n, k) for k in range(4))
    if not scored:
        return None
    scored.sort(key=lambda item: -item[0])
    score, n, k = scored[0]
    grid = np.ascontiguousarray(np.rot90(bases[n], k))
    runner_up = scored[1][0] if len(scored) > 1 else 0.0
    corners = quad[(np.arange(4) + k) % 4]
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


_BORDER: dict[int, tuple[F64, F64, npt.NDArray[np.intp], npt.NDArray[np.intp]]] = {}
_BORDER_OFFSETS: Final = np.array([0.25, 0.5, 0.75])


def _border_candidates(n: int) -> tuple[F64, F64, npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """Every candidate edge point of an n-module border, with normals, edges and modules.

    Points (4 n 3, 2) in grid coordinates, edge by edge (TL-TR, TR-BR, BR-BL, BL-TL), module
    by module along each edge in the order of ``_border_cells``; ``module`` (4 n 3,) is the
    index of the point's module in the concatenated border cells.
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


def _border_samples(grid: BoolGrid) -> tuple[F64, F64, npt.NDArray[np.intp]]:
    """Points on the outer edge of every dark border module (M, 2), grid coordinates.

    Three points per module, at a quarter, half and three quarters of its edge; with their
    inward normals (M, 2) and edge index (M,) 0..3 for TL-TR, TR-BR, BR-BL, BL-TL.
    """
    n = grid.shape[0]
    pts, normals, edge, module = _border_candidates(n)
    dark = np.concatenate([grid[0, :], grid[:, n - 1], grid[n - 1, :], grid[:, 0]])
    use = dark[module]
    return pts[use], normals[use], edge[use]


def _edge_points(
    gray_f: npt.NDArray[np.float32], H: F64, pts: F64, normal: F64, search: float
) -> tuple[F64, npt.NDArray[np.bool_]]:
    """Sub-pixel light-to-dark edge points (M, 2) along the normals, and which were found.

    Only transitions within ``search`` modules of the outline count; the profile reaches a
    further 0.6 module outwards (quiet zone) and 0.1 module inwards.
    """
    m = len(pts)
    profile_from, profile_to = -search - 0.6, search + 0.1
    ends = _apply_h(H, np.concatenate([pts + profile_from * normal, pts + profile_to * normal]))
    a, ab = ends[:m], ends[m:] - ends[:m]
    length = float(np.sqrt(np.einsum("ij,ij->i", ab, ab)).mean())
    span = profile_to - profile_from
    steps = max(8, math.ceil(length / _PROFILE_STEP_PX))
    t = np.linspace(0.0, 1.0, steps + 1)
    t32 = t.astype(np.float32)
    a32, ab32 = a.astype(np.float32), ab.astype(np.float32)
    map_u = a32[:, :1] + ab32[:, :1] * t32
    map_v = a32[:, 1:] + ab32[:, 1:] * t32
    # (M, steps + 1) grey values along each profile, float32 like the image
    values = cv2.remap(gray_f, map_u, map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    grad = values[:, :-2] - values[:, 2:]  # light outside, dark inside: positive at the edge
    tc = t[1:-1]
    inside = np.flatnonzero(np.abs(profile_from + tc * span) <= search)
    j0, j1 = int(inside[0]), int(inside[-1]) + 1
    i = j0 + np.argmax(grad[:, j0:j1], axis=1)
    peak = np.take_along_axis(grad, i[:, None], axis=1)
    step_px = 2.0 * length / steps
    ok = peak[:, 0] > _MIN_SLOPE * step_px * np.ptp(values, axis=1)
    # The centroid of the gradient lobe, not its argmax: a motion-blurred edge has a flat
    # gradient plateau whose argmax wanders, while its centroid stays on the edge.
    half = max(2, round(0.5 * steps / span))
    idx = np.clip(i[:, None] + np.arange(-half, half + 1)[None, :], 0, grad.shape[1] - 1)
    weight = np.maximum(np.take_along_axis(grad, idx, axis=1) - 0.2 * peak, 0.0)
    weight = weight.astype(np.float64)
    total = weight.sum(axis=1)
    ok &= total > 0
    centre = (weight * tc[idx]).sum(axis=1) / np.where(ok, total, 1.0)
    return a + centre[:, None] * ab, ok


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
    Up to two rounds drop points further than three robust standard deviations (at least
    0.15 px) from their line; the rounds stop early once the kept points stop changing.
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
        kept = keep
        keep = np.abs(residual) < np.maximum(3.0 * spread, 0.15)[edge]
        centres, directions = np.column_stack([mx, my]), np.column_stack([cos, sin])
        if np.array_equal(keep, kept):
            break  # the same points again: another round would fit the same lines
    if np.bincount(edge, keep.astype(np.float64), 4).min() < 4:
        return None
    return centres, directions, residual, keep


def _intersections(centres: F64, directions: F64) -> F64 | None:
    """Corner k (4, 2) where edge k - 1 meets edge k; None if two adjacent edges are parallel."""
    p, d = centres[[3, 0, 1, 2]], directions[[3, 0, 1, 2]]
    q, e = centres, directions
    det = d[:, 1] * e[:, 0] - d[:, 0] * e[:, 1]
    if float(np.abs(det).min()) < 1e-6:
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
