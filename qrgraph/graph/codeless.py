"""Frames that see no code, composed out of the solve and placed again after it (numpy only).

Most camera frames of a recording can see no code; with odometry, such a frame is only a link
in the odometry's chain. :func:`reduce_problem` keeps as solver variables the frames the graph
needs (those with detections, the motion prior's, those whose marginals are asked for) and
replaces each run of the others between two kept frames by one odometry edge: the steps'
composed motion with their covariance propagated to first order. A run before the first or
after the last kept frame leaves the graph: its odometry constrains nothing else.
:meth:`Reduction.recover` places the dropped frames from the solved ones.

The steps ``Z_s`` of a run from kept frame ``a`` to kept frame ``b`` carry their noise on the
right, in GTSAM's local coordinates (rotation, then translation), as
:class:`gtsam.BetweenFactorPose3` has it. Moved to ``a``'s tangent, step ``s`` contributes
``Ad(T_a_s) n_s``, independent of the others, so the run's noise accumulates to ``P_b = sum_s
Ad(T_a_s) Sigma_s Ad(T_a_s)^T`` and the composed edge is ``T_a_b`` (the steps' product) with
covariance ``Ad(T_a_b)^-1 P_b Ad(T_a_b)^-T``, composed along the odometry itself (as
preintegrated measurements are).

For planar motion every frame is also tied to the level plane. The dropped frames' ties are
marginalized with their run (:func:`_plane_terms`): what they add becomes part of the
composed edge's information and ties on the run's kept ends (``Problem.plane_ties``).

The dropped frames are then placed where the all-frames solve puts them given the solved
frames, since the odometry (and the ties to the plane) is all that holds them: a few
Gauss-Newton iterations over each run with its ends held, started from the odometry composed
from one end. The first shares the closure error out along the run by the share of the run's
covariance accumulated up to each frame (the linear-Gaussian smoother); the next take up what
is not linear in long runs with large corrections. Each run's system is block tridiagonal,
solved for all runs at once by block elimination along the runs (:func:`_solve_tridiagonal`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Final

import numpy as np
import numpy.typing as npt

from qrgraph.geometry import invert_T, se3_adjoint, se3_exp, se3_log
from qrgraph.graph.ippe import invert_many
from qrgraph.graph.motion import motion_pairs
from qrgraph.graph.observations import OdometryEdge, PlaneTies

if TYPE_CHECKING:
    from collections.abc import Iterable

    from qrgraph.graph.init import Initial
    from qrgraph.graph.observations import Problem

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

ITERATIONS: Final = 3
"""Gauss-Newton iterations that place the dropped frames (on the ``vio_gaps`` scenario's
19 s runs, two leave them within 5 um of where six put them, three within 0.1 um)."""
EDGE_FLOOR: Final = 1e-9
"""Smallest eigenvalue of a composed edge's information, relative to its largest: where the
ties to the plane hold a run's frames, its ends are all but independent out of the plane."""


@dataclass(frozen=True, slots=True, kw_only=True)
class _Steps:
    """The odometry steps that hold the dropped frames, one row per step (S rows).

    ``i`` and ``j`` are the full-problem frames of each step; ``i_var`` and ``j_var`` their
    index among the dropped frames' variables (-1 for a kept frame, held); ``run`` the run it
    belongs to and ``anchor`` that run's anchor (full index); ``T_bi_bj`` (S, 4, 4) the
    steps, ``covariance`` (S, 6, 6) their noise and ``information`` its inverse. The steps
    of a run are consecutive rows.
    """

    i: I64
    j: I64
    i_var: I64
    j_var: I64
    run: I64
    anchor: I64
    T_bi_bj: F64
    covariance: F64
    information: F64


