"""``qrgraph.audit``: refine a recording, then audit the deployment it shows, in memory.

The chain: open the recording and detect once; refine on those detections; re-solve each
labelled landmark without its payload/map prior
(:func:`~qrgraph.evaluation.audit.landmark_evidence`), so that the images' own view of it can
be compared with what its label says; compare the online pose streams; and sum it up in a
verdict. :meth:`AuditResult.write` writes refine's
files, ``audit.json`` and the audit's ``report.html``.

Why leave-one-out: refine's priors pull every landmark toward its printed position (with a
robust loss), so the refined landmark of a moved label sits between the two; the
leave-one-out estimate is placed by the other landmarks and odometry alone.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from qrgraph.api.records import OutputOptions, RefineOptions
from qrgraph.api.refine import refine_opened
from qrgraph.api.session import SessionInputs, open_session
from qrgraph.errors import OutputError
from qrgraph.evaluation.health import AuditSettings
from qrgraph.graph.observability import LANDMARK_IN_TWO_PLACES
from qrgraph.types import of_kind

if TYPE_CHECKING:
    from collections.abc import Sequence

    from qrgraph.api.refine import DetectionSource, RefineResult
    from qrgraph.evaluation.health import CornerResiduals, OnlineComparison
    from qrgraph.types import LandmarkMap

AUDIT_OUTPUTS: Final = ("audit.json", "report.html")


@dataclass(frozen=True, slots=True, kw_only=True)
class AuditOptions:
    """Refine's options, the audit's thresholds, and the leave-one-out budget.

    Landmarks are re-solved without their prior when there are at most ``leave_one_out_max``
    of them; beyond that only the suspicious ones are
    (:func:`~qrgraph.evaluation.audit.landmark_evidence`).
    """

    refine: RefineOptions = field(default_factory=RefineOptions)
    settings: AuditSettings = field(default_factory=AuditSettings)
    leave_one_out_max: int = 60


@dataclass(frozen=True, slots=True, kw_only=True)
class AuditResult:
    """The refine result, the audit document (``audit.json``) and what the report draws."""

    refine: RefineResult
    document: dict[str, Any]
    residuals: CornerResiduals
    online: tuple[OnlineComparison, ...]

    def write(self, out_dir: Path | str, outputs: OutputOptions | None = None) -> tuple[Path, ...]:
        """Write refine's files, ``audit.json`` and the audit's ``report.html``, as one set.

        They are rendered in a staging folder and renamed into ``out_dir`` together,
        ``summary.json`` last (:func:`~qrgraph.io.atomic.staged_outputs`).
        """
        from qrgraph.api.outputs import REFINE_OUTPUTS, check_outputs, render_refine  # noqa: PLC0415
        from qrgraph.evaluation.report import write_report  # noqa: PLC0415
        from qrgraph.io.atomic import atomic_write_text, staged_outputs  # noqa: PLC0415

        out_dir = Path(out_dir)
        outputs = outputs or OutputOptions()
        names = tuple(dict.fromkeys((*AUDIT_OUTPUTS, *REFINE_OUTPUTS)))
        check_outputs(out_dir, names, force=outputs.force)
        try:
            text = json.dumps(self.document, indent=1, allow_nan=False)
        except ValueError as err:
            msg = f"cannot write the audit to {out_dir}: {err}"
            raise OutputError(msg) from err
        html = write_report(
            self.document,
            self.refine.trajectory.to_trajectory(),
            list(self.online),
            self.residuals,
        )
        with staged_outputs(out_dir, names, last="summary.json") as staging:
            # the audit's report.html, a superset, takes the place of refine's
            written = render_refine(self.refine, staging, replace(outputs, report=False))
            atomic_write_text(staging / "audit.json", text + "\n")
            atomic_write_text(staging / "report.html", html)
        return tuple(out_dir / n for n in (*written, "audit.json", "report.html"))


def audit(
    recording: Path | str | SessionInputs,
    *,
    map: Path | str | LandmarkMap | None = None,  # noqa: A002 - the library's word for it
    options: AuditOptions | None = None,
    detections: DetectionSource | None = None,
    cache_dir: Path | None = None,
    workers: int = 1,
    command_line: Sequence[str] | None = None,
) -> AuditResult:
    """Refine ``recording`` and audit it; nothing is written until :meth:`AuditResult.write`.

    ``workers`` as for :func:`~qrgraph.api.refine.refine`.

    ``command_line`` is the CLI's argv for the provenance that ``summary.json`` and
    ``audit.json`` share (None from the library).
    """
    from qrgraph.evaluation.audit import (  # noqa: PLC0415
        calibration_by_camera,
        landmark_evidence,
        online_comparisons,
        residual_stats,
        verdict,
    )
    from qrgraph.evaluation.health import (  # noqa: PLC0415
        coverage_gaps,
        landmark_health,
        odometry_jumps,
        solution_residuals,
    )
    from qrgraph.graph.build import GraphSettings  # noqa: PLC0415
    from qrgraph.graph.solve import SolveSettings  # noqa: PLC0415
    from qrgraph.io.mapfile import load_run_map, map_name  # noqa: PLC0415
    from qrgraph.io.timing import check_timing  # noqa: PLC0415

    options = options or AuditOptions()
    settings = options.settings
    if isinstance(recording, SessionInputs):
        inputs = recording
    else:
        inputs = SessionInputs(recording_path=Path(recording))
    source = Path(map) if isinstance(map, str) else map
    landmark_map = load_run_map(source)
    opened = open_session(inputs)
    recording_, layout, _ = opened
    found = None if detections is None else list(detections(recording_, layout))
    result = refine_opened(
        *opened,
        options.refine,
        landmark_map=landmark_map,
        map_name=map_name(source),
        detections=found,
        cache_dir=cache_dir,
        workers=workers,
        command_line=command_line,
    )
    # Labels are checked against the payloads as stated, which refine's second pass may have
    # set aside (a moved label's).
    problem = result.estimate.stated_problem or result.problem
    session, solution, summary = result.session, result.solution, result.summary
    solve_settings = SolveSettings(  # the leave-one-out solves need the landmarks' sigmas only
        graph=GraphSettings(loss=options.refine.loss),  # type: ignore[arg-type]
        frame_sigmas=False,
    )
    evidence, moved = landmark_evidence(
        problem,
        solution,
        solve_settings,
        settings,
        landmark_map,
        leave_one_out_max=options.leave_one_out_max,
    )
    health = [landmark_health(e, settings) for e in evidence]
    refined = result.trajectory.to_trajectory()
    start_ns = result.problem.session_start_ns  # the origin of the messages' and plots' times
    online, online_notes, online_unreadable = online_comparisons(
        recording_, layout, refined, session.odometry, settings, start_ns=start_ns
    )
    residuals = solution_residuals(problem, solution)
    positions_at = {
        int(t): solution.T_map_base[i][:3, 3] for i, t in enumerate(solution.frame_stamps_ns)
    }
    seen = solution.frame_stamps_ns[np.unique(problem.det_frame)]  # frames with a code
    coverage = coverage_gaps(
        session.all_camera_stamps() or solution.frame_stamps_ns,
        seen,
        min_gap_s=settings.coverage_gap_s,
        positions_at=positions_at,
    )
    damage = recording_.damage
    document: dict[str, Any] = {
        "recording": str(inputs.recording_path),
        "session_start_ns": start_ns,
        "frame": summary.frame,
        "settings": {k: getattr(settings, k) for k in settings.__dataclass_fields__},
        "moved_labels": moved,
        "online": [o.to_json() for o in online],
        "online_notes": online_notes,
        "online_unreadable": online_unreadable,
        "landmarks": [h.to_json() for h in health],
        "coverage": coverage,
        "data_problems": {
            "damage": damage.to_json(),
            "damage_summary": damage.summary(),
            "timing": check_timing(recording_, layout, start_ns=start_ns).to_json(),
            "detection": session.detection or {},
            "rejected_payloads": list(summary.rejected_payloads),
            "rejected_detections": list(summary.rejected_detections),
            "odometry_jumps": []
            if session.odometry is None
            else odometry_jumps(session.odometry, max_speed_m_s=settings.odometry_jump_m_s),
            "calibration": calibration_by_camera(residuals, sorted(problem.cameras)),
            "odometry_calibration": summary.odometry_calibration,
            "odometry_misfit": summary.odometry_misfit,
            "findings": [f.to_json() for f in summary.findings],
        },
        "residuals": residual_stats(residuals),
        "refine": {"counts": summary.counts, "solver": summary.to_json()["solver"]},
        "labels_in_two_places": [
            f.message for f in of_kind(solution.findings, LANDMARK_IN_TWO_PLACES)
        ],
        "calibration": list(summary.calibration),
        "time_offset": list(summary.time_offset),
    }
    document["verdict"] = verdict(document)
    document["provenance"] = None if summary.provenance is None else summary.provenance.to_json()
    return AuditResult(refine=result, document=document, residuals=residuals, online=tuple(online))
