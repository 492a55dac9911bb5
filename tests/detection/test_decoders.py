"""zxing-cpp, ZBar and OpenCV decoders on zxing's real QR photographs and rendered frames."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from qrgraph.detection.decoders import (
    decode,
    decode_opencv,
    decode_passes,
    decode_zbar,
    decode_zxing,
    zbar_problem,
)
from qrgraph.detection.frame import detect_frame
from qrgraph.geometry import make_T, rot_z

from .conftest import FACING, Code, code_pose, render_frame

PHOTOS = Path(__file__).parents[1] / "data" / "qr_photos"


def _decoded_exactly(decoder: str, folder: str) -> tuple[int, int]:
    images = sorted((PHOTOS / folder).glob("*.png"))
    hits = 0
    for image_path in images:
        gray = cv2.imread(str(image_path), cv2.IMREAD_GRAYSCALE)
        expected = image_path.with_suffix(".txt").read_bytes()
        codes = decode_zbar(gray) if decoder == "zbar" else decode_opencv(gray)
        hits += any(code.payload == expected for code in codes)
    return hits, len(images)


def test_zbar_is_installed() -> None:
    # scripts/setup.sh installs libzbar0; the tests run on a machine it has set up.
    assert zbar_problem() is None


@pytest.mark.parametrize(("folder", "at_least"), [("qrcode-1", 15), ("qrcode-6", 15)])
def test_zbar_decodes_real_photos(folder: str, at_least: int) -> None:
    # SOURCES.md: ZBar 0.23.92 decodes 15/20 of qrcode-1 and 15/15 of qrcode-6 exactly.
    hits, total = _decoded_exactly("zbar", folder)
    assert hits >= at_least, f"ZBar decoded {hits}/{total} of {folder}"


def test_opencv_decodes_real_photos() -> None:
    # SOURCES.md: OpenCV 5.1 decodes 10/15 of qrcode-6.
    hits, total = _decoded_exactly("opencv", "qrcode-6")
    assert hits >= 8, f"OpenCV decoded {hits}/{total} of qrcode-6"


def test_zbar_finds_several_codes_in_one_photo() -> None:
    gray = cv2.imread(str(PHOTOS / "multi-qrcode-1" / "1.png"), cv2.IMREAD_GRAYSCALE)
    codes = decode(gray, "zbar")
    assert len(codes) >= 2
    assert all(code.polygon_px.shape[1] == 2 for code in codes)


@pytest.mark.parametrize(("folder", "at_least"), [("qrcode-1", 20), ("qrcode-5", 19)])
def test_zxing_decodes_real_photos(folder: str, at_least: int) -> None:
    # docs/accuracy.md: zxing-cpp 3.1 decodes 20/20 of qrcode-1 and 19/19 of qrcode-5.
    images = sorted((PHOTOS / folder).glob("*.png"))
    hits = 0
    for image_path in images:
        gray = cv2.imread(str(image_path), cv2.IMREAD_GRAYSCALE)
        expected = image_path.with_suffix(".txt").read_bytes()
        codes = decode_zxing(gray)
        assert all(code.payload == expected for code in codes)
        assert all(code.modules is not None and (code.modules - 17) % 4 == 0 for code in codes)
        hits += any(code.payload == expected for code in codes)
    assert hits >= at_least, f"zxing-cpp decoded {hits}/{len(images)} of {folder}"


def test_merged_passes_keep_each_symbol_once() -> None:
    gray = cv2.imread(str(PHOTOS / "multi-qrcode-1" / "1.png"), cv2.IMREAD_GRAYSCALE)
    passes = decode_passes(gray, "all")
    assert len(passes) == 4  # zxing-cpp twice (two binarizers), around unread symbols, ZBar
    merged = decode(gray, "all")
    assert len(merged) == max(len(found) for found in passes) == 4
    assert len({code.payload for code in merged}) == 4


def _damaged(image: np.ndarray, outline: np.ndarray, fraction: float) -> np.ndarray:
    """``image`` with a square of random 4 px blocks over the middle ``fraction`` of a code."""
    rng = np.random.default_rng(0)
    centre = outline.mean(axis=0)
    half = 0.5 * fraction * float(np.ptp(outline, axis=0).max())
    (u0, v0), (u1, v1) = (centre - half).astype(int), (centre + half).astype(int)
    blocks = rng.integers(0, 2, ((v1 - v0) // 4 + 1, (u1 - u0) // 4 + 1)) * 200 + 20
    out = image.copy()
    out[v0:v1, u0:u1] = np.kron(blocks, np.ones((4, 4)))[: v1 - v0, : u1 - u0]
    return out


def test_auto_runs_the_second_binarizer_only_for_an_unread_symbol() -> None:
    """The fixed-threshold pass runs when the first pass located a symbol it could not
    read, and not when it read every symbol it located."""
    frame = render_frame(
        [Code("LM-12", 0.1, code_pose(roll_deg=20, yaw_deg=10, t=(0.0, 0.0, 0.3)))], seed=1
    )
    passes = decode_passes(frame.image, "auto")
    assert [len(found) for found in passes] == [1]
    assert decode(frame.image, "auto")[0].payload == b"LM-12"
    assert len(decode_passes(frame.image, "all")) == 4  # 'all' always runs every pass
    outline = frame.views[0].corners_px
    damaged = [_damaged(frame.image, outline, f) for f in (0.3, 0.35, 0.4, 0.45)]
    unread = [d for d in damaged if not decode_zxing(d)]
    assert unread, "no damage made the code unreadable"
    # the data is destroyed, the finder patterns are not: zxing-cpp locates the symbol, and
    # the fixed threshold, the read around the unread symbol and, as nothing was read, the
    # read of the inverted image run (and find nothing)
    assert any([len(found) for found in decode_passes(d, "auto")] == [0, 0, 0, 0] for d in unread)


def _tilted(angle_deg: float, axis_deg: float, roll_deg: float, t: tuple[float, ...]) -> np.ndarray:
    """T_cam_landmark of a code facing the camera, turned by ``roll_deg`` about its normal
    and tilted by ``angle_deg`` about the image-plane axis at ``axis_deg`` from x."""
    axis = math.radians(axis_deg)
    rotvec = np.array([math.cos(axis), math.sin(axis), 0.0]) * math.radians(angle_deg)
    tilt, _ = cv2.Rodrigues(rotvec)
    return make_T(tilt @ FACING @ rot_z(math.radians(roll_deg)), t)


def _payload(landmark_id: int, x: float, y: float) -> str:
    return f'{{"id":{landmark_id},"x":{x},"y":{y},"z":0.8,"yaw":90,"size":0.15}}'


@pytest.mark.slow
def test_an_oblique_code_among_others_is_read_around_its_unread_finder_patterns() -> None:
    """zxing-cpp reads an oblique code alone but not beside three others (their finder
    patterns make squarer triplets than its own); the pass around the unread symbols reads
    it, and the detector puts its corners at the truth, in TL, TR, BR, BL order."""
    oblique = Code(_payload(1000, 13.89, 4.84), 0.15, _tilted(57, 229, 282, (0.0, 0.014, 0.4)))
    others = [
        Code(_payload(i, x, y), 0.15, code_pose(roll_deg=roll, yaw_deg=yaw, t=(u, v, 0.85)))
        for i, x, y, roll, yaw, u, v in (
            (2000, 13.12, 4.06, 23, 12, -0.34, -0.22),
            (2001, 2.91, 4.4, -1, -18, 0.34, -0.22),
            (2002, 3.49, 16.68, 176, 18, -0.34, 0.22),
        )
    ]
    alone = render_frame([oblique], seed=0, width=640, height=480)
    assert [c.payload for c in decode_passes(alone.image, "auto")[0]] == [oblique.payload.encode()]
    frame = render_frame([oblique, *others], seed=0, width=640, height=480)
    view = frame.views[0]
    assert view.px_per_module >= 3.0
    assert 50.0 < view.view_angle_deg < 60.0
    first, fixed, located = decode_passes(frame.image, "auto")
    want = oblique.payload.encode()
    assert {c.payload for c in first} == {c.payload.encode() for c in others}
    assert want not in {c.payload for c in fixed}
    assert [c.payload for c in located] == [want]
    result = detect_frame(frame.image, stamp_ns=0, camera="c", calibration=frame.calibration)
    found = [d for d in result.detections if d.payload == want]
    assert len(found) == 1
    # corner k against true corner k: a wrong order would be off by the symbol's size
    assert np.linalg.norm(found[0].corners_px - view.corners_px, axis=1).max() < 0.25
