"""Under-constrained or disconnected sessions: ``qrgraph refine`` says what to add, in one line.

Each session is a real recording (AprilTag detections of a synthetic ring, written to MCAP)
refined by the ``qrgraph`` command in a subprocess: the exit code is 1, stderr is one line
naming what is missing and what to add, there is no traceback (GTSAM's or any other), and no
output is written.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from qrgraph.graph.synthetic import synthetic_session

if TYPE_CHECKING:
    from collections.abc import Callable

ROOT = Path(__file__).parents[2]
CLI = "import sys; from qrgraph.cli import main; sys.exit(main())"


def qrgraph(*args: str | Path) -> subprocess.CompletedProcess[str]:
    """Run the ``qrgraph`` command line of this checkout in a subprocess."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-c", CLI, *map(str, args)],
        capture_output=True,
        text=True,
        env=env,
        check=False,
        timeout=120,
    )


def _refuses(result: subprocess.CompletedProcess[str], pattern: str, out: Path) -> str:
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    assert "gtsam" not in result.stderr.lower()
    assert lines[0].startswith("qrgraph refine: error: ")
    assert re.search(pattern, lines[0]), lines[0]
    written = sorted(p.name for p in out.iterdir()) if out.exists() else []
    assert written in ([], [".qrgraph-cache"]), written
    return lines[0]


def test_a_disconnected_session_names_the_floating_group_and_what_links_it(
    tmp_path: Path, tag_session: Callable[..., tuple[Path, Path]]
) -> None:
    problem, truth = synthetic_session(60, seed=1, odometry=False)
    # a second visit, an hour later, to other codes (ids + 100) that nothing links to the first
    far = [
        replace(d, stamp_ns=d.stamp_ns + 3600 * 10**9, landmark_id=str(int(d.landmark_id) + 100))
        for d in problem.detections[:20]
    ]
    recording, map_path = tag_session(tmp_path, problem, truth, [*problem.detections, *far])
    out = tmp_path / "out"
    line = _refuses(
        qrgraph("refine", recording, "--out", out, "--map", map_path),
        r"the session is disconnected: 2 groups of frames and landmarks share no detection or"
        r" odometry; a group of \d+ frames \(first stamp \d+\) and landmarks \['1\d\d'",
        out,
    )
    assert "Add odometry across the gap, a detection linking it to the rest, or a map entry" in line


def test_unobservable_scale_asks_for_a_size_odometry_or_two_positions(
    tmp_path: Path, tag_session: Callable[..., tuple[Path, Path]]
) -> None:
    problem, truth = synthetic_session(60, seed=2, odometry=False, known_pose_ids=())
    recording, _ = tag_session(tmp_path, problem, truth, problem.detections)
    out = tmp_path / "out"
    _refuses(
        qrgraph("refine", recording, "--out", out),  # no map: AprilTags carry no size
        r"scale cannot be observed: the sizes of all \d+ landmarks are unknown, there is no"
        r" odometry and 0 landmark positions are known; add the size of one landmark",
        out,
    )


@pytest.mark.parametrize("case", ["no detections", "no calibration"])
def test_a_session_with_nothing_to_solve_is_one_line(
    case: str, tmp_path: Path, tag_session: Callable[..., tuple[Path, Path]]
) -> None:
    problem, truth = synthetic_session(20, seed=3)
    recording, map_path = tag_session(
        tmp_path, problem, truth, [] if case == "no detections" else problem.detections
    )
    out = tmp_path / "out"
    args: list[str | Path] = ["refine", recording, "--out", out, "--map", map_path]
    if case == "no calibration":
        args += ["--camera-info-topic", "/nothing/camera_info"]
    result = qrgraph(*args)
    pattern = r"has no usable detections" if case == "no detections" else r"/nothing/camera_info"
    _refuses(result, pattern, out)
