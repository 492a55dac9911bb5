"""The reports' interactive top view: an inline SVG map that zooms and shows landmark details.

Coordinates are map metres with y negated (SVG's y points down), so the view box zooms in
metres. Lines keep their width in pixels (``non-scaling-stroke``); markers and labels sit in
``<g class="s">`` groups that the page's script scales so they keep their size on screen.
Labels are placed once, at :data:`DESIGN_PX` wide, so that they do not overlap.
"""

from __future__ import annotations

import html
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Final

import numpy as np
import numpy.typing as npt

from qrgraph.evaluation.report_common import (
    GREEN,
    GREY,
    NO_CODE,
    RED,
    place_labels,
)

if TYPE_CHECKING:
    from collections.abc import Sequence

F64 = npt.NDArray[np.float64]
DESIGN_PX: Final = 1000
"""The map's width in pixels at which labels are placed and sizes are given."""
MAX_POINTS: Final = 4000
"""Points drawn per path; longer paths are thinned evenly."""
CHAR_PX: Final = 6.4


@dataclass(frozen=True, slots=True, kw_only=True)
class MapPath:
    """A trajectory drawn as a line: ``xy`` (N, 2) map x, y in metres, NaN rows break it.

    With ``tip``, hovering the line shows it, and highlights what shares its ``key`` (the
    ``data-landmark`` of a table row, say).
    """

    label: str
    colour: str
    xy: F64
    width_px: float = 1.6
    dash: str | None = None
    tip: str | None = None
    key: str | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class MapArrow:
    """An arrow from ``start_xy`` to ``end_xy`` (map x, y, m), labelled, with a tooltip.

    ``key`` is the ``data-landmark`` it highlights with (its landmark's id).
    """

    start_xy: tuple[float, float]
    end_xy: tuple[float, float]
    label: str
    tip: str
    key: str
    colour: str = RED


@dataclass(frozen=True, slots=True, kw_only=True)
class MapMark:
    """A landmark on the map: map ``x, y`` (m), colour class, tooltip text, its 3-sigma ring.

    ``status`` is :func:`~qrgraph.evaluation.report_common.landmark_status`; ``estimated`` a
    position the solve estimated (a hollow square); ``ring_m`` the 3-sigma radius (m) to
    draw; ``stated_xy`` where the label says it is, drawn as a cross joined to it. ``text`` is
    the label shown (default the id); ``badge`` marks a label ``missing`` (a cross over its
    square) or ``new`` (a star beside it).
    """

    landmark_id: str
    x: float
    y: float
    status: str
    estimated: bool
    tip: str
    ring_m: float | None = None
    stated_xy: tuple[float, float] | None = None
    text: str | None = None
    badge: str | None = None

    @property
    def shown(self) -> str:
        """The label's text."""
        return self.landmark_id if self.text is None else self.text


FLAGGED_TEXT: Final = "flagged: high_reprojection, moved, size_mismatch, payload_conflict"
CAUTION_TEXT: Final = "caution: seen_once, few_views, one_side, never_seen, not_checked"


def _thin(xy: F64) -> F64:
    if len(xy) <= MAX_POINTS:
        return xy
    keep = np.unique(np.linspace(0, len(xy) - 1, MAX_POINTS).astype(int))
    thinned: F64 = xy[keep]
    return thinned


def _path_d(xy: F64) -> str:
    """SVG path data of ``xy`` (y negated), a new ``M`` after every NaN row."""
    parts: list[str] = []
    pen_up = True
    for x, y in _thin(xy):
        if not (math.isfinite(x) and math.isfinite(y)):
            pen_up = True
            continue
        parts.append(f"{'M' if pen_up else 'L'}{x:.4f},{-y:.4f}")
        pen_up = False
    return "".join(parts)


def _ring_scale(rings_m: Sequence[float], m_per_px: float) -> float:
    """1 when the median 3-sigma ring is 4 px or more across, else a 1-2-5 factor to ~8 px."""
    if not rings_m:
        return 1.0
    median_px = float(np.median(rings_m)) / m_per_px
    if median_px >= 4 or median_px <= 0:
        return 1.0
    want = 8.0 / median_px
    power = 10.0 ** math.floor(math.log10(want))
    return next(m * power for m in (1, 2, 5, 10) if m * power >= want)


