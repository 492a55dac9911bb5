"""Command line: argument parsing, then one call into the library per command.

Heavy imports live inside the handlers so that ``qrgraph --help`` is instant. Known errors
(:class:`qrgraph.errors.QrgraphError`, a missing input file) become one line on stderr and
exit code 1; anything else keeps its traceback. An interrupt (Ctrl-C, SIGINT) is one line and
exit code 130: outputs are renamed onto their final names only once complete, so an
interrupted command leaves none half-written.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from qrgraph import __version__
from qrgraph.commands.common import plain, write_error_line
from qrgraph.commands.simulate import SIMULATED_ERRORS
from qrgraph.errors import QrgraphError

EXIT_INTERRUPTED = 130
"""Exit code of an interrupted command (128 + SIGINT, as shells report it)."""
EXIT_BROKEN_PIPE = 141
"""Exit code when the reader of the printout closed the pipe (128 + SIGPIPE)."""

if TYPE_CHECKING:
    Subparsers = argparse._SubParsersAction[argparse.ArgumentParser]  # noqa: SLF001


class _Parser(argparse.ArgumentParser):
    """An argument parser whose help texts get the library's defaults when they are printed.

    A help text names a default the library holds as a ``{key}`` field of
    :func:`qrgraph.commands.defaults.help_defaults`, so that each default has one source; the
    records holding them are imported only for ``--help`` (they import gtsam).
    """

    def format_help(self) -> str:
        from qrgraph.commands.defaults import help_defaults  # noqa: PLC0415

        values: dict[str, str] | None = None
        for action in self._actions:
            if action.help and "{" in action.help:
                values = values or help_defaults()
                action.help = action.help.format_map(values)
        return super().format_help()


def _add_topic_overrides(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group(
        "topic overrides", "qrgraph finds topics by message type; these flags override a choice"
    )
    group.add_argument(
        "--image-topic", action="append", metavar="TOPIC", help="camera image topic (repeatable)"
    )
    group.add_argument(
        "--camera-info-topic", action="append", metavar="TOPIC", help="CameraInfo topic"
    )
    group.add_argument(
        "--detection-topic", action="append", metavar="TOPIC", help="recorded detections topic"
    )
    group.add_argument("--odom-topic", metavar="TOPIC", help="nav_msgs/Odometry topic")
    group.add_argument(
        "--online-topic", action="append", metavar="TOPIC", help="robot's online pose topic"
    )
    group.add_argument("--base-frame", default="base_link", help="robot body frame in tf")
    group.add_argument(
        "--camera-info",
        action="append",
        metavar="[CAMERA=]FILE",
        help="ROS camera_info YAML replacing a camera's recorded calibration (repeatable)",
    )


def _add_inspect(sub: Subparsers) -> None:
    inspect = sub.add_parser(
        "inspect",
        help="summarise a recording and what qrgraph will use from it",
        description="Print the duration, topics with types, counts and rates, the cameras "
        "with their calibration, and what qrgraph will use for what.",
    )
    inspect.add_argument("recording", type=Path, help="an .mcap file or a rosbag2 folder")
    inspect.add_argument("--json", type=Path, metavar="FILE", help="also write the report here")
    inspect.add_argument("--force", action="store_true", help="overwrite an existing --json FILE")
    _add_topic_overrides(inspect)
    inspect.set_defaults(command_module="inspect")


def _add_simulate(sub: Subparsers) -> None:
    simulate = sub.add_parser(
        "simulate",
        help="render a session with known ground truth",
        description="Render a named scenario into DIR/session.mcap, with ground truth in "
        "DIR/truth/.",
    )
    simulate.add_argument("--scenario", default="demo", help="scenario name (see --list)")
    simulate.add_argument("--out", type=Path, metavar="DIR", help="output folder")
    simulate.add_argument("--seed", type=int, default=0, help="random seed (default %(default)s)")
    simulate.add_argument("--duration-s", type=float, help="override the scenario's duration")
    simulate.add_argument("--rate-hz", type=float, help="override the camera frame rate")
    simulate.add_argument("--force", action="store_true", help="overwrite existing outputs")
    simulate.add_argument("--list", action="store_true", help="list the scenarios and exit")
    simulate.add_argument(
        "--speed-m-s", type=float, help="override the scenario's speed (another path timing)"
    )
    simulate.add_argument(
        "--start-s", type=float, help="start the session this many seconds after the default"
    )
    simulate.add_argument(
        "--move-label",
        nargs=4,
        action="append",
        metavar=("ID", "DX", "DY", "DZ"),
        default=[],
        help="hang label ID this far (m, in map) from its place: a label moved since another"
        " session (repeatable)",
    )
    simulate.add_argument(
        "--remove-label",
        action="append",
        metavar="ID",
        default=[],
        help="take label ID down: not in the scene, as a label removed since another session"
        " (repeatable)",
    )
    errors = simulate.add_argument_group(
        "sensor errors", "what the recording gets wrong (the truth is in DIR/truth/rig.json)"
    )
    for flag, unit, what in SIMULATED_ERRORS:
        errors.add_argument(flag, type=float, default=0.0, help=f"{what} ({unit or 'unitless'})")
    simulate.set_defaults(command_module="simulate")


def _positive_int(text: str) -> int:
    """An argparse type: a whole number of 1 or more."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        msg = f"expected a whole number of 1 or more, found {text!r}"
        raise argparse.ArgumentTypeError(msg)
    return value


