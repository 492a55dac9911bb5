"""Truth recovery: simulate, measure, perturb the initial values, optimize, compare."""

from __future__ import annotations

from collections import Counter
from dataclasses import replace

import numpy as np
import pytest

from qrgraph.geometry import invert_T, make_T, matrix_to_quat_xyzw, rot_x, rot_z, yaw_of
from qrgraph.graph.init import Initial, initialize
from qrgraph.graph.observations import Problem, is_planar, make_problem
from qrgraph.graph.solve import SolveSettings, converged, solve
from qrgraph.types import Trajectory, of_kind
from tests.synthetic import synthetic_calibration, synthetic_session


def _errors(problem, truth, solution):  # type: ignore[no-untyped-def]
    ate = np.sqrt(
        np.mean(np.sum((solution.T_map_base[:, :3, 3] - truth.T_map_base[:, :3, 3]) ** 2, axis=1))
    )
    idx = [int(lid) for lid in problem.landmark_ids]
    lm = np.linalg.norm(
        solution.T_map_landmark[:, :3, 3] - truth.T_map_landmark[idx, :3, 3], axis=1
    )
    size = np.abs(solution.size_m - truth.size_m[idx]) / truth.size_m[idx]
    return ate, lm, size


def _perturbed(problem, truth, seed: int) -> Initial:  # type: ignore[no-untyped-def]
    """Truth perturbed by 10 cm and 3 degrees per pose, and 20% off on unknown sizes."""
    rng = np.random.default_rng(seed)

    def kick(T: np.ndarray) -> np.ndarray:
        d = make_T(rot_z(rng.normal(0, 0.05)) @ rot_x(rng.normal(0, 0.05)), rng.normal(0, 0.06, 3))
        return T @ d

    idx = [int(lid) for lid in problem.landmark_ids]
    sizes = truth.size_m[idx].copy()
    for j in range(problem.n_landmarks):
        if problem.size_known(j) is None:
            sizes[j] *= 1.2
    return Initial(
        T_map_base=np.stack([kick(T) for T in truth.T_map_base]),
        T_map_landmark=np.stack(
            [
                truth.T_map_landmark[i]
                if problem.priors.get(str(i)) and problem.priors[str(i)].fixes_pose
                else kick(truth.T_map_landmark[i])
                for i in idx
            ]
        ),
        size_m=sizes,
    )


@pytest.mark.slow
def test_truth_is_recovered_from_perturbed_initial_values() -> None:
    problem, truth = synthetic_session(400, seed=11, sigma_px=0.5)
    solution = solve(problem, SolveSettings(), initial=_perturbed(problem, truth, seed=12))
    ate, lm, size = _errors(problem, truth, solution)
    assert ate < 0.01
    assert np.max(lm) < 0.01
    estimated = solution.size_estimated
    assert estimated.sum() >= 5
    assert np.max(size[estimated]) < 0.01
    assert np.all(size[~estimated] == 0)
    # Marginals: 1-sigma position of an unknown landmark is mm-level and not zero.
    assert np.all(
        (solution.position_sigma_m[estimated] > 1e-4)
        & (solution.position_sigma_m[estimated] < 0.01)
    )
    assert np.all(solution.size_sigma_m[estimated] > 0)


@pytest.mark.slow
def test_truth_is_recovered_from_initialize() -> None:
    problem, truth = synthetic_session(300, seed=5, sigma_px=0.5)
    solution = solve(problem)
    ate, lm, size = _errors(problem, truth, solution)
    assert ate < 0.01
    assert np.max(lm) < 0.01
    assert np.max(size[solution.size_estimated]) < 0.01
    assert solution.rejected == ()


@pytest.mark.slow
@pytest.mark.parametrize(
    ("model", "D"),
    [
        ("rational_polynomial", (0.52, -0.03, 0.0004, -0.0006, 0.001, 0.72, 0.015, 0.002)),
        ("plumb_bob", (-0.25, 0.08, 0.0006, -0.0004, -0.02)),
        ("equidistant", (0.025, -0.008, 0.0015, -0.0004)),
    ],
)
def test_every_distortion_model_recovers_truth(model: str, D: tuple[float, ...]) -> None:
    cal = synthetic_calibration(model, D)
    problem, truth = synthetic_session(200, seed=6, calibration=cal)
    solution = solve(problem, SolveSettings(marginals=False))
    ate, lm, _ = _errors(problem, truth, solution)
    assert ate < 0.01
    assert np.max(lm) < 0.01


@pytest.mark.slow
def test_without_odometry_known_sizes_carry_the_scale() -> None:
    """Without odometry each frame rests on its own 3-4 codes at 2 m: ~2 cm per frame.

    The solution's error is below the error at the truth, so the spread is physics, not the
    solver; the landmarks, seen from many frames, still come out at the mm level.
    """
    problem, truth = synthetic_session(200, seed=7, odometry=False)
    solution = solve(problem, SolveSettings(marginals=False))
    ate, lm, size = _errors(problem, truth, solution)
    assert ate < 0.03
    assert np.median(lm) < 0.01
    assert np.max(size[solution.size_estimated]) < 0.01


