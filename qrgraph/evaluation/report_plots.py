"""The reports' matplotlib plots, each a PNG ``data:`` URI, and ``evaluate --plot``'s PNGs.

Colours follow :mod:`qrgraph.evaluation.report_common`; every colour with a meaning is in a
legend, and each axis is scaled to its data.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Final

import numpy as np
import numpy.typing as npt

from qrgraph.evaluation.report_common import (
    BLUE,
    NO_CODE,
    NS_PER_S,
    ORANGE,
    RED,
    STATUS_COLOURS,
    figure,
    landmark_status,
    plain,
    png,
    png_bytes,
)

if TYPE_CHECKING:
    from collections.abc import Sequence

    from qrgraph.evaluation.evaluate import MapComparison, TrajectoryEvaluation
    from qrgraph.evaluation.health import CornerResiduals, OnlineComparison
    from qrgraph.types import Trajectory

F64 = npt.NDArray[np.float64]
MAX_MARKERS: Final = 2000
"""Frames drawn as markers in the residuals-over-time plot; a line beyond."""
ONLINE_COLOURS: Final = (ORANGE, "#a65a00", "#f2b65c", "#7a4300")
"""Online localizations, one shade of orange each."""
PLANAR_Z_M: Final = 0.05
"""A path whose height spans less than this is planar: no side view."""
STATUS_LABELS: Final = {
    "ok": "ok",
    "caution": "caution (seen_once, few_views, one_side, ...)",
    "flagged": "flagged (high_reprojection, moved, ...)",
}


def _status_legend(ax: Any, statuses: Sequence[str], **extra: Any) -> None:  # noqa: ANN401
    """A legend of the landmark colours in ``statuses`` (and ``extra`` handles by label)."""
    from matplotlib.patches import Patch  # noqa: PLC0415

    handles = [
        Patch(color=STATUS_COLOURS[s], label=STATUS_LABELS[s])
        for s in ("ok", "caution", "flagged")
        if s in statuses
    ]
    handles.extend(extra.values())
    legend_below(ax, handles)


def legend_below(ax: Any, handles: Sequence[Any] | None = None) -> None:  # noqa: ANN401
    """The axes' legend under the figure, outside the data, in up to three columns.

    The figure has a constrained layout (:func:`~qrgraph.evaluation.report_common.figure`),
    which makes room for it.
    """
    shown = list(handles) if handles is not None else ax.get_legend_handles_labels()[0]
    ax.figure.legend(
        handles=shown,
        fontsize=8,
        loc="outside lower center",
        ncol=min(3, max(len(shown), 1)),
        frameon=False,
    )


def _bars(ax: Any, landmarks: Sequence[dict[str, Any]], values: Sequence[float]) -> list[str]:  # noqa: ANN401
    """Bars per landmark in their status colours; returns the statuses."""
    statuses = [landmark_status(lm["flags"]) for lm in landmarks]
    ax.bar(range(len(values)), values, color=[STATUS_COLOURS[s] for s in statuses])
    names = [plain(lm["id"]) for lm in landmarks]
    ax.set_xticks(range(len(values)), names, rotation=90 if len(names) > 10 else 0, fontsize=8)
    ax.set_xlabel("landmark")
    ax.grid(alpha=0.3, axis="y")
    return statuses


def plot_landmark_residuals(landmarks: Sequence[dict[str, Any]], threshold_px: float | None) -> str:
    """RMS reprojection error per landmark in the landmark colours, on an axis of the data.

    The ``high_reprojection`` threshold is drawn when it lies on the axis and stated in the
    legend when it lies far above the bars.
    """
    from matplotlib.lines import Line2D  # noqa: PLC0415

    fig, ax = figure()
    seen = [lm for lm in landmarks if lm.get("reprojection_rms_px") is not None]
    values = [float(lm["reprojection_rms_px"]) for lm in seen]
    statuses = _bars(ax, seen, values)
    top = 1.25 * max(values, default=1.0) or 1.0
    extra: dict[str, Any] = {}
    if threshold_px is not None:
        label = f"high_reprojection above {threshold_px:g} px"
        if threshold_px <= 1.6 * top:
            ax.axhline(threshold_px, color=RED, ls="--", lw=1)
            top = max(top, 1.1 * threshold_px)
        else:
            label += " (above this axis)"
        extra["threshold"] = Line2D([], [], color=RED, ls="--", lw=1, label=label)
    ax.set_ylim(0, top)
    ax.set_ylabel("RMS reprojection error (px)")
    ax.set_title("Reprojection error per landmark")
    _status_legend(ax, statuses, **extra)
    return png(fig)


def plot_landmark_sigmas(landmarks: Sequence[dict[str, Any]], key: str) -> str:
    """1-sigma position uncertainty (largest axis, mm) per landmark, ``lm[key]`` in metres."""
    fig, ax = figure()
    known = [lm for lm in landmarks if lm.get(key) is not None]
    values = [1e3 * float(lm[key]) for lm in known]
    statuses = _bars(ax, known, values)
    ax.set_ylim(0, 1.25 * max(values, default=1.0) or 1.0)
    ax.set_ylabel("position sigma, largest axis (mm)")
    ax.set_title("Landmark position uncertainty (1 sigma)")
    _status_legend(ax, statuses)
    return png(fig)


def plot_corner_histogram(residuals: CornerResiduals) -> str:
    """Histogram of corner residual lengths."""
    fig, ax = figure()
    mag = residuals.magnitude_px.reshape(-1)
    if mag.size:
        top = float(np.percentile(mag, 99.5)) or 1.0
        ax.hist(np.clip(mag, 0, top), bins=40, color=BLUE, label="corners")
        median = float(np.median(mag))
        ax.axvline(median, color="k", ls="--", lw=1, label=f"median {median:.2f} px")
        ax.set_xlim(0, top)
        legend_below(ax)
    ax.set_xlabel("corner residual (px; the top 0.5 % in the last bin)")
    ax.set_ylabel("corners")
    ax.set_title(f"Corner residuals ({mag.size} corners)")
    ax.grid(alpha=0.3)
    return png(fig)


def plot_residuals_over_time(
    stamps_ns: npt.NDArray[np.int64], rms_px: F64, seen: npt.NDArray[np.bool_], start_ns: int
) -> str:
    """RMS corner residual of each frame over time; stretches without a code shaded grey.

    Time is seconds from the session start ``start_ns``, as the messages give it. Markers for
    up to :data:`MAX_MARKERS` frames, a line beyond (as fast for 100k frames).
    """
    fig, ax = figure()
    t = (stamps_ns - start_ns) / NS_PER_S
    style = ".-" if seen.sum() <= MAX_MARKERS else "-"
    ax.plot(t, np.where(seen, rms_px, np.nan), style, color=BLUE, ms=3, lw=0.6, label="frame RMS")
    if seen.any():
        median = float(np.median(rms_px[seen]))
        ax.axhline(median, color="k", ls="--", lw=1, label=f"median {median:.2f} px")
        ax.set_ylim(0, 1.15 * float(np.max(rms_px[seen])) or 1.0)
    for k, (a, b) in enumerate(runs(~seen)):
        ax.axvspan(
            t[a],
            t[b - 1],
            color=NO_CODE,
            alpha=0.6,
            lw=0,
            label="no code in view" if k == 0 else None,
        )
    ax.set_xlabel("t, time from the session start (s)")
    ax.set_ylabel("RMS corner residual (px)")
    ax.set_title("Reprojection residuals over time")
    ax.grid(alpha=0.3)
    legend_below(ax)
    return png(fig)


def runs(mask: npt.NDArray[np.bool_]) -> list[tuple[int, int]]:
    """``[start, end)`` index ranges of the runs of true in ``mask``."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def is_planar(*positions_xyz: F64) -> bool:
    """Whether every path's height spans less than :data:`PLANAR_Z_M`."""
    for p in positions_xyz:
        z = p[np.isfinite(p[:, 2]), 2]
        if z.size and float(np.ptp(z)) >= PLANAR_Z_M:
            return False
    return True


