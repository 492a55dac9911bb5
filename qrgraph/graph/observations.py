"""Observations gathered into one frozen :class:`Problem` (numpy only, no gtsam).

A :class:`Problem` holds everything the factor graph needs: the frame times that get a base
pose ``X(i)``, the landmarks ``L(j)``, every detection with the frame and landmark it belongs
to, the cameras (calibration and ``T_base_cam``), odometry between consecutive frames and
the landmark priors from payloads and the map file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Final, NamedTuple

import numpy as np
import numpy.typing as npt

from qrgraph.errors import GraphError
from qrgraph.geometry import (
    invert_T,
    landmark_rotation,
    make_T,
    quat_xyzw_to_matrix,
    quats_xyzw_to_matrices,
)
from qrgraph.types import Finding, format_span, format_stamp, info, warning

if TYPE_CHECKING:
    from collections.abc import Iterable, Mapping

    from qrgraph.graph.motion import MotionPrior
    from qrgraph.graph.observability import UnanchoredGroup
    from qrgraph.types import (
        CameraCalibration,
        Detection,
        LandmarkMap,
        MapLandmark,
        PayloadFacts,
        Trajectory,
    )

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

EXACT_SIGMA_M = 1e-6
"""Standard deviation (m) used for values taken as exact (fixed landmarks, known sizes)."""
EXACT_SIGMA_RAD = 1e-6
"""Standard deviation (rad) used for orientations taken as exact."""


@dataclass(frozen=True, slots=True, kw_only=True)
class CameraModel:
    """One camera: its calibration and ``T_base_cam`` (4, 4), the optical frame in base_link."""

    name: str
    calibration: CameraCalibration
    T_base_cam: F64

    def __post_init__(self) -> None:
        if self.T_base_cam.shape != (4, 4):
            msg = (
                f"T_base_cam of camera {self.name!r} must be (4, 4), found {self.T_base_cam.shape}"
            )
            raise ValueError(msg)


@dataclass(frozen=True, slots=True, kw_only=True)
class LandmarkPrior:
    """What is known about one landmark before solving.

    ``T_map_landmark`` (4, 4) is a full pose prior with ``pose_sigmas`` (6,) in GTSAM's tangent
    order: rotation (rad) then translation (m), in the landmark frame. ``position_m`` (3,) is a
    position prior in map with per-axis ``position_sigmas_m`` (3,) (``inf`` for an unknown
    axis); ``R_map_landmark`` (3, 3) is an orientation prior with ``rotation_sigma_rad``.
    ``size_m`` is a known size (exact); None means the size is estimated. ``robust`` priors
    (from payloads) use a robust loss so that a wrong payload cannot drag the solution.
    """

    landmark_id: str
    source: str
    size_m: float | None = None
    T_map_landmark: F64 | None = None
    pose_sigmas: F64 | None = None
    position_m: F64 | None = None
    position_sigmas_m: F64 | None = None
    R_map_landmark: F64 | None = None
    rotation_sigma_rad: float | None = None
    robust: bool = False

    @property
    def fixes_pose(self) -> bool:
        """Whether the prior fixes the full pose (position and orientation)."""
        return self.T_map_landmark is not None

    @property
    def has_position(self) -> bool:
        """Whether any position component is known."""
        return self.T_map_landmark is not None or (
            self.position_sigmas_m is not None and bool(np.any(np.isfinite(self.position_sigmas_m)))
        )


class OdometryEdge(NamedTuple):
    """Relative motion ``T_bi_bj`` (4, 4) from frame ``i`` to frame ``j``.

    ``sigmas`` (6,) are in GTSAM's Pose3 tangent order: rotation (rad) then translation (m).
    ``information`` (6, 6), in the same order, replaces ``diag(sigmas**-2)`` where the noise
    is correlated (odometry composed over several steps, :mod:`qrgraph.graph.codeless`).
    """

    i: int
    j: int
    T_bi_bj: F64
    sigmas: F64
    information: F64 | None = None


class PlaneTies(NamedTuple):
    """What frames composed out of the graph add to the kept frames' ties to the level plane.

    ``information`` (F, 6, 6) adds to each frame's tie, in GTSAM's tangent order and the
    frame's axes, and ``information_vector`` (F, 6) is that information times its mean: the
    ties of the frames in the runs next to it, carried to it through the odometry
    (:mod:`qrgraph.graph.codeless`).
    """

    information: F64
    information_vector: F64


@dataclass(frozen=True, slots=True, kw_only=True)
class OdometryNoise:
    """Noise of odometry between frames when the messages give no usable covariance.

    Sigmas grow with the distance and the angle travelled: ``sigma = floor + fraction * |d|``.
    The floors are per frame step (``--odom-sigma-m``, ``--odom-sigma-rad``); see
    ``docs/accuracy.md`` for what wider floors do on the rendered scenarios.
    """

    translation_floor_m: float = 0.002
    translation_fraction: float = 0.02
    rotation_floor_rad: float = 0.002
    rotation_fraction: float = 0.02
    rotation_per_m_rad: float = 0.005

    def sigmas(self, T_bi_bj: F64) -> F64:
        """Pose3 sigmas (6,), rotation then translation, for one relative motion."""
        distance = float(np.linalg.norm(T_bi_bj[:3, 3]))
        angle = _rotation_angle(T_bi_bj[:3, :3])
        rot = self.rotation_floor_rad + self.rotation_fraction * angle
        rot += self.rotation_per_m_rad * distance
        trans = self.translation_floor_m + self.translation_fraction * distance
        return np.array([rot, rot, rot, trans, trans, trans])


@dataclass(frozen=True, slots=True, kw_only=True)
class Problem:
    """Everything the estimator needs, checked where it is made.

    - ``frame_stamps_ns`` (F,) int64 increasing: one base pose ``X(i)`` per entry.
    - ``landmark_ids`` (M,): landmark ``L(j)`` has id ``landmark_ids[j]``.
    - ``detections`` (D,), with ``det_frame`` (D,) and ``det_landmark`` (D,) int64 indices.
    - ``cameras``: by camera name, as in ``Detection.camera``.
    - ``odometry``: relative motions between consecutive frames.
    - ``T_odom_base`` (F, 4, 4) or None: odometry poses interpolated at the frame stamps
      (NaN where the odometry does not cover a frame), used for initialization.
    - ``priors``: by landmark id; ``default_size_m`` initializes unknown sizes.
    - ``motion_prior``: the constant-velocity prior between frames no odometry links
      (:mod:`qrgraph.graph.motion`), or None.
    - ``unanchored``: the groups of frames and landmarks left out as nothing anchors them
      (:func:`~qrgraph.graph.observability.without_unanchored`).
    - ``start_ns``: the session start, the origin of the times that messages and the
      report's plots give (:func:`~qrgraph.types.format_stamp`); None: the first frame's stamp.
    - ``plane_ties``: with ``planar``, what frames composed out of the graph add to the kept
      frames' ties to the level plane (:class:`PlaneTies`), or None.
    """

    frame_stamps_ns: I64
    landmark_ids: tuple[str, ...]
    detections: tuple[Detection, ...]
    det_frame: I64
    det_landmark: I64
    cameras: Mapping[str, CameraModel]
    odometry: tuple[OdometryEdge, ...] = ()
    T_odom_base: F64 | None = None
    priors: Mapping[str, LandmarkPrior] = field(default_factory=dict)
    default_size_m: float | None = None
    planar: bool = False
    findings: tuple[Finding, ...] = ()
    motion_prior: MotionPrior | None = None
    unanchored: tuple[UnanchoredGroup, ...] = ()
    start_ns: int | None = None
    plane_ties: PlaneTies | None = None

    def __post_init__(self) -> None:
        d = len(self.detections)
        if self.det_frame.shape != (d,) or self.det_landmark.shape != (d,):
            msg = (
                f"det_frame and det_landmark must have shape ({d},), found"
                f" {self.det_frame.shape} and {self.det_landmark.shape}"
            )
            raise ValueError(msg)
        if np.any(np.diff(self.frame_stamps_ns) <= 0):
            msg = "frame_stamps_ns must increase strictly"
            raise ValueError(msg)
        ties = self.plane_ties
        if ties is not None and ties.information.shape != (self.n_frames, 6, 6):
            msg = f"plane ties must be ({self.n_frames}, 6, 6), found {ties.information.shape}"
            raise ValueError(msg)
        if self.T_odom_base is not None and self.T_odom_base.shape != (self.n_frames, 4, 4):
            msg = f"T_odom_base must be ({self.n_frames}, 4, 4), found {self.T_odom_base.shape}"
            raise ValueError(msg)
        missing = sorted({det.camera for det in self.detections} - set(self.cameras))
        if missing:
            msg = (
                f"detections name cameras {missing} that have no calibration; known:"
                f" {sorted(self.cameras)}"
            )
            raise GraphError(msg)

    @property
    def n_frames(self) -> int:
        """Number of base poses."""
        return int(self.frame_stamps_ns.shape[0])

    @property
    def session_start_ns(self) -> int:
        """``start_ns``, or the first frame's stamp when it is not given (0 without frames)."""
        if self.start_ns is not None:
            return self.start_ns
        return int(self.frame_stamps_ns[0]) if self.n_frames else 0

    def when(self, stamp_ns: int) -> str:
        """``stamp_ns`` as a message says it: seconds from the session start."""
        return format_stamp(stamp_ns, self.session_start_ns)

    def when_frames(self, first: int, last: int | None = None) -> str:
        """The stamp of frame ``first``, or the span of frames ``first`` to ``last``, as said."""
        a = int(self.frame_stamps_ns[first])
        b = a if last is None else int(self.frame_stamps_ns[last])
        return format_span(a, b, self.session_start_ns)

    @property
    def n_landmarks(self) -> int:
        """Number of landmarks."""
        return len(self.landmark_ids)

    def size_known(self, j: int) -> float | None:
        """The known size (m) of landmark ``j``, or None if it is estimated."""
        prior = self.priors.get(self.landmark_ids[j])
        return None if prior is None else prior.size_m


