"""``qrgraph survey --map``: what changed since an earlier survey.

The earlier survey is the survey tests' two sessions (``a`` and ``b``, LM-4 moved 30 cm
between them); its ``landmarks.json`` is the map. The later session is the demo room again
(seed 3, two hours on) with LM-4 where ``b`` saw it, the wall label LM-6 moved 30 cm along
its wall and label 7 taken down, surveyed alone against that map.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import qrgraph
from qrgraph.api.survey import LocalExecutor, survey
from qrgraph.api.survey_since import MovedTest, chi2_of, without_positions
from qrgraph.cli import main
from qrgraph.evaluation.report_common import RED
from qrgraph.evaluation.survey_report import attention
from qrgraph.io.mapfile import load_map
from qrgraph.types import LandmarkMap, MapLandmark
from tests.helpers import SURVEY_MOVE_M, SURVEY_MOVED

MOVED = "LM-6"
"""The text label on the west wall moved since the earlier survey; its views alone place it."""
MOVE_M = (0.0, -0.30, 0.0)
REMOVED = "7"


@pytest.fixture(scope="module")
def earlier(survey_sessions: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The earlier survey's ``landmarks.json``."""
    out = tmp_path_factory.mktemp("earlier")
    survey(survey_sessions, executor=LocalExecutor(2)).write(out)
    return out / "landmarks.json"


