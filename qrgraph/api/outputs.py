"""A refined session's files: the trajectory, the map, the summary, refined.mcap and the report.

Every file is rendered before the first is written, each is written atomically, and
``summary.json`` is written last: a folder with a ``summary.json`` holds a complete set.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any, Final

from qrgraph.errors import OutputError
from qrgraph.geometry import BASE_FRAME, MAP_FRAME
from qrgraph.io.atomic import atomic_write_text, make_output_dir

if TYPE_CHECKING:
    from collections.abc import Sequence
    from pathlib import Path

    from qrgraph.api.records import OutputOptions
    from qrgraph.api.refine import RefineResult

REFINE_OUTPUTS: Final = (
    "trajectory.tum",
    "landmarks.json",
    "summary.json",
    "refined.mcap",
    "report.html",
)
"""The files of ``qrgraph refine``; ``summary.json`` is written last."""


def check_outputs(out_dir: Path, names: Sequence[str], *, force: bool) -> None:
    """Refuse to overwrite existing outputs unless ``force``; create ``out_dir``."""
    existing = [name for name in names if (out_dir / name).exists()]
    if existing and not force:
        msg = f"{out_dir} already holds {existing}; pass --force to overwrite them"
        raise OutputError(msg)
    make_output_dir(out_dir)


def _json_text(document: object, out_dir: Path) -> str:
    try:
        return json.dumps(document, indent=1, allow_nan=False) + "\n"
    except ValueError as err:
        msg = f"cannot write results to {out_dir}: {err}"
        raise OutputError(msg) from err


def write_refine(result: RefineResult, out_dir: Path, outputs: OutputOptions) -> tuple[Path, ...]:
    """Write ``result``'s files into ``out_dir``; returns their paths, ``summary.json`` last.

    ``outputs.mcap`` and ``outputs.report`` false leave out the recording and the report. A
    stale ``summary.json`` is removed before the other files are replaced.
    """
    from qrgraph.io.tum import write_tum  # noqa: PLC0415

    check_outputs(out_dir, REFINE_OUTPUTS, force=outputs.force)
    landmarks = [lm.to_json() for lm in result.landmarks]
    summary = result.summary.to_json()
    texts = {
        "landmarks.json": _json_text({"frame": MAP_FRAME, "landmarks": landmarks}, out_dir),
        "summary.json": _json_text(summary, out_dir),
    }
    html = _report(result, summary, landmarks) if outputs.report else None
    (out_dir / "summary.json").unlink(missing_ok=True)
    written = [out_dir / "trajectory.tum", out_dir / "landmarks.json"]
    write_tum(written[0], result.trajectory.to_trajectory())
    atomic_write_text(written[1], texts["landmarks.json"])
    if outputs.mcap:
        written.append(_write_mcap(result, out_dir / "refined.mcap"))
    if html is not None:
        atomic_write_text(out_dir / "report.html", html)
        written.append(out_dir / "report.html")
    atomic_write_text(out_dir / "summary.json", texts["summary.json"])
    written.append(out_dir / "summary.json")
    return tuple(written)


def _report(result: RefineResult, summary: dict[str, Any], landmarks: list[dict[str, Any]]) -> str:
    from qrgraph.evaluation.health import solution_residuals  # noqa: PLC0415
    from qrgraph.evaluation.report import refine_report  # noqa: PLC0415

    problem, solution = result.problem, result.solution
    residuals = solution_residuals(problem, solution)
    return refine_report(problem, solution, summary, landmarks, residuals)


def _write_mcap(result: RefineResult, path: Path) -> Path:
    from qrgraph.io.writer import RecordingWriter  # noqa: PLC0415

    solution = result.solution
    with RecordingWriter(path, force=True) as writer:
        for stamp, T in zip(solution.frame_stamps_ns.tolist(), solution.T_map_base, strict=True):
            writer.write_pose("/qrgraph/pose", stamp, MAP_FRAME, T)
            writer.write_tf(stamp, [(MAP_FRAME, BASE_FRAME, T)])
        writer.write_landmark_markers(
            "/qrgraph/landmarks",
            int(solution.frame_stamps_ns[0]),
            MAP_FRAME,
            [(lm.landmark_id, lm.T_map_landmark, lm.size_m) for lm in result.landmarks],
        )
    return path
