"""What the run commands share: their arguments as the API's records, and the console.

The console distinguishes information, warnings and errors: warnings always print (``warning:``),
information only with ``--verbose``, and ``--quiet`` leaves only the lines naming the files
written. Stamps in messages are as the findings give them; their numbers are in the JSON.
"""

from __future__ import annotations

import math
import re
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from qrgraph.errors import GraphError
from qrgraph.types import aggregate

if TYPE_CHECKING:
    import argparse
    from collections.abc import Iterable, Iterator, Sequence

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


def write_error_line(err: OSError) -> str | None:
    """One line for an error of the user's system while writing, such as a full disk.

    The errnos of :data:`qrgraph.io.atomic.WRITE_ERRNOS`: the path (when the error names
    one) and the errno's text; None for any other error, which keeps its traceback.
    """
    from qrgraph.io.atomic import WRITE_ERRNOS, write_error  # noqa: PLC0415

    if err.errno not in WRITE_ERRNOS:
        return None
    return str(write_error(Path(err.filename) if err.filename else Path("an output"), err))


def command_text(args: argparse.Namespace) -> str:
    """The run's command line, as ``--out``'s lock file names it for a refused second run."""
    return " ".join(getattr(args, "command_line", None) or ("qrgraph",))


def say(args: argparse.Namespace, text: str) -> None:
    """Print a line of the command's result, unless ``--quiet``."""
    if not getattr(args, "quiet", False):
        print(plain(text))  # noqa: T201


def print_findings(args: argparse.Namespace, findings: Iterable[Finding]) -> None:
    """Warnings as ``warning:`` lines, information too with ``--verbose``; none with ``--quiet``.

    More than a few findings of one kind are one line with their count (:func:`aggregate`).
    """
    if getattr(args, "quiet", False):
        return
    verbose = getattr(args, "verbose", False)
    for finding in aggregate(findings):
        if finding.severity != "info":
            print(f"warning: {plain(finding.message)}")  # noqa: T201
        elif verbose:
            print(f"info: {plain(finding.message)}")  # noqa: T201


def calibrations(args: argparse.Namespace) -> dict[str, CameraCalibration]:
    """``--camera-info [CAMERA=]FILE`` values, loaded, keyed by camera name ('' = the only one)."""
    from qrgraph.io.camera_info import load_camera_info_yaml  # noqa: PLC0415

    return {name: load_camera_info_yaml(file) for name, file in _camera_info_files(args)}


def _camera_info_files(args: argparse.Namespace) -> list[tuple[str, Path]]:
    """``--camera-info [CAMERA=]FILE`` values as (camera name, file); '' is the only camera."""
    out = []
    for value in getattr(args, "camera_info", None) or ():
        name, sep, file = value.partition("=")
        if not sep or "/" in name:
            name, file = "", value
        out.append((name, Path(file)))
    return out


def run_inputs(
    args: argparse.Namespace, recordings: Iterable[Path]
) -> list[tuple[str, Path | None]]:
    """What a run command reads, for :func:`qrgraph.io.atomic.refuse_inputs_as_outputs`.

    Each of ``recordings`` (a rosbag2 folder for its ``metadata.yaml``), ``--map`` and the
    ``--camera-info`` files, with the name messages give it.
    """
    inputs: list[tuple[str, Path | None]] = [
        ("the recording", path.parent if path.name == "metadata.yaml" else path)
        for path in map(Path, recordings)
    ]
    inputs.append(("the --map file", getattr(args, "map", None)))
    inputs.extend(("the --camera-info file", file) for _, file in _camera_info_files(args))
    return inputs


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


def given(**values: Any) -> dict[str, Any]:  # noqa: ANN401
    """The ``values`` that are not None: the flags given, so that a record's defaults hold.

    The parser leaves flags whose default a record holds at None
    (:mod:`qrgraph.commands.defaults`), and the record gets only what was given.
    """
    return {name: value for name, value in values.items() if value is not None}


def refine_options(args: argparse.Namespace) -> RefineOptions:
    """The estimator's options of the solve arguments (refine and audit)."""
    from qrgraph.api.records import RefineOptions  # noqa: PLC0415

    return RefineOptions(
        planar=args.planar,
        sigma_px=args.sigma_px,
        odom_sigma_m=args.odom_sigma_m,
        odom_sigma_rad=args.odom_sigma_rad,
        motion_prior=_motion_prior(args),
        **given(
            loss=args.loss,
            odom_association=args.odom_association,
            motion_prior_mode=args.motion_prior,
        ),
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
    if args.refine_intrinsics or args.refine_extrinsics != "off":
        rot_deg, trans_m = args.extrinsic_sigmas or (None, None)
        focal_pct = args.focal_sigma_pct
        selfcal = SelfCalSettings(  # extrinsics: RefineOptions.extrinsics decides per session
            intrinsics=args.refine_intrinsics,
            extrinsics=False,
            **given(
                focal_sigma_rel=None if focal_pct is None else focal_pct / 100,
                principal_sigma_px=args.principal_sigma_px,
                distortion_sigma=args.distortion_sigma,
                extrinsic_rotation_sigma_rad=None if rot_deg is None else math.radians(rot_deg),
                extrinsic_translation_sigma_m=trans_m,
            ),
        )
    offset = None
    if args.estimate_time_offset:
        offset = TimeOffsetSettings(**given(range_ms=args.time_offset_range_ms))
    if selfcal == SelfCalSettings(intrinsics=False, extrinsics=False):
        selfcal = None  # the defaults: nothing to carry
    return {"selfcal": selfcal, "extrinsics": args.refine_extrinsics, "time_offset": offset}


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


@contextmanager
def guarded_out(
    args: argparse.Namespace,
    out_dir: Path,
    names: Sequence[str],
    inputs: list[tuple[str, Path | None]],
) -> Iterator[None]:
    """Run a command's work with its output folder guarded.

    An output that is one of the ``inputs`` is refused first, even with ``--force``; a
    second run into the same folder while this one runs is refused (``.qrgraph.lock``); an
    ``out_dir`` the run creates is removed again if the run fails before writing into it.
    """
    from qrgraph.io.atomic import (  # noqa: PLC0415
        output_lock,
        refuse_inputs_as_outputs,
        removed_if_unused,
    )

    refuse_inputs_as_outputs(out_dir, names, inputs)
    with removed_if_unused(out_dir), output_lock(out_dir, command_text(args)):
        yield
