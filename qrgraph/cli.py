"""Command line: argument parsing, then one call into the library per command.

Heavy imports live inside the handlers so that ``qrgraph --help`` is instant. Known errors
(:class:`qrgraph.errors.QrgraphError`, a missing input file) become one line on stderr and
exit code 1; anything else keeps its traceback. An interrupt (Ctrl-C, SIGINT) is one line and
exit code 130: outputs are renamed onto their final names only once complete, so an
interrupted command leaves none half-written.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from qrgraph import __version__
from qrgraph.errors import GraphError, OutputError, QrgraphError

EXIT_INTERRUPTED = 130
"""Exit code of an interrupted command (128 + SIGINT, as shells report it)."""
EXIT_BROKEN_PIPE = 141
"""Exit code when the reader of the printout closed the pipe (128 + SIGPIPE)."""

if TYPE_CHECKING:
    from qrgraph.pipeline import SessionInputs

    Subparsers = argparse._SubParsersAction[argparse.ArgumentParser]  # noqa: SLF001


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


def _calibrations(args: argparse.Namespace) -> dict[str, Any]:
    """``--camera-info [CAMERA=]FILE`` values, loaded, keyed by camera name ('' = the only one)."""
    from qrgraph.io.camera_info import load_camera_info_yaml  # noqa: PLC0415

    out: dict[str, Any] = {}
    for value in args.camera_info or ():
        name, sep, file = value.partition("=")
        if not sep or "/" in name:
            name, file = "", value
        out[name] = load_camera_info_yaml(Path(file))
    return out


def _cmd_inspect(args: argparse.Namespace) -> int:
    from qrgraph.io.atomic import atomic_write_text, prepare_output_file  # noqa: PLC0415
    from qrgraph.io.session import format_inspect, inspect_recording  # noqa: PLC0415

    report = inspect_recording(
        args.recording,
        image_topics=args.image_topic,
        info_topics=args.camera_info_topic,
        detection_topics=args.detection_topic,
        odom_topic=args.odom_topic,
        online_topics=args.online_topic,
        base_frame=args.base_frame,
        calibrations=_calibrations(args),
    )
    print(format_inspect(report))
    if args.json is not None:
        if args.json.exists() and not args.force:
            msg = f"{args.json} exists; pass --force to overwrite it"
            raise OutputError(msg)
        prepare_output_file(args.json)
        atomic_write_text(args.json, json.dumps(report.to_json(), indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    from qrgraph.sim.scenarios import SCENARIOS, get_scenario  # noqa: PLC0415
    from qrgraph.sim.session import simulate  # noqa: PLC0415

    if args.list:
        for name in sorted(SCENARIOS):
            print(name)
        return 0
    if args.out is None:
        msg = "simulate needs --out DIR (or --list)"
        raise QrgraphError(msg)
    overrides = {
        key: value
        for key, value in (("duration_s", args.duration_s), ("camera_rate_hz", args.rate_hz))
        if value is not None
    }
    calibration_error = _calibration_error(args)  # checks every flag of SIMULATED_ERRORS
    scenario = replace(
        get_scenario(args.scenario, **overrides),
        calibration_error=calibration_error,
        image_delay_ns=round(args.image_delay_ms * 1e6),
    )
    result = simulate(scenario, args.out, seed=args.seed, force=args.force)
    print(result.summary())
    return 0


SIMULATED_ERRORS: Final = (
    ("--info-fx-error-pct", "%%", "published fx too large by this much"),
    ("--info-fy-error-pct", "%%", "published fy too large by this much"),
    ("--info-cx-error-px", "px", "published cx shifted by this much"),
    ("--info-cy-error-px", "px", "published cy shifted by this much"),
    ("--info-k1-error", "", "added to the published k1"),
    ("--image-delay-ms", "ms", "image stamps this much after the true capture time"),
)
"""``simulate``'s flags for what a recording gets wrong: flag, unit (help text), meaning."""


def _calibration_error(args: argparse.Namespace) -> Any:  # noqa: ANN401
    """The simulator's CameraInfo error of ``simulate``'s flags, or None when it has none."""
    from qrgraph.errors import SimulationError  # noqa: PLC0415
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


