"""``qrgraph evaluate`` on files: read, dispatch on the file type, and format the text table.

The math lives in :mod:`qrgraph.evaluation.evaluate`, which never reads files; this module is the
file-level front end. ``.tum`` and ``.txt`` files are TUM trajectories, ``.json``, ``.yaml``
and ``.yml`` files are landmark maps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Final, Literal

from qrgraph.errors import QrgraphError, RecordingError
from qrgraph.evaluation.evaluate import (
    MAP_ALIGN_MODES,
    AlignMode,
    ErrorStats,
    MapComparison,
    RpeUnit,
    TrajectoryEvaluation,
    compare_maps,
    evaluate_trajectories,
)
from qrgraph.io.atomic import atomic_write_bytes
from qrgraph.io.mapfile import load_map
from qrgraph.io.tum import read_tum
from qrgraph.types import LandmarkMap, Trajectory

if TYPE_CHECKING:
    from pathlib import Path

TRAJECTORY_SUFFIXES: Final = frozenset({".tum", ".txt"})
MAP_SUFFIXES: Final = frozenset({".json", ".yaml", ".yml"})
FileKind = Literal["trajectory", "map"]


@dataclass(frozen=True, slots=True, kw_only=True)
class EvaluationResult:
    """What ``qrgraph evaluate`` found: exactly one of ``trajectory`` and ``landmarks`` is set."""

    estimate_path: Path
    reference_path: Path
    trajectory: TrajectoryEvaluation | None = None
    landmarks: MapComparison | None = None

    def __post_init__(self) -> None:
        if (self.trajectory is None) == (self.landmarks is None):
            msg = "an EvaluationResult holds exactly one of trajectory and landmarks"
            raise ValueError(msg)

    @property
    def kind(self) -> FileKind:
        """``"trajectory"`` or ``"map"``."""
        return "trajectory" if self.trajectory is not None else "map"

    def to_json(self, *, arrays: bool = False) -> dict[str, Any]:
        """The result as JSON-ready data (lists, numbers, strings).

        A trajectory's statistics only, unless ``arrays`` (``--json-arrays``): then its
        per-pose and per-pair errors too. A map comparison always lists its landmarks.
        """
        trajectory = self.trajectory
        return {
            "kind": self.kind,
            "estimate": str(self.estimate_path),
            "reference": str(self.reference_path),
            "trajectory": None if trajectory is None else trajectory.to_json(arrays=arrays),
            "landmarks": None if self.landmarks is None else self.landmarks.to_json(),
        }


def file_kind(path: Path) -> FileKind:
    """Whether ``path`` holds a trajectory or a landmark map, from its suffix."""
    suffix = path.suffix.lower()
    if suffix in TRAJECTORY_SUFFIXES:
        return "trajectory"
    if suffix in MAP_SUFFIXES:
        return "map"
    msg = (
        f"cannot tell what {path} holds from its suffix {path.suffix!r}; expected"
        f" {sorted(TRAJECTORY_SUFFIXES)} (TUM trajectory) or {sorted(MAP_SUFFIXES)}"
        " (landmark map)"
    )
    raise QrgraphError(msg)


def evaluate_files(
    estimate: Path,
    reference: Path,
    *,
    align: AlignMode = "none",
    max_diff_s: float = 0.01,
    rpe_delta: float = 1,
    rpe_unit: RpeUnit = "frames",
    align_origin: bool = False,
    allow_partial: bool = False,
) -> EvaluationResult:
    """Compare the trajectory or landmark map in ``estimate`` with the one in ``reference``.

    A trajectory comparison over fewer than :data:`MIN_ASSOCIATED_FRACTION` of the
    reference's stamps raises :class:`~qrgraph.errors.RecordingError` (its figures would
    describe a part of the reference as if it were all of it), unless ``allow_partial``,
    which notes the share instead. Trajectory options (``max_diff_s``, ``rpe_*``,
    ``align_origin``, ``allow_partial``) are ignored for maps,
    which take ``align`` ``"none"`` or ``"se3"``. Raises :class:`~qrgraph.errors.QrgraphError`
    (or a subclass) naming both files when their kinds differ, and for unreadable files or
    impossible comparisons; a missing file raises :class:`FileNotFoundError`.
    """
    kind = file_kind(estimate)
    reference_kind = file_kind(reference)
    if kind != reference_kind:
        msg = (
            f"estimate {estimate} is a {_KIND_TEXT[kind]} but reference {reference} is a"
            f" {_KIND_TEXT[reference_kind]}; compare a trajectory with a trajectory or a map"
            " with a map"
        )
        raise QrgraphError(msg)
    load = load_map if kind == "map" else read_tum
    return compare(
        load(estimate),
        load(reference),
        estimate_path=estimate,
        reference_path=reference,
        align=align,
        max_diff_s=max_diff_s,
        rpe_delta=rpe_delta,
        rpe_unit=rpe_unit,
        align_origin=align_origin,
        allow_partial=allow_partial,
    )


def compare(
    estimate: Trajectory | LandmarkMap,
    reference: Trajectory | LandmarkMap,
    *,
    estimate_path: Path,
    reference_path: Path,
    align: AlignMode = "none",
    max_diff_s: float = 0.01,
    rpe_delta: float = 1,
    rpe_unit: RpeUnit = "frames",
    align_origin: bool = False,
    allow_partial: bool = False,
) -> EvaluationResult:
    """:func:`evaluate_files` on a trajectory or map already read; the paths name them."""
    if isinstance(estimate, LandmarkMap) != isinstance(reference, LandmarkMap):
        msg = (
            f"estimate {estimate_path} and reference {reference_path} are not both"
            " trajectories or both maps; compare a trajectory with a trajectory or a map with"
            " a map"
        )
        raise QrgraphError(msg)
    if isinstance(estimate, LandmarkMap) and isinstance(reference, LandmarkMap):
        if align not in MAP_ALIGN_MODES:
            msg = (
                f"--align {align} applies to trajectories; landmark maps take"
                f" {' or '.join(MAP_ALIGN_MODES)}"
            )
            raise QrgraphError(msg)
        comparison = compare_maps(estimate, reference, align="se3" if align == "se3" else "none")
        return EvaluationResult(
            estimate_path=estimate_path, reference_path=reference_path, landmarks=comparison
        )
    assert isinstance(estimate, Trajectory)
    assert isinstance(reference, Trajectory)
    if not (math.isfinite(max_diff_s) and max_diff_s >= 0):
        msg = f"--max-diff-s must be a finite number >= 0, found {max_diff_s!r}"
        raise QrgraphError(msg)
    evaluation = evaluate_trajectories(
        estimate,
        reference,
        align=align,
        align_origin=align_origin,
        max_diff_ns=round(max_diff_s * 1e9),
        rpe_delta=rpe_delta,
        rpe_unit=rpe_unit,
    )
    evaluation = check_coverage(
        evaluation, estimate_path, reference_path, allow_partial=allow_partial
    )
    return EvaluationResult(
        estimate_path=estimate_path, reference_path=reference_path, trajectory=evaluation
    )


MIN_ASSOCIATED_FRACTION: Final = 0.5
"""Fewer of the reference's stamps associated than this share: refused unless partial."""


