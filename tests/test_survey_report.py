"""The survey's report.html: the site map with each session's coverage, and what changed."""

from __future__ import annotations

import html
import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

from qrgraph.api.survey import LocalExecutor, SurveyResult, survey
from qrgraph.evaluation.report_common import RED, SESSION_COLOURS
from qrgraph.evaluation.survey_report import attention
from qrgraph.io.digest import sha256_file
from tests.helpers import (
    CHROMIUM,
    SURVEY_MOVE_M,
    SURVEY_MOVED,
    chromium_selftest,
    console_lines,
    run_chromium,
)

if TYPE_CHECKING:
    from collections.abc import Callable

COMMAND = ("qrgraph", "survey", "a/session.mcap", "b/session.mcap", "--out", "site")


@pytest.fixture(scope="module")
def result(survey_sessions: list[Path]) -> SurveyResult:
    return survey(survey_sessions, executor=LocalExecutor(2), command_line=COMMAND)


@pytest.fixture(scope="module")
def page(result: SurveyResult, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("site")
    written = result.write(out)
    assert out / "report.html" in written
    assert written[-1] == out / "survey.json"
    return out / "report.html"


def _groups(text: str, cls: str) -> list[tuple[str, str, str]]:
    """``(classes, data-landmark, inner text)`` of the map's ``<g class="CLS ...">``."""
    pattern = rf'<g class="({cls}[^"]*)" data-landmark="([^"]*)"(.*?)</g></g>'
    found = re.findall(pattern, text, re.DOTALL)
    return [(c, k, inner) for c, k, inner in found]


@pytest.mark.slow
def test_the_report_is_written_with_the_other_outputs_and_self_contained(
    page: Path, report_plots: Callable[[str], list[str]]
) -> None:
    text = page.read_text(encoding="utf-8")
    assert report_plots(text) == []  # no plot images, and nothing to fetch
    assert sorted(p.name for p in page.parent.iterdir()) == [
        "landmarks.json",
        "report.html",
        "survey.json",
        "trajectories",
    ]


@pytest.mark.slow
def test_the_verdict_opens_the_report_and_names_the_moved_label(page: Path) -> None:
    text = page.read_text(encoding="utf-8")
    body = text[text.index("<body>") :]
    verdict = re.search(r'<section id="verdict" class="verdict bad">(.*?)</section>', body)
    assert verdict is not None
    assert body.index('id="verdict"') < body.index('id="map"')
    assert "Needs attention: 1 finding(s)" in verdict.group(1)
    assert f"label <b>{SURVEY_MOVED}</b> moved" in verdict.group(1)


@pytest.mark.slow
def test_the_moved_label_is_drawn_red_at_both_places_with_its_displacement(page: Path) -> None:
    text = page.read_text(encoding="utf-8")
    marks = _groups(text, "lm ")
    moved = [(c, inner) for c, k, inner in marks if k == SURVEY_MOVED]
    assert len(moved) == 2
    assert all(c.split()[1] == "flagged" for c, _ in moved)
    labels = [re.findall(r"<text[^>]*>([^<]*)</text>", inner) for _, inner in moved]
    assert labels == [[f"{SURVEY_MOVED} (a)"], [f"{SURVEY_MOVED} (b)"]]
    assert all(c.split()[1] == "ok" for c, k, _ in marks if k != SURVEY_MOVED)
    arrows = re.findall(r'<g class="mv" data-landmark="([^"]*)"(.*?)</g></g></g>', text, re.DOTALL)
    assert [k for k, _ in arrows] == [SURVEY_MOVED]
    _, inner = arrows[0]
    assert f'stroke="{RED}"' in inner
    label = re.search(r"<text[^>]*>([0-9.]+) cm</text>", inner)
    assert label is not None
    assert abs(float(label.group(1)) / 100 - float(np.linalg.norm(SURVEY_MOVE_M))) < 0.02
    assert "flagged: moved_between_sessions, missing" in text


@pytest.mark.slow
def test_each_session_has_its_colour_in_the_legend_and_a_row(page: Path) -> None:
    text = page.read_text(encoding="utf-8")
    legend = re.search(r'<div class="legend">(.*?)</div>', text)
    assert legend is not None
    for k, name in enumerate(("a", "b")):
        assert re.search(
            rf'stroke="{SESSION_COLOURS[k]}"[^>]*/></svg>session {name}</span>', legend.group(1)
        )
        assert f'<tr data-landmark="session:{name}"' in text
        assert f'<g class="trk" data-landmark="session:{name}"' in text


@pytest.mark.slow
def test_the_landmark_table_lists_each_place_with_its_sessions(
    page: Path, result: SurveyResult
) -> None:
    text = page.read_text(encoding="utf-8")
    rows = re.findall(r'<tr data-landmark="([^"]*)"( class="flagged")?', text)
    places = [(k, bool(flagged)) for k, flagged in rows if not k.startswith("session:")]
    assert places == [(lm.landmark_id, lm.landmark_id == SURVEY_MOVED) for lm in result.landmarks]
    assert "b vs a:" in text  # the agreement of each session with the one before


@pytest.mark.slow
def test_the_report_records_its_provenance(page: Path, survey_sessions: list[Path]) -> None:
    text = page.read_text(encoding="utf-8")
    footer = text[text.index('<details id="provenance">') :]
    assert html.escape(" ".join(COMMAND)) in footer
    for path in survey_sessions:
        assert sha256_file(path) in footer
        assert html.escape(str(path)) in footer


def test_the_verdict_ranks_moves_missing_new_then_sessions_that_fit_badly() -> None:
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
            finding("session_fits_badly", "c", chi2_mean=20.0, position_rms_m=0.03),
            finding("new", "9", first_session="c", not_seen_by=["a"]),
            finding("missing", "8", last_seen_session="a", not_seen_by=["b"]),
            finding("odometry_misfit", "b"),
            finding(
                "moved_between_sessions",
                "LM-4",
                distance_m=0.3,
                first_session="b",
                previous_session="a",
            ),
            {"kind": "survey_solved", "severity": "info", "message": "2 sessions"},
        ]
    }
    heads = [head for head, _ in attention(document)]
    assert [h.split("</b>")[0] for h in heads[:4]] == [
        "label <b>LM-4",
        "label <b>8",
        "label <b>9",
        "session <b>c",
    ]
    assert heads[4].startswith("warning: ")
    assert len(heads) == 5


