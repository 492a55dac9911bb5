"""report.html: self-contained, its plots decode, and headless Chromium renders it cleanly."""

from __future__ import annotations

import functools
import html
import re
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest

from qrgraph.api.records import landmark_estimates
from qrgraph.evaluation.health import (
    AuditSettings,
    CornerResiduals,
    LandmarkEvidence,
    compare_online,
    landmark_health,
    solution_residuals,
)
from qrgraph.evaluation.report import (
    odometry_in_map,
    refine_attention,
    refine_report,
    write_report,
)
from qrgraph.evaluation.report_common import BIG_RING_PX, landmark_status, place_labels
from qrgraph.evaluation.report_verdict import verdict_section
from qrgraph.graph.solve import solve
from qrgraph.types import Trajectory
from tests.helpers import CHROMIUM, chromium_selftest
from tests.helpers import console_lines as _console
from tests.helpers import run_chromium as _chromium
from tests.synthetic import synthetic_session

if TYPE_CHECKING:
    from collections.abc import Callable

    from qrgraph.graph.observations import Problem
    from qrgraph.graph.solve import Solution

S = 1_000_000_000


def _trajectory(stamps_ns: np.ndarray, positions_xyz: np.ndarray) -> Trajectory:
    quats = np.tile([0.0, 0.0, 0.0, 1.0], (len(stamps_ns), 1))
    return Trajectory(
        frame_id="map",
        child_frame_id="base_link",
        stamps_ns=stamps_ns.astype(np.int64),
        positions_xyz=positions_xyz,
        orientations_quat_xyzw=quats,
    )


