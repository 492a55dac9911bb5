"""Corner order from the finder patterns, mirror detection and sub-pixel edge refinement."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qrgraph.detection import corners
from qrgraph.detection.corners import (
    finder_only,
    interior_angles_deg,
    is_convex,
    order_corners,
    refine_corners,
    resampled,
    signed_area2,
)
from qrgraph.detection.decoders import decode_opencv, decode_zbar, decode_zxing
from qrgraph.detection.frame import MIRRORED, detect_frame
from qrgraph.types import CameraCalibration

from .conftest import Code, code_pose, render_frame

DECODERS = {"zxing": decode_zxing, "zbar": decode_zbar, "opencv": decode_opencv}
ROLLS_DEG = [0, 90, 180, 270, 37, 212]


def _frame(roll_deg: float, seed: int, yaw_deg: float = 25.0):
    code = Code("LM-12", 0.1, code_pose(roll_deg=roll_deg, yaw_deg=yaw_deg, t=(0.02, 0.01, 0.3)))
    return render_frame([code], seed=seed)


def test_format_codewords_match_the_standard():
    # ISO/IEC 18004 table C.1: level M, mask 0 is 101010000010010; level L, mask 4 is
    # 110011000101111; level H, mask 7 is 000100000111011.
    words = set(corners._FORMAT_WORDS.tolist())
    assert len(words) == 32
    assert {0b101010000010010, 0b110011000101111, 0b000100000111011} <= words


@pytest.mark.parametrize("roll_deg", ROLLS_DEG)
def test_every_outline_order_becomes_tl_tr_br_bl(roll_deg):
    """Whatever corner a decoder starts at, and in whichever direction, the order comes
    out TL, TR, BR, BL, proved against the renderer's truth."""
    frame = _frame(roll_deg, seed=roll_deg)
    truth = frame.views[0].corners_px
    for k, reverse in itertools.product(range(4), (False, True)):
        polygon = np.roll(truth, k, axis=0)
        polygon = polygon[::-1] if reverse else polygon
        quad = order_corners(frame.image, polygon + 0.7)
        assert quad is not None
        assert quad.modules == 21
        assert not quad.mirrored
        assert quad.format_distance == 0
        assert np.abs(quad.corners_px - 0.7 - truth).max() < 1e-9


@pytest.mark.parametrize("roll_deg", ROLLS_DEG)
@pytest.mark.parametrize("decoder", list(DECODERS))
def test_each_decoder_is_normalised_and_refined(roll_deg, decoder):
    frame = _frame(roll_deg, seed=100 + roll_deg)
    truth = frame.views[0].corners_px
    codes = DECODERS[decoder](frame.image)
    if not codes:
        pytest.skip(f"{decoder} does not read this view")  # recall is measured elsewhere
    quad = order_corners(frame.image, codes[0].polygon_px, modules_hint=codes[0].modules)
    assert quad is not None
    # each corner is nearest to the truth's corner of the same name (zxing-cpp's BR can be
    # more than a module off, so no distance bound here)
    nearest = np.linalg.norm(quad.corners_px[:, None] - truth[None], axis=2).argmin(axis=1)
    assert nearest.tolist() == [0, 1, 2, 3]
    result = detect_frame(
        frame.image, stamp_ns=0, camera="c", decoder=decoder, calibration=frame.calibration
    )
    (det,) = result.detections
    assert np.linalg.norm(det.corners_px - truth, axis=1).max() < 0.25


@pytest.mark.parametrize("roll_deg", [0, 90, 180, 37])
@pytest.mark.parametrize("decoder", ["zbar", "opencv", "auto"])
def test_a_mirrored_code_is_reported_not_used(roll_deg, decoder):
    """A mirror image reverses the corner order's handedness: no camera sees a real code
    that way, and using it would flip the landmark. It is rejected with its reason."""
    frame = _frame(roll_deg, seed=200 + roll_deg)
    mirrored = np.ascontiguousarray(frame.image[:, ::-1])
    result = detect_frame(mirrored, stamp_ns=0, camera="c", decoder=decoder)
    assert result.detections == ()
    assert [r.reason for r in result.rejections] == [MIRRORED]
    # the same code, seen the right way round, is never called mirrored
    straight = detect_frame(frame.image, stamp_ns=0, camera="c", decoder=decoder)
    assert MIRRORED not in [r.reason for r in straight.rejections]
    assert len(straight.detections) == straight.codes_found


