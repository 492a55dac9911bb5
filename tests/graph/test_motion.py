"""The constant-velocity motion prior: its factors, the frames it links, and what it recovers.

The recovery tests use the committed demo recording (90 frames at 5 Hz of a robot driving a
loop, 15 of them without a code in view) with the truth corners plus 0.5 px noise as
detections, and cut or drop its odometry.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import gtsam
import numpy as np
import pytest

from qrgraph.api.session import (
    SessionInputs,
    camera_stamps,
    make_session_problem,
    open_session,
    read_session,
)
from qrgraph.errors import GraphError
from qrgraph.graph.build import build_graph
from qrgraph.graph.init import Initial
from qrgraph.graph.keys import V, X
from qrgraph.graph.motion import (
    MotionPrior,
    fill_uninitialized,
    frames_by_motion_only,
    motion_counts,
    motion_pairs,
)
from qrgraph.graph.observability import diagnose
from qrgraph.graph.observations import make_problem
from qrgraph.graph.solve import solve
from qrgraph.io.tum import read_tum
from qrgraph.sim.truth import load_truth
from qrgraph.types import of_kind
from tests.synthetic import synthetic_session

if TYPE_CHECKING:
    from qrgraph.api.session import SessionData
    from qrgraph.graph.observations import Problem
    from qrgraph.types import Trajectory

DEMO = Path(__file__).parents[2] / "recordings" / "demo"


def _twist_trajectory(n: int, dt_s: float, twist: np.ndarray) -> np.ndarray:
    """Poses (n, 4, 4) at constant body twist (rotation rad/s, then translation m/s)."""
    T = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, 0.1, -0.2), np.array([1.0, 2.0, 0.5]))
    poses = []
    for _ in range(n):
        poses.append(T.matrix())
        T = T.compose(gtsam.Pose3.Expmap(twist * dt_s))
    return np.stack(poses)


def _truth_initial(problem: Problem, T_map_base: np.ndarray, truth_T: np.ndarray) -> Initial:
    ids = [int(lid) for lid in problem.landmark_ids]
    return Initial(
        T_map_base=T_map_base,
        T_map_landmark=truth_T[ids],
        size_m=np.full(len(ids), 0.18),
    )


def test_a_constant_body_twist_costs_nothing_and_velocities_start_at_it() -> None:
    problem, truth = synthetic_session(12, seed=3, odometry=False)
    problem = replace(problem, motion_prior=MotionPrior())
    twist = np.array([0.1, -0.2, 0.5, 0.4, 0.05, 0.0])
    T = _twist_trajectory(problem.n_frames, 0.1, twist)  # the synthetic frames are 0.1 s apart
    built = build_graph(problem, _truth_initial(problem, T, truth.T_map_landmark))
    graph = built.graph
    motion = [
        k for k in range(graph.size()) if isinstance(graph.at(k), gtsam.WnoaMotionFactorPose3)
    ]
    assert len(motion) == problem.n_frames - 1  # no odometry: every consecutive pair
    for i in range(problem.n_frames):
        np.testing.assert_allclose(built.values.atVector(V(i)), twist, atol=1e-9)
    assert max(graph.at(k).error(built.values) for k in motion) < 1e-12
    # The twist is in the body frame: the same twist applied in map is not constant velocity.
    built.values.update(X(6), gtsam.Pose3.Expmap(twist * 0.1).compose(gtsam.Pose3(T[5])))
    assert graph.at(motion[5]).error(built.values) > 1.0


@pytest.mark.parametrize("scale", [0.5, 1.0, 3.0])
def test_the_motion_factor_jacobians_match_numerical_derivatives(scale: float) -> None:
    """GTSAM approximates the velocity row's derivative in the step by a series; at steps of
    0.1-0.5 rad and 0.1-0.3 m (0.2 s at up to 2.4 rad/s) it is within 1e-4 of the numerical
    one (measured: 1e-7 to 5e-5, relative)."""
    rng = np.random.default_rng(7)
    twist = np.array([0.2, -0.3, 0.8, 0.5, 0.1, 0.05]) * scale
    T0 = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, 0.1, -0.2), np.array([1.0, 2.0, 0.5]))
    values = gtsam.Values()
    values.insert(X(0), T0)
    values.insert(X(1), T0.compose(gtsam.Pose3.Expmap(twist * 0.2 + rng.normal(0, 0.02, 6))))
    values.insert(V(0), twist + rng.normal(0, 0.1, 6))
    values.insert(V(1), twist + rng.normal(0, 0.1, 6))
    factor = gtsam.WnoaMotionFactorPose3(
        gtsam.StateData(X(0), V(0), 0.0), gtsam.StateData(X(1), V(1), 0.2), MotionPrior().psd_diag()
    )
    linear = factor.linearize(values)
    keys = list(linear.keys())
    assert keys == [X(0), V(0), X(1), V(1)]
    A, _ = linear.jacobian()  # whitened, 12 x 24
    numerical = np.empty_like(A)
    eps = 1e-6
    for column in range(24):
        errors = []
        for sign in (1.0, -1.0):
            delta = gtsam.VectorValues()
            for n, key in enumerate(keys):
                step = np.zeros(6)
                if n == column // 6:
                    step[column % 6] = sign * eps
                delta.insert(key, step)
            errors.append(factor.whitenedError(values.retract(delta)))
        numerical[:, column] = (errors[0] - errors[1]) / (2 * eps)
    assert np.abs(A - numerical).max() <= 1e-4 * np.abs(numerical).max()


def test_the_prior_links_pairs_without_odometry_and_one_odometry_step_either_side() -> None:
    problem, _ = synthetic_session(20, seed=3)
    assert len(problem.odometry) == 19
    kept = tuple(e for e in problem.odometry if not 5 <= e.i < 9 and e.i != 15)
    cut = replace(problem, odometry=kept, motion_prior=MotionPrior())
    assert motion_pairs(cut).tolist() == [4, 5, 6, 7, 8, 9, 14, 15, 16]
    assert motion_pairs(replace(problem, motion_prior=MotionPrior())).size == 0
    assert motion_pairs(replace(cut, motion_prior=None)).size == 0
    assert motion_counts(cut) == {"motion_prior_edges": 9, "frames_by_motion_prior": 0}


def test_initialization_fills_frames_in_time_between_and_beyond_its_neighbours() -> None:
    problem, _ = synthetic_session(8, seed=3, odometry=False)
    problem = replace(problem, motion_prior=MotionPrior())
    twist = np.array([0.0, 0.0, 0.5, 0.3, 0.0, 0.0])
    T = _twist_trajectory(problem.n_frames, 0.1, twist)
    holes = T.copy()
    holes[[0, 3, 4, 7]] = np.nan
    filled = fill_uninitialized(problem, holes)
    # a planar arc: slerp and linear translation are within millimetres of it over 0.2 s
    np.testing.assert_allclose(filled[:, :3, 3], T[:, :3, 3], atol=2e-3)
    cos = [(np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2 for a, b in zip(filled, T, strict=True)]
    assert min(cos) > np.cos(1e-4)  # rotation about a fixed axis: slerp within 0.1 mrad
    assert np.isnan(fill_uninitialized(replace(problem, motion_prior=None), holes)[0, 0, 0])


def test_the_prior_reaches_a_second_from_a_view_and_bridges_no_longer_gap() -> None:
    problem, _ = synthetic_session(60, seed=1, odometry=False)
    last = int(problem.frame_stamps_ns[-1])
    blank = [last + k * 300_000_000 for k in (1, 2, 3, 4)]  # 0.3 to 1.2 s after the last view
    # a second visit, an hour later, to other codes that nothing else links to the first
    hour = 3600 * 10**9
    far = [
        replace(d, stamp_ns=d.stamp_ns + hour, landmark_id=str(int(d.landmark_id) + 100))
        for d in problem.detections[:20]
    ]
    rig = int(problem.frame_stamps_ns[10]) + 500_000  # a second camera 0.5 ms after a view
    linked = make_problem(
        [*problem.detections, *far],
        problem.cameras,
        priors=problem.priors,
        camera_stamps_ns=[*blank, rig],
        motion_prior=MotionPrior(),
    )
    far_frames = len({d.stamp_ns for d in far})
    assert linked.n_frames == problem.n_frames + far_frames + 3  # the rig shares frame 10
    assert set(blank[:3]) <= set(linked.frame_stamps_ns.tolist())
    assert blank[3] not in set(linked.frame_stamps_ns.tolist())
    (placed,) = of_kind(linked.findings, "frames_placed_by_motion_prior")
    assert (placed.severity, placed.data["frames"]) == ("info", 3)
    (beyond,) = of_kind(linked.findings, "frames_without_pose")
    assert (beyond.severity, beyond.data["frames"]) == ("warning", 1)
    assert "within 1.0 s (the motion prior's reach)" in beyond.message
    assert motion_counts(linked)["motion_prior_edges"] == linked.n_frames - 2  # not the hour
    with pytest.raises(GraphError, match="the session is disconnected: 2 groups"):
        diagnose(linked)


def test_motion_prior_noise_must_be_positive() -> None:
    with pytest.raises(GraphError, match="accel_psd_m2_s3 must be a positive number, found -1"):
        MotionPrior(accel_psd_m2_s3=-1.0)
    with pytest.raises(GraphError, match="angular_accel_psd_rad2_s3 must be a positive number"):
        MotionPrior(angular_accel_psd_rad2_s3=float("nan"))


@pytest.fixture(scope="module")
def demo() -> SessionData:
    """The demo recording with truth corners (0.5 px noise) and every camera frame's stamp."""
    recording, layout, tf = open_session(SessionInputs(recording_path=DEMO / "session.mcap"))
    detections = load_truth(DEMO).detections(sigma_px=0.5, seed=0)
    stamps = camera_stamps(recording, layout)
    return read_session(recording, layout, tf, detections, camera_stamps_ns=stamps)