def _add_detect(sub: Subparsers) -> None:
    detect = sub.add_parser(
        "detect",
        help="detect QR codes (and AprilTag/ArUco markers) in a recording or in image files",
        description="Decode every QR code in every camera image of a recording (or in image "
        "files), order its corners TL, TR, BR, BL and refine them, and write one JSON object "
        "per detection to a .jsonl file, with a summary beside it (docs/formats.md). Recorded "
        "AprilTag detections are read as they are. Results are cached in .qrgraph-cache/ "
        "beside the output, so a re-run with the same inputs and settings skips detection.",
    )
    detect.add_argument(
        "inputs",
        type=Path,
        nargs="+",
        metavar="INPUT",
        help="one recording (.mcap file or rosbag2 folder), or PNG/JPEG files and folders "
        "(searched recursively; stamp_ns is then the image's index)",
    )
    detect.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="FILE.jsonl|DIR",
        help="detections file (its summary goes beside it as FILE.summary.json), or a folder "
        "for DIR/detections.jsonl and DIR/detections.summary.json",
    )
    detect.add_argument(
        "--decoder",
        choices=["auto", "all", "zxing", "zbar", "opencv"],
        default="auto",
        help="auto: zxing-cpp, two binarizers and a read around unread symbols (default); "
        "all: also ZBar (slower, more recall)",
    )
    detect.add_argument(
        "--tags",
        default="none",
        metavar="DICT[,DICT...]",
        help="AprilTag/ArUco dictionaries to detect too, e.g. tag36h11,aruco_4x4_50 "
        "(default %(default)s; all of them together cost a few ms per frame)",
    )
    detect.add_argument(
        "--workers",
        type=_positive_int,
        default=len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1,
        help="detection processes (default: one per core, here %(default)s)",
    )
    detect.add_argument("--force", action="store_true", help="overwrite existing outputs")
    detect.add_argument(
        "--no-cache",
        action="store_true",
        help="detect again, neither reading nor writing the cache",
    )
    _add_topic_overrides(detect)
    detect.set_defaults(command_module="detect")