def plot_side_view(
    paths: Sequence[tuple[str, str, F64]], landmarks: Sequence[dict[str, Any]] = ()
) -> str:
    """Height over the distance travelled, per ``(label, colour, positions (N, 3))`` path.

    Each path's distance is its own (x, y) path length. ``landmarks`` (``position_m``,
    ``flags``) are drawn in their colours at the first path's distance nearest them, so the
    side view reads like the map; unlabelled, the map and its tooltips name them.
    """
    from matplotlib.lines import Line2D  # noqa: PLC0415

    fig, ax = figure(height_in=3.2)
    fig.set_size_inches(12.8, 3.2)
    first: F64 | None = None
    for label, colour, p in paths:
        q = p[np.all(np.isfinite(p), axis=1)]
        if len(q) < 2:  # an online stream none of whose poses lies in the session: no line
            continue
        step = np.linalg.norm(np.diff(q[:, :2], axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(step)])
        ax.plot(s, q[:, 2], "-", color=colour, lw=1.4 if first is None else 1.0, label=plain(label))
        if first is None:
            first = np.concatenate([q, s[:, None]], axis=1)
    handles = list(ax.get_legend_handles_labels()[0])
    if first is not None and len(first) and landmarks:
        for lm in landmarks:
            xyz = np.asarray(lm["position_m"], dtype=float)
            near = int(np.argmin(np.linalg.norm(first[:, :2] - xyz[:2], axis=1)))
            colour = STATUS_COLOURS[landmark_status(lm["flags"])]
            ax.plot(first[near, 3], xyz[2], "s", color=colour, ms=5, mec="white", mew=0.5)
        handles.append(
            Line2D([], [], ls="", marker="s", color=STATUS_COLOURS["ok"], label="landmarks")
        )
    ax.set_xlabel("distance travelled in x, y (m)")
    ax.set_ylabel("map z (m)")
    ax.set_title("Side view: height along the path")
    ax.grid(alpha=0.3)
    legend_below(ax, handles)
    return png(fig)


