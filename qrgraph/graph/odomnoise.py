"""The odometry's noise per frame step, estimated from the session where the codes contradict it.

The default noise model is wheel odometry's (:class:`~qrgraph.graph.observations.OdometryNoise`).
A visual-inertial odometry such as a T265 is noisier per step, and held to the wheel model it
drags the frames between codes along its path (TagSLAM's test_22; ``docs/accuracy.md``,
"Refine on real sessions (TagSLAM)"). :func:`with_session_noise` measures how far the
odometry is from a solution where the codes place the frames, in its own sigmas, and where
that is clearly more than its model allows, adds a per-step noise to every edge until it is
about 1, solving again each time.

The residuals are taken between consecutive frames that both see a code, through the chain of
odometry edges between them (:func:`span_residuals`): single steps where the codes are seen
frame after frame, and the whole gap where they are not, so that drift over a long gap counts
as well as the noise of one step. Each component (rotation, translation) is the larger of the
robust RMS over the single steps and over the longer spans (:func:`misfit_of`).

The added noise is a variance per step, the same for every step (``sigma^2 + q^2``): a
camera's odometry errs by about as much each frame whatever the motion, and on test_22 this
shape comes closer to TagSLAM's solution than scaling the wheel model's sigmas (which grow with
the step).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import numpy.typing as npt

from qrgraph.geometry import invert_T
from qrgraph.types import Finding, warning

if TYPE_CHECKING:
    from collections.abc import Callable

    from qrgraph.graph.observations import Problem
    from qrgraph.graph.solve import Solution

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

LOOSEN_FACTOR: Final = 1.5
"""A component whose residuals' robust RMS exceeds this many sigmas has noise added."""
CONTRADICTION_FACTOR: Final = 20.0
"""A component this many sigmas off is a contradiction (two labels with one id, a wrong mount),
not noise: it is left to the fit and misfit checks, which name it (test_22's T265 stays well
below it)."""
CONVERGED_FACTOR: Final = 1.2
"""The iterations stop once every loosened component is within this many sigmas."""
MAX_ITERATIONS: Final = 3
"""Solves at most, each after a new estimate of the added noise."""
MIN_SPANS: Final = 10
"""Fewer spans between frames that see a code leave the noise unestimated."""
_CHI2_1_MEDIAN: Final = 0.455
"""Median of a chi-square with one degree of freedom: ``median(w^2) / 0.455`` is about 1."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Spans:
    """Odometry against a solution between consecutive frames that both see a code.

    ``residuals`` (N, 6), rotation (rad) then translation (m) in the first frame's axes;
    ``variances`` (N, 6), the sum of the edges' variances along the span; ``steps`` (N,), the
    number of edges in the span (1 for consecutive frames).
    """

    residuals: F64
    variances: F64
    steps: I64


def _rotation_log(R: F64) -> F64:
    """The rotation vector (3,) of ``R`` (3, 3)."""
    angle = math.acos(float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
    skew = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    scale = angle / (2.0 * math.sin(angle)) if angle > 1e-9 else 0.5
    return np.asarray(skew * scale, dtype=np.float64)


def span_residuals(problem: Problem, T_map_base: F64) -> Spans:
    """The odometry chained between consecutive seen frames, against ``T_map_base`` (F, 4, 4).

    A span whose chain misses an edge is left out.
    """
    seen = np.zeros(problem.n_frames, dtype=bool)
    seen[problem.det_frame] = True
    by_start = {e.i: e for e in problem.odometry if e.j == e.i + 1}
    frames = np.flatnonzero(seen)
    residuals, variances, steps = [], [], []
    for a, b in zip(frames[:-1].tolist(), frames[1:].tolist(), strict=True):
        chain = [by_start.get(k) for k in range(a, b)]
        if any(e is None for e in chain):
            continue
        T_meas = np.eye(4)
        variance = np.zeros(6)
        for e in chain:
            assert e is not None  # checked above, for mypy
            T_meas = T_meas @ e.T_bi_bj
            variance += e.sigmas**2
        T_rel = invert_T(T_map_base[a]) @ T_map_base[b]
        R_meas_t = T_meas[:3, :3].T
        rotation = _rotation_log(R_meas_t @ T_rel[:3, :3])
        translation = R_meas_t @ (T_rel[:3, 3] - T_meas[:3, 3])
        residuals.append(np.concatenate([rotation, translation]))
        variances.append(variance)
        steps.append(b - a)
    return Spans(
        residuals=np.reshape(np.array(residuals, dtype=np.float64), (-1, 6)),
        variances=np.reshape(np.array(variances, dtype=np.float64), (-1, 6)),
        steps=np.array(steps, dtype=np.int64),
    )


def _robust_rms(squared: F64) -> float:
    """``sqrt(median(w^2) / 0.455)`` of whitened squared residuals; NaN when there are none."""
    if not squared.size:
        return math.nan
    return math.sqrt(float(np.median(squared)) / _CHI2_1_MEDIAN)


def misfit_of(spans: Spans, added_variance: F64) -> F64:
    """Robust RMS (2,) of the rotation and translation residuals, in sigmas.

    The edges' variances are increased by ``added_variance`` (2,) per step (rotation,
    translation). Each component is the larger of the robust RMS over the single steps and
    over the longer spans (pooled over the three axes: per axis, one long gap alone can set
    the translation's); a kind with no span does not count.
    """
    out = np.zeros(2)
    single = spans.steps == 1
    for c in range(2):
        axes = slice(3 * c, 3 * c + 3)
        variance = spans.variances[:, axes] + spans.steps[:, None] * added_variance[c]
        squared = spans.residuals[:, axes] ** 2 / variance
        values = [_robust_rms(squared[single].ravel()), _robust_rms(squared[~single].ravel())]
        finite = [v for v in values if math.isfinite(v)]
        out[c] = max(finite) if finite else math.nan
    return out


def _added_variance(spans: Spans, c: int) -> float:
    """The per-step variance to add to component ``c`` for its misfit to be 1 (0 if <= 1)."""

    def misfit(q2: float) -> float:
        added = np.zeros(2)
        added[c] = q2
        return float(misfit_of(spans, added)[c])

    if not misfit(0.0) > 1.0:
        return 0.0
    lo, hi = 0.0, float(np.max(spans.residuals[:, 3 * c : 3 * c + 3] ** 2)) + 1e-12
    for _ in range(60):  # bisection on the variance: the misfit decreases with it
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if misfit(mid) > 1.0 else (lo, mid)
    return hi


def with_added_noise(problem: Problem, added_variance: F64) -> Problem:
    """``problem`` with ``added_variance`` (2,: rotation, translation) added to every edge."""
    add = np.repeat(added_variance, 3)
    edges = tuple(e._replace(sigmas=np.sqrt(e.sigmas**2 + add)) for e in problem.odometry)
    return replace(problem, odometry=edges)


@dataclass(frozen=True, slots=True, kw_only=True)
class OdometryNoiseEstimate:
    """What the session says about the odometry's noise, and what was done with it.

    ``misfit_before`` and ``misfit_after`` (2,): robust RMS of the rotation and translation
    residuals in sigmas (:func:`misfit_of`), under the given model and the final one.
    ``added_sigma`` (2,): the per-step sigma added (rad, m; 0 where not loosened);
    ``rotation_scale`` and ``translation_scale``: the median factor by which that widened the
    edges' sigmas. ``by`` is ``session`` when estimated, ``flag`` when the user's
    ``--odom-sigma-*`` held the model (nothing added).
    """

    misfit_before: F64
    misfit_after: F64
    added_sigma: F64
    rotation_scale: float
    translation_scale: float
    iterations: int
    spans: int
    longest_span: int
    by: str

    @property
    def loosened(self) -> bool:
        """Whether noise was added to any component."""
        return bool(np.any(self.added_sigma > 0.0))

    def to_json(self) -> dict[str, Any]:
        """The summary's ``odometry_noise`` entry."""
        return {
            "by": self.by,
            "loosened": self.loosened,
            "rotation_scale": self.rotation_scale,
            "translation_scale": self.translation_scale,
            "added_rotation_sigma_rad": float(self.added_sigma[0]),
            "added_translation_sigma_m": float(self.added_sigma[1]),
            "misfit_before_sigmas": {
                "rotation": float(self.misfit_before[0]),
                "translation": float(self.misfit_before[1]),
            },
            "misfit_after_sigmas": {
                "rotation": float(self.misfit_after[0]),
                "translation": float(self.misfit_after[1]),
            },
            "iterations": self.iterations,
            "spans": self.spans,
            "longest_span_steps": self.longest_span,
        }

    def finding(self) -> Finding | None:
        """What was estimated, or None when nothing was loosened."""
        if not self.loosened:
            return None
        before, after = self.misfit_before, self.misfit_after
        return warning(
            "odometry_noise_estimated",
            f"the odometry disagreed with the codes by {before[0]:.1f} sigmas in"
            f" rotation and {before[1]:.1f} in translation (robust RMS over {self.spans} spans"
            f" between frames that see a code, the longest {self.longest_span} steps): its"
            " noise per step was estimated from the session, adding"
            f" {1e3 * self.added_sigma[0]:.1f} mrad and {1e3 * self.added_sigma[1]:.1f} mm"
            f" (sigmas x{self.rotation_scale:.1f} in rotation, x{self.translation_scale:.1f} in"
            f" translation, median), now {after[0]:.1f} and {after[1]:.1f} sigmas off after"
            f" {self.iterations} solves; give --odom-sigma-m and --odom-sigma-rad to set it",
            rotation_scale=self.rotation_scale,
            translation_scale=self.translation_scale,
        )


def _scales(before: Problem, after: Problem) -> tuple[float, float]:
    ratio = np.array(
        [b.sigmas / a.sigmas for a, b in zip(before.odometry, after.odometry, strict=True)]
    )
    return float(np.median(ratio[:, :3])), float(np.median(ratio[:, 3:]))


def with_session_noise(
    problem: Problem,
    solution: Solution,
    resolve: Callable[[Problem, Solution], Solution],
    *,
    estimate: bool = True,
) -> tuple[Problem, Solution, OdometryNoiseEstimate | None]:
    """``problem`` and ``solution`` with the odometry's noise loosened where the codes say so.

    ``resolve(problem, solution)`` solves ``problem`` from ``solution``. A component (rotation,
    translation) whose misfit exceeds :data:`LOOSEN_FACTOR` (and not
    :data:`CONTRADICTION_FACTOR`) gets the per-step variance that
    brings it to 1, estimated again after each solve (at most :data:`MAX_ITERATIONS`) until
    every loosened component is within :data:`CONVERGED_FACTOR`; the others keep their model,
    and no sigma is ever tightened. With ``estimate`` False (the user gave the noise), only
    the misfit is measured. None without odometry or with fewer than :data:`MIN_SPANS` spans.
    """
    if not problem.odometry:
        return problem, solution, None
    spans = span_residuals(problem, solution.T_map_base)
    if spans.steps.size < MIN_SPANS:
        return problem, solution, None
    before = misfit_of(spans, np.zeros(2))
    loosen = (np.nan_to_num(before) > LOOSEN_FACTOR) & (before <= CONTRADICTION_FACTOR)
    given = problem
    added = np.zeros(2)
    after = before
    iterations = 0
    if estimate and loosen.any():
        for _ in range(MAX_ITERATIONS):
            new = np.array([_added_variance(spans, c) if loosen[c] else 0.0 for c in range(2)])
            added = np.maximum(added, new)
            problem = with_added_noise(given, added)
            solution = resolve(problem, solution)
            iterations += 1
            spans = span_residuals(given, solution.T_map_base)
            after = misfit_of(spans, added)
            if np.all(np.nan_to_num(after[loosen]) <= CONVERGED_FACTOR):
                break
    rotation_scale, translation_scale = _scales(given, problem)
    estimate_ = OdometryNoiseEstimate(
        misfit_before=before,
        misfit_after=after,
        added_sigma=np.sqrt(added),
        rotation_scale=rotation_scale,
        translation_scale=translation_scale,
        iterations=iterations,
        spans=int(spans.steps.size),
        longest_span=int(np.max(spans.steps)),
        by="session" if estimate else "flag",
    )
    return problem, solution, estimate_
