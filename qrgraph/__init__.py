"""qrgraph: offline batch estimation from QR-code landmarks in ROS 2 recordings.

The library works in memory, and every command of the CLI is a thin layer over it::

    import qrgraph

    result = qrgraph.refine("session.mcap", map="site.json")  # writes nothing
    result.trajectory.T_map_base      # (N, 4, 4), at result.trajectory.stamps_ns
    result.landmarks                  # poses, sizes, sigmas and flags
    result.findings                   # typed findings: kind, severity, subject, message
    result.write("out/")              # the files of `qrgraph refine --out out/`

``qrgraph.audit``, ``qrgraph.detect`` and ``qrgraph.evaluate`` take the same shape. The names
are imported when first used, so that ``import qrgraph`` stays light.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

if TYPE_CHECKING:
    from qrgraph.api.audit import AuditOptions, AuditResult, audit
    from qrgraph.api.detect import DetectResult, detect
    from qrgraph.api.evaluate import evaluate
    from qrgraph.api.records import (
        LandmarkEstimate,
        OutputOptions,
        Provenance,
        RefinedTrajectory,
        RefineOptions,
        RefineSummary,
    )
    from qrgraph.api.refine import RefineResult, refine
    from qrgraph.api.session import SessionInputs
    from qrgraph.api.survey import SurveyResult, survey
    from qrgraph.errors import QrgraphError
    from qrgraph.evaluation.evaluate_files import EvaluationResult
    from qrgraph.types import Finding, LandmarkMap, MapLandmark, Trajectory

_EXPORTS = {
    "AuditOptions": "qrgraph.api.audit",
    "AuditResult": "qrgraph.api.audit",
    "audit": "qrgraph.api.audit",
    "DetectResult": "qrgraph.api.detect",
    "detect": "qrgraph.api.detect",
    "evaluate": "qrgraph.api.evaluate",
    "EvaluationResult": "qrgraph.evaluation.evaluate_files",
    "LandmarkEstimate": "qrgraph.api.records",
    "OutputOptions": "qrgraph.api.records",
    "Provenance": "qrgraph.api.records",
    "RefinedTrajectory": "qrgraph.api.records",
    "RefineOptions": "qrgraph.api.records",
    "RefineSummary": "qrgraph.api.records",
    "RefineResult": "qrgraph.api.refine",
    "refine": "qrgraph.api.refine",
    "SessionInputs": "qrgraph.api.session",
    "SurveyResult": "qrgraph.api.survey",
    "survey": "qrgraph.api.survey",
    "QrgraphError": "qrgraph.errors",
    "Finding": "qrgraph.types",
    "LandmarkMap": "qrgraph.types",
    "MapLandmark": "qrgraph.types",
    "Trajectory": "qrgraph.types",
}

__all__ = [
    "AuditOptions",
    "AuditResult",
    "DetectResult",
    "EvaluationResult",
    "Finding",
    "LandmarkEstimate",
    "LandmarkMap",
    "MapLandmark",
    "OutputOptions",
    "Provenance",
    "QrgraphError",
    "RefineOptions",
    "RefineResult",
    "RefineSummary",
    "RefinedTrajectory",
    "SessionInputs",
    "SurveyResult",
    "Trajectory",
    "__version__",
    "audit",
    "detect",
    "evaluate",
    "refine",
    "survey",
]


def __getattr__(name: str) -> Any:  # noqa: ANN401 - whatever the export is
    """Import an exported name from its module when it is first used (PEP 562)."""
    module = _EXPORTS.get(name)
    if module is None:
        msg = f"module 'qrgraph' has no attribute {name!r}"
        raise AttributeError(msg)
    import importlib  # noqa: PLC0415

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
