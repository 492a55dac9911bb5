"""The graph's corner geometry: P = L.transformFrom(Q), Q on a square of size S."""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.utils.numerical_derivative import numericalDerivative21, numericalDerivative22

from qrgraph.geometry import landmark_corners
from qrgraph.graph.build import UNIT_CORNERS, build_graph
from qrgraph.graph.init import Initial
from qrgraph.graph.keys import L, P, Q, S, X
from tests.synthetic import synthetic_session


def test_reference_frame_factor_ties_map_corners_to_the_landmark_pose() -> None:
    T_map_landmark = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, 0.1, -0.2), gtsam.Point3(1.0, 2.0, 0.5))
    q = gtsam.Point3(0.1, 0.1, 0.0)
    noise = gtsam.noiseModel.Isotropic.Sigma(3, 1e-4)
    factor = gtsam.ReferenceFrameFactorPoint3Pose3(Q(0, 0), L(0), P(0, 0), noise)
    values = gtsam.Values()
    values.insert(Q(0, 0), q)
    values.insert(L(0), T_map_landmark)
    values.insert(P(0, 0), T_map_landmark.transformFrom(q))
    assert factor.error(values) < 1e-20
    values.update(P(0, 0), T_map_landmark.transformFrom(q) + np.array([0.0, 0.0, 1e-3]))
    np.testing.assert_allclose(factor.error(values), 0.5 * (1e-3 / 1e-4) ** 2, rtol=1e-9)


def _size_error(q: np.ndarray, s: float, k: int) -> np.ndarray:
    return q - s * UNIT_CORNERS[k]


def test_size_factor_is_exact_and_its_jacobians_match_numerical_derivatives() -> None:
    problem, truth = synthetic_session(40, seed=3)
    j = next(j for j in range(problem.n_landmarks) if problem.size_known(j) is None)
    initial = Initial(
        T_map_base=truth.T_map_base,
        T_map_landmark=np.stack([truth.T_map_landmark[int(lid)] for lid in problem.landmark_ids]),
        size_m=np.array([truth.size_m[int(lid)] for lid in problem.landmark_ids]),
    )
    built = build_graph(problem, initial)
    rng = np.random.default_rng(0)
    values = gtsam.Values(built.values)
    s = 0.17
    values.update(S(j), s)
    for k in range(4):
        q = rng.normal(0.0, 0.1, 3)
        values.update(Q(j, k), gtsam.Point3(q))
    factors = [
        built.graph.at(n)
        for n in range(built.graph.size())
        if isinstance(built.graph.at(n), gtsam.LinearContainerFactor)
        and S(j) in list(built.graph.at(n).keys())
    ]
    assert len(factors) == 4
    for factor in factors:
        k = next(k for k in range(4) if Q(j, k) in list(factor.keys()))
        q = values.atPoint3(Q(j, k))
        expected = 0.5 * float(np.sum(_size_error(q, s, k) ** 2)) / 1e-8
        np.testing.assert_allclose(factor.error(values), expected, rtol=1e-9)
        # Jacobians of the linear factor against numerical derivatives of the residual.
        jac = factor.linearize(values)
        A = jac.jacobian()[0] * 1e-4  # un-whiten: sigma 1e-4 m
        Jq = numericalDerivative21(lambda qq, ss, k=k: _size_error(qq, ss, k), q, s)
        Js = numericalDerivative22(lambda qq, ss, k=k: _size_error(qq, ss, k), q, s)
        keys = list(jac.keys())
        col = 0
        for key in keys:
            width = 3 if key == Q(j, k) else 1
            expected_block = Jq if key == Q(j, k) else Js
            np.testing.assert_allclose(A[:, col : col + width], expected_block, atol=1e-6)
            col += width


def test_graph_at_truth_has_only_pixel_noise_error() -> None:
    problem, truth = synthetic_session(60, seed=4)
    initial = Initial(
        T_map_base=truth.T_map_base,
        T_map_landmark=np.stack([truth.T_map_landmark[int(lid)] for lid in problem.landmark_ids]),
        size_m=np.array([truth.size_m[int(lid)] for lid in problem.landmark_ids]),
    )
    built = build_graph(problem, initial)
    n_corner = 4 * len(problem.detections)
    # Each corner's whitened squared error is chi2(2); the total 0.5 * sum is about n_corner.
    assert 0.5 * n_corner < built.graph.error(built.values) < 1.5 * n_corner
    assert built.values.atPose3(X(0)).equals(gtsam.Pose3(truth.T_map_base[0]), 1e-12)
    np.testing.assert_allclose(landmark_corners(1.0), UNIT_CORNERS)


def test_corner_factors_connect_the_frame_pose_and_the_corner_points() -> None:
    problem, truth = synthetic_session(30, seed=5)
    initial = Initial(
        T_map_base=truth.T_map_base,
        T_map_landmark=np.stack([truth.T_map_landmark[int(lid)] for lid in problem.landmark_ids]),
        size_m=np.array([truth.size_m[int(lid)] for lid in problem.landmark_ids]),
    )
    built = build_graph(problem, initial)
    for d in range(len(problem.detections)):
        i, j = int(problem.det_frame[d]), int(problem.det_landmark[d])
        for k in range(4):
            factor = built.graph.at(int(built.corner_factors[d]) + k)
            assert list(factor.keys()) == [X(i), P(j, k)]
