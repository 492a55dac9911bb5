"""Self-contained ``report.html`` files: tables and matplotlib plots.

:func:`write_report` is the audit's (verdict, online localization, labels, coverage, data);
:func:`refine_report` is refine's (trajectory and map, residuals over time and per landmark,
the landmark table). The plots are PNGs embedded as base64 ``data:`` URIs, so the file opens
offline with no other files and no scripts.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import shlex
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from collections.abc import Sequence

    from matplotlib.figure import Figure

    from qrgraph.evaluation.evaluate import MapComparison, TrajectoryEvaluation
    from qrgraph.evaluation.health import CornerResiduals, OnlineComparison
    from qrgraph.graph.observations import Problem
    from qrgraph.graph.solve import Solution
    from qrgraph.types import Trajectory

F64 = npt.NDArray[np.float64]
NS_PER_S: Final = 1_000_000_000
MAX_MARKERS: Final = 2000
"""Frames drawn as markers in the residuals-over-time plot; a line beyond."""
BAD_FLAGS: Final = ("moved", "size_mismatch", "high_reprojection", "payload_conflict")

_CSS: Final = """
body{font-family:system-ui,sans-serif;margin:2em;max-width:1200px;color:#222}
h1{margin-bottom:0.2em} .ok{background:#dff3df;border-left:6px solid #2a8a2a}
.bad{background:#fbe3e3;border-left:6px solid #c22}
.verdict{padding:0.8em 1.2em;margin:1em 0;font-size:1.1em}
table{border-collapse:collapse;margin:0.5em 0 1.5em} td,th{border:1px solid #ccc;padding:3px 8px}
th{background:#f3f3f3} tr.flagged{background:#fff0f0} .flag{display:inline-block;
padding:0 6px;margin:1px;border-radius:4px;background:#eee;font-size:0.9em}
.flag-moved,.flag-size_mismatch,.flag-high_reprojection,.flag-payload_conflict{background:#c22;color:#fff}
.plots{display:flex;flex-wrap:wrap;gap:1em} figure{margin:0} img{max-width:580px;
border:1px solid #ddd} figcaption{font-size:0.9em;color:#555}
footer{margin-top:2em;font-size:0.9em;color:#555} pre{white-space:pre-wrap}
"""


def _plain(text: object) -> str:
    r"""``text`` as matplotlib shows it verbatim: every ``$`` escaped, so no math text.

    Ids, topics and frame names come from recordings and maps; a ``$`` pair in one would
    start matplotlib's math-text parser, which fails on what is not TeX (``$\foo{$``).
    """
    return str(text).replace("$", r"\$")


def _png_bytes(fig: Figure) -> bytes:
    """The figure as PNG bytes (the figure is closed)."""
    import matplotlib.pyplot as plt  # noqa: PLC0415

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return buffer.getvalue()


def _png(fig: Figure) -> str:
    """The figure as a base64 PNG data URI (the figure is closed)."""
    return "data:image/png;base64," + base64.b64encode(_png_bytes(fig)).decode("ascii")


def _figure(columns: int = 1) -> tuple[Figure, Any]:
    """A figure of ``columns`` axes side by side (one ``Axes``, or an array of them)."""
    import matplotlib as mpl  # noqa: PLC0415

    mpl.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(1, columns, figsize=(6.4 * columns, 4.4))
    return fig, ax


def _top_view(ax: Any, title: str) -> None:  # noqa: ANN401 - a matplotlib Axes
    """Equal scales, map x and y in metres, the title, a grid and the legend."""
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("map x (m)")
    ax.set_ylabel("map y (m)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")


def plot_map(
    landmarks: Sequence[dict[str, Any]],
    refined: Trajectory,
    online: Sequence[OnlineComparison],
    coverage: dict[str, Any],
) -> str:
    """Top view: landmarks (flagged ones red, with their stated position), trajectories."""
    fig, ax = _figure()
    p = refined.positions_xyz
    ax.plot(p[:, 0], p[:, 1], "-", color="#1f5fbf", lw=1.6, label="refined (qrgraph)")
    for o in online:
        ax.plot(
            o.positions_xyz[:, 0],
            o.positions_xyz[:, 1],
            "-",
            lw=0.9,
            alpha=0.8,
            color="#e08a00",
            label=_plain(f"online {o.topic}"),
        )
    for gap in coverage.get("gaps", []):
        a, b = gap.get("from_position_m"), gap.get("to_position_m")
        if a is not None and b is not None:
            ax.plot([a[0], b[0]], [a[1], b[1]], ":", color="#c22", lw=2.5)
    for lm in landmarks:
        moved = "moved" in lm["flags"] and lm.get("images_position_m")
        pos = (
            lm.get("images_position_m")
            if moved
            else lm.get("refined_position_m") or lm.get("stated_position_m")
        )
        if pos is None or pos[0] is None or pos[1] is None:
            continue
        bad = any(f in BAD_FLAGS for f in lm["flags"])
        color = "#c22" if bad else ("#999" if lm["flags"] else "#2a8a2a")
        ax.plot(pos[0], pos[1], "s", color=color, ms=7)
        ax.annotate(_plain(lm["id"]), (pos[0], pos[1]), textcoords="offset points", xytext=(4, 4))
        stated = lm.get("stated_position_m")
        if moved and stated and stated[0] is not None and stated[1] is not None:
            ax.annotate(
                "",
                xy=(stated[0], stated[1]),
                xytext=(pos[0], pos[1]),
                arrowprops={"arrowstyle": "->", "color": "#c22"},
            )
            label = _plain(f"label {lm['id']} says")
            ax.plot(stated[0], stated[1], "x", color="#c22", ms=8, label=label)
    _top_view(ax, "Map: landmarks (red = flagged) and trajectories; dotted = no code in view")
    return _png(fig)


def plot_online_error(online: Sequence[OnlineComparison]) -> str:
    """Online position error over time (and heading error on a second axis)."""
    fig, ax = _figure()
    t0 = min((int(o.stamps_ns[0]) for o in online if o.stamps_ns.size), default=0)
    for o in online:
        t = (o.stamps_ns - t0) / NS_PER_S
        ax.plot(t, o.errors_m, "-", lw=1.2, label=_plain(f"{o.topic} position"))
        for s in o.worst_segments:
            ax.axvspan(
                (s.start_ns - t0) / NS_PER_S, (s.end_ns - t0) / NS_PER_S, color="#c22", alpha=0.1
            )
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position error (m)")
    ax.grid(alpha=0.3)
    if online:
        twin = ax.twinx()
        for o in online:
            twin.plot(
                (o.stamps_ns - t0) / NS_PER_S,
                np.abs(o.heading_errors_deg),
                ":",
                lw=0.8,
                color="#777",
            )
        twin.set_ylabel("|heading error| (deg, dotted)")
        ax.legend(fontsize=8, loc="upper left")
    else:
        ax.text(0.5, 0.5, "no online pose stream", ha="center", transform=ax.transAxes)
    ax.set_title("Online localization error against the refined trajectory")
    return _png(fig)


def plot_landmark_residuals(landmarks: Sequence[dict[str, Any]], threshold_px: float | None) -> str:
    """RMS reprojection error per landmark, flagged ones red (and the audit's threshold)."""
    fig, ax = _figure()
    seen = [lm for lm in landmarks if lm.get("reprojection_rms_px") is not None]
    names = [_plain(lm["id"]) for lm in seen]
    values = [float(lm["reprojection_rms_px"]) for lm in seen]
    colors = ["#c22" if any(f in BAD_FLAGS for f in lm["flags"]) else "#1f5fbf" for lm in seen]
    ax.bar(range(len(values)), values, color=colors)
    ax.set_xticks(range(len(values)), names, rotation=45 if len(names) > 10 else 0)
    if threshold_px is not None:
        ax.axhline(
            threshold_px, color="#c22", ls="--", lw=1, label=f"high_reprojection {threshold_px} px"
        )
        ax.legend(fontsize=8)
    ax.set_ylabel("RMS reprojection error (px)")
    ax.set_xlabel("landmark")
    ax.set_title("Residuals per landmark (red = flagged)")
    ax.grid(alpha=0.3, axis="y")
    return _png(fig)


def plot_corner_histogram(residuals: CornerResiduals) -> str:
    """Histogram of corner residual lengths."""
    fig, ax = _figure()
    mag = residuals.magnitude_px.reshape(-1)
    if mag.size:
        top = max(float(np.percentile(mag, 99.5)), 0.5)
        ax.hist(np.clip(mag, 0, top), bins=40, color="#1f5fbf")
        ax.axvline(float(np.median(mag)), color="k", ls="--", lw=1, label="median")
        ax.legend(fontsize=8)
    ax.set_xlabel("corner residual (px)")
    ax.set_ylabel("corners")
    ax.set_title(f"Corner residuals ({mag.size} corners)")
    ax.grid(alpha=0.3)
    return _png(fig)


def _figures(plots: Sequence[tuple[str, str, str]]) -> str:
    """``<figure>`` elements of ``(name, data URI, caption)`` plots, ids ``plot-NAME``."""
    return "".join(
        f'<figure><img id="plot-{name}" alt="{html.escape(caption)}" src="{uri}">'
        f"<figcaption>{html.escape(caption)}</figcaption></figure>"
        for name, uri, caption in plots
    )


def _fmt(value: Any, digits: int = 3) -> str:  # noqa: ANN401
    if value is None:
        return "-"
    if isinstance(value, list):
        return "(" + ", ".join(_fmt(v, digits) for v in value) + ")"
    if isinstance(value, float):
        return "-" if not math.isfinite(value) else f"{value:.{digits}f}"
    return html.escape(str(value))


def _landmark_rows(landmarks: Sequence[dict[str, Any]]) -> str:
    rows = []
    for lm in landmarks:
        flags = "".join(
            f'<span class="flag flag-{html.escape(f)}">{html.escape(f)}</span>' for f in lm["flags"]
        )
        cls = ' class="flagged"' if any(f in BAD_FLAGS for f in lm["flags"]) else ""
        rows.append(
            f'<tr{cls} data-landmark="{html.escape(str(lm["id"]))}"><td>{_fmt(lm["id"])}</td>'
            f"<td>{flags or 'ok'}</td><td>{_fmt(lm.get('source'))}</td>"
            f"<td>{_fmt(lm.get('observations'))}</td>"
            f"<td>{_fmt(lm.get('reprojection_rms_px'), 2)}</td>"
            f"<td>{_fmt(lm.get('moved_distance_m'))}</td><td>{_fmt(lm.get('moved_nsigma'), 1)}</td>"
            f"<td>{_fmt(lm.get('stated_size_m'))}</td><td>{_fmt(lm.get('images_size_m'))}</td>"
            f"<td>{_fmt(lm.get('view_spread_deg'), 0)}</td>"
            f"<td>{html.escape('; '.join(lm.get('notes', [])))}</td></tr>"
        )
    return "".join(rows)


def _online_rows(online: Sequence[dict[str, Any]]) -> str:
    rows = []
    for o in online:
        worst = "; ".join(
            f"{s['duration_s']:.1f} s, RMS {s['rms_m']:.3f} m, max {s['max_m']:.3f} m"
            for s in o["worst_segments"]
        )
        rows.append(
            f"<tr><td>{_fmt(o['topic'])}</td><td>{_fmt(o['compared_count'])}</td>"
            f"<td>{_fmt(o['position_rmse_m'])}</td><td>{_fmt(o['position_max_m'])}</td>"
            f"<td>{_fmt(o['heading_rmse_deg'], 2)}</td><td>{html.escape(worst)}</td></tr>"
        )
    return "".join(rows)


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
        items.append(_misfit_item(data["odometry_misfit"]))
    for cam, calib in data["calibration"].items():
        items.append(
            f"Camera {html.escape(cam)}: corner residual median centre"
            f" {_fmt(calib.get('inner_median_px'), 2)} px, border"
            f" {_fmt(calib.get('outer_median_px'), 2)} px"
            + (" — <b>calibration suspect</b>" if calib["suspect"] else "")
        )
    items.extend(
        html.escape(f"warning: {f['message']}")
        for f in data["findings"]
        if f["severity"] != "info"
    )
    return "".join(f"<li>{i}</li>" for i in items)


def _odometry_item(odometry: dict[str, Any]) -> str:
    """One line on the fitted odometry errors (``summary.json`` ``odometry_calibration``)."""
    applied = ", ".join(odometry["applied"]) or "none (nothing significant)"
    return (
        f"Odometry against the refined trajectory: distances"
        f" {100 * odometry['scale_error']:+.2f} %"
        f" (sigma {100 * odometry['scale_error_sigma']:.2f}),"
        f" turns {100 * odometry['yaw_scale_error']:+.2f} %"
        f" (sigma {100 * odometry['yaw_scale_error_sigma']:.2f}), yaw drift"
        f" {odometry['yaw_rate_bias_deg_s']:+.3f} deg/s"
        f" (sigma {odometry['yaw_rate_bias_sigma_deg_s']:.3f}); taken out: {applied}"
    )


def _misfit_item(misfit: dict[str, Any]) -> str:
    """One line on the odometry's residuals (``summary.json`` ``odometry_misfit``)."""

    def axes(values: list[float]) -> str:
        return "/".join(f"{v:.1f}" for v in values)

    return (
        f"Odometry residuals between frames that see a code ({misfit['edges']} edges, robust"
        f" RMS in sigmas, x/y/z): rotation {axes(misfit['rotation_rms_sigmas'])}, translation"
        f" {axes(misfit['translation_rms_sigmas'])}; about 1 where its noise model fits"
        + (" — <b>noise model too confident?</b>" if misfit["flagged"] else "")
    )


def _calibration_section(document: dict[str, Any]) -> str:
    """Published against estimated calibration and time offsets, when refine estimated them."""
    rows = "".join(
        f"<tr><td>{html.escape(entry['camera'])}</td><td>{name}</td>"
        f"<td>{_fmt(row['published'], 4)}</td><td>{_fmt(row['estimated'], 4)}</td>"
        f"<td>{_fmt(row['sigma'], 4)}</td><td>{_fmt(row['off_sigmas'], 1)}</td>"
        f"<td>{'published' if row['held'] else 'estimate'}</td></tr>"
        for entry in document.get("calibration", [])
        for name, row in entry["intrinsics"].items()
    )
    offsets = "".join(
        f"<li>camera {html.escape(o['camera'])}: image stamps {_fmt(o['offset_ms'], 2)} ms"
        f" after capture (sigma {_fmt(o['sigma_ms'], 2)} ms)</li>"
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


def _provenance_section(provenance: dict[str, Any] | None) -> str:
    """A closed ``<details>`` footer of the ``provenance`` of summary.json or audit.json.

    The qrgraph version, the command line, the run's time, the input files' SHA-256 and the
    options.
    """
    if not provenance:
        return ""
    command = provenance.get("command_line")
    said = "(a library call: no command line)" if command is None else shlex.join(command)
    given = provenance.get("input", {})
    files = "".join(
        f"<tr><td>{html.escape(str(f['name']))}</td><td>{_fmt(f['size_bytes'])}</td>"
        f"<td><code>{html.escape(str(f['sha256']))}</code></td></tr>"
        for f in given.get("files", [])
    )
    options = json.dumps(provenance.get("options"), indent=1, sort_keys=True)
    version, when = provenance.get("qrgraph_version"), provenance.get("run_utc")
    return f"""<footer><details id="provenance">
<summary>Provenance: qrgraph {_fmt(version)}, run {_fmt(when)} (UTC)</summary>
<ul><li>command line: <code>{html.escape(said)}</code></li>
<li>recording: {_fmt(given.get("recording"))}</li></ul>
<table id="input-files"><tr><th>input file</th><th>bytes</th><th>sha256</th></tr>{files}</table>
<p>options:</p><pre id="options">{html.escape(options)}</pre>
</details></footer>"""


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
    plots = [
        ("map", plot_map(landmarks, refined, online, document["coverage"]), "Map"),
        ("online-error", plot_online_error(online), "Online error over time"),
        ("landmark-residuals", plot_landmark_residuals(landmarks, threshold), "Residuals"),
        ("corner-histogram", plot_corner_histogram(residuals), "Corner residuals"),
    ]
    figures = _figures(plots)
    cls = "ok" if verdict["healthy"] else "bad"
    headline = (
        "Healthy: nothing needs attention"
        if verdict["healthy"]
        else f"Needs attention: {len(verdict['reasons'])} finding(s)"
    )
    reasons = "".join(f"<li>{html.escape(r)}</li>" for r in verdict["reasons"])
    cov = document["coverage"]
    gaps = "".join(
        f"<tr><td>{(g['start_ns'] - cov_start) / NS_PER_S:.1f}</td><td>{g['duration_s']:.1f}</td>"
        f"<td>{g['frames_without_code']}</td><td>{_fmt(g.get('from_position_m'))}</td>"
        f"<td>{_fmt(g.get('to_position_m'))}</td></tr>"
        for cov_start in [cov.get("first_frame_ns", 0)]
        for g in cov.get("gaps", [])
    )
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>qrgraph audit</title>
<style>{_CSS}</style></head><body>
<h1>qrgraph deployment audit</h1>
<p>{html.escape(document["recording"])} — frame {html.escape(str(document["frame"]))}</p>
<div id="verdict" class="verdict {cls}"><b>{html.escape(headline)}</b><ul>{reasons}</ul></div>
<div class="plots">{figures}</div>
<h2>Online localization</h2>
<table id="online"><tr><th>topic</th><th>poses compared</th><th>RMSE (m)</th><th>max (m)</th>
<th>heading RMSE (deg)</th><th>worst segments</th></tr>{_online_rows(document["online"])}</table>
<h2>Landmarks</h2>
<table id="landmarks"><tr><th>id</th><th>flags</th><th>source</th><th>views</th>
<th>RMS (px)</th><th>label vs images (m)</th><th>sigmas</th><th>printed size (m)</th>
<th>images' size (m)</th><th>view spread (deg)</th><th>notes</th></tr>
{_landmark_rows(landmarks)}</table>
<h2>Coverage</h2>
<p>{cov.get("frames_with_code", 0)} of {cov.get("frames", 0)} frames had a code in view;
{_fmt(cov.get("time_without_code_s"), 1)} s without a code
(gaps over {_fmt(cov.get("min_gap_s"), 1)} s),
longest {_fmt(cov.get("longest_gap_s"), 1)} s.</p>
<table id="coverage"><tr><th>start (s from first frame)</th><th>duration (s)</th><th>frames</th>
<th>from (m)</th><th>to (m)</th></tr>{gaps}</table>
<h2>Data problems</h2><ul id="data-problems">{_data_items(document)}</ul>
{_calibration_section(document)}
{_provenance_section(document.get("provenance"))}
</body></html>
"""


# --------------------------------------------------------------------------- refine's report


def plot_refined_map(
    positions_xyz: F64, seen: npt.NDArray[np.bool_], landmarks: Sequence[dict[str, Any]]
) -> str:
    """Top view: the refined trajectory (dark where a code is in view) and the landmarks.

    Landmarks whose position a payload or the map gave are green, estimated ones blue with
    a circle of 3 sigma (largest axis) drawn to scale. Lines, not markers, so that a
    session of 100k frames draws as fast as a short one.
    """
    import matplotlib.patches as mpatches  # noqa: PLC0415

    fig, ax = _figure()
    p = positions_xyz
    ax.plot(p[:, 0], p[:, 1], "-", color="#f0a0a0", lw=2.2, label="no code in view (odometry)")
    with_code = np.where(seen[:, None], p[:, :2], np.nan)
    ax.plot(with_code[:, 0], with_code[:, 1], "-", color="#1f5fbf", lw=1.4, label="code in view")
    for lm in landmarks:
        x, y = lm["position_m"][:2]
        estimated = lm["position_estimated"]
        color = "#c22" if lm["flags"] else ("#1f5fbf" if estimated else "#2a8a2a")
        ax.plot(x, y, "s", color=color, ms=7)
        sigma = lm.get("position_sigma_m")
        text = str(lm["id"])
        if estimated and sigma is not None:
            ax.add_patch(mpatches.Circle((x, y), 3 * sigma, fill=False, color=color, lw=0.8))
            text += f" ±{1e3 * sigma:.0f} mm"
        if lm["size_estimated"]:
            text += f", {1e3 * lm['size_m']:.0f} mm wide"
        ax.annotate(_plain(text), (x, y), textcoords="offset points", xytext=(4, 4), fontsize=8)
    _top_view(ax, "Trajectory and landmarks (green: position given; blue: estimated, ring 3 sigma)")
    return _png(fig)


def plot_residuals_over_time(
    stamps_ns: npt.NDArray[np.int64], rms_px: F64, seen: npt.NDArray[np.bool_]
) -> str:
    """RMS corner residual of each frame over time; stretches without a code shaded.

    Markers for up to :data:`MAX_MARKERS` frames, a line beyond (as fast for 100k frames).
    """
    fig, ax = _figure()
    t = (stamps_ns - stamps_ns[0]) / NS_PER_S if stamps_ns.size else np.zeros(0)
    style = ".-" if seen.sum() <= MAX_MARKERS else "-"
    ax.plot(
        t, np.where(seen, rms_px, np.nan), style, color="#1f5fbf", ms=3, lw=0.6, label="frame RMS"
    )
    if seen.any():
        median = float(np.median(rms_px[seen]))
        ax.axhline(median, color="k", ls="--", lw=1, label=f"median {median:.2f} px")
    # one shaded span per run of frames without a code
    edges = np.flatnonzero(np.diff(np.concatenate([[0], (~seen).astype(np.int8), [0]])))
    for k, (a, b) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
        ax.axvspan(
            t[a],
            t[b - 1],
            color="#f0a0a0",
            alpha=0.5,
            lw=0,
            label="no code in view (odometry only)" if k == 0 else None,
        )
    ax.set_xlabel("time from the first frame (s)")
    ax.set_ylabel("RMS corner residual (px)")
    ax.set_title("Reprojection residuals over time")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    return _png(fig)


def _refined_landmark_rows(landmarks: Sequence[dict[str, Any]]) -> str:
    rows = []
    for lm in landmarks:
        flags = "".join(f'<span class="flag">{html.escape(f)}</span>' for f in lm["flags"])
        sigma = lm.get("position_sigma_m")
        size = _fmt(lm["size_m"])
        if lm["size_estimated"]:
            size += f" ± {_fmt(lm.get('size_sigma_m'), 4)} (estimated)"
        rows.append(
            f'<tr data-landmark="{html.escape(str(lm["id"]))}"><td>{_fmt(lm["id"])}</td>'
            f"<td>{_fmt(lm['position_m'])}</td>"
            f"<td>{'estimated' if lm['position_estimated'] else 'given'}</td>"
            f"<td>{_fmt(None if sigma is None else 1e3 * sigma, 1)}</td><td>{size}</td>"
            f"<td>{_fmt(lm['observations'])}</td><td>{_fmt(lm['reprojection_rms_px'], 2)}</td>"
            f"<td>{flags or 'ok'}</td></tr>"
        )
    return "".join(rows)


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
    plots = [
        ("map", plot_refined_map(solution.T_map_base[:, :3, 3], seen, marked), "Map"),
        (
            "residuals-over-time",
            plot_residuals_over_time(solution.frame_stamps_ns, rms_px, seen),
            "Residuals over time",
        ),
        ("landmark-residuals", plot_landmark_residuals(landmarks, None), "Residuals per landmark"),
        ("corner-histogram", plot_corner_histogram(residuals), "Corner residuals"),
    ]
    figures = _figures(plots)
    counts, solver = summary["counts"], summary["solver"]
    items = [
        (
            f"{counts['frames']} frames placed, {int(seen.sum())} of them seeing a code;"
            f" {counts['landmarks']} landmarks ({len(given)} with a given position,"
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
        items.append(_misfit_item(summary["odometry_misfit"]))
    sigmas = [v for v in summary.get("frame_sigmas", {}).get("position_m", []) if v is not None]
    if sigmas:
        items.append(
            f"Pose uncertainty of {len(sigmas)} sampled frames (1 sigma, largest axis): median"
            f" {1000 * float(np.median(sigmas)):.1f} mm, largest {1000 * max(sigmas):.1f} mm"
        )
    items.extend(
        html.escape(f"warning: {f['message']}")
        for f in summary["findings"]
        if f["severity"] != "info"
    )
    listed = "".join(f"<li>{i}</li>" for i in items)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>qrgraph refine</title>
<style>{_CSS}</style></head><body>
<h1>qrgraph refine</h1>
<p>{html.escape(summary["recording"])} — frame {html.escape(str(summary["frame"]))}</p>
<ul id="summary">{listed}</ul>
<div class="plots">{figures}</div>
<h2>Landmarks</h2>
<table id="landmarks"><tr><th>id</th><th>position (m)</th><th>position</th>
<th>sigma (mm)</th><th>size (m)</th><th>views</th><th>RMS (px)</th><th>flags</th></tr>
{_refined_landmark_rows(marked)}</table>
{_calibration_section(summary)}
{_provenance_section(summary.get("provenance"))}
</body></html>
"""


# --------------------------------------------------------------------------- evaluate --plot


def trajectory_evaluation_png(
    evaluation: TrajectoryEvaluation, estimate: Trajectory, reference: Trajectory
) -> bytes:
    """Top view of both trajectories (the estimate aligned) and the errors over time."""
    a = evaluation.association
    fig, (top, errors) = _figure(2)
    ref = reference.positions_xyz
    est = evaluation.S_ref_est.apply_points(estimate.positions_xyz)
    top.plot(ref[:, 0], ref[:, 1], "-", color="#888", lw=2.0, label="reference")
    top.plot(est[:, 0], est[:, 1], "-", color="#1f5fbf", lw=1.0, label="estimate")
    _top_view(top, f"Trajectories (alignment: {evaluation.alignment})")
    t = (a.stamps_ns - a.stamps_ns[0]) / NS_PER_S if len(a) else np.zeros(0)
    errors.plot(t, 1e3 * evaluation.ate_errors_m, "-", color="#1f5fbf", lw=1.0)
    errors.set_xlabel("time from the first associated pose (s)")
    errors.set_ylabel("position error (mm)", color="#1f5fbf")
    errors.set_title(
        f"Error over time: ATE RMSE {1e3 * evaluation.ate_m.rmse:.1f} mm,"
        f" heading RMSE {evaluation.heading_deg.rmse:.2f} deg"
    )
    errors.grid(alpha=0.3)
    heading = errors.twinx()
    heading.plot(t, evaluation.heading_errors_deg, "-", color="#e08a00", lw=0.8)
    heading.set_ylabel("heading error (deg)", color="#e08a00")
    return _png_bytes(fig)


def map_comparison_png(comparison: MapComparison) -> bytes:
    """Position error per landmark, and the size error where both maps give a size."""
    fig, (positions, sizes) = _figure(2)
    names = [_plain(e.landmark_id) for e in comparison.landmarks]
    ticks = range(len(names))
    values = [
        np.nan if e.position_error_m is None else 1e3 * e.position_error_m
        for e in comparison.landmarks
    ]
    positions.bar(ticks, values, color="#1f5fbf")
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
    return _png_bytes(fig)
