"""Self-calibration in the graph: camera intrinsics and ``T_base_cam`` as variables.

With :class:`SelfCalSettings` in :class:`~qrgraph.graph.build.GraphSettings` the corner
factors become gtsam_unstable's ``ProjectionFactorPPPC{Cal3DS2,Cal3Fisheye}`` (base pose
``X(i)``, extrinsics ``E(c)``, corner ``P(4j+k)``, calibration ``C(c)``) or, with the
intrinsics held, ``ProjectionFactorPPP{Cal3DS2,Cal3Fisheye,Cal3_S2}`` (no calibration key).
All are C++ factors; one ``C(c)`` and one ``E(c)`` is shared by every frame of camera ``c``
(cameras in sorted name order). Priors:

- ``C(c)``: the published CameraInfo, sigmas ``focal_sigma_rel * f`` (fx, fy),
  ``principal_sigma_px`` (cx, cy) and ``distortion_sigma`` (each coefficient); the skew
  is held at its published value;
- ``E(c)``: ``T_base_cam`` from tf, sigmas ``extrinsic_rotation_sigma_rad`` and
  ``extrinsic_translation_sigma_m``; held (sigma 1e-6) when only intrinsics are refined.

Cameras modelled as ideal pinholes (plumb_bob with k3, rational_polynomial; see
:mod:`qrgraph.graph.camera`) cannot have their intrinsics refined; their extrinsics can.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Final

import gtsam
import gtsam_unstable
import numpy as np
import numpy.typing as npt

from qrgraph.errors import GraphError, require_positive
from qrgraph.graph.camera import calibration_kind, ideal_pixels
from qrgraph.graph.keys import C, E, P, X, gtsam_calibration, pose3, robust

if TYPE_CHECKING:
    from collections.abc import Sequence

    from qrgraph.graph.build import GraphSettings
    from qrgraph.graph.observations import Problem
    from qrgraph.types import CameraCalibration, Detection

F64 = npt.NDArray[np.float64]

_HELD: Final = 1e-6
"""Sigma of values held fixed (skew in px, extrinsics in rad and m)."""
FLAG_SIGMAS: Final = 3.0
"""A published value further than this many sigmas from the estimate is flagged."""
PARAMETERS: Final = ("fx", "fy", "skew", "cx", "cy")
"""Names of the first five entries of a GTSAM calibration vector; distortion follows."""
HOLD_CHI2: Final = {2: 2.296, 4: 4.719}
"""Chi-square quantiles, by degrees of freedom, of 1 sigma's two-sided probability 0.6827:
a group of intrinsics whose published values lie within the estimate's 1-sigma region."""
GROUPS: Final = {"focal length": (0, 1), "principal point": (3, 4), "distortion": (5, 6, 7, 8)}
"""Intrinsics that change together (a refocus, a bumped sensor, another lens), as indexes
into a GTSAM calibration vector: held or estimated as one."""
MOUNT: Final = "mount"
"""The group of a camera's six mount parameters (``T_base_cam``), held or estimated as one."""
MOUNT_HOLD_CHI2: Final = 20.06
"""Chi-square quantile, 6 degrees of freedom, of 3 sigmas' two-sided probability 0.9973: a
mount whose tf lies within the estimate's 3-sigma region is held there. Rendered rigs with
exact mounts estimate them 2.6-3.2 units of sigma off (Mahalanobis distance 6.7-9.9 squared),
the real rigs' mounts that move 17-1,600 (``docs/accuracy.md``, "Camera mounts")."""


@dataclass(frozen=True, slots=True, kw_only=True)
class SelfCalSettings:
    """What to estimate, and the prior sigmas on the published values.

    ``hold_consistent``: refine, after estimating every intrinsic, holds at the published
    values each group of :data:`GROUPS` that the estimate confirms
    (:func:`consistent_groups`) and solves once more; ``held`` lists those (camera, group)
    pairs.
    """

    intrinsics: bool = True
    extrinsics: bool = False
    focal_sigma_rel: float = 0.05
    principal_sigma_px: float = 20.0
    distortion_sigma: float = 0.1
    extrinsic_rotation_sigma_rad: float = math.radians(2.0)
    extrinsic_translation_sigma_m: float = 0.02
    hold_consistent: bool = True
    held: frozenset[tuple[str, str]] = frozenset()
    reference_camera: str | None = None
    """With ``extrinsics``, a camera whose mount stays at its tf: it defines the base frame on
    the rig, and the others' mounts are estimated against it. None: every mount is estimated,
    and a shift of all of them against the base is held by their priors only."""

    def __post_init__(self) -> None:
        for name, flag, value in (
            ("focal_sigma_rel", "--focal-sigma-pct / 100", self.focal_sigma_rel),
            ("principal_sigma_px", "--principal-sigma-px", self.principal_sigma_px),
            ("distortion_sigma", "--distortion-sigma", self.distortion_sigma),
            (
                "extrinsic_rotation_sigma_rad",
                "--extrinsic-sigmas DEG",
                self.extrinsic_rotation_sigma_rad,
            ),
            (
                "extrinsic_translation_sigma_m",
                "--extrinsic-sigmas M",
                self.extrinsic_translation_sigma_m,
            ),
        ):
            require_positive(f"self-calibration prior {name} ({flag})", value, GraphError)


