"""The factor graph and its initial Values (all factors are GTSAM's own C++ factors).

Variables (``gtsam.symbol``):

- ``X(i)``: ``T_map_base`` at frame ``i`` (Pose3);
- ``L(j)``: ``T_map_landmark`` of landmark ``j`` (Pose3);
- ``P(4j+k)``: corner ``k`` of landmark ``j`` in map (Point3);
- ``Q(4j+k)``: the same corner in the landmark frame (Point3);
- ``S(j)``: the size of landmark ``j`` (double), only when it is unknown;
- ``G``: the level plane the base moves in (Pose3), only for planar motion;
- ``V(i)``: the body-frame twist of ``base_link`` at frame ``i`` (6-vector: rad/s, then m/s),
  only for the frames the motion prior links (:mod:`qrgraph.graph.motion`).

Factors, the fastest all-C++ form (``docs/performance.md``, "Batch solve"; the corner
points ``P`` and ``Q`` stay: no GTSAM C++ factor projects a landmark-frame corner through two
Pose3 variables and a constant ``T_base_cam``, and private per-detection corner points would
take ``P`` out of the frames' separators):

- per detection corner, ``GenericProjectionFactor{Cal3DS2,Cal3Fisheye,Cal3_S2}`` from ``X(i)``
  with ``body_P_sensor = T_base_cam`` onto ``P(4j+k)``, robust, sigma ``Detection.sigma_px``;
  cameras whose model GTSAM lacks (plumb_bob with k3, rational_polynomial) use
  ideal-pinhole corners (see :mod:`qrgraph.graph.camera`);
- per corner, ``ReferenceFrameFactorPoint3Pose3(Q, L, P)``: ``P = L.transformFrom(Q)``;
- known size: a tight prior fixes ``Q`` on the square's corner; unknown size: a linear factor
  ``Q_k - S * c_k = 0`` with ``c_k`` the corners of the unit square;
- ``BetweenFactorPose3`` odometry (one per run of frames composed out of the graph, with its
  full covariance: :mod:`qrgraph.graph.codeless`), landmark priors (full, translation or
  rotation), the anchor;
- with the motion prior, ``WnoaMotionFactorPose3`` (GTSAM's white-noise-on-acceleration
  prior, C++) on ``X(i), V(i), X(i+1), V(i+1)`` for each pair of frames it links.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final

import gtsam
import numpy as np
import numpy.typing as npt

from qrgraph.geometry import invert_T, landmark_corners
from qrgraph.graph.camera import calibration_kind, ideal_pixels
from qrgraph.graph.init import datum
from qrgraph.graph.keys import G, L, Loss, P, Q, S, V, X, gtsam_calibration, pose3, robust
from qrgraph.graph.motion import motion_pairs
from qrgraph.graph.selfcal import add_selfcal_factors

if TYPE_CHECKING:
    from qrgraph.graph.init import Initial
    from qrgraph.graph.motion import MotionPrior
    from qrgraph.graph.observations import Problem
    from qrgraph.graph.selfcal import SelfCalSettings

F64 = npt.NDArray[np.float64]

_TIGHT: Final = 1e-4
"""Sigma (m) of the corner-geometry constraints: stiff, yet not so stiff that LM stalls."""
UNIT_CORNERS: Final = landmark_corners(1.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class GraphSettings:
    """Loss and noise choices of the graph.

    ``loss`` applies to corner factors with threshold ``loss_k`` (whitened units); payload
    priors always use a Cauchy loss so that one wrong payload cannot drag the solution.
    A ``planar`` problem holds z, roll and pitch of every base pose near one level plane of
    free height (``G``) with ``planar_z_sigma_m`` and ``planar_tilt_sigma_rad``.
    ``selfcal`` estimates intrinsics and/or ``T_base_cam`` (see :mod:`qrgraph.graph.selfcal`);
    None keeps them fixed.
    """

    loss: Loss = "huber"
    loss_k: float = 1.345
    prior_loss_k: float = 2.0
    corner_sigma_m: float = _TIGHT
    planar_z_sigma_m: float = 0.01
    planar_tilt_sigma_rad: float = 0.01
    selfcal: SelfCalSettings | None = None


@dataclass(frozen=True, slots=True)
class Built:
    """A graph, its initial values and bookkeeping.

    ``corner_factors`` (D,) is the index in ``graph`` of each detection's first corner factor
    (-1 for rejected detections); ``active`` (D,) marks the detections in the graph;
    ``prior_factors`` are the indices of the landmark priors, the anchor and the datum (the
    factors that a rigid motion of the whole solution changes).
    """

    graph: Any
    values: Any
    corner_factors: npt.NDArray[np.int64]
    active: npt.NDArray[np.bool_]
    prior_factors: tuple[int, ...] = ()


def _point3(p: npt.ArrayLike) -> F64:
    """A Point3 for gtsam (which takes numpy arrays of 3 floats)."""
    return np.asarray(p, dtype=np.float64).reshape(3)


_FACTORS: Final = {
    "fisheye": gtsam.GenericProjectionFactorCal3Fisheye,
    "ds2": gtsam.GenericProjectionFactorCal3DS2,
    "ideal": gtsam.GenericProjectionFactorCal3_S2,
}


def build_graph(
    problem: Problem,
    initial: Initial,
    settings: GraphSettings | None = None,
) -> Built:
    """The factor graph and initial Values of ``problem`` started at ``initial``."""
    settings = settings or GraphSettings()
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    n_det = len(problem.detections)
    active = np.ones(n_det, dtype=bool)
    active[list(initial.rejected)] = False
    corner_factors = np.full(n_det, -1, dtype=np.int64)

    for i in range(problem.n_frames):
        values.insert(X(i), pose3(initial.T_map_base[i]))
    tight3 = gtsam.noiseModel.Isotropic.Sigma(3, settings.corner_sigma_m)
    for j in range(problem.n_landmarks):
        values.insert(L(j), pose3(initial.T_map_landmark[j]))
        size = float(initial.size_m[j])
        known = problem.size_known(j) is not None
        if not known:
            values.insert(S(j), size)
        for k in range(4):
            q = UNIT_CORNERS[k] * size
            values.insert(Q(j, k), _point3(q))
            p_map = initial.T_map_landmark[j][:3, :3] @ q + initial.T_map_landmark[j][:3, 3]
            values.insert(P(j, k), _point3(p_map))
            graph.add(gtsam.ReferenceFrameFactorPoint3Pose3(Q(j, k), L(j), P(j, k), tight3))
            if known:
                graph.add(gtsam.PriorFactorPoint3(Q(j, k), _point3(q), tight3))
            else:
                lin = gtsam.Values()
                lin.insert(Q(j, k), _point3(q))
                lin.insert(S(j), size)
                jac = gtsam.JacobianFactor(
                    Q(j, k),
                    np.eye(3),
                    S(j),
                    -UNIT_CORNERS[k].reshape(3, 1),
                    np.zeros(3),
                    gtsam.noiseModel.Diagonal.Sigmas(np.full(3, settings.corner_sigma_m)),
                )
                graph.add(gtsam.LinearContainerFactor(jac, lin))

    if settings.selfcal is None:
        _add_corner_factors(problem, graph, active, corner_factors, settings)
    else:
        add_selfcal_factors(problem, graph, values, active, corner_factors, settings=settings)
    first_prior = graph.size()
    _add_priors(problem, initial, graph, settings)
    prior_factors = tuple(range(first_prior, graph.size()))
    for edge in problem.odometry:
        noise = (
            gtsam.noiseModel.Diagonal.Sigmas(edge.sigmas)
            if edge.information is None
            else gtsam.noiseModel.Gaussian.Information(edge.information)
        )
        graph.add(gtsam.BetweenFactorPose3(X(edge.i), X(edge.j), pose3(edge.T_bi_bj), noise))
    if problem.planar:
        _add_planar(problem, initial, graph, values, settings)
    if problem.motion_prior is not None:
        _add_motion(problem, problem.motion_prior, initial, graph, values)
    return Built(
        graph=graph,
        values=values,
        corner_factors=corner_factors,
        active=active,
        prior_factors=prior_factors,
    )


def _add_corner_factors(
    problem: Problem,
    graph: Any,  # noqa: ANN401
    active: npt.NDArray[np.bool_],
    corner_factors: npt.NDArray[np.int64],
    settings: GraphSettings,
) -> None:
    cams = {}
    for name, cam in problem.cameras.items():
        kind = calibration_kind(cam.calibration)
        cams[name] = (
            kind,
            gtsam_calibration(cam.calibration),
            pose3(cam.T_base_cam),
            _FACTORS[kind],
        )
    noise_cache: dict[float, Any] = {}
    # Keys by arithmetic (gtsam.symbol(c, n) is ord(c) << 56 | n), as Python ints, once.
    x_keys = ((ord("x") << 56) | problem.det_frame.astype(np.int64)).tolist()
    p_keys = ((ord("p") << 56) | (4 * problem.det_landmark.astype(np.int64))).tolist()
    for d, det in enumerate(problem.detections):
        if not active[d]:
            continue
        kind, cal, body_P_sensor, factor = cams[det.camera]
        x_key, p_key = x_keys[d], p_keys[d]
        corner_factors[d] = graph.size()
        if kind == "ideal":
            ideal, R = ideal_pixels(problem.cameras[det.camera].calibration, det.corners_px)
            for k in range(4):
                base = gtsam.noiseModel.Gaussian.SqrtInformation(R[k] / det.sigma_px)
                noise = robust(base, settings.loss, settings.loss_k)
                graph.add(factor(ideal[k], noise, x_key, p_key + k, cal, body_P_sensor))
            continue
        noise = noise_cache.get(det.sigma_px)
        if noise is None:
            base = gtsam.noiseModel.Isotropic.Sigma(2, det.sigma_px)
            noise = robust(base, settings.loss, settings.loss_k)
            noise_cache[det.sigma_px] = noise
        uv = det.corners_px
        graph.add(factor(uv[0], noise, x_key, p_key, cal, body_P_sensor))
        graph.add(factor(uv[1], noise, x_key, p_key + 1, cal, body_P_sensor))
        graph.add(factor(uv[2], noise, x_key, p_key + 2, cal, body_P_sensor))
        graph.add(factor(uv[3], noise, x_key, p_key + 3, cal, body_P_sensor))


def _add_priors(
    problem: Problem,
    initial: Initial,
    graph: Any,  # noqa: ANN401
    settings: GraphSettings,
) -> None:
    big = 1e4
    for j, landmark_id in enumerate(problem.landmark_ids):
        prior = problem.priors.get(landmark_id)
        if prior is None:
            continue
        loss: Loss = "cauchy" if prior.robust else "none"
        if prior.T_map_landmark is not None and prior.pose_sigmas is not None:
            noise = robust(
                gtsam.noiseModel.Diagonal.Sigmas(prior.pose_sigmas), loss, settings.prior_loss_k
            )
            graph.add(gtsam.PriorFactorPose3(L(j), pose3(prior.T_map_landmark), noise))
            continue
        if prior.position_m is not None and prior.position_sigmas_m is not None:
            sig = np.where(np.isfinite(prior.position_sigmas_m), prior.position_sigmas_m, big)
            noise = robust(gtsam.noiseModel.Diagonal.Sigmas(sig), loss, settings.prior_loss_k)
            graph.add(gtsam.PoseTranslationPrior3D(L(j), _point3(prior.position_m), noise))
        if prior.R_map_landmark is not None and prior.rotation_sigma_rad is not None:
            base = gtsam.noiseModel.Isotropic.Sigma(3, prior.rotation_sigma_rad)
            noise = robust(base, loss, settings.prior_loss_k)
            graph.add(gtsam.PoseRotationPrior3D(L(j), gtsam.Rot3(prior.R_map_landmark), noise))
    if initial.anchor is not None:
        j = problem.landmark_ids.index(initial.anchor)
        noise = gtsam.noiseModel.Isotropic.Sigma(6, _TIGHT)
        graph.add(gtsam.PriorFactorPose3(L(j), pose3(initial.T_map_landmark[j]), noise))
    held = datum(problem)
    if held is not None:  # the map axes that no landmark states
        sig = np.full(3, big)
        sig[list(held[1])] = _TIGHT
        at = np.zeros(3)
        at[sig == big] = initial.T_map_base[held[0]][:3, 3][sig == big]
        noise = gtsam.noiseModel.Diagonal.Sigmas(sig)
        graph.add(gtsam.PoseTranslationPrior3D(X(held[0]), _point3(at), noise))


_FREE_SIGMA: Final = 1e4
"""Sigma of the components a planar tie leaves free (x, y and yaw)."""


def planar_tie_sigmas(settings: GraphSettings) -> F64:
    """Sigmas (6,) of each base pose's tie to the level plane: roll, pitch and z held.

    In GTSAM's tangent order (rotation, translation), in the frame's axes; the tie is a
    ``BetweenFactorPose3(G, X(i))`` to the pose on the plane below the frame, at its yaw.
    """
    tilt = settings.planar_tilt_sigma_rad
    free = _FREE_SIGMA
    return np.array([tilt, tilt, free, free, free, settings.planar_z_sigma_m])


def solved_plane(problem: Problem, result: Any) -> F64 | None:  # noqa: ANN401 - gtsam
    """``T_map_plane`` (4, 4), the level plane of a planar problem's ``result``; else None."""
    return np.asarray(result.atPose3(G()).matrix()) if problem.planar else None


