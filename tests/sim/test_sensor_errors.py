"""Simulated sensor errors: a wrong published CameraInfo and late image stamps."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING

import numpy as np
import pytest

from qrgraph.cli import main
from qrgraph.io.recording import open_recording
from qrgraph.io.session import discover
from qrgraph.io.tum import read_tum
from qrgraph.sim.truth import load_truth

if TYPE_CHECKING:
    from pathlib import Path

pytestmark = pytest.mark.slow  # both tests render a session


def test_simulate_flags_publish_a_wrong_camera_info_and_late_stamps(tmp_path: Path) -> None:
    out = tmp_path / "s"
    flags = ["--info-fx-error-pct", "2", "--info-cx-error-px", "5", "--info-k1-error", "0.03"]
    argv = ["simulate", "--out", str(out), "--duration-s", "2", "--rate-hz", "2", *flags]
    argv += ["--image-delay-ms", "30"]
    assert main(argv) == 0
    truth = load_truth(out)
    true_cal = truth.cameras[0].calibration
    (rig,) = json.loads((out / "truth" / "rig.json").read_text())["cameras"]
    assert rig["image_delay_ns"] == 30_000_000
    published = np.array(rig["published_K"])
    assert published[0, 0] == 1.02 * true_cal.fx
    assert published[1, 1] == true_cal.fy
    assert published[0, 2] == true_cal.cx + 5
    assert rig["published_D"][0] == true_cal.D[0] + 0.03
    recording = open_recording(out / "session.mcap")
    (camera,) = discover(recording).cameras
    assert camera.calibration is not None
    np.testing.assert_array_equal(camera.calibration.K, published)
    # corners.csv carries the image stamps, trajectory.tum the capture times, 30 ms earlier
    image_stamps = sorted({row.stamp_ns for row in truth.corners})
    capture = read_tum(out / "truth" / "trajectory.tum").stamps_ns
    assert set(image_stamps) <= {int(t) + 30_000_000 for t in capture}


def test_simulate_without_error_flags_publishes_the_truth(tmp_path: Path) -> None:
    out = tmp_path / "s"
    assert main(["simulate", "--out", str(out), "--duration-s", "1", "--rate-hz", "2"]) == 0
    (rig,) = json.loads((out / "truth" / "rig.json").read_text())["cameras"]
    assert rig["published_K"] == rig["K"]
    assert rig["published_D"] == rig["D"]
    assert rig["image_delay_ns"] == 0
