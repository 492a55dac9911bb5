"""Under-constrained or disconnected sessions: ``qrgraph refine`` says what to add, in one line.

Each session is a real recording (AprilTag detections of a synthetic ring, written to MCAP)
refined by the ``qrgraph`` command in a subprocess: the exit code is 1, stderr is one line
naming what is missing and what to add, there is no traceback (GTSAM's or any other), and no
output is written.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

from qrgraph.api.refine import refine
from qrgraph.errors import GraphError
from qrgraph.io.writer import RecordingWriter, header_msg
from qrgraph.sim.truth import load_truth
from qrgraph.types import CameraCalibration
from tests.synthetic import synthetic_session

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


@pytest.mark.slow
def test_a_group_nothing_anchors_is_left_out_named_and_the_rest_solved(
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
    result = qrgraph("refine", recording, "--out", out, "--map", map_path)
    assert result.returncode == 0, result.stderr
    assert "no landmark of known position anchors them" in result.stdout
    summary = json.loads((out / "summary.json").read_text())
    (group,) = summary["unanchored_groups"]
    assert group["frames"] == len({d.stamp_ns for d in far})
    assert group["detections"] == len(far)
    assert sorted(group["landmarks"]) == sorted({d.landmark_id for d in far})
    assert summary["counts"]["landmarks"] == problem.n_landmarks
    (found,) = [f for f in summary["findings"] if f["kind"] == "unanchored_groups"]
    assert (found["severity"], found["data"]["groups"]) == ("warning", 1)


@pytest.mark.slow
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


@pytest.mark.slow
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


IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"


@pytest.mark.slow
def test_a_session_whose_every_frame_is_skipped_says_why(tmp_path: Path) -> None:
    K = np.array([[400.0, 0.0, 319.5], [0.0, 400.0, 239.5], [0.0, 0.0, 1.0]])
    cal = CameraCalibration(
        frame_id="cam0_optical", width_px=640, height_px=480, K=K, distortion_model="plumb_bob",
        D=np.zeros(5),
    )
    recording = tmp_path / "broken_images.mcap"
    with RecordingWriter(recording) as w:
        w.write_tf(1, [("base_link", "cam0_optical", np.eye(4))], static=True)
        w.write_camera_info("/cam0/camera_info", 1, cal)
        for i in range(3):  # the JPEG bytes were lost: every frame is undecodable
            header = header_msg(10 + i, "cam0_optical")
            message = {"header": header, "format": "jpeg", "data": b"?"}
            w.write("/cam0/image_raw/compressed", IMAGE_TYPE, message, 10 + i)
    out = tmp_path / "out"
    _refuses(
        qrgraph("refine", recording, "--out", out),
        r"has no usable detections \(cameras: \['cam0'\]\); 0 frames detected in, 0 codes"
        r" decoded, 0 detections; frames skipped: cannot decode the 'jpeg' compressed image"
        r" \(N bytes\); expected JPEG or PNG data: 3",
        out,
    )


@pytest.mark.slow
@pytest.mark.parametrize(("unit", "scale"), [("mm", 1000.0), ("ft", 1 / 0.3048)])
def test_a_map_in_other_units_is_refused_not_solved_into_nonsense(
    unit: str, scale: float, tmp_path: Path, tag_session: Callable[..., tuple[Path, Path]]
) -> None:
    # the residuals' RMS (558 sigmas for this ring in feet) or most landmarks reprojecting
    # far off (the bundled demo in feet: 8 of 8, median 50 px): either says it does not fit
    found = (
        r"(its residuals are [\d.e+]+ sigmas RMS|\d+ of its \d+ landmarks reproject far"
        r"|the odometry's \(/odom\) distances are [+-]\d+ % off)"
    )
    problem, truth = synthetic_session(60, seed=5)
    recording, map_path = tag_session(tmp_path, problem, truth, problem.detections)
    document = json.loads(map_path.read_text())
    for landmark in document["landmarks"]:
        if "position_m" in landmark:
            landmark["position_m"] = [scale * v for v in landmark["position_m"]]
    other = tmp_path / f"map_{unit}.json"
    other.write_text(json.dumps(document))
    out = tmp_path / "out"
    _refuses(
        qrgraph("refine", recording, "--out", out, "--map", other),
        rf"the solution does not fit the measurements: {found}.* Check the map"
        rf" \(.*map_{unit}\.json\), the payloads' positions and units \(the map is in metres",
        out,
    )
    assert qrgraph("refine", recording, "--out", out, "--map", map_path).returncode == 0


def test_two_labels_printed_with_one_id_are_named_in_the_error() -> None:
    # The demo with label '5' reprinted as '1' (5 m away on another wall): before 2026-12-20
    # (second session) the run ended in the misfit error alone
    demo = ROOT / "recordings" / "demo"
    dets = load_truth(demo).detections(sigma_px=0.5, seed=0)
    one = next(d.payload for d in dets if d.landmark_id == "1")
    twice = [replace(d, landmark_id="1", payload=one) if d.landmark_id == "5" else d for d in dets]
    with pytest.raises(GraphError, match=r"does not fit the measurements: ") as err:
        refine(demo / "session.mcap", detections=lambda _rec, _layout: twice)
    said = str(err.value)
    assert re.search(r"landmark '1' is seen in two places 5\.\d m apart by the odometry", said)