@dataclass(frozen=True, slots=True, kw_only=True)
class Reduction:
    """A problem without the frames that need not be variables, and how to place them again.

    ``problem`` is the reduced problem; its frame ``r`` is frame ``kept[r]`` (K,) of the full
    problem of ``n_frames`` frames. The dropped frames ``dropped`` (N,) are ordered by their
    place in their run, then by run, longest run first: ``level_counts[k]`` runs are at least
    ``k + 1`` frames long, and the dropped frames at place ``k`` start at
    ``level_starts[k]``. Each starts at ``T_map_base[anchor] @ T_anchor_frame`` (N, 4, 4),
    the odometry composed from the kept frame ``anchor`` (full index) at one end of its run.
    ``composed_edges`` counts the edges that replaced runs between two kept frames.
    """

    problem: Problem
    kept: I64
    n_frames: int
    dropped: I64
    anchor: I64
    T_anchor_frame: F64
    level_starts: I64
    level_counts: I64
    steps: _Steps
    composed_edges: int

    def index(self, frames: Iterable[int]) -> I64:
        """The reduced indices of full-problem ``frames``, which must be kept."""
        return np.searchsorted(self.kept, np.fromiter(frames, dtype=np.int64)).astype(np.int64)

    def initial(self, initial: Initial) -> Initial:
        """``initial`` of the full problem, at the kept frames."""
        return replace(initial, T_map_base=initial.T_map_base[self.kept])

    def recover(
        self, T_map_base: F64, T_map_plane: F64 | None = None, tie_sigmas: F64 | None = None
    ) -> F64:
        """``T_map_base`` (F, 4, 4) of every frame from that of the kept frames (K, 4, 4).

        For planar motion, ``T_map_plane`` (4, 4) is the solved level plane and
        ``tie_sigmas`` (6,) the sigmas of each frame's tie to it
        (:func:`~qrgraph.graph.build.planar_tie_sigmas`).
        """
        out = np.empty((self.n_frames, 4, 4))
        out[self.kept] = T_map_base
        tie = None
        if T_map_plane is not None and tie_sigmas is not None:
            tie = (T_map_plane, np.diag(np.asarray(tie_sigmas, dtype=np.float64) ** -2.0))
        _place(out, self, tie)
        return out


def _place(T_map_base: F64, r: Reduction, tie: tuple[F64, F64] | None) -> None:
    """Place the dropped frames of ``T_map_base`` (F, 4, 4) from its kept ones, in place."""
    if not r.dropped.size:
        return
    T_map_base[r.dropped] = T_map_base[r.anchor] @ r.T_anchor_frame
    s = r.steps
    for _ in range(ITERATIONS):
        T_d = T_map_base[r.dropped]
        diag, off, rhs, _ = _normal_equations(T_map_base[s.i], T_map_base[s.j], s, T_d, tie)
        delta = _solve_tridiagonal(diag, off, rhs[..., None], r.level_starts, r.level_counts)
        T_map_base[r.dropped] = T_d @ se3_exp(delta[..., 0])


def _level(T: F64) -> F64:
    """The poses (N, 4, 4) on the plane z = 0 below ``T`` (N, 4, 4), at their yaw."""
    yaw = np.arctan2(T[:, 1, 0], T[:, 0, 0])
    out = np.tile(np.eye(4), (len(yaw), 1, 1))
    out[:, 0, 0], out[:, 0, 1] = np.cos(yaw), -np.sin(yaw)
    out[:, 1, 0], out[:, 1, 1] = np.sin(yaw), np.cos(yaw)
    out[:, :2, 3] = T[:, :2, 3]
    return out


