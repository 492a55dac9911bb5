"""Failure cases: each gives a clear GraphError or a reported warning."""

from __future__ import annotations

import re
from dataclasses import replace
from typing import TYPE_CHECKING

import gtsam
import numpy as np
import pytest

from qrgraph.errors import GraphError
from qrgraph.graph.observability import (
    LANDMARK_IN_TWO_PLACES,
    UNANCHORED_GROUPS,
    diagnose,
    split_landmarks,
    without_unanchored,
)
from qrgraph.graph.observations import LandmarkPrior, make_problem
from qrgraph.graph.solve import SolveSettings, is_singular, singular_variable, solve
from qrgraph.types import of_kind
from tests.synthetic import synthetic_session

if TYPE_CHECKING:
    from qrgraph.graph.observations import Problem
    from qrgraph.types import Detection


def _far_copies(problem: Problem) -> list[Detection]:
    """The first 12 detections again, 1000 s later, of landmarks named ``far-...``."""
    return [
        replace(d, stamp_ns=d.stamp_ns + 10**12, landmark_id=f"far-{d.landmark_id}")
        for d in problem.detections[:12]
    ]


def test_disconnected_session_names_the_floating_group() -> None:
    problem, _ = synthetic_session(40, seed=1, odometry=False)
    far = _far_copies(problem)
    broken = make_problem(
        [*problem.detections, *far], problem.cameras, priors=problem.priors, default_size_m=0.18
    )
    with pytest.raises(GraphError, match=r"disconnected: 2 groups .* landmarks \['far-"):
        solve(broken)


def test_groups_nothing_anchors_are_left_out_named_and_the_rest_solved() -> None:
    problem, _ = synthetic_session(40, seed=1, odometry=False)
    early = [  # 1000 s before the session: the kept frames' indices move
        replace(d, stamp_ns=d.stamp_ns - 10**12, landmark_id=f"far-{d.landmark_id}")
        for d in problem.detections[:12]
    ]
    broken = make_problem(
        [*early, *problem.detections],
        problem.cameras,
        priors=problem.priors,
        default_size_m=0.18,
        findings=problem.findings,
    )
    kept = without_unanchored(broken)
    (group,) = kept.unanchored
    far_frames = sorted({d.stamp_ns for d in early})
    assert group.frames == len(far_frames)
    assert group.detections == len(early)
    assert set(group.landmarks) == {d.landmark_id for d in early}
    assert (group.first_stamp_ns, group.last_stamp_ns) == (far_frames[0], far_frames[-1])
    assert kept.n_frames == problem.n_frames
    assert kept.landmark_ids == problem.landmark_ids
    np.testing.assert_array_equal(kept.frame_stamps_ns, problem.frame_stamps_ns)
    np.testing.assert_array_equal(kept.det_frame, problem.det_frame)
    np.testing.assert_array_equal(kept.det_landmark, problem.det_landmark)
    (found,) = of_kind(kept.findings, UNANCHORED_GROUPS)
    assert (found.severity, found.data["groups"], found.data["frames"]) == (
        "warning",
        1,
        len(far_frames),
    )
    assert "--map" in found.message
    settings = SolveSettings(marginals=False)
    ours, alone = solve(kept, settings), solve(problem, settings)
    np.testing.assert_allclose(ours.T_map_base, alone.T_map_base, atol=1e-9)
    # nothing anchored at all: left to diagnose (a local frame, or refused)
    unplaced = replace(broken, priors={})
    assert without_unanchored(unplaced) is unplaced


def test_a_group_without_scale_is_named_even_when_its_position_is_known() -> None:
    # before 2026-12-20 (second session) such a group was solved at its initial scale
    problem, _ = synthetic_session(40, seed=1, odometry=False)
    far = _far_copies(problem)
    placed = LandmarkPrior(
        landmark_id=far[0].landmark_id,
        source="map",
        position_m=np.zeros(3),
        position_sigmas_m=np.full(3, 0.01),
    )
    priors = {**problem.priors, placed.landmark_id: placed}
    split = make_problem([*problem.detections, *far], problem.cameras, priors=priors)
    with pytest.raises(
        GraphError,
        match=r"scale cannot be observed for landmarks \['far-.*'\] and the \d+ frames that"
        r" see them .* 1 of their positions is known",
    ):
        diagnose(split)
    sized = {**priors, placed.landmark_id: replace(placed, size_m=0.18)}
    diagnose(make_problem([*problem.detections, *far], problem.cameras, priors=sized))