@dataclass(frozen=True, slots=True, kw_only=True)
class CameraEstimate:
    """Published and estimated calibration and ``T_base_cam`` of one camera.

    ``intrinsic_sigmas`` (9,) or None are 1-sigma marginals in GTSAM's calibration order:
    fx, fy, skew, cx, cy, then the distortion coefficients (k1 k2 p1 p2 for Cal3DS2, k1..k4
    for Cal3Fisheye). ``extrinsic_sigmas`` (6,) or None are in Pose3 tangent order
    (rotation rad, translation m, in the camera frame).
    """

    camera: str
    intrinsics_refined: bool
    extrinsics_refined: bool
    published: CameraCalibration
    estimated: CameraCalibration
    intrinsic_sigmas: F64 | None
    T_base_cam_published: F64
    T_base_cam_estimated: F64
    extrinsic_sigmas: F64 | None
    intrinsic_covariance: F64 | None = None
    """The marginal covariance (9, 9) whose diagonal ``intrinsic_sigmas`` is."""
    extrinsic_covariance: F64 | None = None
    """The marginal covariance (6, 6) whose diagonal ``extrinsic_sigmas`` is."""
    mount_held: bool = False
    """The mount was held at the tf after the session confirmed it (:func:`consistent_groups`)."""
    held: tuple[str, ...] = ()
    """Groups of :data:`GROUPS` held at the published values in this solve."""
    free: CameraEstimate | None = None
    """The estimate with every intrinsic free, that the held groups were tested on."""


def camera_names(problem: Problem) -> list[str]:
    """Camera names in key order: camera ``c`` is ``camera_names(problem)[c]``."""
    return sorted(problem.cameras)


def require_supported(problem: Problem, settings: SelfCalSettings) -> None:
    """Raise a GraphError when a camera's model cannot have its intrinsics refined."""
    if not settings.intrinsics:
        return
    for name in camera_names(problem):
        cal = problem.cameras[name].calibration
        if calibration_kind(cal) == "ideal":
            msg = (
                f"--refine-intrinsics: camera {name!r} has distortion model"
                f" {cal.distortion_model!r} with D={np.round(cal.D, 6).tolist()}, which GTSAM's"
                " calibrations cannot represent (supported: plumb_bob with k3 = 0, equidistant);"
                " refine without --refine-intrinsics, or calibrate it with qrgraph calibrate"
                " --fix-k3 (plumb_bob with k3 = 0)"
            )
            raise GraphError(msg)


_WITH_CAL: Final = {
    "ds2": gtsam_unstable.ProjectionFactorPPPCCal3DS2,
    "fisheye": gtsam_unstable.ProjectionFactorPPPCCal3Fisheye,
}
_FIXED_CAL: Final = {
    "ds2": gtsam_unstable.ProjectionFactorPPPCal3DS2,
    "fisheye": gtsam_unstable.ProjectionFactorPPPCal3Fisheye,
    "ideal": gtsam_unstable.ProjectionFactorPPPCal3_S2,
}
_PRIORS: Final = {"ds2": gtsam.PriorFactorCal3DS2, "fisheye": gtsam.PriorFactorCal3Fisheye}


def _calibration_sigmas(
    calibration: CameraCalibration, settings: SelfCalSettings, camera: str
) -> F64:
    rel = settings.focal_sigma_rel
    pp = settings.principal_sigma_px
    head = [rel * calibration.fx, rel * calibration.fy, _HELD, pp, pp]
    sigmas = np.array([*head, *([settings.distortion_sigma] * 4)])
    for group, index in GROUPS.items():
        if (camera, group) in settings.held:
            sigmas[list(index)] = _HELD
    return sigmas


