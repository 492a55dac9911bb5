"""Discovering cameras, odometry and online poses, and the ``inspect`` report."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from qrgraph.errors import RecordingError
from qrgraph.geometry import make_T
from qrgraph.io import ros
from qrgraph.io.inspect import format_inspect, inspect_recording
from qrgraph.io.recording import Recording, open_recording
from qrgraph.io.session import TopicChoice, discover, require_image_sizes, topic_namespace
from qrgraph.io.writer import RecordingWriter, header_msg
from qrgraph.types import CameraCalibration, Detection, Finding, of_kind

TAGSLAM = Path(__file__).parents[1] / "data" / "tagslam"
GREY = np.full((480, 640), 128, np.uint8)


def _cal(frame_id: str, model: str = "plumb_bob", width: int = 640, height: int = 480) -> Any:
    D = np.zeros(4 if model == "equidistant" else 5)
    K = np.array([[400.0, 0.0, (width - 1) / 2], [0.0, 400.0, (height - 1) / 2], [0, 0, 1.0]])
    return CameraCalibration(
        frame_id=frame_id, width_px=width, height_px=height, K=K, distortion_model=model, D=D
    )


def _kinds(findings: tuple[Finding, ...]) -> list[tuple[str, str, str]]:
    """``(kind, severity, subject)`` of each finding."""
    return [(f.kind, f.severity, f.subject) for f in findings]


def _record(tmp_path: Path, write: Any, name: str = "r.mcap") -> Recording:
    path = tmp_path / name
    with RecordingWriter(path) as w:
        write(w)
    return open_recording(path)


# --------------------------------------------------------------------------- tagslam


@pytest.mark.parametrize(
    ("test", "model", "size"),
    [
        ("test_1", "equidistant", (1280, 1024)),
        ("test_16", "plumb_bob", (1280, 1024)),
        ("test_17", "plumb_bob", (1280, 1024)),
        ("test_22", "equidistant", (800, 848)),  # as recorded: width and height are swapped
    ],
)
def test_tagslam_sessions_are_discovered(test: str, model: str, size: tuple[int, int]) -> None:
    recording = open_recording(TAGSLAM / test / "session.mcap")
    layout = discover(recording)
    (camera,) = layout.cameras
    assert camera.name == "cam0"
    assert camera.frame_id == "cam0"
    assert camera.detection_topic == "/cam0/tags"
    assert camera.image_topic is None
    assert camera.info_topic == "/cam0/camera_info"
    assert camera.calibration is not None
    assert camera.calibration.distortion_model == model
    assert (camera.calibration.width_px, camera.calibration.height_px) == size
    assert camera.calibration.D.shape == ((4,) if model == "equidistant" else (5,))
    assert layout.online_topics == ()
    assert layout.findings == ()
    if test == "test_22":
        assert layout.odom_topic == "/odom"
        assert layout.tf_frames == ("base_link", "cam0", "camera_pose_frame")
    else:
        assert layout.odom_topic is None
        assert layout.tf_frames == ("base_link", "cam0")


def test_tagslam_test_22_inspect_reports_odometry_and_the_swapped_size() -> None:
    report = inspect_recording(TAGSLAM / "test_22" / "session.mcap")
    assert report.odometry is not None
    assert report.odometry.topic == "/odom"
    assert report.odometry.frame_id == "camera_odom_frame"
    assert report.odometry.child_frame_id == "camera_pose_frame"
    assert not report.odometry.child_is_base
    assert report.odometry.child_connected_to_base
    (camera,) = report.cameras
    assert camera.connected_to_base
    assert camera.detection_count == 105
    assert camera.distinct_ids == ("2", "3")
    assert camera.corners_outside == 0
    (swapped,) = report.findings
    assert _kinds(report.findings) == [("image_size_swapped", "warning", "cam0")]
    assert swapped.data == {
        "cx": pytest.approx(421.1, abs=0.05),
        "cy": pytest.approx(400.5, abs=0.05),
        "width_px": 800,
        "height_px": 848,
    }
    text = format_inspect(report)
    assert "odometry: /odom (camera_odom_frame -> camera_pose_frame; child linked to the base" in (
        text
    )
    assert "  /odom              nav_msgs/msg/Odometry  115 msgs  3.23 Hz" in text
    assert "detections: /cam0/tags: 105 detections of 2 ids [2, 3]" in text


@pytest.mark.parametrize("test", ["test_1", "test_16", "test_17"])
def test_tagslam_inspect_reports_the_camera(test: str) -> None:
    report = inspect_recording(TAGSLAM / test / "session.mcap")
    (camera,) = report.cameras
    assert camera.connected_to_base
    assert camera.t_base_camera is not None
    assert camera.detection_count is not None
    assert camera.detection_count > 700
    assert report.findings == ()
    assert report.odometry is None
    text = format_inspect(report)
    assert "frame: cam0 (static, base_link->cam0 translation [" in text
    assert "qrgraph will use:" in text
    assert "  landmark observations of 'cam0': /cam0/tags (recorded AprilTag detections)" in text


# --------------------------------------------------------------------------- pairing


def test_namespaces_strip_the_image_and_detection_suffixes() -> None:
    assert topic_namespace("/cam0/image_raw/compressed") == "/cam0"
    assert topic_namespace("/cam0/tags") == "/cam0"
    assert topic_namespace("/cam0/camera_info") == "/cam0"
    assert topic_namespace("/stereo/left/image_rect_color") == "/stereo/left"
    assert topic_namespace("/image_raw") == "/"
    assert topic_namespace("/front/detections") == "/front"


def test_cameras_pair_with_camera_info_by_namespace(tmp_path: Path) -> None:
    def write(w: RecordingWriter) -> None:
        w.write_camera_info("/cam0/camera_info", 1, _cal("cam0_optical"))
        w.write_camera_info("/cam1/camera_info", 1, _cal("cam1_optical", "equidistant"))
        w.write_compressed_image("/cam0/image_raw/compressed", 1, "cam0_optical", GREY)
        w.write_image("/cam0/image_raw", 1, "cam0_optical", GREY, "mono8")
        w.write_apriltag_detections("/cam1/tags", 1, "cam1_optical", [])
        w.write_image("/cam1/image_rect", 1, "cam1_optical", GREY, "mono8")

    layout = discover(_record(tmp_path, write))
    cam0, cam1 = layout.cameras
    assert (cam0.name, cam0.image_topic, cam0.image_type, cam0.info_topic) == (
        "cam0",
        "/cam0/image_raw",
        "sensor_msgs/msg/Image",
        "/cam0/camera_info",
    )
    assert cam0.frame_id == "cam0_optical"
    assert (cam1.name, cam1.image_topic, cam1.detection_topic) == (
        "cam1",
        "/cam1/image_rect",
        "/cam1/tags",
    )
    assert cam1.calibration is not None
    # A rectified image is calibrated by P: no distortion.
    assert cam1.calibration.distortion_model == "plumb_bob"
    assert _kinds(layout.findings) == [
        ("image_topic_chosen", "info", "/cam0"),
        ("base_frame_not_in_tf", "warning", "base_link"),
    ]
    assert layout.findings[0].data == {
        "chosen": "/cam0/image_raw",
        "others": ["/cam0/image_raw/compressed"],
    }
    assert layout.findings[1].data == {"frames": []}


def test_cameras_pair_by_frame_id_when_namespaces_differ(tmp_path: Path) -> None:
    def write(w: RecordingWriter) -> None:
        w.write_camera_info("/calibration/front", 1, _cal("front_optical"))
        w.write_camera_info("/calibration/rear", 1, _cal("rear_optical"))
        w.write_image("/rear_camera/image", 1, "rear_optical", GREY, "mono8")
        w.write_image("/front_camera/image", 1, "front_optical", GREY, "mono8")
        w.write_image("/side_camera/image", 1, "side_optical", GREY, "mono8")

    layout = discover(_record(tmp_path, write))
    pairs = {c.name: (c.info_topic, c.frame_id) for c in layout.cameras}
    assert pairs == {
        "front_camera": ("/calibration/front", "front_optical"),
        "rear_camera": ("/calibration/rear", "rear_optical"),
        "side_camera": (None, "side_optical"),
    }
    (lacking, _no_base) = layout.findings
    assert (lacking.kind, lacking.severity, lacking.subject) == (
        "camera_without_camera_info",
        "warning",
        "side_camera",
    )
    assert lacking.data == {
        "topics": ["/side_camera/image"],
        "camera_info_topics": ["/calibration/front", "/calibration/rear"],
    }
    assert lacking.message.endswith("give its calibration with --camera-info FILE")


def test_uncalibrated_and_unused_camera_info_are_reported(tmp_path: Path) -> None:
    def write(w: RecordingWriter) -> None:
        message = {
            "header": header_msg(1, "cam0"),
            "height": 480,
            "width": 640,
            "distortion_model": "",
            "d": [],
            "k": [0.0] * 9,
            "r": [0.0] * 9,
            "p": [0.0] * 12,
            "binning_x": 0,
            "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
        }
        w.write("/cam0/camera_info", "sensor_msgs/msg/CameraInfo", message, 1)
        w.write_camera_info("/spare/camera_info", 1, _cal("spare"))
        w.write_image("/cam0/image", 1, "cam0", GREY, "mono8")

    layout = discover(_record(tmp_path, write))
    (camera,) = layout.cameras
    assert camera.info_topic == "/cam0/camera_info"
    assert camera.calibration is None
    assert _kinds(layout.findings)[:-1] == [
        ("camera_info_unpaired", "info", "/spare/camera_info"),
        ("camera_info_unusable", "warning", "/cam0/camera_info"),
    ]
    assert "its CameraInfo k is all zeros" in layout.findings[1].message  # what is wrong


def test_camera_names_stay_unique(tmp_path: Path) -> None:
    def write(w: RecordingWriter) -> None:
        w.write_image("/left/cam/image_raw", 1, "l", GREY, "mono8")
        w.write_image("/right/cam/image_raw", 1, "r", GREY, "mono8")
        w.write_image("/image_raw", 1, "c", GREY, "mono8")

    names = [c.name for c in discover(_record(tmp_path, write)).cameras]
    assert names == ["camera", "left_cam", "right_cam"]


# --------------------------------------------------------------------------- overrides


def _mixed(tmp_path: Path) -> Recording:
    def write(w: RecordingWriter) -> None:
        w.write_camera_info("/cam0/camera_info", 1, _cal("cam0"))
        w.write_camera_info("/other/info", 1, _cal("cam0"))
        w.write_image("/cam0/image", 1, "cam0", GREY, "mono8")
        w.write_apriltag_detections("/cam0/tags", 1, "cam0", [])
        for i in range(3):
            w.write_odometry("/wheel/odom", 10 + i, "odom", "base_link", np.eye(4))
        w.write_odometry("/visual/odom", 10, "odom", "base_link", np.eye(4))
        w.write_pose("/amcl_pose", 10, "map", np.eye(4), covariance=np.eye(6))
        w.write_pose("/goal_pose", 10, "map", np.eye(4))
        w.write_tf(1, [("base_link", "cam0", np.eye(4))], static=True)

    return _record(tmp_path, write)


def test_defaults_pick_odometry_and_online_poses_with_reasons(tmp_path: Path) -> None:
    layout = discover(_mixed(tmp_path))
    assert layout.odom_topic == "/wheel/odom"
    assert layout.online_topics == ("/amcl_pose",)
    assert _kinds(layout.findings) == [
        ("camera_info_unpaired", "info", "/other/info"),
        ("odometry_topic_chosen", "info", "/wheel/odom"),
        ("pose_topic_ignored", "info", "/goal_pose"),
    ]
    assert layout.findings[1].data == {"candidates": ["/visual/odom", "/wheel/odom"]}
    (camera,) = layout.cameras
    assert (camera.image_topic, camera.detection_topic) == ("/cam0/image", "/cam0/tags")


def test_overrides_replace_the_defaults(tmp_path: Path) -> None:
    recording = _mixed(tmp_path)
    choice = TopicChoice(
        image_topics=[],
        detection_topics=["/cam0/tags"],
        info_topics={"/cam0/tags": "/other/info"},
        odom_topic="/visual/odom",
        online_topics=["/goal_pose"],
    )
    layout = discover(recording, choice)
    (camera,) = layout.cameras
    assert (camera.image_topic, camera.detection_topic, camera.info_topic) == (
        None,
        "/cam0/tags",
        "/other/info",
    )
    assert layout.odom_topic == "/visual/odom"
    assert layout.online_topics == ("/goal_pose",)
    assert discover(recording, TopicChoice(odom_topic="")).odom_topic is None


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        (
            {"image_topics": ["/cam0/image_raw"]},
            (
                r"^image topic '/cam0/image_raw' is not in .*r\.mcap; image topics present"
                r" \(sensor_msgs/msg/CompressedImage, sensor_msgs/msg/Image\): \['/cam0/image'\]$"
            ),
        ),
        (
            {"detection_topics": ["/cam0/image"]},
            (
                r"^detection topic '/cam0/image' has type 'sensor_msgs/msg/Image' in .*; detection"
                r" topics present \(apriltag_msgs/msg/AprilTagDetectionArray\): \['/cam0/tags'\]$"
            ),
        ),
        (
            {"odom_topic": "/odom"},
            (
                r"^odometry topic '/odom' is not in .*; odometry topics present"
                r" \(nav_msgs/msg/Odometry\): \['/visual/odom', '/wheel/odom'\]$"
            ),
        ),
        (
            {"online_topics": ["/amcl"]},
            r"^online pose topic '/amcl' is not in .*: \['/amcl_pose', '/goal_pose'\]$",
        ),
        (
            {"info_topics": ["/cam0/info"]},
            r"^CameraInfo topic '/cam0/info' is not in .*: \['/cam0/camera_info', '/other/info'\]$",
        ),
        (
            {"info_topics": {"/cam0/tag": "/other/info"}},
            r"^image or detection topic '/cam0/tag' is not in ",
        ),
    ],
)
def test_override_topics_that_do_not_exist_are_refused(
    tmp_path: Path, overrides: dict[str, Any], match: str
) -> None:
    with pytest.raises(RecordingError, match=match):
        discover(_mixed(tmp_path), TopicChoice(**overrides))


def test_odom_is_preferred_among_several(tmp_path: Path) -> None:
    def write(w: RecordingWriter) -> None:
        w.write_odometry("/odom", 1, "odom", "base_link", np.eye(4))
        for i in range(4):
            w.write_odometry("/odometry/filtered", 2 + i, "odom", "base_link", np.eye(4))

    recording = _record(tmp_path, write)
    layout = discover(recording)
    assert layout.odom_topic == "/odom"
    assert not of_kind(layout.findings, "odometry_topic_chosen")
    assert _kinds(layout.findings)[0] == ("no_camera_topics", "warning", str(recording.path))


# --------------------------------------------------------------------------- inspect


def _inspected_recording(tmp_path: Path) -> Path:
    path = tmp_path / "session.mcap"
    corners = np.array([[10.0, 10.0], [50.0, 10.0], [50.0, 50.0], [10.0, 50.0]])
    far = corners + np.array([120.0, 0.0])  # past the 100 px width
    with RecordingWriter(path) as w:
        w.write_tf(
            1_000_000_000, [("base_link", "cam0", make_T(np.eye(3), [0.0, 0.0, 0.25]))], static=True
        )
        w.write_tf(1_000_000_000, [("base_link", "cam1", np.eye(4))], static=True)
        for i in range(11):
            stamp = 1_000_000_000 + i * 100_000_000
            w.write_camera_info("/cam0/camera_info", stamp, _cal("cam0", width=100, height=80))
            w.write_compressed_image("/cam1/image_raw/compressed", stamp, "cam1", GREY)
            dets = [
                Detection(
                    stamp_ns=stamp,
                    camera="cam0",
                    family="36h11",
                    landmark_id=str(i % 3),
                    corners_px=far if i == 5 else corners,
                )
            ]
            w.write_apriltag_detections("/cam0/tags", stamp, "cam0", dets)
            w.write_odometry("/odom", stamp, "odom", "base_link", np.eye(4))
        w.write_pose("/amcl_pose", 1_000_000_000, "map", np.eye(4), covariance=np.eye(6))
        w.write("/chatter", "std_msgs/msg/Header", header_msg(5, "x"), 1_000_000_000)
    return path


def test_inspect_streams_without_decoding_images(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = _inspected_recording(tmp_path)

    def refuse(*_args: object) -> None:
        msg = "inspect must not decode images"
        raise AssertionError(msg)

    monkeypatch.setattr(ros, "decode_image", refuse)
    monkeypatch.setattr(ros.cv2, "imdecode", refuse)
    report = inspect_recording(path)
    cam0, cam1 = report.cameras
    assert cam0.detection_count == 11
    assert cam0.distinct_ids == ("0", "1", "2")
    assert cam0.corners_outside == 1
    assert cam0.t_base_camera is not None
    np.testing.assert_allclose(cam0.t_base_camera, [0.0, 0.0, 0.25])
    assert cam1.message_count == 11
    assert cam1.detection_count is None
    assert report.odometry is not None
    assert report.odometry.child_is_base
    assert report.duration_ns == 1_000_000_000
    assert _kinds(report.findings) == [
        ("camera_without_camera_info", "warning", "cam1"),
        ("corners_outside_image", "warning", "cam0"),
        ("unused_topic", "info", "/chatter"),
    ]
    assert report.findings[1].data == {
        "detections_outside": 1,
        "detections": 11,
        "corner_span_uv": [10.0, 170.0, 10.0, 50.0],
        "width_px": 100,
        "height_px": 80,
    }


def test_format_inspect_says_what_will_be_used_for_what(tmp_path: Path) -> None:
    text = format_inspect(inspect_recording(_inspected_recording(tmp_path)))
    expected = [
        "start (log time): 1.000000000 s, duration: 1.000 s",
        "  /cam0/camera_info           sensor_msgs/msg/CameraInfo  11 msgs  10.00 Hz",
        "  cam0:",
        "    detections: /cam0/tags: 11 detections of 3 ids [0, 1, 2]",
        "    calibration: 100x80 px, plumb_bob",
        "      fx 400.000  fy 400.000  cx 49.500  cy 39.500",
        "      D [0 0 0 0 0]",
        "    frame: cam0 (static, base_link->cam0 translation [0.0000, 0.0000, 0.2500] m)",
        "  cam1:",
        "    images: /cam1/image_raw/compressed (sensor_msgs/msg/CompressedImage, 11 messages)",
        "    calibration: none",
        "odometry: /odom (odom -> base_link; child is the base frame)",
        "online poses: /amcl_pose",
        "tf frames: base_link, cam0, cam1",
        "qrgraph will use:",
        "  landmark observations of 'cam0': /cam0/tags (recorded AprilTag detections)",
        "  images of 'cam1' to detect codes in: /cam1/image_raw/compressed",
        "  calibration of 'cam1': none (--camera-info)",
        "  odometry between poses: /odom (odom -> base_link)",
        "  online poses to compare with: /amcl_pose",
        "notes:",
        "  - topic '/chatter' (std_msgs/msg/Header) is not used",
        "warnings:",
    ]
    lines = text.splitlines()
    for line in expected:
        assert line in lines, line


def test_inspect_takes_the_overrides_and_reports_json(tmp_path: Path) -> None:
    path = _inspected_recording(tmp_path)
    report = inspect_recording(path, TopicChoice(image_topics=[], odom_topic="", online_topics=[]))
    data = json.loads(json.dumps(report.to_json()))
    assert [c["name"] for c in data["cameras"]] == ["cam0"]
    assert data["cameras"][0]["calibration"]["width_px"] == 100
    assert data["cameras"][0]["t_base_camera"] == [0.0, 0.0, 0.25]
    assert data["cameras"][0]["distinct_ids"] == ["0", "1", "2"]
    assert data["odometry"] is None
    assert data["online_topics"] == []
    assert "warnings" not in data
    unused = [f for f in data["findings"] if f["kind"] == "unused_topic"]
    assert [f["subject"] for f in unused] == [
        "/amcl_pose",
        "/cam1/image_raw/compressed",
        "/chatter",
        "/odom",
    ]
    assert unused[0]["severity"] == "info"
    assert isinstance(unused[0]["message"], str)
    odom = next(t for t in data["topics"] if t["name"] == "/odom")
    assert odom == {
        "name": "/odom",
        "type": "nav_msgs/msg/Odometry",
        "message_count": 11,
        "rate_hz": pytest.approx(10.0),
    }
    with pytest.raises(RecordingError, match=r"^image topic '/cam9' is not in "):
        inspect_recording(path, TopicChoice(image_topics=["/cam9"]))


def test_one_camera_info_serves_topics_of_the_same_frame(tmp_path: Path) -> None:
    def write(w: RecordingWriter) -> None:
        w.write_camera_info("/cam0/camera_info", 1, _cal("cam0_optical"))
        w.write_image("/cam0/image_raw", 1, "cam0_optical", GREY, "mono8")
        w.write_apriltag_detections("/apriltag/detections", 1, "cam0_optical", [])

    layout = discover(_record(tmp_path, write))
    assert [(c.name, c.info_topic) for c in layout.cameras] == [
        ("apriltag", "/cam0/camera_info"),
        ("cam0", "/cam0/camera_info"),
    ]
    assert _kinds(layout.findings) == [("base_frame_not_in_tf", "warning", "base_link")]


def test_given_calibration_replaces_the_recorded_one() -> None:
    recording = open_recording(TAGSLAM / "test_16" / "session.mcap")
    recorded = discover(recording).cameras[0].calibration
    assert recorded is not None
    given = CameraCalibration(
        frame_id="from_file", width_px=1280, height_px=1024, K=recorded.K * [[1.02], [1.02], [1]],
        distortion_model="plumb_bob", D=np.zeros(5),
    )
    layout = discover(recording, TopicChoice(calibrations={"": given}))
    camera = layout.cameras[0]
    assert camera.calibration is not None
    assert camera.calibration.frame_id == camera.frame_id == "cam0"
    assert camera.calibration.fx == pytest.approx(1.02 * recorded.fx)
    (replaced,) = of_kind(layout.findings, "calibration_replaced")
    assert (replaced.severity, replaced.subject) == ("info", "cam0")
    assert replaced.data == {"camera_info_topic": "/cam0/camera_info"}
    with pytest.raises(RecordingError, match=r"names cameras \['cam7'\] that are not in"):
        discover(recording, TopicChoice(calibrations={"cam7": given}))


def test_images_of_another_size_than_their_calibration_are_refused(tmp_path: Path) -> None:
    def write(w: RecordingWriter) -> None:
        w.write_camera_info("/cam0/camera_info", 1, _cal("cam0_optical", width=320, height=240))
        w.write_compressed_image("/cam0/image_raw/compressed", 1, "cam0_optical", GREY)

    recording = _record(tmp_path, write)
    layout = discover(recording)
    with pytest.raises(
        RecordingError,
        match=r"camera 'cam0': the images on '/cam0/image_raw/compressed' are 640x480 \(width x"
        r" height\), but its calibration is for 320x240; give the calibration of this"
        r" resolution with --camera-info",
    ):
        require_image_sizes(recording, layout)
    require_image_sizes(recording, discover(recording, TopicChoice(calibrations={"": _cal("x")})))
