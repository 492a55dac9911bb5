"""Recordings that lack what a run needs, and images that cannot be decoded.

Missing pieces raise :class:`RecordingError` naming what is needed and what the file has;
damaged images raise it from ``decode_image`` with the reason (the detector counts them).
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest

from qrgraph.cli import main
from qrgraph.errors import RecordingError
from qrgraph.io.recording import Recording, open_recording
from qrgraph.io.ros import COMPRESSED_IMAGE, IMAGE, decode_image
from qrgraph.io.session import (
    TopicChoice,
    discover,
    require_calibrations,
    require_camera_frames,
    require_observations,
)
from qrgraph.io.tf import TfTree
from qrgraph.io.writer import RecordingWriter, header_msg
from qrgraph.types import CameraCalibration

if TYPE_CHECKING:
    from collections.abc import Callable

ROOT = Path(__file__).parents[2]
DEMO = ROOT / "recordings" / "demo" / "session.mcap"
TAGSLAM_22 = ROOT / "tests" / "data" / "tagslam" / "test_22" / "session.mcap"
GREY = np.full((8, 10), 128, dtype=np.uint8)


def _cal(frame_id: str = "cam0") -> CameraCalibration:
    K = np.array([[400.0, 0.0, 4.5], [0.0, 400.0, 3.5], [0.0, 0.0, 1.0]])
    return CameraCalibration(
        frame_id=frame_id,
        width_px=10,
        height_px=8,
        K=K,
        distortion_model="plumb_bob",
        D=np.zeros(5),
    )


def _record(tmp_path: Path, write: Callable[[RecordingWriter], None]) -> Recording:
    path = tmp_path / "r.mcap"
    with RecordingWriter(path) as w:
        write(w)
    return open_recording(path)


def test_the_demo_and_tagslam_have_everything() -> None:
    for path in (DEMO, TAGSLAM_22):
        recording = open_recording(path)
        tf = TfTree.from_recording(recording)
        layout = discover(recording, tf=tf)
        require_observations(layout, recording)
        require_calibrations(layout)
        require_camera_frames(layout, tf)


def test_no_images_or_detections_names_the_topics_present(tmp_path: Path) -> None:
    def write(w: RecordingWriter) -> None:
        for i in range(3):
            w.write_odometry("/odom", 10 + i, "odom", "base_link", np.eye(4))
        w.write_tf(10, [("base_link", "cam0", np.eye(4))], static=True)

    recording = _record(tmp_path, write)
    layout = discover(recording)
    with pytest.raises(
        RecordingError,
        match=r"r\.mcap has no topic of images \(sensor_msgs/msg/CompressedImage,"
        r" sensor_msgs/msg/Image\) or detections \(apriltag_msgs/msg/AprilTagDetectionArray\);"
        r" topics present: \['/odom \(nav_msgs/msg/Odometry, 3 msgs\)', '/tf_static"
        r" \(tf2_msgs/msg/TFMessage, 1 msgs\)'\]$",
    ):
        require_observations(layout, recording)


def test_a_split_file_holding_the_only_images_is_lost(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    with RecordingWriter(path, chunk_size=1 << 20) as w:
        w.write_odometry("/odom", 5, "odom", "base_link", np.eye(4))
    folder = tmp_path / "bag"
    folder.mkdir()
    shutil.copy(path, folder / "bag_0.mcap")
    with RecordingWriter(folder / "bag_1.mcap") as w:
        w.write_compressed_image("/cam0/image_raw/compressed", 10, "cam0", GREY)
    data = (folder / "bag_1.mcap").read_bytes()
    (folder / "bag_1.mcap").write_bytes(b"garbage!" + data[8:])  # its magic is gone
    recording = open_recording(folder)
    assert recording.damage.files_unreadable == 1
    with pytest.raises(RecordingError, match=r"has no topic of images .*topics present: \['/odom"):
        require_observations(discover(recording), recording)


def test_no_camera_info_and_no_camera_info_file_names_the_camera(tmp_path: Path) -> None:
    def write(w: RecordingWriter) -> None:
        w.write_tf(
            1, [("base_link", "cam0", np.eye(4)), ("base_link", "cam1", np.eye(4))], static=True
        )
        w.write_compressed_image("/cam0/image_raw/compressed", 1, "cam0", GREY)
        w.write_compressed_image("/cam1/image_raw/compressed", 1, "cam1", GREY)
        w.write_camera_info("/cam1/camera_info", 1, _cal("cam1"))

    recording = _record(tmp_path, write)
    with pytest.raises(
        RecordingError,
        match=r"^cameras without a calibration: 'cam0' \(/cam0/image_raw/compressed; CameraInfo"
        r" none\); give each a calibration with --camera-info FILE \(a ROS camera_info YAML;"
        r" CAMERA=FILE when there are several cameras\)$",
    ):
        require_calibrations(discover(recording))
    require_calibrations(discover(recording, TopicChoice(calibrations={"cam0": _cal()})))


def test_an_uncalibrated_camera_info_is_named_before_any_detection(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # before 2026-12-20 (second session) refine detected every frame, then said "no usable
    # detections" without the reason
    def write(w: RecordingWriter) -> None:
        w.write_tf(1, [("base_link", "cam0", np.eye(4))], static=True)
        w.write_compressed_image("/cam0/image_raw/compressed", 1, "cam0", GREY)
        zeros = {"k": [0.0] * 9, "p": [0.0] * 12, "d": [], "distortion_model": ""}
        info = {"header": header_msg(1, "cam0"), "height": 8, "width": 10, **zeros}
        w.write("/cam0/camera_info", "sensor_msgs/msg/CameraInfo", info, 1)

    recording = _record(tmp_path, write)
    out = tmp_path / "out"
    assert main(["refine", str(recording.path), "--out", str(out)]) == 1
    assert (
        "cameras without a calibration: 'cam0' (/cam0/image_raw/compressed; CameraInfo"
        " /cam0/camera_info: the camera is uncalibrated: its CameraInfo k is all zeros;"
        " calibrate it or give a calibration file (--camera-info FILE)); give each"
    ) in capsys.readouterr().err
    assert not (out / "detections.jsonl").exists()


def test_a_camera_frame_missing_in_tf_names_frame_base_and_frames(tmp_path: Path) -> None:
    def write(w: RecordingWriter) -> None:
        w.write_tf(1, [("base_link", "imu", np.eye(4)), ("rig", "cam1", np.eye(4))], static=True)
        w.write_compressed_image("/cam0/image_raw/compressed", 1, "cam0", GREY)

    recording = _record(tmp_path, write)
    tf = TfTree.from_recording(recording)
    layout = discover(recording, tf=tf)
    with pytest.raises(
        RecordingError,
        match=r"^camera 'cam0' is in frame 'cam0', which is not in tf; the camera mounting"
        r" T_base_link_cam0 is needed \(base frame 'base_link'\); tf frames present:"
        r" \['base_link', 'cam1', 'imu', 'rig'\]$",
    ):
        require_camera_frames(layout, tf)


@pytest.mark.parametrize("command", ["refine", "baseline"])
def test_the_commands_name_a_camera_frame_missing_in_tf(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # before 2026-12-20 (second session): "tf has no chain from 'base_link' to camera frame
    # ''" from refine, "frame '' is not in tf" from baseline, for images without a frame_id
    def write(w: RecordingWriter) -> None:
        w.write_tf(1, [("base_link", "imu", np.eye(4))], static=True)
        w.write_camera_info("/cam0/camera_info", 1, _cal(""))
        w.write_compressed_image("/cam0/image_raw/compressed", 1, "", GREY)

    recording = _record(tmp_path, write)
    assert main([command, str(recording.path), "--out", str(tmp_path / "out")]) == 1
    assert (
        "camera 'cam0' has no frame_id in its messages; the camera mounting T_base_link_cam is"
        " needed (base frame 'base_link'); tf frames present: ['base_link', 'imu']"
    ) in capsys.readouterr().err


def test_a_camera_frame_not_linked_to_the_base_is_refused(tmp_path: Path) -> None:
    def write(w: RecordingWriter) -> None:
        w.write_tf(1, [("base_link", "imu", np.eye(4)), ("rig", "cam0", np.eye(4))], static=True)
        w.write_apriltag_detections("/cam0/tags", 1, "cam0", [])

    recording = _record(tmp_path, write)
    tf = TfTree.from_recording(recording)
    with pytest.raises(
        RecordingError,
        match=r"^camera 'cam0' is in frame 'cam0', which tf does not link to 'base_link';",
    ):
        require_camera_frames(discover(recording, tf=tf), tf)
    footprint = discover(recording, TopicChoice(base_frame="base_footprint"), tf=tf)
    with pytest.raises(RecordingError, match=r"but tf has no base frame 'base_footprint'"):
        require_camera_frames(footprint, tf)


# --------------------------------------------------------------------------- images


def _demo_jpeg() -> tuple[Any, bytes]:
    first = open_recording(DEMO).first_message("/camera/image_raw/compressed")
    assert first is not None
    return first.message, bytes(first.message.data)


@pytest.mark.parametrize(
    ("damage", "reason"),
    [
        (
            "cut in half",
            r"cannot decode the 'jpeg' compressed image \(21325 bytes\); expected JPEG",
        ),
        ("last byte lost", r"cannot decode the 'jpeg' compressed image \(42650 bytes\)"),
        ("start-of-image flipped", r"cannot decode the 'jpeg' compressed image \(42651 bytes\)"),
        ("emptied", r"compressed image data is empty \(format 'jpeg'\)"),
    ],
)
def test_damaged_jpeg_bytes_of_the_demo_are_refused_with_the_reason(
    damage: str, reason: str
) -> None:
    message, data = _demo_jpeg()
    assert len(data) == 42651
    damaged = {
        "cut in half": data[: len(data) // 2],
        "last byte lost": data[:-1],
        "start-of-image flipped": b"\xff\x00" + data[2:],
        "emptied": b"",
    }[damage]
    assert decode_image(message, COMPRESSED_IMAGE, "/camera").shape == (540, 960)
    message.data = damaged
    with pytest.raises(RecordingError, match=rf"^/camera/image_raw/compressed: {reason}"):
        decode_image(message, COMPRESSED_IMAGE, "/camera/image_raw/compressed")


def test_zeroed_jpeg_entropy_data_still_decodes() -> None:
    # libjpeg only warns about corrupt entropy-coded data ("Corrupt JPEG data"): the image is
    # returned, damaged, and the detector finds what it can in it.
    message, data = _demo_jpeg()
    middle = len(data) // 2
    message.data = data[:middle] + bytes(50) + data[middle + 50 :]
    assert decode_image(message, COMPRESSED_IMAGE, "/camera").shape == (540, 960)


def test_raw_images_with_a_bad_encoding_or_size_are_refused_when_read(tmp_path: Path) -> None:
    def write(w: RecordingWriter) -> None:
        base = {"height": 8, "width": 10, "is_bigendian": 0, "step": 10}
        good = base | {"header": header_msg(1, "cam0"), "encoding": "mono8", "data": GREY.tobytes()}
        w.write("/cam0/image_raw", IMAGE, good, 1)
        w.write("/cam0/image_raw", IMAGE, good | {"encoding": "32FC1"}, 2)
        w.write("/cam0/image_raw", IMAGE, good | {"data": GREY.tobytes()[:-10]}, 3)
        w.write("/cam0/image_raw", IMAGE, good | {"step": 5}, 4)

    recording = _record(tmp_path, write)
    outcomes = []
    for m in recording.messages(["/cam0/image_raw"]):
        try:
            outcomes.append(decode_image(m.message, m.msg_type, m.topic).shape)
        except RecordingError as err:
            outcomes.append(str(err))
    assert outcomes == [
        (8, 10),
        (
            "/cam0/image_raw: image encoding '32FC1' is not supported; expected one of"
            " ['mono8', '8UC1', 'mono16', '16UC1', 'bgr8', '8UC3', 'rgb8', 'bgra8', '8UC4',"
            " 'rgba8', 'bayer_rggb8', 'bayer_bggr8', 'bayer_gbrg8', 'bayer_grbg8', 'yuv422',"
            " 'uyvy', 'yuv422_yuy2', 'yuyv']"
        ),
        "/cam0/image_raw: image data is 70 bytes, expected 8*10 = 80",
        "/cam0/image_raw: step is 5 bytes, less than width*1 = 10",
    ]