def _cmd_detect(args: argparse.Namespace) -> int:
    from qrgraph.detection.detector import detect_outputs, run_detect  # noqa: PLC0415
    from qrgraph.detection.tags import parse_tags  # noqa: PLC0415

    report = run_detect(
        args.inputs,
        args.out,
        decoder=args.decoder,
        tags=parse_tags(args.tags),
        image_topics=args.image_topic,
        info_topics=args.camera_info_topic,
        detection_topics=args.detection_topic,
        calibrations=_calibrations(args),
        force=args.force,
        workers=args.workers,
        cache=not args.no_cache,
    )
    print(report.summary())
    jsonl, summary = detect_outputs(args.out)
    print(f"wrote {jsonl} and {summary}")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from qrgraph.calib.calibrate import run_calibrate  # noqa: PLC0415
    from qrgraph.detection.board import parse_board  # noqa: PLC0415

    result, written = run_calibrate(
        args.source,
        parse_board(args.board),
        args.out,
        model=args.model,
        fix_aspect_ratio=args.fix_aspect_ratio,
        fix_k3=args.fix_k3,
        method=args.corners,
        image_topic=args.image_topic,
        force=args.force,
    )
    cal = result.calibration
    print(
        f"{cal.distortion_model} {cal.width_px}x{cal.height_px}: fx {cal.fx:.2f} fy {cal.fy:.2f}"
        f" cx {cal.cx:.2f} cy {cal.cy:.2f} D {[round(float(v), 5) for v in cal.D]}"
    )
    print(
        f"RMS {result.rms_px:.3f} px over {len(result.per_view_rms_px)} views,"
        f" image coverage {result.coverage:.0%}"
    )
    for name, rms in result.per_view_rms_px:
        print(f"  {name}: {rms:.3f} px")
    for name, reason in result.rejected:
        print(f"  rejected {name}: {reason}")
    for path in written:
        print(f"wrote {path}")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from qrgraph.evaluation.evaluate_files import (  # noqa: PLC0415
        evaluate_files,
        format_evaluation,
        write_evaluation_plot,
    )
    from qrgraph.io.atomic import prepare_output_file  # noqa: PLC0415

    if args.plot is not None:
        prepare_output_file(args.plot)
    result = evaluate_files(
        args.estimate,
        args.reference,
        align=args.align,
        max_diff_s=args.max_diff_s,
        rpe_delta=args.rpe_delta,
        rpe_unit=args.rpe_unit,
        align_origin=args.align_origin,
    )
    if args.json:
        print(json.dumps(result.to_json(), indent=2, allow_nan=False))
    else:
        print(format_evaluation(result), end="")
    if args.plot is not None:
        write_evaluation_plot(args.plot, result)
        if not args.json:
            print(f"wrote {args.plot}")
    return 0


def _session_inputs(args: argparse.Namespace) -> SessionInputs:
    from qrgraph.pipeline import SessionInputs  # noqa: PLC0415

    return SessionInputs(
        recording_path=args.recording,
        image_topics=args.image_topic,
        info_topics=args.camera_info_topic,
        detection_topics=args.detection_topic,
        odom_topic=args.odom_topic,
        online_topics=args.online_topic,
        base_frame=args.base_frame,
        calibrations=_calibrations(args),
    )


def _cmd_refine(args: argparse.Namespace) -> int:
    from qrgraph.refine import refine  # noqa: PLC0415

    options = replace(_refine_options(args), write_report=not args.no_report)
    result = refine(_session_inputs(args), args.out, options)
    summary = result.summary
    print(
        f"refined {summary['counts']['frames']} frames and {summary['counts']['landmarks']}"
        f" landmarks in {summary['frame']}: {summary['solver']['iterations']} iterations"
    )
    for warning in summary["warnings"]:
        print(f"warning: {warning}")
    for path in result.written:
        print(f"wrote {path}")
    return 0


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


def _cmd_audit(args: argparse.Namespace) -> int:
    from qrgraph.evaluation.health import AuditSettings  # noqa: PLC0415
    from qrgraph.evaluation.run import AuditOptions, audit  # noqa: PLC0415

    options = AuditOptions(
        refine=_refine_options(args),
        settings=AuditSettings(
            moved_min_m=args.moved_min_m, high_residual_px=args.high_residual_px
        ),
    )
    result = audit(_session_inputs(args), args.out, options)
    document = result.document
    verdict = document["verdict"]
    findings = len(verdict["reasons"])
    print("healthy" if verdict["healthy"] else f"needs attention: {findings} findings")
    for reason in verdict["reasons"]:
        print(f"  {reason}")
    for entry in document["online"]:
        rmse, top, heading = (
            "n/a" if entry[k] is None else f"{entry[k]:.3f}"
            for k in ("position_rmse_m", "position_max_m", "heading_rmse_deg")
        )
        print(
            f"online {entry['topic']}: position RMSE {rmse} m, max {top} m,"
            f" heading RMSE {heading} deg"
        )
    for path in result.written:
        print(f"wrote {path}")
    return 0


