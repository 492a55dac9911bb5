"""Camera-odometry time offset by a search over the offset (numpy only, no gtsam).

The offset of a camera is ``offset_ns = image stamp - true capture time`` in the odometry's
clock: positive when image stamps are late. For a trial offset the caller re-stamps the
camera's detections (``stamp - offset``), re-interpolates odometry at those times, solves the
graph and returns its total error; :func:`search_offset` evaluates that cost on a coarse
grid, then at evenly spaced offsets around the grid's best, and fits a parabola to those: its
vertex is the offset and its curvature the sigma (the cost is a negative log-likelihood,
``sigma^2 = 1 / cost''``). A second parabola over +-3 of those sigmas around the vertex
follows the minimum where the cost is not a parabola that far out (steeper on the late side
of a long session's minimum, which pulls a wide fit's vertex early).

The fit, not a local minimizer, because the cost is ripply at the odometry's period, most
likely as odometry is interpolated linearly between its messages: as the trial offset moves
the frames across one message period, each edge takes a different share of the noise of the
steps at its ends (all frames at once when the camera's rate divides the odometry's). Those
ripples give local minima away from the broad one and a local curvature that understates the
sigma; a parabola over ``fit_half_width_ms`` either side averages them (``docs/accuracy.md``,
"Self-calibration" and "Designs measured and not used").

A search, not an offset variable in the graph (``docs/accuracy.md``, "Designs measured and
not used"): GTSAM has no C++ factor whose odometry measurement depends on a time variable,
and a Python factor per frame is far too slow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Final

import numpy as np

from qrgraph.errors import GraphError, require_positive
from qrgraph.types import Finding, warning

if TYPE_CHECKING:
    from collections.abc import Callable

NS_PER_MS: Final = 1_000_000
REFITS: Final = 3
"""Most second-stage fits; another follows only while the vertex lands on its window's edge."""


@dataclass(frozen=True, slots=True, kw_only=True)
class TimeOffsetSettings:
    """The search: a grid over ``range_ms`` either side of zero, then two parabolas.

    The first parabola is fitted to ``fit_points`` offsets (and the grid's) within
    ``fit_half_width_ms`` of the grid's best, clipped to the range. The second is fitted to
    ``refit_points`` more within ``refit_sigmas`` of the first one's sigma around its vertex
    (and the samples already there), when that window is the narrower.
    """

    range_ms: float = 100.0
    grid_points: int = 9
    fit_half_width_ms: float = 50.0
    fit_points: int = 11
    refit_sigmas: float = 3.0
    refit_points: int = 7

    def __post_init__(self) -> None:
        for name, value in (
            ("range_ms", self.range_ms),
            ("fit_half_width_ms", self.fit_half_width_ms),
            ("refit_sigmas", self.refit_sigmas),
        ):
            flag = " (--time-offset-range-ms)" if name == "range_ms" else ""
            require_positive(f"time offset search {name}{flag}", value, GraphError)
        for name, count in (
            ("grid_points", self.grid_points),
            ("fit_points", self.fit_points),
            ("refit_points", self.refit_points),
        ):
            if count < 3:
                msg = f"time offset search {name} must be 3 or more, found {count}"
                raise GraphError(msg)


@dataclass(frozen=True, slots=True, kw_only=True)
class TimeOffset:
    """The offset of one camera (image stamp minus capture time), its sigma and the search.

    ``samples`` are the evaluated ``(offset_ns, cost)`` pairs in evaluation order.
    """

    camera: str
    offset_ns: int
    sigma_ns: float
    samples: tuple[tuple[int, float], ...]
    at_range_limit: bool
    range_ms: float | None = None
    """The half width of the range searched (widened: :func:`widened_search`)."""

    def to_json(self) -> dict[str, object]:
        """The ``time_offset`` entry of summary.json and audit.json."""
        return {
            "camera": self.camera,
            "offset_ms": self.offset_ns / NS_PER_MS,
            "sigma_ms": None if not math.isfinite(self.sigma_ns) else self.sigma_ns / NS_PER_MS,
            "meaning": "image stamp minus true capture time (odometry clock); positive = late",
            "evaluations": len(self.samples),
            "at_range_limit": self.at_range_limit,
            "range_ms": self.range_ms,
        }


WIDENINGS: Final = 3
"""A search ending on its range's edge is repeated over twice the range, at most this often."""


