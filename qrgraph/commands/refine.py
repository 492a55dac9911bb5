"""``qrgraph refine``: refine a recording and write its files (a thin layer over the API).

The outputs are checked before any work, detections are cached beside them so that an
interrupted run resumes, and the files are written once the whole run has succeeded.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from qrgraph.commands.common import (
    guarded_out,
    output_options,
    print_findings,
    refine_options,
    run_inputs,
    say,
    session_inputs,
)
from qrgraph.errors import QrgraphError

if TYPE_CHECKING:
    import argparse

    from qrgraph.api.refine import RefineResult


def run(args: argparse.Namespace) -> int:
    """Run ``qrgraph refine`` with the parsed ``args``.

    The output folder is guarded (:func:`~qrgraph.commands.common.guarded_out`).
    """
    from qrgraph.api.outputs import REFINE_OUTPUTS  # noqa: PLC0415

    with guarded_out(args, args.out, REFINE_OUTPUTS, run_inputs(args, [args.recording])):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    from qrgraph.api.outputs import REFINE_OUTPUTS, check_outputs  # noqa: PLC0415
    from qrgraph.api.refine import refine  # noqa: PLC0415
    from qrgraph.detection.cache import CACHE_DIR_NAME  # noqa: PLC0415
    from qrgraph.detection.stream import default_workers  # noqa: PLC0415
    from qrgraph.io.mapfile import load_run_map  # noqa: PLC0415

    outputs = output_options(args)
    options = refine_options(args)  # bad options are refused before the output folder is made
    load_run_map(args.map)  # and so is a map that would mislead
    check_outputs(args.out, REFINE_OUTPUTS, force=outputs.force)
    try:
        result = refine(
            session_inputs(args),
            map=args.map,
            options=options,
            cache_dir=args.out / CACHE_DIR_NAME,
            workers=default_workers(),
            command_line=getattr(args, "command_line", None),
        )
    except QrgraphError as err:  # what was found before the error may be its cause
        print_findings(args, err.findings)
        raise
    report(args, result)
    for path in result.write(args.out, outputs):
        say(args, f"wrote {path}")
    return 0


def report(args: argparse.Namespace, result: RefineResult) -> None:
    """What a refine run found, on the console: the counts, the map, the findings."""
    summary = result.summary
    say(
        args,
        f"refined {summary.counts['frames']} frames and {summary.counts['landmarks']}"
        f" landmarks in {summary.frame}: {summary.iterations} iterations",
    )
    if summary.map is not None:
        m = summary.map
        say(args, f"map {m['source']}: {m['landmarks']} landmarks listed, {m['seen']} seen")
    print_findings(args, summary.findings)
