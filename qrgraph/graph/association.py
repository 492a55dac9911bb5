"""Which odometry message goes with which camera frame: by stamp, or one message per frame.

``interpolate`` takes the odometry at each frame's stamp; ``paired`` takes message k for
camera frame k, as an approximate-time synchronizer upstream pairs them (TagSLAM's
``use_approximate_sync``) when the odometry's own stamps are not the frames'. Paired is
possible only with one message per camera frame. :func:`choose_association` picks one when
the user did not: paired when the messages' intervals follow the frames' (a synchronizer
publishes one message per frame, so the gaps between messages repeat the gaps between
frames, which a free-running odometry's do not) and its solved fit is not clearly worse,
else the one whose solved fit is clearly better, else interpolate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Final

import numpy as np
import numpy.typing as npt

from qrgraph.types import Finding, info

if TYPE_CHECKING:
    from qrgraph.graph.observations import Problem
    from qrgraph.graph.solve import SolveSettings

INTERVAL_AGREEMENT: Final = 0.5
"""Correlation of the messages' and frames' intervals above which they are synchronized."""
NOT_WORSE: Final = 1.1
"""Paired, synchronized, is taken unless its cost per residual exceeds this times interpolate's."""
CLEARLY_BETTER: Final = 0.8
"""Otherwise one is taken when its cost per residual is below this times the other's."""


@dataclass(frozen=True, slots=True, kw_only=True)
class AssociationChoice:
    """The association used, how it was chosen (``auto`` or ``flag``) and the evidence."""

    chosen: str
    by: str
    interval_correlation: float | None = None
    costs: dict[str, float] | None = None
    reason: str = ""
    paired_possible: bool = False
    """Whether the odometry has one message per camera frame, so that paired could be used."""

    def to_json(self) -> dict[str, object]:
        """The summary's ``odometry_association`` entry."""
        return {
            "chosen": self.chosen,
            "by": self.by,
            "interval_correlation": self.interval_correlation,
            "costs": self.costs,
            "reason": self.reason,
            "paired_possible": self.paired_possible,
        }

    def finding(self, topic: str | None) -> Finding:
        """The information finding of an automatic choice."""
        return info(
            "odometry_association",
            f"odometry {topic}: associated {self.chosen} (automatic: {self.reason}; give"
            " --odom-association interpolate or paired to choose)",
            str(topic),
            chosen=self.chosen,
            by=self.by,
        )


def interval_correlation(
    message_stamps_ns: npt.ArrayLike, frame_stamps_ns: npt.ArrayLike
) -> float | None:
    """Correlation of consecutive intervals of messages and frames (same count), or None."""
    a = np.diff(np.sort(np.asarray(message_stamps_ns, dtype=np.float64)))
    b = np.diff(np.sort(np.asarray(frame_stamps_ns, dtype=np.float64)))
    if a.size != b.size or a.size < 3 or np.std(a) == 0 or np.std(b) == 0:
        return None
    return float(np.corrcoef(a, b)[0, 1])


def fit_cost(problem: Problem, settings: SolveSettings) -> float:
    """The solved error per residual of ``problem`` (cheap: no marginals, no rejection)."""
    from qrgraph.graph.solve import solve  # noqa: PLC0415

    cheap = replace(settings, marginals=False, reject_px=math.inf)
    solution = solve(problem, cheap)
    dims = 8 * int(np.sum(solution.observations)) + 6 * len(problem.odometry)
    return float(solution.final_error) / max(dims, 1)


def choose_association(
    interpolated: Problem,
    paired: Problem,
    settings: SolveSettings,
    correlation: float | None,
) -> AssociationChoice:
    """Interpolate or paired, from the intervals' ``correlation`` and both problems' fits."""
    costs = {
        "interpolate": fit_cost(interpolated, settings),
        "paired": fit_cost(paired, settings),
    }
    ratio = costs["paired"] / max(costs["interpolate"], 1e-300)
    synchronized = correlation is not None and correlation >= INTERVAL_AGREEMENT
    if synchronized and ratio <= NOT_WORSE:
        chosen = "paired"
        reason = (
            f"one message per camera frame whose intervals follow the frames' (correlation"
            f" {correlation:.2f}), and paired fits about as well or better (cost per residual"
            f" {ratio:.2f} times interpolate's, within {NOT_WORSE:g})"
        )
    elif ratio < CLEARLY_BETTER or 1.0 / ratio < CLEARLY_BETTER:
        chosen = "paired" if ratio < 1.0 else "interpolate"
        reason = f"one message per camera frame; paired's cost is {ratio:.2f} times interpolate's"
    else:
        chosen = "interpolate"
        reason = (
            "one message per camera frame, but neither association fits clearly better"
            f" (paired's cost {ratio:.2f} times interpolate's) and the intervals do not show"
            " a synchronizer"
        )
    return AssociationChoice(
        chosen=chosen, by="auto", interval_correlation=correlation, costs=costs, reason=reason
    )
