"""``qrgraph inspect``: what a recording holds and what qrgraph will use from it."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING

from qrgraph.commands.common import plain, session_inputs
from qrgraph.errors import OutputError

if TYPE_CHECKING:
    import argparse


def run(args: argparse.Namespace) -> int:
    """Run ``qrgraph inspect`` with the parsed ``args``."""
    from qrgraph.io.atomic import atomic_write_text, prepare_output_file  # noqa: PLC0415
    from qrgraph.io.inspect import format_inspect, inspect_recording  # noqa: PLC0415

    report = inspect_recording(args.recording, session_inputs(args))
    print(plain(format_inspect(report)))  # noqa: T201
    if args.json is not None:
        if args.json.exists() and not args.force:
            msg = f"{args.json} exists; pass --force to overwrite it"
            raise OutputError(msg)
        prepare_output_file(args.json)
        atomic_write_text(args.json, json.dumps(report.to_json(), indent=2) + "\n")
        print(f"wrote {args.json}")  # noqa: T201
    return 0