def _rotation_angle(R: F64) -> float:
    c = (float(np.trace(R)) - 1.0) / 2.0
    return math.acos(min(1.0, max(-1.0, c)))


@dataclass(frozen=True, slots=True, kw_only=True)
class PriorSettings:
    """Sigmas of payload facts: the rounding of what is printed.

    A position printed to the centimetre is off by up to 5 mm, uniformly: sigma 1 cm / sqrt(12)
    = 2.9 mm; a yaw printed to the degree, 1 deg / sqrt(12) = 0.29 deg.
    """

    payload_position_sigma_m: float = 0.003
    payload_rotation_sigma_rad: float = math.radians(0.3)


def _payload_prior(landmark_id: str, facts: PayloadFacts, settings: PriorSettings) -> LandmarkPrior:
    """A robust prior on the axes and the orientation a payload states."""
    position = [facts.x_m, facts.y_m, facts.z_m]
    known = np.array([v is not None for v in position])
    position_m = np.array([0.0 if v is None else float(v) for v in position])
    sigmas = np.where(known, settings.payload_position_sigma_m, np.inf)
    rotation = None
    if facts.yaw_rad is not None:
        rotation = landmark_rotation(facts.mount or "wall", facts.yaw_rad)
    return LandmarkPrior(
        landmark_id=landmark_id,
        source="payload",
        size_m=facts.size_m,
        position_m=position_m if known.any() else None,
        position_sigmas_m=sigmas if known.any() else None,
        R_map_landmark=rotation,
        rotation_sigma_rad=None if rotation is None else settings.payload_rotation_sigma_rad,
        robust=True,
    )


