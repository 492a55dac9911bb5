"""Self-contained ``report.html`` files: a verdict, an interactive map, plots and tables.

:func:`write_report` is the audit's (verdict, map with the online localizations, labels,
coverage, data); :func:`refine_report` is refine's (verdict, map over the odometry, residuals
over time, per landmark and their uncertainty, the landmark table). Plots are PNGs embedded
as base64 ``data:`` URIs and the map an inline SVG with a small inline script (zoom,
tooltips), so the file opens offline with no other files.
"""

from __future__ import annotations

import html
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import numpy.typing as npt

from qrgraph.evaluation.report_common import (
    BAD_FLAGS,
    BLUE,
    NS_PER_S,
    PURPLE,
    fmt,
    landmark_status,
    page,
    provenance_section,
)
from qrgraph.evaluation.report_plots import (
    ONLINE_COLOURS,
    is_planar,
    map_comparison_png,
    plot_corner_histogram,
    plot_landmark_residuals,
    plot_landmark_sigmas,
    plot_online_error,
    plot_online_side,
    plot_residuals_over_time,
    plot_side_view,
    trajectory_evaluation_png,
)
from qrgraph.evaluation.report_svg import MapMark, MapPath, svg_map
from qrgraph.evaluation.report_verdict import (
    flag_chips,
    misfit_item,
    mm,
    refine_attention,
    verdict_section,
)
from qrgraph.types import format_span

if TYPE_CHECKING:
    from collections.abc import Sequence

    from qrgraph.evaluation.health import CornerResiduals, OnlineComparison
    from qrgraph.graph.observations import Problem
    from qrgraph.graph.solve import Solution
    from qrgraph.types import Trajectory

__all__ = [
    "BAD_FLAGS",
    "map_comparison_png",
    "refine_attention",
    "refine_report",
    "trajectory_evaluation_png",
    "write_report",
]

F64 = npt.NDArray[np.float64]
WIDE_PLOTS: Final = ("side-view",)
"""Plots as wide as the page (their x axis is the whole session)."""
MAP_HINT: Final = (
    '<p class="hint">Wheel or +/&minus; to zoom, drag to pan; hover a landmark, or a row of the'
    " landmark table, for its sigmas, views and residuals.</p>"
)


def _figures(plots: Sequence[tuple[str, str, str, str | None]]) -> str:
    """``<figure>``s of ``(name, data URI, title, caption)`` plots, ids ``plot-NAME``.

    The title is the image's alt text; a caption only where it says more than the title.
    """
    return "".join(
        ('<figure class="wide">' if name in WIDE_PLOTS else "<figure>")
        + f'<img id="plot-{name}" alt="{html.escape(title)}" src="{uri}">'
        + (f"<figcaption>{html.escape(caption)}</figcaption>" if caption else "")
        + "</figure>"
        for name, uri, title, caption in plots
    )


def _landmark_row(lm: dict[str, Any], tip: str, cells: str) -> str:
    status = landmark_status(lm["flags"])
    cls = "" if status == "ok" else f' class="{status}"'
    ident = html.escape(str(lm["id"]))
    return (
        f'<tr data-landmark="{ident}"{cls} data-tip="{html.escape(tip)}">'
        f'<td class="id">{fmt(lm["id"])}</td>{cells}</tr>'
    )


def _audit_tip(lm: dict[str, Any]) -> str:
    lines = [
        f"landmark {lm['id']} ({lm.get('source') or 'no stated position'})",
        "flags: " + (", ".join(lm["flags"]) or "none"),
        (
            f"views: {_plain_num(lm.get('observations'), 0)}, spread"
            f" {_plain_num(lm.get('view_spread_deg'), 0)} deg"
        ),
        f"RMS residual: {_plain_num(lm.get('reprojection_rms_px'), 2)} px",
        f"sigma (refined, 1 sigma): {_plain_num(mm(lm.get('refined_sigma_m')), 1)} mm",
        (
            f"label vs images: {_plain_num(mm(lm.get('moved_distance_m')), 0)} mm"
            f" ({_plain_num(lm.get('moved_nsigma'), 1)} sigma)"
        ),
    ]
    return "\n".join(lines)


