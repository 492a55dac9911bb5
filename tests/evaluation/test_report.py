"""report.html: self-contained, its plots decode, and headless Chromium renders it cleanly."""

from __future__ import annotations

import html
import shutil
import subprocess
from pathlib import Path
from typing import TYPE_CHECKING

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
from qrgraph.evaluation.report import refine_report, write_report
from qrgraph.graph.solve import solve
from qrgraph.types import Trajectory
from tests.synthetic import synthetic_session

if TYPE_CHECKING:
    from collections.abc import Callable

S = 1_000_000_000
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"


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
    assert "<script" not in text
    assert report_plots(text) == ["map", "online-error", "landmark-residuals", "corner-histogram"]
    assert 'data-landmark="7"' in text
    assert '<span class="flag flag-moved">moved</span>' in text
    assert "Needs attention" in text
    assert "<li>warning: landmark 5 seen once</li>" in text  # warnings listed, information not
    assert "held level" not in text


def test_report_shows_its_provenance_in_a_footer() -> None:
    text = make_report()
    footer = text[text.index("<footer>") : text.index("</footer>")]
    assert text.index("</footer>") > text.index('<ul id="data-problems">')
    assert "Provenance: qrgraph 0.1.0, run 2026-01-02T03:04:05Z (UTC)" in footer
    assert "<code>qrgraph audit &#x27;my session.mcap&#x27; --out out</code>" in footer
    assert f"<code>{'ab' * 32}</code>" in footer
    assert "&quot;focal_sigma_rel&quot;: 0.05" in footer


MATH_TEXT_IDS = ("$\\foo{$", "$x^$")
"""Ids that matplotlib would parse as math text, and fail on."""


def test_an_audit_report_shows_ids_and_topics_as_plain_text(
    report_plots: Callable[[str], list[str]],
) -> None:
    # before 2026-12-21 a QR id such as $\foo{$ reached matplotlib's math-text parser through
    # the plots' annotations: a ValueError traceback
    text = make_report(ids=MATH_TEXT_IDS, topic="/$\\bar{$/pose")
    assert report_plots(text) == ["map", "online-error", "landmark-residuals", "corner-histogram"]
    assert f'data-landmark="{html.escape(MATH_TEXT_IDS[0])}"' in text


def test_a_refine_report_shows_ids_as_plain_text(
    report_plots: Callable[[str], list[str]],
) -> None:
    problem, _ = synthetic_session(30, seed=1, n_landmarks=12)
    solution = solve(problem)
    landmarks = [lm.to_json() for lm in landmark_estimates(problem, solution)]
    for k, lm in enumerate(landmarks):
        lm["id"] = f"{MATH_TEXT_IDS[k % 2]}{k}"
    summary = {
        "counts": {"frames": problem.n_frames, "landmarks": len(landmarks)}
        | {"detections": len(problem.detections), "detections_used": len(problem.detections)},
        "solver": {"iterations": solution.iterations, "initial_error": 1.0, "final_error": 0.5},
        "planar": False,
        "findings": [],
        "recording": "$\\foo{$.mcap",
        "frame": "map",
    }
    residuals = solution_residuals(problem, solution)
    text = refine_report(problem, solution, summary, landmarks, residuals)
    assert report_plots(text) == [
        "map",
        "residuals-over-time",
        "landmark-residuals",
        "corner-histogram",
    ]
    assert text.count("<tr data-landmark=") == len(landmarks)


def _chromium(args: list[str], profile: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            "--enable-logging=stderr",
            "--v=0",
            f"--user-data-dir={profile}",
            *args,
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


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
def test_the_console_check_sees_script_errors(tmp_path: Path) -> None:
    page = tmp_path / "broken.html"
    page.write_text('<html><body><script>throw new Error("boom")</script></body></html>')
    run = _chromium(["--dump-dom", page.as_uri()], tmp_path / "p")
    assert any(
        "CONSOLE" in line and "Uncaught Error: boom" in line for line in run.stderr.splitlines()
    )