def _add_calibrate(sub: Subparsers) -> None:
    calibrate = sub.add_parser(
        "calibrate",
        help="camera intrinsics from views of a calibration board",
        description="Calibrate a camera from a folder of images or a recording's camera topic"
        " and write a ROS camera_info YAML, with OUT.report.json and OUT.coverage.png beside it.",
    )
    calibrate.add_argument("source", type=Path, help="image folder, .mcap file or rosbag2 folder")
    calibrate.add_argument(
        "--board",
        required=True,
        help="chessboard:COLSxROWS:SQUARE_M (inner corners) or "
        "charuco:SQUARESXxSQUARESY:SQUARE_M:MARKER_M:DICT",
    )
    calibrate.add_argument("--out", type=Path, required=True, help="camera_info YAML to write")
    calibrate.add_argument(
        "--model",
        choices=["plumb_bob", "rational_polynomial", "equidistant"],
        default="plumb_bob",
    )
    calibrate.add_argument(
        "--corners",
        choices=["classic", "sb"],
        default="classic",
        help="chessboard corner finder: OpenCV's classic one with cornerSubPix, or the SB one",
    )
    calibrate.add_argument("--fix-aspect-ratio", action="store_true", help="hold fx = fy")
    calibrate.add_argument(
        "--fix-k3",
        action="store_true",
        help="hold plumb_bob's k3 = 0: the model that refine --refine-intrinsics can refine",
    )
    calibrate.add_argument("--image-topic", metavar="TOPIC", help="camera topic of a recording")
    calibrate.add_argument("--force", action="store_true", help="overwrite existing outputs")
    calibrate.set_defaults(command_module="calibrate")


def _add_evaluate(sub: Subparsers) -> None:
    evaluate = sub.add_parser(
        "evaluate",
        help="compare a trajectory or landmark map with a reference",
        description="Compare an estimate with a reference, with evo's definitions. TUM "
        "trajectories (.tum, .txt) give ATE and rotation error (evo_ape, translation part and "
        "--pose_relation angle_deg), RPE in metres and degrees (evo_rpe with --all_pairs, "
        "which pairs every pose with the one --rpe-delta later; evo's default steps by the "
        "delta and uses fewer pairs; with --rpe-unit m also --pairs_from_reference) and "
        "heading error (the yaw difference only; the rotation error holds roll and pitch "
        "too); landmark maps (.json, .yaml) give position, orientation and size errors per "
        "landmark.",
    )
    evaluate.add_argument("estimate", type=Path, help="estimated trajectory or landmark map")
    evaluate.add_argument(
        "--reference", type=Path, required=True, help="reference of the same kind"
    )
    evaluate.add_argument(
        "--align",
        choices=("none", "se3", "sim3"),
        help="Umeyama alignment of the estimate to the reference (maps: none or se3; default"
        " {align})",
    )
    evaluate.add_argument(
        "--align-origin",
        action="store_true",
        help="instead, move the estimate so that its first pose is the reference's",
    )
    evaluate.add_argument(
        "--max-diff-s",
        type=float,
        help="largest time difference of associated poses (default {max_diff_s} s)",
    )
    evaluate.add_argument("--rpe-delta", type=float, help="RPE pose spacing (default {rpe_delta})")
    evaluate.add_argument(
        "--rpe-unit",
        choices=("frames", "m"),
        help="unit of --rpe-delta: associated poses or metres of reference path (default"
        " {rpe_unit})",
    )
    evaluate.add_argument(
        "--allow-partial",
        action="store_true",
        help="evaluate even when fewer than half of the reference's stamps associate (refused"
        " otherwise)",
    )
    evaluate.add_argument(
        "--json",
        action="store_true",
        help="print JSON instead of a table: the statistics only (docs/formats.md)",
    )
    evaluate.add_argument(
        "--json-arrays",
        action="store_true",
        help="print JSON with the per-pose errors and the RPE pairs too (implies --json)",
    )
    evaluate.add_argument(
        "--plot",
        type=Path,
        metavar="FILE.png",
        help="also write a picture: trajectories from above and the error over time, or the"
        " error per landmark",
    )
    evaluate.set_defaults(command_module="evaluate")


def _add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """The recording in, the output folder, and --force: common to the run commands."""
    parser.add_argument("recording", type=Path, help="an .mcap file or a rosbag2 folder")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    parser.add_argument("--force", action="store_true", help="overwrite existing outputs")
    _add_console_arguments(parser)


def _add_console_arguments(parser: argparse.ArgumentParser) -> None:
    """``--verbose`` and ``--quiet``: how much of what the run found is printed."""
    loudness = parser.add_mutually_exclusive_group()
    loudness.add_argument(
        "-v", "--verbose", action="store_true", help="also print information, not only warnings"
    )
    loudness.add_argument(
        "-q", "--quiet", action="store_true", help="print neither warnings nor results"
    )


