"""Command chains end to end on the bundled demo recording and on bad inputs."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from qrgraph.api.baseline import baseline
from qrgraph.api.session import SessionInputs
from qrgraph.cli import main
from qrgraph.errors import OutputError, RecordingError
from qrgraph.evaluation.evaluate import evaluate_trajectories
from qrgraph.io.tum import read_tum
from tests.helpers import refine_into

ROOT = Path(__file__).parents[1]
DEMO = ROOT / "recordings" / "demo"
TALKER = ROOT / "tests" / "data" / "rosbag2" / "rosbag2_py" / "test" / "resources" / "mcap"
TALKER = TALKER / "talker"


def test_baseline_on_the_demo_recording(tmp_path: Path) -> None:
    before = hashlib.sha256((DEMO / "session.mcap").read_bytes()).hexdigest()
    result = baseline(DEMO / "session.mcap")
    assert list(tmp_path.iterdir()) == []  # nothing is written until asked
    written = result.write(tmp_path)
    assert [p.name for p in written] == ["trajectory.tum", "baseline_summary.json"]
    assert hashlib.sha256((DEMO / "session.mcap").read_bytes()).hexdigest() == before
    estimate = read_tum(tmp_path / "trajectory.tum")
    truth = read_tum(DEMO / "truth" / "trajectory.tum")
    evaluation = evaluate_trajectories(estimate, truth)
    # Real detections of rendered frames; the paper reports 2-4 cm per frame.
    assert evaluation.ate_m.median < 0.05
    assert len(estimate) == len(result.trajectory) > 40
    summary = json.loads((tmp_path / "baseline_summary.json").read_text())
    assert summary == json.loads(json.dumps(result.to_json()))
    assert summary["poses"] == len(estimate)
    assert summary["codes_skipped"]["position unknown"] > 0  # id-only codes cannot be used
    assert np.isfinite(summary["ms_per_frame"])
    assert "warnings" not in summary
    assert isinstance(summary["findings"], list)
    assert isinstance(summary["rejected_payloads"], list)
    with pytest.raises(OutputError, match=r"already holds \['trajectory.tum'"):
        result.write(tmp_path)
    result.write(tmp_path, force=True)


def test_a_recording_without_cameras_is_refused(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=r"has no topic of images \(.*\) or detections"
                                             r" \(.*\); topics present: \['/parameter_events"):
        baseline(SessionInputs(recording_path=TALKER))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_baseline_command_prints_its_outputs(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "bl"
    assert main(["baseline", str(DEMO / "session.mcap"), "--out", str(out), "--pnp", "ippe"]) == 0
    printed = capsys.readouterr().out
    assert f"wrote {out / 'trajectory.tum'}" in printed
    assert main(["baseline", str(DEMO / "session.mcap"), "--out", str(tmp_path / "other"),
                 "--image-topic", "/nope"]) == 1
    assert "'/nope'" in capsys.readouterr().err


@pytest.mark.slow
def test_refine_beats_the_baseline_on_the_demo(tmp_path: Path) -> None:
    from qrgraph.io.mapfile import load_map  # noqa: PLC0415

    inputs = SessionInputs(recording_path=DEMO / "session.mcap")
    refine_into(inputs, tmp_path / "refine")
    paper_trajectory = baseline(inputs).trajectory
    truth = read_tum(DEMO / "truth" / "trajectory.tum")
    ours = evaluate_trajectories(read_tum(tmp_path / "refine" / "trajectory.tum"), truth)
    paper = evaluate_trajectories(paper_trajectory, truth)
    assert ours.ate_m.rmse < 0.025  # no alignment: the map frame comes from the payloads
    assert paper.ate_m.rmse > 3 * ours.ate_m.rmse
    # The refined map is valid --map input for the next run.
    refined_map = load_map(tmp_path / "refine" / "landmarks.json")
    assert len(refined_map.landmarks) == 8
