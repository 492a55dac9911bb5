"""Wrong poses the solve cannot leave by itself: mirrored planar poses, weak gauges."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from qrgraph.geometry import invert_T, landmark_corners, make_T, project_points, rot_x, rot_y, rot_z
from qrgraph.graph.camera import normalized_points
from qrgraph.graph.init import initialize
from qrgraph.graph.ippe import ippe_hypotheses
from qrgraph.graph.observations import CameraModel, LandmarkPrior, make_problem
from qrgraph.graph.solve import SolveSettings, solve
from qrgraph.types import Detection, of_kind
from tests.synthetic import START_NS, synthetic_calibration, synthetic_session


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


def _ambiguous_frame_problem():  # type: ignore[no-untyped-def]
    """Five frames 2 cm apart; a near oblique code A and a far head-on code C, both known.

    Frame 2 sees only C, with corners 70 % of the way to C's mirrored planar pose: that pose
    fits them better, by less than the noise, and puts the camera far from its neighbours.
    """
    cal = synthetic_calibration(D=(0.0, 0.0, 0.0, 0.0, 0.0))
    size = 0.16
    T_map_lm = {
        "A": make_T(rot_x(np.pi) @ rot_y(np.radians(40)), [-0.6, 0.0, 1.5]),
        "C": make_T(rot_x(np.pi) @ rot_y(np.radians(4)), [0.3, 0.05, 4.0]),
    }
    T_map_cam = np.stack([make_T(np.eye(3), [0.02 * i, 0.0, 0.0]) for i in range(5)])

    def corners(i: int, lid: str) -> np.ndarray:
        T_cam_lm = invert_T(T_map_cam[i]) @ T_map_lm[lid]
        p_cam = landmark_corners(size) @ T_cam_lm[:3, :3].T + T_cam_lm[:3, 3]
        return project_points(p_cam, cal.K, cal.distortion_model, cal.D)

    true_uv = corners(2, "C")
    hyps, _ = ippe_hypotheses(normalized_points(cal, true_uv), size)
    T_flip = hyps[1]
    p_flip = landmark_corners(size) @ T_flip[:3, :3].T + T_flip[:3, 3]
    flip_uv = project_points(p_flip, cal.K, cal.distortion_model, cal.D)
    assert 0.05 < np.max(np.abs(flip_uv - true_uv)) < 1.0  # both poses fit within a pixel
    dets = [
        Detection(
            stamp_ns=START_NS + i * 100_000_000,
            camera="camera",
            family="apriltag",
            landmark_id=lid,
            corners_px=corners(i, lid) if i != 2 else true_uv + 0.7 * (flip_uv - true_uv),
            sigma_px=1.0,
        )
        for i in range(5)
        for lid in (("A", "C") if i != 2 else ("C",))
    ]
    priors = {
        lid: LandmarkPrior(
            landmark_id=lid,
            source="map",
            size_m=size,
            T_map_landmark=T,
            pose_sigmas=np.full(6, 1e-6),
        )
        for lid, T in T_map_lm.items()
    }
    camera = CameraModel(name="camera", calibration=cal, T_base_cam=np.eye(4))
    return make_problem(dets, {"camera": camera}, priors=priors), T_map_cam


def test_a_frame_whose_only_view_is_ambiguous_ends_near_its_neighbours() -> None:
    # before 2026-12-22 it kept the mirrored pose that fitted the noise better: 1.08 m off
    # here; 6 m off TagSLAM on test_10 (frame 1569, one 80 px code at 3.4 m), 4.5 m on test_14
    problem, T_map_cam = _ambiguous_frame_problem()
    initial = initialize(problem)
    assert np.linalg.norm(initial.T_map_base[2, :3, 3] - T_map_cam[2, :3, 3]) > 0.5
    solution = solve(problem, SolveSettings(marginals=False), initial)
    err = np.linalg.norm(solution.T_map_base[:, :3, 3] - T_map_cam[:, :3, 3], axis=1)
    assert np.all(err < 0.1), err


def test_a_landmark_and_a_frame_started_wrong_are_placed_again_not_their_views_dropped() -> None:
    # before 2026-12-22 LM stayed where it started and the outlier test dropped the good views:
    # on test_10 two of a frame's three views, the frame 3.6 m off; on test_14 tags 86, 91 and
    # 92 ended 77-100 degrees off
    problem, truth = synthetic_session(120, seed=5, sigma_px=0.5, odometry=False)
    initial = initialize(problem)
    counts = np.bincount(problem.det_landmark, minlength=problem.n_landmarks)
    j = next(
        int(j)
        for j in np.argsort(-counts)
        if problem.landmark_ids[j] not in problem.priors
        or problem.priors[problem.landmark_ids[j]].T_map_landmark is None
    )
    views_per_frame = np.bincount(problem.det_frame, minlength=problem.n_frames)
    i = int(np.flatnonzero(views_per_frame >= 3)[0])
    T_l = initial.T_map_landmark.copy()
    T_l[j] = T_l[j] @ make_T(rot_x(np.radians(100)), [0.0, 0.0, 0.0])
    T_b = initial.T_map_base.copy()
    T_b[i] = T_b[i] @ make_T(rot_z(np.radians(150)), [0.5, 0.3, 0.0])
    solution = solve(
        problem,
        SolveSettings(marginals=False),
        replace(initial, T_map_landmark=T_l, T_map_base=T_b),
    )
    lid = problem.landmark_ids[j]
    assert (
        _angle_deg(solution.T_map_landmark[j][:3, :3], truth.T_map_landmark[int(lid)][:3, :3]) < 2
    )
    assert np.linalg.norm(solution.T_map_base[i, :3, 3] - truth.T_map_base[i, :3, 3]) < 0.05
    assert not solution.rejected
    assert of_kind(solution.findings, "poses_repaired")


def test_a_repair_whose_outliers_would_cut_the_session_apart_is_not_kept() -> None:
    # a ring of 36 codes grown from one known tag without odometry: initialization ends
    # 0.77 m median off (some codes 60-90 degrees off), the repaired solve still leaves views
    # that, dropped, cut a group of frames off; before 2026-12-22 (second change) that was a
    # GraphError, now the solve's own result stands (as bad as before the repair: an open case)
    problem, _ = synthetic_session(120, seed=5, sigma_px=0.5, odometry=False, known_pose_ids=(0,))
    solution = solve(problem, SolveSettings(marginals=False))
    assert solution.T_map_base.shape == (problem.n_frames, 4, 4)


def test_the_repair_judges_views_in_the_outlier_tests_pixels() -> None:
    # before 2026-12-22 (third change) it judged them in undistorted pixels, which grow towards
    # a fisheye's rim: on TagSLAM's test_6 it re-initialized 33 landmarks and 478 frames that
    # explained no more views, for 15 more LM iterations
    from qrgraph.graph.growth import GrowthState  # noqa: PLC0415
    from qrgraph.graph.repair import _view_errors  # noqa: PLC0415
    from qrgraph.graph.solve import reprojection_rms  # noqa: PLC0415

    cal = replace(
        synthetic_calibration("equidistant", (0.3, 0.1, 0.05, 0.02)),
        K=np.array([[300.0, 0.0, 481.5], [0.0, 300.0, 268.2], [0.0, 0.0, 1.0]]),
    )
    problem, truth = synthetic_session(60, seed=3, sigma_px=0.5, odometry=False, calibration=cal)
    T_l = np.stack([truth.T_map_landmark[int(lid)] for lid in problem.landmark_ids])
    sizes = np.array([truth.size_m[int(lid)] for lid in problem.landmark_ids])
    active = np.ones(len(problem.detections), dtype=bool)
    expected = reprojection_rms(problem, truth.T_map_base, T_l, sizes, active)
    st = GrowthState(problem, sizes)
    dets = np.arange(len(problem.detections))
    T_map_cam = truth.T_map_base[problem.det_frame] @ st.T_base_cam_det
    rms, _ = _view_errors(st, dets, T_map_cam[None], T_l[problem.det_landmark][None])
    np.testing.assert_allclose(rms[0], expected, rtol=1e-6, atol=1e-9)