def _add_solve_arguments(parser: argparse.ArgumentParser) -> None:
    """The estimator's options: common to refine and audit."""
    parser.add_argument("--map", type=Path, help="landmark map (JSON or YAML)")
    parser.add_argument(
        "--planar",
        action=argparse.BooleanOptionalAction,
        help="hold z, roll and pitch of the base near constant (default: when the odometry is"
        " planar, 2D, and a landmark position is known)",
    )
    parser.add_argument(
        "--loss", choices=("huber", "cauchy", "none"), help="robust loss (default {loss})"
    )
    parser.add_argument("--no-mcap", action="store_true", help="do not write refined.mcap")
    parser.add_argument("--sigma-px", type=float, help="override every corner's sigma (px)")
    parser.add_argument(
        "--odom-sigma-m",
        type=float,
        metavar="M",
        help="odometry noise per frame step, translation. Default: the growth of the odometry"
        " messages' covariance where it is sane, else {odom_translation_floor_m} m +"
        " {odom_translation_pct} %% of the step; either is loosened where the codes show the"
        " odometry noisier (summary.json odometry_noise). Given: this floor +"
        " {odom_translation_pct} %% of the step, covariance unused, nothing loosened",
    )
    parser.add_argument(
        "--odom-sigma-rad",
        type=float,
        metavar="RAD",
        help="odometry noise per frame step, rotation. Default: as for --odom-sigma-m, with"
        " {odom_rotation_floor_rad} rad + {odom_rotation_pct} %% of the turn +"
        " {odom_rotation_per_m_rad} rad per metre of the step. Given: this floor + the same"
        " growth",
    )
    parser.add_argument(
        "--odom-association",
        choices=("auto", "interpolate", "paired"),
        help="odometry at each frame's stamp (interpolate), or message k for camera frame k "
        "(paired: odometry synced upstream whose own stamps are wrong); auto: paired when "
        "there is one message per frame, their intervals follow the frames' and paired fits "
        "as well, else interpolate (default {odom_association}; summary.json "
        "odometry_association)",
    )
    motion = parser.add_argument_group(
        "motion prior",
        "a constant-velocity prior between consecutive frames that no odometry links",
    )
    motion.add_argument(
        "--motion-prior",
        nargs="?",
        choices=("auto", "on", "off"),
        const="on",
        help="tie frames no odometry links to their neighbours at constant velocity (frames "
        "with neither detections nor odometry then get a pose too): on, off, or auto (on when "
        "the session has odometry, for the frames outside its span); default "
        "{motion_prior_mode}",
    )
    motion.add_argument(
        "--motion-accel-psd",
        type=float,
        metavar="M2_S3",
        help="spectral density of the acceleration noise (m^2/s^3, default {motion_accel_psd})",
    )
    motion.add_argument(
        "--motion-angular-accel-psd",
        type=float,
        metavar="RAD2_S3",
        help="spectral density of the angular acceleration noise (rad^2/s^3, default"
        " {motion_angular_accel_psd})",
    )

    calib = parser.add_argument_group(
        "self-calibration", "estimate what the recording's CameraInfo, tf or stamps get wrong"
    )
    calib.add_argument(
        "--refine-intrinsics",
        action="store_true",
        help="estimate fx, fy, cx, cy and distortion per camera (prior: CameraInfo)",
    )
    calib.add_argument(
        "--refine-extrinsics",
        nargs="?",
        choices=["auto", "on", "off"],
        const="on",
        default="auto",
        help="estimate T_base_cam per camera (prior: tf): on (the flag alone), off, or auto:"
        " on a rig of two or more cameras (default: auto)",
    )
    calib.add_argument(
        "--estimate-time-offset",
        action="store_true",
        help="estimate each camera's image-stamp delay against odometry",
    )
    calib.add_argument(
        "--focal-sigma-pct", type=float, help="fx, fy prior sigma (%%, default {focal_sigma_pct})"
    )
    calib.add_argument(
        "--principal-sigma-px",
        type=float,
        help="cx, cy prior sigma (px, default {principal_sigma_px})",
    )
    calib.add_argument(
        "--distortion-sigma", type=float, help="distortion prior sigma (default {distortion_sigma})"
    )
    calib.add_argument(
        "--extrinsic-sigmas",
        type=float,
        nargs=2,
        metavar=("DEG", "M"),
        help="T_base_cam prior sigmas: rotation deg, translation m (default"
        " {extrinsic_sigma_deg} {extrinsic_sigma_m})",
    )
    calib.add_argument(
        "--time-offset-range-ms",
        type=float,
        help="search the offset within +-this (ms, default {time_offset_range_ms})",
    )


