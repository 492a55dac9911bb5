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

from qrgraph.graph.timeoffset import NS_PER_MS, TimeOffsetSettings, search_offset
from qrgraph.io.tum import read_tum
from qrgraph.refine import RefineOptions, refine
from qrgraph.sim.scenarios import get_scenario
from qrgraph.sim.session import simulate
from qrgraph.sim.truth import load_truth

if TYPE_CHECKING:
    from pathlib import Path

    from qrgraph.refine import RefineResult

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


def run(session: Path, out: Path, options: RefineOptions) -> RefineResult:
    dets = load_truth(session).detections(sigma_px=0.5, seed=0)
    return refine(
        session / "session.mcap",
        out,
        replace(options, map_path=session / "truth" / "landmarks.json", write_mcap=False),
        detection_source=lambda _rec, _layout: dets,
    )


def ate_m(session: Path, out: Path) -> float:
    """RMS position error against the truth interpolated at the estimate's stamps."""
    errors = load_truth(session).position_errors_m(read_tum(out / "trajectory.tum"))
    return float(np.sqrt(np.mean(errors**2)))


def test_offset_of_late_images_is_recovered(
    late_session: Path, on_time_session: Path, tmp_path: Path
) -> None:
    # Before 2026-12-20 the reference re-stamped the late session's detections, which left
    # out the 15 frames without a code: 75 frames against the 90 of the other runs.
    on_time = run(on_time_session, tmp_path / "on_time", RefineOptions())
    late = run(late_session, tmp_path / "late", RefineOptions())
    options = RefineOptions(time_offset=TimeOffsetSettings())
    fixed = run(late_session, tmp_path / "fixed", options)
    (entry,) = fixed.summary["time_offset"]
    assert entry["camera"] == "camera"
    assert abs(entry["offset_ms"] - DELAY_NS / 1e6) <= 3.0
    assert 0 < entry["sigma_ms"] < 10
    assert not entry["at_range_limit"]
    # the trajectory is written at capture times: image stamps minus the offset
    stamps = {int(t) for t in late.solution.frame_stamps_ns}
    offset_ns = round(entry["offset_ms"] * 1e6)
    assert {int(t) + offset_ns for t in fixed.solution.frame_stamps_ns} <= stamps
    assert on_time.summary["counts"]["frames"] == fixed.summary["counts"]["frames"]
    reference = ate_m(on_time_session, tmp_path / "on_time")
    assert ate_m(late_session, tmp_path / "fixed") <= 1.2 * reference
    assert ate_m(late_session, tmp_path / "late") > 1.2 * reference  # the delay mattered
    assert "time_offset" not in on_time.summary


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
