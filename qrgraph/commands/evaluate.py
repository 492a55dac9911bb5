"""``qrgraph evaluate``: a trajectory or landmark map against a reference, as a table or JSON."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import argparse


def run(args: argparse.Namespace) -> int:
    """Run ``qrgraph evaluate`` with the parsed ``args``."""
    from qrgraph.api.evaluate import evaluate  # noqa: PLC0415
    from qrgraph.evaluation.evaluate_files import (  # noqa: PLC0415
        format_evaluation,
        write_evaluation_plot,
    )
    from qrgraph.io.atomic import prepare_output_file  # noqa: PLC0415

    if args.plot is not None:
        prepare_output_file(args.plot)
    result = evaluate(
        args.estimate,
        args.reference,
        align=args.align,
        max_diff_s=args.max_diff_s,
        rpe_delta=args.rpe_delta,
        rpe_unit=args.rpe_unit,
        align_origin=args.align_origin,
        allow_partial=args.allow_partial,
    )
    if args.json:
        print(json.dumps(result.to_json(), indent=2, allow_nan=False))  # noqa: T201
    else:
        print(format_evaluation(result), end="")  # noqa: T201
    if args.plot is not None:
        write_evaluation_plot(args.plot, result)
        if not args.json:
            print(f"wrote {args.plot}")  # noqa: T201
    return 0