def make_report(ids: tuple[str, str] = ("5", "7"), topic: str = "/amcl_pose") -> str:
    """A report of a small synthetic session with landmark '7' (``ids[1]``) moved by 20 cm."""
    rng = np.random.default_rng(3)
    t = np.arange(50) * S // 5
    p = np.stack([np.linspace(0, 3, 50), np.sin(np.linspace(0, 3, 50)), np.zeros(50)], axis=1)
    refined = _trajectory(t, p)
    online = _trajectory(t + S // 50, p + rng.normal(0, 0.03, p.shape) * [1, 1, 0])
    comparison = compare_online(topic, online, refined)
    settings = AuditSettings()
    views = np.array([[0.0, 0.3, 1.0], [0.4, 0.0, 1.0]])
    evidence = [
        LandmarkEvidence(
            landmark_id=lid,
            source="payload",
            stated_position_m=np.array([x, 1.5, 0.6]),
            stated_sigma_m=np.full(3, 0.005),
            stated_size_m=0.2,
            refined_position_m=np.array([x, 1.5, 0.6]),
            refined_sigma_m=0.01,
            refined_size_m=0.2,
            observations=12,
            reprojection_rms_px=0.4,
            free_position_m=np.array([x + shift, 1.5, 0.6]),
            free_sigma_m=0.02,
            view_dirs_landmark=views,
        )
        for lid, x, shift in ((ids[0], 0.5, 0.01), (ids[1], 2.0, 0.2))
    ]
    landmarks = [landmark_health(e, settings).to_json() for e in evidence]
    document = {
        "recording": "synthetic.mcap",
        "session_start_ns": int(t[0]),
        "frame": "map",
        "settings": {"high_residual_px": settings.high_residual_px},
        "online": [comparison.to_json()],
        "landmarks": landmarks,
        "coverage": {"frames": 50, "frames_with_code": 50, "gaps": []},
        "data_problems": {
            "damage_summary": "no damage",
            "timing": {"findings": []},
            "detection": {"frames_skipped": {}},
            "rejected_payloads": [],
            "rejected_detections": [],
            "odometry_jumps": [],
            "calibration": {"camera": {"suspect": False}},
            "odometry_calibration": {
                "scale_error": 0.015,
                "scale_error_sigma": 0.002,
                "yaw_scale_error": -0.01,
                "yaw_scale_error_sigma": 0.007,
                "yaw_rate_bias_deg_s": 0.3,
                "yaw_rate_bias_sigma_deg_s": 0.1,
                "edges": 71,
                "applied": ["scale"],
            },
            "odometry_misfit": {
                "rotation_rms_sigmas": [3.9, 5.3, 1.3],
                "translation_rms_sigmas": [1.8, 1.3, 0.7],
                "edges": 57,
                "flagged": True,
            },
            "findings": [
                {"kind": "seen_once", "severity": "warning", "message": "landmark 5 seen once"},
                {"kind": "planar", "severity": "info", "message": "held level"},
            ],
        },
        "verdict": {"healthy": False, "reasons": ["landmark 7: moved"]},
        "provenance": {
            "qrgraph_version": "0.1.0",
            "command_line": ["qrgraph", "audit", "my session.mcap", "--out", "out"],
            "options": {"loss": "huber", "selfcal": {"focal_sigma_rel": 0.05}},
            "input": {
                "recording": "my session.mcap",
                "files": [{"name": "my session.mcap", "size_bytes": 1234, "sha256": "ab" * 32}],
            },
            "run_utc": "2026-01-02T03:04:05Z",
        },
    }
    residuals = CornerResiduals(
        landmark_ids=ids,
        cameras=("camera", "camera"),
        measured_px=np.zeros((2, 4, 2)),
        residual_px=rng.normal(0, 0.3, (2, 4, 2)),
        radius_norm=np.full((2, 4), 0.5),
    )
    return write_report(document, refined, [comparison], residuals)


def test_report_is_self_contained_and_its_plots_decode(
    report_plots: Callable[[str], list[str]],
) -> None:
    text = make_report()
    assert "distances +1.50 % (sigma 0.20)" in text
    assert "taken out: scale" in text
    assert "rotation 3.9/5.3/1.3, translation 1.8/1.3/0.7" in text
    assert "noise model too confident?" in text
    assert "<script src" not in text
    assert report_plots(text) == AUDIT_PLOTS
    assert 'data-landmark="7"' in text
    assert '<span class="flag flag-moved">moved</span>' in text
    assert "Needs attention" in text
    assert "<li>warning: landmark 5 seen once</li>" in text
    # information only in the verdict's folded section
    folded = text[text.index('<details id="information">') : text.index("</section>")]
    assert text.count("held level") == 1
    assert "held level" in folded


def test_the_worst_online_segments_say_when_from_the_session_start() -> None:
    text = make_report()
    table = text[text.index('<table id="online">') : text.index('<table id="landmarks">')]
    spans = re.findall(r"[\d.]+ s at t=(\d+\.\d{3})\u2013(\d+\.\d{3}) s, RMS", table)
    assert spans  # the synthetic session runs 9.8 s from its start, the document's 0
    assert all(0.0 <= float(a) < float(b) <= 9.8 for a, b in spans)


def test_report_shows_its_provenance_in_a_footer() -> None:
    text = make_report()
    footer = text[text.index("<footer>") : text.index("</footer>")]
    assert text.index("</footer>") > text.index('<ul id="data-problems">')
    assert "Provenance: qrgraph 0.1.0, run 2026-01-02T03:04:05Z (UTC)" in footer
    assert "<code>qrgraph audit &#x27;my session.mcap&#x27; --out out</code>" in footer
    assert f"<code>{'ab' * 32}</code>" in footer
    assert "&quot;focal_sigma_rel&quot;: 0.05" in footer


AUDIT_PLOTS = ["online-error", "landmark-residuals", "landmark-sigmas", "corner-histogram"]
REFINE_PLOTS = ["residuals-over-time", "landmark-residuals", "landmark-sigmas", "corner-histogram"]

MATH_TEXT_IDS = ("$\\foo{$", "$x^$")
"""Ids that matplotlib would parse as math text, and fail on."""


def test_an_audit_report_shows_ids_and_topics_as_plain_text(
    report_plots: Callable[[str], list[str]],
) -> None:
    # before 2026-12-21 a QR id such as $\foo{$ reached matplotlib's math-text parser through
    # the plots' annotations: a ValueError traceback
    text = make_report(ids=MATH_TEXT_IDS, topic="/$\\bar{$/pose")
    assert report_plots(text) == AUDIT_PLOTS
    assert f'data-landmark="{html.escape(MATH_TEXT_IDS[0])}"' in text


def make_refine_report(
    ids: Callable[[int], str] = str, flag: tuple[int, str] | None = None
) -> tuple[str, list[dict[str, Any]]]:
    """Refine's report of a small synthetic session, landmark ids ``ids(k)``; ``flag`` adds
    a flag to the ``k``-th landmark. Returns the report and its landmarks."""
    problem, solution, residuals = _solved()
    landmarks = [lm.to_json() for lm in landmark_estimates(problem, solution)]
    for k, lm in enumerate(landmarks):
        lm["id"] = ids(k)
    if flag is not None:
        landmarks[flag[0]]["flags"] = [*landmarks[flag[0]]["flags"], flag[1]]
    summary = {
        "counts": {"frames": problem.n_frames, "landmarks": len(landmarks)}
        | {"detections": len(problem.detections), "detections_used": len(problem.detections)},
        "solver": {"iterations": solution.iterations, "initial_error": 1.0, "final_error": 0.5},
        "planar": False,
        "findings": [
            {"kind": "planar", "severity": "info", "message": "held level"},
            {"kind": "slow", "severity": "warning", "message": "converged slowly"},
        ],
        "recording": "$\\foo{$.mcap",
        "frame": "map",
    }
    return refine_report(problem, solution, summary, landmarks, residuals), landmarks


@functools.cache
def _solved() -> tuple[Problem, Solution, CornerResiduals]:
    """A small synthetic session, solved once for every test of this module."""
    problem, _ = synthetic_session(30, seed=1, n_landmarks=12)
    solution = solve(problem)
    return problem, solution, solution_residuals(problem, solution)


def test_a_refine_report_shows_ids_as_plain_text(
    report_plots: Callable[[str], list[str]],
) -> None:
    text, landmarks = make_refine_report(lambda k: f"{MATH_TEXT_IDS[k % 2]}{k}")
    assert report_plots(text)[-4:] == REFINE_PLOTS
    assert text.count("<tr data-landmark=") == len(landmarks)


def test_a_refine_report_opens_with_its_verdict_and_draws_a_flagged_landmark_red() -> None:
    text, landmarks = make_refine_report(lambda k: f"LM-{k}", flag=(2, "high_reprojection"))
    assert text.index('<section id="verdict" class="verdict bad">') == text.index("<section")
    verdict = text[text.index('<section id="verdict"') : text.index("</section>")]
    assert "Needs attention: 2 finding(s)" in verdict
    # the flagged landmark first, then the warning, each folded; information folded apart
    assert verdict.index("landmark <b>LM-2</b>: high_reprojection") < verdict.index(
        "warning: converged slowly"
    )
    assert verdict.count("<details><summary>") == 2
    assert '<details id="information"><summary>Information (1)</summary>' in verdict
    assert '<g class="lm flagged' in text
    assert re.search(r'<g class="lm flagged[^"]*" data-landmark="LM-2"', text)
    assert '<tr data-landmark="LM-2" class="flagged"' in text
    assert '<td class="id">LM-2</td>' in text
    assert not re.search(r'class="lm flagged[^"]*" data-landmark="LM-(?!2")', text)
    assert len(landmarks) == text.count('<g class="lm ')


def test_a_healthy_refine_report_says_so_and_keeps_an_anchor_green() -> None:
    summary = {"findings": [{"kind": "planar", "severity": "info", "message": "held level"}]}
    landmarks = [{"id": "A", "flags": ["anchor"], "reprojection_rms_px": 0.1}]
    assert refine_attention(summary, landmarks) == []
    assert landmark_status(["anchor"]) == "ok"
    assert landmark_status(["one_side"]) == "caution"
    assert landmark_status(["one_side", "high_reprojection"]) == "flagged"


def test_refine_attention_ranks_errors_landmarks_warnings_then_the_odometry() -> None:
    misfit = {
        "rotation_rms_sigmas": [3.9, 5.3, 1.3],
        "translation_rms_sigmas": [1.8, 1.3, 0.7],
        "edges": 57,
        "flagged": True,
    }
    summary = {
        "odometry_misfit": misfit,
        "findings": [
            {"kind": "odometry_misfit", "severity": "warning", "message": "odometry disagrees"},
            {"kind": "slow", "severity": "warning", "message": "converged slowly"},
            {"kind": "payload_conflict", "severity": "warning", "subject": "B", "message": "B!"},
            {"kind": "broken", "severity": "error", "message": "a frame is broken"},
            {"kind": "planar", "severity": "info", "message": "held level"},
        ],
    }
    landmarks = [
        {"id": "A", "flags": ["high_reprojection"], "reprojection_rms_px": 4.0},
        {"id": "B", "flags": ["payload_conflict"], "reprojection_rms_px": 9.0},
        {"id": "C", "flags": ["seen_once"], "reprojection_rms_px": 0.2},
    ]
    heads = [head for head, _ in refine_attention(summary, landmarks)]
    assert heads == [
        "error: a frame is broken",
        "landmark <b>B</b>: payload_conflict (RMS 9.00 px over - views)",
        "landmark <b>A</b>: high_reprojection (RMS 4.00 px over - views)",
        "warning: converged slowly",
        "odometry: odometry disagrees",
    ]
    details = dict(refine_attention(summary, landmarks))
    assert "B!" in details[heads[1]]  # the landmark's own warning folded into its item
    assert "rotation 3.9/5.3/1.3" in details[heads[4]]


def test_the_odometry_is_drawn_from_the_first_refined_pose() -> None:
    problem, solution, _ = _solved()
    assert problem.T_odom_base is not None
    T_odom_base = problem.T_odom_base.copy()
    T_odom_base[0] = np.nan  # the odometry reaches the second frame first
    p_map = odometry_in_map(replace(problem, T_odom_base=T_odom_base), solution.T_map_base)
    assert p_map is not None
    assert np.isnan(p_map[0]).all()
    np.testing.assert_allclose(p_map[1], solution.T_map_base[1, :3, 3], atol=1e-9)
    assert odometry_in_map(replace(problem, T_odom_base=None), solution.T_map_base) is None


def test_labels_are_placed_apart() -> None:
    # a cluster of five landmarks 4 px apart, one with a ring, one with a ring wider than
    # BIG_RING_PX, whose label stays by its square
    points = [(100.0 + 4 * k, 100.0) for k in range(5)] + [(300.0, 100.0), (500.0, 100.0)]
    widths = [30.0] * 7
    offsets = place_labels(points, widths, [0.0] * 5 + [18.0, 3 * BIG_RING_PX])
    boxes = [
        (x + dx, y + dy - 12, x + dx + w, y + dy)
        for (x, y), (dx, dy), w in zip(points, offsets, widths, strict=True)
    ]
    for i, a in enumerate(boxes):
        for b in boxes[i + 1 :]:
            assert a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1], (a, b)

    def distance(k: int) -> float:
        x, y = points[k]
        box = boxes[k]
        return float(np.hypot(min(max(x, box[0]), box[2]) - x, min(max(y, box[1]), box[3]) - y))

    assert distance(5) >= 18
    assert distance(6) < 15


