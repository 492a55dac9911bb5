"""Odometry that starts late and ends early: the frames outside it and ``--motion-prior``.

The session is the synthetic ring (:mod:`tests.synthetic`, 10 Hz, 0.5 m/s on a 1 m
circle with a heading wobble) recorded as AprilTag detections, with odometry only over its
middle and no code in view over its first and last 0.8 s, run through the command line.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING

import numpy as np
import pytest

from qrgraph.cli import main
from qrgraph.io.tum import read_tum
from tests.synthetic import synthetic_session

if TYPE_CHECKING:
    from collections.abc import Callable
    from pathlib import Path

    from tests.synthetic import SyntheticTruth

FRAMES, BLANK, ODOM_FROM, ODOM_TO = 120, 8, 20, 99


def _late_odometry_session(
    tmp_path: Path, tag_session: Callable[..., tuple[Path, Path]]
) -> tuple[Path, Path, SyntheticTruth, np.ndarray]:
    problem, truth = synthetic_session(FRAMES, seed=5)
    stamps = problem.frame_stamps_ns
    assert stamps.size == FRAMES  # every frame of the ring sees codes
    blank = {*stamps[:BLANK].tolist(), *stamps[-BLANK:].tolist()}
    detections = [d for d in problem.detections if d.stamp_ns not in blank]
    span = (int(stamps[ODOM_FROM]), int(stamps[ODOM_TO]))
    recording, map_path = tag_session(tmp_path, problem, truth, detections, odometry_span_ns=span)
    return recording, map_path, truth, stamps


def _refine(recording: Path, map_path: Path, out: Path, *extra: str) -> dict[str, object]:
    args = ["refine", str(recording), "--map", str(map_path), "--out", str(out), "--no-mcap"]
    assert main([*args, *extra]) == 0
    summary: dict[str, object] = json.loads((out / "summary.json").read_text())
    return summary


def _finding(summary: dict[str, object], kind: str) -> dict[str, object]:
    """The one finding of ``kind`` in ``summary.json``."""
    (found,) = (f for f in summary["findings"] if f["kind"] == kind)  # type: ignore[attr-defined, index]
    return found  # type: ignore[no-any-return]


@pytest.mark.slow
def test_frames_outside_the_odometry_are_placed_by_the_motion_prior_and_counted(
    tmp_path: Path,
    tag_session: Callable[..., tuple[Path, Path]],
    capsys: pytest.CaptureFixture[str],
) -> None:
    recording, map_path, truth, stamps = _late_odometry_session(tmp_path, tag_session)
    blank = 2 * BLANK
    outside = FRAMES - (ODOM_TO - ODOM_FROM + 1)

    off = _refine(recording, map_path, tmp_path / "off", "--motion-prior", "off")
    assert off["counts"] == {**off["counts"], "frames": FRAMES - blank, "motion_prior_edges": 0}  # type: ignore[dict-item]
    unposed = _finding(off, "frames_without_pose")
    assert (unposed["severity"], unposed["data"]) == ("warning", {"frames": blank})
    assert f"warning: {unposed['message']}" in capsys.readouterr().out
    assert len(read_tum(tmp_path / "off" / "trajectory.tum")) == FRAMES - blank
    capsys.readouterr()

    on = _refine(recording, map_path, tmp_path / "on", "--motion-prior")
    counts = on["counts"]
    assert counts["frames"] == FRAMES  # type: ignore[index]
    assert counts["frames_by_motion_prior"] == blank  # type: ignore[index]
    # every pair outside the odometry, and the odometry's first and last step
    assert counts["motion_prior_edges"] == outside + 2  # type: ignore[index]
    placed = _finding(on, "frames_placed_by_motion_prior")
    assert (placed["severity"], placed["data"]) == ("info", {"frames": blank})
    tied = _finding(on, "frames_outside_odometry")
    assert (tied["severity"], tied["data"]) == ("warning", {"frames": outside})
    assert "the motion prior ties them to their neighbours" in tied["message"]  # type: ignore[operator]
    printed = capsys.readouterr().out
    assert f"warning: {tied['message']}" in printed
    assert placed["message"] not in printed  # information: shown with --verbose only
    estimate = read_tum(tmp_path / "on" / "trajectory.tum")
    np.testing.assert_array_equal(estimate.stamps_ns, stamps)
    errors = np.linalg.norm(estimate.positions_xyz - truth.T_map_base[:, :3, 3], axis=1)
    ends = np.r_[:BLANK, FRAMES - BLANK : FRAMES]
    # Measured: 21 mm 0.1 s past the last view, growing to 80 mm at 0.8 s (the heading wobbles
    # by 0.05 rad, which constant velocity does not follow).
    assert float(np.max(errors[ends])) <= 0.15
    assert float(np.median(np.delete(errors, ends))) <= 0.01
    # with odometry in the session, the default ("auto") is the prior, for what it lacks
    default = _refine(recording, map_path, tmp_path / "default")
    assert default["counts"] == counts


def test_motion_prior_options_are_checked(
    tmp_path: Path,
    tag_session: Callable[..., tuple[Path, Path]],
    capsys: pytest.CaptureFixture[str],
) -> None:
    recording, map_path, _, _ = _late_odometry_session(tmp_path, tag_session)
    base = ["refine", str(recording), "--map", str(map_path), "--out", str(tmp_path / "out")]
    assert main([*base, "--motion-prior", "off", "--motion-accel-psd", "0.1"]) == 1
    err = capsys.readouterr().err
    assert "--motion-accel-psd and --motion-angular-accel-psd contradict --motion-prior off" in err
    assert main([*base, "--motion-prior", "--motion-angular-accel-psd", "0"]) == 1
    err = capsys.readouterr().err
    assert "angular_accel_psd_rad2_s3 must be a positive number, found 0.0" in err
    assert err.count("\n") == 1
    assert not (tmp_path / "out").exists()
