"""``qrgraph simulate``: render a scenario with known ground truth, and what it gets wrong."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING, Final

from qrgraph.errors import QrgraphError, SimulationError

if TYPE_CHECKING:
    import argparse

    from qrgraph.sim.scenarios import CalibrationError, Scenario

SIMULATED_ERRORS: Final = (
    ("--info-fx-error-pct", "%%", "published fx too large by this much"),
    ("--info-fy-error-pct", "%%", "published fy too large by this much"),
    ("--info-cx-error-px", "px", "published cx shifted by this much"),
    ("--info-cy-error-px", "px", "published cy shifted by this much"),
    ("--info-k1-error", "", "added to the published k1"),
    ("--image-delay-ms", "ms", "image stamps this much after the true capture time"),
)
"""``simulate``'s flags for what a recording gets wrong: flag, unit (help text), meaning."""


def run(args: argparse.Namespace) -> int:
    """Run ``qrgraph simulate`` with the parsed ``args``."""
    from qrgraph.sim.scenarios import SCENARIOS, get_scenario  # noqa: PLC0415
    from qrgraph.sim.session import simulate  # noqa: PLC0415

    if args.list:
        for name in sorted(SCENARIOS):
            print(name)  # noqa: T201
        return 0
    if args.out is None:
        msg = "simulate needs --out DIR (or --list)"
        raise QrgraphError(msg)
    overrides = {
        key: value
        for key, value in (
            ("duration_s", args.duration_s),
            ("camera_rate_hz", args.rate_hz),
            ("speed_m_s", getattr(args, "speed_m_s", None)),
        )
        if value is not None
    }
    calibration_error = _calibration_error(args)  # checks every flag of SIMULATED_ERRORS
    scenario = replace(
        get_scenario(args.scenario, **overrides),
        calibration_error=calibration_error,
        image_delay_ns=round(args.image_delay_ms * 1e6),
    )
    scenario = _moved_scenario(scenario, args)
    result = simulate(scenario, args.out, seed=args.seed, force=args.force)
    print(result.summary())  # noqa: T201
    return 0


def _moved_scenario(scenario: Scenario, args: argparse.Namespace) -> Scenario:
    """``scenario`` with ``--move-label``, ``--remove-label`` and ``--start-s`` applied."""
    from qrgraph.sim.moves import relocated, without_labels  # noqa: PLC0415

    moves = {}
    for label, *offset in getattr(args, "move_label", None) or []:
        try:
            moves[label] = tuple(float(v) for v in offset)
        except ValueError as err:
            msg = f"--move-label {label}: DX DY DZ must be numbers (m), found {offset}"
            raise SimulationError(msg) from err
    scenario = without_labels(relocated(scenario, moves), getattr(args, "remove_label", []))
    start_s = getattr(args, "start_s", None)
    if start_s is not None:
        scenario = replace(scenario, start_stamp_ns=scenario.start_stamp_ns + round(start_s * 1e9))
    return scenario


def _calibration_error(args: argparse.Namespace) -> CalibrationError | None:
    """The simulator's CameraInfo error of ``simulate``'s flags, or None when it has none."""
    from qrgraph.sim.scenarios import CalibrationError  # noqa: PLC0415

    for flag, _, _ in SIMULATED_ERRORS:
        value = getattr(args, flag[2:].replace("-", "_"))
        bound = " above -100" if flag.endswith("error-pct") else ""
        if not math.isfinite(value) or (bound and value <= -100):
            msg = f"{flag} must be a finite number{bound}, found {value}"
            raise SimulationError(msg)
    error = CalibrationError(
        fx_scale=1.0 + args.info_fx_error_pct / 100,
        fy_scale=1.0 + args.info_fy_error_pct / 100,
        cx_px=args.info_cx_error_px,
        cy_px=args.info_cy_error_px,
        k1=args.info_k1_error,
    )
    return None if error == CalibrationError() else error