def _between(odometry: Trajectory, first_ns: int, last_ns: int) -> Trajectory:
    keep = (odometry.stamps_ns >= first_ns) & (odometry.stamps_ns <= last_ns)
    return replace(
        odometry,
        stamps_ns=odometry.stamps_ns[keep],
        positions_xyz=odometry.positions_xyz[keep],
        orientations_quat_xyzw=odometry.orientations_quat_xyzw[keep],
        covariances=None if odometry.covariances is None else odometry.covariances[keep],
    )


def _errors_m(problem: Problem) -> tuple[np.ndarray, np.ndarray]:
    """Position errors (F,) of the solved frames against the truth, and which see a code."""
    solution = solve(problem)
    truth = read_tum(DEMO / "truth" / "trajectory.tum")
    T_true = truth.poses_at(problem.frame_stamps_ns)
    seen = np.zeros(problem.n_frames, dtype=bool)
    seen[problem.det_frame] = True
    return np.linalg.norm(T_true[:, :3, 3] - solution.T_map_base[:, :3, 3], axis=1), seen


def _rms(errors: np.ndarray) -> float:
    return float(np.sqrt(np.mean(errors**2)))


def test_frames_outside_the_odometry_span_get_poses_from_the_motion_prior(
    demo: SessionData,
) -> None:
    frames = np.array(sorted({t for ts in demo.camera_stamps_ns.values() for t in ts}))
    assert demo.odometry is not None
    session = replace(demo, odometry=_between(demo.odometry, int(frames[10]), int(frames[60])))
    blank = set(frames.tolist()) - {d.stamp_ns for d in demo.detections}
    outside = sorted(t for t in blank if not frames[10] <= t <= frames[60])
    assert len(outside) >= 5  # the demo's last frames and a gap after frame 60 see no code

    off, _ = make_session_problem(session, None)
    assert off.n_frames == frames.size - len(outside)
    (unposed,) = of_kind(off.findings, "frames_without_pose")
    assert unposed.data["frames"] == len(outside)
    errors_off, seen_off = _errors_m(off)

    on, _ = make_session_problem(session, None, motion_prior=MotionPrior())
    assert on.n_frames == frames.size
    (placed,) = of_kind(on.findings, "frames_placed_by_motion_prior")
    assert placed.data["frames"] == len(outside)
    assert not of_kind(on.findings, "frames_without_pose")
    only = frames_by_motion_only(on)
    assert on.frame_stamps_ns[only].tolist() == outside
    assert motion_counts(on)["frames_by_motion_prior"] == len(outside)
    errors_on, seen_on = _errors_m(on)
    # Measured: 37 mm RMS, 52 mm at most over 0.6-0.8 s without a view, at the loop's corners.
    assert float(np.max(errors_on[only])) <= 0.10
    # The frames outside the odometry that see codes get better too: 21 mm RMS, against 34 mm.
    assert _rms(errors_on[seen_on]) <= 0.03
    assert _rms(errors_on[seen_on]) < _rms(errors_off[seen_off])


def test_without_odometry_the_prior_carries_the_frames_between_views(demo: SessionData) -> None:
    session = replace(demo, odometry=None)
    off, _ = make_session_problem(session, None)
    on, _ = make_session_problem(session, None, motion_prior=MotionPrior())
    only = frames_by_motion_only(on)
    assert only.size == on.n_frames - off.n_frames > 0
    assert motion_counts(on)["motion_prior_edges"] == on.n_frames - 1
    # Without the prior the frames that see only codes '3' and 'LM-4' (sizes unknown) hold
    # no scale; solved anyway (before 2026-12-20, second session) the frames were 0.68 m RMS
    # off, some flipped.
    with pytest.raises(GraphError, match=r"scale cannot be observed for landmarks \['3', 'LM-4'\]"):
        _errors_m(off)
    errors_on, seen = _errors_m(on)
    # Measured: 51 mm RMS on the frames that see codes, 50 mm RMS and 106 mm at most on the 15
    # frames without a view.
    assert _rms(errors_on[seen]) <= 0.08
    assert float(np.max(errors_on[only])) <= 0.2
