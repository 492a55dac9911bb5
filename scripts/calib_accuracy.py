"""True against estimated calibration and time offset on rendered sessions (docs/accuracy.md).

    PYTHONPATH=$PWD .venv/bin/python scripts/calib_accuracy.py [--seed 1] [--truth-corners]
        [--default-odometry]
    PYTHONPATH=$PWD .venv/bin/python scripts/calib_accuracy.py --ratios [--seeds 1 2 3]
        [--duration 18]
    PYTHONPATH=$PWD .venv/bin/python scripts/calib_accuracy.py --speed [--frames 1000 10000]

Each case renders the demo scenario (k3-free plumb_bob lens, low-noise odometry; see
``calibration_scenario``; ``--default-odometry`` keeps the demo's own odometry noise) with one
published-CameraInfo error or image delay, then runs
``qrgraph refine --refine-intrinsics --estimate-time-offset --map truth/landmarks.json``
(the real detector, unless ``--truth-corners`` feeds the truth corners plus 0.5 px noise)
and prints a markdown table of true and estimated fx, cx, cy, k1 and offset with 1-sigma,
the ATE without the estimation, on time (the intrinsics estimated, the same images and
odometry rendered without the delay) and with the estimation, and the seconds taken.

``--ratios`` runs the issue's two ATE checks on the real detector, seed by seed (``--seeds``,
``--duration``): fx and fy published 2 % too large, self-calibrated against the true
calibration; images 30 ms late, the offset estimated against the same session rendered
without the delay (the simulator draws the same images and odometry). It prints the errors
and the ATE ratios (the checks ask for at most 1.2).

``--speed`` times build and LM on the synthetic sessions of ``bench.py solve`` (2-3 codes
per frame, odometry) with the default corner factors, with the self-calibration factors
holding everything (``ProjectionFactorPPP``), refining intrinsics (``PPPC``) and both.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from qrgraph.api.records import RefineOptions
from qrgraph.api.refine import refine
from qrgraph.api.session import SessionInputs
from qrgraph.graph.selfcal import SelfCalSettings
from qrgraph.graph.timeoffset import TimeOffsetSettings
from qrgraph.sim.scenarios import CalibrationError, Scenario, get_scenario
from qrgraph.sim.session import simulate
from qrgraph.sim.truth import load_truth

# The synthetic sessions are a test fixture (tests/synthetic.py), not library code: the
# repository root goes on the path so that ``tests.synthetic`` imports (``python
# scripts/calib_accuracy.py`` puts only scripts/ on it).
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CASES = (
    ("fx, fy +2 %", CalibrationError(fx_scale=1.02, fy_scale=1.02), 0),
    ("cx +8 px, cy -6 px, k1 +0.03", CalibrationError(cx_px=8.0, cy_px=-6.0, k1=0.03), 0),
    ("images 30 ms late", None, 30_000_000),
    ("fx +1 %, images 50 ms late", CalibrationError(fx_scale=1.01, fy_scale=1.01), 50_000_000),
)


def calibration_scenario(*, default_odometry: bool = False, duration_s: float = 18.0) -> Scenario:
    """The demo loop, 18 s at 5 Hz, a k3-free lens, odometry with 10x lower noise variance.

    The same session as ``tests/graph/test_time_offset.py``; the default odometry noise
    (``default_odometry``) limits the time offset to about +-10 ms (docs/accuracy.md).
    """
    scenario = get_scenario(
        "demo", duration_s=duration_s, distortion_D=(-0.11, 0.045, 0.0006, -0.0004, 0.0)
    )
    if default_odometry:
        return scenario
    return replace(scenario, odometry=scenario.odometry.quieter(10))


def _run(
    session: Path,
    options: RefineOptions,
    *,
    truth_corners: bool = False,
    true_calibration: bool = False,
) -> dict:
    """Refine ``session`` (in memory): its summary, ATE against the truth and time.

    ``true_calibration`` detects and solves with the simulator's calibration instead of the
    published CameraInfo.
    """
    source = None
    if truth_corners:

        def source(recording, layout):  # noqa: ANN001, ANN202, ARG001
            return load_truth(session).detections(sigma_px=0.5, seed=0)

    calibrations = {"": load_truth(session).cameras[0].calibration} if true_calibration else None
    started = time.perf_counter()
    result = refine(
        SessionInputs(recording_path=session / "session.mcap", calibrations=calibrations),
        map=session / "truth" / "landmarks.json",
        options=options,
        detections=source,
    )
    seconds = time.perf_counter() - started
    errors = load_truth(session).position_errors_m(result.trajectory.to_trajectory())
    return {
        "summary": result.summary.to_json(),
        "ate_mm": 1000 * float(np.sqrt(np.mean(errors**2))),
        "seconds": seconds,
    }


def _cell(true: float, row: dict, digits: int) -> str:
    sigma = row["sigma"]
    pm = "" if sigma is None else f" ± {sigma:.{digits}f}"
    return f"{true:.{digits}f} / {row['estimated']:.{digits}f}{pm}"


def _speed(frames: int) -> None:
    from qrgraph.graph.build import GraphSettings, build_graph  # noqa: PLC0415
    from qrgraph.graph.init import initialize  # noqa: PLC0415
    from qrgraph.graph.solve import SolveSettings, optimize  # noqa: PLC0415
    from tests.synthetic import synthetic_session  # noqa: PLC0415

    problem, _ = synthetic_session(frames, seed=0, n_landmarks=20, known_pose_ids=(0, 5, 10, 15))
    initial = initialize(problem)
    for name, selfcal in (
        ("default corner factors", None),
        ("selfcal, all held (PPP)", SelfCalSettings(intrinsics=False)),
        ("--refine-intrinsics (PPPC)", SelfCalSettings()),
        ("--refine-intrinsics --refine-extrinsics", SelfCalSettings(extrinsics=True)),
    ):
        settings = SolveSettings(graph=GraphSettings(selfcal=selfcal))
        start = time.perf_counter()
        built = build_graph(problem, initial, settings.graph)
        ready = time.perf_counter()
        _, iterations, _, error = optimize(problem, built, settings)
        solved = time.perf_counter()
        print(
            f"| {frames} | {name} | {ready - start:.2f} | {solved - ready:.2f} | {iterations} |"
            f" {(solved - ready) / max(iterations, 1):.3f} | {error:.1f} |"
        )


def _ratios(seeds: list[int], duration_s: float) -> None:
    """The fx and time-offset checks on the real detector, one row per seed."""
    print(
        "| seed | fx error (sigma) | ATE true cal / self-cal (mm) | ratio |"
        " offset error (sigma) ms | ATE on time / estimated (mm) | ratio |"
    )
    print("|---|---|---|---|---|---|---|")
    delay_ns = 30_000_000
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            scenario = calibration_scenario(duration_s=duration_s)
            fx_session, late_session = Path(tmp) / f"fx{seed}", Path(tmp) / f"late{seed}"
            on_time_session = Path(tmp) / f"on_time{seed}"
            error = CalibrationError(fx_scale=1.02, fy_scale=1.02)
            simulate(replace(scenario, calibration_error=error), fx_session, seed=seed)
            simulate(replace(scenario, image_delay_ns=delay_ns), late_session, seed=seed)
            # the same images and odometry, stamped on time: "the run without the offset"
            simulate(scenario, on_time_session, seed=seed)
            true_fx = load_truth(fx_session).cameras[0].calibration.fx
            true = _run(fx_session, RefineOptions(), true_calibration=True)
            self_cal = RefineOptions(selfcal=SelfCalSettings())
            est = _run(fx_session, self_cal)
            fx = est["summary"]["calibration"][0]["intrinsics"]["fx"]
            on_time = _run(on_time_session, RefineOptions())
            offset_options = RefineOptions(time_offset=TimeOffsetSettings())
            late = _run(late_session, offset_options)
            (offset,) = late["summary"]["time_offset"]
            print(
                f"| {seed} | {100 * (fx['estimated'] - true_fx) / true_fx:+.3f} %"
                f" ({100 * fx['sigma'] / true_fx:.3f} %) | {true['ate_mm']:.2f} /"
                f" {est['ate_mm']:.2f} | {est['ate_mm'] / true['ate_mm']:.2f} |"
                f" {offset['offset_ms'] - delay_ns / 1e6:+.1f} ({offset['sigma_ms']:.1f}) |"
                f" {on_time['ate_mm']:.2f} / {late['ate_mm']:.2f} |"
                f" {late['ate_mm'] / on_time['ate_mm']:.2f} |"
            )
            sys.stdout.flush()


def main() -> None:
    """Render each case, refine it with and without the estimation, print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--truth-corners", action="store_true")
    parser.add_argument("--default-odometry", action="store_true")
    parser.add_argument("--ratios", action="store_true")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--duration", type=float, default=18.0)
    parser.add_argument("--speed", action="store_true")
    parser.add_argument("--frames", type=int, nargs="+", default=[1000, 10000])
    args = parser.parse_args()
    if args.ratios:
        _ratios(args.seeds, args.duration)
        return
    if args.speed:
        print("| frames | corner factors | build s | LM s | iterations | s/iteration | error |")
        print("|---|---|---|---|---|---|---|")
        for frames in args.frames:
            _speed(frames)
        return
    estimate = RefineOptions(selfcal=SelfCalSettings(), time_offset=TimeOffsetSettings())
    no_offset = replace(estimate, time_offset=None)
    print(
        "| session | fx true / est (px) | cx | cy | k1 | offset true / est (ms) |"
        " ATE plain / on time / estimated (mm) | refine s plain / estimated |"
    )
    print("|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for n, (name, error, delay_ns) in enumerate(CASES):
            session = Path(tmp) / f"s{n}"
            scenario = replace(
                calibration_scenario(default_odometry=args.default_odometry),
                calibration_error=error,
                image_delay_ns=delay_ns,
            )
            simulate(scenario, session, seed=args.seed)
            on_time_session = session
            if delay_ns:  # the same images and odometry, stamped on time
                on_time_session = Path(tmp) / f"s{n}-on-time"
                simulate(replace(scenario, image_delay_ns=0), on_time_session, seed=args.seed)
            truth = load_truth(session).cameras[0].calibration
            corners = args.truth_corners
            plain = _run(session, RefineOptions(), truth_corners=corners)
            est = _run(session, estimate, truth_corners=corners)
            on_time = _run(on_time_session, no_offset, truth_corners=corners)
            (cal,) = est["summary"]["calibration"]
            (offset,) = est["summary"]["time_offset"]
            p = cal["intrinsics"]
            print(
                f"| {name} | {_cell(truth.fx, p['fx'], 1)} | {_cell(truth.cx, p['cx'], 1)} |"
                f" {_cell(truth.cy, p['cy'], 1)} | {_cell(float(truth.D[0]), p['k1'], 3)} |"
                f" {delay_ns / 1e6:.1f} / {offset['offset_ms']:.1f} ± {offset['sigma_ms']:.1f} |"
                f" {plain['ate_mm']:.1f} / {on_time['ate_mm']:.1f} / {est['ate_mm']:.1f} |"
                f" {plain['seconds']:.1f} / {est['seconds']:.1f} |"
            )
            sys.stdout.flush()


if __name__ == "__main__":
    main()
