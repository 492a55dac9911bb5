"""``qrgraph.evaluate``: a trajectory or landmark map against a reference, with evo's definitions.

Files (TUM trajectories, map JSON/YAML) and records in memory are both accepted; the result is
the same :class:`~qrgraph.evaluation.evaluate_files.EvaluationResult` the command prints.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from qrgraph.api.records import RefinedTrajectory
from qrgraph.evaluation.evaluate_files import EvaluationResult, compare, evaluate_files, file_kind
from qrgraph.io.mapfile import load_map
from qrgraph.io.tum import read_tum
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
    reference's stamps is refused unless ``allow_partial``; the checks are the command's
    (:func:`~qrgraph.evaluation.evaluate_files.compare`).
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
    return compare(
        _record(estimate),
        _record(reference),
        estimate_path=_name(estimate),
        reference_path=_name(reference),
        align=align,
        max_diff_s=max_diff_s,
        rpe_delta=rpe_delta,
        rpe_unit=rpe_unit,
        align_origin=align_origin,
        allow_partial=allow_partial,
    )


def _name(value: Evaluated) -> Path:
    return Path(value) if isinstance(value, str | Path) else _IN_MEMORY


def _record(value: Evaluated) -> Trajectory | LandmarkMap:
    """``value`` as a trajectory or map, read by its suffix when it is a path."""
    if isinstance(value, RefinedTrajectory):
        return value.to_trajectory()
    if isinstance(value, Trajectory | LandmarkMap):
        return value
    path = Path(value)
    return load_map(path) if file_kind(path) == "map" else read_tum(path)