def _cmd_baseline(args: argparse.Namespace) -> int:
    from qrgraph.pipeline import run_baseline_recording  # noqa: PLC0415

    report = run_baseline_recording(
        _session_inputs(args),
        args.out,
        map_path=args.map,
        pnp=args.pnp,
        decoder=args.decoder,
        force=args.force,
    )
    stats = report.stats
    print(
        f"baseline (Li, Yu and Sheng 2023): {report.poses} poses from {stats.frames} frames"
        f" with codes, {stats.codes_used} codes used, skipped {stats.skipped or 'none'}"
    )
    for warning in report.warnings:
        print(f"warning: {warning}")
    for path in report.outputs:
        print(f"wrote {path}")
    return 0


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
    inspect.set_defaults(handler=_cmd_inspect)


def _add_simulate(sub: Subparsers) -> None:
    simulate = sub.add_parser(
        "simulate",
        help="render a session with known ground truth",
        description="Render a named scenario into DIR/session.mcap, with ground truth in "
        "DIR/truth/.",
    )
    simulate.add_argument("--scenario", default="demo", help="scenario name (see --list)")
    simulate.add_argument("--out", type=Path, metavar="DIR", help="output folder")
    simulate.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    simulate.add_argument("--duration-s", type=float, help="override the scenario's duration")
    simulate.add_argument("--rate-hz", type=float, help="override the camera frame rate")
    simulate.add_argument("--force", action="store_true", help="overwrite existing outputs")
    simulate.add_argument("--list", action="store_true", help="list the scenarios and exit")
    errors = simulate.add_argument_group(
        "sensor errors", "what the recording gets wrong (the truth is in DIR/truth/rig.json)"
    )
    for flag, unit, what in SIMULATED_ERRORS:
        errors.add_argument(flag, type=float, default=0.0, help=f"{what} ({unit or 'unitless'})")
    simulate.set_defaults(handler=_cmd_simulate)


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
        "(default none; all of them together cost a few ms per frame)",
    )
    detect.add_argument(
        "--workers", type=_positive_int, default=1, help="detection processes (default 1)"
    )
    detect.add_argument("--force", action="store_true", help="overwrite existing outputs")
    detect.add_argument(
        "--no-cache",
        action="store_true",
        help="detect again, neither reading nor writing the cache",
    )
    _add_topic_overrides(detect)
    detect.set_defaults(handler=_cmd_detect)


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
    calibrate.set_defaults(handler=_cmd_calibrate)


def _add_evaluate(sub: Subparsers) -> None:
    evaluate = sub.add_parser(
        "evaluate",
        help="compare a trajectory or landmark map with a reference",
        description="Compare an estimate with a reference, with evo's definitions. TUM "
        "trajectories (.tum, .txt) give ATE, RPE and heading error; landmark maps (.json, "
        ".yaml) give position, orientation and size errors per landmark.",
    )
    evaluate.add_argument("estimate", type=Path, help="estimated trajectory or landmark map")
    evaluate.add_argument(
        "--reference", type=Path, required=True, help="reference of the same kind"
    )
    evaluate.add_argument(
        "--align",
        choices=("none", "se3", "sim3"),
        default="none",
        help="Umeyama alignment of the estimate to the reference (maps: none or se3)",
    )
    evaluate.add_argument(
        "--align-origin",
        action="store_true",
        help="instead, move the estimate so that its first pose is the reference's",
    )
    evaluate.add_argument(
        "--max-diff-s",
        type=float,
        default=0.01,
        help="largest time difference of associated poses (default 0.01 s)",
    )
    evaluate.add_argument(
        "--rpe-delta", type=float, default=1.0, help="RPE pose spacing (default 1)"
    )
    evaluate.add_argument(
        "--rpe-unit",
        choices=("frames", "m"),
        default="frames",
        help="unit of --rpe-delta: associated poses or metres of reference path",
    )
    evaluate.add_argument("--json", action="store_true", help="print JSON instead of a table")
    evaluate.add_argument(
        "--plot",
        type=Path,
        metavar="FILE.png",
        help="also write a picture: trajectories from above and the error over time, or the"
        " error per landmark",
    )
    evaluate.set_defaults(handler=_cmd_evaluate)


