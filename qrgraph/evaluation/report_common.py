"""What both HTML reports share: one colour per meaning, the page's style and script, helpers.

Colours carry one meaning in every plot of both reports: red a flagged landmark (a flag of
:data:`BAD_FLAGS`), grey one with a caution flag (:data:`CAUTION_FLAGS`), green one without
either; blue the refined trajectory, purple the odometry, orange an online localization
(and its worst segments), light grey the stretches with no code in view.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import shlex
from typing import TYPE_CHECKING, Any, Final

if TYPE_CHECKING:
    from collections.abc import Sequence

    from matplotlib.figure import Figure

NS_PER_S: Final = 1_000_000_000
BAD_FLAGS: Final = ("moved", "size_mismatch", "high_reprojection", "payload_conflict")
"""Flags that make a landmark *flagged*: red in every plot and table, and in the verdict."""
CAUTION_FLAGS: Final = ("seen_once", "few_views", "one_side", "never_seen", "not_checked")
"""Flags that say a landmark is weakly checked: grey."""
SURVEY_BAD_FLAGS: Final = ("moved_between_sessions", "missing", "moved_since_map")
"""The survey's flags that make a landmark flagged (red): it changed between sessions, or
since the map given."""
SURVEY_CAUTION_FLAGS: Final = ("new",)
"""The survey's flag for a label seen for the first time where earlier sessions looked: grey."""
SESSION_COLOURS: Final = ("#1f5fbf", "#0b9a9a", "#8c564b", "#17307a", "#6f8faf")
"""The survey's sessions, one each (blue, the refined trajectory's colour, first), dashed
after the first round; none is a landmark's, the odometry's or an online colour."""

RED: Final = "#c22"
GREY: Final = "#999"
GREEN: Final = "#2a8a2a"
BLUE: Final = "#1f5fbf"
PURPLE: Final = "#7b3fb5"
ORANGE: Final = "#e08a00"
NO_CODE: Final = "#c8c8c8"
STATUS_COLOURS: Final = {"flagged": RED, "caution": GREY, "ok": GREEN}