def _normal_equations(
    T_i: F64, T_j: F64, s: _Steps, T_dropped: F64, tie: tuple[F64, F64] | None
) -> tuple[F64, F64, F64, tuple[F64, F64]]:
    """The Gauss-Newton system of the dropped frames (right perturbations) at their poses.

    ``T_i`` and ``T_j`` (S, 4, 4) are the poses at each step's ends, ``T_dropped`` (N, 4, 4)
    the dropped frames' and ``tie`` the plane and its tie's information. A step's residual
    ``Log(Z^-1 T_i^-1 T_j)`` moves by ``d_j - Ad(T_j^-1 T_i) d_i`` (the right Jacobian taken
    as the identity: the residuals are small); a tie ``Log(on_plane^-1 T_map_plane^-1 T)``
    by the frame's own perturbation. Returns the diagonal blocks (N, 6, 6), the block
    between a frame and the next of its run at the frame's row (N, 6, 6), the right-hand
    side (N, 6) and, per step, the blocks ``H[var, held]`` towards a held frame at its ``i``
    and at its ``j`` end (S, 6, 6 each; zero where that end is not held).
    """
    n = T_dropped.shape[0]
    r0 = se3_log(invert_many(s.T_bi_bj) @ invert_many(T_i) @ T_j)
    A = se3_adjoint(invert_many(T_j) @ T_i)
    At = np.swapaxes(A, 1, 2)
    info_r0 = np.einsum("sij,sj->si", s.information, r0)
    diag, rhs, off = np.zeros((n, 6, 6)), np.zeros((n, 6)), np.zeros((n, 6, 6))
    into, out_of = s.j_var >= 0, s.i_var >= 0  # a frame is the end of one step, the start of
    diag[s.j_var[into]] += s.information[into]  # one: the indices do not repeat
    rhs[s.j_var[into]] -= info_r0[into]
    diag[s.i_var[out_of]] += (At @ s.information @ A)[out_of]
    rhs[s.i_var[out_of]] += np.einsum("sij,sj->si", At, info_r0)[out_of]
    both = into & out_of
    off[s.i_var[both]] = -(At[both] @ s.information[both])
    to_held_i = np.where(out_of[:, None, None], 0.0, -(s.information @ A))
    to_held_j = np.where(into[:, None, None], 0.0, -(At @ s.information))
    if tie is not None:
        T_map_plane, information = tie
        t0 = se3_log(invert_many(T_map_plane @ _level(T_dropped)) @ T_dropped)
        diag += information
        rhs -= t0 @ information.T
    return diag, off, rhs, (to_held_i, to_held_j)


def _solve_tridiagonal(diag: F64, off: F64, rhs: F64, starts: I64, counts: I64) -> F64:
    """Solve block-tridiagonal systems, one per run, laid out by place then run.

    ``diag`` (N, 6, 6) and ``rhs`` (N, 6, m) per variable; ``off`` (N, 6, 6) the block
    between a variable and the next one of its run, at the variable's row. Level ``k`` holds
    ``counts[k]`` variables from ``starts[k]``: the ``k``-th frames of the runs, in the same
    run order at every level, so that a run's next frame is at the same offset one level up.
    """
    D, b = diag.copy(), rhs.copy()
    for k in range(1, starts.size):
        cur = slice(int(starts[k]), int(starts[k] + counts[k]))
        prev = slice(int(starts[k - 1]), int(starts[k - 1] + counts[k]))
        L = np.swapaxes(np.linalg.solve(D[prev], off[prev]), 1, 2)  # C^T D^-1 (D symmetric)
        D[cur] -= L @ off[prev]
        b[cur] -= L @ b[prev]
    x = np.zeros_like(b)
    for k in range(starts.size - 1, -1, -1):
        cur = slice(int(starts[k]), int(starts[k] + counts[k]))
        rest = b[cur].copy()
        if k + 1 < starts.size:
            above = int(counts[k + 1])
            nxt = slice(int(starts[k + 1]), int(starts[k + 1]) + above)
            rest[:above] -= off[cur][:above] @ x[nxt]
        x[cur] = np.linalg.solve(D[cur], rest)
    return x


def _step_covariance(edge: OdometryEdge) -> F64:
    """The covariance (6, 6) of one edge, in its tangent order (rotation, translation)."""
    if edge.information is not None:
        return np.asarray(np.linalg.inv(edge.information), dtype=np.float64)
    return np.diag(edge.sigmas**2)