def _add_refine(sub: Subparsers) -> None:
    refine = sub.add_parser(
        "refine",
        help="batch-estimate the trajectory, the landmark map and unknown sizes",
        description="Build one factor graph over the whole session (QR-corner reprojection, "
        "odometry, payload and map priors), optimize it, and write DIR/trajectory.tum, "
        "DIR/landmarks.json, DIR/summary.json, DIR/refined.mcap and a self-contained "
        "DIR/report.html with plots (trajectory and map, residuals over time and per landmark).",
    )
    _add_run_arguments(refine)
    _add_solve_arguments(refine)
    _add_topic_overrides(refine)
    refine.add_argument("--no-report", action="store_true", help="do not write report.html")
    refine.set_defaults(command_module="refine")


def _add_audit(sub: Subparsers) -> None:
    audit = sub.add_parser(
        "audit",
        help="refine, then audit the deployment: online localization, labels, coverage, data",
        description="Run refine, then compare the robot's online pose streams with the refined "
        "trajectory, check every label against what the images alone say of it (moved or "
        "misprinted labels, size mismatches, codes never seen or seen from one side, high "
        "residuals), find where no code was in view and what data is damaged. Writes refine's "
        "outputs plus DIR/audit.json and a self-contained DIR/report.html.",
    )
    _add_run_arguments(audit)
    _add_solve_arguments(audit)
    audit.add_argument(
        "--moved-min-m",
        type=float,
        metavar="M",
        help="flag a label as moved beyond {moved_nsigma} sigma and this distance (default"
        " {moved_min_m} m)",
    )
    audit.add_argument(
        "--high-residual-px",
        type=float,
        metavar="PX",
        help="flag a landmark whose RMS reprojection error exceeds this (default"
        " {high_residual_px} px)",
    )
    _add_topic_overrides(audit)
    audit.set_defaults(command_module="audit")


def _add_baseline(sub: Subparsers) -> None:
    baseline = sub.add_parser(
        "baseline",
        help="the founding paper's per-frame method (Li, Yu and Sheng 2023)",
        description="Position every frame on its own, as the founding paper does: PnP per "
        "code, the payload's partition, depth-weighted fusion, heading from travel. Writes "
        "DIR/trajectory.tum like refine, so the two compare with the same tools.",
    )
    _add_run_arguments(baseline)
    baseline.add_argument("--map", type=Path, help="landmark map overriding the payloads")
    baseline.add_argument(
        "--pnp",
        choices=("ippe", "epnp"),
        default="ippe",
        help="IPPE_SQUARE (default, a fair baseline) or EPnP (the paper's literal choice, "
        "degenerate on one code's 4 coplanar corners)",
    )
    baseline.add_argument(
        "--decoder",
        choices=("auto", "all", "zxing", "zbar", "opencv"),
        default="auto",
        help="QR decoder; auto is refine's, so that the two differ only in estimation",
    )
    _add_topic_overrides(baseline)
    baseline.set_defaults(command_module="baseline")