CSS: Final = f"""
body{{font-family:system-ui,sans-serif;margin:1.5em 2em;max-width:1200px;color:#222}}
h1{{margin-bottom:0.2em}} .ok{{background:#dff3df;border-left:6px solid {GREEN}}}
.bad{{background:#fbe3e3;border-left:6px solid {RED}}}
.verdict{{padding:0.6em 1.2em;margin:1em 0}} .verdict>b{{font-size:1.15em}}
.verdict ol{{margin:0.4em 0;padding-left:1.4em}} .verdict li{{margin:0.2em 0}}
details>summary{{cursor:pointer}} details .more{{margin:0.3em 0 0.5em 1em;color:#444}}
table{{border-collapse:collapse;margin:0.5em 0 1.5em}} td,th{{border:1px solid #ccc;
padding:3px 8px}} th{{background:#f3f3f3}} td.id,.flag,td.num{{white-space:nowrap}}
tr.flagged{{background:#fff0f0}} tr.caution{{background:#f4f4f4}}
tr.hl{{outline:2px solid {BLUE}}} .flag{{display:inline-block;padding:0 6px;margin:1px;
border-radius:4px;background:#eee;font-size:0.9em}}
.flag-moved,.flag-size_mismatch,.flag-high_reprojection,.flag-payload_conflict{{
background:{RED};color:#fff}}
.flag-seen_once,.flag-few_views,.flag-one_side,.flag-never_seen,.flag-not_checked{{
background:{GREY};color:#fff}}
.flag-moved_between_sessions,.flag-moved_since_map,.flag-missing,.flag-session_fits_badly{{
background:{RED};color:#fff}}
.flag-new{{background:{GREY};color:#fff}}
.plots{{display:grid;grid-template-columns:repeat(auto-fill,minmax(420px,1fr));gap:1em}}
figure{{margin:0}} figure.wide{{grid-column:1/-1}} img{{
width:100%;border:1px solid #ddd}} figcaption{{font-size:0.9em;color:#555}}
footer{{margin-top:2em;font-size:0.9em;color:#555}} pre{{white-space:pre-wrap}}
.mapbox{{position:relative;border:1px solid #ddd;max-width:1100px}}
#map-svg{{display:block;width:100%;height:auto;background:#fff;cursor:grab;touch-action:none}}
.zoom{{position:absolute;top:6px;right:6px}} .zoom button{{font-size:1em;min-width:2em}}
.legend{{display:flex;flex-wrap:wrap;gap:0.3em 1.2em;font-size:0.85em;padding:0.4em 0.6em;
border-top:1px solid #ddd}} .legend span{{white-space:nowrap}}
.sw{{display:inline-block;width:1.6em;height:0.8em;vertical-align:middle;margin-right:0.3em}}
.lm .mark{{stroke:#fff;stroke-width:1}} .lm.ok .mark{{fill:{GREEN}}}
.lm.ok.estimated .mark{{fill:#fff;stroke:{GREEN};stroke-width:2.5}}
.lm.caution .mark{{fill:{GREY}}} .lm.flagged .mark{{fill:{RED}}}
.lm .ring{{fill:none;stroke-width:1.2;vector-effect:non-scaling-stroke;opacity:0.6}}
.lm.ok .ring{{stroke:{GREEN}}} .lm.caution .ring{{stroke:{GREY}}} .lm.flagged .ring{{stroke:{RED}}}
.lm text{{font-size:11px;fill:#222;paint-order:stroke;stroke:#fff;stroke-width:3px}}
.lm .leader{{stroke:#888;stroke-width:0.8}} .lm{{cursor:pointer}}
.lm.hl .mark{{stroke:{BLUE};stroke-width:3}} .lm.hl text{{font-weight:bold}}
#map-grid line{{stroke:#e6e6e6}} #map-grid text{{fill:#666}}
.trk{{cursor:pointer}} .trk .hit{{pointer-events:stroke}} .trk.hl .line{{stroke-width:4px}}
.mv{{cursor:pointer}} .mv text{{font-size:11px;font-weight:bold;fill:{RED};paint-order:stroke;
stroke:#fff;stroke-width:3px}} .mv.hl line{{stroke-width:3px}}
#tip{{position:fixed;z-index:9;background:#fffff4;border:1px solid #999;padding:4px 8px;
font-size:0.85em;white-space:pre-line;pointer-events:none;box-shadow:1px 1px 4px #0003}}
"""