@dataclass(frozen=True, slots=True)
class _Run:
    """Dropped frames ``first .. last`` between kept ``a`` and ``b`` (full indices).

    ``a`` or ``b`` is None for a run at an end of the session.
    """

    a: int | None
    b: int | None
    first: int
    last: int

    @property
    def anchor(self) -> int:
        """The kept frame its frames are first composed from: ``a``, else ``b``."""
        anchor = self.b if self.a is None else self.a
        assert anchor is not None
        return anchor

    @property
    def steps(self) -> range:
        """The frames ``k`` of its steps ``k -> k + 1``, from and to its kept frames."""
        return range(self.first if self.a is None else self.a, self.last + (self.b is not None))


def _runs(n: int, needed: npt.NDArray[np.bool_], steps: dict[int, OdometryEdge]) -> list[_Run]:
    """The runs of frames not ``needed`` that the odometry links to kept frames.

    A run between two kept frames needs every step across it; a run before the first (after
    the last) frame kept needs every step to (from) it. Frames of any other run, such as one
    broken by a gap in the odometry, are marked ``needed``.
    """
    runs: list[_Run] = []
    has_step = np.zeros(n, dtype=bool)
    has_step[list(steps)] = True
    change = np.diff(np.concatenate([[0], (~needed).astype(np.int8), [0]]))
    for first, stop in zip(np.flatnonzero(change == 1), np.flatnonzero(change == -1), strict=True):
        last = int(stop) - 1
        a = int(first) - 1 if first > 0 else None
        b = last + 1 if last + 1 < n else None
        run = _Run(a, b, int(first), last)
        span = run.steps
        if (a is not None or b is not None) and has_step[span.start : span.stop].all():
            runs.append(run)
        else:
            needed[first:stop] = True
    return runs


def reduce_problem(
    problem: Problem, keep: Iterable[int] = (), tie_sigmas: F64 | None = None
) -> Reduction | None:
    """``problem`` without the frames that see no code and that odometry alone places.

    A frame stays a variable when it has a detection, is linked by the motion prior or by
    an odometry edge that skips frames, or is in ``keep``. For a planar problem,
    ``tie_sigmas`` (6,) are those of each frame's tie to the level plane
    (:func:`~qrgraph.graph.build.planar_tie_sigmas`). None when every frame stays.
    """
    n = problem.n_frames
    needed, steps = _needed(problem, keep)
    runs = _runs(n, needed, steps)
    if not runs:
        return None
    kept = np.flatnonzero(needed).astype(np.int64)
    reduced_of = np.full(n, -1, dtype=np.int64)
    reduced_of[kept] = np.arange(kept.size)
    starts, counts, var_of = _layout(runs, n)
    dropped = np.flatnonzero(var_of >= 0)[np.argsort(var_of[var_of >= 0])]  # variable order
    anchor, T_anchor_frame = _from_anchors(runs, steps, n)
    reduction = Reduction(
        problem=problem,
        kept=kept,
        n_frames=n,
        dropped=dropped,
        anchor=anchor[dropped],
        T_anchor_frame=T_anchor_frame[dropped],
        level_starts=starts,
        level_counts=counts,
        steps=_run_steps(runs, steps, var_of),
        composed_edges=sum(run.a is not None and run.b is not None for run in runs),
    )
    between: dict[int, F64] = {}
    plane_ties = None
    if problem.planar and tie_sigmas is not None:
        information = np.diag(np.asarray(tie_sigmas, dtype=np.float64) ** -2.0)
        terms = _plane_terms(reduction, information)
        between, plane_ties = terms.between, terms.ties(reduced_of, kept.size)
    edges = [
        e._replace(i=int(reduced_of[e.i]), j=int(reduced_of[e.j]))
        for e in problem.odometry
        if needed[e.i] and needed[e.j]
    ]
    edges.extend(
        e._replace(i=int(reduced_of[e.i]), j=int(reduced_of[e.j]))
        for e in _composed_edges(reduction, runs, between)
    )
    reduced = replace(
        problem,
        frame_stamps_ns=problem.frame_stamps_ns[kept],
        det_frame=reduced_of[problem.det_frame],
        odometry=tuple(sorted(edges, key=lambda e: (e.i, e.j))),
        T_odom_base=None if problem.T_odom_base is None else problem.T_odom_base[kept],
        plane_ties=plane_ties,
    )
    return replace(reduction, problem=reduced)


