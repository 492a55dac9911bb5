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
