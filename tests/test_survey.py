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
from qrgraph.cli import main
from qrgraph.io.mapfile import load_map

MOVED = "LM-4"
"""A text label on the north wall: its views alone place it."""
MOVE_M = (0.30, 0.0, 0.0)


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """The demo room at seeds 1 and 2; the second slower, an hour later, LM-4 moved 30 cm."""
    root = tmp_path_factory.mktemp("survey")
    assert main(["simulate", "--out", str(root / "a"), "--seed", "1"]) == 0
    second = ["simulate", "--out", str(root / "b"), "--seed", "2", "--speed-m-s", "0.4"]
    second += ["--start-s", "3600", "--move-label", MOVED, *map(str, MOVE_M)]
    assert main(second) == 0
    return [root / "a" / "session.mcap", root / "b" / "session.mcap"]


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
def test_the_command_writes_the_site_map(sessions: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "site"
    args = ["survey", *map(str, sessions), "--out", str(out), "--workers", "2", "--quiet"]
    assert main(args) == 0
    assert len(load_map(out / "landmarks.json").landmarks) == 8


@pytest.mark.slow
def test_ray_gives_the_local_results(sessions: list[Path], reduced: SurveyResult) -> None:
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install qrgraph[ray])")
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        found = survey(sessions, executor=RayExecutor())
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
