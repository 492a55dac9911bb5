"""Undistortion into an ideal pinhole and GTSAM calibrations agree with qrgraph.geometry."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from qrgraph.geometry import distort_normalized, project_points
from qrgraph.graph.camera import (
    calibration_kind,
    distortion_jacobian,
    ideal_pixels,
    normalized_points,
)
from qrgraph.graph.keys import gtsam_calibration
from qrgraph.types import CameraCalibration

K = np.array([[610.0, 0.0, 322.5], [0.0, 605.0, 241.7], [0.0, 0.0, 1.0]])
CAMERAS = {
    "plumb_bob_k3": ("plumb_bob", [-0.28, 0.09, 0.0007, -0.0004, -0.02]),
    "rational": ("rational_polynomial", [0.52, -0.03, 0.0004, -0.0006, 0.001, 0.72, 0.015, 0.002]),
    "fisheye": ("equidistant", [0.025, -0.008, 0.0015, -0.0004]),
    "ds2": ("plumb_bob", [-0.11, 0.045, 0.0006, -0.0004, 0.0]),
}


def _cal(name: str) -> CameraCalibration:
    model, D = CAMERAS[name]
    return CameraCalibration(
        frame_id="cam", width_px=640, height_px=480, K=K, distortion_model=model, D=np.array(D)
    )


def _points(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack(
        [rng.uniform(-0.45, 0.45, 50), rng.uniform(-0.35, 0.35, 50), np.ones(50)]
    )


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_normalized_points_invert_the_distortion_exactly(name: str) -> None:
    cal = _cal(name)
    p_cam = _points(1)
    uv = project_points(p_cam, cal.K, cal.distortion_model, cal.D)
    xy = normalized_points(cal, uv)
    assert np.max(np.abs(xy - p_cam[:, :2])) < 1e-12


@pytest.mark.parametrize("name", ["plumb_bob_k3", "rational"])
def test_ideal_pixels_weigh_corners_like_the_recorded_pixels(name: str) -> None:
    """The whitened error of an ideal-pinhole measurement equals the recorded-pixel one."""
    cal = _cal(name)
    assert calibration_kind(cal) == "ideal"
    p_cam = _points(2)
    uv = project_points(p_cam, cal.K, cal.distortion_model, cal.D)
    rng = np.random.default_rng(3)
    uv_meas = uv + rng.normal(0.0, 0.5, uv.shape)
    ideal, R = ideal_pixels(cal, uv_meas)
    ideal_pred = p_cam[:, :2] @ K[:2, :2].T + K[:2, 2]
    whitened_ideal = np.einsum("nab,nb->na", R, ideal_pred - ideal)
    np.testing.assert_allclose(whitened_ideal, uv - uv_meas, atol=2e-3)


def test_distortion_jacobian_matches_finite_differences() -> None:
    cal = _cal("rational")
    xy = _points(4)[:5, :2]
    J = distortion_jacobian(cal, xy)
    h = 1e-5
    for axis in range(2):
        d = np.zeros(2)
        d[axis] = h
        fd = (
            distort_normalized(xy + d, cal.distortion_model, cal.D)
            - distort_normalized(xy - d, cal.distortion_model, cal.D)
        ) / (2 * h)
        np.testing.assert_allclose(J[:, :, axis], fd * [K[0, 0], K[1, 1]], rtol=1e-6, atol=1e-4)


@pytest.mark.parametrize("name", ["fisheye", "ds2"])
def test_gtsam_calibration_projects_like_geometry(name: str) -> None:
    cal = _cal(name)
    g = gtsam_calibration(cal)
    p_cam = _points(5)
    uv = project_points(p_cam, cal.K, cal.distortion_model, cal.D)
    for p, expected in zip(p_cam, uv, strict=True):
        np.testing.assert_allclose(g.uncalibrate(p[:2] / p[2]), expected, atol=1e-9)


def test_gtsam_projection_factor_uses_T_base_cam_as_body_P_sensor() -> None:
    cal = _cal("ds2")
    T_base_cam = gtsam.Pose3(gtsam.Rot3.Ypr(0.1, -0.2, 0.3), gtsam.Point3(0.2, -0.1, 0.5))
    T_map_base = gtsam.Pose3(gtsam.Rot3.Yaw(0.7), gtsam.Point3(1.0, 2.0, 0.0))
    T_map_cam = T_map_base.compose(T_base_cam)
    p_map = T_map_cam.transformFrom(gtsam.Point3(0.1, -0.05, 2.0))
    uv = project_points(T_map_cam.transformTo(p_map)[None], cal.K, cal.distortion_model, cal.D)[0]
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    factor = gtsam.GenericProjectionFactorCal3DS2(
        uv, noise, 1, 2, gtsam_calibration(cal), T_base_cam
    )
    values = gtsam.Values()
    values.insert(1, T_map_base)
    values.insert(2, p_map)
    assert factor.error(values) < 1e-16
    values.update(2, p_map + np.array([0.01, 0.0, 0.0]))
    assert factor.error(values) > 1.0