def _map_prior(
    lm: MapLandmark, old: LandmarkPrior | None, findings: list[Finding]
) -> LandmarkPrior:
    """The prior of a map entry; it overrides the payload's (``old``) where it says more."""
    size = lm.size_m
    if (
        old is not None
        and old.size_m is not None
        and size is not None
        and abs(old.size_m - size) > 1e-3
    ):
        findings.append(
            warning(
                "map_size_overrides_payload",
                f"landmark {lm.landmark_id!r}: map size {size} m overrides payload size"
                f" {old.size_m} m",
                lm.landmark_id,
                map_size_m=size,
                payload_size_m=old.size_m,
            )
        )
    if size is None and old is not None:
        size = old.size_m
    pos = lm.position_sigma_m or EXACT_SIGMA_M
    if lm.position_m is not None and lm.orientation_xyzw is not None:
        rot = lm.orientation_sigma_rad or EXACT_SIGMA_RAD
        return LandmarkPrior(
            landmark_id=lm.landmark_id,
            source="map",
            size_m=size,
            T_map_landmark=make_T(quat_xyzw_to_matrix(lm.orientation_xyzw), lm.position_m),
            pose_sigmas=np.array([rot, rot, rot, pos, pos, pos]),
        )
    if lm.position_m is not None:
        return LandmarkPrior(
            landmark_id=lm.landmark_id,
            source="map",
            size_m=size,
            position_m=np.asarray(lm.position_m, dtype=np.float64),
            position_sigmas_m=np.full(3, pos),
        )
    base = old or LandmarkPrior(landmark_id=lm.landmark_id, source="map")
    if lm.orientation_xyzw is not None:  # an orientation without a position
        return replace(
            base,
            size_m=size,
            R_map_landmark=quat_xyzw_to_matrix(lm.orientation_xyzw),
            rotation_sigma_rad=lm.orientation_sigma_rad or EXACT_SIGMA_RAD,
        )
    return replace(base, size_m=size)