def consistent_groups(estimates: Sequence[CameraEstimate]) -> frozenset[tuple[str, str]]:
    """The (camera, group) pairs of :data:`GROUPS` whose published values the session confirms.

    A group qualifies when its published values lie within the 1-sigma region of the
    estimate: their Mahalanobis distance under the group's marginal covariance within
    :data:`HOLD_CHI2`, so that holding them costs no more than the estimate's own noise. A
    3-sigma test holds errors the session corrects (``docs/accuracy.md``, "Designs measured
    and not used"; tests/graph/test_selfcal.py). Cameras without a covariance (the marginals
    failed) hold nothing.
    """
    out = set()
    for estimate in estimates:
        if _mount_confirmed(estimate):
            out.add((estimate.camera, MOUNT))
        covariance = estimate.intrinsic_covariance
        if not estimate.intrinsics_refined or covariance is None:
            continue
        off = _vector(estimate.published) - _vector(estimate.estimated)
        for group, index in GROUPS.items():
            block = covariance[np.ix_(index, index)]
            try:
                distance = float(off[list(index)] @ np.linalg.solve(block, off[list(index)]))
            except np.linalg.LinAlgError:
                continue
            if distance <= HOLD_CHI2[len(index)]:
                out.add((estimate.camera, group))
    return frozenset(out)


def _mount_confirmed(estimate: CameraEstimate) -> bool:
    """Whether the tf's mount lies within the 3-sigma region of the estimated one."""
    covariance = estimate.extrinsic_covariance
    if not estimate.extrinsics_refined or covariance is None:
        return False
    off = np.asarray(
        gtsam.Pose3.Logmap(
            pose3(estimate.T_base_cam_estimated).between(pose3(estimate.T_base_cam_published))
        )
    )
    try:
        distance = float(off @ np.linalg.solve(covariance, off))
    except np.linalg.LinAlgError:
        return False
    return distance <= MOUNT_HOLD_CHI2


def _add_camera_variables(
    problem: Problem,
    graph: Any,  # noqa: ANN401 - gtsam has no stubs
    values: Any,  # noqa: ANN401
    selfcal: SelfCalSettings,
) -> None:
    """``E(c)`` and, when refined, ``C(c)`` of every camera, with their priors."""
    ext_sigmas = np.full(6, _HELD)
    if selfcal.extrinsics:
        rot, trans = selfcal.extrinsic_rotation_sigma_rad, selfcal.extrinsic_translation_sigma_m
        ext_sigmas = np.array([rot, rot, rot, trans, trans, trans])
    for c, name in enumerate(camera_names(problem)):
        cam = problem.cameras[name]
        values.insert(E(c), pose3(cam.T_base_cam))
        held = name == selfcal.reference_camera or (name, MOUNT) in selfcal.held
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.full(6, _HELD) if held else ext_sigmas)
        graph.add(gtsam.PriorFactorPose3(E(c), pose3(cam.T_base_cam), noise))
        if selfcal.intrinsics:
            kind = calibration_kind(cam.calibration)
            cal = gtsam_calibration(cam.calibration)
            values.insert(C(c), cal)
            sigmas = _calibration_sigmas(cam.calibration, selfcal, name)
            graph.add(_PRIORS[kind](C(c), cal, gtsam.noiseModel.Diagonal.Sigmas(sigmas)))


def _corner_measurements(
    calibration: CameraCalibration,
    det: Detection,
    settings: GraphSettings,
    cache: dict[float, Any],
) -> tuple[F64, list[Any]]:
    """The 4 corner measurements (4, 2) px and their robust noise models.

    Ideal-pinhole cameras measure undistorted pixels, weighted as in
    :func:`qrgraph.graph.camera.ideal_pixels`; others share one noise model per sigma
    (``cache``).
    """
    if calibration_kind(calibration) == "ideal":
        ideal, R = ideal_pixels(calibration, det.corners_px)
        bases = [gtsam.noiseModel.Gaussian.SqrtInformation(R[k] / det.sigma_px) for k in range(4)]
        return ideal, [robust(b, settings.loss, settings.loss_k) for b in bases]
    noise = cache.get(det.sigma_px)
    if noise is None:
        base = gtsam.noiseModel.Isotropic.Sigma(2, det.sigma_px)
        noise = cache[det.sigma_px] = robust(base, settings.loss, settings.loss_k)
    return det.corners_px, [noise] * 4


