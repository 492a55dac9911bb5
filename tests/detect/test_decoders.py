"""zxing-cpp, ZBar and OpenCV decoders on zxing's real QR photographs."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from qrgraph.detect.decoders import (
    decode,
    decode_opencv,
    decode_passes,
    decode_zbar,
    decode_zxing,
    zbar_problem,
)

from .conftest import Code, code_pose, render_frame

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
    assert len(passes) == 3  # zxing-cpp twice (two binarizers), then ZBar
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
    assert len(decode_passes(frame.image, "all")) == 3  # 'all' always runs every pass
    outline = frame.views[0].corners_px
    damaged = [_damaged(frame.image, outline, f) for f in (0.3, 0.35, 0.4, 0.45)]
    unread = [d for d in damaged if not decode_zxing(d)]
    assert unread, "no damage made the code unreadable"
    # the data is destroyed, the finder patterns are not: zxing-cpp locates the symbol
    assert any(len(decode_passes(d, "auto")) == 2 for d in unread)