def landmark_priors(
    landmark_map: LandmarkMap | None,
    payload_facts: Mapping[str, PayloadFacts],
    settings: PriorSettings | None = None,
) -> tuple[dict[str, LandmarkPrior], list[Finding]]:
    """Priors by landmark id from the map (which wins) and payload facts, and findings.

    A map entry with a pose and no sigma is fixed (exact); with sigmas it is a prior. A payload
    gives a position prior on the axes it states and an orientation prior when it states a
    yaw (with its mount, ``wall`` when none is given).
    """
    settings = settings or PriorSettings()
    findings: list[Finding] = []
    priors = {lid: _payload_prior(lid, facts, settings) for lid, facts in payload_facts.items()}
    if landmark_map is not None:
        for lm in landmark_map.landmarks:
            priors[lm.landmark_id] = _map_prior(lm, priors.get(lm.landmark_id), findings)
        if landmark_map.default_size_m is not None:
            findings.append(
                info(
                    "map_default_size",
                    "unlisted landmarks take the map's default size"
                    f" {landmark_map.default_size_m} m",
                    size_m=landmark_map.default_size_m,
                )
            )
    return priors, findings


def group_frames(stamps_ns: Iterable[int], tolerance_ns: int) -> tuple[I64, dict[int, int]]:
    """Frame stamps (F,) and a map from each input stamp to its frame index.

    Stamps within ``tolerance_ns`` of the first stamp of a group share one frame (a rig's
    cameras triggered together); the frame takes the group's first stamp.
    """
    unique = sorted(set(stamps_ns))
    frames: list[int] = []
    index: dict[int, int] = {}
    for stamp in unique:
        if not frames or stamp - frames[-1] > tolerance_ns:
            frames.append(stamp)
        index[stamp] = len(frames) - 1
    return np.array(frames, dtype=np.int64), index


COVARIANCE_UNKNOWN: Final = 1e3
"""A reported variance this large means "not measured" (ROS drivers put 1e3 to 1e9 there)."""
_MIN_SIGMA: Final = 1e-4
"""Sigma floor (m, rad) of a step whose reported covariance did not grow."""


def reported_variances(odometry: Trajectory, stamps_ns: I64, notes: list[Finding]) -> F64 | None:
    """Variances (F, 3) of x, y and yaw that the odometry reports at ``stamps_ns``, if sane.

    Dead reckoning's pose covariance grows along the session, and what it grows by over a
    step is that step's noise. The covariance is used when its x, y and yaw variances are
    finite, below :data:`COVARIANCE_UNKNOWN`, never shrink and grow in total; otherwise None,
    and ``notes`` says why (a constant covariance is a configured guess, not a measurement).
    Interpolated linearly in time; NaN outside the odometry's span.
    """
    if odometry.covariances is None:
        return None
    ros = np.diagonal(odometry.covariances, axis1=1, axis2=2)[:, [0, 1, 5]]  # x, y, yaw
    why = ""
    if not np.all(np.isfinite(ros)) or np.any(ros < 0) or np.any(ros >= COVARIANCE_UNKNOWN):
        why = f"its x, y or yaw variance is negative, not finite or >= {COVARIANCE_UNKNOWN:g}"
    elif np.any(np.diff(ros, axis=0) < -1e-12):
        why = "its x, y or yaw variance shrinks somewhere (not dead reckoning)"
    elif np.any(ros[-1] <= ros[0]):
        why = "its x, y or yaw variance does not grow along the session"
    if why:
        notes.append(
            info(
                "odometry_noise_model",
                f"odometry covariance not used ({why}); the configured noise per step is used",
                model="configured",
            )
        )
        return None
    t = odometry.stamps_ns.astype(np.float64)
    out = np.column_stack(
        [np.interp(stamps_ns.astype(np.float64), t, ros[:, k], np.nan, np.nan) for k in range(3)]
    )
    notes.append(
        info(
            "odometry_noise_model",
            "odometry noise per step: the growth of the messages' covariance (x, y, yaw)",
            model="covariance_growth",
        )
    )
    return out