def _refine_tip(lm: dict[str, Any]) -> str:
    given = "estimated" if lm["position_estimated"] else "given"
    size = f"{_plain_num(lm['size_m'], 3)} m" + (
        f" ± {_plain_num(mm(lm.get('size_sigma_m')), 1)} mm (estimated)"
        if lm["size_estimated"]
        else ""
    )
    lines = [
        f"landmark {lm['id']}",
        "flags: " + (", ".join(lm["flags"]) or "none"),
        f"position ({given}): {fmt(lm['position_m'])} m",
        (
            f"sigma (1 sigma, largest axis): {_plain_num(mm(lm.get('position_sigma_m')), 1)} mm,"
            f" orientation {_plain_num(_deg(lm.get('orientation_sigma_rad')), 2)} deg"
        ),
        f"views: {_plain_num(lm.get('observations'), 0)}",
        f"RMS residual: {_plain_num(lm.get('reprojection_rms_px'), 2)} px",
        f"size: {size}",
    ]
    return "\n".join(lines)


def _deg(value: float | None) -> float | None:
    return None if value is None else float(np.degrees(value))


def _plain_num(value: Any, digits: int) -> str:  # noqa: ANN401 - a JSON number or None
    return html.unescape(fmt(value if value is None else float(value), digits))


def _data_items(document: dict[str, Any]) -> str:
    data = document["data_problems"]
    items = [f"Recording damage: {html.escape(data['damage_summary'])}"]
    items.extend(html.escape(f["message"]) for f in data["timing"]["findings"])
    skipped = data.get("detection", {}).get("frames_skipped") or {}
    items.append(f"Frames skipped by the detector: {html.escape(str(skipped or 'none'))}")
    items.append(
        f"Rejected payloads: {len(data['rejected_payloads'])}; rejected detections:"
        f" {len(data['rejected_detections'])}; odometry jumps: {len(data['odometry_jumps'])}"
    )
    odometry = data.get("odometry_calibration")
    if odometry:
        items.append(_odometry_item(odometry))
    if data.get("odometry_misfit"):
        items.append(misfit_item(data["odometry_misfit"]))
    for cam, calib in data["calibration"].items():
        items.append(
            f"Camera {html.escape(cam)}: corner residual median centre"
            f" {fmt(calib.get('inner_median_px'), 2)} px, border"
            f" {fmt(calib.get('outer_median_px'), 2)} px"
            + (" — <b>calibration suspect</b>" if calib["suspect"] else "")
        )
    items.extend(
        html.escape(f"warning: {f['message']}") for f in data["findings"] if f["severity"] != "info"
    )
    return "".join(f"<li>{i}</li>" for i in items)


def _odometry_item(odometry: dict[str, Any]) -> str:
    """One line on the fitted odometry errors (``summary.json`` ``odometry_calibration``)."""
    applied = ", ".join(odometry["applied"]) or "none (nothing significant)"
    turns = (
        f" turns {100 * odometry['yaw_scale_error']:+.2f} %"
        f" (sigma {100 * odometry['yaw_scale_error_sigma']:.2f}), yaw drift"
        f" {odometry['yaw_rate_bias_deg_s']:+.3f} deg/s"
        f" (sigma {odometry['yaw_rate_bias_sigma_deg_s']:.3f})"
        if odometry.get("turn_axis_defined", True)
        else " turns not fitted (the rotations spread over the axes, no single turn axis)"
    )
    return (
        f"Odometry against the refined trajectory: distances"
        f" {100 * odometry['scale_error']:+.2f} %"
        f" (sigma {100 * odometry['scale_error_sigma']:.2f}),"
        f"{turns}; taken out: {applied}"
    )