def plot_online_error(online: Sequence[OnlineComparison], start_ns: int) -> str:
    """Online position error over time, worst segments shaded, heading error dotted.

    Time is seconds from the session start ``start_ns``, as the messages give it.
    """
    from matplotlib.lines import Line2D  # noqa: PLC0415
    from matplotlib.patches import Patch  # noqa: PLC0415

    fig, ax = figure()
    t0 = start_ns
    handles: list[Any] = []
    shaded = False
    for k, o in enumerate(online):
        colour = ONLINE_COLOURS[k % len(ONLINE_COLOURS)]
        t = (o.stamps_ns - t0) / NS_PER_S
        (line,) = ax.plot(t, o.errors_m, "-", lw=1.2, color=colour, label=plain(f"{o.topic}"))
        handles.append(line)
        for s in o.worst_segments:
            shaded = True
            ax.axvspan(
                (s.start_ns - t0) / NS_PER_S,
                (s.end_ns - t0) / NS_PER_S,
                color=colour,
                alpha=0.15,
                lw=0,
            )
    ax.set_xlabel("t, time from the session start (s)")
    ax.set_ylabel("position error (m)")
    ax.grid(alpha=0.3)
    if online:
        twin = ax.twinx()
        for o in online:
            heading = np.abs(o.heading_errors_deg)
            twin.plot((o.stamps_ns - t0) / NS_PER_S, heading, ":", lw=0.9, color="#555")
        twin.set_ylabel("|heading error| (deg)")
        handles.append(Line2D([], [], ls=":", color="#555", label="|heading error| (right axis)"))
        if shaded:
            handles.append(Patch(color=ORANGE, alpha=0.3, label="worst segments"))
        legend_below(ax, handles)
    else:
        ax.text(0.5, 0.5, "no online pose stream", ha="center", transform=ax.transAxes)
    ax.set_title("Online localization error against the refined trajectory")
    return png(fig)