def odometry_edges(
    T_odom_base: F64, noise: OdometryNoise, variances: F64 | None = None
) -> tuple[OdometryEdge, ...]:
    """Edges between consecutive frames that both have an odometry pose.

    With ``variances`` (F, 3) from :func:`reported_variances`, a step's x, y and yaw sigmas
    are the square roots of what those grew by over it; z, roll and pitch, which 2D odometry
    does not measure, keep ``noise``'s.
    """
    edges: list[OdometryEdge] = []
    for i in range(T_odom_base.shape[0] - 1):
        if not (np.all(np.isfinite(T_odom_base[i])) and np.all(np.isfinite(T_odom_base[i + 1]))):
            continue
        T_bi_bj = invert_T(T_odom_base[i]) @ T_odom_base[i + 1]
        sigmas = noise.sigmas(T_bi_bj)
        if variances is not None and np.all(np.isfinite(variances[[i, i + 1]])):
            grown = np.maximum(variances[i + 1] - variances[i], 0.0)
            xy = math.sqrt(0.5 * float(grown[0] + grown[1]) + _MIN_SIGMA**2)
            sigmas[2] = math.sqrt(float(grown[2]) + _MIN_SIGMA**2)  # tangent order: yaw
            sigmas[3] = sigmas[4] = xy
        edges.append(OdometryEdge(i, i + 1, T_bi_bj, sigmas))
    return tuple(edges)


def make_problem(
    detections: Iterable[Detection],
    cameras: Mapping[str, CameraModel],
    *,
    odometry: Trajectory | None = None,
    odometry_noise: OdometryNoise | None = None,
    priors: Mapping[str, LandmarkPrior] | None = None,
    default_size_m: float | None = None,
    ignore_ids: Iterable[str] = (),
    frame_tolerance_ns: int = 1_000_000,
    camera_stamps_ns: Iterable[int] = (),
    planar: bool | None = False,
    findings: Iterable[Finding] = (),
    motion_prior: MotionPrior | None = None,
    start_ns: int | None = None,
) -> Problem:
    """Collect detections, cameras, odometry (``T_odom_base``) and priors into a Problem.

    Every detection stamp gets a frame. ``camera_stamps_ns`` are the stamps of all camera
    frames read, detections or not: those without detections get a frame too when the
    odometry covers them (nothing else would constrain them; the others are counted in the
    findings); with ``motion_prior``, also those it reaches (:meth:`MotionPrior.reached`).
    Detections of ignored ids are dropped; a landmark seen in one detection only is kept and
    reported (it constrains nothing but itself). ``planar`` None holds the base poses level
    when the odometry is planar and a landmark position fixes the map frame
    (:func:`planar_by_default`). ``start_ns`` is the session start (``Problem.start_ns``);
    by default the first of the camera stamps and detections given.
    """
    given = tuple(detections)
    camera_stamps = set(camera_stamps_ns)
    if start_ns is None and (given or camera_stamps):
        start_ns = min([*(d.stamp_ns for d in given), *camera_stamps])
    ignored = frozenset(ignore_ids)
    dets = tuple(d for d in given if d.landmark_id not in ignored)
    if not dets:
        msg = "no detections to solve from (after dropping ignored ids)"
        raise GraphError(msg)
    notes = list(findings)
    blank = camera_stamps - {d.stamp_ns for d in dets}
    extra = _odometry_covered(blank, odometry, notes if motion_prior is None else [])
    if motion_prior is not None:
        anchors = [*(d.stamp_ns for d in dets), *extra]
        extra = motion_prior.reached(blank, anchors, notes, frame_tolerance_ns)
    stamps = [*(d.stamp_ns for d in dets), *extra]
    frame_stamps, frame_of = group_frames(stamps, frame_tolerance_ns)
    # One detection per (frame, camera, landmark): repeated detections keep the first.
    seen: set[tuple[int, str, str]] = set()
    kept: list[Detection] = []
    for det in dets:
        key = (frame_of[det.stamp_ns], det.camera, det.landmark_id)
        if key in seen:
            notes.append(
                warning(
                    "repeated_detection",
                    f"landmark {det.landmark_id!r} detected twice by {det.camera!r} at"
                    f" {format_stamp(det.stamp_ns, start_ns)}; the repeat was dropped",
                    det.landmark_id,
                    camera=det.camera,
                    stamp_ns=det.stamp_ns,
                )
            )
            continue
        seen.add(key)
        kept.append(det)
    landmark_ids = tuple(sorted({d.landmark_id for d in kept}, key=_id_key))
    lm_index = {lid: j for j, lid in enumerate(landmark_ids)}
    T_odom_base = None
    edges: tuple[OdometryEdge, ...] = ()
    if odometry is not None:
        T_odom_base = odometry.poses_at(frame_stamps)
        variances = (
            None
            if odometry_noise is not None
            else reported_variances(odometry, frame_stamps, notes)
        )
        edges = odometry_edges(T_odom_base, odometry_noise or OdometryNoise(), variances)
        uncovered = int(np.count_nonzero(~np.isfinite(T_odom_base[:, 0, 0])))
        if uncovered:
            tied = "; the motion prior ties them to their neighbours" if motion_prior else ""
            notes.append(
                warning(
                    "frames_outside_odometry",
                    f"{uncovered} of {len(frame_stamps)} frames lie outside the odometry's time"
                    f" span{tied}",
                    frames=uncovered,
                )
            )
    if planar is None:
        planar = planar_by_default(odometry, priors or {}, notes)
    return Problem(
        frame_stamps_ns=frame_stamps,
        landmark_ids=landmark_ids,
        detections=tuple(kept),
        det_frame=np.array([frame_of[d.stamp_ns] for d in kept], dtype=np.int64),
        det_landmark=np.array([lm_index[d.landmark_id] for d in kept], dtype=np.int64),
        cameras=dict(cameras),
        odometry=edges,
        T_odom_base=T_odom_base,
        priors=dict(priors or {}),
        default_size_m=default_size_m,
        planar=planar,
        findings=tuple(notes),
        motion_prior=motion_prior,
        start_ns=start_ns,
    )