@pytest.mark.slow
@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="chromium is not installed")
@pytest.mark.parametrize("width", [1366, 1024])
def test_the_report_renders_and_hovers_in_headless_chromium(
    page: Path, tmp_path: Path, width: int
) -> None:
    seen = chromium_selftest(page, width, tmp_path / "p1")
    assert seen["first"] == "verdict"
    assert seen["landmark"] == SURVEY_MOVED  # the first flagged landmark
    assert seen["fill"] == "rgb(204, 34, 34)"  # red: flagged
    assert seen["shown"]
    assert seen["tip"].startswith(f"landmark {SURVEY_MOVED} (qr), place 1 of 2")
    assert "sigma" in seen["tip"]
    assert seen["trackTip"].startswith("session a: ")  # a trajectory shows its session
    assert seen["trackRows"] == 1  # and marks its row in the sessions table
    assert seen["zoomed"]
    assert seen["labels"] >= 10  # 9 places and the arrow's distance
    assert seen["overlaps"] == []  # no two labels of the map overlap on screen
    assert not seen["overflow"], f"the page is wider than {width} px"
    shot = tmp_path / f"survey-{width}.png"
    run = run_chromium(
        [f"--window-size={width},2400", f"--screenshot={shot}", page.as_uri()], tmp_path / "p2"
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert shot.stat().st_size > 20_000
    assert not console_lines(run)