def _calibration_section(document: dict[str, Any]) -> str:
    """Published against estimated calibration and time offsets, when refine estimated them."""
    rows = "".join(
        f"<tr><td>{html.escape(entry['camera'])}</td><td>{name}</td>"
        f"<td>{fmt(row['published'], 4)}</td><td>{fmt(row['estimated'], 4)}</td>"
        f"<td>{fmt(row['sigma'], 4)}</td><td>{fmt(row['off_sigmas'], 1)}</td>"
        f"<td>{'published' if row['held'] else 'estimate'}</td></tr>"
        for entry in document.get("calibration", [])
        for name, row in entry["intrinsics"].items()
    )
    offsets = "".join(
        f"<li>camera {html.escape(o['camera'])}: image stamps {fmt(o['offset_ms'], 2)} ms"
        f" after capture (sigma {fmt(o['sigma_ms'], 2)} ms)</li>"
        for o in document.get("time_offset", [])
    )
    if not rows and not offsets:
        return ""
    table = (
        '<table id="calibration"><tr><th>camera</th><th>parameter</th><th>published</th>'
        f"<th>estimated</th><th>sigma</th><th>off (sigma)</th><th>solution uses</th></tr>"
        f"{rows}</table>"
    )
    return f'<h2>Calibration</h2>{table if rows else ""}<ul id="time-offset">{offsets}</ul>'


def _audit_landmark_rows(landmarks: Sequence[dict[str, Any]]) -> str:
    return "".join(
        _landmark_row(
            lm,
            _audit_tip(lm),
            f"<td>{flag_chips(lm['flags']) or 'ok'}</td><td>{fmt(lm.get('source'))}</td>"
            f'<td class="num">{fmt(lm.get("observations"))}</td>'
            f'<td class="num">{fmt(lm.get("reprojection_rms_px"), 2)}</td>'
            f'<td class="num">{fmt(lm.get("moved_distance_m"))}</td>'
            f'<td class="num">{fmt(lm.get("moved_nsigma"), 1)}</td>'
            f'<td class="num">{fmt(lm.get("stated_size_m"))}</td>'
            f'<td class="num">{fmt(lm.get("images_size_m"))}</td>'
            f'<td class="num">{fmt(lm.get("view_spread_deg"), 0)}</td>'
            f"<td>{html.escape('; '.join(lm.get('notes', [])))}</td>",
        )
        for lm in landmarks
    )


def _online_rows(online: Sequence[dict[str, Any]], start_ns: int) -> str:
    rows = []
    for o in online:
        worst = "; ".join(
            f"{s['duration_s']:.1f} s at {format_span(s['start_ns'], s['end_ns'], start_ns)},"
            f" RMS {s['rms_m']:.3f} m, max {s['max_m']:.3f} m"
            for s in o["worst_segments"]
        )
        rows.append(
            f"<tr><td>{fmt(o['topic'])}</td><td>{fmt(o['compared_count'])}</td>"
            f"<td>{fmt(o['position_rmse_m'])}</td><td>{fmt(o['position_max_m'])}</td>"
            f"<td>{fmt(o['heading_rmse_deg'], 2)}</td><td>{html.escape(worst)}</td></tr>"
        )
    return "".join(rows)


def _audit_marks(landmarks: Sequence[dict[str, Any]]) -> list[MapMark]:
    """The audit's landmarks on the map, each at its refined (or stated) position.

    A moved one is drawn where the images put it, with a cross where its label says it is.
    """
    marks = []
    for lm in landmarks:
        images: list[float] | None = lm.get("images_position_m")
        stated: list[float] | None = lm.get("stated_position_m")
        moved = "moved" in lm["flags"] and images is not None
        pos = images if moved else lm.get("refined_position_m") or stated
        if pos is None or pos[0] is None or pos[1] is None:
            continue
        sigma = lm.get("refined_sigma_m")
        has_stated = stated is not None and stated[0] is not None and stated[1] is not None
        marks.append(
            MapMark(
                landmark_id=str(lm["id"]),
                x=float(pos[0]),
                y=float(pos[1]),
                status=landmark_status(lm["flags"]),
                estimated=stated is None,
                tip=_audit_tip(lm),
                ring_m=None if sigma is None else 3 * float(sigma),
                stated_xy=(
                    (float(stated[0]), float(stated[1]))
                    if moved and has_stated and stated is not None
                    else None
                ),
            )
        )
    return marks


