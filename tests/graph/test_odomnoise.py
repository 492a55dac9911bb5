"""The odometry's noise estimated from the session: a too-confident model is loosened."""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from qrgraph.geometry import make_T, quat_xyzw_to_matrix
from qrgraph.graph.odomnoise import LOOSEN_FACTOR, with_session_noise
from qrgraph.graph.solve import SolveSettings, solve
from tests.synthetic import synthetic_session

if TYPE_CHECKING:
    from qrgraph.graph.observations import Problem
    from qrgraph.graph.solve import Solution

SETTINGS = SolveSettings(marginals=False)
NOISE = 0.003
"""The edges' noise (rad, m) per axis and step."""


def _noisy(sigma: float) -> Problem:
    """The synthetic ring with odometry edges perturbed by NOISE on all six axes, and sigmas."""
    problem, _ = synthetic_session(120, seed=2)
    rng = np.random.default_rng(5)
    edges = []
    for e in problem.odometry:
        q = np.append(0.5 * rng.normal(0.0, NOISE, 3), 1.0)  # small-angle quaternion
        R = quat_xyzw_to_matrix(q / np.linalg.norm(q))
        T = e.T_bi_bj @ make_T(R, rng.normal(0.0, NOISE, 3))
        edges.append(e._replace(T_bi_bj=T, sigmas=np.full(6, sigma)))
    return replace(problem, odometry=tuple(edges))


def _resolve(problem: Problem, solution: Solution) -> Solution:
    del solution
    return solve(problem, SETTINGS)


def test_a_right_noise_model_is_left_alone() -> None:
    problem = _noisy(NOISE)
    solution = solve(problem, SETTINGS)
    same, _, estimate = with_session_noise(problem, solution, _resolve)
    assert estimate is not None
    assert not estimate.loosened
    assert estimate.iterations == 0
    assert max(estimate.misfit_before) <= LOOSEN_FACTOR
    assert same is problem


def test_a_too_confident_noise_model_is_loosened_and_a_given_one_only_measured() -> None:
    confident = _noisy(NOISE / 10)
    solution = solve(confident, SETTINGS)
    loosened, _, estimate = with_session_noise(confident, solution, _resolve)
    assert estimate is not None
    assert estimate.loosened
    assert estimate.by == "session"
    assert 1 <= estimate.iterations <= 3
    assert max(estimate.misfit_before) > LOOSEN_FACTOR
    assert max(estimate.misfit_after) < max(estimate.misfit_before)
    assert max(estimate.rotation_scale, estimate.translation_scale) > 3.0
    widened = np.array([e.sigmas for e in loosened.odometry])
    assert np.all(widened >= NOISE / 10)  # never tightened
    held, _, measured = with_session_noise(confident, solution, _resolve, estimate=False)
    assert held is confident
    assert measured is not None
    assert measured.by == "flag"
    assert not measured.loosened
    assert max(measured.misfit_before) > LOOSEN_FACTOR
