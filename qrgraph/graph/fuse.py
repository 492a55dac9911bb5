"""Several sessions of one site fused into one landmark map, in GTSAM.

A session is reduced to a Gaussian over the landmarks it saw (:func:`reduce_session`): the
joint marginal covariance of their poses (and estimated sizes), for comparing sessions, and
the information its views and odometry give about them with the landmark priors left out,
for fusing. :func:`fuse` solves the site: one pose per landmark, each session's information
as one dense factor, and each landmark's prior (payload or map) once, where a session's own
marginal would count it once per session. :func:`joint_problem` and :func:`solve_exact` are
the exact counterpart: one graph over every session's frames and views.

A session that knew no landmark position is solved in a local frame, anchored on one of its
landmarks. It is placed in map through the landmarks it shares with sessions already there
(:func:`frame_from_shared`, :meth:`SessionGaussian.placed`), and the site solve estimates
its frame as one more Pose3, ``F(s)``, beside the landmarks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Final

import gtsam
import numpy as np
import numpy.typing as npt

from qrgraph.errors import GraphError
from qrgraph.graph.build import GraphSettings, build_graph
from qrgraph.graph.estimate import initial_of
from qrgraph.graph.init import Initial
from qrgraph.graph.keys import L, S, pose3, robust
from qrgraph.graph.observations import OdometryEdge, Problem
from qrgraph.graph.solve import Solution, SolveSettings, optimize, reprojection_rms, solve

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

    from qrgraph.graph.keys import Loss
    from qrgraph.graph.observations import LandmarkPrior
    from qrgraph.types import Detection

F64 = npt.NDArray[np.float64]

_BIG_SIGMA: Final = 1e4
"""Sigma of a prior axis that is not stated (as in :mod:`qrgraph.graph.build`)."""
SESSION_GAP_NS: Final = 10_000_000_000
"""Least stamp gap between sessions in :func:`joint_problem`: beyond any motion prior's reach."""
RELINEARIZE: Final = 5
"""Site solves at most, each linearizing the local sessions where the last one put them."""
FRAME_STEP: Final = 1e-7
"""A local frame that moves less than this (tangent norm) in a site solve is converged."""


@dataclass(frozen=True, slots=True, kw_only=True)
class SessionGaussian:
    """One session reduced to its landmarks, in plain arrays (picklable).

    Variables are ordered ``L(0) .. L(M-1)`` (6 each, tangent order: rotation then translation,
    in the landmark frame), then ``S(j)`` (1 each) of the landmarks in ``sized``.

    - ``landmark_ids`` (M,), ``families`` (M,); ``T_map_landmark`` (M, 4, 4) and ``size_m``
      (M,) are the linearization point (the session's solution);
    - ``covariance`` (n, n): the joint marginal covariance, priors included;
    - ``information`` (n, n) and ``information_vector`` (n,): the session's own information
      (views, odometry), the landmark priors left out; ``-0.5 d' I d + v' d`` in the tangent
      ``d`` at the linearization point.
    - ``anchor``: the landmark of a session solved in a local frame (no landmark position
      known), else None. Its ``T_map_landmark`` are then in that local frame until
      :meth:`placed` puts them in map at ``T_map_local``; its covariance is the
      pseudo-inverse of its information (uncertainty relative to its landmarks as a whole,
      not to the anchor). The tangents are in the landmark frames, which a change of frame
      leaves alone: placing changes the linearization point only.
    """

    landmark_ids: tuple[str, ...]
    families: tuple[str, ...]
    T_map_landmark: F64
    size_m: F64
    sized: tuple[int, ...]
    covariance: F64
    information: F64
    information_vector: F64
    anchor: str | None = None
    T_map_local: F64 | None = None

    def __post_init__(self) -> None:
        m = len(self.landmark_ids)
        n = 6 * m + len(self.sized)
        if self.T_map_landmark.shape != (m, 4, 4) or self.covariance.shape != (n, n):
            msg = (
                f"a session Gaussian over {m} landmarks needs T_map_landmark ({m}, 4, 4) and"
                f" covariance ({n}, {n}), found {self.T_map_landmark.shape} and"
                f" {self.covariance.shape}"
            )
            raise ValueError(msg)

    def position_covariance(self, j: int) -> F64:
        """Covariance (3, 3) of landmark ``j``'s position, in map."""
        R = self.T_map_landmark[j][:3, :3]
        block = self.covariance[6 * j + 3 : 6 * j + 6, 6 * j + 3 : 6 * j + 6]
        return np.asarray(R @ block @ R.T, dtype=np.float64)

    @property
    def T_local_landmark(self) -> F64:
        """The landmark poses (M, 4, 4) in the session's own frame (map, or its local frame)."""
        if self.T_map_local is None:
            return self.T_map_landmark
        T_local_map = np.linalg.inv(self.T_map_local)
        return np.asarray(T_local_map @ self.T_map_landmark, dtype=np.float64)

    def placed(self, T_map_local: F64) -> SessionGaussian:
        """The session of a local frame with that frame at ``T_map_local`` (4, 4) in map."""
        if self.anchor is None:
            msg = "only a session in a local frame can be placed in map"
            raise GraphError(msg)
        T = np.asarray(T_map_local, dtype=np.float64)
        return replace(self, T_map_landmark=T @ self.T_local_landmark, T_map_local=T)