PLANAR_ODOMETRY_Z_M: Final = 1e-3
PLANAR_ODOMETRY_TILT_RAD: Final = 1e-3


def is_planar(odometry: Trajectory) -> bool:
    """Whether every pose of ``odometry`` is at one height and level with the first.

    2D wheel odometry reports z, roll and pitch as constants: within ``PLANAR_ODOMETRY_Z_M``
    of each other, and z axes within ``PLANAR_ODOMETRY_TILT_RAD`` of the first pose's.
    """
    if len(odometry) < 2:  # one pose says nothing about motion
        return False
    z = odometry.positions_xyz[:, 2]
    axes = quats_xyzw_to_matrices(odometry.orientations_quat_xyzw)[:, :, 2]
    cos = np.clip(axes @ axes[0], -1.0, 1.0)
    return bool(np.ptp(z) <= PLANAR_ODOMETRY_Z_M) and bool(
        np.all(np.arccos(cos) <= PLANAR_ODOMETRY_TILT_RAD)
    )


def planar_by_default(
    odometry: Trajectory | None, priors: Mapping[str, LandmarkPrior], notes: list[Finding]
) -> bool:
    """Whether to hold the base poses level when the user said neither ``--planar`` nor not.

    Yes when the odometry is planar (:func:`is_planar`: a ground robot's 2D odometry) and a
    known landmark position fixes the map frame, whose z axis is then up; either way it is
    said in ``notes``.
    """
    if odometry is None or not is_planar(odometry):
        return False
    what = (
        f"the odometry ({odometry.frame_id} -> {odometry.child_frame_id}) is planar: z, roll"
        f" and pitch constant over its {len(odometry)} poses"
    )
    if not any(p.fixes_pose or p.has_position for p in priors.values()):
        notes.append(
            info(
                "planar",
                f"{what}, but no landmark position fixes the map frame: poses not held level",
                held=False,
            )
        )
        return False
    notes.append(
        info(
            "planar",
            f"{what}; base poses are held near one level plane (--no-planar: not)",
            held=True,
        )
    )
    return True


def _odometry_covered(
    stamps_ns: set[int], odometry: Trajectory | None, notes: list[Finding]
) -> list[int]:
    """The camera stamps without detections that odometry covers; the rest are counted."""
    if not stamps_ns:
        return []
    covered: list[int] = []
    if odometry is not None and len(odometry):
        first, last = int(odometry.stamps_ns[0]), int(odometry.stamps_ns[-1])
        covered = sorted(t for t in stamps_ns if first <= t <= last)
    if len(covered) < len(stamps_ns):
        notes.append(
            warning(
                "frames_without_pose",
                f"{len(stamps_ns) - len(covered)} camera frames have no detection and no"
                " odometry around them: nothing constrains them, so they get no pose",
                frames=len(stamps_ns) - len(covered),
            )
        )
    return covered


def _id_key(landmark_id: str) -> tuple[int, int, str]:
    return (0, int(landmark_id), "") if landmark_id.isdigit() else (1, 0, landmark_id)