def add_selfcal_factors(
    problem: Problem,
    graph: Any,  # noqa: ANN401 - gtsam has no stubs
    values: Any,  # noqa: ANN401
    active: npt.NDArray[np.bool_],
    corner_factors: npt.NDArray[np.int64],
    *,
    settings: GraphSettings,
) -> None:
    """Corner factors through ``E(c)`` and ``C(c)``, with their variables and priors."""
    selfcal = settings.selfcal
    if selfcal is None:
        msg = "add_selfcal_factors needs GraphSettings.selfcal"
        raise ValueError(msg)
    require_supported(problem, selfcal)
    _add_camera_variables(problem, graph, values, selfcal)
    index = {name: c for c, name in enumerate(camera_names(problem))}
    fixed = {name: gtsam_calibration(cam.calibration) for name, cam in problem.cameras.items()}
    cache: dict[float, Any] = {}
    for d, det in enumerate(problem.detections):
        if not active[d]:
            continue
        cal = problem.cameras[det.camera].calibration
        kind = calibration_kind(cal)
        c, i, j = index[det.camera], int(problem.det_frame[d]), int(problem.det_landmark[d])
        corner_factors[d] = graph.size()
        uv, noises = _corner_measurements(cal, det, settings, cache)
        for k in range(4):
            if selfcal.intrinsics:
                graph.add(_WITH_CAL[kind](uv[k], noises[k], X(i), E(c), P(j, k), C(c)))
            else:
                graph.add(
                    _FIXED_CAL[kind](uv[k], noises[k], X(i), E(c), P(j, k), fixed[det.camera])
                )


def _calibration_of(published: CameraCalibration, vector: F64) -> CameraCalibration:
    """``published`` with K and D from a GTSAM calibration vector (see CameraEstimate)."""
    fx, fy, skew, cx, cy = (float(v) for v in vector[:5])
    K = np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    D = published.D.copy()
    n = min(4, D.size)
    D[:n] = vector[5 : 5 + n]
    return replace(published, K=K, D=D)


def estimated_cameras(
    problem: Problem,
    result: Any,  # noqa: ANN401 - gtsam has no stubs
    settings: SelfCalSettings,
) -> dict[str, Any]:
    """``problem.cameras`` with the calibration and ``T_base_cam`` of ``result``."""
    out = dict(problem.cameras)
    for c, name in enumerate(camera_names(problem)):
        cam = problem.cameras[name]
        calibration = cam.calibration
        if settings.intrinsics:
            if calibration_kind(calibration) == "ds2":
                vector = np.asarray(result.atCal3DS2(C(c)).vector())  # fx fy s u0 v0 k1 k2 p1 p2
            else:  # Cal3Fisheye's vector() stops at its K; its k1..k4 have accessors
                cal = result.atCal3Fisheye(C(c))
                vector = np.array([*cal.vector()[:5], cal.k1(), cal.k2(), cal.k3(), cal.k4()])
            calibration = _calibration_of(calibration, vector)
        out[name] = replace(
            cam, calibration=calibration, T_base_cam=np.asarray(result.atPose3(E(c)).matrix())
        )
    return out


def solved_cameras(
    problem: Problem,
    result: Any,  # noqa: ANN401
    settings: SelfCalSettings,
    marginals: Any,  # noqa: ANN401
) -> tuple[CameraEstimate, ...]:
    """Published against estimated calibration of every camera.

    With the sigmas and covariance of its ``marginals`` (the solution's Bayes tree, or
    ``gtsam.Marginals``); None leaves them out.
    """
    cameras = estimated_cameras(problem, result, settings)
    out = []
    for c, name in enumerate(camera_names(problem)):
        intrinsic = extrinsic = covariance = mount_covariance = None
        mount_held = (name, MOUNT) in settings.held
        mount_free = settings.extrinsics and name != settings.reference_camera and not mount_held
        if marginals is not None:
            if settings.intrinsics:
                covariance = np.asarray(marginals.marginalCovariance(C(c)))
                intrinsic = np.sqrt(np.clip(np.diag(covariance), 0, None))
            if mount_free:
                mount_covariance = np.asarray(marginals.marginalCovariance(E(c)))
                extrinsic = np.sqrt(np.clip(np.diag(mount_covariance), 0, None))
        out.append(
            CameraEstimate(
                camera=name,
                intrinsics_refined=settings.intrinsics,
                extrinsics_refined=mount_free,
                published=problem.cameras[name].calibration,
                estimated=cameras[name].calibration,
                intrinsic_sigmas=intrinsic,
                T_base_cam_published=problem.cameras[name].T_base_cam,
                T_base_cam_estimated=cameras[name].T_base_cam,
                extrinsic_sigmas=extrinsic,
                intrinsic_covariance=covariance,
                extrinsic_covariance=mount_covariance,
                mount_held=mount_held,
                held=tuple(g for g in GROUPS if (name, g) in settings.held),
            )
        )
    return tuple(out)