def _extent(paths: Sequence[MapPath], marks: Sequence[MapMark]) -> tuple[float, ...]:
    """The home view box ``(x, y, w, h)`` in SVG units: everything, padded, not too flat."""
    xy = [p.xy[np.all(np.isfinite(p.xy), axis=1)] for p in paths]
    xy += [np.array([[m.x, m.y]]) for m in marks]
    xy += [np.array([m.stated_xy]) for m in marks if m.stated_xy is not None]
    points = np.concatenate([a for a in xy if a.size] or [np.zeros((1, 2))])
    lo, hi = points.min(axis=0), points.max(axis=0)
    span = np.maximum(hi - lo, 0.5)
    centre = (lo + hi) / 2
    w, h = 1.16 * span[0] + 0.4, 1.16 * span[1] + 0.4
    w, h = max(w, h / 0.62), max(h, 0.4 * w)
    return (centre[0] - w / 2, -centre[1] - h / 2, w, h)


def _swatch_line(colour: str, width_px: float, dash: str | None) -> str:
    dashed = f' stroke-dasharray="{dash}"' if dash else ""
    return (
        f'<svg class="sw" viewBox="0 0 24 10"><line x1="0" y1="5" x2="24" y2="5"'
        f' stroke="{colour}" stroke-width="{min(width_px, 8)}"{dashed}/></svg>'
    )


def _swatch_square(fill: str, stroke: str = "#fff") -> str:
    return (
        f'<svg class="sw" viewBox="0 0 24 10"><rect x="7" y="0.5" width="9" height="9"'
        f' fill="{fill}" stroke="{stroke}" stroke-width="1.5"/></svg>'
    )


def _legend(
    paths: Sequence[MapPath],
    marks: Sequence[MapMark],
    no_code: bool,
    ring_scale: float,
    *,
    arrows: Sequence[MapArrow] = (),
    texts: tuple[str, str] = (FLAGGED_TEXT, CAUTION_TEXT),
) -> str:
    items = []
    if no_code:
        items.append(f"{_swatch_line(NO_CODE, 8, None)}no code in view")
    items.extend(
        f"{_swatch_line(p.colour, p.width_px, p.dash)}{html.escape(p.label)}" for p in paths
    )
    statuses = {m.status for m in marks}
    if any(m.status == "ok" and not m.estimated for m in marks):
        items.append(f"{_swatch_square(GREEN)}landmark ok, position given")
    if any(m.status == "ok" and m.estimated for m in marks):
        items.append(f"{_swatch_square('#fff', GREEN)}landmark ok, position estimated")
    if "caution" in statuses:
        items.append(f"{_swatch_square(GREY)}{html.escape(texts[1])}")
    items.append(
        f"{_swatch_square(RED)}{html.escape(texts[0])}"
        + ("" if "flagged" in statuses else " (none)")
    )
    if arrows:
        items.append(
            f'<svg class="sw" viewBox="0 0 24 10"><line x1="0" y1="5" x2="17" y2="5"'
            f' stroke="{RED}" stroke-width="1.6"/><path d="M24,5L16,1.5L16,8.5Z" fill="{RED}"/>'
            "</svg>moved: from its earlier place to its later one, with the distance"
        )
    if any(m.badge == "missing" for m in marks):
        items.append(f"{_swatch_badge('missing')}missing: in view of later sessions, not seen")
    if any(m.badge == "new" for m in marks):
        items.append(f"{_swatch_badge('new')}new: in view of earlier sessions, not seen")
    if any(m.stated_xy is not None for m in marks):
        items.append(f"{_swatch_line(RED, 1.2, '3 2')}to where its label says it is (&times;)")
    if any(m.ring_m is not None for m in marks):
        scale = "to scale" if ring_scale == 1 else f"drawn &times;{ring_scale:g} (not to scale)"
        items.append(
            '<svg class="sw" viewBox="0 0 24 10"><circle cx="12" cy="5" r="4" fill="none"'
            f' stroke="#555"/></svg>ring: 3 sigma of the position, {scale}'
        )
    items.append('grid <span id="grid-step">-</span>; map x right, y up')
    return '<div class="legend">' + "".join(f"<span>{i}</span>" for i in items) + "</div>"


