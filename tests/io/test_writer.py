"""The MCAP writer, read back with the mcap library alone, and its definitions checked
against a real recording."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from qrgraph.errors import OutputError
from qrgraph.geometry import T_from_xyz_quat_xyzw
from qrgraph.io.msgdefs import known_types, msgdef
from qrgraph.io.writer import RecordingWriter
from qrgraph.types import CameraCalibration, Detection, Trajectory

TAGSLAM = Path(__file__).parents[1] / "data" / "tagslam"


def _fields(text: str) -> list[str]:
    """Type and name of each field, per section; comments and default values left out."""
    lines = [line.split("#")[0].split()[:2] for line in text.splitlines()]
    return [" ".join(words) for words in lines if words and not words[0].startswith("=")]


def _read(path: Path) -> list[tuple[str, str, int, object]]:
    with path.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        return [(ch.topic, sc.name, m.log_time, dm)
                for sc, ch, m, dm in reader.iter_decoded_messages()]


@pytest.mark.parametrize("datatype", ["tf2_msgs/msg/TFMessage", "sensor_msgs/msg/CameraInfo",
                                      "apriltag_msgs/msg/AprilTagDetectionArray",
                                      "nav_msgs/msg/Odometry"])
def test_definitions_match_a_real_recording(datatype: str) -> None:
    with (TAGSLAM / "test_22" / "session.mcap").open("rb") as stream:
        schemas = make_reader(stream).get_summary().schemas.values()
    recorded = next(s for s in schemas if s.name == datatype).data.decode()
    # The same sections in the same order, field for field.
    assert _fields(msgdef(datatype)) == _fields(recorded)


def test_every_definition_is_known() -> None:
    assert "visualization_msgs/msg/MarkerArray" in known_types()
    with pytest.raises(KeyError, match="no message definition for 'foo_msgs/msg/Bar'"):
        msgdef("foo_msgs/msg/Bar")


def test_round_trip_of_every_message_kind(tmp_path: Path) -> None:
    path = tmp_path / "out.mcap"
    T = T_from_xyz_quat_xyzw([1.0, -2.0, 0.5], [0.1, 0.2, 0.3, 0.9])
    cal = CameraCalibration(frame_id="cam", width_px=64, height_px=48,
                            K=np.array([[50.0, 0, 32], [0, 51.0, 24], [0, 0, 1]]),
                            distortion_model="plumb_bob", D=np.array([-0.1, 0.01, 0, 0, 0]))
    corners = np.array([[10.0, 10.0], [20.0, 10.0], [20.0, 20.0], [10.0, 20.0]])
    traj = Trajectory(frame_id="map", child_frame_id="base_link",
                      stamps_ns=np.array([5, 6], dtype=np.int64),
                      positions_xyz=np.zeros((2, 3)),
                      orientations_quat_xyzw=np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)))
    image = (np.arange(48 * 64) % 251).astype(np.uint8).reshape(48, 64)
    cov = np.diag([1e-4, 2e-4, 3e-4, 1e-3, 2e-3, 3e-3])
    with RecordingWriter(path) as writer:
        writer.write_tf(1, [("base_link", "cam", T)], static=True)
        writer.write_camera_info("/cam/camera_info", 2, cal)
        writer.write_compressed_image("/cam/image_raw/compressed", 2, "cam", image,
                                      image_format="png")
        writer.write_image("/cam/image_raw", 2, "cam", image, "mono8")
        writer.write_odometry("/odom", 3, "odom", "base_link", T, pose_covariance=cov)
        writer.write_pose("/amcl_pose", 4, "map", T, covariance=cov)
        writer.write_pose("/pose", 4, "map", T)
        writer.write_path("/path", traj)
        writer.write_landmark_markers("/landmarks", 7, "map", [("7", T, 0.14)])
        writer.write_apriltag_detections("/cam/tags", 8, "cam", [Detection(
            stamp_ns=8, camera="cam", family="apriltag", landmark_id="3", corners_px=corners)])
    assert writer.message_count == 10
    msgs = {topic: (name, stamp, m) for topic, name, stamp, m in _read(path)}
    name, stamp, tf = msgs["/tf_static"]
    assert (name, stamp) == ("tf2_msgs/msg/TFMessage", 1)
    rot = tf.transforms[0].transform.rotation
    q = np.array([rot.x, rot.y, rot.z, rot.w])
    np.testing.assert_allclose(q, np.array([0.1, 0.2, 0.3, 0.9]) / np.linalg.norm([.1, .2, .3, .9]))
    info = msgs["/cam/camera_info"][2]
    assert (info.width, info.height, info.distortion_model) == (64, 48, "plumb_bob")
    assert info.k[0] == 50.0
    assert info.p[3] == 0.0
    png = msgs["/cam/image_raw/compressed"][2]
    assert png.format == "png"
    raw = msgs["/cam/image_raw"][2]
    assert (raw.encoding, raw.step) == ("mono8", 64)
    assert bytes(raw.data) == image.tobytes()
    odom = msgs["/odom"][2]
    assert odom.child_frame_id == "base_link"
    np.testing.assert_allclose(np.reshape(odom.pose.covariance, (6, 6)), cov)
    assert msgs["/amcl_pose"][0] == "geometry_msgs/msg/PoseWithCovarianceStamped"
    assert msgs["/pose"][0] == "geometry_msgs/msg/PoseStamped"
    assert len(msgs["/path"][2].poses) == 2
    assert [m.text for m in msgs["/landmarks"][2].markers] == ["", "7"]
    tag = msgs["/cam/tags"][2].detections[0]
    # Written back in the recorded apriltag order BL, BR, TR, TL.
    assert [(c.x, c.y) for c in tag.corners] == [(10.0, 20.0), (20.0, 20.0), (20.0, 10.0),
                                                 (10.0, 10.0)]


def test_existing_output_needs_force(tmp_path: Path) -> None:
    path = tmp_path / "out.mcap"
    path.write_bytes(b"keep me")
    with pytest.raises(OutputError, match=r"out\.mcap exists; pass force=True"):
        RecordingWriter(path)
    assert path.read_bytes() == b"keep me"


def _write_then_fail(path: Path) -> None:
    with RecordingWriter(path) as writer:
        writer.write_tf(1, [("a", "b", np.eye(4))])
        writer.write_image("/img", 2, "cam", np.zeros((4, 4, 3), np.uint8), "mono8")


def test_failed_write_leaves_no_file(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="does not match encoding"):
        _write_then_fail(tmp_path / "out.mcap")
    assert list(tmp_path.iterdir()) == []
