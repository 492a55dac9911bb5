"""Frozen records passed between the stages of qrgraph.

Every array documents its shape and frame, and each record checks shapes where it is made.
Poses are 4x4 homogeneous matrices named ``T_a_b``; quaternions are xyzw (ROS order); time
is integer nanoseconds; lengths are metres; image coordinates are pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final, Literal

import numpy as np
import numpy.typing as npt

from qrgraph.geometry import DISTORTION_MODELS, interpolate_poses

if TYPE_CHECKING:
    from collections.abc import Iterable

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

NS_PER_S: Final = 1_000_000_000
_NS_PER_MS: Final = 1_000_000


def format_stamp(stamp_ns: int, start_ns: int | None) -> str:
    """A header stamp as a message says it (``docs/conventions.md``, Time).

    In a session (``start_ns``, the session start), seconds from it to the millisecond:
    ``t=12.345 s``, the time axis of the reports' plots. Without one (None), the stamp itself
    in seconds with all nine decimals, as a TUM file writes it: ``1690000000.123456789 s``.
    """
    if start_ns is not None:
        ms = (int(stamp_ns) - int(start_ns) + _NS_PER_MS // 2) // _NS_PER_MS  # exact, half up
        sign = "-" if ms < 0 else ""
        return f"t={sign}{abs(ms) // 1000}.{abs(ms) % 1000:03d} s"
    return f"{_absolute_seconds(int(stamp_ns))} s"


def format_span(first_ns: int, last_ns: int, start_ns: int | None) -> str:
    """Two stamps as :func:`format_stamp` says them, one unit: ``t=1.200\u20133.400 s``.

    A span of one stamp is that stamp.
    """
    if int(first_ns) == int(last_ns):
        return format_stamp(first_ns, start_ns)
    first, last = format_stamp(first_ns, start_ns), format_stamp(last_ns, start_ns)
    return f"{first.removesuffix(' s')}\u2013{last.removeprefix('t=')}"


def _absolute_seconds(stamp_ns: int) -> str:
    whole, frac = divmod(abs(stamp_ns), NS_PER_S)
    return f"{'-' if stamp_ns < 0 else ''}{whole}.{frac:09d}"


def _check_shape(name: str, array: npt.NDArray[np.generic], shape: tuple[int | None, ...]) -> None:
    ok = array.ndim == len(shape) and all(
        want is None or have == want for have, want in zip(array.shape, shape, strict=True)
    )
    if not ok:
        want_text = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        msg = f"{name} must have shape {want_text}, found {array.shape}"
        raise ValueError(msg)


@dataclass(frozen=True, slots=True, kw_only=True)
class CameraCalibration:
    """Intrinsics of one camera, as in ``sensor_msgs/CameraInfo``.

    ``K`` (3, 3) maps the camera optical frame (x right, y down, z forward) to pixels.
    ``D`` holds the coefficients of ``distortion_model`` in ROS order (see
    :func:`qrgraph.geometry.distort_normalized`).
    """

    frame_id: str
    width_px: int
    height_px: int
    K: F64
    distortion_model: str
    D: F64

    def __post_init__(self) -> None:
        _check_shape("K", self.K, (3, 3))
        _check_shape("D", self.D, (None,))
        if self.distortion_model not in DISTORTION_MODELS:
            msg = (
                f"distortion model {self.distortion_model!r} of camera {self.frame_id!r} is not"
                f" supported; expected one of {list(DISTORTION_MODELS)}"
            )
            raise ValueError(msg)
        if self.width_px <= 0 or self.height_px <= 0:
            msg = (
                f"camera {self.frame_id!r} has image size {self.width_px}x{self.height_px};"
                " expected positive width and height"
            )
            raise ValueError(msg)
        if not (self.K[0, 0] > 0 and self.K[1, 1] > 0):
            msg = f"camera {self.frame_id!r} has non-positive focal lengths in K: {self.K.tolist()}"
            raise ValueError(msg)

    @property
    def fx(self) -> float:
        """Focal length along x (px)."""
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        """Focal length along y (px)."""
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        """Principal point x (px)."""
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        """Principal point y (px)."""
        return float(self.K[1, 2])


@dataclass(frozen=True, slots=True, kw_only=True)
class Camera:
    """One camera of a recording: where its data is and how it is calibrated.

    ``frame_id`` is the camera's optical frame in tf. At least one of ``image_topic`` and
    ``detection_topic`` (recorded detections) is set; discovery may set both.
    """

    name: str
    frame_id: str
    image_topic: str | None
    image_type: str | None
    detection_topic: str | None
    info_topic: str | None
    calibration: CameraCalibration | None


@dataclass(frozen=True, slots=True, kw_only=True)
class ImageFrame:
    """One decoded camera image.

    ``image`` is (H, W) uint8 grey, row 0 at the top; ``stamp_ns`` is the header stamp.
    """

    stamp_ns: int
    topic: str
    frame_id: str
    image: npt.NDArray[np.uint8]

    def __post_init__(self) -> None:
        _check_shape("image", self.image, (None, None))


@dataclass(frozen=True, slots=True, kw_only=True)
class Detection:
    """One landmark seen in one image.

    ``corners_px`` (4, 2) are pixel coordinates of the symbol corners in the order TL, TR, BR,
    BL of the landmark frame (see ``docs/conventions.md``), whatever the detector returned.
    ``payload`` is the raw payload bytes (None for recorded AprilTag detections).
    ``sigma_px`` is the standard deviation of each corner coordinate.
    """

    stamp_ns: int
    camera: str
    family: str
    landmark_id: str
    corners_px: F64
    payload: bytes | None = None
    sigma_px: float = 1.0
    source: str = ""

    def __post_init__(self) -> None:
        _check_shape("corners_px", self.corners_px, (4, 2))


@dataclass(frozen=True, slots=True, kw_only=True)
class Trajectory:
    """Poses of ``child_frame_id`` in ``frame_id`` over time.

    ``stamps_ns`` (N,) int64, increasing; ``positions_xyz`` (N, 3) metres in ``frame_id``;
    ``orientations_quat_xyzw`` (N, 4). ``covariances`` (N, 6, 6), when known, is in ROS order:
    x, y, z, rotation about x, y, z (translation first, unlike GTSAM's tangent order).
    """

    frame_id: str
    child_frame_id: str
    stamps_ns: I64
    positions_xyz: F64
    orientations_quat_xyzw: F64
    covariances: F64 | None = None

    def __post_init__(self) -> None:
        _check_shape("stamps_ns", self.stamps_ns, (None,))
        n = self.stamps_ns.shape[0]
        _check_shape("positions_xyz", self.positions_xyz, (n, 3))
        _check_shape("orientations_quat_xyzw", self.orientations_quat_xyzw, (n, 4))
        if self.covariances is not None:
            _check_shape("covariances", self.covariances, (n, 6, 6))

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    def poses_at(self, stamps_ns: I64) -> F64:
        """Poses (N, 4, 4) at ``stamps_ns``, interpolated; NaN outside the time span.

        Between two samples the position is linear in time and the orientation a slerp;
        a stamp equal to a sample's gets that sample. Raises ``ValueError`` naming the first
        sample whose quaternion has no rotation (zero or non-finite norm).
        """
        query = np.asarray(stamps_ns, dtype=np.int64)
        out = np.full((query.shape[0], 4, 4), np.nan)
        if len(self) == 0:
            return out
        norms = np.linalg.norm(self.orientations_quat_xyzw, axis=1)
        bad = np.flatnonzero(~np.isfinite(norms) | (norms < 1e-6))
        if bad.size:
            k = int(bad[0])
            msg = (
                f"trajectory {self.frame_id} -> {self.child_frame_id}: sample {k} (stamp"
                f" {format_stamp(int(self.stamps_ns[k]), None)}) has quaternion xyzw"
                f" {self.orientations_quat_xyzw[k].tolist()}, which has no rotation"
            )
            raise ValueError(msg)
        q = self.orientations_quat_xyzw / norms[:, None]
        t = self.stamps_ns
        b = np.searchsorted(t, query, side="left")  # first sample at or after the stamp
        exact = np.zeros(query.shape[0], dtype=bool)
        inside = b < len(t)
        exact[inside] = t[b[inside]] == query[inside]
        ok = exact | (inside & (b > 0))
        j = b[ok]
        i = np.where(exact[ok], j, j - 1)
        span = (t[j] - t[i]).astype(np.float64)  # integer differences first: stamps are ~1e18
        alpha = (query[ok] - t[i]).astype(np.float64) / np.where(span > 0, span, 1.0)
        out[ok] = interpolate_poses(self.positions_xyz[i], q[i], self.positions_xyz[j], q[j], alpha)
        return out


Mount = Literal["wall", "floor", "ceiling"]


@dataclass(frozen=True, slots=True, kw_only=True)
class PayloadFacts:
    """What a QR payload says about its landmark; None means unknown, to be estimated.

    Positions are metres in ``map``. ``yaw_rad`` is, for a wall code, the direction its face
    points, counter-clockwise from map +x; for floor and ceiling codes the direction of the
    code's up edge. ``kind`` names the payload format that was recognised.
    """

    landmark_id: str
    kind: Literal["json", "paper", "text"]
    size_m: float | None = None
    x_m: float | None = None
    y_m: float | None = None
    z_m: float | None = None
    yaw_rad: float | None = None
    mount: Mount | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class MapLandmark:
    """One landmark of a map file; every field but ``landmark_id`` may be unknown.

    ``position_m`` (3,) is the symbol centre in the map frame; ``orientation_xyzw`` (4,) is the
    landmark frame's rotation in the map frame, so together they are ``T_map_landmark``.
    """

    landmark_id: str
    family: str = "qr"
    size_m: float | None = None
    position_m: F64 | None = None
    orientation_xyzw: F64 | None = None
    position_sigma_m: float | None = None
    orientation_sigma_rad: float | None = None

    def __post_init__(self) -> None:
        if self.position_m is not None:
            _check_shape("position_m", self.position_m, (3,))
        if self.orientation_xyzw is not None:
            _check_shape("orientation_xyzw", self.orientation_xyzw, (4,))


@dataclass(frozen=True, slots=True, kw_only=True)
class LandmarkMap:
    """A landmark map: known facts per landmark id, in frame ``frame_id``."""

    frame_id: str = "map"
    default_size_m: float | None = None
    ignore_ids: frozenset[str] = field(default_factory=frozenset)
    landmarks: tuple[MapLandmark, ...] = ()

    def by_id(self) -> dict[str, MapLandmark]:
        """Landmarks keyed by id."""
        return {lm.landmark_id: lm for lm in self.landmarks}


Severity = Literal["info", "warning", "error"]
SEVERITIES: tuple[Severity, ...] = ("info", "warning", "error")


@dataclass(frozen=True, slots=True, kw_only=True)
class Finding:
    """Something a stage found that the user should know: information, a warning or a flag.

    ``kind`` is a stable name that code and tests branch on (``odometry_misfit``,
    ``landmark_in_two_places``, ...); ``message`` is the sentence shown to a person and never
    parsed. ``subject`` names what the finding is about (a landmark id, a topic, a camera, a
    file; empty for the session as a whole), and ``data`` holds its numbers as plain JSON
    values.
    """

    kind: str
    severity: Severity
    message: str
    subject: str = ""
    data: dict[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.severity not in SEVERITIES:
            msg = f"finding {self.kind!r}: severity {self.severity!r} is not one of {SEVERITIES}"
            raise ValueError(msg)

    def __str__(self) -> str:
        return self.message

    @classmethod
    def from_json(cls, obj: dict[str, Any]) -> Finding:
        """A finding read back from :meth:`to_json`'s document."""
        return cls(
            kind=str(obj["kind"]),
            severity=obj["severity"],
            message=str(obj["message"]),
            subject=str(obj.get("subject", "")),
            data=dict(obj.get("data", {})),
        )

    def to_json(self) -> dict[str, object]:
        """The finding as plain JSON types."""
        out: dict[str, object] = {
            "kind": self.kind,
            "severity": self.severity,
            "message": self.message,
        }
        if self.subject:
            out["subject"] = self.subject
        if self.data:
            out["data"] = self.data
        return out


def info(kind: str, message: str, subject: str = "", **data: object) -> Finding:
    """An information :class:`Finding`: what the run chose or did, not a problem."""
    return Finding(kind=kind, severity="info", message=message, subject=subject, data=data)


def warning(kind: str, message: str, subject: str = "", **data: object) -> Finding:
    """A warning :class:`Finding`: the result stands, but something needs a look."""
    return Finding(kind=kind, severity="warning", message=message, subject=subject, data=data)


AGGREGATE_KEEP = 5
"""Findings of one kind beyond this many are shown as one (:func:`aggregate`)."""


def aggregate(findings: Iterable[Finding], keep: int = AGGREGATE_KEEP) -> list[Finding]:
    """``findings`` with each kind found more than ``keep`` times made one finding.

    The one finding, in the place of the kind's first, has the kind, its most severe
    severity, the first message with the count, and ``data`` ``{"count": N, "examples": [the
    first keep findings' JSON]}``; kinds found ``keep`` times or fewer are left as they are.
    """
    found = list(findings)
    by_kind: dict[str, list[Finding]] = {}
    for finding in found:
        by_kind.setdefault(finding.kind, []).append(finding)
    out: list[Finding] = []
    for finding in found:
        same = by_kind[finding.kind]
        if len(same) <= keep:
            out.append(finding)
        elif finding is same[0]:
            severity = max((f.severity for f in same), key=SEVERITIES.index)
            subjects = {f.subject for f in same}
            out.append(
                Finding(
                    kind=finding.kind,
                    severity=severity,
                    message=f"{finding.message} (and {len(same) - 1} more {finding.kind})",
                    subject=finding.subject if len(subjects) == 1 else "",
                    data={"count": len(same), "examples": [f.to_json() for f in same[:keep]]},
                )
            )
    return out


def of_kind(findings: Iterable[Finding], kind: str) -> list[Finding]:
    """The findings of one ``kind``."""
    return [f for f in findings if f.kind == kind]
