"""Frames that see no code, composed out of the solve and placed again after it."""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest

from qrgraph.geometry import se3_exp
from qrgraph.graph.build import GraphSettings, build_graph, planar_tie_sigmas
from qrgraph.graph.codeless import reduce_problem
from qrgraph.graph.estimate import estimate
from qrgraph.graph.init import initialize
from qrgraph.graph.keys import X
from qrgraph.graph.motion import MotionPrior, motion_pairs
from qrgraph.graph.solve import SolveSettings, solve
from tests.synthetic import synthetic_session

BLIND = (10, 3)
"""Codes seen in one block of 10 frames in three: two thirds of the frames see none."""


@pytest.fixture(scope="module")
def session() -> tuple[object, object]:
    return synthetic_session(
        300, seed=4, n_landmarks=20, known_pose_ids=(0, 5, 10, 15), blind=BLIND
    )


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(a**2)))


def test_the_session_is_mostly_blind_at_both_ends(session: tuple) -> None:
    problem, _ = session
    seen = np.zeros(problem.n_frames, dtype=bool)
    seen[problem.det_frame] = True
    assert problem.n_frames == 300
    assert not seen[0]
    assert not seen[-1]
    assert np.count_nonzero(seen) <= problem.n_frames // 3 + 1


def test_the_reduced_graph_holds_fewer_poses(session: tuple) -> None:
    problem, _ = session
    reduction = reduce_problem(problem)
    assert reduction is not None
    seen = np.unique(problem.det_frame)
    np.testing.assert_array_equal(reduction.kept, seen)
    reduced = reduction.problem
    assert reduced.n_frames == seen.size
    built = build_graph(reduced, reduction.initial(initialize(problem)))
    poses = [k for k in built.values.keys() if chr(gtsam.Symbol(k).chr()) == "x"]  # noqa: SIM118
    assert len(poses) == seen.size < problem.n_frames
    spans = [int(reduction.kept[e.j] - reduction.kept[e.i]) for e in reduced.odometry]
    assert reduction.composed_edges == sum(span > 1 for span in spans) > 0


def test_composed_noise_is_the_chains_marginal(session: tuple) -> None:
    """GTSAM's marginal of the end of the steps, their start held, is the composed covariance."""
    problem, _ = session
    reduction = reduce_problem(problem)
    assert reduction is not None
    composed = [e for e in reduction.problem.odometry if e.information is not None]
    edge = composed[len(composed) // 2]
    a, b = int(reduction.kept[edge.i]), int(reduction.kept[edge.j])
    assert b - a > 5
    steps = {e.i: e for e in problem.odometry}
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    T = np.eye(4)
    values.insert(X(a), gtsam.Pose3(T))
    graph.add(
        gtsam.PriorFactorPose3(X(a), gtsam.Pose3(T), gtsam.noiseModel.Isotropic.Sigma(6, 1e-9))
    )
    for k in range(a, b):
        T = T @ steps[k].T_bi_bj
        values.insert(X(k + 1), gtsam.Pose3(T))
        noise = gtsam.noiseModel.Diagonal.Sigmas(steps[k].sigmas)
        graph.add(gtsam.BetweenFactorPose3(X(k), X(k + 1), gtsam.Pose3(steps[k].T_bi_bj), noise))
    marginal = gtsam.Marginals(graph, values).marginalCovariance(X(b))
    np.testing.assert_allclose(np.linalg.inv(edge.information), marginal, rtol=1e-6, atol=1e-14)
    np.testing.assert_allclose(edge.T_bi_bj, T, atol=1e-12)


def test_placed_frames_are_the_chains_optimum_between_held_ends(session: tuple) -> None:
    """Kept frames moved off the odometry: the frames between go where LM puts them."""
    problem, _ = session
    reduction = reduce_problem(problem)
    assert reduction is not None
    T_odom = problem.T_odom_base
    T_kept = T_odom[reduction.kept].copy()
    rng = np.random.default_rng(1)
    for r in range(T_kept.shape[0]):  # a few of the composed edges' sigmas
        T_kept[r] = T_kept[r] @ se3_exp(np.r_[rng.normal(0, 0.003, 3), rng.normal(0, 0.01, 3)])
    placed = reduction.recover(T_kept)
    np.testing.assert_allclose(placed[reduction.kept], T_kept)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    held = gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)
    for i in range(problem.n_frames):
        values.insert(X(i), gtsam.Pose3(T_odom[i]))
    for r, i in enumerate(reduction.kept.tolist()):
        graph.add(gtsam.PriorFactorPose3(X(i), gtsam.Pose3(T_kept[r]), held))
    for e in problem.odometry:
        noise = gtsam.noiseModel.Diagonal.Sigmas(e.sigmas)
        graph.add(gtsam.BetweenFactorPose3(X(e.i), X(e.j), gtsam.Pose3(e.T_bi_bj), noise))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    dropped = reduction.dropped
    start = T_kept[reduction.index(reduction.anchor)] @ reduction.T_anchor_frame
    optimum = np.stack([result.atPose3(X(int(i))).matrix() for i in dropped])
    moved = np.linalg.norm(optimum[:, :3, 3] - start[:, :3, 3], axis=1)
    off = np.linalg.norm(placed[dropped][:, :3, 3] - optimum[:, :3, 3], axis=1)
    assert float(np.max(moved)) > 0.01  # the closure errors moved the frames by centimetres
    assert float(np.max(off)) < 1e-3 * float(np.max(moved))
    turned = np.einsum("nji,njk->nik", placed[dropped][:, :3, :3], optimum[:, :3, :3])
    assert float(np.max(np.abs(turned - np.eye(3)))) < 1e-5