def _gap_mask(stamps_ns: npt.NDArray[np.int64], gaps: Sequence[dict[str, Any]]) -> F64:
    """1 inside a coverage gap, NaN elsewhere, per stamp."""
    inside = np.zeros(len(stamps_ns), dtype=bool)
    for g in gaps:
        start = int(g["start_ns"])
        inside |= (stamps_ns >= start) & (stamps_ns <= start + g["duration_s"] * NS_PER_S)
    return np.where(inside, 1.0, np.nan)


def write_report(
    document: dict[str, Any],
    refined: Trajectory,
    online: Sequence[OnlineComparison],
    residuals: CornerResiduals,
) -> str:
    """The text of ``report.html`` for an audit ``document``."""
    landmarks = document["landmarks"]
    verdict = document["verdict"]
    threshold = float(document["settings"]["high_residual_px"])
    cov = document["coverage"]
    start_ns = int(document["session_start_ns"])  # the origin of the messages' times
    xy = refined.positions_xyz[:, :2]
    paths = [MapPath(label="refined (qrgraph)", colour=BLUE, xy=xy, width_px=1.8)]
    paths += [
        MapPath(
            label=f"online {o.topic}",
            colour=ONLINE_COLOURS[k % len(ONLINE_COLOURS)],
            xy=o.positions_xyz[:, :2],
            width_px=1.1,
        )
        for k, o in enumerate(online)
    ]
    no_code = xy * _gap_mask(refined.stamps_ns, cov.get("gaps", []))[:, None]
    plots: list[tuple[str, str, str, str | None]] = []
    if online:
        error = plot_online_error(online, start_ns)
        plots.append(("online-error", error, "Online error over time", None))
    side = plot_online_side(refined, online)
    if side is not None:
        plots.append(("side-view", side, "Side view", None))
    plots += [
        (
            "landmark-residuals",
            plot_landmark_residuals(landmarks, threshold),
            "Reprojection error per landmark",
            None,
        ),
        (
            "landmark-sigmas",
            plot_landmark_sigmas(landmarks, "refined_sigma_m"),
            "Landmark position uncertainty",
            None,
        ),
        ("corner-histogram", plot_corner_histogram(residuals), "Corner residuals", None),
    ]
    items = [(html.escape(r), "") for r in verdict["reasons"]]
    info = [f for f in document["data_problems"]["findings"] if f["severity"] == "info"]
    gaps = "".join(
        f"<tr><td>{(g['start_ns'] - cov_start) / NS_PER_S:.1f}</td><td>{g['duration_s']:.1f}</td>"
        f"<td>{g['frames_without_code']}</td><td>{fmt(g.get('from_position_m'))}</td>"
        f"<td>{fmt(g.get('to_position_m'))}</td></tr>"
        for cov_start in [start_ns]
        for g in cov.get("gaps", [])
    )
    online_rows = _online_rows(document["online"], start_ns)
    body = f"""{verdict_section(items, info)}
<section id="map"><h2>Map (top view)</h2>{MAP_HINT}
{svg_map(paths, no_code, _audit_marks(landmarks))}</section>
<section id="plots"><h2>Plots</h2><div class="plots">{_figures(plots)}</div></section>
<section><h2>Online localization</h2>
<table id="online"><tr><th>topic</th><th>poses compared</th><th>RMSE (m)</th><th>max (m)</th>
<th>heading RMSE (deg)</th><th>worst segments</th></tr>{online_rows}</table>
</section>
<section><h2>Landmarks</h2>
<table id="landmarks"><tr><th>id</th><th>flags</th><th>source</th><th>views</th>
<th>RMS (px)</th><th>label vs images (m)</th><th>sigmas</th><th>printed size (m)</th>
<th>images' size (m)</th><th>view spread (deg)</th><th>notes</th></tr>
{_audit_landmark_rows(landmarks)}</table></section>
<section><h2>Coverage</h2>
<p>{cov.get("frames_with_code", 0)} of {cov.get("frames", 0)} frames had a code in view;
{fmt(cov.get("time_without_code_s"), 1)} s without a code
(gaps over {fmt(cov.get("min_gap_s"), 1)} s),
longest {fmt(cov.get("longest_gap_s"), 1)} s.</p>
<table id="coverage"><tr><th>start (t, s from the session start)</th><th>duration (s)</th>
<th>frames</th><th>from (m)</th><th>to (m)</th></tr>{gaps}</table></section>
<section><h2>Data problems</h2><ul id="data-problems">{_data_items(document)}</ul></section>
{_calibration_section(document)}
{provenance_section(document.get("provenance"))}"""
    subtitle = f"{html.escape(document['recording'])} — frame {html.escape(str(document['frame']))}"
    return page("qrgraph audit", "qrgraph deployment audit", subtitle, body)