_BADGES: Final = {
    "missing": f'<path class="badge" d="M-7,-7L7,7M-7,7L7,-7" stroke="{RED}" stroke-width="2.2"/>',
    "new": (
        '<path class="badge" d="M-10.0,-17.0L-8.2,-12.4L-3.3,-12.2L-7.1,-9.1L-5.9,-4.3L-10.0,'
        '-7.0L-14.1,-4.3L-12.9,-9.1L-16.7,-12.2L-11.8,-12.4Z" fill="#fff" stroke="#444"'
        ' stroke-width="1.4"/>'
    ),
}
"""What marks a ``missing`` label (a red cross over its square) and a ``new`` one (a star at
its upper left)."""


def _swatch_badge(badge: str) -> str:
    fill, box = (RED, "-16 -8 32 16") if badge == "missing" else (GREY, "-24 -18 40 20")
    return (
        f'<svg class="sw" viewBox="{box}"><rect x="-4.5" y="-4.5" width="9" height="9"'
        f' fill="{fill}"/>{_BADGES[badge]}</svg>'
    )


def svg_map(
    paths: Sequence[MapPath],
    no_code_xy: F64 | None,
    marks: Sequence[MapMark],
    *,
    arrows: Sequence[MapArrow] = (),
    legend_texts: tuple[str, str] = (FLAGGED_TEXT, CAUTION_TEXT),
) -> str:
    """The map's HTML: the SVG, its zoom buttons and its legend.

    The SVG draws ``no_code_xy`` (N, 2; the refined positions without a code in view, NaN
    elsewhere) as a wide light-grey band, the paths over it, the ``arrows`` and the
    landmarks on top. ``legend_texts`` say what the flagged (red) and caution (grey) colours
    stand for. Arrow labels are placed with the landmarks' so that none overlap.
    """
    x0, y0, w, h = _extent(paths, marks)
    m_per_px = w / DESIGN_PX
    k = _ring_scale([m.ring_m for m in marks if m.ring_m is not None], m_per_px)
    layers = ['<g id="map-grid"></g>']
    no_code = no_code_xy is not None and bool(np.isfinite(no_code_xy).all(axis=1).any())
    if no_code and no_code_xy is not None:
        layers.append(
            f'<path d="{_path_d(no_code_xy)}" fill="none" stroke="{NO_CODE}" stroke-width="8"'
            ' stroke-linecap="round" vector-effect="non-scaling-stroke"/>'
        )
    layers.extend(_path(p) for p in paths)
    middles = [
        ((a.start_xy[0] + a.end_xy[0]) / 2, (a.start_xy[1] + a.end_xy[1]) / 2) for a in arrows
    ]
    points = [((m.x - x0) / m_per_px, (-m.y - y0) / m_per_px) for m in marks]
    points += [((x - x0) / m_per_px, (-y - y0) / m_per_px) for x, y in middles]
    widths = [CHAR_PX * len(m.shown) + 4 for m in marks]
    widths += [CHAR_PX * len(a.label) + 4 for a in arrows]
    radii = [0.0 if m.ring_m is None else k * m.ring_m / m_per_px for m in marks]
    offsets = place_labels(points, widths, radii + [0.0] * len(arrows))
    for a, (dx, dy) in zip(arrows, offsets[len(marks) :], strict=True):
        layers.append(_arrow(a, dx, dy, m_per_px))
    for m, (dx, dy) in zip(marks, offsets, strict=False):
        layers.append(_mark(m, dx, dy, k, m_per_px))
    home = f"{x0:.4f} {y0:.4f} {w:.4f} {h:.4f}"
    legend = _legend(paths, marks, no_code, k, arrows=arrows, texts=legend_texts)
    return (
        '<div class="mapbox"><div class="zoom"><button data-zoom="in" title="zoom in">+</button>'
        '<button data-zoom="out" title="zoom out">&minus;</button>'
        '<button data-zoom="reset" title="whole map">reset</button></div>'
        f'<svg id="map-svg" xmlns="http://www.w3.org/2000/svg" viewBox="{home}"'
        f' data-home="{home}" data-px="{m_per_px:.6g}" preserveAspectRatio="xMidYMid meet"'
        f' role="img" aria-label="top view of the trajectories and landmarks">'
        f"{''.join(layers)}</svg>{legend}</div>"
    )


