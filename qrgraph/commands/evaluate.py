"""``qrgraph evaluate``: a trajectory or landmark map against a reference, as a table or JSON."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING

from qrgraph.commands.common import plain

if TYPE_CHECKING:
    import argparse


def run(args: argparse.Namespace) -> int:
    """Run ``qrgraph evaluate`` with the parsed ``args``."""
    from qrgraph.api.evaluate import evaluate  # noqa: PLC0415
    from qrgraph.commands.common import given  # noqa: PLC0415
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
        align_origin=args.align_origin,
        allow_partial=args.allow_partial,
        **given(
            align=args.align,
            max_diff_s=args.max_diff_s,
            rpe_delta=args.rpe_delta,
            rpe_unit=args.rpe_unit,
        ),
    )
    as_json = args.json or getattr(args, "json_arrays", False)
    if as_json:
        document = result.to_json(arrays=getattr(args, "json_arrays", False))
        print(json_text(document))  # noqa: T201
    else:
        print(plain(format_evaluation(result)), end="")  # noqa: T201
    if args.plot is not None:
        write_evaluation_plot(args.plot, result)
        if not as_json:
            print(plain(f"wrote {args.plot}"))  # noqa: T201
    return 0


def json_text(value: object, indent: str = "") -> str:
    """``value`` as indented JSON, with every list that holds no object on one line.

    So a rotation matrix, an RPE pair list or a per-pose array is one line, not one per
    number. NaN and infinity are refused, as JSON has neither.
    """
    inner = indent + "  "
    if isinstance(value, dict) and value:
        items = [f"{inner}{json.dumps(str(k))}: {json_text(v, inner)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + f"\n{indent}}}"
    if isinstance(value, list) and any(isinstance(v, dict) for v in value):
        items = [f"{inner}{json_text(v, inner)}" for v in value]
        return "[\n" + ",\n".join(items) + f"\n{indent}]"
    return json.dumps(value, allow_nan=False)
