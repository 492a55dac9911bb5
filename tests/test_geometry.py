"""SE(3) helpers and projection against OpenCV, the independent reference."""

from __future__ import annotations

from dataclasses import replace

import cv2
import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qrgraph.geometry import (
    T_from_xyz_quat_xyzw,
    interpolate_T,
    invert_T,
    landmark_corners,
    matrix_to_quat_xyzw,
    project_points,
    quat_xyzw_to_matrix,
    se3_adjoint,
    se3_exp,
    se3_log,
)
from qrgraph.types import Trajectory

finite = st.floats(-1.0, 1.0, allow_nan=False)
quats = st.tuples(finite, finite, finite, finite).filter(lambda q: sum(v * v for v in q) > 1e-3)
xyz = st.tuples(*(st.floats(-50.0, 50.0, allow_nan=False),) * 3)


@settings(derandomize=True, max_examples=200)
@given(quats)
def test_quaternion_round_trip_is_a_rotation(q_xyzw: tuple[float, float, float, float]) -> None:
    R = quat_xyzw_to_matrix(q_xyzw)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)
    q2 = matrix_to_quat_xyzw(R)
    np.testing.assert_allclose(quat_xyzw_to_matrix(q2), R, atol=1e-9)
    q = np.asarray(q_xyzw) / np.linalg.norm(q_xyzw)
    assert abs(abs(float(np.dot(q, q2))) - 1.0) < 1e-9


def test_quaternion_order_is_xyzw() -> None:
    # 90 degrees about z: (x, y, z, w) = (0, 0, sin 45, cos 45) maps x to y.
    R = quat_xyzw_to_matrix([0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)])
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)


def test_zero_quaternion_is_rejected() -> None:
    with pytest.raises(ValueError, match="has no rotation"):
        quat_xyzw_to_matrix([0.0, 0.0, 0.0, 0.0])


@settings(derandomize=True, max_examples=100)
@given(quats, xyz, quats, xyz)
def test_composition_and_inverse(
    q1: tuple[float, ...], t1: tuple[float, ...], q2: tuple[float, ...], t2: tuple[float, ...]
) -> None:
    T_a_b = T_from_xyz_quat_xyzw(t1, q1)
    T_b_c = T_from_xyz_quat_xyzw(t2, q2)
    T_a_c = T_a_b @ T_b_c
    np.testing.assert_allclose(invert_T(T_a_b) @ T_a_c, T_b_c, atol=1e-9)
    np.testing.assert_allclose(invert_T(T_a_c) @ T_a_c, np.eye(4), atol=1e-9)


twists = st.tuples(
    st.floats(0.0, np.pi - 1e-6), st.tuples(finite, finite, finite), xyz
).filter(lambda t: sum(v * v for v in t[1]) > 1e-3)


@settings(derandomize=True, max_examples=200)
@given(twists)
def test_se3_exp_log_and_adjoint_are_gtsams(
    twist: tuple[float, tuple[float, float, float], tuple[float, float, float]],
) -> None:
    """GTSAM's Pose3 Expmap, Logmap and AdjointMap, from none to nearly a half turn."""
    angle, axis, v = twist
    for scale in (angle, 1e-7 * angle):  # and the Taylor series near the identity
        xi = np.r_[scale * np.asarray(axis) / np.linalg.norm(axis), v]
        T = se3_exp(xi)
        reference = gtsam.Pose3.Expmap(xi)
        np.testing.assert_allclose(T, reference.matrix(), atol=1e-9 * (1 + np.linalg.norm(v)))
        np.testing.assert_allclose(se3_log(T), gtsam.Pose3.Logmap(reference), atol=1e-6)
        np.testing.assert_allclose(se3_adjoint(T), reference.AdjointMap(), atol=1e-9 * 50)
    batch = np.stack([np.r_[angle * np.asarray(axis) / np.linalg.norm(axis), v]] * 3)
    np.testing.assert_allclose(se3_log(se3_exp(batch)), batch, atol=1e-6)


