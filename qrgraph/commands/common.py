"""What the run commands share: their arguments as the API's records, and the console.

The console distinguishes information, warnings and errors: warnings always print (``warning:``),
information only with ``--verbose``, and ``--quiet`` leaves only the lines naming the files
written. Stamps in messages are as the findings give them; their numbers are in the JSON.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

from qrgraph.errors import GraphError

if TYPE_CHECKING:
    import argparse
    from collections.abc import Iterable

    from qrgraph.api.records import OutputOptions, RefineOptions
    from qrgraph.api.session import SessionInputs
    from qrgraph.graph.motion import MotionPrior
    from qrgraph.types import CameraCalibration, Finding

_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f]")


def plain(text: str) -> str:
    """``text`` with control characters escaped, so that a recording's names cannot drive it.

    An ``ESC[2J`` in a topic name would clear the user's terminal.
    """
    return _CONTROL.sub(lambda m: f"\\x{ord(m.group()):02x}", text)


def say(args: argparse.Namespace, text: str) -> None:
    """Print a line of the command's result, unless ``--quiet``."""
    if not getattr(args, "quiet", False):
        print(plain(text))  # noqa: T201


def print_findings(args: argparse.Namespace, findings: Iterable[Finding]) -> None:
    """Warnings as ``warning:`` lines, information too with ``--verbose``; none with ``--quiet``."""
    if getattr(args, "quiet", False):
        return
    verbose = getattr(args, "verbose", False)
    for finding in findings:
        if finding.severity != "info":
            print(f"warning: {plain(finding.message)}")  # noqa: T201
        elif verbose:
            print(f"info: {plain(finding.message)}")  # noqa: T201


def calibrations(args: argparse.Namespace) -> dict[str, CameraCalibration]:
    """``--camera-info [CAMERA=]FILE`` values, loaded, keyed by camera name ('' = the only one)."""
    from qrgraph.io.camera_info import load_camera_info_yaml  # noqa: PLC0415

    out: dict[str, CameraCalibration] = {}
    for value in args.camera_info or ():
        name, sep, file = value.partition("=")
        if not sep or "/" in name:
            name, file = "", value
        out[name] = load_camera_info_yaml(Path(file))
    return out


def session_inputs(args: argparse.Namespace) -> SessionInputs:
    """The recording and the topic and calibration overrides of a run command."""
    from qrgraph.api.session import SessionInputs  # noqa: PLC0415

    return SessionInputs(
        recording_path=args.recording,
        image_topics=args.image_topic,
        info_topics=args.camera_info_topic,
        detection_topics=args.detection_topic,
        odom_topic=args.odom_topic,
        online_topics=args.online_topic,
        base_frame=args.base_frame,
        calibrations=calibrations(args),
    )


def output_options(args: argparse.Namespace) -> OutputOptions:
    """``--force``, ``--no-mcap`` and ``--no-report``."""
    from qrgraph.api.records import OutputOptions  # noqa: PLC0415

    return OutputOptions(
        force=args.force,
        mcap=not getattr(args, "no_mcap", False),
        report=not getattr(args, "no_report", False),
    )


def refine_options(args: argparse.Namespace) -> RefineOptions:
    """The estimator's options of the solve arguments (refine and audit)."""
    from qrgraph.api.records import RefineOptions  # noqa: PLC0415

    return RefineOptions(
        planar=args.planar,
        loss=args.loss,
        sigma_px=args.sigma_px,
        odom_sigma_m=args.odom_sigma_m,
        odom_sigma_rad=args.odom_sigma_rad,
        odom_association=args.odom_association,
        motion_prior=_motion_prior(args),
        motion_prior_mode=args.motion_prior,
        **_self_calibration(args),
    )


def _self_calibration(args: argparse.Namespace) -> dict[str, Any]:
    """``RefineOptions`` fields of the self-calibration flags.

    ``--refine-intrinsics``, ``--refine-extrinsics`` and ``--estimate-time-offset``, with
    their prior sigmas and search range.
    """
    from qrgraph.graph.selfcal import SelfCalSettings  # noqa: PLC0415
    from qrgraph.graph.timeoffset import TimeOffsetSettings  # noqa: PLC0415

    selfcal = None
    if args.refine_intrinsics or args.refine_extrinsics:
        rot_deg, trans_m = args.extrinsic_sigmas
        selfcal = SelfCalSettings(
            intrinsics=args.refine_intrinsics,
            extrinsics=args.refine_extrinsics,
            focal_sigma_rel=args.focal_sigma_pct / 100,
            principal_sigma_px=args.principal_sigma_px,
            distortion_sigma=args.distortion_sigma,
            extrinsic_rotation_sigma_rad=math.radians(rot_deg),
            extrinsic_translation_sigma_m=trans_m,
        )
    offset = None
    if args.estimate_time_offset:
        offset = TimeOffsetSettings(range_ms=args.time_offset_range_ms)
    return {"selfcal": selfcal, "time_offset": offset}


def _motion_prior(args: argparse.Namespace) -> MotionPrior | None:
    """The MotionPrior of the noise options, or None for the defaults."""
    from qrgraph.graph.motion import MotionPrior  # noqa: PLC0415

    noise = {
        field: value
        for field, value in (
            ("accel_psd_m2_s3", args.motion_accel_psd),
            ("angular_accel_psd_rad2_s3", args.motion_angular_accel_psd),
        )
        if value is not None
    }
    if noise and args.motion_prior == "off":
        msg = "--motion-accel-psd and --motion-angular-accel-psd contradict --motion-prior off"
        raise GraphError(msg)
    return MotionPrior(**noise) if noise else None
