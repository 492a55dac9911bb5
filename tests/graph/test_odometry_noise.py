"""Odometry noise per step: from the messages' covariance when it is sane, else configured."""

from __future__ import annotations

import numpy as np
import pytest

from qrgraph.geometry import make_T, matrix_to_quat_xyzw, rot_z
from qrgraph.graph.observations import (
    OdometryNoise,
    odometry_edges,
    reported_variances,
)
from qrgraph.types import Finding, Trajectory

N = 50
STAMPS = np.arange(N, dtype=np.int64) * 20_000_000  # 50 Hz


def _odometry(var_xy: np.ndarray, var_yaw: np.ndarray) -> Trajectory:
    """A 1 m/s straight drive with a slow turn, reporting the given variances."""
    T = [make_T(rot_z(0.01 * k), [0.02 * k, 0.0, 0.0]) for k in range(N)]
    cov = np.zeros((N, 6, 6))
    cov[:, 0, 0] = cov[:, 1, 1] = var_xy
    cov[:, 5, 5] = var_yaw
    cov[:, 2, 2] = cov[:, 3, 3] = cov[:, 4, 4] = 1e-6
    return Trajectory(
        frame_id="odom",
        child_frame_id="base_link",
        stamps_ns=STAMPS,
        positions_xyz=np.array([t[:3, 3] for t in T]),
        orientations_quat_xyzw=np.array([matrix_to_quat_xyzw(t[:3, :3]) for t in T]),
        covariances=cov,
    )


def test_growing_covariance_sets_each_steps_x_y_and_yaw_sigma() -> None:
    step_var_xy, step_var_yaw = 4e-6, 1e-6  # 2 mm and 1 mrad per 20 ms step
    odometry = _odometry(step_var_xy * np.arange(N), step_var_yaw * np.arange(N))
    frames = STAMPS[::5]  # a camera at 10 Hz: 5 odometry steps per frame
    notes: list[Finding] = []
    variances = reported_variances(odometry, frames, notes)
    assert variances is not None
    (note,) = notes
    assert (note.kind, note.severity) == ("odometry_noise_model", "info")
    assert note.data["model"] == "covariance_growth"
    noise = OdometryNoise()
    edges = odometry_edges(odometry.poses_at(frames), noise, variances)
    configured = odometry_edges(odometry.poses_at(frames), noise)
    for edge, plain in zip(edges, configured, strict=True):
        # tangent order: roll, pitch, yaw, x, y, z; 2D odometry says nothing of roll, pitch, z
        assert edge.sigmas[[3, 4]] == pytest.approx(np.sqrt(5 * step_var_xy), rel=1e-3)
        assert edge.sigmas[2] == pytest.approx(np.sqrt(5 * step_var_yaw), rel=1e-3)
        assert edge.sigmas[[0, 1, 5]] == pytest.approx(plain.sigmas[[0, 1, 5]])


@pytest.mark.parametrize(
    ("var_xy", "why"),
    [
        (np.full(N, 0.01), "does not grow along the session"),  # a configured constant
        (np.where(np.arange(N) == 20, 0.0, 1e-4 * np.arange(N)), "shrinks somewhere"),
        (np.full(N, 1e6), ">= 1000"),  # ROS's "not measured"
    ],
)
def test_covariance_that_is_not_dead_reckoning_is_not_used(var_xy: np.ndarray, why: str) -> None:
    notes: list[Finding] = []
    odometry = _odometry(var_xy, 1e-6 * np.arange(N))
    assert reported_variances(odometry, STAMPS, notes) is None
    (note,) = notes
    assert (note.kind, note.severity) == ("odometry_noise_model", "info")
    assert note.data["model"] == "configured"
    assert why in note.message  # the reason the covariance is not used
