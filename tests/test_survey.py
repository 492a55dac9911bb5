"""``qrgraph survey``: two rendered sessions of one room, one wall label moved 30 cm between."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import qrgraph
from qrgraph.api.survey import (
    LocalExecutor,
    RayExecutor,
    SurveyError,
    SurveyOptions,
    SurveyResult,
    import_ray,
    session_names,
    solve_site,
    survey,
)
from qrgraph.api.survey_tasks import detect_range
from qrgraph.cli import main
from qrgraph.detection.cache import CACHE_DIR_NAME
from qrgraph.io.digest import sha256_file
from qrgraph.io.mapfile import load_map
from tests.helpers import SURVEY_MOVE_M, SURVEY_MOVED
from tests.test_survey_tasks import BROKEN_RANGE_FAILED, broken_range, die_once

MOVED = SURVEY_MOVED
MOVE_M = SURVEY_MOVE_M


@pytest.fixture(scope="module")
def sessions(survey_sessions: list[Path]) -> list[Path]:
    """The demo room at seeds 1 and 2; the second slower, an hour later, LM-4 moved 30 cm."""
    return survey_sessions


@pytest.fixture(scope="module")
def exact(sessions: list[Path]) -> SurveyResult:
    return survey(sessions, options=SurveyOptions(mode="exact"), executor=LocalExecutor(2))


@pytest.fixture(scope="module")
def reduced(exact: SurveyResult) -> SurveyResult:
    return solve_site(exact.sessions, SurveyOptions())


@pytest.mark.slow
def test_the_moved_label_is_flagged_once_with_its_displacement(reduced: SurveyResult) -> None:
    moved = [f for f in reduced.findings if f.kind == "moved_between_sessions"]
    assert [f.subject for f in moved] == [MOVED]
    displacement = np.asarray(moved[0].data["displacement_m"])
    assert np.linalg.norm(displacement - MOVE_M) < 0.02
    assert moved[0].data["first_session"] == "b"
    places = [lm for lm in reduced.landmarks if lm.landmark_id == MOVED]
    assert [(lm.place, lm.current, lm.sessions) for lm in places] == [
        (0, False, ("a",)),
        (1, True, ("b",)),
    ]
    assert all(lm.place == 0 for lm in reduced.landmarks if lm.landmark_id != MOVED)


@pytest.mark.slow
def test_each_trajectory_is_within_1_cm_of_its_truth(
    reduced: SurveyResult, sessions: list[Path]
) -> None:
    for outcome, path in zip(reduced.sessions, sessions, strict=True):
        found = qrgraph.evaluate(outcome.trajectory, path.parent / "truth" / "trajectory.tum")
        assert found.trajectory is not None
        assert found.trajectory.ate_m.rmse <= 0.01


@pytest.mark.slow
def test_the_reduced_solve_agrees_with_the_exact_one(
    reduced: SurveyResult, exact: SurveyResult
) -> None:
    assert len(reduced.landmarks) == len(exact.landmarks) == 9
    for a, b in zip(reduced.landmarks, exact.landmarks, strict=True):
        assert (a.landmark_id, a.place) == (b.landmark_id, b.place)
        off = float(np.linalg.norm(a.T_map_landmark[:3, 3] - b.T_map_landmark[:3, 3]))
        assert off <= max(a.position_sigma_m, b.position_sigma_m)
        assert a.position_sigma_m == pytest.approx(b.position_sigma_m, rel=0.2)


@pytest.mark.slow
def test_the_site_map_is_near_the_truth(reduced: SurveyResult, sessions: list[Path]) -> None:
    truth_map = load_map(sessions[1].parent / "truth" / "landmarks.json")
    truth = {lm.landmark_id: lm.position_m for lm in truth_map.landmarks}
    for lm in reduced.site_map():
        p_map = truth[lm.landmark_id]
        assert p_map is not None
        assert np.linalg.norm(lm.T_map_landmark[:3, 3] - p_map) < 0.01


def _unknown_in_both(result: SurveyResult) -> list[str]:
    """The labels of no stated position that both sessions saw at one place."""
    return [
        lm.landmark_id
        for lm in result.landmarks
        if not lm.position_given and len(lm.sessions) == len(result.sessions)
    ]


def _errors_m(result: SurveyResult, truth: dict[str, np.ndarray], lid: str) -> tuple[float, ...]:
    """The site's error for ``lid``, then each session's own (single-session solve)."""
    site = next(lm for lm in result.landmarks if lm.landmark_id == lid)
    singles = [
        lm.T_map_landmark[:3, 3]
        for outcome in result.sessions
        for lm in outcome.landmarks
        if lm.landmark_id == lid
    ]
    return tuple(
        float(np.linalg.norm(p - truth[lid])) for p in [site.T_map_landmark[:3, 3], *singles]
    )


@pytest.fixture(scope="module")
def truth(sessions: list[Path]) -> dict[str, np.ndarray]:
    positions = {}
    for lm in load_map(sessions[0].parent / "truth" / "landmarks.json").landmarks:
        assert lm.position_m is not None
        positions[lm.landmark_id] = lm.position_m
    return positions


@pytest.mark.slow
@pytest.mark.parametrize("which", ["reduced", "exact"])
def test_the_unknown_landmarks_seen_in_both_sessions_are_held_tighter_and_near_the_truth(
    which: str, reduced: SurveyResult, exact: SurveyResult, truth: dict[str, np.ndarray]
) -> None:
    result = reduced if which == "reduced" else exact
    shared = _unknown_in_both(result)
    assert shared == ["LM-6"]  # LM-4 moved: one place per session
    for lid in shared:
        site = next(lm for lm in result.landmarks if lm.landmark_id == lid)
        sigmas = [
            lm.position_sigma_m
            for outcome in result.sessions
            for lm in outcome.landmarks
            if lm.landmark_id == lid
        ]
        assert all(s is not None and site.position_sigma_m < s for s in sigmas)
        site_error, *single = _errors_m(result, truth, lid)
        assert site_error <= 2 * site.position_sigma_m
        assert site_error <= max(single) + 0.5 * site.position_sigma_m


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="both sessions place LM-6 about 2 mm behind its wall (x -1.6 and -2.0 mm, the"
    " label's normal); seeds 3-5 alone give -0.7, -2.4 and -3.8 mm: an error the sessions"
    " share, which combining them cannot take out, so the site (2.0 mm reduced, 1.9 mm"
    " exact) is not nearer the truth than session a alone (1.6 mm)",
)
@pytest.mark.parametrize("which", ["reduced", "exact"])
def test_the_unknown_landmarks_seen_in_both_sessions_are_nearer_the_truth_than_either_alone(
    which: str, reduced: SurveyResult, exact: SurveyResult, truth: dict[str, np.ndarray]
) -> None:
    result = reduced if which == "reduced" else exact
    for lid in _unknown_in_both(result):
        site_error, *single = _errors_m(result, truth, lid)
        assert site_error <= min(single)


@pytest.mark.slow
def test_the_files_are_written(reduced: SurveyResult, tmp_path: Path) -> None:
    written = reduced.write(tmp_path)
    assert written[-1] == tmp_path / "survey.json"
    site = load_map(tmp_path / "landmarks.json")
    assert len(site.landmarks) == 8
    assert sorted(p.name for p in (tmp_path / "trajectories").iterdir()) == ["a.tum", "b.tum"]
    document = json.loads((tmp_path / "survey.json").read_text())
    assert [s["name"] for s in document["sessions"]] == ["a", "b"]
    assert document["sessions"][0]["fit_to_map"]["position_rms_m"] < 0.005
    kinds = [f["kind"] for f in document["findings"]]
    assert kinds.count("moved_between_sessions") == 1


@pytest.mark.slow
def test_the_command_writes_the_site_map_and_its_report(
    sessions: list[Path], tmp_path: Path
) -> None:
    out = tmp_path / "site"
    args = ["survey", *map(str, sessions), "--out", str(out), "--workers", "2", "--quiet"]
    assert main(args) == 0
    assert len(load_map(out / "landmarks.json").landmarks) == 8
    assert "LM-4" in (out / "report.html").read_text(encoding="utf-8")
    provenance = json.loads((out / "survey.json").read_text())["provenance"]
    assert provenance["command_line"] == ["qrgraph", *args]
    hashed = {f["name"]: f["sha256"] for f in provenance["input"]["files"]}
    assert hashed == {str(p): sha256_file(p) for p in sessions}
    # without the report, a run leaves none of an earlier one behind; the detections are
    # kept in the cache beside the outputs, as refine keeps them
    assert main([*args, "--force", "--no-report"]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        CACHE_DIR_NAME,
        "landmarks.json",
        "survey.json",
        "trajectories",
    ]


@pytest.mark.slow
def test_ray_gives_the_local_results(
    sessions: list[Path], reduced: SurveyResult, tmp_path: Path
) -> None:
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install qrgraph[ray])")
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        found = survey(sessions, executor=RayExecutor())
        # a task whose worker dies is retried; one that raises is named
        marker = str(tmp_path / "died")
        assert RayExecutor().map(die_once, [(marker, k) for k in range(3)]) == [0, 1, 4]
        assert Path(marker).exists()
        with pytest.raises(SurveyError, match=BROKEN_RANGE_FAILED):
            RayExecutor().map(detect_range, [broken_range(tmp_path)])
    finally:
        ray.shutdown()
    assert [lm.landmark_id for lm in found.landmarks] == [
        lm.landmark_id for lm in reduced.landmarks
    ]
    for a, b in zip(found.landmarks, reduced.landmarks, strict=True):
        np.testing.assert_allclose(a.T_map_landmark, b.T_map_landmark, atol=1e-9)


def test_without_ray_the_error_says_how_to_install_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(SurveyError, match=r"pip install qrgraph\[ray\]"):
        import_ray()
    with pytest.raises(SurveyError, match=r"pip install qrgraph\[ray\]"):
        RayExecutor().map(abs, [1])


def test_sessions_get_unique_names() -> None:
    paths = [Path("a/session.mcap"), Path("b/session.mcap"), Path("c/other.mcap")]
    assert session_names(paths) == ["a", "b", "other"]
    assert session_names([Path("a/x.mcap"), Path("a/x.mcap")]) == ["a_0", "a_1"]


def test_a_survey_needs_recordings(tmp_path: Path) -> None:
    with pytest.raises(SurveyError, match="at least one recording"):
        survey([])
    with pytest.raises(FileNotFoundError):
        survey([tmp_path / "missing.mcap"])
