"""Calibration boards: chessboards and ChArUco boards, found in grey images with OpenCV.

A board is named as on the command line:

- ``chessboard:COLSxROWS:SQUARE_M``: inner corners per row and per column, square edge in
  metres, e.g. ``chessboard:9x6:0.025``;
- ``charuco:SQUARESXxSQUARESY:SQUARE_M:MARKER_M:DICT``: squares per row and column, square and
  marker edges in metres, and an OpenCV ArUco dictionary, e.g.
  ``charuco:8x5:0.04:0.03:DICT_5X5_100``.

Board points are in the board frame (z = 0 on the board), in metres.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import numpy.typing as npt

from qrgraph.errors import CalibrationError

F64 = npt.NDArray[np.float64]

_CHESSBOARD = re.compile(r"chessboard:(\d+)x(\d+):([0-9.eE+-]+)")
_CHARUCO = re.compile(r"charuco:(\d+)x(\d+):([0-9.eE+-]+):([0-9.eE+-]+):(\w+)")
_MIN_CHARUCO_CORNERS = 6


@dataclass(frozen=True, slots=True, kw_only=True)
class BoardSpec:
    """A calibration board: ``cols`` x ``rows`` inner corners (chessboard) or squares (ChArUco)."""

    kind: Literal["chessboard", "charuco"]
    cols: int
    rows: int
    square_m: float
    marker_m: float | None = None
    dictionary: str | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class BoardView:
    """A board found in one image: ``points_board`` (N, 3) m and ``points_px`` (N, 2)."""

    points_board: F64
    points_px: F64


def parse_board(text: str) -> BoardSpec:
    """Board from its command-line name (see the module docstring)."""
    if match := _CHESSBOARD.fullmatch(text):
        cols, rows, square = int(match[1]), int(match[2]), float(match[3])
        spec = BoardSpec(kind="chessboard", cols=cols, rows=rows, square_m=square)
    elif match := _CHARUCO.fullmatch(text):
        if not hasattr(cv2.aruco, match[5]):
            msg = f"board {text!r}: unknown ArUco dictionary {match[5]!r} (e.g. DICT_5X5_100)"
            raise CalibrationError(msg)
        spec = BoardSpec(
            kind="charuco",
            cols=int(match[1]),
            rows=int(match[2]),
            square_m=float(match[3]),
            marker_m=float(match[4]),
            dictionary=match[5],
        )
        if not 0 < spec.marker_m < spec.square_m:  # type: ignore[operator]
            msg = f"board {text!r}: the marker must be smaller than the square"
            raise CalibrationError(msg)
    else:
        msg = (
            f"board {text!r} is not 'chessboard:COLSxROWS:SQUARE_M' "
            "or 'charuco:SQUARESXxSQUARESY:SQUARE_M:MARKER_M:DICT'"
        )
        raise CalibrationError(msg)
    if spec.cols < 2 or spec.rows < 2 or not spec.square_m > 0:
        msg = f"board {text!r}: needs at least 2x2 corners and a positive square size"
        raise CalibrationError(msg)
    return spec


ChessboardMethod = Literal["classic", "sb"]


def _chessboard_corners(
    gray: npt.NDArray[np.uint8], pattern: tuple[int, int], method: ChessboardMethod
) -> F64 | None:
    """Corners (N, 2) in pixels, row by row, or None."""
    if method == "sb":
        flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
        found, corners = cv2.findChessboardCornersSB(gray, pattern, flags=flags)
        return np.asarray(corners, np.float64).reshape(-1, 2) if found else None
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, pattern, flags=flags)
    if not found:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 1e-4)
    refined = cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), criteria)
    return np.asarray(refined, np.float64).reshape(-1, 2)


def find_board(
    gray: npt.NDArray[np.uint8], board: BoardSpec, *, method: ChessboardMethod = "classic"
) -> BoardView | str:
    """The board's corners in a grey image, or the reason it was not found.

    Chessboard corners come from ``method``: ``classic`` is OpenCV's sample procedure
    (``findChessboardCorners``, then ``cornerSubPix`` with an 11x11 window), which reproduces
    OpenCV's published calibration of its sample set; ``sb`` is ``findChessboardCornersSB``.
    """
    if board.kind == "chessboard":
        corners = _chessboard_corners(gray, (board.cols, board.rows), method)
        if corners is None:
            return f"no {board.cols}x{board.rows} chessboard found"
        grid = np.mgrid[0 : board.cols, 0 : board.rows].T.reshape(-1, 2) * board.square_m
        points_board = np.column_stack([grid, np.zeros(len(grid))])
        return BoardView(points_board=points_board, points_px=corners)
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, str(board.dictionary)))
    charuco = cv2.aruco.CharucoBoard(
        (board.cols, board.rows), board.square_m, float(board.marker_m or 0.0), dictionary
    )
    charuco_px, ids, _, _ = cv2.aruco.CharucoDetector(charuco).detectBoard(gray)
    if ids is None or len(ids) < _MIN_CHARUCO_CORNERS:
        found = 0 if ids is None else len(ids)
        return f"only {found} ChArUco corners found, need {_MIN_CHARUCO_CORNERS}"
    points_board = np.asarray(charuco.getChessboardCorners(), np.float64)[
        np.asarray(ids, dtype=np.intp).ravel()
    ]
    points_px = np.asarray(charuco_px, np.float64).reshape(-1, 2)
    return BoardView(points_board=points_board, points_px=points_px)
