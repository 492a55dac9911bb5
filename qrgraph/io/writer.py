"""A ROS 2 MCAP writer for qrgraph's outputs and the simulator's recordings.

Messages are CDR-encoded by ``mcap_ros2`` with the definitions in :mod:`qrgraph.io.msgdefs`,
so any ROS 2 tool (``ros2 bag``, Foxglove, rosbags) reads the result. The file is written
under a temporary name and renamed onto its final name only when the writer closes cleanly.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import TYPE_CHECKING, Any, Self

import cv2
import numpy as np
from mcap_ros2.writer import Writer as McapRos2Writer

from qrgraph.errors import OutputError
from qrgraph.geometry import matrix_to_quat_xyzw
from qrgraph.io.atomic import atomic_output
from qrgraph.io.msgdefs import msgdef

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator
    from types import TracebackType

    import numpy.typing as npt
    from mcap.records import Schema

    from qrgraph.types import CameraCalibration, Detection, Trajectory

_IMAGE_CHANNELS = {"mono8": 1, "bgr8": 3, "rgb8": 3, "bgra8": 4, "rgba8": 4}


def stamp_msg(stamp_ns: int) -> dict[str, int]:
    """``builtin_interfaces/Time`` of an integer nanosecond stamp."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}


def header_msg(stamp_ns: int, frame_id: str) -> dict[str, Any]:
    """``std_msgs/Header``."""
    return {"stamp": stamp_msg(stamp_ns), "frame_id": frame_id}


def pose_msg(T_a_b: npt.ArrayLike) -> dict[str, Any]:
    """``geometry_msgs/Pose`` of a 4x4 transform."""
    T = np.asarray(T_a_b, dtype=np.float64)
    x, y, z = (float(v) for v in T[:3, 3])
    qx, qy, qz, qw = (float(v) for v in matrix_to_quat_xyzw(T[:3, :3]))
    return {
        "position": {"x": x, "y": y, "z": z},
        "orientation": {"x": qx, "y": qy, "z": qz, "w": qw},
    }


def _covariance(cov: npt.ArrayLike | None) -> list[float]:
    if cov is None:
        return [0.0] * 36
    c = np.asarray(cov, dtype=np.float64)
    if c.shape != (6, 6):
        msg = f"covariance must be (6, 6) in ROS order x y z rx ry rz, found {c.shape}"
        raise ValueError(msg)
    return [float(v) for v in c.ravel()]