def widened_search(
    settings: TimeOffsetSettings, found: tuple[TimeOffset, ...], given: TimeOffsetSettings
) -> TimeOffsetSettings | None:
    """The next, wider search when an offset of ``found`` lies on its range's edge.

    None when none does. Each widening doubles ``range_ms`` (and the first parabola's half
    width with it), up to :data:`WIDENINGS` times the ``given`` search's. An offset still on
    the edge then is not taken (it would shift every stamp by a bound, not an estimate):
    raises :class:`~qrgraph.errors.GraphError` naming the camera, the ranges and what to do.
    """
    edge = [o for o in found if o.at_range_limit]
    if not edge:
        return None
    if settings.range_ms < given.range_ms * 2**WIDENINGS:
        return replace(
            settings,
            range_ms=2 * settings.range_ms,
            fit_half_width_ms=2 * settings.fit_half_width_ms,
        )
    cameras = ", ".join(f"{o.camera!r} at {o.offset_ns / NS_PER_MS:+.1f} ms" for o in edge)
    msg = (
        f"--estimate-time-offset: the offset search of camera {cameras} ended on the edge of its"
        f" range, +-{settings.range_ms:g} ms (widened from the +-{given.range_ms:g} ms given):"
        " the image stamps and the odometry's are further apart than that, or do not differ by"
        " one constant delay, and shifting the stamps by the bound would be a guess. Check the"
        " stamps (odometry synchronized one message per camera frame: --odom-association"
        " paired), search wider (--time-offset-range-ms), or solve without"
        " --estimate-time-offset"
    )
    raise GraphError(msg)


def widening_findings(found: tuple[TimeOffset, ...], given: TimeOffsetSettings) -> list[Finding]:
    """Warnings naming the cameras whose offset was found only in a widened range."""
    return [
        warning(
            "time_offset_widened",
            f"camera {o.camera!r}: the time offset search over +-{given.range_ms:g} ms ended on"
            f" its edge; widened to +-{o.range_ms:g} ms, it found"
            f" {o.offset_ns / NS_PER_MS:+.1f} ms, a large delay: check the image stamps, or"
            " give --time-offset-range-ms",
            o.camera,
            offset_ms=o.offset_ns / NS_PER_MS,
            range_ms=o.range_ms,
        )
        for o in found
        if o.range_ms is not None and o.range_ms > given.range_ms
    ]


def search_offset(
    camera: str, cost: Callable[[int], float], settings: TimeOffsetSettings
) -> TimeOffset:
    """The offset (ns) minimizing ``cost`` within ``settings.range_ms``, with its sigma."""
    samples: dict[int, float] = {}
    order: list[tuple[int, float]] = []

    def f(offset_ns: float) -> float:
        key = round(offset_ns)
        if key not in samples:
            samples[key] = cost(key)
            order.append((key, samples[key]))
        return samples[key]

    limit = settings.range_ms * NS_PER_MS
    n = max(3, settings.grid_points)
    step = 2 * limit / (n - 1)
    grid = [-limit + k * step for k in range(n)]
    best = grid[min(range(n), key=lambda k: f(grid[k]))]
    half = settings.fit_half_width_ms * NS_PER_MS
    lo, hi = max(-limit, best - half), min(limit, best + half)
    offset, sigma = _fit(f, order, lo, hi, points=max(3, settings.fit_points), centre=best)
    for _ in range(REFITS):
        refit = settings.refit_sigmas * sigma
        if not math.isfinite(sigma) or refit >= half:
            break
        lo, hi = max(-limit, offset - refit), min(limit, offset + refit)
        offset, sigma = _fit(
            f, order, lo, hi, points=settings.refit_points, centre=offset, fallback=(offset, sigma)
        )
        if lo < offset < hi or abs(offset) >= limit:  # inside its window, or at the range's end
            break
    return TimeOffset(
        camera=camera,
        offset_ns=round(offset),
        sigma_ns=sigma,
        samples=tuple(order),
        at_range_limit=abs(offset) >= limit - step / 2,
        range_ms=settings.range_ms,
    )


def _fit(
    f: Callable[[float], float],
    order: list[tuple[int, float]],
    lo: float,
    hi: float,
    *,
    points: int,
    centre: float,
    fallback: tuple[float, float] | None = None,
) -> tuple[float, float]:
    """Evaluate ``points`` offsets over [lo, hi] and fit a parabola to every sample there.

    Returns its vertex (clipped to the window) and sigma. Without a minimum in the window,
    ``fallback``, or else the best sample with an unknown (infinite) sigma.
    """
    for k in range(points):
        f(lo + k * (hi - lo) / (points - 1))
    x, y = np.array([(o, c) for o, c in order if lo <= o <= hi], dtype=np.float64).T
    curvature, slope, _ = np.polyfit((x - centre) / NS_PER_MS, y, 2)  # per ms^2, per ms
    if curvature > 0:
        vertex = float(np.clip(centre - 0.5 * slope / curvature * NS_PER_MS, lo, hi))
        return vertex, NS_PER_MS / math.sqrt(2.0 * curvature)
    if fallback is not None:
        return fallback
    return float(x[np.argmin(y)]), math.inf
