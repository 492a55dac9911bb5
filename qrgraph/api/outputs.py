"""A refined session's files: the trajectory, the map, the summary, refined.mcap and the report.

The files are rendered in a staging folder inside the output folder, then renamed into it
together, stale ones removed first and ``summary.json`` last: a folder with a
``summary.json`` holds one run's complete set.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import numpy.typing as npt

from qrgraph.errors import OutputError
from qrgraph.geometry import MAP_FRAME, invert_T
from qrgraph.io.atomic import atomic_write_text, make_output_dir, staged_outputs

if TYPE_CHECKING:
    from collections.abc import Sequence
    from pathlib import Path

    from qrgraph.api.records import OutputOptions
    from qrgraph.api.refine import RefineResult
    from qrgraph.graph.solve import Solution
    from qrgraph.types import Trajectory

F64 = npt.NDArray[np.float64]

POSE_TOPIC: Final = "/qrgraph/pose"
"""``geometry_msgs/msg/PoseWithCovarianceStamped``: ``base_link`` in ``map`` at every frame."""
PATH_TOPIC: Final = "/qrgraph/path"
"""``nav_msgs/msg/Path``: the whole refined trajectory, stamped at its last frame."""
LANDMARKS_TOPIC: Final = "/qrgraph/landmarks"
"""``visualization_msgs/msg/MarkerArray``: the refined landmarks."""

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
    """Write ``result``'s files into ``out_dir`` as one set; returns their paths, summary last.

    ``outputs.mcap`` and ``outputs.report`` false leave out the recording and the report. The
    files are rendered in a staging folder and renamed into ``out_dir`` together
    (:func:`~qrgraph.io.atomic.staged_outputs`): a folder with a ``summary.json`` holds one
    run's complete set.
    """
    check_outputs(out_dir, REFINE_OUTPUTS, force=outputs.force)
    with staged_outputs(out_dir, REFINE_OUTPUTS, last="summary.json") as staging:
        names = render_refine(result, staging, outputs)
    return tuple(out_dir / name for name in names)


def render_refine(result: RefineResult, folder: Path, outputs: OutputOptions) -> list[str]:
    """Write ``result``'s files into ``folder`` (a staging folder); their names, summary last.

    Every text is rendered before the first file is written.
    """
    from qrgraph.io.tum import write_tum  # noqa: PLC0415

    landmarks = [lm.to_json() for lm in result.landmarks]
    summary = result.summary.to_json()
    texts = {
        "landmarks.json": _json_text({"frame": MAP_FRAME, "landmarks": landmarks}, folder.parent),
        "summary.json": _json_text(summary, folder.parent),
    }
    html = _report(result, summary, landmarks) if outputs.report else None
    written = ["trajectory.tum", "landmarks.json"]
    write_tum(folder / "trajectory.tum", result.trajectory.to_trajectory())
    atomic_write_text(folder / "landmarks.json", texts["landmarks.json"])
    if outputs.mcap:
        _write_mcap(result, folder / "refined.mcap")
        written.append("refined.mcap")
    if html is not None:
        atomic_write_text(folder / "report.html", html)
        written.append("report.html")
    atomic_write_text(folder / "summary.json", texts["summary.json"])
    written.append("summary.json")
    return written


def _report(result: RefineResult, summary: dict[str, Any], landmarks: list[dict[str, Any]]) -> str:
    from qrgraph.evaluation.health import solution_residuals  # noqa: PLC0415
    from qrgraph.evaluation.report import refine_report  # noqa: PLC0415

    problem, solution = result.problem, result.solution
    residuals = solution_residuals(problem, solution)
    return refine_report(problem, solution, summary, landmarks, residuals)


def map_tf(
    T_map_base: F64, stamps_ns: npt.NDArray[np.int64], odometry: Trajectory | None, base: str
) -> tuple[str, str, F64]:
    """The ``/tf`` edge refined.mcap publishes at each frame: ``(parent, child, T (N, 4, 4))``.

    With odometry, ``map -> odom`` (the odometry's frame): ``T_map_odom = T_map_base @
    T_odom_base^-1``, with ``T_odom_base`` at each frame's stamp, so that played beside the
    recording, whose tf holds ``odom -> base_link``, every frame keeps one parent; NaN where
    the odometry does not reach the frame. Without odometry (or with one whose frame is
    unnamed), ``map -> base`` itself.
    """
    if odometry is None or not odometry.frame_id or len(odometry) == 0:
        return MAP_FRAME, base, T_map_base
    T_odom_base = odometry.poses_at(stamps_ns)
    T_map_odom = np.full_like(T_map_base, np.nan)
    known = np.all(np.isfinite(T_odom_base), axis=(1, 2))
    for k in np.flatnonzero(known):
        T_map_odom[k] = T_map_base[k] @ invert_T(T_odom_base[k])
    return MAP_FRAME, odometry.frame_id, T_map_odom


def pose_covariances(solution: Solution) -> F64:
    """Covariances (N, 6, 6) of ``/qrgraph/pose``, ROS order x, y, z, rotation about x, y, z.

    The solution's marginals are sampled at ``solution.sigma_frames``: those frames get
    ``diag(p, p, p, r, r, r)`` squared, with ``p`` and ``r`` their 1-sigma position (m) and
    orientation (rad) of the largest axis, a covariance that holds the true one. Every other
    frame, and a sampled one whose sigma was not computed, gets all zeros: unknown.
    """
    n = solution.frame_stamps_ns.shape[0]
    out = np.zeros((n, 6, 6))
    for k, p, r in zip(
        solution.sigma_frames.tolist(),
        solution.frame_position_sigma_m.tolist(),
        solution.frame_orientation_sigma_rad.tolist(),
        strict=True,
    ):
        if np.isfinite(p) and np.isfinite(r):
            out[k] = np.diag([p * p] * 3 + [r * r] * 3)
    return out


def camera_mounts(result: RefineResult) -> list[tuple[str, str, F64]]:
    """``(base, camera frame, T_base_cam)`` of each camera, for ``/tf_static``.

    The session's mounts (from the recording's tf), or the estimated one of a camera whose
    extrinsics were refined (``--refine-extrinsics``).
    """
    refined = {
        c.camera: c.T_base_cam_estimated for c in result.solution.cameras if c.extrinsics_refined
    }
    mounts: dict[str, F64] = {}
    for name, camera in sorted(result.session.cameras.items()):
        mounts.setdefault(camera.calibration.frame_id, refined.get(name, camera.T_base_cam))
    return [(result.base_frame, frame, T) for frame, T in mounts.items()]


def _write_mcap(result: RefineResult, path: Path) -> Path:
    """``refined.mcap``: the pose, path, tf and landmarks of ``result`` (docs/formats.md)."""
    from qrgraph.io.writer import RecordingWriter  # noqa: PLC0415

    solution = result.solution
    stamps = solution.frame_stamps_ns
    parent, child, T_parent_child = map_tf(
        solution.T_map_base, stamps, result.session.odometry, result.base_frame
    )
    covariances = pose_covariances(solution)
    first = int(stamps[0])
    with RecordingWriter(path, force=True) as writer:
        writer.write_tf(first, camera_mounts(result), static=True)
        for k, stamp in enumerate(stamps.tolist()):
            writer.write_pose(
                POSE_TOPIC, stamp, MAP_FRAME, solution.T_map_base[k], covariance=covariances[k]
            )
            if np.all(np.isfinite(T_parent_child[k])):
                writer.write_tf(stamp, [(parent, child, T_parent_child[k])])
        writer.write_path(PATH_TOPIC, result.trajectory.to_trajectory())
        writer.write_landmark_markers(
            LANDMARKS_TOPIC,
            first,
            MAP_FRAME,
            [(lm.landmark_id, lm.T_map_landmark, lm.size_m) for lm in result.landmarks],
        )
    return path
