"""AprilTag and ArUco markers in images, through OpenCV's aruco module.

Markers are selected by name (:data:`TAG_DICTIONARIES`): ``tag36h11`` and the other AprilTag
families become detections of family ``apriltag``, the ArUco dictionaries (``aruco_4x4_50``
...) of family ``aruco``; ``source`` names the dictionary (``cv2.aruco:tag36h11``) and the id
is the marker's index as text.

OpenCV returns each marker's four outer border corners clockwise on the screen, starting at
the top-left of the marker as OpenCV draws it (``cv2.aruco.generateImageMarker``, row 0 at the
top). For ArUco dictionaries that is TL, TR, BR, BL of ``docs/conventions.md`` as it is (it is
also the order of ArUco's own pose estimation). For AprilTag dictionaries qrgraph's landmark
frame is the AprilTag library's, as in recorded ``apriltag_msgs`` detections and TagSLAM, and
the AprilTag library reads an OpenCV-drawn tag as turned by 180 degrees: its corners
``p[0..3]`` (BL, BR, TR, TL) are OpenCV's corners 2, 3, 0, 1. So for AprilTags
``corners_px = opencv[[2, 3, 0, 1]]`` (:data:`APRILTAG_FROM_OPENCV`), and an image detection
of a tag has the same corners as a recorded detection of it: the AprilTag 3 library's corners
match this assignment, where the other assignments are off by a whole tag edge. The tests
prove the order on rotated and warped renders. The size ``s`` of a marker is its black border
square.

Corners are refined with ``CORNER_REFINE_SUBPIX``: on warped renders of tag36h11 it is more
accurate than no refinement, ``CORNER_REFINE_CONTOUR`` and ``CORNER_REFINE_APRILTAG`` (which
is also far slower), and :data:`TAG_SIGMA_PX` follows its corner error.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Final

import cv2
import numpy as np

from qrgraph.errors import QrgraphError
from qrgraph.types import Detection, Finding, warning

if TYPE_CHECKING:
    from collections.abc import Sequence

    import numpy.typing as npt

TAG_DICTIONARIES: Final = {
    "tag36h11": "DICT_APRILTAG_36h11",
    "tag36h10": "DICT_APRILTAG_36h10",
    "tag25h9": "DICT_APRILTAG_25h9",
    "tag16h5": "DICT_APRILTAG_16h5",
    "aruco_original": "DICT_ARUCO_ORIGINAL",
    "aruco_mip_36h12": "DICT_ARUCO_MIP_36h12",
    **{
        f"aruco_{n}x{n}_{count}": f"DICT_{n}X{n}_{count}"
        for n in (4, 5, 6, 7)
        for count in (50, 100, 250, 1000)
    },
}
"""Marker dictionaries by qrgraph name, with OpenCV's constant for each."""

APRILTAG_FROM_OPENCV: Final = (2, 3, 0, 1)
"""OpenCV's corner indices giving TL, TR, BR, BL of an AprilTag in the AprilTag library's frame."""

TAG_SIGMA_PX: Final = 0.25
"""Standard deviation of a sub-pixel marker corner coordinate (see the module docstring)."""


def tag_family(name: str) -> str:
    """``apriltag`` for AprilTag dictionaries, ``aruco`` for the others."""
    return "apriltag" if name.startswith("tag") else "aruco"


def parse_tags(text: str) -> tuple[str, ...]:
    """Dictionary names from ``tag36h11,aruco_4x4_50``; ``none`` or empty text selects none.

    Names are case-insensitive; duplicates are dropped, the order kept.
    """
    names = [part.strip().lower() for part in text.split(",") if part.strip()]
    if names == ["none"]:
        return ()
    unknown = [n for n in names if n not in TAG_DICTIONARIES]
    if unknown:
        msg = (
            f"unknown tag dictionaries {unknown}; expected 'none' or some of"
            f" {list(TAG_DICTIONARIES)}"
        )
        raise QrgraphError(msg)
    return tuple(dict.fromkeys(names))


def tag_warnings(names: Sequence[str]) -> list[Finding]:
    """Findings about a selection of dictionaries: two of one family share their ids."""
    out = []
    for family in ("apriltag", "aruco"):
        chosen = [n for n in names if tag_family(n) == family]
        if len(chosen) > 1:
            out.append(
                warning(
                    "tag_dictionaries_share_ids",
                    f"tag dictionaries {chosen} all give family {family!r}: a marker id of one"
                    " is the same landmark as that id of the others",
                    family,
                )
            )
    return out


@functools.cache
def _detector(names: tuple[str, ...]) -> cv2.aruco.ArucoDetector:
    dictionaries = [
        cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, TAG_DICTIONARIES[n])) for n in names
    ]
    parameters = cv2.aruco.DetectorParameters()
    parameters.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(dictionaries[0], parameters)
    detector.setDictionaries(dictionaries)
    return detector


def _cells(name: str) -> int:
    """Cells along a marker's edge, its one-cell black border included."""
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, TAG_DICTIONARIES[name]))
    return int(dictionary.markerSize) + 2


class TagFind:
    """One marker found: its detection and the cell size (px) of its shortest edge."""

    __slots__ = ("detection", "px_per_module")

    def __init__(self, detection: Detection, px_per_module: float) -> None:
        self.detection = detection
        self.px_per_module = px_per_module


def detect_tags(
    gray: npt.NDArray[np.uint8], names: Sequence[str], *, stamp_ns: int, camera: str
) -> list[TagFind]:
    """Every marker of the dictionaries ``names`` in a grey image (H, W) uint8.

    Corners are TL, TR, BR, BL of the landmark frame (see the module docstring), sub-pixel;
    for AprilTags that frame is the AprilTag library's. Dictionaries are
    searched together: the image is thresholded and its contours found once.
    """
    if not names:
        return []
    key = tuple(names)
    unknown = [n for n in key if n not in TAG_DICTIONARIES]
    if unknown:
        msg = f"unknown tag dictionaries {unknown}; expected some of {list(TAG_DICTIONARIES)}"
        raise QrgraphError(msg)
    corners, ids, _, which = _detector(key).detectMarkersMultiDict(np.ascontiguousarray(gray))
    out: list[TagFind] = []
    if ids is None:
        return out
    for quad, marker_id, index in zip(
        corners,
        np.ravel(ids),
        np.ravel(which) if which is not None else [0] * len(corners),
        strict=True,
    ):
        name = key[int(index)]
        corners_px = np.asarray(quad, dtype=np.float64).reshape(4, 2)
        family = tag_family(name)
        if family == "apriltag":
            corners_px = corners_px[list(APRILTAG_FROM_OPENCV)]
        edges = np.linalg.norm(corners_px - np.roll(corners_px, -1, axis=0), axis=1)
        out.append(
            TagFind(
                Detection(
                    stamp_ns=stamp_ns,
                    camera=camera,
                    family=family,
                    landmark_id=str(int(marker_id)),
                    corners_px=corners_px,
                    sigma_px=TAG_SIGMA_PX,
                    source=f"cv2.aruco:{name}",
                ),
                float(edges.min()) / _cells(name),
            )
        )
    return out