def _add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """The recording in, the output folder, and --force: common to the run commands."""
    parser.add_argument("recording", type=Path, help="an .mcap file or a rosbag2 folder")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    parser.add_argument("--force", action="store_true", help="overwrite existing outputs")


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
        "--loss", choices=("huber", "cauchy", "none"), default="huber", help="robust loss"
    )
    parser.add_argument("--no-mcap", action="store_true", help="do not write refined.mcap")
    parser.add_argument("--sigma-px", type=float, help="override every corner's sigma (px)")
    parser.add_argument(
        "--odom-sigma-m",
        type=float,
        metavar="M",
        help="odometry noise per frame step, translation (default 0.002 m + 2%% of the step)",
    )
    parser.add_argument(
        "--odom-sigma-rad",
        type=float,
        metavar="RAD",
        help="odometry noise per frame step, rotation (default 0.002 rad + 2%% of the turn)",
    )
    parser.add_argument(
        "--odom-association",
        choices=("interpolate", "paired"),
        default="interpolate",
        help="odometry at each frame's stamp (interpolate, the default), or message k for "
        "camera frame k (paired: odometry synced upstream whose own stamps are wrong)",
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
        default="auto",
        help="tie frames no odometry links to their neighbours at constant velocity (frames "
        "with neither detections nor odometry then get a pose too): on, off, or auto (the "
        "default: on when the session has odometry, for the frames outside its span)",
    )
    motion.add_argument(
        "--motion-accel-psd",
        type=float,
        metavar="M2_S3",
        help="spectral density of the acceleration noise (m^2/s^3, default 0.5)",
    )
    motion.add_argument(
        "--motion-angular-accel-psd",
        type=float,
        metavar="RAD2_S3",
        help="spectral density of the angular acceleration noise (rad^2/s^3, default 2.0)",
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
        action="store_true",
        help="estimate T_base_cam per camera (prior: tf)",
    )
    calib.add_argument(
        "--estimate-time-offset",
        action="store_true",
        help="estimate each camera's image-stamp delay against odometry",
    )
    calib.add_argument(
        "--focal-sigma-pct", type=float, default=5.0, help="fx, fy prior sigma (%%, default 5)"
    )
    calib.add_argument(
        "--principal-sigma-px", type=float, default=20.0, help="cx, cy prior sigma (default 20)"
    )
    calib.add_argument(
        "--distortion-sigma", type=float, default=0.1, help="distortion prior sigma (default 0.1)"
    )
    calib.add_argument(
        "--extrinsic-sigmas",
        type=float,
        nargs=2,
        default=(2.0, 0.02),
        metavar=("DEG", "M"),
        help="T_base_cam prior sigmas: rotation deg, translation m (default 2 0.02)",
    )
    calib.add_argument(
        "--time-offset-range-ms",
        type=float,
        default=100.0,
        help="search the offset within +-this (ms, default 100)",
    )


def _refine_options(args: argparse.Namespace) -> Any:  # noqa: ANN401
    """The RefineOptions of the shared run and solve arguments."""
    from qrgraph.refine import RefineOptions  # noqa: PLC0415

    return RefineOptions(
        map_path=args.map,
        planar=args.planar,
        loss=args.loss,
        sigma_px=args.sigma_px,
        odom_sigma_m=args.odom_sigma_m,
        odom_sigma_rad=args.odom_sigma_rad,
        odom_association=args.odom_association,
        force=args.force,
        write_mcap=not args.no_mcap,
        motion_prior=_motion_prior(args),
        motion_prior_mode=args.motion_prior,
        **_self_calibration(args),
    )


def _motion_prior(args: argparse.Namespace) -> Any:  # noqa: ANN401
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
    refine.set_defaults(handler=_cmd_refine)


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
        default=0.10,
        metavar="M",
        help="flag a label as moved beyond 3 sigma and this distance (default 0.10 m)",
    )
    audit.add_argument(
        "--high-residual-px",
        type=float,
        default=2.0,
        metavar="PX",
        help="flag a landmark whose RMS reprojection error exceeds this (default 2 px)",
    )
    _add_topic_overrides(audit)
    audit.set_defaults(handler=_cmd_audit)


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
    baseline.set_defaults(handler=_cmd_baseline)


def build_parser() -> argparse.ArgumentParser:
    """The ``qrgraph`` argument parser."""
    parser = argparse.ArgumentParser(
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
    return parser


def _interrupted(command: str) -> int:
    print(
        f"qrgraph {command}: interrupted; outputs not yet complete were not written",
        file=sys.stderr,
    )
    return EXIT_INTERRUPTED


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``qrgraph`` console script."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.handler(args))
    except (QrgraphError, FileNotFoundError, IsADirectoryError, PermissionError) as err:
        # an input that is missing, a folder or unreadable names itself: "FILE: Is a directory"
        said = str(err)
        if isinstance(err, OSError) and err.filename:
            said = f"{err.filename}: {err.strerror}"
        print(f"qrgraph {args.command}: error: {said}", file=sys.stderr)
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


if __name__ == "__main__":
    sys.exit(main())