@pytest.mark.slow
def test_gross_outliers_are_dropped_and_reported() -> None:
    problem, truth = synthetic_session(200, seed=8)
    dets = list(problem.detections)
    rng = np.random.default_rng(9)
    bad = rng.choice(len(dets), 5, replace=False)
    for d in bad:  # shift a whole quad by 40 px: still a square, but wrong
        dets[d] = replace(dets[d], corners_px=dets[d].corners_px + np.array([40.0, -25.0]))
    problem = replace(problem, detections=tuple(dets))
    solution = solve(problem, SolveSettings(marginals=False))
    ate, _lm, _ = _errors(problem, truth, solution)
    assert ate < 0.01
    assert len(solution.rejected) == 5
    assert all("outlier" in r for r in solution.rejected)


def test_T_base_cam_is_applied_once() -> None:
    """Frame poses are base poses: the camera pose is T_map_base @ T_base_cam."""
    problem, truth = synthetic_session(80, seed=10)
    solution = solve(problem, SolveSettings(marginals=False))
    T_base_cam = problem.cameras["camera"].T_base_cam
    T_map_cam = solution.T_map_base @ T_base_cam
    expected = truth.T_map_base @ T_base_cam
    assert np.max(np.linalg.norm(T_map_cam[:, :3, 3] - expected[:, :3, 3], axis=1)) < 0.02
    assert np.max(np.abs((invert_T(solution.T_map_base[0]) @ truth.T_map_base[0])[:3, 3])) < 0.01


@pytest.mark.slow
def test_planar_holds_height_roll_and_pitch() -> None:
    problem, truth = synthetic_session(150, seed=13)
    solution = solve(replace(problem, planar=True), SolveSettings(marginals=False))
    ate, _, _ = _errors(problem, truth, solution)
    assert ate < 0.01
    assert np.max(np.abs(solution.T_map_base[:, 2, 3])) < 0.005  # truth: z = 0
    assert np.max(np.abs(solution.T_map_base[:, 2, :2])) < 0.01  # level: no roll or pitch


def test_convergence_test_stops_shrinking_decreases_and_lets_a_crawl_go_on() -> None:
    settings = SolveSettings(remaining_error_tol=1e-4)
    # Decreases shrinking by 10x: the extrapolated remaining gain (0.1) is below 1e-4 of 5000.
    assert converged([8000.0, 5100.0, 5010.0, 5001.0, 5000.1], settings)
    assert not converged([8000.0, 5100.0, 5010.0, 5001.0, 5000.1], SolveSettings())  # off
    assert not converged([8000.0, 5100.0, 5010.0, 5001.0], settings)  # remaining 1: not yet
    # A crawl: the same decrease every iteration is no sign of convergence.
    assert not converged([5300.0, 5200.0, 5100.0, 5000.0], settings)
    assert converged([5000.0, 5000.0 - 1e-3], settings)  # GTSAM's relative test (1e-5)
    assert converged([5000.0, 5001.0], settings)  # the error rose: stop