def build_parser() -> argparse.ArgumentParser:
    """The ``qrgraph`` argument parser."""
    parser: argparse.ArgumentParser = _Parser(
        prog="qrgraph",
        description="Offline batch estimation of robot trajectories and QR landmark maps "
        "from ROS 2 recordings.",
    )
    parser.add_argument("--version", action="version", version=f"qrgraph {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_inspect(sub)
    _add_simulate(sub)
    _add_detect(sub)
    _add_calibrate(sub)
    _add_evaluate(sub)
    _add_refine(sub)
    _add_baseline(sub)
    _add_audit(sub)
    _add_survey(sub)
    return parser


def _add_survey(sub: Subparsers) -> None:
    survey = sub.add_parser(
        "survey",
        help="one site map from several sessions",
        description="Refine each recording on its own (in parallel), reduce each to a Gaussian "
        "over the landmarks it saw and solve one site map; a label that moved between sessions "
        "is kept as one landmark per place and flagged moved_between_sessions, and labels "
        "that sessions had in view and did not see are flagged missing or new. A session that "
        "knows no landmark position is placed through the labels it shares with the others. "
        "With --map (an earlier survey's landmarks.json), each session is refined without the "
        "map position of a label moved since, and labels moved_since_map, missing and new "
        "since the map are reported. "
        "Writes DIR/landmarks.json (usable as --map), DIR/trajectories/<session>.tum, "
        "DIR/report.html and DIR/survey.json (docs/scaling.md, docs/formats.md).",
    )
    survey.add_argument("recordings", type=Path, nargs="+", metavar="REC", help="sessions")
    survey.add_argument(
        "--map",
        type=Path,
        metavar="MAP",
        help="landmark map for every session, such as an earlier survey's landmarks.json: what "
        "changed since it is reported",
    )
    survey.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    survey.add_argument(
        "--workers", type=_positive_int, help="local worker processes (default: one per core)"
    )
    survey.add_argument(
        "--ray",
        nargs="?",
        const="",
        metavar="ADDRESS",
        help="run the sessions on Ray: a local Ray without ADDRESS (or RAY_ADDRESS), else that "
        "cluster (pip install qrgraph[ray])",
    )
    survey.add_argument(
        "--mode",
        choices=("reduced", "exact"),
        default="reduced",
        help="fuse the sessions' Gaussians, or solve one graph over all their views",
    )
    survey.add_argument("--force", action="store_true", help="overwrite existing outputs")
    survey.add_argument("--no-report", action="store_true", help="do not write report.html")
    survey.add_argument("--verbose", action="store_true", help="also print information")
    survey.add_argument("--quiet", action="store_true", help="print nothing but errors")
    survey.set_defaults(command_module="survey")


def _interrupted(command: str) -> int:
    print(
        f"qrgraph {command}: interrupted; outputs not yet complete were not written",
        file=sys.stderr,
    )
    return EXIT_INTERRUPTED


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``qrgraph`` console script."""
    args = build_parser().parse_args(argv)
    # what ran, for the outputs' provenance (summary.json, audit.json)
    args.command_line = ("qrgraph", *(sys.argv[1:] if argv is None else argv))
    try:
        module = importlib.import_module(f"qrgraph.commands.{args.command_module}")
        return int(module.run(args))
    except (QrgraphError, FileNotFoundError, IsADirectoryError, PermissionError) as err:
        # an input that is missing, a folder or unreadable names itself: "FILE: Is a directory"
        said = str(err)
        if isinstance(err, OSError) and err.filename:
            said = f"{err.filename}: {err.strerror}"
        print(f"qrgraph {args.command}: error: {plain(said)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return _interrupted(args.command)
    except SystemError as err:
        # Ctrl-C inside compiled code (numba) surfaces as "returned a result with an exception
        # set", caused (through one or more such errors) by the KeyboardInterrupt.
        cause: BaseException | None = err
        while isinstance(cause, SystemError):
            cause = cause.__cause__ or cause.__context__
        if not isinstance(cause, KeyboardInterrupt):
            raise
        return _interrupted(args.command)
    except BrokenPipeError:
        # Whoever read the printout went away (``| head``): stop quietly, and keep Python from
        # complaining again when it flushes stdout at exit.
        import os  # noqa: PLC0415

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
    except OSError as err:
        # a full disk, a read-only file system, a quota: the path and why, not a traceback
        line = write_error_line(err)
        if line is None:
            raise
        print(f"qrgraph {args.command}: error: {plain(line)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
