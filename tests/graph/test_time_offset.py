"""--estimate-time-offset on a rendered session whose image stamps are 30 ms late.

Detections are the truth corners plus 0.5 px noise; the map is the surveyed truth map. The
offset is observed only where the motion changes (turns, speed changes), against odometry, so
the odometry's noise sets the accuracy: with the demo's default wheel odometry the estimate
scatters by about +-10 ms over seeds on this 18 s session (docs/accuracy.md), so this
session's odometry has 10x lower noise variance (same systematic scale and yaw errors), which
gives about +-3 ms.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
import pytest

from qrgraph.api.records import RefineOptions
from qrgraph.api.refine import refine
from qrgraph.errors import GraphError
from qrgraph.graph.timeoffset import (
    NS_PER_MS,
    TimeOffsetSettings,
    search_offset,
    widened_search,
    widening_findings,
)
from qrgraph.sim.scenarios import get_scenario
from qrgraph.sim.session import simulate
from qrgraph.sim.truth import load_truth

if TYPE_CHECKING:
    from pathlib import Path

    from qrgraph.api.refine import RefineResult

DELAY_NS = 30_000_000


def _render(out: Path, delay_ns: int) -> Path:
    scenario = get_scenario(
        "demo", duration_s=18.0, distortion_D=(-0.11, 0.045, 0.0006, -0.0004, 0.0)
    )
    scenario = replace(scenario, odometry=scenario.odometry.quieter(10), image_delay_ns=delay_ns)
    simulate(scenario, out, seed=3, force=True)
    return out


@pytest.fixture(scope="module")
def late_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _render(tmp_path_factory.mktemp("late"), DELAY_NS)


@pytest.fixture(scope="module")
def on_time_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same images and odometry (same seed) with the images stamped on time."""
    return _render(tmp_path_factory.mktemp("on-time"), 0)


def run(session: Path, options: RefineOptions) -> RefineResult:
    dets = load_truth(session).detections(sigma_px=0.5, seed=0)
    return refine(
        session / "session.mcap",
        map=session / "truth" / "landmarks.json",
        options=options,
        detections=lambda _rec, _layout: dets,
    )


def ate_m(session: Path, result: RefineResult) -> float:
    """RMS position error against the truth interpolated at the estimate's stamps."""
    errors = load_truth(session).position_errors_m(result.trajectory.to_trajectory())
    return float(np.sqrt(np.mean(errors**2)))


@pytest.mark.slow
def test_offset_of_late_images_is_recovered(late_session: Path, on_time_session: Path) -> None:
    # Before 2026-12-20 the reference re-stamped the late session's detections, which left
    # out the 15 frames without a code: 75 frames against the 90 of the other runs.
    on_time = run(on_time_session, RefineOptions())
    late = run(late_session, RefineOptions())
    options = RefineOptions(time_offset=TimeOffsetSettings())
    fixed = run(late_session, options)
    (entry,) = fixed.summary.time_offset
    assert entry["camera"] == "camera"
    assert abs(entry["offset_ms"] - DELAY_NS / 1e6) <= 3.0
    assert 0 < entry["sigma_ms"] < 10
    assert not entry["at_range_limit"]
    # the trajectory is written at capture times: image stamps minus the offset
    stamps = {int(t) for t in late.solution.frame_stamps_ns}
    offset_ns = round(entry["offset_ms"] * 1e6)
    assert {int(t) + offset_ns for t in fixed.solution.frame_stamps_ns} <= stamps
    assert on_time.summary.counts["frames"] == fixed.summary.counts["frames"]
    reference = ate_m(on_time_session, on_time)
    assert ate_m(late_session, fixed) <= 1.2 * reference
    assert ate_m(late_session, late) > 1.2 * reference  # the delay mattered
    assert on_time.summary.time_offset == ()
    assert "time_offset" not in on_time.summary.to_json()


@pytest.mark.parametrize("steepness", [0.002, 0.004])
def test_a_cost_steeper_on_the_late_side_does_not_pull_the_offset_early(steepness: float) -> None:
    """The cost of a 120 s session rises faster on the late side of its minimum (its scan at
    1 ms: +75.7 at +20 ms, +67.5 at -20 ms). One parabola over +-50 ms put such vertices
    1.4-2.7 ms early (seeds 1-3, measured 2026-12-20); the second fit, over +-3 of its sigmas,
    follows the minimum. Here a parabola of sigma 1.58 ms with a cubic on the late side."""
    truth_ms = 30.0

    def cost(offset_ns: int) -> float:
        d = offset_ns / NS_PER_MS - truth_ms
        return 0.2 * d * d + (steepness * d**3 if d > 0 else 0.0)

    one_fit = search_offset("camera", cost, TimeOffsetSettings(refit_sigmas=1e3))
    assert truth_ms - one_fit.offset_ns / NS_PER_MS > 2.0
    found = search_offset("camera", cost, TimeOffsetSettings())
    assert abs(found.offset_ns / NS_PER_MS - truth_ms) < 0.1
    assert found.sigma_ns / NS_PER_MS == pytest.approx(1.58, abs=0.02)
    assert len(found.samples) <= 17 + 2 * 7


def _widening(truth_ms: float, given: TimeOffsetSettings) -> tuple[object, ...]:
    """The offsets of :func:`search_offset` repeated as refine repeats it (widened_search)."""

    def cost(offset_ns: int) -> float:
        return 0.2 * (offset_ns / NS_PER_MS - truth_ms) ** 2

    search: TimeOffsetSettings | None = given
    while search is not None:
        found = (search_offset("cam0", cost, search),)
        search = widened_search(search, found, given)
    return found


def test_an_offset_beyond_the_range_is_searched_wider_and_refused_beyond_the_cap() -> None:
    given = TimeOffsetSettings()
    edge = search_offset("cam0", lambda o: 0.2 * (o / NS_PER_MS - 250.0) ** 2, given)
    assert edge.at_range_limit
    (found,) = _widening(250.0, given)
    assert isinstance(found, type(edge))
    assert not found.at_range_limit
    assert found.range_ms == 400.0
    assert abs(found.offset_ns / NS_PER_MS - 250.0) < 0.5
    (note,) = widening_findings((found,), given)
    assert (note.kind, note.subject, note.data["range_ms"]) == ("time_offset_widened", "cam0", 400)
    centred = search_offset("cam0", lambda o: (o / NS_PER_MS) ** 2, given)
    assert widening_findings((centred,), given) == []
    with pytest.raises(
        GraphError,
        match=r"camera 'cam0' at \+800\.0 ms ended on the edge of its range, \+-800 ms"
        r" \(widened from the \+-100 ms given\).*--odom-association paired.*"
        r"--time-offset-range-ms",
    ):
        _widening(5000.0, given)