def _needed(
    problem: Problem, keep: Iterable[int]
) -> tuple[npt.NDArray[np.bool_], dict[int, OdometryEdge]]:
    """The frames that stay variables whatever the runs, and the steps ``k -> k + 1`` by ``k``.

    Frames with a detection, those the motion prior links, those of an odometry edge that
    skips frames (or repeats a step), and ``keep``.
    """
    needed = np.zeros(problem.n_frames, dtype=bool)
    needed[problem.det_frame] = True
    needed[np.fromiter(keep, dtype=np.int64)] = True
    pairs = motion_pairs(problem)
    needed[pairs] = True
    needed[pairs + 1] = True
    steps: dict[int, OdometryEdge] = {}
    for edge in problem.odometry:
        if edge.j == edge.i + 1 and edge.i not in steps:
            steps[edge.i] = edge
        else:
            needed[[edge.i, edge.j]] = True
    return needed, steps


def _from_anchors(runs: list[_Run], steps: dict[int, OdometryEdge], n: int) -> tuple[I64, F64]:
    """Each dropped frame's anchor (F,) and its odometry from there (F, 4, 4), by frame."""
    anchor = np.full(n, -1, dtype=np.int64)
    T_anchor_frame = np.tile(np.eye(4), (n, 1, 1))
    for run in runs:
        anchor[run.first : run.last + 1] = run.anchor
        T = np.eye(4)
        if run.a is None:  # before the first kept frame: composed back from it
            for k in range(run.last, run.first - 1, -1):
                T = T @ invert_T(steps[k].T_bi_bj)
                T_anchor_frame[k] = T
            continue
        for k in range(run.first, run.last + 1):
            T = T @ steps[k - 1].T_bi_bj
            T_anchor_frame[k] = T
    return anchor, T_anchor_frame


def _layout(runs: list[_Run], n: int) -> tuple[I64, I64, I64]:
    """Levels (starts, counts) and each full frame's variable index (-1 for kept frames).

    Runs are ranked longest first; the variable of the ``k``-th frame of the run ranked
    ``q`` is ``starts[k] + q``.
    """
    lengths = np.array([run.last - run.first + 1 for run in runs], dtype=np.int64)
    rank = np.argsort(-lengths, kind="stable")
    counts = lengths.size - np.cumsum(np.bincount(lengths))[:-1]  # runs longer than k, k >= 0
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    var_of = np.full(n, -1, dtype=np.int64)
    for q, r in enumerate(rank.tolist()):
        run = runs[r]
        var_of[run.first : run.last + 1] = starts[: run.last - run.first + 1] + q
    return starts, counts.astype(np.int64), var_of


def _run_steps(runs: list[_Run], steps: dict[int, OdometryEdge], var_of: I64) -> _Steps:
    """The odometry steps into, across and out of every run (:class:`_Steps`)."""
    ks = [k for run in runs for k in run.steps]
    of = [r for r, run in enumerate(runs) for _ in run.steps]
    i = np.array(ks, dtype=np.int64)
    run = np.array(of, dtype=np.int64)
    edges = [steps[k] for k in ks]
    covariance = np.einsum("sk,kl->skl", np.stack([e.sigmas for e in edges]) ** 2, np.eye(6))
    for row, e in enumerate(edges):
        if e.information is not None:  # an edge composed already
            covariance[row] = _step_covariance(e)
    return _Steps(
        i=i,
        j=i + 1,
        i_var=var_of[i],
        j_var=var_of[i + 1],
        run=run,
        anchor=np.array([r.anchor for r in runs], dtype=np.int64)[run],
        T_bi_bj=np.stack([e.T_bi_bj for e in edges]),
        covariance=covariance,
        information=np.linalg.inv(covariance),
    )