@pytest.fixture(scope="module")
def later(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("later")
    args = ["simulate", "--out", str(root / "c"), "--seed", "3", "--start-s", "7200"]
    args += ["--move-label", SURVEY_MOVED, *map(str, SURVEY_MOVE_M)]  # where b saw it
    args += ["--move-label", MOVED, *map(str, MOVE_M), "--remove-label", REMOVED]
    assert main(args) == 0
    return root / "c" / "session.mcap"


@pytest.fixture(scope="module")
def site(earlier: Path, later: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """``qrgraph survey LATER --map EARLIER``: its folder, ``survey.json`` and console."""
    out = tmp_path_factory.mktemp("since") / "site"
    args = ["survey", str(later), "--map", str(earlier), "--out", str(out), "--workers", "1"]
    console = io.StringIO()
    with contextlib.redirect_stdout(console):
        assert main(args) == 0
    document = json.loads((out / "survey.json").read_text())
    return {"out": out, "document": document, "console": console.getvalue()}


def _findings(site: dict[str, Any], kind: str) -> list[dict[str, Any]]:
    return [f for f in site["document"]["findings"] if f["kind"] == kind]


@pytest.mark.slow
def test_exactly_the_label_moved_since_the_map_is_flagged_with_its_displacement(
    site: dict[str, Any], later: Path
) -> None:
    moved = _findings(site, "moved_since_map")
    assert [f["subject"] for f in moved] == [MOVED]
    displacement = np.asarray(moved[0]["data"]["displacement_m"])
    assert np.linalg.norm(displacement - MOVE_M) < 0.02
    assert not _findings(site, "moved_between_sessions")
    statuses = {row["id"]: row["status"] for row in site["document"]["since_map"]["labels"]}
    assert statuses.pop(MOVED) == "moved_since_map"
    assert statuses.pop(REMOVED) == "missing"
    assert set(statuses.values()) == {"agrees"}  # LM-4 too, where the map has its last place
    # landmarks.json holds the new place, not one between it and the old
    truth = load_map(later.parent / "truth" / "landmarks.json").by_id()
    site_map = load_map(site["out"] / "landmarks.json")
    for lm in site_map.landmarks:
        p_true = truth[lm.landmark_id].position_m
        assert lm.position_m is not None
        assert p_true is not None
        assert np.linalg.norm(lm.position_m - p_true) < 0.01, lm.landmark_id
    flagged = [e["id"] for e in site["document"]["landmarks"] if "moved_since_map" in e["flags"]]
    assert flagged == [MOVED]


@pytest.mark.slow
def test_the_trajectory_is_within_1_cm_of_its_truth_without_alignment(
    site: dict[str, Any], later: Path
) -> None:
    found = qrgraph.evaluate(
        site["out"] / "trajectories" / "session.tum", later.parent / "truth" / "trajectory.tum"
    )
    assert found.trajectory is not None
    assert found.trajectory.alignment == "none"
    assert found.trajectory.ate_m.rmse <= 0.01


@pytest.mark.slow
def test_the_moved_labels_map_position_held_it_and_was_set_aside(site: dict[str, Any]) -> None:
    (session,) = site["document"]["sessions"]
    (aside,) = session["map_set_aside"]
    assert aside["id"] == MOVED
    assert not aside["forced"]
    # with its map prior held, the label was pulled short of its new place
    assert aside["held_distance_m"] < aside["free_distance_m"] - 0.05
    assert abs(aside["free_distance_m"] - float(np.linalg.norm(MOVE_M))) < 0.02


@pytest.mark.slow
def test_the_label_taken_down_is_missing_since_the_map(site: dict[str, Any]) -> None:
    missing = _findings(site, "missing")
    assert [f["subject"] for f in missing] == [REMOVED]
    assert missing[0]["data"]["since_map"] is True
    assert missing[0]["data"]["not_seen_by"] == ["session"]
    assert missing[0]["data"]["frames_in_view"]["session"] >= 3
    assert not _findings(site, "new")


@pytest.mark.slow
def test_the_console_and_the_report_say_what_changed_since_the_map(site: dict[str, Any]) -> None:
    console = site["console"]
    assert "since the map: 1 moved, 1 missing, 0 new" in console
    assert sum(line.startswith("warning: ") for line in console.splitlines()) == 2
    text = (site["out"] / "report.html").read_text(encoding="utf-8")
    verdict = re.search(r'<section id="verdict" class="verdict bad">(.*?)</section>', text)
    assert verdict is not None
    assert f"label <b>{MOVED}</b> moved" in verdict.group(1)
    assert f"label <b>{REMOVED}</b> missing since the map" in verdict.group(1)
    pattern = r'<g class="lm ([a-z ]*)" data-landmark="([^"]*)"(.*?)</g></g>'
    marks = re.findall(pattern, text, re.DOTALL)
    shown = {
        (k, tuple(re.findall(r"<text[^>]*>([^<]*)</text>", inner))): c.split()[0]
        for c, k, inner in marks
    }
    assert shown[(MOVED, (f"{MOVED} (map)",))] == "flagged"  # the old place
    assert shown[(MOVED, (MOVED,))] == "flagged"  # the new place
    assert shown[(REMOVED, (f"{REMOVED} (map)",))] == "flagged"
    arrows = re.findall(r'<g class="mv" data-landmark="([^"]*)"(.*?)</g></g></g>', text, re.DOTALL)
    assert [k for k, _ in arrows] == [MOVED]
    assert f'stroke="{RED}"' in arrows[0][1]
    label = re.search(r"<text[^>]*>([0-9.]+) cm</text>", arrows[0][1])
    assert label is not None
    assert abs(float(label.group(1)) / 100 - float(np.linalg.norm(MOVE_M))) < 0.02
    assert '<table id="since">' in text


@pytest.mark.slow
def test_a_session_holding_a_label_another_set_aside_is_refined_without_it(
    earlier: Path, later: Path, survey_sessions: list[Path]
) -> None:
    """Sessions ``a`` (LM-6 at its map place, LM-4 before its move) and the later one.

    The later session sets LM-6 aside and ``a`` LM-4; each is refined again without the
    other's, so that neither label is held at its map place by one session and seen
    elsewhere by the other: both come out moved between the sessions, and only LM-4's first
    place (``a``'s) is off the map.
    """
    result = survey([survey_sessions[0], later], map=earlier, executor=LocalExecutor(2))
    a, c = result.sessions
    assert {(r.landmark_id, r.forced) for r in a.set_aside} == {
        (SURVEY_MOVED, False),
        (MOVED, True),
    }
    assert {(r.landmark_id, r.forced) for r in c.set_aside} == {
        (SURVEY_MOVED, True),
        (MOVED, False),
    }
    moved = sorted(f.subject for f in result.findings if f.kind == "moved_between_sessions")
    assert moved == sorted([SURVEY_MOVED, MOVED])
    since = [f for f in result.findings if f.kind == "moved_since_map"]
    assert [(f.subject, f.data["first_session"]) for f in since] == [(SURVEY_MOVED, a.name)]
    missing = [f for f in result.findings if f.kind == "missing"]
    assert [(f.subject, f.data["since_map"]) for f in missing] == [(REMOVED, False)]
    for outcome in result.sessions:
        truth = outcome.recording.parent / "truth" / "trajectory.tum"
        found = qrgraph.evaluate(outcome.trajectory, truth).trajectory
        assert found is not None
        assert found.ate_m.rmse <= 0.01


def test_the_verdict_names_changes_since_the_map() -> None:
    def finding(kind: str, subject: str, **data: object) -> dict[str, object]:
        return {
            "kind": kind,
            "severity": "warning",
            "message": kind,
            "subject": subject,
            "data": data,
        }

    document = {
        "findings": [
            finding("new", "9", since_map=True, first_session="c", not_seen_by=[]),
            finding("missing", "7", since_map=True, not_seen_by=["c"]),
            finding("moved_since_map", "LM-6", distance_m=0.3, first_session="c"),
        ]
    }
    assert [head for head, _ in attention(document)] == [
        "label <b>LM-6</b> moved 30.0 cm since the map (seen there by c)",
        "label <b>7</b> missing since the map: not seen by c, which had its map place in view",
        "label <b>9</b> new since the map: first seen by c, not in the map",
    ]


def test_a_label_set_aside_keeps_its_size_and_loses_its_pose() -> None:
    entry = MapLandmark(
        landmark_id="4",
        size_m=0.2,
        position_m=np.array([1.0, 2.0, 0.5]),
        orientation_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
        position_sigma_m=0.003,
        orientation_sigma_rad=0.01,
    )
    kept = MapLandmark(landmark_id="5", position_m=np.zeros(3))
    (out, same) = without_positions(LandmarkMap(landmarks=(entry, kept)), ["4"]).landmarks
    assert (out.size_m, out.position_m, out.orientation_xyzw, out.position_sigma_m) == (
        0.2,
        None,
        None,
        None,
    )
    assert same is kept


def test_the_moved_test_needs_both_the_chi_square_and_the_distance() -> None:
    test = MovedTest()
    d = np.array([0.06, 0.0, 0.0])
    assert chi2_of(d, 0.01**2 * np.eye(3)) == pytest.approx(36.0)
    assert test.exceeds(0.06, 36.0)
    assert not test.exceeds(0.04, 1e4)  # within the least distance
    assert not test.exceeds(0.3, 9.0)  # within the sigmas
    assert chi2_of(d, np.zeros((3, 3))) == float("inf")  # an exact map
    assert chi2_of(np.zeros(3), np.zeros((3, 3))) == 0.0
