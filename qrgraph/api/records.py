"""The records of the refine API: its options, and its results as typed values.

:class:`RefineOptions` is what the estimator does, :class:`OutputOptions` what is written;
:class:`RefineSummary` is ``summary.json``, made from the estimate once and never mutated;
:class:`Provenance` says what made it, from what.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from qrgraph.errors import GraphError, require_positive
from qrgraph.geometry import BASE_FRAME, MAP_FRAME, matrix_to_quat_xyzw
from qrgraph.types import Finding, Trajectory, aggregate

if TYPE_CHECKING:
    from collections.abc import Iterable, Sequence
    from pathlib import Path

    from qrgraph.api.session import SessionData
    from qrgraph.graph.association import AssociationChoice
    from qrgraph.graph.estimate import Estimate
    from qrgraph.graph.motion import MotionPrior
    from qrgraph.graph.observations import OdometryNoise, PriorSettings, Problem
    from qrgraph.graph.selfcal import SelfCalSettings
    from qrgraph.graph.solve import Solution, SolveSettings
    from qrgraph.graph.timeoffset import TimeOffset, TimeOffsetSettings
    from qrgraph.io.digest import HashedFile
    from qrgraph.io.session import SessionLayout
    from qrgraph.types import LandmarkMap

F64 = npt.NDArray[np.float64]

LOSSES = ("huber", "cauchy", "none")
MOTION_PRIOR_MODES = ("auto", "on", "off")
EXTRINSICS_MODES = ("auto", "on", "off")
ODOMETRY_ASSOCIATIONS = ("auto", "interpolate", "paired")


@dataclass(frozen=True, slots=True, kw_only=True)
class RefineOptions:
    """What the estimator does (the solve flags of ``qrgraph refine``).

    ``odom_sigma_m`` and ``odom_sigma_rad`` replace the floors of the odometry noise per
    frame step (:class:`~qrgraph.graph.observations.OdometryNoise`); the parts that grow
    with distance and angle stay. ``odom_association`` is ``interpolate`` (odometry at each
    frame's stamp), ``paired`` (:func:`~qrgraph.api.session.paired_odometry`) or ``auto``
    (:func:`~qrgraph.api.session.associated_odometry`). ``planar``
    None holds the base level when the odometry is 2D and a landmark position is known
    (:func:`~qrgraph.graph.observations.planar_by_default`).
    """

    planar: bool | None = None
    loss: str = "huber"
    sigma_px: float | None = None
    odom_sigma_m: float | None = None
    odom_sigma_rad: float | None = None
    odom_association: str = "auto"
    selfcal: SelfCalSettings | None = None
    """``--refine-intrinsics`` and the self-calibration priors; None: intrinsics held."""
    extrinsics: str = "auto"
    """``--refine-extrinsics``: ``on`` estimates every camera's ``T_base_cam`` (prior: tf, with
    :attr:`selfcal`'s sigmas), ``off`` holds them, ``auto`` estimates them on a rig of two or
    more cameras, whose relative mounts the codes observe (``docs/accuracy.md``, "Camera
    mounts"), and holds a single camera's, which only the odometry could tell apart from the
    motion. ``auto`` also keeps ``selfcal.extrinsics`` when that asks for them."""
    time_offset: TimeOffsetSettings | None = None
    """``--estimate-time-offset`` and its search; None: image stamps taken as they are."""
    motion_prior: MotionPrior | None = None
    """The motion prior's noise (:mod:`qrgraph.graph.motion`); None: the defaults."""
    motion_prior_mode: str = "auto"
    """``--motion-prior``: ``on`` between every pair of frames no odometry links, ``off``, or
    ``auto``: on when the session has odometry, so that only frames outside its span (or a
    pair it skips) are tied by the prior; off without odometry, where the prior would tie
    every frame (``docs/accuracy.md``, "Motion prior")."""
    compose_codeless: bool = True
    """Compose the frames that see no code out of the graph and place them from their odometry
    after the solve (:mod:`qrgraph.graph.codeless`); False: every frame is a variable."""

    def check(self, layout: SessionLayout) -> None:
        """Refuse bad options and a session with no calibrated camera, before any detection."""
        from qrgraph.io.session import require_calibrations  # noqa: PLC0415

        require_calibrations(layout, one=True)
        if self.sigma_px is not None:
            require_positive("--sigma-px", self.sigma_px, GraphError, unit=" of pixels")
        for name, value, allowed in (
            ("loss", self.loss, LOSSES),
            ("motion prior mode", self.motion_prior_mode, MOTION_PRIOR_MODES),
            ("odometry association", self.odom_association, ODOMETRY_ASSOCIATIONS),
            ("extrinsics mode", self.extrinsics, EXTRINSICS_MODES),
        ):
            if value not in allowed:
                listed = ", ".join(repr(a) for a in allowed[:-1]) + f" or {allowed[-1]!r}"
                msg = f"unknown {name} {value!r}; expected {listed}"
                raise GraphError(msg)

    def odometry_noise(self) -> OdometryNoise | None:
        """The odometry noise model the options set, or None when they set none.

        None lets the odometry's own covariance decide where it is sane, else the default
        model (:func:`~qrgraph.graph.observations.reported_variances`).
        """
        from qrgraph.graph.observations import OdometryNoise  # noqa: PLC0415

        if self.odom_sigma_m is None and self.odom_sigma_rad is None:
            return None
        noise = OdometryNoise()
        for name, value in (
            ("translation_floor_m", self.odom_sigma_m),
            ("rotation_floor_rad", self.odom_sigma_rad),
        ):
            if value is not None:
                require_positive(f"odometry sigma {name}", value, GraphError)
                noise = replace(noise, **{name: value})
        return noise

    def motion_prior_of(self, *, has_odometry: bool) -> MotionPrior | None:
        """The motion prior that :attr:`motion_prior_mode` asks for in a session."""
        from qrgraph.graph.motion import MotionPrior  # noqa: PLC0415

        mode = self.motion_prior_mode
        if mode == "on" or (mode == "auto" and has_odometry):
            return self.motion_prior or MotionPrior()
        return None

    @staticmethod
    def first_pass_priors() -> PriorSettings:
        """The first pass's loose payload priors (``estimate.PAYLOAD_CHECK_PRIORS``)."""
        from qrgraph.graph.estimate import PAYLOAD_CHECK_PRIORS  # noqa: PLC0415

        return PAYLOAD_CHECK_PRIORS

    def to_json(self) -> dict[str, Any]:
        """The options as plain JSON: every field, the settings records as dicts.

        A settings record left at None (this qrgraph version's defaults) stays None.
        """
        document = plain_json(self)
        assert isinstance(document, dict)
        return document

    def solve_settings(self, problem: Problem | None = None) -> SolveSettings:
        """The graph's settings for ``problem``: loss, self-calibration, frames composed out.

        ``auto`` extrinsics on a rig (:attr:`extrinsics`) hold the mount of the camera with the
        most detections, which defines the base frame, and estimate the others' against it.
        Without ``problem``, ``auto`` estimates none.
        """
        from qrgraph.graph.build import GraphSettings  # noqa: PLC0415
        from qrgraph.graph.selfcal import SelfCalSettings  # noqa: PLC0415
        from qrgraph.graph.solve import SolveSettings  # noqa: PLC0415

        selfcal = self.selfcal
        asked = selfcal is not None and selfcal.extrinsics
        rig = problem is not None and len(problem.cameras) >= 2
        extrinsics = self.extrinsics == "on" or (self.extrinsics == "auto" and (asked or rig))
        if selfcal is None and extrinsics:
            selfcal = SelfCalSettings(intrinsics=False, extrinsics=True)
        elif selfcal is not None:
            selfcal = replace(selfcal, extrinsics=extrinsics)
        if selfcal is not None and self.extrinsics == "auto" and not asked and rig:
            assert problem is not None  # rig, for mypy
            seen = Counter(d.camera for d in problem.detections)
            reference = max(sorted(problem.cameras), key=lambda name: seen[name])
            selfcal = replace(selfcal, reference_camera=reference)
        return SolveSettings(
            graph=GraphSettings(loss=self.loss, selfcal=selfcal),  # type: ignore[arg-type]
            compose_codeless=self.compose_codeless,
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class OutputOptions:
    """What :meth:`~qrgraph.api.refine.RefineResult.write` writes, and over what."""

    force: bool = False
    """Overwrite outputs that exist (``--force``)."""
    mcap: bool = True
    """``refined.mcap`` (``--no-mcap``: not)."""
    report: bool = True
    """``report.html`` with the trajectory, residual and landmark plots (``--no-report``)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class RefinedTrajectory:
    """The refined trajectory: ``stamps_ns`` (N,) and ``T_map_base`` (N, 4, 4)."""

    stamps_ns: npt.NDArray[np.int64]
    T_map_base: F64

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    def to_trajectory(self) -> Trajectory:
        """The same poses as a ``map -> base_link`` :class:`~qrgraph.types.Trajectory`."""
        return Trajectory(
            frame_id=MAP_FRAME,
            child_frame_id=BASE_FRAME,
            stamps_ns=self.stamps_ns,
            positions_xyz=self.T_map_base[:, :3, 3].copy(),
            orientations_quat_xyzw=np.stack(
                [matrix_to_quat_xyzw(T[:3, :3]) for T in self.T_map_base]
            ).reshape(-1, 4),
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class LandmarkEstimate:
    """One landmark of the solution.

    ``T_map_landmark`` (4, 4); 1-sigma ``position_sigma_m`` (largest axis, map frame),
    ``orientation_sigma_rad`` (largest axis) and ``size_sigma_m``, None where not computed or
    known; ``observations`` counts the detections used.
    """

    landmark_id: str
    family: str
    T_map_landmark: F64
    size_m: float
    size_estimated: bool
    position_sigma_m: float | None
    orientation_sigma_rad: float | None
    size_sigma_m: float | None
    observations: int
    reprojection_rms_px: float | None
    flags: tuple[str, ...]

    def to_json(self) -> dict[str, Any]:
        """The ``landmarks.json`` entry: the map schema plus the estimation results."""
        T = self.T_map_landmark
        entry: dict[str, Any] = {
            "id": self.landmark_id,
            "family": self.family,
            "size_m": self.size_m,
            "position_m": [float(v) for v in T[:3, 3]],
            "orientation_xyzw": [float(v) for v in matrix_to_quat_xyzw(T[:3, :3])],
        }
        if self.position_sigma_m is not None:
            entry["position_sigma_m"] = self.position_sigma_m
        if self.orientation_sigma_rad is not None:
            entry["orientation_sigma_rad"] = self.orientation_sigma_rad
        entry["size_estimated"] = self.size_estimated
        entry["size_sigma_m"] = self.size_sigma_m
        entry["observations"] = self.observations
        entry["reprojection_rms_px"] = self.reprojection_rms_px
        entry["flags"] = list(self.flags)
        return entry


def finite(value: float) -> float | None:
    """``value`` as a float, or None when it is not finite (JSON has no NaN)."""
    return float(value) if math.isfinite(value) else None


def plain_json(value: object) -> Any:  # noqa: ANN401 - JSON: a dict, list, number, str or None
    """``value`` as plain JSON types.

    A dataclass becomes a dict of its fields, a set a sorted list, a tuple a list, a numpy
    scalar a number and a float that is not finite None.
    """
    if isinstance(value, np.generic):
        value = value.item()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): plain_json(v) for k, v in value.items()}
    if isinstance(value, set | frozenset | tuple | list):
        items = [plain_json(v) for v in value]
        return sorted(items, key=repr) if isinstance(value, set | frozenset) else items
    return finite(value) if isinstance(value, float) else value


@dataclass(frozen=True, slots=True, kw_only=True)
class Provenance:
    """What made a result, from what, and when: ``provenance`` in summary.json, audit.json.

    ``command_line`` is the argv of ``qrgraph`` (None from the library); ``options`` the
    :class:`RefineOptions` as plain JSON; ``input_files`` the SHA-256 of each file of the
    recording at ``recording`` (:func:`~qrgraph.io.digest.hash_recording`); ``run_utc`` the
    run's start, ISO 8601 in UTC.
    """

    qrgraph_version: str
    command_line: tuple[str, ...] | None
    options: dict[str, Any]
    recording: str
    input_files: tuple[HashedFile, ...]
    run_utc: str

    @classmethod
    def of(
        cls,
        recording: Path,
        files: Iterable[Path],
        options: RefineOptions,
        *,
        command_line: Sequence[str] | None = None,
        started: datetime | None = None,
    ) -> Provenance:
        """The provenance of a run on ``recording`` (its ``files``) with ``options``."""
        from qrgraph import __version__  # noqa: PLC0415
        from qrgraph.io.digest import hash_recording  # noqa: PLC0415

        when = (started or datetime.now(UTC)).astimezone(UTC)
        return cls(
            qrgraph_version=__version__,
            command_line=None if command_line is None else tuple(command_line),
            options=options.to_json(),
            recording=str(recording),
            input_files=hash_recording(recording, files),
            run_utc=when.isoformat(timespec="seconds").replace("+00:00", "Z"),
        )

    def to_json(self) -> dict[str, Any]:
        """The provenance as plain JSON types."""
        return {
            "qrgraph_version": self.qrgraph_version,
            "command_line": None if self.command_line is None else list(self.command_line),
            "options": self.options,
            "input": {
                "recording": self.recording,
                "files": [f._asdict() for f in self.input_files],
            },
            "run_utc": self.run_utc,
        }


def landmark_estimates(problem: Problem, solution: Solution) -> tuple[LandmarkEstimate, ...]:
    """The solution's landmarks as records, with each one's family from its detections."""
    families: dict[str, str] = {}
    for det in problem.detections:
        families.setdefault(det.landmark_id, det.family)
    return tuple(
        LandmarkEstimate(
            landmark_id=lid,
            family=families.get(lid, "qr"),
            T_map_landmark=solution.T_map_landmark[j],
            size_m=float(solution.size_m[j]),
            size_estimated=bool(solution.size_estimated[j]),
            position_sigma_m=finite(float(solution.position_sigma_m[j])),
            orientation_sigma_rad=finite(float(solution.orientation_sigma_rad[j])),
            size_sigma_m=finite(float(solution.size_sigma_m[j])),
            observations=int(solution.observations[j]),
            reprojection_rms_px=finite(float(solution.reprojection_rms_px[j])),
            flags=tuple(solution.flags[j]),
        )
        for j, lid in enumerate(solution.landmark_ids)
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class RefineSummary:
    """``summary.json``: what was solved, how it went, and what was found.

    ``frame`` is ``map``, or the local frame of ``anchor_landmark`` when no landmark position
    was known. ``frame_sigmas`` samples the trajectory's 1-sigma position (m) and
    orientation (deg) at some frames. ``findings`` are every stage's, in order.
    ``session_start_ns`` is the session start: the messages' ``t=`` times and the report's
    time axes are seconds from it.
    """

    recording: str
    frame: str
    anchor_landmark: str | None
    planar: bool
    counts: dict[str, Any]
    iterations: int
    initial_error: float
    final_error: float
    frame_sigmas: dict[str, list[Any]]
    timings_s: dict[str, float]
    rejected_detections: tuple[str, ...]
    rejected_payloads: tuple[str, ...]
    rejected_views: dict[str, Any]
    detection: dict[str, object] | None = None
    calibration: tuple[dict[str, Any], ...] = ()
    time_offset: tuple[dict[str, Any], ...] = ()
    odometry_calibration: dict[str, Any] | None = None
    odometry_misfit: dict[str, Any] | None = None
    odometry_association: dict[str, Any] | None = None
    odometry_noise: dict[str, Any] | None = None
    unanchored_groups: tuple[dict[str, Any], ...] = ()
    map: dict[str, Any] | None = None
    """The map given: ``source``, how many ``landmarks`` it lists and how many are ``seen``."""
    findings: tuple[Finding, ...] = field(default_factory=tuple)
    provenance: Provenance | None = None
    """What made the summary, from what, when; :func:`~qrgraph.api.refine.refine` sets it."""
    session_start_ns: int | None = None

    @classmethod
    def of(
        cls,
        found: Estimate,
        session: SessionData,
        *,
        recording: str,
        rejected_payloads: tuple[str, ...],
        offsets: tuple[TimeOffset, ...],
        timings_s: dict[str, float],
        landmark_map: LandmarkMap | None = None,
        map_name: str | None = None,
        association: AssociationChoice | None = None,
        provenance: Provenance | None = None,
    ) -> RefineSummary:
        """The summary of an estimate of ``session``."""
        from qrgraph.graph.motion import motion_counts  # noqa: PLC0415
        from qrgraph.graph.selfcal import calibration_document  # noqa: PLC0415

        problem, solution = found.problem, found.solution
        map_entry = None
        if landmark_map is not None:
            listed = {lm.landmark_id for lm in landmark_map.landmarks}
            map_entry = {
                "source": map_name,
                "landmarks": len(listed),
                "seen": len(listed & set(problem.landmark_ids)),
            }
        return cls(
            recording=recording,
            frame=MAP_FRAME
            if solution.anchor is None
            else f"local frame of landmark {solution.anchor}",
            anchor_landmark=solution.anchor,
            planar=problem.planar,
            counts={
                "frames": problem.n_frames,
                "landmarks": problem.n_landmarks,
                "detections": len(problem.detections),
                "detections_used": int(np.sum(solution.observations)),
                "odometry_edges": len(problem.odometry),
                "frames_solved": solution.frame_variables,
                **motion_counts(problem),
                "cameras": sorted(problem.cameras),
            },
            iterations=solution.iterations,
            initial_error=solution.initial_error,
            final_error=solution.final_error,
            frame_sigmas={
                "stamps_ns": [int(problem.frame_stamps_ns[i]) for i in solution.sigma_frames],
                "position_m": [finite(v) for v in solution.frame_position_sigma_m],
                "orientation_deg": [
                    finite(math.degrees(v)) for v in solution.frame_orientation_sigma_rad
                ],
            },
            timings_s=timings_s,
            rejected_detections=tuple(solution.rejected),
            rejected_payloads=rejected_payloads,
            rejected_views={
                "counts": session.rejected_views,
                "examples": list(session.rejected_view_examples),
            },
            detection=session.detection,
            calibration=tuple(calibration_document(e) for e in solution.cameras),
            time_offset=tuple(o.to_json() for o in offsets),
            odometry_calibration=None
            if found.odometry_calibration is None
            else found.odometry_calibration.to_json(),
            odometry_misfit=None
            if found.odometry_misfit is None
            else found.odometry_misfit.to_json(),
            odometry_association=None if association is None else association.to_json(),
            odometry_noise=None if found.odometry_noise is None else found.odometry_noise.to_json(),
            unanchored_groups=tuple(g.to_json() for g in problem.unanchored),
            map=map_entry,
            findings=solution.findings,
            provenance=provenance,
            session_start_ns=problem.session_start_ns,
        )

    @property
    def warnings(self) -> tuple[Finding, ...]:
        """The findings that are warnings (not information)."""
        return tuple(f for f in self.findings if f.severity != "info")

    def to_json(self) -> dict[str, Any]:
        """The summary as plain JSON types (``summary.json``)."""
        out: dict[str, Any] = {
            "recording": self.recording,
            "session_start_ns": self.session_start_ns,
            "frame": self.frame,
            "anchor_landmark": self.anchor_landmark,
            "planar": self.planar,
            "counts": self.counts,
            "solver": {
                "iterations": self.iterations,
                "initial_error": self.initial_error,
                "final_error": self.final_error,
            },
            "frame_sigmas": self.frame_sigmas,
            "timings_s": self.timings_s,
            "rejected_detections": list(self.rejected_detections),
            "rejected_payloads": list(self.rejected_payloads),
            "findings": [f.to_json() for f in aggregate(self.findings)],
            "rejected_views": self.rejected_views,
        }
        if self.detection is not None:
            out["detection"] = self.detection
        if self.calibration:
            out["calibration"] = list(self.calibration)
        if self.time_offset:
            out["time_offset"] = list(self.time_offset)
        if self.odometry_calibration is not None:
            out["odometry_calibration"] = self.odometry_calibration
        if self.odometry_misfit is not None:
            out["odometry_misfit"] = self.odometry_misfit
        if self.odometry_association is not None:
            out["odometry_association"] = self.odometry_association
        if self.odometry_noise is not None:
            out["odometry_noise"] = self.odometry_noise
        out["unanchored_groups"] = list(self.unanchored_groups)
        if self.map is not None:
            out["map"] = self.map
        out["provenance"] = None if self.provenance is None else self.provenance.to_json()
        return out