def _plane_terms(r: Reduction, tie_information: F64) -> _PlaneTerms:
    """Each run's steps and ties to the plane marginalized onto its kept ends.

    Linearized along the odometry from the run's anchor, with the level plane through the
    anchor: the steps have no residual there, the ties the odometry's own tilt and height
    off that plane. Ties and steps are relative, so this holds wherever the solve moves the
    run in the plane. Eliminating the dropped frames leaves a quadratic in the ends'
    perturbations ``(d_a, d_b)``, of information ``Q`` and gradient ``g``. The off-diagonal
    block of ``Q`` is ``-Ad(T_a_b^-1)^T K``: a composed edge of information ``K`` (with no
    residual there); what is left on ``a`` and ``b`` are ties to the plane, of information
    vectors ``-g``. A run at an end of the session leaves only a tie on its one kept frame.
    """
    s, dropped = r.steps, r.dropped
    T_d = r.T_anchor_frame  # the odometry from each run's anchor
    held_i, held_j = s.i_var < 0, s.j_var < 0
    T_i, T_j = np.empty((s.i.size, 4, 4)), np.empty((s.i.size, 4, 4))
    T_i[~held_i], T_j[~held_j] = T_d[s.i_var[~held_i]], T_d[s.j_var[~held_j]]
    T_i[held_i] = T_j[held_i] @ invert_many(s.T_bi_bj[held_i])  # the anchor a, or b
    T_j[held_j] = T_i[held_j] @ s.T_bi_bj[held_j]
    tie = (np.eye(4), tie_information)
    diag, off, rhs, (to_i, to_j) = _normal_equations(T_i, T_j, s, T_d, tie)
    columns = np.zeros((dropped.size, 6, 13))  # H_mm^-1 [H_m,a | H_m,b | -g_m]
    np.add.at(columns[:, :, :6], s.j_var[held_i], to_i[held_i])
    np.add.at(columns[:, :, 6:12], s.i_var[held_j], to_j[held_j])
    columns[:, :, 12] = rhs
    X = _solve_tridiagonal(diag, off, columns, r.level_starts, r.level_counts)
    A = se3_adjoint(invert_many(T_j) @ T_i)
    n_runs = int(s.run.max()) + 1
    sa, sb = np.full(n_runs, -1), np.full(n_runs, -1)  # each run's step from a, and to b
    sa[s.run[held_i]] = np.flatnonzero(held_i)
    sb[s.run[held_j]] = np.flatnonzero(held_j)
    terms = _PlaneTerms()
    for a, b in zip(sa.tolist(), sb.tolist(), strict=True):
        Q_aa = Q_ab = Q_bb = np.zeros((6, 6))
        if a >= 0:
            H_am, X_m = to_i[a].T, X[s.j_var[a]]
            Q_aa = A[a].T @ s.information[a] @ A[a] - H_am @ X_m[:, :6]
            Q_ab = -(H_am @ X_m[:, 6:12])
            terms.ends.append(int(s.i[a]))
            terms.vectors.append(-(H_am @ X_m[:, 12]))
        if b >= 0:
            H_bm, X_m = to_j[b].T, X[s.i_var[b]]
            Q_bb = s.information[b] - H_bm @ X_m[:, 6:12]
            terms.ends.append(int(s.j[b]))
            terms.vectors.append(-(H_bm @ X_m[:, 12]))
        if a >= 0 and b >= 0:
            A_ab = se3_adjoint(invert_T(T_j[b]) @ T_i[a])
            K = _clamped(-np.asarray(np.linalg.solve(A_ab.T, Q_ab), dtype=np.float64), EDGE_FLOOR)
            terms.between[int(s.i[a])] = K
            U_b = _clamped(Q_bb - K)
            terms.information.extend([_clamped(Q_aa - A_ab.T @ K @ A_ab), U_b])
            # b lies off the anchor's plane where the odometry ends: its tie is to the plane
            off_plane = se3_log(invert_T(_level(T_j[b : b + 1])[0]) @ T_j[b])
            terms.vectors[-1] = terms.vectors[-1] + U_b @ off_plane
        else:
            terms.information.append(_clamped(Q_aa if a >= 0 else Q_bb))
    return terms