@pytest.mark.slow
@pytest.mark.parametrize("known", [1, 36])
def test_positions_alone_fix_the_map_from_three_landmarks(known: int) -> None:
    # before 2026-12-20 (second session) a map of positions without orientations left the
    # solution in a local frame anchored on one landmark against them (3.3 m ATE here)
    problem, truth = synthetic_session(200, seed=1, known_pose_ids=())
    placed = {
        lid: LandmarkPrior(
            landmark_id=lid,
            source="map",
            size_m=problem.priors[lid].size_m if lid in problem.priors else None,
            position_m=truth.T_map_landmark[j][:3, 3],
            position_sigmas_m=np.full(3, 0.003),
        )
        for j, lid in enumerate(problem.landmark_ids[:known])
    }
    positions = replace(problem, priors={**problem.priors, **placed})
    if known < 3:
        with pytest.raises(GraphError, match=r"do not fix the map's orientation: .* 1 states a"):
            solve(positions)
        return
    solution = solve(positions)
    assert solution.anchor is None
    errors = np.linalg.norm(solution.T_map_base[:, :3, 3] - truth.T_map_base[:, :3, 3], axis=1)
    assert float(np.sqrt(np.mean(errors**2))) <= 0.01  # measured 3.5 mm


def test_two_labels_with_one_id_are_named_and_one_label_is_not() -> None:
    # Label '18', across the ring from label '0', reprinted with id '0'.
    problem, _ = synthetic_session(400, seed=1)
    assert split_landmarks(problem) == []
    j0, j18 = problem.landmark_ids.index("0"), problem.landmark_ids.index("18")
    twice = replace(
        problem, det_landmark=np.where(problem.det_landmark == j18, j0, problem.det_landmark)
    )
    (warning,) = split_landmarks(twice)
    assert (warning.kind, warning.subject) == (LANDMARK_IN_TWO_PLACES, "0")
    assert re.match(
        r"landmark '0' is seen in two places (5\.[0-9]|6\.[0-9]) m apart by the odometry: \d+ views"
        r" \(at t=\d+\.\d{3}\u2013\d+\.\d{3} s\) and \d+ views"
        r" \(at t=\d+\.\d{3}\u2013\d+\.\d{3} s\), with .* m driven between them: two labels"
        r" printed with one id\? Give one of them another id, or list '0' in the map's ignore_ids$",
        warning.message,
    )
    # seconds from the session start in the message, the raw stamps in the data
    start = int(problem.frame_stamps_ns[0])
    for first, last in warning.data["stamps_ns"]:  # type: ignore[attr-defined]
        assert f"t={(first - start) / 1e9:.3f}\u2013{(last - start) / 1e9:.3f} s" in warning.message
        assert int(problem.frame_stamps_ns[0]) <= first <= last <= int(problem.frame_stamps_ns[-1])


def test_unobservable_scale_says_what_to_add() -> None:
    problem, _ = synthetic_session(40, seed=2, odometry=False, known_pose_ids=())
    no_sizes = replace(problem, priors={})
    with pytest.raises(
        GraphError,
        match=r"scale cannot be observed: the sizes of all \d+ landmarks"
        r" are unknown, there is no odometry .* add the size of one landmark",
    ):
        diagnose(no_sizes)