def test_order_corners_flags_the_transposed_grid():
    frame = _frame(15, seed=3)
    truth = frame.views[0].corners_px
    mirrored = np.ascontiguousarray(frame.image[:, ::-1])
    width = frame.image.shape[1]
    outline = np.column_stack([width - 1 - truth[:, 0], truth[:, 1]])
    quad = order_corners(mirrored, outline)
    assert quad is not None
    assert quad.mirrored
    # TL stays TL (the finder diagonal to the corner without one); BR is the finderless one
    assert np.abs(quad.corners_px[[0, 2]] - outline[[0, 2]]).max() < 1e-9


def test_refinement_recovers_corners_from_a_poor_outline():
    """Start a module off at every corner: the finder-edge pass, then the full border
    pass, land on the truth; BR (no finder) included."""
    frame = render_frame(
        [Code("LM-12", 0.1, code_pose(roll_deg=200, yaw_deg=30, pitch_deg=-15, t=(0, 0, 0.28)))],
        seed=9,
    )
    truth = frame.views[0].corners_px
    rng = np.random.default_rng(4)
    quad = order_corners(frame.image, truth + rng.uniform(-1.0, 1.0, (4, 2)))
    assert quad is not None
    module_px = frame.views[0].px_per_module
    poor = quad._replace(corners_px=truth + rng.choice([-1, 1], (4, 2)) * 0.8 * module_px)
    first = refine_corners(frame.image, finder_only(poor), frame.calibration, search_modules=1.0)
    assert first is not None
    second = refine_corners(
        frame.image, resampled(frame.image, poor, first.corners_px), frame.calibration
    )
    assert second is not None
    errors = np.linalg.norm(second.corners_px - truth, axis=1)
    assert errors.max() < 0.2, errors
    assert second.edge_rms_px < 0.2


def test_undistorting_the_edges_beats_fitting_in_pixels():
    """Near the image edge the lens bends the symbol's border; lines are fitted after
    undistortion, so the corners stay sub-pixel there."""
    errors = {}
    frame = render_frame([Code("LM-12", 0.12, code_pose(roll_deg=10, t=(0.15, 0.09, 0.3)))], seed=5)
    truth = frame.views[0].corners_px
    quad = order_corners(frame.image, truth)
    assert quad is not None
    for name, cal in (("undistorted", frame.calibration), ("pixels", None)):
        refined = refine_corners(frame.image, quad, cal)
        assert refined is not None
        errors[name] = float(np.linalg.norm(refined.corners_px - truth, axis=1).max())
    assert errors["undistorted"] < 0.1
    assert errors["undistorted"] < errors["pixels"]


def test_quad_helpers():
    square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    assert signed_area2(square) == pytest.approx(200.0)  # clockwise on the screen (v down)
    assert signed_area2(square[::-1]) == pytest.approx(-200.0)
    assert is_convex(square)
    assert is_convex(square[::-1])
    assert not is_convex(square[[0, 2, 1, 3]])  # a bow tie
    assert interior_angles_deg(square) == pytest.approx([90.0] * 4)


@settings(max_examples=60, deadline=None)
@given(
    quad=st.lists(
        st.tuples(st.floats(-50, 150), st.floats(-50, 150)), min_size=4, max_size=4
    ),
    seed=st.integers(0, 2**16),
)
def test_order_corners_never_fails_on_noise(quad, seed):
    """Any outline on any image gives an ordered quad or None, never an exception."""
    image = np.random.default_rng(seed).integers(0, 256, (100, 100), dtype=np.uint8)
    result = order_corners(image, np.array(quad))
    if result is not None:
        assert result.corners_px.shape == (4, 2)
        assert signed_area2(result.corners_px) > 0


def _format_distance_by_loops(grid: np.ndarray) -> int:
    """ISO/IEC 18004 format-information cells read one by one (the reference)."""
    n = grid.shape[0]
    first = [(8, c) for c in range(6)] + [(8, 7), (8, 8), (7, 8)]
    first += [(r, 8) for r in range(5, -1, -1)]
    second = [(n - 1 - i, 8) for i in range(7)] + [(8, n - 8 + i) for i in range(8)]
    words = [int("".join(str(int(grid[r, c])) for r, c in cells), 2) for cells in (first, second)]
    return min(
        (w ^ words[0]).bit_count() + (w ^ words[1]).bit_count()
        for w in corners._FORMAT_WORDS.tolist()
    )