class RecordingWriter:
    """Writes one ROS 2 MCAP file; use as a context manager.

    Every ``write_*`` method takes the message stamp ``stamp_ns``; it is used as the header
    stamp and as the MCAP log time.
    """

    def __init__(self, path: Path, *, force: bool = False, chunk_size: int = 4 << 20) -> None:
        self.path = Path(path)
        if self.path.exists() and not force:
            msg = f"{self.path} exists; pass force=True (--force) to overwrite it"
            raise OutputError(msg)
        self._chunk_size = chunk_size
        self._stack = contextlib.ExitStack()
        self._schemas: dict[str, Schema] = {}
        self._writer: McapRos2Writer | None = None
        self.message_count = 0

    def __enter__(self) -> Self:
        tmp = self._stack.enter_context(atomic_output(self.path))
        stream = self._stack.enter_context(tmp.open("wb"))
        self._writer = McapRos2Writer(stream, chunk_size=self._chunk_size)
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None and self._writer is not None:
            self._writer.finish()  # type: ignore[no-untyped-call]
        self._writer = None
        self._stack.__exit__(exc_type, exc, tb)

    def write(self, topic: str, datatype: str, message: dict[str, Any], stamp_ns: int) -> None:
        """Write one message of ``datatype`` (``pkg/msg/Type``) given as nested dicts."""
        if self._writer is None:
            msg = "RecordingWriter is used outside its 'with' block"
            raise RuntimeError(msg)
        schema = self._schemas.get(datatype)
        if schema is None:
            schema = self._writer.register_msgdef(datatype, msgdef(datatype))
            self._schemas[datatype] = schema
        self._writer.write_message(
            topic, schema, message, log_time=int(stamp_ns), publish_time=int(stamp_ns)
        )
        self.message_count += 1

    def write_tf(
        self,
        stamp_ns: int,
        transforms: Iterable[tuple[str, str, npt.ArrayLike]],
        *,
        static: bool = False,
    ) -> None:
        """Write ``(parent, child, T_parent_child)`` triples to ``/tf`` or ``/tf_static``."""
        items = [
            {
                "header": header_msg(stamp_ns, parent),
                "child_frame_id": child,
                "transform": _transform_msg(T),
            }
            for parent, child, T in transforms
        ]
        topic = "/tf_static" if static else "/tf"
        self.write(topic, "tf2_msgs/msg/TFMessage", {"transforms": items}, stamp_ns)

    def write_camera_info(self, topic: str, stamp_ns: int, calibration: CameraCalibration) -> None:
        """Write ``sensor_msgs/CameraInfo`` (unrectified: R = I, P = [K | 0])."""
        K = calibration.K
        P = np.zeros((3, 4))
        P[:, :3] = K
        message = {
            "header": header_msg(stamp_ns, calibration.frame_id),
            "height": calibration.height_px,
            "width": calibration.width_px,
            "distortion_model": calibration.distortion_model,
            "d": [float(v) for v in calibration.D],
            "k": [float(v) for v in K.ravel()],
            "r": [float(v) for v in np.eye(3).ravel()],
            "p": [float(v) for v in P.ravel()],
            "binning_x": 0,
            "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
        }
        self.write(topic, "sensor_msgs/msg/CameraInfo", message, stamp_ns)

    def write_compressed_image(
        self,
        topic: str,
        stamp_ns: int,
        frame_id: str,
        image: npt.NDArray[np.uint8],
        *,
        image_format: str = "jpeg",
        jpeg_quality: int = 90,
    ) -> None:
        """Encode a grey or BGR image as JPEG or PNG into ``sensor_msgs/CompressedImage``."""
        data = encode_image(image, image_format=image_format, jpeg_quality=jpeg_quality)
        self.write_compressed_data(topic, stamp_ns, frame_id, data, image_format=image_format)

    def write_compressed_data(
        self,
        topic: str,
        stamp_ns: int,
        frame_id: str,
        data: bytes,
        *,
        image_format: str = "jpeg",
    ) -> None:
        """Write already encoded image bytes (``image_format``) as ``CompressedImage``."""
        message = {
            "header": header_msg(stamp_ns, frame_id),
            "format": image_format,
            "data": data,
        }
        self.write(topic, "sensor_msgs/msg/CompressedImage", message, stamp_ns)

    def write_image(
        self,
        topic: str,
        stamp_ns: int,
        frame_id: str,
        image: npt.NDArray[np.generic],
        encoding: str,
    ) -> None:
        """Write a raw ``sensor_msgs/Image``; ``image`` must match ``encoding``'s layout."""
        data = np.ascontiguousarray(image)
        channels = 1 if data.ndim == 2 else data.shape[2]
        want = 1 if encoding == "mono16" or encoding.startswith("bayer_") else None
        want = _IMAGE_CHANNELS.get(encoding, want)
        if want is None or want != channels:
            msg = f"image of shape {data.shape} does not match encoding {encoding!r}"
            raise ValueError(msg)
        if encoding == "mono16" and data.dtype != np.uint16:
            msg = f"mono16 needs a uint16 image, found {data.dtype}"
            raise ValueError(msg)
        message = {
            "header": header_msg(stamp_ns, frame_id),
            "height": int(data.shape[0]),
            "width": int(data.shape[1]),
            "encoding": encoding,
            "is_bigendian": 0,
            "step": int(data.strides[0]),
            "data": data.astype(data.dtype.newbyteorder("<"), copy=False).tobytes(),
        }
        self.write(topic, "sensor_msgs/msg/Image", message, stamp_ns)

    def write_odometry(
        self,
        topic: str,
        stamp_ns: int,
        frame_id: str,
        child_frame_id: str,
        T_frame_child: npt.ArrayLike,
        *,
        pose_covariance: npt.ArrayLike | None = None,
        twist_linear_xyz: npt.ArrayLike = (0.0, 0.0, 0.0),
        twist_angular_xyz: npt.ArrayLike = (0.0, 0.0, 0.0),
    ) -> None:
        """Write ``nav_msgs/Odometry``; the twist is in ``child_frame_id``, as in ROS."""
        lin = [float(v) for v in np.asarray(twist_linear_xyz, dtype=np.float64)]
        ang = [float(v) for v in np.asarray(twist_angular_xyz, dtype=np.float64)]
        message = {
            "header": header_msg(stamp_ns, frame_id),
            "child_frame_id": child_frame_id,
            "pose": {"pose": pose_msg(T_frame_child), "covariance": _covariance(pose_covariance)},
            "twist": {
                "twist": {
                    "linear": dict(zip("xyz", lin, strict=True)),
                    "angular": dict(zip("xyz", ang, strict=True)),
                },
                "covariance": _covariance(None),
            },
        }
        self.write(topic, "nav_msgs/msg/Odometry", message, stamp_ns)

    def write_pose(
        self,
        topic: str,
        stamp_ns: int,
        frame_id: str,
        T_frame_child: npt.ArrayLike,
        *,
        covariance: npt.ArrayLike | None = None,
    ) -> None:
        """Write ``PoseWithCovarianceStamped`` (or ``PoseStamped`` when no covariance)."""
        header = header_msg(stamp_ns, frame_id)
        if covariance is None:
            message = {"header": header, "pose": pose_msg(T_frame_child)}
            self.write(topic, "geometry_msgs/msg/PoseStamped", message, stamp_ns)
            return
        message = {
            "header": header,
            "pose": {"pose": pose_msg(T_frame_child), "covariance": _covariance(covariance)},
        }
        self.write(topic, "geometry_msgs/msg/PoseWithCovarianceStamped", message, stamp_ns)

    def write_path(self, topic: str, trajectory: Trajectory) -> None:
        """Write a whole trajectory as one ``nav_msgs/Path``, stamped at its last pose."""
        poses = [
            {
                "header": header_msg(int(stamp), trajectory.frame_id),
                "pose": {
                    "position": dict(zip("xyz", (float(v) for v in p), strict=True)),
                    "orientation": dict(zip("xyzw", (float(v) for v in q), strict=True)),
                },
            }
            for stamp, p, q in _rows(trajectory)
        ]
        stamp_ns = int(trajectory.stamps_ns[-1]) if len(trajectory) else 0
        message = {"header": header_msg(stamp_ns, trajectory.frame_id), "poses": poses}
        self.write(topic, "nav_msgs/msg/Path", message, stamp_ns)

    def write_landmark_markers(
        self,
        topic: str,
        stamp_ns: int,
        frame_id: str,
        landmarks: Iterable[tuple[str, npt.ArrayLike, float]],
    ) -> None:
        """Write ``(landmark_id, T_frame_landmark, size_m)`` as a ``MarkerArray`` of tiles."""
        markers: list[dict[str, Any]] = []
        for index, (landmark_id, T, size_m) in enumerate(landmarks):
            base = {
                "header": header_msg(stamp_ns, frame_id),
                "action": 0,
                "lifetime": {"sec": 0, "nanosec": 0},
                "frame_locked": False,
                "points": [],
                "colors": [],
                "mesh_resource": "",
                "mesh_use_embedded_materials": False,
                "pose": pose_msg(T),
            }
            tile = base | {
                "ns": "landmarks",
                "id": index,
                "type": 1,
                "scale": {"x": float(size_m), "y": float(size_m), "z": 0.005},
                "color": {"r": 0.1, "g": 0.4, "b": 0.9, "a": 0.9},
                "text": "",
            }
            label = base | {
                "ns": "landmark_ids",
                "id": index,
                "type": 9,
                "scale": {"x": 0.0, "y": 0.0, "z": 0.08},
                "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0},
                "text": landmark_id,
            }
            markers.extend((tile, label))
        self.write(topic, "visualization_msgs/msg/MarkerArray", {"markers": markers}, stamp_ns)

    def write_apriltag_detections(
        self, topic: str, stamp_ns: int, frame_id: str, detections: Iterable[Detection]
    ) -> None:
        """Write ``apriltag_msgs/AprilTagDetectionArray`` (apriltag_msgs 2.x).

        Corners are written in apriltag order BL, BR, TR, TL (see ``docs/conventions.md``),
        from :class:`Detection`'s TL, TR, BR, BL; ids must be integers.
        """
        items = []
        for det in detections:
            corners = det.corners_px[[3, 2, 1, 0]]
            centre = det.corners_px.mean(axis=0)
            items.append(
                {
                    "family": det.family,
                    "id": int(det.landmark_id),
                    "hamming": 0,
                    "goodness": 0.0,
                    "decision_margin": 0.0,
                    "centre": {"x": float(centre[0]), "y": float(centre[1])},
                    "corners": [{"x": float(u), "y": float(v)} for u, v in corners],
                    "homography": [0.0] * 9,
                }
            )
        message = {"header": header_msg(stamp_ns, frame_id), "detections": items}
        self.write(topic, "apriltag_msgs/msg/AprilTagDetectionArray", message, stamp_ns)


def encode_image(
    image: npt.NDArray[np.uint8], *, image_format: str = "jpeg", jpeg_quality: int = 90
) -> bytes:
    """A grey or BGR image encoded as JPEG (at ``jpeg_quality``) or PNG, as OpenCV does."""
    if image_format == "jpeg":
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    elif image_format == "png":
        ok, buf = cv2.imencode(".png", image)
    else:
        msg = f"image_format must be 'jpeg' or 'png', found {image_format!r}"
        raise ValueError(msg)
    if not ok:
        msg = f"OpenCV could not encode a {image.shape} image as {image_format}"
        raise ValueError(msg)
    return bytes(buf.tobytes())


def _transform_msg(T_a_b: npt.ArrayLike) -> dict[str, Any]:
    pose = pose_msg(T_a_b)
    return {"translation": pose["position"], "rotation": pose["orientation"]}


def _rows(
    trajectory: Trajectory,
) -> Iterator[tuple[int, npt.NDArray[np.float64], npt.NDArray[np.float64]]]:
    for i in range(len(trajectory)):
        yield (
            int(trajectory.stamps_ns[i]),
            trajectory.positions_xyz[i],
            trajectory.orientations_quat_xyzw[i],
        )
