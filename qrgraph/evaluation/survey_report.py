"""The survey's ``report.html``: the site map with each session's coverage, and what changed.

:func:`survey_report` renders ``survey.json``'s document and the sessions' refined positions
in the refine and audit reports' page (:func:`~qrgraph.evaluation.report_common.page`): a
verdict, the interactive top view (every site landmark with its 3-sigma ring, a moved
label at each of its places joined by an arrow with the distance, ``missing`` and ``new``
labels marked, each session's trajectory in its own colour; against a ``--map``, a label
moved since it at its map place too, joined by an arrow, and a map label missing at its map
place), a table per session and a table per landmark (and one of the map's labels against
the site), and the provenance. Colours keep their meaning: red flagged (moved, missing), grey
caution (new), green ok; the sessions take :data:`SESSION_COLOURS`.
"""

from __future__ import annotations

import html
import itertools
import math
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import numpy.typing as npt

from qrgraph.evaluation.report_common import (
    SESSION_COLOURS,
    SURVEY_BAD_FLAGS,
    SURVEY_CAUTION_FLAGS,
    fmt,
    landmark_status,
    page,
    provenance_section,
)
from qrgraph.evaluation.report_svg import MapArrow, MapMark, MapPath, svg_map
from qrgraph.evaluation.report_verdict import (
    finding_details,
    flag_chips,
    headline,
    mm,
    verdict_section,
)

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

F64 = npt.NDArray[np.float64]

RANK: Final = {
    "moved_between_sessions": 1,
    "moved_since_map": 1,
    "missing": 2,
    "new": 3,
    "session_fits_badly": 4,
}
"""The verdict's order: errors (0), these kinds, then other warnings (5)."""
DASHES: Final = (None, "6 3", "2 3", "8 3 2 3")
"""A session's line after each round of :data:`SESSION_COLOURS`."""
MAP_HINT: Final = (
    '<p class="hint">Wheel or +/&minus; to zoom, drag to pan; hover a landmark, an arrow or a'
    " trajectory (or its row in a table) for its details.</p>"
)
LEGEND_TEXTS: Final = (
    "flagged: " + ", ".join(SURVEY_BAD_FLAGS),
    "caution: " + ", ".join(SURVEY_CAUTION_FLAGS) + " (seen for the first time)",
)


