"""``qrgraph.evaluate``: a trajectory or landmark map against a reference, with evo's definitions.

Files (TUM trajectories, map JSON/YAML) and records in memory are both accepted; the result is
the same :class:`~qrgraph.evaluation.evaluate_files.EvaluationResult` the command prints.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from qrgraph.api.records import RefinedTrajectory
from qrgraph.evaluation.evaluate import compare_maps, evaluate_trajectories
from qrgraph.evaluation.evaluate_files import EvaluationResult, check_coverage, evaluate_files
from qrgraph.types import LandmarkMap, Trajectory

if TYPE_CHECKING:
    from qrgraph.evaluation.evaluate import AlignMode, RpeUnit

Evaluated = Path | str | Trajectory | RefinedTrajectory | LandmarkMap
"""What :func:`evaluate` compares: a file, a trajectory or a map."""

_IN_MEMORY = Path("<memory>")


def evaluate(
    estimate: Evaluated,
    reference: Evaluated,
    *,
    align: AlignMode = "none",
    max_diff_s: float = 0.01,
    rpe_delta: float = 1,
    rpe_unit: RpeUnit = "frames",
    align_origin: bool = False,
    allow_partial: bool = False,
) -> EvaluationResult:
    """Compare ``estimate`` with ``reference``: ATE, RPE and heading, or per-landmark errors.

    Two files are read and dispatched on their suffixes (``qrgraph evaluate``); two
    trajectories, or two maps, in memory are compared directly. Map comparisons take
    ``align`` ``"none"`` or ``"se3"``. A trajectory comparison over fewer than half of the
    reference's stamps is refused unless ``allow_partial``
    (:func:`~qrgraph.evaluation.evaluate_files.check_coverage`).
    """
    if isinstance(estimate, str | Path) and isinstance(reference, str | Path):
        return evaluate_files(
            Path(estimate),
            Path(reference),
            align=align,
            max_diff_s=max_diff_s,
            rpe_delta=rpe_delta,
            rpe_unit=rpe_unit,
            align_origin=align_origin,
            allow_partial=allow_partial,
        )
    if isinstance(estimate, LandmarkMap) and isinstance(reference, LandmarkMap):
        comparison = compare_maps(estimate, reference, align="se3" if align == "se3" else "none")
        return EvaluationResult(
            estimate_path=_IN_MEMORY, reference_path=_IN_MEMORY, landmarks=comparison
        )
    ours, theirs = _trajectory(estimate), _trajectory(reference)
    evaluation = evaluate_trajectories(
        ours,
        theirs,
        align=align,
        align_origin=align_origin,
        max_diff_ns=round(max_diff_s * 1e9),
        rpe_delta=rpe_delta,
        rpe_unit=rpe_unit,
    )
    evaluation = check_coverage(evaluation, _IN_MEMORY, _IN_MEMORY, allow_partial=allow_partial)
    return EvaluationResult(
        estimate_path=_IN_MEMORY, reference_path=_IN_MEMORY, trajectory=evaluation
    )


def _trajectory(value: Evaluated) -> Trajectory:
    """``value`` as a trajectory, read from a TUM file when it is a path."""
    from qrgraph.io.tum import read_tum  # noqa: PLC0415

    if isinstance(value, RefinedTrajectory):
        return value.to_trajectory()
    if isinstance(value, Trajectory):
        return value
    if isinstance(value, str | Path):
        return read_tum(Path(value))
    msg = f"cannot compare a {type(value).__name__} with a trajectory"
    raise TypeError(msg)