@dataclass(frozen=True, slots=True)
class _PlaneTerms:
    """What :func:`_plane_terms` leaves.

    ``K`` by run (by its ``a``, full index), and per end of a run its kept frame (full
    index) with the tie information (6, 6) and information vector (6,) it takes on.
    """

    between: dict[int, F64] = field(default_factory=dict)
    ends: list[int] = field(default_factory=list)
    information: list[F64] = field(default_factory=list)
    vectors: list[F64] = field(default_factory=list)

    def ties(self, reduced_of: I64, n_kept: int) -> PlaneTies:
        """The reduced problem's ties (:class:`~qrgraph.graph.observations.PlaneTies`)."""
        information, vector = np.zeros((n_kept, 6, 6)), np.zeros((n_kept, 6))
        at = reduced_of[np.array(self.ends, dtype=np.int64)]
        np.add.at(information, at, np.reshape(np.array(self.information), (-1, 6, 6)))
        np.add.at(vector, at, np.reshape(np.array(self.vectors), (-1, 6)))
        return PlaneTies(information=information, information_vector=vector)


def _clamped(M: F64, floor: float = 0.0) -> F64:
    """The symmetric part of ``M`` (6, 6), its eigenvalues at least ``floor`` of the largest."""
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    w = np.maximum(w, floor * max(float(w[-1]), 0.0))
    return np.asarray((V * w) @ V.T, dtype=np.float64)


def _composed_edges(r: Reduction, runs: list[_Run], between: dict[int, F64]) -> list[OdometryEdge]:
    """The edges (full indices) that replace the runs between two kept frames.

    An edge's motion is its steps' product and its noise theirs carried along it (module
    docstring); ``between[a]``, when given, replaces the inverse of that covariance for the
    run from ``a`` (the run's ties to the plane took some of it: :func:`_plane_terms`). Its
    sigmas are the composed covariance's.
    """
    s = r.steps
    T_d = r.T_anchor_frame
    T_j = np.empty((s.i.size, 4, 4))  # each step's end, from its run's anchor
    into = s.j_var >= 0
    T_j[into] = T_d[s.j_var[into]]
    T_j[~into] = T_d[s.i_var[~into]] @ s.T_bi_bj[~into]
    Ad = se3_adjoint(T_j)
    carried = Ad @ s.covariance @ np.swapaxes(Ad, 1, 2)
    first = np.flatnonzero(np.r_[True, s.run[1:] != s.run[:-1]])  # each run's first step
    P = np.add.reduceat(carried, first, axis=0)
    last = np.r_[first[1:], s.run.size] - 1
    edges = []
    for q, run in enumerate(runs):
        if run.a is None or run.b is None:
            continue
        T_a_b = T_j[last[q]]
        Ad_b = se3_adjoint(invert_T(T_a_b))
        covariance = Ad_b @ P[q] @ Ad_b.T
        covariance = 0.5 * (covariance + covariance.T)
        information = between.get(run.a)
        if information is None:
            information = _clamped(np.linalg.inv(covariance))
        sigmas = np.sqrt(np.diag(covariance))
        edges.append(OdometryEdge(run.a, run.b, T_a_b, sigmas, information))
    return edges