def test_interpolation_endpoints_and_midpoint() -> None:
    T0 = T_from_xyz_quat_xyzw([0, 0, 0], [0, 0, 0, 1])
    T1 = T_from_xyz_quat_xyzw([2, 0, 0], [0, 0, np.sin(0.5), np.cos(0.5)])  # yaw 1 rad
    np.testing.assert_allclose(interpolate_T(T0, T1, 0.0), T0, atol=1e-12)
    np.testing.assert_allclose(interpolate_T(T0, T1, 1.0), T1, atol=1e-12)
    mid = interpolate_T(T0, T1, 0.5)
    np.testing.assert_allclose(mid[:3, 3], [1, 0, 0], atol=1e-12)
    assert np.arctan2(mid[1, 0], mid[0, 0]) == pytest.approx(0.5)


def test_trajectory_poses_at_match_pairwise_interpolation() -> None:
    rng = np.random.default_rng(4)
    n = 300
    stamps = 1_700_000_000_000_000_000 + np.cumsum(rng.integers(1, 50_000_000, n))
    q = rng.normal(size=(n, 4)) * rng.uniform(0.5, 2.0, (n, 1))  # not normalised
    q[5] = -1.0000001 * q[4]  # the same rotation, opposite sign
    q[10] = q[9] + 1e-5  # nearly equal: the linear branch
    trajectory = Trajectory(
        frame_id="odom",
        child_frame_id="base_link",
        stamps_ns=stamps.astype(np.int64),
        positions_xyz=rng.normal(size=(n, 3)),
        orientations_quat_xyzw=q,
    )
    inside = rng.integers(stamps[0], stamps[-1], 500)
    query = np.concatenate([stamps[:20], [stamps[0] - 1, stamps[-1], stamps[-1] + 1], inside])
    got = trajectory.poses_at(query.astype(np.int64))
    T = [T_from_xyz_quat_xyzw(p, r) for p, r in zip(trajectory.positions_xyz, q, strict=True)]
    for stamp, pose in zip(query.tolist(), got, strict=True):
        if not stamps[0] <= stamp <= stamps[-1]:
            assert np.isnan(pose).all()
            continue
        b = int(np.searchsorted(stamps, stamp))
        if stamps[b] == stamp:
            np.testing.assert_allclose(pose, T[b], atol=1e-12)
        else:
            alpha = (stamp - stamps[b - 1]) / (stamps[b] - stamps[b - 1])
            np.testing.assert_allclose(pose, interpolate_T(T[b - 1], T[b], alpha), atol=1e-12)
    broken = replace(
        trajectory, orientations_quat_xyzw=np.where(np.arange(n)[:, None] == 7, 0.0, q)
    )
    with pytest.raises(ValueError, match="sample 7"):
        broken.poses_at(query.astype(np.int64))


def test_corner_order_is_tl_tr_br_bl() -> None:
    c = landmark_corners(0.2)
    np.testing.assert_allclose(c[:, :2], [[-0.1, 0.1], [0.1, 0.1], [0.1, -0.1], [-0.1, -0.1]])


MODELS = {
    "plumb_bob": [-0.28, 0.09, 0.001, -0.0005, -0.01],
    "rational_polynomial": [0.3, -0.05, 0.0008, 0.0004, 0.002, 0.62, 0.01, 0.004],
    "equidistant": [0.01, -0.02, 0.004, -0.001],
}


@pytest.mark.parametrize("model", sorted(MODELS))
def test_projection_matches_opencv(model: str) -> None:
    rng = np.random.default_rng(3)
    K = np.array([[610.0, 0.0, 642.5], [0.0, 605.0, 361.2], [0.0, 0.0, 1.0]])
    D = np.asarray(MODELS[model])
    p_cam = np.column_stack(
        [rng.uniform(-1.2, 1.2, 200), rng.uniform(-0.8, 0.8, 200), rng.uniform(1.0, 4.0, 200)]
    )
    ours = project_points(p_cam, K, model, D)
    if model == "equidistant":
        ref = cv2.fisheye.projectPoints(p_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)[0]
    else:
        ref = cv2.projectPoints(p_cam, np.zeros(3), np.zeros(3), K, D)[0]
    np.testing.assert_allclose(ours, ref.reshape(-1, 2), atol=1e-6)


def test_unknown_distortion_model_is_named() -> None:
    with pytest.raises(ValueError, match="unknown distortion model 'kannala'"):
        project_points([[0, 0, 1]], np.eye(3), "kannala", [])