# --------------------------------------------------------------------------- refine's report


def _refined_landmark_rows(landmarks: Sequence[dict[str, Any]]) -> str:
    rows = []
    for lm in landmarks:
        size = fmt(lm["size_m"])
        if lm["size_estimated"]:
            size += f" ± {fmt(lm.get('size_sigma_m'), 4)} (estimated)"
        rows.append(
            _landmark_row(
                lm,
                _refine_tip(lm),
                f'<td class="num">{fmt(lm["position_m"])}</td>'
                f"<td>{'estimated' if lm['position_estimated'] else 'given'}</td>"
                f'<td class="num">{fmt(mm(lm.get("position_sigma_m")), 1)}</td><td>{size}</td>'
                f'<td class="num">{fmt(lm["observations"])}</td>'
                f'<td class="num">{fmt(lm["reprojection_rms_px"], 2)}</td>'
                f"<td>{flag_chips(lm['flags']) or 'ok'}</td>",
            )
        )
    return "".join(rows)


def odometry_in_map(problem: Problem, T_map_base: F64) -> F64 | None:
    """The odometry's base positions (F, 3) in ``map``; None without odometry.

    Aligned to the refined pose at the first frame the odometry reaches; NaN where it does
    not reach a frame.
    """
    T_odom_base = problem.T_odom_base
    if T_odom_base is None:
        return None
    known = np.flatnonzero(np.all(np.isfinite(T_odom_base), axis=(1, 2)))
    if not known.size:
        return None
    k = int(known[0])
    T_map_odom = T_map_base[k] @ np.linalg.inv(T_odom_base[k])
    p_map: F64 = T_odom_base[:, :3, 3] @ T_map_odom[:3, :3].T + T_map_odom[:3, 3]
    return p_map


def _refine_marks(landmarks: Sequence[dict[str, Any]]) -> list[MapMark]:
    return [
        MapMark(
            landmark_id=str(lm["id"]),
            x=float(lm["position_m"][0]),
            y=float(lm["position_m"][1]),
            status=landmark_status(lm["flags"]),
            estimated=bool(lm["position_estimated"]),
            tip=_refine_tip(lm),
            ring_m=(
                None if lm.get("position_sigma_m") is None else 3 * float(lm["position_sigma_m"])
            ),
        )
        for lm in landmarks
    ]


def _solve_items(
    problem: Problem, solution: Solution, summary: dict[str, Any], seen: npt.NDArray[np.bool_]
) -> str:
    counts, solver = summary["counts"], summary["solver"]
    given = sum(1 for prior in problem.priors.values() if prior.has_position)
    items = [
        (
            f"{counts['frames']} frames placed, {int(seen.sum())} of them seeing a code;"
            f" {counts['landmarks']} landmarks ({given} with a given position,"
            f" {int(np.sum(solution.size_estimated))} sizes estimated);"
            f" {counts['detections_used']} of {counts['detections']} detections used"
        ),
        (
            f"{solver['iterations']} iterations, error {solver['initial_error']:.4g} →"
            f" {solver['final_error']:.4g}; level plane {'on' if summary['planar'] else 'off'}"
        ),
    ]
    if summary.get("odometry_calibration"):
        items.append(_odometry_item(summary["odometry_calibration"]))
    if summary.get("odometry_misfit"):
        items.append(misfit_item(summary["odometry_misfit"]))
    sigmas = [v for v in summary.get("frame_sigmas", {}).get("position_m", []) if v is not None]
    if sigmas:
        items.append(
            f"Pose uncertainty of {len(sigmas)} sampled frames (1 sigma, largest axis): median"
            f" {1000 * float(np.median(sigmas)):.1f} mm, largest {1000 * max(sigmas):.1f} mm"
        )
    return "".join(f"<li>{i}</li>" for i in items)