def plot_online_side(refined: Trajectory, online: Sequence[OnlineComparison]) -> str | None:
    """The audit's side view (refined and online heights), or None when all are planar."""
    paths = [("refined (qrgraph)", BLUE, refined.positions_xyz)]
    paths += [
        (f"online {o.topic}", ONLINE_COLOURS[k % len(ONLINE_COLOURS)], o.positions_xyz)
        for k, o in enumerate(online)
    ]
    if is_planar(*(p for _, _, p in paths)):
        return None
    return plot_side_view(paths)


# --------------------------------------------------------------------------- evaluate --plot


def _top_view(ax: Any, title: str) -> None:  # noqa: ANN401 - a matplotlib Axes
    """Equal scales, map x and y in metres, the title, a grid and the legend."""
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("map x (m)")
    ax.set_ylabel("map y (m)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")


def trajectory_evaluation_png(
    evaluation: TrajectoryEvaluation, estimate: Trajectory, reference: Trajectory
) -> bytes:
    """Top view of both trajectories (the estimate aligned) and the errors over time."""
    a = evaluation.association
    fig, (top, errors) = figure(2)
    ref = reference.positions_xyz
    est = evaluation.S_ref_est.apply_points(estimate.positions_xyz)
    top.plot(ref[:, 0], ref[:, 1], "-", color="#888", lw=2.0, label="reference")
    top.plot(est[:, 0], est[:, 1], "-", color=BLUE, lw=1.0, label="estimate")
    _top_view(top, f"Trajectories (alignment: {evaluation.alignment})")
    t = (a.stamps_ns - a.stamps_ns[0]) / NS_PER_S if len(a) else np.zeros(0)
    errors.plot(t, 1e3 * evaluation.ate_errors_m, "-", color=BLUE, lw=1.0)
    errors.set_xlabel("time from the first associated pose (s)")
    errors.set_ylabel("position error (mm)", color=BLUE)
    errors.set_title(
        f"Error over time: ATE RMSE {1e3 * evaluation.ate_m.rmse:.1f} mm,"
        f" heading RMSE {evaluation.heading_deg.rmse:.2f} deg"
    )
    errors.grid(alpha=0.3)
    heading = errors.twinx()
    heading.plot(t, evaluation.heading_errors_deg, "-", color=ORANGE, lw=0.8)
    heading.set_ylabel("heading error (deg)", color=ORANGE)
    return png_bytes(fig)


def map_comparison_png(comparison: MapComparison) -> bytes:
    """Position error per landmark, and the size error where both maps give a size."""
    fig, (positions, sizes) = figure(2)
    names = [plain(e.landmark_id) for e in comparison.landmarks]
    ticks = range(len(names))
    values = [
        np.nan if e.position_error_m is None else 1e3 * e.position_error_m
        for e in comparison.landmarks
    ]
    positions.bar(ticks, values, color=BLUE)
    positions.set_xticks(ticks, names, rotation=45 if len(names) > 10 else 0)
    positions.set_ylabel("position error (mm)")
    positions.set_title(f"Position error per landmark (alignment: {comparison.alignment})")
    positions.grid(alpha=0.3, axis="y")
    values = [
        np.nan if e.size_error_m is None else 1e3 * e.size_error_m for e in comparison.landmarks
    ]
    sizes.bar(ticks, values, color="#2a8a2a")
    sizes.axhline(0.0, color="k", lw=0.8)
    sizes.set_xticks(ticks, names, rotation=45 if len(names) > 10 else 0)
    sizes.set_ylabel("size error, estimate - reference (mm)")
    sizes.set_title("Size error per landmark")
    sizes.grid(alpha=0.3, axis="y")
    return png_bytes(fig)