@pytest.mark.slow
@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="chromium is not installed")
def test_report_renders_in_headless_chromium(tmp_path: Path) -> None:
    page = tmp_path / "report.html"
    page.write_text(make_report(), encoding="utf-8")
    # An inline check that every image decoded: its naturalWidth is set only after decoding.
    probe = tmp_path / "probe.html"
    probe.write_text(
        page.read_text(encoding="utf-8").replace(
            "</body>",
            "<script>window.onload=()=>{const i=[...document.images];document.body.dataset"
            ".decoded=i.filter(x=>x.complete&&x.naturalWidth>100).length+'/'+i.length;};"
            "</script></body>",
        ),
        encoding="utf-8",
    )
    dom = _chromium(["--virtual-time-budget=5000", "--dump-dom", probe.as_uri()], tmp_path / "p1")
    assert dom.returncode == 0, dom.stderr[-2000:]
    assert 'data-decoded="4/4"' in dom.stdout
    assert 'data-landmark="7"' in dom.stdout
    assert "moved" in dom.stdout
    shot = tmp_path / "shot.png"
    run = _chromium(
        ["--window-size=1280,2400", f"--screenshot={shot}", page.as_uri()], tmp_path / "p2"
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert shot.stat().st_size > 20_000
    console = [
        line
        for line in (dom.stderr + run.stderr).splitlines()
        if "CONSOLE" in line or "Uncaught" in line
    ]
    assert not console, console


@pytest.mark.slow
@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="chromium is not installed")
@pytest.mark.parametrize("width", [1366, 1024])
@pytest.mark.parametrize("which", ["refine", "audit"])
def test_both_reports_render_and_hover_at_desktop_and_laptop_width(
    tmp_path: Path, which: str, width: int
) -> None:
    # the flagged landmark: refine's gets an injected high_reprojection, the audit's is moved
    if which == "refine":
        text, _ = make_refine_report(lambda k: f"LM-{k}", flag=(3, "high_reprojection"))
        flagged = "LM-3"
    else:
        text, flagged = make_report(), "7"
    page = tmp_path / "report.html"
    page.write_text(text, encoding="utf-8")
    seen = chromium_selftest(page, width, tmp_path / "p1")
    assert seen["first"] == "verdict"
    assert seen["landmark"] == flagged
    assert seen["fill"] == "rgb(204, 34, 34)"  # red: flagged
    assert seen["shown"]
    assert seen["tip"].startswith(f"landmark {flagged}")
    assert "views:" in seen["tip"]
    assert "RMS residual:" in seen["tip"]
    assert "sigma" in seen["tip"]
    assert seen["rowTip"].startswith("landmark ")  # a table row shows its landmark's tip
    assert seen["highlighted"] == 1  # and marks it on the map
    assert seen["zoomed"]
    assert seen["overlaps"] == []  # no two labels of the map overlap on screen
    assert not seen["overflow"], f"the page is wider than {width} px"
    shot = tmp_path / f"{which}-{width}.png"
    run = _chromium(
        [f"--window-size={width},2400", f"--screenshot={shot}", page.as_uri()], tmp_path / "p2"
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert shot.stat().st_size > 20_000
    assert not _console(run)


@pytest.mark.slow
@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="chromium is not installed")
def test_the_console_check_sees_script_errors(tmp_path: Path) -> None:
    page = tmp_path / "broken.html"
    page.write_text('<html><body><script>throw new Error("boom")</script></body></html>')
    run = _chromium(["--dump-dom", page.as_uri()], tmp_path / "p")
    assert any(
        "CONSOLE" in line and "Uncaught Error: boom" in line for line in run.stderr.splitlines()
    )


def test_a_long_verdict_folds_all_but_its_first_items() -> None:
    items = [(f"reason {k}", "") for k in range(1, 13)]
    text = verdict_section(items, [])
    assert "Needs attention: 12 finding(s)" in text
    shown = text[: text.index("<details>")]
    assert "<li>reason 10</li>" in shown
    assert "reason 11" not in shown
    assert '<details><summary>and 2 more</summary><ol start="11"><li>reason 11</li>' in text
