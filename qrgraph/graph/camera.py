"""Undistortion of corner measurements (numpy and OpenCV; no gtsam).

GTSAM's ``Cal3DS2`` has k1 k2 p1 p2 only and ``Cal3Fisheye`` is OpenCV's equidistant model.
For ``plumb_bob`` with k3 != 0 and for ``rational_polynomial`` the corners are undistorted
once, exactly for the model, into an ideal pinhole camera with the same ``K``; each corner's
noise is carried over through the local Jacobian of the distortion.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Final, Literal

import cv2
import numpy as np
import numpy.typing as npt

from qrgraph.geometry import distort_normalized

if TYPE_CHECKING:
    from qrgraph.types import CameraCalibration

F64 = npt.NDArray[np.float64]

CalibrationKind = Literal["ds2", "fisheye", "ideal"]
_CRITERIA: Final = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 10, 1e-12)
"""OpenCV's fixed-point undistortion, only a start: :func:`_polish`'s Newton steps finish it
(many more fixed-point iterations are slower and no better near the edge of strongly
distorted lenses)."""


def calibration_kind(calibration: CameraCalibration) -> CalibrationKind:
    """How the graph models this camera: native Cal3DS2, native Cal3Fisheye or ideal pinhole."""
    if calibration.distortion_model == "equidistant":
        return "fisheye"
    d = np.asarray(calibration.D, dtype=np.float64)
    if calibration.distortion_model == "plumb_bob" and not np.any(d[4:]):
        return "ds2"
    return "ideal"


def normalized_points(calibration: CameraCalibration, uv_px: npt.ArrayLike) -> F64:
    """Undistorted normalized coordinates (N, 2) ``x/z, y/z`` of distorted pixels (N, 2)."""
    pts = np.asarray(uv_px, dtype=np.float64).reshape(-1, 1, 2)
    K = np.asarray(calibration.K, dtype=np.float64)
    d = np.asarray(calibration.D, dtype=np.float64)
    if calibration.distortion_model == "equidistant":
        D4 = np.zeros(4)
        D4[: min(4, d.size)] = d[:4]
        out = cv2.fisheye.undistortPoints(pts, K, D4, criteria=_CRITERIA)
    else:
        D8 = np.zeros(8)
        D8[: min(8, d.size)] = d[:8]
        out = cv2.undistortPoints(pts, K, D8, R=None, P=None, criteria=_CRITERIA)
    xy = np.asarray(out, dtype=np.float64).reshape(-1, 2)
    return _polish(calibration, xy, np.asarray(uv_px, dtype=np.float64).reshape(-1, 2))


def _distort_px(calibration: CameraCalibration, xy: F64) -> F64:
    xyd = distort_normalized(xy, calibration.distortion_model, calibration.D)
    K = calibration.K
    return np.stack(
        [K[0, 0] * xyd[:, 0] + K[0, 1] * xyd[:, 1] + K[0, 2], K[1, 1] * xyd[:, 1] + K[1, 2]],
        axis=1,
    )


def distortion_jacobian(calibration: CameraCalibration, xy: F64, step: float = 1e-7) -> F64:
    """Jacobians (N, 2, 2) of distorted pixels with respect to normalized coordinates."""
    J = np.empty((xy.shape[0], 2, 2))
    for axis in range(2):
        dxy = np.zeros(2)
        dxy[axis] = step
        J[:, :, axis] = (
            _distort_px(calibration, xy + dxy) - _distort_px(calibration, xy - dxy)
        ) / (2 * step)
    return J


def _polish(calibration: CameraCalibration, xy: F64, uv_px: F64, iterations: int = 8) -> F64:
    """Newton steps so that distorting ``xy`` reproduces ``uv_px`` to machine precision.

    Each step moves only the points still off by 1e-12 px or more.
    """
    xy = xy.copy()
    todo = np.arange(xy.shape[0])
    for _ in range(iterations):
        residual = uv_px[todo] - _distort_px(calibration, xy[todo])
        off = np.isfinite(residual).all(axis=1) & (np.abs(residual).max(axis=1) >= 1e-12)
        todo, residual = todo[off], residual[off]
        if not todo.size:
            break
        J = distortion_jacobian(calibration, xy[todo])
        xy[todo] += np.linalg.solve(J, residual[:, :, None])[:, :, 0]
    return xy


def ideal_pixels(calibration: CameraCalibration, uv_px: npt.ArrayLike) -> tuple[F64, F64]:
    """Ideal pinhole pixels (N, 2) of distorted pixels, and square-root informations (N, 2, 2).

    The ideal camera has the same ``K`` and no distortion. ``R[n] = J_n`` (per unit pixel
    sigma) maps an ideal-pixel error to the distorted-pixel error to first order, so a factor
    on ideal pixels with square-root information ``R / sigma_px`` weighs each corner exactly as
    a factor on the recorded pixels would.
    """
    xy = normalized_points(calibration, uv_px)
    K = calibration.K
    ideal = np.stack(
        [K[0, 0] * xy[:, 0] + K[0, 1] * xy[:, 1] + K[0, 2], K[1, 1] * xy[:, 1] + K[1, 2]], axis=1
    )
    J_norm = distortion_jacobian(calibration, xy)  # d uv_distorted / d xy
    K2 = np.array([[K[0, 0], K[0, 1]], [0.0, K[1, 1]]])
    R = J_norm @ np.linalg.inv(K2)  # d uv_distorted / d uv_ideal
    return ideal, R
