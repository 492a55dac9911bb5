"""Odometry calibration: systematic wheel errors are fitted and taken out of the edges."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from qrgraph.geometry import invert_T, rot_z, yaw_of
from qrgraph.graph.observations import Problem
from qrgraph.graph.odomcal import calibrated_problem, estimate_odometry_calibration
from tests.synthetic import SyntheticTruth, synthetic_session

SCALE, YAW_SCALE, YAW_RATE_BIAS = 0.02, -0.05, math.radians(1.0)


def _biased(problem: Problem) -> Problem:
    """``problem`` with wheels reading 2 % long, turns 5 % short and a yaw-rate bias of 1 deg/s."""
    stamps = problem.frame_stamps_ns
    edges = []
    for edge in problem.odometry:
        dt = 1e-9 * float(stamps[edge.j] - stamps[edge.i])
        T = edge.T_bi_bj.copy()
        T[:3, :3] = rot_z(YAW_SCALE * yaw_of(T[:3, :3]) + YAW_RATE_BIAS * dt) @ T[:3, :3]
        T[:3, 3] *= 1 + SCALE
        edges.append(edge._replace(T_bi_bj=T))
    return replace(problem, odometry=tuple(edges))


@pytest.fixture(scope="module")
def session() -> tuple[Problem, SyntheticTruth]:
    return synthetic_session(300, seed=3)


def test_the_fit_recovers_the_errors_and_the_correction_removes_them(
    session: tuple[Problem, SyntheticTruth],
) -> None:
    problem, truth = session
    biased = _biased(problem)
    fit = estimate_odometry_calibration(biased, truth.T_map_base)
    assert fit is not None
    assert fit.applied == ("scale", "yaw_scale", "yaw_rate_bias")
    for value, sigma, true in (
        (fit.scale_error, fit.scale_error_sigma, SCALE),
        (fit.yaw_scale_error, fit.yaw_scale_error_sigma, YAW_SCALE),
        (fit.yaw_rate_bias_rad_s, fit.yaw_rate_bias_sigma_rad_s, YAW_RATE_BIAS),
    ):
        assert abs(value - true) <= 3 * sigma
        assert sigma < abs(true) / 3  # the synthetic odometry determines each one
    corrected = calibrated_problem(biased, fit)
    for before, after, raw in zip(
        biased.odometry, corrected.odometry, problem.odometry, strict=True
    ):
        true = invert_T(truth.T_map_base[raw.i]) @ truth.T_map_base[raw.j]
        moved = np.linalg.norm(after.T_bi_bj[:3, 3] - true[:3, 3])
        assert moved <= np.linalg.norm(raw.T_bi_bj[:3, 3] - true[:3, 3]) + 2e-4
        assert np.array_equal(before.sigmas, after.sigmas)


def test_unbiased_odometry_is_left_as_it_is(
    session: tuple[Problem, SyntheticTruth],
) -> None:
    problem, truth = session
    fit = estimate_odometry_calibration(problem, truth.T_map_base)
    assert fit is not None
    assert fit.applied == ()
    assert calibrated_problem(problem, fit).odometry[5].T_bi_bj == pytest.approx(
        problem.odometry[5].T_bi_bj
    )


def test_each_term_is_weighed_by_its_own_sigmas(
    session: tuple[Problem, SyntheticTruth],
) -> None:
    # The turn terms by the yaw's sigma, the scale by the translation's: roll, pitch (and the
    # yaw for the scale) do not enter, however wrong they are.
    problem, truth = session
    biased = _biased(problem)

    def scaled(factors: list[float], every: int = 1) -> Problem:
        edges = tuple(
            e._replace(sigmas=e.sigmas * np.array(factors)) if k % every == 0 else e
            for k, e in enumerate(biased.odometry)
        )
        return replace(biased, odometry=edges)

    def fitted(p: Problem) -> np.ndarray:
        fit = estimate_odometry_calibration(p, truth.T_map_base)
        assert fit is not None
        return np.array([fit.scale_error, fit.yaw_scale_error, fit.yaw_rate_bias_rad_s])

    reference = fitted(biased)
    np.testing.assert_allclose(fitted(scaled([50.0, 0.02, 1, 1, 1, 1], every=2)), reference)
    np.testing.assert_allclose(
        fitted(scaled([1, 1, 50.0, 1, 1, 1], every=2))[0], reference[0], rtol=1e-12
    )
    turns = fitted(scaled([1, 1, 50.0, 1, 1, 1], every=2))[1:]
    assert not np.allclose(turns, reference[1:], rtol=1e-6)  # the yaw sigmas do weigh the turns


def _rotvec_matrix(r: np.ndarray) -> np.ndarray:
    """The rotation (3, 3) of rotation vector ``r`` (3,) (Rodrigues)."""
    angle = float(np.linalg.norm(r))
    if angle < 1e-12:
        return np.eye(3)
    k = r / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.asarray(np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * K @ K)


def _rebased(
    session: tuple[Problem, SyntheticTruth],
    R_base_new: np.ndarray,
    *,
    turn_scale: float = 0.0,
    wobble_rad: float = 0.0,
) -> tuple[Problem, np.ndarray]:
    """The session with its base frame rotated by ``R_base_new``, and its new ``T_map_base``.

    The truth is first tilted about base x and y by up to ``wobble_rad``; the odometry is the
    true motion, with turns about the original z axis scaled by ``1 + turn_scale``, with noise.
    ``T_base_cam`` moves with the base, so the cameras stay where they were.
    """
    problem, truth = session
    rng = np.random.default_rng(7)
    k = np.arange(len(truth.T_map_base))
    T_map_base = truth.T_map_base.copy()
    for n in k:
        tilt = wobble_rad * np.array([math.sin(0.21 * n), math.sin(0.13 * n + 1.0), 0.0])
        T_map_base[n, :3, :3] = T_map_base[n, :3, :3] @ _rotvec_matrix(tilt)
    T_base_new = np.eye(4)
    T_base_new[:3, :3] = R_base_new
    T_map_new = T_map_base @ T_base_new
    up = R_base_new.T @ np.array([0.0, 0.0, 1.0])  # the original z axis in the new base
    permute = np.abs(R_base_new.T)
    edges = []
    for e in problem.odometry:
        rel = invert_T(T_map_new[e.i]) @ T_map_new[e.j]
        yaw = yaw_of(T_base_new[:3, :3] @ rel[:3, :3] @ T_base_new[:3, :3].T)
        T = rel.copy()
        T[:3, :3] = (
            _rotvec_matrix(up * turn_scale * yaw)
            @ rel[:3, :3]
            @ _rotvec_matrix(rng.normal(0.0, 0.002, 3))
        )
        T[:3, 3] += rng.normal(0.0, 0.001, 3)
        sigmas = np.concatenate([permute @ e.sigmas[:3], permute @ e.sigmas[3:]])
        edges.append(e._replace(T_bi_bj=T, sigmas=sigmas))
    cameras = {
        name: replace(cam, T_base_cam=invert_T(T_base_new) @ cam.T_base_cam)
        for name, cam in problem.cameras.items()
    }
    return replace(problem, odometry=tuple(edges), cameras=cameras), T_map_new


# base frame = a camera's optical frame (z forward, y down): it turns about its -y axis
OPTICAL = np.stack([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]], axis=1)
X_UP = np.stack([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]], axis=1)


@pytest.mark.parametrize(("R_base_new", "axis"), [(OPTICAL, 1), (X_UP, 0)])
@pytest.mark.parametrize("turn_scale", [0.0, -0.004])
def test_the_turns_are_fitted_about_the_axis_the_base_turns_about(
    session: tuple[Problem, SyntheticTruth], R_base_new: np.ndarray, axis: int, turn_scale: float
) -> None:
    problem, T_map_base = _rebased(session, R_base_new, turn_scale=turn_scale, wobble_rad=0.03)
    fit = estimate_odometry_calibration(problem, T_map_base)
    assert fit is not None
    assert fit.turn_axis_defined
    assert abs(fit.turn_axis[axis]) > 0.99
    assert abs(fit.yaw_scale_error - turn_scale) <= 3 * fit.yaw_scale_error_sigma
    assert "yaw_scale" not in fit.applied
    assert fit.to_json()["turn_axis_defined"] is True


def test_a_true_turn_scale_error_is_still_found_about_any_axis(
    session: tuple[Problem, SyntheticTruth],
) -> None:
    for R_base_new in (np.eye(3), OPTICAL):
        problem, T_map_base = _rebased(session, R_base_new, turn_scale=YAW_SCALE)
        fit = estimate_odometry_calibration(problem, T_map_base)
        assert fit is not None
        assert "yaw_scale" in fit.applied
        assert abs(fit.yaw_scale_error - YAW_SCALE) <= 3 * fit.yaw_scale_error_sigma
        corrected = calibrated_problem(problem, fit)
        before = estimate_odometry_calibration(corrected, T_map_base)
        assert before is not None
        assert abs(before.yaw_scale_error) <= 3 * before.yaw_scale_error_sigma


def test_rotations_spread_over_the_axes_leave_the_turns_unfitted(
    session: tuple[Problem, SyntheticTruth],
) -> None:
    problem, T_map_base = _rebased(session, OPTICAL, turn_scale=YAW_SCALE, wobble_rad=0.3)
    fit = estimate_odometry_calibration(problem, T_map_base)
    assert fit is not None
    assert not fit.turn_axis_defined
    assert fit.turn_axis_share < 0.8
    assert "yaw_scale" not in fit.applied
    assert "yaw_rate_bias" not in fit.applied
    summary = fit.to_json()
    assert summary["turn_axis_defined"] is False
    assert summary["yaw_scale_error"] is None
    assert calibrated_problem(problem, fit).odometry[5].T_bi_bj == pytest.approx(
        problem.odometry[5].T_bi_bj
    )
