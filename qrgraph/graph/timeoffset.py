"""Camera-odometry time offset by a search over the offset (numpy only, no gtsam).

The offset of a camera is ``offset_ns = image stamp - true capture time`` in the odometry's
clock: positive when image stamps are late. For a trial offset the caller re-stamps the
camera's detections (``stamp - offset``), re-interpolates odometry at those times, solves the
graph and returns its total error; :func:`search_offset` minimizes that cost with a coarse
grid, then golden-section search, and takes the sigma from the cost's curvature at the
minimum (the cost is a negative log-likelihood, ``sigma^2 = 1 / cost''``).

A search was measured better than an offset variable in the graph (see
``docs/accuracy.md``): GTSAM has no C++ factor whose odometry measurement depends on a time
variable, and a Python factor per frame is far too slow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Final

if TYPE_CHECKING:
    from collections.abc import Callable

NS_PER_MS: Final = 1_000_000
_GOLDEN: Final = (math.sqrt(5.0) - 1.0) / 2.0


@dataclass(frozen=True, slots=True, kw_only=True)
class TimeOffsetSettings:
    """The search: ``range_ms`` either side of zero, a grid, then golden section."""

    range_ms: float = 100.0
    grid_points: int = 9
    tolerance_ms: float = 0.2
    curvature_step_ms: float = 2.0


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

    def to_json(self) -> dict[str, object]:
        """The ``time_offset`` entry of summary.json and audit.json."""
        return {
            "camera": self.camera,
            "offset_ms": self.offset_ns / NS_PER_MS,
            "sigma_ms": None if not math.isfinite(self.sigma_ns) else self.sigma_ns / NS_PER_MS,
            "meaning": "image stamp minus true capture time (odometry clock); positive = late",
            "evaluations": len(self.samples),
            "at_range_limit": self.at_range_limit,
        }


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
    best = min(range(n), key=lambda k: f(grid[k]))
    a, b = grid[max(0, best - 1)], grid[min(n - 1, best + 1)]
    c, d = b - _GOLDEN * (b - a), a + _GOLDEN * (b - a)
    while b - a > settings.tolerance_ms * NS_PER_MS:
        if f(c) < f(d):
            b, d = d, c
            c = b - _GOLDEN * (b - a)
        else:
            a, c = c, d
            d = a + _GOLDEN * (b - a)
    x = min((a, b, c, d), key=f)
    h = settings.curvature_step_ms * NS_PER_MS
    curvature = (f(x + h) - 2 * f(x) + f(x - h)) / (h * h)  # per ns^2
    sigma = 1.0 / math.sqrt(curvature) if curvature > 0 else math.inf
    return TimeOffset(
        camera=camera,
        offset_ns=round(x),
        sigma_ns=sigma,
        samples=tuple(order),
        at_range_limit=abs(x) >= limit - step / 2,
    )