@pytest.mark.slow
def test_no_known_position_anchors_on_a_named_landmark() -> None:
    problem, truth = synthetic_session(120, seed=3, known_pose_ids=())
    solution = solve(problem, SolveSettings(marginals=False))
    assert solution.anchor is not None
    j = solution.landmark_ids.index(solution.anchor)
    np.testing.assert_allclose(solution.T_map_landmark[j], np.eye(4), atol=1e-3)
    assert "anchor" in solution.flags[j]
    (local,) = of_kind(solution.findings, "local_frame")
    assert local.subject == solution.anchor
    assert f"anchored on landmark {solution.anchor!r}" in local.message
    # Relative geometry is still right: distances between landmarks match the truth.
    ids = [int(lid) for lid in solution.landmark_ids]
    d_est = np.linalg.norm(
        solution.T_map_landmark[:, None, :3, 3] - solution.T_map_landmark[None, :, :3, 3], axis=2
    )
    d_true = np.linalg.norm(
        truth.T_map_landmark[ids][:, None, :3, 3] - truth.T_map_landmark[ids][None, :, :3, 3],
        axis=2,
    )
    assert np.max(np.abs(d_est - d_true)) < 0.02


def test_landmark_seen_once_is_reported_and_flagged() -> None:
    problem, _ = synthetic_session(60, seed=4)
    once = replace(
        problem.detections[5], landmark_id="lonely", stamp_ns=problem.detections[5].stamp_ns
    )
    dets = [*problem.detections[:5], once, *problem.detections[6:]]
    others = [
        d
        for d in problem.detections
        if d.stamp_ns == once.stamp_ns and d.landmark_id != problem.detections[5].landmark_id
    ]
    assert others, "the lonely code must share its frame with other codes"
    p2 = make_problem(
        dets, problem.cameras, priors=problem.priors, default_size_m=0.18, odometry=None
    )
    solution = solve(p2, SolveSettings(marginals=False))
    j = solution.landmark_ids.index("lonely")
    assert "seen_once" in solution.flags[j]
    assert [f.subject for f in of_kind(solution.findings, "seen_once")] == ["lonely"]


@pytest.mark.slow
def test_payload_position_25_cm_off_is_flagged_and_does_not_drag() -> None:
    problem, truth = synthetic_session(300, seed=5)
    lid = "4"  # an unknown-pose landmark
    T = truth.T_map_landmark[4]
    wrong = T[:3, 3] + np.array([0.25, 0.0, 0.0])
    priors = dict(problem.priors)
    priors[lid] = LandmarkPrior(
        landmark_id=lid,
        source="payload",
        size_m=float(truth.size_m[4]),
        position_m=wrong,
        position_sigmas_m=np.full(3, 0.02),
        robust=True,
    )
    solution = solve(replace(problem, priors=priors), SolveSettings(marginals=False))
    j = solution.landmark_ids.index(lid)
    assert "payload_conflict" in solution.flags[j]
    assert np.linalg.norm(solution.T_map_landmark[j][:3, 3] - T[:3, 3]) < 0.01
    assert [f.subject for f in of_kind(solution.findings, "payload_conflict")] == [lid]


def test_detections_of_unknown_cameras_are_rejected() -> None:
    problem, _ = synthetic_session(10, seed=6)
    with pytest.raises(GraphError, match=r"cameras \['camera'\] that have no calibration"):
        make_problem(problem.detections, {})


def test_singular_system_is_translated_into_the_landmark() -> None:
    """An unknown-size code seen from one frame has no depth: its marginals are singular."""
    problem, _ = synthetic_session(60, seed=4, odometry=False)
    once = replace(problem.detections[5], landmark_id="lonely")
    dets = [*problem.detections[:5], once, *problem.detections[6:]]
    p2 = make_problem(dets, problem.cameras, priors=problem.priors)
    solution = solve(p2)
    (singular,) = of_kind(solution.findings, "marginals_singular")
    assert singular.subject == "landmark 'lonely'"
    j = solution.landmark_ids.index("lonely")
    assert "seen_once" in solution.flags[j]


def test_gtsam_error_text_names_the_variable() -> None:
    problem, _ = synthetic_session(20, seed=1)
    err = RuntimeError(
        "\nIndeterminate linear system detected while working near variable\n"
        f"{gtsam.symbol('x', 3)} (Symbol: x3).\n"
    )
    assert is_singular(err)
    seconds = (int(problem.frame_stamps_ns[3]) - int(problem.frame_stamps_ns[0])) / 1e9
    assert singular_variable(problem, err) == f"the base pose of frame 3 (at t={seconds:.3f} s)"
    assert not is_singular(RuntimeError("something else"))
