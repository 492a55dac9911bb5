"""Scale: detection streams, so its peak memory does not grow with the number of frames.

The reduced version of ``scripts/bench.py scale`` (which refines a 2-hour session): two
recordings of raw 1280x720 frames (one QR code each), one four times longer than the other,
detected by ``qrgraph detect`` in subprocesses whose peak RSS is read with ``os.wait4``. Were
frames kept, the longer run would hold about 80 MiB more.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from qrgraph.io.writer import RecordingWriter
from qrgraph.sim.scene import make_calibration

pytestmark = pytest.mark.slow  # two detection runs in subprocesses, 8 s

ROOT = Path(__file__).parents[2]
CLI = "import sys; from qrgraph.cli import main; sys.exit(main())"
T0 = 1_700_000_000_000_000_000
WIDTH, HEIGHT = 1280, 720


def _frame() -> np.ndarray:
    code = cv2.QRCodeEncoder.create().encode('{"id": 7, "size": 0.1}')
    code = cv2.resize(code, None, fx=8, fy=8, interpolation=cv2.INTER_NEAREST)
    image = np.full((HEIGHT, WIDTH), 255, dtype=np.uint8)
    image[200 : 200 + code.shape[0], 400 : 400 + code.shape[1]] = code
    return image


def _session(path: Path, frames: int) -> int:
    """A recording of ``frames`` raw mono8 frames at 30 Hz; returns its image bytes."""
    image = _frame()
    with RecordingWriter(path) as writer:
        calibration = make_calibration("cam0", width_px=WIDTH, height_px=HEIGHT, hfov_deg=70.0)
        writer.write_camera_info("/cam0/camera_info", T0, calibration)
        for i in range(frames):
            stamp = T0 + i * 33_333_333
            writer.write_image("/cam0/image_raw", stamp, "cam0", image, "mono8")
    return frames * image.nbytes


def _detect_peak_rss_mib(recording: Path, out: Path) -> tuple[float, dict[str, object]]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-c", CLI, "detect", str(recording), "--out", str(out), "--no-cache"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    assert proc.returncode == 0
    summary = json.loads((out / "detections.summary.json").read_text())
    return usage.ru_maxrss / 1024.0, summary


def test_detection_memory_does_not_grow_with_the_frame_count(tmp_path: Path) -> None:
    short_bytes = _session(tmp_path / "short.mcap", 30)
    long_bytes = _session(tmp_path / "long.mcap", 120)
    short_mib, short = _detect_peak_rss_mib(tmp_path / "short.mcap", tmp_path / "a")
    long_mib, long = _detect_peak_rss_mib(tmp_path / "long.mcap", tmp_path / "b")
    assert (short["frames"], long["frames"]) == (30, 120)
    assert (short["detections"], long["detections"]) == (30, 120)
    more_mib = (long_bytes - short_bytes) / 2**20
    assert more_mib > 75
    assert long_mib - short_mib < 0.15 * more_mib