def _odometry_of(problem: Problem, tilt_rad: float = 0.0) -> Trajectory:
    """2D odometry along the problem's: z 0 and level, the second half tilted by ``tilt_rad``."""
    assert problem.T_odom_base is not None
    n = problem.n_frames
    R = [
        rot_z(yaw_of(T[:3, :3])) @ rot_x(tilt_rad * (i > n // 2))
        for i, T in enumerate(problem.T_odom_base)
    ]
    xyz = problem.T_odom_base[:, :3, 3] * [1.0, 1.0, 0.0]
    return Trajectory(
        frame_id="odom",
        child_frame_id="base_link",
        stamps_ns=problem.frame_stamps_ns,
        positions_xyz=xyz,
        orientations_quat_xyzw=np.stack([matrix_to_quat_xyzw(r) for r in R]),
    )


def test_planar_by_default_needs_2d_odometry_and_a_known_position() -> None:
    problem, _ = synthetic_session(60, seed=5)
    flat = make_problem(
        problem.detections, problem.cameras, odometry=_odometry_of(problem), planar=None
    )
    assert not flat.planar  # no priors: the map frame is a landmark's, not level
    (planar,) = of_kind(flat.findings, "planar")
    assert planar.data["held"] is False
    assert "no landmark position fixes the map frame" in planar.message
    known = make_problem(
        problem.detections,
        problem.cameras,
        odometry=_odometry_of(problem),
        priors=problem.priors,
        planar=None,
    )
    assert known.planar
    tilted = _odometry_of(problem, tilt_rad=0.01)
    assert not is_planar(tilted)
    assert not make_problem(
        problem.detections, problem.cameras, odometry=tilted, priors=problem.priors, planar=None
    ).planar


def test_frame_sigmas_sample_the_session_and_its_longest_stretch_without_codes() -> None:
    full, truth = synthetic_session(120, seed=9)
    # frames 60-99 see no code: odometry alone carries them, and their sigmas grow; the five
    # evenly spread samples (0, 29, 59, 89, 119) miss the middle of that stretch
    T = full.T_odom_base
    assert T is not None
    odometry = Trajectory(
        frame_id="odom",
        child_frame_id="base_link",
        stamps_ns=full.frame_stamps_ns,
        positions_xyz=T[:, :3, 3].copy(),
        orientations_quat_xyzw=np.stack([matrix_to_quat_xyzw(R) for R in T[:, :3, :3]]),
    )
    kept = [d for d, f in zip(full.detections, full.det_frame, strict=True) if not 60 <= f < 100]
    views = Counter(d.landmark_id for d in kept)
    kept = [d for d in kept if views[d.landmark_id] >= 3]  # no landmark left seen once
    seen = {d.landmark_id for d in kept}
    problem = make_problem(
        kept,
        full.cameras,
        odometry=odometry,
        priors={lid: prior for lid, prior in full.priors.items() if lid in seen},
        default_size_m=0.18,
        camera_stamps_ns=full.frame_stamps_ns.tolist(),
    )
    assert problem.n_frames == full.n_frames
    solution = solve(problem)
    frames = solution.sigma_frames.tolist()
    assert frames[0] == 0
    assert frames[-1] == problem.n_frames - 1
    assert 79 in frames or 80 in frames  # the middle of the stretch without codes
    middle = frames.index(79 if 79 in frames else 80)
    sigma = solution.frame_position_sigma_m
    assert np.all(np.isfinite(sigma))
    seeing = [k for k, f in enumerate(frames) if not 60 <= f < 100]
    assert sigma[middle] > 1.5 * float(np.median(sigma[seeing]))
    error = np.linalg.norm(solution.T_map_base[:, :3, 3] - truth.T_map_base[:, :3, 3], axis=1)
    assert error[frames[middle]] < 3 * sigma[middle]
    held = solve(problem, SolveSettings(frame_sigmas=False))
    assert held.sigma_frames.size == 0
    assert held.frame_position_sigma_m.size == 0


def test_the_default_solve_ends_near_the_optimum_without_odometry() -> None:
    # before 2026-12-22 (tight corner geometry only) LM stopped 3.0 mm from the optimum here,
    # still crawling; on TagSLAM's test_10 14.7 mm median off TagSLAM's trajectory, 6.8 mm
    # converged (435 iterations at a 1e-9 tolerance; 43 with the loose start)
    problem, _ = synthetic_session(200, seed=21, sigma_px=0.5, odometry=False)
    initial = initialize(problem)
    reference = solve(
        problem,
        SolveSettings(
            marginals=False,
            loose_corner_sigma_m=None,
            relative_error_tol=1e-12,
            max_iterations=2000,
        ),
        initial,
    )
    solution = solve(problem, SolveSettings(marginals=False), initial)
    err = np.linalg.norm(solution.T_map_base[:, :3, 3] - reference.T_map_base[:, :3, 3], axis=1)
    assert np.max(err) < 0.001, np.max(err)


_ISOLATED_ORDERING = """
import gtsam
import numpy as np
from qrgraph.graph.build import build_graph
from qrgraph.graph.init import initialize
from qrgraph.graph.solve import SolveSettings, elimination_ordering
from tests.synthetic import synthetic_session

problem, _ = synthetic_session(40, seed=3, sigma_px=0.5)
settings = SolveSettings()
built = build_graph(problem, initialize(problem), settings.graph)
alone = gtsam.symbol("e", 7)  # held by its prior only, as a mount no detection uses
built.values.insert(alone, gtsam.Pose3())
built.graph.push_back(
    gtsam.PriorFactorPose3(alone, gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 0.01))
)
ordering = elimination_ordering(problem, built, settings)
keys = [ordering.at(n) for n in range(ordering.size())]
assert sorted(keys) == sorted(built.graph.keyVector()), "every variable is ordered once"
print(keys.index(alone))
"""


def test_a_variable_held_by_its_prior_alone_is_ordered_without_crashing() -> None:
    # GTSAM's METIS ordering crashes the process on a graph with an isolated variable, as a
    # refined camera mount that no detection uses (TagSLAM test_4 with --refine-extrinsics).
    import subprocess  # noqa: PLC0415
    import sys  # noqa: PLC0415
    from pathlib import Path  # noqa: PLC0415

    done = subprocess.run(
        [sys.executable, "-c", _ISOLATED_ORDERING],
        capture_output=True,
        text=True,
        check=False,
        cwd=Path(__file__).parents[2],
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "0"  # eliminated first: it links nothing
