"""Converters from ROS 2 messages: images, CameraInfo, tf, poses and AprilTag detections."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qrgraph.errors import RecordingError
from qrgraph.geometry import (
    T_from_xyz_quat_xyzw,
    landmark_corners,
    make_T,
    project_points,
    rot_x,
    rot_y,
    rot_z,
    transform_points,
)
from qrgraph.io.recording import Recording, open_recording
from qrgraph.io.ros import (
    COMPRESSED_IMAGE,
    IMAGE,
    IMAGE_ENCODINGS,
    apriltag_detections_from_cdr,
    calibration_from_camera_info,
    decode_image,
    detections_from_apriltag,
    odometry_from_cdr,
    pose_sample,
    read_pose_stream,
    recorded_frames,
    transforms_from_tf,
)
from qrgraph.io.writer import RecordingWriter, header_msg
from qrgraph.types import CameraCalibration, Detection, info, warning

TAGSLAM = Path(__file__).parents[1] / "data" / "tagslam"
K = np.array([[500.0, 0.0, 320.0], [0.0, 505.0, 240.0], [0.0, 0.0, 1.0]])


def _bgr(h: int = 48, w: int = 64) -> npt.NDArray[np.uint8]:
    """A smooth colour test image, so that demosaicing is nearly exact."""
    y, x = np.mgrid[0:h, 0:w]
    bgr = np.stack([(x * 3) % 256, (y * 4) % 256, ((x + y) * 2) % 256], axis=-1)
    return cv2.GaussianBlur(bgr.astype(np.uint8), (7, 7), 3)


def _grey(bgr: npt.NDArray[np.uint8]) -> npt.NDArray[np.float64]:
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float64)


def _mosaic(bgr: npt.NDArray[np.uint8], pattern: str) -> npt.NDArray[np.uint8]:
    """The raw Bayer image of ``bgr``; ``pattern`` names the 2x2 cell row by row (``RGGB``)."""
    planes = {"B": bgr[..., 0], "G": bgr[..., 1], "R": bgr[..., 2]}
    out = np.zeros(bgr.shape[:2], np.uint8)
    for k, colour in enumerate(pattern):
        dy, dx = divmod(k, 2)
        out[dy::2, dx::2] = planes[colour][dy::2, dx::2]
    return out


def _images(tmp_path: Path, write: Any) -> Recording:
    path = tmp_path / "images.mcap"
    with RecordingWriter(path) as w:
        write(w)
    return open_recording(path)


def _decoded(recording: Recording) -> dict[str, npt.NDArray[np.uint8]]:
    return {m.topic: decode_image(m.message, m.msg_type, m.topic) for m in recording.messages()}


# --------------------------------------------------------------------------- raw images


def test_every_raw_encoding_decodes_to_the_same_grey(tmp_path: Path) -> None:
    bgr = _bgr()
    grey = _grey(bgr)
    rgb = bgr[..., ::-1]
    alpha = np.full((*bgr.shape[:2], 1), 200, np.uint8)
    mono16 = (grey.astype(np.uint16) << 8) | 0x7F
    raw = {
        "mono8": grey.astype(np.uint8),
        "mono16": mono16,
        "bgr8": bgr,
        "rgb8": np.ascontiguousarray(rgb),
        "bgra8": np.concatenate([bgr, alpha], axis=2),
        "rgba8": np.concatenate([rgb, alpha], axis=2),
    }

    def write(w: RecordingWriter) -> None:
        for encoding, image in raw.items():
            w.write_image(f"/{encoding}", 1, "cam", image, encoding)

    decoded = _decoded(_images(tmp_path, write))
    assert set(decoded) == {f"/{e}" for e in raw}
    for topic, image in decoded.items():
        assert image.dtype == np.uint8
        assert image.shape == grey.shape
        assert np.abs(image - grey).max() <= 1, topic


@pytest.mark.parametrize("pattern", ["RGGB", "BGGR", "GBRG", "GRBG"])
def test_bayer_patterns_demosaic_to_the_grey_of_the_scene(tmp_path: Path, pattern: str) -> None:
    bgr = _bgr()
    grey = _grey(bgr)

    def write(w: RecordingWriter) -> None:
        for other in ("RGGB", "BGGR", "GBRG", "GRBG"):
            w.write_image(f"/{other}", 1, "cam", _mosaic(bgr, pattern), f"bayer_{other.lower()}8")

    decoded = _decoded(_images(tmp_path, write))
    error = {
        topic[1:]: float(np.abs(image.astype(float) - grey)[4:-4, 4:-4].mean())
        for topic, image in decoded.items()
    }
    assert error[pattern] < 1.0
    assert min(e for p, e in error.items() if p != pattern) > 4 * error[pattern] + 2


def test_row_padding_and_big_endian_mono16_are_honoured(tmp_path: Path) -> None:
    grey = _grey(_bgr()).astype(np.uint8)
    h, w = grey.shape
    padded = np.zeros((h, w * 3 + 8), np.uint8)
    padded[:, : w * 3] = _bgr().reshape(h, w * 3)
    big = ((grey.astype(">u2") << 8) | 0x11).astype(">u2")

    def write(writer: RecordingWriter) -> None:
        for topic, encoding, data, step, endian in (
            ("/padded", "bgr8", padded.tobytes(), w * 3 + 8, 0),
            ("/big16", "mono16", big.tobytes(), w * 2, 1),
        ):
            message = {
                "header": header_msg(5, "cam"),
                "height": h,
                "width": w,
                "encoding": encoding,
                "is_bigendian": endian,
                "step": step,
                "data": data,
            }
            writer.write(topic, IMAGE, message, 5)

    decoded = _decoded(_images(tmp_path, write))
    assert np.abs(decoded["/padded"].astype(int) - grey).max() <= 1
    np.testing.assert_array_equal(decoded["/big16"], grey)


def _image_msg(**fields: Any) -> SimpleNamespace:
    base = {"height": 2, "width": 3, "encoding": "mono8", "is_bigendian": 0, "step": 3}
    base.update(fields)
    if "data" not in base:
        base["data"] = bytes(base["height"] * base["step"])
    return SimpleNamespace(**base)


def test_raw_image_errors_name_topic_and_reason() -> None:
    with pytest.raises(RecordingError, match=r"^/c: image data is 5 bytes, expected 2\*3 = 6$"):
        decode_image(_image_msg(data=bytes(5)), IMAGE, "/c")
    with pytest.raises(RecordingError, match=r"^/c: image encoding '32FC1' is not supported;"):
        decode_image(_image_msg(encoding="32FC1"), IMAGE, "/c")
    with pytest.raises(RecordingError, match=r"^/c: step is 4 bytes, less than width\*3 = 9$"):
        decode_image(_image_msg(encoding="rgb8", step=4), IMAGE, "/c")
    with pytest.raises(RecordingError, match=r"^/c: image size is 0x2 \(width x height\)"):
        decode_image(_image_msg(width=0), IMAGE, "/c")
    with pytest.raises(RecordingError, match=r"^/c: type 'std_msgs/msg/String' is not an image"):
        decode_image(_image_msg(), "std_msgs/msg/String", "/c")
    with pytest.raises(RecordingError, match=r"^/c: message has no field 'step'"):
        decode_image(SimpleNamespace(height=1, width=1, encoding="mono8"), IMAGE, "/c")


# --------------------------------------------------------------------------- compressed


@pytest.mark.parametrize(
    ("image_format", "codec", "colour"),
    [
        ("jpeg", ".jpg", True),
        ("png", ".png", True),
        ("bgr8; jpeg compressed bgr8", ".jpg", True),
        ("rgb8; jpeg compressed bgr8", ".jpg", True),
        ("rgb8; png compressed", ".png", True),
        ("mono8; png compressed mono8", ".png", False),
        ("mono8; jpeg compressed mono8", ".jpg", False),
        ("", ".png", True),
    ],
)
def test_compressed_formats_decode_to_grey(
    tmp_path: Path, image_format: str, codec: str, colour: bool
) -> None:
    bgr = _bgr()
    grey = _grey(bgr)
    source = bgr if colour else grey.astype(np.uint8)
    ok, buffer = cv2.imencode(codec, source)
    assert ok

    def write(w: RecordingWriter) -> None:
        message = {"header": header_msg(1, "cam"), "format": image_format, "data": buffer.tobytes()}
        w.write("/img/compressed", COMPRESSED_IMAGE, message, 1)

    image = _decoded(_images(tmp_path, write))["/img/compressed"]
    assert image.shape == grey.shape
    assert image.dtype == np.uint8
    tolerance = 1.0 if codec == ".png" else 3.0
    assert np.abs(image.astype(float) - grey).mean() < tolerance


def test_writer_compressed_images_round_trip(tmp_path: Path) -> None:
    bgr = _bgr()

    def write(w: RecordingWriter) -> None:
        w.write_compressed_image("/a/compressed", 1, "cam", bgr, image_format="png")
        w.write_compressed_image("/b/compressed", 1, "cam", bgr, image_format="jpeg")

    decoded = _decoded(_images(tmp_path, write))
    assert np.abs(decoded["/a/compressed"].astype(float) - _grey(bgr)).max() <= 1
    assert np.abs(decoded["/b/compressed"].astype(float) - _grey(bgr)).mean() < 3


def test_compressed_errors_name_topic_and_reason() -> None:
    def msg(image_format: str, data: bytes) -> SimpleNamespace:
        return SimpleNamespace(format=image_format, data=data)

    with pytest.raises(
        RecordingError, match=r"^/c: cannot decode the 'jpeg' compressed image \(4 bytes\)"
    ):
        decode_image(msg("jpeg", b"\xff\xd8\x00\x01"), COMPRESSED_IMAGE, "/c")
    with pytest.raises(RecordingError, match=r"^/c: compressed image data is empty"):
        decode_image(msg("png", b""), COMPRESSED_IMAGE, "/c")
    with pytest.raises(RecordingError, match=r"a depth image\) is not supported"):
        decode_image(msg("16UC1; compressedDepth png", b"1234"), COMPRESSED_IMAGE, "/c")


@settings(max_examples=300)
@given(
    encoding=st.sampled_from([*IMAGE_ENCODINGS, "weird", ""]),
    size=st.tuples(st.integers(-1, 9), st.integers(-1, 9), st.integers(-3, 5)),
    data=st.binary(max_size=400),
    exact=st.booleans(),
    big=st.integers(0, 1),
)
def test_fuzzed_raw_images_give_an_image_or_a_recording_error(
    encoding: str, size: tuple[int, int, int], data: bytes, exact: bool, big: int
) -> None:
    height, width, step_extra = size
    bpp = {"mono16": 2, "16UC1": 2, "yuv422": 2, "uyvy": 2, "yuv422_yuy2": 2, "yuyv": 2}.get(
        encoding, 3 if "8" in encoding and ("bgr" in encoding or "rgb" in encoding) else 1
    )
    step = max(0, width * bpp + step_extra)
    if exact:  # the right size, so that conversion itself is exercised
        data = (data * (height * step + 1))[: max(0, height * step)]
    msg = _image_msg(
        encoding=encoding, height=height, width=width, step=step, data=data, is_bigendian=big
    )
    try:
        image = decode_image(msg, IMAGE, "/fuzz")
    except RecordingError:
        return
    assert image.dtype == np.uint8
    assert image.shape == (height, width)


@settings(max_examples=200)
@given(
    image_format=st.sampled_from(["jpeg", "png", "bgr8; jpeg compressed bgr8", "", "tiff"]),
    data=st.binary(max_size=300),
    prefix=st.sampled_from([b"", b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n"]),
)
def test_fuzzed_compressed_images_give_an_image_or_a_recording_error(
    image_format: str, data: bytes, prefix: bytes
) -> None:
    msg = SimpleNamespace(format=image_format, data=prefix + data)
    try:
        image = decode_image(msg, COMPRESSED_IMAGE, "/fuzz")
    except RecordingError:
        return
    assert image.dtype == np.uint8
    assert image.ndim == 2


# --------------------------------------------------------------------------- CameraInfo


CALIBRATIONS = {
    "plumb_bob": [-0.2, 0.1, 0.001, -0.002, 0.03],
    "rational_polynomial": [-0.2, 0.1, 0.001, -0.002, 0.03, 0.01, 0.002, 0.0003],
    "equidistant": [0.01, -0.02, 0.003, -0.0004],
}


def test_camera_info_round_trips_for_the_three_models(tmp_path: Path) -> None:
    path = tmp_path / "info.mcap"
    with RecordingWriter(path) as w:
        for model, D in CALIBRATIONS.items():
            cal = CameraCalibration(
                frame_id=f"{model}_optical",
                width_px=640,
                height_px=480,
                K=K,
                distortion_model=model,
                D=np.array(D),
            )
            w.write_camera_info(f"/{model}/camera_info", 3, cal)
    for m in open_recording(path).messages():
        cal = calibration_from_camera_info(m.message, m.topic)
        model = m.topic.split("/")[1]
        assert cal.distortion_model == model
        np.testing.assert_array_equal(cal.D, CALIBRATIONS[model])
        np.testing.assert_array_equal(cal.K, K)
        assert (cal.width_px, cal.height_px, cal.frame_id) == (640, 480, f"{model}_optical")


def _info(**fields: Any) -> SimpleNamespace:
    base: dict[str, Any] = {
        "header": SimpleNamespace(frame_id="/cam0", stamp=SimpleNamespace(sec=1, nanosec=0)),
        "height": 480,
        "width": 640,
        "distortion_model": "plumb_bob",
        "d": [0.1, 0.0, 0.0, 0.0, 0.0],
        "k": K.ravel().tolist(),
        "r": np.eye(3).ravel().tolist(),
        "p": np.hstack([K * [[0.9], [0.9], [1.0]], np.zeros((3, 1))]).ravel().tolist(),
        "binning_x": 0,
        "binning_y": 0,
        "roi": SimpleNamespace(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    }
    base.update(fields)
    return SimpleNamespace(**base)


@pytest.mark.parametrize(
    ("model", "D", "want_model", "want_D"),
    [
        ("fisheye", [0.1, 0.2, 0.3, 0.4], "equidistant", [0.1, 0.2, 0.3, 0.4]),
        ("radtan", [0.1, 0.2, 0.3, 0.4], "plumb_bob", [0.1, 0.2, 0.3, 0.4, 0.0]),
        ("Plumb_Bob", [0.1, 0, 0, 0, 0, 0, 0, 0], "plumb_bob", [0.1, 0, 0, 0, 0]),
        ("", [], "plumb_bob", [0, 0, 0, 0, 0]),
        ("", [0.0] * 5, "plumb_bob", [0, 0, 0, 0, 0]),
        ("rational_polynomial", [0.1] * 8 + [0.0] * 6, "rational_polynomial", [0.1] * 8),
    ],
)
def test_model_aliases_and_coefficient_counts(
    model: str, D: list[float], want_model: str, want_D: list[float]
) -> None:
    cal = calibration_from_camera_info(_info(distortion_model=model, d=D), "/cam0/camera_info")
    assert cal.distortion_model == want_model
    np.testing.assert_array_equal(cal.D, want_D)
    assert cal.frame_id == "cam0"


def test_rectified_calibration_comes_from_p() -> None:
    cal = calibration_from_camera_info(_info(), "/cam0/camera_info", rectified=True)
    np.testing.assert_allclose(cal.K, K * np.array([[0.9], [0.9], [1.0]]))
    assert cal.distortion_model == "plumb_bob"
    assert not np.any(cal.D)


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"k": [0.0] * 9}, r"^/ci: the camera is uncalibrated: its CameraInfo k is all zeros"),
        ({"distortion_model": "kannala"}, r"^/ci: distortion_model 'kannala' is not supported"),
        ({"distortion_model": "", "d": [0.1]}, r"^/ci: distortion_model is empty but d holds"),
        ({"d": [0.1] * 8}, r"^/ci: distortion model 'plumb_bob' takes 5 coefficients in d"),
        ({"k": [1.0] * 9}, r"^/ci: field 'k' is not a camera matrix"),
        ({"k": [1.0] * 8}, r"^/ci: field 'k' has 8 values, expected 9$"),
        ({"d": [float("nan")] * 5}, r"^/ci: field 'd' holds non-finite values"),
        ({"width": 0}, r"^/ci: image size is 0x480 \(width x height\), expected > 0$"),
        ({"binning_x": 2}, r"^/ci: field 'binning_x' is 2; binned images are not supported$"),
        (
            {"roi": SimpleNamespace(x_offset=4, y_offset=2, width=100, height=50)},
            r"^/ci: field 'roi' selects 100x50 at \(4, 2\); cropped images are not supported$",
        ),
    ],
)
def test_bad_camera_info_is_refused_naming_topic_and_field(
    fields: dict[str, Any], match: str
) -> None:
    with pytest.raises(RecordingError, match=match):
        calibration_from_camera_info(_info(**fields), "/ci")


# --------------------------------------------------------------------------- tf and poses


def _random_T(rng: np.random.Generator) -> npt.NDArray[np.float64]:
    q = rng.normal(size=4)
    return T_from_xyz_quat_xyzw(rng.normal(size=3) * 3, q / np.linalg.norm(q))


def test_tf_round_trips_to_1e_9_and_strips_leading_slashes(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    edges = [("/odom", "base_link", _random_T(rng)), ("base_link", "/cam0", _random_T(rng))]
    path = tmp_path / "tf.mcap"
    with RecordingWriter(path) as w:
        w.write_tf(1_000_000_123, edges)
    message = next(open_recording(path).messages())
    got = transforms_from_tf(message.message, message.topic)
    assert [(t.stamp_ns, t.parent_frame, t.child_frame) for t in got] == [
        (1_000_000_123, "odom", "base_link"),
        (1_000_000_123, "base_link", "cam0"),
    ]
    for t, (_, _, T) in zip(got, edges, strict=True):
        np.testing.assert_allclose(t.T_parent_child, T, atol=1e-9)


def test_tf_errors_name_the_transform() -> None:
    item = SimpleNamespace(
        header=SimpleNamespace(frame_id="a", stamp=SimpleNamespace(sec=0, nanosec=0)),
        child_frame_id="b",
        transform=SimpleNamespace(
            translation=SimpleNamespace(x=0.0, y=0.0, z=0.0),
            rotation=SimpleNamespace(x=0.0, y=0.0, z=0.0, w=0.0),
        ),
    )
    with pytest.raises(
        RecordingError,
        match=r"^/tf transforms\[0\]: field 'transform.rotation' is not a rotation quaternion",
    ):
        transforms_from_tf(SimpleNamespace(transforms=[item]))
    item.transform.rotation.w = 1.0
    item.child_frame_id = "/a"
    with pytest.raises(RecordingError, match=r"^/tf: transforms\[0\] links 'a' to 'a'"):
        transforms_from_tf(SimpleNamespace(transforms=[item]))


def _covariance(rng: np.random.Generator) -> npt.NDArray[np.float64]:
    A = rng.normal(size=(6, 6))
    return A @ A.T


def test_pose_streams_round_trip_to_1e_9(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    stamps = [1_600_000_000_000_000_000 + 100_000_000 * i for i in range(6)]
    poses = [_random_T(rng) for _ in stamps]
    covs = [_covariance(rng) for _ in stamps]
    path = tmp_path / "poses.mcap"
    with RecordingWriter(path) as w:
        for stamp, T, cov in zip(stamps, poses, covs, strict=True):
            w.write_odometry("/odom", stamp, "odom", "base_link", T, pose_covariance=cov)
            w.write_pose("/amcl_pose", stamp, "map", T, covariance=cov)
            w.write_pose("/pose", stamp, "/map", T)
    recording = open_recording(path)
    for topic, frame, child, has_cov in (
        ("/odom", "odom", "base_link", True),
        ("/amcl_pose", "map", "", True),
        ("/pose", "map", "", False),
    ):
        trajectory = read_pose_stream(recording, topic)
        assert (trajectory.frame_id, trajectory.child_frame_id) == (frame, child)
        assert trajectory.stamps_ns.tolist() == stamps
        for i, T in enumerate(poses):
            got = T_from_xyz_quat_xyzw(
                trajectory.positions_xyz[i], trajectory.orientations_quat_xyzw[i]
            )
            np.testing.assert_allclose(got, T, atol=1e-9)
        if has_cov:
            assert trajectory.covariances is not None
            np.testing.assert_allclose(trajectory.covariances, np.stack(covs), atol=1e-12)
        else:
            assert trajectory.covariances is None
    assert read_pose_stream(recording, "/pose", child_frame_id="base_link").child_frame_id == (
        "base_link"
    )
    assert recording.findings == []


def test_pose_stream_sorts_by_header_stamp_and_drops_repeated_stamps(tmp_path: Path) -> None:
    path = tmp_path / "odom.mcap"
    header_stamps = [30, 10, 20, 20, 40, 10]
    with RecordingWriter(path) as w:
        for log_time, stamp in enumerate(header_stamps):
            T = make_T(np.eye(3), [float(stamp), float(log_time), 0.0])
            w.write_odometry("/odom", stamp, "odom", "base_link", T)
    recording = open_recording(path)
    trajectory = read_pose_stream(recording, "/odom")
    assert trajectory.stamps_ns.tolist() == [10, 20, 30, 40]
    # The first message logged with a stamp is kept.
    assert trajectory.positions_xyz[:, 1].tolist() == [1.0, 2.0, 0.0, 4.0]
    assert trajectory.covariances is None  # all-zero covariances mean unknown
    assert recording.findings == [
        warning(
            "pose_stamps_repeated",
            "/odom: 2 messages repeat an earlier header stamp and were dropped",
            "/odom",
            dropped=2,
        ),
    ]


def test_pose_stream_out_of_log_order_is_sorted_and_reported(tmp_path: Path) -> None:
    path = tmp_path / "odom.mcap"
    with RecordingWriter(path) as w:
        for log_time, stamp in enumerate([300, 100, 200]):
            message = {
                "header": header_msg(stamp, "map"),
                "pose": {
                    "position": {"x": float(stamp), "y": 0.0, "z": 0.0},
                    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 2.0},
                },
            }
            w.write("/pose", "geometry_msgs/msg/PoseStamped", message, 1000 + log_time)
    recording = open_recording(path)
    trajectory = read_pose_stream(recording, "/pose")
    assert trajectory.stamps_ns.tolist() == [100, 200, 300]
    assert trajectory.positions_xyz[:, 0].tolist() == [100.0, 200.0, 300.0]
    np.testing.assert_array_equal(trajectory.orientations_quat_xyzw[0], [0, 0, 0, 1])
    assert recording.findings == [
        info(
            "pose_messages_unordered",
            "/pose: 1 messages were out of header-stamp order; they were sorted",
            "/pose",
            messages=1,
        )
    ]


def test_damaged_pose_messages_are_skipped_and_counted(tmp_path: Path) -> None:
    # before 2026-12-20 (second session) one NaN odometry message, or a NaN covariance,
    # stopped the whole run
    path = tmp_path / "odom.mcap"
    cov = np.diag([0.01, 0.01, 1e3, 1e3, 1e3, 0.02])
    with RecordingWriter(path) as w:
        for stamp in range(1, 6):
            T = make_T(np.eye(3), [float(stamp), 0.0, 0.0] if stamp != 3 else [np.nan] * 3)
            w.write_odometry("/odom", stamp, "odom", "base_link", T, pose_covariance=cov)
            w.write_pose("/pose", stamp, "map", np.eye(4), covariance=cov * np.nan)
            w.write_pose("/bad", stamp, "map", np.full((4, 4), np.nan))
    recording = open_recording(path)
    odometry = read_pose_stream(recording, "/odom")
    assert odometry.stamps_ns.tolist() == [1, 2, 4, 5]
    assert odometry.covariances is not None
    assert odometry.covariances.shape == (4, 6, 6)
    (skipped,) = recording.findings
    assert (skipped.kind, skipped.severity, skipped.subject) == (
        "pose_messages_skipped",
        "warning",
        "/odom",
    )
    assert skipped.data == {"skipped": 1, "messages": 5}
    assert "field 'pose.pose.position' is not finite" in skipped.message  # the first reason
    pose = read_pose_stream(recording, "/pose")
    assert pose.stamps_ns.tolist() == [1, 2, 3, 4, 5]
    assert pose.covariances is None
    unused = recording.findings[-1]
    assert (unused.kind, unused.severity, unused.subject) == (
        "pose_covariance_not_finite",
        "info",
        "/pose",
    )
    assert unused.data == {"messages": 5, "of": 5}
    with pytest.raises(RecordingError, match=r"^/bad: none of its 5 messages is readable"):
        read_pose_stream(recording, "/bad")


def test_pose_stream_errors(tmp_path: Path) -> None:
    path = tmp_path / "odom.mcap"
    with RecordingWriter(path) as w:
        w.write_odometry("/odom", 1, "odom", "base_link", np.eye(4))
        w.write_odometry("/odom", 2, "odom", "base_footprint", np.eye(4))
        w.write_tf(1, [("a", "b", np.eye(4))])
    recording = open_recording(path)
    with pytest.raises(
        RecordingError,
        match=r"pose topic '/odm' is missing in .*odom\.mcap; pose topics present: \['/odom'\]",
    ):
        read_pose_stream(recording, "/odm")
    with pytest.raises(
        RecordingError, match=r"pose topic '/tf' is of type 'tf2_msgs/msg/TFMessage' in"
    ):
        read_pose_stream(recording, "/tf")
    with pytest.raises(
        RecordingError,
        match=r"^/odom: child_frame_id changes from 'base_link' to 'base_footprint' at"
        r" 0\.000000002 s; a pose stream must keep one frame$",
    ):
        read_pose_stream(recording, "/odom")
    with pytest.raises(RecordingError, match=r"'base_footprint' at t=0\.000 s; a pose stream"):
        read_pose_stream(recording, "/odom", start_ns=1)  # in a session: from its start
    with pytest.raises(RecordingError, match=r"^/x: type 'std_msgs/msg/String' is not a pose"):
        pose_sample(SimpleNamespace(), "std_msgs/msg/String", "/x")


def test_tagslam_odometry_reads_with_its_covariance() -> None:
    recording = open_recording(TAGSLAM / "test_22" / "session.mcap")
    trajectory = read_pose_stream(recording, "/odom")
    assert len(trajectory) == 115
    assert (trajectory.frame_id, trajectory.child_frame_id) == (
        "camera_odom_frame",
        "camera_pose_frame",
    )
    assert trajectory.covariances is not None
    np.testing.assert_allclose(np.diag(trajectory.covariances[0]), [0.01] * 3 + [0.0001] * 3)
    assert np.all(np.diff(trajectory.stamps_ns) > 0)


# --------------------------------------------------------------------------- AprilTags


def _shoelace(corners: npt.NDArray[np.float64]) -> float:
    """Signed area of a polygon in image coordinates (x right, y down)."""
    x, y = corners[:, 0], corners[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


@pytest.mark.parametrize("yaw", [0.0, 0.7, 2.5, -2.0])
def test_a_square_seen_from_its_face_runs_tl_tr_br_bl_with_positive_area(yaw: float) -> None:
    # Landmark z points at the camera: landmark x = camera x, landmark y = -camera y.
    R_cam_landmark = rot_x(np.pi) @ rot_z(yaw) @ rot_y(0.3)
    T_cam_landmark = make_T(R_cam_landmark, [0.1, -0.05, 2.0])
    p_cam = transform_points(T_cam_landmark, landmark_corners(0.3))
    front = project_points(p_cam, K, "plumb_bob", np.zeros(5))
    assert _shoelace(front) > 0
    # Seen from behind, the same traversal turns the other way.
    T_behind = make_T(rot_z(yaw) @ rot_y(0.3), [0.1, -0.05, 2.0])
    back = project_points(transform_points(T_behind, landmark_corners(0.3)), K, "plumb_bob", [])
    assert _shoelace(back) < 0


@pytest.mark.parametrize("test", ["test_1", "test_16", "test_17", "test_22"])
def test_tagslam_detections_face_the_camera_in_detection_order(test: str) -> None:
    recording = open_recording(TAGSLAM / test / "session.mcap")
    detections = [
        d
        for m in recording.messages(["/cam0/tags"])
        for d in detections_from_apriltag(m.message, m.topic, "cam0")
    ]
    assert len(detections) > 100
    positive = sum(_shoelace(d.corners_px) > 0 for d in detections)
    assert positive > 0.99 * len(detections)
    first = detections[0]
    assert first.family == "apriltag"
    assert first.source == "apriltag_msgs:36h11"
    assert first.camera == "cam0"
    assert first.sigma_px == 1.0
    assert first.payload is None


def test_apriltag_detections_round_trip_through_the_writer(tmp_path: Path) -> None:
    corners = np.array([[10.0, 20.0], [30.0, 21.0], [31.0, 40.0], [9.0, 41.0]])  # TL TR BR BL
    detection = Detection(
        stamp_ns=5_000_000_001, camera="cam0", family="36h11", landmark_id="7", corners_px=corners
    )
    path = tmp_path / "tags.mcap"
    with RecordingWriter(path) as w:
        w.write_apriltag_detections("/cam0/tags", 5_000_000_001, "cam0", [detection])
    message = next(open_recording(path).messages())
    recorded = np.array([[p.x, p.y] for p in message.message.detections[0].corners])
    np.testing.assert_array_equal(recorded, corners[[3, 2, 1, 0]])  # BL BR TR TL on the wire
    (got,) = detections_from_apriltag(message.message, "/cam0/tags", "cam0")
    np.testing.assert_array_equal(got.corners_px, corners)
    assert (got.stamp_ns, got.landmark_id, got.source) == (
        5_000_000_001,
        "7",
        "apriltag_msgs:36h11",
    )


def test_apriltag_errors_name_the_detection() -> None:
    header = SimpleNamespace(frame_id="cam0", stamp=SimpleNamespace(sec=1, nanosec=2))
    point = SimpleNamespace(x=1.0, y=2.0)
    det = SimpleNamespace(family="36h11", id=3, corners=[point] * 3)
    with pytest.raises(
        RecordingError, match=r"^/t detections\[0\]: corners has 3 points, expected 4$"
    ):
        detections_from_apriltag(SimpleNamespace(header=header, detections=[det]), "/t", "c")
    det.corners = [point, point, point, SimpleNamespace(x=float("inf"), y=0.0)]
    with pytest.raises(RecordingError, match=r"^/t detections\[0\]: corners are not finite"):
        detections_from_apriltag(SimpleNamespace(header=header, detections=[det]), "/t", "c")
    header.stamp.nanosec = 2_000_000_000
    with pytest.raises(RecordingError, match=r"^/t: header.stamp.nanosec is 2000000000"):
        detections_from_apriltag(SimpleNamespace(header=header, detections=[]), "/t", "c")


# --------------------------------------------------------------------------- odometry CDR

TEST_22 = Path(__file__).parents[1] / "data" / "tagslam" / "test_22" / "session.mcap"


def test_odometry_cdr_fast_path_equals_the_generic_decoder() -> None:
    recording = open_recording(TEST_22)  # a real T265's nav_msgs/Odometry, written by ROS
    fast = [odometry_from_cdr(m.data) for m in recording.raw_messages(["/odom"])]
    slow = [pose_sample(m.message, m.msg_type, "/odom") for m in recording.messages(["/odom"])]
    assert len(fast) == len(slow) == 115
    for a, b in zip(fast, slow, strict=True):
        assert a is not None
        assert (a.stamp_ns, a.frame_id, a.child_frame_id) == (
            b.stamp_ns,
            b.frame_id,
            b.child_frame_id,
        )
        assert np.array_equal(a.position_xyz, b.position_xyz)
        assert np.allclose(a.orientation_xyzw, b.orientation_xyzw, rtol=0, atol=1e-15)
        assert b.covariance is not None
        assert np.array_equal(a.covariance, b.covariance)


@pytest.mark.slow
@settings(max_examples=300, deadline=None)
@given(cut=st.integers(0, 500), flip=st.integers(0, 500), value=st.integers(0, 255))
def test_damaged_odometry_cdr_gives_a_sample_or_none(cut: int, flip: int, value: int) -> None:
    data = bytearray(next(iter(open_recording(TEST_22).raw_messages(["/odom"]))).data)
    if flip < len(data):
        data[flip] = value
    sample = odometry_from_cdr(bytes(data[: len(data) - cut]))
    if sample is not None:  # what it returns is a valid pose
        assert np.all(np.isfinite(sample.position_xyz))
        assert np.linalg.norm(sample.orientation_xyzw) == pytest.approx(1.0)
        assert sample.covariance is not None
        assert np.all(np.isfinite(sample.covariance))


TEST_16 = TAGSLAM / "test_16" / "session.mcap"


def _same_detections(a: list[Detection], b: list[Detection]) -> bool:
    return len(a) == len(b) and all(
        (x.stamp_ns, x.camera, x.family, x.landmark_id, x.source)
        == (y.stamp_ns, y.camera, y.family, y.landmark_id, y.source)
        and np.array_equal(x.corners_px, y.corners_px)
        for x, y in zip(a, b, strict=True)
    )


@pytest.mark.parametrize("test", ["test_1", "test_16", "test_17", "test_22"])
def test_apriltag_cdr_fast_path_equals_the_generic_decoder(test: str) -> None:
    recording = open_recording(TAGSLAM / test / "session.mcap")  # real apriltag_msgs 2.x
    fast = [
        apriltag_detections_from_cdr(m.data, "cam0") for m in recording.raw_messages(["/cam0/tags"])
    ]
    slow = [
        detections_from_apriltag(m.message, m.topic, "cam0")
        for m in recording.messages(["/cam0/tags"])
    ]
    assert len(fast) == len(slow) > 100
    assert sum(map(len, slow)) > 100
    for a, b in zip(fast, slow, strict=True):
        assert a is not None
        assert _same_detections(a, b)
    frames = list(recorded_frames(recording, {"/cam0/tags": "cam0"}))
    assert all(_same_detections(f.detections, b) for f, b in zip(frames, slow, strict=True))


@pytest.mark.slow
@settings(max_examples=300, deadline=None)
@given(cut=st.integers(0, 300), flip=st.integers(0, 300), value=st.integers(0, 255))
def test_damaged_apriltag_cdr_gives_detections_or_none(cut: int, flip: int, value: int) -> None:
    raw = next(m for m in open_recording(TEST_16).raw_messages(["/cam0/tags"]) if len(m.data) > 300)
    data = bytearray(raw.data)
    if flip < len(data):
        data[flip] = value
    found = apriltag_detections_from_cdr(bytes(data[: len(data) - cut]), "cam0")
    if found is not None:  # what it returns are valid detections
        assert all(
            np.all(np.isfinite(d.corners_px)) and d.corners_px.shape == (4, 2) for d in found
        )


def test_recorded_frames_fall_back_to_the_generic_decoder(tmp_path: Path) -> None:
    # a detection with a NaN corner: the fast path declines it, the generic decoder says why,
    # and the messages after it still come through
    path = tmp_path / "tags.mcap"
    corners = np.array([[10.0, 10.0], [20.0, 10.0], [20.0, 20.0], [10.0, 20.0]])
    good = Detection(
        stamp_ns=1, camera="cam0", family="tag36h11", landmark_id="3", corners_px=corners
    )
    bad = Detection(
        stamp_ns=2, camera="cam0", family="tag36h11", landmark_id="4", corners_px=corners
    )
    with RecordingWriter(path) as writer:
        writer.write_apriltag_detections("/tags", 1_000, "cam", [good])
        writer.write_apriltag_detections(
            "/tags", 2_000, "cam", [replace(bad, corners_px=corners * np.nan)]
        )
        writer.write_apriltag_detections("/tags", 3_000, "cam", [good, good])
    frames = list(recorded_frames(open_recording(path), {"/tags": "cam0"}))
    assert [f.topic for f in frames] == ["/tags"] * 3
    assert isinstance(frames[1].detections, RecordingError)
    assert "corners are not finite" in str(frames[1].detections)
    assert [len(f.detections) for f in (frames[0], frames[2])] == [1, 2]