MAP_JS: Final = r"""
(()=>{
const svg=document.getElementById('map-svg'),tip=document.getElementById('tip');
if(!svg||!tip)return;
const home=svg.dataset.home.split(' ').map(Number),px=Number(svg.dataset.px);
let vb=home.slice();
const NS='http://www.w3.org/2000/svg';
function el(n,a,t){const e=document.createElementNS(NS,n);
for(const k in a)e.setAttribute(k,a[k]);if(t!==undefined)e.textContent=t;return e;}
function nice(span){const r=span/9,p=Math.pow(10,Math.floor(Math.log10(r)));
return [1,2,5,10].map(m=>m*p).find(s=>s>=r);}
function draw(){svg.setAttribute('viewBox',vb.join(' '));
const s=px*vb[2]/home[2];
for(const g of svg.querySelectorAll('g.s'))g.setAttribute('transform','scale('+s+')');
const grid=document.getElementById('map-grid');grid.replaceChildren();
const step=nice(vb[2]),f=11*s,dg=step<1?Math.ceil(-Math.log10(step)):0;
for(let x=Math.ceil(vb[0]/step)*step;x<=vb[0]+vb[2];x+=step){
grid.append(el('line',{x1:x,x2:x,y1:vb[1],y2:vb[1]+vb[3],'vector-effect':'non-scaling-stroke'}));
grid.append(el('text',{x:x+2*s,y:vb[1]+vb[3]-3*s,'font-size':f},x.toFixed(dg)));}
for(let y=Math.ceil(vb[1]/step)*step;y<=vb[1]+vb[3];y+=step){
grid.append(el('line',{y1:y,y2:y,x1:vb[0],x2:vb[0]+vb[2],'vector-effect':'non-scaling-stroke'}));
grid.append(el('text',{x:vb[0]+3*s,y:y-2*s,'font-size':f},(-y).toFixed(dg)));}
const gs=document.getElementById('grid-step');
if(gs)gs.textContent=Number(step.toPrecision(3))+' m';}
function zoom(k,cx,cy){const w=vb[2]*k,h=vb[3]*k;
if(w<home[2]/500||w>home[2]*4)return;
vb=[cx-(cx-vb[0])*k,cy-(cy-vb[1])*k,w,h];draw();}
function at(e){const r=svg.getBoundingClientRect();
return [vb[0]+(e.clientX-r.left)/r.width*vb[2],vb[1]+(e.clientY-r.top)/r.height*vb[3]];}
svg.addEventListener('wheel',e=>{e.preventDefault();const p=at(e);
zoom(e.deltaY<0?0.8:1.25,p[0],p[1]);},{passive:false});
let drag=null;
svg.addEventListener('pointerdown',e=>{drag=[e.clientX,e.clientY,vb[0],vb[1]];});
window.addEventListener('pointerup',()=>{drag=null;});
svg.addEventListener('pointermove',e=>{if(!drag)return;const r=svg.getBoundingClientRect();
vb[0]=drag[2]-(e.clientX-drag[0])/r.width*vb[2];
vb[1]=drag[3]-(e.clientY-drag[1])/r.height*vb[3];draw();});
for(const b of document.querySelectorAll('.zoom button'))b.addEventListener('click',()=>{
const z=b.dataset.zoom;if(z==='reset'){vb=home.slice();draw();return;}
zoom(z==='in'?0.8:1.25,vb[0]+vb[2]/2,vb[1]+vb[3]/2);});
function marks(id){return [...document.querySelectorAll('[data-landmark]')]
.filter(e=>e.dataset.landmark===id);}
document.addEventListener('mouseover',e=>{const t=e.target.closest&&e.target.closest('[data-tip]');
if(!t)return;tip.textContent=t.dataset.tip;tip.hidden=false;
tip.style.left=(e.clientX+14)+'px';tip.style.top=(e.clientY+14)+'px';
for(const m of marks(t.dataset.landmark))m.classList.add('hl');});
document.addEventListener('mouseout',e=>{const t=e.target.closest&&e.target.closest('[data-tip]');
if(!t)return;tip.hidden=true;for(const m of marks(t.dataset.landmark))m.classList.remove('hl');});
draw();
if(location.hash==='#selftest'){const out={};
const g=svg.querySelector('.lm.flagged')||svg.querySelector('.lm');
if(g){g.dispatchEvent(new MouseEvent('mouseover',{bubbles:true,clientX:50,clientY:50}));
out.landmark=g.dataset.landmark;out.tip=tip.textContent;out.shown=!tip.hidden;
out.fill=getComputedStyle(g.querySelector('.mark')).fill;
g.dispatchEvent(new MouseEvent('mouseout',{bubbles:true}));}
const row=document.querySelector('tr[data-tip]');
if(row){row.firstElementChild.dispatchEvent(new MouseEvent('mouseover',{bubbles:true}));
out.rowTip=tip.textContent;out.highlighted=svg.querySelectorAll('.lm.hl').length;}
const before=svg.getAttribute('viewBox'),r=svg.getBoundingClientRect();
svg.dispatchEvent(new WheelEvent('wheel',{deltaY:-100,clientX:r.left+r.width/2,
clientY:r.top+r.height/2,bubbles:true,cancelable:true}));
out.zoomed=svg.getAttribute('viewBox')!==before;
svg.setAttribute('viewBox',before);
const trk=svg.querySelector('.trk');
if(trk){trk.dispatchEvent(new MouseEvent('mouseover',{bubbles:true,clientX:50,clientY:50}));
out.trackTip=tip.textContent;out.trackRows=document.querySelectorAll('tr.hl').length;
trk.dispatchEvent(new MouseEvent('mouseout',{bubbles:true}));}
const boxes=[...svg.querySelectorAll('text')].filter(t=>!t.closest('#map-grid'))
.map(t=>[t.textContent,t.getBoundingClientRect()]);
out.labels=boxes.length;out.overlaps=[];
for(let i=0;i<boxes.length;i++)for(let j=i+1;j<boxes.length;j++){const a=boxes[i][1],b=boxes[j][1];
const w=Math.min(a.right,b.right)-Math.max(a.left,b.left),
h=Math.min(a.bottom,b.bottom)-Math.max(a.top,b.top);
if(w>1&&h>1)out.overlaps.push([boxes[i][0],boxes[j][0]]);}
out.first=(document.querySelector('body>section')||{}).id;
out.overflow=document.documentElement.scrollWidth>window.innerWidth;
const o=document.createElement('pre');o.id='selftest-out';o.textContent=JSON.stringify(out);
document.body.append(o);}
})();
"""
"""The map's zoom (wheel, drag, buttons) and the tooltips of its landmarks and table rows.

With ``#selftest`` in the address it hovers a landmark (a flagged one first), a table row
and a trajectory that has a tip, zooms once (and back), lists the map's labels that overlap
on screen and writes what it saw as JSON into ``<pre id="selftest-out">``.
"""


