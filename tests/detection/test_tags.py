"""AprilTag and ArUco markers from images: corner order, sub-pixel accuracy, names, costs."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from qrgraph.detection.frame import detect_frame
from qrgraph.detection.tags import (
    TAG_DICTIONARIES,
    TAG_SIGMA_PX,
    detect_tags,
    parse_tags,
    tag_warnings,
)
from qrgraph.errors import QrgraphError

CELL_PX = 40
SUPERSAMPLING = 4


def _warp(name: str, marker_id: int, H_dst_marker: np.ndarray, size=(640, 480), seed=0):
    """A supersampled render of a marker under the homography from marker pixel-centre
    coordinates (the generated image, 0.5 px outside its outer corners) to image pixels,
    and the true images of its TL, TR, BR, BL outer corners."""
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, TAG_DICTIONARIES[name]))
    side = (dictionary.markerSize + 2) * CELL_PX
    marker = cv2.aruco.generateImageMarker(dictionary, marker_id, side)
    pad = 2 * CELL_PX
    src = np.full((side + 2 * pad, side + 2 * pad), 255, np.uint8)
    src[pad : pad + side, pad : pad + side] = marker
    shift = np.array([[1.0, 0, -pad], [0, 1, -pad], [0, 0, 1]])
    H = H_dst_marker @ shift
    # image pixel centre x maps to supersampled pixel centre S x + (S - 1) / 2
    S = SUPERSAMPLING
    up = np.array([[S, 0, (S - 1) / 2], [0, S, (S - 1) / 2], [0, 0, 1.0]])
    big = cv2.warpPerspective(
        src, up @ H, (size[0] * S, size[1] * S), flags=cv2.INTER_LINEAR, borderValue=255
    )
    image = cv2.resize(big, size, interpolation=cv2.INTER_AREA).astype(np.float64)
    rng = np.random.default_rng(seed)
    image = np.clip(0.8 * image + 20 + rng.normal(0, 2, image.shape), 0, 255).astype(np.uint8)
    e = side - 0.5
    outer = np.array([[-0.5, -0.5, 1], [e, -0.5, 1], [e, e, 1], [-0.5, e, 1]]).T
    truth = H_dst_marker @ outer
    return image, (truth[:2] / truth[2]).T


def _homography(roll_deg: float, scale: float, tilt: float, center=(320.0, 240.0), side=320):
    """Marker pixels -> image: centred, scaled, rolled on screen, with perspective ``tilt``."""
    a = math.radians(roll_deg)
    c = side / 2
    to_centre = np.array([[1.0, 0, -c], [0, 1, -c], [0, 0, 1]])
    R = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    P = np.array([[scale, 0, 0], [0, scale, 0], [tilt / side, 0.3 * tilt / side, 1]])
    T = np.array([[1.0, 0, center[0]], [0, 1, center[1]], [0, 0, 1]])
    return T @ P @ R @ to_centre


@pytest.mark.parametrize("roll_deg", [0, 37, 90, 143, 180, 251, 300])
@pytest.mark.parametrize(
    ("name", "family", "cells", "order"),
    [
        # the AprilTag library's frame: an OpenCV-drawn tag is read turned by 180 degrees
        ("tag36h11", "apriltag", 8, [2, 3, 0, 1]),
        ("tag16h5", "apriltag", 6, [2, 3, 0, 1]),
        # ArUco: the drawn marker's top-left is TL
        ("aruco_5x5_100", "aruco", 7, [0, 1, 2, 3]),
    ],
)
def test_corners_are_tl_tr_br_bl_whatever_the_roll(roll_deg, name, family, cells, order):
    H = _homography(roll_deg, 0.6, 0.3, side=cells * CELL_PX)
    image, drawn = _warp(name, 5, H)
    truth = drawn[order]
    (found,) = detect_tags(image, [name], stamp_ns=9, camera="cam")
    det = found.detection
    assert (det.family, det.landmark_id, det.source) == (family, "5", f"cv2.aruco:{name}")
    assert (det.stamp_ns, det.camera, det.sigma_px) == (9, "cam", TAG_SIGMA_PX)
    # index by index, not just as a set: the order is the convention's
    assert np.linalg.norm(det.corners_px - truth, axis=1).max() < 0.6
    # seen from the front, TL -> TR -> BR -> BL runs clockwise on the screen (y down)
    u, v = det.corners_px.T
    assert 0.5 * np.sum(u * np.roll(v, -1) - np.roll(u, -1) * v) > 0
    assert found.px_per_module == pytest.approx(
        np.linalg.norm(truth - np.roll(truth, -1, axis=0), axis=1).min() / cells, rel=0.02
    )


def test_a_mirrored_marker_is_not_read():
    H = _homography(20, 0.6, 0.0, side=8 * CELL_PX) @ np.diag([-1.0, 1, 1])
    H = np.array([[1.0, 0, 8 * CELL_PX * 0.6], [0, 1, 0], [0, 0, 1]]) @ H
    image, _ = _warp("tag36h11", 5, H)
    assert detect_tags(image, ["tag36h11"], stamp_ns=0, camera="c") == []


def test_subpixel_corner_error_on_warps():
    errors = []
    rng = np.random.default_rng(4)
    for k in range(24):
        scale = rng.uniform(0.2, 0.6)
        H = _homography(rng.uniform(0, 360), scale, rng.uniform(-0.4, 0.4), side=8 * CELL_PX)
        image, truth = _warp("tag36h11", k, H, seed=k)
        (found,) = detect_tags(image, ["tag36h11"], stamp_ns=0, camera="c")
        assert found.detection.landmark_id == str(k)
        errors.extend(np.linalg.norm(found.detection.corners_px - truth[[2, 3, 0, 1]], axis=1))
    assert np.median(errors) < 0.3
    assert np.percentile(errors, 95) < 0.5


def test_aruco_dictionaries_share_one_search_and_name_their_family():
    a, _ = _warp("aruco_4x4_50", 7, _homography(10, 0.5, 0.1, (170, 240), side=6 * CELL_PX))
    b, _ = _warp("tag36h11", 3, _homography(-15, 0.4, 0.0, (470, 240), side=8 * CELL_PX))
    image = np.minimum(a, b)
    found = detect_tags(image, ["tag36h11", "aruco_4x4_50"], stamp_ns=0, camera="c")
    got = sorted((f.detection.family, f.detection.landmark_id, f.detection.source) for f in found)
    assert got == [
        ("apriltag", "3", "cv2.aruco:tag36h11"),
        ("aruco", "7", "cv2.aruco:aruco_4x4_50"),
    ]
    assert [
        f.detection.landmark_id for f in detect_tags(image, ["tag36h11"], stamp_ns=0, camera="c")
    ] == ["3"]


def test_detect_frame_adds_markers_with_their_quality():
    image, _ = _warp("tag36h11", 11, _homography(30, 0.5, 0.2, side=8 * CELL_PX))
    assert detect_frame(image, stamp_ns=0, camera="c").detections == ()
    result = detect_frame(image, stamp_ns=0, camera="c", tags=("tag36h11",))
    (det,) = result.detections
    (quality,) = result.qualities
    assert det.landmark_id == "11"
    assert (quality.decoder, quality.refined) == ("cv2.aruco:tag36h11", True)
    assert result.codes_found == 1


def test_marker_cut_by_the_border_is_rejected():
    image, truth = _warp("tag36h11", 2, _homography(0, 0.5, 0.0, side=8 * CELL_PX))
    right = int(truth[:, 0].max()) - 3
    cut = np.ascontiguousarray(image[:, : right + 1])
    result = detect_frame(cut, stamp_ns=0, camera="c", tags=("tag36h11",))
    assert result.detections == ()
    assert [r.reason for r in result.rejections] in (["cut by the image border"], [])


def test_tag_names():
    assert parse_tags("tag36h11, ARUCO_4x4_50,tag36h11") == ("tag36h11", "aruco_4x4_50")
    assert parse_tags("none") == ()
    assert parse_tags("") == ()
    with pytest.raises(
        QrgraphError, match=r"unknown tag dictionaries \['36h11'\]; expected 'none'"
    ):
        parse_tags("36h11")
    with pytest.raises(QrgraphError, match=r"unknown tag dictionaries \['tag99'\]"):
        detect_tags(np.zeros((8, 8), np.uint8), ["tag99"], stamp_ns=0, camera="c")
    for name, constant in TAG_DICTIONARIES.items():
        assert hasattr(cv2.aruco, constant), name


def test_two_dictionaries_of_one_family_are_warned_about():
    assert tag_warnings(["tag36h11", "aruco_4x4_50"]) == []
    (warning,) = tag_warnings(["aruco_4x4_50", "tag36h11", "aruco_6x6_250"])
    assert (warning.kind, warning.subject) == ("tag_dictionaries_share_ids", "aruco")
    assert "['aruco_4x4_50', 'aruco_6x6_250']" in warning.message
