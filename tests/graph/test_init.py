"""IPPE_SQUARE hypotheses and the initialization that resolves their ambiguity."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from qrgraph.geometry import invert_T, landmark_corners, make_T, rot_x, rot_y, rot_z
from qrgraph.graph.init import initialize
from qrgraph.graph.ippe import fit_square, ippe_hypotheses, triangulate
from qrgraph.graph.observations import OdometryNoise, odometry_edges
from qrgraph.graph.solve import solve
from tests.synthetic import synthetic_session


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


def test_both_ippe_hypotheses_are_kept_and_one_is_the_truth() -> None:
    T_cam_landmark = make_T(rot_y(np.radians(40)) @ rot_x(np.radians(170)), [0.1, -0.05, 1.5])
    p_cam = landmark_corners(0.2) @ T_cam_landmark[:3, :3].T + T_cam_landmark[:3, 3]
    xy = p_cam[:, :2] / p_cam[:, 2:3]
    hyps, errs = ippe_hypotheses(xy, 0.2)
    assert hyps.shape == (2, 4, 4)
    assert errs[0] < 1e-9
    assert _angle_deg(hyps[0][:3, :3], T_cam_landmark[:3, :3]) < 1e-4
    assert _angle_deg(hyps[1][:3, :3], T_cam_landmark[:3, :3]) > 5.0  # the mirrored pose


def test_initialization_resolves_flips_by_multi_view_consistency() -> None:
    problem, truth = synthetic_session(300, seed=21, sigma_px=1.0)
    initial = initialize(problem)
    assert initial.ambiguous > 0  # some single views are ambiguous at 1 px
    for j, lid in enumerate(problem.landmark_ids):
        R = initial.T_map_landmark[j][:3, :3]
        assert _angle_deg(R, truth.T_map_landmark[int(lid)][:3, :3]) < 20.0, lid
    err = np.linalg.norm(initial.T_map_base[:, :3, 3] - truth.T_map_base[:, :3, 3], axis=1)
    assert np.median(err) < 0.05


def test_odometry_that_slips_mid_chunk_does_not_misplace_the_frames_after_it() -> None:
    """A 25 deg, 36 cm jump in the odometry at frame 150 (a wheel slip): the chunk holding it
    cannot be aligned as one piece, so it is split, and both halves land in place."""
    problem, truth = synthetic_session(300, seed=21, sigma_px=0.5)
    assert problem.T_odom_base is not None
    T_odom_base = problem.T_odom_base.copy()
    slip = make_T(rot_z(np.radians(25.0)), [0.3, -0.2, 0.0])
    T_odom_base[150:] = T_odom_base[149] @ slip @ invert_T(T_odom_base[149]) @ T_odom_base[150:]
    slipped = replace(
        problem,
        T_odom_base=T_odom_base,
        odometry=odometry_edges(T_odom_base, OdometryNoise()),
    )
    initial = initialize(slipped)
    err = np.linalg.norm(initial.T_map_base[:, :3, 3] - truth.T_map_base[:, :3, 3], axis=1)
    assert np.percentile(err, 90) < 0.1


def test_a_ring_grown_from_one_code_without_odometry_does_not_drift() -> None:
    """36 codes on a ring, one of known pose, no odometry: each wave of frames and codes is
    placed from the last, so without a bundle adjustment after each wave the single-view
    rotations compound around the loop (0.77 m median, codes 60-90 deg off; the solve then
    stops at its iteration limit 0.35 m off)."""
    problem, truth = synthetic_session(120, seed=5, odometry=False, known_pose_ids=(0,))
    initial = initialize(problem)
    err = np.linalg.norm(initial.T_map_base[:, :3, 3] - truth.T_map_base[:, :3, 3], axis=1)
    assert np.median(err) < 0.15
    for j, lid in enumerate(problem.landmark_ids):
        R = initial.T_map_landmark[j][:3, :3]
        assert _angle_deg(R, truth.T_map_landmark[int(lid)][:3, :3]) < 15.0, lid
    solution = solve(problem, initial=initial)
    err = np.linalg.norm(solution.T_map_base[:, :3, 3] - truth.T_map_base[:, :3, 3], axis=1)
    assert np.median(err) < 0.05
    assert solution.iterations < 50


def test_triangulate_and_fit_square_recover_a_landmark_and_its_size() -> None:
    T_map_landmark = make_T(rot_x(0.3), [1.0, 2.0, 0.5])
    corners = landmark_corners(0.23) @ T_map_landmark[:3, :3].T + T_map_landmark[:3, 3]
    cams = [make_T(np.eye(3), [1.0 + dx, 2.0, -2.0]) for dx in (-0.5, 0.0, 0.6)]
    T_map_cam = np.stack(cams)
    fitted = []
    for c in corners:
        xy = np.stack([(invert_T(T) @ np.append(c, 1))[:3] for T in cams])
        point, eig = triangulate(T_map_cam, xy[:, :2] / xy[:, 2:3])
        assert eig > 0.01
        fitted.append(point)
    T, size = fit_square(np.stack(fitted), None)
    np.testing.assert_allclose(T, T_map_landmark, atol=1e-9)
    assert abs(size - 0.23) < 1e-9


def test_vectorized_ippe_square_matches_opencv() -> None:
    """``ippe_square`` gives OpenCV's two IPPE_SQUARE poses and errors for many views at once."""
    import cv2  # noqa: PLC0415

    from qrgraph.graph.camera import normalized_points  # noqa: PLC0415
    from qrgraph.graph.ippe import ippe_square  # noqa: PLC0415

    problem, _ = synthetic_session(150, seed=3, sigma_px=1.0)
    cal = problem.cameras["camera"].calibration
    xy = normalized_points(cal, np.concatenate([d.corners_px for d in problem.detections]))
    xy = xy.reshape(-1, 4, 2)
    sizes = np.linspace(0.1, 0.3, len(xy))
    T, err = ippe_square(xy, sizes)
    for n in range(len(xy)):
        _, rvecs, tvecs, errors = cv2.solvePnPGeneric(
            landmark_corners(float(sizes[n])),
            xy[n].reshape(4, 1, 2),
            np.eye(3),
            None,
            flags=cv2.SOLVEPNP_IPPE_SQUARE,
        )
        for h in range(2):
            R, _ = cv2.Rodrigues(rvecs[h])
            np.testing.assert_allclose(T[n, h], make_T(R, tvecs[h].ravel()), atol=1e-6)
        np.testing.assert_allclose(err[n], np.ravel(errors), rtol=1e-6, atol=1e-12)
    degenerate, bad_err = ippe_square(np.zeros((1, 4, 2)), np.array([0.2]))
    assert np.all(np.isnan(degenerate))
    assert np.all(np.isinf(bad_err))