def landmark_status(flags: Sequence[str]) -> str:
    """``flagged`` (a flag of either bad list), ``caution`` or ``ok``: the colour's class."""
    if any(f in BAD_FLAGS or f in SURVEY_BAD_FLAGS for f in flags):
        return "flagged"
    if any(f in CAUTION_FLAGS or f in SURVEY_CAUTION_FLAGS for f in flags):
        return "caution"
    return "ok"


def plain(text: object) -> str:
    r"""``text`` as matplotlib shows it verbatim: every ``$`` escaped, so no math text.

    Ids, topics and frame names come from recordings and maps; a ``$`` pair in one would
    start matplotlib's math-text parser, which fails on what is not TeX (``$\foo{$``).
    """
    return str(text).replace("$", r"\$")


def png_bytes(fig: Figure) -> bytes:
    """The figure as PNG bytes (the figure is closed)."""
    import matplotlib.pyplot as plt  # noqa: PLC0415

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return buffer.getvalue()


def png(fig: Figure) -> str:
    """The figure as a base64 PNG data URI (the figure is closed)."""
    return "data:image/png;base64," + base64.b64encode(png_bytes(fig)).decode("ascii")


def figure(columns: int = 1, height_in: float = 4.4) -> tuple[Figure, Any]:
    """A figure of ``columns`` axes side by side (one ``Axes``, or an array of them)."""
    import matplotlib as mpl  # noqa: PLC0415

    mpl.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(1, columns, figsize=(6.4 * columns, height_in), layout="constrained")
    return fig, ax


def fmt(value: Any, digits: int = 3) -> str:  # noqa: ANN401 - any JSON value
    """``value`` for a table cell: ``-`` when missing or not finite, lists in brackets."""
    if value is None:
        return "-"
    if isinstance(value, list):
        return "(" + ", ".join(fmt(v, digits) for v in value) + ")"
    if isinstance(value, float):
        return "-" if not math.isfinite(value) else f"{value:.{digits}f}"
    return html.escape(str(value))


Box = tuple[float, float, float, float]
BIG_RING_PX: Final = 24.0
_SPOTS: Final = ((1, -1), (1, 1), (-1, -1), (-1, 1), (1, 0), (-1, 0), (0, -1.4), (0, 1.6))