@pytest.mark.parametrize("planar", [False, True])
def test_the_solution_is_the_all_frames_one(session: tuple, planar: bool) -> None:
    problem, truth = session
    problem = replace(problem, planar=planar)
    every = solve(problem, SolveSettings(compose_codeless=False))
    composed = solve(problem)
    assert every.frame_variables == problem.n_frames
    solved = np.union1d(problem.det_frame, composed.sigma_frames)  # the sampled frames stay
    assert composed.frame_variables == solved.size < problem.n_frames
    assert "frames_composed" in [f.kind for f in composed.findings]
    np.testing.assert_array_equal(composed.frame_stamps_ns, problem.frame_stamps_ns)
    assert np.all(np.isfinite(composed.T_map_base))
    ate = _rms(np.linalg.norm(every.T_map_base[:, :3, 3] - truth.T_map_base[:, :3, 3], axis=1))
    off = np.linalg.norm(composed.T_map_base[:, :3, 3] - every.T_map_base[:, :3, 3], axis=1)
    # what composing changes is second order: far below the trajectory's error
    assert float(np.max(off)) < 0.02 * ate
    ate_composed = _rms(
        np.linalg.norm(composed.T_map_base[:, :3, 3] - truth.T_map_base[:, :3, 3], axis=1)
    )
    assert abs(ate_composed - ate) < 0.01 * ate
    np.testing.assert_allclose(composed.position_sigma_m, every.position_sigma_m, rtol=0.01)
    np.testing.assert_array_equal(composed.sigma_frames, every.sigma_frames)
    np.testing.assert_allclose(
        composed.frame_position_sigma_m, every.frame_position_sigma_m, rtol=0.01
    )
    np.testing.assert_allclose(composed.final_error, every.final_error, rtol=1e-3)


def test_planar_runs_carry_their_ties_to_their_ends(session: tuple) -> None:
    problem, _ = session
    planar = replace(problem, planar=True)
    reduction = reduce_problem(planar, tie_sigmas=planar_tie_sigmas(GraphSettings()))
    assert reduction is not None
    assert reduction.problem.plane_ties is not None
    ties = reduction.problem.plane_ties.information
    tied = np.flatnonzero(np.any(ties != 0, axis=(1, 2)))
    seen = np.unique(problem.det_frame)
    starts = seen[np.flatnonzero(np.diff(seen) > 1) + 1]  # first frame after each run
    assert set(reduction.index(starts).tolist()) <= set(tied.tolist())
    # a tie holds roll, pitch and z: what the runs add lies there, not in x, y or yaw
    held = ties[tied][:, [0, 1, 5]][:, :, [0, 1, 5]]
    free = ties[tied][:, [2, 3, 4]][:, :, [2, 3, 4]]
    assert np.all(np.linalg.eigvalsh(held) > 0)
    assert float(np.max(np.abs(free))) < 1e-6 * float(np.min(np.abs(held[:, 0, 0])))
    assert reduce_problem(problem).problem.plane_ties is None  # type: ignore[union-attr]


def test_per_step_checks_see_every_step(session: tuple) -> None:
    """The odometry's fit, misfit and noise checks read the per-step edges either way."""
    problem, _ = session
    results = [
        estimate(problem, SolveSettings(compose_codeless=compose)) for compose in (False, True)
    ]
    every, composed = results
    edges = composed.problem.odometry  # the problem solved: every step, none composed
    assert len(edges) == len(every.problem.odometry) == problem.n_frames - 1
    assert all(e.j == e.i + 1 and e.information is None for e in edges)
    assert every.odometry_misfit is not None
    assert composed.odometry_misfit is not None
    assert composed.odometry_misfit.edges == every.odometry_misfit.edges
    np.testing.assert_allclose(
        composed.odometry_misfit.translation, every.odometry_misfit.translation, rtol=0.02
    )
    assert every.odometry_calibration is not None
    assert composed.odometry_calibration is not None
    assert composed.odometry_calibration.scale_error == pytest.approx(
        every.odometry_calibration.scale_error,
        abs=0.1 * every.odometry_calibration.scale_error_sigma,
    )
    assert every.odometry_noise is not None
    assert composed.odometry_noise is not None
    assert composed.odometry_noise.spans == every.odometry_noise.spans
    np.testing.assert_allclose(
        composed.odometry_noise.misfit_before, every.odometry_noise.misfit_before, rtol=0.02
    )


def test_the_motion_prior_keeps_its_frames(session: tuple) -> None:
    """Frames the constant-velocity prior links stay variables; it links the same pairs."""
    problem, _ = session
    assert problem.T_odom_base is not None
    cut = problem.T_odom_base.copy()
    cut[55:70] = np.nan  # an odometry gap inside a stretch without codes
    edges = tuple(e for e in problem.odometry if np.isfinite(cut[[e.i, e.j], 0, 0]).all())
    gapped = replace(problem, odometry=edges, T_odom_base=cut, motion_prior=MotionPrior())
    pairs = motion_pairs(gapped)
    assert pairs.size
    reduction = reduce_problem(gapped)
    assert reduction is not None
    assert set(pairs.tolist()) | set((pairs + 1).tolist()) <= set(reduction.kept.tolist())
    np.testing.assert_array_equal(reduction.kept[motion_pairs(reduction.problem)], pairs)
    solution = solve(gapped)
    with_sampled = reduce_problem(gapped, solution.sigma_frames.tolist())
    assert with_sampled is not None
    assert solution.frame_variables == with_sampled.problem.n_frames < gapped.n_frames
    assert np.all(np.isfinite(solution.T_map_base))