def check_coverage(
    evaluation: TrajectoryEvaluation, estimate: Path, reference: Path, *, allow_partial: bool
) -> TrajectoryEvaluation:
    """``evaluation``, refused or noted when it covers less than half of the reference."""
    n_ref, n = evaluation.reference_pose_count, len(evaluation.association)
    if n >= MIN_ASSOCIATED_FRACTION * n_ref:
        return evaluation
    found = (
        f"only {n} of the {n_ref} stamps of the reference {reference} ({n / n_ref:.1%})"
        f" associate with a pose of the estimate {estimate}"
        f" ({evaluation.estimate_pose_count} poses) within"
        f" {evaluation.association.max_diff_ns * 1e-9:g} s"
    )
    if allow_partial:
        note = f"{found}: the figures describe that part of the reference only (--allow-partial)"
        return replace(evaluation, notes=(*evaluation.notes, note))
    msg = (
        f"{found}, fewer than {MIN_ASSOCIATED_FRACTION:.0%}: the figures would describe a part"
        " of the reference as if it were all of it. Check that both are of the same run and"
        " clock (and --max-diff-s), or pass --allow-partial to evaluate over those stamps"
    )
    raise RecordingError(msg)


def write_evaluation_plot(path: Path, result: EvaluationResult) -> None:
    """Write a PNG of ``result`` to ``path`` (atomically).

    Trajectories: the top view (estimate aligned) and the position and heading errors over
    time; maps: the position and size error per landmark.
    """
    from qrgraph.evaluation.report import map_comparison_png, trajectory_evaluation_png  # noqa: PLC0415

    if path.suffix.lower() != ".png":
        msg = f"--plot {path}: expected a .png file name, found suffix {path.suffix!r}"
        raise QrgraphError(msg)
    if result.trajectory is not None:
        png = trajectory_evaluation_png(
            result.trajectory, read_tum(result.estimate_path), read_tum(result.reference_path)
        )
    else:
        assert result.landmarks is not None  # exactly one of the two is set
        png = map_comparison_png(result.landmarks)
    atomic_write_bytes(path, png)