def _overlap(a: Box, b: Box) -> float:
    return max(0.0, min(a[2], b[2]) - max(a[0], b[0])) * max(0.0, min(a[3], b[3]) - max(a[1], b[1]))


def _clear(box: Box, x: float, y: float, r: float) -> bool:
    """Whether ``box`` lies outside the circle of radius ``r`` about ``(x, y)``."""
    nx, ny = min(max(x, box[0]), box[2]), min(max(y, box[1]), box[3])
    return math.hypot(nx - x, ny - y) >= r


def place_labels(
    points_px: Sequence[tuple[float, float]],
    widths_px: Sequence[float],
    radii_px: Sequence[float] | None = None,
    height_px: float = 12.0,
) -> list[tuple[float, float]]:
    """Offsets ``(dx, dy)`` (pixels, y down) of each point's label, placed greedily.

    Each label takes the first of eight spots around its point, then of eight farther ones,
    that overlaps no label placed before, no point and no point's ring (``radii_px``, those
    under :data:`BIG_RING_PX`: a label inside a wide ring still reads as its point's);
    failing that, the spot of least overlap. ``dx, dy`` is the left end of its baseline.
    """
    radii = [r if 5 < r < BIG_RING_PX else 5.0 for r in radii_px or [5.0] * len(points_px)]
    marks: list[Box] = [(x - 5, y - 5, x + 5, y + 5) for x, y in points_px]
    rings = [(x, y, r) for (x, y), r in zip(points_px, radii, strict=True) if 5 < r < BIG_RING_PX]
    placed: list[Box] = []
    offsets: list[tuple[float, float]] = []
    h = height_px
    for (x, y), w, r in zip(points_px, widths_px, radii, strict=True):
        spots = [
            (7 * d * sx - (w if sx < 0 else w / 2 if sx == 0 else 0), 9 * d * sy + h / 3)
            for d in (r / 5 + 0.2, r / 5 + 1.6)
            for sx, sy in _SPOTS
        ]
        best, cost = spots[0], math.inf
        for dx, dy in spots:
            box = (x + dx, y + dy - h, x + dx + w, y + dy)
            here = sum(_overlap(box, other) for other in (*placed, *marks))
            here += sum(w * h for ring in rings if not _clear(box, *ring))
            if here < cost:
                best, cost = (dx, dy), here
            if here == 0:
                break
        offsets.append(best)
        placed.append((x + best[0], y + best[1] - h, x + best[0] + w, y + best[1]))
    return offsets


def page(title: str, heading: str, subtitle: str, body: str, css: str = "") -> str:
    """The whole page: style (and ``css``), heading, the sections in ``body``, tooltip, script."""
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>{CSS}{css}</style></head><body>
<h1>{html.escape(heading)}</h1>
<p>{subtitle}</p>
{body}
<div id="tip" role="tooltip" hidden></div>
<script>{MAP_JS}</script>
</body></html>
"""


def provenance_section(provenance: dict[str, Any] | None) -> str:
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
        f"<tr><td>{html.escape(str(f['name']))}</td><td>{fmt(f['size_bytes'])}</td>"
        f"<td><code>{html.escape(str(f['sha256']))}</code></td></tr>"
        for f in given.get("files", [])
    )
    options = json.dumps(provenance.get("options"), indent=1, sort_keys=True)
    version, when = provenance.get("qrgraph_version"), provenance.get("run_utc")
    recording = given.get("recording")
    return f"""<footer><details id="provenance">
<summary>Provenance: qrgraph {fmt(version)}, run {fmt(when)} (UTC)</summary>
<ul><li>command line: <code>{html.escape(said)}</code></li>
<li>recording: {fmt(recording)}</li></ul>
<table id="input-files"><tr><th>input file</th><th>bytes</th><th>sha256</th></tr>{files}</table>
<p>options:</p><pre id="options">{html.escape(options)}</pre>
</details></footer>"""
