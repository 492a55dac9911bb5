"""Hard cases of the detector: inverted labels, Japanese payloads, codes cut by the image
border, frames of the wrong size, and the workers' default."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import segno

from qrgraph.detection.frame import CUT_BY_BORDER, check_views, detect_frame
from qrgraph.detection.report import DetectTally
from qrgraph.detection.stream import (
    OTHER_SIZE_KIND,
    DetectSettings,
    _Job,
    _run_job,
    _tallied,
    default_workers,
    detect_recording_rows,
)
from qrgraph.errors import RecordingError
from qrgraph.io.recording import open_recording
from qrgraph.io.ros import COMPRESSED_IMAGE, compressed_image_size, decode_image
from qrgraph.io.session import discover
from qrgraph.sim.scene import make_calibration

from .conftest import Code, code_pose, render_frame

DEMO = Path(__file__).parents[2] / "recordings" / "demo" / "session.mcap"


def test_an_inverted_label_is_found_with_its_corners_in_order():
    # turned 130 deg, so that a wrong TL would put every corner far from its truth
    frame = render_frame([Code("LM-3", 0.1, code_pose(roll_deg=130, t=(0.0, 0.0, 0.3)))], seed=4)
    inverted = np.ascontiguousarray(255 - frame.image)
    result = detect_frame(inverted, stamp_ns=0, camera="c", calibration=frame.calibration)
    (det,) = result.detections
    assert det.landmark_id == "LM-3"
    assert result.qualities[0].refined
    error = np.linalg.norm(det.corners_px - frame.views[0].corners_px, axis=1)
    assert error.max() < 0.15
    assert det.sigma_px < 0.2


def _symbol_image(qr: segno.QRCode, module_px: int = 5) -> np.ndarray:
    grid = np.where(np.array(qr.matrix, dtype=np.uint8), 0, 255).astype(np.uint8)
    grid = np.pad(grid, 4, constant_values=255)
    image = cv2.resize(grid, None, fx=module_px, fy=module_px, interpolation=cv2.INTER_NEAREST)
    return np.asarray(image, dtype=np.uint8)


def test_a_japanese_id_in_kanji_mode_is_read_as_its_characters():
    # 100 characters: 200 Shift_JIS bytes, which read as Latin-1 were "too long" noise
    text = ("東京駅八重洲中央口改札前案内板" * 7)[:100]
    qr = segno.make_qr(text, error="m")
    assert qr.mode == "kanji"
    result = detect_frame(_symbol_image(qr), stamp_ns=0, camera="c")
    assert result.rejections == ()
    (det,) = result.detections
    assert det.landmark_id == text
    assert det.payload == text.encode("utf-8")


def test_a_code_cut_by_the_border_is_kept_for_its_payload_but_not_as_a_view():
    frame = render_frame([Code("LM-3", 0.1, code_pose(roll_deg=5, t=(0.0, 0.0, 0.3)))], seed=3)
    truth = frame.views[0].corners_px
    right = int(truth[:, 0].max()) - 1  # the BR corner 1.4 px outside the image
    cropped = np.ascontiguousarray(frame.image[:, : right + 1])
    result = detect_frame(cropped, stamp_ns=0, camera="c")
    assert result.rejections == ()
    (det,) = result.detections
    assert det.landmark_id == "LM-3"
    assert not result.qualities[0].refined
    module_px = result.qualities[0].px_per_module
    assert module_px is not None
    assert det.sigma_px >= 4.0 * module_px
    # the corners inside the image are near their truth; the gate drops the view
    error = np.linalg.norm(det.corners_px - truth, axis=1)
    assert error[[0, 1, 3]].max() < 1.5
    ((reason, _),) = check_views(det.corners_px[None], cropped.shape)  # type: ignore[misc]
    assert reason == CUT_BY_BORDER


def _png_header(width: int, height: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    crc = struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + crc


def _jpeg_header(width: int, height: int) -> bytes:
    app0 = b"\xff\xe0" + struct.pack(">H", 16) + b"JFIF\x00\x01\x01\x00\x00\x01\x00\x01\x00\x00"
    sof = b"\xff\xc0" + struct.pack(">HBHHB", 11, 8, height, width, 1) + b"\x01\x11\x00"
    return b"\xff\xd8" + app0 + sof + b"\xff\xd9"


def test_image_sizes_are_read_from_crafted_headers():
    assert compressed_image_size(_png_header(30000, 20000)) == (30000, 20000)
    assert compressed_image_size(_jpeg_header(1920, 1080)) == (1920, 1080)
    assert compressed_image_size(b"\xff\xd8\xff") is None
    assert compressed_image_size(b"GIF89a") is None
    ok, jpeg = cv2.imencode(".jpg", np.zeros((37, 53), np.uint8))
    assert ok
    assert compressed_image_size(bytes(jpeg)) == (53, 37)


def test_a_huge_image_is_not_decoded():
    msg = SimpleNamespace(format="png", data=_png_header(30000, 30000))
    with pytest.raises(RecordingError, match=r"/cam: the 'png' image is 30000x30000 by its"):
        decode_image(msg, COMPRESSED_IMAGE, "/cam")


def _job(data: bytes, width: int, height: int) -> _Job:
    header = SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=0), frame_id="cam")
    cal = make_calibration("cam", width_px=width, height_px=height, hfov_deg=70.0)
    return _Job(
        topic="/cam",
        msg_type=COMPRESSED_IMAGE,
        fields={"header": header, "format": "jpeg", "data": data},
        camera="cam",
        calibration=cal,
        settings=DetectSettings(),
    )


def test_frames_of_another_size_than_their_camera_info_are_skipped_with_a_warning():
    ok, jpeg = cv2.imencode(".jpg", np.full((108, 192), 200, np.uint8))
    assert ok
    tally = DetectTally()
    other = _run_job(_job(bytes(jpeg), 96, 54))  # 192x108 in a 96x54 stream
    huge = _run_job(_job(_png_header(30000, 30000), 96, 54))  # never decoded
    assert isinstance(other, str)
    assert isinstance(huge, str)
    assert "192x108, not the size of its CameraInfo's 96x54" in other
    assert "30000x30000, far larger than its CameraInfo's 96x54" in huge
    assert _tallied(other, tally) == []
    assert _tallied(huge, tally) == []
    assert sum(tally.frames_skipped.values()) == 2
    (finding,) = tally.findings
    assert (finding.kind, finding.severity, finding.data["frames"]) == (
        OTHER_SIZE_KIND,
        "warning",
        2,
    )
    ok_frame = _run_job(_job(bytes(jpeg), 192, 108))
    assert not isinstance(ok_frame, str)


def test_workers_default_to_the_cores_and_do_not_change_the_rows():
    assert default_workers() >= 1
    recording = open_recording(DEMO)
    layout = discover(recording)

    def rows(workers: int) -> list[tuple[object, ...]]:
        return [
            (
                r.detection.stamp_ns,
                r.detection.landmark_id,
                r.detection.corners_px.tobytes(),
                r.detection.sigma_px,
                r.quality,
            )
            for r in detect_recording_rows(recording, layout, workers=workers)
        ]

    one = rows(1)
    assert one
    assert rows(2) == one