def refine_report(
    problem: Problem,
    solution: Solution,
    summary: dict[str, Any],
    landmarks: Sequence[dict[str, Any]],
    residuals: CornerResiduals,
) -> str:
    """The text of refine's ``report.html``.

    ``landmarks`` are the entries of ``landmarks.json``; ``residuals`` the corner residuals of
    every detection of ``problem`` (in its order) at ``solution``.
    """
    n = problem.n_frames
    seen = np.zeros(n, dtype=bool)
    seen[problem.det_frame] = True
    squares = np.sum(residuals.residual_px**2, axis=(1, 2))
    total = np.bincount(problem.det_frame, weights=squares, minlength=n)
    corners = 4 * np.bincount(problem.det_frame, minlength=n)
    rms_px = np.sqrt(total / np.maximum(corners, 1))
    given = {lid for lid, prior in problem.priors.items() if prior.has_position}
    marked = [{**lm, "position_estimated": lm["id"] not in given} for lm in landmarks]
    p_map = solution.T_map_base[:, :3, 3]
    odometry = odometry_in_map(problem, solution.T_map_base)
    paths = [MapPath(label="refined (qrgraph)", colour=BLUE, xy=p_map[:, :2], width_px=1.8)]
    if odometry is not None:
        paths.append(
            MapPath(
                label="odometry, aligned at its first frame",
                colour=PURPLE,
                xy=odometry[:, :2],
                width_px=1.1,
                dash="5 3",
            )
        )
    no_code = np.where(seen[:, None], np.nan, p_map[:, :2])
    plots: list[tuple[str, str, str, str | None]] = []
    sides = [("refined (qrgraph)", BLUE, p_map)]
    if odometry is not None:
        sides.append(("odometry", PURPLE, odometry))
    if not is_planar(*(p for _, _, p in sides)):
        plots.append(("side-view", plot_side_view(sides, landmarks), "Side view", None))
    plots += [
        (
            "residuals-over-time",
            plot_residuals_over_time(
                solution.frame_stamps_ns, rms_px, seen, problem.session_start_ns
            ),
            "Residuals over time",
            None,
        ),
        (
            "landmark-residuals",
            plot_landmark_residuals(landmarks, None),
            "Reprojection error per landmark",
            None,
        ),
        (
            "landmark-sigmas",
            plot_landmark_sigmas(landmarks, "position_sigma_m"),
            "Landmark position uncertainty",
            "Given positions are held to their prior; estimated ones carry the solve's sigma.",
        ),
        ("corner-histogram", plot_corner_histogram(residuals), "Corner residuals", None),
    ]
    info = [f for f in summary["findings"] if f["severity"] == "info"]
    body = f"""{verdict_section(refine_attention(summary, landmarks), info)}
<section id="map"><h2>Map (top view)</h2>{MAP_HINT}
{svg_map(paths, no_code, _refine_marks(marked))}</section>
<section id="plots"><h2>Plots</h2><div class="plots">{_figures(plots)}</div></section>
<section><h2>Solve</h2><ul id="summary">{_solve_items(problem, solution, summary, seen)}</ul>
</section>
<section><h2>Landmarks</h2>
<table id="landmarks"><tr><th>id</th><th>position (m)</th><th>position</th>
<th>sigma (mm)</th><th>size (m)</th><th>views</th><th>RMS (px)</th><th>flags</th></tr>
{_refined_landmark_rows(marked)}</table></section>
{_calibration_section(summary)}
{provenance_section(summary.get("provenance"))}"""
    subtitle = f"{html.escape(summary['recording'])} — frame {html.escape(str(summary['frame']))}"
    return page("qrgraph refine", "qrgraph refine", subtitle, body)