def _vector(calibration: CameraCalibration) -> F64:
    K = calibration.K
    D = np.zeros(4)
    D[: min(4, calibration.D.size)] = calibration.D[:4]
    return np.array([K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2], *D])


def _distortion_names(calibration: CameraCalibration) -> tuple[str, ...]:
    if calibration.distortion_model == "equidistant":
        return ("k1", "k2", "k3", "k4")
    return ("k1", "k2", "p1", "p2")


def calibration_document(estimate: CameraEstimate) -> dict[str, Any]:
    """The ``calibration`` entry of summary.json and audit.json for one camera.

    ``intrinsics`` lists, per parameter, the published and estimated values, the 1-sigma
    marginal, ``off_sigmas`` = |published - estimated| / sigma and ``held``; ``flags`` names
    the parameters whose published value is off by more than :data:`FLAG_SIGMAS` sigmas. A
    held parameter's estimate and sigma are those of the solve with every intrinsic free
    (``estimate.free``), which found it consistent; the solution uses the published value.
    """
    names = (*PARAMETERS, *_distortion_names(estimate.published))
    published, estimated = _vector(estimate.published), _vector(estimate.estimated)
    sigmas = estimate.intrinsic_sigmas
    held = {n for g in estimate.held for n in GROUPS[g]}
    if estimate.free is not None and held:
        free = _vector(estimate.free.estimated)
        estimated[list(held)] = free[list(held)]
        if sigmas is not None and estimate.free.intrinsic_sigmas is not None:
            sigmas = sigmas.copy()
            sigmas[list(held)] = estimate.free.intrinsic_sigmas[list(held)]
    rows: dict[str, dict[str, float | bool | None]] = {}
    flags: list[str] = []
    for n, name in enumerate(names):
        if name == "skew":
            continue
        sigma = None if sigmas is None else float(sigmas[n])
        off = None
        if sigma is not None and sigma > 0:
            off = abs(float(published[n] - estimated[n])) / sigma
            if off > FLAG_SIGMAS:
                flags.append(f"published {name} off by {off:.1f} sigma")
        rows[name] = {
            "published": float(published[n]),
            "estimated": float(estimated[n]),
            "sigma": sigma,
            "off_sigmas": off,
            "held": n in held,
        }
    entry: dict[str, Any] = {
        "camera": estimate.camera,
        "distortion_model": estimate.published.distortion_model,
        "intrinsics_estimated": estimate.intrinsics_refined,
        "extrinsics_estimated": estimate.extrinsics_refined,
        "intrinsics": rows,
    }
    mount = estimate.free if estimate.mount_held and estimate.free is not None else estimate
    delta = np.linalg.inv(mount.T_base_cam_published) @ mount.T_base_cam_estimated
    ext_sigmas = mount.extrinsic_sigmas
    entry["extrinsics"] = {
        "held": estimate.mount_held,
        "published_position_m": [float(v) for v in mount.T_base_cam_published[:3, 3]],
        "estimated_position_m": [float(v) for v in mount.T_base_cam_estimated[:3, 3]],
        "change_m": float(np.linalg.norm(delta[:3, 3])),
        "change_deg": math.degrees(_angle(delta[:3, :3])),
        "sigmas_rad_m": None if ext_sigmas is None else [float(v) for v in ext_sigmas],
    }
    if ext_sigmas is not None:
        rot = _angle(delta[:3, :3]) / max(float(np.max(ext_sigmas[:3])), 1e-12)
        trans = float(np.linalg.norm(delta[:3, 3])) / max(float(np.max(ext_sigmas[3:])), 1e-12)
        if rot > FLAG_SIGMAS:
            flags.append(f"published T_base_cam rotation off by {rot:.1f} sigma")
        if trans > FLAG_SIGMAS:
            flags.append(f"published T_base_cam translation off by {trans:.1f} sigma")
    entry["flags"] = flags
    return entry


def _angle(R: F64) -> float:
    return float(np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(R))))
