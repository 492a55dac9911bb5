"""The rigid motion of the whole solution that only the priors hold."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from qrgraph.geometry import make_T, rot_z
from qrgraph.graph.init import initialize
from qrgraph.graph.solve import SolveSettings, solve
from tests.synthetic import synthetic_session


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


def test_the_whole_map_is_turned_to_a_weak_orientation_prior() -> None:
    # before 2026-12-22 LM left the map where initialization grew it: on test_14 (one map tag,
    # orientation sigma 0.1 rad) 3.9 degrees off that tag's stated orientation, decimetres at
    # 10 m; here the map starts turned 5 degrees about the tag, consistent with every view
    problem, truth = synthetic_session(
        120, seed=5, sigma_px=0.5, odometry=False, known_pose_ids=(0,)
    )
    lid = "0"
    prior = problem.priors[lid]
    problem = replace(
        problem,
        priors={
            **problem.priors,
            lid: replace(prior, pose_sigmas=np.array([0.1] * 3 + [1e-3] * 3)),
        },
    )
    j = problem.landmark_ids.index(lid)
    initial = initialize(problem)
    c = truth.T_map_landmark[int(lid)][:3, 3]
    G = make_T(np.eye(3), c) @ make_T(rot_z(np.radians(5)), [0, 0, 0]) @ make_T(np.eye(3), -c)
    turned = replace(
        initial,
        T_map_base=G @ truth.T_map_base,
        T_map_landmark=np.stack([G @ truth.T_map_landmark[int(x)] for x in problem.landmark_ids]),
    )
    untouched = replace(
        initial,
        T_map_base=truth.T_map_base,
        T_map_landmark=np.stack([truth.T_map_landmark[int(x)] for x in problem.landmark_ids]),
    )
    settings = SolveSettings(marginals=False)
    solution = solve(problem, settings, turned)
    reference = solve(problem, settings, untouched)  # the same optimum, started in the gauge
    assert _angle_deg(solution.T_map_landmark[j][:3, :3], prior.T_map_landmark[:3, :3]) < 0.05
    err = np.linalg.norm(solution.T_map_base[:, :3, 3] - reference.T_map_base[:, :3, 3], axis=1)
    assert np.max(err) < 0.005, np.max(err)  # LM stops within millimetres of the optimum