_KIND_TEXT: Final = {"trajectory": "trajectory (TUM)", "map": "landmark map"}

_STAT_HEADER: Final = f"{'':<22}{'n':>6}" + "".join(
    f"{name:>10}" for name in ("rmse", "mean", "median", "std", "max")
)


def _stat_row(label: str, stats: ErrorStats | None, digits: int) -> str:
    if stats is None:
        return f"{label:<22}{0:>6}" + f"{'-':>10}" * 5
    values = (stats.rmse, stats.mean, stats.median, stats.std, stats.max)
    return f"{label:<22}{stats.count:>6}" + "".join(f"{v:>10.{digits}f}" for v in values)


def _optional(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def format_evaluation(result: EvaluationResult) -> str:
    """The text table ``qrgraph evaluate`` prints."""
    lines = [f"estimate:  {result.estimate_path}", f"reference: {result.reference_path}"]
    traj, lms = result.trajectory, result.landmarks
    if traj is not None:
        a = traj.association
        lines.append(
            f"poses: {traj.estimate_pose_count} estimate, {traj.reference_pose_count} reference,"
            f" {len(a)} associated within {a.max_diff_ns * 1e-9:g} s"
        )
        lines.append(f"alignment: {traj.alignment} (scale {traj.S_ref_est.scale:.6f})")
        lines.append(_STAT_HEADER)
        lines.append(_stat_row("ATE (m)", traj.ate_m, 4))
        lines.append(_stat_row("rotation (deg)", traj.rotation_deg, 3))
        if traj.rpe is not None:
            unit = "frames" if traj.rpe.unit == "frames" else "m"
            over = f"RPE {traj.rpe.delta:g} {unit}"
            lines.append(_stat_row(f"{over} (m)", traj.rpe.stats_m, 4))
            lines.append(_stat_row(f"{over} (deg)", traj.rpe.stats_deg, 3))
        lines.append(_stat_row("heading (deg)", traj.heading_deg, 3))
        lines.extend(f"note: {note}" for note in traj.notes)
    elif lms is not None:
        lines.append(f"alignment: {lms.alignment}")
        lines.append(f"{'id':<12}{'position_m':>12}{'orient_deg':>12}{'size_m':>12}")
        lines.extend(
            f"{e.landmark_id:<12}{_optional(e.position_error_m, 4):>12}"
            f"{_optional(e.orientation_error_deg, 3):>12}{_optional(e.size_error_m, 4):>12}"
            for e in lms.landmarks
        )
        lines.append(_STAT_HEADER)
        lines.append(_stat_row("position (m)", lms.position_m, 4))
        lines.append(_stat_row("orientation (deg)", lms.orientation_deg, 3))
        lines.append(_stat_row("|size| (m)", lms.size_m, 4))
        lines.append(f"only in estimate: {' '.join(lms.only_in_estimate) or '-'}")
        lines.append(f"only in reference: {' '.join(lms.only_in_reference) or '-'}")
    return "\n".join(lines) + "\n"