def _add_planar(
    problem: Problem,
    initial: Initial,
    graph: Any,  # noqa: ANN401
    values: Any,  # noqa: ANN401
    settings: GraphSettings,
) -> None:
    """Hold each base pose near one plane ``G``: level, at a height the views decide.

    ``G`` has a level prior (roll and pitch, ``planar_tilt_sigma_rad``); each ``X(i)`` is
    tied to it in z, roll and pitch (``planar_z_sigma_m``, ``planar_tilt_sigma_rad``) and
    free in x, y and yaw (a frame next to frames composed out of the graph also by their ties,
    ``Problem.plane_ties``). The plane's height is a variable, not the initial guess, so that
    a wrong first guess (a camera height or focal length off) is not held.
    """
    tilt, free = settings.planar_tilt_sigma_rad, _FREE_SIGMA
    z0 = float(np.median(initial.T_map_base[:, 2, 3]))
    values.insert(G(), gtsam.Pose3(gtsam.Rot3(), _point3([0.0, 0.0, z0])))
    level = gtsam.noiseModel.Diagonal.Sigmas(np.array([tilt, tilt, 1.0, 1.0, 1.0, free]))
    graph.add(gtsam.PriorFactorPose3(G(), gtsam.Pose3(gtsam.Rot3(), _point3([0, 0, z0])), level))
    sigmas = planar_tie_sigmas(settings)
    held = np.flatnonzero(sigmas < free)
    noise = gtsam.noiseModel.Diagonal.Sigmas(sigmas)
    ties = problem.plane_ties
    for i in range(problem.n_frames):
        T = initial.T_map_base[i]
        yaw = float(np.arctan2(T[1, 0], T[0, 0]))
        on_plane = gtsam.Pose3(gtsam.Rot3.Yaw(yaw), _point3([T[0, 3], T[1, 3], 0.0]))
        tie: Any = noise
        if ties is not None and np.any(ties.information[i]):  # with those of frames composed
            information = np.diag(sigmas**-2.0) + ties.information[i]
            mean = np.zeros(6)  # it moves what it holds (z, roll, pitch), never what it frees
            mean[held] = np.linalg.solve(
                information[np.ix_(held, held)], ties.information_vector[i][held]
            )
            on_plane = on_plane * gtsam.Pose3.Expmap(mean)
            tie = gtsam.noiseModel.Gaussian.Information(information)
        graph.add(gtsam.BetweenFactorPose3(G(), X(i), on_plane, tie))


def _add_motion(
    problem: Problem,
    prior: MotionPrior,
    initial: Initial,
    graph: Any,  # noqa: ANN401
    values: Any,  # noqa: ANN401
) -> None:
    """The motion prior's factors, and each linked frame's velocity from its initial poses.

    A frame's velocity starts at the twist of its step to the next frame (of the step from the
    previous frame for the last frame of a run).
    """
    psd = prior.psd_diag()
    pairs = motion_pairs(problem).tolist()
    t_s = (problem.frame_stamps_ns - problem.frame_stamps_ns[0]) * 1e-9
    T = initial.T_map_base
    velocity: dict[int, F64] = {}
    for i in pairs:
        step = gtsam.Pose3.Logmap(pose3(invert_T(T[i]) @ T[i + 1])) / (t_s[i + 1] - t_s[i])
        velocity[i] = step
        velocity.setdefault(i + 1, step)
        graph.add(
            gtsam.WnoaMotionFactorPose3(
                gtsam.StateData(X(i), V(i), float(t_s[i])),
                gtsam.StateData(X(i + 1), V(i + 1), float(t_s[i + 1])),
                psd,
            )
        )
    for i, v in velocity.items():
        values.insert(V(i), v)
