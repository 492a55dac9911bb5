"""A session that knows no landmark position, placed in the site through the labels it shares.

Session ``c`` is the demo room with every label that states its position taken down: it sees
only the text labels LM-4 and LM-6, so its refine is in a local frame anchored on one of them.
Session ``a`` (the survey tests' first) saw those labels and the others.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import qrgraph
from qrgraph.api.survey import (
    LocalExecutor,
    SurveyError,
    SurveyOptions,
    SurveyResult,
    place_sessions,
    solve_site,
    survey,
)
from qrgraph.cli import main
from qrgraph.geometry import make_T, rot_z
from qrgraph.graph.fuse import frame_from_shared
from qrgraph.io.mapfile import load_map

REMOVED = ("1", "2", "3", "5", "7", "8")
"""Every label whose payload states a position."""
SHARED = ("LM-4", "LM-6")


@pytest.fixture(scope="module")
def sessions(survey_sessions: list[Path], tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    root = tmp_path_factory.mktemp("local")
    args = ["simulate", "--out", str(root / "c"), "--seed", "3", "--start-s", "7200"]
    for label in REMOVED:
        args += ["--remove-label", label]
    assert main(args) == 0
    return [survey_sessions[0], root / "c" / "session.mcap"]


@pytest.fixture(scope="module")
def exact(sessions: list[Path]) -> SurveyResult:
    return survey(sessions, options=SurveyOptions(mode="exact"), executor=LocalExecutor(2))


@pytest.fixture(scope="module")
def reduced(exact: SurveyResult) -> SurveyResult:
    return solve_site(exact.sessions, SurveyOptions())


@pytest.mark.slow
@pytest.mark.parametrize("which", ["reduced", "exact"])
def test_the_session_of_a_local_frame_is_placed_through_the_labels_it_shares(
    which: str, reduced: SurveyResult, exact: SurveyResult, sessions: list[Path]
) -> None:
    result = reduced if which == "reduced" else exact
    a, c = result.sessions
    assert a.gaussian.anchor is None
    assert c.gaussian.anchor in SHARED
    assert sorted(c.placed_through) == list(SHARED)
    entry = result.to_json()["sessions"][1]["local_frame"]
    assert entry["anchor"] == c.gaussian.anchor
    assert np.allclose(entry["T_map_local"], c.T_map_local)
    placed = [f for f in result.findings if f.kind == "session_placed"]
    assert [(f.subject, f.severity) for f in placed] == [("c", "info")]
    # Placed with no alignment, its trajectory is as near the truth as its own shape allows:
    # its local solve aligned to the truth at best (SE(3)) is what the placement cannot beat.
    truth = sessions[1].parent / "truth" / "trajectory.tum"
    placed_ate = qrgraph.evaluate(c.trajectory, truth).trajectory
    shape_ate = qrgraph.evaluate(c.trajectory, truth, align="se3").trajectory
    assert placed_ate is not None
    assert shape_ate is not None
    assert placed_ate.ate_m.rmse <= 2 * shape_ate.ate_m.rmse


@pytest.mark.slow
def test_the_site_map_keeps_its_accuracy_and_both_modes_agree(
    reduced: SurveyResult, exact: SurveyResult, sessions: list[Path]
) -> None:
    truth = {
        lm.landmark_id: lm.position_m
        for lm in load_map(sessions[0].parent / "truth" / "landmarks.json").landmarks
    }
    assert [lm.landmark_id for lm in reduced.landmarks] == [
        lm.landmark_id for lm in exact.landmarks
    ]
    for a, b in zip(reduced.landmarks, exact.landmarks, strict=True):
        p_map = truth[a.landmark_id]
        assert p_map is not None
        assert np.linalg.norm(a.T_map_landmark[:3, 3] - p_map) < 0.01
        off = float(np.linalg.norm(a.T_map_landmark[:3, 3] - b.T_map_landmark[:3, 3]))
        assert off <= max(a.position_sigma_m, b.position_sigma_m)


@pytest.mark.slow
def test_the_labels_taken_down_are_flagged_missing(reduced: SurveyResult) -> None:
    missing = [f for f in reduced.findings if f.kind == "missing"]
    assert sorted(f.subject for f in missing) == list(REMOVED)
    assert all(f.data["not_seen_by"] == ["c"] for f in missing)
    assert all(f.data["last_seen_session"] == "a" for f in missing)
    flagged = {lm.landmark_id for lm in reduced.landmarks if "missing" in lm.flags}
    assert flagged == set(REMOVED)
    assert not [f for f in reduced.findings if f.kind in ("new", "moved_between_sessions")]


@pytest.mark.slow
def test_a_session_sharing_no_label_with_the_map_is_refused_by_name(
    exact: SurveyResult,
) -> None:
    a, c = exact.sessions
    with pytest.raises(SurveyError, match=r"no session knows a landmark position.*'c'"):
        place_sessions([c])
    alone = replace(c, gaussian=replace(c.gaussian, landmark_ids=("X-4", "X-6")))
    with pytest.raises(SurveyError, match=r"cannot place 1 session.*session 'c' \(anchored on"):
        place_sessions([a, alone])


def test_a_local_frame_is_recovered_from_shared_landmarks_and_a_moved_one_left_out() -> None:
    rng = np.random.default_rng(7)
    T_map_local = make_T(rot_z(0.7), [2.0, -1.0, 0.3])
    T_local = [
        make_T(rot_z(a), p)
        for a, p in zip(rng.uniform(-3, 3, 5), rng.uniform(-3, 3, (5, 3)), strict=True)
    ]
    T_map = [T_map_local @ T for T in T_local]
    for n in (1, 2, 5):  # one landmark's pose, two landmarks' rotations, five positions
        found, used = frame_from_shared(T_local[:n], T_map[:n])
        np.testing.assert_allclose(found, T_map_local, atol=1e-9)
        assert used == tuple(range(n))
    T_map[2] = T_map[2].copy()
    T_map[2][:3, 3] += [0.3, 0.0, 0.0]  # moved since
    found, used = frame_from_shared(T_local, T_map)
    np.testing.assert_allclose(found, T_map_local, atol=1e-9)
    assert used == (0, 1, 3, 4)
