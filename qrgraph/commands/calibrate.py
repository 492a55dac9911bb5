"""``qrgraph calibrate``: camera intrinsics from views of a calibration board."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import argparse


def run(args: argparse.Namespace) -> int:
    """Run ``qrgraph calibrate`` with the parsed ``args``."""
    from qrgraph.calib.calibrate import run_calibrate  # noqa: PLC0415
    from qrgraph.commands.common import plain  # noqa: PLC0415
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
    print(  # noqa: T201
        f"{cal.distortion_model} {cal.width_px}x{cal.height_px}: fx {cal.fx:.2f} fy {cal.fy:.2f}"
        f" cx {cal.cx:.2f} cy {cal.cy:.2f} D {[round(float(v), 5) for v in cal.D]}"
    )
    print(  # noqa: T201
        f"RMS {result.rms_px:.3f} px over {len(result.per_view_rms_px)} views,"
        f" image coverage {result.coverage:.0%}"
    )
    for name, rms in result.per_view_rms_px:
        print(plain(f"  {name}: {rms:.3f} px"))  # noqa: T201
    for name, reason in result.rejected:
        print(plain(f"  rejected {name}: {reason}"))  # noqa: T201
    for path in written:
        print(f"wrote {path}")  # noqa: T201
    return 0