def session_style(k: int) -> tuple[str, str | None, float]:
    """The colour, dash and width (px) of the ``k``-th session's line.

    Earlier sessions are drawn wider, under the later ones, so that a path two sessions
    drove alike shows both colours.
    """
    n = len(SESSION_COLOURS)
    return SESSION_COLOURS[k % n], DASHES[(k // n) % len(DASHES)], max(1.4, 4.2 - 1.4 * k)


def _place_text(lm: dict[str, Any], places: int) -> str:
    """A landmark's label on the map: its id, and the sessions of its place if it has many."""
    if places < 2:
        return str(lm["id"])
    first, last = lm["sessions"][0], lm["sessions"][-1]
    return f"{lm['id']} ({first})" if first == last else f"{lm['id']} ({first} to {last})"


def _agreement(lm: dict[str, Any]) -> list[str]:
    return [
        f"{a['session']} vs {a['against']}: {1000 * a['distance_m']:.1f} mm (chi2 {a['chi2']:.1f})"
        + (" (moved)" if a.get("moved") else "")
        for a in lm.get("agreement", [])
    ]


def _position(lm: dict[str, Any]) -> str:
    """A landmark's position for a table or tip, millimetres shown, no ``-0.000``."""
    return fmt([0.0 if abs(v) < 5e-4 else float(v) for v in lm["position_m"]])


def _num(value: Any, digits: int) -> str:  # noqa: ANN401 - a JSON number or None
    return html.unescape(fmt(value if value is None else float(value), digits))


def _landmark_tip(lm: dict[str, Any], places: int) -> str:
    given = "given" if lm.get("position_given") else "estimated"
    size = f"{_num(lm['size_m'], 3)} m" + (
        f" ± {_num(mm(lm.get('size_sigma_m')), 1)} mm (estimated)" if lm["size_estimated"] else ""
    )
    where = f", place {lm['place'] + 1} of {places}" if places > 1 else ""
    lines = [
        f"landmark {lm['id']} ({lm['family']}){where}" + (" — current" if lm["current"] else ""),
        "flags: " + (", ".join(lm["flags"]) or "none"),
        f"position ({given}): {html.unescape(_position(lm))} m",
        (
            f"sigma (1 sigma, largest axis): {_num(mm(lm.get('position_sigma_m')), 1)} mm,"
            f" orientation {_num(_deg(lm.get('orientation_sigma_rad')), 2)} deg"
        ),
        f"size: {size}",
        f"seen by: {', '.join(lm['sessions'])} ({lm['observations']} views)",
        *(f"agreement {a}" for a in _agreement(lm)),
    ]
    return "\n".join(lines)


def _deg(value: float | None) -> float | None:
    return None if value is None else math.degrees(value)


def _session_tip(session: dict[str, Any], flags: Sequence[str]) -> str:
    fit, counts = session["fit_to_map"], session["summary"]
    local = session.get("local_frame")
    lines = [
        f"session {session['name']}: {session['recording']}",
        (
            f"frames: {_num(counts.get('frames'), 0)}, detections used:"
            f" {_num(counts.get('detections_used'), 0)} of {_num(counts.get('detections'), 0)}"
        ),
        f"landmarks seen: {len(session['landmarks_seen'])}",
        (
            f"fit to the map: RMS {_num(mm(fit.get('position_rms_m')), 1)} mm, max"
            f" {_num(mm(fit.get('position_max_m')), 1)} mm, mean chi2"
            f" {_num(fit.get('chi2_mean'), 2)}"
        ),
        "frame: "
        + (
            "map"
            if local is None
            else f"local (anchored on {local['anchor']}), placed through"
            f" {', '.join(local['placed_through'])}"
        ),
        "flags: " + (", ".join(flags) or "none"),
    ]
    return "\n".join(lines)


def _map_tip(row: dict[str, Any]) -> str:
    """A map label's tip: its map place and what the site made of it."""
    lines = [
        f"landmark {row['id']} ({row['family']}) in the map: {row['status']}",
        (
            f"map position: {html.unescape(_position(row))} m,"
            f" sigma {_num(mm(row.get('position_sigma_m')), 1)} mm"
        ),
    ]
    if row.get("displacement_m") is not None:
        lines.append(
            f"moved {100 * float(row['distance_m']):.1f} cm (chi2 {_num(row['chi2'], 0)}); seen"
            f" there by {row['first_session']}"
        )
    if row.get("frames_in_view"):
        seen = ", ".join(f"{k} ({n} frames)" for k, n in row["frames_in_view"].items())
        lines.append(f"in view of: {seen}, not seen")
    return "\n".join(lines)


def _map_marks(since: dict[str, Any] | None) -> tuple[list[MapMark], list[MapArrow]]:
    """The map place of each label moved or missing since the map, and a moved one's arrow."""
    marks: list[MapMark] = []
    arrows: list[MapArrow] = []
    for row in (since or {}).get("labels", []):
        if row["status"] not in ("moved_since_map", "missing"):
            continue
        ident, (x, y) = str(row["id"]), row["position_m"][:2]
        sigma = row.get("position_sigma_m")
        marks.append(
            MapMark(
                landmark_id=ident,
                x=float(x),
                y=float(y),
                status="flagged",
                estimated=False,
                tip=_map_tip(row),
                ring_m=None if sigma is None else 3 * float(sigma),
                text=f"{ident} (map)",
                badge="missing" if row["status"] == "missing" else None,
            )
        )
        if row["status"] == "moved_since_map":
            d, end = row["displacement_m"], row["site_position_m"]
            arrows.append(
                MapArrow(
                    start_xy=(float(x), float(y)),
                    end_xy=(float(end[0]), float(end[1])),
                    label=f"{100 * float(row['distance_m']):.1f} cm",
                    tip=(
                        f"landmark {ident} moved {100 * float(row['distance_m']):.1f} cm"
                        f" ({', '.join(f'{v:+.3f}' for v in d)} m in map) since the map; session"
                        f" {row['first_session']} sees it there"
                    ),
                    key=ident,
                )
            )
    return marks, arrows


def _marks(landmarks: Sequence[dict[str, Any]]) -> tuple[list[MapMark], list[MapArrow]]:
    """Every site landmark on the map, and an arrow from each moved label's place to its next."""
    places: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for lm in landmarks:
        places.setdefault((lm["family"], str(lm["id"])), []).append(lm)
    marks, arrows = [], []
    for lm in landmarks:
        n = len(places[(lm["family"], str(lm["id"]))])
        flags = lm["flags"]
        marks.append(
            MapMark(
                landmark_id=str(lm["id"]),
                x=float(lm["position_m"][0]),
                y=float(lm["position_m"][1]),
                status=landmark_status(flags),
                estimated=not lm.get("position_given", False),
                tip=_landmark_tip(lm, n),
                ring_m=None
                if lm.get("position_sigma_m") is None
                else 3 * float(lm["position_sigma_m"]),
                text=_place_text(lm, n),
                badge="missing" if "missing" in flags else "new" if "new" in flags else None,
            )
        )
    for (_, ident), group in places.items():
        for before, after in itertools.pairwise(group):
            d = np.asarray(after["position_m"]) - np.asarray(before["position_m"])
            distance = float(np.linalg.norm(d))
            arrows.append(
                MapArrow(
                    start_xy=(float(before["position_m"][0]), float(before["position_m"][1])),
                    end_xy=(float(after["position_m"][0]), float(after["position_m"][1])),
                    label=f"{100 * distance:.1f} cm",
                    tip=(
                        f"landmark {ident} moved {100 * distance:.1f} cm"
                        f" ({', '.join(f'{v:+.3f}' for v in d)} m in map) between session"
                        f" {before['sessions'][-1]} and session {after['sessions'][0]}"
                    ),
                    key=ident,
                )
            )
    return marks, arrows


def _paths(
    sessions: Sequence[dict[str, Any]],
    positions: Mapping[str, F64],
    flags: Mapping[str, list[str]],
) -> list[MapPath]:
    out = []
    for k, session in enumerate(sessions):
        colour, dash, width = session_style(k)
        local = session.get("local_frame") is not None
        out.append(
            MapPath(
                label=f"session {session['name']}"
                + (" (placed through shared labels)" if local else ""),
                colour=colour,
                xy=np.asarray(positions[session["name"]], dtype=np.float64)[:, :2],
                width_px=width,
                dash=dash,
                tip=_session_tip(session, flags.get(session["name"], [])),
                key=f"session:{session['name']}",
            )
        )
    return out


def attention(document: dict[str, Any]) -> list[tuple[str, str]]:
    """What needs attention in a survey, ranked (:data:`RANK`), as ``(headline, details)``."""
    ranked: list[tuple[int, str, str]] = []
    for f in document["findings"]:
        if f["severity"] == "info":
            continue
        data = f.get("data") or {}
        kind, subject = f["kind"], html.escape(str(f.get("subject", "")))
        if kind == "moved_between_sessions":
            head = (
                f"label <b>{subject}</b> moved {100 * float(data['distance_m']):.1f} cm between"
                f" sessions {html.escape(str(data['previous_session']))} and"
                f" {html.escape(str(data['first_session']))}"
            )
        elif kind == "moved_since_map":
            head = (
                f"label <b>{subject}</b> moved {100 * float(data['distance_m']):.1f} cm since the"
                f" map (seen there by {html.escape(str(data['first_session']))})"
            )
        elif kind == "missing" and data.get("since_map"):
            head = (
                f"label <b>{subject}</b> missing since the map: not seen by"
                f" {html.escape(', '.join(map(str, data['not_seen_by'])))}, which had its map"
                " place in view"
            )
        elif kind == "new" and data.get("since_map"):
            head = (
                f"label <b>{subject}</b> new since the map: first seen by"
                f" {html.escape(str(data['first_session']))}, not in the map"
            )
        elif kind == "missing":
            head = (
                f"label <b>{subject}</b> missing: not seen by"
                f" {html.escape(', '.join(map(str, data['not_seen_by'])))}, which had it in view"
                f" (last seen by {html.escape(str(data['last_seen_session']))})"
            )
        elif kind == "new":
            head = (
                f"label <b>{subject}</b> new: first seen by"
                f" {html.escape(str(data['first_session']))}, not by"
                f" {html.escape(', '.join(map(str, data['not_seen_by'])))}, which had it in view"
            )
        elif kind == "session_fits_badly":
            head = (
                f"session <b>{subject}</b> fits the map badly: RMS"
                f" {fmt(mm(data.get('position_rms_m')), 1)} mm, mean chi2"
                f" {fmt(data.get('chi2_mean'), 1)}"
            )
        else:
            head = f"{f['severity']}: {headline(f['message'])}"
        rank = 0 if f["severity"] == "error" else RANK.get(kind, 5)
        ranked.append((rank, head, finding_details(f)))
    ranked.sort(key=lambda r: r[0])
    return [(head, more) for _, head, more in ranked]


def _session_notes(document: dict[str, Any]) -> dict[str, list[tuple[str, str]]]:
    """Per session, its notes as ``(flag class, text)``.

    It fits the map badly (red), it was placed from a local frame, or it did not see labels
    it had in view (grey).
    """
    out: dict[str, list[tuple[str, str]]] = {s["name"]: [] for s in document["sessions"]}
    unseen: dict[str, list[str]] = {name: [] for name in out}
    for f in document["findings"]:
        data = f.get("data") or {}
        if f["kind"] in ("missing", "new"):
            for name in data.get("not_seen_by", []):
                if name in unseen:
                    unseen[name].append(str(f.get("subject", "")))
        elif f.get("subject") in out and f["kind"] in ("session_fits_badly", "session_placed"):
            kind = "session_fits_badly" if f["kind"] == "session_fits_badly" else "note"
            text = "fits the map badly" if kind == "session_fits_badly" else "local frame"
            out[str(f["subject"])].append((kind, text))
    for name, ids in unseen.items():
        if ids:
            out[name].append(("note", f"did not see {len(ids)} label(s) in view: {', '.join(ids)}"))
    return out


def _chips(notes: Sequence[tuple[str, str]]) -> str:
    return "".join(
        f'<span class="flag flag-{html.escape(kind)}">{html.escape(text)}</span>'
        for kind, text in notes
    )


def _session_rows(
    sessions: Sequence[dict[str, Any]], notes: Mapping[str, list[tuple[str, str]]]
) -> str:
    rows = []
    for k, s in enumerate(sessions):
        colour, dash, _ = session_style(k)
        fit, counts, local = s["fit_to_map"], s["summary"], s.get("local_frame")
        dashed = f' stroke-dasharray="{dash}"' if dash else ""
        swatch = (
            f'<svg class="sw" viewBox="0 0 24 10"><line x1="0" y1="5" x2="24" y2="5"'
            f' stroke="{colour}" stroke-width="2.5"{dashed}/></svg>'
        )
        frame = (
            "map"
            if local is None
            else f"local ({html.escape(str(local['anchor']))}), placed through"
            f" {html.escape(', '.join(local['placed_through']))}"
        )
        mine = notes[s["name"]]
        bad = any(kind == "session_fits_badly" for kind, _ in mine)
        name = html.escape(s["name"])
        rows.append(
            f'<tr data-landmark="session:{name}"{" class=flagged" if bad else ""}'
            f' data-tip="{html.escape(_session_tip(s, [t for _, t in mine]))}">'
            f'<td class="id">{swatch}{name}</td><td class="path">{fmt(s["recording"])}</td>'
            f'<td class="num">{fmt(counts.get("frames"))}</td>'
            f'<td class="num">{fmt(counts.get("detections_used"))} /'
            f" {fmt(counts.get('detections'))}</td>"
            f'<td class="num">{len(s["landmarks_seen"])}</td><td>{frame}</td>'
            f'<td class="num">{fmt(mm(fit.get("position_rms_m")), 1)} /'
            f" {fmt(mm(fit.get('position_max_m')), 1)}</td>"
            f'<td class="num">{fmt(fit.get("chi2_mean"), 2)}</td>'
            f'<td class="num">{fmt(s.get("refine_s"), 1)}</td>'
            f"<td>{_chips(mine) or 'ok'}</td></tr>"
        )
    return "".join(rows)


def _landmark_rows(landmarks: Sequence[dict[str, Any]]) -> str:
    count: dict[tuple[str, str], int] = {}
    for lm in landmarks:
        key = (lm["family"], str(lm["id"]))
        count[key] = count.get(key, 0) + 1
    families = len({lm["family"] for lm in landmarks}) > 1
    rows = []
    for lm in landmarks:
        n = count[(lm["family"], str(lm["id"]))]
        status = landmark_status(lm["flags"])
        cls = "" if status == "ok" else f' class="{status}"'
        size = fmt(lm["size_m"])
        if lm["size_estimated"]:
            size += f" ± {fmt(mm(lm.get('size_sigma_m')), 1)} mm"
        place = f"{lm['place'] + 1} of {n}" + (", current" if lm["current"] and n > 1 else "")
        ident = fmt(lm["id"]) + (f" ({fmt(lm['family'])})" if families else "")
        given = "given" if lm.get("position_given") else "estimated"
        rows.append(
            f'<tr data-landmark="{html.escape(str(lm["id"]))}"{cls}'
            f' data-tip="{html.escape(_landmark_tip(lm, n))}">'
            f'<td class="id">{ident}</td><td>{place}</td>'
            f"<td>{flag_chips(lm['flags']) or 'ok'}</td>"
            f'<td class="num">{_position(lm)} {given}</td>'
            f'<td class="num">{fmt(mm(lm.get("position_sigma_m")), 1)}</td><td>{size}</td>'
            f"<td>{html.escape(', '.join(lm['sessions']))} ({fmt(lm['observations'])})</td>"
            f"<td>{'<br>'.join(map(html.escape, _agreement(lm))) or '-'}</td></tr>"
        )
    return "".join(rows)


def _since_section(since: dict[str, Any] | None) -> str:
    """The table of the map's labels (and the new ones) against the site; none without a map."""
    if since is None:
        return ""
    rows = []
    for row in since["labels"]:
        status = str(row["status"])
        flagged = status in ("moved_since_map", "missing")
        cls = ' class="flagged"' if flagged else ' class="caution"' if status == "new" else ""
        seen = ", ".join(f"{k} ({n})" for k, n in row.get("frames_in_view", {}).items())
        off_mm = None if row["distance_m"] is None else 1000 * row["distance_m"]
        held = "-" if row["status"] in ("missing", "not_in_view", "not_checked", "new") else None
        held = held or ("held" if row.get("map_prior_held") else "left out")
        rows.append(
            f'<tr data-landmark="{html.escape(str(row["id"]))}"{cls}>'
            f'<td class="id">{fmt(row["id"])}</td>'
            f"<td>{flag_chips([status]) if flagged or status == 'new' else fmt(status)}</td>"
            f'<td class="num">{"-" if row["position_m"] is None else _position(row)}</td>'
            f'<td class="num">{fmt(mm(row.get("position_sigma_m")), 1)}</td>'
            f'<td class="num">{fmt(off_mm, 1)}</td><td class="num">{fmt(row.get("chi2"), 1)}</td>'
            f"<td>{fmt(row.get('first_session'))}</td><td>{held}</td>"
            f"<td>{html.escape(seen) or '-'}</td></tr>"
        )
    counts = ", ".join(f"{n} {html.escape(k)}" for k, n in since["counts"].items())
    return f"""<section id="since-map"><h2>Since the map</h2>
<p>The map given ({fmt(since["map"])}): {counts}. A label is moved since the map when its first
place is off the map's beyond both sigmas (chi-square, 3 dof, above the moved-label test) and
by more than its least distance; the sessions were refined without its map position (left
out), so its views alone place it. A label held at its map position is compared with its prior
in the solve. A map label no session saw is missing when a session had its map place in
view.</p><div class="scroll">
<table id="since"><tr><th>id</th><th>status</th><th>map position (m)</th><th>map sigma (mm)</th>
<th>off the map (mm)</th><th>chi2</th><th>seen first by</th><th>map position in refines</th>
<th>in view of (frames), not seen</th></tr>
{"".join(rows)}</table></div></section>"""


CSS: Final = """
.scroll{overflow-x:auto;max-width:100%} td.path{word-break:break-all;min-width:8em}
.flag-note{background:#999;color:#fff;white-space:normal}
"""


def survey_report(document: dict[str, Any], positions: Mapping[str, F64]) -> str:
    """The text of ``report.html`` for a ``survey.json`` ``document``.

    ``positions`` holds each session's refined base positions (N, 3) in map, by name.
    """
    sessions, landmarks = document["sessions"], document["landmarks"]
    notes = _session_notes(document)
    flags = {name: [text for _, text in mine] for name, mine in notes.items()}
    marks, arrows = _marks(landmarks)
    since = document.get("since_map")
    map_marks, map_arrows = _map_marks(since)
    marks, arrows = marks + map_marks, arrows + map_arrows
    info = [f for f in document["findings"] if f["severity"] == "info"]
    site_map = svg_map(
        _paths(sessions, positions, flags), None, marks, arrows=arrows, legend_texts=LEGEND_TEXTS
    )
    labels = len({(lm["family"], str(lm["id"])) for lm in landmarks})
    said = {
        "detect_s": "sessions detected",
        "sessions_s": "sessions refined",
        "site_s": "site solved",
    }
    timings = "; ".join(
        f"{said.get(k, k)} in {v:.2f} s" for k, v in document.get("timings_s", {}).items()
    )
    body = f"""{verdict_section(attention(document), info)}
<section id="map"><h2>Site map (top view)</h2>{MAP_HINT}{site_map}</section>
<section><h2>Sessions</h2><div class="scroll">
<table id="sessions"><tr><th>session</th><th>recording</th><th>frames</th>
<th>detections used</th><th>landmarks seen</th><th>frame</th><th>fit RMS / max (mm)</th>
<th>mean chi2</th><th>refine (s)</th><th>notes</th></tr>
{_session_rows(sessions, notes)}</table></div>
<p>Fit to the map: each session's landmark positions against the site map's (a mean chi-square
over 3 dof near 1 fits its sigmas). Times: {html.escape(timings) or "-"}.</p></section>
<section><h2>Landmarks</h2><div class="scroll">
<table id="landmarks"><tr><th>id</th><th>place</th><th>flags</th><th>position (m)</th>
<th>sigma (mm)</th><th>size (m)</th><th>seen by (views)</th>
<th>agreement between sessions</th></tr>
{_landmark_rows(landmarks)}</table></div></section>
{_since_section(since)}
{provenance_section(document.get("provenance"))}"""
    subtitle = (
        f"{len(sessions)} sessions, {labels} labels in {len(landmarks)} places — frame map —"
        f" {html.escape(str(document['mode']))} site solve"
        + ("" if since is None else f" — against the map {fmt(since['map'])}")
    )
    return page("qrgraph survey", "qrgraph survey", subtitle, body, CSS)
