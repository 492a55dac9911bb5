"""The reports' verdict: healthy, or what needs attention, ranked, each item folded.

:func:`refine_attention` ranks a refine run's findings and flagged landmarks;
:func:`verdict_section` renders those (or the audit's ``verdict.reasons``) and the folded
information findings.
"""

from __future__ import annotations

import html
import json
from typing import TYPE_CHECKING, Any, Final

from qrgraph.evaluation.report_common import BAD_FLAGS, fmt, landmark_status

if TYPE_CHECKING:
    from collections.abc import Sequence

SEVERITY_RANK: Final = {"error": 0, "warning": 2}
"""Rank of a finding in the verdict; flagged landmarks rank 1, the odometry's misfit 3."""
SHOWN: Final = 10
"""Items the verdict lists open; the rest fold under "and N more"."""


def flag_chips(flags: Sequence[str]) -> str:
    """The flags as chips, each of class ``flag-NAME`` (the page colours them)."""
    return "".join(
        f'<span class="flag flag-{html.escape(f)}">{html.escape(f)}</span>' for f in flags
    )


def verdict_section(items: Sequence[tuple[str, str]], info: Sequence[dict[str, Any]]) -> str:
    """The verdict section: healthy, or the ranked items, each folded, then the information.

    ``items`` are ``(headline, details)`` HTML; the information findings fold as one.
    """
    if items:
        cls, headline = "bad", f"Needs attention: {len(items)} finding(s), most important first"
        listed = [
            f'<li><details><summary>{head}</summary><div class="more">{more}</div></details></li>'
            if more
            else f"<li>{head}</li>"
            for head, more in items
        ]
        body = f"<ol>{''.join(listed[:SHOWN])}</ol>"
        if len(listed) > SHOWN:
            body += (
                f"<details><summary>and {len(listed) - SHOWN} more</summary>"
                f'<ol start="{SHOWN + 1}">{"".join(listed[SHOWN:])}</ol></details>'
            )
    else:
        cls, headline, body = "ok", "Healthy: nothing needs attention", ""
    notes = "".join(f"<li>{html.escape(f['message'])}</li>" for f in info)
    folded = (
        f'<details id="information"><summary>Information ({len(info)})</summary>'
        f"<ul>{notes}</ul></details>"
        if info
        else ""
    )
    return (
        f'<section id="verdict" class="verdict {cls}"><b>{html.escape(headline)}</b>'
        f"{body}{folded}</section>"
    )


def finding_details(finding: dict[str, Any]) -> str:
    """A finding's message, kind, subject and data (shortened) as HTML paragraphs."""
    data = finding.get("data") or {}
    text = json.dumps(data, sort_keys=True)
    if len(text) > 600:
        text = text[:600] + " …"
    subject = finding.get("subject")
    return (
        f"<p>{html.escape(finding['message'])}</p><p>kind <code>{html.escape(finding['kind'])}"
        "</code>"
        + (f", subject <code>{html.escape(str(subject))}</code>" if subject else "")
        + (f", data <code>{html.escape(text)}</code>" if data else "")
        + "</p>"
    )


def headline(message: str, limit: int = 140) -> str:
    """The message's first clause (up to ``:`` or ``;``), at most ``limit`` characters."""
    cut = min((i for i in (message.find(": "), message.find("; ")) if i > 20), default=-1)
    head = message[:cut] if cut > 0 else message
    return html.escape(head if len(head) <= limit else head[: limit - 1] + "…")


def refine_attention(
    summary: dict[str, Any], landmarks: Sequence[dict[str, Any]]
) -> list[tuple[str, str]]:
    """What needs attention in a refine run, ranked, as ``(headline, details)`` HTML.

    Errors first, then flagged landmarks (worst RMS first), warnings, the odometry's misfit.

    A warning about a flagged landmark (its ``subject``) is folded into that landmark's
    details; the ``odometry_misfit`` warning into the misfit's.
    """
    flagged = sorted(
        (lm for lm in landmarks if landmark_status(lm["flags"]) == "flagged"),
        key=lambda lm: -(lm.get("reprojection_rms_px") or 0.0),
    )
    ids = {str(lm["id"]) for lm in flagged}
    findings = [f for f in summary["findings"] if f["severity"] != "info"]
    ranked: list[tuple[int, str, str]] = []
    for lm in flagged:
        bad = [f for f in lm["flags"] if f in BAD_FLAGS]
        notes = "".join(
            finding_details(f) for f in findings if str(f.get("subject", "")) == str(lm["id"])
        )
        ranked.append(
            (
                1,
                (
                    f"landmark <b>{html.escape(str(lm['id']))}</b>: {html.escape(', '.join(bad))}"
                    f" (RMS {fmt(lm.get('reprojection_rms_px'), 2)} px over"
                    f" {fmt(lm.get('observations'))} views)"
                ),
                (
                    f"<p>position {fmt(lm.get('position_m'))} m, sigma"
                    f" {fmt(mm(lm.get('position_sigma_m')), 1)} mm; flags"
                    f" {flag_chips(lm['flags'])}</p>{notes}"
                ),
            )
        )
    misfit = summary.get("odometry_misfit")
    for f in findings:
        if str(f.get("subject", "")) in ids:
            continue
        if f["kind"] == "odometry_misfit":
            more = (f"<p>{misfit_item(misfit)}</p>" if misfit else "") + finding_details(f)
            ranked.append((3, "odometry: " + headline(f["message"]), more))
            misfit = None
            continue
        rank = SEVERITY_RANK.get(f["severity"], 2)
        ranked.append((rank, f"{f['severity']}: {headline(f['message'])}", finding_details(f)))
    if misfit and misfit.get("flagged"):
        ranked.append((3, "odometry residuals beyond its noise model", misfit_item(misfit)))
    ranked.sort(key=lambda r: r[0])
    return [(head, more) for _, head, more in ranked]


def mm(value: float | None) -> float | None:
    """Metres in millimetres, None kept."""
    return None if value is None else 1e3 * float(value)


def misfit_item(misfit: dict[str, Any]) -> str:
    """One line on the odometry's residuals (``summary.json`` ``odometry_misfit``)."""

    def axes(values: list[float]) -> str:
        return "/".join(f"{v:.1f}" for v in values)

    return (
        f"Odometry residuals between frames that see a code ({misfit['edges']} edges, robust"
        f" RMS in sigmas, x/y/z): rotation {axes(misfit['rotation_rms_sigmas'])}, translation"
        f" {axes(misfit['translation_rms_sigmas'])}; about 1 where its noise model fits"
        + (" — <b>noise model too confident?</b>" if misfit["flagged"] else "")
    )