@settings(max_examples=40, deadline=None)
@given(version=st.integers(1, 10), seed=st.integers(0, 2**16), k=st.integers(0, 3))
def test_vectorised_grid_reads_match_cell_by_cell_reads(version, seed, k):
    """The precomputed index tables read the same format information and fixed-pattern
    score as indexing the rotated grid directly."""
    n = 17 + 4 * version
    grid = np.random.default_rng(seed).random((n, n)) < 0.5
    assert corners._format_distance(grid) == _format_distance_by_loops(grid)
    dark, known = corners._pattern(n)
    cells, expected = corners._rotated_pattern(n)
    turned = np.rot90(grid, k)
    direct = np.mean(turned[known] == dark[known])
    assert corners._pattern_scores(grid, cells, expected)[k] == pytest.approx(direct)
    assert corners._format_distance(grid, transposed=True) == _format_distance_by_loops(grid.T)


def test_compiled_sampling_is_exact_bilinear_with_replicated_edges():
    """Bilinear interpolation of a linear ramp is exact; outside the image reads the edge."""
    v, u = np.mgrid[0:40, 0:60]
    image = (u + 2 * v).astype(np.uint8)  # at most 59 + 78
    rng = np.random.default_rng(3)
    H = np.eye(3)
    H[:2, 2] = rng.uniform(-10.0, 10.0, 2)  # grid (x, y) -> pixels (x + du, y + dv)
    values = corners._grid_values(image, H, 50)
    centres = np.arange(50) + 0.5
    u_px = np.clip(centres[None, :] + H[0, 2], 0, 59)
    v_px = np.clip(centres[:, None] + H[1, 2], 0, 39)
    assert np.abs(values - (u_px + 2 * v_px)).max() < 1e-9


def test_line_fit_drops_outliers_and_intersects_at_the_corners():
    truth = np.array([[10.0, 12.0], [90.0, 8.0], [95.0, 85.0], [6.0, 92.0]])
    rng = np.random.default_rng(8)
    points, edges = [], []
    for k in range(4):
        a, b = truth[k], truth[(k + 1) % 4]
        t = rng.uniform(0.1, 0.9, 30)
        normal = np.array([a[1] - b[1], b[0] - a[0]]) / np.linalg.norm(b - a)
        offsets = rng.normal(0.0, 0.02, 30)
        offsets[0] = 3.0  # one gross outlier per edge
        points.append(a + t[:, None] * (b - a) + offsets[:, None] * normal)
        edges.append(np.full(30, k))  # edge k runs from corner k to corner k + 1
    edge = np.concatenate(edges).astype(np.intp)
    found, residual, keep, fitted = corners._fit_quad(np.concatenate(points), edge)
    assert fitted
    assert not keep[::30].any()  # every outlier dropped
    assert keep.sum() >= 4 * 27
    assert np.abs(residual[::30]).min() > 2.5
    assert np.linalg.norm(found - truth, axis=1).max() < 0.03


@pytest.mark.parametrize(
    ("model", "D"),
    [
        ("plumb_bob", [-0.3, 0.12, 0.001, -0.002, -0.02]),
        ("rational_polynomial", [-0.3, 0.12, 0.001, -0.002, -0.02, 0.01, 0.002, 0.001]),
        ("equidistant", [0.05, -0.01, 0.003, -0.001]),
    ],
)
def test_compiled_lens_is_opencvs(model: str, D: list[float]) -> None:
    """The refinement's compiled undistortion and distortion give OpenCV's pixels."""
    import cv2  # noqa: PLC0415

    K = np.array([[700.0, 0.3, 640.5], [0.0, 705.0, 360.2], [0.0, 0.0, 1.0]])
    cal = CameraCalibration(
        frame_id="c", width_px=1280, height_px=720, K=K, distortion_model=model, D=np.array(D)
    )
    uv = np.random.default_rng(0).uniform([0.0, 0.0], [1280.0, 720.0], (500, 2))
    lens, params = corners._lens(cal)
    mine = np.array([corners._undistorted(lens, params, u, v) for u, v in uv])
    back = np.array([corners._distorted(lens, params, u, v) for u, v in mine])
    rays = np.column_stack([(mine - K[:2, 2]) / [K[0, 0], K[1, 1]], np.ones(len(mine))])
    zero = np.zeros(3)
    if model == "equidistant":
        ref = cv2.fisheye.undistortPoints(uv.reshape(-1, 1, 2), K, cal.D, P=K)
        ref_back, _ = cv2.fisheye.projectPoints(rays.reshape(-1, 1, 3), zero, zero, K, cal.D)
    else:
        ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, cal.D, P=K)
        ref_back, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), zero, zero, K, cal.D)
    assert np.abs(mine - ref.reshape(-1, 2)).max() < 1e-9
    assert np.abs(back - ref_back.reshape(-1, 2)).max() < 1e-9
    assert np.abs(back - uv).max() > 0.0  # the lens is not the identity here