def _path(p: MapPath) -> str:
    """A path's ``<path>``; with a tip, in a group with a wide invisible line to hover."""
    dashed = f' stroke-dasharray="{p.dash}"' if p.dash else ""
    d = _path_d(p.xy)
    line = (
        f'<path class="line" d="{d}" fill="none" stroke="{p.colour}"'
        f' stroke-width="{p.width_px}"{dashed} vector-effect="non-scaling-stroke"/>'
    )
    if p.tip is None:
        return line
    key = f' data-landmark="{html.escape(p.key)}"' if p.key else ""
    return (
        f'<g class="trk"{key} data-tip="{html.escape(p.tip)}">{line}<path class="hit" d="{d}"'
        ' fill="none" stroke="transparent" stroke-width="12"'
        ' vector-effect="non-scaling-stroke"/></g>'
    )


def _arrow(a: MapArrow, dx: float, dy: float, m_per_px: float) -> str:
    """An arrow's ``<g>``: its line (map units), its head and label (pixel units)."""
    (x0, y0), (x1, y1) = a.start_xy, a.end_xy
    angle = math.degrees(math.atan2(-(y1 - y0), x1 - x0))
    mx, my = (x0 + x1) / 2, -(y0 + y1) / 2
    return (
        f'<g class="mv" data-landmark="{html.escape(a.key)}" data-tip="{html.escape(a.tip)}">'
        f'<line x1="{x0:.4f}" y1="{-y0:.4f}" x2="{x1:.4f}" y2="{-y1:.4f}" stroke="{a.colour}"'
        ' stroke-width="1.6" vector-effect="non-scaling-stroke"/>'
        f'<g transform="translate({x1:.4f} {-y1:.4f})"><g class="s"'
        f' transform="scale({m_per_px:.6g})"><path transform="rotate({angle:.2f})"'
        f' d="M-6,0L-15,-4.5L-15,4.5Z" fill="{a.colour}"/></g></g>'
        f'<g transform="translate({mx:.4f} {my:.4f})"><g class="s"'
        f' transform="scale({m_per_px:.6g})"><text x="{dx:.1f}" y="{dy:.1f}">'
        f"{html.escape(a.label)}</text></g></g></g>"
    )


def _mark(m: MapMark, dx: float, dy: float, ring_scale: float, m_per_px: float) -> str:
    """One landmark's ``<g>``: its ring (map units), its square and label (pixel units)."""
    classes = f"lm {m.status}" + (" estimated" if m.estimated else "")
    parts = []
    if m.stated_xy is not None:
        sx, sy = m.stated_xy[0] - m.x, -(m.stated_xy[1] - m.y)
        parts.append(
            f'<line x1="0" y1="0" x2="{sx:.4f}" y2="{sy:.4f}" stroke="{RED}" stroke-width="1.2"'
            ' stroke-dasharray="3 2" vector-effect="non-scaling-stroke"/>'
            f'<g transform="translate({sx:.4f} {sy:.4f})"><g class="s"'
            f' transform="scale({m_per_px:.6g})"><path d="M-4,-4L4,4M-4,4L4,-4" stroke="{RED}"'
            ' stroke-width="2"/></g></g>'
        )
    if m.ring_m is not None:
        parts.append(f'<circle class="ring" r="{ring_scale * m.ring_m:.5f}"/>')
    leader = ""
    if math.hypot(dx, dy) > 20:
        leader = f'<line class="leader" x1="0" y1="0" x2="{dx:.1f}" y2="{dy - 4:.1f}"/>'
    badge = _BADGES.get(m.badge or "", "")
    parts.append(
        f'<g class="s" transform="scale({m_per_px:.6g})">{leader}'
        f'<rect class="mark" x="-4.5" y="-4.5" width="9" height="9"/>{badge}'
        f'<text x="{dx:.1f}" y="{dy:.1f}">{html.escape(m.shown)}</text></g>'
    )
    ident = html.escape(m.landmark_id)
    return (
        f'<g class="{classes}" data-landmark="{ident}" data-tip="{html.escape(m.tip)}"'
        f' transform="translate({m.x:.4f} {-m.y:.4f})">{"".join(parts)}</g>'
    )