def _kept_detections(problem: Problem, solution: Solution, settings: SolveSettings) -> Initial:
    """The solution as initial values, with the views it rejected as outliers rejected again."""
    initial = initial_of(solution)
    active = np.ones(len(problem.detections), dtype=bool)
    rms = reprojection_rms(
        problem, solution.T_map_base, solution.T_map_landmark, solution.size_m, active
    )
    sigma = np.array([det.sigma_px for det in problem.detections])
    bad = ~(rms <= settings.reject_px + 10.0 * sigma)
    return replace(initial, rejected=tuple(int(d) for d in np.flatnonzero(bad)))


def _is_landmark_prior(factor: Any, landmark_keys: set[int]) -> bool:  # noqa: ANN401
    return all(int(key) in landmark_keys for key in factor.keys())  # noqa: SIM118 - a gtsam KeyVector


def _at_solution(problem: Problem, solution: Solution, settings: SolveSettings) -> tuple[Any, Any]:
    """The graph of ``problem`` built at ``solution`` and converged again: (Built, Values)."""
    initial = _kept_detections(problem, solution, settings)
    built = build_graph(problem, initial, settings.graph)
    result, _, _, _ = optimize(problem, built, settings)
    return built, result


def landmark_covariances(
    problem: Problem, solution: Solution, settings: SolveSettings | None = None
) -> F64:
    """Each landmark's marginal pose covariance (M, 6, 6), tangent order, at ``solution``."""
    built, result = _at_solution(problem, solution, settings or SolveSettings())
    marginals = gtsam.Marginals(built.graph, result)
    return np.array([marginals.marginalCovariance(L(j)) for j in range(problem.n_landmarks)])


