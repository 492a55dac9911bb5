"""Calibration from boards, checked against OpenCV's own result on its sample set."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from qrgraph.calib.calibrate import calibrate_views, images_in_folder, run_calibrate
from qrgraph.detection.board import find_board, parse_board
from qrgraph.errors import CalibrationError, OutputError
from qrgraph.graph.camera import calibration_kind
from qrgraph.io.camera_info import load_camera_info_yaml

CHESSBOARD = Path(__file__).parents[1] / "data" / "calibration" / "opencv_chessboard"
BOARD = "chessboard:9x6:0.025"


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    fs = cv2.FileStorage(str(CHESSBOARD / "left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    out = {
        "K": fs.getNode("camera_matrix").mat(),
        "rms": np.array(fs.getNode("avg_reprojection_error").real()),
        "per_view": fs.getNode("per_view_reprojection_errors").mat().ravel(),
    }
    fs.release()
    return out


@pytest.fixture(scope="module")
def result():
    return calibrate_views(images_in_folder(CHESSBOARD), parse_board(BOARD), fix_aspect_ratio=True)


def test_reproduces_opencvs_published_calibration(result, reference) -> None:
    cal, K = result.calibration, reference["K"]
    assert cal.fx == pytest.approx(K[0, 0], rel=0.005)
    assert cal.fy == pytest.approx(K[1, 1], rel=0.005)
    assert abs(cal.cx - K[0, 2]) < 1.0
    assert abs(cal.cy - K[1, 2]) < 1.0
    assert abs(result.rms_px - float(reference["rms"])) < 0.05
    assert (cal.width_px, cal.height_px, cal.distortion_model) == (640, 480, "plumb_bob")


def test_per_view_errors_match_opencvs(result, reference) -> None:
    ours = np.array([rms for _, rms in result.per_view_rms_px])
    assert len(ours) == 13
    np.testing.assert_allclose(ours, reference["per_view"], atol=0.1)
    worst = max(result.per_view_rms_px, key=lambda item: item[1])
    assert worst[0] == "left02.jpg"  # OpenCV's worst view too (1.18 px)
    assert 0.5 < result.coverage <= 1.0


def test_k3_held_at_zero_is_a_calibration_refine_can_refine(result) -> None:
    # before 2026-12-20 (second session) calibrate always fitted k3, and
    # refine --refine-intrinsics refused what it wrote, pointing back at calibrate
    assert result.calibration.D[4] != 0
    assert calibration_kind(result.calibration) == "ideal"  # not refinable
    held = calibrate_views(
        images_in_folder(CHESSBOARD), parse_board(BOARD), fix_aspect_ratio=True, fix_k3=True
    )
    assert held.calibration.D[4] == 0
    assert calibration_kind(held.calibration) == "ds2"
    assert held.rms_px < result.rms_px + 0.05
    with pytest.raises(CalibrationError, match=r"--fix-k3 holds plumb_bob's k3 at 0; model"):
        calibrate_views(
            images_in_folder(CHESSBOARD), parse_board(BOARD), model="equidistant", fix_k3=True
        )


@pytest.mark.parametrize("model", ["rational_polynomial", "equidistant"])
def test_other_models_fit(model: str) -> None:
    res = calibrate_views(images_in_folder(CHESSBOARD), parse_board(BOARD), model=model)
    assert res.calibration.distortion_model == model
    assert res.calibration.D.size == {"rational_polynomial": 8, "equidistant": 4}[model]
    assert res.rms_px < 0.5
    assert res.calibration.fx == pytest.approx(536.0, rel=0.02)


def test_views_without_a_board_are_rejected_with_reasons(tmp_path: Path) -> None:
    for name in ("left01.jpg", "left03.jpg", "left04.jpg", "left05.jpg"):
        shutil.copy(CHESSBOARD / name, tmp_path / name)
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((480, 640), 128, np.uint8))
    cv2.imwrite(str(tmp_path / "small.png"), np.full((240, 320), 128, np.uint8))
    # no image at all: before 2026-12-20 it stopped the calibration with an error
    (tmp_path / "broken.jpg").write_bytes(b"\xff\xd8 a JPEG's first two bytes, then text")
    res = calibrate_views(images_in_folder(tmp_path), parse_board(BOARD))
    assert dict(res.rejected) == {
        "blank.png": "no 9x6 chessboard found",
        "broken.jpg": "OpenCV cannot read this image (corrupt, or not an image)",
        "small.png": "image is 320x240, others are 640x480",
    }
    assert len(res.per_view_rms_px) == 4


def test_too_few_views_is_an_error(tmp_path: Path) -> None:
    shutil.copy(CHESSBOARD / "left01.jpg", tmp_path / "left01.jpg")
    with pytest.raises(CalibrationError, match=r"found in 1 views, need 3"):
        calibrate_views(images_in_folder(tmp_path), parse_board(BOARD))


@pytest.mark.slow
def test_wrong_board_size_finds_nothing() -> None:
    with pytest.raises(CalibrationError, match=r"found in 0 views.*no 10x7 chessboard found"):
        calibrate_views(images_in_folder(CHESSBOARD), parse_board("chessboard:10x7:0.025"))


def test_run_writes_yaml_report_and_picture(tmp_path: Path) -> None:
    out = tmp_path / "cal" / "left.yaml"
    res, written = run_calibrate(CHESSBOARD, parse_board(BOARD), out, fix_aspect_ratio=True)
    assert written == [out, out.with_suffix(".report.json"), out.with_suffix(".coverage.png")]
    loaded = load_camera_info_yaml(out)
    np.testing.assert_allclose(loaded.K, res.calibration.K)
    np.testing.assert_allclose(loaded.D, res.calibration.D)
    report = json.loads(out.with_suffix(".report.json").read_text())
    assert report["views_used"] == 13
    assert report["per_view_rms_px"]["left02.jpg"] > 1.0
    picture = cv2.imread(str(out.with_suffix(".coverage.png")))
    assert picture.shape == (480, 640, 3)
    with pytest.raises(OutputError, match="exist; pass --force"):
        run_calibrate(CHESSBOARD, parse_board(BOARD), out)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("chessboard:9x6", "is not 'chessboard:COLSxROWS:SQUARE_M'"),
        ("chessboard:1x6:0.02", "at least 2x2"),
        ("charuco:8x5:0.04:0.05:DICT_5X5_100", "marker must be smaller"),
        ("charuco:8x5:0.04:0.03:DICT_NOPE", "unknown ArUco dictionary 'DICT_NOPE'"),
    ],
)
def test_bad_board_names(text: str, match: str) -> None:
    with pytest.raises(CalibrationError, match=match):
        parse_board(text)


def test_charuco_board_is_found_in_a_perspective_view() -> None:
    spec = parse_board("charuco:8x5:0.04:0.03:DICT_5X5_100")
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_100)
    board = cv2.aruco.CharucoBoard((8, 5), 0.04, 0.03, dictionary)
    flat = board.generateImage((800, 500), marginSize=20)
    H = np.array([[0.8, 0.1, 60.0], [-0.05, 0.85, 40.0], [0.0002, 0.0001, 1.0]])
    view = cv2.warpPerspective(flat, H, (900, 600), borderValue=255)
    found = find_board(view, spec)
    assert not isinstance(found, str)
    assert len(found.points_px) == 7 * 4  # every inner corner
    # A planar board under perspective: one homography maps board points onto the corners.
    H_fit, _ = cv2.findHomography(found.points_board[:, :2], found.points_px)
    mapped = cv2.perspectiveTransform(found.points_board[:, None, :2], H_fit).reshape(-1, 2)
    assert np.abs(mapped - found.points_px).max() < 0.5