def reduce_session(
    problem: Problem, solution: Solution, settings: SolveSettings | None = None
) -> SessionGaussian:
    """``solution`` of ``problem`` reduced to its landmarks (:class:`SessionGaussian`).

    The session's graph is built again at its solution (views its solve rejected as outliers
    left out), converged again (so that variables the solution does not carry, such as
    velocities, are at their optimum) and linearized. The covariance comes from
    ``gtsam.Marginals`` (for a session in a local frame, the pseudo-inverse of the
    information: its anchor's prior only fixes that frame); the information from eliminating
    every other variable from the graph without its landmark priors (a Schur complement,
    ``eliminatePartialMultifrontal``).
    """
    settings = settings or SolveSettings()
    built, result = _at_solution(problem, solution, settings)
    M = problem.n_landmarks
    sized = tuple(j for j in range(M) if problem.size_known(j) is None)
    keys = [L(j) for j in range(M)] + [S(j) for j in sized]
    key_vector = gtsam.KeyVector(keys)
    joint = gtsam.Marginals(built.graph, result).jointMarginalCovariance(key_vector)
    covariance = np.asarray(joint.fullMatrix(), dtype=np.float64)
    priors = set(built.prior_factors)
    landmark_keys = {L(j) for j in range(M)}
    own = gtsam.NonlinearFactorGraph()
    for k in range(built.graph.size()):
        factor = built.graph.at(k)
        if factor is None or (k in priors and _is_landmark_prior(factor, landmark_keys)):
            continue
        own.add(factor)
    linear = own.linearize(result)
    kept = set(keys)
    others = [int(key) for key in result.keys() if int(key) not in kept]  # noqa: SIM118
    _, remaining = linear.eliminatePartialMultifrontal(gtsam.Ordering(others))
    information, vector = remaining.hessian(gtsam.Ordering(keys))
    information = np.asarray(information, dtype=np.float64)
    if solution.anchor is not None:  # the anchor's prior only fixes the local frame
        covariance = np.asarray(
            np.linalg.pinv(information, rcond=1e-10, hermitian=True), dtype=np.float64
        )
    T_map_landmark = np.array([result.atPose3(L(j)).matrix() for j in range(M)])
    size = np.array(solution.size_m, dtype=np.float64)
    for j in sized:
        size[j] = result.atDouble(S(j))
    families: dict[str, str] = {}
    for det in problem.detections:
        families.setdefault(det.landmark_id, det.family)
    return SessionGaussian(
        landmark_ids=problem.landmark_ids,
        families=tuple(families.get(lid, "qr") for lid in problem.landmark_ids),
        T_map_landmark=T_map_landmark,
        size_m=size,
        sized=sized,
        covariance=covariance,
        information=information,
        information_vector=np.asarray(vector, dtype=np.float64).reshape(-1),
        anchor=solution.anchor,
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class SiteLandmark:
    """One landmark of the site solve: its pose, size and joint marginal covariance.

    ``T_map_landmark`` (4, 4); ``covariance`` (6, 6) in tangent order (rotation, translation in
    the landmark frame); ``size_sigma_m`` NaN where the size is known.
    """

    T_map_landmark: F64
    size_m: float
    size_sigma_m: float
    covariance: F64

    @property
    def position_covariance(self) -> F64:
        """Covariance (3, 3) of the position, in map."""
        R = self.T_map_landmark[:3, :3]
        return np.asarray(R @ self.covariance[3:, 3:] @ R.T, dtype=np.float64)


@dataclass(frozen=True, slots=True, kw_only=True)
class SiteSolution:
    """The site solve: one :class:`SiteLandmark` per site landmark, and how LM went.

    ``T_map_local`` holds, per session, where its local frame lies once solved (4, 4; None
    for a session in map): the frame laying its own landmark estimates onto the site's
    (:func:`frame_from_shared`). ``relinearized`` counts the solves beyond the first.
    """

    landmarks: tuple[SiteLandmark, ...]
    iterations: int
    initial_error: float
    final_error: float
    T_map_local: tuple[F64 | None, ...] = ()
    relinearized: int = 0


def _hessian_factor(information: F64, vector: F64, keys: Sequence[int], dims: Sequence[int]) -> Any:  # noqa: ANN401
    """The information ``-0.5 d' I d + v' d`` as one dense HessianFactor on ``keys``.

    Built as the sum of one-key factors (diagonal blocks, information vector) and two-key
    factors (off-diagonal blocks), which GTSAM adds into one factor.
    """
    starts = np.concatenate([[0], np.cumsum(dims)])
    graph = gtsam.GaussianFactorGraph()
    n = len(keys)
    for a in range(n):
        sa = slice(starts[a], starts[a + 1])
        graph.push_back(
            gtsam.HessianFactor(keys[a], information[sa, sa], vector[sa].reshape(-1, 1), 0.0)
        )
        for b in range(a + 1, n):
            sb = slice(starts[b], starts[b + 1])
            zero_a, zero_b = np.zeros((dims[a], dims[a])), np.zeros((dims[b], dims[b]))
            graph.push_back(
                gtsam.HessianFactor(
                    keys[a],
                    keys[b],
                    zero_a,
                    information[sa, sb],
                    np.zeros((dims[a], 1)),
                    zero_b,
                    np.zeros((dims[b], 1)),
                    0.0,
                )
            )
    return gtsam.HessianFactor(graph)


def _session_factor(
    gaussian: SessionGaussian, site_of: Sequence[int], size_key: Mapping[int, int]
) -> Any:  # noqa: ANN401
    """The session's information as a ``LinearContainerFactor`` on the site's keys.

    Linearized at the session's estimates (in map; a session of a local frame where it is
    placed). A session of a local frame has information that a rigid motion of all its
    landmarks together leaves alone (its gauge): it ties its landmarks to each other only, and
    the other sessions place them.
    """
    m = len(gaussian.landmark_ids)
    keys = [L(site_of[j]) for j in range(m)] + [size_key[site_of[j]] for j in gaussian.sized]
    dims = [6] * m + [1] * len(gaussian.sized)
    at = gtsam.Values()
    for j in range(m):
        at.insert(L(site_of[j]), pose3(gaussian.T_map_landmark[j]))
    for j in gaussian.sized:
        at.insert(size_key[site_of[j]], float(gaussian.size_m[j]))
    factor = _hessian_factor(gaussian.information, gaussian.information_vector, keys, dims)
    return gtsam.LinearContainerFactor(factor, at)


def _prior_factors(prior: LandmarkPrior, key: int, settings: GraphSettings) -> list[Any]:
    """The factors of one landmark prior, as :func:`qrgraph.graph.build.build_graph` adds."""
    loss: Loss = "cauchy" if prior.robust else "none"
    k = settings.prior_loss_k
    if prior.T_map_landmark is not None and prior.pose_sigmas is not None:
        noise = robust(gtsam.noiseModel.Diagonal.Sigmas(prior.pose_sigmas), loss, k)
        return [gtsam.PriorFactorPose3(key, pose3(prior.T_map_landmark), noise)]
    out: list[Any] = []
    if prior.position_m is not None and prior.position_sigmas_m is not None:
        sig = np.where(np.isfinite(prior.position_sigmas_m), prior.position_sigmas_m, _BIG_SIGMA)
        noise = robust(gtsam.noiseModel.Diagonal.Sigmas(sig), loss, k)
        position = np.asarray(prior.position_m, dtype=np.float64).reshape(3)
        out.append(gtsam.PoseTranslationPrior3D(key, position, noise))
    if prior.R_map_landmark is not None and prior.rotation_sigma_rad is not None:
        noise = robust(gtsam.noiseModel.Isotropic.Sigma(3, prior.rotation_sigma_rad), loss, k)
        out.append(gtsam.PoseRotationPrior3D(key, gtsam.Rot3(prior.R_map_landmark), noise))
    return out


def _site_values(
    sessions: Sequence[SessionGaussian], site_of: Sequence[Sequence[int]]
) -> tuple[Any, dict[int, int], dict[int, float]]:
    """Site values started at each landmark's first session: (Values, size keys, sizes)."""
    values = gtsam.Values()
    size_key: dict[int, int] = {}
    first_size: dict[int, float] = {}
    for s, (gaussian, sites) in enumerate(zip(sessions, site_of, strict=True)):
        if gaussian.anchor is not None and gaussian.T_map_local is None:
            msg = (
                f"session {s} is in a local frame (anchored on landmark {gaussian.anchor!r})"
                " and was not placed in map"
            )
            raise GraphError(msg)
        for j, k in enumerate(sites):
            if not values.exists(L(k)):
                values.insert(L(k), pose3(gaussian.T_map_landmark[j]))
            first_size.setdefault(k, float(gaussian.size_m[j]))
        for j in gaussian.sized:
            k = sites[j]
            if k not in size_key:
                size_key[k] = S(k)
                values.insert(S(k), float(gaussian.size_m[j]))
    return values, size_key, first_size


def fuse(
    sessions: Sequence[SessionGaussian],
    site_of: Sequence[Sequence[int]],
    priors: Sequence[LandmarkPrior | None],
    settings: GraphSettings | None = None,
) -> SiteSolution:
    """Solve the site: ``site_of[s][j]`` is the site landmark of session ``s``'s landmark ``j``.

    Each site landmark is one Pose3 ``L(k)`` (and a size ``S(k)`` where some session estimated
    it), started at its first session's estimate; each session adds its information as a
    ``LinearContainerFactor`` linearized at its own estimates, keeping the cross-correlations
    between the landmarks it saw; ``priors[k]`` is added once. A session of a local frame
    (placed: :meth:`SessionGaussian.placed`) is placed again from the solved landmarks and
    the site solved again, linearized there, until its frame stops moving
    (:data:`RELINEARIZE`, :data:`FRAME_STEP`).
    """
    settings = settings or GraphSettings()
    n_site = len(priors)
    values, size_key, first_size = _site_values(sessions, site_of)
    missing = [k for k in range(n_site) if not values.exists(L(k))]
    if missing:
        msg = f"site landmarks {missing} are seen by no session"
        raise GraphError(msg)
    sessions = list(sessions)
    initial_error = math.nan
    for relinearized in range(RELINEARIZE):
        graph = _site_graph(sessions, site_of, priors, settings, size_key=size_key)
        if relinearized == 0:
            initial_error = float(graph.error(values))
        optimizer = gtsam.LevenbergMarquardtOptimizer(
            graph, values, gtsam.LevenbergMarquardtParams()
        )
        try:
            values = optimizer.optimize()
        except RuntimeError as err:
            raise GraphError(_singular(err)) from err
        step = 0.0
        for s, gaussian in enumerate(sessions):
            if gaussian.T_map_local is None:
                continue
            solved = [np.asarray(values.atPose3(L(k)).matrix()) for k in site_of[s]]
            T_map_local, _ = frame_from_shared(list(gaussian.T_local_landmark), solved)
            moved = pose3(gaussian.T_map_local).localCoordinates(pose3(T_map_local))
            step = max(step, float(np.linalg.norm(moved)))
            sessions[s] = gaussian.placed(T_map_local)
        if step < FRAME_STEP:
            break
    try:
        marginals = gtsam.Marginals(graph, values)
    except RuntimeError as err:
        raise GraphError(_singular(err)) from err
    landmarks = [_site_landmark(k, values, marginals, size_key, first_size) for k in range(n_site)]
    return SiteSolution(
        landmarks=tuple(landmarks),
        iterations=int(optimizer.iterations()),
        initial_error=initial_error,
        final_error=float(optimizer.error()),
        T_map_local=tuple(g.T_map_local for g in sessions),
        relinearized=relinearized,
    )


def _singular(err: RuntimeError) -> str:
    return (
        f"the site solve is singular ({err}): some landmark is placed by no session's anchored"
        " views; every session must be in the map frame (payload positions or --map) or share"
        " landmarks with one that is"
    )


def _site_graph(
    sessions: Sequence[SessionGaussian],
    site_of: Sequence[Sequence[int]],
    priors: Sequence[LandmarkPrior | None],
    settings: GraphSettings,
    *,
    size_key: Mapping[int, int],
) -> Any:  # noqa: ANN401
    """The site's graph: each session's factor, each prior once."""
    graph = gtsam.NonlinearFactorGraph()
    for gaussian, sites in zip(sessions, site_of, strict=True):
        graph.add(_session_factor(gaussian, sites, size_key))
    for k, prior in enumerate(priors):
        if prior is not None:
            for factor in _prior_factors(prior, L(k), settings):
                graph.add(factor)
    return graph


def _site_landmark(
    k: int,
    values: Any,  # noqa: ANN401
    marginals: Any,  # noqa: ANN401
    size_key: Mapping[int, int],
    first_size: Mapping[int, float],
) -> SiteLandmark:
    key = size_key.get(k)
    return SiteLandmark(
        T_map_landmark=np.asarray(values.atPose3(L(k)).matrix(), dtype=np.float64),
        size_m=first_size[k] if key is None else float(values.atDouble(key)),
        size_sigma_m=math.nan
        if key is None
        else math.sqrt(max(0.0, float(marginals.marginalCovariance(key)[0, 0]))),
        covariance=np.asarray(marginals.marginalCovariance(L(k)), dtype=np.float64),
    )


def frame_from_shared(
    T_local_landmark: Sequence[F64], T_map_landmark: Sequence[F64], *, outlier_m: float = 0.05
) -> tuple[F64, tuple[int, ...]]:
    """``T_map_local`` (4, 4) putting landmark poses of a local frame onto their map poses.

    Three or more landmarks spread out (second singular value of their positions above 0.1
    m) give the rotation of their positions (Kabsch, no scale); fewer give the mean of each
    landmark's own rotation ``R_map_landmark R_local_landmark^T`` (chordal mean). The
    translation is the mean. With four or more, the landmark farthest off beyond
    ``outlier_m`` is left out (a label moved) while three remain. Returns the frame and the
    indices used.
    """
    used = list(range(len(T_local_landmark)))
    if not used or len(used) != len(T_map_landmark):
        msg = (
            f"placing a local frame needs landmarks in both frames, found"
            f" {len(T_local_landmark)} local and {len(T_map_landmark)} in map"
        )
        raise GraphError(msg)
    while True:
        p_local = np.array([T_local_landmark[i][:3, 3] for i in used])
        p_map = np.array([T_map_landmark[i][:3, 3] for i in used])
        c_local, c_map = p_local.mean(axis=0), p_map.mean(axis=0)
        spread = np.linalg.svd(p_local - c_local, compute_uv=False)
        if len(used) >= 3 and spread[1] > 0.1:
            M = (p_map - c_map).T @ (p_local - c_local)
        else:
            M = sum(T_map_landmark[i][:3, :3] @ T_local_landmark[i][:3, :3].T for i in used)
        U, _, Vt = np.linalg.svd(M)
        R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, c_map - R @ c_local
        off = np.linalg.norm(p_local @ R.T + T[:3, 3] - p_map, axis=1)
        worst = int(np.argmax(off))
        if len(used) < 4 or off[worst] <= outlier_m:
            return T, tuple(used)
        del used[worst]


def joint_problem(
    problems: Sequence[Problem], site_ids: Sequence[Mapping[str, str]]
) -> tuple[Problem, list[tuple[int, int]]]:
    """Every session's problem in one: landmarks shared by site id, frames and cameras apart.

    ``site_ids[s]`` maps session ``s``'s landmark ids to site ids (a label moved between
    sessions gets one site id per place). Each session's stamps are shifted, where needed, to
    start at least :data:`SESSION_GAP_NS` after the previous one ends (beyond any motion
    prior's reach); its cameras are named ``<s>/<camera>``. Returns the problem, and each
    session's (first frame, stamp shift in ns).
    """
    stamps: list[npt.NDArray[np.int64]] = []
    dets: list[Detection] = []
    det_frame: list[npt.NDArray[np.int64]] = []
    lm_ids: list[str] = []
    cameras = {}
    edges: list[OdometryEdge] = []
    priors: dict[str, LandmarkPrior] = {}
    spans: list[tuple[int, int]] = []
    frames = 0
    end = None
    for s, (problem, ids) in enumerate(zip(problems, site_ids, strict=True)):
        shift = 0
        first = int(problem.frame_stamps_ns[0])
        if end is not None and first < end + SESSION_GAP_NS:
            shift = end + SESSION_GAP_NS - first
        stamps.append(problem.frame_stamps_ns + shift)
        end = int(problem.frame_stamps_ns[-1]) + shift
        for name, camera in problem.cameras.items():
            cameras[f"{s}/{name}"] = replace(camera, name=f"{s}/{name}")
        for lid in problem.landmark_ids:
            site = ids.get(lid, lid)
            if site not in lm_ids:
                lm_ids.append(site)
            if lid in problem.priors and site not in priors:
                priors[site] = replace(problem.priors[lid], landmark_id=site)
        dets.extend(
            replace(
                d,
                stamp_ns=d.stamp_ns + shift,
                camera=f"{s}/{d.camera}",
                landmark_id=ids.get(d.landmark_id, d.landmark_id),
            )
            for d in problem.detections
        )
        det_frame.append(problem.det_frame + frames)
        edges.extend(e._replace(i=e.i + frames, j=e.j + frames) for e in problem.odometry)
        spans.append((frames, shift))
        frames += problem.n_frames
    index = {lid: k for k, lid in enumerate(lm_ids)}
    planar = {p.planar for p in problems}
    joint = Problem(
        frame_stamps_ns=np.concatenate(stamps),
        landmark_ids=tuple(lm_ids),
        detections=tuple(dets),
        det_frame=np.concatenate(det_frame),
        det_landmark=np.array([index[d.landmark_id] for d in dets], dtype=np.int64),
        cameras=cameras,
        odometry=tuple(edges),
        T_odom_base=None,
        priors=priors,
        default_size_m=problems[0].default_size_m,
        planar=planar == {True},
        motion_prior=problems[0].motion_prior,
        start_ns=problems[0].session_start_ns,  # the first session's stamps are not shifted
    )
    return joint, spans


def solve_exact(
    problems: Sequence[Problem],
    solutions: Sequence[Solution],
    site_ids: Sequence[Mapping[str, str]],
    settings: SolveSettings | None = None,
) -> tuple[Problem, Solution]:
    """One graph over every session (:func:`joint_problem`), started at their solutions."""
    joint, _ = joint_problem(problems, site_ids)
    T_map_landmark = np.full((joint.n_landmarks, 4, 4), np.nan)
    size = np.full(joint.n_landmarks, np.nan)
    index = {lid: k for k, lid in enumerate(joint.landmark_ids)}
    for problem, solution, ids in zip(problems, solutions, site_ids, strict=True):
        for j, lid in enumerate(problem.landmark_ids):
            k = index[ids.get(lid, lid)]
            if np.isnan(size[k]):
                T_map_landmark[k] = solution.T_map_landmark[j]
                size[k] = solution.size_m[j]
    initial = Initial(
        T_map_base=np.concatenate([s.T_map_base for s in solutions]),
        T_map_landmark=T_map_landmark,
        size_m=size,
    )
    settings = settings or SolveSettings()
    return joint, solve(joint, replace(settings, frame_sigmas=False), initial)
